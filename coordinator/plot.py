"""`dualm plot RUN_DIR`: the evolution curves of a run, from ``RUN_DIR/generations.jsonl``, as PNG.

Top: best, mean and median of the candidates' mean returns per generation (mean +- std shaded)
and the best so far. Bottom: CMA's step size sigma, and evaluations/s on a second axis.
"""

from __future__ import annotations

import argparse
import json
import math
from dataclasses import dataclass
from pathlib import Path


@dataclass(frozen=True)
class PlotConfig:
    """Which run to draw and where."""

    run_dir: str
    """A run directory holding ``generations.jsonl``."""
    out: str | None = None
    """PNG path (default ``RUN_DIR/evolution.png``)."""

    @property
    def out_path(self) -> Path:
        return Path(self.out) if self.out else Path(self.run_dir) / "evolution.png"


def read_history(run_dir: str | Path) -> list[dict]:
    """The run's generation summaries, in generation order (a torn last line is skipped)."""
    path = Path(run_dir) / "generations.jsonl"
    if not path.is_file():
        raise FileNotFoundError(f"no generations.jsonl in {run_dir}")
    rows = {}
    for line in path.read_text().splitlines():
        try:
            row = json.loads(line)
        except json.JSONDecodeError:
            continue
        if isinstance(row, dict) and isinstance(row.get("generation"), int):
            rows[row["generation"]] = row
    if not rows:
        raise ValueError(f"{path} holds no generation yet")
    return [rows[g] for g in sorted(rows)]


def _col(rows: list[dict], key: str) -> list[float]:
    return [math.nan if r.get(key) is None else float(r[key]) for r in rows]


def main(cfg: PlotConfig) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    rows = read_history(cfg.run_dir)
    g = [r["generation"] for r in rows]
    mean, std = np.array(_col(rows, "mean")), np.array(_col(rows, "std"))
    fig, (ax, ax2) = plt.subplots(2, 1, figsize=(8, 6), sharex=True,
                                  gridspec_kw={"height_ratios": [3, 1.4]})
    ax.fill_between(g, mean - std, mean + std, alpha=0.2, label="mean ± std")
    ax.plot(g, _col(rows, "best"), label="best")
    ax.plot(g, mean, label="mean")
    ax.plot(g, _col(rows, "median"), label="median", linestyle=":")
    ax.plot(g, _col(rows, "best_so_far"), label="best so far", color="k", linewidth=1)
    ax.set_ylabel("mean episode return")
    ax.set_title(f"{rows[-1].get('run', Path(cfg.run_dir).name)}: CMA-ES over the policy")
    ax.legend(loc="lower right", fontsize=8)
    ax.grid(alpha=0.3)
    ax2.plot(g, _col(rows, "sigma"), color="tab:purple")
    ax2.set_ylabel("sigma", color="tab:purple")
    ax2.set_xlabel("generation")
    ax2.grid(alpha=0.3)
    ax3 = ax2.twinx()
    ax3.plot(g, _col(rows, "evaluations_per_s"), color="tab:gray", linewidth=0.8)
    ax3.set_ylabel("evaluations/s", color="tab:gray")
    fig.tight_layout()
    out = cfg.out_path
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("run_dir", metavar="RUN_DIR", help="run directory (runs/<run>)")
    parser.add_argument("--out", default=None, help="PNG path (default RUN_DIR/evolution.png)")


def run(args: argparse.Namespace) -> int:
    out = main(PlotConfig(run_dir=args.run_dir, out=args.out))
    print(f"wrote {out}")
    return 0
