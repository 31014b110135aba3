"""`dualm collect-policy`: episodes of an evolved policy, for retraining the dual models on them.

Algorithm 1 trains the state and observation models once, on random-policy data (step 1). Random
walkers fall within about 80 steps, so the models have never seen what an evolved walker sees:
hundreds of steps at walking pace, and obstacles met on foot. World Models (Ha & Schmidhuber,
2018) iterate instead: collect with the current controller, retrain the models, evolve again.
This command is that iteration's first step (a deviation from the paper, off unless run):

    dualm collect-policy --bundle B --params mean.npy --include data/fast --out data/fast-iter1
    dualm train-models --data data/fast-iter1 --vae runs/pretrain-fast/vae.pt --out B2
    dualm train-models --data data/fast-iter1 --init B --out B2   (fine-tune; B's own VAE)
    python benchmarks/learning_study.py --bundle B2 --x0 mean.npy ...   (or evolve from zeros)

Episode i runs the candidate ``params + sigma * N(0, I)`` (the search distribution around the
evolved mean, seeded by ``seed + i``) on training terrain ``seed + i`` through the rollout engine,
under the training rules (early stop, step cap), so the data show what evolution explores. The
new folder *includes* the random data by reference (``dataset.json``'s ``includes``): opening it
yields the included episodes first, then its own, so one ``--data`` trains on both.
"""

from __future__ import annotations

import argparse
import json
import os
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np
from tqdm import tqdm

from dualm.common.config import PolicyConfig
from dualm.common.errors import InvalidInput, MissingFile
from dualm.common.options import POLICY_FLAGS, add_flags, given
from dualm.common.run_dir import file_sha256, load_params
from dualm.common.seeds import HELD_OUT_BIT
from dualm.pretrain.collect import (
    claim_folder,
    coverage_summary,
    format_coverage,
    frames_in_view,
    run_shards,
)
from dualm.pretrain.shards import (
    COVERAGE,
    FORMAT,
    MANIFEST,
    VERSION,
    Episode,
    dataset_shards,
    pack_shard,
    read_manifest,
    read_shard_summary,
    shard_name,
    write_json,
    write_shard,
)

EPISODE_ID_BASE = 1_000_000
"""Policy episodes are numbered from here, so their ids never meet the random data's."""
POLICY_KIND = "evolved"
"""``episode_policies`` entry of a policy episode (the random ones: uniform / ou / net)."""


@dataclass(frozen=True)
class PolicyDataSettings:
    """What a `dualm collect-policy` folder holds; stored in its ``dataset.json``."""

    episodes: int = 256
    """Episodes to collect."""
    sigma: float = 0.2
    """Std of the per-episode parameter perturbation around ``params`` (0: the policy itself)."""
    seed: int = 500_000
    """Episode i uses terrain and perturbation seed ``seed + i`` (a training-stream seed)."""
    obstacle_starts: float = 0.0
    """Share of episodes started on the grass just before an obstacle (``start="obstacle"``)."""
    early_stop_steps: int = 100
    """End an episode after this many steps without forward progress (0: never)."""
    max_steps: int = 2000
    """Step cap per episode."""
    episodes_per_shard: int = 8
    """Episodes per shard, all run at once in one engine (one slot each)."""

    def __post_init__(self) -> None:
        if self.episodes <= 0 or self.episodes_per_shard <= 0 or self.max_steps <= 0:
            raise InvalidInput("collect-policy: --episodes, --per-shard and --max-steps must be positive")
        if not (np.isfinite(self.sigma) and self.sigma >= 0):
            raise InvalidInput(f"collect-policy: --sigma must be a finite number >= 0, got {self.sigma}")
        if not 0.0 <= self.obstacle_starts <= 1.0:
            raise InvalidInput(f"collect-policy: --obstacle-starts must be in [0, 1], got {self.obstacle_starts}")
        if self.early_stop_steps < 0:
            raise InvalidInput("collect-policy: --early-stop-steps must be >= 0")
        if not (self.seed >= 0 and self.seed + self.episodes <= HELD_OUT_BIT):
            raise InvalidInput("collect-policy: seeds must stay in the training stream "
                               f"[0, {HELD_OUT_BIT}) (--seed {self.seed})")


@dataclass(frozen=True)
class PolicyDataJob:
    bundle: Path
    """The model bundle the policy was evolved with (its VAE and LSTMs drive the rollout)."""
    params: Path
    """``.npy`` policy parameters (a run's CMA mean, say)."""
    out: Path
    include: Path | None
    """A data folder whose episodes the new one includes (the random-policy data), or None."""
    settings: PolicyDataSettings
    workers: int = 1
    progress: bool = True
    policy: PolicyConfig | None = None
    """The policy network the parameters were evolved for (kind, width, input scaling; default:
    the bundle preset's): a run's ``run.json`` ``policy`` section."""


def candidate(params: np.ndarray, sigma: float, seed: int) -> np.ndarray:
    """The policy of one episode: ``params`` plus seeded Gaussian noise of std ``sigma``."""
    noise = np.random.default_rng(seed).standard_normal(params.shape)
    return (params + sigma * noise).astype(np.float32)


