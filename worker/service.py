"""`dualm worker`: a stateless evaluator that joins whatever run a coordinator offers.

Life of a worker:

1. Open a Zenoh session (client of a router or of a listening coordinator) and subscribe to the
   liveliness of coordinators (``dualm/*/coordinator``, or one run's). With none up, it blocks.
2. Join a run: ask ``dualm/<run>/info`` for the RunInfo, get the model bundle by its sha256 from
   the local cache (``~/.cache/dualm/bundles/<sha>.pt``) or from ``dualm/<run>/bundle/<sha>``
   (verified either way), build the rollout engine, declare ``dualm/<run>/workers/<id>``.
3. Work: keep up to ``slots + prefetch`` tasks in hand (running or buffered) by asking the
   ``tasks`` queryable for what is missing once the buffer has run dry, one unanswered query at
   a time (answered ones may stay open while other repliers on the key finish), answered
   asynchronously; the rollout loop steps the engine and never waits on the network while it
   has episodes to run.
   Finished episodes go back in ResultBatches, held back and sent together while the
   coordinator's queue is long (see ``WorkerConfig.result_hold_s``).
4. Leave when the coordinator's token goes away (or its reply says the run is finished): drop
   everything in hand, undeclare the token, go back to 1 (or exit with ``--once``).

All Zenoh callbacks only put decoded messages on one queue; the engine is touched by the main
thread alone. Messages that fail validation are dropped and counted (rate-limited log line).
"""

from __future__ import annotations

import argparse
import logging
import os
import queue
import re
import secrets
import socket
import time
from collections import deque
from dataclasses import dataclass, field, replace
from functools import partial
from pathlib import Path
from typing import Any

import zenoh

from dualm.common.atomic import write_atomic
from dualm.common.cli import on_stop_signals
from dualm.common.errors import InvalidInput
from dualm.common.events import CoordinatorLiveliness, Event, QueryDone, Stop, TaskReply
from dualm.common.numerics import numerics_class
from dualm.common.wire import (
    ALL_COORDINATORS,
    Keys,
    RejectCounter,
    Result,
    ResultBatch,
    RunInfo,
    Task,
    TaskBatch,
    TaskRequest,
    WireError,
    decode,
    encode,
    run_of_key,
)
from dualm.common.zenoh_config import ZenohConfig, for_endpoints, get_every_reply, open_session

log = logging.getLogger("dualm.worker")

DEFAULT_CACHE = "~/.cache/dualm/bundles"
MAX_BUNDLE_BYTES = 4 << 30


