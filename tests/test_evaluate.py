"""`dualm evaluate` on a tiny run made here: report fields, sane statistics, per-obstacle counts
consistent with the courses, the seed-file path, worker-count independence; the held-out curve
that a run records while it evolves."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from dualm.common.config import load_preset
from dualm.common.env import END_X
from dualm.common.numerics import numerics_class
from dualm.common.seeds import held_out_seeds
from dualm.worker import evaluate

CLI = [sys.executable, "-m", "dualm.common.cli"]


def cli(*args: str, timeout: float = 240) -> subprocess.CompletedProcess:
    return subprocess.run([*CLI, *args], capture_output=True, text=True, timeout=timeout)


@pytest.fixture(scope="module")
def tiny_run(tiny_bundle_path, tmp_path_factory):
    """Three generations of 4 candidates x 1 episode, the CMA mean scored on 2 held-out terrains
    every generation."""
    runs = tmp_path_factory.mktemp("runs")
    out = cli("up", "--workers", "1", "--no-monitor", "--bundle", str(tiny_bundle_path),
              "--runs-dir", str(runs), "--run", "ev", "--popsize", "4", "--episodes", "1",
              "--generations", "3", "--max-episode-steps", "40", "--held-out-every", "1",
              "--held-out-episodes", "2", "--sigma0", "0.5", "--cache-dir", str(runs / "cache"))
    assert out.returncode == 0, out.stderr
    assert "slots per worker (env-steps/s measured here by slot count" in out.stderr  # calibrated
    return runs / "ev"


def test_run_records_a_held_out_curve(tiny_run):
    rows = [json.loads(line) for line in (tiny_run / "generations.jsonl").read_text().splitlines()]
    assert [r["generation"] for r in rows] == [0, 1, 2]
    assert all(r["held_out_episodes"] == 2 for r in rows)
    assert all(np.isfinite(r["held_out_mean"]) and 0 <= r["held_out_fell"] <= 1 for r in rows)
    assert [r["total_episodes"] for r in rows] == [4, 8, 12]  # held-out episodes are not training
    assert all(r["ranking_snr"] is None for r in rows)  # one episode per candidate: no split
    assert json.loads((tiny_run / "mean_params.json").read_text())["generation"] == 3
    from dualm.coordinator.plot import held_out_curve

    episodes, wall, mean, _ = held_out_curve(rows)
    assert episodes == [0.0, 4.0, 8.0] and mean == [r["held_out_mean"] for r in rows]
    assert wall == sorted(wall)


def test_a_gzipped_history_reads_as_the_plain_one(tiny_run, tmp_path):
    """Committed run folders keep generations.jsonl gzipped; plots and the study table read it."""
    import gzip

    from dualm.common.errors import InvalidInput
    from dualm.coordinator.plot import read_history

    packed = tmp_path / "packed"
    packed.mkdir()
    plain = (tiny_run / "generations.jsonl").read_bytes()
    (packed / "generations.jsonl.gz").write_bytes(gzip.compress(plain))
    assert read_history(packed) == read_history(tiny_run)
    (packed / "generations.jsonl.gz").write_bytes(plain[:50])  # not gzip at all
    with pytest.raises(InvalidInput, match="not a readable gzip"):
        read_history(packed)


def test_evaluate_report_is_complete_and_consistent(tiny_run, tmp_path):
    out = cli("evaluate", str(tiny_run), "--episodes", "6", "--workers", "2", "--json",
              str(tmp_path / "e.json"))
    assert out.returncode == 0, out.stderr
    report = json.loads((tmp_path / "e.json").read_text())
    assert report["seeds"] == held_out_seeds(6) and report["seed_stream"] == "held-out"
    # the CPU class its digits belong to, with the bundle's encoder runtime (the fast preset's)
    assert report["encoder_runtime"] == "onnxruntime"
    assert report["numerics"] == numerics_class("onnxruntime") and "onnxruntime-" in report["numerics"]
    assert set(report["policies"]) == {"validated", "mean", "best"}
    assert report["policies"]["mean"]["generation"] == 3
    # the validated mean is one the run scored on validation terrains, not on these test ones
    rows = [json.loads(line) for line in (tiny_run / "generations.jsonl").read_text().splitlines()]
    picked = json.loads((tiny_run / "validated_params.json").read_text())
    assert picked["validation_return"] == max(r["held_out_mean"] for r in rows)
    assert report["policies"]["validated"]["generation"] == picked["generation"]
    courses = [evaluate.course_of(load_preset("fast").env, s) for s in report["seeds"]]
    for entry in report["policies"].values():
        r = np.array(entry["returns"])
        assert entry["episodes"] == len(r) == 6
        assert entry["min"] <= entry["q25"] <= entry["median"] <= entry["q75"] <= entry["max"]
        assert entry["mean"] == pytest.approx(r.mean()) and entry["ci95"] >= 0
        assert entry["ci95"] == pytest.approx(1.96 * r.std(ddof=1) / np.sqrt(6))
        assert 0 <= entry["fell"] <= 1 and 0 <= entry["reached_end"] <= 1
        assert entry["mean_distance"] >= 0
        # a full episode ends in a fall, at the end of the course, or at the step limit
        assert entry["fell"] + entry["reached_end"] + entry["timed_out"] == pytest.approx(1)
        assert entry["pace"] >= 0 and 0 <= entry["stood_steps"] <= entry["mean_steps"]
        assert 0 <= entry["mean_abs_action"] <= 1  # 0 for the zero policy, x0
        for kind, c in entry["obstacles"].items():
            on_course = sum(o.kind == kind and o.start < END_X for course in courses for o in course)
            assert 0 <= c["passed"] <= c["reached"] <= on_course, kind
    assert "held-out return" in out.stdout and "obstacles passed/reached" in out.stdout
    assert "units/100 steps" in out.stdout and "mean |action|" in out.stdout


def test_pace_counts_the_moving_steps_only():
    # one walker fell after 400 steps and 10 units; one walked 20 units in 800 steps, then stood
    # for 1,200 steps until the limit
    episodes = [
        {"return": 0.0, "steps": 400, "fell": True, "start_x": 4.0, "max_x": 14.0,
         "moving_steps": 400},
        {"return": 20.0, "steps": 2000, "fell": False, "start_x": 4.0, "max_x": 24.0,
         "moving_steps": 800},
    ]
    s = evaluate.summarise(episodes, [[], []], end_x=88.0)
    assert s["pace"] == pytest.approx(2.5)  # 30 units in 1,200 moving steps
    assert s["course_steps"] == pytest.approx(3360)  # 84 units at 2.5 per 100 steps
    assert s["timed_out"] == 0.5 and s["stood_steps"] == pytest.approx(600)
    assert "course in 3,360 steps" in evaluate.format_report("p", s)
    assert s["mean_abs_action"] is None  # records without the motor effort (older loops)


def test_mean_abs_action_pools_the_effort_over_steps_and_joints():
    episodes = [{"return": 0.0, "steps": 100, "fell": True, "start_x": 4.0, "max_x": 5.0,
                 "effort": 400.0},  # full torque on all 4 joints for 100 steps
                {"return": 0.0, "steps": 300, "fell": True, "start_x": 4.0, "max_x": 5.0,
                 "effort": 0.0}]  # no torque at all
    s = evaluate.summarise(episodes, [[], []], end_x=88.0)
    assert s["mean_abs_action"] == pytest.approx(0.25)
    assert "mean |action| 0.250" in evaluate.format_report("p", s)


def test_evaluate_seed_file_and_worker_count_do_not_change_returns(tiny_run, tmp_path):
    seeds = tmp_path / "seeds.txt"
    seeds.write_text("# three terrains\n11\n\n12  # the second\n13\n")
    runs = [cli("evaluate", str(tiny_run), "--which", "mean", "--seed-file", str(seeds),
                "--workers", w, "--json") for w in ("1", "3")]
    reports = [json.loads(r.stdout) for r in runs]
    assert reports[0]["seeds"] == [11, 12, 13] and reports[0]["seed_stream"] == "file"
    assert reports[0]["policies"]["mean"]["returns"] == reports[1]["policies"]["mean"]["returns"]


def in_process(capsys, *args: str) -> subprocess.CompletedProcess:
    """``dualm ARGS`` run here rather than in a child (no interpreter and torch start-up per
    call), with the child's exit code, stdout and stderr."""
    from dualm.common.cli import main

    capsys.readouterr()
    try:
        code = main(list(args))
    except SystemExit as exc:  # argparse's own errors
        code = exc.code if isinstance(exc.code, int) else 2
    out = capsys.readouterr()
    return subprocess.CompletedProcess(list(args), code, out.out, out.err)


