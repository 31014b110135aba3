"""Every message of the evolution service, its msgpack encoding, and the Zenoh key space.

One module, so the protocol can be read in one sitting:

* **Keys** (:class:`Keys`) under one prefix per run, ``dualm/<run>/...``::

      info            queryable  RunInfo: what a worker needs to join (bundle sha, policy, sizes)
      bundle/<sha>    queryable  the model bundle's raw bytes, named by their sha256
      tasks           queryable  a worker asks for up to k tasks (TaskRequest -> TaskBatch)
      results         put        ResultBatch from a worker
      stream          publish    one GenerationSummary per generation
      coordinator     liveliness the coordinator is up (workers discover runs with dualm/*/coordinator)
      workers/<id>    liveliness one token per live worker

* **Payloads** are msgpack maps with ``kind`` and schema ``version``. Parameter vectors travel as
  raw little-endian float32 bytes together with their length (``n_params``).
* **Decoding validates**: size limit before unpacking, then type, kind, version, run, lengths,
  ranges and finiteness of every field. Anything that fails raises :class:`WireError` whose
  ``reason`` is a short category; receivers count it with :class:`RejectCounter` (rate-limited
  log line) and drop the message — never a crash.
* Every float on the wire is finite. The one legitimate non-finite value, an episode whose
  engine returned a NaN/inf return, is sent as ``nil`` and decodes to NaN; the coordinator's
  fitness function then ranks it worst (``coordinator/evolution.py``). A raw NaN float is a
  malformed message.
"""

from __future__ import annotations

import logging
import math
import re
import threading
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, fields
from typing import Any

import msgpack
import numpy as np

from dualm.common.config import (
    ACTION_SPACES,
    BASE_GAITS,
    MAX_ACTION_REPEAT,
    MAX_CLOCK_PERIOD,
    OBSTACLE_SCALE_RANGE,
    STALL_PROGRESS_1CM,
    STALL_PROGRESS_MAX,
)
from dualm.common.errors import InvalidInput

SCHEMA_VERSION = 15
"""2: tasks carry their start and full-episode flag, results whether the walker fell and how far
it got, the run info the input standardisation, summaries the held-out curve. 3: every task
carries its lease token and every result echoes it; task and result batches name the
coordinator instance. 4: the run info names the policy's base gait. 5: and whether it sees
the lidar. 6: and the stall rule's minimum progress (a worker that did not know the field would
run the 1-cm rule silently; a version-5 worker now refuses the run instead). 7: and whether
the policy has a skip path (said outright, not left to the parameter count to refuse). 8: the
base gait may be ``gated`` (a version-7 worker would call such a run info malformed; it now
hears a version mismatch). 9: the run info names the policy's action repeat (a version-8 worker
would act on every step of a run whose policy holds each action for k). 10: results carry the
episode's motor effort (a version-9 worker's results would read as effortless, which a run with a
``train_torque_cost`` would rank above every honest one; it now hears a version mismatch). 11:
the run info names the expert gate. 12: and the policy's clock period (a version-11 worker would
run such a policy without its clock inputs). 13: tasks carry their courses' obstacle scale (a
version-12 worker would run a curriculum's lowered courses at full height). 14: the run info says
whether the policy is mirror-symmetric (a version-13 worker would read its half-size vector as
another policy's). 15: and the policy's action space (a version-14 worker would send a PD policy's
target angles to the motors as torques)."""
MAX_TOKEN = (1 << 62) - 1
"""Lease tokens are random integers in [1, MAX_TOKEN]; 0 is "no token"."""
PREFIX = "dualm"
ALL_COORDINATORS = f"{PREFIX}/*/coordinator"
"""Liveliness key expression matching every run's coordinator token (worker discovery)."""

MAX_PARAMS = 1 << 20
"""Largest parameter vector accepted (float32 values)."""
MAX_TASKS_PER_MESSAGE = 4096
MAX_RESULTS_PER_MESSAGE = 4096
MAX_ID_LEN = 128
MAX_CLASS_LEN = 128
"""Longest CPU class string (``TaskRequest.numerics``, ``common.numerics``)."""
MAX_INDEX = (1 << 31) - 1
MAX_SEED = (1 << 32) - 1
MAX_STEPS = 1 << 31

