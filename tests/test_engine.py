"""The rollout engine: determinism across batch composition, slot and size; a reference loop."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from dualm.common.bundle import load_bundle
from dualm.common.config import PolicyConfig
from dualm.common.env import make_env
from dualm.common.policy import BatchedWeights, pd_torques, policy_shape
from dualm.worker.engine import KERNEL_BATCH, EpisodeTask, RolloutEngine, evaluate

STEPS = 120  # short episodes keep the suite fast; long enough for chaos to show any mismatch


@pytest.fixture(scope="module")
def bundle(tiny_bundle_path):
    return load_bundle(tiny_bundle_path)


def candidates(bundle, k: int, seed: int = 0, policy: PolicyConfig | None = None) -> np.ndarray:
    n = policy_shape(policy or bundle.preset.policy, bundle.preset).n_params
    return (np.random.default_rng(seed).normal(size=(k, n)) * 0.5).astype(np.float32)


def one_task(engine: RolloutEngine, task: EpisodeTask, row: int | None = None):
    engine.submit(task, row)
    while True:
        for r in engine.step():
            if r.task_id == task.task_id:
                return r


def test_return_is_bit_identical_alone_in_a_full_batch_in_another_slot_and_batch_size(bundle):
    params = candidates(bundle, 16, seed=1)
    target = EpisodeTask("target", params[0], seed=5)
    alone = one_task(RolloutEngine(bundle, slots=1, max_episode_steps=STEPS), target)

    # A full batch of other candidates with the target in slot 5, and in a second block (slot 13).
    for slots, row in ((8, 5), (16, 13), (3, 2)):
        engine = RolloutEngine(bundle, slots=slots, max_episode_steps=STEPS)
        others = [EpisodeTask(f"o{i}", params[1 + i], seed=100 + i) for i in range(slots - 1)]
        free = [r for r in range(slots) if r != row]
        for r, task in zip(free, others):
            engine.submit(task, r)
        engine.step()  # the others are one step ahead: the batch's contents differ at every step
        got = one_task(engine, target, row)
        assert got.episode_return == alone.episode_return, (slots, row)
        assert got.steps == alone.steps


@pytest.mark.parametrize("runtime", ["torch", "onnxruntime"])
def test_a_part_full_block_convolves_its_live_rows_only_and_gets_the_same_bits(bundle, runtime):
    vae = bundle.vae.channels_last()
    h, w = bundle.preset.env.image_shape
    if not vae.convs_batch_invariant((h, w), KERNEL_BATCH, runtime=runtime):
        pytest.skip("this backend's convolutions depend on the batch size: blocks run whole")
    images = torch.randint(0, 256, (KERNEL_BATCH, h, w), dtype=torch.uint8,
                           generator=torch.Generator().manual_seed(3))
    with torch.inference_mode():
        whole = vae.encode_mean(images, runtime=runtime)
        for live in ([0], [5], [1, 2, 7], list(range(KERNEL_BATCH - 1))):
            assert torch.equal(vae.encode_mean(images, live, runtime)[live], whole[live]), live
    # The same episodes with the gather turned off (every block computed whole): same returns.
    params = candidates(bundle, 3, seed=4)
    tasks = [EpisodeTask(i, params[i], seed=20 + i) for i in range(3)]
    gathered = RolloutEngine(bundle, slots=3, max_episode_steps=STEPS, encoder_runtime=runtime)
    whole_blocks = RolloutEngine(bundle, slots=3, max_episode_steps=STEPS, encoder_runtime=runtime)
    whole_blocks._gather = False
    assert [r.episode_return for r in gathered.run(tasks)] == \
        [r.episode_return for r in whole_blocks.run(tasks)]


def test_all_slots_convolved_in_one_call_give_the_blocks_bits(bundle):
    """With 20 slots (blocks of 8, 8 and a part-full 4) the step convolves every live image in
    one call; turned off, each block convolves its own: the same returns, bit for bit."""
    params = candidates(bundle, 20, seed=6)
    tasks = [EpisodeTask(i, params[i], seed=40 + i) for i in range(20)]
    at_once = RolloutEngine(bundle, slots=20, max_episode_steps=STEPS)
    if not at_once._convs_at_once:
        pytest.skip("this backend's convolutions depend on the batch size: blocks run whole")
    per_block = RolloutEngine(bundle, slots=20, max_episode_steps=STEPS)
    per_block._convs_at_once = False
    assert [r.episode_return for r in at_once.run(tasks)] == \
        [r.episode_return for r in per_block.run(tasks)]


def test_large_images_are_convolved_block_by_block():
    """One call over every slot's image only while they are small together (AT_ONCE_PIXELS):
    32 `fast` images are, 16 `paper` ones (250x600) are not."""
    from dualm.common.bundle import build_untrained_bundle
    from dualm.common.config import load_preset
    from dualm.worker.engine import AT_ONCE_PIXELS

    paper = build_untrained_bundle(load_preset("paper"), seed=0)
    assert 16 * 250 * 600 > AT_ONCE_PIXELS >= 32 * 64 * 160
    assert not RolloutEngine(paper, slots=16)._convs_at_once
    fast = build_untrained_bundle(load_preset("fast"), seed=0)
    engine = RolloutEngine(fast, slots=32)
    if engine._gather and fast.vae.convs_batch_invariant((64, 160), 32):  # the backend allows it
        assert engine._convs_at_once


def test_evaluate_is_independent_of_slot_count_and_order(bundle):
    params = candidates(bundle, 5, seed=2)
    seeds = [11, 12]
    a = evaluate(bundle, params, seeds, slots=1, max_episode_steps=STEPS)
    b = evaluate(bundle, params, seeds, slots=8, max_episode_steps=STEPS)
    c = evaluate(bundle, params[::-1], seeds[::-1], slots=3, max_episode_steps=STEPS)
    assert a.returns.shape == (5, 2) and a.steps.shape == (5, 2)
    assert np.array_equal(a.returns, b.returns) and np.array_equal(a.steps, b.steps)
    assert np.array_equal(a.returns, c.returns[::-1, ::-1])
    assert len(np.unique(a.returns)) > 1  # different candidates really differ


def reference_return(bundle, params: np.ndarray, seed: int, policy: PolicyConfig,
                     runtime: str = "torch") -> tuple[float, int, float]:
    """One episode, one step at a time, written plainly. Every network call gets the engine's
    fixed block shape (KERNEL_BATCH rows, the episode in row 0) -- the numerics the engine
    promises -- so the two must agree bit for bit. ``runtime``: the encoder's (``vae.runtime``)."""
    env = make_env(bundle.preset.env)
    env.max_episode_steps = STEPS
    shape = policy_shape(policy, bundle.preset)
    net = BatchedWeights(shape, KERNEL_BATCH)
    net.load(0, params)
    obs, _ = env.reset(seed=seed)
    sm, om = bundle.state_model, bundle.obs_model
    hc_sm, hc_om = sm.initial_state(KERNEL_BATCH), om.initial_state(KERNEL_BATCH)
    block = slice(0, KERNEL_BATCH)

    def rows(x: np.ndarray) -> torch.Tensor:  # row 0 holds the episode, the rest are padding
        out = torch.zeros(KERNEL_BATCH, *x.shape, dtype=torch.from_numpy(x).dtype)
        out[0] = torch.from_numpy(x)
        return out

    total, steps, effort, done = 0.0, 0, 0.0, False
    while not done:
        with torch.inference_mode():
            s = rows(obs["state"])
            z = bundle.vae.encode_mean(rows(obs["image"]), runtime=runtime)
            inputs = [s, z, hc_sm[0], hc_om[0]] if shape.uses_hidden_states else [s, z]
            a = net.forward(torch.cat(inputs, dim=1), block)
            if shape.pd:  # the numpy form of the PD loop, which the single policy runs
                a = torch.from_numpy(pd_torques(a.numpy(), s.numpy()))
            if shape.uses_hidden_states:
                _, hc_sm = sm.step(s, a, hc_sm)
                _, hc_om = om.step(z, a, hc_om)
        for _ in range(policy.action_repeat):  # the decision is held for k steps
            obs, reward, terminated, truncated, _ = env.step(a[0].numpy())
            total += reward
            steps += 1
            effort += float(np.minimum(np.abs(a[0].numpy()), 1.0).sum())  # the torque asked for
            done = terminated or truncated
            if done:
                break
    return total, steps, effort


