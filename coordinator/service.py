"""`dualm coordinator`: CMA-ES over Zenoh -- hands out episodes, collects returns, checkpoints.

The process owns one Zenoh session and declares, under ``dualm/<run>/`` (``common/wire.py``):
queryables ``info``, ``bundle/<sha>`` and ``tasks``, a subscriber on ``results``, a liveliness
subscriber on ``workers/*``, a publisher on ``stream`` and its own liveliness token
``coordinator`` (declared last, so a worker that sees it finds everything else in place).

Threading: Zenoh runs handlers on its own threads. The handlers decode and validate, then put
the message on one queue (``inbox``); the coordinator's state -- the :class:`Evolution`, the
:class:`Dispatcher`, the results of the generation -- lives in the one thread that drains it.
The loop blocks on that queue with a timeout equal to the next deadline (a lease, a parked query,
the time budget); it never sleeps. The immutable ``info`` and ``bundle`` replies are answered in
the handler itself, since they touch no state.

Task queries are long-polled: a worker that asks while nothing is left to hand out is "parked"
and answered as soon as work appears (next generation, a re-issued lease) or after ``park_s``
with an empty batch, so idle workers wait without polling.
"""

from __future__ import annotations

import contextlib
import logging
import math
import os
import queue
import secrets
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import zenoh

from dualm.common.cli import on_stop_signals
from dualm.common.config import ConfigError, EvolutionConfig, PolicyConfig
from dualm.common.errors import InvalidInput, MissingFile, StorageError
from dualm.common.events import Event, Results, Stop, TaskQuery, WorkerLiveliness
from dualm.common.run_dir import RunDir, file_sha256
from dualm.common.wire import (
    GenerationSummary,
    Keys,
    RejectCounter,
    ResultBatch,
    RunInfo,
    TaskBatch,
    TaskKey,
    TaskRequest,
    WireError,
    check_run_name,
    decode,
    encode,
    worker_of_key,
)
from dualm.common.zenoh_config import ZenohConfig, for_endpoints, open_session
from dualm.coordinator.checkpoint import (
    Checkpoint,
    CheckpointError,
    RunIdentity,
    check_resumable,
    latest_checkpoint,
    latest_good_checkpoint,
    restore_evolution,
    save_checkpoint,
)
from dualm.coordinator.dispatch import DispatchConfig, Dispatcher, Outcome
from dualm.coordinator.evolution import Evolution
from dualm.coordinator.run import Closed, EvolutionRun
from dualm.coordinator.run_lock import RunLock, refuse_if_served
from dualm.coordinator.selection import ranking_signal

log = logging.getLogger("dualm.coordinator")


MAX_CLASSES = 16
"""CPU classes a coordinator records and warns about (a peer could send any number)."""


def note_numerics(seen: dict[str, str], worker: str, cls: str) -> str | None:
    """Record ``worker``'s CPU class in ``seen`` (class -> who ran on it first); the warning to
    log when the run has just become mixed. A mixed run still evolves, but a candidate's return
    then depends on the class that ran it, so the run is no longer a bit-for-bit function of its
    seed (``common.numerics``)."""
    if not cls or cls in seen:
        return None
    first = next(iter(seen.items()), None)
    seen[cls] = f"worker {worker}"
    if first is None:
        return None
    return (f"worker {worker} is of CPU class {cls!r}, but {first[1]} ran on {first[0]!r}: their "
            "returns differ in the last bits, so this run will not replay bit for bit "
            "(common/numerics.py)")