@dataclass(frozen=True)
class WorkerConfig:
    """One worker process (one per core: the engine runs torch single-threaded)."""

    zenoh: ZenohConfig = field(default_factory=for_endpoints)
    """Session: a client of tcp/127.0.0.1:7447 by default."""
    slots: int = 8
    """Episodes run in lockstep (the engine's batch)."""
    auto_slots: bool = False
    """Measure the fastest slot count for each run's bundle on this CPU instead (`--slots auto`,
    ``worker/calibrate.py``; about 26 s at `fast`, once per bundle: the choice is kept in the
    cache beside the bundle). Slot counts never change returns."""
    prefetch: int | None = None
    """Tasks kept buffered beyond the slots, so that slots that free are refilled without a
    round trip (default: half the slots, at least 1). The buffer is topped up once it has run
    dry, so a request carries about this many tasks instead of one per finished episode (each
    request costs the coordinator a reply); a slot that frees during that one round trip waits
    for it. Used only while the coordinator's queue holds at least ``slots`` tasks; near a
    generation's end a freed slot asks instead, so the last tasks go to whichever worker is free."""
    run: str | None = None
    """Join only this run (default: any run whose coordinator is up)."""
    cache_dir: str = DEFAULT_CACHE
    """Where fetched bundles are kept, as ``<sha256>.pt``."""
    once: bool = False
    """Exit after the first run joined ends, instead of waiting for the next coordinator."""
    worker_id: str | None = None
    """Liveliness id (default: host-pid-random)."""
    result_hold_s: float = 0.5
    """Longest a finished episode's result is held back to go out with others. Results are sent
    at once near a generation's end (the coordinator's queue shorter than the slots, as of the
    last reply) and when no task of their generation is left in hand, where the close would wait
    on them alone. The last reply can be stale, so a close can wait up to this long, when every
    other task of the generation is done elsewhere (a backup copy, a cancel not seen yet); while
    the queue is long it turns ~one message per finished episode into ~one per hold."""
    query_timeout: float = 30.0
    """Seconds a task query may wait for its reply (the coordinator answers within its park
    time, 5 s by default)."""
    bundle_timeout: float = 300.0
    """Seconds to wait for the bundle transfer."""

    def __post_init__(self) -> None:
        if self.slots < 1:
            raise InvalidInput(f"--slots must be at least 1, got {self.slots}")
        if self.prefetch is not None and self.prefetch < 0:
            raise InvalidInput(f"--prefetch must be >= 0, got {self.prefetch}")
        if not self.result_hold_s >= 0:
            raise InvalidInput(f"--result-hold must be >= 0 seconds, got {self.result_hold_s}")

    @property
    def prefetch_tasks(self) -> int:
        return self.prefetch if self.prefetch is not None else max(1, self.slots // 2)


LIVELINESS_POLL_S = 5.0
"""How long a waiting worker trusts the coordinators' liveliness events before asking Zenoh."""


def default_worker_id() -> str:
    host = re.sub(r"[^A-Za-z0-9_.\-]", "-", socket.gethostname())[:48] or "host"
    return f"{host}-{os.getpid()}-{secrets.token_hex(3)}"


class _Leave(Exception):
    """End the current run (coordinator gone, run finished, or asked to stop)."""

    def __init__(self, reason: str, finished: bool = False):
        super().__init__(reason)
        self.finished = finished


class Worker:
    """The worker's loop; ``serve()`` returns when asked to stop (or after one run with once)."""

    def __init__(self, cfg: WorkerConfig, session: zenoh.Session):
        self.cfg = cfg
        self.session = session
        self.worker_id = cfg.worker_id or default_worker_id()
        self.numerics = numerics_class()
        self.inbox: queue.SimpleQueue[Event] = queue.SimpleQueue()
        self.rejects = RejectCounter(f"worker {self.worker_id}")
        self.coordinators: set[str] = set()
        self.stopping = False
        self.completed = 0
        self.runs_joined = 0
        self._coord_pattern = Keys(cfg.run).coordinator if cfg.run else ALL_COORDINATORS
        self._coord_sub = session.liveliness().declare_subscriber(
            self._coord_pattern, self._on_coordinator, history=True)

    # -- Zenoh callbacks ------------------------------------------------------------------------
    def _on_coordinator(self, sample: zenoh.Sample) -> None:
        try:
            run = run_of_key(str(sample.key_expr))
        except ValueError as exc:
            self.rejects.note("malformed", str(exc))
            return
        self.inbox.put(CoordinatorLiveliness(run, sample.kind == zenoh.SampleKind.PUT))

    def stop(self) -> None:
        """Leave the run and return from ``serve`` (safe from any thread or a signal handler)."""
        self.inbox.put(Stop())

    # -- top level ------------------------------------------------------------------------------
    def serve(self) -> int:
        try:
            while not self.stopping:
                run = self._wait_for_run()
                if run is None:
                    break
                joined = self._join_and_work(run)
                if self.cfg.once and joined:
                    break
        finally:
            self._coord_sub.undeclare()
        return 0

    def _event(self, ev: Event) -> None:
        """Book-keeping every state shares: coordinators up/down, stop."""
        match ev:
            case CoordinatorLiveliness(run, True):
                self.coordinators.add(run)
            case CoordinatorLiveliness(run, False):
                self.coordinators.discard(run)
            case Stop():
                self.stopping = True

    def _wait_for_run(self) -> str | None:
        """Block until a coordinator is up; its run name (None when stopping)."""
        announced = False
        while not self.stopping:
            if self.coordinators:
                return sorted(self.coordinators)[0]
            if not announced:
                log.info("worker %s: waiting for a coordinator%s", self.worker_id,
                         f" of run {self.cfg.run}" if self.cfg.run else "")
                announced = True
            self._next_event()
        return None

    def _join_and_work(self, run: str) -> bool:
        keys = Keys(run)
        try:
            info = self._fetch_info(keys)
            bundle = self._obtain_bundle(keys, info)
            if self.cfg.auto_slots:  # this run's count; the loop reads it from cfg
                self.cfg = replace(self.cfg, slots=self._measured_slots(bundle, info))
            engine = self._build_engine(bundle, info)
        except (ValueError, OSError) as exc:
            log.error("worker %s: cannot join run %s: %s", self.worker_id, run, exc)
            self._wait_coordinator_change(run)
            return False
        self.runs_joined += 1
        token = self.session.liveliness().declare_token(keys.worker(self.worker_id))
        log.info("worker %s: joined run %s (%d slots, %d parameters)", self.worker_id, run,
                 self.cfg.slots, info.n_params)
        try:
            _RunLoop(self, keys, info, engine).run()
        except _Leave as why:
            log.info("worker %s: left run %s (%s)", self.worker_id, run, why)
            if why.finished and not self.cfg.once:
                self._wait_gone(run)  # don't rejoin a run whose coordinator is closing down
        finally:
            token.undeclare()
        return True

    def _wait_gone(self, run: str) -> None:
        while not self.stopping and run in self.coordinators:
            self._next_event()

    def _wait_coordinator_change(self, run: str) -> None:
        """After a failed join: wait until that coordinator restarts or another one appears."""
        self.coordinators.discard(run)
        while not self.stopping and not self.coordinators:
            self._next_event()

    def _next_event(self) -> None:
        """Book-keep the next event; with none for ``LIVELINESS_POLL_S``, ask Zenoh which
        coordinators are up instead. The events alone can leave a worker waiting for a coordinator
        that is up: after a transport outage (a suspended worker), the old session's delete of
        the coordinator's token was seen to arrive seconds after the new session's put
        (``tests/faults/test_kills.py``, under load)."""
        try:
            self._event(self.inbox.get(timeout=LIVELINESS_POLL_S))
        except queue.Empty:
            self.coordinators = self._coordinators_up()

    def _coordinators_up(self) -> set[str]:
        """The runs whose coordinator token is alive now (a liveliness query)."""
        up = set()
        for reply in self.session.liveliness().get(self._coord_pattern, timeout=2.0):
            if reply.ok is None:
                continue
            try:
                up.add(run_of_key(str(reply.ok.key_expr)))
            except ValueError as exc:
                self.rejects.note("malformed", str(exc))
        return up

    # -- joining --------------------------------------------------------------------------------
    def _fetch_info(self, keys: Keys) -> RunInfo:
        for reply in get_every_reply(self.session, keys.info, timeout=10.0):
            if reply.ok is None:
                continue
            try:
                return decode(reply.ok.payload.to_bytes(), "run_info", keys.run)
            except WireError as exc:
                self.rejects.note(exc.reason, exc.detail)
        raise InvalidInput(f"no valid run info on {keys.info}")

    def _obtain_bundle(self, keys: Keys, info: RunInfo):
        from dualm.common.bundle import BundleError, bundle_from_bytes

        sha = info.bundle_sha256
        cache = Path(os.path.expanduser(self.cfg.cache_dir))
        path = cache / f"{sha}.pt"
        if path.is_file():
            try:
                return bundle_from_bytes(path.read_bytes(), expected_sha256=sha, source=str(path))
            except BundleError as exc:
                log.warning("worker %s: cached bundle unusable, fetching again: %s",
                            self.worker_id, exc)
                path.unlink(missing_ok=True)
        if info.bundle_size > MAX_BUNDLE_BYTES:
            raise InvalidInput(f"bundle of {info.bundle_size} bytes is over the {MAX_BUNDLE_BYTES} limit")
        data, bundle, why = None, None, f"no reply on {keys.bundle(sha)}"
        # The first reply that is the bundle the run info names wins, whoever else answers on
        # its key; a short channel, so that a flood of bundle-sized replies cannot queue up.
        for reply in get_every_reply(self.session, keys.bundle(sha), zenoh.handlers.FifoChannel(2),
                                     timeout=self.cfg.bundle_timeout):
            if reply.ok is None:
                continue
            data = reply.ok.payload.to_bytes()
            try:
                if len(data) != info.bundle_size:
                    raise InvalidInput(f"bundle is {len(data)} bytes, the run info says "
                                       f"{info.bundle_size}")
                bundle = bundle_from_bytes(data, expected_sha256=sha, source=keys.bundle(sha))
                break
            except InvalidInput as exc:  # BundleError included
                why = str(exc)
                log.warning("worker %s: a reply on the bundle key is not the bundle, skipped: %s",
                            self.worker_id, why)
        if bundle is None or data is None:  # data: for the type checker (set with bundle)
            raise InvalidInput(why)
        write_atomic(path, data)  # a worker killed mid-write leaves no torn bundle
        log.info("worker %s: bundle %s... fetched (%d bytes), cached at %s",
                 self.worker_id, sha[:12], len(data), path)
        return bundle

    def _measured_slots(self, bundle, info: RunInfo) -> int:
        from dualm.worker.calibrate import cached_fastest_slots, slots_cache

        cache = slots_cache(self.cfg.cache_dir, info.bundle_sha256)
        numerics = numerics_class(bundle.preset.vae.runtime)
        best, rates = cached_fastest_slots(bundle, cache, numerics, _policy_of(info))
        how = ("measured: " + ", ".join(f"{s}: {r:.0f}" for s, r in rates.items()) + " env-steps/s"
               if rates else f"kept in {cache}")
        log.info("worker %s: %d slots (%s)", self.worker_id, best, how)
        return best

    def _build_engine(self, bundle, info: RunInfo):
        from dualm.worker.engine import RolloutEngine

        engine = RolloutEngine(bundle, _policy_of(info), slots=self.cfg.slots,
                               early_stop_steps=info.early_stop_steps,
                               max_episode_steps=info.max_episode_steps,
                               stall_progress=info.stall_progress)
        if engine.n_params != info.n_params:
            raise InvalidInput(f"the bundle's policy has {engine.n_params} parameters, the run "
                             f"info says {info.n_params}")
        # the bundle's encoder runtime is part of what sets this worker's bits
        self.numerics = numerics_class(engine.encoder_runtime)
        return engine


def _policy_of(info: RunInfo):
    """The run's evolved network, as its run info describes it."""
    from dualm.common.config import PolicyConfig

    return PolicyConfig(kind=info.policy_kind, hidden=info.policy_hidden,
                        standardise_inputs=info.policy_standardise, base_gait=info.policy_base_gait,
                        lidar=info.policy_lidar, skip=info.policy_skip,
                        action_repeat=info.policy_action_repeat,
                        expert_gate=info.policy_expert_gate,
                        clock_period=info.policy_clock_period,
                        symmetric=info.policy_symmetric,
                        action_space=info.policy_action_space)


class _RunLoop:
    """The rollout loop of one joined run."""

    def __init__(self, worker: Worker, keys: Keys, info: RunInfo, engine):
        self.w = worker
        self.keys = keys
        self.info = info
        self.engine = engine
        self.buffer: deque[Task] = deque()
        self.tokens: dict[tuple, int] = {}
        """Lease token of every task in hand (buffered or running), echoed with its result."""
        self.generation = -1
        self.in_flight = False
        """A task query is out and the coordinator has not answered it yet."""
        self.query_seq = 0
        """Number of the last task query sent: answers to an earlier one change no query state."""
        self.retry_at = 0.0
        self.backoff = 0.1
        self.queued = 0  # the coordinator's queue length, as of the last reply
        self.held: list[Result] = []
        """Finished results not sent yet, and when the oldest of them finished."""
        self.held_since = 0.0
        self.publisher = worker.session.declare_publisher(
            keys.results, congestion_control=zenoh.CongestionControl.BLOCK, express=True)

    # callbacks of the task query (Zenoh threads)
    def _on_reply(self, query: int, reply: zenoh.Reply) -> None:
        if reply.ok is None:
            return
        try:
            batch = decode(reply.ok.payload.to_bytes(), "task_batch", self.keys.run)
            if batch.coordinator_id != self.info.coordinator_id:
                # Another replier on the tasks key (a rogue, or a second run of this name):
                # this worker follows the coordinator instance it joined, and only that one.
                raise WireError("instance", f"tasks from {batch.coordinator_id!r}, following "
                                f"{self.info.coordinator_id!r}")
            if batch.n_params != self.info.n_params:
                raise WireError("length", f"n_params {batch.n_params}, the run has {self.info.n_params}")
        except WireError as exc:
            self.w.rejects.note(exc.reason, exc.detail)
            return
        self.w.inbox.put(TaskReply(self, batch, query))

    def _on_done(self, query: int) -> None:
        self.w.inbox.put(QueryDone(self, query))

    def run(self) -> None:
        try:
            while True:
                block = self.engine.live == 0 and not self.buffer
                self._drain(block)
                self._fill_slots()
                self._maybe_request()
                if self.engine.live:
                    self._collect(self.engine.step())
                if self.held and self._flush_due():
                    self._flush()
        finally:
            try:
                if self.held:  # a worker asked to stop still hands in what it finished
                    self._flush()
            finally:
                self.publisher.undeclare()

    def _drain(self, block: bool) -> None:
        while True:
            try:
                if block:
                    now = time.monotonic()
                    wait = None if self.in_flight else max(0.0, self.retry_at - now)
                    ev = self.w.inbox.get(timeout=wait) if wait is None or wait > 0 else None
                    if ev is None:
                        return
                    block = False
                else:
                    ev = self.w.inbox.get_nowait()
            except queue.Empty:
                return
            self._handle(ev)

    def _handle(self, ev: Event) -> None:
        self.w._event(ev)
        match ev:
            case Stop():
                raise _Leave("stopping")
            case CoordinatorLiveliness(run, False) if run == self.keys.run:
                raise _Leave("coordinator gone")
            case TaskReply(loop, _) | QueryDone(loop) if loop is not self:
                return  # a late answer to a query of a run left before
            case TaskReply(_, batch, query):
                if query == self.query_seq:
                    # The coordinator answers a query once: the next one may go out now, not
                    # when every other replier on the key (a rogue, a stale instance) is done.
                    self.in_flight = False
                    self.backoff = 0.1
                self._take(batch)
            case QueryDone(_, query) if query != self.query_seq or not self.in_flight:
                return  # answered already (the next query may be out)
            case QueryDone():  # no valid reply (no coordinator right now): back off, don't spin
                self.in_flight = False
                self.retry_at = time.monotonic() + self.backoff
                self.backoff = min(2.0, self.backoff * 2)

    def _take(self, batch: TaskBatch) -> None:
        if batch.generation > self.generation:
            self.generation = batch.generation
            old = [t for t in self.buffer if t.generation < self.generation]
            if old:
                self.buffer = deque(t for t in self.buffer if t.generation >= self.generation)
            # Episodes of a closed generation would only be dropped: free their slots now.
            self.engine.cancel([k for k in self.engine.running if k[0] < self.generation])
        if batch.cancel:
            cancel = set(batch.cancel)
            self.buffer = deque(t for t in self.buffer if t.key not in cancel)
            self.engine.cancel(cancel)
            # finished here but done elsewhere first: sending them would only count duplicates
            self.held = [r for r in self.held if (r.generation, r.candidate, r.episode) not in cancel]
        fresh = [t for t in batch.tasks if t.generation >= self.generation]
        self.buffer.extend(fresh)
        self.tokens.update((t.key, t.token) for t in fresh)
        self.queued = batch.queued
        if batch.finished:
            raise _Leave("run finished", finished=True)

    def _fill_slots(self) -> None:
        from dualm.worker.engine import EpisodeTask

        while self.buffer and self.engine.free_slots:
            t = self.buffer.popleft()
            try:
                self.engine.submit(EpisodeTask.of(t))
            except ValueError as exc:  # the engine's own check of the parameter vector
                self.w.rejects.note("params", f"task {t.key}: {exc}")

    def _maybe_request(self) -> None:
        if self.in_flight or time.monotonic() < self.retry_at:
            return
        cfg = self.w.cfg
        # Prefetch only while the coordinator's queue is long: near a generation's end the last
        # tasks should go to whichever slot frees first, not wait in one worker's buffer.
        prefetch = cfg.prefetch_tasks if self.queued >= cfg.slots else 0
        want = cfg.slots + prefetch - len(self.buffer) - self.engine.live
        if want <= 0 or self.buffer:
            # Slots are filled before this runs, so tasks still buffered mean every slot is
            # busy: ask once the buffer has run dry, for a whole buffer's worth at once.
            return
        held = len(self.buffer) + self.engine.live
        req = TaskRequest(run=self.keys.run, worker_id=self.w.worker_id, max_tasks=want, held=held,
                          numerics=self.w.numerics)
        self.in_flight = True
        self.query_seq += 1
        q = self.query_seq
        # Every reply (a consolidated get could drop the coordinator's batch for a later
        # replier's, leaving its tasks leased here until their lease expired). Direct callbacks:
        # they only decode and enqueue, and an answered query that stays open (another replier
        # not done) would otherwise hold a thread of its own.
        get_every_reply(
            self.w.session, self.keys.tasks,
            zenoh.handlers.Callback(partial(self._on_reply, q), partial(self._on_done, q),
                                    indirect=False),
            payload=encode(req), timeout=self.w.cfg.query_timeout,
        )

    def _collect(self, finished: list) -> None:
        if not finished:
            return
        if not self.held:
            self.held_since = time.monotonic()
        self.held.extend(r.as_result(self.tokens.pop(r.task_id, 0)) for r in finished)
        self.w.completed += len(finished)
        if len(self.tokens) > 4 * (self.engine.live + len(self.buffer)) + 64:
            held = set(self.engine.running) | {t.key for t in self.buffer}
            self.tokens = {k: v for k, v in self.tokens.items() if k in held}  # cancelled tasks

    def _flush_due(self) -> bool:
        """Whether the held results must go now (see ``WorkerConfig.result_hold_s``)."""
        if self.queued < self.w.cfg.slots:
            return True  # a generation's tail: any result may be the one it waits for
        if time.monotonic() - self.held_since >= self.w.cfg.result_hold_s:
            return True
        newest = max(r.generation for r in self.held)
        in_hand = any(k[0] <= newest for k in self.engine.running) or any(
            t.generation <= newest for t in self.buffer)
        return not in_hand  # nothing left here that their generation's close waits on anyway

    def _flush(self) -> None:
        results = tuple(r for r in self.held if r.generation >= self.generation)
        self.held = []  # results of closed generations would only be counted stale
        if results:
            self.publisher.put(encode(ResultBatch(self.keys.run, self.w.worker_id, results,
                                                  coordinator_id=self.info.coordinator_id)))


def main(cfg: WorkerConfig, session: zenoh.Session | None = None,
         on_ready: Any = None) -> int:
    """Serve runs until stopped (SIGINT/SIGTERM) or, with ``once``, until the first run ends."""
    own = session is None
    session = session or open_session(cfg.zenoh)
    try:
        worker = Worker(cfg, session)
        restore = on_stop_signals(lambda _name: worker.stop())
        try:
            if on_ready is not None:
                on_ready(worker)
            return worker.serve()
        finally:
            restore()
    finally:
        if own:
            session.close()


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from dualm.common.zenoh_config import add_zenoh_arguments

    add_zenoh_arguments(parser)
    parser.add_argument("--slots", type=_slots_arg, default=8, metavar="N|auto",
                        help="episodes run in lockstep; auto: the count that measures fastest "
                        "for the run's bundle on this CPU (once per bundle, kept in the cache)")
    parser.add_argument("--prefetch", type=int, default=None,
                        help="tasks buffered beyond the free slots, topped up once used (default slots/2, while the queue is long)")
    parser.add_argument("--result-hold", type=float, default=0.5,
                        help="seconds a finished result may wait to go out with others while the "
                        "coordinator's queue is long (sent at once near a generation's end)")
    parser.add_argument("--run", default=None, help="join only this run")
    parser.add_argument("--cache-dir", default=DEFAULT_CACHE, help="bundle cache directory")
    parser.add_argument("--once", action="store_true", help="exit when the first run joined ends")
    parser.add_argument("--id", default=None, help="worker id (default host-pid-random)")
    parser.add_argument("--log-level", default="INFO")


def _slots_arg(text: str) -> int | str:
    if text == "auto":
        return text
    try:
        return int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number or 'auto', got {text!r}") from None


def run(args: argparse.Namespace) -> int:
    from dualm.common.wire import check_run_name, check_worker_id

    logging.basicConfig(level=args.log_level.upper(), format="%(asctime)s %(name)s %(message)s")
    if args.run:
        check_run_name(args.run)
    if args.id:
        check_worker_id(args.id)
    cfg = WorkerConfig(
        zenoh=for_endpoints(args.listen, args.connect, args.zenoh_config),
        slots=8 if args.slots == "auto" else args.slots, auto_slots=args.slots == "auto",
        prefetch=args.prefetch, result_hold_s=args.result_hold, run=args.run,
        cache_dir=args.cache_dir,
        once=args.once, worker_id=args.id,
    )
    return main(cfg)
