"""`dualm evaluate`: how well a policy walks, on held-out terrains (never on training returns).

The candidates' training returns are selection-biased (the best of a generation won on the two
terrains it was picked on) and early-stopped, so learning is judged here instead: full episodes
(the env's 2,000-step limit, no early stop, start pad) on terrain seeds from the held-out stream,
which evolution never draws from (``common/seeds.py``), or on the seeds of ``--seed-file``.

``dualm evaluate RUN_DIR`` scores the run's current CMA mean and its best-so-far candidate;
``--params FILE.npy --bundle B`` scores a bare parameter vector. Episodes are batched through the
rollout engine and spread over ``--workers`` processes; a return depends only on (bundle,
parameters, seed), so the numbers do not depend on the worker count.

Reported per policy: mean return with a 95% confidence interval, median and quartiles, the share
of episodes that fell and that reached the end of the course, the mean distance walked, per
obstacle kind the pass rate (of the obstacles the walker reached, the share it got past), and the
walker's pace: world units per 100 steps while it still made progress, with the share of episodes
that ran out of time (no fall, not at the end) and the steps the course would take at that pace.
"""

from __future__ import annotations

import argparse
import json
import math
import multiprocessing as mp
import os
import sys
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from dualm.common.config import PolicyConfig
from dualm.common.errors import InvalidInput, MissingFile
from dualm.common.numerics import numerics_class
from dualm.common.options import POLICY_FLAGS, add_flags
from dualm.common.run_dir import RunDir, load_params
from dualm.common.seeds import held_out_seeds
from dualm.common.spaces import N_ACTION

EVAL_EPISODES = 64
REACH_MARGIN = 0.5
"""An obstacle counts as reached once the hull came within this many world units of its start."""
PASS_MARGIN = 0.5
"""... and as passed once the hull got this far beyond its end (onto the grass after it)."""
OBSTACLE_KINDS = ("stairs_up", "stairs_down", "pit", "stump")


@dataclass(frozen=True)
class PolicyToScore:
    """One parameter vector and what it is called in the report."""

    name: str
    params: np.ndarray = field(repr=False)
    generation: int | None = None
    """Generation the vector comes from, where known."""


@dataclass(frozen=True)
class EvaluateConfig:
    """What one `dualm evaluate` run scores, on which terrains, how."""

    bundle: str
    """Model bundle the policies run with."""
    policy: PolicyConfig
    """The policy network (kind, hidden width, input standardisation)."""
    policies: tuple[PolicyToScore, ...]
    """The parameter vectors to score."""
    seeds: tuple[int, ...]
    """Terrain seeds (the held-out stream unless ``--seed-file``)."""
    workers: int = 1
    """Processes the episodes are spread over."""
    slots: int = 16
    """Episodes in lockstep per process."""
    baselines: bool = False
    """Also score the random policy (uniform actions) and the zero policy (CMA-ES's x0, which
    applies no torque: the walker folds up and falls; with ``action_space = "pd"`` it holds the
    PD loop's mid pose and stands). Standing still would score exactly 0."""
    sb3: tuple[tuple[str, str], ...] = ()
    """stable-baselines3 models to score too: (algorithm ``ppo``/``td3``, path to the .zip)."""


# ------------------------------------------------------------------------------------ episodes
def _run_share(args: tuple[str, PolicyConfig, np.ndarray, list[int], int]) -> list[dict]:
    """One process's share of the episodes: [(return, steps, fell, start_x, max_x,
    moving_steps, effort)] as dicts."""
    from dualm.common.bundle import load_bundle
    from dualm.worker.engine import EpisodeTask, RolloutEngine

    bundle_path, policy, params, seeds, slots = args
    bundle = load_bundle(bundle_path)
    engine = RolloutEngine(bundle, policy, slots=min(slots, max(len(seeds), 1)))
    tasks = [EpisodeTask(i, params, s, full=True) for i, s in enumerate(seeds)]
    return episode_records(engine.run(tasks))


def episode_records(results) -> list[dict]:
    """The engine's results as episode records (what :func:`summarise` reads)."""
    return [{"return": r.episode_return, "steps": r.steps, "fell": r.fell, "start_x": r.start_x,
             "max_x": r.max_x, "moving_steps": r.moving_steps, "effort": r.effort}
            for r in results]


