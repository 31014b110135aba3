"""A yardstick for held-out returns: gymnasium's hand-written walking controller on our terrains.

    python benchmarks/heuristic_yardstick.py [--episodes 64]

gymnasium ships a heuristic state-machine gait for its walker (``BipedalWalkerHeuristics``,
written for flat ground, using lidar only to look for the ground ahead). Run blind here (the
lidar values it would read are zeros), on the same held-out terrains and with the same report as
`dualm evaluate`: what a plain, reasonable gait scores on this course.
"""

from __future__ import annotations

import argparse

from dualm.common.config import load_preset
from dualm.common.env import END_X, make_env
from dualm.common.gait import HeuristicGait
from dualm.common.seeds import held_out_seeds
from dualm.worker.evaluate import format_report, play_episode, summarise


def heuristic_gait():
    """The controller as an observation -> action map (the base gait of ``--base-gait
    heuristic``, which is this walker with a zero policy on top)."""
    gait = HeuristicGait()
    return lambda obs: gait.act(obs["state"])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--episodes", type=int, default=64)
    a = ap.parse_args()
    env = make_env(load_preset("fast").env)
    episodes, courses = [], []
    for seed in held_out_seeds(a.episodes):
        episodes.append(play_episode(env, seed, heuristic_gait()))
        courses.append(env.obstacles)
    print(format_report("gymnasium's heuristic gait (blind)", summarise(episodes, courses, END_X)))


if __name__ == "__main__":
    main()
