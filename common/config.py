"""Typed, frozen configuration records and the named presets (`paper`, `fast`).

A preset is a TOML file with one table per section (``[env]``, ``[vae]``, ...). Every entry point
takes ``--preset NAME`` or ``--config FILE``; unknown sections or keys, wrong types and out-of-range
values raise :class:`ConfigError` with a one-line message naming the offending entry.
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any, get_args, get_origin, get_type_hints

from dualm.common.errors import InvalidInput

TERRAIN_KINDS = ("grass", "stairs_up", "stairs_down", "pit", "stump")
"""Every terrain kind the course generator knows. The paper's set is all but ``stump``."""

PAPER_TERRAIN = ("grass", "stairs_up", "stairs_down", "pit")

ENCODER_RUNTIMES = ("torch", "onnxruntime")
"""How rollouts run the encoder's convolutions (``VAEConfig.runtime``); training is torch always."""

COLLECT_POLICIES = ("uniform", "ou", "net")
"""The random policies data collection can mix (see CollectConfig.policies)."""
BASE_GAITS = ("none", "heuristic", "gated")
"""``none``: the paper's policy alone; ``heuristic``: a correction to gymnasium's gait;
``gated``: a learned switch between the policy and gymnasium's gait."""
ACTION_SPACES = ("torque", "pd")
"""What the policy's four outputs are (``PolicyConfig.action_space``)."""
STALL_PROGRESS_1CM = 0.01
"""The early-stop rule's default progress (world units): 1 cm, so only a walker that stands stalls."""
STALL_PROGRESS_MAX = 10.0
"""The largest ``stall_progress`` accepted: more than any walker moves in one early-stop window."""
RANK_MU_RATE_MAX = 1000.0
"""The largest ``evolution.rank_mu_rate`` accepted (``Evolution`` also refuses c1 + cmu of 1 or more)."""
POLICY_BLOCKS = ("W1", "b1", "W2", "b2", "Ws", "Wg", "bg", "X", "G")
"""The policy's parameter blocks, in the flat vector's order (``evolution.block_sigma`` names them)."""
OBSTACLE_SCALE_RANGE = (0.1, 1.0)
"""Allowed obstacle scales (``DualMWalker.reset``'s ``obstacle_scale``): below 0.1 the pit walls
and stair blocks would be slivers of ground."""


class ConfigError(InvalidInput):
    """A configuration value or file is wrong; the message names the entry."""


def parse_block_sigma(spec: str) -> dict[str, float]:
    """``"W2=10,b2=10"`` -> {"W2": 10.0, "b2": 10.0}: step-size multipliers per policy block;
    ConfigError naming the bad entry."""
    factors: dict[str, float] = {}
    for entry in filter(None, (e.strip() for e in spec.split(","))):
        name, eq, value = entry.partition("=")
        name = name.strip()
        if name in factors:
            raise ConfigError(f"evolution.block_sigma: {name} is given twice")
        if not eq or name not in POLICY_BLOCKS:
            raise ConfigError(f"evolution.block_sigma: {entry!r} is not BLOCK=FACTOR with BLOCK one "
                              f"of {', '.join(POLICY_BLOCKS)}")
        try:
            factor = float(value)
        except ValueError:
            factor = math.nan
        if not (math.isfinite(factor) and factor >= 0.0):
            raise ConfigError(f"evolution.block_sigma: {entry!r} needs a finite factor >= 0 "
                              "(0: the block is held at x0)")
        factors[name] = factor
    return factors


def canonical_block_sigma(spec: str) -> str:
    """One spelling per setting (blocks in the flat order, factors as Python floats, factors of
    1 left out): ``"b2=10, W2=10"``, ``"W2=10.0,b2=10,W1=1"`` are one setting, and ``"W2=1"`` is
    ``""``. ``EvolutionConfig`` keeps this form, so a run's identity and a resume compare it."""
    factors = parse_block_sigma(spec)
    return ",".join(f"{b}={factors[b]!r}" for b in POLICY_BLOCKS if factors.get(b, 1.0) != 1.0)


@dataclass(frozen=True)
class EnvConfig:
    """The image-observation walker (section IV.A)."""

    image_shape: tuple[int, int] = (250, 600)
    """(height, width) of the grey observation; (250, 600) is the paper's lower crop of 400x600."""
    terrain: tuple[str, ...] = PAPER_TERRAIN
    """Terrain kinds the course may contain; grass is the filler between obstacles."""
    stumps: bool = False
    """Add gymnasium's stumps back to the paper's terrain set."""
    max_episode_steps: int = 2000
    """Episode limit in steps (truncation)."""

    def __post_init__(self) -> None:
        validate_env_args(self.image_shape, self.terrain, self.max_episode_steps)

    @property
    def terrain_kinds(self) -> tuple[str, ...]:
        """The terrain set actually used: ``terrain`` plus ``stump`` when ``stumps`` is on."""
        kinds = tuple(self.terrain)
        return kinds + ("stump",) if self.stumps and "stump" not in kinds else kinds


