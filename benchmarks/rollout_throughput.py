"""Env-steps/s of the full DualM closed loop against the physics-only ceiling, in one run.

    python benchmarks/rollout_throughput.py [--bundle FILE] [--steps N] [--presets fast paper]
                                            [--action-repeat K] [--policy-hidden H]
                                            [--expert-gate G] [--encoder-runtime R [R ...]]

Prints env-steps/s of gymnasium's BipedalWalkerHardcore-v3 without rendering (random actions:
the ceiling), and of the rollout engine (render -> VAE encoder -> both LSTMs -> policy -> physics)
at `fast` (64x160) and `paper` (250x600) for B = 1, 8, 32 slots, each with its ratio to the
ceiling; "random" candidates (short episodes) and "long" ones (near a standing policy). Episodes restart as they end (continuous batching), so resets are part of the figure,
as they are in evolution. Without --bundle, freshly initialised networks of each preset are
used (the same cost as trained ones). After each preset: where the time goes per step at B = 32
(physics / course build / terrain strip / render / encoder / LSTMs / policy / overhead).
``--action-repeat K``: the policy holds each decision for K steps (``policy.action_repeat``, a
learning setting): the networks and the camera run on one step in K. ``--policy-hidden`` and
``--expert-gate`` measure another policy than the preset's (e.g. the linear policy, or two linear
experts and a gate of G units: the study's best walkers). ``--encoder-runtime torch onnxruntime``
measures each runtime of the encoder's convolutions (``vae.runtime``) in turn, on the same
tasks (default: the bundle's own).
"""

from __future__ import annotations

import argparse
import cProfile
import pstats
import time
from dataclasses import replace

import gymnasium as gym
import numpy as np
from env_throughput import steps_per_second  # the sibling script (benchmarks/ is on sys.path)

from dualm.common.bundle import build_untrained_bundle, load_bundle
from dualm.common.config import ENCODER_RUNTIMES, PolicyConfig, load_preset
from dualm.common.policy import PolicyShape
from dualm.worker.engine import EpisodeTask, RolloutEngine


def ceiling(steps: int) -> float:
    """Physics-only steps/s: gymnasium's hardcore walker, no render, seeded random actions."""
    env = gym.make("BipedalWalkerHardcore-v3").unwrapped
    actions = np.random.default_rng(0).uniform(-1, 1, (steps, 4)).astype(np.float32)
    return steps_per_second(env, actions)


