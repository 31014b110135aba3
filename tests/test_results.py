"""The committed results reproduce: the evolved policies under results/<preset>/ score, on the
first held-out terrains, exactly the returns committed for this machine's CPU class.

The returns are bit-for-bit functions of (bundle, parameters, seed) on one CPU class (the
engine's fixed kernel blocks, a fresh Box2D world per episode); another class picks other
floating-point kernels and, an episode being chaotic, other returns (`common/numerics.py`).
`results/<preset>/replay.json` holds the references per class; the first is the machine that
wrote `evaluate.json`. A machine of a new class records its own with `tests/replay_reference.py`
(after checking that `dualm evaluate` agrees with the committed statistics), and until then the
digit comparison is skipped with that instruction, while the replay's determinism is still checked.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from replay_reference import (
    EPISODES,
    folder_numerics,
    kept_policies,
    references,
    replay,
    replay_params,
)

from dualm.common.numerics import numerics_class

RESULTS = Path(__file__).resolve().parent.parent / "results"
PRESETS = sorted(p.name for p in RESULTS.glob("*") if (p / "evaluate.json").is_file())


def test_results_are_committed():
    assert "fast" in PRESETS, f"no results/fast/evaluate.json under {RESULTS}"


@pytest.mark.parametrize("preset", PRESETS)
def test_every_replay_reference_covers_the_kept_policies(preset):
    folder = RESULTS / preset
    report = json.loads((folder / "evaluate.json").read_text())
    names = kept_policies(folder, report)
    assert names, f"{folder}: no kept policy of evaluate.json has its .npy beside it"
    refs = references(folder)
    assert refs, f"{folder}/replay.json is missing"
    for cls, returns in refs.items():
        assert sorted(returns) == sorted(names), cls
        assert all(len(r) == EPISODES for r in returns.values()), cls
    # The class that wrote evaluate.json (recorded since it is; before, the first reference):
    # its references are the report's own first returns.
    writer = refs[report["numerics"]] if "numerics" in report else next(iter(refs.values()))
    for name in names:
        assert writer[name] == report["policies"][name]["returns"][:EPISODES], name


@pytest.mark.parametrize("preset", PRESETS)
def test_committed_policies_reproduce_their_held_out_returns(preset):
    folder = RESULTS / preset
    got = replay(folder)
    cls = folder_numerics(folder)
    expected = references(folder).get(cls)
    if expected is None:
        again = replay(folder, episodes=1)
        assert all(again[n] == got[n][:1] for n in got), "the replay is not deterministic here"
        pytest.skip(f"no replay reference for CPU class {cls!r}: check "
                    f"`dualm evaluate {folder}` against evaluate.json, then "
                    f"`python tests/replay_reference.py {folder}`")
    assert got == expected, (
        f"{folder}: the returns differ from the committed ones of CPU class {cls!r}. "
        "Either the numerics changed (then regenerate the committed results), or this machine "
        "differs from the one that recorded them in what the class does not capture "
        "(common/numerics.py): compare `dualm evaluate` with the committed statistics")


BEST = RESULTS / "study" / "linear20" / "LIN_full_s2_mean_28928"
"""The best single policy measured (README, "Does the walker walk?"): a learning-study CMA mean,
a bare ``.npy`` beside its ``dualm evaluate --json`` report rather than a run folder."""
EXPERTS = RESULTS / "study" / "round33" / "experts_mlp32"
"""The best walker without an oracle: that climber, seed 3's pit crosser and a gate on z
(``--expert-gate 32``), scored by ``dualm evaluate`` on the AMD EPYC class."""


def _replay_bare(stem: Path, episodes: int) -> tuple[dict, list[float]]:
    report = json.loads(stem.with_suffix(".test.json").read_text())
    params = {stem.name: np.load(stem.with_suffix(".npy"))}
    return report, replay_params(RESULTS.parent / report["bundle"], report, params,
                                 episodes)[stem.name]


@pytest.mark.parametrize("stem", [BEST, EXPERTS], ids=lambda s: s.name)
def test_the_best_study_policies_reproduce_their_held_out_returns(stem):
    report, got = _replay_bare(stem, EPISODES)
    (entry,) = report["policies"].values()
    here = numerics_class(report.get("encoder_runtime", "torch"))
    if report["numerics"] != here:
        _, again = _replay_bare(stem, 1)
        assert again == got[:1], "the replay is not deterministic here"
        pytest.skip(f"{stem.name} was scored on CPU class {report['numerics']!r}, this is "
                    f"{here!r}: compare `dualm evaluate --params {stem}.npy` by hand")
    assert got == entry["returns"][:EPISODES], (
        f"{stem}: the returns differ from the committed ones; the numerics changed (regenerate "
        "the committed results) or this machine differs in what the CPU class does not capture")
