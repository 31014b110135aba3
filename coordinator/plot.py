"""`dualm plot RUN_DIR`: the evolution curves of a run, from ``RUN_DIR/generations.jsonl``, as PNG.

Top: best, mean and median of the candidates' mean (training) returns per generation (mean +- std
shaded) and the best so far. Middle: CMA's step size sigma, and evaluations/s on a second axis;
below it, with two or more episodes per candidate, the signal-to-noise of each generation's
ranking (``coordinator/selection.py``) and its value over 10 generations, against 1. Bottom,
when the run scores its CMA mean on held-out terrains (``held_out_every``): that held-out
return (+- 95% CI) against training episodes, with wall-clock minutes on the top axis.
"""

from __future__ import annotations

import argparse
import gzip
import io
import json
import math
from dataclasses import dataclass
from pathlib import Path

from dualm.common.errors import InvalidInput, MissingFile

PLOT_COLOURS = 64
"""Palette size of a saved plot: line plots need few colours, and a 64-colour PNG is a third of
matplotlib's RGBA one (runs' curves are committed results)."""


def save_plot(fig, out: str | Path, dpi: int = 110) -> None:
    """``fig`` as a palette PNG at ``out`` (what every curve plot of the project is saved with)."""
    from PIL import Image

    buf = io.BytesIO()
    fig.savefig(buf, dpi=dpi, format="png")
    buf.seek(0)
    with Image.open(buf) as im:
        im.convert("RGB").quantize(PLOT_COLOURS, method=Image.Quantize.MEDIANCUT).save(
            out, format="PNG", optimize=True)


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
    """The run's generation summaries, in generation order (a torn last line is skipped).

    A committed run folder may hold its history gzipped (``generations.jsonl.gz``, a fifth of
    the size); a live run directory's plain file comes first."""
    path = Path(run_dir) / "generations.jsonl"
    packed = path.with_name(path.name + ".gz")
    if path.is_file():
        text = path.read_text()
    elif packed.is_file():
        try:
            text = gzip.decompress(packed.read_bytes()).decode()
        except (OSError, EOFError, UnicodeDecodeError) as exc:
            raise InvalidInput(f"{packed}: not a readable gzip of JSON lines ({exc})") from None
    else:
        raise MissingFile(f"no generations.jsonl in {run_dir}")
    rows = {}
    for line in text.splitlines():
        try:
            row = json.loads(line)
        except json.JSONDecodeError:
            continue
        if isinstance(row, dict) and isinstance(row.get("generation"), int):
            rows[row["generation"]] = row
    if not rows:
        raise InvalidInput(f"{path} holds no generation yet")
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
    held = [r for r in rows if r.get("held_out_episodes")]
    mean, std = np.array(_col(rows, "mean")), np.array(_col(rows, "std"))
    snr = np.array(_col(rows, "ranking_snr"))
    ratios = [3, 1.4] + ([1.4] if np.isfinite(snr).any() else []) + ([3] if held else [])
    fig, axes = plt.subplots(len(ratios), 1, figsize=(8, 3.2 * len(ratios)),
                             gridspec_kw={"height_ratios": ratios})
    ax, ax2 = axes[0], axes[1]
    ax.fill_between(g, mean - std, mean + std, alpha=0.2, label="mean ± std")
    ax.plot(g, _col(rows, "best"), label="best")
    ax.plot(g, mean, label="mean")
    ax.plot(g, _col(rows, "median"), label="median", linestyle=":")
    ax.plot(g, _col(rows, "best_so_far"), label="best so far", color="k", linewidth=1)
    ax.set_ylabel("training return (candidates)")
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
    if np.isfinite(snr).any():
        _ranking_panel(axes[2], g, snr, _col(rows, "ranking_f"))
    if held:
        _held_out_panel(axes[-1], held)
    fig.tight_layout()
    out = cfg.out_path
    out.parent.mkdir(parents=True, exist_ok=True)
    save_plot(fig, out)
    plt.close(fig)
    return out


def running_mean(x, window: int = 10):
    """The mean of the finite values among the last ``window`` (NaN where there are none): of
    ``ranking_f - 1`` an unbiased estimate of the squared SNR, which a median is not (the ratio's
    distribution is skewed)."""
    import numpy as np

    out = np.full(len(x), np.nan)
    for i in range(len(x)):
        w = x[max(0, i - window + 1):i + 1]
        w = w[np.isfinite(w)]
        if w.size:
            out[i] = w.mean()
    return out


def smoothed_snr(f_ratio, window: int = 10):
    """The ranking SNR over the last ``window`` generations: the root of the mean of its unbiased
    square, ``ranking_f - 1`` (0 where that mean is negative)."""
    import numpy as np

    return np.sqrt(np.clip(running_mean(np.asarray(f_ratio, np.float64) - 1.0, window), 0.0, None))


def _ranking_panel(ax, g: list[int], snr, f_ratio) -> None:
    """Each generation's ranking SNR (noisy alone, and never below 0) and a running value over 10
    generations from the mean of its unbiased square (f_ratio - 1)."""
    import numpy as np

    ax.plot(g, snr, ".", color="tab:orange", markersize=2, alpha=0.5)
    ax.plot(g, smoothed_snr(f_ratio), color="tab:orange", label="ranking SNR (over 10 generations)")
    ax.axhline(1.0, color="k", linewidth=0.6, linestyle="--")
    ax.set_ylabel("ranking SNR")
    ax.set_ylim(0, max(1.5, float(np.nanquantile(snr, 0.95)) * 1.1))
    ax.legend(loc="upper right", fontsize=8)
    ax.grid(alpha=0.3)


def held_out_curve(rows: list[dict]) -> tuple[list[float], list[float], list[float], list[float]]:
    """(training episodes, wall seconds, held-out mean, 95% CI) of the rows that scored the CMA
    mean. The mean scored in generation g was fit on the episodes before g."""
    held = [r for r in rows if r.get("held_out_episodes")]
    episodes = [float(r["total_episodes"] - r["evaluations"]) for r in held]
    wall = [float(r["elapsed_s"] - r["seconds"]) for r in held]
    return episodes, wall, _col(held, "held_out_mean"), _col(held, "held_out_ci95")


def _held_out_panel(ax, held: list[dict]) -> None:
    import numpy as np

    episodes, wall, m, ci = (np.array(v) for v in held_out_curve(held))
    ax.fill_between(episodes, m - ci, m + ci, alpha=0.2, color="tab:green")
    ax.plot(episodes, m, "o-", color="tab:green", markersize=3,
            label=f"CMA mean, held-out ({held[-1]['held_out_episodes']} full episodes)")
    ax.set_xlabel("training episodes")
    ax.set_ylabel("held-out return")
    ax.grid(alpha=0.3)
    ax.legend(loc="lower right", fontsize=8)
    top = ax.secondary_xaxis("top", functions=(
        lambda e: np.interp(e, episodes, wall / 60), lambda w: np.interp(w, wall / 60, episodes)))
    top.set_xlabel("wall-clock minutes of evolution")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("run_dir", metavar="RUN_DIR", help="run directory (runs/<run>)")
    parser.add_argument("--out", default=None, help="PNG path (default RUN_DIR/evolution.png)")


def run(args: argparse.Namespace) -> int:
    out = main(PlotConfig(run_dir=args.run_dir, out=args.out))
    print(f"wrote {out}")
    return 0
