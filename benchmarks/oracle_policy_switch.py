"""A diagnostic for combining two evolved walkers: the stair climber hands control to a pit
crosser near the pits the env says are ahead (an oracle switch, not a policy anyone could ship).

    python benchmarks/oracle_policy_switch.py CLIMBER.npy CROSSER.npy --bundle results/fast/bundle.pt \\
        --policy-hidden 0 --at pit --before 6 --after 1 --clear 0.5 [--episodes 64 --json OUT.json]

The linear recipe ends on a stair climber (80-86% of the up-stairs, a fifth of the pits) or a pit
crosser (two thirds of the pits, almost no up-stair), never on both. If the climber, handed over
to the crosser from ``--before`` units before a pit's edge to ``--after`` units past it, crossed
the crosser's share of pits and kept its stairs, a policy of two experts and a gate on what the
latents see (they tell the obstacle kind 4 times in 5, ``dualm probe``) would be worth evolving;
if the hand-over breaks the gait, it would not. Both policies see the same inputs, and the dual
models see the action the env gets. The report is `dualm evaluate`'s, on the same test terrains.
"""

from __future__ import annotations

import argparse
from dataclasses import replace

import numpy as np
import torch
from distil_gate import _columns, fit_logistic, fit_mlp
from oracle_gait_switch import SwitchingEngine, publish

from dualm.common.bundle import load_bundle
from dualm.common.env import END_X
from dualm.common.policy import BatchedWeights, ExpertGate, check_params, join_experts, policy_shape
from dualm.common.run_dir import load_params
from dualm.common.seeds import episode_seeds, held_out_seeds
from dualm.common.spaces import N_STATE
from dualm.worker.engine import EpisodeTask
from dualm.worker.evaluate import course_of, episode_records, summarise


class Gate:
    """A hard switch on the policy's whole input x: hand over where logit(x) > 0, with logit
    linear (``wg``, ``bg``) or one tanh layer deep (``w1``, ``b1``, ``w2``, ``b2``)."""

    def __init__(self, arrays: dict[str, np.ndarray]):
        self.arrays = {k: np.asarray(v, dtype=np.float64) for k, v in arrays.items()
                       if k in ("wg", "bg", "w1", "b1", "w2", "b2")}
        if not ({"wg", "bg"} <= set(self.arrays) or {"w1", "b1", "w2", "b2"} <= set(self.arrays)):
            raise SystemExit(f"gate: needs wg, bg or w1, b1, w2, b2; got {sorted(arrays)}")

    @classmethod
    def load(cls, path: str) -> Gate:
        try:
            with np.load(path) as g:
                return cls(dict(g))
        except (OSError, ValueError) as e:
            raise SystemExit(f"--gate {path}: not a gate file ({e})") from None

    def logits(self, x: np.ndarray) -> np.ndarray:
        g = self.arrays
        # A gate fitted on walkers without the lidar or the clock reads the first columns: the
        # policy's inputs are (s, z, h_sm, h_om), then the lidar, then the clock, appended last.
        x = x[:, :len(g["wg"] if "wg" in g else g["w1"])]
        if "wg" in g:
            return x @ g["wg"] + g["bg"]
        return np.tanh(x @ g["w1"] + g["b1"]) @ g["w2"] + g["b2"]

    def save(self, path: str, **meta: str) -> None:
        np.savez(path, **self.arrays, **meta)

    def on_latents(self, n_z: int) -> ExpertGate:
        """This gate as an ``expert_gate`` policy's (``PolicyConfig.expert_gate``), which reads
        z only; SystemExit if it is linear or reads other inputs."""
        g = self.arrays
        if "w1" not in g:
            raise SystemExit("--experts-out needs a gate with a hidden layer (--gate-hidden)")
        z = slice(N_STATE, N_STATE + n_z)
        if np.delete(g["w1"], np.arange(z.start, z.stop), axis=0).any():
            raise SystemExit("--experts-out needs a gate on z alone (--gate-inputs z)")
        return ExpertGate(g["w1"][z].T, g["b1"], g["w2"], np.atleast_1d(g["b2"]))


