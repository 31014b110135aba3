"""`DualMWalker-v0`: gymnasium's hardcore BipedalWalker seen through a third-person grey camera.

Section IV.A of the paper: the 16 lidar values are replaced by an image of the walker and the
terrain; the state keeps the 14 proprioceptive values. The physics is gymnasium's own walker, reused
by subclassing; only its course generator's choice of obstacle is steered (see ``_CourseRandom``).

Rendering is done with OpenCV straight into grey at the target size: the terrain is static within
an episode, so it is drawn once per reset into a long strip that each step slices; only the walker
(five polygons) is drawn per step.
"""

from __future__ import annotations

import math
from collections import OrderedDict
from dataclasses import dataclass
from typing import Any, NamedTuple

import Box2D
import cv2
import gymnasium as gym
import numpy as np
from gymnasium import spaces
from gymnasium.envs.box2d import bipedal_walker as bw

from dualm.common import ENV_ID  # noqa: F401  (registered on package import)
from dualm.common.config import OBSTACLE_SCALE_RANGE, EnvConfig
from dualm.common.seeds import HELD_OUT_BIT, START_KINDS
from dualm.common.spaces import FALL_PENALTY, N_ACTION, N_LIDAR, N_STATE

VIEW_H, VIEW_W = bw.VIEWPORT_H, bw.VIEWPORT_W  # gymnasium's 400x600 third-person view
CROP_H = 250  # the paper keeps the lower 250 rows of the grey view (Fig. 4)
START_X = bw.TERRAIN_STEP * bw.TERRAIN_STARTPAD / 2
END_X = (bw.TERRAIN_LENGTH - bw.TERRAIN_GRASS) * bw.TERRAIN_STEP
"""gymnasium ends an episode once the hull passes this x (world units)."""
COURSE_LENGTH = bw.TERRAIN_LENGTH * bw.TERRAIN_STEP
START_BEFORE = (0.6, 1.6)
"""A start before an obstacle lies this many world units (uniform range) before it: on the grass
gap (2.3 to 4.2 units long), so the walker lands on flat ground with the obstacle in view."""

# gymnasium's obstacle codes in `_generate_terrain`; it picks one with integers(1, _STATES_).
_GYM_CODE = {"stump": 1, "stairs_up": 2, "stairs_down": 2, "pit": 3}
_N_GYM_STATES = 4  # gymnasium: GRASS, STUMP, STAIRS, PIT, _STATES_ = range(5)
# gymnasium's lidar fan: ray i leaves the hull at 1.5 * i / 10 rad from straight down, towards the
# front, LIDAR_RANGE long; each ray's end offset, computed as gymnasium computes it per step.
_LIDAR_REACH = [(math.sin(1.5 * i / 10.0) * bw.LIDAR_RANGE, math.cos(1.5 * i / 10.0) * bw.LIDAR_RANGE)
                for i in range(N_LIDAR)]

# gymnasium's colours (RGB); grey uses ITU-R BT.601 luma, the same weights as cv2.COLOR_RGB2GRAY.
SKY = (215, 215, 255)
GROUND = (102, 153, 76)
OBSTACLE_FILL, OBSTACLE_EDGE = (255, 255, 255), (153, 153, 153)
FLAG = (230, 51, 0)


class Obstacle(NamedTuple):
    """One obstacle of a course: kind (``stairs_up``, ``stairs_down``, ``pit``, ``stump``) and the
    world x where it starts and where the grass after it begins."""

    kind: str
    start: float
    end: float


def _grey(rgb: tuple[int, int, int]) -> int:
    r, g, b = rgb
    return int(round(0.299 * r + 0.587 * g + 0.114 * b))


class _StripCache:
    """Terrain strips by (env config, course seed), shared by the envs of a process.

    All candidates of a generation run the same episode seeds (common random numbers), so each
    course is drawn once per process instead of once per candidate. Bounded by bytes, LRU.
    """

    def __init__(self, max_bytes: int = 64 << 20):
        self.max_bytes = max_bytes
        self._strips: OrderedDict[Any, np.ndarray] = OrderedDict()
        self._bytes = 0

    def get(self, key) -> np.ndarray | None:
        strip = self._strips.get(key)
        if strip is not None:
            self._strips.move_to_end(key)
        return strip

    def put(self, key, strip: np.ndarray) -> None:
        strip.setflags(write=False)  # frames are copies; the cached strip is never drawn on
        self._strips[key] = strip
        self._bytes += strip.nbytes
        while self._bytes > self.max_bytes and len(self._strips) > 1:
            _, old = self._strips.popitem(last=False)
            self._bytes -= old.nbytes