@pytest.mark.parametrize("kind,hidden,repeat,runtime,space", [
    ("dualm", None, 1, None, "torque"), ("so", None, 1, None, "torque"),
    ("dualm", 0, 1, None, "torque"), ("dualm", None, 3, None, "torque"),
    ("dualm", 0, 2, None, "torque"), ("dualm", None, 1, "torch", "torque"),
    ("dualm", None, 1, "onnxruntime", "torque"), ("dualm", None, 1, None, "pd"),
    ("dualm", 0, 1, None, "pd")])
def test_engine_matches_a_plain_one_episode_loop(bundle, kind, hidden, repeat, runtime, space):
    policy = PolicyConfig(kind=kind, hidden=bundle.preset.policy.hidden if hidden is None else hidden,
                          action_repeat=repeat, action_space=space)
    params = candidates(bundle, 3, seed=3, policy=policy)
    engine = RolloutEngine(bundle, policy, slots=4, max_episode_steps=STEPS, encoder_runtime=runtime)
    runtime = engine.encoder_runtime  # None: the bundle's
    tasks = [EpisodeTask((k, e), params[k], seed) for k in range(3) for e, seed in enumerate([21, 22])]
    for task, got in zip(tasks, engine.run(tasks), strict=True):
        k, _ = task.task_id
        total, steps, effort = reference_return(bundle, params[k], task.seed, policy, runtime)
        assert (got.episode_return, got.steps) == (total, steps)
        # The motor effort is the same sum, in float64 either way (a float32 sum would differ).
        assert got.effort == pytest.approx(effort, rel=1e-12) and 0 < got.effort <= 4 * steps


