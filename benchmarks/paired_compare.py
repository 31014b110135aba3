"""Paired comparison of two policies scored by `dualm evaluate --json` on the same terrains.

    python benchmarks/paired_compare.py A.json:mean B.json:mean [--label-a OLD --label-b NEW]

Each argument is an evaluation file and the policy in it (validated / mean / best, or the name a
bare `--params` run wrote). Both must have scored the same terrain seeds on the same numerics
class. Held-out returns spread widely from terrain to terrain (std 10 over 64 episodes), so two
independent 95% intervals of +-2.6 overlap even where one policy is better on most terrains; the
difference per terrain cancels the terrain's own difficulty. Prints both means, the mean
difference B - A with its paired 95% interval, and on how many terrains B scored
higher.
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import numpy as np


def load(spec: str) -> tuple[dict, dict]:
    """``FILE.json:POLICY`` -> (the evaluation file, that policy's entry)."""
    path, _, name = spec.rpartition(":")
    if not path:
        raise SystemExit(f"paired_compare: {spec!r}: expected FILE.json:POLICY")
    try:
        data = json.loads(Path(path).read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise SystemExit(f"paired_compare: cannot read {path}: {e}") from None
    policies = data.get("policies", {})
    if name not in policies or "returns" not in policies[name]:
        raise SystemExit(f"paired_compare: {path} has no policy {name!r} with returns "
                         f"(it has: {', '.join(policies) or 'none'})")
    return data, policies[name]


def paired(a: list[float], b: list[float]) -> dict[str, float]:
    """Mean of b - a, its 95% interval half-width (the normal interval `dualm evaluate` reports
    for a single policy), and on how many terrains each scored higher."""
    d = np.asarray(b, np.float64) - np.asarray(a, np.float64)
    n = len(d)
    half = 1.96 * float(d.std(ddof=1)) / math.sqrt(n) if n > 1 else float("nan")
    return {"n": n, "diff": float(d.mean()), "ci95": half,
            "b_higher": int((d > 0).sum()), "a_higher": int((d < 0).sum())}


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("a", help="FILE.json:POLICY, the reference")
    p.add_argument("b", help="FILE.json:POLICY, the challenger")
    p.add_argument("--label-a", default=None)
    p.add_argument("--label-b", default=None)
    args = p.parse_args(argv)
    (fa, pa), (fb, pb) = load(args.a), load(args.b)
    if fa.get("seeds") != fb.get("seeds"):
        raise SystemExit("paired_compare: the two files scored different terrain seeds; "
                         "evaluate both with the same --episodes / --seed-file")
    if fa.get("numerics") != fb.get("numerics"):
        print(f"note: numerics differ ({fa.get('numerics')} / {fb.get('numerics')}): "
              "the same policy can score differently in the last bits")
    la, lb = args.label_a or args.a, args.label_b or args.b
    for label, pol in ((la, pa), (lb, pb)):
        print(f"{label}: {pol['mean']:.2f} +- {pol['ci95']:.2f} (median {pol['median']:.2f}, "
              f"fell {100 * pol['fell']:.0f}%, distance {pol['mean_distance']:.1f})")
    r = paired(pa["returns"], pb["returns"])
    print(f"paired over {r['n']} terrains: {lb} - {la} = {r['diff']:+.2f} +- {r['ci95']:.2f} "
          f"(95%); higher on {r['b_higher']}, lower on {r['a_higher']}")


if __name__ == "__main__":
    main()