_STRIPS = _StripCache()


class _CourseRandom:
    """Stands in for the walker's `np_random` while gymnasium generates the course.

    gymnasium picks the next obstacle with ``integers(1, 4)`` and the stair direction with
    ``random() > 0.5``; those two draws are answered from the chosen terrain set, every other draw
    goes to the real generator. This keeps gymnasium's generator instead of copying it.
    """

    def __init__(self, rng: np.random.Generator, obstacles: tuple[str, ...], walker: Any):
        self._rng = rng
        self._obstacles = obstacles
        self._walker = walker
        self._stairs_up: bool | None = None
        self.course: list[tuple[str, float]] = []
        self.ends: list[float] = []
        """World x where each obstacle of ``course`` ends (the grass after it begins)."""

    def integers(self, low, high=None, *args, **kwargs):
        if low == bw.TERRAIN_GRASS // 2 and len(self.ends) < len(self.course):
            # gymnasium draws the next grass length when an obstacle's counter runs out: the
            # obstacle ends here and the grass begins at the next terrain index.
            self.ends.append(len(self._walker.terrain_x) * bw.TERRAIN_STEP)
        if low == 1 and high == _N_GYM_STATES and not args and not kwargs:
            kind = self._obstacles[int(self._rng.integers(len(self._obstacles)))]
            if kind.startswith("stairs"):
                self._stairs_up = kind == "stairs_up"
            # The obstacle is laid from the next terrain index on.
            self.course.append((kind, len(self._walker.terrain_x) * bw.TERRAIN_STEP))
            return _GYM_CODE[kind]
        return self._rng.integers(low, high, *args, **kwargs)

    def random(self, *args, **kwargs):
        if self._stairs_up is not None and not args and not kwargs:
            up, self._stairs_up = self._stairs_up, None
            self._rng.random()  # keep the stream's length the same as gymnasium's
            return 0.75 if up else 0.25
        return self._rng.random(*args, **kwargs)

    def __getattr__(self, name: str) -> Any:
        return getattr(self._rng, name)


def _no_ray_cast(*_args) -> None:
    return None


@dataclass(frozen=True)
class _Course:
    """Everything gymnasium's course generator made for one seed, to rebuild it without rerunning
    it: the terrain profile, the static bodies' shapes in creation order, and the walker's RNG
    state after the course and the clouds (so the initial push that follows is the same draw)."""

    terrain_x: list
    terrain_y: list
    terrain_poly: list
    bodies: list
    """(kind, vertices, color1, color2) per static body, in gymnasium's creation order."""
    course: list
    course_ends: list
    rng_state: dict


class _CourseCache:
    """Generated courses by (obstacle set, walker seed), shared by the envs of a process (LRU).

    All candidates of a generation run the same episode seeds, and gymnasium's generator is pure
    Python over 200 terrain steps (half of a reset): each course is generated once per process
    and rebuilt from its geometry afterwards. The rebuilt world is created with the same calls in
    the same order as gymnasium's, so the physics is bit-identical to a generated one.
    """

    def __init__(self, max_courses: int = 256):
        self.max_courses = max_courses
        self._courses: OrderedDict[Any, _Course] = OrderedDict()

    def get(self, key) -> _Course | None:
        course = self._courses.get(key)
        if course is not None:
            self._courses.move_to_end(key)
        return course

    def put(self, key, course: _Course) -> None:
        self._courses[key] = course
        while len(self._courses) > self.max_courses:
            self._courses.popitem(last=False)


_COURSES = _CourseCache()


