"""`dualm train-models`: the state and observation models, supervised (Algorithm 1, step 3).

The frozen encoder turns every frame into z_t = mu(o_t) (what the rollout will feed the observation
model). Each episode's pairs (x_t, a_t) -> x_{t+1} are cut into truncated-BPTT windows of
``train.model_window`` steps, each starting from a zero hidden state; a random phase per epoch
moves the cut points, so no step is always first in its window. Loss: eqs. (2) and (3), the
squared L2 error summed over features, averaged over the real (unpadded) steps.

Both models are scored on the validation episodes against the trivial predictor "next = current"
(x_{t+1} := x_t); the bundle's provenance stores both numbers, and a model must beat the baseline.
The split is the VAE's (same seed and fraction), so no validation frame helped train the encoder.
"""

from __future__ import annotations

import argparse
import copy
from dataclasses import dataclass
from pathlib import Path
from typing import NamedTuple

import numpy as np
import torch
from tqdm import tqdm

from dualm.common.bundle import ModelBundle, build_networks, load_bundle, now_utc, save_bundle
from dualm.common.cli import add_config_arguments
from dualm.common.config import Preset, TrainConfig, resolve
from dualm.common.device import add_device_argument, resolve_device
from dualm.common.dual_models import DualModel, squared_error
from dualm.common.errors import InvalidInput
from dualm.common.policy_inputs import PolicyInputs
from dualm.common.vae import VAE
from dualm.pretrain import override
from dualm.pretrain.shards import EpisodeDataset, open_dataset, split_episodes
from dualm.pretrain.train_vae import check_dataset, default_paths


@dataclass(frozen=True)
class TrainModelsJob:
    """What one `dualm train-models` run does."""

    preset: Preset
    """Model sizes ([models]) and the budget ([train]); [env] and [vae] must match the VAE's."""
    data: Path
    """Data folder written by `dualm collect`."""
    vae: Path | None
    """Bundle written by `dualm train-vae` (its VAE is used frozen); None with ``init``: the
    VAE of the ``init`` bundle itself, so a model iteration needs no copy of the VAE stage."""
    out: Path
    """The complete model bundle to write."""
    progress: bool = True
    """Show tqdm progress bars on stderr."""
    device: str = "cpu"
    """Torch device to train the LSTMs on (``cpu`` or ``cuda``; the CLI's ``auto`` picks)."""
    init: Path | None = None
    """A complete bundle whose dual models are fine-tuned instead of training fresh ones (the
    model iteration of `dualm collect-policy`): its hidden units keep their meaning, so a
    policy evolved on it is a fair start on the new bundle. Its input scaling is kept too."""


class Windows(NamedTuple):
    """Truncated-BPTT windows: x [N, W, n], a [N, W, 4], target [N, W, n], mask [N, W] bool."""

    x: torch.Tensor
    a: torch.Tensor
    target: torch.Tensor
    mask: torch.Tensor


def make_windows(values: np.ndarray, ds: EpisodeDataset, episodes: np.ndarray, window: int,
                 phase: int) -> Windows:
    """Cut the episodes' (x_t, a_t) -> x_{t+1} pairs into windows of ``window`` steps.

    ``values`` [N_obs, n] is indexed like the observations (states, or the latents z). Each episode
    is cut at t = phase, phase + window, ...; the first window holds the first ``phase`` steps.
    """
    obs, act = ds.offsets()
    xs, acts, ys, masks = [], [], [], []
    for e in episodes:
        t_len, o, a0 = int(ds.episode_lengths[e]), int(obs[e]), int(act[e])
        cuts = [0, *range(phase, t_len, window), t_len]
        for t0, t1 in zip(cuts[:-1], cuts[1:]):
            if t1 <= t0:
                continue
            pad = window - (t1 - t0)
            xs.append(np.pad(values[o + t0 : o + t1], ((0, pad), (0, 0))))
            ys.append(np.pad(values[o + t0 + 1 : o + t1 + 1], ((0, pad), (0, 0))))
            acts.append(np.pad(ds.actions[a0 + t0 : a0 + t1], ((0, pad), (0, 0))))
            masks.append(np.arange(window) < t1 - t0)
    if not xs:
        raise InvalidInput(f"no transitions to train on in {ds.root} (episodes without steps)")
    return Windows(*(torch.from_numpy(np.stack(v)) for v in (xs, acts, ys, masks)))


