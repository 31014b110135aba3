"""`benchmarks/seed_compare.py`: the over-seed means, Welch's interval, and its refusals."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
import seed_compare  # noqa: E402


def _file(tmp: Path, name: str, mean: float, seeds=(1, 2, 3)) -> Path:
    path = tmp / f"{name}.test.json"
    path.write_text(json.dumps({"seeds": list(seeds), "policies": {name: {
        "mean": mean, "fell": 0.25,
        "obstacles": {"pit": {"reached": 4, "passed": 1, "pass_rate": 0.25},
                      "stairs_up": {"reached": 0, "passed": 0, "pass_rate": None}}}}}))
    return path


def test_summary_uses_student_t():
    m, h = seed_compare.summary([1.0, 2.0, 3.0])
    # std 1, n 3: t(2) = 4.303 -> 4.303 / sqrt(3)
    assert m == pytest.approx(2.0)
    assert h == pytest.approx(4.303 / 3 ** 0.5)


def test_welch_matches_a_hand_computation():
    a, b = [1.0, 2.0, 3.0], [4.0, 6.0, 8.0]
    d, h, df = seed_compare.welch(a, b)
    va, vb = 1.0 / 3, 4.0 / 3  # variances of the means
    assert d == pytest.approx(4.0)
    assert df == pytest.approx((va + vb) ** 2 / (va ** 2 / 2 + vb ** 2 / 2))
    assert h == pytest.approx(seed_compare.t975(df) * (va + vb) ** 0.5)
    assert seed_compare.t975(df) == seed_compare.T975[1]  # 2.9 df rounds down to 2: wider


def test_report_and_difference(tmp_path, capsys):
    a = [_file(tmp_path, f"a{i}", m) for i, m in enumerate((1.0, 3.0))]
    b = [_file(tmp_path, f"b{i}", m) for i, m in enumerate((5.0, 7.0))]
    seed_compare.main(["--a", *map(str, a), "--b", *map(str, b)])
    out = capsys.readouterr().out
    assert "B - A: +4.00" in out
    assert "stairs_up -" in out  # an obstacle never reached has no pass rate
    assert "B above A in 4 of 4 seed pairs" in out


def test_plot_draws_the_seeds_to_a_png(tmp_path, capsys):
    a = [_file(tmp_path, f"a{i}", m) for i, m in enumerate((1.0, 3.0, 2.0))]
    b = [_file(tmp_path, f"b{i}", m) for i, m in enumerate((5.0, 7.0))]
    png = tmp_path / "seeds.png"
    seed_compare.main(["--a", *map(str, a), "--b", *map(str, b), "--plot", str(png)])
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 5_000
    assert "B - A: +4.00" in capsys.readouterr().out  # the table is printed as without it


def test_refuses_different_terrains_and_single_seeds(tmp_path):
    a = [_file(tmp_path, "a0", 1.0), _file(tmp_path, "a1", 2.0, seeds=(9,))]
    b = [_file(tmp_path, "b0", 1.0), _file(tmp_path, "b1", 2.0)]
    with pytest.raises(SystemExit, match="different terrain seeds"):
        seed_compare.main(["--a", *map(str, a), "--b", *map(str, b)])
    with pytest.raises(SystemExit, match="at least two seeds"):
        seed_compare.main(["--a", str(b[0]), "--b", *map(str, b)])
    bad = tmp_path / "bad.json"
    bad.write_text("{")
    with pytest.raises(SystemExit, match="cannot read"):
        seed_compare.main(["--a", str(bad), "--b", *map(str, b)])


def test_no_spread_gives_no_interval_and_bad_reports_one_line(tmp_path):
    d, h, df = seed_compare.welch([2.0, 2.0], [3.0, 3.0])
    assert d == 1.0 and h != h and df != df  # nan: no interval without spread
    assert seed_compare.t975(45.0) == seed_compare.T975[-1]  # beyond the table: 30's, wide
    bare = tmp_path / "bare.json"
    bare.write_text(json.dumps({"seeds": [1], "policies": {"x": {"returns": [1.0]}}}))
    with pytest.raises(SystemExit, match="no numeric mean and fell"):
        seed_compare.score(bare, None)
