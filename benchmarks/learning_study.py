"""One row of the learning study: an evolution setup, in-process on one core, scored on held-out
terrains as it learns.

    python benchmarks/learning_study.py --bundle runs/pretrain-fast/bundle.pt --out A.jsonl \\
        --sigma0 0.5 [--popsize 32 --episodes 2 --init-scale uniform --standardise-inputs off
        --obstacle-starts 0 --flat-starts 0 --train-fall-penalty -10 --early-stop-steps 100]
        [--budget-episodes 12000 --time-budget 2700 --eval-every 1500 --eval-episodes 32]
        [--x0 MEAN.npy: start from an evolved policy, e.g. on a retrained bundle]
        [--obstacle-scale 0.3 --obstacle-scale-until 6144: lower stairs and shallower pits first]

The same computation as `dualm up` with those flags (the service's own ``Evolution``,
``Generation`` and ``RolloutEngine``; the distributed run equals the in-process one bit for bit,
``tests/test_service.py``), without the processes: two settings can be compared side by side on
a 2-core machine, one per core. Every ``--eval-every`` training episodes the CMA mean is scored on
``--eval-episodes`` full held-out episodes (`dualm evaluate`'s rules, on the validation terrains
by default, ``--terrains test`` for its test terrains as rounds 1-3 were) and a line is
appended to ``--out``; the mean is saved beside it (``<out>_mean_<episodes>.npy``). Wall-clock
counts training only (the scoring is not part of the learning budget).

After every generation the run's state is written beside ``--out`` (``<out>.ckpt``: the CMA
state with its RNG, the counters, the length of ``--out`` then). ``--resume`` with the same
flags continues a run that was stopped or killed, bit for bit as if it had not been (the lines
written after the last checkpoint are dropped and computed again); ``--budget-episodes`` and
``--time-budget`` may change on a resume and count the whole run.
"""

from __future__ import annotations

import argparse
import json
import math
import pickle
import time
from dataclasses import MISSING, fields, replace
from pathlib import Path

import numpy as np

from dualm.common.atomic import write_atomic
from dualm.common.bundle import load_bundle
from dualm.common.config import EvolutionConfig, PolicyConfig, with_current_evolution
from dualm.common.options import add_flags, given
from dualm.common.policy import initial_stds, policy_shape
from dualm.common.run_dir import load_params
from dualm.common.seeds import held_out_seeds, validation_seeds
from dualm.coordinator.command import RUN_FLAGS
from dualm.coordinator.evolution import Evolution
from dualm.coordinator.generation import Generation
from dualm.coordinator.selection import ranking_signal
from dualm.worker.engine import EpisodeTask, RolloutEngine
from dualm.worker.evaluate import pace


def held_out(engine: RolloutEngine, mean: np.ndarray, n: int, terrains: str = "test") -> dict:
    """Full episodes of ``mean`` on the first ``n`` test (or validation) terrains."""
    seeds = held_out_seeds(n) if terrains == "test" else validation_seeds(n)
    res = engine.run([EpisodeTask(i, mean.astype(np.float32), s, full=True)
                      for i, s in enumerate(seeds)])
    r = np.array([x.episode_return for x in res])
    distance = np.array([x.max_x - x.start_x for x in res])
    return {"held_mean": round(float(r.mean()), 3), "held_std": round(float(r.std()), 3),
            "fall": float(np.mean([x.fell for x in res])), "dist": round(float(distance.mean()), 2),
            "pace": round(pace(distance, np.array([x.moving_steps for x in res])), 3)}


STUDY_FLAGS = tuple(f for f in RUN_FLAGS if f.section != "run" and f.name not in
                    ("generations", "held_out_every", "held_out_episodes"))
