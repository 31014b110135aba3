"""Two setups compared over independent seeds, from their `dualm evaluate --json` files.

    python benchmarks/seed_compare.py --a runs/x/noclk_s*.test.json --b runs/x/clk_s*.test.json \
        [--label-a none --label-b clock] [--plot seeds.png]

Each file is one seed's policy scored on the held-out terrains (the first policy in it, or
``--policy NAME``). Two evolution runs with different inputs diverge from their first generation,
so a seed does not pair them: the spread between seeds of one setup (often +-3) is the noise a
difference has to beat. This prints each seed's score, each setup's mean over its seeds with a
Student-t 95% interval, and the difference B - A with Welch's interval (unequal variances,
degrees of freedom rounded down, so the interval errs wide), plus the fall and obstacle rates.
``--plot PNG`` draws each seed's score beside its setup's mean and interval.
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import numpy as np

# Two-sided 95% quantiles of Student's t for 1-30 degrees of freedom; beyond, 2.042 (30's),
# which errs wide, as rounding the degrees of freedom down does.
T975 = (12.706, 4.303, 3.182, 2.776, 2.571, 2.447, 2.365, 2.306, 2.262, 2.228,
        2.201, 2.179, 2.160, 2.145, 2.131, 2.120, 2.110, 2.101, 2.093, 2.086,
        2.080, 2.074, 2.069, 2.064, 2.060, 2.056, 2.052, 2.048, 2.045, 2.042)


def t975(df: float) -> float:
    k = int(math.floor(df))
    if k < 1:
        return float("inf")
    return T975[min(k, len(T975)) - 1]


def score(path: Path, policy: str | None) -> dict:
    """One seed's entry: its test mean, fall share and obstacle pass rates."""
    try:
        data = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise SystemExit(f"seed_compare: cannot read {path}: {e}") from None
    policies = data.get("policies") or {}
    name = policy or next(iter(policies), None)
    if name not in policies:
        raise SystemExit(f"seed_compare: {path} has no policy {name!r} "
                         f"(it has: {', '.join(policies) or 'none'})")
    p = policies[name]
    if not isinstance(p.get("mean"), (int, float)) or not isinstance(p.get("fell"), (int, float)):
        raise SystemExit(f"seed_compare: {path}: policy {name!r} has no numeric mean and fell "
                         "(not a `dualm evaluate --json` report?)")
    # pass_rate is None for an obstacle the walker never reached
    rates = {k: v.get("pass_rate") for k, v in (p.get("obstacles") or {}).items()}
    return {"file": path.name, "seeds": tuple(data.get("seeds") or ()), "mean": p["mean"],
            "fell": p["fell"], "rates": rates}


def summary(values: list[float]) -> tuple[float, float]:
    """Mean and Student-t 95% half-width over seeds (nan with one seed)."""
    x = np.asarray(values, np.float64)
    if len(x) < 2:
        return float(x.mean()), float("nan")
    return float(x.mean()), t975(len(x) - 1) * float(x.std(ddof=1)) / math.sqrt(len(x))


def welch(a: list[float], b: list[float]) -> tuple[float, float, float]:
    """B - A, its Welch 95% half-width, and the Welch-Satterthwaite degrees of freedom (nan
    when neither setup spreads: then there is no interval to give)."""
    xa, xb = np.asarray(a, np.float64), np.asarray(b, np.float64)
    va, vb = xa.var(ddof=1) / len(xa), xb.var(ddof=1) / len(xb)
    se = math.sqrt(va + vb)
    if se == 0:
        return float(xb.mean() - xa.mean()), float("nan"), float("nan")
    df = (va + vb) ** 2 / (va ** 2 / (len(xa) - 1) + vb ** 2 / (len(xb) - 1))
    return float(xb.mean() - xa.mean()), t975(df) * se, float(df)


def report(label: str, rows: list[dict]) -> None:
    for r in rows:
        rates = "  ".join(f"{k} {'-' if v is None else f'{100 * v:.0f}%'}"
                          for k, v in r["rates"].items())
        print(f"  {label:>8}  {r['file']:<40} {r['mean']:7.2f}  fell {100 * r['fell']:3.0f}%  {rates}")
    m, h = summary([r["mean"] for r in rows])
    fell = float(np.mean([r["fell"] for r in rows]))
    print(f"  {label:>8}  mean over {len(rows)} seeds: {m:.2f} +- {h:.2f} (t 95%), fell {100 * fell:.0f}%")


def plot(path: Path, labels: tuple[str, str], setups: tuple[list[dict], list[dict]],
         policy: str | None) -> None:
    """Each seed's held-out score as a dot, its setup's mean and t interval as a bar."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(4.5, 4))
    for x, rows in enumerate(setups):
        values = [r["mean"] for r in rows]
        jitter = np.linspace(-0.12, 0.12, len(values))
        ax.plot(x + jitter, values, "o", alpha=0.7)
        m, h = summary(values)
        ax.errorbar(x + 0.3, m, yerr=h, fmt="s", color="black", capsize=4)
    ax.set_xticks([0, 1], labels)
    ax.set_xlim(-0.5, 1.6)
    ax.set_ylabel(f"held-out return ({policy or 'first policy'}), one dot per seed")
    ax.grid(axis="y", alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--a", nargs="+", type=Path, required=True, help="the reference's files")
    ap.add_argument("--b", nargs="+", type=Path, required=True, help="the challenger's files")
    ap.add_argument("--label-a", default="A")
    ap.add_argument("--label-b", default="B")
    ap.add_argument("--policy", default=None, help="the policy in each file (default: its first)")
    ap.add_argument("--plot", type=Path, default=None, help="also draw the seeds to this PNG")
    args = ap.parse_args(argv)
    a = [score(f, args.policy) for f in args.a]
    b = [score(f, args.policy) for f in args.b]
    if len({r["seeds"] for r in a + b}) > 1:
        raise SystemExit("seed_compare: the files scored different terrain seeds; "
                         "evaluate all of them with the same --episodes / --seed-file")
    if len(a) < 2 or len(b) < 2:
        raise SystemExit("seed_compare: each setup needs at least two seeds for an interval")
    report(args.label_a, a)
    report(args.label_b, b)
    d, h, df = welch([r["mean"] for r in a], [r["mean"] for r in b])
    wins = sum(rb["mean"] > ra["mean"] for ra in a for rb in b)
    print(f"{args.label_b} - {args.label_a}: {d:+.2f} +- {h:.2f} (Welch 95%, {df:.1f} df); "
          f"{args.label_b} above {args.label_a} in {wins} of {len(a) * len(b)} seed pairs")
    if args.plot:
        plot(args.plot, (args.label_a, args.label_b), (a, b), args.policy)


if __name__ == "__main__":
    main()
