"""`dualm collect`: random-policy episodes into compressed shards (Algorithm 1, step 1).

Section III.C asks that the random policy make the agent "experience as many states as possible and
get as many kinds of observations as possible". Uniform random torques barely leave the start pad,
so each episode draws one of several random policies pi(phi) (``CollectConfig.policies``):

- ``uniform``: i.i.d. actions in [-1, 1]^4;
- ``ou``: temporally correlated noise (an AR(1) / discretised Ornstein-Uhlenbeck process), which
  swings the legs long enough to move the hull;
- ``net``: a randomly initialised two-layer tanh network on the state, plus a little noise -- the
  paper's literal "random policy pi (parameters phi)" and a source of rhythmic gaits.

A share ``random_start_fraction`` of the episodes starts just before a randomly chosen obstacle of
its course, so the camera sees stairs and pits that a random walker never reaches on foot.

Episode i depends only on ``collect.seed + i``, so the data do not depend on the number of worker
processes. Shard k holds episodes [kE, (k+1)E); a shard that exists and holds exactly those
episodes is kept, so an interrupted collection resumes where it stopped. The shard layout is
documented in :mod:`dualm.pretrain.shards`.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import sys
from collections import Counter
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import TypeVar

import numpy as np
from tqdm import tqdm

from dualm.common import env as env_module
from dualm.common.cli import add_config_arguments
from dualm.common.config import CollectConfig, Preset, resolve
from dualm.common.errors import InvalidInput
from dualm.pretrain import override
from dualm.pretrain.shards import (
    COVERAGE,
    FORMAT,
    MANIFEST,
    VERSION,
    Episode,
    list_shards,
    pack_shard,
    read_manifest,
    read_shard_summary,
    shard_name,
    write_json,
    write_shard,
)

T = TypeVar("T")
R = TypeVar("R")

START_BEFORE = env_module.START_BEFORE
VIEW_WIDTH = env_module.VIEW_W / env_module.bw.SCALE
"""World units across the camera's view (600 px at 30 px per unit)."""
VIEW_LEFT = VIEW_WIDTH / 5
"""The camera keeps the hull 1/5 of the view from its left edge (gymnasium's scroll rule)."""


@dataclass(frozen=True)
class CollectJob:
    """What one `dualm collect` run does."""

    preset: Preset
    """Env config (what is rendered) and collect settings (how many, which policies, seed)."""
    out: Path
    """Data folder; the shards, ``dataset.json`` and ``coverage.json`` go here."""
    workers: int = 1
    """Worker processes, one episode shard at a time each (1: collect in this process)."""
    progress: bool = True
    """Show a tqdm progress bar (episodes) on stderr."""


# ---------------------------------------------------------------------------------- the policies
Policy = Callable[[np.ndarray], np.ndarray]


def uniform_policy(rng: np.random.Generator) -> Policy:
    return lambda state: rng.uniform(-1.0, 1.0, env_module.N_ACTION)


def correlated_noise_policy(rng: np.random.Generator) -> Policy:
    """AR(1) noise a_t = rho a_{t-1} + sqrt(1 - rho^2) sigma eps: stationary std sigma, and a
    correlation time 1 / (1 - rho) of 7 to 50 steps drawn per episode."""
    rho, sigma = rng.uniform(0.86, 0.98), rng.uniform(0.5, 1.0)
    a = rng.uniform(-1.0, 1.0, env_module.N_ACTION)

    def act(state: np.ndarray) -> np.ndarray:
        nonlocal a
        a = rho * a + np.sqrt(1 - rho**2) * sigma * rng.standard_normal(env_module.N_ACTION)
        return np.clip(a, -1.0, 1.0)

    return act


def random_network_policy(rng: np.random.Generator, hidden: int = 16) -> Policy:
    """tanh(W2 tanh(W1 s + b1) + b2) + noise with random weights: a random policy pi(phi)."""
    gain = rng.uniform(0.5, 2.0)
    w1 = rng.standard_normal((hidden, env_module.N_STATE)) * gain / np.sqrt(env_module.N_STATE)
    b1 = rng.standard_normal(hidden) * 0.5
    w2 = rng.standard_normal((env_module.N_ACTION, hidden)) * gain / np.sqrt(hidden)
    b2 = rng.standard_normal(env_module.N_ACTION) * 0.2
    noise = rng.uniform(0.05, 0.3)

    def act(state: np.ndarray) -> np.ndarray:
        a = np.tanh(w2 @ np.tanh(w1 @ state + b1) + b2)
        return np.clip(a + noise * rng.standard_normal(env_module.N_ACTION), -1.0, 1.0)

    return act


POLICY_FACTORIES: dict[str, Callable[[np.random.Generator], Policy]] = {
    "uniform": uniform_policy,
    "ou": correlated_noise_policy,
    "net": random_network_policy,
}


