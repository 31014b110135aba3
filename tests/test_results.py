"""The committed results reproduce: the evolved policies under results/<preset>/ score, on the
first held-out terrains, exactly the returns their committed `dualm evaluate --json` report holds.

The returns are bit-for-bit functions of (bundle, parameters, seed) on a given CPU type (the
engine's fixed kernel blocks, a fresh Box2D world per episode); a different CPU may pick other
floating-point kernels, and then only the statistics, not the digits, would match.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from dualm.common.bundle import load_bundle
from dualm.common.config import PolicyConfig
from dualm.worker.engine import EpisodeTask, RolloutEngine

RESULTS = Path(__file__).resolve().parent.parent / "results"
PRESETS = sorted(p.name for p in RESULTS.glob("*") if (p / "evaluate.json").is_file())
EPISODES = 3


def test_results_are_committed():
    assert "fast" in PRESETS, f"no results/fast/evaluate.json under {RESULTS}"


@pytest.mark.parametrize("preset", PRESETS)
def test_committed_policies_reproduce_their_held_out_returns(preset):
    folder = RESULTS / preset
    report = json.loads((folder / "evaluate.json").read_text())
    bundle = load_bundle(folder / "bundle.pt")
    policy = PolicyConfig(**report["policy"])
    engine = RolloutEngine(bundle, policy, slots=EPISODES)
    names = [n for n in ("validated", "mean", "best")
             if n in report["policies"] and (folder / f"{n}_params.npy").is_file()]
    assert names, f"{folder}: no kept policy of evaluate.json has its .npy beside it"
    for name in names:
        params = np.load(folder / f"{name}_params.npy")
        seeds = report["seeds"][:EPISODES]
        got = engine.run([EpisodeTask(i, params, s, full=True) for i, s in enumerate(seeds)])
        assert [r.episode_return for r in got] == report["policies"][name]["returns"][:EPISODES], name
