"""Atomic, exact checkpoints of an evolution run (``runs/<run>/checkpoints/gen-NNNNNN.ckpt``).

A checkpoint is taken at every generation boundary (after ``tell``, before the next ``ask``) and
holds everything a resumed coordinator needs to continue as if it had never stopped:

* the pickled evolution state (pycma's strategy *with its own RNG*, best-so-far bookkeeping);
* numpy's global RNG state (nothing here draws from it, but a library might: restoring it costs
  nothing and closes that gap);
* the run identity (bundle sha256, policy, CMA settings, episode settings, seed): a resume under
  any other identity is refused with a one-line message naming the first difference;
* ``partial``: results already received for the generation in progress, written by the final
  checkpoint on SIGINT/SIGTERM/time budget, so a resumed run does not recompute them.

Files are written to a temp file, fsynced and renamed over the target (and the directory fsynced),
so a ``kill -9`` at any instant leaves either the old or the new checkpoint, never half of one.
The last ``keep`` checkpoints are kept.

A file is ``MAGIC`` + the sha256 of the payload + the payload (a pickle of the fields). The
checksum is verified before anything is unpickled: a torn or bit-flipped file is refused with one
line, and :func:`latest_good_checkpoint` falls back to the newest older one that verifies. The
payload is a pickle (pycma's strategy object has no other complete serialisation), so a
checkpoint is trusted input: only load checkpoints this project wrote (``docs/ARCHITECTURE.md``).
The pycma version that wrote it is recorded, and a resume under another version that cannot
unpickle it is refused naming both versions.
"""

from __future__ import annotations

import hashlib
import logging
import pickle
import re
from dataclasses import MISSING, dataclass, field, fields
from pathlib import Path
from typing import Any

import numpy as np

from dualm.common.atomic import write_atomic
from dualm.common.config import STALL_PROGRESS_1CM
from dualm.common.errors import InvalidInput
from dualm.common.wire import TaskKey
from dualm.coordinator.generation import Partial

FORMAT = "dualm-checkpoint/3"
MAGIC = b"DUALM-CKPT\n"
log = logging.getLogger("dualm.checkpoint")
_NAME = re.compile(r"^gen-(\d{6,})\.ckpt$")


class CheckpointError(InvalidInput):
    """A checkpoint that cannot be used; the message says which file and why."""


@dataclass(frozen=True)
class RunIdentity:
    """What must be equal between a checkpoint and the run resuming it."""

    bundle_sha256: str
    n_params: int
    policy_kind: str
    policy_hidden: int
    popsize: int
    sigma0: float
    episodes: int
    cma: str
    seed: int
    max_episode_steps: int | None
    early_stop_steps: int | None
    stall_progress: float = STALL_PROGRESS_1CM  # checkpoints from before the field: 1 cm
    policy_standardise: bool = False
    init_scale: str = "uniform"
    obstacle_starts: float = 0.0
    flat_starts: float = 0.0
    flat_starts_until: int = 0
    pit_starts: float = 0.0
    obstacle_scale: float = 1.0
    obstacle_scale_until: int = 0
    train_fall_penalty: float = -10.0
    train_stall_penalty: float = 0.0
    train_step_cost: float = 0.0
    train_torque_cost: float = 0.0
    mean_norm_bound: float = 0.0
    train_weight_cost: float = 0.0
    held_out_every: int = 0
    held_out_episodes: int = 16
    mirrored: bool = False
    rank_mu_rate: float = 1.0
    block_sigma: str = ""
    policy_base_gait: str = "none"
    policy_lidar: bool = False
    policy_skip: bool = False
    policy_action_repeat: int = 1
    policy_expert_gate: int = 0
    policy_clock_period: int = 0
    policy_symmetric: bool = False
    policy_action_space: str = "torque"
    x0_sha256: str = ""
    """sha256 of the ``--x0`` file the search started from ("": zeros)."""

    def to_dict(self) -> dict[str, Any]:
        return dict(self.__dict__)

    def first_difference(self, other: dict[str, Any]) -> str | None:
        """'name: saved X, now Y' for the first field that differs, or None."""
        # A setting newer than the checkpoint was, when it was written, its default behaviour.
        defaults = {f.name: f.default for f in fields(self) if f.default is not MISSING}
        for name, now in self.to_dict().items():
            saved = other.get(name, defaults.get(name, "<missing>"))
            if saved != now:
                was = repr(saved) if name in other else f"absent (default {saved!r})"
                return f"{name} was {was} in the checkpoint, is {now!r} now"
        return None


@dataclass
class Checkpoint:
    """One generation boundary of a run."""

    run: str
    identity: dict[str, Any]
    generation: int
    """Generations completed (the next one to ask)."""
    evolution_state: bytes
    numpy_rng_state: Any
    best_return: float
    best_params: np.ndarray | None
    best_generation: int
    elapsed_s: float
    """Coordinator wall time over all invocations up to this checkpoint."""
    evaluations: int
    """Episodes accepted over all generations up to this checkpoint."""
    partial: Partial = field(default_factory=dict)
    """(return, steps, fell, distance, stalled, effort) of tasks of generation ``generation``
    already received (:func:`current_partial` reads older checkpoints' form)."""
    best_validated: float = float("-inf")
    """Best held-out (validation) score of a CMA mean so far (``validated_params.npy``)."""
    numerics: tuple[str, ...] = ()
    """CPU classes (``common.numerics``) of the workers that asked for tasks so far: a resume on
    another class warns that it will not continue bit for bit. () in older checkpoints (a
    coordinator older than this field refuses these checkpoints: "wrong fields")."""
    cma_version: str = field(default_factory=lambda: _cma_version())
    """pycma version whose strategy object ``evolution_state`` pickles."""
    format: str = FORMAT


