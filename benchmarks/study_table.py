"""The learning study's table, from the JSON lines of `learning_study.py` runs.

    python benchmarks/study_table.py results/study/*.jsonl [--plot results/study/curves.png]

One row per run: its settings (what differs from the fast preset), then the held-out return of
the CMA mean (mean over the evaluation episodes, share that fell) after 1,500 and 6,000 training
episodes and at the end, with the training wall-clock to each (one core each, two runs sharing
the 2-core machine).
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

MARKS = (1500, 6000)


def nearest(evals: list[dict], episodes: int) -> dict | None:
    """The first evaluation at or after ``episodes`` training episodes."""
    after = [e for e in evals if e["episodes"] >= episodes]
    return after[0] if after else None


def cell(e: dict | None) -> str:
    if e is None:
        return "-"
    return f"{e['held_mean']:.1f} ({100 * e['fall']:.0f}% fell) @{e['episodes']}, {e['wall'] / 60:.0f} min"


def row(path: Path) -> str:
    lines = [json.loads(x) for x in path.read_text().splitlines() if x.strip()]
    evals = [x for x in lines if x.get("type") == "eval"]
    config = next((x for x in lines if x.get("type") == "config"), {})
    label = config.get("label") or path.stem
    last = evals[-1] if evals else None
    return f"| {label} | " + " | ".join(cell(nearest(evals, m)) for m in MARKS) + f" | {cell(last)} |"


def evals_of(path: Path) -> list[dict]:
    lines = [json.loads(x) for x in path.read_text().splitlines() if x.strip()]
    return [x for x in lines if x.get("type") == "eval"]


def plot(paths: list[Path], out: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax, ax2) = plt.subplots(1, 2, figsize=(12, 4.5))
    for p in paths:
        ev = evals_of(p)
        eps = [e["episodes"] for e in ev]
        ax.plot(eps, [e["held_mean"] for e in ev], "o-", markersize=3, label=p.stem)
        ax2.plot(eps, [e["dist"] for e in ev], "o-", markersize=3, label=p.stem)
    ax.set_xlabel("training episodes")
    ax.set_ylabel("held-out return of the CMA mean")
    ax2.set_xlabel("training episodes")
    ax2.set_ylabel("held-out distance walked (world units)")
    for a in (ax, ax2):
        a.grid(alpha=0.3)
    ax.legend(fontsize=7)
    fig.suptitle("learning study: the CMA mean on held-out terrains (32 full episodes per point)")
    fig.tight_layout()
    fig.savefig(out, dpi=110)
    plt.close(fig)


def main(argv: list[str]) -> None:
    out = None
    if "--plot" in argv:
        i = argv.index("--plot")
        out, argv = Path(argv[i + 1]), argv[:i] + argv[i + 2:]
    print("| configuration | held-out @1,500 episodes | @6,000 | final |")
    print("|---|---|---|---|")
    for p in argv:
        print(row(Path(p)))
    if out is not None:
        plot([Path(p) for p in argv], out)


if __name__ == "__main__":
    main(sys.argv[1:])
