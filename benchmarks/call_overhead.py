"""What one live episode (B = 1) pays per step: fixed per-call cost of the engine's network calls.

    python benchmarks/call_overhead.py [--presets fast paper] [--steps 4000]

For every network call of one rollout step (each encoder convolution, the encoder head, the
policy, both LSTM cells), times one call at batch 1, 2, 4 and 8 rows, warm and alone, and fits
t = fixed + per_row * rows: the fixed part is what a call costs before it computes anything
(ATen dispatch and oneDNN's primitive descriptor, which PyTorch builds on every call). Then runs
the closed loop at B = 1 and splits its step into the networks (``RolloutEngine._act``) and the
env (physics + render, ``_env_step``), against the physics-only ceiling of the same run, and
prints the network time a target ratio leaves. This machine is shared and noisy: the split and
the ceiling are measured in one run.
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Callable

import numpy as np
import torch
from rollout_throughput import ceiling  # the sibling script (benchmarks/ is on sys.path)

from dualm.common.bundle import build_untrained_bundle
from dualm.common.config import load_preset
from dualm.common.policy import BatchedWeights, policy_shape
from dualm.common.vae import _onednn_conv
from dualm.worker.engine import KERNEL_BATCH, EpisodeTask, RolloutEngine

ROWS = (1, 2, 4, 8)


def per_call_us(fn: Callable[[], object], calls: int) -> float:
    for _ in range(max(calls // 20, 5)):
        fn()
    start = time.perf_counter()
    for _ in range(calls):
        fn()
    return (time.perf_counter() - start) / calls * 1e6


def network_calls(bundle, rows: int) -> dict[str, Callable[[], object]]:
    """The engine's calls of one step on ``rows`` rows, with inputs of the right shapes."""
    vae, sm, om = bundle.vae, bundle.state_model, bundle.obs_model
    h, w = bundle.preset.env.image_shape
    g = torch.Generator().manual_seed(0)
    x = torch.rand((rows, 1, h, w), generator=g).contiguous(memory_format=torch.channels_last)
    calls: dict[str, Callable[[], object]] = {}
    for i, conv in enumerate(vae.enc):
        calls[f"conv {i + 1} {tuple(x.shape[1:])}"] = (lambda c=conv, xi=x: _onednn_conv(c, xi))
        x = torch.relu(_onednn_conv(conv, x))
    features = x.flatten(1)
    calls["encoder head"] = lambda: vae.mean_head(features)
    # The policy and the LSTMs always run on a whole block of KERNEL_BATCH rows (the numerics).
    shape = policy_shape(bundle.preset.policy, bundle.preset)
    weights = BatchedWeights(shape, KERNEL_BATCH)
    inputs = torch.zeros(KERNEL_BATCH, shape.n_in)
    block = slice(0, KERNEL_BATCH)
    calls["policy (block)"] = lambda: weights.forward(inputs, block)
    s = torch.zeros(KERNEL_BATCH, sm.n_x)
    z = torch.zeros(KERNEL_BATCH, om.n_x)
    a = torch.zeros(KERNEL_BATCH, sm.n_action)
    hc_sm, hc_om = sm.initial_state(KERNEL_BATCH), om.initial_state(KERNEL_BATCH)
    calls["state LSTM cell (block)"] = lambda: sm.advance(s, a, hc_sm)
    calls["obs LSTM cell (block)"] = lambda: om.advance(z, a, hc_om)
    return calls


def fit(times: list[float]) -> tuple[float, float]:
    """(fixed, per_row) microseconds of a least-squares line through the ROWS timings."""
    per_row, fixed = np.polyfit(np.asarray(ROWS, float), np.asarray(times), 1)
    return float(fixed), float(per_row)


def b1_split(bundle, steps: int) -> tuple[float, float, float]:
    """(step, networks, env) microseconds per step of the closed loop at B = 1, random candidates."""
    engine = RolloutEngine(bundle, slots=1)
    spent = {"act": 0.0, "env": 0.0}

    def timed(name: str, fn: Callable) -> Callable:
        def run(*args):
            t = time.perf_counter()
            out = fn(*args)
            spent[name] += time.perf_counter() - t
            return out
        return run

    engine._act = timed("act", engine._act)  # type: ignore[method-assign]
    engine._env_step = timed("env", engine._env_step)  # type: ignore[method-assign]
    rng = np.random.default_rng(0)
    done, next_id = 0, 0
    start = time.perf_counter()
    while done < steps:
        if engine.free_slots:
            params = (rng.normal(size=engine.n_params) * 0.3).astype(np.float32)
            engine.submit(EpisodeTask(next_id, params, seed=next_id % 2))
            next_id += 1
        engine.step()
        done += 1
    total = time.perf_counter() - start
    return 1e6 * total / steps, 1e6 * spent["act"] / steps, 1e6 * spent["env"] / steps


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--presets", nargs="+", default=["fast", "paper"])
    parser.add_argument("--steps", type=int, default=4000)
    parser.add_argument("--target", type=float, default=0.3, help="ratio to the ceiling to budget for")
    args = parser.parse_args()
    torch.set_num_threads(1)
    for name in args.presets:
        bundle = build_untrained_bundle(load_preset(name), seed=0)  # a trained one costs the same
        bundle.vae.channels_last()
        print(f"{name}: one call of each network, warm and alone (us), fit fixed + per_row * rows")
        fixed_sum = 0.0
        with torch.inference_mode():
            labels = list(network_calls(bundle, 1))
            table = {label: [] for label in labels}
            for rows in ROWS:
                calls = network_calls(bundle, rows)
                for label, fn in calls.items():
                    table[label].append(per_call_us(fn, 400 if name == "paper" else 2000))
        for label, times in table.items():
            fixed, per_row = fit(times)
            fixed_sum += times[0]
            cells = "  ".join(f"B={r} {t:7.1f}" for r, t in zip(ROWS, times, strict=True))
            print(f"  {label:28s} {cells}   fixed {fixed:6.1f}  per row {per_row:6.1f}")
        top = ceiling(args.steps)
        step, nets, env = b1_split(bundle, args.steps)
        top = (top + ceiling(args.steps)) / 2
        budget = 1e6 / (args.target * top)
        print(f"  one live row: the calls above at B=1 sum to {fixed_sum:.0f} us warm and alone")
        print(f"  closed loop B=1: {step:.0f} us/step = {1e6 / step:.0f} steps/s, ratio "
              f"{1e6 / step / top:.2f}x of the ceiling {top:.0f} steps/s; networks {nets:.0f} us, "
              f"env (physics + render) {env:.0f} us, engine {step - nets - env:.0f} us")
        print(f"  {args.target:.1f}x allows {budget:.0f} us/step: {budget - env - (step - nets - env):.0f} us "
              "for the networks with the env and the engine as they are\n", flush=True)


if __name__ == "__main__":
    main()
