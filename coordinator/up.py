"""`dualm up`: the whole service on one machine -- coordinator, N workers, live monitor view.

The coordinator listens on ``tcp/127.0.0.1:<free port>`` (loopback only, multicast scouting off);
the workers and the in-process monitor connect to it as clients. Children run in their own
process group, so a Ctrl-C on the terminal reaches this launcher only, which then shuts down in
order: SIGTERM to the coordinator (it finishes its write and leaves a final checkpoint), then to
the workers; a child that has not exited after ``grace_s`` gets SIGKILL. Only the PIDs started
here are ever signalled.

Without ``--bundle`` an untrained bundle of the preset is built once (``<runs-dir>/bundles/``):
the service runs end to end, but the walkers learn nothing useful from random networks.
"""

from __future__ import annotations

import argparse
import os
import signal
import subprocess
import sys
import threading
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

from dualm.common.errors import InvalidInput, MissingFile
from dualm.common.zenoh_config import ZenohConfig, free_port, loopback_endpoint


@dataclass(frozen=True)
class UpConfig:
    """A one-machine deployment."""

    workers: int = 2
    """Worker processes (one per core is the sweet spot)."""
    bundle: str | None = None
    """Model bundle; None builds (once) an untrained bundle of ``preset``."""
    run: str = "local"
    """Run name."""
    runs_dir: str = "runs"
    """Directory of run directories (checkpoints, generations.jsonl)."""
    preset: str | None = None
    """Preset for the untrained bundle and the evolution defaults (default ``fast``)."""
    config: str | None = None
    """A TOML config file in place of ``preset`` (wins over it, as ``--config`` does)."""
    slots: int | None = None
    """Slots per worker (None: the count that measured fastest here, ``worker/calibrate.py``)."""
    coordinator_args: tuple[str, ...] = ()
    """Further ``dualm coordinator`` arguments (popsize, generations, --resume, ...)."""
    port: int | None = None
    """Loopback port (default: a free one)."""
    grace_s: float = 30.0
    """Seconds a child may take to exit after SIGTERM before it is killed."""
    monitor: bool = True
    """Stream the monitor view to stdout."""
    cache_dir: str | None = None
    """Workers' bundle cache (default theirs)."""
    extra_env: dict[str, str] = field(default_factory=dict)
    """Environment variables added for the children (e.g. ``OMP_NUM_THREADS``)."""

    def __post_init__(self) -> None:
        if self.workers < 0:
            raise InvalidInput(f"--workers must be >= 0, got {self.workers}")


def _bundle_path(cfg: UpConfig) -> str:
    if cfg.bundle is not None:
        if not Path(cfg.bundle).is_file():
            raise MissingFile(f"bundle not found: {cfg.bundle}")
        return cfg.bundle
    from dualm.common.bundle import build_untrained_bundle
    from dualm.common.config import resolve

    preset = resolve(cfg.preset, cfg.config)
    path = Path(cfg.runs_dir) / "bundles" / f"untrained-{preset.name}.pt"
    if not path.is_file():
        print(f"dualm up: no --bundle given; building an untrained {preset.name} bundle at {path}",
              file=sys.stderr)
        build_untrained_bundle(preset, seed=0).save(path)
    return str(path)