SIZE_LIMITS = {
    "run_info": 1 << 20,
    "task_request": 1 << 16,
    "task_batch": 256 << 20,
    "result_batch": 4 << 20,
    "generation_summary": 1 << 20,
}
"""Largest encoded payload accepted per message kind (bytes), checked before unpacking."""

START_CODES = ("pad", "obstacle", "flat", "pits")
"""A task's start kind travels as its index here."""

TaskKey = tuple[int, int, int]
"""(generation, candidate, episode index): the identity of one episode of one candidate."""

_NAME_RE = re.compile(r"^[A-Za-z0-9_.\-]{1,64}$")
_ID_RE = re.compile(r"^[A-Za-z0-9_.\-]{1,128}$")
_SHA_RE = re.compile(r"^[0-9a-f]{64}$")

log = logging.getLogger("dualm.wire")


class WireError(InvalidInput):
    """A message failed validation; ``reason`` is the category it is counted under."""

    def __init__(self, reason: str, detail: str):
        super().__init__(f"{reason}: {detail}")
        self.reason = reason
        self.detail = detail


# -- names and keys ------------------------------------------------------------------------------
def check_run_name(run: str) -> str:
    """A run name is one Zenoh key chunk: 1-64 of ``[A-Za-z0-9_.-]``."""
    if not isinstance(run, str) or not _NAME_RE.match(run):
        raise InvalidInput(f"bad run name {run!r}: use 1-64 characters from A-Z a-z 0-9 _ . -")
    return run


def check_worker_id(worker_id: str) -> str:
    if not isinstance(worker_id, str) or not _ID_RE.match(worker_id):
        raise InvalidInput(f"bad worker id {worker_id!r}: use 1-128 characters from A-Z a-z 0-9 _ . -")
    return worker_id


@dataclass(frozen=True)
class Keys:
    """The key expressions of one run, built in this one place."""

    run: str

    def __post_init__(self) -> None:
        check_run_name(self.run)

    @property
    def prefix(self) -> str:
        return f"{PREFIX}/{self.run}"

    @property
    def info(self) -> str:
        return f"{self.prefix}/info"

    def bundle(self, sha256: str) -> str:
        if not _SHA_RE.match(sha256):
            raise InvalidInput(f"bad bundle sha256 {sha256!r}")
        return f"{self.prefix}/bundle/{sha256}"

    @property
    def tasks(self) -> str:
        return f"{self.prefix}/tasks"

    @property
    def results(self) -> str:
        return f"{self.prefix}/results"

    @property
    def stream(self) -> str:
        return f"{self.prefix}/stream"

    @property
    def coordinator(self) -> str:
        return f"{self.prefix}/coordinator"

    @property
    def workers(self) -> str:
        """Liveliness key expression matching every worker token of the run."""
        return f"{self.prefix}/workers/*"

    def worker(self, worker_id: str) -> str:
        return f"{self.prefix}/workers/{check_worker_id(worker_id)}"


def run_of_key(key: str) -> str:
    """``dualm/<run>/...`` -> ``<run>`` (ValueError for keys outside the service's space)."""
    parts = str(key).split("/")
    if len(parts) < 3 or parts[0] != PREFIX:
        raise ValueError(f"key {key!r} is not under {PREFIX}/<run>/")
    return check_run_name(parts[1])


def worker_of_key(key: str) -> str:
    """``dualm/<run>/workers/<id>`` -> ``<id>``."""
    parts = str(key).split("/")
    if len(parts) != 4 or parts[0] != PREFIX or parts[2] != "workers":
        raise ValueError(f"key {key!r} is not a worker liveliness key")
    return check_worker_id(parts[3])


# -- field checks --------------------------------------------------------------------------------
def _int(d: dict, key: str, lo: int = 0, hi: int = MAX_INDEX) -> int:
    return _as_int(d.get(key), key, lo, hi)


def _as_int(v: Any, key: str, lo: int = 0, hi: int = MAX_INDEX) -> int:
    if not isinstance(v, int) or isinstance(v, bool):
        raise WireError("malformed", f"{key} must be an integer, got {type(v).__name__}")
    if not lo <= v <= hi:
        raise WireError("range", f"{key}={v} outside [{lo}, {hi}]")
    return v


