"""Pull-based task dispatch with leases, as an I/O-free state machine.

Workers ask for up to k tasks when they have free slots (``request``); every task handed out
carries a lease held by that worker. A lease ends when

* the task's result arrives (``complete``: the first result wins; later ones are duplicates),
* it times out (``expire(now)``), or the worker's liveliness token goes away (``worker_lost``):
  the task goes back to the front of the queue and is handed out again.

When the queue is empty, an *idle* worker (one that holds nothing) that asks gets *backup*
copies of the oldest outstanding tasks it does not hold itself (at most ``max_copies`` holders
per task), so a slow or silently dead worker cannot hold a generation's tail hostage. A worker
that still has episodes running gets no backups: an extra episode in its batch would slow its
own tasks down (the slots share one core) for a result that is most likely not needed. When a task completes, its other holders are told
to drop it (``take_cancellations``) on their next request.

Every lease has an unguessable token (``token_of``) that the task travels with; a result counts
only if it echoes a token issued for that task in this generation (``complete``), so a session
that was never handed the task cannot forge its fitness. A lease that ended (timeout, lost
worker) keeps its token valid: its late result is still a real one.

Time is passed in explicitly (``now``, seconds on any monotonic clock): no clock is read here, so
the whole state machine is driven deterministically by the tests.
"""

from __future__ import annotations

import heapq
import secrets
from collections import deque
from collections.abc import Iterable
from dataclasses import dataclass, field
from enum import Enum

from dualm.common.errors import InvalidInput
from dualm.common.wire import TaskKey


@dataclass(frozen=True)
class DispatchConfig:
    """Lease and backup policy."""

    lease_timeout: float = 300.0
    """Seconds a worker may hold a task before it is handed out again. Liveliness catches crashed
    workers within milliseconds; this timeout is the second line of defence (a partitioned or hung
    worker), so it must exceed the longest episode plus the time a task waits in a worker's
    prefetch buffer."""
    max_copies: int = 2
    """Most workers holding the same task at once (1 = no backup tasks)."""
    backup_after: float = 2.0
    """Seconds a task must have been out before a backup copy of it is handed out: only
    stragglers are worth a second copy, not the tasks a fast fleet is about to finish."""

    def __post_init__(self) -> None:
        if self.lease_timeout <= 0:
            raise InvalidInput(f"lease_timeout must be positive, got {self.lease_timeout}")
        if self.max_copies < 1:
            raise InvalidInput(f"max_copies must be >= 1, got {self.max_copies}")
        if self.backup_after < 0:
            raise InvalidInput(f"backup_after must be >= 0, got {self.backup_after}")


class Outcome(Enum):
    """What ``complete`` made of a result."""

    ACCEPTED = "accepted"
    """First result for an open task of the current generation: use it."""
    DUPLICATE = "duplicate"
    """The task already has a result (a backup or re-issued copy lost the race)."""
    STALE = "stale"
    """The result belongs to another generation."""
    UNKNOWN = "unknown"
    """No such task in the current generation (bad candidate or episode index)."""
    UNLEASED = "unleased"
    """The result does not carry a token issued for this task: forged or misrouted."""


@dataclass
class DispatchStats:
    """Counters over the dispatcher's life (all generations)."""

    issued: int = 0
    """Leases granted, first copies and re-issues and backups together."""
    reissued: int = 0
    """Tasks put back in the queue after a lease timeout or a lost worker."""
    backups: int = 0
    """Backup copies handed out while the queue was empty."""
    expired: int = 0
    lost: int = 0
    """Leases ended because their worker's liveliness token went away."""
    completed: int = 0
    duplicates: int = 0
    stale: int = 0
    unknown: int = 0
    unleased: int = 0
    per_worker_completed: dict[str, int] = field(default_factory=dict)