def main(cfg: UpConfig, stop: threading.Event | None = None) -> int:
    """Start everything, stream the monitor, shut down cleanly; the coordinator's exit code."""
    resume = "--resume" in cfg.coordinator_args
    if resume and cfg.bundle is None:  # the run knows its bundle (run.json)
        bundle = _recorded_bundle(Path(cfg.runs_dir) / cfg.run)
        given = []
    else:
        bundle = _bundle_path(cfg)
        given = ["--bundle", bundle]
    slots = cfg.slots or _measured_slots(bundle, _run_policy(cfg, given), cfg.cache_dir) \
        if cfg.workers else 1
    endpoint = loopback_endpoint(cfg.port or free_port())
    cli = [sys.executable, "-m", "dualm.common.cli"]
    env = {**os.environ, **cfg.extra_env}
    # The monitor view is the terminal's display; the children only log warnings and errors.
    quiet = ["--log-level", "WARNING"] if cfg.monitor else []
    coord_cmd = [*cli, "coordinator", *given, "--run", cfg.run, "--runs-dir",
                 cfg.runs_dir, "--listen", endpoint, *quiet, *cfg.coordinator_args]
    coord_cmd += _preset_args(cfg)
    worker_cmd = [*cli, *worker_command(endpoint, cfg.run, slots, cfg.cache_dir, quiet)]
    started: list[subprocess.Popen] = []
    finished = threading.Event()
    reason: list[str] = []

    def on_signal(signum, frame):
        reason.append(signal.Signals(signum).name)
        finished.set()

    old = {}
    if threading.current_thread() is threading.main_thread():
        for s in (signal.SIGINT, signal.SIGTERM):
            old[s] = signal.getsignal(s)
            signal.signal(s, on_signal)
    if stop is not None:
        threading.Thread(target=_set_after, args=(stop.wait, finished), daemon=True).start()
    monitor_stop = threading.Event()
    monitor_thread = None
    try:
        coord = subprocess.Popen(coord_cmd, env=env, start_new_session=True)
        started.append(coord)
        for _ in range(cfg.workers):
            started.append(subprocess.Popen(worker_cmd, env=env, start_new_session=True))
        threading.Thread(target=_set_after, args=(coord.wait, finished), daemon=True).start()
        print(f"dualm up: run {cfg.run} on {endpoint}: coordinator pid {coord.pid}, workers "
              f"{[p.pid for p in started[1:]]}", file=sys.stderr, flush=True)
        if cfg.monitor:
            from dualm.coordinator.monitor import MonitorConfig
            from dualm.coordinator.monitor import main as monitor_main

            mcfg = MonitorConfig(zenoh=ZenohConfig(mode="client", connect=(endpoint,)),
                                 run=cfg.run, follow=True)
            monitor_thread = threading.Thread(
                target=monitor_main, kwargs={"cfg": mcfg, "stop": monitor_stop}, daemon=True)
            monitor_thread.start()
        finished.wait()
    finally:
        _shutdown(started, cfg.grace_s)
        monitor_stop.set()
        if monitor_thread is not None:
            # Its Zenoh session must be closed before the interpreter exits (a session torn down
            # during finalisation aborts the process): wait for it, generously on a busy machine.
            monitor_thread.join(timeout=60)
        for s, h in old.items():
            signal.signal(s, h)
    rc = started[0].returncode if started else 1
    if reason:
        print(f"dualm up: stopped by {reason[0]}; final checkpoint in {cfg.runs_dir}/{cfg.run}",
              file=sys.stderr)
    return 0 if reason and rc in (0, None) else int(rc or 0)


def worker_command(endpoint: str, run: str, slots: int, cache_dir: str | None = None,
                   extra: Sequence[str] = ()) -> list[str]:
    """The ``dualm worker`` arguments of one of this machine's workers. Not ``--once``: a worker
    that lost the coordinator for longer than Zenoh's transport lease (a suspended machine) must
    wait for it and rejoin, not exit; ``main`` stops the workers when the coordinator ends."""
    cmd = ["worker", "--connect", endpoint, "--run", run, "--slots", str(slots), *extra]
    return [*cmd, "--cache-dir", cache_dir] if cache_dir else cmd


def _set_after(wait, event: threading.Event) -> None:
    """Block on ``wait()`` (a stop event, a child process), then set ``event``."""
    wait()
    event.set()


def _recorded_bundle(run_dir: Path) -> str:
    from dualm.coordinator.command import recorded_settings

    recorded = recorded_settings(run_dir)
    if recorded is None:
        from dualm.common.errors import MissingFile

        raise MissingFile(f"--resume: {run_dir} has no run.json (nothing to resume)")
    return recorded["bundle"]


