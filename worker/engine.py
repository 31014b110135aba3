"""The batched, deterministic rollout engine: what a worker runs for every candidate (section IV).

The closed loop per environment step t, for every live slot at once:

    o_t --VAE encoder--> z_t                                   (one batched call)
    a_t = policy(s_t, z_t, h_sm_t, h_om_t)                      (one batched matmul per layer)
          [+ gait(s_t), clipped, with ``policy.base_gait``]     (one controller per slot)
          [or g gait(s_t) + (1 - g) a_t, g = sigmoid(Wg x + bg): ``gated``]
          [inputs + lidar_t, with ``policy.lidar``]             (ten ray casts per slot)
          [inputs + (sin, cos)(2 pi t / T), ``policy.clock_period``]  (the episode's phase)
          [a_t = pd(a_t, s_t): targets -> torques, ``policy.action_space = "pd"``]
    h_sm_{t+1} = StateModel.advance(s_t, a_t, h_sm_t)           (one batched LSTM step)
    h_om_{t+1} = ObservationModel.advance(z_t, a_t, h_om_t)     (one batched LSTM step)
    s_{t+1}, o_{t+1}, r_t = env.step(a_t)                       (one env per slot)

With ``policy.action_repeat`` k > 1 a slot runs that loop on its decision steps only (the first
of every k of its episode) and steps the physics alone, blind, with the held a_t on the k - 1
steps between: its LSTMs advance once per decision. A slot's phase is its own episode's step
count, so a block's decision rows are the ones computed and the others keep their states.

Slots are filled from a task queue and refilled as soon as an episode ends (continuous batching),
so episodes of different lengths don't leave the batch idle.

Determinism. A task's return must depend only on (bundle, params, seed). Batched CPU kernels are
not bit-identical across batch *sizes* (a different shape picks a different blocking, ~1e-8
differences that the chaotic physics amplifies), but a row's result does not depend on the other
rows' values for a fixed shape. So every network call runs on a fixed shape: slots are grouped in
blocks of ``KERNEL_BATCH`` rows and each block with a live slot is computed whole, idle rows
included. A task then sees the same kernels whatever the engine's slot count, which slot it got,
and who shares its block; ``tests/test_engine.py`` checks this bit for bit.
"""

from __future__ import annotations

import dataclasses
from collections import deque
from collections.abc import Hashable, Sequence
from dataclasses import dataclass
from typing import NamedTuple, cast

import numpy as np
import torch

from dualm.common.config import ENCODER_RUNTIMES, STALL_PROGRESS_1CM, PolicyConfig
from dualm.common.env import N_STATE, DualMWalker, make_env, motor_effort
from dualm.common.gait import HeuristicGait
from dualm.common.policy import BatchedWeights, check_params, clock_inputs, pd_torques, policy_shape
from dualm.common.spaces import N_ACTION, N_CLOCK, N_LIDAR
from dualm.common.vae import live_rows
from dualm.common.wire import Result, Task, TaskKey

KERNEL_BATCH = 8
"""Rows of every network call. Part of the numerics: changing it changes returns (not determinism)."""
AT_ONCE_PIXELS = 1 << 19
"""Most pixels (all slots' images together) that the convolutions take in one call; above it
they run block by block. One call over 32 `fast` images (328k pixels) is 1.1-1.2x faster than
four; at 250x600 one call over 32 images is 0.89-0.94x (its feature maps outgrow the caches),
so a `paper` engine convolves per block (``benchmarks/convs_at_once_ab.py``). Speed only: the
convolutions give the same bits either way."""
PROGRESS_EPS = STALL_PROGRESS_1CM
"""Forward progress (world units, 1 cm) that counts as moving, and the early-stop rule's default
(``EvolutionConfig.stall_progress``); the SB3 baselines' training episodes end by the same rule
(``experiments/sb3_baselines.StallStop``)."""


