"""`benchmarks/learning_study.py --obstacle-ramp A0:EPISODES`: the curriculum's schedule and its
flag's checks."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
from learning_study import obstacle_ramp, obstacle_scale  # noqa: E402


def test_the_scale_rises_linearly_to_full_height_and_stays_there():
    ramp = obstacle_ramp("0.3:6144")
    assert ramp == (0.3, 6144)
    assert obstacle_scale(ramp, 0) == 0.3
    assert obstacle_scale(ramp, 3072) == 0.65
    assert obstacle_scale(ramp, 6144) == 1.0 and obstacle_scale(ramp, 9000) == 1.0
    assert obstacle_scale(None, 0) == 1.0  # no curriculum: gymnasium's courses


@pytest.mark.parametrize("text", ["0.3", "a:100", "0.05:100", "1.2:100", "0.5:0"])
def test_a_malformed_ramp_is_refused_with_its_text(text):
    with pytest.raises(argparse.ArgumentTypeError, match="--obstacle-ramp"):
        obstacle_ramp(text)
