"""Episode shards on disk: the data set T of Algorithm 1, step 1, and its memory-mapped cache.

Layout of a data folder DIR::

    DIR/dataset.json      what collected it: format version, env config and collect settings
                          (all but the episode count, so that a data set can grow)
    DIR/shard-00000.npz   episodes [0, E), E = collect.episodes_per_shard
    DIR/shard-00001.npz   episodes [E, 2E), ...
    DIR/coverage.json     frames per terrain kind in view, summed over the shards
    DIR/cache/            an uncompressed copy written once by `open_dataset`, memory-mapped

A folder written by `dualm collect-policy` may name other data folders in ``dataset.json``'s
``includes`` (paths relative to DIR): it then holds their episodes first, then its own.

A shard (``np.savez_compressed``, written to a temp file and renamed, so a shard that exists is
complete) holds its episodes back to back. Episode e with T_e actions has T_e + 1 observations:

    ================  =======  ================  ============================================
    key               dtype    shape             row meaning
    ================  =======  ================  ============================================
    states            float32  [sum(T+1), 14]    s_t, t = 0..T_e
    images            uint8    [sum(T+1), H, W]  o_t (grey, the env's observation)
    hull_x            float32  [sum(T+1)]        world x of the hull at o_t
    actions           float32  [sum(T), 4]       a_t, taken at s_t; it led to s_{t+1}
    rewards           float32  [sum(T)]          r_t, received for a_t
    dones             bool     [sum(T)]          True on the last step of each episode
    terminated        bool     [sum(T)]          True where the episode ended by a fall or the goal
    episode_lengths   int64    [E]               T_e (the episode boundaries)
    episode_ids       int64    [E]               global episode index i
    episode_seeds     int64    [E]               collect.seed + i (env reset seed and policy seed)
    episode_policies  str      [E]               uniform / ou / net
    start_x           float64  [E]               world x where the episode started
    terrain_kinds     str      [K]               the env's terrain kinds
    terrain_frames    int64    [K]               frames with that kind in view ("grass": none)
    meta              str      []                JSON: format, version, image shape
    ================  =======  ================  ============================================

The model target (s_t, a_t) -> s_{t+1} of eqs. (2)-(3) is therefore
``states[o + t], actions[a + t] -> states[o + t + 1]`` with o = sum_{j<e} (T_j + 1) and
a = sum_{j<e} T_j; :func:`episode_offsets` computes both.
"""

from __future__ import annotations

import json
import os
import zipfile
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from dualm.common.atomic import write_atomic
from dualm.common.errors import InvalidInput, MissingFile

FORMAT = "dualm-shards"
VERSION = 1
SHARD_GLOB = "shard-*.npz"
MANIFEST = "dataset.json"
COVERAGE = "coverage.json"
OBS_KEYS = ("states", "images", "hull_x")
ACT_KEYS = ("actions", "rewards", "dones", "terminated")
EPISODE_KEYS = ("episode_lengths", "episode_ids", "episode_seeds", "episode_policies", "start_x")
SUMMARY_KEYS = (*EPISODE_KEYS, "terrain_kinds", "terrain_frames")
ALL_KEYS = (*OBS_KEYS, *ACT_KEYS, *SUMMARY_KEYS, "meta")


class Episode(NamedTuple):
    """One collected episode, T actions and T + 1 observations."""

    states: np.ndarray
    """float32 [T+1, 14]."""
    images: np.ndarray
    """uint8 [T+1, H, W]."""
    hull_x: np.ndarray
    """float32 [T+1]."""
    actions: np.ndarray
    """float32 [T, 4]."""
    rewards: np.ndarray
    """float32 [T]."""
    terminated: bool
    """Ended by a fall or the goal (not by the step limit)."""
    episode_id: int
    seed: int
    policy: str
    start_x: float


def shard_name(index: int) -> str:
    return f"shard-{index:05d}.npz"