def test_bare_params_baselines_and_bad_input(tiny_bundle_path, tmp_path, capsys):
    def cli(*args: str) -> subprocess.CompletedProcess:
        return in_process(capsys, *args)

    params = tmp_path / "zero.npy"
    np.save(params, np.zeros(3044, np.float32))
    out = cli("evaluate", "--params", str(params), "--bundle", str(tiny_bundle_path),
              "--episodes", "3", "--workers", "1", "--baselines", "--json")
    assert out.returncode == 0, out.stderr
    report = json.loads(out.stdout)
    assert set(report["policies"]) == {"zero", "zero policy", "random actions", "hand-written gait"}
    assert report["policies"]["zero"]["returns"] == report["policies"]["zero policy"]["returns"]
    on_gait = cli("evaluate", "--params", str(params), "--bundle", str(tiny_bundle_path),
                  "--episodes", "3", "--workers", "1", "--base-gait", "heuristic", "--json")
    assert on_gait.returncode == 0, on_gait.stderr
    # the zero policy on the base gait is the gait baseline, episode for episode
    assert json.loads(on_gait.stdout)["policies"]["zero"]["returns"] == \
        report["policies"]["hand-written gait"]["returns"]
    # the lidar diagnostic: a zero policy is the zero policy, and a vector without the lidar
    # inputs is refused with its length
    np.save(tmp_path / "zero_lidar.npy", np.zeros(3044 + 32 * 10, np.float32))
    seen = [cli("evaluate", "--params", str(p), "--bundle", str(tiny_bundle_path), "--episodes", "3",
                "--workers", "1", "--lidar", "on", "--json") for p in (tmp_path / "zero_lidar.npy", params)]
    assert seen[0].returncode == 0, seen[0].stderr
    assert json.loads(seen[0].stdout)["policies"]["zero_lidar"]["returns"] == \
        report["policies"]["zero"]["returns"]
    assert seen[1].returncode != 0 and "3044 parameters" in seen[1].stderr and \
        "has 3364" in seen[1].stderr, seen[1].stderr
    # a linear policy (--policy-hidden 0): zero weights act as the zero policy does
    np.save(tmp_path / "zero_linear.npy", np.zeros(4 * 90 + 4, np.float32))
    linear = cli("evaluate", "--params", str(tmp_path / "zero_linear.npy"), "--bundle",
                 str(tiny_bundle_path), "--episodes", "3", "--workers", "1", "--policy-hidden", "0",
                 "--json")
    assert linear.returncode == 0, linear.stderr
    assert json.loads(linear.stdout)["policies"]["zero_linear"]["returns"] == \
        report["policies"]["zero"]["returns"]
    for bad, message in (
        (["--params", str(params)], "--params needs --bundle"),
        (["--params", str(tmp_path / "missing.npy"), "--bundle", str(tiny_bundle_path)], "not found"),
        ([str(tmp_path)], "not a run directory"),
        ([str(tmp_path), "--lidar", "on"], "--lidar applies to --params only"),
        ([str(tmp_path), "--policy-hidden", "0"], "--policy-hidden applies to --params only"),
        (["--params", str(params), "--bundle", str(tiny_bundle_path), "--seed-file",
          str(tmp_path / "none.txt")], "seed file not found"),
    ):
        out = cli("evaluate", *bad)
        assert out.returncode == 2 and message in out.stderr, (bad, out.stderr)
        assert len(out.stderr.strip().splitlines()) == 1


def test_video_of_a_held_out_episode(tiny_bundle_path, tmp_path):
    from dualm.common.bundle import load_bundle
    from dualm.worker.video import record

    bundle = load_bundle(tiny_bundle_path)
    path = record(str(tiny_bundle_path), bundle.preset.policy, np.zeros(3044, np.float32),
                  held_out_seeds(1), tmp_path / "walk.gif")
    from PIL import Image

    with Image.open(path) as im:
        assert im.n_frames > 10 and im.size == (300, 200)
