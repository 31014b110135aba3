"""Policy networks: sizes for both presets, the flat-vector round trip, bad vectors, batched form."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from dualm.common.config import PolicyConfig, load_preset
from dualm.common.policy import (
    BatchedWeights,
    DualMPolicy,
    SOPolicy,
    flatten,
    make_policy,
    policy_param_count,
    policy_shape,
    unflatten,
)


@pytest.mark.parametrize("preset", ["fast", "paper"])
def test_sizes_and_parameter_counts(preset):
    p = load_preset(preset)
    dualm = policy_shape(PolicyConfig("dualm", 32), p)
    so = policy_shape(PolicyConfig("so", 32), p)
    assert dualm.n_in == 14 + 16 + 28 + 32 == 90
    assert dualm.n_params == 90 * 32 + 32 + 32 * 4 + 4 == 3044
    assert so.n_in == 30 and so.n_params == 30 * 32 + 32 + 32 * 4 + 4 == 1124
    assert policy_param_count(p.policy, p) == 3044


def test_flat_vector_round_trip():
    shape = policy_shape(PolicyConfig(), load_preset("fast"))
    params = np.random.default_rng(0).normal(size=shape.n_params).astype(np.float32)
    w = unflatten(params, shape)
    assert w.w1.shape == (32, 90) and w.b1.shape == (32,)
    assert w.w2.shape == (4, 32) and w.b2.shape == (4,)
    assert np.array_equal(flatten(w), params)


@pytest.mark.parametrize(
    "bad,match",
    [
        (np.zeros(3043, np.float32), "length 3044"),
        (np.zeros((2, 3044), np.float32), "length 3044"),
        (np.r_[np.zeros(3043, np.float32), np.nan], "non-finite"),
        (np.r_[np.zeros(3043, np.float32), np.inf], "non-finite"),
    ],
)
def test_bad_parameter_vectors_are_rejected(bad, match):
    shape = policy_shape(PolicyConfig(), load_preset("fast"))
    with pytest.raises(ValueError, match=match):
        DualMPolicy(shape, bad)


def test_policies_output_actions_in_range_and_so_ignores_hidden_states():
    preset = load_preset("fast")
    rng = np.random.default_rng(1)
    so_shape = policy_shape(PolicyConfig("so"), preset)
    so = make_policy(so_shape, rng.normal(size=so_shape.n_params) * 3)
    assert isinstance(so, SOPolicy)
    s, z = rng.normal(size=14), rng.normal(size=16)
    a = so.act(s, z, rng.normal(size=28), rng.normal(size=32))
    assert a.shape == (4,) and np.all(np.abs(a) <= 1)
    assert np.array_equal(a, so.act(s, z))
    with pytest.raises(ValueError, match="needs a 'dualm' shape, got 'so'"):
        DualMPolicy(so_shape, np.zeros(so_shape.n_params))


def test_batched_weights_match_the_single_policy():
    shape = policy_shape(PolicyConfig(), load_preset("fast"))
    rng = np.random.default_rng(2)
    batch = BatchedWeights(shape, rows=4)
    params = rng.normal(size=(4, shape.n_params)).astype(np.float32) * 0.3
    for r in range(4):
        batch.load(r, params[r])
    x = rng.normal(size=(4, 90)).astype(np.float32)
    out = batch.forward(torch.from_numpy(x), slice(0, 4)).numpy()
    for r in range(4):
        ref = DualMPolicy(shape, params[r])
        w = ref.weights
        expected = np.tanh(w.w2 @ np.tanh(w.w1 @ x[r] + w.b1) + w.b2)
        np.testing.assert_allclose(out[r], expected, rtol=1e-5, atol=1e-6)


def test_a_linear_policy_is_one_tanh_layer_on_the_same_inputs():
    """``hidden = 0``: a = tanh(W x + b), World Models' controller; [W, b] is the flat layout."""
    from dualm.common.config import ConfigError
    from dualm.common.policy import fan_in_scales

    preset = load_preset("fast")
    shape = policy_shape(PolicyConfig(hidden=0), preset)
    assert shape.linear and shape.n_in == 90 and shape.n_params == 4 * 90 + 4 == 364
    so = policy_shape(PolicyConfig("so", hidden=0), preset)
    assert so.n_params == 4 * 30 + 4
    rng = np.random.default_rng(4)
    params = rng.normal(size=(3, shape.n_params)).astype(np.float32)
    w = unflatten(params[0], shape)
    assert w.w1.shape == (4, 90) and w.b1.shape == (4,) and w.w2.size == w.b2.size == 0
    assert np.array_equal(w.w1.ravel(), params[0, :360]) and np.array_equal(w.b1, params[0, 360:])
    assert np.array_equal(flatten(w), params[0])
    x = rng.normal(size=(3, 90)).astype(np.float32)
    batch = BatchedWeights(shape, rows=3)
    for r in range(3):
        batch.load(r, params[r])
    out = batch.forward(torch.from_numpy(x), slice(0, 3)).numpy()
    s, z, h_sm, h_om = np.split(x[1], [14, 30, 58])
    expected = np.tanh(params[1, :360].reshape(4, 90) @ x[1] + params[1, 360:])
    np.testing.assert_allclose(DualMPolicy(shape, params[1]).act(s, z, h_sm, h_om), expected, rtol=1e-6)
    np.testing.assert_allclose(out[1], expected, rtol=1e-5, atol=1e-6)
    assert np.array_equal(fan_in_scales(shape), np.full(364, 1 / np.sqrt(90)))
    with pytest.raises(ValueError, match="length 364"):
        DualMPolicy(shape, np.zeros(3044, np.float32))
    with pytest.raises(ConfigError, match="policy.hidden must be 0 .linear. or positive, got -1"):
        PolicyConfig(hidden=-1)


