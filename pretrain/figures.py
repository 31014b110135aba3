"""`dualm figures`: the paper's pretraining figures (section IV.B) from a model bundle, as PNGs.

- Fig. 3 ``fig3_convergence.png``: per-epoch losses of the VAE, the observation model and the state
  model (with the "next = current" baseline), from the bundle's provenance.
- Fig. 4 ``fig4_preprocessing.png``: the colour view -> grey -> lower crop (the VAE's input at the
  preset's size) -> VAE reconstruction.
- Fig. 5 ``fig5_observation_model.png``: frames of an episode, their VAE reconstructions, and the
  decoded one-step predictions of the observation model (z_{t+1} predicted from z_<=t, a_<=t).
- Fig. 6 ``fig6_random_latents.png``: decodes of z ~ N(0, I), "generating unseen terrains".

Episodes for Figs. 4-5 are fresh, seeded random-policy episodes that start before an obstacle
(``collect``'s policies), so no data folder is needed. Matplotlib's object API with its Agg canvas
is used: no pyplot state, no display.
"""

from __future__ import annotations

import argparse
import dataclasses
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import torch
from matplotlib.figure import Figure

from dualm.common.bundle import ModelBundle, load_bundle
from dualm.common.env import CROP_H, make_env
from dualm.common.errors import InvalidInput
from dualm.pretrain.collect import collect_episode


@dataclass(frozen=True)
class FiguresJob:
    """What one `dualm figures` run draws."""

    bundle: Path
    """The model bundle (stage ``complete``; a ``vae`` bundle gives Figs. 3, 4 and 6 only)."""
    out: Path
    """Folder for the PNG files."""
    seed: int = 0
    """Seed of the episodes drawn and of the random latents."""
    frames: int = 8
    """Columns of Fig. 5."""


def _show(ax, image: np.ndarray, title: str | None = None) -> None:
    grey = image.ndim == 2
    ax.imshow(image, cmap="gray" if grey else None, vmin=0, vmax=255 if image.dtype == np.uint8 else 1,
              interpolation="nearest")
    ax.set_axis_off()
    if title:
        ax.set_title(title, fontsize=8)


def _reconstruct(vae, images: np.ndarray) -> np.ndarray:
    with torch.inference_mode():
        return vae.decode(vae.encode_mean(torch.from_numpy(np.ascontiguousarray(images)))).numpy()


# ------------------------------------------------------------------------------------- Fig. 3
def fig3_convergence(provenance: dict, path: Path) -> Path:
    """Per-epoch training and validation losses of the three networks."""
    fig = Figure(figsize=(12, 3.4), layout="constrained")
    axes = fig.subplots(1, 3)
    vae = provenance.get("vae", {}).get("history", [])
    if vae:
        epochs = [h["epoch"] for h in vae]
        axes[0].plot(epochs, [h["train"]["loss"] for h in vae], "o-", label="train")
        axes[0].plot(epochs, [h["val"]["loss"] for h in vae], "s-", label="validation")
    _label(axes[0], "VAE, eq. (1)", "loss per image (sum sq. error + KL)")
    for ax, name, title in ((axes[1], "obs_model", "Observation model, eq. (3)"),
                            (axes[2], "state_model", "State model, eq. (2)")):
        rec = provenance.get(name, {})
        hist = rec.get("history", [])
        if hist:
            epochs = [h["epoch"] for h in hist]
            ax.plot(epochs, [h["train_loss"] for h in hist], "o-", ms=3, label="train")
            ax.plot(epochs, [h["val_loss"] for h in hist], "s-", ms=3, label="validation")
            ax.axhline(rec["baseline_val_loss"], color="grey", ls="--", label="next = current (val)")
        else:
            ax.text(0.5, 0.5, "not trained yet", ha="center", transform=ax.transAxes)
        _label(ax, title, "squared error per step")
    fig.suptitle("Fig. 3: convergence of the pretrained networks")
    fig.savefig(path, dpi=110)
    return path


def _label(ax, title: str, ylabel: str) -> None:
    ax.set_title(title, fontsize=10)
    ax.set_xlabel("epoch")
    ax.set_ylabel(ylabel)
    ax.set_yscale("log")
    if ax.lines:
        ax.legend(fontsize=8)


# ------------------------------------------------------------------------------------- Fig. 4
def fig4_preprocessing(bundle: ModelBundle, path: Path, seed: int) -> Path:
    """Colour view, grey view, the VAE's input (lower crop at the preset size), reconstruction."""
    env = make_env(bundle.preset.env, render_mode="rgb_array")
    obs, _ = env.reset(seed=seed)
    if env.course:  # stand before the first obstacle, so the frame shows one
        obs, _ = env.reset(seed=seed, options={"start_x": env.course[0][1] - 1.0})
    for _ in range(10):
        obs, *_ = env.step(np.zeros(4, np.float32))
    colour = env.render()
    env.close()
    grey = cv2.cvtColor(colour, cv2.COLOR_RGB2GRAY)
    image = obs["image"]
    recon = _reconstruct(bundle.vae, image[None])[0]
    h, w = image.shape
    fig = Figure(figsize=(14, 2.8), layout="constrained")
    axes = fig.subplots(1, 4, width_ratios=[1, 1, 1, 1])
    _show(axes[0], colour, f"(a) original colour {colour.shape[0]}x{colour.shape[1]}")
    _show(axes[1], grey, "(b) grey")
    _show(axes[2], image, f"(c) lower {CROP_H} rows, as the VAE sees them ({h}x{w})")
    _show(axes[3], recon, f"(d) VAE reconstruction (N_z = {bundle.vae.n_z})")
    fig.suptitle("Fig. 4: preprocessing and VAE reconstruction")
    fig.savefig(path, dpi=110)
    return path