def test_early_stop_ends_stalled_episodes(bundle):
    # Only the output bias is set: a constant action near [1, 0, -1, 0], which holds the walker
    # up without walking (measured: no fall in 400 steps).
    params = np.zeros((1, candidates(bundle, 1).shape[1]), np.float32)
    params[0, -4:] = [3.0, 0.0, -3.0, 0.0]
    full = evaluate(bundle, params, [1], max_episode_steps=400)
    stopped = evaluate(bundle, params, [1], early_stop_steps=20, max_episode_steps=400)
    assert full.steps[0, 0] == 400
    assert 20 <= stopped.steps[0, 0] < 200
    engine = RolloutEngine(bundle, slots=1, early_stop_steps=20, max_episode_steps=400)
    stall = engine.run([EpisodeTask("s", params[0], 1)])[0]
    assert stall.stalled and stall.steps == stopped.steps[0, 0]
    short = RolloutEngine(bundle, slots=1, early_stop_steps=300, max_episode_steps=30)
    assert not short.run([EpisodeTask("c", params[0], 1)])[0].stalled  # the cap ended it


def test_a_larger_stall_progress_also_ends_episodes_that_creep(bundle):
    # Progress has to add up to stall_progress within each window: 10 units in 20 steps is more
    # than any walker moves, so every episode ends at exactly 20 steps, stalled; a pace rule
    # never ends an episode later than the 1-cm rule, and the default is the 1-cm rule.
    params = candidates(bundle, 6, seed=3)
    tasks = [EpisodeTask(k, params[k], 1 + k) for k in range(len(params))]

    def run(**kw):
        return RolloutEngine(bundle, slots=2, early_stop_steps=20, max_episode_steps=400, **kw).run(tasks)

    default, cm, strict = run(), run(stall_progress=0.01), run(stall_progress=10.0)
    assert [(r.steps, r.episode_return) for r in default] == [(r.steps, r.episode_return) for r in cm]
    assert all(r.stalled and r.steps == 20 for r in strict if not r.fell)
    assert sum(not r.fell for r in strict) >= 3
    paced = run(stall_progress=0.3)
    assert all(p.steps <= d.steps for p, d in zip(paced, default, strict=True))
    assert any(p.steps < d.steps for p, d in zip(paced, default, strict=True)), \
        [(p.steps, d.steps) for p, d in zip(paced, default, strict=True)]
    with pytest.raises(ValueError, match="stall_progress"):
        RolloutEngine(bundle, slots=1, early_stop_steps=20, stall_progress=0.0)


