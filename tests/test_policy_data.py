"""`dualm collect-policy` (episodes of an evolved policy, World Models' model iteration) and
`dualm train-models --init` (fine-tuning the dual models on them): alignment, replay, resume,
includes, refusals."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest
import torch
from test_collect import run_collect, tiny_preset

from dualm.common.bundle import load_bundle, save_bundle
from dualm.common.config import PolicyConfig
from dualm.common.env import make_env
from dualm.common.errors import InvalidInput, MissingFile
from dualm.common.policy import policy_param_count
from dualm.pretrain import policy_data, train_models
from dualm.pretrain.shards import list_shards, open_dataset, read_shard, split_episodes

SETTINGS = policy_data.PolicyDataSettings(episodes=5, sigma=0.3, seed=1234, obstacle_starts=0.4,
                                          early_stop_steps=25, max_steps=60, episodes_per_shard=2)


@pytest.fixture(scope="module")
def made(tmp_path_factory, tiny_bundle_path):
    """A tiny random data folder, a parameter file, and a policy folder that includes the data."""
    root = tmp_path_factory.mktemp("policy-data")
    run_collect(root / "random", episodes=4)
    bundle = load_bundle(tiny_bundle_path)
    params = np.random.default_rng(0).normal(0, 0.3, policy_param_count(bundle.preset.policy, bundle))
    np.save(root / "mean.npy", params.astype(np.float32))
    job = policy_data.PolicyDataJob(tiny_bundle_path, root / "mean.npy", root / "policy",
                                    root / "random", SETTINGS, progress=False)
    summary = policy_data.main(job)
    return job, summary


def test_the_folder_holds_the_included_episodes_then_its_own(made):
    job, summary = made
    random, both = open_dataset(job.include), open_dataset(job.out)
    assert summary["episodes"] == 5 and len(list_shards(job.out)) == 3  # 2 + 2 + 1
    assert both.n_episodes == random.n_episodes + 5
    assert both.episode_ids[: random.n_episodes].tolist() == random.episode_ids.tolist()
    assert both.episode_ids[random.n_episodes:].tolist() == [policy_data.episode_id(SETTINGS, i)
                                                            for i in range(5)]
    assert set(both.episode_policies[random.n_episodes:]) == {policy_data.POLICY_KIND}
    assert np.array_equal(both.images[: random.n_frames], random.images)
    assert summary["frames"] == both.n_frames - random.n_frames
    assert sum(summary["frames_per_kind"].values()) > 0 and summary["episodes_per_policy"] == {
        policy_data.POLICY_KIND: 5}
    assert max(both.episode_lengths[random.n_episodes:]) <= SETTINGS.max_steps


def test_recorded_episodes_replay_in_the_env_and_match_the_engine(made, tiny_bundle_path):
    """The stored actions, re-applied from the same seed, give the stored states and rewards,
    and the rewards sum to the return the rollout engine reports for that candidate."""
    from dualm.worker.engine import EpisodeTask, RolloutEngine

    job, _ = made
    bundle = load_bundle(tiny_bundle_path)
    params = np.load(job.params)
    ds = open_dataset(job.out)
    first = ds.n_episodes - 5
    env = make_env(bundle.preset.env)
    engine = RolloutEngine(bundle, slots=1, early_stop_steps=SETTINGS.early_stop_steps,
                           max_episode_steps=SETTINGS.max_steps)
    for e in range(first, ds.n_episodes):
        seed = int(ds.episode_seeds[e])
        start = policy_data.episode_start(SETTINGS, seed)
        states, images, actions = ds.episode(e)
        obs_rows, act_rows = ds.offsets()
        hull_x = ds.hull_x[obs_rows[e] : obs_rows[e] + len(states)]
        obs, _ = env.reset(seed=seed, options={"start": start})
        assert np.array_equal(obs["state"], states[0]) and np.array_equal(obs["image"], images[0])
        assert hull_x[0] == np.float32(env.hull_x)
        rewards, terminated = [], False
        for t, a in enumerate(actions):
            obs, r, terminated, *_ = env.step(a)
            rewards.append(r)
            assert np.array_equal(obs["state"], states[t + 1]), (e, t)
            assert np.array_equal(obs["image"], images[t + 1]), (e, t)
            assert hull_x[t + 1] == np.float32(env.hull_x), (e, t)
        stored = ds.rewards[act_rows[e] : act_rows[e] + len(actions)]
        # the shard's terminated flag is the env's own
        assert bool(terminated) == read_terminated(job.out, int(ds.episode_ids[e]))
        assert np.allclose(stored, rewards, atol=1e-5)
        task = EpisodeTask(0, policy_data.candidate(params, SETTINGS.sigma, seed), seed, start)
        result, = engine.run([task])
        assert result.steps == len(actions)
        assert float(stored.sum()) == pytest.approx(result.episode_return, abs=1e-3)
    env.close()


def read_terminated(folder: Path, episode: int) -> bool:
    for path in list_shards(folder):
        arrays = read_shard(path)
        ids, lengths = arrays["episode_ids"].tolist(), arrays["episode_lengths"]
        if episode in ids:
            k = ids.index(episode)
            return bool(arrays["terminated"][int(lengths[: k + 1].sum()) - 1])
    raise KeyError(episode)


def test_an_interrupted_collection_resumes_to_the_same_bytes_and_a_folder_grows(made, tmp_path):
    job, _ = made
    fresh = dataclasses.replace(job, out=tmp_path / "again")
    policy_data.main(fresh)
    shards = list_shards(fresh.out)
    kept = shards[2].stat().st_mtime_ns
    shards[0].unlink()
    shards[1].write_bytes(b"torn")
    policy_data.main(fresh)
    assert shards[2].stat().st_mtime_ns == kept  # a complete shard is not collected again
    for a, b in zip(list_shards(job.out), list_shards(fresh.out), strict=True):
        x, y = read_shard(a), read_shard(b)
        assert all(np.array_equal(x[k], y[k]) for k in x if k != "meta")
    grown = dataclasses.replace(fresh, settings=dataclasses.replace(SETTINGS, episodes=7))
    assert policy_data.main(grown)["episodes"] == 7
    assert shards[0].stat().st_mtime_ns == list_shards(fresh.out)[0].stat().st_mtime_ns


def test_bad_inputs_are_one_line_errors(made, tmp_path):
    job, _ = made
    short = tmp_path / "short.npy"
    np.save(short, np.zeros(7, np.float32))
    with pytest.raises(InvalidInput, match="length"):
        policy_data.main(dataclasses.replace(job, params=short, out=tmp_path / "a"))
    with pytest.raises(MissingFile, match="not found"):
        policy_data.main(dataclasses.replace(job, params=tmp_path / "none.npy", out=tmp_path / "b"))
    with pytest.raises(InvalidInput, match="different \\[collect\\] settings"):
        policy_data.main(dataclasses.replace(job, settings=dataclasses.replace(SETTINGS, sigma=0.1)))
    (tmp_path / "plain").mkdir()
    with pytest.raises(MissingFile, match="dataset.json"):
        policy_data.main(dataclasses.replace(job, include=tmp_path / "plain", out=tmp_path / "c"))
    for bad in ({"sigma": -1.0}, {"obstacle_starts": 2.0}, {"episodes": 0}, {"seed": 2**30}):
        with pytest.raises(InvalidInput):
            dataclasses.replace(SETTINGS, **bad)
    # A second iteration that includes the first must not repeat its episodes.
    chained = dataclasses.replace(job, include=job.out, out=tmp_path / "iter2")
    with pytest.raises(InvalidInput, match="use another --seed"):
        policy_data.main(chained)
    with pytest.raises(InvalidInput, match="length"):  # --policy-hidden 16: another shape
        policy_data.main(dataclasses.replace(chained, policy=PolicyConfig(hidden=16)))


def test_a_folder_that_includes_itself_is_refused(made, tmp_path):
    import json

    job, _ = made
    loop = tmp_path / "loop"
    loop.mkdir()
    (loop / "dataset.json").write_text(json.dumps({"includes": ["."]}))
    with pytest.raises(InvalidInput, match="includes itself"):
        open_dataset(loop)
    for bad in ('{"includes": "../x"}', "[1, 2]", "not json"):
        (loop / "dataset.json").write_text(bad)
        with pytest.raises(InvalidInput, match="dataset.json"):
            open_dataset(loop)


def _staged(path: Path, bundle, stage: str, **extra) -> Path:
    nets = (bundle.vae, bundle.state_model, bundle.obs_model, bundle.policy_inputs)
    save_bundle(bundle.preset, nets, {"stage": stage, "trained": True, **extra}, path)
    return path


def test_train_models_init_fine_tunes_and_keeps_the_input_scaling(made, tiny_bundle_path, tmp_path):
    job, _ = made
    base = load_bundle(tiny_bundle_path)
    vae = _staged(tmp_path / "vae.pt", base, "vae")
    init = _staged(tmp_path / "init.pt", base, "complete",
                   vae_bundle_sha256=load_bundle(vae).sha256)
    preset = tiny_preset()
    preset = dataclasses.replace(preset, train=dataclasses.replace(preset.train, model_epochs=1))
    out = tmp_path / "tuned.pt"
    train_models.main(train_models.TrainModelsJob(preset, job.out, vae, out, progress=False,
                                                  init=init))
    tuned, start = load_bundle(out), load_bundle(init)
    assert tuned.provenance["models_fine_tuned_from"] == start.sha256
    for name in ("state_model", "obs_model"):
        a, b = getattr(tuned, name), getattr(start, name)
        assert torch.equal(a.x_shift, b.x_shift) and torch.equal(a.delta_scale, b.delta_scale)
        assert not torch.equal(a.lstm.weight_hh_l0, b.lstm.weight_hh_l0)  # it did train
    assert torch.equal(tuned.policy_inputs.shift, start.policy_inputs.shift)
    other = _staged(tmp_path / "other.pt", base, "complete", vae_bundle_sha256="0" * 64)
    with pytest.raises(InvalidInput, match="another VAE"):
        train_models.main(train_models.TrainModelsJob(preset, job.out, vae, out, progress=False,
                                                      init=other))
    with pytest.raises(InvalidInput, match="not a complete bundle"):
        train_models.main(train_models.TrainModelsJob(preset, job.out, vae, out, progress=False,
                                                      init=vae))


def test_train_models_init_without_vae_uses_the_init_bundles_own_vae(made, tiny_bundle_path, tmp_path):
    """A model iteration on a committed bundle (no VAE stage on disk) trains the same models as
    one given the VAE stage, and the new bundle still names that VAE stage."""
    job, _ = made
    base = load_bundle(tiny_bundle_path)
    vae = _staged(tmp_path / "vae.pt", base, "vae")
    vae_sha = load_bundle(vae).sha256
    init = _staged(tmp_path / "init.pt", base, "complete", vae_bundle_sha256=vae_sha)
    preset = tiny_preset()
    preset = dataclasses.replace(preset, train=dataclasses.replace(preset.train, model_epochs=1))
    given, own = tmp_path / "given.pt", tmp_path / "own.pt"
    for vae_path, out in ((vae, given), (None, own)):
        train_models.main(train_models.TrainModelsJob(preset, job.out, vae_path, out,
                                                      progress=False, init=init))
    a, b = load_bundle(given), load_bundle(own)
    assert b.provenance["vae_bundle_sha256"] == vae_sha == a.provenance["vae_bundle_sha256"]
    for name in ("vae", "state_model", "obs_model"):
        sa, sb = getattr(a, name).state_dict(), getattr(b, name).state_dict()
        assert all(torch.equal(sa[k], sb[k]) for k in sa)
    with pytest.raises(InvalidInput, match="--vae .* or --init"):
        train_models.main(train_models.TrainModelsJob(preset, job.out, None, own, progress=False))


def test_cli_missing_params_is_one_line_exit_2(made, tmp_path):
    from test_bundle import dualm

    job, _ = made
    r = dualm("collect-policy", "--bundle", str(job.bundle), "--params", str(tmp_path / "no.npy"),
              "--out", str(tmp_path / "o"), "--include", str(job.include), "--workers", "1")
    assert r.returncode == 2 and r.stderr.strip().count("\n") == 0, r.stderr
    assert "no.npy" in r.stderr and "Traceback" not in r.stderr


def test_a_grown_data_set_keeps_the_vae_split_and_splits_the_new_episodes_alike(made):
    job, _ = made
    random, both = open_dataset(job.include), open_dataset(job.out)
    cfg = tiny_preset().train
    train, val = split_episodes(random.n_episodes, cfg.val_fraction, cfg.seed)
    seen = {"dataset": {"episodes": random.n_episodes,
                        "val_episode_ids": random.episode_ids[val].tolist()}}
    t2, v2 = train_models.split_like_the_vae(both, seen, cfg)
    assert set(v2[v2 < random.n_episodes]) == set(val.tolist())  # the VAE's side, kept
    assert set(t2[t2 < random.n_episodes]) == set(train.tolist())
    assert len(v2[v2 >= random.n_episodes]) >= 1 and not set(t2) & set(v2)
    assert sorted([*t2, *v2]) == list(range(both.n_episodes))
    same = train_models.split_like_the_vae(random, seen, cfg)  # the VAE's own data: its split
    assert np.array_equal(same[0], train) and np.array_equal(same[1], val)


def test_a_recording_engine_keeps_every_frame_of_a_policy_that_holds_its_actions(tiny_bundle_path):
    """With ``action_repeat`` the engine looks only on decision steps; a recording engine keeps
    every step's frame (the dual models train on single steps), and the actions come in pairs."""
    from dualm.worker.engine import EpisodeTask, RolloutEngine

    bundle = load_bundle(tiny_bundle_path)
    policy = PolicyConfig(action_repeat=2)
    params = (np.random.default_rng(5).normal(size=policy_param_count(policy, bundle)) * 0.3).astype(np.float32)
    engine = policy_data.recording_engine(bundle, policy, 1, SETTINGS)
    engine.submit(EpisodeTask(0, params, 77))
    while engine.live:
        engine.step()
    tape = engine.tapes[0]
    actions, images = np.stack(tape["actions"]), np.stack(tape["images"])
    assert len(images) == len(actions) + 1 == tape["result"].steps + 1
    env = make_env(bundle.preset.env)
    obs, _ = env.reset(seed=77)
    for t, a in enumerate(actions):
        if t % 2:
            assert np.array_equal(a, actions[t - 1])  # held for its second step
        obs, *_ = env.step(a)
        assert np.array_equal(obs["image"], images[t + 1]), t
    plain = RolloutEngine(bundle, policy, slots=1, early_stop_steps=SETTINGS.early_stop_steps,
                          max_episode_steps=SETTINGS.max_steps)
    result, = plain.run([EpisodeTask(0, params, 77)])
    assert (result.steps, result.episode_return) == (tape["result"].steps, tape["result"].episode_return)