@dataclass(frozen=True)
class CoordinatorConfig:
    """One evolution run served over Zenoh."""

    bundle: str
    """Path of the model bundle file the workers evaluate with."""
    run: str
    """Run name: the key prefix ``dualm/<run>/`` and the directory ``<runs_dir>/<run>/``."""
    evolution: EvolutionConfig = field(default_factory=EvolutionConfig)
    """popsize, sigma0, episodes per candidate, generations, cma full/sep, seed."""
    policy: PolicyConfig = field(default_factory=PolicyConfig)
    """The evolved policy network (kind dualm/so, hidden width)."""
    runs_dir: str = "runs"
    """Where run directories (checkpoints, generations.jsonl) live."""
    target_return: float | None = None
    """Stop once the best candidate mean return reaches this."""
    time_budget: float | None = None
    """Stop after this many wall seconds of this invocation (a final checkpoint keeps the
    results of the unfinished generation)."""
    max_episode_steps: int | None = None
    """Episode length cap for this run (None: the bundle preset's limit)."""
    early_stop_steps: int | None = None
    """End an episode after this many steps without forward progress (None: never)."""
    resume: bool = False
    """Continue from the run directory's latest checkpoint (must match bundle and settings)."""
    zenoh: ZenohConfig = field(default_factory=lambda: for_endpoints(server=True))
    """Session: listens on tcp/127.0.0.1:7447 by default, or connects to a router."""
    dispatch: DispatchConfig = field(default_factory=DispatchConfig)
    """Lease timeout and backup-copy policy."""
    keep_checkpoints: int = 3
    """Checkpoints kept in ``<run>/checkpoints``."""
    park_s: float = 5.0
    """Longest a task query waits for work before it is answered with an empty batch."""
    max_batch: int = 512
    """Most tasks in one reply (a worker asks for what its free slots need, up to this)."""
    x0: str | None = None
    """Initial CMA mean: a policy's parameters (.npy), e.g. one evolved on the bundle before a
    model iteration (`dualm collect-policy`); default zeros. Part of the run's identity."""

    def __post_init__(self) -> None:
        check_run_name(self.run)
        if self.time_budget is not None and self.time_budget <= 0:
            raise InvalidInput(f"--time-budget must be positive, got {self.time_budget}")
        for name in ("max_episode_steps", "early_stop_steps"):
            v = getattr(self, name)
            if v is not None and v < 1:
                raise InvalidInput(f"--{name.replace('_', '-')} must be positive, got {v}")

    @property
    def run_dir(self) -> Path:
        return Path(self.runs_dir) / self.run

    @property
    def files(self) -> RunDir:
        return RunDir(self.run_dir)


@dataclass(frozen=True)
class RunOutcome:
    """What ``main`` returns."""

    run_dir: Path
    generation: int
    """Generations completed."""
    stop_reason: str
    best_return: float
    mean: np.ndarray
    """Final CMA mean (float64)."""
    evaluations: int
    duplicates: int
    rejected: dict[str, int]
    summaries: list[GenerationSummary] = field(default_factory=list)
    """This process's generation summaries, in order (a resumed run's earlier ones are in its
    generations.jsonl)."""


class _Parked:
    __slots__ = ("worker", "k", "idle", "query", "deadline")

    def __init__(self, worker: str, k: int, idle: bool, query: Any, deadline: float):
        self.worker, self.k, self.idle, self.query, self.deadline = worker, k, idle, query, deadline