def test_bad_tasks_are_rejected_with_clear_errors(bundle):
    engine = RolloutEngine(bundle, slots=1, max_episode_steps=STEPS)
    n = engine.n_params
    with pytest.raises(ValueError, match=f"length {n}"):
        engine.submit(EpisodeTask(0, np.zeros(n - 1, np.float32), 0))
    with pytest.raises(ValueError, match="non-finite"):
        engine.submit(EpisodeTask(0, np.full(n, np.nan, np.float32), 0))
    engine.submit(EpisodeTask(0, np.zeros(n, np.float32), 0))
    with pytest.raises(ValueError, match="no free slot"):
        engine.submit(EpisodeTask(1, np.zeros(n, np.float32), 0))
    with pytest.raises(ValueError, match="slots must be at least 1"):
        RolloutEngine(bundle, slots=0)


def test_bundle_knows_its_policy_parameter_count(bundle):
    assert bundle.n_params == RolloutEngine(bundle, slots=1).n_params == 3044


def test_cancel_frees_the_slot_and_drops_the_episode(bundle):
    engine = RolloutEngine(bundle, slots=2, max_episode_steps=STEPS)
    params = candidates(bundle, 2, seed=4)
    engine.submit(EpisodeTask("keep", params[0], 1))
    engine.submit(EpisodeTask("drop", params[1], 2))
    engine.step()
    assert sorted(engine.running) == ["drop", "keep"]
    assert engine.cancel(["drop", "unknown"]) == 1
    assert engine.free_slots == 1 and engine.running == ["keep"]
    results = []
    while engine.live:
        results += engine.step()
    assert [r.task_id for r in results] == ["keep"]


def test_full_tasks_ignore_the_training_cap_and_early_stop(bundle):
    zero = np.zeros(candidates(bundle, 1).shape[1], np.float32)  # folds up and falls at ~118 steps
    engine = RolloutEngine(bundle, slots=2, early_stop_steps=10, max_episode_steps=30)
    capped, full = engine.run([EpisodeTask("t", zero, 3), EpisodeTask("f", zero, 3, full=True)])
    assert capped.steps <= 30 and not capped.fell
    assert full.steps > 30 and full.fell and not full.stalled
    assert full.max_x >= full.start_x and capped.max_x >= capped.start_x


def test_obstacle_start_is_deterministic_and_starts_further_along(bundle):
    params = candidates(bundle, 1, seed=4)[0]
    engine = RolloutEngine(bundle, slots=2, max_episode_steps=STEPS)
    a, b = engine.run([EpisodeTask("a", params, 21, "obstacle"), EpisodeTask("b", params, 21, "obstacle")])
    pad = engine.run([EpisodeTask("p", params, 21)])[0]
    assert a.episode_return == b.episode_return and a.start_x == b.start_x
    assert a.start_x > pad.start_x


def test_a_scaled_course_reaches_the_env_and_replays_in_any_slot(bundle):
    params = candidates(bundle, 1, seed=4)[0]
    engine = RolloutEngine(bundle, slots=3, max_episode_steps=STEPS)
    row = engine.submit(EpisodeTask("s", params, 21, obstacle_scale=0.5), row=2)
    assert engine.envs[row].walker.obstacle_scale == 0.5
    engine.cancel(["s"])
    a, b, full = engine.run([EpisodeTask("a", params, 21, obstacle_scale=0.5),
                             EpisodeTask("b", params, 21, obstacle_scale=0.5),
                             EpisodeTask("f", params, 21)])
    assert a.episode_return == b.episode_return and a.steps == b.steps
    assert engine.run([EpisodeTask("x", params, 21)])[0].episode_return == full.episode_return
    assert engine.envs[0].walker.obstacle_scale == 1.0  # the slot that ran "x"


