"""Data collection and the shard format: alignment, resume, reproducibility, coverage, bad data."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from dualm.common.config import ConfigError, load_preset
from dualm.common.env import make_env
from dualm.pretrain import collect
from dualm.pretrain.shards import (
    episode_offsets,
    list_shards,
    open_dataset,
    read_shard,
    split_episodes,
)


def tiny_preset(**collect_fields):
    fast = load_preset("fast")
    fields = {"episodes": 5, "max_steps": 20, "episodes_per_shard": 2, **collect_fields}
    return dataclasses.replace(fast, collect=dataclasses.replace(fast.collect, **fields))


def run_collect(out, workers: int = 1, **collect_fields) -> dict:
    return collect.main(collect.CollectJob(tiny_preset(**collect_fields), out, workers, progress=False))


def shard_arrays(folder) -> list[dict]:
    return [read_shard(p) for p in list_shards(folder)]


def test_layout_and_alignment_of_a_start_pad_episode(tmp_path):
    coverage = run_collect(tmp_path, episodes=3, random_start_fraction=0.0)
    shards = shard_arrays(tmp_path)
    assert [len(s["episode_ids"]) for s in shards] == [2, 1]
    s = shards[0]
    lengths = s["episode_lengths"]
    assert len(s["states"]) == len(s["images"]) == int((lengths + 1).sum())
    assert len(s["actions"]) == len(s["rewards"]) == len(s["dones"]) == int(lengths.sum())
    assert s["images"].dtype == np.uint8 and s["images"].shape[1:] == (64, 160)
    obs, act = episode_offsets(lengths)
    assert s["dones"][act[1] - 1] and s["dones"].sum() == 2
    # Replay episode 0 in a fresh env: s_{t+1} is what a_t led to from s_t.
    env = make_env(tiny_preset().env)
    first, _ = env.reset(seed=int(s["episode_seeds"][0]))
    assert np.array_equal(first["state"], s["states"][0])
    assert np.array_equal(first["image"], s["images"][0])
    for t in range(int(lengths[0])):
        o, r, *_ = env.step(s["actions"][t])
        assert np.array_equal(o["state"], s["states"][t + 1]) and r == pytest.approx(s["rewards"][t])
    assert coverage["frames"] == sum(int((x["episode_lengths"] + 1).sum()) for x in shards)
    assert json.loads((tmp_path / "coverage.json").read_text()) == coverage


def test_same_seed_same_data_whatever_the_worker_count(tmp_path):
    run_collect(tmp_path / "a", workers=1)
    run_collect(tmp_path / "b", workers=2)
    run_collect(tmp_path / "c", workers=1, seed=7)
    a, b, c = (shard_arrays(tmp_path / d) for d in "abc")
    for x, y in zip(a, b):
        assert x.keys() == y.keys()
        for key in x:
            assert np.array_equal(x[key], y[key]), key
    assert not np.array_equal(a[0]["states"][:5], c[0]["states"][:5])


def test_resume_keeps_complete_shards_and_rewrites_missing_or_corrupt_ones(tmp_path):
    first = run_collect(tmp_path)
    assert first["shards_written"] == 3
    paths = list_shards(tmp_path)
    before = {p.name: p.stat().st_mtime_ns for p in paths}
    reference = read_shard(paths[1])
    paths[1].unlink()
    paths[2].write_bytes(b"half a shard")
    (tmp_path / ".shard-00003.npz.999.tmp").write_bytes(b"a crash left this")
    again = run_collect(tmp_path)
    assert again["shards_written"] == 2 and again["shards_kept"] == 1
    assert paths[0].stat().st_mtime_ns == before[paths[0].name]
    assert len(list_shards(tmp_path)) == 3 and again["frames"] == first["frames"]
    redone = read_shard(paths[1])
    assert all(np.array_equal(reference[k], redone[k]) for k in reference)
    # Growing the data set keeps every shard whose episodes are unchanged.
    grown = run_collect(tmp_path, episodes=7)
    assert grown["episodes"] == 7 and grown["shards_written"] == 2  # the partial last one + a new one


def test_a_folder_collected_with_other_settings_is_refused(tmp_path):
    run_collect(tmp_path)
    with pytest.raises(ValueError, match=r"different \[collect\] settings"):
        run_collect(tmp_path, max_steps=21)


def test_random_starts_and_policy_mix_give_coverage(tmp_path):
    coverage = run_collect(tmp_path, episodes=12, episodes_per_shard=6, random_start_fraction=1.0)
    ds = open_dataset(tmp_path)
    obs, _ = ds.offsets()
    assert len(set(ds.episode_policies.tolist())) == 3
    assert np.ptp(ds.hull_x[obs]) > 20  # starts spread along the course
    seen = coverage["frames_per_kind"]
    assert set(seen) == {"grass", "stairs_up", "stairs_down", "pit"}
    assert all(seen[k] > 0 for k in ("stairs_up", "stairs_down", "pit"))


def test_frames_in_view_counts_obstacles_in_the_camera_window():
    course = [("pit", 10.0), ("stairs_up", 30.0)]
    hull_x = np.array([1.0, 7.0, 20.0, 60.0])  # window: [x - 4, x + 16]
    kinds = ("grass", "stairs_up", "stairs_down", "pit")
    assert collect.frames_in_view(course, hull_x, kinds) == [1, 1, 0, 2]
    assert collect.frames_in_view([], hull_x, kinds) == [4, 0, 0, 0]


def test_dataset_cache_matches_the_shards_and_rebuilds_when_they_change(tmp_path):
    run_collect(tmp_path)
    ds = open_dataset(tmp_path)
    shards = shard_arrays(tmp_path)
    assert np.array_equal(ds.images, np.concatenate([s["images"] for s in shards]))
    states, images, actions = ds.episode(2)
    assert len(states) == len(images) == len(actions) + 1
    assert ds.manifest["env"]["image_shape"] == [64, 160]
    run_collect(tmp_path, episodes=6)
    assert open_dataset(tmp_path).n_episodes == 6


def test_corrupt_shard_is_a_one_line_error_naming_the_file(tmp_path):
    run_collect(tmp_path)
    bad = list_shards(tmp_path)[0]
    bad.write_bytes(b"PK\x03\x04 not really a zip")
    with pytest.raises(ValueError, match="corrupt shard .*shard-00000.npz") as info:
        open_dataset(tmp_path)
    assert "\n" not in str(info.value)


def test_split_is_by_episode_seeded_and_disjoint():
    train, val = split_episodes(20, 0.1, seed=3)
    assert len(val) == 2 and len(train) == 18 and not set(train) & set(val)
    assert np.array_equal(val, split_episodes(20, 0.1, seed=3)[1])
    with pytest.raises(ValueError, match="at least 2 episodes"):
        split_episodes(1, 0.1, 0)


def test_bad_collect_settings_are_config_errors():
    with pytest.raises(ConfigError, match="policies"):
        tiny_preset(policies=("uniform", "greedy"))
    with pytest.raises(ConfigError, match="random_start_fraction"):
        tiny_preset(random_start_fraction=1.5)