@dataclass(frozen=True)
class EpisodeTask:
    """One episode of one candidate."""

    task_id: Hashable
    params: np.ndarray
    """float32[n_params] policy parameters."""
    seed: int
    """Episode seed: terrain and the walker's initial push."""
    start: str = "pad"
    """Where the walker starts: ``pad`` (the course's start) or ``obstacle`` (on the grass just
    before an obstacle drawn from the seed; see ``DualMWalker.reset``)."""
    full: bool = False
    """A full episode (held-out evaluation): the env's own step limit, no early stop and no
    training cap, whatever the engine's settings."""
    obstacle_scale: float = 1.0
    """The course's stair heights and pit depths as a share of gymnasium's (a training
    curriculum, ``scaled_course``); held-out episodes keep 1."""

    @classmethod
    def of(cls, task: Task) -> EpisodeTask:
        """The episode of a coordinator's task, identified by its key (one place that knows
        which of a task's fields the engine runs with)."""
        return cls(task.key, task.params, task.seed, task.start, task.full, task.obstacle_scale)


@dataclass(frozen=True)
class EpisodeResult:
    task_id: Hashable
    episode_return: float
    steps: int
    fell: bool = False
    start_x: float = 0.0
    """Hull x (world units) at the start."""
    max_x: float = 0.0
    """Furthest hull x reached."""
    stalled: bool = False
    """The early-stop rule ended it (no forward progress for ``early_stop_steps`` steps)."""
    moving_steps: int = 0
    """Steps up to the walker's last forward progress (beyond ``PROGRESS_EPS``); the rest of the
    episode it stood or crept, e.g. before an obstacle it could not pass."""
    effort: float = 0.0
    """Motor effort: the sum over steps and joints of min(|a|, 1), the share of the torque limit
    each action asked for (``evolution.train_torque_cost`` prices it)."""

    def as_result(self, token: int = 0) -> Result:
        """The wire's result of this episode (``task_id`` is its task key)."""
        g, c, e = cast(TaskKey, self.task_id)
        return Result(g, c, e, episode_return=self.episode_return, steps=self.steps,
                      fell=self.fell, distance=self.max_x - self.start_x, token=token,
                      stalled=self.stalled, effort=self.effort)


class Evaluation(NamedTuple):
    returns: np.ndarray
    """float64[K, E] episode returns."""
    steps: np.ndarray
    """int64[K, E] episode lengths."""


class _Slot:
    """Book-keeping of the episode running in one slot (the tensors live in the engine)."""

    __slots__ = ("task", "episode_return", "steps", "start_x", "max_x", "best_x", "stalled",
                 "anchor_x", "short", "hold", "effort")

    def __init__(self, task: EpisodeTask, x0: float):
        self.task = task
        self.episode_return = 0.0
        self.steps = 0
        self.start_x = x0
        self.max_x = x0
        self.best_x = x0
        self.stalled = 0  # steps since the walker last moved 1 cm past best_x
        self.anchor_x = x0
        self.short = 0  # steps since it last moved stall_progress past anchor_x: the early stop
        self.hold = 0  # env steps left on the current action; 0: the next step decides
        self.effort = 0.0


