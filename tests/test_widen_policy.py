"""`benchmarks/widen_policy.py`: each way of growing an evolved linear policy writes what the
library's functions give (same walker, new zero-weight inputs or paths), and a request to grow
nothing is refused with one line."""

from __future__ import annotations

import dataclasses
import runpy
import sys
from pathlib import Path

import numpy as np
import pytest

from dualm.common.config import PolicyConfig, load_preset
from dualm.common.policy import policy_shape, widened_linear, with_clock, with_gate, with_lidar

SCRIPT = Path(__file__).resolve().parents[1] / "benchmarks" / "widen_policy.py"


@pytest.fixture
def linear(tmp_path):
    plain = policy_shape(PolicyConfig(hidden=0), load_preset("fast"))
    params = np.random.default_rng(7).normal(size=plain.n_params).astype(np.float32)
    np.save(tmp_path / "lin.npy", params)
    return params


def _widen(tmp_path, bundle, monkeypatch, *flags: str) -> np.ndarray:
    out = tmp_path / "out.npy"
    monkeypatch.setattr(sys, "argv", [str(SCRIPT), str(tmp_path / "lin.npy"), "--bundle",
                                      str(bundle), "--out", str(out), *flags])
    runpy.run_path(str(SCRIPT), run_name="__main__")
    return np.load(out)


def test_add_clock_gives_an_evolved_linear_walker_the_clock(tmp_path, tiny_bundle_path, monkeypatch,
                                                           linear):
    got = _widen(tmp_path, tiny_bundle_path, monkeypatch, "--policy-hidden", "0", "--add-clock", "50")
    timed = policy_shape(PolicyConfig(hidden=0, clock_period=50), load_preset("fast"))
    assert np.array_equal(got, with_clock(linear, timed))
    with pytest.raises(SystemExit, match="--add-clock must be a period of 2 steps or more"):
        _widen(tmp_path, tiny_bundle_path, monkeypatch, "--policy-hidden", "0", "--add-clock", "1")


def test_add_lidar_then_clock_keeps_the_clock_last(tmp_path, tiny_bundle_path, monkeypatch, linear):
    got = _widen(tmp_path, tiny_bundle_path, monkeypatch, "--policy-hidden", "0", "--add-lidar",
                 "--add-clock", "40")
    preset = load_preset("fast")
    sighted = with_lidar(linear, policy_shape(PolicyConfig(hidden=0, lidar=True), preset))
    both = policy_shape(PolicyConfig(hidden=0, lidar=True, clock_period=40), preset)
    assert np.array_equal(got, with_clock(sighted, both))


def test_hidden_layer_and_gate(tmp_path, tiny_bundle_path, monkeypatch, linear):
    preset = load_preset("fast")
    got = _widen(tmp_path, tiny_bundle_path, monkeypatch, "--policy-hidden", "8", "--seed", "3")
    skip = policy_shape(PolicyConfig(hidden=8, skip=True), preset)
    assert np.array_equal(got, widened_linear(linear, skip, 3))
    got = _widen(tmp_path, tiny_bundle_path, monkeypatch, "--policy-hidden", "0", "--gate-bias", "-4")
    gated = policy_shape(PolicyConfig(hidden=0, base_gait="gated"), preset)
    assert np.array_equal(got, with_gate(linear, gated, -4.0))
    assert got.size == gated.n_params
    assert dataclasses.replace(gated, gate=False).n_params == linear.size


def test_refusals(tmp_path, tiny_bundle_path, monkeypatch, linear):
    with pytest.raises(SystemExit, match="nothing to grow"):
        _widen(tmp_path, tiny_bundle_path, monkeypatch, "--policy-hidden", "0")
    with pytest.raises(SystemExit, match="--add-lidar is for a policy without the lidar"):
        _widen(tmp_path, tiny_bundle_path, monkeypatch, "--policy-hidden", "0", "--add-lidar",
               "--lidar")
    with pytest.raises(SystemExit, match="--add-clock is for a policy without a clock"):
        _widen(tmp_path, tiny_bundle_path, monkeypatch, "--policy-hidden", "0", "--add-clock",
               "50", "--clock-period", "50")
