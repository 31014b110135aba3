"""The workers' wait at a generation boundary (tell + state snapshot + ask), with and without the
next generation's normals drawn ahead (`coordinator.evolution.PrefetchedNormals`).

    python benchmarks/cma_boundary_ab.py [--popsize 64] [--params 3044] [--generations 40]

Two strategies of the same seed run side by side, interleaved generation by generation: one as
the service runs it, one with pycma drawing from its generator at ask time (as before the
prefetch). Between a generation's ask and its tell, a sleep stands for the episodes running on
the workers. Both must sample the same populations (checked every generation); the ratio of
their boundary times is printed. This machine is shared and noisy: compare the two within one
run, not across runs.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from dualm.common.config import EvolutionConfig
from dualm.coordinator.evolution import Evolution, set_randn


def direct(evo: Evolution, seed: int) -> Evolution:
    """``evo`` with pycma drawing from a fresh generator of ``seed`` itself (no prefetch)."""
    set_randn(evo._es, np.random.RandomState(seed).randn)
    return evo


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--popsize", type=int, default=64)
    ap.add_argument("--params", type=int, default=3044)
    ap.add_argument("--generations", type=int, default=40)
    ap.add_argument("--episode-time", type=float, default=0.15,
                    help="seconds between ask and tell (the generation running on the workers)")
    args = ap.parse_args()
    cfg = EvolutionConfig(popsize=args.popsize, sigma0=0.5, episodes=2, cma="sep", seed=0)
    evos = {"prefetch": Evolution(args.params, cfg),
            "direct": direct(Evolution(args.params, cfg), cfg.seed)}
    for evo in evos.values():
        evo.ask()
    returns = np.random.default_rng(0)
    times: dict[str, list[float]] = {k: [] for k in evos}
    for g in range(args.generations):
        r = returns.normal(size=(args.popsize, cfg.episodes))
        for name, evo in evos.items():
            time.sleep(args.episode_time)
            t = time.perf_counter()
            evo.tell(r)
            evo.state_bytes()
            evo.ask()
            times[name].append(time.perf_counter() - t)
        if not np.array_equal(evos["prefetch"].ask(), evos["direct"].ask()):
            raise SystemExit(f"generation {g}: the two strategies sampled different populations")
    print(f"sep-CMA, popsize {args.popsize}, {args.params} parameters, {args.generations} "
          "generations, the same populations every generation")
    for name, t in times.items():
        print(f"  {name:8s} tell + state + ask: median {1e3 * np.median(t):6.2f} ms, "
              f"min {1e3 * min(t):6.2f} ms")
    ratio = np.median(times["direct"]) / np.median(times["prefetch"])
    print(f"  boundary time direct / prefetch (medians): {ratio:.2f}x")


if __name__ == "__main__":
    main()