class Coordinator:
    """The run's state and its Zenoh surface; ``serve()`` runs it to a stop condition."""

    def __init__(self, cfg: CoordinatorConfig, session: zenoh.Session, bundle_bytes: bytes,
                 bundle_sha256: str, n_params: int, evolution: Evolution,
                 resumed: Checkpoint | None = None, identity: RunIdentity | None = None):
        """``identity``: the run's, as checked against the checkpoint (default: from ``cfg``)."""
        self.cfg = cfg
        self.session = session
        self.keys = Keys(cfg.run)
        self.bundle_bytes = bundle_bytes
        self.bundle_sha256 = bundle_sha256
        self.n_params = n_params
        self.dispatcher = Dispatcher(cfg.dispatch)
        self.rejects = RejectCounter(f"coordinator {cfg.run}")
        self.inbox: queue.SimpleQueue[Event] = queue.SimpleQueue()
        self.coordinator_id = f"c{os.getpid()}-{secrets.token_hex(4)}"
        self.live_workers: set[str] = set()
        self.replies = 0
        """Task queries answered (benchmarks/coordinator_capacity.py reports them per generation)."""
        self.identity = identity or _identity(cfg, bundle_sha256, n_params)
        self._parked: list[_Parked] = []
        self._backup_armed = True
        self._stop_reason: str | None = None
        self._t_start = time.monotonic()
        self._deadline = self._t_start + cfg.time_budget if cfg.time_budget else None
        self.run = EvolutionRun(cfg.run, self.identity.to_dict(), cfg.evolution, evolution, resumed)
        """The evolution itself (I/O-free); this class is its Zenoh, clock and file adapter."""
        self._writer = _Writer()
        self._gen_seconds: list[float] = []
        self._busy = 0.0
        self._t_gen = 0.0
        self.summaries: list[GenerationSummary] = []
        self._info = RunInfo(
            run=cfg.run, coordinator_id=self.coordinator_id, bundle_sha256=bundle_sha256,
            bundle_size=len(bundle_bytes), policy_kind=cfg.policy.kind,
            policy_hidden=cfg.policy.hidden, n_params=n_params, popsize=cfg.evolution.popsize,
            episodes=cfg.evolution.episodes, policy_standardise=cfg.policy.standardise_inputs,
            policy_base_gait=cfg.policy.base_gait, policy_lidar=cfg.policy.lidar,
            policy_skip=cfg.policy.skip, policy_action_repeat=cfg.policy.action_repeat,
            policy_expert_gate=cfg.policy.expert_gate,
            policy_clock_period=cfg.policy.clock_period,
            policy_symmetric=cfg.policy.symmetric,
            policy_action_space=cfg.policy.action_space,
            max_episode_steps=cfg.max_episode_steps,
            early_stop_steps=cfg.early_stop_steps,
            stall_progress=float(cfg.evolution.stall_progress),
        )
        self._info_bytes = encode(self._info)
        self._declared: list[Any] = []

    @property
    def evo(self) -> Evolution:
        """The CMA-ES the run drives (one owner: ``self.run``)."""
        return self.run.evo

    # -- Zenoh handlers (Zenoh threads: decode, validate, enqueue) -------------------------------
    def _on_info(self, query: zenoh.Query) -> None:
        query.reply(self.keys.info, self._info_bytes)
        query.drop()

    def _on_bundle(self, query: zenoh.Query) -> None:
        query.reply(self.keys.bundle(self.bundle_sha256), self.bundle_bytes)
        query.drop()

    def _on_tasks(self, query: zenoh.Query) -> None:
        try:
            if query.payload is None:
                raise WireError("malformed", "task query without payload")
            req = decode(query.payload.to_bytes(), "task_request", self.cfg.run)
        except WireError as exc:
            self.rejects.note(exc.reason, exc.detail)
            query.drop()
            return
        self.inbox.put(TaskQuery(req, query))

    def _on_results(self, sample: zenoh.Sample) -> None:
        try:
            batch = decode(sample.payload.to_bytes(), "result_batch", self.cfg.run)
        except WireError as exc:
            self.rejects.note(exc.reason, exc.detail)
            return
        self.inbox.put(Results(batch))

    def _on_worker(self, sample: zenoh.Sample) -> None:
        try:
            worker = worker_of_key(str(sample.key_expr))
        except ValueError as exc:
            self.rejects.note("malformed", str(exc))
            return
        self.inbox.put(WorkerLiveliness(worker, sample.kind == zenoh.SampleKind.PUT))

    def stop(self, reason: str) -> None:
        """Ask the loop to stop at its next event (safe from any thread or a signal handler)."""
        self.inbox.put(Stop(reason))

    # -- the loop --------------------------------------------------------------------------------
    def serve(self, on_ready: Any = None) -> RunOutcome:
        """Declare everything, run to a stop condition, undeclare. ``on_ready(self)`` is called
        once the run is reachable (tests inject messages from there)."""
        s, k = self.session, self.keys
        refuse_if_served(s, k.coordinator, self.cfg.run)
        self._declared = [
            s.declare_queryable(k.info, self._on_info),
            s.declare_queryable(k.bundle(self.bundle_sha256), self._on_bundle),
            s.declare_queryable(k.tasks, self._on_tasks),
            s.declare_subscriber(k.results, self._on_results),
            s.liveliness().declare_subscriber(k.workers, self._on_worker, history=True),
        ]
        self._publisher = s.declare_publisher(k.stream)
        self._token = s.liveliness().declare_token(k.coordinator)
        log.info("coordinator %s: run %s, %d parameters, popsize %d x %d episodes, bundle %s...",
                 self.coordinator_id, self.cfg.run, self.n_params, self.cfg.evolution.popsize,
                 self.cfg.evolution.episodes, self.bundle_sha256[:12])
        try:
            if on_ready is not None:
                on_ready(self)
            self._stop_reason = self._stop_condition()
            if self._stop_reason is None:
                t0 = time.perf_counter()
                self._begin_generation()
                self._busy += time.perf_counter() - t0
            while self._stop_reason is None:
                self._step()
            if self.dispatcher.generation == self.evo.generation and not self.dispatcher.done:
                # keep what this generation already has
                self._writer.submit(save_checkpoint, self.cfg.run_dir,
                                    self.run.checkpoint(self._elapsed(), partial=True),
                                    self.cfg.keep_checkpoints)
        finally:
            try:
                self._writer.close()  # every line, checkpoint and summary out before we leave
            finally:
                self._shutdown()
        return RunOutcome(
            run_dir=self.cfg.run_dir, generation=self.evo.generation,
            stop_reason=self._stop_reason or "stopped", best_return=self.evo.best_return,
            mean=self.evo.mean, evaluations=self.run.evaluations,
            duplicates=self.dispatcher.stats.duplicates + self.dispatcher.stats.stale,
            rejected=self._rejected_counts(), summaries=list(self.summaries),
        )

    def _step(self) -> None:
        now = time.monotonic()
        try:
            event = self.inbox.get(timeout=self._wait_for(now))
        except queue.Empty:
            event = None
        t0 = time.perf_counter()
        now = time.monotonic()
        if event is not None:
            self._handle(event, now)
            self._backup_armed = True
        if self.dispatcher.expire(now):
            self._serve_parked(now)
        elif self._backup_due(now):
            before = len(self._parked)
            self._serve_parked(now)
            # Nothing handed out (no copy fits the parked workers): don't wake for backups
            # again until something changes, or the loop would spin.
            self._backup_armed = len(self._parked) < before
        self._expire_parked(now)
        if self._deadline is not None and now >= self._deadline and self._stop_reason is None:
            self._stop_reason = "time_budget"
        self._busy += time.perf_counter() - t0
        if self._stop_reason is None and self.dispatcher.done:
            self._close_generation()

    def _backup_due(self, now: float) -> bool:
        """An idle worker waits and some task just became old enough for a backup copy."""
        t = self._next_backup()
        return t is not None and now >= t

    def _next_backup(self) -> float | None:
        if not self._backup_armed or not any(p.idle for p in self._parked):
            return None
        return self.dispatcher.next_backup_time()

    def _wait_for(self, now: float) -> float:
        deadlines = [d for d in (self.dispatcher.next_deadline(), self._deadline,
                                 self._next_backup()) if d is not None]
        deadlines += [p.deadline for p in self._parked[:1]]
        return max(0.0, min(deadlines) - now) if deadlines else 3600.0

    @property
    def numerics(self) -> dict[str, str]:
        """CPU class -> who asked for tasks on it first (the run's record, resumes included)."""
        return self.run.numerics

    def _handle(self, event: Event, now: float) -> None:
        match event:
            case TaskQuery(request, query):
                self._on_task_request(request, query, now)
            case Results(batch):
                self._on_result_batch(batch)
            case WorkerLiveliness(worker, True):
                self.live_workers.add(worker)
            case WorkerLiveliness(worker, False):
                self._on_worker_gone(worker, now)
            case Stop(reason):
                self._stop_reason = reason

    def _on_worker_gone(self, worker: str, now: float) -> None:
        self.live_workers.discard(worker)
        for p in [p for p in self._parked if p.worker == worker]:
            self._parked.remove(p)
            p.query.drop()
        if self.dispatcher.worker_lost(worker):
            log.info("worker %s left: its tasks are handed out again", worker)
            self._serve_parked(now)

    def _on_task_request(self, req: TaskRequest, query: Any, now: float) -> None:
        if req.numerics and req.numerics not in self.numerics and len(self.numerics) < MAX_CLASSES:
            warning = note_numerics(self.numerics, req.worker_id, req.numerics)
            if warning:
                log.warning("%s", warning)
        k = min(req.max_tasks, self.cfg.max_batch)
        idle = req.held == 0
        keys = self.dispatcher.request(req.worker_id, k, now, idle)
        cancel = self.dispatcher.take_cancellations(req.worker_id)
        if keys or cancel:
            self._reply(query, req.worker_id, keys, cancel)
        else:
            self._parked.append(_Parked(req.worker_id, k, idle, query, now + self.cfg.park_s))

    def _reply(self, query: Any, worker: str, keys: list[TaskKey], cancel: list[TaskKey],
               finished: bool = False) -> None:
        gen = self.run.current
        assert gen is not None  # queries are answered from the first generation on
        tasks = tuple(gen.task(k, self.dispatcher.token_of(k, worker)) for k in keys)
        batch = TaskBatch(run=self.cfg.run, generation=self.evo.generation, n_params=self.n_params,
                          tasks=tasks, cancel=tuple(cancel), finished=finished,
                          queued=self.dispatcher.queued, coordinator_id=self.coordinator_id)
        self.replies += 1
        try:
            query.reply(self.keys.tasks, encode(batch), express=True)
        except zenoh.ZError as exc:
            log.warning("could not answer worker %s (%s): its %d tasks go back to the queue",
                        worker, exc, len(keys))
            self.dispatcher.release(worker, keys)
        finally:
            query.drop()

    def _serve_parked(self, now: float) -> None:
        still = []
        for p in self._parked:
            keys = self.dispatcher.request(p.worker, p.k, now, p.idle)
            cancel = self.dispatcher.take_cancellations(p.worker)
            if keys or cancel:
                self._reply(p.query, p.worker, keys, cancel)
            else:
                still.append(p)
        self._parked = still

    def _expire_parked(self, now: float) -> None:
        while self._parked and self._parked[0].deadline <= now:
            p = self._parked.pop(0)
            self._reply(p.query, p.worker, [], self.dispatcher.take_cancellations(p.worker))

    def _on_result_batch(self, batch: ResultBatch) -> None:
        if batch.coordinator_id != self.coordinator_id:
            # Tasks of another coordinator instance (a restarted run's predecessor, or another
            # run of the same name): none of its leases are ours.
            self.rejects.note("instance", f"{len(batch.results)} results for coordinator "
                              f"{batch.coordinator_id!r} from {batch.worker_id!r}")
            return
        gen = self.run.current
        for r in batch.results:
            if gen is not None and r.generation == gen.index and not gen.is_task(r.key):
                self.rejects.note("range", f"result for unknown task {r.key}")
                continue
            outcome = self.dispatcher.complete(batch.worker_id, r.key, r.token)
            if outcome is Outcome.ACCEPTED and gen is not None:
                gen.accept(r)
            elif outcome is Outcome.UNLEASED:
                self.rejects.note("unleased", f"result for {r.key} from {batch.worker_id!r} "
                                  "without a token issued for it")
            elif outcome is Outcome.UNKNOWN:
                self.rejects.note("range", f"result for unknown task {r.key}")
            elif outcome is Outcome.STALE and r.generation > (self.dispatcher.generation or 0):
                # From the future: no worker can hold such a task. Results of past generations
                # are normal (a backup copy that lost the race) and only counted as stale.
                self.rejects.note("stale", f"result for generation {r.generation}")

    # -- generations -----------------------------------------------------------------------------
    def _begin_generation(self) -> None:
        gen, done = self.run.begin()
        self.dispatcher.start_generation(gen.index, gen.task_keys(), done)
        self._t_gen = time.monotonic()
        self._busy = 0.0
        self._serve_parked(self._t_gen)

    def _close_generation(self) -> None:
        """tell; snapshot the state; ask and hand out the next generation; then write.

        The workers' idle time at a boundary is tell + pickling the state + ask: the summary
        line, the checkpoint file (with their fsyncs) and the publish happen on the writer thread
        while the next generation runs. The line is appended before the checkpoint, so a kill -9 in between
        leaves a line that the resume (from the older checkpoint) drops and rewrites -- never a
        gap; a kill -9 before the checkpoint only costs the generation just finished.
        Overhead accounting: a generation's ``overhead_s`` is its dispatch work plus its tell,
        state snapshot and summary; the next ask and the writes count against the next one.
        """
        t0 = time.perf_counter()
        seconds = time.monotonic() - self._t_gen
        closed = self.run.close(self._elapsed())
        gen, stats, held = closed.generation, closed.stats, closed.held_out
        self._gen_seconds.append(seconds)
        self._stop_reason = self._stop_condition()
        summary = self._summary(closed, seconds, overhead=self._busy + (time.perf_counter() - t0))
        t1 = time.perf_counter()
        self.summaries.append(summary)
        if self._stop_reason is None:
            self._begin_generation()  # resets self._busy for the new generation
        self._writer.submit(self._write_generation, summary, closed)
        log.info("gen %d: best %.2f mean %.2f sigma %.4f | %.1f eval/s, %d workers%s%s%s%s",
                 gen.index, stats.best, stats.mean, stats.sigma, summary.evaluations_per_s,
                 len(self.live_workers), f" | held-out {held.mean:.2f}" if held else "",
                 f" | rank-snr {summary.ranking_snr:.2f}" if math.isfinite(summary.ranking_snr) else "",
                 f" | |a| {summary.abs_action:.2f}" if math.isfinite(summary.abs_action) else "",
                 f" | obstacles x{gen.obstacle_scale:.2f}" if gen.obstacle_scale < 1.0 else "")
        self._busy += time.perf_counter() - t1

    def _summary(self, closed: Closed, seconds: float, overhead: float) -> GenerationSummary:
        """The generation's line of the stream and of generations.jsonl."""
        gen, stats = closed.generation, closed.stats
        steps, evaluations = gen.training_steps(), gen.training_episodes
        st = self.dispatcher.stats
        return GenerationSummary(
            run=self.cfg.run, generation=gen.index, best=stats.best, mean=stats.mean,
            median=stats.median, std=stats.std, worst=stats.worst, sigma=stats.sigma,
            best_so_far=stats.best_so_far, best_generation=stats.best_generation,
            evaluations=evaluations, env_steps=steps, seconds=seconds,
            evaluations_per_s=evaluations / max(seconds, 1e-9),
            env_steps_per_s=steps / max(seconds, 1e-9), live_workers=len(self.live_workers),
            eta_s=self._eta() if self._stop_reason is None else 0.0, overhead_s=overhead,
            duplicates=st.duplicates + st.stale, rejected=sum(self._rejected_counts().values()),
            reissued=st.reissued, total_episodes=self.run.evaluations, elapsed_s=self._elapsed(),
            **_held_out_fields(closed.held_out), **ranking_signal(gen.training_returns()).fields(),
            abs_action=gen.abs_action(), obstacle_scale=gen.obstacle_scale,
            final=self._stop_reason is not None,
            stop_reason=self._stop_reason or "", time=time.time(),
        )

    def _eta(self) -> float:
        """Seconds to the stop rule that comes first: the generation cap or the time budget (a
        target return cannot be foreseen)."""
        left = self.cfg.evolution.generations - self.evo.generation
        eta = left * float(np.mean(self._gen_seconds[-5:]))
        if self._deadline is not None:
            eta = min(eta, max(0.0, self._deadline - time.monotonic()))
        return eta

    def _stop_condition(self) -> str | None:
        if self._stop_reason is not None:
            return self._stop_reason
        reached = self.run.finished(self.cfg.target_return)
        if reached is not None:
            return reached
        if self._deadline is not None and time.monotonic() >= self._deadline:
            return "time_budget"
        return None

    def _elapsed(self) -> float:
        return self.run.elapsed_before + time.monotonic() - self._t_start

    def _write_generation(self, summary: GenerationSummary, closed: Closed) -> None:
        """The writer thread's part of a boundary, in crash-safe order: the summary line, then
        the checkpoint, then the policies `dualm evaluate` reads; then the summary goes out on
        the stream, so a generation that was published is on disk."""
        files, ckpt = self.cfg.files, closed.checkpoint
        files.append_summary(_jsonable(summary))
        save_checkpoint(files.path, ckpt, self.cfg.keep_checkpoints)
        files.save_policy("mean", closed.mean, ckpt.generation)
        if closed.best is not None:
            files.save_policy("best", closed.best, summary.generation)
        if closed.validated is not None:
            files.save_policy("validated", closed.validated, summary.generation,
                              validation_return=summary.held_out_mean)
        self._publisher.put(encode(summary))

    def _rejected_counts(self) -> dict[str, int]:
        counts = self.rejects.snapshot()
        return counts

    def _shutdown(self) -> None:
        for p in self._parked:
            with contextlib.suppress(zenoh.ZError):
                p.query.reply(self.keys.tasks, encode(TaskBatch(
                    run=self.cfg.run, generation=self.evo.generation, n_params=self.n_params,
                    finished=True, coordinator_id=self.coordinator_id)))
            p.query.drop()
        self._parked = []
        # Answer whatever still waits in the inbox so no worker hangs on an unanswered query.
        while True:
            try:
                event = self.inbox.get_nowait()
            except queue.Empty:
                break
            if isinstance(event, TaskQuery):
                event.query.drop()
        for handle in (getattr(self, "_token", None), *self._declared):
            if handle is not None:
                with contextlib.suppress(zenoh.ZError):
                    handle.undeclare()