class Dispatcher:
    """The task queue and leases of the current generation."""

    def __init__(self, cfg: DispatchConfig | None = None, new_token=None):
        """``new_token()``: the lease token source (default: 62 random bits from ``secrets``)."""
        self.cfg = cfg or DispatchConfig()
        self._new_token = new_token or (lambda: 1 + secrets.randbelow((1 << 62) - 1))
        self._tokens: dict[TaskKey, dict[int, str]] = {}  # key -> {token: worker}, this generation
        self._lease_tokens: dict[tuple[TaskKey, str], int] = {}
        self.stats = DispatchStats()
        self.generation: int | None = None
        self._tasks: set[TaskKey] = set()
        self._done: set[TaskKey] = set()
        self._pending: deque[TaskKey] = deque()
        self._queued: set[TaskKey] = set()
        self._leases: dict[TaskKey, dict[str, float]] = {}  # key -> {worker: issued_at}
        self._first_issue: dict[TaskKey, float] = {}  # outstanding keys, in first-issue order
        self._by_worker: dict[str, set[TaskKey]] = {}
        self._deadlines: list[tuple[float, TaskKey, str]] = []  # heap, lazily pruned
        self._cancel: dict[str, set[TaskKey]] = {}

    # -- generation ------------------------------------------------------------------------------
    def start_generation(self, generation: int, keys: Iterable[TaskKey],
                         done: Iterable[TaskKey] = ()) -> None:
        """Replace the task set with ``keys`` (in dispatch order); ``done`` are already known
        (partial results restored from a checkpoint) and are not handed out."""
        keys = list(keys)
        if any(k[0] != generation for k in keys):
            raise ValueError("every task key must belong to the generation started")
        self.generation = generation
        self._tasks = set(keys)
        self._done = set(done) & self._tasks
        self._pending = deque(k for k in keys if k not in self._done)
        self._queued = set(self._pending)
        self._leases.clear()
        self._tokens.clear()
        self._lease_tokens.clear()
        self._first_issue.clear()
        self._by_worker.clear()
        self._deadlines.clear()
        self._cancel.clear()

    @property
    def remaining(self) -> int:
        """Tasks of the current generation still without a result."""
        return len(self._tasks) - len(self._done)

    @property
    def done(self) -> bool:
        return self.generation is not None and self.remaining == 0

    @property
    def queued(self) -> int:
        return len(self._pending)

    @property
    def outstanding(self) -> int:
        """Open tasks currently leased to at least one worker."""
        return len(self._first_issue)

    def holders(self, key: TaskKey) -> set[str]:
        return set(self._leases.get(key, ()))

    # -- the protocol ----------------------------------------------------------------------------
    def request(self, worker: str, k: int, now: float, idle: bool = True) -> list[TaskKey]:
        """Lease up to ``k`` tasks to ``worker``: queued ones first, then (only if the worker
        is ``idle``) backup copies."""
        out: list[TaskKey] = []
        held = self._by_worker.setdefault(worker, set())
        skipped: list[TaskKey] = []
        while self._pending and len(out) < k:
            key = self._pending.popleft()
            self._queued.discard(key)
            if key in self._done:
                continue
            if key in held:  # already running here (re-queued while a copy lives on)
                skipped.append(key)
                continue
            self._lease(key, worker, now)
            out.append(key)
        for key in reversed(skipped):
            self._pending.appendleft(key)
            self._queued.add(key)
        if len(out) < k and not self._pending and idle and not out:
            for key, first in list(self._first_issue.items()):  # oldest first
                if len(out) >= k or now - first < self.cfg.backup_after:
                    break
                holders = self._leases[key]
                if worker in holders or len(holders) >= self.cfg.max_copies:
                    continue
                self._lease(key, worker, now)
                self.stats.backups += 1
                out.append(key)
        return out

    def token_of(self, key: TaskKey, worker: str) -> int:
        """The token of ``worker``'s current lease on ``key`` (it goes out with the task)."""
        return self._lease_tokens[(key, worker)]

    def complete(self, worker: str, key: TaskKey, token: int) -> Outcome:
        """Record a result for ``key`` carrying lease ``token``. ``worker`` is what the sender
        calls itself; the token says who was really handed the task."""
        if key[0] != self.generation:
            self.stats.stale += 1
            return Outcome.STALE
        if key not in self._tasks:
            self.stats.unknown += 1
            return Outcome.UNKNOWN
        holder = self._tokens.get(key, {}).get(token)
        if holder is None:
            self.stats.unleased += 1
            return Outcome.UNLEASED
        worker = holder
        if key in self._done:
            self.stats.duplicates += 1
            self._drop_lease(key, worker)
            return Outcome.DUPLICATE
        self._done.add(key)
        self.stats.completed += 1
        self.stats.per_worker_completed[worker] = self.stats.per_worker_completed.get(worker, 0) + 1
        for other in list(self._leases.get(key, ())):
            self._drop_lease(key, other)
            if other != worker:
                self._cancel.setdefault(other, set()).add(key)
        self._first_issue.pop(key, None)
        return Outcome.ACCEPTED

    def worker_lost(self, worker: str) -> int:
        """The worker's liveliness token went away: end its leases; returns tasks re-queued."""
        keys = sorted(self._by_worker.pop(worker, set()), key=self._issue_order)
        self._cancel.pop(worker, None)
        requeue = []
        for key in keys:
            self._drop_lease(key, worker)
            self.stats.lost += 1
            if not self._leases.get(key):
                requeue.append(key)
        self._requeue(requeue)
        return len(requeue)

    def release(self, worker: str, keys: Iterable[TaskKey]) -> int:
        """``worker`` never got these tasks (the reply could not be sent): end those leases."""
        requeue = []
        for key in keys:
            self._drop_lease(key, worker)
            if not self._leases.get(key) and key in self._tasks and key not in self._done:
                requeue.append(key)
        self._requeue(sorted(requeue, key=self._issue_order))
        return len(requeue)

    def expire(self, now: float) -> int:
        """End every lease older than ``lease_timeout``; returns tasks re-queued."""
        requeue = []
        while self._deadlines and self._deadlines[0][0] <= now:
            deadline, key, worker = heapq.heappop(self._deadlines)
            issued = self._leases.get(key, {}).get(worker)
            if issued is None or issued + self.cfg.lease_timeout != deadline:
                continue  # lease already ended (or renewed by a later copy)
            self._drop_lease(key, worker)
            self.stats.expired += 1
            if not self._leases.get(key) and key not in self._done:
                requeue.append(key)
        self._requeue(sorted(requeue, key=self._issue_order))
        return len(requeue)

    def next_deadline(self) -> float | None:
        """When the earliest live lease expires (None: no leases)."""
        while self._deadlines:
            deadline, key, worker = self._deadlines[0]
            issued = self._leases.get(key, {}).get(worker)
            if issued is not None and issued + self.cfg.lease_timeout == deadline:
                return deadline
            heapq.heappop(self._deadlines)
        return None

    def next_backup_time(self) -> float | None:
        """When the oldest outstanding task becomes old enough for a backup copy (None: none
        outstanding, or backups off)."""
        if self.cfg.max_copies < 2 or self._pending:
            return None
        for key, first in self._first_issue.items():
            if len(self._leases.get(key, ())) < self.cfg.max_copies:
                return first + self.cfg.backup_after
        return None

    def take_cancellations(self, worker: str) -> list[TaskKey]:
        """Tasks ``worker`` holds that were completed by another worker (cleared on read)."""
        return sorted(self._cancel.pop(worker, ()))

    def has_work_for(self, worker: str, now: float, idle: bool = True) -> bool:
        """Would ``request(worker, 1, now, idle)`` return a task?"""
        held = self._by_worker.get(worker, set())
        if any(k not in self._done and k not in held for k in self._pending):
            return True
        return idle and any(
            worker not in self._leases[k] and len(self._leases[k]) < self.cfg.max_copies
            and now - first >= self.cfg.backup_after
            for k, first in self._first_issue.items()
        )

    # -- internals -------------------------------------------------------------------------------
    def _lease(self, key: TaskKey, worker: str, now: float) -> None:
        self._leases.setdefault(key, {})[worker] = now
        token = self._new_token()
        self._tokens.setdefault(key, {})[token] = worker
        self._lease_tokens[(key, worker)] = token
        self._first_issue.setdefault(key, now)
        self._by_worker.setdefault(worker, set()).add(key)
        heapq.heappush(self._deadlines, (now + self.cfg.lease_timeout, key, worker))
        self.stats.issued += 1

    def _drop_lease(self, key: TaskKey, worker: str) -> None:
        holders = self._leases.get(key)
        if holders is not None:
            holders.pop(worker, None)
            if not holders:
                del self._leases[key]
        held = self._by_worker.get(worker)
        if held is not None:
            held.discard(key)

    def _issue_order(self, key: TaskKey) -> tuple[float, TaskKey]:
        return (self._first_issue.get(key, float("inf")), key)

    def _requeue(self, keys: list[TaskKey]) -> None:
        """Put tasks that nobody holds any more back at the front, oldest first."""
        for key in reversed(keys):
            self._first_issue.pop(key, None)
            if key not in self._queued and key not in self._done:
                self._pending.appendleft(key)
                self._queued.add(key)
                self.stats.reissued += 1