def scaled_course(c: _Course, scale: float) -> _Course:
    """The same course with every obstacle's height changes times ``scale`` (a curriculum, not the
    paper: stairs ``scale`` times as high, pits ``scale`` times as deep; positions, widths and the
    grass between them unchanged).

    Each obstacle section's heights are scaled about the ground where it begins, and the ground
    after it is shifted by what its stairs no longer climb or descend, so the terrain stays
    continuous. The obstacle bodies (stair blocks, pit walls) get the same vertical map as the
    ground of their section; the walker's RNG state is the course's, so the initial push is the
    same draw as on the full-height course.
    """
    step = bw.TERRAIN_STEP
    y = np.asarray(c.terrain_y, np.float64)
    out = y.copy()
    sections: list[tuple[float, float, float]] = []  # (x0, ground where it begins, shift)
    shift, grass_from = 0.0, 0
    for (_, x0), x1 in zip(c.course, c.course_ends, strict=True):
        i0, i1 = round(x0 / step), min(round(x1 / step), len(y))
        if i0 >= len(y):  # drawn on the terrain's last step: never laid
            break
        out[grass_from:i0] = y[grass_from:i0] - shift
        base = float(y[i0])
        out[i0:i1] = base - shift + scale * (y[i0:i1] - base)
        sections.append((x0, base, shift))
        shift += (1.0 - scale) * (float(y[i1 - 1]) - base)
        grass_from = i1
    out[grass_from:] = y[grass_from:] - shift

    def body_map(vertices: list) -> list:
        x_min = min(v[0] for v in vertices)
        _, base, s = next((sec for sec in reversed(sections) if sec[0] <= x_min + 1e-6),
                          (0.0, 0.0, 0.0))
        return [(vx, base - s + scale * (vy - base)) for vx, vy in vertices]

    terrain_y = out.tolist()
    xs = c.terrain_x
    polygons = [(k, body_map(v), c1, c2) for k, v, c1, c2 in c.bodies if k == "polygon"]
    edges = [(k, [(xs[i], terrain_y[i]), (xs[i + 1], terrain_y[i + 1])], c1, c2)
             for i, (k, _, c1, c2) in enumerate(b for b in c.bodies if b[0] == "edge")]
    poly = [([(xs[i], terrain_y[i]), (xs[i + 1], terrain_y[i + 1]), (xs[i + 1], 0), (xs[i], 0)], colour)
            for i, (_, colour) in enumerate(c.terrain_poly)]
    return _Course(list(xs), terrain_y, poly, polygons + edges, list(c.course),
                   list(c.course_ends), dict(c.rng_state))


