"""How bang-bang an evolved walker is, and what its weights' scale does to its return.

    python benchmarks/saturation.py P1.npy [P2.npy ...] --bundle B --policy-hidden 0 \
        [--scales 1,0.5,0.25,0.125] [--episodes 32] [--workers 1] [--json OUT]

For each policy: the norm of its parameter vector, and its mean |action| over full episodes on
the validation terrains (min(|a|, 1) averaged over steps and joints, from the motor effort the
engine reports; 1 is full torque on every joint at every step). The paper's return has no torque
cost, so nothing stops CMA-ES's mean from growing in scale, and a linear walker a = tanh(W x + b)
whose weights grow saturates: its actions become the signs of W x + b.

With ``--scales``, each policy is also scored multiplied by each factor. For a linear policy the
factor keeps every action's sign and shrinks its size, so the return it keeps measures how much of
the gait lies in the signs alone; a search step of a fixed sigma is larger, relative to the
weights, around the shrunk walker (``--x0`` a shrunk copy to start evolution there).
"""

from __future__ import annotations

import argparse
import json
from dataclasses import replace
from pathlib import Path

import numpy as np

from dualm.common.bundle import load_bundle
from dualm.common.config import ConfigError
from dualm.common.options import POLICY_FLAGS, add_flags, given
from dualm.common.seeds import validation_seeds
from dualm.worker.evaluate import mean_abs_action, run_episodes


def scores(bundle: str, policy, params: np.ndarray, seeds: list[int], workers: int) -> dict:
    """Mean return with its 95% half-width, and mean |action|, over full episodes on ``seeds``."""
    episodes = run_episodes(bundle, policy, params.astype(np.float32), seeds, workers)
    r = np.array([e["return"] for e in episodes])
    return {"mean": float(r.mean()), "ci95": float(1.96 * r.std(ddof=1) / np.sqrt(len(r))),
            "mean_abs_action": mean_abs_action(episodes), "returns": r.tolist()}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("params", type=Path, nargs="+")
    ap.add_argument("--bundle", required=True)
    add_flags(ap, POLICY_FLAGS)  # --policy-hidden, ...: of the vectors
    ap.add_argument("--scales", default="1", help="comma-separated factors, e.g. 1,0.5,0.25")
    ap.add_argument("--episodes", type=int, default=32, help="validation terrains per score")
    ap.add_argument("--workers", type=int, default=1)
    ap.add_argument("--json", type=Path, default=None)
    a = ap.parse_args()
    try:
        policy = replace(load_bundle(a.bundle).preset.policy, **given(a, POLICY_FLAGS).get("policy", {}))
        scales = [float(s) for s in a.scales.split(",")]
    except (ConfigError, ValueError) as e:
        raise SystemExit(f"saturation: {e}") from None
    seeds = validation_seeds(a.episodes)
    report = {}
    for path in a.params:
        params = np.load(path).astype(np.float64)
        rows = {}
        for s in scales:
            rows[str(s)] = scores(a.bundle, policy, s * params, seeds, a.workers)
            r = rows[str(s)]
            print(f"{path.name} x {s:g}: |p| {s * np.linalg.norm(params):6.2f}  return "
                  f"{r['mean']:6.2f} ± {r['ci95']:.2f}  mean |action| {r['mean_abs_action']:.3f}",
                  flush=True)
        report[str(path)] = {"norm": float(np.linalg.norm(params)), "scales": rows}
    if a.json:
        a.json.write_text(json.dumps({"episodes": a.episodes, "terrains": "validation",
                                      "policies": report}, indent=1))


if __name__ == "__main__":
    main()
