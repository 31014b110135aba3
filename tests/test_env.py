"""DualMWalker-v0: spaces, determinism, the paper's reward, terrain control, rendering."""

from __future__ import annotations

import functools

import Box2D
import gymnasium as gym
import numpy as np
import pytest
from gymnasium.envs.box2d import bipedal_walker as bw
from gymnasium.utils.env_checker import check_env

import dualm.common  # noqa: F401  (registers DualMWalker-v0)
from dualm.common import env as env_module
from dualm.common.env import FALL_PENALTY, DualMWalker

FAST = (64, 160)


def rollout(env: DualMWalker, seed: int, actions: np.ndarray):
    obs, _ = env.reset(seed=seed)
    trace = [obs]
    rewards: list[float] = []
    for a in actions:
        obs, r, terminated, truncated, info = env.step(a)
        trace.append(obs)
        rewards.append(r)
        if terminated or truncated:
            break
    return trace, rewards, info, terminated


def test_spaces_and_dtypes():
    env = gym.make("DualMWalker-v0")
    obs, _ = env.reset(seed=0)
    assert env.observation_space["state"].shape == (14,)
    assert env.observation_space["image"].shape == (250, 600)
    assert env.action_space.shape == (4,)
    assert obs["state"].dtype == np.float32 and obs["state"].shape == (14,)
    assert obs["image"].dtype == np.uint8 and obs["image"].shape == (250, 600)
    assert env.observation_space.contains(obs)
    fast = DualMWalker(image_shape=FAST)
    assert fast.reset(seed=0)[0]["image"].shape == FAST


class _GymnasiumStep(env_module._CourseWalker):
    """Our course walker stepped by gymnasium's own ``BipedalWalker.step`` (lidar skipped)."""

    step = bw.BipedalWalker.step


@pytest.mark.parametrize("terrain", [("grass",), ("grass", "stairs_up", "stairs_down", "pit")])
def test_state_is_gymnasiums_first_14_values_step_by_step(terrain):
    obstacles = tuple(k for k in terrain if k != "grass")
    for seed in range(3):
        ours, ref = env_module._CourseWalker(obstacles), _GymnasiumStep(obstacles)
        s, _ = ours.reset(seed=seed)
        r, _ = ref.reset(seed=seed)
        assert len(r) == 24 and np.array_equal(s, r[:14])
        rng = np.random.default_rng(seed)
        for t in range(300):
            action = rng.uniform(-1, 1, 4).astype(np.float32)
            s, _, s_done, _, _ = ours.step(action)
            r, _, r_done, _, _ = ref.step(action)
            assert np.array_equal(s, r[:14]) and s_done == r_done, (seed, t)
            if s_done:
                break
    env = DualMWalker(image_shape=FAST, terrain=terrain)
    obs, _ = env.reset(seed=3)
    assert obs["state"].shape == (14,) and obs["state"].dtype == np.float32


class _GymnasiumLidar(_GymnasiumStep):
    """gymnasium's own step with its lidar cast (the world's real ``RayCast``)."""

    def reset(self, **kwargs):
        out = super().reset(**kwargs)
        self.world.RayCast = functools.partial(Box2D.b2World.RayCast, self.world)
        return out


def test_lidar_ranges_are_gymnasiums_last_10_values():
    for seed in range(3):
        ours, ref = env_module._CourseWalker(("stairs_up", "stairs_down", "pit")), \
            _GymnasiumLidar(("stairs_up", "stairs_down", "pit"))
        ours.reset(seed=seed)
        ref.reset(seed=seed)
        rng = np.random.default_rng(seed)
        hits = 0
        for t in range(200):
            action = rng.uniform(-1, 1, 4).astype(np.float32)
            _, _, done, _, _ = ours.step(action)
            r, _, _, _, _ = ref.step(action)
            lidar = ours.lidar_ranges()
            assert lidar.dtype == np.float32 and np.array_equal(lidar, r[14:]), (seed, t)
            hits += int((lidar < 1).sum())
            if done:
                break
        assert hits > 0  # the rays reach the ground
    env = DualMWalker(image_shape=FAST)
    env.reset(seed=1)
    assert env.lidar_ranges().shape == (10,)