def validate_env_args(image_shape: Any, terrain: Any, max_episode_steps: Any) -> None:
    """Raise ValueError with a clear message for bad walker arguments."""
    if (
        not isinstance(image_shape, tuple | list)
        or len(image_shape) != 2
        or not all(isinstance(v, int) and not isinstance(v, bool) for v in image_shape)
    ):
        raise ConfigError(f"image_shape must be two integers (height, width), got {image_shape!r}")
    if min(image_shape) <= 0:
        raise ConfigError(f"image_shape must be positive, got {tuple(image_shape)}")
    if isinstance(terrain, str) or not terrain:
        raise ConfigError(f"terrain must be a non-empty list of kinds from {TERRAIN_KINDS}")
    unknown = [t for t in terrain if t not in TERRAIN_KINDS]
    if unknown:
        raise ConfigError(f"unknown terrain kind {unknown[0]!r}; known: {', '.join(TERRAIN_KINDS)}")
    if "grass" not in terrain:
        raise ConfigError("terrain must include 'grass' (the filler between obstacles)")
    if not isinstance(max_episode_steps, int) or max_episode_steps <= 0:
        raise ConfigError(f"max_episode_steps must be a positive integer, got {max_episode_steps!r}")


@dataclass(frozen=True)
class VAEConfig:
    """The convolutional VAE, eq. (1)."""

    n_z: int = 16
    """Latent size N_z."""
    encoder: tuple[tuple[int, int, int], ...] = ((16, 4, 4), (32, 3, 2), (32, 3, 2))
    """Encoder stages as (channels, kernel, stride); the decoder mirrors them. The encoder runs
    once per env step in every rollout, so it is kept light (it sets the closed loop's speed)."""
    kl_weight: float = 1.0
    """Weight of the KL term of eq. (1) (1.0 is the paper's plain sum)."""
    runtime: str = "torch"
    """What runs the encoder's convolutions in rollouts (every env step of evolution and
    evaluation): ``torch`` (oneDNN, channels-last) or ``onnxruntime`` (its MLAS kernels, 2-4x
    faster on the `fast` preset's few-channel stages; ``common/encoder_runtime.py``). Both give every
    image the same bits at every batch size and run to run, but not the same bits as each other
    (they differ by ~1e-7), so the runtime is a constant of a bundle: it sits in the bundle's
    preset, and every worker of a run uses it. Training and the figures use torch either way.
    The default is ``torch`` so that bundles written before the field existed replay as they
    did; the shipped presets choose ``onnxruntime``. A VAE trained under either setting serves
    under both (:meth:`architecture`)."""

    def __post_init__(self) -> None:
        stages = tuple(tuple(s) for s in self.encoder) if isinstance(self.encoder, list | tuple) else ()
        object.__setattr__(self, "encoder", stages)
        if not stages or any(
            len(s) != 3 or not all(isinstance(v, int) and v > 0 for v in s) for s in stages
        ):
            raise ConfigError("vae.encoder must be a non-empty list of [channels, kernel, stride] "
                              f"positive integers, got {self.encoder!r}")
        if self.n_z <= 0 or self.kl_weight < 0:
            raise ConfigError("vae: n_z must be positive and kl_weight >= 0")
        if self.runtime not in ENCODER_RUNTIMES:
            raise ConfigError(f"vae.runtime must be one of {ENCODER_RUNTIMES}, got {self.runtime!r}")

    def architecture(self) -> VAEConfig:
        """These settings but the rollout runtime: what the trained weights depend on (a VAE
        trained under one runtime setting is the same network under the other)."""
        return dataclasses.replace(self, runtime="torch")


@dataclass(frozen=True)
class DualModelConfig:
    """The two LSTM dual models, eqs. (2) and (3)."""

    state_hidden: int = 28
    """State-model hidden size N_hs (2 x N_s)."""
    obs_hidden: int = 32
    """Observation-model hidden size N_ho (2 x N_z; the paper's text says 28, see docs)."""


MAX_ACTION_REPEAT = 16
"""Most env steps one decision may be held (a third of a second at 50 steps/s)."""
MAX_CLOCK_PERIOD = 2000
"""The longest clock period (env steps) accepted: one cycle per full-length episode."""


