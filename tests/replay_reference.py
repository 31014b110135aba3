"""Replay references of the committed results, per CPU class (`common/numerics.py`).

`tests/test_results.py` replays the first episodes of every kept policy under `results/<name>/`
and compares the returns digit for digit with the references of this machine's CPU class in
`results/<name>/replay.json`. The digits are CPU-class specific, so a machine of a class with no
reference adds its own, after checking that its statistics agree with the committed report:

    .venv/bin/python tests/replay_reference.py results/fast results/paper results/make-run
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np

from dualm.common.atomic import write_atomic
from dualm.common.bundle import load_bundle
from dualm.common.config import PolicyConfig
from dualm.common.numerics import numerics_class
from dualm.worker.engine import EpisodeTask, RolloutEngine

EPISODES = 3
"""Episodes replayed per policy: the first held-out seeds of its `evaluate.json`."""


def folder_numerics(folder: Path) -> str:
    """The CPU class of a results folder's replays: this machine's, for its bundle's encoder
    runtime (``vae.runtime``)."""
    return numerics_class(load_bundle(folder / "bundle.pt").preset.vae.runtime)


def kept_policies(folder: Path, report: dict) -> list[str]:
    return [n for n in ("validated", "mean", "best")
            if n in report["policies"] and (folder / f"{n}_params.npy").is_file()]


def replay_params(bundle_path: Path, report: dict, params: dict[str, np.ndarray],
                  episodes: int) -> dict[str, list[float]]:
    """Name -> returns of those parameters on the first ``episodes`` seeds of a `dualm evaluate`
    report (its policy settings), full episodes, on this machine."""
    engine = RolloutEngine(load_bundle(bundle_path), PolicyConfig(**report["policy"]),
                           slots=episodes)
    seeds = report["seeds"][:episodes]
    return {name: [r.episode_return for r in engine.run(
                [EpisodeTask(i, p, s, full=True) for i, s in enumerate(seeds)])]
            for name, p in params.items()}


def replay(folder: Path, episodes: int = EPISODES) -> dict[str, list[float]]:
    """Policy name -> returns of its first ``episodes`` held-out episodes, on this machine."""
    report = json.loads((folder / "evaluate.json").read_text())
    params = {n: np.load(folder / f"{n}_params.npy") for n in kept_policies(folder, report)}
    return replay_params(folder / "bundle.pt", report, params, episodes)


def references(folder: Path) -> dict[str, dict[str, list[float]]]:
    """CPU class -> policy name -> returns, as committed."""
    path = folder / "replay.json"
    return json.loads(path.read_text())["classes"] if path.is_file() else {}


def record(folder: Path, force: bool = False) -> None:
    path = folder / "replay.json"
    data = json.loads(path.read_text()) if path.is_file() else {"episodes": EPISODES, "classes": {}}
    cls = folder_numerics(folder)
    if cls in data["classes"] and not force:
        # Re-recording would turn a failing replay (changed numerics) into a passing one.
        raise SystemExit(f"{path} already has CPU class {cls!r}; --force replaces it "
                         "(only after regenerating the committed results)")
    data["classes"][cls] = replay(folder, data["episodes"])
    write_atomic(path, (json.dumps(data, indent=2) + "\n").encode())
    print(f"{path}: {cls}: {data['classes'][cls]}")


if __name__ == "__main__":
    args = sys.argv[1:]
    for arg in args:
        if arg != "--force":
            record(Path(arg), force="--force" in args)
