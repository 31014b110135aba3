"""`benchmarks/learning_study.py --resume` accepts a run written before a setting existed (the
setting then had its default) and names the first setting that really differs."""

from __future__ import annotations

import json
import sys
from dataclasses import asdict
from pathlib import Path

from dualm.common.config import EvolutionConfig, PolicyConfig

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
from learning_study import config_difference  # noqa: E402


def line(evolution: dict, policy: dict | None = None) -> str:
    return json.dumps({"type": "config", "bundle": "b.pt", "terrains": "validation", "x0": None,
                       "policy": policy or asdict(PolicyConfig(hidden=0)),
                       "evolution": evolution}) + "\n"


def test_a_setting_newer_than_the_run_reads_as_its_default():
    now = asdict(EvolutionConfig(popsize=32, episodes=4, seed=2))
    before = {k: v for k, v in now.items() if k not in ("mean_norm_bound", "train_torque_cost")}
    assert config_difference(line(before), line(now)) is None
    assert config_difference(line(now), line(now)) is None


def test_the_first_real_difference_is_named():
    now = asdict(EvolutionConfig(popsize=32, episodes=4, seed=2))
    saved = {k: v for k, v in now.items() if k != "mean_norm_bound"}
    assert config_difference(line(saved), line({**now, "mean_norm_bound": 10.0})) == \
        "evolution.mean_norm_bound: saved 0.0, now 10.0"
    assert config_difference(line({**now, "seed": 3}), line(now)) == \
        "evolution.seed: saved 3, now 2"
    other = json.loads(line(now))
    other["x0"] = "p.npy"
    assert config_difference(line(now), json.dumps(other)) == "x0: saved None, now 'p.npy'"
    assert config_difference("{torn", line(now)) == "unreadable"