def test_standardised_inputs_change_actions_but_not_determinism(bundle, tiny_bundle_path):
    import dataclasses

    b = load_bundle(tiny_bundle_path)
    b.policy_inputs.fit(torch.randn(500, b.policy_inputs.n_in) * 0.3 + 0.2)
    on = dataclasses.replace(b.preset.policy, standardise_inputs=True)
    params = candidates(b, 3, seed=6)
    raw = evaluate(b, params, [5], slots=3, max_episode_steps=STEPS)
    std = evaluate(b, params, [5], slots=3, policy=on, max_episode_steps=STEPS)
    again = evaluate(b, params[::-1], [5], slots=8, policy=on, max_episode_steps=STEPS)
    assert not np.array_equal(raw.returns, std.returns)
    assert np.array_equal(std.returns, again.returns[::-1])


def test_the_lidar_diagnostic_sees_the_envs_lidar_and_stays_deterministic(bundle):
    import dataclasses

    on = dataclasses.replace(bundle.preset.policy, lidar=True)
    shape = policy_shape(on, bundle.preset)
    params = candidates(bundle, 3, seed=8, policy=on)
    seeds = [5, 9]
    seeing = evaluate(bundle, params, seeds, slots=3, policy=on, max_episode_steps=STEPS)
    again = evaluate(bundle, params[::-1], seeds, slots=8, policy=on, max_episode_steps=STEPS)
    assert np.array_equal(seeing.returns, again.returns[::-1])
    blind = params.copy()  # the lidar's weights are the last ten columns of W1
    blind[:, : shape.hidden * shape.n_in].reshape(3, shape.hidden, shape.n_in)[:, :, -10:] = 0
    assert not np.array_equal(seeing.returns,
                              evaluate(bundle, blind, seeds, slots=3, policy=on,
                                       max_episode_steps=STEPS).returns)
    engine = RolloutEngine(bundle, on, slots=2)
    engine.submit(EpisodeTask("t", params[0], 5, start="obstacle"), row=1)
    # right after the reset (here moved before an obstacle), then after each step
    assert np.array_equal(engine._lidar[1], engine.envs[1].lidar_ranges())
    assert (engine._lidar[1] < 1).any()  # the rays reach the ground at the start
    for _ in range(3):
        engine.step()
        # what the policy sees next step is the env's lidar now
        assert np.array_equal(engine._lidar[1], engine.envs[1].lidar_ranges())


def test_a_linear_policy_widened_with_a_skip_path_replays_its_episodes_bit_for_bit(bundle):
    import dataclasses

    from dualm.common.policy import widened_linear

    linear = dataclasses.replace(bundle.preset.policy, hidden=0)
    skip = dataclasses.replace(bundle.preset.policy, hidden=4, skip=True)
    params = candidates(bundle, 2, seed=9, policy=linear)
    wide = np.stack([widened_linear(p, policy_shape(skip, bundle.preset), seed=i)
                     for i, p in enumerate(params)])
    seeds = [5, 9]
    before = evaluate(bundle, params, seeds, slots=2, policy=linear, max_episode_steps=STEPS)
    after = evaluate(bundle, wide, seeds, slots=3, policy=skip, max_episode_steps=STEPS)
    assert np.array_equal(before.returns, after.returns)
    wide[:, -8:] += 0.5  # the skip path (Ws, last in the vector) moves the walker
    assert not np.array_equal(before.returns, evaluate(bundle, wide, seeds, slots=2, policy=skip,
                                                       max_episode_steps=STEPS).returns)


def test_a_zero_policy_on_the_base_gait_is_the_gait_and_a_correction_stays_deterministic(bundle):
    import dataclasses

    from dualm.worker.evaluate import gait_episodes

    on = dataclasses.replace(bundle.preset.policy, base_gait="heuristic")
    n = policy_shape(on, bundle.preset).n_params
    seeds = [5, 9]
    zero = evaluate(bundle, np.zeros((1, n), np.float32), seeds, slots=2, policy=on)
    # the gait alone, outside the engine (the loop the baselines share)
    for e, alone in enumerate(gait_episodes(bundle.preset.env, seeds)):
        assert zero.returns[0, e] == alone["return"] and zero.steps[0, e] == alone["steps"]
    assert zero.steps.min() > STEPS  # the gait walks: its episodes outlast the cap below

    params = candidates(bundle, 3, seed=7, policy=on) * 0.1
    corrected = evaluate(bundle, params, seeds, slots=3, policy=on, max_episode_steps=STEPS)
    again = evaluate(bundle, params[::-1], seeds, slots=8, policy=on, max_episode_steps=STEPS)
    plain = evaluate(bundle, params, seeds, slots=3, max_episode_steps=STEPS)
    assert np.array_equal(corrected.returns, again.returns[::-1])
    assert not np.array_equal(corrected.returns, plain.returns)


