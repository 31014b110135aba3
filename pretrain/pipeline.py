"""`dualm pipeline`: the whole of Algorithm 1 in one go -- collect, train-vae, train-models,
figures (steps 1-3), then evolve the policy with CMA-ES over the Zenoh service (step 4).

The preset sets the budget (``fast``, the default, is sized to finish pretraining in about ten
minutes on two cores); flags override the few numbers a smoke run needs. Data go to
``data/<preset>`` (kept and resumed by later runs), everything else to ``runs/pretrain-<preset>/``:
``vae.pt`` (VAE-stage bundle), ``bundle.pt`` (the complete model bundle), ``figures/`` and
``pipeline.json`` (timings). The evolution stage runs ``dualm up`` (coordinator + one worker per
core on loopback) for ``--evolve-seconds`` into ``runs/evolve-<preset>-<bundle sha[:8]>/``; if
that run directory exists already (same bundle), it is resumed instead of refused.
"""

from __future__ import annotations

import argparse
import os
import time
from dataclasses import dataclass
from pathlib import Path

from dualm.common.cli import add_config_arguments
from dualm.common.config import Preset, resolve
from dualm.common.device import add_device_argument, resolve_device
from dualm.common.errors import InvalidInput
from dualm.pretrain import collect, figures, override, train_models, train_vae
from dualm.pretrain.shards import write_json


@dataclass(frozen=True)
class PipelineJob:
    """What one `dualm pipeline` run does."""

    preset: Preset
    """Everything: env, network sizes, collect and training budgets."""
    data: Path
    """Data folder (collected into, or resumed)."""
    run_dir: Path
    """Folder for the bundles, figures and ``pipeline.json``."""
    workers: int = 2
    """Collector processes."""
    progress: bool = True
    """Show tqdm progress bars on stderr."""
    evolve_seconds: float = 0.0
    """Wall-clock budget of the evolution stage (0 skips it)."""
    evolve_workers: int = 2
    """Worker processes of the evolution stage (one per core)."""
    held_out_episodes: int = 64
    """Held-out episodes the final CMA mean is scored on after the evolution stage."""
    device: str = "cpu"
    """Torch device of the VAE and LSTM training (rollouts always run on the CPU)."""
    config: Path | None = None
    """The ``--config`` file ``preset`` came from, if any: the evolution stage reads it too."""

    @property
    def vae_path(self) -> Path:
        return self.run_dir / "vae.pt"

    @property
    def bundle_path(self) -> Path:
        return self.run_dir / "bundle.pt"


def main(job: PipelineJob) -> dict:
    """Run the four stages; returns (and writes to ``pipeline.json``) paths, numbers and timings."""
    seconds: dict[str, float] = {}
    start = last = time.perf_counter()

    def lap(stage: str) -> None:
        nonlocal last
        now = time.perf_counter()
        seconds[stage], last = round(now - last, 1), now
        print(f"[pipeline] {stage} done in {seconds[stage]:.0f} s")

    job.run_dir.mkdir(parents=True, exist_ok=True)
    coverage = collect.main(collect.CollectJob(job.preset, job.data, job.workers, job.progress))
    print(f"[pipeline] data: {collect.format_coverage(coverage)}")
    lap("collect")
    vae = train_vae.main(train_vae.TrainVAEJob(job.preset, job.data, job.vae_path, job.progress,
                                               job.device))
    lap("train-vae")
    provenance = train_models.main(
        train_models.TrainModelsJob(job.preset, job.data, job.vae_path, job.bundle_path, job.progress,
                                    job.device)
    )
    lap("train-models")
    paths = figures.main(figures.FiguresJob(job.bundle_path, job.run_dir / "figures"))
    lap("figures")
    evolution = _evolve(job, provenance_sha=_bundle_sha(job.bundle_path)) if job.evolve_seconds > 0 else None
    if evolution is not None:
        lap("evolve")
    seconds["total"] = round(time.perf_counter() - start, 1)
    summary = {
        "preset": job.preset.name, "data": str(job.data), "bundle": str(job.bundle_path),
        "figures": [str(p) for p in paths], "seconds": seconds, "coverage": coverage,
        "vae_best_val_loss": vae["best_val_loss"],
        "vae_val_mse_per_pixel": vae["best_val"]["mse_per_pixel"],
        **{f"{n}_val_loss": provenance[n]["val_loss"] for n in ("state_model", "obs_model")},
        **{f"{n}_baseline_val_loss": provenance[n]["baseline_val_loss"]
           for n in ("state_model", "obs_model")},
        "evolution": evolution,
    }
    write_json(job.run_dir / "pipeline.json", summary)
    return summary


