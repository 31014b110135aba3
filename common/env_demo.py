"""`dualm env-demo`: a few random-action episodes; prints their returns, saves a PNG strip of frames."""

from __future__ import annotations

import argparse
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from dualm.common.cli import add_config_arguments
from dualm.common.config import resolve
from dualm.common.env import make_env
from dualm.common.errors import InvalidInput


@dataclass(frozen=True)
class DemoConfig:
    episodes: int = 3
    """Random-action episodes to run."""
    seed: int = 0
    """Episode i uses seed + i (terrain and actions)."""
    frames: int = 8
    """Frames in the PNG strip (taken evenly from the first episode)."""
    out: Path = Path("runs/env-demo")
    """Folder for the PNG strip."""


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_config_arguments(p)
    p.add_argument("--episodes", type=int, default=DemoConfig.episodes)
    p.add_argument("--seed", type=int, default=DemoConfig.seed)
    p.add_argument("--out", type=Path, default=DemoConfig.out)


def run(args: argparse.Namespace) -> int:
    preset = resolve(args.preset, args.config)
    if args.episodes <= 0:
        raise InvalidInput(f"--episodes must be positive, got {args.episodes}")
    cfg = DemoConfig(episodes=args.episodes, seed=args.seed, out=args.out)
    env = make_env(preset.env)
    rng = np.random.default_rng(cfg.seed)
    frames: list[np.ndarray] = []
    for i in range(cfg.episodes):
        obs, _ = env.reset(seed=cfg.seed + i)
        images, episode_return, done, steps = [obs["image"]], 0.0, False, 0
        while not done:
            obs, reward, terminated, truncated, info = env.step(rng.uniform(-1, 1, 4))
            episode_return += reward
            steps += 1
            done = terminated or truncated
            if i == 0:
                images.append(obs["image"])
        kinds = sorted({k for k, _ in env.course})
        end = "fell" if info["fell"] else "time limit" if truncated else "reached the end"
        print(f"episode {i} seed {cfg.seed + i}: return {episode_return:+.3f} in {steps} steps "
              f"({end}); course: {', '.join(kinds) or 'grass only'}")
        if i == 0:
            picks = np.linspace(0, len(images) - 1, min(cfg.frames, len(images))).astype(int)
            frames = [images[j] for j in picks]
    cfg.out.mkdir(parents=True, exist_ok=True)
    path = cfg.out / f"frames_{preset.name}.png"
    cv2.imwrite(str(path), np.concatenate(frames, axis=0))
    print(f"frame strip ({len(frames)} frames of {preset.env.image_shape}): {path}")
    return 0