def test_a_gated_policy_is_the_policy_with_its_gate_shut_the_gait_with_it_open_and_deterministic(bundle):
    """``base_gait = "gated"``: a = g gait + (1 - g) policy, g = sigmoid(Wg x + bg) -- a shut gate
    (bg = -100) replays the linear policy, an open one (bg = +30, g = 1 in float32) the gait alone,
    and a gate that opens on the inputs stays independent of slots and order."""
    import dataclasses

    from dualm.common.policy import with_gate
    from dualm.worker.evaluate import gait_episodes

    linear = dataclasses.replace(bundle.preset.policy, hidden=0)
    gated = dataclasses.replace(linear, base_gait="gated")
    shape = policy_shape(gated, bundle.preset)
    assert shape.gate and shape.n_params == policy_shape(linear, bundle.preset).n_params + shape.n_in + 1
    params = candidates(bundle, 2, seed=11, policy=linear)
    seeds = [5, 9]
    alone = evaluate(bundle, params, seeds, slots=2, policy=linear, max_episode_steps=STEPS)
    shut = np.stack([with_gate(p, shape, -100.0) for p in params])
    assert np.array_equal(evaluate(bundle, shut, seeds, slots=3, policy=gated,
                                   max_episode_steps=STEPS).returns, alone.returns)
    wide_open = evaluate(bundle, np.stack([with_gate(p, shape, 30.0) for p in params]), seeds,
                         slots=2, policy=gated)
    for e, gait in enumerate(gait_episodes(bundle.preset.env, seeds)):
        assert np.all(wide_open.returns[:, e] == gait["return"])
    ajar = shut.copy()
    ajar[:, -shape.n_in - 1:] = np.random.default_rng(3).normal(size=(2, shape.n_in + 1))
    once = evaluate(bundle, ajar, seeds, slots=2, policy=gated, max_episode_steps=STEPS)
    again = evaluate(bundle, ajar[::-1], seeds, slots=8, policy=gated, max_episode_steps=STEPS)
    assert np.array_equal(once.returns, again.returns[::-1])
    assert not np.array_equal(once.returns, alone.returns)


def test_a_policy_that_holds_its_actions_is_independent_of_slots_phase_and_neighbours(bundle):
    """Slots of one block decide on different steps (their episodes started at different times):
    a task's return still depends on its own episode alone, and holding changes the walk."""
    policy = PolicyConfig(action_repeat=3)
    params = candidates(bundle, 6, seed=4, policy=policy)
    seeds = [31, 32]
    alone = evaluate(bundle, params, seeds, slots=1, policy=policy, max_episode_steps=STEPS)
    many = evaluate(bundle, params[::-1], seeds, slots=5, policy=policy, max_episode_steps=STEPS)
    assert np.array_equal(alone.returns, many.returns[::-1]) and np.array_equal(alone.steps, many.steps[::-1])
    engine = RolloutEngine(bundle, policy, slots=8, max_episode_steps=STEPS)
    engine.submit(EpisodeTask("early", params[1], seed=33))
    engine.step()  # "early" is one step into its hold when the target starts beside it
    target = one_task(engine, EpisodeTask("t", params[0], seed=seeds[0]), row=6)
    assert (target.episode_return, target.steps) == (alone.returns[0, 0], alone.steps[0, 0])
    every_step = evaluate(bundle, params[:1], seeds[:1], slots=1, max_episode_steps=STEPS)
    assert every_step.returns[0, 0] != alone.returns[0, 0]


def test_action_repeat_is_checked_and_refuses_the_gait():
    from dualm.common.config import ConfigError

    for bad in (0, 17):
        with pytest.raises(ConfigError, match="action_repeat"):
            PolicyConfig(action_repeat=bad)
    with pytest.raises(ConfigError, match="base_gait 'none'"):
        PolicyConfig(action_repeat=2, base_gait="heuristic")