class _CourseWalker(bw.BipedalWalker):
    """gymnasium's walker whose hardcore course draws obstacles only from ``obstacles``."""

    def __init__(self, obstacles: tuple[str, ...]):
        super().__init__(render_mode=None, hardcore=bool(obstacles))
        self.obstacles = obstacles
        self.course: list[tuple[str, float]] = []
        self.course_ends: list[float] = []
        self._key: tuple | None = None
        self._cached: _Course | None = None
        self.drawn_from = obstacles
        """The obstacle kinds this episode's course draws from."""
        self.obstacle_scale = 1.0
        """This episode's obstacle heights as a share of gymnasium's (``scaled_course``)."""

    def reset(self, *, seed: int | None = None, options: dict | None = None,
              drawn_from: tuple[str, ...] | None = None, obstacle_scale: float = 1.0):
        """``drawn_from``: the obstacle kinds of this course instead of ``obstacles`` (the seed's
        own spacing); ``()`` is a course of grass only. ``obstacle_scale``: the course with its
        obstacles' heights scaled (``scaled_course``; needs a seed)."""
        drawn_from = self.obstacles if drawn_from is None else drawn_from
        scaled = None
        if obstacle_scale != 1.0:
            if seed is None:
                raise ValueError("a scaled course needs a seed")
            scaled = self._scaled(int(seed), drawn_from, float(obstacle_scale))
        self.drawn_from = drawn_from
        self.obstacle_scale = float(obstacle_scale)
        self.hardcore = bool(self.drawn_from)
        # A fresh Box2D world per episode: a reused world keeps broad-phase state from the bodies
        # of earlier episodes, so the same seed would not replay bit for bit on a reused env.
        self._destroy()
        self.world = Box2D.b2World()
        # The paper replaces the lidar with the camera image, so gymnasium's ten lidar ray casts
        # per step are skipped (a quarter of its step time); those values are not observed.
        self.world.RayCast = _no_ray_cast
        if scaled is not None:  # rebuilt from its geometry; never stored under the full course's key
            self._key, self._cached = None, scaled
        else:
            self._key = None if seed is None else (self.drawn_from, int(seed))
            self._cached = _COURSES.get(self._key) if self._key is not None else None
        return super().reset(seed=seed, options=options)

    def _scaled(self, seed: int, drawn_from: tuple[str, ...], scale: float) -> _Course:
        """The scaled course of a seed, from the cache or made from the full-height one (which a
        plain reset generates and caches first)."""
        key = (drawn_from, seed, scale)
        course = _COURSES.get(key)
        if course is None:
            full = _COURSES.get((drawn_from, seed))
            if full is None:
                self.reset(seed=seed, drawn_from=drawn_from)
                full = _COURSES.get((drawn_from, seed))
                assert full is not None  # the reset just put it there
            course = scaled_course(full, scale)
            _COURSES.put(key, course)
        return course

    @property
    def body(self) -> Box2D.b2Body:
        """The hull (gymnasium types it optional: it exists from the first reset on)."""
        assert self.hull is not None, "reset() first"
        return self.hull

    def step(self, action: np.ndarray):
        """gymnasium's step reduced to what this env observes: the same motor commands (element
        for element the same float32 arithmetic), the same ``world.Step``, and the 14 state
        values in its order and formulas -- bit-identical to them (``tests/test_env.py``). Left
        out: the lidar (replaced by the camera), gymnasium's shaping reward (this env has its
        own) and its per-joint scalar ``np.clip`` calls (a sixth of the step's time)."""
        a = np.asarray(action)
        if a.dtype.kind != "f":  # gymnasium's reset steps with an int array of zeros
            a = a.astype(np.float32)
        speed = np.sign(a)
        torque = (bw.MOTORS_TORQUE * np.clip(np.abs(a), 0, 1)).tolist()
        j = self.joints
        j[0].motorSpeed, j[0].maxMotorTorque = float(bw.SPEED_HIP * speed[0]), torque[0]
        j[1].motorSpeed, j[1].maxMotorTorque = float(bw.SPEED_KNEE * speed[1]), torque[1]
        j[2].motorSpeed, j[2].maxMotorTorque = float(bw.SPEED_HIP * speed[2]), torque[2]
        j[3].motorSpeed, j[3].maxMotorTorque = float(bw.SPEED_KNEE * speed[3]), torque[3]
        self.world.Step(1.0 / bw.FPS, 6 * 30, 2 * 30)
        hull = self.body
        pos, vel = hull.position, hull.linearVelocity
        state = np.array([
            hull.angle,
            2.0 * hull.angularVelocity / bw.FPS,
            0.3 * vel.x * (bw.VIEWPORT_W / bw.SCALE) / bw.FPS,
            0.3 * vel.y * (bw.VIEWPORT_H / bw.SCALE) / bw.FPS,
            j[0].angle, j[0].speed / bw.SPEED_HIP,
            j[1].angle + 1.0, j[1].speed / bw.SPEED_KNEE,
            1.0 if self.legs[1].ground_contact else 0.0,
            j[2].angle, j[2].speed / bw.SPEED_HIP,
            j[3].angle + 1.0, j[3].speed / bw.SPEED_KNEE,
            1.0 if self.legs[3].ground_contact else 0.0,
        ], dtype=np.float32)
        self.scroll = pos.x - bw.VIEWPORT_W / bw.SCALE / 5
        x = pos[0]
        terminated = bool(self.game_over or x < 0 or x > END_X)
        return state, 0.0, terminated, False, {}

    def lidar_ranges(self) -> np.ndarray:
        """float32[10]: gymnasium's lidar values at the hull's position now (the fraction of each
        ray's range to the first terrain it hits, 1 where none), the values its step would append
        to the state. Cast on demand only: the paper's walker does not observe them."""
        pos = self.body.position
        out = np.empty(N_LIDAR, np.float32)
        for i, (ray, (dx, dy)) in enumerate(zip(self.lidar, _LIDAR_REACH, strict=True)):
            ray.fraction = 1.0  # gymnasium's callback keeps the last hit's fraction
            ray.p1, ray.p2 = pos, (pos[0] + dx, pos[1] - dy)
            Box2D.b2World.RayCast(self.world, ray, ray.p1, ray.p2)  # the instance's is a no-op
            out[i] = ray.fraction
        return out

    def _generate_terrain(self, hardcore: bool) -> None:
        if self._cached is not None:
            self._rebuild(self._cached)
            return
        real = self.np_random
        steer = _CourseRandom(real, self.drawn_from, self)
        self._np_random = steer  # type: ignore[assignment]  # duck-types the two draws it steers
        try:
            super()._generate_terrain(hardcore)
        finally:
            self._np_random = real
        self.course = steer.course
        # An obstacle still running at the end of the terrain ends with it.
        self.course_ends = steer.ends + [COURSE_LENGTH] * (len(steer.course) - len(steer.ends))

    def _generate_clouds(self) -> None:
        # Clouds are not drawn (they sit above the paper's crop); their draws still happen on a
        # generated course, and a rebuilt one jumps the RNG to where they left it.
        if self._cached is not None:
            self.cloud_poly = []
            self.np_random.bit_generator.state = self._cached.rng_state
            return
        super()._generate_clouds()
        if self._key is not None:
            _COURSES.put(self._key, self._snapshot())

    def _snapshot(self) -> _Course:
        bodies = []
        for body in reversed(self.terrain):  # gymnasium reversed its list after creating it
            shape = body.fixtures[0].shape
            kind = "polygon" if len(shape.vertices) > 2 else "edge"
            bodies.append((kind, [tuple(v) for v in shape.vertices], body.color1, body.color2))
        return _Course(list(self.terrain_x), list(self.terrain_y), list(self.terrain_poly), bodies,
                       list(self.course), list(self.course_ends),
                       dict(self.np_random.bit_generator.state))

    def _rebuild(self, c: _Course) -> None:
        """gymnasium's static bodies from the cached geometry, created in its order."""
        self.terrain = []
        static = Box2D.b2BodyDef(type=Box2D.b2_staticBody)  # CreateStaticBody's def, made once
        for kind, vertices, color1, color2 in c.bodies:
            fd = self.fd_polygon if kind == "polygon" else self.fd_edge
            fd.shape.vertices = vertices
            t = self.world.CreateBody(static)
            t.CreateFixture(fd)
            t.color1, t.color2 = color1, color2
            self.terrain.append(t)
        self.terrain.reverse()
        self.terrain_x, self.terrain_y = list(c.terrain_x), list(c.terrain_y)
        self.terrain_poly = list(c.terrain_poly)
        self.course, self.course_ends = list(c.course), list(c.course_ends)


