"""A diagnostic for the pits: an evolved walker that hands control to gymnasium's hand-written
gait near the obstacles the env says are ahead (an oracle switch, not a policy anyone could ship).

    python benchmarks/oracle_gait_switch.py results/study/linear20/LIN_full_s2_mean_28928.npy \\
        --bundle results/fast/bundle.pt --policy-hidden 0 --at pit --before 6 --after 1 \\
        --clear 0.5 [--episodes 64 --json OUT.json]

The evolved walkers climb most up-stairs and cross a fifth to a third of the pits they reach;
the hand-written gait, fast and blind, crosses about two thirds of the pits and almost no
up-stair. If the walker crossed more pits when the gait takes over from ``--before`` world units
before a pit's edge to ``--after`` units past its far side, a policy that learned to switch
between the two (a gate on what the camera sees) would be worth building; if it did not, the
pits need more than the gait's stride. The gait's state machine runs at every step, so it
takes over mid-stride in the phase the legs are in; the LSTMs see the action the env gets. The
report is `dualm evaluate`'s, on the same test terrains.
"""

from __future__ import annotations

import argparse
import json
from collections import Counter
from dataclasses import replace

import numpy as np
import torch

from dualm.common.bundle import load_bundle
from dualm.common.env import END_X
from dualm.common.gait import HeuristicGait
from dualm.common.numerics import numerics_class
from dualm.common.run_dir import load_params
from dualm.common.seeds import held_out_seeds
from dualm.worker.engine import EpisodeTask, RolloutEngine
from dualm.worker.evaluate import PASS_MARGIN, course_of, episode_records, format_report, summarise


class SwitchingEngine(RolloutEngine):
    """The engine with the base gait replacing the policy's action inside the oracle's zones."""

    def __init__(self, *args, zones: tuple[str, ...], before: float, after: float,
                 clear: float | None, fresh: bool = False, invert: bool = False, **kwargs):
        super().__init__(*args, **kwargs)
        self.zones, self.before, self.after, self.clear = zones, before, after, clear
        self.fresh, self.invert = fresh, invert
        self.gait_steps = self.policy_steps = 0
        self._inside = [False] * len(self.envs)
        self.gates: dict[bool, list[float]] = {True: [], False: []}
        """A gated policy's gate at each step, by whether the oracle would have handed over."""

    def _start(self, row: int, task: EpisodeTask) -> int:
        self._inside[row] = False
        return super()._start(row, task)

    def _in_zone(self, row: int) -> bool:
        env = self.envs[row]
        x, obstacles = env.hull_x, env.obstacles
        for i, o in enumerate(obstacles):
            if o.kind not in self.zones:
                continue
            start = o.start - self.before
            if self.clear is not None and i > 0:  # not over the obstacle before it
                start = max(start, obstacles[i - 1].end + self.clear)
            if start <= x <= o.end + self.after:
                return True
        return False

    def _with_gait(self, a: torch.Tensor, start: int, live: list[int],
                   gate: torch.Tensor | None = None) -> torch.Tensor:
        assert self._gaits is not None
        if gate is not None:  # a gated policy: watch its own gate against the oracle's zones
            for i in live:
                self.gates[self._in_zone(start + i)].append(float(gate[i]))
            return super()._with_gait(a, start, live, gate)
        out = a.clone()
        for i in live:
            gait = self._gaits[start + i]
            assert gait is not None
            inside = self._in_zone(start + i) != self.invert
            if self.fresh and inside and not self._inside[start + i]:
                # a controller started at the hand-over, as from a standstill
                gait = self._gaits[start + i] = HeuristicGait()
            self._inside[start + i] = inside
            base = gait.act(self._state[start + i])  # every step: its state machine keeps pace
            if inside:
                out[i] = torch.from_numpy(base)
                self.gait_steps += 1
            else:
                self.policy_steps += 1
        return out


def where_they_ended(results, courses) -> Counter:
    """(the obstacle after the furthest point, 'before' or 'on' it, 'fell' or 'stood', whether
    the walker had just crossed a pit) -> episodes."""
    ends: Counter = Counter()
    for r, course in zip(results, courses, strict=True):
        ahead = [o for o in course if o.end + PASS_MARGIN > r.max_x]
        behind = [o for o in course if o.end + PASS_MARGIN <= r.max_x]
        at = "the end" if not ahead else \
            f"{'before' if r.max_x < ahead[0].start else 'on'} {ahead[0].kind}"
        ends[(at, "fell" if r.fell else "stood",
              "after a pit" if behind and behind[-1].kind == "pit" else "")] += 1
    return ends


