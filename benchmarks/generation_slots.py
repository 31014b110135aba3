"""A generation's wall time by slot count, against the slot calibration's steady-state rate.

    python benchmarks/generation_slots.py [--bundle results/fast/bundle.pt --tasks 32 --rounds 2]

`worker/calibrate.py` picks a worker's slot count by env-steps/s over 1.5 s with every slot kept
full. A real generation hands a worker a fixed number of tasks (32 at `make run`: 32 candidates x 2
episodes over 2 workers) and ends when the last one does, so its tail runs on few live slots. This
runs that many random-candidate tasks to completion at 8, 16 and 32 slots (each round on another
task set) and prints the generation's env-steps/s beside the calibration's steady-state figure.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from dualm.common.bundle import load_bundle
from dualm.worker.calibrate import CANDIDATES, steps_per_second
from dualm.worker.engine import EpisodeTask, RolloutEngine


def generation(bundle, slots: int, n_tasks: int, seed: int) -> tuple[int, float]:
    """(env steps, wall seconds) of ``n_tasks`` random candidates run to the last one's end."""
    engine = RolloutEngine(bundle, None, slots=slots)
    rng = np.random.default_rng(seed)
    queue = [EpisodeTask(i, (rng.normal(size=engine.n_params) * 0.3).astype(np.float32), seed=i % 2)
             for i in range(n_tasks)]
    steps, start = 0, time.perf_counter()
    while queue or engine.live:
        while queue and engine.free_slots:
            engine.submit(queue.pop(0))
        steps += engine.live
        engine.step()
    return steps, time.perf_counter() - start


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--bundle", default="results/fast/bundle.pt")
    ap.add_argument("--tasks", type=int, default=32)
    ap.add_argument("--rounds", type=int, default=2)
    a = ap.parse_args()
    bundle = load_bundle(a.bundle)
    for r in range(a.rounds):
        for slots in CANDIDATES:
            steps, wall = generation(bundle, slots, a.tasks, seed=r)
            print(f"round {r} slots {slots}: a generation of {a.tasks} tasks, {steps} steps in "
                  f"{wall:.2f} s = {steps / wall:.0f} steps/s | calibration's steady state "
                  f"{steps_per_second(bundle, slots):.0f}", flush=True)


if __name__ == "__main__":
    main()