class _Camera:
    """World units -> pixel coordinates of one rendering target (grey crop or colour view)."""

    def __init__(self, height: int, width: int, top_px: int):
        # top_px: the height in full-resolution pixels that the target shows (250 crop / 400 view).
        self.height, self.width = height, width
        self.sx = width / VIEW_W
        self.sy = height / top_px
        self.top_px = top_px
        self.x0 = -VIEW_W / bw.SCALE  # the strip starts one view left of the origin
        strip_world = COURSE_LENGTH + 2 * VIEW_W / bw.SCALE - self.x0
        self.strip_width = int(math.ceil(strip_world * bw.SCALE * self.sx))
        self.fine = self.sx >= 0.5  # outlines only where they are more than a pixel wide
        # to_px's constants, computed once (in the same order of operations as per call).
        self._scale16 = np.array([bw.SCALE * self.sx, -bw.SCALE * self.sy]) * 16
        self._x_offset = -self.x0 * bw.SCALE * self.sx
        self._y_offset16 = self.top_px * self.sy * 16

    def to_px(self, xy: np.ndarray, x_origin_px: float = 0.0) -> np.ndarray:
        """(N, 2) world points -> (N, 2) int32 pixels in 1/16 pixel fixed point (shift 4)."""
        offset = np.array([(self._x_offset - x_origin_px) * 16, self._y_offset16])
        return np.rint(xy * self._scale16 + offset).astype(np.int32)

    def scroll_px(self, hull_x: float) -> int:
        """Strip column at the view's left edge; gymnasium keeps the hull at 1/5 of the width."""
        scroll = hull_x - VIEW_W / bw.SCALE / 5
        px = int(round((scroll - self.x0) * bw.SCALE * self.sx))
        return min(max(px, 0), self.strip_width - self.width)


def _fill(img: np.ndarray, pts: np.ndarray, color, outline=None) -> None:
    cv2.fillPoly(img, [pts], color, lineType=cv2.LINE_AA, shift=4)
    if outline is not None:
        cv2.polylines(img, [pts], True, outline, 1, lineType=cv2.LINE_AA, shift=4)