def _effort(v: Any) -> float:
    """A result's motor effort: a finite number in [0, 4 per step of the longest episode]."""
    effort = _float({"effort": v}, "effort")
    if not 0.0 <= effort <= 4.0 * MAX_STEPS:
        raise WireError("range", f"effort={effort} outside [0, {4 * MAX_STEPS}]")
    return effort


def _obstacle_scale(v: Any) -> float:
    """A task's obstacle scale: a number in ``OBSTACLE_SCALE_RANGE``."""
    scale = _float({"obstacle_scale": v}, "obstacle_scale")
    lo, hi = OBSTACLE_SCALE_RANGE
    if not lo <= scale <= hi:
        raise WireError("range", f"obstacle_scale={scale} outside [{lo}, {hi}]")
    return scale


def _opt_int(d: dict, key: str, lo: int = 0, hi: int = MAX_INDEX) -> int | None:
    return None if d.get(key) is None else _int(d, key, lo, hi)


def _float(d: dict, key: str) -> float:
    v = d.get(key)
    if not isinstance(v, int | float) or isinstance(v, bool):
        raise WireError("malformed", f"{key} must be a number, got {type(v).__name__}")
    if not math.isfinite(v):
        raise WireError("nonfinite", f"{key} is not finite")
    return float(v)


def _opt_float(d: dict, key: str) -> float:
    """A float that may be absent (``nil``), decoded as NaN."""
    return math.nan if d.get(key) is None else _float(d, key)


def _stall_progress(d: dict) -> float:
    if d.get("stall_progress") is None:
        return STALL_PROGRESS_1CM
    v = _float(d, "stall_progress")
    if not 0.0 < v <= STALL_PROGRESS_MAX:
        raise WireError("malformed", f"stall_progress must be in (0, {STALL_PROGRESS_MAX:g}], got {v}")
    return v


def _str(d: dict, key: str, max_len: int = MAX_ID_LEN) -> str:
    v = d.get(key)
    if not isinstance(v, str):
        raise WireError("malformed", f"{key} must be a string, got {type(v).__name__}")
    if len(v) > max_len:
        raise WireError("oversized", f"{key} is {len(v)} characters (max {max_len})")
    return v


def _clock_period(d: dict) -> int:
    v = _int(d, "policy_clock_period", 0, MAX_CLOCK_PERIOD)
    if v == 1:  # a clock of one step is a constant input (PolicyConfig refuses it too)
        raise WireError("range", "policy_clock_period=1 outside 0 or [2, "
                        f"{MAX_CLOCK_PERIOD}]")
    return v


def _choice(d: dict, key: str, choices: tuple[str, ...]) -> str:
    """A short string field that must be one of ``choices`` (a config's enumerated setting)."""
    v = _str(d, key, 16)
    if v not in choices:
        raise WireError("malformed", f"{key} {v!r}")
    return v


def _bool(d: dict, key: str) -> bool:
    v = d.get(key)
    if not isinstance(v, bool):
        raise WireError("malformed", f"{key} must be a boolean")
    return v


def _list(d: dict, key: str, max_len: int) -> list:
    v = d.get(key)
    if not isinstance(v, list):
        raise WireError("malformed", f"{key} must be a list, got {type(v).__name__}")
    if len(v) > max_len:
        raise WireError("oversized", f"{key} has {len(v)} entries (max {max_len})")
    return v


def _key_tuple(item: Any, name: str) -> TaskKey:
    if not isinstance(item, list) or len(item) != 3:
        raise WireError("malformed", f"{name} entries must be [generation, candidate, episode]")
    g, c, e = (_as_int(v, n) for v, n in zip(item, _KEY_NAMES, strict=True))
    return (g, c, e)


_KEY_NAMES = ("generation", "candidate", "episode")


def _ser_float(x: float) -> float | None:
    """Finite floats as themselves; NaN/inf as ``nil`` (see the module docstring)."""
    x = float(x)
    return x if math.isfinite(x) else None


def params_to_bytes(params: np.ndarray) -> bytes:
    """A parameter vector as raw little-endian float32 bytes."""
    return np.ascontiguousarray(params, dtype="<f4").tobytes()