# -- helpers ---------------------------------------------------------------------------------------
def _initial_mean(path: str | None, n_params: int) -> np.ndarray | None:
    """The ``--x0`` parameter vector, checked against the policy's size (None: zeros)."""
    if path is None:
        return None
    from dualm.common.run_dir import load_params

    x0 = load_params(path)
    if x0.shape != (n_params,) or not np.isfinite(x0).all():
        raise InvalidInput(f"--x0 {path}: {x0.shape[0]} values (finite: {bool(np.isfinite(x0).all())}), "
                           f"the policy has {n_params} parameters")
    return x0.astype(np.float64)


def _identity(cfg: CoordinatorConfig, sha: str, n_params: int) -> RunIdentity:
    ev = cfg.evolution
    return RunIdentity(
        bundle_sha256=sha, n_params=n_params, policy_kind=cfg.policy.kind,
        policy_hidden=cfg.policy.hidden, popsize=ev.popsize, sigma0=float(ev.sigma0),
        episodes=ev.episodes, cma=ev.cma, seed=ev.seed, max_episode_steps=cfg.max_episode_steps,
        early_stop_steps=cfg.early_stop_steps, stall_progress=float(ev.stall_progress),
        policy_standardise=cfg.policy.standardise_inputs,
        init_scale=ev.init_scale, obstacle_starts=float(ev.obstacle_starts),
        flat_starts=float(ev.flat_starts), flat_starts_until=ev.flat_starts_until,
        pit_starts=float(ev.pit_starts), obstacle_scale=float(ev.obstacle_scale),
        obstacle_scale_until=ev.obstacle_scale_until, train_fall_penalty=float(ev.train_fall_penalty),
        train_stall_penalty=float(ev.train_stall_penalty), train_step_cost=float(ev.train_step_cost),
        train_torque_cost=float(ev.train_torque_cost), mean_norm_bound=float(ev.mean_norm_bound),
        train_weight_cost=float(ev.train_weight_cost),
        held_out_every=ev.held_out_every,
        held_out_episodes=ev.held_out_episodes, mirrored=ev.mirrored,
        rank_mu_rate=float(ev.rank_mu_rate), block_sigma=ev.block_sigma,
        policy_base_gait=cfg.policy.base_gait, policy_lidar=cfg.policy.lidar,
        policy_skip=cfg.policy.skip, policy_action_repeat=cfg.policy.action_repeat,
        policy_expert_gate=cfg.policy.expert_gate,
        policy_clock_period=cfg.policy.clock_period,
        policy_symmetric=cfg.policy.symmetric,
        policy_action_space=cfg.policy.action_space,
        x0_sha256="" if cfg.x0 is None else file_sha256(cfg.x0),
    )