def test_reset_and_step_are_deterministic_for_a_seed():
    actions = np.random.default_rng(0).uniform(-1, 1, (80, 4)).astype(np.float32)
    a = rollout(DualMWalker(image_shape=FAST), 7, actions)
    b = rollout(DualMWalker(image_shape=FAST), 7, actions)
    assert np.array_equal(a[0][0]["image"], b[0][0]["image"])
    assert a[1] == b[1]
    for oa, ob in zip(a[0], b[0], strict=True):
        assert np.array_equal(oa["state"], ob["state"]) and np.array_equal(oa["image"], ob["image"])
    # A reused env replays a seed bit for bit after other episodes (the engine reuses envs).
    reused = DualMWalker(image_shape=FAST)
    rollout(reused, 3, actions)
    c = rollout(reused, 7, actions)
    assert c[1] == a[1] and np.array_equal(c[0][-1]["image"], a[0][-1]["image"])
    other = DualMWalker(image_shape=FAST)
    other.reset(seed=8)
    assert other.course != reused.course or not np.array_equal(
        other.reset(seed=8)[0]["image"], a[0][0]["image"]
    )


@pytest.mark.parametrize("shape", [FAST, (250, 600)])
def test_frames_drawn_into_a_buffer_are_the_frames_drawn_anew(shape):
    """``draw_into`` (the engine's in-place frames) changes where a frame goes, not its pixels."""
    actions = np.random.default_rng(1).uniform(-1, 1, (40, 4)).astype(np.float32)
    own = DualMWalker(image_shape=shape)
    into = DualMWalker(image_shape=shape)
    buffer = np.zeros((2, *shape), np.uint8)
    into.draw_into(buffer[1])
    for seed in (5, 6):  # a second episode on the same env and buffer
        expected, _, _, _ = rollout(own, seed, actions)
        obs, _ = into.reset(seed=seed)
        assert np.shares_memory(obs["image"], buffer[1])
        assert np.array_equal(buffer[1], expected[0]["image"])
        for a, want in zip(actions, expected[1:]):
            obs, *_ = into.step(a)
            assert np.array_equal(buffer[1], want["image"])
    assert not buffer[0].any()  # nothing outside its row
    with pytest.raises(ValueError, match="draw_into needs"):
        into.draw_into(np.zeros(shape, np.float32))
    with pytest.raises(ValueError, match="draw_into needs"):
        into.draw_into(np.zeros((shape[0], shape[1] * 2), np.uint8)[:, ::2])


def test_scripted_fall_gives_minus_ten_and_terminates():
    env = DualMWalker(image_shape=FAST)
    env.reset(seed=0)
    x0 = env.hull_x
    actions = np.tile(np.array([1, -1, 1, -1], np.float32), (300, 1))
    _, rewards, info, terminated = rollout(env, 0, actions)
    assert terminated and info["fell"]
    assert info["hull_x"] == pytest.approx(env.hull_x)
    # The last reward is that step's progress plus the fall penalty.
    assert rewards[-1] < FALL_PENALTY + 0.5 and rewards[-1] > FALL_PENALTY - 0.5
    assert sum(rewards) == pytest.approx(env.hull_x - x0 + FALL_PENALTY, abs=1e-4)


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_return_equals_hull_displacement(seed):
    env = DualMWalker(image_shape=FAST)
    env.reset(seed=seed)
    x0 = env.hull_x
    rng = np.random.default_rng(seed)
    # A smoothed random gait walks a few metres before it falls or time runs out.
    actions = np.cumsum(rng.normal(0, 0.3, (600, 4)), axis=0).clip(-1, 1).astype(np.float32)
    _, rewards, info, _ = rollout(env, seed, actions)
    expected = env.hull_x - x0 + (FALL_PENALTY if info["fell"] else 0.0)
    assert sum(rewards) == pytest.approx(expected, abs=1e-4)


def test_time_limit_truncates():
    env = DualMWalker(image_shape=FAST, max_episode_steps=25)
    env.reset(seed=0)
    stand = np.array([1, 0, -1, 0], np.float32)  # holds the walker up (measured: no fall)
    for t in range(25):
        _, _, terminated, truncated, _ = env.step(stand)
        assert not terminated
        assert truncated == (t == 24)