class RolloutEngine:
    """Runs up to ``slots`` episodes in lockstep with the frozen bundle networks.

    ``submit`` a task into a free slot, call ``step`` until results come back. Not thread-safe;
    one engine per process, and torch runs single-threaded (one worker process per core).
    """

    OBSERVE_EVERY_STEP = False
    """Render and keep every step's observation, also where an ``action_repeat`` policy holds
    its action and would not look (a recording engine keeps every frame)."""

    def __init__(
        self,
        bundle,
        policy: PolicyConfig | None = None,
        slots: int = 8,
        early_stop_steps: int | None = None,
        max_episode_steps: int | None = None,
        render: bool = False,
        stall_progress: float = PROGRESS_EPS,
        encoder_runtime: str | None = None,
    ):
        """``render``: the envs also draw gymnasium's colour view (``envs[i].render()``), for videos.
        ``stall_progress``: the progress (world units) each ``early_stop_steps`` window must add.
        ``encoder_runtime``: what runs the encoder's convolutions (``vae.runtime``); None: the
        bundle's own, as every worker of a run does (a local tool may ask for the other)."""
        if slots < 1:
            raise ValueError(f"slots must be at least 1, got {slots}")
        if early_stop_steps is not None and early_stop_steps < 1:
            raise ValueError(f"early_stop_steps must be positive or None, got {early_stop_steps}")
        if not stall_progress > 0:
            raise ValueError(f"stall_progress must be positive, got {stall_progress}")
        torch.set_num_threads(1)
        preset = bundle.preset
        if encoder_runtime is not None and encoder_runtime not in ENCODER_RUNTIMES:
            raise ValueError(f"encoder_runtime must be one of {ENCODER_RUNTIMES} or None, got "
                             f"{encoder_runtime!r}")
        self.encoder_runtime = preset.vae.runtime if encoder_runtime is None else encoder_runtime
        bundle.vae.channels_last()  # the encoder runs every step: torch's fastest CPU layout
        self._convs = bundle.vae.rollout_convs(self.encoder_runtime)  # bound to the frozen VAE
        self._head = bundle.vae.rollout_head()
        self._sm_advance = bundle.state_model.rollout_advance()
        self._om_advance = bundle.obs_model.rollout_advance()
        self.bundle = bundle
        policy = policy or preset.policy
        self.shape = policy_shape(policy, preset)
        self.standardise = policy.standardise_inputs
        self.action_repeat = policy.action_repeat
        self._gaits: list[HeuristicGait | None] | None = \
            [None] * slots if policy.base_gait != "none" else None
        self.early_stop_steps = early_stop_steps
        self.stall_progress = stall_progress
        # The envs keep the preset's limit (full episodes); the training cap is the engine's.
        self.max_episode_steps = max_episode_steps
        env_cfg = preset.env
        mode = "rgb_array" if render else None
        self.envs: list[DualMWalker] = [make_env(env_cfg, mode) for _ in range(slots)]
        rows = -(-slots // KERNEL_BATCH) * KERNEL_BATCH
        h, w = env_cfg.image_shape
        # numpy arrays the envs write into, with torch views on the same memory.
        self._state = np.zeros((rows, N_STATE), np.float32)
        self._image = np.zeros((rows, h, w), np.uint8)
        self._state_t = torch.from_numpy(self._state)
        self._image_t = torch.from_numpy(self._image)
        for row, env in enumerate(self.envs):  # frames are drawn in place: no copy per step
            env.draw_into(self._image[row])
        # The lidar diagnostic's values, cast per step only when the policy sees them.
        self._lidar = np.ones((rows, N_LIDAR), np.float32) if self.shape.lidar else None
        self._lidar_t = None if self._lidar is None else torch.from_numpy(self._lidar)
        # The clock's (sin, cos) of each deciding slot's episode step, written when it decides.
        self._clock = np.zeros((rows, N_CLOCK), np.float32) if self.shape.clock_period else None
        self._clock_t = None if self._clock is None else torch.from_numpy(self._clock)
        self._held = np.zeros((rows, N_ACTION), np.float32)  # each slot's action while it holds it
        self._held_effort = [0.0] * rows  # sum of min(|a|, 1) over that action's joints
        m = preset.models
        self._h_sm = torch.zeros(rows, m.state_hidden)
        self._c_sm = torch.zeros(rows, m.state_hidden)
        self._h_om = torch.zeros(rows, m.obs_hidden)
        self._c_om = torch.zeros(rows, m.obs_hidden)
        self._weights = BatchedWeights(self.shape, rows)
        self._slots: list[_Slot | None] = [None] * slots
        # A block with idle rows (one episode alone, a generation's tail) convolves only its live
        # images where that gives the same bits; the encoder is most of a block's network time.
        runtime = self.encoder_runtime
        self._gather = bundle.vae.convs_batch_invariant(env_cfg.image_shape, KERNEL_BATCH,
                                                        runtime=runtime)
        # Where the convolutions give every image the same bits at any batch size up to the slot
        # count, all live images of a step go through them in one call (a quarter less time per
        # image at 32 than at 8, for small images); the head, policy and LSTMs keep their fixed
        # blocks.
        self._convs_at_once = slots > KERNEL_BATCH and slots * h * w <= AT_ONCE_PIXELS \
            and self._gather and bundle.vae.convs_batch_invariant(env_cfg.image_shape, slots,
                                                                  runtime=runtime)

    # --------------------------------------------------------------------------------- queries
    @property
    def n_params(self) -> int:
        return self.shape.n_params

    @property
    def free_slots(self) -> int:
        return sum(s is None for s in self._slots)

    @property
    def live(self) -> int:
        return len(self._slots) - self.free_slots

    def partial_return(self, row: int) -> float:
        """Return so far of the episode running in slot ``row``."""
        slot = self._slots[row]
        if slot is None:
            raise ValueError(f"slot {row} is idle")
        return slot.episode_return

    @property
    def running(self) -> list[Hashable]:
        """Task ids of the episodes in flight."""
        return [s.task.task_id for s in self._slots if s is not None]

    # ---------------------------------------------------------------------------------- control
    def submit(self, task: EpisodeTask, row: int | None = None) -> int:
        """Start ``task`` in slot ``row`` (default: the lowest free one); return the slot index."""
        params = check_params(task.params, self.shape)
        if row is None:
            if self.free_slots == 0:
                raise ValueError(f"no free slot: all {len(self._slots)} slots are running")
            row = self._slots.index(None)
        elif self._slots[row] is not None:
            raise ValueError(f"slot {row} is busy")
        return self._start(row, dataclasses.replace(task, params=params, seed=int(task.seed)))

    def cancel(self, task_ids) -> int:
        """Abandon the episodes of ``task_ids`` (a backup someone else finished, a closed
        generation) and free their slots; returns how many were running."""
        ids = set(task_ids)
        hit = [r for r, s in enumerate(self._slots) if s is not None and s.task.task_id in ids]
        for r in hit:
            self._slots[r] = None
        return len(hit)

    def _start(self, row: int, task: EpisodeTask) -> int:
        env = self.envs[row]
        obs, _ = env.reset(seed=task.seed,
                           options={"start": task.start, "obstacle_scale": task.obstacle_scale})
        self._observe(row, obs)
        for t in (self._h_sm, self._c_sm, self._h_om, self._c_om):
            t[row].zero_()
        self._weights.load(row, task.params)
        if self._gaits is not None:
            self._gaits[row] = HeuristicGait()
        self._slots[row] = _Slot(task, env.hull_x)
        return row

    def step(self) -> list[EpisodeResult]:
        """Advance every live episode by one environment step; return the episodes that ended."""
        finished: list[EpisodeResult] = []
        features = None
        deciding = [r for r, s in enumerate(self._slots) if s is not None and s.hold == 0] \
            if self._convs_at_once else []
        if deciding:
            with torch.inference_mode():
                whole = len(deciding) == len(self._image)
                features = live_rows(self._convs, self._image_t, None if whole else deciding)
        for start in range(0, len(self._slots), KERNEL_BATCH):
            block = self._slots[start:start + KERNEL_BATCH]
            live = [i for i, s in enumerate(block) if s is not None]
            decide = [i for i, s in enumerate(block) if s is not None and s.hold == 0]
            if decide:
                rows = slice(start, start + KERNEL_BATCH)
                actions = self._act(rows, decide, None if features is None else features[rows])
                efforts = motor_effort(actions).tolist()  # once per decision, for the block
                for i in decide:
                    self._held[start + i] = actions[i]
                    self._held_effort[start + i] = efforts[i]
            for i in live:
                result = self._env_step(start + i, self._held[start + i])
                if result is not None:
                    finished.append(result)
        return finished

    def _act(self, rows: slice, live: list[int], features: torch.Tensor | None) -> np.ndarray:
        """Networks for one block of KERNEL_BATCH rows (``live``: the busy rows that decide this
        step, block-relative; all busy ones without ``action_repeat``): encoder, policy, both
        LSTM steps. ``features``: the block's convolution outputs when the
        step computed them for all slots at once."""
        b = self.bundle
        with torch.inference_mode():
            s = self._state_t[rows]
            if features is None:
                gather = self._gather and len(live) < KERNEL_BATCH
                features = live_rows(self._convs, self._image_t[rows], live if gather else None)
            z = self._head(features)
            parts = [s, z]
            if self.shape.uses_hidden_states:
                parts += [self._h_sm[rows], self._h_om[rows]]
            if self._lidar_t is not None:
                parts.append(self._lidar_t[rows])
            if self._clock is not None and self._clock_t is not None:
                for i in live:  # the phase of each deciding slot's own episode step
                    slot = self._slots[rows.start + i]
                    assert slot is not None  # live rows are busy
                    self._clock[rows.start + i] = clock_inputs(slot.steps, self.shape.clock_period)
                parts.append(self._clock_t[rows])
            x = torch.cat(parts, dim=1)  # one copy into the policy's input, in Fig. 2's order
            if self.standardise:
                x = b.policy_inputs(x)
            a = self._weights.forward(x, rows)
            if self._gaits is not None:
                gate = self._weights.gate(x, rows) if self.shape.gate else None
                a = self._with_gait(a, rows.start, live, gate)
            if self.shape.pd:  # target joint angles -> the torques the env and the LSTMs get
                a = pd_torques(a, s)
            if self.shape.uses_hidden_states:
                # The hidden states the policy sees at t+1 summarise (s, z, a) up to t (Fig. 2).
                sm = self._sm_advance(s, a, (self._h_sm[rows], self._c_sm[rows]))
                om = self._om_advance(z, a, (self._h_om[rows], self._c_om[rows]))
                self._keep(rows, live, (self._h_sm, self._c_sm, self._h_om, self._c_om), sm + om)
        return a.numpy()

    def _keep(self, rows: slice, live: list[int], into: tuple[torch.Tensor, ...],
              new: tuple[torch.Tensor, ...]) -> None:
        """The block's new LSTM states into the engine's, for its ``live`` (deciding) rows: all
        rows when no slot holds an action (idle rows' states are reset at their next start), only
        the deciding ones otherwise, so a holding slot keeps its states."""
        if self.action_repeat == 1:
            for old, value in zip(into, new):
                old[rows] = value
            return
        idx = torch.tensor(live) + rows.start
        for old, value in zip(into, new):
            old[idx] = value[live]

    def _with_gait(self, a: torch.Tensor, start: int, live: list[int],
                   gate: torch.Tensor | None = None) -> torch.Tensor:
        """The block's actions on top of the base gait (``heuristic``), or the gate's mix of the
        two (``gated``: g gait + (1 - g) policy, in [-1, 1] as both are); the LSTMs see the
        action the env gets. Elementwise per row, so a row's action still depends on its own
        row alone."""
        assert self._gaits is not None
        base = np.zeros(a.shape, np.float32)
        for i in live:
            gait = self._gaits[start + i]
            assert gait is not None  # started with the slot
            base[i] = gait.act(self._state[start + i])
        if gate is not None:
            g = gate.unsqueeze(-1)
            return g * torch.from_numpy(base) + (1.0 - g) * a
        return torch.clamp(a + torch.from_numpy(base), -1.0, 1.0)

    def _env_step(self, row: int, action: np.ndarray) -> EpisodeResult | None:
        slot = self._slots[row]
        assert slot is not None  # step() only steps live slots
        env = self.envs[row]
        if slot.hold == 0:  # step() has just decided this slot's action: hold it for k steps
            slot.hold = self.action_repeat
        slot.hold -= 1
        if slot.hold == 0 or self.OBSERVE_EVERY_STEP:  # the next step decides: it needs o, s
            obs, reward, terminated, truncated, info = env.step(action)
            self._observe(row, obs)
        else:
            reward, terminated, truncated, info = env.step_blind(action)
        slot.episode_return += reward
        slot.steps += 1
        slot.effort += self._held_effort[row]
        stalled = self._progress(slot, info["hull_x"])
        ended_by_stall = False
        if not (terminated or truncated or slot.task.full):
            cap = self.max_episode_steps
            ended_by_stall = stalled
            truncated = stalled or (cap is not None and slot.steps >= cap)
        if not (terminated or truncated):
            return None
        self._slots[row] = None
        return EpisodeResult(slot.task.task_id, slot.episode_return, slot.steps, bool(info["fell"]),
                             slot.start_x, slot.max_x, ended_by_stall, slot.steps - slot.stalled,
                             slot.effort)

    def _observe(self, row: int, obs: dict) -> None:
        """Slot ``row``'s new observation into the engine's input buffers (its env has drawn
        the image into ``self._image[row]`` already: ``draw_into``)."""
        self._state[row] = obs["state"]
        if self._lidar is not None:
            self._lidar[row] = self.envs[row].lidar_ranges()

    def _progress(self, slot: _Slot, x: float) -> bool:
        """Track the furthest x; True when the early-stop rule fires: no forward progress of
        ``stall_progress`` (1 cm by default) for ``early_stop_steps`` steps."""
        slot.max_x = max(slot.max_x, x)
        if x > slot.best_x + PROGRESS_EPS:
            slot.best_x, slot.stalled = x, 0
        else:
            slot.stalled += 1
        # Two counts, because the moving steps (the pace a report shows) keep the 1-cm rule.
        if x > slot.anchor_x + self.stall_progress:
            slot.anchor_x, slot.short = x, 0
        else:
            slot.short += 1
        return self.early_stop_steps is not None and slot.short >= self.early_stop_steps

    def run(self, tasks: Sequence[EpisodeTask]) -> list[EpisodeResult]:
        """Run all ``tasks`` to completion with continuous batching; results in task order."""
        if self.live:
            raise ValueError("run() needs an idle engine")
        pending = deque(enumerate(tasks))
        done: dict[Hashable, EpisodeResult] = {}
        while pending or self.live:
            while pending and self.free_slots:
                i, task = pending.popleft()
                self.submit(dataclasses.replace(task, task_id=i))
            for r in self.step():
                done[r.task_id] = r
        return [dataclasses.replace(done[i], task_id=t.task_id) for i, t in enumerate(tasks)]


def evaluate(
    bundle,
    params: np.ndarray,
    seeds: Sequence[int],
    slots: int = 8,
    policy: PolicyConfig | None = None,
    early_stop_steps: int | None = None,
    max_episode_steps: int | None = None,
) -> Evaluation:
    """Returns of K candidates (``params[K, n]``) on E episode seeds each, in-process."""
    params = np.atleast_2d(np.asarray(params))
    engine = RolloutEngine(bundle, policy, slots, early_stop_steps, max_episode_steps)
    tasks = [
        EpisodeTask((k, e), params[k], int(seed))
        for k in range(params.shape[0])
        for e, seed in enumerate(seeds)
    ]
    results = engine.run(tasks)
    returns = np.array([r.episode_return for r in results], np.float64)
    steps = np.array([r.steps for r in results], np.int64)
    shape = (params.shape[0], len(seeds))
    return Evaluation(returns.reshape(shape), steps.reshape(shape))