"""The coordinator's evolution and policy flags that make sense in-process (the budget and the
held-out scoring are this script's own)."""


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--bundle", default="runs/pretrain-fast/bundle.pt")
    ap.add_argument("--out", required=True, help="JSON lines written here")
    add_flags(ap, STUDY_FLAGS)  # the coordinator's own flags: one declaration
    ap.add_argument("--x0", default=None,
                    help="initial CMA mean (.npy), e.g. a policy evolved on an earlier bundle")
    ap.add_argument("--slots", type=int, default=16)
    ap.add_argument("--budget-episodes", type=int, default=12000)
    ap.add_argument("--time-budget", type=float, default=2700.0, help="training wall seconds")
    ap.add_argument("--eval-every", type=int, default=1500)
    ap.add_argument("--eval-episodes", type=int, default=32)
    ap.add_argument("--save-means", default=None, metavar="FILE.npy",
                    help="also keep the CMA mean after every generation, stacked (float32 rows; "
                         "rewritten every 10 generations): for averaging the mean's trajectory")
    ap.add_argument("--resume", action="store_true",
                    help="continue the run of --out from its checkpoint (<out>.ckpt), same flags")
    ap.add_argument("--terrains", choices=("test", "validation"), default="validation",
                    help="score on the validation stream (default: choosing a setting then does "
                         "not look at the terrains results are reported on) or on the test "
                         "terrains `dualm evaluate` uses (rounds 1-3 of the study)")
    a = ap.parse_args()

    bundle = load_bundle(a.bundle)
    preset = bundle.preset
    over = given(a, STUDY_FLAGS)
    policy = replace(preset.policy, **over.get("policy", {}))
    # The current defaults of the bundle's preset (the bundle embeds the ones it was built with).
    ev = replace(with_current_evolution(preset).evolution, **over.get("evolution", {}),
                 held_out_every=0)  # scored here instead, every --eval-every episodes
    shape = policy_shape(policy, preset)
    x0 = None if a.x0 is None else load_params(a.x0).astype(np.float64)
    evo = Evolution(shape.n_params, ev, initial_stds(shape, ev.init_scale, ev.block_sigma), x0)
    train = RolloutEngine(bundle, policy, slots=a.slots, early_stop_steps=ev.early_stop_steps or None,
                          max_episode_steps=ev.max_episode_steps or None,
                          stall_progress=ev.stall_progress)
    scorer = RolloutEngine(bundle, policy, slots=a.slots)
    out = Path(a.out)
    config = json.dumps({"type": "config", "bundle": a.bundle, "terrains": a.terrains, "x0": a.x0,
                         "policy": policy.__dict__, "evolution": ev.__dict__}) + "\n"
    ckpt = out.with_name(out.name + ".ckpt")
    run = {"wall": 0.0, "episodes": 0, "steps": 0, "next_eval": 0, "scored": -1}
    means: list[np.ndarray] = []
    if a.resume:
        evo, run, means = resume(out, ckpt, config, shape.n_params, ev)
    else:
        out.write_text(config)
    wall, episodes, steps = run["wall"], run["episodes"], run["steps"]
    next_eval, scored = run["next_eval"], run["scored"]
    while True:
        stop = episodes >= a.budget_episodes or wall >= a.time_budget
        if episodes >= next_eval or (stop and episodes != scored):  # the final mean is scored too
            cov = evo.covariance()  # how far C has moved from the identity (--rank-mu-rate)
            row = {"type": "eval", "episodes": episodes, "generation": evo.generation,
                   "steps": steps, "wall": round(wall, 1), **held_out(scorer, evo.mean, a.eval_episodes, a.terrains),
                   "cov_condition": round(cov.condition, 3),
                   "cov_std_range": [round(v, 4) for v in cov.std_range]}
            np.save(out.with_name(f"{out.stem}_mean_{episodes}.npy"), evo.mean)
            with out.open("a") as f:
                f.write(json.dumps(row) + "\n")
            print(json.dumps(row), flush=True)
            if episodes >= next_eval:
                next_eval += a.eval_every
            scored = episodes
        if stop:
            if a.save_means and means:
                write_atomic(a.save_means, lambda f: np.save(f, np.stack(means)))
            break
        t0 = time.perf_counter()
        gen = Generation(evo.generation, ev, evo.ask(), evo.mean)
        tasks = [gen.task(k) for k in gen.task_keys()]
        results = train.run([EpisodeTask.of(t) for t in tasks])
        for r in results:  # run() keeps each task's id: its key
            gen.accept(r.as_result())
        stats = evo.tell(gen.training_returns())
        if a.save_means:
            means.append(evo.mean.astype(np.float32))
            if len(means) % 10 == 0:
                write_atomic(a.save_means, lambda f: np.save(f, np.stack(means)))
        wall += time.perf_counter() - t0
        episodes += gen.training_episodes
        steps += gen.training_steps()
        with out.open("a") as f:
            f.write(json.dumps({"type": "gen", "generation": stats.generation, "episodes": episodes,
                                "steps": steps, "wall": round(wall, 1), "mean": stats.mean,
                                "best": stats.best, "sigma": stats.sigma,
                                **ranking_fields(gen.training_returns()),
                                "fell": round(float(np.mean([r.fell for r in results])), 3),
                                "stalled": round(float(np.mean([r.stalled for r in results])), 3),
                                **({"obstacle_scale": gen.obstacle_scale}
                                   if ev.obstacle_scale < 1.0 else {}),
                                "abs_action": finite_or_none(gen.abs_action())})
                    + "\n")
        checkpoint(ckpt, out, evo, dict(wall=wall, episodes=episodes, steps=steps,
                                        next_eval=next_eval, scored=scored), means)