def run_episodes(bundle: str, policy: PolicyConfig, params: np.ndarray, seeds: Sequence[int],
                 workers: int = 1, slots: int = 16) -> list[dict]:
    """Full held-out episodes of one policy, in seed order, spread over ``workers`` processes."""
    seeds = [int(s) for s in seeds]
    shares = [seeds[i::workers] for i in range(workers)] if workers > 1 else [seeds]
    jobs = [(bundle, policy, params, share, slots) for share in shares if share]
    if len(jobs) == 1:
        parts = [_run_share(jobs[0])]
    else:
        with mp.get_context("spawn").Pool(len(jobs)) as pool:
            parts = pool.map(_run_share, jobs)
    out: list[dict] = [{}] * len(seeds)
    for w, part in enumerate(parts):
        for j, row in enumerate(part):
            out[w + j * len(jobs) if len(jobs) > 1 else j] = row
    return out


def random_action_episodes(env_cfg, seeds: Sequence[int]) -> list[dict]:
    """The random-policy baseline: uniform actions in [-1, 1], seeded by the episode seed."""

    def uniform(seed: int) -> Callable[[dict], np.ndarray]:
        rng = np.random.default_rng(seed)
        return lambda _obs: rng.uniform(-1, 1, 4).astype(np.float32)

    return baseline_episodes(env_cfg, seeds, uniform)


def gait_episodes(env_cfg, seeds: Sequence[int]) -> list[dict]:
    """The hand-written baseline: gymnasium's blind walking state machine (``common/gait.py``),
    a fresh controller per episode -- what ``--base-gait heuristic`` adds the policy to."""
    from dualm.common.gait import HeuristicGait

    def walk(_seed: int) -> Callable[[dict], np.ndarray]:
        gait = HeuristicGait()
        return lambda obs: gait.act(obs["state"])

    return baseline_episodes(env_cfg, seeds, walk)


def baseline_episodes(env_cfg, seeds: Sequence[int],
                      controller: Callable[[int], Callable[[dict], Any]]) -> list[dict]:
    """Full episodes outside the engine on one env, ``controller(seed)`` giving each episode a
    fresh observation -> action map."""
    from dualm.common.env import make_env

    env = make_env(env_cfg)
    out = [play_episode(env, seed, controller(int(seed))) for seed in seeds]
    env.close()
    return out


def play_episode(env, seed: int, act: Callable[[dict], Any]) -> dict:
    """One full episode on ``env`` outside the engine, ``act`` mapping each observation to the
    next action, as an episode record of :func:`run_episodes` (the baselines' loop)."""
    from dualm.common.env import motor_effort
    from dualm.worker.engine import PROGRESS_EPS

    obs, _ = env.reset(seed=int(seed))
    x0 = best_x = max_x = env.hull_x
    total, steps, moving, effort, done, info = 0.0, 0, 0, 0.0, False, {"fell": False}
    while not done:
        action = act(obs)
        obs, reward, terminated, truncated, info = env.step(action)
        total, steps, max_x = total + reward, steps + 1, max(max_x, env.hull_x)
        effort += float(motor_effort(np.asarray(action)))
        if env.hull_x > best_x + PROGRESS_EPS:  # the engine's progress rule
            best_x, moving = env.hull_x, steps
        done = terminated or truncated
    return {"return": total, "steps": steps, "fell": bool(info["fell"]), "start_x": x0,
            "max_x": max_x, "moving_steps": moving, "effort": effort}


def course_of(env_cfg, seed: int):
    """The obstacles of the course a seed gives (kind, start, end), without running it."""
    from dualm.common.env import make_env

    env = make_env(env_cfg)
    env.reset(seed=int(seed))
    course = env.obstacles
    env.close()
    return course


