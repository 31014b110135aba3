"""A run directory, ``<runs_dir>/<run>/``, and every file in it; one type owns them all.

    run.json                 the run's effective settings (what ``--resume`` reads back)
    generations.jsonl        one GenerationSummary per line (fsynced; a resume drops the lines
                             written after the checkpoint it resumes from)
    checkpoints/gen-*.ckpt   exact, checksummed resume points (``coordinator/checkpoint.py``)
    mean_params.npy/.json    the CMA mean after the last generation
    best_params.npy/.json    the best candidate so far (selection-biased: a yardstick only)
    validated_params.npy/.json  the CMA mean that scored best on the validation terrains
    .lock                    held by the live coordinator (``coordinator/run_lock.py``)

Every write is crash-safe (``common/atomic.py``) or, for the jsonl, an fsynced append whose torn
last line a reader skips. In ``common/`` because two roles use it: the coordinator writes a run
directory, `dualm evaluate` (and the Table I harness) read one.
"""

from __future__ import annotations

import hashlib
import io
import json
import os
from pathlib import Path
from typing import Any

import numpy as np

from dualm.common.atomic import write_atomic
from dualm.common.errors import InvalidInput, MissingFile

POLICIES = ("validated", "mean", "best")
"""The parameter vectors a run keeps, in the order `dualm evaluate` reports them."""


class RunDir:
    def __init__(self, path: str | Path):
        self.path = Path(path)

    @property
    def history_path(self) -> Path:
        return self.path / "generations.jsonl"

    # -- settings ---------------------------------------------------------------------------------
    def write_settings(self, settings: dict[str, Any]) -> None:
        self.path.mkdir(parents=True, exist_ok=True)
        write_atomic(self.path / "run.json", json.dumps(settings, indent=2).encode())

    def settings(self) -> dict[str, Any] | None:
        """run.json, or None when the run has none; InvalidInput if it is not JSON."""
        path = self.path / "run.json"
        if not path.is_file():
            return None
        try:
            data = json.loads(path.read_text())
        except json.JSONDecodeError as exc:
            raise InvalidInput(f"{path} is not a readable run description ({exc})") from None
        if not isinstance(data, dict):
            raise InvalidInput(f"{path} is not a readable run description (not a table)")
        return data

    # -- history ----------------------------------------------------------------------------------
    def append_summary(self, row: dict[str, Any]) -> None:
        with open(self.history_path, "a") as f:
            f.write(json.dumps(row) + "\n")
            f.flush()
            os.fsync(f.fileno())

    def truncate_history(self, generation: int) -> None:
        """Drop lines of generations >= ``generation`` (written after the checkpoint resumed from)."""
        if not self.history_path.is_file():
            return
        keep = []
        for line in self.history_path.read_text().splitlines():
            try:
                if json.loads(line).get("generation", -1) < generation:
                    keep.append(line)
            except json.JSONDecodeError:
                continue  # a line torn by kill -9
        write_atomic(self.history_path, ("\n".join(keep) + "\n" if keep else "").encode())

    # -- policies ---------------------------------------------------------------------------------
    def save_policy(self, name: str, params: np.ndarray, generation: int, **extra: float) -> None:
        """``<name>_params.npy`` and, beside it, the generation it comes from (and ``extra``)."""
        buf = io.BytesIO()
        np.save(buf, np.asarray(params))
        write_atomic(self.path / f"{name}_params.npy", buf.getvalue())
        write_atomic(self.path / f"{name}_params.json",
                     json.dumps({"generation": generation, **extra}).encode())

    def policy(self, name: str) -> tuple[np.ndarray, dict[str, Any]] | None:
        """(parameters, their sidecar) of a kept policy, or None if the run has none of it."""
        path = self.path / f"{name}_params.npy"
        if not path.is_file():
            return None
        params = load_params(path)
        try:
            side = json.loads((self.path / f"{name}_params.json").read_text())
        except (OSError, ValueError):
            side = {}
        return params, side if isinstance(side, dict) else {}


def load_params(path: str | Path) -> np.ndarray:
    """A policy parameter vector from a .npy file (a 1-D float array), or a one-line error."""
    p = Path(path)
    if not p.is_file():
        raise MissingFile(f"parameter file not found: {p}")
    try:
        arr = np.load(p, allow_pickle=False)
    except (ValueError, OSError) as exc:
        raise InvalidInput(f"{p} is not a .npy parameter vector ({exc})") from None
    if arr.ndim != 1 or not np.issubdtype(arr.dtype, np.floating):
        raise InvalidInput(f"{p}: a policy parameter vector is a 1-D float array, got "
                           f"{arr.dtype} of shape {arr.shape}")
    return arr


def file_sha256(path: str | Path) -> str:
    """sha256 of a file's bytes (a parameter file named in a run's identity or a data manifest)."""
    p = Path(path)
    if not p.is_file():
        raise MissingFile(f"file not found: {p}")
    return hashlib.sha256(p.read_bytes()).hexdigest()