@dataclass(frozen=True)
class PolicyConfig:
    """The evolved policy network (section III.B)."""

    kind: str = "dualm"
    """``dualm``: input (s, z, h_sm, h_om); ``so``: the "Control with S and O" ablation, (s, z)."""
    hidden: int = 32
    """Width of the first fully connected layer; 0: no hidden layer, a = tanh(W x + b) (the
    linear controller of World Models; a deviation from the paper's two layers)."""
    standardise_inputs: bool = False
    """Feed the policy (x - mean) / std of its inputs, measured on the collected data and stored
    in the bundle (a deviation from the paper, which feeds them raw)."""
    base_gait: str = "none"
    """``heuristic``: the action is gymnasium's blind hand-written gait plus the policy's output,
    clipped, so evolution learns a correction to a walking gait (a deviation; ``common/gait.py``).
    ``gated``: a = g gait(s) + (1 - g) policy(x) with a learned gate g = sigmoid(Wg x + bg) on
    the policy's inputs, so the walker can hand over to the gait where the gait does better:
    with the env's own knowledge of where the pits are, handing over from before a pit to just
    past it crosses three quarters of the pits where the 14.30 walker crosses a fifth
    (``benchmarks/oracle_gait_switch.py``). Wg and bg come last in the flat vector (a deviation).
    ``none``: the policy alone, as in the paper."""
    lidar: bool = False
    """Append gymnasium's 10 lidar values to the policy's inputs: privileged sight of the terrain
    ahead, which the paper replaces by the camera. A diagnostic (a deviation): does the walker
    learn faster when it sees the ground exactly, i.e. does perception or the search limit it?"""
    skip: bool = False
    """Add a linear path from the inputs to the actions beside the hidden layer: a = tanh(W2
    tanh(W1 x + b1) + b2 + Ws x). With W2 = 0 it is a linear policy exactly, so a walker evolved
    with ``hidden = 0`` can be continued with a hidden layer (``benchmarks/widen_policy.py``;
    a deviation from the paper's two layers). Needs ``hidden`` > 0."""
    action_repeat: int = 1
    """The policy decides every k-th env step and the walker holds that action for k steps
    (frame skip, common practice on BipedalWalkerHardcore; a deviation from the paper, which acts
    every step). The camera, the encoder, the policy and both dual models run only on the
    decision steps, so the LSTMs advance once per decision, with the held action, and a step
    costs little more than its physics on the k - 1 steps between. 1: act every step."""
    expert_gate: int = 0
    """H > 0: two experts of this shape and a gate, one layer of H tanh units on the latent z,
    that hands the action to the second expert wherever its logit is above 0 (a hard switch).
    The second expert's parameters (block X) and the gate's (block G) follow the first's in the
    flat vector. A stair climber with a pit crosser and a gate fitted to where the pits are
    (``benchmarks/oracle_policy_switch.py --fit-gate``) walk further than either alone;
    ``evolution.block_sigma "G=0"`` holds the gate fixed while the experts evolve. A deviation
    from the paper's single two-layer policy. 0: one policy."""
    clock_period: int = 0
    """T > 0: append sin(2 pi t / T) and cos(2 pi t / T) of the episode's env step t to the
    policy's inputs (after the lidar, if any): a clock a gait can be timed by, as central pattern
    generators time legged walkers. The paper's policy has no clock (a deviation). 0: none."""
    symmetric: bool = False
    """Make the policy mirror-symmetric between the legs: leg 2 acts on the inputs as leg 1 acts
    on their mirror image (the two legs' joint values and contacts swapped, the clock half a
    period on; hull, latents, hidden states and lidar as they are), so a gait's two half cycles
    are one set of weights. Half the parameters for CMA-ES to search (the symmetric network of
    Abdolhosseini et al. 2019, "On learning symmetric locomotion"; a deviation from the paper's
    unconstrained policy). Needs an even ``hidden`` (mirror pairs of units), no skip path, base
    gait or expert gate. With ``standardise_inputs`` the mirror swaps the standardised values,
    each leg's standardised by its own measured mean and std."""

    action_space: str = "torque"
    """``torque``: the policy's outputs are the motors' torque commands, as in the paper.
    ``pd``: they are target joint angles, 1.2 rad per unit of output about a mid pose, and a fixed
    PD loop on the state's joint angles and speeds turns them into the torque commands every step
    (``common/policy.py`` ``pd_torques``): position control, which makes a zero policy stand (one
    leg forward, one back, knees bent) instead of folding up, and a small change of the weights a
    small change of the pose (Peng & van de Panne 2017, "Learning locomotion skills using DeepRL:
    does the choice of action space matter?"; a deviation). The dual models and the motor effort
    see the torques the env gets. Needs ``action_repeat`` 1 (the loop acts every step), no base
    gait and no symmetry (the zero output's pose has one leg forward, one back). A PD vector has
    the torque policy's length, so ``dualm evaluate --params`` cannot tell the two apart: give it
    the flag."""

    def __post_init__(self) -> None:
        if self.kind not in ("dualm", "so"):
            raise ConfigError(f"policy.kind must be 'dualm' or 'so', got {self.kind!r}")
        if self.base_gait not in BASE_GAITS:
            raise ConfigError(f"policy.base_gait must be one of {BASE_GAITS}, got {self.base_gait!r}")
        if self.hidden < 0:
            raise ConfigError(f"policy.hidden must be 0 (linear) or positive, got {self.hidden}")
        if self.skip and not self.hidden:
            raise ConfigError("policy.skip (--policy-skip) needs a hidden layer (policy.hidden > 0); "
                              "a linear policy is its own skip path")
        if not 1 <= self.action_repeat <= MAX_ACTION_REPEAT:
            raise ConfigError(f"policy.action_repeat (--action-repeat) must be 1 to "
                              f"{MAX_ACTION_REPEAT}, got {self.action_repeat}")
        if self.action_repeat > 1 and self.base_gait != "none":
            # the gait is a state machine on every step's contacts: it cannot hold an action
            raise ConfigError("policy.action_repeat > 1 (--action-repeat) needs policy.base_gait "
                              f"'none', got {self.base_gait!r}")
        if self.expert_gate < 0:
            raise ConfigError(f"policy.expert_gate (--expert-gate) must be 0 or positive, got "
                              f"{self.expert_gate}")
        if self.expert_gate and (self.base_gait != "none" or self.standardise_inputs):
            # the gate reads the raw latents, and each expert acts alone where it is chosen
            raise ConfigError("policy.expert_gate (--expert-gate) needs policy.base_gait 'none' "
                              "and policy.standardise_inputs off")
        if self.lidar and self.standardise_inputs:
            # the bundle's input statistics were measured without the lidar
            raise ConfigError("policy.lidar and policy.standardise_inputs (--lidar, "
                              "--standardise-inputs) cannot be combined")
        if self.clock_period and not 2 <= self.clock_period <= MAX_CLOCK_PERIOD:
            raise ConfigError(f"policy.clock_period (--clock-period) must be 0 (no clock) or 2 to "
                              f"{MAX_CLOCK_PERIOD} env steps, got {self.clock_period}")
        if self.clock_period and self.action_repeat % self.clock_period == 0:
            # decisions fall on t = 0, k, 2k, ...: the same phase every time
            raise ConfigError(f"policy.clock_period (--clock-period) {self.clock_period} divides "
                              f"policy.action_repeat {self.action_repeat}: the policy would read "
                              "the same clock at every decision")
        if self.clock_period and self.standardise_inputs:
            # the bundle's input statistics were measured without the clock
            raise ConfigError("policy.clock_period and policy.standardise_inputs "
                              "(--clock-period, --standardise-inputs) cannot be combined")
        if self.action_space not in ACTION_SPACES:
            raise ConfigError(f"policy.action_space (--action-space) must be one of {ACTION_SPACES}, "
                              f"got {self.action_space!r}")
        if self.action_space == "pd" and (self.action_repeat > 1 or self.base_gait != "none"
                                          or self.symmetric):
            # the PD loop reads every step's joint state; the gait's actions are torques; the
            # mid pose has one leg forward and one back, so it is not its own mirror image
            raise ConfigError("policy.action_space 'pd' (--action-space pd) needs "
                              "policy.action_repeat 1, policy.base_gait 'none' and "
                              "policy.symmetric off")
        if self.symmetric and self.hidden % 2:
            raise ConfigError(f"policy.symmetric (--policy-symmetric) needs an even policy.hidden "
                              f"(its units come in mirror pairs), got {self.hidden}")
        if self.symmetric and (self.skip or self.base_gait != "none" or self.expert_gate):
            raise ConfigError("policy.symmetric (--policy-symmetric) cannot be combined with "
                              "policy.skip, policy.base_gait or policy.expert_gate")