# ------------------------------------------------------------------------------------- report
def summarise(episodes: list[dict], courses: list[list], end_x: float) -> dict[str, Any]:
    """The report's numbers for one policy from its episodes and their courses (same order)."""
    r = np.array([e["return"] for e in episodes], np.float64)
    n = len(r)
    distance = np.array([e["max_x"] - e["start_x"] for e in episodes])
    fell = np.array([e["fell"] for e in episodes], bool)
    reached_end = np.array([e["max_x"] >= end_x and not e["fell"] for e in episodes], bool)
    steps = np.array([e["steps"] for e in episodes], np.float64)
    # Steps up to the last forward progress; loops that do not track it count every step.
    moving = np.array([e.get("moving_steps", e["steps"]) for e in episodes], np.float64)
    walked_pace, starts = pace(distance, moving), [e["start_x"] for e in episodes]
    ci = 1.96 * r.std(ddof=1) / math.sqrt(n) if n > 1 else math.nan
    q25, median, q75 = np.percentile(r, [25, 50, 75])
    obstacles = {}
    for kind in OBSTACLE_KINDS:
        reached = passed = 0
        for e, course in zip(episodes, courses, strict=True):
            for o in course:
                if o.kind != kind or o.start >= end_x:
                    continue
                if e["max_x"] >= o.start - REACH_MARGIN:
                    reached += 1
                    passed += int(e["max_x"] >= o.end + PASS_MARGIN)
        if reached or any(o.kind == kind for c in courses for o in c):
            obstacles[kind] = {"reached": reached, "passed": passed,
                               "pass_rate": passed / reached if reached else None}
    return {
        "episodes": n, "mean": float(r.mean()), "ci95": float(ci), "std": float(r.std()),
        "median": float(median), "q25": float(q25), "q75": float(q75),
        "min": float(r.min()), "max": float(r.max()),
        "fell": float(fell.mean()), "reached_end": float(reached_end.mean()),
        "mean_distance": float(distance.mean()), "mean_steps": float(steps.mean()),
        "timed_out": float((~fell & ~reached_end).mean()),
        "pace": walked_pace,
        "course_steps": 100.0 * (end_x - float(np.mean(starts))) / walked_pace if walked_pace else None,
        "stood_steps": float(steps.mean() - moving.mean()),
        "mean_abs_action": mean_abs_action(episodes),
        "obstacles": obstacles,
    }


def mean_abs_action(episodes: list[dict]) -> float | None:
    """Mean of min(|a|, 1) over the episodes' steps and joints: 1 is full torque at every step
    (a bang-bang gait); None where an episode record does not carry its motor effort."""
    if any("effort" not in e for e in episodes):
        return None
    steps = sum(e["steps"] for e in episodes)
    return sum(e["effort"] for e in episodes) / (N_ACTION * steps) if steps else None


def pace(distance: np.ndarray, moving_steps: np.ndarray) -> float:
    """World units per 100 steps over the episodes' moving steps, pooled (long episodes weigh
    more). The 84-unit course fits the 2,000-step limit only at a pace of 4.2 or more: a slower
    gait cannot walk the whole course however few obstacles stop it."""
    steps = float(moving_steps.sum())
    return 100.0 * float(distance.sum()) / steps if steps else 0.0


def format_report(name: str, s: dict) -> str:
    lines = [
        f"{name}: held-out return {s['mean']:.2f} ± {s['ci95']:.2f} (95% CI, {s['episodes']} episodes)",
        f"  median {s['median']:.2f}  quartiles [{s['q25']:.2f}, {s['q75']:.2f}]  range "
        f"[{s['min']:.2f}, {s['max']:.2f}]",
        f"  fell {100 * s['fell']:.0f}%  reached the end {100 * s['reached_end']:.0f}%  mean distance "
        f"{s['mean_distance']:.2f}  mean steps {s['mean_steps']:.0f}",
    ]
    if "pace" in s:  # reports written before the pace was measured lack it
        course = f"{s['course_steps']:,.0f}" if s["course_steps"] else "-"
        lines.append(f"  pace {s['pace']:.2f} units/100 steps (the course in {course} steps at it)  "
                     f"ran out of time {100 * s['timed_out']:.0f}%  stood {s['stood_steps']:.0f} "
                     "steps after the last progress on average")
    if s.get("mean_abs_action") is not None:  # ... and before the motor effort was
        lines.append(f"  mean |action| {s['mean_abs_action']:.3f} (1: full torque on every joint "
                     "at every step)")
    parts = [f"{k} {v['passed']}/{v['reached']}" + (f" ({100 * v['pass_rate']:.0f}%)" if v["reached"] else "")
             for k, v in s["obstacles"].items()]
    if parts:
        lines.append("  obstacles passed/reached: " + ", ".join(parts))
    return "\n".join(lines)


