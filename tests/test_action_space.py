"""The PD action space (``PolicyConfig.action_space = "pd"``): the policy's outputs are target
joint angles and a fixed PD loop turns them into torques, in the single policy, the engine, the
config and the wire."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from dualm.common.bundle import load_bundle
from dualm.common.config import ConfigError, PolicyConfig, load_preset
from dualm.common.env import make_env
from dualm.common.options import POLICY_FLAGS
from dualm.common.policy import (
    PD_ANGLES,
    PD_HALF,
    PD_MID,
    DualMPolicy,
    pd_torques,
    policy_shape,
)
from dualm.common.spaces import N_STATE
from dualm.common.wire import RunInfo, WireError, decode, encode
from dualm.worker.engine import evaluate
from dualm.worker.service import _policy_of

SHA = "0" * 64


@pytest.fixture(scope="module")
def bundle(tiny_bundle_path):
    return load_bundle(tiny_bundle_path)


def _state(angles, speeds=(0.0, 0.0, 0.0, 0.0)) -> np.ndarray:
    s = np.zeros(N_STATE, np.float32)
    s[PD_ANGLES], s[PD_ANGLES + 1] = angles, speeds
    return s


def test_the_loop_is_quiet_at_its_target_pushes_towards_it_and_damps_motion():
    zero = np.zeros(4, np.float32)
    assert np.array_equal(pd_torques(zero, _state(PD_MID)), zero)  # at rest on the mid pose
    below = pd_torques(zero, _state(PD_MID - 0.05))
    assert np.all(below > 0) and np.all(below < 1)  # short of the target: towards it, not full
    assert np.all(pd_torques(zero, _state(PD_MID - 1.0)) == 1.0)  # far off: full torque
    assert np.all(pd_torques(zero, _state(PD_MID, speeds=(0.5,) * 4)) < 0)  # moving: braked
    target = np.array([1.0, -1.0, 0.5, 0.0], np.float32)
    assert np.array_equal(pd_torques(target, _state(PD_MID + PD_HALF * target)), zero)


def test_numpy_and_torch_give_every_row_the_same_bits_in_any_batch():
    rng = np.random.default_rng(0)
    targets = np.tanh(rng.normal(size=(8, 4))).astype(np.float32)
    states = rng.normal(size=(8, N_STATE)).astype(np.float32)
    batch = pd_torques(torch.from_numpy(targets), torch.from_numpy(states)).numpy()
    assert batch.dtype == np.float32
    assert np.array_equal(batch, pd_torques(targets, states))
    for i in range(8):
        assert np.array_equal(batch[i], pd_torques(targets[i], states[i]))


def test_a_zero_policy_holds_the_mid_pose_on_flat_ground():
    # The point of the mid pose: CMA-ES's first mean stands instead of folding up.
    env = make_env(load_preset("fast").env)
    obs, _ = env.reset(seed=3, options={"start": "flat"})  # grass only
    for _ in range(300):
        obs, _, terminated, _, _ = env.step(pd_torques(np.zeros(4, np.float32), obs["state"]))
        assert not terminated
    np.testing.assert_allclose(obs["state"][PD_ANGLES], PD_MID, atol=0.1)


def test_the_single_policy_acts_through_the_loop():
    preset = load_preset("fast")
    torque = PolicyConfig(hidden=0)
    pd_shape = policy_shape(dataclasses.replace(torque, action_space="pd"), preset)
    assert pd_shape.n_params == policy_shape(torque, preset).n_params  # the same network
    params = np.random.default_rng(1).normal(0, 0.3, pd_shape.n_params).astype(np.float32)
    walker, plain = DualMPolicy(pd_shape, params), DualMPolicy(policy_shape(torque, preset), params)
    rng = np.random.default_rng(2)
    s, z = rng.normal(size=N_STATE).astype(np.float32), rng.normal(size=16).astype(np.float32)
    h = np.zeros(preset.models.state_hidden, np.float32), np.zeros(preset.models.obs_hidden, np.float32)
    assert np.array_equal(walker.act(s, z, *h), pd_torques(plain.act(s, z, *h), s))


def test_the_engine_runs_the_loop_deterministically_and_not_as_torques(bundle):
    pd = dataclasses.replace(bundle.preset.policy, action_space="pd")
    n = policy_shape(pd, bundle.preset).n_params
    params = np.random.default_rng(4).normal(0, 0.3, (3, n)).astype(np.float32)
    runs = [evaluate(bundle, params, [4, 7], slots=slots, policy=pd, max_episode_steps=60)
            for slots in (1, 3)]
    assert np.array_equal(runs[0].returns, runs[1].returns)
    torque = evaluate(bundle, params, [4, 7], slots=3, policy=bundle.preset.policy,
                      max_episode_steps=60)
    assert not np.array_equal(runs[0].returns, torque.returns)


@pytest.mark.parametrize("bad, match", [
    (dict(action_space="velocity"), "must be one of"),
    (dict(action_space="pd", action_repeat=2), "action_repeat 1"),
    (dict(action_space="pd", base_gait="heuristic"), "base_gait 'none'"),
    (dict(action_space="pd", symmetric=True), "symmetric off"),
])
def test_the_config_refuses_what_the_loop_cannot_run(bad, match):
    with pytest.raises(ConfigError, match=match):
        PolicyConfig(**bad)


def test_the_flag_and_the_run_info_carry_it_to_the_worker():
    assert any(f.flag == "--action-space" for f in POLICY_FLAGS)
    info = RunInfo("r1", "c", SHA, 10, "dualm", 32, 3044, 32, 2, policy_action_space="pd")
    back = decode(encode(info), "run_info")
    assert back == info and _policy_of(back).action_space == "pd"
    assert decode(encode(dataclasses.replace(info, policy_action_space="torque")), "run_info") != info
    with pytest.raises(WireError, match="policy_action_space"):
        decode(encode(dataclasses.replace(info, policy_action_space="velocity")), "run_info")