def encode_frames(vae: VAE, ds: EpisodeDataset, progress: bool, batch: int = 512) -> np.ndarray:
    """z_t = mu(o_t) for every frame: float32 [N_obs, N_z]."""
    out = np.empty((ds.n_frames, vae.n_z), np.float32)
    with torch.inference_mode(), tqdm(total=ds.n_frames, unit="img", desc="encode",
                                      disable=None if progress else True, leave=False) as bar:
        for i in range(0, ds.n_frames, batch):
            frames = torch.from_numpy(np.array(ds.images[i : i + batch]))  # copy: the map is read-only
            out[i : i + batch] = vae.encode_mean(frames).numpy()
            bar.update(min(batch, ds.n_frames - i))
    return out


def evaluate(model: DualModel, w: Windows) -> float:
    model.eval()
    with torch.inference_mode():
        pred, _ = model(w.x, w.a)
        return float(squared_error(pred, w.target, w.mask))


def fit(model: DualModel, name: str, values: np.ndarray, ds: EpisodeDataset, train_eps, val_eps,
        cfg: TrainConfig, progress: bool, stream: int, device: str = "cpu",
        fine_tune: bool = False) -> dict:
    """Train one dual model (eq. (2) or (3)); keeps the best weights by validation loss.

    ``stream`` gives each model its own seeded minibatch order. Trains on ``device`` and leaves
    the model on the CPU. ``fine_tune``: the model holds trained weights; keep its normalisation.
    """
    rng = np.random.default_rng([cfg.seed, stream])
    model.to(device)

    def windows(phase: int, episodes) -> Windows:
        w = make_windows(values, ds, episodes, cfg.model_window, phase)
        return Windows(*(t.to(device) for t in w))

    val = windows(cfg.model_window, val_eps)
    full = windows(cfg.model_window, train_eps)
    m = full.mask
    if not fine_tune:
        model.set_normalisation(full.x[m], full.target[m])
    baseline_val = float(squared_error(val.x, val.target, val.mask))  # "next = current"
    record = {"epochs": cfg.model_epochs, "window": cfg.model_window, "lr": cfg.model_lr,
              "baseline_val_loss": baseline_val,
              "baseline_train_loss": float(squared_error(full.x, full.target, full.mask)),
              "initial_val_loss": evaluate(model, val), "history": []}
    opt = torch.optim.Adam(model.parameters(), lr=cfg.model_lr)
    best, best_loss = copy.deepcopy(model.state_dict()), record["initial_val_loss"]
    record["best_epoch"] = 0
    for epoch in tqdm(range(1, cfg.model_epochs + 1), desc=name, disable=None if progress else True, leave=False):
        train = windows(int(rng.integers(1, cfg.model_window + 1)), train_eps)
        train_loss = train_epoch(model, opt, train, cfg.model_batch_size, rng)
        val_loss = evaluate(model, val)
        record["history"].append({"epoch": epoch, "train_loss": train_loss, "val_loss": val_loss})
        if val_loss < best_loss:
            best, best_loss, record["best_epoch"] = copy.deepcopy(model.state_dict()), val_loss, epoch
    model.load_state_dict(best)
    model.to("cpu")
    record["val_loss"] = best_loss
    return record


def train_epoch(model: DualModel, opt, w: Windows, batch_size: int, rng) -> float:
    model.train()
    order = torch.from_numpy(rng.permutation(len(w.x))).to(w.x.device)
    total = 0.0
    for i in range(0, len(order), batch_size):
        idx = order[i : i + batch_size]
        pred, _ = model(w.x[idx], w.a[idx])
        loss = squared_error(pred, w.target[idx], w.mask[idx])
        opt.zero_grad(set_to_none=True)
        loss.backward()
        # Contact flags flip 0 <-> 1 unpredictably; clipping keeps those steps from jolting the LSTM.
        torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
        opt.step()
        total += loss.item() * int(w.mask[idx].sum())
    return total / int(w.mask.sum())


def hidden_states_seen(model: DualModel, values: np.ndarray, ds: EpisodeDataset,
                       episodes: np.ndarray, padded_steps: int = 1 << 18
                       ) -> tuple[torch.Tensor, torch.Tensor]:
    """(x_t [N, n_x], h_t [N, hidden]) at every step t of ``episodes``, as the policy sees them.

    h_0 = 0 and h_{t+1} = advance(x_t, a_t, h_t) (Fig. 2), i.e. the LSTM's output at t - 1.
    Rows in episode order, then step order. The episodes run as whole sequences in consecutive
    groups padded to their own longest, at most ``padded_steps`` padded steps each: padding all
    of them to the longest of all took ~10x the memory once 2,000-step policy episodes joined
    100-step random ones.
    """
    xs, hs = [], []
    for group in _consecutive_groups(ds.episode_lengths[episodes], padded_steps):
        eps = episodes[group]
        longest = int(ds.episode_lengths[eps].max())
        if longest == 0:
            continue
        w = make_windows(values, ds, eps, longest, longest)  # one window per episode, from t = 0
        with torch.inference_mode():
            out, _ = model.lstm(model._inputs(w.x, w.a))
        h = torch.cat([torch.zeros_like(out[:, :1]), out[:, :-1]], dim=1)
        xs.append(w.x[w.mask])
        hs.append(h[w.mask])
    if not xs:
        raise InvalidInput(f"no transitions to train on in {ds.root} (episodes without steps)")
    return torch.cat(xs), torch.cat(hs)