# ------------------------------------------------------------------------------------- Fig. 5
def moving_episode(bundle: ModelBundle, seed: int, steps: int = 120, tries: int = 8):
    """Of a few seeded random-policy episodes started before an obstacle, the one that moves most."""
    collect = dataclasses.replace(bundle.preset.collect, random_start_fraction=1.0, max_steps=steps)
    env = make_env(bundle.preset.env)
    episodes = [collect_episode(env, seed * tries + i, collect) for i in range(tries)]
    env.close()
    return max(episodes, key=lambda ep: (len(ep.actions) >= 16, float(np.ptp(ep.hull_x))))


def fig5_observation_model(bundle: ModelBundle, path: Path, seed: int, columns: int) -> Path:
    """Rows: frames o_t, VAE reconstructions, decoded one-step observation-model predictions."""
    ep = moving_episode(bundle, seed)
    vae, model = bundle.vae, bundle.obs_model
    with torch.inference_mode():
        z = vae.encode_mean(torch.from_numpy(ep.images))
        pred, _ = model(z[None, :-1], torch.from_numpy(ep.actions)[None])  # pred[t] ~ z_{t+1}
        recon, predicted = vae.decode(z).numpy(), vae.decode(pred[0]).numpy()
    t_pick = np.linspace(1, len(ep.actions), min(columns, len(ep.actions))).astype(int)
    fig = Figure(figsize=(2.0 * len(t_pick), 2.6), layout="constrained")
    axes = fig.subplots(3, len(t_pick), squeeze=False)
    for j, t in enumerate(t_pick):
        _show(axes[0, j], ep.images[t], f"t = {t}")
        _show(axes[1, j], recon[t])
        _show(axes[2, j], predicted[t - 1])
    for row, label in enumerate(("original", "VAE", "obs. model")):
        axes[row, 0].text(-0.05, 0.5, label, transform=axes[row, 0].transAxes, ha="right",
                          va="center", fontsize=8, rotation=90)
    fig.suptitle(f"Fig. 5: observation model one-step predictions ({ep.policy} policy, "
                 f"episode seed {ep.seed})", fontsize=10)
    fig.savefig(path, dpi=110)
    return path


# ------------------------------------------------------------------------------------- Fig. 6
def fig6_random_latents(bundle: ModelBundle, path: Path, seed: int, n: int = 12) -> Path:
    """Decodes of random latents z ~ N(0, I)."""
    gen = torch.Generator().manual_seed(seed)
    with torch.inference_mode():
        images = bundle.vae.decode(torch.randn(n, bundle.vae.n_z, generator=gen)).numpy()
    cols = 3
    fig = Figure(figsize=(9, 0.6 + 3 * images.shape[1] / images.shape[2] * n / cols),
                 layout="constrained")
    axes = fig.subplots(n // cols, cols, squeeze=False)
    for ax, image in zip(axes.flat, images):
        _show(ax, image)
    fig.suptitle("Fig. 6: decodes of random latents z ~ N(0, I)")
    fig.savefig(path, dpi=110)
    return path


def main(job: FiguresJob) -> list[Path]:
    bundle = load_bundle(job.bundle)
    job.out.mkdir(parents=True, exist_ok=True)
    paths = [
        fig3_convergence(bundle.provenance, job.out / "fig3_convergence.png"),
        fig4_preprocessing(bundle, job.out / "fig4_preprocessing.png", job.seed),
    ]
    if bundle.provenance.get("stage") == "complete":
        paths.append(fig5_observation_model(bundle, job.out / "fig5_observation_model.png",
                                            job.seed, job.frames))
    paths.append(fig6_random_latents(bundle, job.out / "fig6_random_latents.png", job.seed))
    return paths


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--bundle", type=Path, default=Path("runs/pretrain-fast/bundle.pt"),
                   help="model bundle (default runs/pretrain-fast/bundle.pt)")
    p.add_argument("--out", type=Path, default=None, help="folder (default: figures/ beside the bundle)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--frames", type=int, default=8, help="columns of Fig. 5")


def run(args: argparse.Namespace) -> int:
    if args.frames < 1:
        raise InvalidInput(f"--frames must be positive, got {args.frames}")
    out = args.out or args.bundle.parent / "figures"
    for path in main(FiguresJob(args.bundle, out, args.seed, args.frames)):
        print(f"figure: {path}")
    return 0
