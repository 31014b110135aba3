"""`dualm pipeline`: Algorithm 1 steps 1-3 in one go -- collect, train-vae, train-models, figures.

The preset sets the budget (``fast``, the default, is sized to finish in about ten minutes on two
cores); flags override the few numbers a smoke run needs. Data go to ``data/<preset>`` (kept and
resumed by later runs), everything else to ``runs/pretrain-<preset>/``: ``vae.pt`` (VAE-stage
bundle), ``bundle.pt`` (the complete model bundle), ``figures/`` and ``pipeline.json`` (timings).
"""

from __future__ import annotations

import argparse
import os
import time
from dataclasses import dataclass
from pathlib import Path

from dualm.common.cli import add_config_arguments
from dualm.common.config import Preset, resolve
from dualm.coordinator.pretrain import collect, figures, override, train_models, train_vae
from dualm.coordinator.pretrain.shards import write_json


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
    vae = train_vae.main(train_vae.TrainVAEJob(job.preset, job.data, job.vae_path, job.progress))
    lap("train-vae")
    provenance = train_models.main(
        train_models.TrainModelsJob(job.preset, job.data, job.vae_path, job.bundle_path, job.progress)
    )
    lap("train-models")
    paths = figures.main(figures.FiguresJob(job.bundle_path, job.run_dir / "figures"))
    lap("figures")
    seconds["total"] = round(time.perf_counter() - start, 1)
    summary = {
        "preset": job.preset.name, "data": str(job.data), "bundle": str(job.bundle_path),
        "figures": [str(p) for p in paths], "seconds": seconds, "coverage": coverage,
        "vae_best_val_loss": vae["best_val_loss"],
        "vae_val_mse_per_pixel": vae["best_val"]["mse_per_pixel"],
        **{f"{n}_val_loss": provenance[n]["val_loss"] for n in ("state_model", "obs_model")},
        **{f"{n}_baseline_val_loss": provenance[n]["baseline_val_loss"]
           for n in ("state_model", "obs_model")},
    }
    write_json(job.run_dir / "pipeline.json", summary)
    return summary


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


def run(args: argparse.Namespace) -> int:
    preset = resolve(args.preset, args.config)
    preset = override(preset, "collect", episodes=args.episodes, max_steps=args.max_steps)
    preset = override(preset, "train", vae_epochs=args.vae_epochs, model_epochs=args.model_epochs,
                      vae_frames_per_epoch=args.frames_per_epoch)
    data, run_dir = train_vae.default_paths(preset)
    job = PipelineJob(preset, args.data or data, args.out or run_dir, args.workers,
                      progress=not args.no_progress)
    s = main(job)
    print(f"[pipeline] {s['seconds']['total']:.0f} s in all; validation losses: "
          f"state model {s['state_model_val_loss']:.4f} (next = current "
          f"{s['state_model_baseline_val_loss']:.4f}), observation model {s['obs_model_val_loss']:.5f} "
          f"(next = current {s['obs_model_baseline_val_loss']:.5f})")
    print(f"model bundle: {s['bundle']}")
    for path in s["figures"]:
        print(f"figure: {path}")
    return 0