def _consecutive_groups(lengths: np.ndarray, padded_steps: int) -> list[slice]:
    """Consecutive runs of episodes whose count x longest stays within ``padded_steps`` (an
    episode longer than that makes a group of its own)."""
    groups, start, longest = [], 0, 0
    for i, n in enumerate(lengths.tolist()):
        if i > start and (i - start + 1) * max(longest, n) > padded_steps:
            groups.append(slice(start, i))
            start, longest = i, 0
        longest = max(longest, n)
    if len(lengths):
        groups.append(slice(start, len(lengths)))
    return groups


def measure_policy_inputs(state_model: DualModel, obs_model: DualModel, states: np.ndarray,
                          z: np.ndarray, ds: EpisodeDataset, episodes: np.ndarray) -> PolicyInputs:
    """Mean and std of (s, z, h_sm, h_om) over the steps of the training episodes."""
    s, h_sm = hidden_states_seen(state_model, states, ds, episodes)
    z_t, h_om = hidden_states_seen(obs_model, z, ds, episodes)
    x = torch.cat([s, z_t, h_sm, h_om], dim=1)
    inputs = PolicyInputs(x.shape[1])
    inputs.fit(x)
    return inputs


def check_vae_sections(vae_bundle: ModelBundle, path: Path, preset: Preset) -> None:
    # the rollout runtime (vae.runtime) is not a training setting: a VAE serves under either
    pairs = {"env": (vae_bundle.preset.env, preset.env),
             "vae": (vae_bundle.preset.vae.architecture(), preset.vae.architecture())}
    for section, (trained, wanted) in pairs.items():
        if trained != wanted:
            raise InvalidInput(f"the VAE in {path} was trained with different [{section}] settings "
                             f"than preset {preset.name!r}; run train-vae with the same preset")


def load_vae_bundle(path: Path, preset: Preset) -> ModelBundle:
    vae_bundle = load_bundle(path)
    check_vae_sections(vae_bundle, path, preset)
    if vae_bundle.provenance.get("stage") not in ("vae", "complete"):
        raise InvalidInput(f"{path} holds no trained VAE (stage {vae_bundle.provenance.get('stage')!r})")
    return vae_bundle


def split_like_the_vae(ds: EpisodeDataset, vae_provenance: dict, cfg: TrainConfig):
    """(train, validation) episodes: the VAE's split (same seed and fraction), so that no
    validation frame trained the encoder. A data set that grew past the VAE's (a folder of
    `dualm collect-policy` including it) keeps the VAE's split of the episodes the VAE saw and
    splits the new ones alike, so no episode that trained an ``--init`` bundle validates."""
    seen = vae_provenance.get("dataset", {})
    n_old, val_ids = int(seen.get("episodes", 0)), set(seen.get("val_episode_ids", []))
    old_ids = set(ds.episode_ids[:n_old].tolist())
    if not 0 < n_old < ds.n_episodes or not val_ids <= old_ids:
        return split_episodes(ds.n_episodes, cfg.val_fraction, cfg.seed)
    old_val = [e for e in range(n_old) if int(ds.episode_ids[e]) in val_ids]
    n_new = ds.n_episodes - n_old
    new_val = split_episodes(n_new, cfg.val_fraction, cfg.seed)[1] + n_old if n_new >= 2 else []
    val = np.sort(np.concatenate([old_val, new_val]).astype(np.int64))
    return np.setdiff1d(np.arange(ds.n_episodes), val), val


def init_bundle(path: Path, preset: Preset, vae_bundle: ModelBundle | None) -> ModelBundle:
    """The complete bundle ``path``, checked to fit the preset and the VAE (None: its own)."""
    init = load_bundle(path)
    if init.provenance.get("stage") != "complete":
        raise InvalidInput(f"--init {path} is not a complete bundle (no trained dual models)")
    if init.preset.models != preset.models or \
            init.preset.vae.architecture() != preset.vae.architecture():
        raise InvalidInput(f"--init {path} has other [models] or [vae] sizes than preset {preset.name!r}")
    if vae_bundle is not None and init.provenance.get("vae_bundle_sha256") != vae_bundle.sha256:
        raise InvalidInput(f"--init {path} was trained on another VAE's latents than --vae; "
                           "fine-tuning its observation model on these would mix encoders")
    return init


