"""What the expert gate costs per env step: the same episodes run by a linear walker alone and by
that walker inside an ``--expert-gate`` policy whose gate never opens (its returns are the
walker's, bit for bit: tests/test_expert_gate.py), interleaved in one process.

    python benchmarks/expert_gate_cost.py [--bundle results/fast/bundle.pt] [--gate 32] [--rounds 3]
    python benchmarks/expert_gate_cost.py --clock-period 50

``--clock-period T`` prices the clock instead: the walker alone against the same walker with a
clock of period T on zero weights (``with_clock``, the same returns: tests/test_clock.py).

The gated engine computes both experts and the gate on every step, as it does in evolution, so
the ratio is the gate's whole price at the same workload (random linear candidates, which fall
within a few hundred steps, and standing ones, whose episodes run to the step limit).
"""

from __future__ import annotations

import argparse
import time
from dataclasses import replace

import numpy as np
import torch
from rollout_throughput import candidate  # the sibling script (benchmarks/ is on sys.path)

from dualm.common.bundle import load_bundle
from dualm.common.policy import ExpertGate, PolicyShape, join_experts, policy_shape, with_clock
from dualm.worker.engine import EpisodeTask, RolloutEngine


def tasks(shape: PolicyShape, count: int, long: bool, seed: int = 0) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    return [candidate(rng, shape, long) for _ in range(count)]


def rate(engine: RolloutEngine, params: list[np.ndarray]) -> tuple[float, list[float]]:
    """(env-steps/s, returns) of the engine over these candidates (2 episode seeds shared by 32
    each)."""
    run = [EpisodeTask(i, p, seed=2 * (i // 64) + i % 2) for i, p in enumerate(params)]
    start = time.perf_counter()
    results = engine.run(run)
    elapsed = time.perf_counter() - start
    return sum(r.steps for r in results) / elapsed, [r.episode_return for r in results]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--bundle", default="results/fast/bundle.pt")
    ap.add_argument("--gate", type=int, default=32, help="the gate's tanh units")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--clock-period", type=int, default=0,
                    help="price a clock of this period instead of the gate")
    a = ap.parse_args()
    torch.set_num_threads(1)
    bundle = load_bundle(a.bundle)
    linear = replace(bundle.preset.policy, hidden=0)
    clock = a.clock_period > 0
    gated = replace(linear, clock_period=a.clock_period) if clock else \
        replace(linear, expert_gate=a.gate)
    shape = policy_shape(gated, bundle.preset)
    other = "clocked" if clock else "gated"
    g, nz = a.gate, shape.n_z
    closed = ExpertGate(np.zeros((g, nz), np.float32), np.zeros(g, np.float32),
                        np.zeros(g, np.float32), np.full(1, -1.0, np.float32))
    for slots, long, count in ((1, False, 24), (8, False, 96), (32, False, 192), (8, True, 8),
                               (32, True, 32)):
        if clock:
            alone = tasks(policy_shape(linear, bundle.preset), count, long)
            pairs = [with_clock(p, shape) for p in alone]
        else:
            alone = tasks(shape.expert, count, long)
            second = tasks(shape.expert, count, long, seed=1)
            pairs = [join_experts(p, q, closed, shape) for p, q in zip(alone, second, strict=True)]
        engines = {"alone": RolloutEngine(bundle, linear, slots=slots),
                   "gated": RolloutEngine(bundle, gated, slots=slots)}
        rates: dict[str, list[float]] = {"alone": [], "gated": []}
        returns: dict[str, list[float]] = {}
        for r in range(a.rounds):
            for name in (("alone", "gated") if r % 2 == 0 else ("gated", "alone")):
                steps_per_s, returns[name] = rate(engines[name], alone if name == "alone" else pairs)
                rates[name].append(steps_per_s)
        if returns["alone"] != returns["gated"]:  # the workloads must be the same episodes
            raise SystemExit(f"expert_gate_cost: the {'zero-weight clock' if clock else 'closed gate'}"
                             " changed the walker's returns")
        mean = {k: sum(v) / len(v) for k, v in rates.items()}
        print(f"B={slots:<3d} {'long' if long else 'random':6s} alone {[round(v) for v in rates['alone']]} "
              f"{other} {[round(v) for v in rates['gated']]} steps/s; {other} / alone "
              f"{mean['gated'] / mean['alone']:.3f}", flush=True)


if __name__ == "__main__":
    main()
