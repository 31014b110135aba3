"""One generation as data: hand-out order, task fields, fall-penalty swap, checkpoint partials,
and the held-out score that never enters CMA-ES."""

from __future__ import annotations

import math

import numpy as np
import pytest

from dualm.common.config import ConfigError, EvolutionConfig
from dualm.common.policy import PolicyShape, fan_in_scales
from dualm.common.seeds import is_held_out, validation_seeds
from dualm.common.wire import Result
from dualm.coordinator.checkpoint import current_partial
from dualm.coordinator.evolution import Evolution
from dualm.coordinator.generation import Generation

CFG = EvolutionConfig(popsize=4, episodes=2, held_out_every=3, held_out_episodes=3,
                      obstacle_starts=0.5, train_fall_penalty=-2.0)


def generation(index: int, cfg: EvolutionConfig = CFG) -> Generation:
    pop = np.arange(cfg.popsize * 5, dtype=np.float32).reshape(cfg.popsize, 5)
    return Generation(index, cfg, pop, np.full(5, 0.5))


def test_held_out_tasks_come_first_every_k_generations():
    g0, g1 = generation(0), generation(1)
    assert g0.task_keys()[:3] == [(0, 4, 0), (0, 4, 1), (0, 4, 2)]
    assert len(g0.task_keys()) == 4 * 2 + 3 and len(g1.task_keys()) == 4 * 2
    held = g0.task((0, 4, 1))
    assert held.full and held.start == "pad" and held.seed == validation_seeds(3)[1]
    assert np.array_equal(held.params, np.full(5, 0.5, np.float32))  # the CMA mean
    train = [g0.task(k) for k in g0.task_keys()[3:]]
    assert not any(t.full or is_held_out(t.seed) for t in train)
    assert {t.start for t in train} == {"pad", "obstacle"}
    assert g0.is_task((0, 4, 2)) and not g0.is_task((0, 4, 3)) and not g1.is_task((1, 4, 0))
    assert not g0.is_task((1, 0, 0)) and not g0.is_task((0, 0, 2))


def test_training_returns_swap_the_fall_penalty_and_ignore_held_out():
    g = generation(0)
    for c in range(4):
        for e in range(2):
            fell = c == 1 and e == 0
            g.accept(Result(0, c, e, (-10.0 + 2.0) if fell else float(c), 50, fell, 2.0))
    for e in range(3):
        g.accept(Result(0, 4, e, 100.0 * (e + 1), 2000, e == 2, 30.0))
    r = g.training_returns()
    assert r.shape == (4, 2)
    assert r[1, 0] == pytest.approx(2.0 - 2.0)  # progress 2, then the training penalty -2
    assert r[2, 1] == 2.0 and g.training_steps() == 8 * 50
    held = g.held_out_score()
    assert held.episodes == 3 and held.mean == pytest.approx(200.0)
    assert held.fell == pytest.approx(1 / 3) and held.distance == 30.0
    assert held.ci95 == pytest.approx(1.96 * 100.0 / math.sqrt(3))
    assert generation(1).held_out_score() is None


def test_the_stall_penalty_lands_on_stalled_training_episodes_only():
    cfg = EvolutionConfig(popsize=3, episodes=2, early_stop_steps=100, train_stall_penalty=-4.0)
    g = generation(0, cfg)
    g.accept(Result(0, 0, 0, 5.0, 160, False, 5.0, stalled=True))  # stood before an obstacle
    g.accept(Result(0, 0, 1, 5.0, 2000, False, 5.0))  # the same return, but it never stalled
    g.accept(Result(0, 1, 0, -5.0, 300, True, 5.0))  # fell: the fall penalty only
    for c, e in ((1, 1), (2, 0), (2, 1)):
        g.accept(Result(0, c, e, 1.0, 100, False, 1.0))
    r = g.training_returns()
    assert r[0].tolist() == [1.0, 5.0] and r[1, 0] == -5.0 and r[2].tolist() == [1.0, 1.0]
    plain = generation(0)
    plain.accept(Result(0, 0, 0, 5.0, 160, False, 5.0, stalled=True))
    assert plain.training_returns()[0, 0] == 5.0  # the paper's rule: a stalled walker keeps it
    with pytest.raises(ConfigError, match="train_stall_penalty needs early_stop_steps"):
        EvolutionConfig(train_stall_penalty=-1.0)
    for bad in (0.0, -0.5, float("nan"), 20.0):
        with pytest.raises(ConfigError, match="stall_progress must be in"):
            EvolutionConfig(early_stop_steps=100, stall_progress=bad)
    with pytest.raises(ConfigError, match="stall_progress 0.5 needs early_stop_steps"):
        EvolutionConfig(stall_progress=0.5)
    assert EvolutionConfig(early_stop_steps=100, stall_progress=0.5).stall_progress == 0.5