def main(cfg: EvaluateConfig) -> dict[str, Any]:
    """Score every policy of ``cfg``; returns the report (what ``--json`` prints)."""
    from dualm.common.bundle import load_bundle
    from dualm.common.env import END_X

    preset = load_bundle(cfg.bundle).preset
    courses = [course_of(preset.env, s) for s in cfg.seeds]
    report: dict[str, Any] = {
        "bundle": cfg.bundle, "policy": asdict(cfg.policy), "seeds": list(cfg.seeds),
        "seed_stream": "held-out" if cfg.seeds == tuple(held_out_seeds(len(cfg.seeds))) else "file",
        "numerics": numerics_class(preset.vae.runtime), "encoder_runtime": preset.vae.runtime,
        "policies": {},
    }
    scored = list(cfg.policies)
    if cfg.baselines and scored:
        scored.append(PolicyToScore("zero policy", np.zeros_like(scored[0].params)))
    for p in scored:
        episodes = run_episodes(cfg.bundle, cfg.policy, p.params, cfg.seeds, cfg.workers, cfg.slots)
        report["policies"][p.name] = _entry(p.generation, episodes, courses, END_X)
    for algo, path in cfg.sb3:
        from dualm.experiments import sb3_baselines

        model = sb3_baselines.load(path, algo)
        episodes = sb3_baselines.held_out_episodes(model, preset.env, cfg.seeds)
        report["policies"][f"{algo}:{Path(path).stem}"] = _entry(None, episodes, courses, END_X)
    if cfg.baselines:
        episodes = random_action_episodes(preset.env, cfg.seeds)
        report["policies"]["random actions"] = _entry(None, episodes, courses, END_X)
        episodes = gait_episodes(preset.env, cfg.seeds)
        report["policies"]["hand-written gait"] = _entry(None, episodes, courses, END_X)
    return report


def _entry(generation, episodes, courses, end_x) -> dict:
    return {"generation": generation, **summarise(episodes, courses, end_x),
            "returns": [e["return"] for e in episodes]}


# ------------------------------------------------------------------------------------- inputs
def read_seed_file(path: str | Path) -> tuple[int, ...]:
    """One integer a line (blank lines and # comments ignored)."""
    p = Path(path)
    if not p.is_file():
        raise MissingFile(f"seed file not found: {p}")
    seeds = []
    for i, line in enumerate(p.read_text().splitlines(), 1):
        text = line.split("#", 1)[0].strip()
        if not text:
            continue
        try:
            seed = int(text)
        except ValueError:
            raise InvalidInput(f"{p} line {i}: not an integer seed: {text!r}") from None
        if not 0 <= seed < 2**31:
            raise InvalidInput(f"{p} line {i}: seed {seed} is outside [0, 2^31)")
        seeds.append(seed)
    if not seeds:
        raise InvalidInput(f"{p} holds no seeds")
    return tuple(seeds)


def run_policies(run_dir: Path, which: Sequence[str]) -> tuple[str, PolicyConfig, list[PolicyToScore]]:
    """(bundle path, policy config, vectors) of a run directory: those of ``which`` it has."""
    files = RunDir(run_dir)
    meta = files.settings()
    if meta is None:
        raise MissingFile(f"{run_dir} is not a run directory (no run.json)")
    try:
        policy = PolicyConfig(**meta["policy"])
        bundle = str(meta["bundle"])
    except (KeyError, TypeError) as exc:
        raise InvalidInput(f"{run_dir / 'run.json'} is not a readable run description ({exc})") from None
    found = []
    for name in which:
        kept = files.policy(name)
        if kept is not None:
            params, side = kept
            found.append(PolicyToScore(name, params, side.get("generation")))
    if not found:
        raise MissingFile(f"{run_dir} has no {' or '.join(f'{w}_params.npy' for w in which)} yet")
    return bundle, policy, found


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("run_dir", nargs="?", help="run directory (scores its CMA mean and best)")
    p.add_argument("--params", help="a bare policy parameter vector (.npy) instead of a run")
    p.add_argument("--sb3", metavar="ALGO:MODEL.zip", action="append", default=[],
                   help="a stable-baselines3 baseline to score, e.g. ppo:runs/table1/ppo.zip "
                   "(repeatable; needs --bundle for the env)")
    p.add_argument("--bundle", help="model bundle (required with --params; overrides the run's)")
    add_flags(p, POLICY_FLAGS)  # --policy, --policy-hidden, ...: of --params (a run has its own)
    p.add_argument("--which", choices=("validated", "mean", "best", "all"), default="all",
                   help="which of the run's vectors to score: the CMA mean that scored best on the "
                   "validation terrains, the final CMA mean, the best candidate (default: all)")
    p.add_argument("--episodes", type=int, default=EVAL_EPISODES,
                   help=f"held-out episodes per policy (default {EVAL_EPISODES})")
    p.add_argument("--seed-file", help="terrain seeds to use instead (one integer a line)")
    p.add_argument("--workers", type=int, default=os.cpu_count() or 1,
                   help="processes (default: one per core)")
    p.add_argument("--json", nargs="?", const="-", metavar="FILE",
                   help="write the report as JSON (to FILE, or stdout)")
    p.add_argument("--video", metavar="OUT.mp4|OUT.gif",
                   help="also record the first policy's first held-out episodes")
    p.add_argument("--video-episodes", type=int, default=2)
    p.add_argument("--baselines", action="store_true",
                   help="also score the random policy, the zero policy (x0) and gymnasium's "
                   "blind hand-written gait on the same seeds")