def _run_policy(cfg: UpConfig, given: list[str]):
    """The policy the coordinator will evolve: its own flags read as it reads them (preset,
    overrides, or a resumed run's run.json), so the calibration measures that workload."""
    from dualm.coordinator import command

    parser = argparse.ArgumentParser(add_help=False)
    command.add_arguments(parser)
    args = parser.parse_args([*given, "--run", cfg.run, "--runs-dir", cfg.runs_dir,
                              *_preset_args(cfg), *cfg.coordinator_args])
    return command.config_from_args(args).policy


def _preset_args(cfg: UpConfig) -> list[str]:
    """Where the coordinator takes its defaults from: the config file, else the named preset."""
    if cfg.config:
        return ["--config", cfg.config]
    return ["--preset", cfg.preset] if cfg.preset else []


def _measured_slots(bundle_path: str, policy, cache_dir: str | None = None) -> int:
    """The calibration's choice, measured once per bundle, CPU class and policy and kept in the
    workers' cache (the same file a ``--slots auto`` worker reads), so a restart or a resume
    does not spend half a minute measuring again."""
    from dualm.common.bundle import load_bundle
    from dualm.common.numerics import numerics_class
    from dualm.worker.calibrate import cached_fastest_slots, slots_cache
    from dualm.worker.service import DEFAULT_CACHE

    bundle = load_bundle(bundle_path)
    cache = slots_cache(cache_dir or DEFAULT_CACHE, bundle.sha256)
    best, rates = cached_fastest_slots(bundle, cache, numerics_class(bundle.preset.vae.runtime),
                                       policy)
    if rates is None:
        print(f"dualm up: {best} slots per worker (measured before on this CPU class, kept in "
              f"{cache}; delete it to measure again)", file=sys.stderr, flush=True)
    else:
        shown = ", ".join(f"{s}: {r:.0f}" for s, r in rates.items())
        print(f"dualm up: {best} slots per worker (env-steps/s measured here by slot count: "
              f"{shown})", file=sys.stderr, flush=True)
    return best


def _shutdown(procs: list[subprocess.Popen], grace_s: float) -> None:
    """SIGTERM the coordinator first (final checkpoint), then the workers; SIGKILL stragglers."""
    if not procs:
        return
    coord, workers = procs[0], procs[1:]
    for group in ([coord], workers):
        for p in group:
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
        for p in group:
            try:
                p.wait(timeout=grace_s)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--workers", type=int, default=2, help="worker processes")
    parser.add_argument("--bundle", default=None, help="model bundle (default: an untrained one)")
    parser.add_argument("--run", default="local")
    parser.add_argument("--runs-dir", default="runs")
    parser.add_argument("--preset", default=None)
    parser.add_argument("--config", default=None,
                        help="TOML config file for the evolution defaults (wins over --preset)")
    parser.add_argument("--slots", type=int, default=None,
                        help="slots per worker (default: the count that measures fastest here)")
    parser.add_argument("--port", type=int, default=None, help="loopback port (default: free)")
    parser.add_argument("--no-monitor", action="store_true")
    parser.add_argument("--cache-dir", default=None)
    from dualm.common.options import add_flags
    from dualm.coordinator.command import RUN_FLAGS

    add_flags(parser, RUN_FLAGS)  # the coordinator's own flags, forwarded as given
    parser.add_argument("--resume", action="store_true", help="continue the run's last checkpoint")


def run(args: argparse.Namespace) -> int:
    from dualm.common.options import to_argv
    from dualm.coordinator.command import RUN_FLAGS

    extra = to_argv(args, RUN_FLAGS)
    if args.resume:
        extra.append("--resume")
    cfg = UpConfig(workers=args.workers, bundle=args.bundle, run=args.run, runs_dir=args.runs_dir,
                   preset=args.preset, config=args.config, slots=args.slots, coordinator_args=tuple(extra),
                   port=args.port, monitor=not args.no_monitor, cache_dir=args.cache_dir)
    return main(cfg)
