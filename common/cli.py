"""The `dualm` command line: one console script, one subcommand per step of Algorithm 1.

Each subcommand lives in its own module exposing ``add_arguments(parser)`` and ``run(args) -> int``;
the module is imported only when its command runs, so ``dualm --help`` stays fast.
Errors a user can fix (``common/errors.UserError``: bad config, missing file, corrupt bundle) end
with one line, exit code 2; any other exception is a bug and keeps its traceback.
"""

from __future__ import annotations

import argparse
import importlib
import signal
import sys
import threading
from collections.abc import Callable

from dualm.common.errors import UserError

# name -> (module, one-line help). Order is the order of Algorithm 1.
COMMANDS: dict[str, tuple[str, str]] = {
    "env-demo": ("dualm.common.env_demo", "run a few random episodes, print returns, save a PNG strip"),
    "collect": ("dualm.pretrain.collect", "collect random-policy episode shards (Alg. 1 step 1)"),
    "train-vae": ("dualm.pretrain.train_vae", "train the VAE on the collected frames (Alg. 1 step 2)"),
    "train-models": ("dualm.pretrain.train_models", "train the state and observation LSTMs (Alg. 1 step 3)"),
    "figures": ("dualm.pretrain.figures", "draw the paper's Figs. 3-6 from a model bundle"),
    "probe": ("dualm.pretrain.probe", "linear probes: can z and h_om see the obstacle ahead?"),
    "collect-policy": ("dualm.pretrain.policy_data", "collect episodes of an evolved policy, to retrain the models on (World Models' iteration)"),
    "pipeline": ("dualm.pretrain.pipeline", "collect, train-vae, train-models, figures in one go"),
    "coordinator": ("dualm.coordinator.command", "run CMA-ES over Zenoh: hand out episodes, collect returns (Alg. 1 step 4)"),
    "worker": ("dualm.worker.service", "evaluate episodes for whatever run a coordinator offers"),
    "evaluate": ("dualm.worker.evaluate", "score a run's policies on held-out terrains (full episodes)"),
    "monitor": ("dualm.coordinator.monitor", "live terminal view of a run's generation stream"),
    "plot": ("dualm.coordinator.plot", "draw a run's evolution curves to a PNG"),
    "up": ("dualm.coordinator.up", "coordinator + N workers + monitor on this machine, over loopback"),
    "experiment": ("dualm.experiments.table1", "rerun the paper's Table I: DualM-Control, S and O, PPO, TD3"),
    "router": ("dualm.coordinator.router", "a Zenoh router for multi-host runs"),
}


def _parser(selected: str | None) -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="dualm", description="DualM-Control: dual models + CMA-ES, as a distributed service."
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    for name, (module, help_text) in COMMANDS.items():
        p = sub.add_parser(name, help=help_text, description=help_text)
        if name == selected:
            importlib.import_module(module).add_arguments(p)
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    selected = next((a for a in argv if not a.startswith("-")), None)
    args = _parser(selected if selected in COMMANDS else None).parse_args(argv)
    module = importlib.import_module(COMMANDS[args.command][0])
    try:
        return int(module.run(args) or 0)
    except UserError as exc:  # bad input (common/errors.py); anything else is a bug: traceback
        print(f"dualm {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"dualm {args.command}: interrupted", file=sys.stderr)
        return 130


def add_config_arguments(parser: argparse.ArgumentParser) -> None:
    """The ``--preset`` / ``--config`` pair every entry point takes."""
    parser.add_argument("--preset", default=None, help="embedded preset: fast (default) or paper")
    parser.add_argument("--config", default=None, help="TOML config file (wins over --preset)")


def on_stop_signals(callback: Callable[[str], None]) -> Callable[[], None]:
    """Route SIGINT/SIGTERM to ``callback(signal name)``; returns a function restoring the old
    handlers. Services stop through their own loop (finishing any write) instead of dying."""
    if threading.current_thread() is not threading.main_thread():
        return lambda: None
    old = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    for s in old:
        signal.signal(s, lambda signum, frame: callback(signal.Signals(signum).name.lower()))

    def restore() -> None:
        for s, h in old.items():
            signal.signal(s, h)

    return restore


def entry() -> None:
    """The console script: ``main``, then leave without interpreter finalisation.

    Zenoh runs native threads that call back into Python; when one fires while the interpreter
    is finalising, the process aborts ("FATAL: exception not rethrown", seen on a loaded machine
    at the end of `dualm up`). Every file the commands write is complete (fsynced) before ``main``
    returns, so the output streams and the logs are flushed and the process exits at once.
    """
    import logging
    import os

    rc = main()
    logging.shutdown()
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(rc)


if __name__ == "__main__":
    entry()
