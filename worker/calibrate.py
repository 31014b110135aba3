"""How many slots a worker should run: measured on this machine, for this bundle.

More slots amortise the per-call cost of the networks over more episodes, but every slot adds an
env and memory, and a generation's tail waits on fewer, longer batches. Where the optimum lies
depends on the CPU and the image size, so `dualm up` (and the pipeline) measure it: each
candidate slot count runs a worker's share of a generation (32 random-candidate tasks) to the last
task's end, tail included, and the one with the most env-steps/s wins. Slot counts never change
returns (the kernel blocks are fixed, ``worker/engine.py``), so the choice is free to differ
between machines.

The workload is the run's own policy: with held actions (``policy.action_repeat``) the networks run
on every K-th step only, and a lidar or a hidden layer adds to each step, so the share of a step
that more slots amortise differs. A cached choice is kept per bundle, CPU class and policy.
"""

from __future__ import annotations

import json
import os
import time
from dataclasses import asdict
from pathlib import Path

import numpy as np

from dualm.common.atomic import write_atomic
from dualm.common.config import PolicyConfig

CANDIDATES = (8, 16, 32)
SECONDS = 1.5
"""Wall seconds each candidate of :func:`steps_per_second` runs (after one warm-up step per slot)."""
GENERATION_TASKS = 32
"""Tasks of the workload the choice is made on: a worker's share of a `make run` generation (32
candidates x 2 episodes over 2 workers), run to the last one's end."""
METHOD = f"generation-{GENERATION_TASKS}"
"""How the cached choices were measured; a cache measured otherwise is measured again."""


def _random_task(rng: np.random.Generator, n_params: int, task_id: int):
    """A random candidate's episode, on one of 2 shared seeds (the measurements' workload)."""
    from dualm.worker.engine import EpisodeTask

    params = (rng.normal(size=n_params) * 0.3).astype(np.float32)
    return EpisodeTask(task_id, params, seed=task_id % 2)


def steps_per_second(bundle, slots: int, seconds: float = SECONDS, seed: int = 0,
                     policy: PolicyConfig | None = None) -> float:
    """Env-steps/s of the engine with ``slots`` slots on random candidates of ``policy`` (None:
    the bundle preset's) sharing 2 seeds."""
    from dualm.worker.engine import RolloutEngine

    engine = RolloutEngine(bundle, policy, slots=slots)
    rng = np.random.default_rng(seed)
    next_id, steps = 0, 0

    def refill() -> None:
        nonlocal next_id
        while engine.free_slots:
            engine.submit(_random_task(rng, engine.n_params, next_id))
            next_id += 1

    refill()
    engine.step()
    start = time.perf_counter()
    while time.perf_counter() - start < seconds:
        refill()
        live = engine.live
        engine.step()
        steps += live
    return steps / (time.perf_counter() - start)


def generation_run(bundle, slots: int, tasks: int = GENERATION_TASKS, seed: int = 0,
                   policy: PolicyConfig | None = None) -> tuple[int, float]:
    """(env steps, wall seconds) of ``tasks`` random candidates of ``policy`` (sharing 2 seeds) run
    on ``slots`` slots until the last one ends: a generation's tail included, which a rate with
    every slot kept full leaves out (with 32 slots it ran 17-20% slower than with 16 here,
    where the full-slot rates put them level; benchmarks/generation_slots.py)."""
    from dualm.worker.engine import RolloutEngine

    engine = RolloutEngine(bundle, policy, slots=slots)
    rng = np.random.default_rng(seed)
    queue = [_random_task(rng, engine.n_params, i) for i in range(tasks)]
    steps, start = 0, time.perf_counter()
    while queue or engine.live:
        while queue and engine.free_slots:
            engine.submit(queue.pop(0))
        steps += engine.live
        engine.step()
    return steps, time.perf_counter() - start


def generation_rate(bundle, slots: int, tasks: int = GENERATION_TASKS, seed: int = 0,
                    policy: PolicyConfig | None = None) -> float:
    """Env-steps/s of :func:`generation_run`: what the slot choice is made on."""
    steps, wall = generation_run(bundle, slots, tasks, seed, policy)
    return steps / wall


def fastest_slots(bundle_path: str, candidates=CANDIDATES, tasks: int = GENERATION_TASKS,
                  policy: PolicyConfig | None = None) -> tuple[int, dict]:
    """(slot count with the most env-steps/s, {slots: steps/s}) for this bundle and policy on
    this CPU."""
    from dualm.common.bundle import load_bundle

    return fastest_slots_of(load_bundle(bundle_path), candidates, tasks, policy)


def fastest_slots_of(bundle, candidates=CANDIDATES, tasks: int = GENERATION_TASKS,
                     policy: PolicyConfig | None = None) -> tuple[int, dict]:
    """:func:`fastest_slots` for a loaded bundle: each candidate runs the same generation-like
    workload (:func:`generation_rate`)."""
    rates = {s: generation_rate(bundle, s, tasks, policy=policy) for s in candidates}
    return max(rates, key=lambda s: rates[s]), rates


def workload(policy: PolicyConfig | None) -> str:
    """The cache's name for a policy's workload (every field: each may change a step's cost)."""
    return "preset" if policy is None else json.dumps(asdict(policy), sort_keys=True)


def slots_cache(cache_dir: str, bundle_sha256: str) -> Path:
    """Where a bundle's slot choices are kept: beside the cached bundle, one file per bundle
    (a ``--slots auto`` worker and ``dualm up`` read and write the same one)."""
    return Path(os.path.expanduser(cache_dir)) / f"{bundle_sha256}.slots.json"


def cached_fastest_slots(bundle, cache: Path, numerics: str,
                         policy: PolicyConfig | None = None) -> tuple[int, dict | None]:
    """:func:`fastest_slots_of`, measured once per bundle, CPU class and policy: the choices are
    kept in ``cache`` (JSON, one per policy) and reused while the numerics class matches; rates
    are None when reused."""
    key, choices = workload(policy), {}
    try:
        kept = json.loads(cache.read_text())
        if kept["numerics"] == numerics and kept.get("method") == METHOD:
            choices = {k: v for k, v in kept["choices"].items() if int(v["slots"]) in CANDIDATES}
        if key in choices:
            return int(choices[key]["slots"]), None
    except (OSError, ValueError, KeyError, TypeError, AttributeError):
        choices = {}  # none yet, unreadable, or of an older layout: measure (again)
    best, rates = fastest_slots_of(bundle, policy=policy)
    choices[key] = {"slots": best, "rates": {str(s): round(r, 1) for s, r in rates.items()}}
    write_atomic(cache, json.dumps({"numerics": numerics, "method": METHOD,
                                    "choices": choices}).encode())
    return best, rates
