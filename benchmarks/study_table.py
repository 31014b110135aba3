"""The learning study's table, from the JSON lines of `learning_study.py` runs.

    python benchmarks/study_table.py results/study/*.jsonl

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


def main(paths: list[str]) -> None:
    print("| configuration | held-out @1,500 episodes | @6,000 | final |")
    print("|---|---|---|---|")
    for p in paths:
        print(row(Path(p)))


if __name__ == "__main__":
    main(sys.argv[1:])