def params_from_bytes(data: Any, n_params: int) -> np.ndarray:
    """Raw little-endian float32 bytes -> a writable float32 vector; length and finiteness checked."""
    if not isinstance(data, bytes | bytearray | memoryview):
        raise WireError("malformed", "params must be bytes")
    if len(data) != 4 * n_params:
        raise WireError("length", f"params are {len(data)} bytes, expected 4 x {n_params}")
    vec = np.frombuffer(data, dtype="<f4").astype(np.float32)
    if not np.isfinite(vec).all():
        raise WireError("nonfinite", "params contain NaN or inf")
    return vec


# -- messages ------------------------------------------------------------------------------------
@dataclass(frozen=True)
class RunInfo:
    """What a worker needs to join a run; served on ``dualm/<run>/info``."""

    run: str
    coordinator_id: str
    """Changes on every coordinator start, so a worker notices a restarted (resumed) run."""
    bundle_sha256: str
    bundle_size: int
    """Bytes of the bundle file (a worker checks it before fetching)."""
    policy_kind: str
    policy_hidden: int
    n_params: int
    popsize: int
    episodes: int
    policy_standardise: bool = False
    """The policy sees standardised inputs (the bundle's measured mean and std)."""
    policy_base_gait: str = "none"
    """``heuristic``: the policy corrects gymnasium's hand-written gait (``common/gait.py``);
    ``gated``: a learned gate mixes the two (since schema 8)."""
    policy_lidar: bool = False
    """The policy also sees gymnasium's 10 lidar values (a diagnostic; ``PolicyConfig.lidar``)."""
    policy_skip: bool = False
    """The policy has a linear path beside its hidden layer (``PolicyConfig.skip``)."""
    policy_action_repeat: int = 1
    """Env steps each decision of the policy is held (``PolicyConfig.action_repeat``)."""
    policy_expert_gate: int = 0
    """Tanh units of the gate between two experts (``PolicyConfig.expert_gate``; 0: one policy;
    since schema 11)."""
    policy_clock_period: int = 0
    """Env steps per cycle of the policy's clock inputs (``PolicyConfig.clock_period``; 0: no
    clock; since schema 12)."""
    policy_symmetric: bool = False
    """The policy is mirror-symmetric between the legs (``PolicyConfig.symmetric``; since schema
    14)."""
    policy_action_space: str = "torque"
    """What the policy's outputs are (``PolicyConfig.action_space``; since schema 15)."""
    max_episode_steps: int | None = None
    """Episode length cap for this run (None: the bundle preset's limit)."""
    early_stop_steps: int | None = None
    """End an episode after this many steps without forward progress (None: never)."""
    stall_progress: float = STALL_PROGRESS_1CM
    """The progress (world units) that restarts the early-stop count (``EvolutionConfig``); a
    document without it means the 1-cm rule."""
    kind: str = field(default="run_info", init=False)

    def to_dict(self) -> dict[str, Any]:
        return {**asdict(self), "version": SCHEMA_VERSION}

    @classmethod
    def from_dict(cls, d: dict) -> RunInfo:
        sha = _str(d, "bundle_sha256", 64)
        if not _SHA_RE.match(sha):
            raise WireError("malformed", "bundle_sha256 must be 64 lowercase hex digits")
        kind = _str(d, "policy_kind", 16)
        if kind not in ("dualm", "so"):
            raise WireError("malformed", f"policy_kind {kind!r}")
        return cls(
            run=_run(d),
            coordinator_id=_id(d, "coordinator_id"),
            bundle_sha256=sha,
            bundle_size=_int(d, "bundle_size", 1, 1 << 40),
            policy_kind=kind,
            policy_hidden=_int(d, "policy_hidden", 0, 1 << 16),
            n_params=_int(d, "n_params", 1, MAX_PARAMS),
            popsize=_int(d, "popsize", 1, 1 << 20),
            episodes=_int(d, "episodes", 1, 1 << 16),
            policy_standardise=_bool(d, "policy_standardise"),
            policy_base_gait=_choice(d, "policy_base_gait", BASE_GAITS),
            policy_lidar=_bool(d, "policy_lidar"),
            policy_skip=_bool(d, "policy_skip"),
            policy_action_repeat=_int(d, "policy_action_repeat", 1, MAX_ACTION_REPEAT),
            policy_expert_gate=_int(d, "policy_expert_gate", 0, 1 << 12),
            policy_clock_period=_clock_period(d),
            policy_symmetric=_bool(d, "policy_symmetric"),
            policy_action_space=_choice(d, "policy_action_space", ACTION_SPACES),
            max_episode_steps=_opt_int(d, "max_episode_steps", 1, MAX_STEPS),
            early_stop_steps=_opt_int(d, "early_stop_steps", 1, MAX_STEPS),
            stall_progress=_stall_progress(d),
        )


