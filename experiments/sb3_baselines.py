"""The PPO and TD3 baselines of Table I, from stable-baselines3 (the optional ``baselines`` extra).

Section IV.A: "image first passes through layers of convolution networks, structure of this part
are the same as encoder in VAE. And then we concatenate output of CNNs with state and input them
into two layer of fully connected network which are identical with our policy network." So:

* :class:`EncoderAndState` -- a ``BaseFeaturesExtractor``: the VAE encoder's conv stages (same
  channels, kernels, strides and padding as ``common/vae.py``, ReLU after each) and its linear
  head to N_z features, trained from scratch, concatenated with the 14 state values;
* the actor is then ``net_arch`` ``pi=[hidden]`` with tanh: the same two fully connected layers
  (N_s + N_z -> 32 -> 4) as the "Control with S and O" policy. The value function (PPO) and the
  critics (TD3) keep stable-baselines3's default widths: the paper fixes only the policy.

Training runs on the gymnasium env directly (``DualMWalker``, vectorised across the cores), with
the same terrain distribution as evolution; budgets are counted in finished episodes
(:class:`EpisodeBudget`). A trained model is scored by ``dualm evaluate --sb3 MODEL.zip``.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import partial
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch
from gymnasium import spaces
from torch import nn

from dualm.common.config import Preset
from dualm.common.device import resolve_device
from dualm.common.env import DualMWalker, make_env
from dualm.common.errors import InvalidInput, MissingFile
from dualm.common.vae import _padding, stage_sizes
from dualm.worker.engine import PROGRESS_EPS

METHODS = ("ppo", "td3")


def _require_sb3():
    try:
        import stable_baselines3
    except ImportError:  # the optional extra
        raise InvalidInput("the PPO/TD3 baselines need stable-baselines3: "
                         "pip install 'dualm-control[baselines]'") from None
    return stable_baselines3


def features_extractor_class():
    """:class:`EncoderAndState`, defined on first use so that importing this module does not
    need stable-baselines3."""
    from stable_baselines3.common.torch_layers import BaseFeaturesExtractor

    class EncoderAndState(BaseFeaturesExtractor):
        """{"state": [B, 14], "image": [B, H, W] uint8} -> [B, 14 + N_z]: the VAE encoder's layers
        (from scratch) on the image, concatenated with the state."""

        def __init__(self, observation_space: spaces.Dict, encoder: tuple, n_z: int):
            image_shape, state_shape = observation_space["image"].shape, observation_space["state"].shape
            assert image_shape is not None and state_shape is not None
            h, w = image_shape
            n_state = state_shape[0]
            super().__init__(observation_space, features_dim=n_state + n_z)
            channels = [1, *(c for c, _, _ in encoder)]
            layers: list[nn.Module] = []
            for i, (c, k, s) in enumerate(encoder):
                layers += [nn.Conv2d(channels[i], c, k, s, _padding(k, s)), nn.ReLU()]
            bottom = stage_sizes((h, w), encoder)[-1]
            layers += [nn.Flatten(), nn.Linear(channels[-1] * bottom[0] * bottom[1], n_z)]
            self.cnn = nn.Sequential(*layers)

        def forward(self, obs: dict[str, torch.Tensor]) -> torch.Tensor:
            image = obs["image"].float().unsqueeze(1) * (1.0 / 255.0)
            return torch.cat([obs["state"].float(), self.cnn(image)], dim=1)

    return EncoderAndState


@dataclass(frozen=True)
class BaselineConfig:
    """One SB3 training run."""

    method: str
    """``ppo`` or ``td3``."""
    preset: Preset
    """Env (image size, terrain), encoder layers and the policy width come from here."""
    seed: int = 0
    n_envs: int = 2
    """Vectorised envs (one process each)."""
    device: str = "auto"
    """``auto`` (CUDA when present), ``cpu`` or ``cuda``."""
    buffer_size: int = 100_000
    """TD3 replay buffer (transitions of two 64x160 images each: ~2 GB at this size)."""
    max_episode_steps: int | None = None
    """Training episode cap (None: the env's limit); evaluation always runs full episodes."""
    td3_train_every: int = 4
    """TD3: env steps per gradient step (1 is the usual ratio; a CPU-time compromise here)."""
    early_stop_steps: int = 0
    """End a training episode after this many steps without forward progress (0: never): the
    rule the CMA-ES methods' training episodes end by, so that an "episode" of the budget is
    the same thing for every method. Truncation, not termination: the value is bootstrapped."""

    def __post_init__(self) -> None:
        if self.method not in METHODS:
            raise InvalidInput(f"baseline method must be one of {METHODS}, got {self.method!r}")


class StallStop(gym.Wrapper):
    """Truncates an episode after ``steps`` steps without new forward progress (more than
    ``PROGRESS_EPS`` past the furthest x so far): the rollout engine's early-stop rule."""

    def __init__(self, env: gym.Env, steps: int):
        super().__init__(env)
        self.steps = steps
        self._best_x, self._stalled = 0.0, 0

    def reset(self, **kwargs):
        obs, info = self.env.reset(**kwargs)
        self._best_x, self._stalled = self.env.unwrapped.hull_x, 0
        return obs, info

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        if info["hull_x"] > self._best_x + PROGRESS_EPS:
            self._best_x, self._stalled = info["hull_x"], 0
        else:
            self._stalled += 1
        return obs, reward, terminated, truncated or self._stalled >= self.steps, info


def make_vec_env(cfg: BaselineConfig):
    from stable_baselines3.common.env_util import make_vec_env as sb3_make_vec_env
    from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv

    env_cfg = cfg.preset.env
    kwargs = {"image_shape": env_cfg.image_shape, "terrain": env_cfg.terrain,
              "stumps": env_cfg.stumps,
              "max_episode_steps": cfg.max_episode_steps or env_cfg.max_episode_steps}
    vec_cls = SubprocVecEnv if cfg.n_envs > 1 else DummyVecEnv
    # The stall rule goes inside SB3's Monitor, so that its episode records end where ours do.
    env_id = partial(_stall_stopped, cfg.early_stop_steps) if cfg.early_stop_steps else DualMWalker
    # make_vec_env seeds env i with seed + i (a training-half seed); its auto-resets then draw
    # fresh terrains from the training half of the seed space (DualMWalker._walker_seed), so
    # the baselines never train on a held-out terrain either.
    return sb3_make_vec_env(env_id, n_envs=cfg.n_envs, seed=cfg.seed, env_kwargs=kwargs,
                            vec_env_cls=vec_cls)


def _stall_stopped(steps: int, **env_kwargs) -> gym.Env:
    return StallStop(DualMWalker(**env_kwargs), steps)


def build_model(cfg: BaselineConfig, env) -> Any:
    sb3 = _require_sb3()
    p = cfg.preset
    policy_kwargs: dict[str, Any] = {
        "features_extractor_class": features_extractor_class(),
        "features_extractor_kwargs": {"encoder": p.vae.encoder, "n_z": p.vae.n_z},
        "activation_fn": nn.Tanh,
    }
    device = resolve_device(cfg.device)
    # the actor has the evolved policy's layer; a linear policy (hidden = 0) has none
    pi = [p.policy.hidden] if p.policy.hidden else []
    if cfg.method == "ppo":
        # rl-baselines3-zoo's BipedalWalkerHardcore-v3 PPO settings, at this machine's env count.
        policy_kwargs["net_arch"] = {"pi": pi, "vf": [64, 64]}
        return sb3.PPO("MultiInputPolicy", env, n_steps=2048, batch_size=64, n_epochs=10,
                       gamma=0.99, gae_lambda=0.95, ent_coef=0.001, learning_rate=2.5e-4,
                       clip_range=0.2, policy_kwargs=policy_kwargs, seed=cfg.seed,
                       device=device, verbose=0)
    from stable_baselines3.common.noise import NormalActionNoise

    policy_kwargs["net_arch"] = {"pi": pi, "qf": [400, 300]}
    noise = NormalActionNoise(np.zeros(4), 0.1 * np.ones(4))
    # The TD3 paper's batch of 100 and, for CPU time only, one gradient step per
    # ``td3_train_every`` env steps: a step through the image CNNs of the actor, both critics
    # and their targets costs ~0.1 s on one core (measured), 45 hours for 1,500 episodes at 1:1.
    return sb3.TD3("MultiInputPolicy", env, buffer_size=cfg.buffer_size, learning_starts=10_000,
                   batch_size=100, gamma=0.99, learning_rate=1e-3, action_noise=noise,
                   train_freq=cfg.td3_train_every, gradient_steps=1, policy_kwargs=policy_kwargs,
                   seed=cfg.seed, device=device, verbose=0)


def episode_budget_callback(budget: int, on_episode=None):
    """An SB3 callback that stops training after ``budget`` finished episodes (over all envs);
    ``on_episode(episodes, env_steps)`` is called after each one."""
    from stable_baselines3.common.callbacks import BaseCallback

    class EpisodeBudget(BaseCallback):
        def __init__(self):
            super().__init__()
            self.episodes = 0

        def _on_step(self) -> bool:
            for done in self.locals["dones"]:
                if done:
                    self.episodes += 1
                    if on_episode is not None:
                        on_episode(self.episodes, self.num_timesteps)
                    if self.episodes >= budget:
                        return False
            return True

    return EpisodeBudget()


def train(cfg: BaselineConfig, budget_episodes: int, model=None, on_episode=None):
    """Train (or continue ``model``) until ``budget_episodes`` more episodes have finished."""
    torch.set_num_threads(cfg.n_envs)  # a core per env, as the evolution workers have
    env = make_vec_env(cfg)
    try:
        if model is None:
            model = build_model(cfg, env)
        else:
            model.set_env(env)
        callback = episode_budget_callback(budget_episodes, on_episode)
        model.learn(total_timesteps=10**9, callback=callback, reset_num_timesteps=False)
        return model, callback.episodes
    finally:
        env.close()


def load(path: str | Path, method: str, device: str = "cpu"):
    sb3 = _require_sb3()
    path = Path(path)
    if not path.is_file():
        raise MissingFile(f"SB3 model not found: {path}")
    cls = {"ppo": sb3.PPO, "td3": sb3.TD3}[method]
    try:
        return cls.load(path, device=resolve_device(device))
    except (ValueError, KeyError, RuntimeError, OSError) as exc:
        raise InvalidInput(f"{path} is not a stable-baselines3 {method.upper()} model ({exc})") from None


def held_out_episodes(model, env_cfg, seeds) -> list[dict]:
    """Full episodes of the deterministic SB3 policy on ``seeds``, in the shape of
    ``worker.evaluate``'s episode records."""
    from dualm.worker.evaluate import play_episode

    env = make_env(env_cfg)
    out = [play_episode(env, seed, lambda obs: model.predict(obs, deterministic=True)[0])
           for seed in seeds]
    env.close()
    return out
