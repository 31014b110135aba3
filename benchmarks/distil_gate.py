"""Teach a gated walker's gate where the oracle hands over to the gait, from what the policy sees.

    python benchmarks/distil_gate.py results/study/linear20/LIN_full_s2_mean_28928.npy \\
        --bundle results/fast/bundle.pt --policy-hidden 0 --before 6 --after 1 --clear 0.5 \\
        [--episodes 128 --seed 0 --l2 1e-3 --gain 1] --out GATED.npy

`benchmarks/oracle_gait_switch.py` hands control to gymnasium's gait from a few units before a
pit to just past it, using the env's own map of the course, and the walker then crosses three
quarters of the pits instead of a fifth. Here the gate of a ``--base-gait gated`` policy, g =
sigmoid(Wg x + bg), learns that hand-over by logistic regression on the policy's own inputs x
(s, z, h_sm, h_om: the camera's latents and the dual models' states, never the map), labelled
with the oracle's zone at each step of episodes on training terrains (``episode_seeds``, never
the held-out or validation streams) run under the oracle's switching, so the states are those
the switched walker meets. The output is the given policy with that gate (``with_gate``), to be
scored with `dualm evaluate --base-gait gated` or carried on by evolution (``--x0``): learning
from privileged information, a deviation from the paper. ``--gain`` scales the fitted logit to
sharpen the gate.
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch

from dualm.common.bundle import load_bundle
from dualm.common.policy import policy_shape, with_gate
from dualm.common.run_dir import load_params
from dualm.common.seeds import episode_seeds
from dualm.worker.engine import EpisodeTask

sys.path.insert(0, str(Path(__file__).resolve().parent))
from oracle_gait_switch import SwitchingEngine  # noqa: E402


class RecordingEngine(SwitchingEngine):
    """The oracle's engine, keeping every live row's policy input and whether it was in a zone."""

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self.inputs: list[np.ndarray] = []
        self.labels: list[bool] = []
        self.episodes: list[int] = []
        forward = self._weights.forward

        def keep(x: torch.Tensor, rows: slice) -> torch.Tensor:
            self._last_x = x.numpy().copy()
            return forward(x, rows)

        self._weights.forward = keep  # type: ignore[method-assign]

    def _with_gait(self, a, start, live, gate=None):
        for i in live:
            self.inputs.append(self._last_x[i])
            self.labels.append(self._in_zone(start + i))
            slot = self._slots[start + i]
            assert slot is not None
            self.episodes.append(slot.task.task_id)
        return super()._with_gait(a, start, live, gate)


def fit_logistic(x: np.ndarray, y: np.ndarray, l2: float, steps: int = 500) -> tuple[np.ndarray, float]:
    """Weights and bias of an L2-regularised logistic regression (L-BFGS, class-balanced), on
    standardised columns mapped back to the raw inputs the gate sees."""
    mu, sd = x.mean(0), x.std(0) + 1e-6
    xt = torch.from_numpy((x - mu) / sd).double()
    yt = torch.from_numpy(y.astype(np.float64))
    pos = float(yt.mean())
    if not 0.0 < pos < 1.0:
        raise SystemExit(f"distil_gate: {pos:.0%} of the steps are in a zone: nothing to tell apart "
                         "(more --episodes, or other --before/--after)")
    weight = torch.where(yt > 0, 0.5 / pos, 0.5 / (1 - pos))
    w = torch.zeros(x.shape[1], dtype=torch.float64, requires_grad=True)
    b = torch.zeros((), dtype=torch.float64, requires_grad=True)
    opt = torch.optim.LBFGS([w, b], max_iter=steps, line_search_fn="strong_wolfe")

    def loss() -> torch.Tensor:
        opt.zero_grad()
        logit = xt @ w + b
        value = (weight * torch.nn.functional.binary_cross_entropy_with_logits(
            logit, yt, reduction="none")).mean() + l2 * (w @ w)
        value.backward()
        return value

    opt.step(loss)
    wr = w.detach().numpy() / sd
    return wr, float(b.detach()) - float(wr @ mu)


def fit_mlp(x: np.ndarray, y: np.ndarray, hidden: int, epochs: int = 30, seed: int = 0,
            weight_decay: float = 1e-4) -> dict[str, np.ndarray]:
    """A one-hidden-layer tanh classifier (class-balanced BCE, Adam, minibatches of 512, seeded),
    on standardised columns folded back into the first layer, so it reads the raw inputs:
    logit = tanh(x W1 + b1) w2 + b2."""
    pos = float(y.mean())
    if not 0.0 < pos < 1.0:
        raise SystemExit(f"fit_mlp: {pos:.0%} of the steps are in a zone: nothing to tell apart")
    gen = torch.Generator().manual_seed(seed)
    mu, sd = x.mean(0), x.std(0) + 1e-6
    xt = torch.from_numpy(((x - mu) / sd).astype(np.float32))
    yt = torch.from_numpy(y.astype(np.float32))
    weight = torch.where(yt > 0, 0.5 / pos, 0.5 / (1 - pos))
    first = torch.nn.Linear(x.shape[1], hidden)
    last = torch.nn.Linear(hidden, 1)
    with torch.no_grad():  # seeded initialisation, independent of torch's global generator
        for layer in (first, last):
            bound = 1.0 / layer.in_features ** 0.5
            layer.weight.copy_(torch.rand(layer.weight.shape, generator=gen) * 2 * bound - bound)
            layer.bias.zero_()
    net = torch.nn.Sequential(first, torch.nn.Tanh(), last)
    opt = torch.optim.Adam(net.parameters(), 1e-3, weight_decay=weight_decay)
    for _ in range(epochs):
        order = torch.randperm(len(xt), generator=gen)
        for i in range(0, len(xt), 512):
            j = order[i:i + 512]
            loss = (weight[j] * torch.nn.functional.binary_cross_entropy_with_logits(
                net(xt[j]).squeeze(1), yt[j], reduction="none")).mean()
            opt.zero_grad()
            loss.backward()
            opt.step()
    w1 = first.weight.detach().numpy().T.astype(np.float64) / sd[:, None]
    b1 = first.bias.detach().numpy().astype(np.float64) - mu @ w1
    return {"w1": w1, "b1": b1, "w2": last.weight.detach().numpy()[0].astype(np.float64),
            "b2": np.float64(last.bias.detach().numpy()[0])}


def _columns(bundle, groups: list[str]) -> np.ndarray:
    """Indices of the named input groups in the policy's input (Fig. 2's order)."""
    from dualm.common.spaces import N_STATE

    m = bundle.preset.models
    sizes = {"s": N_STATE, "z": bundle.preset.vae.n_z, "h_sm": m.state_hidden, "h_om": m.obs_hidden}
    if bundle.preset.policy.kind == "so":  # the S-and-O policy sees (s, z) only
        sizes = {k: sizes[k] for k in ("s", "z")}
    bounds = np.cumsum([0, *sizes.values()])
    spans = dict(zip(sizes, zip(bounds[:-1], bounds[1:])))
    unknown = set(groups) - set(spans)
    if unknown:
        raise SystemExit(f"--gate-inputs: unknown groups {sorted(unknown)}; of {list(spans)}")
    return np.concatenate([np.arange(*spans[g]) for g in groups])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("params", help="the evolved policy without a gate (.npy)")
    ap.add_argument("--bundle", default="results/fast/bundle.pt")
    ap.add_argument("--policy-hidden", type=int, default=0)
    ap.add_argument("--at", default="pit")
    ap.add_argument("--before", type=float, default=6.0)
    ap.add_argument("--after", type=float, default=1.0)
    ap.add_argument("--clear", type=float, default=0.5)
    ap.add_argument("--episodes", type=int, default=128, help="training-terrain episodes to learn from")
    ap.add_argument("--seed", type=int, default=0, help="run seed of the training terrains")
    ap.add_argument("--l2", type=float, default=1e-3)
    ap.add_argument("--gain", type=float, default=1.0)
    ap.add_argument("--gate-inputs", default="z",
                    help="the input groups the gate reads, of s, z, h_sm, h_om (comma-separated); "
                         "the dual models' states carry the recent actions, so a gate on them "
                         "can learn 'the gait is acting' instead of 'a pit is ahead'")
    ap.add_argument("--slots", type=int, default=16)
    ap.add_argument("--out", type=Path, required=True)
    a = ap.parse_args()
    bundle = load_bundle(a.bundle)
    switch = replace(bundle.preset.policy, hidden=a.policy_hidden, base_gait="heuristic")
    params = load_params(a.params).astype(np.float32)
    if params.size != policy_shape(switch, bundle.preset).n_params:
        raise SystemExit(f"distil_gate: {a.params} has {params.size} parameters, the policy "
                         f"(--policy-hidden {a.policy_hidden}, no skip path) "
                         f"{policy_shape(switch, bundle.preset).n_params}")
    engine = RecordingEngine(bundle, switch, slots=a.slots, zones=tuple(a.at.split(",")),
                             before=a.before, after=a.after, clear=a.clear)
    seeds = episode_seeds(a.seed, 0, a.episodes)
    engine.run([EpisodeTask(i, params, s, full=True) for i, s in enumerate(seeds)])
    x, y = np.stack(engine.inputs), np.array(engine.labels)
    fit = np.array(engine.episodes) < int(0.8 * len(seeds))  # a fifth of the episodes to check
    cols = _columns(bundle, a.gate_inputs.split(","))
    w_sub, bg = fit_logistic(x[fit][:, cols], y[fit], a.l2)
    wg = np.zeros(x.shape[1])
    wg[cols] = w_sub
    for name, xs, ys in (("fit", x[fit], y[fit]), ("check", x[~fit], y[~fit])):
        p = (xs @ wg + bg) > 0
        print(f"{name}: {len(ys)} steps, {ys.mean():.1%} in a zone; gate right on "
              f"{(p == ys).mean():.1%} (zone {p[ys].mean():.1%}, outside {(~p[~ys]).mean():.1%})")
    gated = with_gate(params, policy_shape(replace(switch, base_gait="gated"), bundle.preset), 0.0)
    gated[-len(wg) - 1:-1] = (a.gain * wg).astype(np.float32)
    gated[-1] = np.float32(a.gain * bg)
    np.save(a.out, gated)
    print(f"{a.out}: {gated.size} parameters, gate fitted on {int(fit.sum())} steps")


if __name__ == "__main__":
    main()
