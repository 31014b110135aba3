"""`dualm coordinator`: its flags, read into a :class:`CoordinatorConfig`, and ``--resume``.

The run's settings are declared once, as fields of ``EvolutionConfig`` / ``PolicyConfig`` /
``CoordinatorConfig`` (type, default, docstring); :data:`RUN_FLAGS` derives the flags from them,
``dualm up`` declares the same table and forwards what was given (``common/options.py``). A flag
left out keeps the preset's value; ``0`` means "off" for the episode limits, as in the preset.
"""

from __future__ import annotations

import argparse
import logging
from dataclasses import asdict, replace
from pathlib import Path
from typing import Any

from dualm.common.config import (
    EvolutionConfig,
    PolicyConfig,
    resolve,
    with_current_evolution,
)
from dualm.common.errors import InvalidInput
from dualm.common.options import POLICY_FLAGS, add_flags, flags_of, given
from dualm.common.run_dir import RunDir
from dualm.common.wire import check_run_name
from dualm.common.zenoh_config import add_zenoh_arguments, for_endpoints
from dualm.coordinator.dispatch import DispatchConfig
from dualm.coordinator.selection import late_signal
from dualm.coordinator.service import CoordinatorConfig, main

EVOLUTION_FIELDS = ("popsize", "sigma0", "episodes", "generations", "seed", "cma",
                    "rank_mu_rate", "mirrored",
                    "max_episode_steps", "early_stop_steps", "stall_progress", "init_scale", "block_sigma",
                    "obstacle_starts", "flat_starts", "flat_starts_until", "pit_starts",
                    "obstacle_scale", "obstacle_scale_until",
                    "train_fall_penalty", "train_stall_penalty", "train_step_cost",
                    "train_torque_cost", "train_weight_cost", "mean_norm_bound",
                    "held_out_every", "held_out_episodes")
RUN_FLAGS = (
    *flags_of(EvolutionConfig, "evolution", EVOLUTION_FIELDS,
              choices={"cma": ("full", "sep"), "init_scale": ("uniform", "fan_in")}),
    *POLICY_FLAGS,
    *flags_of(CoordinatorConfig, "run", ("target_return", "time_budget", "x0")),
)
"""Every setting of a run that a flag can set (shared with ``dualm up``)."""

MAY_CHANGE_ON_RESUME = {"generations"}
"""Evolution fields a ``--resume`` may change (with the run-level stop rules); the rest is the
run's identity."""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from dualm.common.cli import add_config_arguments

    parser.add_argument("--bundle", default=None,
                        help="model bundle file (a --resume reads it from the run's run.json)")
    parser.add_argument("--run", default=None, help="run name (default: the --resume directory's name)")
    parser.add_argument("--runs-dir", default="runs", help="directory of run directories")
    add_config_arguments(parser)
    add_flags(parser, RUN_FLAGS)
    parser.add_argument("--lease-timeout", type=float, default=DispatchConfig.lease_timeout,
                        help="seconds before a held task is handed out again")
    parser.add_argument("--max-copies", type=int, default=DispatchConfig.max_copies,
                        help="most workers running one task at once (1 = no backup tasks)")
    parser.add_argument("--backup-after", type=float, default=DispatchConfig.backup_after,
                        help="seconds a task must be out before an idle worker gets a backup copy")
    parser.add_argument("--resume", nargs="?", const=True, default=False, metavar="RUN_DIR",
                        help="continue from the latest checkpoint (of RUN_DIR, or of --runs-dir/--run)")
    parser.add_argument("--log-level", default="INFO")
    add_zenoh_arguments(parser)


