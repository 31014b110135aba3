"""The training and held-out seed streams: disjoint by construction, deterministic, and the even
spread of obstacle starts."""

from __future__ import annotations

import pytest

from dualm.common.seeds import (
    HELD_OUT_BIT,
    TEST_RESERVE,
    episode_seeds,
    episode_starts,
    held_out_seeds,
    is_held_out,
    validation_seeds,
)


def test_held_out_seeds_never_overlap_the_training_stream():
    held = set(held_out_seeds(1024))
    assert len(held) == 1024 and all(is_held_out(s) for s in held)
    for run_seed in (0, 1, 7, 12345):
        for g in range(500):
            seeds = episode_seeds(run_seed, g, 8)
            assert not held.intersection(seeds), (run_seed, g)
            assert not any(is_held_out(s) for s in seeds)
            assert all(0 <= s < HELD_OUT_BIT for s in seeds)


def test_streams_are_deterministic_and_prefix_stable():
    assert held_out_seeds(64) == held_out_seeds(64)
    assert held_out_seeds(64)[:16] == held_out_seeds(16)
    assert episode_seeds(3, 9, 4)[:2] == episode_seeds(3, 9, 2)
    assert all(0 <= s < 2**31 for s in held_out_seeds(64))


def test_start_kinds_hit_their_shares_evenly():
    for obstacle, flat, episodes in ((0.0, 0.0, 2), (0.25, 0.0, 1), (0.5, 0.0, 2), (0.3, 0.2, 4),
                                     (1.0, 0.0, 3), (0.0, 1.0, 2)):
        starts = [k for g in range(100) for k in episode_starts(g, episodes, obstacle, flat)]
        for kind, share in (("obstacle", obstacle), ("flat", flat)):
            assert abs(starts.count(kind) - share * len(starts)) <= 3, (kind, share, episodes)
        window = starts[:20]  # any short stretch is close to the shares too
        assert abs(window.count("obstacle") - obstacle * 20) <= 2
    assert episode_starts(4, 2, 0.5, 0.2) == episode_starts(4, 2, 0.5, 0.2)


def test_pit_starts_take_their_share_and_leave_the_others_as_they_were():
    for obstacle, flat, pits in ((0.0, 0.0, 0.5), (0.3, 0.2, 0.25), (0.0, 0.0, 1.0)):
        starts = [k for g in range(100) for k in episode_starts(g, 4, obstacle, flat, pits)]
        for kind, share in (("obstacle", obstacle), ("flat", flat), ("pits", pits)):
            assert abs(starts.count(kind) - share * len(starts)) <= 3, (kind, share)
    # a run without pit starts draws exactly the starts it drew before they existed
    assert [episode_starts(g, 4, 0.3, 0.2, 0.0) for g in range(50)] == \
        [episode_starts(g, 4, 0.3, 0.2) for g in range(50)]
    with pytest.raises(ValueError, match="sum to at most 1"):
        episode_starts(0, 2, 0.5, 0.3, 0.3)


def test_validation_seeds_are_held_out_but_never_test_seeds():
    val = validation_seeds(256)
    assert len(set(val)) == 256 and all(is_held_out(s) for s in val)
    assert not set(val) & set(held_out_seeds(TEST_RESERVE))
    assert validation_seeds(16) == val[:16]