class TwoExperts:
    """Stands in for the engine's BatchedWeights: each row's own candidate (the climber) outside
    the oracle's zones, the fixed second expert inside them; with a ``gate``, inside wherever
    its logit is above 0 instead (a hard switch on the policy's inputs, no oracle). With a
    ``hazard`` h > 0 (and no gate), each row hands over and back at random instead, with
    probability h per step, whatever the terrain: then which expert acts, and so the posture the
    camera shows, is independent of the oracle's zones."""

    def __init__(self, engine: PolicySwitchEngine, own: BatchedWeights, expert: BatchedWeights,
                 gate: Gate | None = None, smooth: float = 0.0,
                 record_only: bool = False, record: bool = True, hazard: float = 0.0,
                 seed: int = 0):
        self.engine, self.own, self.expert = engine, own, expert
        self.smooth, self.record_only, self.record = smooth, record_only, record or record_only
        self.ema = np.zeros(len(engine._state))  # each row's smoothed gate logit
        self.hazard, self.rng = hazard, np.random.default_rng(seed)
        self.coin = np.zeros(len(engine._state), dtype=bool)  # each row's random hand-over
        self.gate = gate
        self.inputs: list[np.ndarray] = []  # each live row's input and the oracle's zone there
        self.labels: list[bool] = []
        self.episodes: list[int] = []

    def _inside(self, x: torch.Tensor, rows: slice) -> list[int]:
        e = self.engine
        live = [i for i in range(x.shape[0]) if e._slots[rows.start + i] is not None]
        zone = {i: e._in_zone(rows.start + i) for i in live}
        if self.record:  # for fitting a gate, or checking one against the oracle
            for i in live:
                self.inputs.append(x[i].numpy().copy())
                self.labels.append(zone[i])
                self.episodes.append(e._slots[rows.start + i].task.task_id)
        if self.record_only:
            return []
        if self.hazard > 0.0 and self.gate is None:
            r = rows.start + np.asarray(live, dtype=int)
            self.coin[r] ^= self.rng.random(len(live)) < self.hazard
            return [i for i in live if self.coin[rows.start + i]]
        if self.gate is None:
            return [i for i in live if zone[i]]
        logit = self.gate.logits(x.numpy().astype(np.float64))
        r = np.arange(rows.start, rows.start + x.shape[0])
        self.ema[r] = self.smooth * self.ema[r] + (1.0 - self.smooth) * logit
        return [i for i in live if self.ema[rows.start + i] > 0.0]

    def load(self, row: int, params: np.ndarray) -> None:
        self.own.load(row, params)

    def forward(self, x: torch.Tensor, rows: slice) -> torch.Tensor:
        a = self.own.forward(x, rows)
        inside = self._inside(x, rows)
        if inside:
            a = a.clone()
            a[inside] = self.expert.forward(x, rows)[inside]
        self.engine.expert_steps += len(inside)
        self.engine.own_steps += sum(s is not None for s in self.engine._slots[rows]) - len(inside)
        return a


class PolicySwitchEngine(SwitchingEngine):
    def __init__(self, bundle, policy, expert_params: np.ndarray,
                 gate: Gate | None = None, smooth: float = 0.0,
                 record_only: bool = False, record: bool = True, hazard: float = 0.0,
                 seed: int = 0, **kwargs):
        super().__init__(bundle, policy, **kwargs)
        expert = BatchedWeights(self.shape, len(self._state))
        params = check_params(expert_params, self.shape)
        for row in range(len(self._state)):
            expert.load(row, params)
        self._weights = TwoExperts(self, self._weights, expert, gate, smooth, record_only,
                                   record, hazard, seed)  # type: ignore[assignment]
        self.expert_steps = self.own_steps = 0

    def _start(self, row, task):
        if isinstance(self._weights, TwoExperts):
            self._weights.ema[row] = -1.0  # each episode starts with the walker's own policy
            self._weights.coin[row] = False
        return super()._start(row, task)


