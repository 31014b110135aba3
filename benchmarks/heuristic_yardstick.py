"""A yardstick for held-out returns: gymnasium's hand-written walking controller on our terrains.

    python benchmarks/heuristic_yardstick.py [--episodes 64]

gymnasium ships a heuristic state-machine gait for its walker (``BipedalWalkerHeuristics``,
written for flat ground, using lidar only to look for the ground ahead). Run blind here (the
lidar values it would read are zeros), on the same held-out terrains and with the same report as
`dualm evaluate` (whose ``--baselines`` include it, and whose zero policy on ``--base-gait
heuristic`` is this walker): what a plain, reasonable gait scores on this course.
"""

from __future__ import annotations

import argparse

from dualm.common.config import load_preset
from dualm.common.env import END_X
from dualm.common.seeds import held_out_seeds
from dualm.worker.evaluate import course_of, format_report, gait_episodes, summarise


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--episodes", type=int, default=64)
    a = ap.parse_args()
    env_cfg = load_preset("fast").env
    seeds = held_out_seeds(a.episodes)
    episodes = gait_episodes(env_cfg, seeds)
    courses = [course_of(env_cfg, s) for s in seeds]
    print(format_report("gymnasium's heuristic gait (blind)", summarise(episodes, courses, END_X)))


if __name__ == "__main__":
    main()