def _jsonable(summary: GenerationSummary) -> dict[str, Any]:
    d = asdict(summary)
    return {k: (None if isinstance(v, float) and not math.isfinite(v) else v) for k, v in d.items()}


class _Writer:
    """One background thread for the run directory's writes, in submission order.

    A boundary's writes (summary line, checkpoint, policies; several fsyncs) then overlap the
    next generation instead of holding up the coordinator's loop. A write that failed (a full
    disk, say) is raised at the next submission or at ``close``, never lost.
    """

    def __init__(self):
        from concurrent.futures import ThreadPoolExecutor

        self._pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="run-writer")
        self._pending: list = []

    def submit(self, fn, *args) -> None:
        self._raise_failed()
        self._pending.append(self._pool.submit(self._guarded, fn, *args))

    @staticmethod
    def _guarded(fn, *args) -> None:
        try:
            fn(*args)
        except OSError as exc:  # ENOSPC, EACCES, ...: one line, and the run stops
            raise StorageError(f"cannot write the run directory ({exc.strerror or exc}: "
                               f"{exc.filename or ''}); the checkpoints written before are "
                               "intact: free space and --resume") from None

    def _raise_failed(self) -> None:
        done = [f for f in self._pending if f.done()]
        self._pending = [f for f in self._pending if not f.done()]
        for f in done:
            f.result()

    def close(self) -> None:
        self._pool.shutdown(wait=True)
        self._raise_failed()


