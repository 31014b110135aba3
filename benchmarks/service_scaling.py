"""Evaluations/s of the Zenoh fleet with 1 and 2 workers, and versus multiprocessing.Pool.

All three run the same evolution (same seed, popsize, episodes, episode cap): the fleet through
the coordinator and worker processes over loopback Zenoh, the Pool by calling
``worker.engine.evaluate`` directly on halves of each population in 2 processes. Determinism
makes them the same episodes, so the final CMA means must agree bit for bit (checked).

Timing skips the first generations (process start, bundle fetch, engine build): the window runs
from the close of the first generation after which every worker was live to the close of the
last, so it includes the coordinator's tell/ask/checkpoint at every boundary.

The machine is shared with other work, so besides wall-clock rates the script reads each compute
process's ``/proc/<pid>/schedstat`` (time on a CPU, time *waiting* for one) over the window and
also reports the rate with the waiting removed ("uncontended" estimate: wall minus the mean wait
of the compute processes). ``--repeat`` interleaves rounds and keeps the best of each.

    .venv/bin/python benchmarks/service_scaling.py                 # untrained fast bundle
    .venv/bin/python benchmarks/service_scaling.py --bundle B --popsize 32 --generations 6
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import shlex
import subprocess
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from dualm.common.config import EvolutionConfig
from dualm.common.zenoh_config import ZenohConfig, free_port, loopback_endpoint
from dualm.coordinator.evolution import Evolution, episode_seeds
from dualm.coordinator.service import CoordinatorConfig
from dualm.coordinator.service import main as coordinator_main

CLI = [sys.executable, "-m", "dualm.common.cli"]


def schedstat(pid: int) -> tuple[float, float]:
    """(seconds on a CPU, seconds runnable but waiting for a CPU) of a process's main thread."""
    with open(f"/proc/{pid}/schedstat") as f:
        on_cpu, waiting, _ = f.read().split()
    return int(on_cpu) / 1e9, int(waiting) / 1e9


def _window(t0: float, s0: list, t1: float, s1: list, evals: int, steps: int) -> dict:
    wall = t1 - t0
    on_cpu = [b[0] - a[0] for a, b in zip(s0, s1, strict=True)]
    wait = [b[1] - a[1] for a, b in zip(s0, s1, strict=True)]
    free_wall = wall - float(np.mean(wait))
    return {"evals_per_s": evals / wall, "steps_per_s": steps / wall, "wall": wall,
            "uncontended_evals_per_s": evals / free_wall,
            "busy": float(np.mean(on_cpu)) / wall, "wait": float(np.mean(wait)) / wall}


def fleet(bundle: Path, workdir: Path, n_workers: int, evo: EvolutionConfig, max_steps: int,
          slots: int, max_copies: int, worker_args: tuple[str, ...] = ()) -> dict:
    from dualm.coordinator.dispatch import DispatchConfig

    endpoint = loopback_endpoint(free_port())
    run = f"scale{n_workers}"
    workdir.mkdir(parents=True, exist_ok=True)
    workers = []
    for i in range(n_workers):
        with open(workdir / f"{run}-w{i}.log", "wb") as f:
            workers.append(subprocess.Popen(
                [*CLI, "worker", "--connect", endpoint, "--once", "--slots", str(slots),
                 "--cache-dir", str(workdir / "cache"), "--log-level", "WARNING", *worker_args],
                stdout=f, stderr=subprocess.STDOUT))
    try:
        cfg = CoordinatorConfig(
            bundle=str(bundle), run=run, runs_dir=str(workdir / "runs"), evolution=evo,
            max_episode_steps=max_steps, zenoh=ZenohConfig(mode="peer", listen=(endpoint,)),
            dispatch=DispatchConfig(max_copies=max_copies))
        holder: dict = {}
        samples: dict[int, tuple[float, list]] = {}

        def on_ready(c):
            holder["c"] = c
            close = c._close_generation

            def close_and_sample():  # in the coordinator's thread, at each generation's end
                g = c.evo.generation
                close()
                samples[g] = (time.monotonic(), [schedstat(w.pid) for w in workers])

            c._close_generation = close_and_sample

        out = coordinator_main(cfg, on_ready=on_ready)
    finally:
        for w in workers:
            if w.poll() is None:
                w.terminate()
        for w in workers:
            try:
                w.wait(timeout=20)
            except subprocess.TimeoutExpired:
                w.kill()
    summaries = holder["c"].summaries
    start = next(i for i, s in enumerate(summaries) if s.live_workers == n_workers and i > 0)
    timed = summaries[start + 1:]
    if not timed:
        raise SystemExit("not enough generations after all workers joined: raise --generations")
    evals = sum(s.evaluations for s in timed)
    steps = sum(s.env_steps for s in timed)
    (t0, s0), (t1, s1) = samples[summaries[start].generation], samples[timed[-1].generation]
    st = holder["c"].dispatcher.stats
    r = _window(t0, s0, t1, s1, evals, steps)
    return {**r, "generations": len(timed), "mean": out.mean,
            "overhead_share": sum(s.overhead_s for s in timed) / r["wall"],
            "backups": st.backups, "duplicates": st.duplicates + st.stale}


