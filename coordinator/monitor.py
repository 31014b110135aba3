"""`dualm monitor`: a live terminal view of a run's generation stream.

Subscribes to ``dualm/<run>/stream`` (or every run's, ``dualm/*/stream``) and prints one row per
generation summary: returns (best/mean/median/std of the candidates' mean returns), sigma,
evaluations/s and env-steps/s, live workers, best so far, ETA, the held-out score where the
generation ran one, and the signal-to-noise of the generation's ranking (``rank-snr``,
``coordinator/selection.py``: near 0, selection is a coin toss and more generations move the
mean at random), and the population's mean |action| (``|a|``: near 1 the walkers are bang-bang,
full torque on every joint at every step). It also follows the
coordinators' liveliness, so it says when a coordinator goes away. It exits after the final
generation of the run it follows (``--follow`` keeps waiting for further runs).
"""

from __future__ import annotations

import argparse
import math
import queue
import sys
import threading
import time
from dataclasses import dataclass, field
from typing import TextIO

import zenoh

from dualm.common.cli import on_stop_signals
from dualm.common.events import CoordinatorLiveliness, Event, Stop, Summary
from dualm.common.wire import (
    ALL_COORDINATORS,
    PREFIX,
    GenerationSummary,
    Keys,
    RejectCounter,
    WireError,
    check_run_name,
    decode,
    run_of_key,
)
from dualm.common.zenoh_config import ZenohConfig, for_endpoints, open_session

HEADER = (f"{'run':<12} {'gen':>5} {'best':>8} {'mean':>8} {'median':>8} {'std':>7} "
          f"{'sigma':>8} {'eval/s':>8} {'steps/s':>9} {'wrk':>4} {'best-so-far':>12} {'eta':>8}"
          f" {'episodes':>9} {'held-out':>8} {'rank-snr':>8} {'|a|':>5}")


@dataclass(frozen=True)
class MonitorConfig:
    """What to watch and where."""

    zenoh: ZenohConfig = field(default_factory=for_endpoints)
    """Session (a client of tcp/127.0.0.1:7447 by default)."""
    run: str | None = None
    """Only this run (default: every run on the network)."""
    follow: bool = False
    """Keep watching after a run's final generation (default: exit then)."""
    max_generations: int | None = None
    """Exit after this many summaries (tests, scripts)."""


def _stop_after(stop: threading.Event, inbox: queue.SimpleQueue) -> None:
    stop.wait()
    inbox.put(Stop())


def _f(x: float | None, width: int, prec: int = 2) -> str:
    return f"{'-':>{width}}" if x is None or not math.isfinite(x) else f"{x:>{width}.{prec}f}"


def _eta(s: float) -> str:
    if s is None or not math.isfinite(s):
        return f"{'-':>8}"
    s = int(s)
    return f"{s // 3600:d}:{s // 60 % 60:02d}:{s % 60:02d}".rjust(8)


GONE_GRACE_S = 2.0
"""How long the monitor still listens for summaries after the followed coordinator left."""


def format_row(s: GenerationSummary) -> str:
    return (f"{s.run[:12]:<12} {s.generation:>5d} {_f(s.best, 8)} {_f(s.mean, 8)} "
            f"{_f(s.median, 8)} {_f(s.std, 7)} {_f(s.sigma, 8, 4)} {_f(s.evaluations_per_s, 8, 1)} "
            f"{_f(s.env_steps_per_s, 9, 0)} {s.live_workers:>4d} "
            f"{_f(s.best_so_far, 8)}@{s.best_generation:<3d} {_eta(s.eta_s)} {s.total_episodes:>9d} "
            f"{_f(s.held_out_mean if s.held_out_episodes else None, 8)} {_f(s.ranking_snr, 8)} "
            f"{_f(s.abs_action, 5)}"
            + (f"  [{s.stop_reason}]" if s.final else ""))


def main(cfg: MonitorConfig, out: TextIO = sys.stdout, stop: threading.Event | None = None,
         session: zenoh.Session | None = None) -> int:
    """Print the stream until the followed run ends (or ``stop`` is set, or SIGINT)."""
    inbox: queue.SimpleQueue[Event] = queue.SimpleQueue()
    rejects = RejectCounter("monitor")
    stream_key = Keys(cfg.run).stream if cfg.run else f"{PREFIX}/*/stream"
    coord_key = Keys(cfg.run).coordinator if cfg.run else ALL_COORDINATORS

    def on_summary(sample: zenoh.Sample) -> None:
        try:
            inbox.put(Summary(decode(sample.payload.to_bytes(), "generation_summary", cfg.run)))
        except WireError as exc:
            rejects.note(exc.reason, exc.detail)

    def on_coordinator(sample: zenoh.Sample) -> None:
        try:
            inbox.put(CoordinatorLiveliness(run_of_key(str(sample.key_expr)),
                                            sample.kind == zenoh.SampleKind.PUT))
        except ValueError:
            rejects.note("malformed", str(sample.key_expr))

    own = session is None
    session = session or open_session(cfg.zenoh)
    restore = on_stop_signals(lambda _name: inbox.put(Stop()))
    if stop is not None:
        threading.Thread(target=_stop_after, args=(stop, inbox), daemon=True).start()
    sub = session.declare_subscriber(stream_key, on_summary)
    live = session.liveliness().declare_subscriber(coord_key, on_coordinator, history=True)
    print(f"watching {stream_key} (Ctrl-C to quit)", file=out, flush=True)
    print(HEADER, file=out, flush=True)
    seen = 0
    deadline = None  # set when the followed coordinator is gone
    try:
        while True:
            try:
                ev = inbox.get(timeout=None if deadline is None else max(deadline - time.monotonic(), 0))
            except queue.Empty:
                break
            if isinstance(ev, Stop):
                break
            if isinstance(ev, CoordinatorLiveliness):
                state = "up" if ev.alive else "gone"
                print(f"-- coordinator of run {ev.run} {state}", file=out, flush=True)
                if not ev.alive and cfg.run and not cfg.follow:
                    # The token's DELETE can overtake the last summary (another path through a
                    # router): wait a moment for it before leaving.
                    deadline = time.monotonic() + GONE_GRACE_S
                continue
            if not isinstance(ev, Summary):
                continue
            s = ev.summary
            print(format_row(s), file=out, flush=True)
            seen += 1
            if cfg.max_generations is not None and seen >= cfg.max_generations:
                break
            if s.final and not cfg.follow and (cfg.run is None or s.run == cfg.run):
                break
    finally:
        sub.undeclare()
        live.undeclare()
        restore()
        if own:
            session.close()
    return 0


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from dualm.common.zenoh_config import add_zenoh_arguments

    add_zenoh_arguments(parser)
    parser.add_argument("--run", default=None, help="watch only this run")
    parser.add_argument("--follow", action="store_true", help="keep watching after the run ends")
    parser.add_argument("--max-generations", type=int, default=None, help="exit after N rows")


def run(args: argparse.Namespace) -> int:
    if args.run:
        check_run_name(args.run)
    cfg = MonitorConfig(zenoh=for_endpoints(args.listen, args.connect, args.zenoh_config),
                        run=args.run, follow=args.follow, max_generations=args.max_generations)
    return main(cfg)