def config_from_args(args: argparse.Namespace) -> CoordinatorConfig:
    run, runs_dir = args.run, args.runs_dir
    if isinstance(args.resume, str):
        rd = Path(args.resume)
        if run is not None and run != rd.name:
            raise InvalidInput(f"--run {run!r} does not match --resume {args.resume}")
        run, runs_dir = rd.name, str(rd.parent)
    if run is None:
        raise InvalidInput("--run NAME is required (or --resume RUN_DIR)")
    check_run_name(run)
    over = given(args, RUN_FLAGS)
    recorded = recorded_settings(Path(runs_dir) / run) if args.resume else None
    if recorded is not None:
        evolution, policy, bundle = _resumed_settings(args, over, recorded)
    else:
        if not args.bundle:
            raise InvalidInput("--bundle FILE is required (a resumed run reads it from its run.json)")
        preset = _preset(args)
        evolution = replace(preset.evolution, **over.get("evolution", {}))
        policy = replace(preset.policy, **over.get("policy", {}))
        bundle = args.bundle
    return CoordinatorConfig(
        bundle=bundle, run=run, runs_dir=runs_dir, evolution=evolution, policy=policy,
        **over.get("run", {}),
        # One convention on the way in (0 = off, as in the preset); None inside the service.
        max_episode_steps=evolution.max_episode_steps or None,
        early_stop_steps=evolution.early_stop_steps or None,
        resume=bool(args.resume),
        zenoh=for_endpoints(args.listen, args.connect, args.zenoh_config, server=True),
        dispatch=DispatchConfig(lease_timeout=args.lease_timeout, max_copies=args.max_copies,
                                backup_after=args.backup_after),
    )


def _preset(args: argparse.Namespace):
    """--preset/--config, else the bundle's own preset with today's ``[evolution]`` defaults
    (``with_current_evolution``; table1 and the learning study read them alike)."""
    if args.preset or args.config:
        return resolve(args.preset, args.config)
    from dualm.common.bundle import load_bundle

    if not Path(args.bundle).is_file():
        return resolve()
    return with_current_evolution(load_bundle(args.bundle).preset)


def recorded_settings(run_dir: Path) -> dict | None:
    """The effective settings a run recorded in its run.json (None if it has none)."""
    recorded = RunDir(run_dir).settings()
    if recorded is None:
        return None
    try:
        EvolutionConfig(**recorded["evolution"]), PolicyConfig(**recorded["policy"])
    except (KeyError, TypeError) as exc:
        raise InvalidInput(f"{run_dir / 'run.json'} is not a readable run description ({exc}); "
                           "resume with the run's flags spelled out, or start a new --run") from None
    return recorded


def _resumed_settings(args: argparse.Namespace, over: dict[str, dict[str, Any]],
                      recorded: dict) -> tuple[EvolutionConfig, PolicyConfig, str]:
    """``--resume``: the run's own recorded settings; flags given again must agree with them
    (every difference is named), except ``generations`` and the stop rules, which may change."""
    # Runs recorded before the episode limits were evolution flags kept them at the top level.
    evolution = replace(EvolutionConfig(**recorded["evolution"]),
                        max_episode_steps=recorded.get("max_episode_steps") or 0,
                        early_stop_steps=recorded.get("early_stop_steps") or 0)
    policy = PolicyConfig(**recorded["policy"])
    saved = {("evolution", k): v for k, v in asdict(evolution).items()}
    saved |= {("policy", k): v for k, v in asdict(policy).items()}
    flag = {(f.section, f.name): f.flag for f in RUN_FLAGS}
    diffs = [f"{flag[(section, k)]} {v} (the run has {saved[(section, k)]})"
             for section in ("evolution", "policy") for k, v in over.get(section, {}).items()
             if k not in MAY_CHANGE_ON_RESUME and v != saved[(section, k)]]
    if args.bundle and Path(args.bundle).resolve() != Path(recorded["bundle"]).resolve():
        diffs.append(f"--bundle {args.bundle} (the run has {recorded['bundle']})")
    if diffs:
        raise InvalidInput(f"--resume: {'; '.join(diffs)}: drop these flags to continue the run "
                           "as it was, or start a new --run")
    if "generations" in over.get("evolution", {}):
        evolution = replace(evolution, generations=over["evolution"]["generations"])
    return evolution, policy, recorded["bundle"]


def run(args: argparse.Namespace) -> int:
    logging.basicConfig(level=args.log_level.upper(), format="%(asctime)s %(name)s %(message)s")
    cfg = config_from_args(args)
    out = main(cfg)
    print(f"run {cfg.run}: {out.generation} generations, stopped by {out.stop_reason}; "
          f"best mean return {out.best_return:.3f}; {out.evaluations} episodes; "
          f"checkpoints in {out.run_dir / 'checkpoints'}")
    signal = late_signal([s.ranking_f for s in out.summaries])
    if signal:
        print(signal)
    return 0