# ----------------------------------------------------------------------------------- one episode
def _start_options(env: env_module.DualMWalker, rng: np.random.Generator, cfg: CollectConfig):
    """Reset options of a random start before a random obstacle, or None for the start pad.

    The three draws happen whatever the outcome, so one episode's choice never shifts another's.
    """
    pick, index, before = rng.random(), rng.random(), rng.uniform(*START_BEFORE)
    course = env.course
    if pick >= cfg.random_start_fraction or not course:
        return None
    _, x = course[int(index * len(course))]
    return {"start_x": x - before}


def collect_episode(env: env_module.DualMWalker, episode_id: int, cfg: CollectConfig) -> Episode:
    """Run episode ``episode_id`` with its seeded random policy, at most ``cfg.max_steps`` steps."""
    seed = cfg.seed + episode_id
    rng = np.random.default_rng(seed)
    kind = cfg.policies[int(rng.integers(len(cfg.policies)))]
    policy = POLICY_FACTORIES[kind](rng)
    obs, _ = env.reset(seed=seed)
    options = _start_options(env, rng, cfg)
    if options is not None:
        obs, _ = env.reset(seed=seed, options=options)  # same seed: the same course
    states, images, xs = [obs["state"]], [obs["image"]], [env.hull_x]
    actions, rewards, terminated = [], [], False
    for _ in range(cfg.max_steps):
        action = policy(obs["state"]).astype(np.float32)
        obs, reward, terminated, truncated, _ = env.step(action)
        states.append(obs["state"])
        images.append(obs["image"])
        xs.append(env.hull_x)
        actions.append(action)
        rewards.append(reward)
        if terminated or truncated:
            break
    return Episode(
        states=np.stack(states), images=np.stack(images), hull_x=np.asarray(xs, np.float32),
        actions=np.stack(actions), rewards=np.asarray(rewards, np.float32),
        terminated=bool(terminated), episode_id=episode_id, seed=seed, policy=kind,
        start_x=float(xs[0]),
    )


def frames_in_view(course: list[tuple[str, float]], hull_x: np.ndarray, kinds: tuple[str, ...]):
    """Frames per terrain kind whose obstacle start x lies in the camera's view of that frame.

    ``grass`` counts the frames with no obstacle in view. Returns counts in the order of ``kinds``.
    """
    left = np.asarray(hull_x, np.float64)[:, None] - VIEW_LEFT
    xs = np.array([x for _, x in course], np.float64)[None, :]
    in_view = (xs >= left) & (xs <= left + VIEW_WIDTH)  # [frames, obstacles]
    names = np.array([k for k, _ in course], dtype=str)
    counts = {k: int(in_view[:, names == k].any(axis=1).sum()) for k in kinds}
    counts["grass"] = int((~in_view.any(axis=1)).sum())
    return [counts.get(k, 0) for k in kinds]


# ------------------------------------------------------------------------------------ one shard
@dataclass(frozen=True)
class ShardTask:
    index: int
    episode_ids: tuple[int, ...]
    preset: Preset
    out: Path

    @property
    def path(self) -> Path:
        return self.out / shard_name(self.index)


def _init_worker() -> None:
    # One worker process per core: each keeps torch and OpenCV to one thread, so P workers use
    # P cores instead of fighting over them.
    import cv2
    import torch

    torch.set_num_threads(1)
    cv2.setNumThreads(1)


def collect_shard(task: ShardTask) -> dict:
    """Collect a shard's episodes and write it atomically; returns its small summary."""
    env = env_module.make_env(task.preset.env)
    kinds = task.preset.env.terrain_kinds
    episodes, frames = [], np.zeros(len(kinds), np.int64)
    try:
        for i in task.episode_ids:
            ep = collect_episode(env, i, task.preset.collect)
            frames += frames_in_view(env.course, ep.hull_x, kinds)
            episodes.append(ep)
    finally:
        env.close()
    write_shard(task.path, pack_shard(episodes, kinds, frames))
    return {"index": task.index, "episodes": len(episodes)}


