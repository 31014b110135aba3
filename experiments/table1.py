"""`dualm experiment table1`: the paper's Table I, rerun -- four methods, the same budgets.

Every method trains on the same preset, model bundle and terrain distribution, for the same
number of environment episodes, and every final policy is scored the same way: `dualm evaluate`'s
full episodes on held-out terrains (``common/seeds.py``), never training returns.

* ``dualm``: DualM-Control -- CMA-ES through the service (`dualm up`: coordinator + workers), the
  policy on (s, z, h_sm, h_om);
* ``so``: "Control with S and O" -- the same, the policy on (s, z);
* ``ppo`` / ``td3``: stable-baselines3 with the paper's architecture (``sb3_baselines.py``).

A run is (method, seed). It trains in legs up to each budget of ``--budget-episodes`` (the paper's
1,500, and a "converged" one), is scored at the end of each leg, and writes
``OUT/runs/<method>-seed<k>.json`` when done -- a finished run is never redone, an unfinished
one continues from its last leg (CMA-ES runs from their exact checkpoints). Then ``OUT`` gets
``table1.json`` (every run and evaluation), ``table1.md`` (ours beside the paper's numbers) and
``table1.png`` (held-out return against training episodes, mean and band over seeds).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from dualm.common.errors import InvalidInput, MissingFile
from dualm.common.seeds import held_out_seeds
from dualm.coordinator.plot import save_plot

METHODS = ("dualm", "so", "ppo", "td3")
PAPER = {"ppo": (-4, -3), "td3": (-3, -3), "so": (35, 39), "dualm": (25, 48)}
"""Table I of the paper: average episode return after 1,500 episodes and after convergence."""
NAMES = {"ppo": "Proximal Policy Optimization (PPO)", "td3": "Twin Delayed DDPG (TD3)",
         "so": "Control with S and O", "dualm": "DualM-Control"}


@dataclass(frozen=True)
class Table1Config:
    """What one `dualm experiment table1` run does."""

    bundle: str
    """The model bundle every method uses (its preset sets the env and the networks)."""
    out: Path = Path("results/table1")
    """Where the small results go (JSON, markdown, PNG)."""
    work: Path = Path("runs/table1")
    """Where the heavy artefacts go (evolution run directories, SB3 models)."""
    budgets: tuple[int, ...] = (1500, 6000)
    """Training episodes at which each run is scored; the last is its length ("converged")."""
    seeds: tuple[int, ...] = (0, 1, 2)
    methods: tuple[str, ...] = METHODS
    workers: int = 2
    """Evolution workers / SB3 vectorised envs / evaluation processes."""
    eval_episodes: int = 64
    """Held-out episodes per score."""
    curve_episodes: int = 16
    """Held-out episodes per point of the learning curve."""
    curve_every: int = 500
    """Training episodes between learning-curve points (SB3 legs; CMA-ES: the nearest generation)."""
    device: str = "auto"
    """Torch device of the SB3 baselines."""
    slots: int | None = None
    """Slots per evolution worker (None: measured, as `dualm up` does)."""
    evolution_args: tuple[str, ...] = field(default_factory=tuple)
    """Extra `dualm coordinator` flags for the two CMA-ES methods."""
    max_episode_steps: int | None = None
    """Training episode cap for every method (None: the env's 2,000 steps)."""

    def __post_init__(self) -> None:
        bad = [m for m in self.methods if m not in METHODS]
        if bad:
            raise InvalidInput(f"unknown method {bad[0]!r}; known: {', '.join(METHODS)}")
        if not self.budgets or list(self.budgets) != sorted(set(self.budgets)) or self.budgets[0] < 1:
            raise InvalidInput("--budget-episodes must be increasing positive episode counts, e.g. 1500,6000")
        if not self.seeds:
            raise InvalidInput("--seeds must name at least one seed")


# ------------------------------------------------------------------------------ one evaluation
def score(episodes: list[dict], env_cfg) -> dict:
    from dualm.common.env import END_X
    from dualm.worker.evaluate import course_of, summarise

    seeds = held_out_seeds(len(episodes))
    courses = [course_of(env_cfg, s) for s in seeds]
    return {**summarise(episodes, courses, END_X), "returns": [e["return"] for e in episodes]}


def evolution_settings(cfg: Table1Config, preset):
    """The [evolution] settings the CMA-ES runs get: the bundle's preset's current defaults
    with ``evolution_args`` applied -- also where the SB3 runs take their stall rule from, so
    that a training episode ends by the same rule for every method."""
    from dataclasses import replace

    from dualm.common.config import with_current_evolution
    from dualm.common.options import add_flags, given
    from dualm.coordinator.command import RUN_FLAGS

    parser = argparse.ArgumentParser(add_help=False)
    add_flags(parser, RUN_FLAGS)
    args, _ = parser.parse_known_args(list(cfg.evolution_args))
    return replace(with_current_evolution(preset).evolution,
                   **given(args, RUN_FLAGS).get("evolution", {}))


def _provenance(cfg: Table1Config, bundle) -> dict:
    return {"bundle_sha256": bundle.sha256, "eval_episodes": cfg.eval_episodes,
            "preset": bundle.preset.name}


# ----------------------------------------------------------------------------- CMA-ES methods
def _evolution_run(cfg: Table1Config, method: str, seed: int) -> dict:
    """DualM-Control or S-and-O through `dualm up`, one leg per budget, scored after each."""
    from dualm.common.bundle import load_bundle
    from dualm.coordinator import up
    from dualm.coordinator.plot import held_out_curve, read_history
    from dualm.worker import evaluate

    bundle = load_bundle(cfg.bundle)
    preset = bundle.preset
    ev = evolution_settings(cfg, preset)
    per_generation = ev.popsize * ev.episodes
    run = f"{method}-seed{seed}"
    runs_dir = cfg.work / "evolution"
    every = max(1, round(cfg.curve_every / per_generation))
    record: dict[str, Any] = {"method": method, "seed": seed, "budgets": {}, "wall_s": 0.0,
                              **_provenance(cfg, bundle)}
    for budget in cfg.budgets:
        generations = math.ceil(budget / per_generation)
        resume = (runs_dir / run / "checkpoints").is_dir()
        cap = ["--max-episode-steps", str(cfg.max_episode_steps)] if cfg.max_episode_steps else []
        args = ["--policy", method, "--seed", str(seed), "--generations", str(generations), *cap,
                "--held-out-every", str(every), "--held-out-episodes", str(cfg.curve_episodes),
                *cfg.evolution_args, *(["--resume"] if resume else [])]
        t0 = time.monotonic()
        rc = up.main(up.UpConfig(workers=cfg.workers, bundle=cfg.bundle, run=run, slots=cfg.slots,
                                 # no --preset: the bundle's own, with today's [evolution]
                                 # defaults (with_current_evolution), as evolution_settings
                                 runs_dir=str(runs_dir), coordinator_args=tuple(args),
                                 monitor=False))
        record["wall_s"] += time.monotonic() - t0
        if rc == 2:  # the coordinator refused (its one-line reason is printed above)
            raise InvalidInput(f"{run}: the evolution refused to start; a run left in "
                               f"{runs_dir / run} by other settings or another bundle must be "
                               "moved away, or use another --work")
        if rc != 0:
            raise RuntimeError(f"{run}: the evolution stopped with exit code {rc}")
        bundle, policy, policies = evaluate.run_policies(runs_dir / run, ("mean",))
        episodes = evaluate.run_episodes(bundle, policy, policies[0].params,
                                         held_out_seeds(cfg.eval_episodes), cfg.workers)
        rows = read_history(runs_dir / run)
        record["budgets"][str(budget)] = {
            "episodes": rows[-1]["total_episodes"], "generations": len(rows),
            "env_steps": int(sum(r["env_steps"] for r in rows)),
            "held_out": score(episodes, preset.env)}
    rows = read_history(runs_dir / run)
    eps, wall, mean, _ = held_out_curve(rows)
    record["curve"] = {"episodes": eps, "wall_s": wall, "held_out_mean": mean}
    return record


# -------------------------------------------------------------------------------- SB3 methods
def _sb3_run(cfg: Table1Config, method: str, seed: int) -> dict:
    """PPO or TD3 in legs of ``curve_every`` episodes: a curve point after each, a full score at
    each budget; the model is saved after every leg."""
    from dualm.common.bundle import load_bundle
    from dualm.experiments import sb3_baselines as sb

    bundle = load_bundle(cfg.bundle)
    preset = bundle.preset
    base = sb.BaselineConfig(method, preset, seed=seed, n_envs=cfg.workers, device=cfg.device,
                             max_episode_steps=cfg.max_episode_steps,
                             early_stop_steps=evolution_settings(cfg, preset).early_stop_steps)
    work = cfg.work / "sb3" / f"{method}-seed{seed}"
    work.mkdir(parents=True, exist_ok=True)
    state_path = work / "state.json"
    state: dict[str, Any] = json.loads(state_path.read_text()) if state_path.is_file() else {
        "episodes": 0, "env_steps": 0, "wall_s": 0.0, "curve": [], "budgets": {}}
    model = _sb3_resume(work, state, method, cfg.device) if state["episodes"] else None
    marks = sorted({*range(cfg.curve_every, cfg.budgets[-1] + 1, cfg.curve_every), *cfg.budgets})
    with tqdm(total=cfg.budgets[-1], initial=state["episodes"], unit="ep",
              desc=f"{method} seed {seed}", disable=not sys.stderr.isatty()) as bar:
        for mark in (m for m in marks if m > state["episodes"]):
            model = _sb3_leg(cfg, base, work, state, mark, model, bar)
    curve = state["curve"]
    return {"method": method, "seed": seed, "budgets": state["budgets"], "wall_s": state["wall_s"],
            **_provenance(cfg, bundle),
            "training": {"n_envs": base.n_envs, "early_stop_steps": base.early_stop_steps,
                         "max_episode_steps": base.max_episode_steps},
            "curve": {"episodes": [c["episodes"] for c in curve],
                      "wall_s": [c["wall_s"] for c in curve],
                      "held_out_mean": [c["held_out_mean"] for c in curve]}}


def _sb3_resume(work: Path, state: dict, method: str, device: str):
    """The model (and an off-policy method's replay buffer) of the last recorded leg."""
    from dualm.common.errors import MissingFile
    from dualm.experiments import sb3_baselines as sb

    # states written before legs named their model have one model.zip, the last leg's
    model = sb.load(work / state.get("model", "model.zip"), method, device)
    if hasattr(model, "load_replay_buffer"):
        replay = state.get("replay")
        if replay is None or not (work / replay).is_file():
            raise MissingFile(f"{work}: the replay buffer of the leg at {state['episodes']} "
                              "episodes is missing; delete the directory to start this run over")
        model.load_replay_buffer(work / replay)
    return model


def _sb3_save_leg(work: Path, state: dict, model) -> None:
    """Commit a leg: its model and (off-policy) replay buffer under names of their own, then
    ``state.json`` naming them (one atomic rename), then the previous leg's buffer goes. A
    crash at any point leaves a state whose files exist and agree with its episode count."""
    from dualm.common.atomic import write_atomic

    n = state["episodes"]
    old_replay = state.get("replay")
    model.save(work / f"model-{n}.zip")
    state["model"] = f"model-{n}.zip"
    if hasattr(model, "save_replay_buffer"):
        tmp = work / f"replay-{n}.pkl.tmp"
        model.save_replay_buffer(tmp)
        tmp.replace(work / f"replay-{n}.pkl")
        state["replay"] = f"replay-{n}.pkl"
    write_atomic(work / "state.json", json.dumps(state).encode())
    if old_replay and old_replay != state.get("replay"):
        (work / old_replay).unlink(missing_ok=True)


def _sb3_leg(cfg: Table1Config, base, work: Path, state: dict, mark: int, model, bar):
    """Train to ``mark`` episodes, save, score (the full score at a budget), record the leg."""
    from dualm.experiments import sb3_baselines as sb

    preset, method, seed = base.preset, base.method, base.seed
    t0 = time.monotonic()
    model, done = sb.train(base, mark - state["episodes"], model,
                           on_episode=lambda _n, _steps: bar.update())
    state["wall_s"] += time.monotonic() - t0
    state["episodes"] += done
    state["env_steps"] = int(model.num_timesteps)
    n = cfg.eval_episodes if mark in cfg.budgets else cfg.curve_episodes
    held = score(sb.held_out_episodes(model, preset.env, held_out_seeds(n)), preset.env)
    state["curve"].append({"episodes": state["episodes"], "wall_s": state["wall_s"],
                           "held_out_mean": held["mean"]})
    if mark in cfg.budgets:
        state["budgets"][str(mark)] = {"episodes": state["episodes"],
                                       "env_steps": state["env_steps"], "held_out": held}
    _sb3_save_leg(work, state, model)  # the leg survives a crash
    bar.write(f"[table1] {method} seed {seed}: {state['episodes']} episodes, "
              f"{state['env_steps']:,} env-steps, {state['wall_s']:.0f} s; held-out "
              f"{held['mean']:.2f} on {n} terrains")
    sys.stdout.flush()
    return model


# ------------------------------------------------------------------------------------- output
def table_markdown(runs: list[dict], budgets: tuple[int, ...]) -> str:
    """Mean ± std over seeds of the held-out return at the first and the last budget."""
    first, last = str(budgets[0]), str(budgets[-1])
    lines = [f"| Algorithm | paper: 1500 episodes | paper: after convergence | ours: {first} episodes "
             f"| ours: {last} episodes | seeds | falls at {last} |",
             "|---|---|---|---|---|---|---|"]
    for method in METHODS:
        mine = [r for r in runs if r["method"] == method]
        p1, p2 = PAPER[method]
        if not mine:  # the paper's figures stay visible beside the gap
            lines.append(f"| {NAMES[method]} | {p1} | {p2} | not run | not run | 0 | - |")
            continue
        cells = []
        for b in (first, last):
            vals = [r["budgets"][b]["held_out"]["mean"] for r in mine if b in r["budgets"]]
            cell = f"{np.mean(vals):.1f} ± {np.std(vals):.1f}" if len(vals) > 1 else \
                f"{vals[0]:.1f}" if vals else "-"
            if vals and len(vals) < len(mine):  # a budget not every seed has reached yet
                cell += f" ({len(vals)} of {len(mine)} seeds)"
            cells.append(cell)
        falls = [r["budgets"][last]["held_out"]["fell"] for r in mine if last in r["budgets"]]
        fall = f"{100 * np.mean(falls):.0f}%" if falls else "-"
        lines.append(f"| {NAMES[method]} | {p1} | {p2} | {cells[0]} | {cells[1]} | {len(mine)} | {fall} |")
    return "\n".join(lines) + "\n"


def plot(runs: list[dict], path: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(8, 4.5))
    for method in METHODS:
        curves = [r["curve"] for r in runs if r["method"] == method and r["curve"]["episodes"]]
        if not curves:
            continue
        grid = np.unique(np.concatenate([c["episodes"] for c in curves]))
        # a seed counts only up to where its run has got (no flat extrapolation past its end)
        ys = np.array([np.where(grid <= c["episodes"][-1],
                                np.interp(grid, c["episodes"], c["held_out_mean"]), np.nan)
                       for c in curves])
        mean, lo, hi = np.nanmean(ys, 0), np.nanmin(ys, 0), np.nanmax(ys, 0)
        every = np.isfinite(ys).all(0)
        last_full = int(np.flatnonzero(every)[-1])
        line, = ax.plot(grid[:last_full + 1], mean[:last_full + 1],
                        label=f"{NAMES[method]} ({len(curves)} seeds)")
        if last_full + 1 < len(grid):  # where only some seeds have got to: dashed
            ax.plot(grid[last_full:], mean[last_full:], ls="--", color=line.get_color(),
                    label=f"{NAMES[method]}, fewer seeds")
        ax.fill_between(grid, lo, hi, alpha=0.15, color=line.get_color())
    ax.set_xlabel("training episodes")
    ax.set_ylabel("held-out return (mean over seeds; band: min-max)")
    ax.set_title("Table I rerun: held-out return against training episodes")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    save_plot(fig, path)
    plt.close(fig)
    return path


def recorded_runs(out: Path) -> list[dict]:
    """Every run record under ``OUT/runs`` (whatever invocation trained it), in table order."""
    runs = []
    for path in sorted((out / "runs").glob("*.json")):
        try:
            record = json.loads(path.read_text())
            _ = record["method"], record["seed"], record["budgets"]
        except (ValueError, KeyError, TypeError):
            raise InvalidInput(f"{path} is not a Table I run record; move it away") from None
        if record["method"] in METHODS:
            runs.append(record)
    return sorted(runs, key=lambda r: (METHODS.index(r["method"]), r["seed"]))


def table_budgets(runs: list[dict]) -> tuple[int, ...]:
    """The budgets any run was scored at, in order (the table shows the first and the last)."""
    return tuple(sorted({int(b) for r in runs for b in r["budgets"]}))


def main(cfg: Table1Config, train: bool = True) -> list[dict]:
    """Train the missing (method, seed) runs (unless ``train`` is False), then write the table
    from every run recorded under ``OUT/runs``: runs trained by earlier invocations (other
    ``--methods`` or ``--seeds``) stay in it."""
    from dualm.common.atomic import write_atomic

    (cfg.out / "runs").mkdir(parents=True, exist_ok=True)
    for method in cfg.methods if train else ():
        for seed in cfg.seeds:
            path = cfg.out / "runs" / f"{method}-seed{seed}.json"
            if path.is_file():
                done = json.loads(path.read_text())
                if all(str(b) in done["budgets"] for b in cfg.budgets):
                    print(f"[table1] {method} seed {seed}: done already ({path})")
                    continue
            print(f"[table1] {method} seed {seed}: training to {cfg.budgets[-1]} episodes", flush=True)
            record = (_evolution_run if method in ("dualm", "so") else _sb3_run)(cfg, method, seed)
            write_atomic(path, json.dumps(record, indent=1).encode())
            last = record["budgets"][str(cfg.budgets[-1])]["held_out"]
            print(f"[table1] {method} seed {seed}: held-out {last['mean']:.2f} ± {last['ci95']:.2f} "
                  f"after {cfg.budgets[-1]} episodes ({record['wall_s']:.0f} s)", flush=True)
    runs = recorded_runs(cfg.out)
    if not runs:
        raise MissingFile(f"no Table I runs recorded in {cfg.out / 'runs'}")
    shas = sorted({r["bundle_sha256"] for r in runs if "bundle_sha256" in r})
    if len(shas) > 1:
        raise InvalidInput(f"the runs in {cfg.out / 'runs'} used {len(shas)} different bundles "
                           f"({', '.join(s[:12] for s in shas)}): one table needs one bundle")
    budgets = table_budgets(runs)
    bundle = cfg.bundle
    if not train and (cfg.out / "table1.json").is_file():  # --table-only: the runs' bundle
        bundle = json.loads((cfg.out / "table1.json").read_text()).get("bundle", bundle)
    summary = {"bundle": bundle, "bundle_sha256": shas[0] if shas else None,
               "budgets": list(budgets),
               "seeds": sorted({r["seed"] for r in runs}), "eval_episodes": cfg.eval_episodes,
               "paper": PAPER, "runs": runs}
    write_atomic(cfg.out / "table1.json", json.dumps(summary, indent=1).encode())
    table = table_markdown(runs, budgets)
    write_atomic(cfg.out / "table1.md", table.encode())
    plot(runs, cfg.out / "table1.png")
    print(table)
    return runs


def _ints(text: str, name: str) -> tuple[int, ...]:
    try:
        return tuple(int(v) for v in text.split(",") if v.strip())
    except ValueError:
        raise InvalidInput(f"{name} must be comma-separated integers, got {text!r}") from None


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("name", choices=("table1",), help="which experiment of the paper")
    p.add_argument("--bundle", default="runs/pretrain-fast/bundle.pt", help="model bundle")
    p.add_argument("--out", type=Path, default=Path("results/table1"))
    p.add_argument("--work", type=Path, default=Path("runs/table1"))
    p.add_argument("--budget-episodes", default="1500,6000",
                   help="training episodes at which runs are scored, the last being their length")
    p.add_argument("--seeds", default="0,1,2")
    p.add_argument("--methods", default=",".join(METHODS))
    p.add_argument("--workers", type=int, default=os.cpu_count() or 1)
    p.add_argument("--eval-episodes", type=int, default=64)
    p.add_argument("--curve-episodes", type=int, default=16)
    p.add_argument("--curve-every", type=int, default=500)
    p.add_argument("--device", default="auto", help="SB3 device: auto (CUDA when present), cpu, cuda")
    p.add_argument("--table-only", action="store_true",
                   help="train nothing: rewrite the table, JSON and plot from the recorded runs")


def run(args: argparse.Namespace) -> int:
    if not args.table_only and not Path(args.bundle).is_file():
        raise MissingFile(f"bundle not found: {args.bundle} (run `dualm pipeline` first)")
    cfg = Table1Config(bundle=args.bundle, out=args.out, work=args.work,
                       budgets=_ints(args.budget_episodes, "--budget-episodes"),
                       seeds=_ints(args.seeds, "--seeds"),
                       methods=tuple(m.strip() for m in args.methods.split(",") if m.strip()),
                       workers=args.workers, eval_episodes=args.eval_episodes,
                       curve_episodes=args.curve_episodes, curve_every=args.curve_every,
                       device=args.device)
    main(cfg, train=not args.table_only)
    return 0