@dataclass(frozen=True)
class TaskRequest:
    """A worker asks for up to ``max_tasks`` tasks (payload of a query on ``tasks``)."""

    run: str
    worker_id: str
    max_tasks: int
    held: int = 0
    """Tasks the worker has in hand (running or buffered); 0 = idle, eligible for backups."""
    numerics: str = ""
    """The worker's CPU class (``common.numerics``): its returns are bit-identical only to those
    of workers of the same class. "" from a worker that does not say."""
    kind: str = field(default="task_request", init=False)

    def to_dict(self) -> dict[str, Any]:
        return {**asdict(self), "version": SCHEMA_VERSION}

    @classmethod
    def from_dict(cls, d: dict) -> TaskRequest:
        return cls(
            run=_run(d),
            worker_id=_id(d, "worker_id"),
            max_tasks=_int(d, "max_tasks", 1, MAX_TASKS_PER_MESSAGE),
            held=_int(d, "held", 0, 1 << 20),
            numerics=_str(d, "numerics", MAX_CLASS_LEN) if d.get("numerics") is not None else "",
        )


@dataclass(frozen=True)
class Task:
    """One episode of one candidate, as a worker receives it."""

    generation: int
    candidate: int
    episode: int
    seed: int
    params: np.ndarray = field(compare=False, repr=False)
    """float32[n_params]"""
    start: str = "pad"
    """``pad`` or ``obstacle`` (``DualMWalker.reset``'s start option)."""
    full: bool = False
    """A held-out evaluation episode: no early stop, no training cap."""
    token: int = 0
    """The lease's unguessable token: the result must echo it to be accepted."""
    obstacle_scale: float = 1.0
    """The course's stair heights and pit depths as a share of gymnasium's (a curriculum)."""

    @property
    def key(self) -> TaskKey:
        return (self.generation, self.candidate, self.episode)


@dataclass(frozen=True)
class TaskBatch:
    """The reply to a TaskRequest: tasks (possibly none), cancellations, run state.

    Parameter vectors are sent once per (generation, candidate) in the batch, however many of
    that candidate's episodes it carries.
    """

    run: str
    generation: int
    """The coordinator's current generation; a worker drops buffered tasks of older ones."""
    n_params: int
    tasks: tuple[Task, ...] = ()
    cancel: tuple[TaskKey, ...] = ()
    """Tasks this worker holds that are already done elsewhere: drop them if not started."""
    finished: bool = False
    """The run is over: no more tasks will come."""
    queued: int = 0
    """Tasks still waiting in the coordinator's queue after this reply (a worker prefetches only
    while plenty are left, so the generation's last tasks go to whichever slot frees first)."""
    coordinator_id: str = ""
    """The coordinator instance that answers; a worker follows only the one it joined."""
    kind: str = field(default="task_batch", init=False)

    def to_dict(self) -> dict[str, Any]:
        params: dict[tuple[int, int], bytes] = {}
        for t in self.tasks:
            if (t.generation, t.candidate) not in params:
                params[(t.generation, t.candidate)] = params_to_bytes(t.params)
        return {
            "kind": self.kind,
            "version": SCHEMA_VERSION,
            "run": self.run,
            "generation": self.generation,
            "n_params": self.n_params,
            "params": [[g, c, b] for (g, c), b in params.items()],
            "tasks": [[t.generation, t.candidate, t.episode, t.seed, START_CODES.index(t.start),
                       t.full, t.token, t.obstacle_scale] for t in self.tasks],
            "cancel": [list(k) for k in self.cancel],
            "finished": self.finished,
            "queued": self.queued,
            "coordinator_id": self.coordinator_id,
        }

    @classmethod
    def from_dict(cls, d: dict) -> TaskBatch:
        n_params = _int(d, "n_params", 1, MAX_PARAMS)
        params: dict[tuple[int, int], np.ndarray] = {}
        for item in _list(d, "params", MAX_TASKS_PER_MESSAGE):
            if not isinstance(item, list) or len(item) != 3:
                raise WireError("malformed", "params entries must be [generation, candidate, bytes]")
            g, c = _as_int(item[0], "generation"), _as_int(item[1], "candidate")
            params[(g, c)] = params_from_bytes(item[2], n_params)
        tasks = []
        for item in _list(d, "tasks", MAX_TASKS_PER_MESSAGE):
            if not isinstance(item, list) or len(item) != 8:
                raise WireError("malformed", "tasks entries must be [generation, candidate, "
                                "episode, seed, start, full, token, obstacle_scale]")
            g, c, e = _key_tuple(item[:3], "tasks")
            seed = _as_int(item[3], "seed", 0, MAX_SEED)
            start = START_CODES[_as_int(item[4], "start", 0, len(START_CODES) - 1)]
            full = _bool({"full": item[5]}, "full")
            token = _as_int(item[6], "token", 1, MAX_TOKEN)
            scale = _obstacle_scale(item[7])
            if (g, c) not in params:
                raise WireError("malformed", f"task ({g}, {c}, {e}) has no parameter vector")
            tasks.append(Task(g, c, e, seed, params[(g, c)], start, full, token, scale))
        cancel = tuple(_key_tuple(k, "cancel") for k in _list(d, "cancel", 1 << 20))
        return cls(
            run=_run(d),
            generation=_int(d, "generation"),
            n_params=n_params,
            tasks=tuple(tasks),
            cancel=cancel,
            finished=_bool(d, "finished"),
            queued=_int(d, "queued", 0, 1 << 40),
            coordinator_id=_id(d, "coordinator_id"),
        )