def plan_shards(preset: Preset, out: Path) -> list[ShardTask]:
    cfg = preset.collect
    ids = range(cfg.episodes)
    per = cfg.episodes_per_shard
    return [
        ShardTask(k, tuple(ids[k * per : (k + 1) * per]), preset, out)
        for k in range((cfg.episodes + per - 1) // per)
    ]


def shard_is_complete(task: ShardTask) -> bool:
    """True when the shard exists and holds exactly the task's episodes (a corrupt one: False)."""
    if not task.path.is_file():
        return False
    try:
        ids = read_shard_summary(task.path)["episode_ids"]
    except ValueError as exc:
        print(f"dualm collect: rewriting {task.path}: {exc}", file=sys.stderr)
        return False
    return tuple(int(i) for i in ids) == task.episode_ids


# ------------------------------------------------------------------------------------- the run
def _manifest(preset: Preset) -> dict:
    collect = {k: v for k, v in preset.to_dict()["collect"].items() if k != "episodes"}
    data = {"format": FORMAT, "version": VERSION, "env": preset.to_dict()["env"], "collect": collect}
    return json.loads(json.dumps(data))  # tuples -> lists, as read back from the file


def check_manifest(out: Path, preset: Preset) -> None:
    """Write ``dataset.json``, or check that an existing one describes the same settings."""
    claim_folder(out, _manifest(preset), ("format", "version", "env", "collect"))


def claim_folder(out: Path, expected: dict, sections: tuple[str, ...]) -> None:
    """Write ``expected`` as ``out``'s manifest, or check that the one there agrees on
    ``sections`` (a resumed collection must add to the same data set)."""
    path = out / MANIFEST
    if path.is_file():
        current = read_manifest(out)
        for section in sections:
            if current.get(section) != expected.get(section):
                raise InvalidInput(
                    f"{out} was collected with different [{section}] settings; "
                    "use another --out or delete the folder"
                )
    elif list_shards(out):
        raise InvalidInput(f"{out} holds shards but no {MANIFEST}; use another --out")
    else:
        write_json(path, expected)


def run_shards(work: Callable[[T], R], todo: list[T], workers: int) -> Iterator[R]:
    """``work(task)`` for every shard task, here or in ``workers`` processes, as they finish."""
    if workers == 1 or len(todo) <= 1:
        _init_worker()
        yield from map(work, todo)
        return
    # spawn: a clean interpreter per worker, safe whatever threads the parent already runs.
    with mp.get_context("spawn").Pool(min(workers, len(todo)), initializer=_init_worker) as pool:
        yield from pool.imap_unordered(work, todo)


def coverage_summary(tasks: list[ShardTask]) -> dict:
    """Frames per terrain kind, episodes per policy and sizes, over the planned shards."""
    frames: Counter[str] = Counter()
    policies: Counter[str] = Counter()
    n_frames = n_episodes = n_bytes = 0
    for task in tasks:
        s = read_shard_summary(task.path)
        frames.update(dict(zip(s["terrain_kinds"].tolist(), s["terrain_frames"].tolist())))
        policies.update(s["episode_policies"].tolist())
        n_frames += int((s["episode_lengths"] + 1).sum())
        n_episodes += len(s["episode_ids"])
        n_bytes += task.path.stat().st_size
    return {
        "episodes": n_episodes,
        "frames": n_frames,
        "frames_per_kind": dict(frames),
        "episodes_per_policy": dict(policies),
        "bytes": n_bytes,
        "bytes_per_1000_frames": round(1000 * n_bytes / max(n_frames, 1)),
    }


def main(job: CollectJob) -> dict:
    """Collect (or finish collecting) the data set; returns and writes the coverage summary."""
    if job.workers < 1:
        raise InvalidInput(f"--workers must be at least 1, got {job.workers}")
    job.out.mkdir(parents=True, exist_ok=True)
    check_manifest(job.out, job.preset)
    tasks = plan_shards(job.preset, job.out)
    todo = [t for t in tasks if not shard_is_complete(t)]
    done = sum(len(t.episode_ids) for t in tasks) - sum(len(t.episode_ids) for t in todo)
    total = job.preset.collect.episodes
    # disable=None: tqdm draws only on a terminal, so a log file gets no carriage-return frames.
    with tqdm(total=total, initial=done, unit="ep", desc="collect",
              disable=None if job.progress else True) as bar:
        for result in run_shards(collect_shard, todo, job.workers):
            bar.update(result["episodes"])
    coverage = coverage_summary(tasks)
    coverage["shards_written"], coverage["shards_kept"] = len(todo), len(tasks) - len(todo)
    write_json(job.out / COVERAGE, coverage)
    return coverage


def format_coverage(c: dict) -> str:
    kinds = ", ".join(f"{k} {v}" for k, v in c["frames_per_kind"].items())
    pols = ", ".join(f"{k} {v}" for k, v in sorted(c["episodes_per_policy"].items()))
    return (f"{c['episodes']} episodes, {c['frames']} frames, {c['bytes'] / 1e6:.1f} MB "
            f"({c['bytes_per_1000_frames'] / 1e6:.2f} MB per 1000 frames); frames with in view: "
            f"{kinds}; policies: {pols}")


# -------------------------------------------------------------------------------------- the CLI
def add_arguments(p: argparse.ArgumentParser) -> None:
    add_config_arguments(p)
    p.add_argument("--out", type=Path, default=None, help="data folder (default data/<preset>)")
    p.add_argument("--workers", type=int, default=os.cpu_count() or 1,
                   help="worker processes (default: one per core)")
    p.add_argument("--episodes", type=int, default=None, help="override collect.episodes")
    p.add_argument("--max-steps", type=int, default=None, help="override collect.max_steps")
    p.add_argument("--seed", type=int, default=None, help="override collect.seed")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")


def run(args: argparse.Namespace) -> int:
    preset = override(
        resolve(args.preset, args.config), "collect",
        episodes=args.episodes, max_steps=args.max_steps, seed=args.seed,
    )
    out = args.out or Path("data") / preset.name
    coverage = main(CollectJob(preset, out, args.workers, progress=not args.no_progress))
    print(f"collected into {out}: {format_coverage(coverage)}")
    print(f"coverage: {out / COVERAGE}")
    return 0