def test_the_lidar_diagnostic_appends_ten_inputs():
    from dualm.common.config import ConfigError

    preset = load_preset("fast")
    plain, seeing = policy_shape(PolicyConfig(), preset), policy_shape(PolicyConfig(lidar=True), preset)
    assert seeing.lidar and seeing.n_in == plain.n_in + 10 and seeing.n_params == 3044 + 32 * 10
    rng = np.random.default_rng(3)
    params = rng.normal(size=seeing.n_params).astype(np.float32)
    policy = DualMPolicy(seeing, params)
    s, z, h_sm, h_om, lidar = (rng.normal(size=n) for n in (14, 16, 28, 32, 10))
    w = policy.weights  # the lidar values are the last ten inputs
    x = np.concatenate([s, z, h_sm, h_om, lidar]).astype(np.float32)
    expected = np.tanh(w.w2 @ np.tanh(w.w1 @ x + w.b1) + w.b2)
    np.testing.assert_allclose(policy.act(s, z, h_sm, h_om, lidar), expected, rtol=1e-6)
    with pytest.raises(ValueError, match="needs lidar"):
        policy.act(s, z, h_sm, h_om)
    with pytest.raises(ValueError, match="takes no lidar"):
        DualMPolicy(plain, params[: plain.n_params]).act(s, z, h_sm, h_om, lidar)
    with pytest.raises(ConfigError, match="lidar and policy.standardise_inputs"):
        PolicyConfig(lidar=True, standardise_inputs=True)


def test_an_unknown_base_gait_is_a_config_error_naming_it():
    from dualm.common.config import ConfigError

    with pytest.raises(ConfigError, match="base_gait.*'cpg'"):
        PolicyConfig(base_gait="cpg")


def test_a_raw_input_policy_rewritten_for_standardised_inputs_gives_the_same_actions():
    from dualm.common.policy_inputs import PolicyInputs, standardised_first_layer

    g = torch.Generator().manual_seed(5)
    n_in = 90
    inputs = PolicyInputs(n_in)
    inputs.fit(torch.randn(500, n_in, generator=g) * torch.rand(n_in, generator=g) * 3 + 0.7)
    w1, b1 = torch.randn(4, n_in, generator=g), torch.randn(4, generator=g)
    x = inputs.shift + inputs.scale * torch.randn(64, n_in, generator=g).clamp(-3, 3)  # no clip
    w1s, b1s = standardised_first_layer(w1, b1, inputs)
    torch.testing.assert_close(inputs(x) @ w1s.T + b1s, x @ w1.T + b1, rtol=1e-4, atol=1e-4)
    # the "Control with S and O" policy sees a prefix of the inputs, and so does the rewrite
    w1s, b1s = standardised_first_layer(w1[:, :30], b1, inputs)
    torch.testing.assert_close(inputs(x[:, :30]) @ w1s.T + b1s, x[:, :30] @ w1[:, :30].T + b1,
                               rtol=1e-4, atol=1e-4)