def publish(title: str, report: dict, results, courses, json_path: str | None, header: dict,
            name: str) -> None:
    """The report and where the episodes ended on stdout; with ``json_path``, a file in
    `dualm evaluate --json`'s layout (``header`` first), so paired_compare.py reads it."""
    print(format_report(title, report))
    print("where the episodes ended:")
    for (at, how, after), n in where_they_ended(results, courses).most_common():
        print(f"  {n:3d}  {how} {at}{', ' + after if after else ''}")
    if json_path:
        with open(json_path, "w") as f:
            runtime = header["encoder_runtime"]  # the bundle's: its kernels set the bits
            json.dump({**header, "seed_stream": "held-out", "numerics": numerics_class(runtime),
                       "policies": {name: {**report,
                                           "returns": [r.episode_return for r in results]}}},
                      f, indent=1)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("params", help="the evolved policy (.npy)")
    ap.add_argument("--bundle", default="results/fast/bundle.pt")
    ap.add_argument("--policy-hidden", type=int, default=0)
    ap.add_argument("--at", default="pit", help="obstacle kinds where the gait takes over, comma-separated")
    ap.add_argument("--before", type=float, default=1.5, help="world units before an obstacle's start")
    ap.add_argument("--after", type=float, default=1.0, help="world units past its end")
    ap.add_argument("--clear", type=float, default=None,
                    help="start the gait no earlier than this far past the previous obstacle's end")
    ap.add_argument("--fresh", action="store_true",
                    help="start a new gait controller at each hand-over (its state machine from "
                         "the start) instead of the one that ran beside the policy")
    ap.add_argument("--invert", action="store_true",
                    help="the gait walks outside the zones (the grass between obstacles) and the "
                         "policy inside them: what the gait's pace would give the walker")
    ap.add_argument("--watch-gate", action="store_true",
                    help="the policy is a --base-gait gated one: no oracle, report its own "
                         "gate inside and outside the oracle's zones")
    ap.add_argument("--episodes", type=int, default=64)
    ap.add_argument("--slots", type=int, default=16)
    ap.add_argument("--json", default=None)
    a = ap.parse_args()
    if a.watch_gate and (a.fresh or a.invert):
        raise SystemExit("oracle_gait_switch: --fresh and --invert hand over to the gait; "
                         "--watch-gate does not")
    bundle = load_bundle(a.bundle)
    policy = replace(bundle.preset.policy, hidden=a.policy_hidden,
                     base_gait="gated" if a.watch_gate else "heuristic")
    params = load_params(a.params).astype(np.float32)
    engine = SwitchingEngine(bundle, policy, slots=a.slots, zones=tuple(a.at.split(",")),
                             before=a.before, after=a.after, clear=a.clear, fresh=a.fresh,
                             invert=a.invert)
    seeds = held_out_seeds(a.episodes)
    results = engine.run([EpisodeTask(i, params, s, full=True) for i, s in enumerate(seeds)])
    episodes = episode_records(results)
    courses = [course_of(bundle.preset.env, s) for s in seeds]
    report = summarise(episodes, courses, END_X)
    share = engine.gait_steps / max(engine.gait_steps + engine.policy_steps, 1)
    if a.watch_gate:
        for inside, g in engine.gates.items():
            v = np.array(g or [np.nan])
            print(f"gate {'inside' if inside else 'outside'} the oracle's zones: {len(g)} steps, "
                  f"mean {v.mean():.3f}, above 0.5 on {(v > 0.5).mean():.1%}, above 0.1 on "
                  f"{(v > 0.1).mean():.1%}")
    title = f"{a.params}, its own gate" if a.watch_gate else \
        (f"{a.params} with the gait {'away from' if a.invert else 'at'} {a.at} ({a.before:g} before, {a.after:g} after, clear "
         f"{a.clear}{', fresh' if a.fresh else ''}; {share:.1%} of the steps)")
    publish(title, report, results, courses, a.json,
            {"bundle": a.bundle, "seeds": seeds, "encoder_runtime": engine.encoder_runtime,
             "switch": {"policy": a.params, "at": a.at, "before": a.before, "after": a.after,
                        "clear": a.clear, "fresh": a.fresh, "invert": a.invert,
                        "gait_share": share}},
            "gated" if a.watch_gate else "oracle")

if __name__ == "__main__":
    main()