def _obstacle_boxes(env: DualMWalker) -> list[np.ndarray]:
    boxes = []
    for body in env.walker.terrain:
        for f in body.fixtures:
            if len(f.shape.vertices) > 2:
                boxes.append(np.asarray([body.transform * v for v in f.shape.vertices]))
    return boxes


@pytest.mark.parametrize(
    "terrain,stumps,allowed",
    [
        (("grass", "pit"), False, {"pit"}),
        (("grass", "stairs_up"), False, {"stairs_up"}),
        (("grass", "stairs_down"), False, {"stairs_down"}),
        (("grass", "stairs_up", "stairs_down", "pit"), False, {"stairs_up", "stairs_down", "pit"}),
        (("grass", "pit"), True, {"pit", "stump"}),
        (("grass",), False, set()),
    ],
)
def test_only_the_chosen_terrain_kinds_occur(terrain, stumps, allowed):
    env = DualMWalker(image_shape=FAST, terrain=terrain, stumps=stumps)
    seen: set[str] = set()
    for seed in range(6):
        env.reset(seed=seed)
        seen |= {k for k, _ in env.course}
        boxes = _obstacle_boxes(env)
        heights = [np.ptp(b[:, 1]) / bw.TERRAIN_STEP for b in boxes]
        widths = [np.ptp(b[:, 0]) / bw.TERRAIN_STEP for b in boxes]
        # Geometry, independent of the course record: pits are 1 wide and 4 deep, stair steps
        # 4 wide and 1 high, stumps 1-2 square.
        if "pit" not in allowed:
            assert not any(h == pytest.approx(4) and w == pytest.approx(1) for h, w in zip(heights, widths, strict=True))
        if not allowed & {"stairs_up", "stairs_down"}:
            assert not any(w == pytest.approx(4) and h == pytest.approx(1) for h, w in zip(heights, widths, strict=True))
        if not allowed:
            assert boxes == []
        if allowed <= {"stairs_up"} and boxes:
            assert _stairs_direction(boxes) == {+1}
        if allowed <= {"stairs_down"} and boxes:
            assert _stairs_direction(boxes) == {-1}
    assert seen == allowed


def _stairs_direction(boxes: list[np.ndarray]) -> set[int]:
    """Sign of the height change between consecutive stair steps that touch."""
    steps = sorted((b[:, 0].min(), b[:, 0].max(), b[:, 1].max()) for b in boxes)
    return {
        int(np.sign(b[2] - a[2])) for a, b in zip(steps, steps[1:]) if abs(b[0] - a[1]) < 1e-6
    }


def test_image_shows_walker_and_terrain_and_moves_with_the_walker():
    env = DualMWalker()
    obs, _ = env.reset(seed=0)
    img = obs["image"].astype(int)
    assert img.std() > 20  # sky, ground and walker, not a flat frame
    assert len(np.unique(img)) > 5
    # The walker: the frame differs from the bare terrain strip at the same scroll.
    left = env._grey_cam.scroll_px(env.hull_x)
    bare = env._grey_strip[:, left : left + 600].astype(int)
    walker = img != bare
    assert 500 < walker.sum() < 20000
    # Terrain: the lower rows are ground (darker than the sky), the upper rows sky.
    assert img[-5:].mean() < img[:20].mean() - 40
    stand = np.array([1, 0, -1, 0], np.float32)
    for _ in range(40):
        obs, *_ = env.step(stand)
    left2 = env._grey_cam.scroll_px(env.hull_x)
    walker2 = obs["image"].astype(int) != env._grey_strip[:, left2 : left2 + 600].astype(int)
    assert (walker ^ walker2).sum() > 100  # the legs moved
    moved = DualMWalker()
    moved.reset(seed=0, options={"start_x": 40.0})
    assert moved.hull_x == pytest.approx(40.0, abs=0.3)
    assert not np.array_equal(moved._observation(np.zeros(24))["image"], obs["image"])


