"""`dualm train-vae`: the VAE on the collected frames, unsupervised (Algorithm 1, step 2; eq. (1)).

Frames are read from the data folder's memory-mapped cache (``shards.open_dataset``), so the
250x600 data set never has to fit in memory: each minibatch copies only its own rows. The split
into training and validation is by episode (frames of one episode are nearly identical, so a
split by frame would score the VAE on images it has as good as seen). Validation decodes mu,
without sampling, so the per-epoch scores are comparable; the best of them is kept.

The output is a model bundle whose VAE is trained and whose dual models are still fresh
(``provenance["stage"] == "vae"``); `dualm train-models` completes it.
"""

from __future__ import annotations

import argparse
import copy
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from dualm.common.bundle import build_networks, now_utc, save_bundle
from dualm.common.cli import add_config_arguments
from dualm.common.config import Preset, resolve
from dualm.common.device import add_device_argument, resolve_device
from dualm.common.errors import InvalidInput
from dualm.common.vae import VAE
from dualm.pretrain import override
from dualm.pretrain.shards import EpisodeDataset, open_dataset, split_episodes


@dataclass(frozen=True)
class TrainVAEJob:
    """What one `dualm train-vae` run does."""

    preset: Preset
    """Image shape and VAE sizes ([env], [vae]) and the budget ([train])."""
    data: Path
    """Data folder written by `dualm collect`."""
    out: Path
    """Bundle file to write (VAE trained, dual models untrained)."""
    progress: bool = True
    """Show tqdm progress bars on stderr."""
    device: str = "cpu"
    """Torch device to train on (``cpu`` or ``cuda``; the CLI's ``auto`` picks)."""


def check_dataset(ds: EpisodeDataset, preset: Preset) -> None:
    """The data must have been rendered at the preset's image shape."""
    if ds.image_shape != tuple(preset.env.image_shape):
        raise InvalidInput(f"data in {ds.root} has images of {ds.image_shape}, preset {preset.name!r} "
                         f"needs {tuple(preset.env.image_shape)}; collect with the same preset")


def batches(rows: np.ndarray, size: int):
    """Consecutive slices of ``rows``, each sorted so the memory map is read in file order."""
    for i in range(0, len(rows), size):
        yield np.sort(rows[i : i + size])


def _images(ds: EpisodeDataset, idx: np.ndarray, vae: VAE) -> torch.Tensor:
    return torch.from_numpy(ds.images[idx]).to(vae.enc_head.weight.device)


def evaluate(vae: VAE, ds: EpisodeDataset, rows: np.ndarray, batch_size: int) -> dict[str, float]:
    """Mean eq. (1) terms per image over ``rows``, decoding mu (no sampling noise)."""
    totals = np.zeros(3)
    vae.eval()
    with torch.inference_mode():
        for idx in batches(rows, batch_size):
            terms = vae.loss(_images(ds, idx, vae), sample=False)
            totals += np.array([t.item() for t in terms]) * len(idx)
    loss, rec, kl = totals / len(rows)
    pixels = ds.image_shape[0] * ds.image_shape[1]
    return {"loss": float(loss), "rec": float(rec), "kl": float(kl), "mse_per_pixel": float(rec / pixels)}


def train_epoch(vae, opt, ds, rows, batch_size: int, bar) -> dict[str, float]:
    """One pass over ``rows`` (already shuffled); returns mean train terms and images/s."""
    vae.train()
    totals, start = np.zeros(3), time.perf_counter()
    for idx in batches(rows, batch_size):
        loss, rec, kl = vae.loss(_images(ds, idx, vae))
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        totals += np.array([loss.item(), rec.item(), kl.item()]) * len(idx)
        bar.update(len(idx))
        bar.set_postfix(loss=f"{loss.item():.1f}", rec=f"{rec.item():.1f}", kl=f"{kl.item():.1f}",
                        refresh=False)
    seconds = time.perf_counter() - start
    loss, rec, kl = totals / len(rows)
    return {"loss": float(loss), "rec": float(rec), "kl": float(kl), "images_per_s": len(rows) / seconds}