@dataclass(frozen=True)
class CollectConfig:
    """Random-policy data collection (Algorithm 1, step 1)."""

    episodes: int = 200
    """Number of episodes to collect."""
    max_steps: int = 400
    """Steps per collected episode (shorter than the evaluation limit: coverage over length)."""
    random_start_fraction: float = 0.5
    """Share of episodes started at a random position along the course (coverage of obstacles)."""
    episodes_per_shard: int = 8
    """Episodes per compressed shard file (a worker holds one shard's episodes in memory)."""
    seed: int = 0
    """Base seed; episode i uses seed + i (course, start position, policy and its noise)."""
    policies: tuple[str, ...] = COLLECT_POLICIES
    """Random policies pi(phi) drawn from per episode: ``uniform`` (i.i.d. actions), ``ou``
    (temporally correlated noise) and ``net`` (a randomly initialised small network on the state)."""

    def __post_init__(self) -> None:
        if self.episodes <= 0 or self.max_steps <= 0 or self.episodes_per_shard <= 0:
            raise ConfigError("collect: episodes, max_steps and episodes_per_shard must be positive")
        if not 0.0 <= self.random_start_fraction <= 1.0:
            raise ConfigError(
                f"collect.random_start_fraction must be in [0, 1], got {self.random_start_fraction}"
            )
        bad = [p for p in self.policies if p not in COLLECT_POLICIES] if self.policies else ["(none)"]
        if bad or isinstance(self.policies, str):
            raise ConfigError(f"collect.policies must be a non-empty list from {COLLECT_POLICIES}")


