"""A walker's stride: how many env steps one gait cycle takes, and how far it carries the hull.

    python benchmarks/gait_period.py results/study/round44/LIN_clk30_s0_mean_9216.npy \\
        --clock-period 30 [--bundle results/fast/bundle.pt --policy-hidden 0 --episodes 16]

Asks whether a clock among the policy's inputs (``--clock-period T``) paces the gait. Each
held-out test episode runs in the engine, which records the walker's x and its hips' and knees'
angles at every step. The walk is the stretch up to the furthest point (standing at the end is
left out; at least ``--min-steps`` steps; the obstacles stay in, since the first one comes 4.6
units after the start). The stride period is the lag of the highest peak, between 10 and 200
steps (and at most half the walk), of the four angles' pooled autocorrelation (a peak under 0.2
counts as no rhythm); the stride length is the distance walked over the stretch divided by its
strides. Printed: per episode, and over the episodes measured the median period, the median
stride and the median of stride / period (the pace over the walk), beside the clock's period.
A gait locked to the clock has a period of T (or a multiple of it).
"""

from __future__ import annotations

import argparse
from dataclasses import replace

import numpy as np

from dualm.common.bundle import load_bundle
from dualm.common.run_dir import load_params
from dualm.common.seeds import held_out_seeds
from dualm.worker.engine import EpisodeTask, RolloutEngine

JOINTS = [4, 6, 9, 11]  # the hips' and knees' angles in the 14 self-state values (gymnasium's order)
LAGS = (10, 200)


class RecordingEngine(RolloutEngine):
    """The engine, keeping each row's (hull x, four joint angles) at every step of its episode."""

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self.tracks: dict[int, list[list[float]]] = {}
        self._row_task: dict[int, int] = {}

    def _start(self, row: int, task: EpisodeTask) -> int:
        self._row_task[row] = task.task_id
        self.tracks[task.task_id] = []
        return super()._start(row, task)

    def _observe(self, row: int, obs: dict) -> None:
        super()._observe(row, obs)
        if row in self._row_task:
            joints = obs["state"][JOINTS].tolist()
            self.tracks[self._row_task[row]].append([self.envs[row].hull_x, *joints])


def stride(track: np.ndarray, min_steps: int) -> tuple[float, float] | None:
    """(period in steps, length in world units) over the walk up to the furthest point, or None
    where that walk is too short or has no clear rhythm."""
    x, angles = track[:, 0], track[:, 1:]
    n = int(np.argmax(x)) + 1
    if n < min_steps:
        return None
    a = angles[:n] - angles[:n].mean(axis=0)
    # the four joints' autocorrelations pooled: a gait cycle repeats all of them at one lag
    ac = sum(np.correlate(a[:, j], a[:, j], mode="full")[n - 1:] for j in range(a.shape[1]))
    ac = ac / max(float((a * a).sum()), 1e-12)
    lo, hi = LAGS[0], min(LAGS[1], n // 2)
    if hi <= lo + 2:
        return None
    seg = ac[lo:hi]
    peaks = [i for i in range(1, len(seg) - 1) if seg[i] >= seg[i - 1] and seg[i] >= seg[i + 1]]
    if not peaks:
        return None
    best = max(peaks, key=lambda i: seg[i])
    if seg[best] < 0.2:  # no rhythm worth the name
        return None
    period = lo + best
    return float(period), float((x[n - 1] - x[0]) / (n / period))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("params", help="the evolved policy (.npy)")
    ap.add_argument("--bundle", default="results/fast/bundle.pt")
    ap.add_argument("--policy-hidden", type=int, default=0)
    ap.add_argument("--clock-period", type=int, default=0)
    ap.add_argument("--action-space", default="torque", choices=("torque", "pd"))
    ap.add_argument("--episodes", type=int, default=16)
    ap.add_argument("--min-steps", type=int, default=200)
    a = ap.parse_args()
    bundle = load_bundle(a.bundle)
    policy = replace(bundle.preset.policy, hidden=a.policy_hidden, clock_period=a.clock_period,
                     action_space=a.action_space)
    params = load_params(a.params).astype(np.float32)
    seeds = held_out_seeds(a.episodes)
    engine = RecordingEngine(bundle, policy, slots=min(8, a.episodes))
    engine.run([EpisodeTask(i, params, s, full=True) for i, s in enumerate(seeds)])
    rows = []
    for i, s in enumerate(seeds):
        got = stride(np.array(engine.tracks[i]), a.min_steps)
        rows.append(got)
        print(f"  seed {s}: " + (f"period {got[0]:.0f} steps, stride {got[1]:.2f} units" if got
                                 else "no rhythm measured (a walk too short, or none)"))
    ok = np.array([r for r in rows if r is not None])
    clock = f"clock period {a.clock_period}" if a.clock_period else "no clock"
    if len(ok):
        print(f"{a.params} ({clock}): {len(ok)} of {len(rows)} episodes measured; median period "
              f"{np.median(ok[:, 0]):.0f} steps (quartiles {np.percentile(ok[:, 0], 25):.0f}-"
              f"{np.percentile(ok[:, 0], 75):.0f}), median stride {np.median(ok[:, 1]):.2f} units, "
              f"pace {100 * np.median(ok[:, 1] / ok[:, 0]):.2f} units per 100 steps")
    else:
        print(f"{a.params} ({clock}): no episode measured")


if __name__ == "__main__":
    main()