def test_a_skip_policy_adds_a_linear_path_and_a_widened_linear_policy_acts_as_it_did():
    """``skip``: a = tanh(W2 tanh(W1 x + b1) + b2 + Ws x), Ws last in the flat layout; a linear
    policy widened with W2 = 0 gives the same actions, single and batched."""
    import dataclasses

    from dualm.common.config import ConfigError
    from dualm.common.policy import fan_in_scales, widened_linear

    preset = load_preset("fast")
    shape = policy_shape(PolicyConfig(hidden=8, skip=True), preset)
    assert shape.skip and shape.n_params == 90 * 8 + 8 + 8 * 4 + 4 + 4 * 90 == 1124
    rng = np.random.default_rng(6)
    params = rng.normal(size=(3, shape.n_params)).astype(np.float32) * 0.3
    w = unflatten(params[0], shape)
    assert w.ws.shape == (4, 90) and np.array_equal(w.ws.ravel(), params[0, -360:])
    assert np.array_equal(flatten(w), params[0])
    assert np.array_equal(fan_in_scales(shape)[-360:], np.full(360, 1 / np.sqrt(90)))
    x = rng.normal(size=(3, 90)).astype(np.float32)
    expected = np.tanh(w.w2 @ np.tanh(w.w1 @ x[0] + w.b1) + w.b2 + w.ws @ x[0])
    s, z, h_sm, h_om = np.split(x[0], [14, 30, 58])
    np.testing.assert_allclose(DualMPolicy(shape, params[0]).act(s, z, h_sm, h_om), expected, rtol=1e-5)

    linear_shape = policy_shape(PolicyConfig(hidden=0), preset)
    linear = rng.normal(size=linear_shape.n_params).astype(np.float32) * 0.3
    wide = widened_linear(linear, shape, seed=1)
    hidden = unflatten(wide, shape)
    assert np.all(hidden.w2 == 0) and np.std(hidden.w1 @ x[0]) > 0.3  # live hidden units
    batch = BatchedWeights(shape, rows=3)
    for r, p in enumerate((wide, params[1], wide)):
        batch.load(r, p)
    out = batch.forward(torch.from_numpy(x), slice(0, 3)).numpy()
    lin = DualMPolicy(linear_shape, linear)
    for r in (0, 2):
        parts = np.split(x[r], [14, 30, 58])
        assert np.array_equal(DualMPolicy(shape, wide).act(*parts), lin.act(*parts))
        np.testing.assert_allclose(out[r], lin.act(*parts), rtol=1e-5, atol=1e-6)
    w1 = unflatten(params[1], shape)
    np.testing.assert_allclose(
        out[1], np.tanh(w1.w2 @ np.tanh(w1.w1 @ x[1] + w1.b1) + w1.b2 + w1.ws @ x[1]),
        rtol=1e-5, atol=1e-6)
    with pytest.raises(ConfigError, match="skip .*needs a hidden layer"):
        PolicyConfig(hidden=0, skip=True)
    with pytest.raises(ValueError, match="skip path needs a hidden layer"):
        dataclasses.replace(shape, hidden=0)
    with pytest.raises(ValueError, match="needs a skip shape"):
        widened_linear(linear, policy_shape(PolicyConfig(hidden=8), preset))


def test_a_gated_policy_keeps_its_gate_last_and_the_batched_gate_is_sigmoid_of_wg_x_plus_bg():
    import dataclasses

    from dualm.common.config import ConfigError
    from dualm.common.policy import with_gate

    preset = load_preset("fast")
    for hidden, skip, core in ((0, False, 364), (8, True, 1124), (32, False, 3044)):
        shape = policy_shape(PolicyConfig(hidden=hidden, skip=skip, base_gait="gated"), preset)
        assert shape.gate and shape.n_params == core + 91
        rng = np.random.default_rng(hidden)
        params = rng.normal(size=(2, shape.n_params)).astype(np.float32)
        w = unflatten(params[0], shape)
        assert np.array_equal(w.wg, params[0, -91:-1]) and np.array_equal(w.bg, params[0, -1:])
        assert np.array_equal(flatten(w), params[0])
        assert np.array_equal(flatten(unflatten(params[0, :core], dataclasses.replace(shape, gate=False))),
                              params[0, :core])
        batch = BatchedWeights(shape, rows=2)
        for r in range(2):
            batch.load(r, params[r])
        x = rng.normal(size=(2, 90)).astype(np.float32)
        g = batch.gate(torch.from_numpy(x), slice(0, 2)).numpy()
        expected = [1 / (1 + np.exp(-(params[r, -91:-1] @ x[r] + params[r, -1]))) for r in range(2)]
        np.testing.assert_allclose(g, expected, rtol=1e-5)
        opened = with_gate(params[0, :core], shape, -4.0)
        assert np.array_equal(opened[:core], params[0, :core]) and opened[-1] == -4.0
        assert not opened[core:-1].any()
    with pytest.raises(ValueError, match="gate shape"):
        with_gate(params[0, :core], dataclasses.replace(shape, gate=False), -4.0)
    with pytest.raises(ValueError, match="finite"):
        with_gate(params[0, :core], shape, float("nan"))
    with pytest.raises(ValueError, match="acts through the engine"):
        DualMPolicy(shape, params[0])
    with pytest.raises(ConfigError, match="base_gait"):
        PolicyConfig(base_gait="gate")