def config_from_args(args: argparse.Namespace) -> EvaluateConfig:
    from dualm.common.bundle import load_bundle

    if args.episodes < 1 or args.workers < 1:
        raise InvalidInput("--episodes and --workers must be at least 1")
    sb3 = tuple(_sb3_spec(spec) for spec in args.sb3)
    if sb3 and not (args.params or args.run_dir):
        if not args.bundle:
            raise InvalidInput("--sb3 needs --bundle (the env and the terrains come from it)")
        bundle, policy, policies = args.bundle, load_bundle(args.bundle).preset.policy, []
    elif args.params:
        if args.run_dir or not args.bundle:
            raise InvalidInput("--params needs --bundle and no RUN_DIR")
        bundle = args.bundle
        policy = load_bundle(bundle).preset.policy
        policy = replace(policy, **{field: v for _, field, v in _policy_flags(args)})
        policies = [PolicyToScore(Path(args.params).stem, load_params(args.params))]
    elif args.run_dir:
        given = _policy_flags(args)
        if given:
            raise InvalidInput(f"{given[0][0]} applies to --params only: a run's policy comes "
                               "from its run.json")
        which = ("validated", "mean", "best") if args.which == "all" else (args.which,)
        bundle, policy, policies = run_policies(Path(args.run_dir), which)
        bundle = args.bundle or bundle
    else:
        raise InvalidInput("give a RUN_DIR, or --params FILE.npy --bundle B")
    if not Path(bundle).is_file():
        raise MissingFile(f"bundle not found: {bundle}")
    _check_lengths(policies, policy, bundle)
    seeds = read_seed_file(args.seed_file) if args.seed_file else tuple(held_out_seeds(args.episodes))
    return EvaluateConfig(bundle=bundle, policy=policy, policies=tuple(policies), seeds=seeds,
                          workers=min(args.workers, len(seeds)), baselines=args.baselines, sb3=sb3)


def _policy_flags(args: argparse.Namespace) -> list[tuple[str, str, Any]]:
    """(flag, PolicyConfig field, value) of each policy flag given for ``--params``."""
    return [(f.flag, f.name, getattr(args, f.dest)) for f in POLICY_FLAGS
            if getattr(args, f.dest) is not None]


def _check_lengths(policies, policy: PolicyConfig, bundle: str) -> None:
    from dualm.common.bundle import load_bundle
    from dualm.common.policy import policy_shape

    n = policy_shape(policy, load_bundle(bundle).preset).n_params
    for p in policies:
        if len(p.params) != n:
            raise InvalidInput(f"{p.name}: {len(p.params)} parameters, but the {policy.kind} policy "
                               f"of this bundle has {n} (another bundle, --policy, --policy-hidden, "
                               "--policy-skip, --base-gait gated, --lidar, --clock-period or "
                               "--policy-symmetric?)")


def _sb3_spec(spec: str) -> tuple[str, str]:
    algo, sep, path = spec.partition(":")
    if not sep or algo not in ("ppo", "td3"):
        raise InvalidInput(f"--sb3 takes ALGO:MODEL.zip with ALGO ppo or td3, got {spec!r}")
    return algo, path


def run(args: argparse.Namespace) -> int:
    cfg = config_from_args(args)
    report = main(cfg)
    for name, s in report["policies"].items():
        gen = f" (generation {s['generation']})" if s.get("generation") is not None else ""
        print(format_report(name + gen, s), file=sys.stderr if args.json == "-" else sys.stdout)
    if args.json:
        text = json.dumps(report, indent=2)
        if args.json == "-":
            print(text)
        else:
            from dualm.common.atomic import write_atomic

            write_atomic(args.json, (text + "\n").encode())
    if args.video and cfg.policies:
        from dualm.worker.video import record

        first = cfg.policies[0]
        path = record(cfg.bundle, cfg.policy, first.params, cfg.seeds[: args.video_episodes],
                      args.video, title=first.name)
        print(f"video: {path}")
    return 0
