"""The Table I harness: one tiny iteration of each of the four methods, resumability, an SB3
policy scored by `dualm evaluate`, and the table writer on fixed JSON."""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys

import gymnasium as gym
import numpy as np
import pytest

from dualm.common.errors import MissingFile
from dualm.experiments import table1

pytest.importorskip("stable_baselines3")


def test_four_methods_tiny_budget_then_resume_and_evaluate_sb3(tiny_bundle_path, tmp_path):
    cfg = table1.Table1Config(
        bundle=str(tiny_bundle_path), out=tmp_path / "out", work=tmp_path / "work",
        budgets=(4, 8), seeds=(0,), workers=1, eval_episodes=2, curve_episodes=1, curve_every=4,
        max_episode_steps=30, evolution_args=("--popsize", "4", "--episodes", "1"), slots=4)
    runs = table1.main(cfg)
    assert [r["method"] for r in runs] == ["dualm", "so", "ppo", "td3"]
    for r in runs:
        assert set(r["budgets"]) == {"4", "8"}, r["method"]
        for b in r["budgets"].values():
            assert b["episodes"] >= 4 and b["held_out"]["episodes"] == 2
            assert b["env_steps"] > 0
        assert r["curve"]["episodes"] == sorted(r["curve"]["episodes"])
    out = cfg.out
    assert {p.name for p in (out / "runs").iterdir()} == {
        "dualm-seed0.json", "so-seed0.json", "ppo-seed0.json", "td3-seed0.json"}
    assert (out / "table1.png").stat().st_size > 0
    md = (out / "table1.md").read_text()
    assert "| DualM-Control | 25 | 48 |" in md and "TD3" in md
    # A second call finds every run finished and redoes none.
    before = {p.name: p.stat().st_mtime_ns for p in (out / "runs").iterdir()}
    table1.main(cfg)
    assert before == {p.name: p.stat().st_mtime_ns for p in (out / "runs").iterdir()}
    # A table-only call with one method still tabulates every recorded run.
    again = table1.main(table1.Table1Config(bundle=cfg.bundle, out=out, methods=("ppo",)),
                        train=False)
    assert [r["method"] for r in again] == ["dualm", "so", "ppo", "td3"]
    assert runs[2]["training"]["n_envs"] == 1
    assert len({r["bundle_sha256"] for r in runs}) == 1 and runs[0]["eval_episodes"] == 2
    # The PPO model of the last budget scores through `dualm evaluate --sb3`.
    model = cfg.work / "sb3" / "ppo-seed0" / "model-8.zip"
    res = subprocess.run([sys.executable, "-m", "dualm.common.cli", "evaluate", "--sb3",
                          f"ppo:{model}", "--bundle", str(tiny_bundle_path), "--episodes", "2",
                          "--json"], capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr
    report = json.loads(res.stdout)
    scored = report["policies"]["ppo:model-8"]
    assert scored["returns"] == runs[2]["budgets"]["8"]["held_out"]["returns"]


def test_an_off_policy_run_resumes_with_its_replay_buffer(tiny_bundle_path, tmp_path):
    """TD3 stopped after its first budget and continued by a second call: the continuation
    starts from the saved leg's model *and* replay buffer, and only the newest buffer is kept."""
    cfg = table1.Table1Config(
        bundle=str(tiny_bundle_path), out=tmp_path / "out", work=tmp_path / "work",
        budgets=(4,), seeds=(0,), methods=("td3",), workers=1, eval_episodes=1,
        curve_episodes=1, curve_every=4, max_episode_steps=30)
    table1.main(cfg)
    work = cfg.work / "sb3" / "td3-seed0"
    state = json.loads((work / "state.json").read_text())
    assert state["model"] == "model-4.zip" and state["replay"] == "replay-4.pkl"
    stored = table1._sb3_resume(work, state, "td3", "cpu").replay_buffer.size()
    # SB3 does not store the transition of the step on which the budget stopped learn()
    assert stored == state["env_steps"] - 1 > 0
    table1.main(dataclasses.replace(cfg, budgets=(4, 8)))
    state = json.loads((work / "state.json").read_text())
    assert state["episodes"] == 8 and state["replay"] == "replay-8.pkl"
    assert sorted(p.name for p in work.glob("replay-*")) == ["replay-8.pkl"]
    resumed = table1._sb3_resume(work, state, "td3", "cpu")
    assert resumed.replay_buffer.size() == state["env_steps"] - 2  # the first leg's too
    (work / "replay-8.pkl").unlink()
    with pytest.raises(MissingFile, match="replay buffer"):
        table1._sb3_resume(work, state, "td3", "cpu")


def test_table_writer_on_fixed_json():
    def run(method, seed, first, last, fell):
        held = lambda m: {"mean": m, "fell": fell}  # noqa: E731
        return {"method": method, "seed": seed,
                "budgets": {"1500": {"held_out": held(first)}, "6000": {"held_out": held(last)}}}

    runs = [run("dualm", 0, 2.0, 6.0, 0.5), run("dualm", 1, 4.0, 8.0, 0.25), run("ppo", 0, -5.0, -4.0, 1.0),
            run("so", 0, 1.0, 3.0, 0.5), run("so", 1, 2.0, 5.0, 0.5)]
    del runs[-1]["budgets"]["6000"]  # a seed still on its way to the last budget
    md = table1.table_markdown(runs, (1500, 6000))
    assert "| DualM-Control | 25 | 48 | 3.0 ± 1.0 | 7.0 ± 1.0 | 2 | 38% |" in md
    # one value is a value, not a spread of zero; a cell short of seeds says how many it has
    assert "| Proximal Policy Optimization (PPO) | -4 | -3 | -5.0 | -4.0 | 1 | 100% |" in md
    assert "| Control with S and O | 35 | 39 | 1.5 ± 0.5 | 3.0 (1 of 2 seeds) | 2 | 50% |" in md
    # methods without runs keep a row: the paper's figures beside the gap
    assert "| Twin Delayed DDPG (TD3) | -3 | -3 | not run | not run | 0 | - |" in md


def test_table_spans_the_budgets_of_every_recorded_run():
    held = {"held_out": {"mean": 1.0, "fell": 0.0}}
    runs = [{"method": "dualm", "seed": 0, "budgets": {"1500": held, "4500": held}},
            {"method": "ppo", "seed": 0, "budgets": {"1500": held}}]
    budgets = table1.table_budgets(runs)
    assert budgets == (1500, 4500)
    md = table1.table_markdown(runs, budgets)
    assert "| Proximal Policy Optimization (PPO) | -4 | -3 | 1.0 | - | 1 | - |" in md


class _Track(gym.Env):
    """A one-dimensional track: the action is the step forward (the wrapper reads hull_x)."""

    observation_space = gym.spaces.Box(-1.0, 1.0, (1,))
    action_space = gym.spaces.Box(-1.0, 1.0, (1,))

    def reset(self, *, seed=None, options=None):
        self.hull_x = 0.0
        return np.zeros(1, np.float32), {}

    def step(self, action):
        self.hull_x += float(action[0])
        return np.zeros(1, np.float32), 0.0, False, False, {"hull_x": self.hull_x}


def test_stall_stop_truncates_by_the_engines_early_stop_rule():
    from dualm.experiments.sb3_baselines import StallStop

    env = StallStop(_Track(), steps=3)
    env.reset()
    # progress of 2 cm resets the count; 0.5 cm steps do not count as progress
    flags = [env.step(np.array([a]))[3] for a in (0.02, 0.005, 0.005, 0.02, 0.0, 0.0, 0.0)]
    assert flags == [False, False, False, False, False, False, True]
    env.reset()
    assert not env.step(np.array([0.0]))[3]  # a reset starts the count again


def test_sb3_runs_take_the_stall_rule_of_the_evolution_settings(tiny_bundle_path):
    from dualm.common.bundle import load_bundle

    preset = load_bundle(tiny_bundle_path).preset
    plain = table1.Table1Config(bundle=str(tiny_bundle_path))
    assert table1.evolution_settings(plain, preset).early_stop_steps == 100  # the preset's
    told = table1.Table1Config(bundle=str(tiny_bundle_path),
                               evolution_args=("--popsize", "4", "--early-stop-steps", "7"))
    ev = table1.evolution_settings(told, preset)
    assert (ev.early_stop_steps, ev.popsize) == (7, 4)


def test_a_table_of_runs_from_two_bundles_is_refused(tmp_path):
    held = {"held_out": {"mean": 1.0, "fell": 0.0}}
    (tmp_path / "runs").mkdir()
    for i, sha in enumerate(("aa" * 32, "bb" * 32)):
        record = {"method": "dualm", "seed": i, "budgets": {"1500": held}, "bundle_sha256": sha}
        (tmp_path / "runs" / f"dualm-seed{i}.json").write_text(json.dumps(record))
    with pytest.raises(table1.InvalidInput, match="2 different bundles"):
        table1.main(table1.Table1Config(bundle="unused", out=tmp_path), train=False)