@dataclass(frozen=True)
class TrainConfig:
    """Budgets for pretraining the VAE and the dual models (Algorithm 1, steps 2-3)."""

    vae_epochs: int = 10
    """Passes of VAE training (eq. (1))."""
    vae_batch_size: int = 64
    """Images per VAE minibatch."""
    vae_lr: float = 1e-3
    """Adam learning rate of the VAE."""
    vae_frames_per_epoch: int = 0
    """Training frames drawn (seeded, without replacement) per VAE epoch; 0 = all of them.
    Consecutive frames are nearly identical, so a subset per epoch buys coverage cheaply."""
    vae_val_frames: int = 2000
    """Validation frames the VAE is scored on (a fixed seeded subset of the validation episodes)."""
    model_epochs: int = 30
    """Passes of dual-model training (eqs. (2) and (3))."""
    model_window: int = 32
    """Truncated-BPTT window length for the LSTMs."""
    model_batch_size: int = 64
    """Windows per LSTM minibatch."""
    model_lr: float = 3e-3
    """Adam learning rate of both LSTMs."""
    val_fraction: float = 0.1
    """Share of the episodes held out for validation (the split is by episode)."""
    seed: int = 0
    """Seed of the split, the initial weights, the minibatch order and the VAE's noise."""

    def __post_init__(self) -> None:
        for name in ("vae_epochs", "vae_batch_size", "model_epochs", "model_window", "model_batch_size"):
            if getattr(self, name) <= 0:
                raise ConfigError(f"train.{name} must be positive, got {getattr(self, name)}")
        if self.vae_lr <= 0 or self.model_lr <= 0:
            raise ConfigError("train: vae_lr and model_lr must be positive")
        if self.vae_frames_per_epoch < 0 or self.vae_val_frames <= 0:
            raise ConfigError("train: vae_frames_per_epoch >= 0 and vae_val_frames > 0 are required")
        if not 0.0 < self.val_fraction < 1.0:
            raise ConfigError(f"train.val_fraction must be in (0, 1), got {self.val_fraction}")


