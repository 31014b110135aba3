"""`dualm probe`: what the latents can see -- linear probes from z and h_om to the terrain ahead.

The policy can only react to an obstacle it can see, and it sees the world through z_t = mu(o_t)
(and the observation model's h_om). A low reconstruction loss does not say that z encodes the
stairs and pits (Fig. 4's reconstructions turn stairs into a ramp), so this measures it directly,
on the validation episodes of the collected data (frames the VAE never trained on):

* ``distance``: world units from the hull to the start of the next obstacle ahead, clipped to
  the camera's view ahead (``VIEW_AHEAD``); scored by the R^2 of a ridge regression;
* ``kind``: the kind of that obstacle, or ``none`` when no obstacle is in view; scored by the
  accuracy of a linear (one-vs-all ridge) classifier, next to always guessing the commonest kind.

Features compared: z, h_om, (z, h_om), and the state s as a control (it cannot see the terrain).
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from dualm.common.cli import add_config_arguments
from dualm.common.config import resolve
from dualm.common.errors import MissingFile

VIEW_AHEAD = 16.0
"""World units the camera shows ahead of the hull (4/5 of its 20-unit width)."""
RIDGE = 1e-2
"""Ridge penalty of the probes (on standardised features)."""


@dataclass(frozen=True)
class ProbeJob:
    bundle: Path
    """The model bundle whose encoder and observation model are probed."""
    data: Path
    """The collected data the bundle was trained on (its validation split is probed)."""
    out: Path | None = None
    """JSON report to write (None: print only)."""
    max_frames: int = 20000
    """Frames used per split (a seeded subset), to keep the probe a minute."""


def terrain_ahead(courses: list[list], episode_of_row: np.ndarray, hull_x: np.ndarray,
                  kinds: tuple[str, ...]) -> tuple[np.ndarray, np.ndarray]:
    """(distance [N], kind index [N]) of the next obstacle ahead of each frame's hull."""
    distance = np.full(len(hull_x), VIEW_AHEAD)
    kind = np.zeros(len(hull_x), np.int64)  # 0 = none in view
    for i, (e, x) in enumerate(zip(episode_of_row, hull_x, strict=True)):
        ahead = [o for o in courses[e] if o.end > x]  # the obstacle under or ahead of the hull
        if ahead:
            d = max(ahead[0].start - x, 0.0)
            if d < VIEW_AHEAD:
                distance[i], kind[i] = d, kinds.index(ahead[0].kind)
    return distance, kind