def episode_start(settings: PolicyDataSettings, seed: int) -> str:
    draw = np.random.default_rng([seed, 1]).random()
    return "obstacle" if draw < settings.obstacle_starts else "pad"


# --------------------------------------------------------------------------------- recording
def recording_engine(bundle, policy: PolicyConfig | None, slots: int, settings: PolicyDataSettings):
    """A rollout engine that also keeps every observation, action and reward of its episodes."""
    from dualm.worker.engine import RolloutEngine

    class RecordingEngine(RolloutEngine):
        OBSERVE_EVERY_STEP = True  # the dual models train on every step's frame
        def __init__(self) -> None:
            super().__init__(bundle, policy, slots=slots,
                             early_stop_steps=settings.early_stop_steps or None,
                             max_episode_steps=settings.max_steps)
            self.tapes: dict[int, dict[str, list]] = {}

        def _start(self, row, task):
            row = super()._start(row, task)
            self.tapes[row] = {"states": [self._state[row].copy()], "images": [self._image[row].copy()],
                               "hull_x": [self.envs[row].hull_x], "actions": [], "rewards": []}
            return row

        def _env_step(self, row, action):
            slot = self._slots[row]
            assert slot is not None
            before = slot.episode_return
            result = super()._env_step(row, action)
            tape = self.tapes[row]
            tape["actions"].append(np.asarray(action, np.float32).copy())
            tape["rewards"].append(slot.episode_return - before)  # the slot object outlives the episode
            tape["states"].append(self._state[row].copy())
            tape["images"].append(self._image[row].copy())
            tape["hull_x"].append(self.envs[row].hull_x)
            if result is not None:
                tape["result"] = result
            return result

    return RecordingEngine()


def episode_id(settings: PolicyDataSettings, i: int) -> int:
    """Episode i's id: its seed offset past the random data's ids (folders of an iteration chain
    that use other ``--seed`` ranges never share an id)."""
    return EPISODE_ID_BASE + settings.seed + i


def run_shard(bundle, policy: PolicyConfig | None, params: np.ndarray, settings: PolicyDataSettings,
              ids: range) -> tuple[list[Episode], np.ndarray]:
    """The episodes ``ids`` (0-based within the folder), all at once, one engine slot each;
    and the frames with each terrain kind in view."""
    from dualm.common.env import END_X
    from dualm.worker.engine import EpisodeTask

    engine = recording_engine(bundle, policy, len(ids), settings)
    rows = {}
    for i in ids:
        seed = settings.seed + i
        task = EpisodeTask(i, candidate(params, settings.sigma, seed), seed, episode_start(settings, seed))
        rows[i] = engine.submit(task)
    while engine.live:
        engine.step()
    kinds = bundle.preset.env.terrain_kinds
    episodes, frames = [], np.zeros(len(kinds), np.int64)
    for i in ids:
        tape = engine.tapes[rows[i]]
        result = tape["result"]
        hull_x = np.asarray(tape["hull_x"], np.float32)
        episodes.append(Episode(
            states=np.stack(tape["states"]), images=np.stack(tape["images"]), hull_x=hull_x,
            actions=np.stack(tape["actions"]), rewards=np.asarray(tape["rewards"], np.float32),
            terminated=bool(result.fell or result.max_x > END_X),  # the env's own rule
            episode_id=episode_id(settings, i), seed=settings.seed + i, policy=POLICY_KIND,
            start_x=float(hull_x[0]),
        ))
        # the slot's env still holds the episode's course
        frames += frames_in_view(engine.envs[rows[i]].course, hull_x, kinds)
    return episodes, frames


# ------------------------------------------------------------------------------------- shards
@dataclass(frozen=True)
class _ShardTask:
    index: int
    ids: tuple[int, ...]
    job: PolicyDataJob

    @property
    def path(self) -> Path:
        return self.job.out / shard_name(self.index)


def _collect_shard(task: _ShardTask) -> int:
    from dualm.common.bundle import load_bundle

    bundle = load_bundle(task.job.bundle)
    params = load_params(task.job.params)
    episodes, frames = run_shard(bundle, task.job.policy, params, task.job.settings,
                                 range(task.ids[0], task.ids[-1] + 1))
    write_shard(task.path, pack_shard(episodes, bundle.preset.env.terrain_kinds, frames))
    return len(episodes)


def manifest(job: PolicyDataJob, bundle, policy: PolicyConfig) -> dict:
    """``dataset.json``: what made the episodes (all but their count, so the folder can grow)."""
    include = None if job.include is None else os.path.relpath(job.include.resolve(), job.out.resolve())
    settings = {k: v for k, v in asdict(job.settings).items() if k != "episodes"}
    return json.loads(json.dumps({
        "format": FORMAT, "version": VERSION, "env": bundle.preset.to_dict()["env"],
        "collect": {"source": "policy", **settings, "policy": asdict(policy),
                    "bundle_sha256": bundle.sha256, "params_sha256": file_sha256(job.params)},
        "includes": [] if include is None else [include],
    }))