class DualMWalker(gym.Env):
    """The paper's image-observation walker.

    Observation: ``{"state": float32[14], "image": uint8[H, W]}``. Action: Box(-1, 1, (4,)),
    gymnasium's convention (the paper writes [0, 1]). Reward: the hull's forward progress in world
    units; a fall (hull touches the ground, or x < 0) adds -10 and terminates, so an episode's
    return is "metres walked" minus 10 on a fall. Reaching the far end terminates, and episodes are
    truncated at ``max_episode_steps``.

    ``reset(options={"start_x": x})`` starts the walker at world x instead of the start pad
    (used for data collection coverage); ``reset(options={"start": "obstacle"})`` starts it on
    the grass just before an obstacle of the course, both drawn from the episode seed;
    ``reset(options={"start": "flat"})`` starts it on the pad of an obstacle-free (grass only)
    course, ``reset(options={"start": "pits"})`` on the pad of the seed's course with every
    obstacle a pit. ``reset(options={"obstacle_scale": a})`` (0.1 <= a <= 1, a curriculum for
    training, not the paper) scales the course's stair heights and pit depths by a.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": bw.FPS}

    def __init__(
        self,
        image_shape: tuple[int, int] = (250, 600),
        terrain: tuple[str, ...] | list[str] = EnvConfig.terrain,
        stumps: bool = False,
        max_episode_steps: int = 2000,
        render_mode: str | None = None,
    ):
        cfg = EnvConfig(
            image_shape=tuple(image_shape) if isinstance(image_shape, list | tuple) else image_shape,
            terrain=tuple(terrain) if isinstance(terrain, list | tuple) else terrain,
            stumps=stumps,
            max_episode_steps=max_episode_steps,
        )
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        self.config = cfg
        self.render_mode = render_mode
        self.image_shape = cfg.image_shape
        self.max_episode_steps = cfg.max_episode_steps
        obstacles = tuple(k for k in cfg.terrain_kinds if k != "grass")
        self.walker = _CourseWalker(obstacles)
        self.action_space = spaces.Box(-1.0, 1.0, (N_ACTION,), np.float32)
        self.observation_space = spaces.Dict(
            {
                "state": spaces.Box(-np.inf, np.inf, (N_STATE,), np.float32),
                "image": spaces.Box(0, 255, cfg.image_shape, np.uint8),
            }
        )
        height, width = cfg.image_shape
        self._grey_cam = _Camera(height, width, top_px=CROP_H)
        self._colour_cam = _Camera(VIEW_H, VIEW_W, top_px=VIEW_H)
        self._grey_strip: np.ndarray | None = None
        self._colour_strip: np.ndarray | None = None
        self._image_out: np.ndarray | None = None
        self._x = 0.0
        self._steps = 0

    # ----------------------------------------------------------------------------------- gym API
    @classmethod
    def from_config(cls, cfg: EnvConfig, render_mode: str | None = None) -> DualMWalker:
        return cls(cfg.image_shape, cfg.terrain, cfg.stumps, cfg.max_episode_steps, render_mode)

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        # The walker draws its course and initial push from its own generator, seeded with the
        # episode seed, so the same seed gives the same course and the same first image.
        walker_seed = self._walker_seed(seed)
        options = options or {}
        start = options.get("start", "pad")
        if start == "pits" and "pit" not in self.walker.obstacles:
            raise ValueError(f"a 'pits' start needs pits in the terrain, which is {self.config.terrain}")
        drawn_from = {"flat": (), "pits": ("pit",)}.get(start)  # None: the terrain's own kinds
        scale = float(options.get("obstacle_scale", 1.0))
        if not OBSTACLE_SCALE_RANGE[0] <= scale <= OBSTACLE_SCALE_RANGE[1]:
            raise ValueError(f"reset option 'obstacle_scale' must be in {list(OBSTACLE_SCALE_RANGE)}, "
                             f"got {scale}")
        full, _ = self.walker.reset(seed=walker_seed, drawn_from=drawn_from, obstacle_scale=scale)
        start_x = self._start_x(options)
        if start_x is not None:
            full = self._move_to(start_x)
        self._x = self.hull_x
        self._steps = 0
        self._sprite = _WalkerSprite(self.walker)
        key = (self.config, walker_seed, self.walker.drawn_from, scale)
        self._grey_strip = _STRIPS.get(key)
        if self._grey_strip is None:
            self._grey_strip = self._draw_terrain(self._grey_cam, grey=True)
            _STRIPS.put(key, self._grey_strip)
        self._colour_strip = None
        return self._observation(full), self._info(fell=False)

    def step(self, action):
        full, reward, terminated, truncated, info = self._advance(action)
        return self._observation(full), reward, terminated, truncated, info

    def step_blind(self, action) -> tuple[float, bool, bool, dict]:
        """``step`` without the observation: the physics, the reward and the ends, but no camera
        image. For the steps on which a policy with ``action_repeat`` holds its action and looks
        at nothing; the next ``step`` observes as usual."""
        _, reward, terminated, truncated, info = self._advance(action)
        return reward, terminated, truncated, info

    def _advance(self, action):
        full, _, _, _, _ = self.walker.step(np.asarray(action, dtype=np.float32))
        self._steps += 1
        x = float(self.walker.hull.position.x)
        reward, self._x = x - self._x, x  # forward progress, world units (section IV.A)
        fell = bool(self.walker.game_over or x < 0)
        if fell:
            reward += FALL_PENALTY
        terminated = fell or x > END_X
        truncated = not terminated and self._steps >= self.max_episode_steps
        return full, float(reward), terminated, truncated, self._info(fell)

    def draw_into(self, out: np.ndarray | None) -> None:
        """Draw every observed frame straight into ``out`` (uint8 [H, W], C-contiguous: a row of
        the rollout engine's image buffer) instead of a new array; the observation's image is
        then ``out`` itself, overwritten by the next ``reset`` or ``step``. ``None``: a new array
        per frame (gymnasium's contract, for callers that keep frames). At 250x600 this saves
        one of a step's two 150 kB copies, and the fresh (freshly mapped) array of the other."""
        if out is not None and (out.shape != self.image_shape or out.dtype != np.uint8
                                or not out.flags.c_contiguous):
            raise ValueError(f"draw_into needs a C-contiguous uint8 array of shape "
                             f"{self.image_shape}, got {out.dtype} {out.shape}")
        self._image_out = out

    def render(self):
        if self.render_mode != "rgb_array":
            return None
        if self._colour_strip is None:
            self._colour_strip = self._draw_terrain(self._colour_cam, grey=False)
        return self._frame(self._colour_cam, self._colour_strip, grey=False)

    def close(self) -> None:
        self.walker.close()

    # ------------------------------------------------------------------------------------ helpers
    @property
    def hull_x(self) -> float:
        return float(self.walker.body.position.x)

    def lidar_ranges(self) -> np.ndarray:
        """float32[10]: gymnasium's lidar values now (``policy.lidar``, a diagnostic: the paper's
        walker sees the image instead)."""
        return self.walker.lidar_ranges()

    @property
    def course(self) -> list[tuple[str, float]]:
        """Obstacles of the current course as (kind, world x where it starts)."""
        return list(self.walker.course)

    @property
    def obstacles(self) -> list[Obstacle]:
        """Obstacles of the current course with where each starts and ends (world x)."""
        return [Obstacle(k, x0, x1) for (k, x0), x1 in zip(self.walker.course, self.walker.course_ends)]

    def _info(self, fell: bool) -> dict[str, Any]:
        return {"hull_x": self._x, "fell": fell, "steps": self._steps}

    def _observation(self, full: np.ndarray) -> dict[str, np.ndarray]:
        assert self._grey_strip is not None  # drawn at reset
        image = self._frame(self._grey_cam, self._grey_strip, grey=True, out=self._image_out)
        return {"state": np.asarray(full[:N_STATE], dtype=np.float32), "image": image}

    def _walker_seed(self, seed: int | None) -> int:
        """The seed of gymnasium's walker, which draws the course and the initial push.

        A given episode seed is used as it is, so the course is a one-to-one function of it and
        the held-out seed stream's terrains are never a training stream's (``common/seeds.py``).
        Without one (a vectorised env's auto-reset), a fresh seed is drawn from the training
        half of the seed space, for the same reason.
        """
        if seed is not None:
            return int(seed)
        return int(self.np_random.integers(HELD_OUT_BIT))

    def _start_x(self, options: dict) -> float | None:
        """World x of a start away from the pad, or None (the pad)."""
        if "start_x" in options:
            return float(options["start_x"])
        start = options.get("start", "pad")
        if start in ("pad", "flat", "pits"):
            return None
        if start != "obstacle":
            raise ValueError(f"reset option 'start' must be one of {START_KINDS}, got {start!r}")
        # Drawn from the env's own seeded generator after the walker's seed: the course is the
        # same as the pad start's, and the same seed always picks the same obstacle and gap.
        index, before = self.np_random.random(), self.np_random.uniform(*START_BEFORE)
        # Obstacles the walker can start before and still run into before the finish line.
        starts = [x for _, x in self.walker.course if x - before > START_X and x < END_X]
        if not starts:
            return None
        return starts[int(index * len(starts))] - before

    def _move_to(self, x: float) -> np.ndarray:
        """Shift the freshly reset walker to world x, standing on the highest ground nearby."""
        w = self.walker
        x = float(np.clip(x, START_X, END_X - 2.0))
        tx = np.asarray(w.terrain_x)
        near = np.abs(tx - x) < 1.5
        ground = float(np.max(np.asarray(w.terrain_y)[near])) if near.any() else bw.TERRAIN_HEIGHT
        dx, dy = x - START_X, ground - bw.TERRAIN_HEIGHT
        bodies: list[Any] = [w.hull, *w.legs]  # gymnasium types them Optional until its reset
        for body in bodies:
            body.position = (body.position.x + dx, body.position.y + dy)
        full, *_ = w.step(np.zeros(N_ACTION, np.float32))
        w.game_over = False  # touching down from the shift is not a fall
        return full

    def _draw_terrain(self, cam: _Camera, grey: bool) -> np.ndarray:
        colour = _grey if grey else (lambda c: c)
        shape = (cam.height, cam.strip_width) if grey else (cam.height, cam.strip_width, 3)
        strip = np.empty(shape, np.uint8)
        strip[...] = colour(SKY)
        w = self.walker
        # gymnasium's order: ground, grass edge (two alternating greens), obstacles on top.
        ground = cam.to_px(np.asarray([p for p, _ in w.terrain_poly], np.float64).reshape(-1, 2))
        cv2.fillPoly(strip, list(ground.reshape(-1, 4, 2)), colour(GROUND), cv2.LINE_AA, 4)
        edge = cam.to_px(np.stack([w.terrain_x, w.terrain_y], axis=1))
        segments = np.stack([edge[:-1], edge[1:]], axis=1)
        for parity, green in ((0, 255), (1, 204)):
            cv2.polylines(strip, list(segments[parity::2]), False, colour((76, green, 76)), 1,
                          cv2.LINE_AA, 4)
        # Static obstacle bodies sit at the world origin: their vertices are world coordinates.
        boxes = [
            cam.to_px(np.asarray(f.shape.vertices))
            for body in w.terrain
            for f in body.fixtures
            if len(f.shape.vertices) > 2
        ]
        if boxes:
            cv2.fillPoly(strip, boxes, colour(OBSTACLE_FILL), cv2.LINE_AA, 4)
            cv2.polylines(strip, boxes, True, colour(OBSTACLE_EDGE), 1, cv2.LINE_AA, 4)
        self._draw_flag(strip, cam, colour)
        return strip

    def _draw_flag(self, strip: np.ndarray, cam: _Camera, colour) -> None:
        x = bw.TERRAIN_STEP * 3
        y1 = bw.TERRAIN_HEIGHT
        y2 = y1 + 50 / bw.SCALE
        pole = cam.to_px(np.asarray([[x, y1], [x, y2]]))
        cv2.line(strip, pole[0], pole[1], colour((0, 0, 0)), 1, cv2.LINE_AA, 4)
        flag = np.asarray([[x, y2], [x, y2 - 10 / bw.SCALE], [x + 25 / bw.SCALE, y2 - 5 / bw.SCALE]])
        _fill(strip, cam.to_px(flag), colour(FLAG))

    def _frame(self, cam: _Camera, strip: np.ndarray, grey: bool,
               out: np.ndarray | None = None) -> np.ndarray:
        left = cam.scroll_px(self.walker.body.position.x)
        view = strip[:, left : left + cam.width]
        if out is None:
            frame = view.copy()
        else:
            frame = out
            np.copyto(frame, view)
        sprite = self._sprite
        pts = cam.to_px(sprite.world_points(), x_origin_px=left)
        fills, edges = (sprite.grey_fill, sprite.grey_edge) if grey else (sprite.fill, sprite.edge)
        for (a, b), c1, c2 in zip(sprite.spans, fills, edges):
            _fill(frame, pts[a:b], c1, c2 if cam.fine else None)
        return frame


class _WalkerSprite:
    """The walker's five polygons (legs, then the hull on top: gymnasium's draw order).

    Local vertices and colours are gathered once per reset; per frame only the five poses are
    read from Box2D and all vertices are transformed in one numpy expression.
    """

    def __init__(self, walker: bw.BipedalWalker):
        self.bodies: list[Any] = [*walker.legs, walker.hull]  # Optional until reset, in gymnasium
        local = [np.asarray(b.fixtures[0].shape.vertices, np.float64) for b in self.bodies]
        self.local = np.concatenate(local)
        sizes = [len(v) for v in local]
        self.owner = np.repeat(np.arange(len(local)), sizes)
        ends = np.cumsum(sizes)
        self.spans = list(zip(ends - sizes, ends))
        self.fill = [b.color1 for b in self.bodies]
        self.edge = [b.color2 for b in self.bodies]
        self.grey_fill = [_grey(c) for c in self.fill]
        self.grey_edge = [_grey(c) for c in self.edge]

    def world_points(self) -> np.ndarray:
        """(N, 2) world coordinates of every vertex, rotated and translated by its body's pose."""
        pose = np.array([(p.x, p.y, b.angle) for b in self.bodies for p in (b.position,)])[self.owner]
        cos, sin = np.cos(pose[:, 2]), np.sin(pose[:, 2])
        lx, ly = self.local[:, 0], self.local[:, 1]
        return np.stack([pose[:, 0] + cos * lx - sin * ly, pose[:, 1] + sin * lx + cos * ly], 1)


def motor_effort(actions: np.ndarray) -> np.ndarray:
    """The share of the motors' torque limit an action asks for, summed over its joints
    (``actions[..., N_ACTION]`` -> ``[...]``): min(|a|, 1), the factor ``DualMWalker.step`` puts
    on MOTORS_TORQUE, which gymnasium's torque cost prices and ``train_torque_cost`` too."""
    return np.minimum(np.abs(actions), 1.0).sum(-1)


def make_env(cfg: EnvConfig, render_mode: str | None = None) -> DualMWalker:
    """The walker for a config (the rollout engine and the collector use this, not gym.make)."""
    return DualMWalker.from_config(cfg, render_mode)