def ridge_fit(x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(mean, std, weights) of a ridge regression of y [N, k] on standardised x [N, d]."""
    mu, sd = x.mean(0), x.std(0) + 1e-6
    xs = np.hstack([(x - mu) / sd, np.ones((len(x), 1))])
    w = np.linalg.solve(xs.T @ xs + RIDGE * len(x) * np.eye(xs.shape[1]), xs.T @ y)
    return mu, sd, w


def ridge_predict(model, x: np.ndarray) -> np.ndarray:
    mu, sd, w = model
    return np.hstack([(x - mu) / sd, np.ones((len(x), 1))]) @ w


def probe_scores(train: tuple[np.ndarray, np.ndarray, np.ndarray],
                 val: tuple[np.ndarray, np.ndarray, np.ndarray], n_kinds: int) -> dict:
    """R^2 of distance and accuracy of kind on the validation frames, for one feature set."""
    (xt, dt, kt), (xv, dv, kv) = train, val
    dist = ridge_predict(ridge_fit(xt, dt[:, None]), xv)[:, 0]
    r2 = 1.0 - float(((dist - dv) ** 2).sum() / ((dv - dv.mean()) ** 2).sum())
    onehot = np.eye(n_kinds)[kt]
    guess = ridge_predict(ridge_fit(xt, onehot), xv).argmax(1)
    return {"distance_r2": r2, "distance_mae": float(np.abs(dist - dv).mean()),
            "kind_accuracy": float((guess == kv).mean())}


def main(job: ProbeJob) -> dict:
    from dualm.common.bundle import load_bundle
    from dualm.common.env import make_env
    from dualm.pretrain.shards import open_dataset, split_episodes
    from dualm.pretrain.train_models import encode_frames, hidden_states_seen

    bundle = load_bundle(job.bundle)
    preset = bundle.preset
    ds = open_dataset(job.data)
    kinds = ("none", *(k for k in preset.env.terrain_kinds if k != "grass"))
    env = make_env(preset.env)
    courses = []
    for seed in ds.episode_seeds:
        env.reset(seed=int(seed))
        courses.append(env.obstacles)
    env.close()
    z = encode_frames(bundle.vae, ds, progress=False)
    train_eps, val_eps = split_episodes(ds.n_episodes, preset.train.val_fraction, preset.train.seed)
    obs_offsets, _ = ds.offsets()
    report: dict = {"bundle": str(job.bundle), "data": str(job.data), "kinds": list(kinds),
                    "view_ahead": VIEW_AHEAD, "features": {}}
    splits = {}
    rng = np.random.default_rng(0)
    for name, eps in (("train", train_eps), ("val", val_eps)):
        z_t, h_om = hidden_states_seen(bundle.obs_model, z, ds, eps)
        # the rows hidden_states_seen returns: steps t < T_e of each episode, in order
        rows = np.concatenate([obs_offsets[e] + np.arange(ds.episode_lengths[e]) for e in eps])
        episode = np.concatenate([np.full(ds.episode_lengths[e], e) for e in eps])
        pick = np.sort(rng.permutation(len(rows))[: job.max_frames])
        d, k = terrain_ahead(courses, episode[pick], ds.hull_x[rows][pick], kinds)
        feats = {"s (control: blind)": ds.states[rows][pick], "z": z_t.numpy()[pick],
                 "h_om": h_om.numpy()[pick]}
        feats["z + h_om"] = np.hstack([feats["z"], feats["h_om"]])
        splits[name] = (feats, d, k)
    for fname in splits["train"][0]:
        train = (splits["train"][0][fname].astype(np.float64), *splits["train"][1:])
        val = (splits["val"][0][fname].astype(np.float64), *splits["val"][1:])
        report["features"][fname] = probe_scores(train, val, len(kinds))
    _, _, kv = splits["val"]
    report["val_frames"] = int(len(kv))
    report["kind_majority_accuracy"] = float(np.bincount(kv, minlength=len(kinds)).max() / len(kv))
    report["kind_share"] = {kinds[i]: float(c / len(kv)) for i, c in enumerate(np.bincount(kv, minlength=len(kinds)))}
    if job.out:
        from dualm.pretrain.shards import write_json

        write_json(job.out, report)
    return report


def format_report(report: dict) -> str:
    lines = [f"linear probes on {report['val_frames']} validation frames (obstacle kinds "
             f"{', '.join(report['kinds'])}; always guessing the commonest: "
             f"{100 * report['kind_majority_accuracy']:.0f}%)",
             f"{'features':<20} {'distance R^2':>12} {'distance MAE':>12} {'kind accuracy':>13}"]
    for name, s in report["features"].items():
        lines.append(f"{name:<20} {s['distance_r2']:>12.3f} {s['distance_mae']:>12.2f} "
                     f"{100 * s['kind_accuracy']:>12.0f}%")
    return "\n".join(lines)


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_config_arguments(p)
    p.add_argument("--bundle", type=Path, default=None,
                   help="model bundle (default runs/pretrain-<preset>/bundle.pt)")
    p.add_argument("--data", type=Path, default=None, help="data folder (default data/<preset>)")
    p.add_argument("--json", type=Path, default=None, help="also write the report here")


def run(args: argparse.Namespace) -> int:
    from dualm.pretrain.train_vae import default_paths

    data, run_dir = default_paths(resolve(args.preset, args.config))
    bundle = args.bundle or run_dir / "bundle.pt"
    if not Path(bundle).is_file():
        raise MissingFile(f"bundle not found: {bundle}")
    report = main(ProbeJob(Path(bundle), args.data or data, args.json))
    print(format_report(report))
    return 0
