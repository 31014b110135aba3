"""A generation's wall time by slot count, against the slot calibration's steady-state rate.

    python benchmarks/generation_slots.py [--bundle results/fast/bundle.pt --tasks 32 --rounds 2]

`worker/calibrate.py` picked a worker's slot count by env-steps/s over 1.5 s with every slot kept
full (`steps_per_second`); it now runs this workload (`generation_run`). A real generation hands
a worker a fixed number of tasks (32 at `make run`: 32 candidates x 2 episodes over 2 workers)
and ends when the last one does, so its tail runs on few live slots. This
runs that many random-candidate tasks to completion at 8, 16 and 32 slots (each round on another
task set) and prints the generation's env-steps/s beside the calibration's steady-state figure.
"""

from __future__ import annotations

import argparse

from dualm.common.bundle import load_bundle
from dualm.worker.calibrate import CANDIDATES, generation_run, steps_per_second


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--bundle", default="results/fast/bundle.pt")
    ap.add_argument("--tasks", type=int, default=32)
    ap.add_argument("--rounds", type=int, default=2)
    a = ap.parse_args()
    bundle = load_bundle(a.bundle)
    for r in range(a.rounds):
        for slots in CANDIDATES:
            steps, wall = generation_run(bundle, slots, a.tasks, seed=r)
            print(f"round {r} slots {slots}: a generation of {a.tasks} tasks, {steps} steps in "
                  f"{wall:.2f} s = {steps / wall:.0f} steps/s | calibration's steady state "
                  f"{steps_per_second(bundle, slots):.0f}", flush=True)


if __name__ == "__main__":
    main()