def test_the_step_cost_makes_a_slow_walker_worth_less_than_a_fast_one():
    cfg = EvolutionConfig(popsize=2, episodes=1, train_step_cost=-0.005)
    g = generation(0, cfg)
    g.accept(Result(0, 0, 0, 10.0, 1000, False, 10.0))  # 10 units at 1 per 100 steps
    g.accept(Result(0, 1, 0, 10.0, 250, False, 10.0))  # the same 10 units four times as fast
    assert g.training_returns()[:, 0].tolist() == pytest.approx([10.0 - 5.0, 10.0 - 1.25])
    assert EvolutionConfig().train_step_cost == 0.0  # off by default: the paper's rule
    with pytest.raises(ConfigError, match="train_step_cost must be a finite number"):
        EvolutionConfig(train_step_cost=float("nan"))


def test_the_weight_cost_prices_each_candidates_squared_norm_on_every_episode():
    """Candidates [0..4] and [5..9] (squared norms 30 and 255): the same returns rank the
    smaller one first once the weights are priced."""
    cfg = EvolutionConfig(popsize=2, episodes=2, train_weight_cost=-0.01)
    g = generation(0, cfg)
    for c in (0, 1):
        for e in (0, 1):
            g.accept(Result(0, c, e, 10.0 + e, 1000, False, 10.0))
    assert np.allclose(g.training_returns(), [[10.0 - 0.3, 11.0 - 0.3], [10.0 - 2.55, 11.0 - 2.55]])
    assert EvolutionConfig().train_weight_cost == 0.0  # off by default: the paper's rule
    with pytest.raises(ConfigError, match="train_weight_cost must be a finite number"):
        EvolutionConfig(train_weight_cost=float("nan"))


def test_the_torque_cost_makes_a_bang_bang_walker_worth_less_than_a_smooth_one():
    cfg = EvolutionConfig(popsize=2, episodes=1, train_torque_cost=-0.0016)
    g = generation(0, cfg)
    g.accept(Result(0, 0, 0, 10.0, 1000, False, 10.0, effort=4000.0))  # full torque, 4 joints
    g.accept(Result(0, 1, 0, 10.0, 1000, False, 10.0, effort=1000.0))  # a quarter of it
    assert g.training_returns()[:, 0].tolist() == pytest.approx([10.0 - 6.4, 10.0 - 1.6])
    assert EvolutionConfig().train_torque_cost == 0.0  # off by default: the paper's rule
    with pytest.raises(ConfigError, match="train_torque_cost must be a finite number"):
        EvolutionConfig(train_torque_cost=float("inf"))


def test_partial_results_survive_a_checkpoint_round_trip():
    g = generation(3)
    g.accept(Result(3, 2, 1, 1.25, 40, True, 0.5))
    g.accept(Result(3, 4, 0, 7.0, 2000, False, 9.0))
    g.accept(Result(3, 1, 0, 2.0, 100, False, 2.0, stalled=True, effort=250.0))
    partial = g.partial()
    assert partial == {(3, 2, 1): (1.25, 40, True, 0.5, False, 0.0),
                       (3, 4, 0): (7.0, 2000, False, 9.0, False, 0.0),
                       (3, 1, 0): (2.0, 100, False, 2.0, True, 250.0)}
    again = generation(3)
    assert sorted(again.restore({**partial, (2, 0, 0): (0.0, 1, False, 0.0, False, 0.0)})) == sorted(partial)
    assert again.partial() == partial
    old = generation(3)  # a checkpoint written before results said whether they stalled
    old.restore(current_partial({(3, 2, 1): (1.25, 40, True, 0.5)}))
    assert old.partial() == {(3, 2, 1): (1.25, 40, True, 0.5, False, 0.0)}
    old = generation(3)  # ... and one written before they carried the motor effort
    old.restore(current_partial({(3, 1, 0): (2.0, 100, False, 2.0, True)}))
    assert old.partial() == {(3, 1, 0): (2.0, 100, False, 2.0, True, 0.0)}


def test_fan_in_scales_give_every_layer_unit_scale():
    shape = PolicyShape("dualm", n_in=90, hidden=32)
    s = fan_in_scales(shape)
    assert s.shape == (shape.n_params,)
    assert np.allclose(s[: 90 * 32 + 32], 1 / math.sqrt(90)) and np.allclose(s[-(4 * 32 + 4):], 1 / math.sqrt(32))
    evo = Evolution(shape.n_params, EvolutionConfig(popsize=8, sigma0=1.0), stds=s)
    pop = evo.ask()
    assert pop[:, :2912].std() == pytest.approx(1 / math.sqrt(90), rel=0.05)
    assert pop[:, 2912:].std() == pytest.approx(1 / math.sqrt(32), rel=0.1)
    with pytest.raises(ValueError, match="stds must have"):
        Evolution(shape.n_params, EvolutionConfig(popsize=8), stds=s[:-1])