def test_a_walker_given_the_lidar_with_zero_weights_acts_as_it_did_blind():
    """``with_lidar``: new zero columns for the 10 lidar inputs (last) in W1, Ws and Wg; the
    batched actions and gate on any lidar values are the blind policy's."""
    import dataclasses

    from dualm.common.policy import with_lidar

    preset = load_preset("fast")
    rng = np.random.default_rng(11)
    x = rng.normal(size=(2, 90)).astype(np.float32)
    rays = rng.uniform(size=(2, 10)).astype(np.float32)
    for cfg in (PolicyConfig(hidden=0), PolicyConfig(hidden=8, skip=True),
                PolicyConfig(hidden=0, base_gait="gated")):
        blind = policy_shape(cfg, preset)
        seeing = policy_shape(dataclasses.replace(cfg, lidar=True), preset)
        params = rng.normal(size=blind.n_params).astype(np.float32)
        wide = with_lidar(params, seeing)
        assert wide.shape == (seeing.n_params,) == (blind.n_params + 10 * (
            blind.first_width + 4 * blind.skip + blind.gate),)
        w = unflatten(wide, seeing)
        assert not w.w1[:, 90:].any() and np.array_equal(w.w1[:, :90], unflatten(params, blind).w1)
        before, after = BatchedWeights(blind, rows=2), BatchedWeights(seeing, rows=2)
        for r in range(2):
            before.load(r, params)
            after.load(r, wide)
        seen = torch.from_numpy(np.concatenate([x, rays], axis=1))
        np.testing.assert_allclose(after.forward(seen, slice(0, 2)).numpy(),
                                   before.forward(torch.from_numpy(x), slice(0, 2)).numpy(),
                                   rtol=1e-5, atol=1e-6)  # sums of 100 terms, not 90
        if cfg.base_gait == "gated":
            np.testing.assert_allclose(after.gate(seen, slice(0, 2)).numpy(),
                                       before.gate(torch.from_numpy(x), slice(0, 2)).numpy(), rtol=1e-5)
    with pytest.raises(ValueError, match="needs a lidar shape"):
        with_lidar(params, blind)


def test_a_skip_or_gated_policy_rewritten_for_standardised_inputs_acts_as_it_did():
    """``standardised_weights`` rewrites W1 and also a skip path's Ws and a gate's Wg."""
    from dualm.common.policy import standardised_weights
    from dualm.common.policy_inputs import PolicyInputs

    g = torch.Generator().manual_seed(9)
    inputs = PolicyInputs(90)
    inputs.fit(torch.randn(500, 90, generator=g) * torch.rand(90, generator=g) * 3 + 0.7)
    x = inputs.shift + inputs.scale * torch.randn(4, 90, generator=g).clamp(-3, 3)  # no clip
    preset = load_preset("fast")
    rng = np.random.default_rng(9)
    for cfg in (PolicyConfig(hidden=8, skip=True, base_gait="gated"), PolicyConfig(hidden=0)):
        shape = policy_shape(cfg, preset)
        raw = (rng.normal(size=shape.n_params) * 0.1).astype(np.float32)
        std = flatten(standardised_weights(unflatten(raw, shape), shape, inputs))
        assert std.shape == raw.shape and not np.array_equal(std, raw)
        before, after = BatchedWeights(shape, rows=4), BatchedWeights(shape, rows=4)
        for r in range(4):
            before.load(r, raw)
            after.load(r, std)
        torch.testing.assert_close(after.forward(inputs(x), slice(0, 4)),
                                   before.forward(x, slice(0, 4)), rtol=1e-4, atol=1e-4)
        if shape.gate:
            torch.testing.assert_close(after.gate(inputs(x), slice(0, 4)),
                                       before.gate(x, slice(0, 4)), rtol=1e-4, atol=1e-4)
        if shape.skip:  # the skip path was rewritten too: its Ws moved
            assert not np.array_equal(unflatten(std, shape).ws, unflatten(raw, shape).ws)
