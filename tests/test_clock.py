"""The policy's clock inputs (``PolicyConfig.clock_period``): sin and cos of the episode's phase,
appended last to the policy's inputs, in the engine, the single-episode policy and the wire."""

from __future__ import annotations

import dataclasses
import math

import msgpack
import numpy as np
import pytest

from dualm.common.bundle import load_bundle
from dualm.common.config import ConfigError, PolicyConfig, load_preset
from dualm.common.policy import (
    DualMPolicy,
    clock_inputs,
    flatten,
    policy_shape,
    unflatten,
    with_clock,
    with_lidar,
)
from dualm.common.wire import RunInfo, WireError, decode, encode
from dualm.worker.engine import EpisodeTask, RolloutEngine, evaluate

T = 8  # a short period: a few steps show whole cycles
STEPS = 40
SHA = "0" * 64


@pytest.fixture(scope="module")
def bundle(tiny_bundle_path):
    return load_bundle(tiny_bundle_path)


def test_the_clock_is_two_inputs_whose_phase_repeats_every_period():
    preset = load_preset("fast")
    plain = policy_shape(PolicyConfig(hidden=0), preset)
    timed = policy_shape(PolicyConfig(hidden=0, clock_period=T), preset)
    assert timed.n_in == plain.n_in + 2 and timed.n_params == plain.n_params + 2 * 4
    assert clock_inputs(0, T) == (0.0, 1.0)
    s, c = clock_inputs(T // 4, T)
    assert s == pytest.approx(1.0) and c == pytest.approx(0.0, abs=1e-12)
    assert all(clock_inputs(t, T) == clock_inputs(t + 5 * T, T) for t in range(T))
    assert math.isclose(clock_inputs(25, 50)[1], -1.0)  # half a cycle


@pytest.mark.parametrize("bad", [1, -3, 2001])
def test_a_clock_period_out_of_range_is_refused_by_name(bad):
    with pytest.raises(ConfigError, match="clock_period"):
        PolicyConfig(clock_period=bad)


def test_the_clock_cannot_be_standardised_with_statistics_measured_without_it():
    with pytest.raises(ConfigError, match="clock_period and policy.standardise_inputs"):
        PolicyConfig(clock_period=T, standardise_inputs=True)


def test_the_single_policy_reads_the_clock_last_and_only_where_it_has_one():
    shape = policy_shape(PolicyConfig(clock_period=T), load_preset("fast"))
    rng = np.random.default_rng(0)
    policy = DualMPolicy(shape, rng.normal(size=shape.n_params).astype(np.float32))
    s, z, h_sm, h_om = (rng.normal(size=n) for n in (14, 16, 28, 32))
    w = policy.weights
    x = np.concatenate([s, z, h_sm, h_om, clock_inputs(3, T)]).astype(np.float32)
    expected = np.tanh(w.w2 @ np.tanh(w.w1 @ x + w.b1) + w.b2)
    np.testing.assert_allclose(policy.act(s, z, h_sm, h_om, t=3), expected, rtol=1e-6)
    with pytest.raises(ValueError, match="needs the episode's step"):
        policy.act(s, z, h_sm, h_om)
    plain = policy_shape(PolicyConfig(), load_preset("fast"))
    with pytest.raises(ValueError, match="has no clock"):
        DualMPolicy(plain, np.zeros(plain.n_params, np.float32)).act(s, z, h_sm, h_om, t=3)


def test_zero_clock_weights_replay_the_walker_without_a_clock_bit_for_bit(bundle):
    plain = dataclasses.replace(bundle.preset.policy, hidden=0)
    timed = dataclasses.replace(plain, clock_period=T)
    rng = np.random.default_rng(1)
    params = rng.normal(0, 0.3, (3, policy_shape(plain, bundle.preset).n_params)).astype(np.float32)
    wide = np.stack([with_clock(p, policy_shape(timed, bundle.preset)) for p in params])
    before = evaluate(bundle, params, [4, 7], slots=3, policy=plain, max_episode_steps=STEPS)
    after = evaluate(bundle, wide, [4, 7], slots=3, policy=timed, max_episode_steps=STEPS)
    assert np.array_equal(before.returns, after.returns)


def test_the_lidar_goes_in_before_the_clock():
    preset = load_preset("fast")
    timed = policy_shape(PolicyConfig(hidden=0, clock_period=T), preset)
    both = policy_shape(PolicyConfig(hidden=0, clock_period=T, lidar=True), preset)
    params = np.random.default_rng(2).normal(size=timed.n_params).astype(np.float32)
    w, wide = unflatten(params, timed), unflatten(with_lidar(params, both), both)
    assert np.array_equal(wide.w1[:, -2:], w.w1[:, -2:])  # the clock stays last
    assert not wide.w1[:, -12:-2].any()  # the lidar's zero columns before it
    assert np.array_equal(wide.w1[:, :-12], w.w1[:, :-2])


class _Recorder(RolloutEngine):
    """Keeps slot 0's episode step, clock inputs and action at every step it decides."""

    def _act(self, rows, live, features):
        slot = self._slots[0]
        assert slot is not None
        actions = super()._act(rows, live, features)  # writes the deciding rows' clock
        self.seen.append((slot.steps, self._clock[0].copy()))
        self.actions.append(actions[0].copy())
        return actions


@pytest.mark.parametrize("repeat", [1, 3])
def test_the_engine_feeds_each_decision_its_phase_and_restarts_it_with_the_slot(bundle, repeat):
    timed = dataclasses.replace(bundle.preset.policy, hidden=0, clock_period=T,
                                action_repeat=repeat)
    shape = policy_shape(timed, bundle.preset)
    w = unflatten(np.zeros(shape.n_params, np.float32), shape)
    w.w1[:, -2:] = [[2.0, 0.0], [0.0, 2.0], [1.0, 1.0], [-1.0, 0.5]]  # the clock's columns only
    engine = _Recorder(bundle, timed, slots=1)
    engine.seen, engine.actions = [], []
    engine.run([EpisodeTask(i, flatten(w), 3 + i) for i in range(2)])  # one slot, used twice
    steps = [t for t, _ in engine.seen]
    assert steps.count(0) == 2  # each episode starts its clock at t = 0
    assert len(steps) >= 2 * T  # and lasts a few of its decisions' cycles
    for (t, clock), action in zip(engine.seen, engine.actions, strict=True):
        assert t % repeat == 0  # decisions on t = 0, k, 2k, ...
        assert np.array_equal(clock, np.asarray(clock_inputs(t, T), np.float32))
        np.testing.assert_allclose(action, np.tanh(w.w1[:, -2:] @ clock), rtol=1e-6)


def test_a_clock_that_divides_the_action_repeat_is_refused():
    with pytest.raises(ConfigError, match="divides policy.action_repeat 4"):
        PolicyConfig(clock_period=2, action_repeat=4)
    PolicyConfig(clock_period=8, action_repeat=4)  # t = 0, 4, 8, ...: two phases, allowed


@pytest.mark.parametrize("policy", [PolicyConfig(hidden=4, skip=True, clock_period=T),
                                    PolicyConfig(hidden=0, base_gait="gated", clock_period=T)])
def test_with_clock_gives_every_map_of_the_inputs_two_zero_columns(policy):
    preset = load_preset("fast")
    timed = policy_shape(policy, preset)
    plain = policy_shape(dataclasses.replace(policy, clock_period=0), preset)
    params = np.random.default_rng(3).normal(size=plain.n_params).astype(np.float32)
    w, wide = unflatten(params, plain), unflatten(with_clock(params, timed), timed)
    for old, new in ((w.w1, wide.w1), (w.ws, wide.ws), (w.wg, wide.wg)):
        assert np.array_equal(new[..., :-2], old) and not new[..., -2:].any()
    assert np.array_equal(wide.b1, w.b1) and np.array_equal(wide.b2, w.b2)


def test_the_run_info_names_the_clock_and_refuses_a_bad_period():
    timed = RunInfo("r1", "c", SHA, 10, "dualm", 0, 372, 6, 1, policy_clock_period=50)
    assert decode(encode(timed), "run_info") == timed
    for bad in (1, 2001, "50"):
        payload = msgpack.packb(dict(timed.to_dict(), policy_clock_period=bad))
        with pytest.raises(WireError, match="policy_clock_period"):
            decode(payload, "run_info")