def test_block_sigma_scales_each_named_block_of_the_flat_vector_and_names_a_bad_entry():
    """``evolution.block_sigma``: its factors land on their blocks of the flat layout [W1, b1, W2,
    b2, Ws], on top of fan-in scaling, and the candidates CMA-ES samples spread by them."""
    from dualm.common.config import ConfigError, canonical_block_sigma
    from dualm.common.policy import block_sizes, initial_stds

    shape = PolicyShape("dualm", n_in=90, hidden=8, skip=True)
    assert list(block_sizes(shape).values()) == [720, 8, 32, 4, 360]
    assert initial_stds(shape, "uniform", "") is None
    assert np.array_equal(initial_stds(shape, "fan_in", ""), fan_in_scales(shape))
    s = initial_stds(shape, "uniform", " W2=10, b2=10 ")
    assert np.array_equal(s, np.r_[np.ones(728), np.full(36, 10.0), np.ones(360)])
    f = initial_stds(shape, "fan_in", "Ws=0.5")
    assert np.array_equal(f[:-360], fan_in_scales(shape)[:-360])
    assert np.allclose(f[-360:], 0.5 / math.sqrt(90))
    pop = Evolution(shape.n_params, EvolutionConfig(popsize=32, sigma0=0.25, cma="full"), stds=s).ask()
    assert pop[:, 728:764].std() / pop[:, :728].std() == pytest.approx(10, rel=0.1)
    with pytest.raises(ConfigError, match="names Ws, which this policy"):
        initial_stds(PolicyShape("dualm", n_in=90, hidden=8), "uniform", "Ws=2")
    with pytest.raises(ConfigError, match="names Wg, bg, which this policy does not have.*gated"):
        initial_stds(shape, "uniform", "bg=4,Wg=2")
    with pytest.raises(ConfigError, match="names W2, b2"):
        initial_stds(PolicyShape("dualm", n_in=90, hidden=0), "uniform", "W2=2,b2=2")
    assert canonical_block_sigma("b2=10, W2=10") == canonical_block_sigma("W2=10.0,b2=10,W1=1") == "W2=10.0,b2=10.0"
    assert EvolutionConfig(block_sigma="b2=10, W2=10").block_sigma == "W2=10.0,b2=10.0"
    assert EvolutionConfig(block_sigma="W2=1").block_sigma == ""  # a factor of 1 is no setting
    for bad in ("W3=2", "W2", "W2=-1", "W2=nan", "W2=x", "W2=2,W2=3"):
        with pytest.raises(ConfigError, match="evolution.block_sigma"):
            EvolutionConfig(block_sigma=bad)


def test_flat_starts_stop_after_their_episode_budget():
    cfg = EvolutionConfig(popsize=4, episodes=2, flat_starts=0.5, flat_starts_until=160)
    # 4 x 2 = 8 training episodes per generation: the curriculum covers generations 0-19
    early = [k for g in range(20) for k in generation(g, cfg).starts]
    late = [k for g in range(20, 40) for k in generation(g, cfg).starts]
    assert 15 <= early.count("flat") <= 25 and late.count("flat") == 0


def test_the_obstacle_scale_rises_to_full_height_on_the_training_tasks_only():
    cfg = EvolutionConfig(popsize=4, episodes=4, held_out_every=1, held_out_episodes=2,
                          obstacle_scale=0.3, obstacle_scale_until=64)  # 16 episodes a generation
    scales = [generation(g, cfg).obstacle_scale for g in range(6)]
    assert scales == [0.3, 0.475, 0.65, 0.825, 1.0, 1.0]
    gen = generation(1, cfg)
    tasks = [gen.task(key) for key in gen.task_keys()]
    assert {t.obstacle_scale for t in tasks if not t.full} == {0.475}
    assert {t.obstacle_scale for t in tasks if t.full} == {1.0}  # held-out: full height
    assert {generation(g, EvolutionConfig(popsize=4, episodes=4)).obstacle_scale
            for g in range(3)} == {1.0}  # no curriculum: gymnasium's courses


def test_pit_starts_reach_the_tasks():
    cfg = EvolutionConfig(popsize=4, episodes=4, pit_starts=0.5)
    gens = [generation(g, cfg) for g in range(10)]
    starts = [k for g in gens for k in g.starts]
    assert 16 <= starts.count("pits") <= 24 and set(starts) == {"pad", "pits"}
    tasks = [gens[0].task(key) for key in gens[0].task_keys()]
    assert [t.start for t in tasks[:4]] == gens[0].starts  # every candidate, the same starts
