"""The mirror-symmetric policy (``PolicyConfig.symmetric``): leg 2 acts on the inputs as leg 1
acts on their mirror image, from half the parameters, in the single policy, the engine, the
config and the wire."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from dualm.common.bundle import load_bundle
from dualm.common.config import ConfigError, PolicyConfig, load_preset
from dualm.common.options import POLICY_FLAGS
from dualm.common.policy import (
    DualMPolicy,
    flatten,
    initial_stds,
    mirror_inputs,
    policy_shape,
    unflatten,
    with_clock,
)
from dualm.common.wire import RunInfo, decode, encode
from dualm.worker.engine import evaluate

SHA = "0" * 64
SWAP_LEGS = [2, 3, 0, 1]  # actions: hip 1, knee 1, hip 2, knee 2


@pytest.fixture(scope="module")
def bundle(tiny_bundle_path):
    return load_bundle(tiny_bundle_path)


def _shapes(policy: PolicyConfig):
    preset = load_preset("fast")
    symmetric = policy_shape(dataclasses.replace(policy, symmetric=True), preset)
    return symmetric, policy_shape(policy, preset)


@pytest.mark.parametrize("policy", [PolicyConfig(), PolicyConfig(hidden=0),
                                    PolicyConfig(hidden=0, clock_period=50)])
def test_a_symmetric_policy_searches_half_the_parameters(policy):
    symmetric, full = _shapes(policy)
    assert symmetric.n_params * 2 == full.n_params  # 3,044 -> 1,522 and 364 -> 182
    p = np.random.default_rng(0).normal(size=symmetric.n_params).astype(np.float32)
    w, reference = unflatten(p, symmetric), unflatten(np.zeros(full.n_params, np.float32), full)
    for got, want in zip(w, reference, strict=True):
        assert got.shape == want.shape and got.dtype == np.float32


def test_the_mirror_swaps_the_legs_moves_the_clock_half_a_period_and_is_an_involution():
    shape, _ = _shapes(PolicyConfig(hidden=0, clock_period=50))
    perm, sign = mirror_inputs(shape)
    x = np.arange(shape.n_in, dtype=np.float32) + 1.0
    mirrored = sign * x[perm]
    assert np.array_equal(mirrored[:4], x[:4])  # hull angle, its speed, vx, vy
    assert np.array_equal(mirrored[4:9], x[9:14]) and np.array_equal(mirrored[9:14], x[4:9])
    assert np.array_equal(mirrored[14:-2], x[14:-2])  # z, h_sm, h_om: their own mirror
    assert np.array_equal(mirrored[-2:], -x[-2:])  # sin, cos half a cycle on
    assert np.array_equal(sign * mirrored[perm], x)


@pytest.mark.parametrize("policy", [PolicyConfig(), PolicyConfig(hidden=0),
                                    PolicyConfig(clock_period=50),
                                    PolicyConfig(hidden=0, lidar=True, clock_period=20)])
def test_leg_two_acts_on_the_inputs_as_leg_one_acts_on_their_mirror(policy):
    shape, _ = _shapes(policy)
    rng = np.random.default_rng(1)
    walker = DualMPolicy(shape, rng.normal(0, 0.3, shape.n_params).astype(np.float32))
    perm, sign = mirror_inputs(shape)
    for _ in range(8):
        x = rng.normal(size=shape.n_in).astype(np.float32)
        np.testing.assert_allclose(walker.act_on(sign * x[perm]), walker.act_on(x)[SWAP_LEGS],
                                   atol=1e-6)


def test_the_engine_runs_a_symmetric_vector_as_its_full_layers_bit_for_bit(bundle):
    symmetric = dataclasses.replace(bundle.preset.policy, symmetric=True)
    shape, full = (policy_shape(p, bundle.preset) for p in (symmetric, bundle.preset.policy))
    rng = np.random.default_rng(2)
    params = rng.normal(0, 0.3, (3, shape.n_params)).astype(np.float32)
    expanded = np.stack([flatten(unflatten(p, shape)) for p in params])
    assert expanded.shape == (3, full.n_params)
    half = evaluate(bundle, params, [4, 7], slots=3, policy=symmetric, max_episode_steps=40)
    whole = evaluate(bundle, expanded, [4, 7], slots=3, policy=bundle.preset.policy,
                     max_episode_steps=40)
    assert np.array_equal(half.returns, whole.returns)


def test_per_block_step_sizes_follow_the_halved_blocks():
    shape, _ = _shapes(PolicyConfig())
    stds = initial_stds(shape, "fan_in", "W2=4")
    assert stds is not None and stds.shape == (shape.n_params,)
    assert np.allclose(stds[-66:-2], 4.0 / np.sqrt(32))  # W2: leg 1's two rows of 32
    assert np.allclose(stds[:1440], 1.0 / np.sqrt(90))  # W1: 16 units x 90 inputs


@pytest.mark.parametrize("bad, match", [
    (dict(hidden=5), "even policy.hidden"),
    (dict(hidden=4, skip=True), "cannot be combined"),
    (dict(hidden=0, base_gait="gated"), "cannot be combined"),
    (dict(hidden=0, expert_gate=8), "cannot be combined"),
])
def test_a_symmetric_policy_refuses_what_it_cannot_mirror(bad, match):
    with pytest.raises(ConfigError, match=match):
        PolicyConfig(symmetric=True, **bad)


def test_new_inputs_are_refused_for_a_symmetric_vector():
    shape, _ = _shapes(PolicyConfig(hidden=0, clock_period=50))
    with pytest.raises(ValueError, match="symmetric"):
        with_clock(np.zeros(shape.n_params - 2, np.float32), shape)


def test_the_flag_and_the_run_info_carry_it():
    assert any(f.flag == "--policy-symmetric" for f in POLICY_FLAGS)
    info = RunInfo("r1", "c", SHA, 10, "dualm", 32, 1522, 32, 2, policy_symmetric=True)
    assert decode(encode(info), "run_info") == info
    assert decode(encode(dataclasses.replace(info, policy_symmetric=False)), "run_info") != info