def main(job: TrainVAEJob) -> dict:
    """Train, keep the best VAE by validation loss in ``job.out``; returns the VAE provenance."""
    cfg = job.preset.train
    ds = open_dataset(job.data)
    check_dataset(ds, job.preset)
    train_eps, val_eps = split_episodes(ds.n_episodes, cfg.val_fraction, cfg.seed)
    rng = np.random.default_rng(cfg.seed)
    train_rows = ds.frame_rows(train_eps)
    val_rows = ds.frame_rows(val_eps)
    val_rows = np.sort(rng.choice(val_rows, min(cfg.vae_val_frames, len(val_rows)), replace=False))
    per_epoch = min(cfg.vae_frames_per_epoch or len(train_rows), len(train_rows))
    torch.manual_seed(cfg.seed)
    nets = build_networks(job.preset)
    vae = nets[0].to(job.device)
    opt = torch.optim.Adam(vae.parameters(), lr=cfg.vae_lr)
    record = {
        "seed": cfg.seed, "started": now_utc(), "epochs": cfg.vae_epochs, "frames_per_epoch": per_epoch,
        "batch_size": cfg.vae_batch_size, "lr": cfg.vae_lr, "history": [],
        "initial_val": evaluate(vae, ds, val_rows, 256), "best_val_loss": float("inf"),
    }
    provenance = {"stage": "vae", "trained": False, "created": now_utc(),
                  "dataset": dataset_provenance(ds, train_eps, val_eps), "vae": record}
    for epoch in range(1, cfg.vae_epochs + 1):
        rows = rng.permutation(train_rows)[:per_epoch]
        with tqdm(total=len(rows), unit="img", desc=f"vae {epoch}/{cfg.vae_epochs}",
                  disable=None if job.progress else True, leave=False) as bar:
            train = train_epoch(vae, opt, ds, rows, cfg.vae_batch_size, bar)
        val = evaluate(vae, ds, val_rows, 256)
        record["history"].append({"epoch": epoch, "train": train, "val": val})
        print(f"vae epoch {epoch}/{cfg.vae_epochs}: train loss {train['loss']:.2f}, "
              f"val loss {val['loss']:.2f} (rec {val['rec']:.2f}, kl {val['kl']:.2f}), "
              f"{train['images_per_s']:.0f} img/s")
        if val["loss"] < record["best_val_loss"]:
            record.update(best_val_loss=val["loss"], best_epoch=epoch, best_val=val)
            best = copy.deepcopy(vae.state_dict())
            save_bundle(job.preset, nets, provenance, job.out)  # crash-safe
    if "best_epoch" not in record:
        raise InvalidInput(f"VAE training diverged: validation loss {val['loss']} in every epoch")
    # Written once more so the bundle holds the whole history (Fig. 3), with the best weights.
    vae.load_state_dict(best)
    record["finished"] = now_utc()
    save_bundle(job.preset, nets, provenance, job.out)
    return record


def dataset_provenance(ds: EpisodeDataset, train_eps: np.ndarray, val_eps: np.ndarray) -> dict:
    return {
        "path": str(ds.root.resolve()), "frames": ds.n_frames, "episodes": ds.n_episodes,
        "train_episodes": len(train_eps), "val_episodes": len(val_eps),
        "val_episode_ids": ds.episode_ids[val_eps].tolist(), "manifest": ds.manifest,
    }


def default_paths(preset: Preset) -> tuple[Path, Path]:
    """(data folder, run folder) used when none is given."""
    return Path("data") / preset.name, Path("runs") / f"pretrain-{preset.name}"


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_config_arguments(p)
    p.add_argument("--data", type=Path, default=None, help="data folder (default data/<preset>)")
    p.add_argument("--out", type=Path, default=None,
                   help="bundle to write (default runs/pretrain-<preset>/vae.pt)")
    p.add_argument("--epochs", type=int, default=None, help="override train.vae_epochs")
    p.add_argument("--frames-per-epoch", type=int, default=None,
                   help="override train.vae_frames_per_epoch (0: all)")
    p.add_argument("--seed", type=int, default=None, help="override train.seed")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    add_device_argument(p)


def run(args: argparse.Namespace) -> int:
    preset = override(resolve(args.preset, args.config), "train", vae_epochs=args.epochs,
                      vae_frames_per_epoch=args.frames_per_epoch, seed=args.seed)
    data, run_dir = default_paths(preset)
    out = args.out or run_dir / "vae.pt"
    record = main(TrainVAEJob(preset, args.data or data, out, progress=not args.no_progress,
                              device=resolve_device(args.device)))
    best = record["best_val"]
    print(f"VAE: best validation loss {best['loss']:.2f} at epoch {record['best_epoch']} "
          f"(per-pixel MSE {best['mse_per_pixel']:.5f}); bundle (stage vae): {out}")
    return 0