def _bundle_sha(path: Path) -> str:
    from dualm.common.bundle import load_bundle

    return load_bundle(path).sha256


def _evolve(job: PipelineJob, provenance_sha: str) -> dict:
    """Algorithm 1 step 4 on this machine: `dualm up` for ``evolve_seconds``, then the plot."""
    from dualm.coordinator import up
    from dualm.coordinator.checkpoint import latest_checkpoint
    from dualm.coordinator.plot import PlotConfig, read_history
    from dualm.coordinator.plot import main as plot_main

    runs_dir = job.run_dir.parent
    run = f"evolve-{job.preset.name}-{provenance_sha[:8]}"
    resume = latest_checkpoint(runs_dir / run) is not None
    args = ("--time-budget", str(job.evolve_seconds), *(("--resume",) if resume else ()))
    print(f"[pipeline] evolving for {job.evolve_seconds:.0f} s with {job.evolve_workers} workers "
          f"({'resuming' if resume else 'new run'} {runs_dir / run})")
    # A --config file goes to the coordinator as such: its name need not be a shipped preset's,
    # and a shipped name must not bring back that preset's settings.
    source = {"config": str(job.config)} if job.config else {"preset": job.preset.name}
    rc = up.main(up.UpConfig(workers=job.evolve_workers, bundle=str(job.bundle_path), run=run,
                             runs_dir=str(runs_dir), coordinator_args=args, **source))
    if rc != 0:
        raise RuntimeError(f"evolution stage failed (coordinator exit code {rc}); "
                           f"its checkpoints are in {runs_dir / run}")
    history = read_history(runs_dir / run)
    plot = plot_main(PlotConfig(str(runs_dir / run)))
    best = max((row.get("best_so_far", row.get("best", float("-inf"))) for row in history),
               default=None)
    held_out = _held_out(job, runs_dir / run)
    return {"run_dir": str(runs_dir / run), "generations": len(history), "best_return": best,
            "episodes": history[-1].get("total_episodes"), "plot": str(plot), "held_out": held_out}


