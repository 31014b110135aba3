"""The obstacle-scale curriculum's settings (``evolution.obstacle_scale`` and
``obstacle_scale_until``): checked with one line naming the problem."""

from __future__ import annotations

import pytest

from dualm.common.config import ConfigError, EvolutionConfig


def test_the_scale_rises_linearly_with_the_training_episodes_and_stays_at_one():
    cfg = EvolutionConfig(popsize=32, episodes=4, obstacle_scale=0.3, obstacle_scale_until=6144)
    assert cfg.obstacle_scale_at(0) == 0.3
    assert cfg.obstacle_scale_at(24) == 0.65  # 3,072 episodes: half way
    assert cfg.obstacle_scale_at(48) == 1.0 and cfg.obstacle_scale_at(100) == 1.0
    assert EvolutionConfig().obstacle_scale_at(0) == 1.0  # the paper's courses


@pytest.mark.parametrize("over,match", [
    ({"obstacle_scale": 0.05, "obstacle_scale_until": 100}, "obstacle_scale must be in"),
    ({"obstacle_scale": 1.2}, "obstacle_scale must be in"),
    ({"obstacle_scale": 0.5}, "obstacle_scale_until must be >= 1"),
    ({"obstacle_scale": 0.5, "obstacle_scale_until": -3}, "obstacle_scale_until must be >= 1"),
])
def test_a_bad_curriculum_is_refused_with_its_setting_named(over, match):
    with pytest.raises(ConfigError, match=match):
        EvolutionConfig(**over)