@dataclass(frozen=True)
class Result:
    """The outcome of one task."""

    generation: int
    candidate: int
    episode: int
    episode_return: float
    """NaN when the engine's return was not finite (sent as nil)."""
    steps: int
    fell: bool = False
    distance: float = 0.0
    """Furthest hull x reached minus the start x (world units)."""
    token: int = 0
    """The token of the lease the task came with (results without the right one are rejected)."""
    stalled: bool = False
    """The early-stop rule ended the episode (an optional 9th entry on the wire: results of
    older workers have it False)."""
    effort: float = 0.0
    """Motor effort, sum over steps and joints of min(|a|, 1): the 10th entry on the wire since
    schema 10 (a 9-entry result of the same schema, as the fuzz and unit tests write, reads 0)."""

    @property
    def key(self) -> TaskKey:
        return (self.generation, self.candidate, self.episode)


@dataclass(frozen=True)
class ResultBatch:
    """Finished episodes from one worker (put on ``results``)."""

    run: str
    worker_id: str
    results: tuple[Result, ...]
    coordinator_id: str = ""
    """The coordinator instance whose tasks these are."""
    kind: str = field(default="result_batch", init=False)

    def to_dict(self) -> dict[str, Any]:
        return {
            "kind": self.kind,
            "version": SCHEMA_VERSION,
            "run": self.run,
            "worker_id": self.worker_id,
            "coordinator_id": self.coordinator_id,
            "results": [
                [r.generation, r.candidate, r.episode, _ser_float(r.episode_return), r.steps,
                 r.fell, _ser_float(r.distance), r.token, r.stalled, float(r.effort)]
                for r in self.results
            ],
        }

    @classmethod
    def from_dict(cls, d: dict) -> ResultBatch:
        results = []
        for item in _list(d, "results", MAX_RESULTS_PER_MESSAGE):
            if not isinstance(item, list) or len(item) not in (8, 9, 10):
                raise WireError("malformed", "results entries must be [generation, candidate, "
                                "episode, return, steps, fell, distance, token(, stalled(, "
                                "effort))]")
            g, c, e = _key_tuple(item[:3], "results")
            ret = _opt_float({"episode_return": item[3]}, "episode_return")
            steps = _as_int(item[4], "steps", 0, MAX_STEPS)
            fell = _bool({"fell": item[5]}, "fell")
            distance = _float({"distance": item[6]}, "distance")
            token = _as_int(item[7], "token", 1, MAX_TOKEN)
            stalled = len(item) >= 9 and _bool({"stalled": item[8]}, "stalled")
            effort = _effort(item[9]) if len(item) == 10 else 0.0
            results.append(Result(g, c, e, ret, steps, fell, distance, token, stalled, effort))
        return cls(run=_run(d), worker_id=_id(d, "worker_id"), results=tuple(results),
                   coordinator_id=_id(d, "coordinator_id"))


