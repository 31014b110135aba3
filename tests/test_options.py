"""Flags derived from config fields (common/options.py), as `dualm coordinator` and `up` use them."""

from __future__ import annotations

import argparse
import dataclasses

import pytest

from dualm.common.config import EvolutionConfig, PolicyConfig
from dualm.common.options import add_flags, field_docs, flags_of, given, to_argv
from dualm.coordinator import command


def parser(flags) -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(exit_on_error=False)
    add_flags(p, flags)
    return p


def test_every_evolution_field_but_none_is_a_coordinator_flag():
    # One declaration: a new EvolutionConfig field must become a flag (or be left out on purpose).
    declared = {f.name for f in command.RUN_FLAGS if f.section == "evolution"}
    assert declared == {f.name for f in dataclasses.fields(EvolutionConfig)}


def test_help_comes_from_the_field_docstring():
    docs = field_docs(EvolutionConfig)
    assert docs["popsize"] == "Candidates per generation (lambda)."
    assert "``" not in docs["cma"] and docs["cma"].startswith("full covariance")
    help_text = parser(command.RUN_FLAGS).format_help()
    assert "Candidates per generation" in help_text


def test_types_choices_and_booleans_come_from_the_field():
    flags = flags_of(PolicyConfig, "policy", ("kind", "standardise_inputs", "hidden"),
                     choices={"kind": ("dualm", "so")}, rename={"kind": "policy"})
    p = parser(flags)
    args = p.parse_args(["--policy", "so", "--standardise-inputs", "on", "--hidden", "8"])
    assert given(args, flags) == {"policy": {"kind": "so", "standardise_inputs": True, "hidden": 8}}
    for bad in (["--policy", "ppo"], ["--hidden", "x"], ["--standardise-inputs", "maybe"]):
        with pytest.raises((argparse.ArgumentError, SystemExit)):
            p.parse_args(bad)


def test_to_argv_forwards_exactly_what_was_given():
    p = parser(command.RUN_FLAGS)
    argv = ["--sigma0", "0.3", "--standardise-inputs", "off", "--time-budget", "12.5",
            "--early-stop-steps", "0", "--policy", "so"]
    args = p.parse_args(argv)
    forwarded = to_argv(args, command.RUN_FLAGS)
    again = p.parse_args(forwarded)
    assert given(again, command.RUN_FLAGS) == given(args, command.RUN_FLAGS)
    assert given(args, command.RUN_FLAGS)["run"] == {"time_budget": 12.5}
    assert to_argv(p.parse_args([]), command.RUN_FLAGS) == []


def test_up_declares_the_coordinators_flags():
    from dualm.coordinator import up

    p = argparse.ArgumentParser()
    up.add_arguments(p)
    known = {a.dest for a in p._actions}
    assert {f.dest for f in command.RUN_FLAGS} <= known


def test_zero_is_off_for_the_episode_limits(tiny_bundle_path, tmp_path):
    p = argparse.ArgumentParser()
    command.add_arguments(p)
    base = ["--bundle", str(tiny_bundle_path), "--run", "r", "--runs-dir", str(tmp_path)]
    cfg = command.config_from_args(p.parse_args([*base, "--early-stop-steps", "0",
                                                 "--max-episode-steps", "300"]))
    assert cfg.early_stop_steps is None and cfg.evolution.early_stop_steps == 0
    assert cfg.max_episode_steps == 300 == cfg.evolution.max_episode_steps


def test_unknown_field_is_a_programming_error():
    with pytest.raises(ValueError, match="no field"):
        flags_of(EvolutionConfig, "evolution", ("popsiz",))


def test_a_bundle_evolves_with_todays_defaults_of_its_preset(tmp_path):
    """A bundle built when the defaults were others (popsize 16, sigma0 1.0) evolves with the
    current [evolution] block of its preset; its policy block is its own."""
    from dualm.common.bundle import build_untrained_bundle
    from dualm.common.config import load_preset

    fast = load_preset("fast")
    old = dataclasses.replace(fast, evolution=dataclasses.replace(fast.evolution, popsize=16,
                                                                  sigma0=1.0))
    build_untrained_bundle(old, seed=0).save(tmp_path / "old.pt")
    p = argparse.ArgumentParser()
    command.add_arguments(p)
    base = ["--bundle", str(tmp_path / "old.pt"), "--run", "r", "--runs-dir", str(tmp_path)]
    assert command.config_from_args(p.parse_args(base)).evolution == fast.evolution
    cfg = command.config_from_args(p.parse_args([*base, "--popsize", "8"]))
    assert cfg.evolution == dataclasses.replace(fast.evolution, popsize=8)
    # Trained with other [train] settings (the committed paper bundle: fewer VAE epochs): the
    # same networks, so today's defaults.
    trained = dataclasses.replace(old, train=dataclasses.replace(fast.train, vae_epochs=6))
    build_untrained_bundle(trained, seed=0).save(tmp_path / "trained.pt")
    base[1] = str(tmp_path / "trained.pt")
    assert command.config_from_args(p.parse_args(base)).evolution == fast.evolution
    # A bundle of a config file of its own (here another policy width) keeps its own block.
    own = dataclasses.replace(old, policy=dataclasses.replace(fast.policy, hidden=16))
    build_untrained_bundle(own, seed=0).save(tmp_path / "own.pt")
    base[1] = str(tmp_path / "own.pt")
    assert command.config_from_args(p.parse_args(base)).evolution == old.evolution
