"""What the lidar diagnostic (``policy.lidar``) costs the closed loop, A/B in one process.

    python benchmarks/lidar_cost.py [--slots 8] [--steps 3000] [--repeat 3]

Runs the `fast` engine on the committed `results/fast` bundle with and without the lidar, interleaved
(plain, lidar, plain, lidar, ...), each arm on a walking policy of its own kind (round 10's mean;
round 18's warm lidar mean), and prints steps/s of each and the cost per slot and step. The two
policies walk different episodes, so the figure is the loop's cost, not a bit-for-bit A/B.
"""

from __future__ import annotations

import argparse
import dataclasses
import time

import numpy as np

from dualm.common.bundle import load_bundle
from dualm.worker.engine import EpisodeTask, RolloutEngine

BUNDLE = "results/fast/bundle.pt"
POLICIES = {False: "results/study/stall5_e4_s1/mean_params.npy",
            True: "results/study/lidar/L2_warm_mean_17536.npy"}
WARMUP = 300


def steps_per_s(bundle, lidar: bool, slots: int, steps: int) -> float:
    """Env steps/s of ``slots`` continuously refilled episodes, after a warm-up."""
    policy = dataclasses.replace(bundle.preset.policy, lidar=lidar)
    params = np.load(POLICIES[lidar]).astype(np.float32)
    engine = RolloutEngine(bundle, policy, slots=slots)
    seed, start = 500, 0.0
    for t in range(WARMUP + steps):
        while engine.free_slots:
            engine.submit(EpisodeTask(seed, params, seed))
            seed += 1
        if t == WARMUP:
            start = time.perf_counter()
        engine.step()
    return steps * slots / (time.perf_counter() - start)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--slots", type=int, default=8)
    ap.add_argument("--steps", type=int, default=3000, help="engine steps per measurement")
    ap.add_argument("--repeat", type=int, default=3)
    a = ap.parse_args()
    bundle = load_bundle(BUNDLE)
    for _ in range(a.repeat):
        plain = steps_per_s(bundle, False, a.slots, a.steps)
        seeing = steps_per_s(bundle, True, a.slots, a.steps)
        print(f"B={a.slots}: plain {plain:,.0f} steps/s, lidar {seeing:,.0f} steps/s, "
              f"ratio {seeing / plain:.3f}, {1e6 / seeing - 1e6 / plain:.1f} us per slot and step")


if __name__ == "__main__":
    main()