def fit_gate(engine: PolicySwitchEngine, params: np.ndarray, bundle, a) -> Gate:
    """The fitting episodes on training terrains (``episode_seeds``, never the held-out stream),
    then a classifier from the chosen input groups to the oracle's zones: a logistic regression,
    or with ``--gate-hidden`` a one-layer tanh network."""
    seeds = episode_seeds(a.seed, 0, a.fit_episodes)
    engine.run([EpisodeTask(i, params, s, full=True) for i, s in enumerate(seeds)])
    x, y = np.stack(engine._weights.inputs), np.array(engine._weights.labels)
    if a.fit_data:  # for trying other classifiers on the same steps
        np.savez_compressed(a.fit_data, x=x, y=y, episode=np.array(engine._weights.episodes))
    cols = _columns(bundle, a.gate_inputs.split(","))
    if a.gate_hidden:
        sub = fit_mlp(x[:, cols], y, a.gate_hidden, a.gate_epochs, a.seed)
        w1 = np.zeros((x.shape[1], a.gate_hidden))
        w1[cols] = sub["w1"]
        gate = Gate({**sub, "w1": w1})
    else:
        w_sub, bg = fit_logistic(x[:, cols], y, a.l2)
        wg = np.zeros(x.shape[1])
        wg[cols] = w_sub
        gate = Gate({"wg": wg, "bg": np.float64(bg)})
    p = gate.logits(x.astype(np.float64)) > 0
    print(f"fit: {len(y)} steps, {y.mean():.1%} in a zone; the gate agrees on {(p == y).mean():.1%} "
          f"(zone {p[y].mean():.1%}, outside {(~p[~y]).mean():.1%})", flush=True)
    return gate


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("params", help="the walker in charge outside the zones (.npy)")
    ap.add_argument("expert", help="the walker in charge inside them (.npy, the same policy shape)")
    ap.add_argument("--bundle", default="results/fast/bundle.pt")
    ap.add_argument("--policy-hidden", type=int, default=0)
    ap.add_argument("--clock-period", type=int, default=0,
                    help="both walkers have a clock of this period (PolicyConfig.clock_period)")
    ap.add_argument("--at", default="pit", help="obstacle kinds where the expert takes over, comma-separated")
    ap.add_argument("--before", type=float, default=6.0, help="world units before an obstacle's start")
    ap.add_argument("--after", type=float, default=1.0, help="world units past its end")
    ap.add_argument("--clear", type=float, default=0.5,
                    help="hand over no earlier than this far past the previous obstacle's end")
    ap.add_argument("--episodes", type=int, default=64)
    ap.add_argument("--slots", type=int, default=16)
    ap.add_argument("--json", default=None)
    ap.add_argument("--fit-gate", default=None, metavar="OUT.npz",
                    help="first run the oracle's switch on --fit-episodes training terrains and "
                         "fit a hard gate to its zones from the --gate-inputs (logistic "
                         "regression), then score the walkers switched by that gate, not the oracle")
    ap.add_argument("--gate", default=None, metavar="GATE.npz", help="score with a gate fitted before")
    ap.add_argument("--fit-episodes", type=int, default=128)
    ap.add_argument("--fit-data", default=None, metavar="OUT.npz",
                    help="also keep the fitting steps' inputs and zones")
    ap.add_argument("--gate-inputs", default="z", help="of s, z, h_sm, h_om, comma-separated")
    ap.add_argument("--l2", type=float, default=1e-3)
    ap.add_argument("--gate-hidden", type=int, default=0,
                    help="tanh units of the gate's one hidden layer (0: a logistic regression)")
    ap.add_argument("--gate-epochs", type=int, default=30, help="with --gate-hidden: passes over the steps")
    ap.add_argument("--fit-under", choices=("oracle", "own", "random"), default="oracle",
                    help="the fitting episodes run under the oracle's switch, under the walker "
                         "alone (then its camera image does not show which expert acts), or "
                         "switched at random (--hazard), so which expert acts is independent of "
                         "the zones")
    ap.add_argument("--hazard", type=float, default=0.02,
                    help="with --fit-under random: the chance per step of handing over or back")
    ap.add_argument("--gate-smooth", type=float, default=0.0,
                    help="the gate switches on an exponential average of its logit, this much "
                         "of the last one kept per step (0: the step's own)")
    ap.add_argument("--seed", type=int, default=0, help="run seed of the fitting terrains")
    ap.add_argument("--experts-out", default=None, metavar="OUT.npy",
                    help="also write the two walkers and the gate as one expert-gate policy "
                         "(PolicyConfig.expert_gate; the gate must have a hidden layer and read z "
                         "alone), for dualm evaluate --expert-gate H or evolution's --x0")
    a = ap.parse_args()
    bundle = load_bundle(a.bundle)
    policy = replace(bundle.preset.policy, hidden=a.policy_hidden, clock_period=a.clock_period)
    params = load_params(a.params).astype(np.float32)
    expert = load_params(a.expert).astype(np.float32)

    def switched(gate=None, record_only=False, record=True, hazard=0.0) -> PolicySwitchEngine:
        return PolicySwitchEngine(bundle, policy, expert, gate, a.gate_smooth, record_only, record,
                                  hazard, a.seed, slots=a.slots,
                                  zones=tuple(a.at.split(",")), before=a.before, after=a.after,
                                  clear=a.clear)

    gate = Gate.load(a.gate) if a.gate else None
    if a.fit_gate:
        fitting = switched(record_only=a.fit_under == "own",
                           hazard=a.hazard if a.fit_under == "random" else 0.0)
        gate = fit_gate(fitting, params, bundle, a)
        gate.save(a.fit_gate, inputs=a.gate_inputs)
    if a.experts_out and gate is not None:
        on_z = gate.on_latents(bundle.preset.vae.n_z)
        shape = policy_shape(replace(policy, expert_gate=len(on_z.b1)), bundle.preset)
        np.save(a.experts_out, join_experts(params, expert, on_z, shape))
        clock = f" --clock-period {a.clock_period}" if a.clock_period else ""
        print(f"{a.experts_out}: {shape.n_params} parameters (--policy-hidden {a.policy_hidden}"
              f"{clock} --expert-gate {len(on_z.b1)})", flush=True)
    engine = switched(gate, record=gate is not None)
    seeds = held_out_seeds(a.episodes)
    results = engine.run([EpisodeTask(i, params, s, full=True) for i, s in enumerate(seeds)])
    episodes = episode_records(results)
    courses = [course_of(bundle.preset.env, s) for s in seeds]
    report = summarise(episodes, courses, END_X)
    if gate is not None:
        x, y = np.stack(engine._weights.inputs), np.array(engine._weights.labels)
        p = gate.logits(x.astype(np.float64)) > 0
        print(f"test: the gate agrees with the oracle on {(p == y).mean():.1%} of the steps "
              f"(zone {p[y].mean():.1%}, outside {(~p[~y]).mean():.1%})")
    share = engine.expert_steps / max(engine.expert_steps + engine.own_steps, 1)
    title = (f"{a.params} with {a.expert} at {a.at} ({a.before:g} before, {a.after:g} after, "
             f"clear {a.clear}; {share:.1%} of the steps)")
    publish(title, report, results, courses, a.json,
            {"bundle": a.bundle, "seeds": seeds, "encoder_runtime": engine.encoder_runtime,
             "switch": {"policy": a.params, "expert": a.expert, "clock_period": a.clock_period,
                        "at": a.at, "before": a.before,
                        "after": a.after, "clear": a.clear, "expert_share": share,
                        "gate": a.gate or a.fit_gate,
                        "gate_inputs": a.gate_inputs if gate is not None else None,
                        "gate_smooth": a.gate_smooth, "fit_under": a.fit_under,
                        "gate_hidden": a.gate_hidden,
                        "hazard": a.hazard if a.fit_under == "random" else None}},
            "oracle")

if __name__ == "__main__":
    main()