@dataclass(frozen=True)
class EvolutionConfig:
    """CMA-ES over the policy parameters (Algorithm 1, step 4)."""

    popsize: int = 32
    """Candidates per generation (lambda)."""
    sigma0: float = 0.1
    """Initial CMA-ES step size around x0 = 0."""
    episodes: int = 2
    """Episodes per candidate; fitness is their mean return (seeds shared within a generation)."""
    generations: int = 100
    """Stop after this many generations (the whole run, resumes included)."""
    cma: str = "sep"
    """``full`` covariance or ``sep`` (diagonal, linear cost in the parameter count)."""
    rank_mu_rate: float = 1.0
    """Multiplier of pycma's rank-mu covariance learning rate cmu (its ``CMA_rankmu``). At the
    linear policy's 364 parameters and 32 candidates cmu is 1.1e-4 a generation, so a few
    hundred generations leave C near the identity and "full" CMA is an isotropic ES; 50 makes
    C adapt over about 200 generations (a deviation from pycma's defaults when not 1; full CMA
    only). The rank-one rate stays pycma's: pycma 4 refuses a rank-one multiplier above about 5
    at these populations, and at 1.5e-5 that rate would not matter either way."""
    mirrored: bool = False
    """Mirrored (antithetic) sampling: candidates come in pairs m + sigma*y and m - sigma*y
    (pycma's unconditional mirroring), as estool and OpenAI-ES sample; needs an even popsize.
    pycma selects the twins independently, not pairwise, so twins selected together cancel in
    the mean's step and the step size drifts down where fitness is pure noise (a known bias of
    this combination; in the learning study's real runs sigma did not fall faster)."""
    seed: int = 0
    """Run seed: CMA-ES sampling and the episode seeds."""
    early_stop_steps: int = 0
    """End an episode after this many steps without forward progress (0: never). Saves the
    2000-step episodes of walkers that learned to stand still; a stalled walker keeps its return."""
    stall_progress: float = STALL_PROGRESS_1CM
    """Forward progress (world units past the furthest point that last counted) that restarts
    the early-stop count. The default, 1 cm, ends only a walker that stands; a larger one also
    ends a walker that creeps: 0.5 with ``early_stop_steps`` 100 asks for 0.5 units per 100
    steps, where a 1-cm rule lets a walker that sees the obstacle creep up to it and stop there
    for free (a deviation when it is not the default; evaluation never stops early)."""
    max_episode_steps: int = 0
    """Episode length cap during evolution (0: the env's limit, 2000)."""
    init_scale: str = "uniform"
    """Initial step size per parameter: ``uniform`` (sigma0 for every one) or ``fan_in`` (sigma0
    divided by the square root of the layer's fan-in, so every layer starts at the same scale
    whatever its width -- the usual initialisation of a network, as CMA-ES's ``CMA_stds``)."""
    obstacle_starts: float = 0.0
    """Share of training episodes that start on the grass just before an obstacle instead of on
    the start pad (a deviation from the paper: more obstacle encounters per episode)."""
    flat_starts: float = 0.0
    """Share of training episodes on the same seed's obstacle-free course (grass only): a
    curriculum that lets the gait improve where obstacles do not stop it (a deviation)."""
    flat_starts_until: int = 0
    """Training episodes after which flat starts stop (0: they never stop): learn a gait on
    grass first, then the obstacles."""
    pit_starts: float = 0.0
    """Share of training episodes on the same seed's course with every obstacle a pit (needs
    pits in the env's terrain): the walkers fall mostly at pits, and a pit course meets them
    three times as often as one whose obstacles are drawn from three kinds (a deviation;
    held-out episodes keep the env's own terrain)."""
    obstacle_scale: float = 1.0
    """The training courses' stair heights and pit depths at the run's start, as a share of
    gymnasium's (0.1-1; 1: the paper's courses throughout). Below 1 they rise linearly to full
    height at ``obstacle_scale_until`` training episodes: a curriculum on which the first
    climbs and crossings are in reach of a walker that has just learned to walk (a deviation;
    held-out episodes are always at full height)."""
    obstacle_scale_until: int = 0
    """Training episodes at which the obstacles reach full height (needed when
    ``obstacle_scale`` is below 1)."""
    train_fall_penalty: float = -10.0
    """The fall reward CMA-ES ranks with; evaluation always uses the paper's -10."""
    train_stall_penalty: float = 0.0
    """Added to the training return of an episode the early-stop rule ended (the walker made no
    forward progress for ``early_stop_steps`` steps); 0, the paper's rule, lets a stalled walker
    keep its return. A negative value takes away the safe optimum of walking to the first
    obstacle and standing there (a deviation: a training-only reward, like the fall penalty's
    swap; evaluation never stalls and never uses it)."""
    train_step_cost: float = 0.0
    """Added to the training return per step the episode lasted (e.g. -0.005); 0, the paper's
    rule, makes a slow gait worth as much as a fast one until the 2,000-step limit. A negative
    value makes the pace count in every episode: the evolved walkers move 1-2.3 units per 100
    steps, and the 84-unit course needs 4.2 to fit the limit (a deviation: a training-only
    reward; evaluation never uses it)."""
    train_torque_cost: float = 0.0
    """Added to the training return per unit of motor effort, sum over steps and joints of
    min(|a|, 1) (the share of the motors' torque limit each action asks for), e.g. -0.0016, a
    quarter of gymnasium's own torque cost in this env's units (0.00035 * 80 per unit in its
    shaping points, 4.33 of which make a world unit). 0 is the paper's rule, which makes full
    torque free: the evolved linear walkers saturate their tanh on 19 steps in 20, a
    bang-bang gait whose outcome flips with the sign of a weighted sum (a deviation: a
    training-only reward; evaluation never uses it)."""
    train_weight_cost: float = 0.0
    """Added to every training return of a candidate per unit of its squared parameter norm,
    e.g. -0.001 (OpenAI ES's L2 weight decay, as a fitness term). 0 is the paper's rule, under
    which nothing stops the weights from growing until tanh saturates; unlike a torque price, it
    prices the scale of the weights, not the actions, so a gait that keeps its signs at a
    smaller scale pays less without walking less (a deviation: a training-only reward)."""
    mean_norm_bound: float = 0.0
    """After every update, a CMA mean whose Euclidean norm exceeds this is scaled back onto the
    ball of that radius (0: no bound, the paper's search). Nothing in the paper's return stops
    the mean from growing until tanh saturates (a linear walker's mean grows from norm 15 at
    1,536 episodes to 55 at 28,928, with a mean |action| of 0.81 to 0.97); the bound keeps its
    weighted sums in tanh's working range, where a sample's step moves the actions at first order
    (a deviation; ``x0`` is taken as given and bounded from the first update on). Measured
    (round 32 of the learning study, the linear recipe, bound 10 from scratch): CMA-ES's
    step-size control answers the pull back by growing sigma (0.5 to 2.7 in 11,000 episodes),
    so the samples saturate all the same and the walker folds up (-6.04 at 12,288 episodes)."""
    block_sigma: str = ""
    """Initial step-size multipliers per policy block, e.g. ``"W2=10,b2=10"`` (blocks W1, b1, W2,
    b2, Ws, Wg, bg, and X and G of an expert-gate policy; a linear policy's W and b are W1 and
    b1; unnamed ones keep 1), on top of ``init_scale``: pycma's ``CMA_stds``. A factor of 0 holds
    its block at x0: CMA-ES searches the other coordinates only (e.g. ``"G=0"``, a fixed gate). Kept in one spelling (``canonical_block_sigma``). For a walker
    widened from a linear one (``policy.skip``), whose linear weights are large and converged and
    whose new output layer W2 starts at 0, it lets the new layer be searched at the scale the
    actions need (a deviation; "" is the paper's single sigma0)."""
    held_out_every: int = 0
    """Every this many generations, also score the CMA mean on held-out terrains (0: never)."""
    held_out_episodes: int = 16
    """Full held-out episodes per such score."""

    def __post_init__(self) -> None:
        if self.cma not in ("full", "sep"):
            raise ConfigError(f"evolution.cma must be 'full' or 'sep', got {self.cma!r}")
        if self.init_scale not in ("uniform", "fan_in"):
            raise ConfigError(f"evolution.init_scale must be 'uniform' or 'fan_in', got {self.init_scale!r}")
        # frozen: the one spelling of the setting, so identities and resumes compare it
        object.__setattr__(self, "block_sigma", canonical_block_sigma(self.block_sigma))
        shares = (self.obstacle_starts, self.flat_starts, self.pit_starts)
        if not (min(shares) >= 0.0 and sum(shares) <= 1.0):
            raise ConfigError("evolution.obstacle_starts, flat_starts and pit_starts must be >= 0 "
                              f"and sum to at most 1, got {', '.join(map(str, shares))}")
        if not OBSTACLE_SCALE_RANGE[0] <= self.obstacle_scale <= OBSTACLE_SCALE_RANGE[1]:
            raise ConfigError(f"evolution.obstacle_scale must be in {list(OBSTACLE_SCALE_RANGE)}, "
                              f"got {self.obstacle_scale}")
        if self.obstacle_scale_until < 0 or (self.obstacle_scale < 1.0 and not self.obstacle_scale_until):
            raise ConfigError("evolution.obstacle_scale_until must be >= 1 where obstacle_scale is "
                              f"below 1 (when the obstacles reach full height), got {self.obstacle_scale_until}")
        if self.flat_starts_until < 0:
            raise ConfigError(f"evolution.flat_starts_until must be >= 0, got {self.flat_starts_until}")
        if self.held_out_every < 0 or self.held_out_episodes < 1:
            raise ConfigError("evolution: held_out_every >= 0 and held_out_episodes >= 1 are required")
        if not (math.isfinite(self.rank_mu_rate) and 0.0 < self.rank_mu_rate <= RANK_MU_RATE_MAX):
            raise ConfigError(f"evolution.rank_mu_rate must be in (0, {RANK_MU_RATE_MAX:g}], got {self.rank_mu_rate}")
        if self.rank_mu_rate != 1.0 and self.cma != "full":
            raise ConfigError("evolution.rank_mu_rate needs cma 'full' (sep-CMA adapts its diagonal "
                              f"at its own rates), got cma {self.cma!r}")
        if self.mirrored and self.popsize % 2:
            raise ConfigError(f"evolution.mirrored needs an even popsize, got {self.popsize}")
        if self.popsize < 2 or self.episodes < 1 or self.sigma0 <= 0:
            raise ConfigError("evolution: popsize >= 2, episodes >= 1 and sigma0 > 0 are required")
        if self.early_stop_steps < 0 or self.max_episode_steps < 0:
            raise ConfigError("evolution: early_stop_steps and max_episode_steps must be >= 0")
        if not (math.isfinite(self.stall_progress) and 0.0 < self.stall_progress <= STALL_PROGRESS_MAX):
            raise ConfigError(f"evolution.stall_progress must be in (0, {STALL_PROGRESS_MAX:g}] world units, "
                              f"got {self.stall_progress}")
        if not math.isfinite(self.train_torque_cost):
            raise ConfigError("evolution.train_torque_cost must be a finite number, "
                              f"got {self.train_torque_cost}")
        if not math.isfinite(self.train_weight_cost):
            raise ConfigError("evolution.train_weight_cost must be a finite number, "
                              f"got {self.train_weight_cost}")
        if not (math.isfinite(self.mean_norm_bound) and self.mean_norm_bound >= 0.0):
            raise ConfigError("evolution.mean_norm_bound must be a finite number >= 0 (0: no "
                              f"bound), got {self.mean_norm_bound}")
        if not math.isfinite(self.train_step_cost):
            raise ConfigError(f"evolution.train_step_cost must be a finite number, got {self.train_step_cost}")
        if self.stall_progress != STALL_PROGRESS_1CM and not self.early_stop_steps:
            raise ConfigError(f"evolution.stall_progress {self.stall_progress} needs "
                              "early_stop_steps > 0 (it sets the early-stop rule's pace)")
        if self.train_stall_penalty and not self.early_stop_steps:
            raise ConfigError("evolution.train_stall_penalty needs early_stop_steps > 0 "
                              "(no episode stalls without the early-stop rule)")

    def obstacle_scale_at(self, generation: int) -> float:
        """The obstacle scale of a generation's training courses: linear in the training
        episodes before it, from ``obstacle_scale`` to 1 at ``obstacle_scale_until``, rounded
        to 1/1000 (so the scale a generation prints is the one its courses have)."""
        if self.obstacle_scale >= 1.0:
            return 1.0
        done = generation * self.popsize * self.episodes
        rise = (1.0 - self.obstacle_scale) * done / self.obstacle_scale_until
        return round(min(1.0, self.obstacle_scale + rise), 3)


