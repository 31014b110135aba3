"""`dualm router`: a Zenoh router session for multi-host runs.

Everyone (coordinator, workers, monitors) connects to it as a client; it forwards queries, puts
and liveliness between them. Multicast scouting stays off: the router listens only on the
endpoints given (default tcp/127.0.0.1:7447). A stock ``zenohd`` with ``deploy/router.json5``
does the same job.
"""

from __future__ import annotations

import argparse
import queue
import signal
import sys
import threading
from dataclasses import dataclass, field

from dualm.common.zenoh_config import DEFAULT_ENDPOINT, ZenohConfig, open_session


@dataclass(frozen=True)
class RouterConfig:
    """Where the router listens."""

    zenoh: ZenohConfig = field(
        default_factory=lambda: ZenohConfig(mode="router", listen=(DEFAULT_ENDPOINT,)))
    """Router session (mode router, explicit listen endpoints)."""


def main(cfg: RouterConfig, stop: threading.Event | None = None) -> int:
    """Serve until SIGINT/SIGTERM (or ``stop`` is set)."""
    done: queue.SimpleQueue[str] = queue.SimpleQueue()
    old = {}
    if threading.current_thread() is threading.main_thread():
        for s in (signal.SIGINT, signal.SIGTERM):
            old[s] = signal.getsignal(s)
            signal.signal(s, lambda signum, frame: done.put(signal.Signals(signum).name))
    if stop is not None:
        threading.Thread(target=_put_after, args=(stop, done), daemon=True).start()
    session = open_session(cfg.zenoh)
    try:
        where = ", ".join(cfg.zenoh.listen) or f"the endpoints of {cfg.zenoh.config_file}"
        print(f"zenoh router {session.zid()} listening on {where}", file=sys.stderr, flush=True)
        done.get()
    finally:
        session.close()
        for s, h in old.items():
            signal.signal(s, h)
    return 0


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--listen", action="append", metavar="ENDPOINT",
                        help=f"endpoint to listen on (repeatable; default {DEFAULT_ENDPOINT})")
    parser.add_argument("--connect", action="append", metavar="ENDPOINT",
                        help="other routers to connect to (repeatable)")
    parser.add_argument("--zenoh-config", metavar="FILE", help="zenoh JSON5 config (deploy/router.json5)")


def run(args: argparse.Namespace) -> int:
    cfg = RouterConfig(zenoh=ZenohConfig(
        mode="router",
        listen=tuple(args.listen or (() if args.zenoh_config else (DEFAULT_ENDPOINT,))),
        connect=tuple(args.connect or ()), config_file=args.zenoh_config))
    return main(cfg)


def _put_after(stop: threading.Event, done) -> None:
    stop.wait()
    done.put("stop")