def closed_loop(bundle, slots: int, steps: int, long: bool = False,
                action_repeat: int = 1, policy: PolicyConfig | None = None,
                runtime: str | None = None) -> tuple[float, float]:
    """(env-steps/s, mean episode length) of the engine over at least ``steps`` env steps.

    Tasks look like a generation's: random candidates, 2 episode seeds shared by 32 candidates
    (common random numbers). Random candidates fall within ~200 steps, so resets weigh a lot;
    ``long`` uses candidates near a standing policy (output bias only), whose episodes run long,
    as they do once evolution has taught the walker not to fall. ``runtime``: the encoder's
    (None: the bundle's).
    """
    policy = replace(policy or bundle.preset.policy, action_repeat=action_repeat)
    engine = RolloutEngine(bundle, policy, slots=slots, encoder_runtime=runtime)
    rng = np.random.default_rng(0)
    steps = max(steps, 150 * slots)  # every slot runs several episodes, not just its first
    done_steps, episodes, next_id = 0, 0, 0
    start = time.perf_counter()
    while done_steps < steps:
        while engine.free_slots:
            params = candidate(rng, engine.shape, long)
            seed = 2 * (next_id // 64) + next_id % 2
            engine.submit(EpisodeTask(next_id, params, seed=seed))
            next_id += 1
        live = engine.live
        finished = engine.step()
        done_steps += live
        episodes += len(finished)
    elapsed = time.perf_counter() - start
    return done_steps / elapsed, done_steps / max(episodes, 1)


STAND = np.array([3.0, 0.0, -3.0, 0.0], np.float32)
"""Output bias of a policy that holds the walker up (actions near [1, 0, -1, 0])."""


def candidate(rng: np.random.Generator, shape: PolicyShape, long: bool = False) -> np.ndarray:
    """A random candidate of ``shape``; ``long``: near a standing policy (STAND on each expert's
    output bias, the last entries of its part of the flat vector: expert 1, expert 2, gate)."""
    params = (rng.normal(size=shape.n_params) * (0.01 if long else 0.3)).astype(np.float32)
    if long:
        one = shape.expert.n_params
        for e in range(2 if shape.expert_gate else 1):
            params[one * (e + 1) - len(STAND):one * (e + 1)] += STAND
    return params


def interleaved_ab(bundle, slots: int, steps: int, rounds: int, use,
                   runtime: str | None = None) -> dict[bool, list[float]]:
    """Env-steps/s of the closed loop under two variants of the code, ``use(True)`` and
    ``use(False)`` switching between them, alternating which runs first in each round (one
    process, so both see the same machine); the rates of each variant, round by round.
    ``runtime``: the encoder's (None: the bundle's)."""
    rates: dict[bool, list[float]] = {True: [], False: []}
    for r in range(rounds):
        for variant in ((True, False) if r % 2 == 0 else (False, True)):
            use(variant)
            rates[variant].append(closed_loop(bundle, slots, steps, runtime=runtime)[0])
    return rates


def _groups() -> dict[str, list[tuple[str, int | None, str]]]:
    """Label -> [(file, first line or None, function)]: non-nested functions whose cumulative
    times sum to one component of the closed loop. The walker's own step (physics) and the env's step share
    a name, so the physics one is told apart by its code's first line."""
    from dualm.common import env as env_module

    physics = env_module._CourseWalker.step.__code__
    return {
        "physics (Box2D world step + motor/state code)": [("env.py", physics.co_firstlineno, "step")],
        "course build (per reset)": [("env.py", None, "_generate_terrain")],
        "terrain strip drawing (per new course)": [("env.py", None, "_draw_terrain")],
        "render (slice strip + draw walker)": [("env.py", None, "_frame")],
        # the engine calls the two halves of encode_mean itself (the convolutions for all slots)
        "VAE encoder": [("vae.py", None, "live_rows"), ("vae.py", None, "mean_head")],
        "LSTM steps (both models)": [("dual_models.py", None, "advance")],
        "policy (batched matmul)": [("policy.py", None, "forward")],
    }


def time_split(bundle, slots: int, steps: int, policy: PolicyConfig | None = None,
               runtime: str | None = None) -> dict[str, float]:
    """Share of the closed loop's time per component (cProfile), summing to 1."""
    prof = cProfile.Profile()
    prof.enable()
    closed_loop(bundle, slots, steps, policy=policy, runtime=runtime)
    prof.disable()
    stats = pstats.Stats(prof).stats
    total = sum(v[2] for v in stats.values())  # every function's own time: the whole run

    def cumtime(file: str, line: int | None, name: str) -> float:
        return sum(v[3] for (path, ln, fn), v in stats.items()
                   if path.endswith(file) and fn == name and line in (None, ln))

    shares = {label: sum(cumtime(*w) for w in where) / total for label, where in _groups().items()}
    shares["overhead (engine, env wrapper, copies)"] = 1.0 - sum(shares.values())
    return shares


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--bundle", default=None, help="a trained bundle (default: untrained nets)")
    parser.add_argument("--steps", type=int, default=3000, help="env steps per measurement")
    parser.add_argument("--presets", nargs="+", default=["fast", "paper"])
    parser.add_argument("--action-repeat", type=int, default=1,
                        help="env steps each policy decision is held (policy.action_repeat)")
    parser.add_argument("--policy-hidden", type=int, default=None,
                        help="the policy's hidden units (0: linear; default: the preset's)")
    parser.add_argument("--expert-gate", type=int, default=0,
                        help="two experts and a gate of this many tanh units (policy.expert_gate)")
    parser.add_argument("--encoder-runtime", nargs="+", default=[None], choices=ENCODER_RUNTIMES,
                        help="what runs the encoder's convolutions (default: the bundle's)")
    args = parser.parse_args()
    # This machine is shared and noisy: each measurement is bracketed by two ceiling runs and
    # reported as a ratio to their mean; the spread of the two is printed beside it.
    for name in args.presets:
        preset = load_preset(name)
        bundle = load_bundle(args.bundle) if args.bundle else None
        if bundle is None or bundle.preset.env.image_shape != preset.env.image_shape:
            bundle = build_untrained_bundle(preset, seed=0)
        hidden = bundle.preset.policy.hidden if args.policy_hidden is None else args.policy_hidden
        policy = replace(bundle.preset.policy, hidden=hidden, expert_gate=args.expert_gate)
        label = "" if policy == bundle.preset.policy else \
            f" h={hidden}" + (f" gate={args.expert_gate}" if args.expert_gate else "")
        for runtime in args.encoder_runtime:
            measure(bundle, name, label, policy, runtime, args)


def measure(bundle, name: str, label: str, policy: PolicyConfig, runtime: str | None,
            args: argparse.Namespace) -> None:
    """The table's rows for one preset and encoder runtime, then the time split at B = 32."""
    runtime = runtime or bundle.preset.vae.runtime
    tag = f" {runtime}"
    for long, slots in ((False, 1), (False, 8), (False, 32), (True, 8), (True, 32)):
        before = ceiling(args.steps)
        rate, length = closed_loop(bundle, slots, args.steps, long, args.action_repeat, policy,
                                   runtime)
        after = ceiling(args.steps)
        top = (before + after) / 2
        kind = "long" if long else "random"
        held = f" K={args.action_repeat}" if args.action_repeat > 1 else ""
        print(f"DualM closed loop {name:5s}{tag}{held}{label} B={slots:<3d} {kind:6s} {rate:7.0f} steps/s   "
              f"ceiling {top:6.0f} steps/s (runs {min(before, after):.0f}-{max(before, after):.0f})   "
              f"ratio {rate / top:4.2f}x   (mean episode {length:.0f} steps)", flush=True)
    shares = time_split(bundle, 32, args.steps, policy, runtime)
    print(f"\nwhere the time goes at {name}{tag}{label}, B=32, random candidates (cProfile, share of the run):")
    for part, share in shares.items():
        print(f"  {part:48s} {100 * share:5.1f}%")
    print(flush=True)


if __name__ == "__main__":
    main()