@dataclass(frozen=True)
class Preset:
    """Everything one run needs, loaded from a TOML preset."""

    name: str = "custom"
    env: EnvConfig = field(default_factory=EnvConfig)
    vae: VAEConfig = field(default_factory=VAEConfig)
    models: DualModelConfig = field(default_factory=DualModelConfig)
    policy: PolicyConfig = field(default_factory=PolicyConfig)
    collect: CollectConfig = field(default_factory=CollectConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    evolution: EvolutionConfig = field(default_factory=EvolutionConfig)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


_SCALARS: dict[Any, type | tuple[type, ...]] = {int: int, float: (int, float), str: str, bool: bool}
"""The TOML value types a scalar field of each type accepts."""


def _coerce(section: str, key: str, value: Any, hint: Any) -> Any:
    """Check a TOML value against a field's type hint; TOML arrays become tuples."""
    origin = get_origin(hint)
    if origin is tuple:
        if not isinstance(value, list | tuple):
            raise ConfigError(f"[{section}] {key} must be a list, got {value!r}")
        return tuple(value)
    expected = _SCALARS.get(hint)
    if expected is not None:
        ok = isinstance(value, expected) and not (hint is not bool and isinstance(value, bool))
        if not ok:
            raise ConfigError(f"[{section}] {key} must be {hint.__name__}, got {value!r}")
        return float(value) if hint is float else value
    if get_args(hint):
        return value
    return value


def _build_section(section: str, cls: type, table: Any) -> Any:
    if not isinstance(table, dict):
        raise ConfigError(f"[{section}] must be a table")
    hints = get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(table) - names)
    if unknown:
        raise ConfigError(f"unknown key [{section}] {unknown[0]!r}; known: {', '.join(sorted(names))}")
    kwargs = {k: _coerce(section, k, v, hints[k]) for k, v in table.items()}
    try:
        return cls(**kwargs)
    except ConfigError as exc:
        raise ConfigError(f"[{section}] {exc}") from None