def restore_evolution(ckpt: Checkpoint, path: Path, n_params: int, cfg):
    """The checkpoint's CMA-ES, or a one-line refusal naming both pycma versions when the
    strategy object pickled by another version does not load under this one."""
    from dualm.coordinator.evolution import Evolution

    try:
        return Evolution.from_state_bytes(ckpt.evolution_state, n_params, cfg)
    except Exception as exc:  # unpickling another version's object raises many types
        now = _cma_version()
        if ckpt.cma_version == now:
            raise
        raise CheckpointError(f"cannot resume from {path}: its CMA-ES state was written by pycma "
                              f"{ckpt.cma_version} and does not load under pycma {now} "
                              f"({type(exc).__name__}); resume with pycma {ckpt.cma_version}") from None


def _cma_version() -> str:
    import cma

    return str(cma.__version__)


def checkpoint_dir(run_dir: str | Path) -> Path:
    return Path(run_dir) / "checkpoints"


def list_checkpoints(run_dir: str | Path) -> list[tuple[int, Path]]:
    """(generation, path) of every checkpoint in the run directory, oldest first."""
    d = checkpoint_dir(run_dir)
    if not d.is_dir():
        return []
    found = []
    for p in d.iterdir():
        m = _NAME.match(p.name)
        if m:
            found.append((int(m.group(1)), p))
    return sorted(found)


def latest_checkpoint(run_dir: str | Path) -> Path | None:
    found = list_checkpoints(run_dir)
    return found[-1][1] if found else None


def save_checkpoint(run_dir: str | Path, ckpt: Checkpoint, keep: int = 3) -> Path:
    """Write ``ckpt`` atomically as ``gen-<generation>.ckpt``; prune all but the last ``keep``."""
    path = checkpoint_dir(run_dir) / f"gen-{ckpt.generation:06d}.ckpt"
    payload = pickle.dumps(ckpt.__dict__, protocol=pickle.HIGHEST_PROTOCOL)
    write_atomic(path, MAGIC + hashlib.sha256(payload).hexdigest().encode() + b"\n" + payload)
    for _, old in list_checkpoints(run_dir)[:-keep] if keep > 0 else []:
        old.unlink(missing_ok=True)
    return path


def load_checkpoint(path: str | Path) -> Checkpoint:
    """Read a checkpoint file (CheckpointError naming the file when it is not one)."""
    path = Path(path)
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise CheckpointError(f"checkpoint {path}: not found") from None
    payload = _verified_payload(data, path)
    try:
        state = pickle.loads(payload)
    except Exception as exc:  # a verified payload that does not unpickle
        raise CheckpointError(f"checkpoint {path}: unreadable ({type(exc).__name__}: "
                              f"{str(exc)[:80]})") from None
    if not isinstance(state, dict) or state.get("format") != FORMAT:
        raise CheckpointError(f"checkpoint {path}: not a {FORMAT} file")
    try:
        ckpt = Checkpoint(**state)
    except TypeError as exc:
        raise CheckpointError(f"checkpoint {path}: wrong fields ({exc})") from None
    ckpt.partial = current_partial(ckpt.partial)
    return ckpt


def current_partial(partial: dict[TaskKey, tuple]) -> Partial:
    """A checkpoint's partial results in today's form: checkpoints written before results said
    whether the stall rule ended them hold (return, steps, fell, distance), none stalled; those
    written before results carried the motor effort lack it (0: the cost was not there)."""
    older = {4: (False, 0.0), 5: (0.0,)}
    return {k: (*v, *older.get(len(v), ())) for k, v in partial.items()}


def _verified_payload(data: bytes, path: Path) -> bytes:
    """The payload after MAGIC and its sha256, checked; CheckpointError for anything else."""
    header = len(MAGIC) + 64 + 1
    if not data.startswith(MAGIC) or len(data) < header:
        raise CheckpointError(f"checkpoint {path}: unreadable (not a {FORMAT} file, or torn)")
    digest, payload = data[len(MAGIC):header - 1], data[header:]
    if hashlib.sha256(payload).hexdigest().encode() != digest:
        raise CheckpointError(f"checkpoint {path}: checksum mismatch (torn or damaged file)")
    return payload


def latest_good_checkpoint(run_dir: str | Path) -> tuple[Path, Checkpoint] | None:
    """The newest checkpoint that verifies and loads, skipping (with a one-line warning each)
    newer ones that are torn or damaged; None when there is no checkpoint at all. Raises the
    newest file's error when none is usable."""
    found = list_checkpoints(run_dir)
    first_error: CheckpointError | None = None
    for _, path in reversed(found):
        try:
            return path, load_checkpoint(path)
        except CheckpointError as exc:
            log.warning("%s; falling back to the previous checkpoint", exc)
            first_error = first_error or exc
    if first_error is not None:
        raise first_error
    return None


def check_resumable(ckpt: Checkpoint, path: Path, run: str, identity: RunIdentity) -> None:
    """Refuse (one line) a checkpoint of another run, bundle or configuration."""
    if ckpt.run != run:
        raise CheckpointError(f"cannot resume from {path}: it belongs to run {ckpt.run!r}, not {run!r}")
    diff = identity.first_difference(ckpt.identity)
    if diff is not None:
        raise CheckpointError(
            f"cannot resume from {path}: {diff}; resume with the same bundle and settings, "
            "or start a new --run"
        )