def _held_out_fields(held) -> dict[str, Any]:
    if held is None:
        return {}
    return {"held_out_episodes": held.episodes, "held_out_mean": held.mean,
            "held_out_ci95": held.ci95, "held_out_fell": held.fell,
            "held_out_distance": held.distance}


def load_bundle_bytes(path: str) -> tuple[bytes, str, Any]:
    """(file bytes, content sha256, ModelBundle) of a bundle file, verified."""
    from dualm.common.bundle import bundle_from_bytes

    p = Path(path)
    if not p.is_file():
        raise MissingFile(f"bundle not found: {p}")
    data = p.read_bytes()
    bundle = bundle_from_bytes(data, source=str(p))
    return data, bundle.sha256, bundle


def main(cfg: CoordinatorConfig, session: zenoh.Session | None = None,
         on_ready: Any = None) -> RunOutcome:
    """Run (or resume) the evolution described by ``cfg``; returns when it stops.

    ``session``: an already open Zenoh session to use (tests); otherwise one is opened from
    ``cfg.zenoh`` and closed at the end. ``on_ready(coordinator)`` is called once the run's keys
    are declared.
    """
    with RunLock(cfg.run_dir):
        return _main_locked(cfg, session, on_ready)


def _main_locked(cfg: CoordinatorConfig, session: zenoh.Session | None, on_ready: Any) -> RunOutcome:
    from dualm.common.policy import initial_stds, policy_param_count, policy_shape

    run_dir, files = cfg.run_dir, cfg.files
    existing = latest_checkpoint(run_dir)
    good = latest_good_checkpoint(run_dir) if cfg.resume and existing is not None else None
    if cfg.resume and existing is None:
        raise CheckpointError(f"--resume: no checkpoint in {run_dir / 'checkpoints'}")
    if not cfg.resume and existing is not None:
        raise CheckpointError(
            f"{run_dir} already has checkpoints: pass --resume to continue it, or choose another --run"
        )
    data, sha, bundle = load_bundle_bytes(cfg.bundle)
    if cfg.evolution.pit_starts and "pit" not in bundle.preset.env.terrain:
        raise ConfigError(f"--pit-starts {cfg.evolution.pit_starts}: the bundle's terrain "
                          f"{list(bundle.preset.env.terrain)} has no pits")
    n_params = policy_param_count(cfg.policy, bundle)
    stds = initial_stds(policy_shape(cfg.policy, bundle.preset), cfg.evolution.init_scale,
                        cfg.evolution.block_sigma)
    del bundle
    identity = _identity(cfg, sha, n_params)
    resumed: Checkpoint | None = None
    if cfg.resume:
        assert good is not None  # latest_good_checkpoint raised if no checkpoint verified
        existing, resumed = good
        if cfg.x0 is None:  # the checkpoint holds the mean; --x0 given again must be the same file
            identity = replace(identity, x0_sha256=resumed.identity.get("x0_sha256", ""))
        check_resumable(resumed, existing, cfg.run, identity)
        evolution = restore_evolution(resumed, existing, n_params, cfg.evolution)
        np.random.set_state(resumed.numpy_rng_state)
        files.truncate_history(resumed.generation)
        log.info("resuming %s at generation %d (%d results of it kept)", run_dir,
                 resumed.generation, len(resumed.partial))
    else:
        evolution = Evolution(n_params, cfg.evolution, stds, _initial_mean(cfg.x0, n_params))
    files.write_settings(
        {"run": cfg.run, "bundle": str(cfg.bundle),
         "x0": cfg.x0 if cfg.x0 or resumed is None else (files.settings() or {}).get("x0"),
         "identity": identity.to_dict(),
         "evolution": asdict(cfg.evolution), "policy": asdict(cfg.policy),
         "max_episode_steps": cfg.max_episode_steps, "early_stop_steps": cfg.early_stop_steps,
         "target_return": cfg.target_return,
         "time_budget": cfg.time_budget, "started": time.time(), "resumed": resumed is not None})
    own = session is None
    session = session or open_session(cfg.zenoh)
    coord = Coordinator(cfg, session, data, sha, n_params, evolution, resumed, identity)
    restore = on_stop_signals(coord.stop)  # the loop finishes any write first
    try:
        return coord.serve(on_ready)
    finally:
        restore()
        if own:
            session.close()
