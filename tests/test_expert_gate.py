"""Two experts and a gate on z (``PolicyConfig.expert_gate``), and blocks held at x0 (a
``block_sigma`` factor of 0) so that evolution searches the experts with the gate fixed."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import torch

from dualm.common.bundle import load_bundle
from dualm.common.config import ConfigError, EvolutionConfig, PolicyConfig, load_preset
from dualm.common.policy import (
    BatchedWeights,
    ExpertGate,
    block_sizes,
    initial_stds,
    join_experts,
    make_policy,
    policy_shape,
    split_experts,
)
from dualm.common.spaces import N_STATE
from dualm.common.wire import RunInfo
from dualm.coordinator.evolution import Evolution
from dualm.worker.engine import EpisodeTask, RolloutEngine

H = 8  # gate units: small keeps the vectors short
LINEAR = PolicyConfig(hidden=0)


def shapes(policy: PolicyConfig = LINEAR):
    preset = load_preset("fast")
    return policy_shape(policy, preset), policy_shape(replace(policy, expert_gate=H), preset)


def gate_on_first_latent(sign: float = 1.0, bias: float = 0.0) -> ExpertGate:
    """A gate whose logit grows with sign * z[0] (one unit reads z[0], the rest are off)."""
    w1 = np.zeros((H, 16), np.float32)
    w1[0, 0] = sign
    w2 = np.zeros(H, np.float32)
    w2[0] = 4.0
    return ExpertGate(w1, np.zeros(H, np.float32), w2, np.array([bias], np.float32))


def test_the_flat_vector_is_two_experts_then_the_gate_and_splits_back():
    one, two = shapes()
    assert list(block_sizes(two)) == ["W1", "b1", "X", "G"]
    assert two.n_params == 2 * one.n_params + H * 16 + 2 * H + 1
    rng = np.random.default_rng(0)
    a, b = (rng.normal(size=one.n_params).astype(np.float32) for _ in range(2))
    gate = gate_on_first_latent(bias=0.5)
    first, second, back = split_experts(join_experts(a, b, gate, two), two)
    assert np.array_equal(first, a) and np.array_equal(second, b)
    assert all(np.array_equal(x, y) for x, y in zip(back, gate, strict=True))
    with pytest.raises(ValueError, match="gate's w1 must have shape"):
        join_experts(a, b, gate._replace(w1=np.zeros((H, 15))), two)


def test_the_gate_hands_each_row_to_the_expert_its_latents_choose():
    one, two = shapes(PolicyConfig(hidden=4))
    rng = np.random.default_rng(1)
    a, b = (rng.normal(size=one.n_params).astype(np.float32) for _ in range(2))
    params = join_experts(a, b, gate_on_first_latent(), two)
    x = rng.normal(size=(6, two.n_in)).astype(np.float32)
    x[:, N_STATE] = [-2, -1, -0.5, 0.5, 1, 2]  # z[0]: the first three rows stay with expert one
    batch, alone_a, alone_b = BatchedWeights(two, 6), BatchedWeights(one, 6), BatchedWeights(one, 6)
    for r in range(6):
        batch.load(r, params)
        alone_a.load(r, a)
        alone_b.load(r, b)
    rows, xt = slice(0, 6), torch.from_numpy(x)
    out = batch.forward(xt, rows)
    assert batch.second_chosen(xt, rows).tolist() == [False] * 3 + [True] * 3
    assert torch.equal(out[:3], alone_a.forward(xt, rows)[:3])
    assert torch.equal(out[3:], alone_b.forward(xt, rows)[3:])
    single = make_policy(two, params)  # the one-row numpy path decides the same way
    for r in range(6):
        s, z, hs, ho = np.split(x[r], np.cumsum([14, 16, 28]))
        np.testing.assert_allclose(single.act(s, z, hs, ho), out[r].numpy(), rtol=1e-5, atol=1e-6)


def test_a_gate_that_never_opens_gives_the_first_experts_returns_bit_for_bit(tiny_bundle_path):
    bundle = load_bundle(tiny_bundle_path)
    one = policy_shape(LINEAR, bundle.preset)
    two_cfg = replace(LINEAR, expert_gate=H)
    two = policy_shape(two_cfg, bundle.preset)
    rng = np.random.default_rng(2)
    a, b = ((rng.normal(size=one.n_params) * 0.5).astype(np.float32) for _ in range(2))
    closed = join_experts(a, b, gate_on_first_latent(bias=-1e6), two)
    opened = join_experts(a, b, gate_on_first_latent(bias=1e6), two)

    def returns(policy, params):
        engine = RolloutEngine(bundle, policy, slots=3, max_episode_steps=80)
        tasks = [EpisodeTask(i, p, seed=10 + i) for i, p in enumerate(params)]
        return [r.episode_return for r in engine.run(tasks)]

    assert returns(two_cfg, [closed, opened]) == returns(LINEAR, [a, b])


def test_a_block_held_at_zero_step_stays_at_x0_through_generations_and_a_checkpoint():
    _, two = shapes()
    cfg = EvolutionConfig(popsize=6, episodes=1, sigma0=0.3, cma="full", block_sigma="G=0")
    stds = initial_stds(two, cfg.init_scale, cfg.block_sigma)
    x0 = np.random.default_rng(3).normal(size=two.n_params)
    held = slice(two.n_params - block_sizes(two)["G"], None)
    evo = Evolution(two.n_params, cfg, stds, x0)
    for _ in range(3):
        pop = evo.ask()
        assert np.array_equal(pop[:, held], np.tile(x0[held].astype(np.float32), (6, 1)))
        assert pop[:, :held.start].std() > 0.1
        evo.tell(np.arange(6.0)[:, None])
    assert np.array_equal(evo.mean[held], x0[held])
    again = Evolution.from_state_bytes(evo.state_bytes(), two.n_params, cfg)
    assert np.array_equal(again.ask(), evo.ask()) and np.array_equal(again.mean, evo.mean)
    with pytest.raises(ValueError, match="every parameter is held"):
        Evolution(4, EvolutionConfig(popsize=4), np.zeros(4))


def test_expert_gate_settings_are_checked_and_travel_in_the_run_info():
    with pytest.raises(ConfigError, match="expert_gate.*needs policy.base_gait 'none'"):
        PolicyConfig(expert_gate=8, base_gait="gated")
    with pytest.raises(ConfigError, match="expert_gate.*standardise_inputs off"):
        PolicyConfig(expert_gate=8, standardise_inputs=True)
    with pytest.raises(ConfigError, match="expert_gate.*0 or positive"):
        PolicyConfig(expert_gate=-1)
    with pytest.raises(ConfigError, match="names X, G, which this policy"):
        initial_stds(shapes()[0], "uniform", "X=2,G=0")
    with pytest.raises(ConfigError, match="finite factor >= 0"):
        EvolutionConfig(block_sigma="G=-1")
    info = RunInfo(run="r", coordinator_id="c" * 8, bundle_sha256="0" * 64, bundle_size=1,
                   policy_kind="dualm", policy_hidden=0, n_params=1305, popsize=4, episodes=1,
                   policy_expert_gate=32)
    assert RunInfo.from_dict(info.to_dict()).policy_expert_gate == 32