def preset_from_dict(data: dict[str, Any], name: str = "custom") -> Preset:
    """Build a :class:`Preset` from a parsed TOML document (or a dict saved in a bundle)."""
    sections = {f.name: f for f in dataclasses.fields(Preset) if f.name != "name"}
    unknown = sorted(set(data) - set(sections) - {"name"})
    if unknown:
        raise ConfigError(f"unknown config section [{unknown[0]}]; known: {', '.join(sections)}")
    hints = get_type_hints(Preset)
    built = {k: _build_section(k, hints[k], data[k]) for k in sections if k in data}
    return Preset(name=str(data.get("name", name)), **built)


def preset_names() -> list[str]:
    files = resources.files("dualm.common.presets").iterdir()
    return sorted(p.name[:-5] for p in files if p.name.endswith(".toml"))


def load_preset(name: str) -> Preset:
    """Load an embedded preset by name (``paper``, ``fast``)."""
    if name not in preset_names():
        raise ConfigError(f"unknown preset {name!r}; known: {', '.join(preset_names())}")
    text = resources.files("dualm.common.presets").joinpath(f"{name}.toml").read_text()
    return preset_from_dict(tomllib.loads(text), name=name)


def with_current_evolution(bundled: Preset) -> Preset:
    """A bundle's preset with today's ``[evolution]`` defaults, where it was built from a
    shipped preset (its env, networks and policy equal to it; ``[train]``, how it was trained,
    may differ): the evolution block a bundle embeds is what was the default when it was built,
    and an older bundle would evolve with superseded settings. A preset of a ``--config`` file
    with other networks keeps its own block (one that differs from a shipped preset only there
    cannot be told apart: pass ``--config`` again)."""
    if bundled.name not in preset_names():
        return bundled
    shipped = load_preset(bundled.name)
    # The bundle keeps its own encoder runtime (its rollouts' bits): bundles written before
    # ``vae.runtime`` existed read as torch, where the shipped presets now say onnxruntime.
    same = dataclasses.replace(bundled, evolution=shipped.evolution, train=shipped.train,
                               vae=bundled.vae.architecture()) == \
        dataclasses.replace(shipped, vae=shipped.vae.architecture())
    return dataclasses.replace(bundled, evolution=shipped.evolution) if same else bundled


def load_config(path: str | Path) -> Preset:
    """Load a preset from a TOML file; a missing or unparsable file is a ConfigError."""
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"config file not found: {path}")
    try:
        data = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"config file {path} is not valid TOML: {exc}") from None
    return preset_from_dict(data, name=path.stem)


def resolve(preset: str | None = None, config: str | Path | None = None) -> Preset:
    """The entry points' rule: ``--config FILE`` wins over ``--preset NAME``; default ``fast``."""
    return load_config(config) if config else load_preset(preset or "fast")
