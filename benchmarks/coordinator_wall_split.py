"""Where the coordinator's own accounting goes: wall-clock against the loop thread's CPU, per handler.

``overhead_s`` (each generation summary) is wall-clock time the loop spends handling events. On a
machine whose cores the workers fill, part of that is not work but waiting: for a core, for the
GIL after a Zenoh call that released it, or inside Zenoh's send path. This runs the same real
generations as ``coordinator_capacity.py`` (2 worker processes, popsize 64 x 2, <= 200 steps,
sep-CMA over 3,044 parameters) with the loop's handlers and the two Zenoh calls of a task reply
(``Query.reply``, ``Query.drop``) timed both ways, and prints per generation: wall ms, loop-thread
CPU ms and calls. The handlers nest (``_handle`` holds ``_on_task_request``, which holds
``_reply``; ``_close_generation`` holds ``_begin_generation``, which holds ``_serve_parked``), so
their rows do not add up. Variants, run in the order given (list them interleaved, as below, so
that the host's drift falls on all of them):

- ``base``: as shipped;
- ``nice``: the workers at ``nice 5`` (does the coordinator wait for a core?);
- ``switch``: ``sys.setswitchinterval(0.0005)`` in the coordinator (does it wait for the GIL?).

    .venv/bin/python benchmarks/coordinator_wall_split.py --variants base nice base nice

A diagnostic: it wraps private methods of ``Coordinator``, and the wrapping itself costs a few
microseconds a call. Generations 0 and 1 (start-up) are left out.
"""

from __future__ import annotations

import argparse
import collections
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import coordinator_capacity as cc  # noqa: E402

HANDLERS = ("_handle", "_on_task_request", "_reply", "_on_result_batch", "_close_generation",
            "_begin_generation", "_serve_parked")
SKIP = 2  # start-up generations left out


class _Clock:
    """Wall and thread-CPU seconds and calls per name (the caller decides what to time)."""

    def __init__(self):
        self.acc: dict[str, list[float]] = collections.defaultdict(lambda: [0.0, 0.0, 0])

    def timed(self, name: str, fn, *args, **kwargs):
        c0, w0 = time.thread_time(), time.perf_counter()
        try:
            return fn(*args, **kwargs)
        finally:
            a = self.acc[name]
            a[0] += time.perf_counter() - w0
            a[1] += time.thread_time() - c0
            a[2] += 1


class _TimedQuery:
    """A Zenoh query whose reply and drop are timed (the loop calls nothing else on it)."""

    def __init__(self, query, clock: _Clock):
        self._q, self._clock = query, clock

    def reply(self, *args, **kwargs):
        return self._clock.timed("Query.reply", self._q.reply, *args, **kwargs)

    def drop(self):
        return self._clock.timed("Query.drop", self._q.drop)


def _instrument(cls, clock: _Clock) -> None:
    def wrap(name: str) -> None:
        fn = getattr(cls, name)

        def timed(self, *args, **kwargs):
            if len(self.summaries) < SKIP:
                return fn(self, *args, **kwargs)
            if name == "_reply":
                args = (_TimedQuery(args[0], clock), *args[1:])
            return clock.timed(name, fn, self, *args, **kwargs)

        setattr(cls, name, timed)

    for name in HANDLERS:
        wrap(name)


def run_variant(variant: str, bundle: Path, generations: int) -> None:
    """One real run in a child process (so that each variant instruments a fresh class)."""
    subprocess.run([sys.executable, __file__, "--child", variant, "--bundle", str(bundle),
                    "--generations", str(generations)], check=True)


def child(variant: str, bundle: Path, generations: int) -> None:
    from dualm.coordinator.service import Coordinator

    if variant == "nice":
        cc.CLI = ["nice", "-n", "5", *cc.CLI]
    elif variant == "switch":
        sys.setswitchinterval(0.0005)
    elif variant != "base":
        raise SystemExit(f"unknown variant {variant!r}: base, nice or switch")
    clock = _Clock()
    _instrument(Coordinator, clock)
    with tempfile.TemporaryDirectory() as tmp:
        summaries = cc.real_generation(bundle, Path(tmp), 64, 2, generations, 200, 2)
    kept = summaries[SKIP:]
    n = len(kept)
    cycle = sum(s.seconds for s in kept)
    busy = sum(s.overhead_s for s in kept)
    print(f"== {variant}: {n} generations of {cycle / n:.2f} s; own accounting {busy / n * 1e3:.1f} "
          f"ms per generation = {100 * busy / cycle:.2f}% of the cycle", flush=True)
    for name in (*HANDLERS, "Query.reply", "Query.drop"):
        wall, cpu, calls = clock.acc.get(name, (0.0, 0.0, 0))
        print(f"  {name:18s} wall {wall / n * 1e3:6.2f} ms  cpu {cpu / n * 1e3:6.2f} ms  "
              f"calls {calls / n:5.1f}  per generation", flush=True)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--variants", nargs="+", default=["base", "nice", "switch", "base"])
    ap.add_argument("--generations", type=int, default=12)
    ap.add_argument("--bundle", default=None, help="model bundle (default: untrained fast)")
    ap.add_argument("--child", default=None, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.child:
        child(args.child, Path(args.bundle), args.generations)
        return 0
    with tempfile.TemporaryDirectory() as tmp:
        bundle = Path(args.bundle) if args.bundle else Path(tmp) / "untrained-fast.pt"
        if not args.bundle:
            from dualm.common.bundle import build_untrained_bundle
            from dualm.common.config import load_preset

            build_untrained_bundle(load_preset("fast"), seed=0).save(bundle)
        for variant in args.variants:
            run_variant(variant, bundle, args.generations)
    return 0


if __name__ == "__main__":
    sys.exit(main())
