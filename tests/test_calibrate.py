"""The slot-count calibration measures the run's own workload and keeps one choice per policy."""

from __future__ import annotations

import json

import pytest

from dualm.common.bundle import load_bundle
from dualm.common.config import PolicyConfig
from dualm.worker import calibrate


@pytest.fixture(scope="module")
def bundle(tiny_bundle_path):
    return load_bundle(tiny_bundle_path)


def test_the_measurement_runs_the_given_policy(bundle, monkeypatch):
    """A linear policy with held actions is what runs (its parameter count), and it steps."""
    from dualm.worker import engine as engine_mod

    built = []
    real = engine_mod.RolloutEngine

    def recording(*args, **kwargs):
        built.append(real(*args, **kwargs))
        return built[-1]

    monkeypatch.setattr(engine_mod, "RolloutEngine", recording)
    linear = PolicyConfig(hidden=0, action_repeat=2)
    rate = calibrate.steps_per_second(bundle, slots=2, seconds=0.2, policy=linear)
    assert rate > 0
    assert built[0].n_params == 4 * built[0].shape.n_in + 4  # tanh(W x + b), 4 actions
    assert built[0].action_repeat == 2
    # The choice's workload: a generation's tasks, every one run to its end, tail included.
    steps, wall = calibrate.generation_run(bundle, slots=2, tasks=3, policy=linear)
    assert steps > 0 and wall > 0 and built[1].n_params == built[0].n_params
    assert built[1].live == 0 and built[1].free_slots == 2


def test_choices_are_kept_per_policy(bundle, tmp_path, monkeypatch):
    """A choice measured at K = 1 is not reused at K = 2 (where the optimum may lie elsewhere);
    each policy's choice is measured once and kept beside the others."""
    measured = []

    def fake_rate(bundle, slots, tasks=0, seed=0, policy=None):
        measured.append((slots, policy))
        k = policy.action_repeat if policy else 1
        return {8: 3.0, 16: 2.0, 32: 1.0}[slots] if k > 1 else float(slots)  # K=1: 32, K=2: 8

    monkeypatch.setattr(calibrate, "generation_rate", fake_rate)
    cache = tmp_path / "b.slots.json"
    k1, k2 = PolicyConfig(hidden=0), PolicyConfig(hidden=0, action_repeat=2)
    assert calibrate.cached_fastest_slots(bundle, cache, "cpu-x", k1)[0] == 32
    assert calibrate.cached_fastest_slots(bundle, cache, "cpu-x", k2)[0] == 8
    assert len(measured) == 6
    assert calibrate.cached_fastest_slots(bundle, cache, "cpu-x", k1) == (32, None)  # kept
    assert calibrate.cached_fastest_slots(bundle, cache, "cpu-x", k2) == (8, None)
    assert len(measured) == 6
    assert len(json.loads(cache.read_text())["choices"]) == 2
    # Another CPU class measures afresh; so does an unreadable or old-layout cache.
    best, rates = calibrate.cached_fastest_slots(bundle, cache, "cpu-y", k2)
    assert (best, rates) == (8, {8: 3.0, 16: 2.0, 32: 1.0}) and len(measured) == 9
    measured_by_window = json.dumps({"numerics": "cpu-y", "choices": {  # before METHOD
        calibrate.workload(k1): {"slots": 16, "rates": {}}}})
    for stale in ("{not json", json.dumps({"numerics": "cpu-y", "slots": 16}), measured_by_window):
        cache.write_text(stale)
        assert calibrate.cached_fastest_slots(bundle, cache, "cpu-y", k1) == (32, {8: 8.0, 16: 16.0,
                                                                                  32: 32.0})
    assert len(measured) == 18
    # The preset's own policy (no run given) is a workload of its own.
    assert calibrate.cached_fastest_slots(bundle, cache, "cpu-y")[1] is not None
    assert len(json.loads(cache.read_text())["choices"]) == 2


def test_dualm_up_calibrates_for_the_policy_its_coordinator_will_run(tiny_bundle_path):
    from dualm.coordinator import up

    cfg = up.UpConfig(bundle=str(tiny_bundle_path), preset="fast",
                      coordinator_args=("--policy-hidden", "0", "--action-repeat", "2"))
    policy = up._run_policy(cfg, ["--bundle", str(tiny_bundle_path)])
    assert (policy.hidden, policy.action_repeat) == (0, 2)
    preset = up._run_policy(up.UpConfig(bundle=str(tiny_bundle_path)),
                            ["--bundle", str(tiny_bundle_path)])
    assert preset == load_bundle(tiny_bundle_path).preset.policy  # no flags: the preset's policy


def test_dualm_up_measures_once_and_then_reads_the_workers_cache(tiny_bundle_path, tmp_path,
                                                                  monkeypatch, capsys):
    """A second `dualm up` (a restart, a resume) on the same bundle, CPU class and policy reuses
    the choice from the file a ``--slots auto`` worker reads, instead of measuring again."""
    from dualm.coordinator import up

    measured = []

    def fake_rate(bundle, slots, tasks=0, seed=0, policy=None):
        measured.append(slots)
        return {8: 1.0, 16: 3.0, 32: 2.0}[slots]

    monkeypatch.setattr(calibrate, "generation_rate", fake_rate)
    policy = PolicyConfig(hidden=0)
    assert up._measured_slots(str(tiny_bundle_path), policy, str(tmp_path)) == 16
    assert "measured here by slot count: 8: 1, 16: 3, 32: 2" in capsys.readouterr().err
    assert up._measured_slots(str(tiny_bundle_path), policy, str(tmp_path)) == 16
    err = capsys.readouterr().err
    assert len(measured) == 3 and "measured before" in err and "delete it" in err
    sha = load_bundle(tiny_bundle_path).sha256
    assert (tmp_path / f"{sha}.slots.json").is_file()  # the workers' own cache file