def test_rgb_array_render_is_colour_view():
    env = DualMWalker(image_shape=FAST, render_mode="rgb_array")
    env.reset(seed=0)
    frame = env.render()
    assert frame.shape == (400, 600, 3) and frame.dtype == np.uint8
    assert (frame[..., 0] != frame[..., 2]).any()  # really colour


@pytest.mark.parametrize(
    "kwargs,match",
    [
        ({"terrain": ("grass", "lava")}, "unknown terrain kind 'lava'"),
        ({"terrain": ("pit",)}, "must include 'grass'"),
        ({"image_shape": (0, 160)}, "must be positive"),
        ({"image_shape": (64,)}, "two integers"),
        ({"max_episode_steps": 0}, "positive integer"),
        ({"render_mode": "human"}, "render_mode"),
    ],
)
def test_bad_arguments_raise_clear_value_errors(kwargs, match):
    with pytest.raises(ValueError, match=match):
        DualMWalker(**kwargs)


def test_passes_gymnasium_env_checker():
    check_env(DualMWalker(image_shape=FAST), skip_render_check=True)
    check_env(DualMWalker(image_shape=FAST, render_mode="rgb_array").unwrapped)


def test_obstacles_know_where_they_start_and_end():
    env = DualMWalker(image_shape=(64, 160))
    step = env_module.bw.TERRAIN_STEP
    for seed in range(6):
        env.reset(seed=seed)
        obstacles = env.obstacles
        assert [(o.kind, o.start) for o in obstacles] == env.course
        for o, nxt in zip(obstacles, obstacles[1:]):
            assert o.start < o.end < nxt.start  # grass between obstacles
        for o in obstacles[:-1]:
            width = round((o.end - o.start) / step)
            # gymnasium's sizes: stairs of 3-4 steps x 4 terrain steps; pits of 3-4 plus 2 walls
            assert width in ({12, 16} if o.kind.startswith("stairs") else {5, 6}), (o, width)


def test_obstacle_start_lands_on_the_grass_before_an_obstacle():
    env = DualMWalker(image_shape=(64, 160))
    for seed in range(8):
        obs, _ = env.reset(seed=seed, options={"start": "obstacle"})
        x = env.hull_x
        ahead = [o for o in env.obstacles if o.start > x]
        lo, hi = env_module.START_BEFORE
        assert ahead and lo - 0.3 <= ahead[0].start - x <= hi + 0.3, seed
        again, _ = env.reset(seed=seed, options={"start": "obstacle"})
        assert np.array_equal(obs["image"], again["image"])  # the seed picks the start
        env.reset(seed=seed)
        assert env.hull_x < x  # the pad start is before every obstacle start
    with pytest.raises(ValueError, match="must be one of"):
        env.reset(seed=0, options={"start": "middle"})


def test_flat_start_is_the_same_seed_without_obstacles():
    env = DualMWalker(image_shape=(64, 160))
    env.reset(seed=9)
    assert env.obstacles
    obs, _ = env.reset(seed=9, options={"start": "flat"})
    assert env.obstacles == []
    assert all(len(b.fixtures[0].shape.vertices) == 2 for b in env.walker.terrain)  # edges only
    again, _ = env.reset(seed=9, options={"start": "flat"})
    assert np.array_equal(obs["image"], again["image"])
    env.reset(seed=9)
    assert env.obstacles  # the next ordinary reset has its obstacles back


def test_pits_start_is_the_same_seed_with_every_obstacle_a_pit():
    env = DualMWalker(image_shape=(64, 160))
    env.reset(seed=9)
    own = env.obstacles
    obs, _ = env.reset(seed=9, options={"start": "pits"})
    pits = env.obstacles
    assert {o.kind for o in pits} == {"pit"} and len(pits) >= 5
    assert {o.kind for o in own} != {"pit"}  # the seed's own course has other obstacles
    again, _ = env.reset(seed=9, options={"start": "pits"})
    assert np.array_equal(obs["image"], again["image"]) and env.obstacles == pits
    env.reset(seed=9)
    assert env.obstacles == own  # an ordinary reset is the seed's own course again
    # the same courses as an env whose terrain has no other obstacle
    only = DualMWalker(image_shape=(64, 160), terrain=("grass", "pit"))
    only.reset(seed=9)
    assert only.obstacles == pits
    with pytest.raises(ValueError, match="needs pits"):
        DualMWalker(image_shape=(64, 160), terrain=("grass", "stairs_up")).reset(
            seed=0, options={"start": "pits"})