def vae_and_init(job: TrainModelsJob) -> tuple[ModelBundle, str, ModelBundle | None]:
    """(bundle holding the frozen VAE, that VAE stage's sha256, the ``--init`` bundle or None).
    Without ``--vae`` a fine-tune takes the init bundle's own VAE, and the new bundle names the
    VAE stage the init bundle names, so its lineage stays one VAE."""
    if job.vae is None:
        if job.init is None:
            raise InvalidInput("train-models needs --vae (a train-vae bundle) or --init")
        init = init_bundle(job.init, job.preset, None)
        check_vae_sections(init, job.init, job.preset)
        return init, str(init.provenance.get("vae_bundle_sha256", init.sha256)), init
    vae_bundle = load_vae_bundle(job.vae, job.preset)
    init = None if job.init is None else init_bundle(job.init, job.preset, vae_bundle)
    return vae_bundle, vae_bundle.sha256, init


def main(job: TrainModelsJob) -> dict:
    """Train both dual models, write the complete bundle; returns its provenance."""
    cfg = job.preset.train
    vae_bundle, vae_sha256, init = vae_and_init(job)
    ds = open_dataset(job.data)
    check_dataset(ds, job.preset)
    train_eps, val_eps = split_like_the_vae(ds, vae_bundle.provenance, cfg)
    torch.manual_seed(cfg.seed)
    if init is None:
        _, state_model, obs_model, _ = build_networks(job.preset)  # the fresh VAE is not used
    else:  # a loaded bundle is frozen for inference; training needs its gradients back
        state_model, obs_model = init.state_model.requires_grad_(True), init.obs_model.requires_grad_(True)
    z = encode_frames(vae_bundle.vae, ds, job.progress)
    started = now_utc()
    records = {}
    jobs = (("state_model", state_model, ds.states), ("obs_model", obs_model, z))
    for stream, (name, model, values) in enumerate(jobs):
        records[name] = fit(model, name, values, ds, train_eps, val_eps, cfg, job.progress, stream,
                            job.device, fine_tune=job.init is not None)
        r = records[name]
        r["beats_baseline"] = r["val_loss"] < r["baseline_val_loss"]
        print(f"{name}: validation loss {r['val_loss']:.5f} vs 'next = current' "
              f"{r['baseline_val_loss']:.5f} (best epoch {r['best_epoch']}/{cfg.model_epochs})"
              + ("" if r["beats_baseline"] else "  WARNING: no better than the baseline"))
    # A fine-tuned bundle keeps its policy-input scaling, so a policy evolved on it still fits.
    inputs = measure_policy_inputs(state_model, obs_model, ds.states, z, ds, train_eps) \
        if init is None else init.policy_inputs
    provenance = dict(vae_bundle.provenance)
    provenance.update(stage="complete", trained=True, created=now_utc(), vae_bundle_sha256=vae_sha256)
    if init is not None:
        provenance["models_fine_tuned_from"] = init.sha256
    for name, r in records.items():
        provenance[name] = {**r, "seed": cfg.seed, "started": started, "finished": now_utc()}
    provenance["policy_inputs"] = {"steps": int(ds.episode_lengths[train_eps].sum()),
                                   "mean": inputs.shift.tolist(), "std": inputs.scale.tolist()}
    save_bundle(job.preset, (vae_bundle.vae, state_model, obs_model, inputs), provenance, job.out)
    return provenance


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_config_arguments(p)
    p.add_argument("--data", type=Path, default=None, help="data folder (default data/<preset>)")
    p.add_argument("--vae", type=Path, default=None,
                   help="bundle from train-vae (default runs/pretrain-<preset>/vae.pt; with "
                        "--init, the init bundle's own VAE)")
    p.add_argument("--out", type=Path, default=None,
                   help="bundle to write (default runs/pretrain-<preset>/bundle.pt)")
    p.add_argument("--epochs", type=int, default=None, help="override train.model_epochs")
    p.add_argument("--seed", type=int, default=None, help="override train.seed")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    p.add_argument("--init", type=Path, default=None,
                   help="fine-tune the dual models of this complete bundle instead of fresh ones "
                        "(model iteration; see `dualm collect-policy`)")
    add_device_argument(p)


def run(args: argparse.Namespace) -> int:
    preset = override(resolve(args.preset, args.config), "train", model_epochs=args.epochs,
                      seed=args.seed)
    data, run_dir = default_paths(preset)
    out = args.out or run_dir / "bundle.pt"
    vae = args.vae or (None if args.init else run_dir / "vae.pt")
    main(TrainModelsJob(preset, args.data or data, vae, out,
                        progress=not args.no_progress, device=resolve_device(args.device),
                        init=args.init))
    print(f"model bundle: {out}")
    return 0
