"""Steps/s of DualMWalker-v0 against gymnasium's physics-only walker, in one run (ratios matter).

    python benchmarks/env_throughput.py [--steps N] [--repeats R]

Prints steps/s of gymnasium's BipedalWalkerHardcore-v3 without rendering (the physics ceiling),
DualMWalker-v0 at 250x600 and at 64x160, and each one's ratio to the ceiling. The three are
interleaved over R repeats and the best repeat of each is kept, so load on this shared machine
hits all three alike. Actions are a fixed seeded random sequence; episodes restart on termination.
"""

from __future__ import annotations

import argparse
import time

import gymnasium as gym
import numpy as np

from dualm.common.env import DualMWalker


def steps_per_second(env, actions: np.ndarray, seed: int = 0) -> float:
    env.reset(seed=seed)
    episode = 0
    start = time.perf_counter()
    for a in actions:
        _, _, terminated, truncated, _ = env.step(a)
        if terminated or truncated:
            episode += 1
            env.reset(seed=seed + episode)
    return len(actions) / (time.perf_counter() - start)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=3000)
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    actions = np.random.default_rng(0).uniform(-1, 1, (args.steps, 4)).astype(np.float32)
    envs = {
        "BipedalWalkerHardcore-v3 physics only": gym.make("BipedalWalkerHardcore-v3").unwrapped,
        "DualMWalker-v0 250x600 (paper)": DualMWalker(image_shape=(250, 600)),
        "DualMWalker-v0 64x160 (fast)": DualMWalker(image_shape=(64, 160)),
    }
    best = dict.fromkeys(envs, 0.0)
    for _ in range(args.repeats):
        for name, env in envs.items():
            best[name] = max(best[name], steps_per_second(env, actions))
    ceiling = best["BipedalWalkerHardcore-v3 physics only"]
    for name, rate in best.items():
        print(f"{name:40s} {rate:8.0f} steps/s   {rate / ceiling:5.2f}x physics-only")


if __name__ == "__main__":
    main()