def test_scaled_obstacles_keep_the_course_and_scale_its_heights():
    env = DualMWalker(image_shape=FAST)
    env.reset(seed=5)
    full_y = np.asarray(env.walker.terrain_y)
    full_obstacles = env.obstacles
    full_boxes = _obstacle_boxes(env)
    env.reset(seed=5, options={"obstacle_scale": 0.4})
    y = np.asarray(env.walker.terrain_y)
    assert env.obstacles == full_obstacles  # where they are is the seed's
    assert np.array_equal(np.asarray(env.walker.terrain_x), np.arange(len(y)) * bw.TERRAIN_STEP)
    first = round(full_obstacles[0].start / bw.TERRAIN_STEP)
    assert np.array_equal(y[:first + 1], full_y[:first + 1])  # the grass before the first one
    for ob in full_obstacles:
        i0, i1 = round(ob.start / bw.TERRAIN_STEP), round(ob.end / bw.TERRAIN_STEP)
        if i1 > len(y):
            continue
        # every height change inside an obstacle is 0.4 of the full course's
        assert np.allclose(np.diff(y[i0:i1]), 0.4 * np.diff(full_y[i0:i1]))
        if ob.kind == "pit":
            assert np.isclose(y[i0:i1].min() - y[i0], 0.4 * (full_y[i0:i1].min() - full_y[i0]))
    # the grass between obstacles keeps its shape, shifted by what the stairs no longer climb
    grass = [i for i in range(1, len(y)) if not any(
        o.start <= (i - 1) * bw.TERRAIN_STEP + 1e-9 and i * bw.TERRAIN_STEP <= o.end + 1e-9
        for o in full_obstacles)]
    assert np.allclose(np.diff(y)[np.asarray(grass) - 1], np.diff(full_y)[np.asarray(grass) - 1])
    # the bodies: as many, at the same x, the stair steps and pit walls 0.4 as tall
    boxes = _obstacle_boxes(env)
    assert len(boxes) == len(full_boxes)
    for b, fb in zip(boxes, full_boxes, strict=True):
        assert np.allclose(b[:, 0], fb[:, 0])
        assert np.isclose(np.ptp(b[:, 1]), 0.4 * np.ptp(fb[:, 1]))


def test_a_scaled_course_replays_bit_for_bit_and_leaves_the_full_course_as_it_was():
    actions = np.random.default_rng(1).uniform(-1, 1, (120, 4)).astype(np.float32)

    def run(env: DualMWalker, scale: float):
        obs, _ = env.reset(seed=11, options={"obstacle_scale": scale})
        frames, rewards = [obs["image"].copy()], []
        for a in actions:
            obs, r, term, trunc, _ = env.step(a)
            frames.append(obs["image"].copy())
            rewards.append(r)
            if term or trunc:
                break
        return frames, rewards

    env = DualMWalker(image_shape=FAST)
    full = run(env, 1.0)
    first = run(DualMWalker(image_shape=FAST), 0.5)  # a new env: the course is made for it
    again = run(env, 0.5)                            # a reused one: from the cache
    assert first[1] == again[1] and all(np.array_equal(a, b) for a, b in zip(first[0], again[0]))
    assert first[1][0] == full[1][0]  # the same initial push on the same pad
    back = run(env, 1.0)
    assert back[1] == full[1] and all(np.array_equal(a, b) for a, b in zip(back[0], full[0]))
    env.reset(seed=11, options={"obstacle_scale": 0.5})
    assert not np.array_equal(np.asarray(env.walker.terrain_y),
                              np.asarray(env_module._COURSES.get((env.walker.obstacles, 11)).terrain_y))


@pytest.mark.parametrize("scale", [0.05, 1.5])
def test_an_obstacle_scale_out_of_range_is_refused(scale):
    with pytest.raises(ValueError, match="obstacle_scale' must be in"):
        DualMWalker(image_shape=FAST).reset(seed=0, options={"obstacle_scale": scale})