@dataclass(frozen=True)
class GenerationSummary:
    """One line of the generation stream (and of ``runs/<run>/generations.jsonl``).

    Return statistics are over the candidates' mean returns; NaN (nil) where undefined.
    """

    run: str
    generation: int
    best: float
    mean: float
    median: float
    std: float
    worst: float
    sigma: float
    best_so_far: float
    best_generation: int
    evaluations: int
    """Episodes accepted this generation (popsize x episodes)."""
    env_steps: int
    """Environment steps of those episodes."""
    seconds: float
    """Wall time of the generation, from ask to tell."""
    evaluations_per_s: float
    env_steps_per_s: float
    live_workers: int
    eta_s: float
    """Estimated seconds to the generation limit (NaN if unknown)."""
    overhead_s: float
    """Coordinator time spent outside waiting for results (tell, ask, checkpoint, dispatch)."""
    duplicates: int
    """Results dropped as duplicates so far (backup tasks that lost the race, re-issued leases)."""
    rejected: int
    """Messages rejected so far (malformed, oversized, NaN, wrong run, stale, ...)."""
    reissued: int
    """Tasks handed out again so far (lease timeout or lost worker)."""
    total_episodes: int = 0
    """Training episodes of the run up to and including this generation (resumes included)."""
    elapsed_s: float = 0.0
    """Coordinator wall time of the run up to this generation's close (resumes included)."""
    held_out_episodes: int = 0
    """Held-out episodes run this generation (0: none; every ``held_out_every`` generations).
    They score the CMA mean that generated this generation, i.e. the policy after
    ``total_episodes - evaluations`` training episodes, and never enter CMA-ES."""
    held_out_mean: float = math.nan
    """Mean return of those full episodes on held-out terrains."""
    held_out_ci95: float = math.nan
    held_out_fell: float = math.nan
    """Share of those episodes that fell."""
    held_out_distance: float = math.nan
    """Their mean distance walked (world units)."""
    ranking_snr: float = math.nan
    """Signal-to-noise of this generation's ranking on its own training returns
    (``coordinator/selection.py``); NaN with one episode per candidate. Absent in summaries of
    coordinators before it (decoded as NaN: the field is optional, not a schema change)."""
    ranking_f: float = math.nan
    """The same split's ratio of mean squares, 1 + ranking_snr^2 in expectation and 1 (on
    average) without signal: unbiased where ranking_snr, which cannot go below 0, is not."""
    candidate_std: float = math.nan
    """Spread of the candidates' true mean training returns, the SNR's numerator."""
    episode_noise: float = math.nan
    """Residual std of one training episode's return (chaos and candidate-by-terrain)."""
    abs_action: float = math.nan
    """Mean of min(|a|, 1) over the generation's training steps and joints: 1 is a bang-bang
    population (full torque on every joint at every step). Absent (NaN) in summaries of older
    coordinators."""
    obstacle_scale: float = 1.0
    """The training courses' obstacle heights this generation (``evolution.obstacle_scale``):
    below 1, its training returns are on lowered courses and not comparable with full-height
    ones. Absent in summaries of older coordinators (decoded as 1, their only courses)."""
    final: bool = False
    """The run stops after this generation."""
    stop_reason: str = ""
    time: float = 0.0
    """Unix time at which the generation closed."""
    kind: str = field(default="generation_summary", init=False)

    _FLOATS = ("best", "mean", "median", "std", "worst", "sigma", "best_so_far", "seconds",
               "evaluations_per_s", "env_steps_per_s", "eta_s", "overhead_s", "time", "elapsed_s",
               "held_out_mean", "held_out_ci95", "held_out_fell", "held_out_distance",
               "ranking_snr", "ranking_f", "candidate_std", "episode_noise", "abs_action",
               "obstacle_scale")
    _INTS = ("generation", "evaluations", "env_steps", "live_workers", "duplicates", "rejected",
             "reissued", "total_episodes", "held_out_episodes")

    def to_dict(self) -> dict[str, Any]:
        d = {f.name: getattr(self, f.name) for f in fields(self)}
        d["best_generation"] = int(self.best_generation)
        for k in self._FLOATS:
            d[k] = _ser_float(d[k])
        return {**d, "version": SCHEMA_VERSION}

    @classmethod
    def from_dict(cls, d: dict) -> GenerationSummary:
        kw: dict[str, Any] = {k: _opt_float(d, k) for k in cls._FLOATS}
        kw.update({k: _int(d, k, 0, 1 << 62) for k in cls._INTS})
        kw["best_generation"] = _int(d, "best_generation", -1)
        if d.get("obstacle_scale") is None:
            kw["obstacle_scale"] = 1.0
        return cls(run=_run(d), final=_bool(d, "final"),
                   stop_reason=_str(d, "stop_reason", 256), **kw)