def episode_offsets(lengths: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Episode lengths T_e -> (first observation row, first action row) of each episode."""
    lengths = np.asarray(lengths, np.int64)
    obs = np.concatenate([[0], np.cumsum(lengths + 1)[:-1]]).astype(np.int64)
    act = np.concatenate([[0], np.cumsum(lengths)[:-1]]).astype(np.int64)
    return obs, act


# --------------------------------------------------------------------------------------- writing
def write_json(path: Path, data: Any) -> None:
    write_atomic(path, lambda f: f.write((json.dumps(data, indent=2) + "\n").encode()))


def pack_shard(episodes: Sequence[Episode], kinds: Sequence[str], frames: Sequence[int]) -> dict:
    """Episodes -> the arrays of one shard (see the module docstring)."""
    if not episodes:
        raise ValueError("a shard needs at least one episode")
    dones, terminated = [], []
    for ep in episodes:
        d = np.zeros(len(ep.actions), bool)
        d[-1:] = True
        dones.append(d)
        terminated.append(d & ep.terminated)
    image_shape = list(episodes[0].images.shape[1:])
    return {
        "states": np.concatenate([e.states for e in episodes]).astype(np.float32),
        "images": np.concatenate([e.images for e in episodes]).astype(np.uint8),
        "hull_x": np.concatenate([e.hull_x for e in episodes]).astype(np.float32),
        "actions": np.concatenate([e.actions for e in episodes]).astype(np.float32),
        "rewards": np.concatenate([e.rewards for e in episodes]).astype(np.float32),
        "dones": np.concatenate(dones),
        "terminated": np.concatenate(terminated),
        "episode_lengths": np.array([len(e.actions) for e in episodes], np.int64),
        "episode_ids": np.array([e.episode_id for e in episodes], np.int64),
        "episode_seeds": np.array([e.seed for e in episodes], np.int64),
        "episode_policies": np.array([e.policy for e in episodes], dtype=str),
        "start_x": np.array([e.start_x for e in episodes], np.float64),
        "terrain_kinds": np.array(list(kinds), dtype=str),
        "terrain_frames": np.array(list(frames), np.int64),
        "meta": np.array(json.dumps({"format": FORMAT, "version": VERSION, "image_shape": image_shape})),
    }


def write_shard(path: Path, arrays: dict[str, np.ndarray]) -> None:
    """Write one shard atomically: a crash leaves no file that looks complete."""
    # numpy's stub types the arrays of **kwds as bool
    write_atomic(path, lambda f: np.savez_compressed(f, **arrays))  # type: ignore[arg-type]


# --------------------------------------------------------------------------------------- reading
def _open(path: Path):
    try:
        return np.load(path, allow_pickle=False)
    except (OSError, ValueError, zipfile.BadZipFile, EOFError) as exc:
        raise InvalidInput(f"corrupt shard {path}: {type(exc).__name__}: {exc}") from None


def _get(z, path: Path, key: str) -> np.ndarray:
    try:
        return z[key]
    except KeyError:
        raise InvalidInput(f"corrupt shard {path}: missing array {key!r}") from None
    except (OSError, ValueError, zipfile.BadZipFile, EOFError) as exc:
        raise InvalidInput(f"corrupt shard {path}: array {key!r} unreadable ({exc})") from None


def read_shard_summary(path: Path) -> dict[str, np.ndarray]:
    """The small per-episode and coverage arrays of a shard (images are not decompressed)."""
    with _open(path) as z:
        out = {k: _get(z, path, k) for k in SUMMARY_KEYS}
        meta = _get(z, path, "meta")
    try:
        info = json.loads(str(meta))
    except json.JSONDecodeError:
        raise InvalidInput(f"corrupt shard {path}: unreadable meta") from None
    if info.get("format") != FORMAT or info.get("version") != VERSION:
        raise InvalidInput(f"shard {path} has format {info.get('format')} v{info.get('version')}, "
                         f"this code reads {FORMAT} v{VERSION}")
    out["image_shape"] = np.array(info["image_shape"], np.int64)
    return out


def read_shard(path: Path) -> dict[str, np.ndarray]:
    """All arrays of a shard, checked for consistent lengths (ValueError naming the file)."""
    summary = read_shard_summary(path)
    with _open(path) as z:
        arrays = {k: _get(z, path, k) for k in (*OBS_KEYS, *ACT_KEYS)}
    arrays.update(summary)
    lengths = arrays["episode_lengths"]
    n_act, n_obs = int(lengths.sum()), int((lengths + 1).sum())
    for key in OBS_KEYS:
        if len(arrays[key]) != n_obs:
            raise InvalidInput(f"corrupt shard {path}: {key} has {len(arrays[key])} rows, expected {n_obs}")
    for key in ACT_KEYS:
        if len(arrays[key]) != n_act:
            raise InvalidInput(f"corrupt shard {path}: {key} has {len(arrays[key])} rows, expected {n_act}")
    if tuple(arrays["images"].shape[1:]) != tuple(arrays["image_shape"]):
        raise InvalidInput(f"corrupt shard {path}: images of shape {arrays['images'].shape[1:]}")
    return arrays


def list_shards(root: Path) -> list[Path]:
    return sorted(Path(root).glob(SHARD_GLOB))


def dataset_shards(root: Path, _seen: tuple[Path, ...] = ()) -> list[Path]:
    """The shards of a data set: those of the folders its manifest includes, then its own."""
    root = Path(root)
    here = root.resolve()
    if here in _seen:
        raise InvalidInput(f"data folder {root} includes itself (through {MANIFEST} includes)")
    shards: list[Path] = []
    includes = read_manifest(root).get("includes", [])
    if not (isinstance(includes, list) and all(isinstance(r, str) for r in includes)):
        raise InvalidInput(f"{root / MANIFEST}: 'includes' must be a list of folder paths")
    for rel in includes:
        other = root / rel
        if not other.is_dir():
            raise MissingFile(f"{root / MANIFEST} includes {rel}, which is not a folder")
        shards += dataset_shards(other, (*_seen, here))
    return shards + list_shards(root)


def read_manifest(root: Path) -> dict:
    """A data folder's ``dataset.json`` ({} when it has none), or a one-line error."""
    path = Path(root) / MANIFEST
    if not path.is_file():
        return {}
    try:
        data = json.loads(path.read_text())
    except json.JSONDecodeError:
        raise InvalidInput(f"{path} is not valid JSON; delete it or use another --out") from None
    if not isinstance(data, dict):
        raise InvalidInput(f"{path} is not a data set description (a JSON object)")
    return data


# ----------------------------------------------------------------------------- memory-mapped cache
@dataclass(frozen=True)
class EpisodeDataset:
    """Every shard of a data folder, concatenated; ``images`` is a read-only memory map.

    Row layout as in a shard (module docstring), over the whole data set.
    """

    root: Path
    images: np.ndarray
    """uint8 [N_obs, H, W], memory-mapped: the 250x600 data set never has to fit in memory."""
    states: np.ndarray
    """float32 [N_obs, 14]."""
    hull_x: np.ndarray
    """float32 [N_obs]."""
    actions: np.ndarray
    """float32 [N_act, 4]."""
    rewards: np.ndarray
    """float32 [N_act]."""
    episode_lengths: np.ndarray
    """int64 [E]: T_e."""
    episode_ids: np.ndarray
    """int64 [E]."""
    episode_seeds: np.ndarray
    """int64 [E]: the env reset seed of each episode (its course)."""
    episode_policies: np.ndarray
    """str [E]."""
    manifest: dict
    """``dataset.json``: the env config and collect settings that made the data ({} if absent)."""

    @property
    def n_episodes(self) -> int:
        return len(self.episode_lengths)

    @property
    def n_frames(self) -> int:
        return len(self.images)

    @property
    def image_shape(self) -> tuple[int, int]:
        return (int(self.images.shape[1]), int(self.images.shape[2]))

    def offsets(self) -> tuple[np.ndarray, np.ndarray]:
        return episode_offsets(self.episode_lengths)

    def frame_rows(self, episodes: np.ndarray) -> np.ndarray:
        """Observation rows of the given episodes (their frames), in order."""
        obs, _ = self.offsets()
        lengths = self.episode_lengths
        return np.concatenate([np.arange(obs[e], obs[e] + lengths[e] + 1) for e in episodes])

    def episode(self, e: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(states [T+1, 14], images [T+1, H, W], actions [T, 4]) of episode e."""
        obs, act = self.offsets()
        t = int(self.episode_lengths[e])
        o, a = int(obs[e]), int(act[e])
        return self.states[o : o + t + 1], self.images[o : o + t + 1], self.actions[a : a + t]


def _fingerprint(root: Path, shards: list[Path]) -> list[list]:
    # A folder's own shards by name (so a moved folder keeps its cache), included ones by path.
    return [[p.name if p.parent == root else os.path.relpath(p, root), p.stat().st_size,
             p.stat().st_mtime_ns] for p in shards]


def _build_cache(cache: Path, shards: list[Path]) -> None:
    """Decompress every shard once into ``cache/images.npy`` (+ the small arrays), streaming."""
    summaries = [read_shard_summary(p) for p in shards]
    shapes = {tuple(s["image_shape"]) for s in summaries}
    if len(shapes) != 1:
        raise InvalidInput(f"shards in {cache.parent} have different image shapes: {sorted(shapes)}")
    n_obs = sum(int((s["episode_lengths"] + 1).sum()) for s in summaries)
    cache.mkdir(parents=True, exist_ok=True)
    tmp = cache / f".images.{os.getpid()}.npy"
    shape = (n_obs, *(int(v) for v in shapes.pop()))
    images = np.lib.format.open_memmap(tmp, "w+", np.uint8, shape)
    keys = ("states", "hull_x", *ACT_KEYS, *EPISODE_KEYS)  # everything but the images
    parts: dict[str, list[np.ndarray]] = {k: [] for k in keys}
    row = 0
    for path in shards:
        arrays = read_shard(path)
        images[row : row + len(arrays["images"])] = arrays["images"]
        row += len(arrays["images"])
        for key, chunks in parts.items():
            chunks.append(arrays[key])
    images.flush()
    del images
    os.replace(tmp, cache / "images.npy")
    small = {k: np.concatenate(v) for k, v in parts.items()}
    write_atomic(cache / "arrays.npz", lambda f: np.savez(f, **small))  # type: ignore[arg-type]


def open_dataset(root: str | Path) -> EpisodeDataset:
    """Open a data folder; (re)build its cache when the shards changed since it was written."""
    root = Path(root)
    if not root.is_dir():
        raise MissingFile(f"data folder not found: {root} (run `dualm collect` first)")
    shards = dataset_shards(root)
    if not shards:
        raise InvalidInput(f"data folder {root} holds no shards ({SHARD_GLOB}); run `dualm collect`")
    cache, stamp = root / "cache", root / "cache" / "cache.json"
    expected = {"format": FORMAT, "version": VERSION, "shards": _fingerprint(root, shards)}
    current = json.loads(stamp.read_text()) if stamp.is_file() else None
    if current == expected:
        try:
            return _load_cache(root)
        except (OSError, ValueError, zipfile.BadZipFile, EOFError, KeyError):
            pass  # a damaged cache is only a copy: rebuild it from the shards
    stamp.unlink(missing_ok=True)
    _build_cache(cache, shards)
    write_json(stamp, expected)  # written last: it marks the cache complete
    return _load_cache(root)


def _load_cache(root: Path) -> EpisodeDataset:
    cache, manifest = root / "cache", root / MANIFEST
    with np.load(cache / "arrays.npz", allow_pickle=False) as small:
        arrays = {k: small[k] for k in ("states", "hull_x", "actions", "rewards", *EPISODE_KEYS)}
    images = np.load(cache / "images.npy", mmap_mode="r")
    if len(images) != len(arrays["states"]):
        raise InvalidInput("cache images and states disagree")
    return EpisodeDataset(
        root=root,
        images=images,
        states=arrays["states"],
        hull_x=arrays["hull_x"],
        actions=arrays["actions"],
        rewards=arrays["rewards"],
        episode_lengths=arrays["episode_lengths"],
        episode_ids=arrays["episode_ids"],
        episode_seeds=arrays["episode_seeds"],
        episode_policies=arrays["episode_policies"],
        manifest=json.loads(manifest.read_text()) if manifest.is_file() else {},
    )


def split_episodes(n_episodes: int, val_fraction: float, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Seeded split of episode indices into (train, validation); both non-empty when n >= 2."""
    if n_episodes < 2:
        raise InvalidInput(f"need at least 2 episodes for a train/validation split, got {n_episodes}")
    if not 0.0 < val_fraction < 1.0:
        raise InvalidInput(f"val_fraction must be in (0, 1), got {val_fraction}")
    order = np.random.default_rng(seed).permutation(n_episodes)
    n_val = min(max(1, round(val_fraction * n_episodes)), n_episodes - 1)
    return np.sort(order[n_val:]), np.sort(order[:n_val])
