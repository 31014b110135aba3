"""The events Zenoh's handler threads hand to a role's one state thread (through a queue).

Handlers only decode, validate and put one of these on the role's inbox; the thread that owns
the state matches on them. Small frozen records, so a handler and its reader agree on the fields
by name, not by position in a tuple.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from dualm.common.wire import GenerationSummary, ResultBatch, TaskBatch, TaskRequest


@dataclass(frozen=True)
class Stop:
    """Leave the loop (a signal, a test, the launcher)."""

    reason: str = "stop"


@dataclass(frozen=True)
class TaskQuery:
    """A worker asks for tasks (coordinator); ``query`` must be answered or dropped."""

    request: TaskRequest
    query: Any


@dataclass(frozen=True)
class Results:
    """A worker's finished episodes (coordinator)."""

    batch: ResultBatch


@dataclass(frozen=True)
class WorkerLiveliness:
    """A worker's token appeared (``alive``) or went away (coordinator)."""

    worker: str
    alive: bool


@dataclass(frozen=True)
class CoordinatorLiveliness:
    """A run's coordinator token appeared or went away (worker, monitor)."""

    run: str
    alive: bool


@dataclass(frozen=True)
class TaskReply:
    """A task batch answering query number ``query`` of the run loop ``loop`` (worker)."""

    loop: Any
    batch: TaskBatch
    query: int


@dataclass(frozen=True)
class QueryDone:
    """Task query number ``query`` of ``loop`` got all its replies, or timed out (worker)."""

    loop: Any
    query: int


@dataclass(frozen=True)
class Summary:
    """One generation summary from the stream (monitor)."""

    summary: GenerationSummary


Event = Stop | TaskQuery | Results | WorkerLiveliness | CoordinatorLiveliness | TaskReply | QueryDone | Summary