def _held_out(job: PipelineJob, run_dir: Path) -> dict:
    """The walker as `dualm evaluate` sees it: the validated and the final CMA mean on held-out
    terrains, next to the random and zero policies and gymnasium's hand-written gait on the same
    terrains; written to ``RUN_DIR/evaluate.json``."""
    from dualm.common.seeds import held_out_seeds
    from dualm.worker import evaluate

    bundle, policy, policies = evaluate.run_policies(run_dir, ("validated", "mean"))
    cfg = evaluate.EvaluateConfig(bundle=bundle, policy=policy, policies=tuple(policies),
                                  seeds=tuple(held_out_seeds(job.held_out_episodes)),
                                  workers=job.evolve_workers, baselines=True)
    print(f"[pipeline] scoring the CMA mean on {job.held_out_episodes} held-out terrains "
          "(full episodes)")
    report = evaluate.main(cfg)
    write_json(run_dir / "evaluate.json", report)
    for name, entry in report["policies"].items():
        print(evaluate.format_report(name, entry))
    return {name: {k: e[k] for k in ("mean", "ci95", "fell", "mean_distance")}
            for name, e in report["policies"].items()}


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_config_arguments(p)
    p.add_argument("--data", type=Path, default=None, help="data folder (default data/<preset>)")
    p.add_argument("--out", type=Path, default=None, help="run folder (default runs/pretrain-<preset>)")
    p.add_argument("--workers", type=int, default=os.cpu_count() or 1,
                   help="collector processes (default: one per core)")
    p.add_argument("--episodes", type=int, default=None, help="override collect.episodes")
    p.add_argument("--max-steps", type=int, default=None, help="override collect.max_steps")
    p.add_argument("--vae-epochs", type=int, default=None, help="override train.vae_epochs")
    p.add_argument("--frames-per-epoch", type=int, default=None,
                   help="override train.vae_frames_per_epoch")
    p.add_argument("--model-epochs", type=int, default=None, help="override train.model_epochs")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    p.add_argument("--evolve-seconds", type=float, default=0.0,
                   help="then evolve the policy for this many seconds (0: pretraining only)")
    p.add_argument("--evolve-workers", type=int, default=os.cpu_count() or 1,
                   help="worker processes of the evolution stage (default: one per core)")
    p.add_argument("--held-out-episodes", type=int, default=PipelineJob.held_out_episodes,
                   help="held-out terrains the evolved policy and the baselines are scored on "
                        "after the evolution stage (full 2,000-step episodes)")
    add_device_argument(p)


def run(args: argparse.Namespace) -> int:
    preset = resolve(args.preset, args.config)
    preset = override(preset, "collect", episodes=args.episodes, max_steps=args.max_steps)
    preset = override(preset, "train", vae_epochs=args.vae_epochs, model_epochs=args.model_epochs,
                      vae_frames_per_epoch=args.frames_per_epoch)
    data, run_dir = train_vae.default_paths(preset)
    if args.evolve_seconds < 0 or args.evolve_workers < 1 or args.held_out_episodes < 1:
        raise InvalidInput("--evolve-seconds must be >= 0, --evolve-workers and "
                           "--held-out-episodes >= 1")
    job = PipelineJob(preset, args.data or data, args.out or run_dir, args.workers,
                      progress=not args.no_progress, evolve_seconds=args.evolve_seconds,
                      evolve_workers=args.evolve_workers, held_out_episodes=args.held_out_episodes,
                      device=resolve_device(args.device),
                      config=Path(args.config) if args.config else None)
    s = main(job)
    print(f"[pipeline] {s['seconds']['total']:.0f} s in all; validation losses: "
          f"state model {s['state_model_val_loss']:.4f} (next = current "
          f"{s['state_model_baseline_val_loss']:.4f}), observation model {s['obs_model_val_loss']:.5f} "
          f"(next = current {s['obs_model_baseline_val_loss']:.5f})")
    print(f"model bundle: {s['bundle']}")
    for path in s["figures"]:
        print(f"figure: {path}")
    if s["evolution"]:
        e = s["evolution"]
        best = "none yet" if e["best_return"] is None else f"{e['best_return']:.2f}"
        print(f"evolution: {e['generations']} generations, {e['episodes']} training episodes, "
              f"best training return {best} (selection-biased: judge by held-out); "
              f"run {e['run_dir']} (continue: dualm up --bundle {s['bundle']} --runs-dir "
              f"{Path(e['run_dir']).parent} --run {Path(e['run_dir']).name} --resume); "
              f"plot: {e['plot']}")
        h = e["held_out"]
        picked = (f"validated CMA mean {h['validated']['mean']:.2f} ± {h['validated']['ci95']:.2f}, "
                  if "validated" in h else "")
        print("held-out return (full episodes, terrains evolution never saw): "
              f"{picked}final CMA mean {h['mean']['mean']:.2f} ± {h['mean']['ci95']:.2f}; random actions "
              f"{h['random actions']['mean']:.2f}; zero policy {h['zero policy']['mean']:.2f}; "
              f"hand-written gait {h['hand-written gait']['mean']:.2f}; standing still would "
              f"score 0 (details: {e['run_dir']}/evaluate.json)")
    return 0