def finite_or_none(v: float) -> float | None:
    """A history field: rounded, or None (JSON null) where undefined."""
    return round(v, 4) if math.isfinite(v) else None


def ranking_fields(returns: np.ndarray) -> dict:
    """The generation's ranking signal (coordinator/selection.py), None where undefined."""
    return {k: finite_or_none(v) for k, v in ranking_signal(returns).fields().items()}


def checkpoint(ckpt: Path, out: Path, evo: Evolution, run: dict, means: list[np.ndarray]) -> None:
    """The run's state after a generation, with the length ``out`` had then (atomic)."""
    state = {"evolution": evo.state_bytes(), "run": run, "out_bytes": out.stat().st_size,
             "means": means}
    write_atomic(ckpt, pickle.dumps(state, protocol=pickle.HIGHEST_PROTOCOL))


def config_difference(saved: str, now: str) -> str | None:
    """'section.name: saved X, now Y' for the first setting that differs between two config
    lines, or None. A setting newer than the saved line was, when that was written, its
    default (the behaviour before it existed), as for the coordinator's checkpoints."""
    try:
        old, new = json.loads(saved), json.loads(now)
    except ValueError:
        return "unreadable"
    for section, cls in (("policy", PolicyConfig), ("evolution", EvolutionConfig)):
        defaults = {f.name: f.default for f in fields(cls) if f.default is not MISSING}
        old[section] = {**{k: v for k, v in defaults.items() if k in new.get(section, {})},
                        **old.get(section, {})}
    for key in sorted(set(old) | set(new)):
        a, b = old.get(key), new.get(key)
        if isinstance(a, dict) and isinstance(b, dict):
            for name in sorted(set(a) | set(b)):
                if a.get(name) != b.get(name):
                    return f"{key}.{name}: saved {a.get(name)!r}, now {b.get(name)!r}"
        elif a != b:
            return f"{key}: saved {a!r}, now {b!r}"
    return None


def resume(out: Path, ckpt: Path, config: str, n_params: int, ev) -> tuple[Evolution, dict, list]:
    """The state of the run in ``out`` at its last checkpoint; ``out`` cut back to that point.
    SystemExit with one line when there is nothing to resume or the flags differ."""
    try:
        state = pickle.loads(ckpt.read_bytes())
        with out.open("rb") as f:
            first = f.readline().decode()
    except (OSError, pickle.UnpicklingError, EOFError) as e:
        raise SystemExit(f"--resume: cannot read {ckpt} or {out}: {e}") from None
    differs = config_difference(first, config)
    if differs:
        raise SystemExit(f"--resume: the flags differ from the run's in {out} (its first line: "
                         f"{differs}); give the same ones (only the budgets may change)")
    with out.open("r+b") as f:  # the lines written after the checkpoint come again
        f.truncate(state["out_bytes"])
    return Evolution.from_state_bytes(state["evolution"], n_params, ev), state["run"], state["means"]


if __name__ == "__main__":
    main()