def _run(d: dict) -> str:
    run = _str(d, "run", 64)
    try:
        return check_run_name(run)
    except ValueError as exc:
        raise WireError("malformed", str(exc)) from None


def _id(d: dict, key: str) -> str:
    v = _str(d, key)
    try:
        return check_worker_id(v)
    except ValueError as exc:
        raise WireError("malformed", str(exc)) from None


MESSAGE_TYPES: dict[str, Any] = {
    "run_info": RunInfo,
    "task_request": TaskRequest,
    "task_batch": TaskBatch,
    "result_batch": ResultBatch,
    "generation_summary": GenerationSummary,
}

Message = RunInfo | TaskRequest | TaskBatch | ResultBatch | GenerationSummary


def encode(msg: Message) -> bytes:
    """A message record -> msgpack bytes."""
    return msgpack.packb(msg.to_dict(), use_bin_type=True)


def decode(data: bytes | bytearray | memoryview, kind: str, run: str | None = None) -> Any:
    """msgpack bytes -> the record of ``kind``; raises WireError (with a reason) on anything wrong.

    ``run``: when given, a message for another run is rejected (reason ``run``).
    """
    limit = SIZE_LIMITS[kind]
    if len(data) > limit:
        raise WireError("oversized", f"{kind} of {len(data)} bytes (max {limit})")
    try:
        d = msgpack.unpackb(
            bytes(data), raw=False, use_list=True, strict_map_key=True,
            max_bin_len=limit, max_str_len=1 << 16, max_array_len=1 << 20, max_map_len=64,
            max_ext_len=0,
        )
    except Exception as exc:  # msgpack raises several types; all mean "not a valid message"
        raise WireError("malformed", f"not msgpack ({type(exc).__name__})") from None
    if not isinstance(d, dict):
        raise WireError("malformed", "payload is not a map")
    got = d.get("kind")
    if got != kind:
        raise WireError("kind", f"expected {kind}, got {got!r}"[:200])
    if d.get("version") != SCHEMA_VERSION:
        raise WireError("version", f"schema version {d.get('version')!r}, expected {SCHEMA_VERSION}")
    msg = MESSAGE_TYPES[kind].from_dict(d)
    if run is not None and msg.run != run:
        raise WireError("run", f"message for run {msg.run!r}, this is {run!r}")
    return msg


# -- counting rejects ----------------------------------------------------------------------------
class RejectCounter:
    """Counts dropped messages by reason and logs them, rate-limited.

    The first drop of each reason is logged at once; later ones at most once per ``interval``
    seconds per reason, with the count since the last line. Thread-safe (Zenoh handlers may call
    it from their own threads).
    """

    def __init__(self, name: str, interval: float = 5.0,
                 clock: Callable[[], float] = time.monotonic, logger: logging.Logger = log):
        self.name = name
        self.interval = interval
        self._clock = clock
        self._log = logger
        self._lock = threading.Lock()
        self.counts: dict[str, int] = {}
        self._last: dict[str, float] = {}
        self._since: dict[str, int] = {}

    def note(self, reason: str, detail: str = "") -> None:
        with self._lock:
            self.counts[reason] = self.counts.get(reason, 0) + 1
            self._since[reason] = self._since.get(reason, 0) + 1
            now = self._clock()
            last = self._last.get(reason)
            if last is not None and now - last < self.interval:
                return
            n, self._since[reason] = self._since[reason], 0
            self._last[reason] = now
        self._log.warning("%s: dropped %d %s message(s)%s", self.name, n, reason,
                          f" (last: {detail[:160]})" if detail else "")

    @property
    def total(self) -> int:
        with self._lock:
            return sum(self.counts.values())

    def snapshot(self) -> dict[str, int]:
        with self._lock:
            return dict(self.counts)