def _spin(n: int) -> float:
    t = time.perf_counter()
    s = 0
    for i in range(n):
        s += i * i
    return time.perf_counter() - t


def parallel_capacity(n: int = 4_000_000) -> float:
    """Speed of 2 concurrent CPU-bound processes relative to 1 alone (2.0 = two free cores).

    The machine is shared; this says how much of a second core there was to scale onto."""
    ctx = mp.get_context("spawn")
    with ctx.Pool(2) as p:
        p.map(_spin, [1000, 1000])
        alone = p.apply(_spin, (n,))
        both = p.map(_spin, [n, n])
    return 2 * alone / max(both)


_BUNDLE = None


def _init_pool(path: str) -> None:
    global _BUNDLE
    import torch

    from dualm.common.bundle import load_bundle

    torch.set_num_threads(1)
    _BUNDLE = load_bundle(path)


def _evaluate_chunk(params: np.ndarray, seeds: list[int], slots: int, max_steps: int):
    from dualm.worker.engine import evaluate

    ev = evaluate(_BUNDLE, params, seeds, slots=slots, policy=_BUNDLE.preset.policy,
                  max_episode_steps=max_steps)
    return ev.returns, int(ev.steps.sum())


def pool(bundle: Path, n_proc: int, evo: EvolutionConfig, max_steps: int, slots: int,
         skip: int) -> dict:
    from dualm.common.bundle import load_bundle
    from dualm.common.policy import policy_param_count

    b = load_bundle(bundle)
    evolution = Evolution(policy_param_count(b.preset.policy, b), evo)
    ctx = mp.get_context("spawn")
    with ctx.Pool(n_proc, initializer=_init_pool, initargs=(str(bundle),)) as p:
        pids = [w.pid for w in p._pool]  # the pool's processes, for /proc/<pid>/schedstat
        t_start, evals, steps = None, 0, 0
        for g in range(evo.generations):
            if g == skip:
                t_start, s_start = time.monotonic(), [schedstat(pid) for pid in pids]
            pop = evolution.ask()
            seeds = episode_seeds(evo.seed, g, evo.episodes)
            parts = p.starmap(_evaluate_chunk, [(chunk, seeds, slots, max_steps)
                                                for chunk in np.array_split(pop, n_proc)])
            evolution.tell(np.concatenate([r for r, _ in parts]))
            if g >= skip:
                evals += pop.shape[0] * evo.episodes
                steps += sum(s for _, s in parts)
        t_end, s_end = time.monotonic(), [schedstat(pid) for pid in pids]
    r = _window(t_start, s_start, t_end, s_end, evals, steps)
    return {**r, "generations": evo.generations - skip, "mean": evolution.mean}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--bundle", default=None, help="model bundle (default: untrained fast)")
    ap.add_argument("--popsize", type=int, default=32)
    ap.add_argument("--episodes", type=int, default=2)
    ap.add_argument("--generations", type=int, default=6)
    ap.add_argument("--max-episode-steps", type=int, default=200)
    ap.add_argument("--slots", type=int, default=8)
    ap.add_argument("--max-copies", type=int, default=2, help="dispatcher backup policy")
    ap.add_argument("--repeat", type=int, default=1,
                    help="rounds of (1 worker, 2 workers, Pool), interleaved; best of each kept "
                         "(the machine is shared: the best round is the least disturbed)")
    ap.add_argument("--skip-pool", action="store_true")
    ap.add_argument("--variant", action="append", default=[], metavar="ARGS",
                    help="also run the 2-worker fleet with these extra worker options (e.g. "
                    "'--prefetch 4 --result-hold 0'), interleaved in every round")
    args = ap.parse_args(argv)
    evo = replace(EvolutionConfig(), popsize=args.popsize, episodes=args.episodes,
                  generations=args.generations, sigma0=0.1, cma="sep", seed=1)
    names = ["fleet, 1 worker", "fleet, 2 workers", "multiprocessing.Pool(2) + evaluate"]
    variants = {f"fleet, 2 workers, {v}": tuple(shlex.split(v)) for v in args.variant}
    rows = (names if not args.skip_pool else names[:2]) + list(variants)
    best: dict[tuple[str, str], dict] = {}
    means = []
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        bundle = Path(args.bundle) if args.bundle else work / "untrained-fast.pt"
        if not args.bundle:
            from dualm.common.bundle import build_untrained_bundle
            from dualm.common.config import load_preset

            build_untrained_bundle(load_preset("fast"), seed=0).save(bundle)
        print(f"popsize {evo.popsize} x {evo.episodes} episodes, <= {args.max_episode_steps} steps, "
              f"{args.slots} slots/worker, {evo.generations} generations "
              f"(the first ones, until all workers are in, untimed)")
        for rnd in range(args.repeat):
            for name in rows:
                cap = parallel_capacity()
                if name == names[2]:
                    r = pool(bundle, 2, evo, args.max_episode_steps, args.slots, skip=2)
                else:
                    n = 1 if name == names[0] else 2
                    r = fleet(bundle, work / f"r{rnd}" / str(rows.index(name)), n, evo,
                              args.max_episode_steps,
                              args.slots, args.max_copies, variants.get(name, ()))
                r["capacity"] = cap
                means.append(r["mean"])
                print(f"  round {rnd}: {name:<36} {r['evals_per_s']:7.2f} eval/s, uncontended "
                      f"{r['uncontended_evals_per_s']:7.2f} (waited for a CPU "
                      f"{100 * r['wait']:.0f}% of the time; capacity before {cap:.2f})", flush=True)
                for key in ("evals_per_s", "uncontended_evals_per_s"):
                    if (name, key) not in best or r[key] > best[(name, key)][key]:
                        best[(name, key)] = r
    print("best of rounds; 'uncontended' = with the compute processes' CPU waiting removed")
    print(f"{'':<36} {'eval/s':>8} {'steps/s':>9} {'busy':>6} {'waited':>7} {'coord':>7} "
          f"{'uncont.':>8}")
    for name in rows:
        r = best[(name, "evals_per_s")]
        u = best[(name, "uncontended_evals_per_s")]
        ovh = f"{100 * r['overhead_share']:.2f}%" if "overhead_share" in r else "-"
        print(f"{name:<36} {r['evals_per_s']:8.2f} {r['steps_per_s']:9.0f} "
              f"{100 * r['busy']:5.0f}% {100 * r['wait']:6.0f}% {ovh:>7} "
              f"{u['uncontended_evals_per_s']:8.2f}")

    def ratio(a: str, b: str, key: str) -> float:
        return best[(a, key)][key] / best[(b, key)][key]

    print(f"scaling 2 vs 1 worker: {ratio(names[1], names[0], 'evals_per_s'):.3f}x wall-clock, "
          f"{ratio(names[1], names[0], 'uncontended_evals_per_s'):.3f}x uncontended "
          f"(target >= 1.9x)")
    two = best[(names[1], "evals_per_s")]
    print(f"backups handed out (2 workers): {two['backups']}, results dropped as duplicate/stale: "
          f"{two['duplicates']}")
    if not args.skip_pool:
        print(f"fleet (2 workers) vs Pool(2): {ratio(names[1], names[2], 'evals_per_s'):.3f}x "
              f"wall-clock, {ratio(names[1], names[2], 'uncontended_evals_per_s'):.3f}x "
              f"uncontended (target >= 0.98x)")
    for name in variants:
        print(f"{name} vs default: {ratio(name, names[1], 'evals_per_s'):.3f}x wall-clock, "
              f"{ratio(name, names[1], 'uncontended_evals_per_s'):.3f}x uncontended")
    same = all(np.array_equal(means[0], m) for m in means)
    print(f"final CMA means identical across all runs: {same}")
    return 0 if same else 1


if __name__ == "__main__":
    raise SystemExit(main())