def _check_include(job: PolicyDataJob, bundle) -> None:
    """The included folder is collected data of the bundle's env, whose episode ids the new
    episodes do not repeat (a chained iteration must use another ``--seed`` range)."""
    if job.include is None:
        return
    if not (job.include / MANIFEST).is_file():
        raise MissingFile(f"--include {job.include}: no {MANIFEST} (not a `dualm collect` folder)")
    if read_manifest(job.include).get("env") != json.loads(json.dumps(bundle.preset.to_dict()["env"])):
        raise InvalidInput(f"--include {job.include} was collected with other [env] settings "
                           "than the bundle")
    s = job.settings
    new = {episode_id(s, i) for i in range(s.episodes)}
    for shard in dataset_shards(job.include):
        if new.intersection(read_shard_summary(shard)["episode_ids"].tolist()):
            raise InvalidInput(f"--include {job.include} already holds policy episodes of seeds "
                               f"{s.seed}..{s.seed + s.episodes - 1}; use another --seed")


def _complete(task: _ShardTask) -> bool:
    if not task.path.is_file():
        return False
    try:
        ids = read_shard_summary(task.path)["episode_ids"]
    except InvalidInput:
        return False
    return tuple(int(i) for i in ids) == tuple(episode_id(task.job.settings, i) for i in task.ids)


def main(job: PolicyDataJob) -> dict:
    """Collect (or finish collecting) the policy episodes; returns their summary."""
    from dualm.common.bundle import load_bundle
    from dualm.common.policy import check_params, policy_shape

    if job.workers < 1:
        raise InvalidInput(f"--workers must be at least 1, got {job.workers}")
    bundle = load_bundle(job.bundle)
    policy = job.policy or bundle.preset.policy
    try:
        check_params(load_params(job.params), policy_shape(policy, bundle.preset))
    except ValueError as exc:
        raise InvalidInput(f"{job.params}: {exc}") from None
    _check_include(job, bundle)
    job.out.mkdir(parents=True, exist_ok=True)
    claim_folder(job.out, manifest(job, bundle, policy),
                 ("format", "version", "env", "collect", "includes"))
    s, per = job.settings, job.settings.episodes_per_shard
    tasks = [_ShardTask(k, tuple(range(k * per, min((k + 1) * per, s.episodes))), job)
             for k in range(-(-s.episodes // per))]
    todo = [t for t in tasks if not _complete(t)]
    with tqdm(total=s.episodes, initial=s.episodes - sum(len(t.ids) for t in todo), unit="ep",
              desc="collect-policy", disable=None if job.progress else True) as bar:
        for n in run_shards(_collect_shard, todo, job.workers):
            bar.update(n)
    summary = coverage_summary(tasks)
    lengths = np.concatenate([read_shard_summary(t.path)["episode_lengths"] for t in tasks])
    summary.update(mean_length=round(float(lengths.mean()), 1), max_length=int(lengths.max()))
    write_json(job.out / COVERAGE, summary)
    return summary


# -------------------------------------------------------------------------------------- the CLI
def add_arguments(p: argparse.ArgumentParser) -> None:
    d = PolicyDataSettings()
    p.add_argument("--bundle", type=Path, required=True, help="model bundle the policy runs with")
    p.add_argument("--params", type=Path, required=True, help="policy parameters (.npy)")
    p.add_argument("--out", type=Path, required=True, help="new data folder")
    p.add_argument("--include", type=Path, default=None,
                   help="data folder whose episodes the new one includes (the random-policy data)")
    p.add_argument("--episodes", type=int, default=d.episodes)
    p.add_argument("--sigma", type=float, default=d.sigma,
                   help=f"parameter noise per episode (default {d.sigma})")
    p.add_argument("--seed", type=int, default=d.seed)
    p.add_argument("--obstacle-starts", type=float, default=d.obstacle_starts)
    p.add_argument("--early-stop-steps", type=int, default=d.early_stop_steps)
    p.add_argument("--max-steps", type=int, default=d.max_steps)
    p.add_argument("--per-shard", type=int, default=d.episodes_per_shard)
    p.add_argument("--workers", type=int, default=os.cpu_count() or 1)
    p.add_argument("--no-progress", action="store_true")
    add_flags(p, POLICY_FLAGS)  # the run's own --policy, --policy-hidden, --standardise-inputs


def run(args: argparse.Namespace) -> int:
    from dualm.common.bundle import load_bundle

    settings = PolicyDataSettings(args.episodes, args.sigma, args.seed, args.obstacle_starts,
                                  args.early_stop_steps, args.max_steps, args.per_shard)
    over = given(args, POLICY_FLAGS).get("policy", {})
    policy = replace(load_bundle(args.bundle).preset.policy, **over) if over else None
    job = PolicyDataJob(args.bundle, args.params, args.out, args.include, settings, args.workers,
                        progress=not args.no_progress, policy=policy)
    s = main(job)
    print(f"collected into {args.out}: {s['episodes']} policy episodes, mean length "
          f"{s['mean_length']} steps; {format_coverage(s)}"
          + (f"; includes {args.include}" if args.include else ""))
    return 0
