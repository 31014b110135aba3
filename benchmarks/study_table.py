"""The learning study's table, from the JSON lines of `learning_study.py` runs.

    python benchmarks/study_table.py results/study/*.jsonl [RUN_DIR ...] [--plot results/study/curves.png]

One row per run: its settings (what differs from the fast preset), then the held-out return of
the CMA mean (mean over the evaluation episodes, share that fell) after 1,500 and 6,000 training
episodes and at the end, with the training wall-clock to each (one core each, two runs sharing
the 2-core machine). A run directory of `dualm up` (or its `generations.jsonl`) counts too: its
validation curve (the held-out episodes it scored every K generations) against the training
episodes summed over its generations. With ``--plot``, runs that recorded each generation's
ranking signal (``coordinator/selection.py``) get a third panel: its signal-to-noise over 10
generations, against training episodes.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from dualm.common.errors import UserError
from dualm.coordinator.plot import read_history, save_plot

MARKS = (1500, 6000)


def nearest(evals: list[dict], episodes: int) -> dict | None:
    """The first evaluation at or after ``episodes`` training episodes."""
    after = [e for e in evals if e["episodes"] >= episodes]
    return after[0] if after else None


def cell(e: dict | None) -> str:
    if e is None:
        return "-"
    return f"{e['held_mean']:.1f} ({100 * e['fall']:.0f}% fell) @{e['episodes']}, {e['wall'] / 60:.0f} min"


def _lines(path: Path) -> list[dict]:
    if path.is_dir():  # a run directory, or a committed run folder with its history gzipped
        try:
            return read_history(path)
        except UserError as e:
            raise SystemExit(f"study_table: {e}") from None
    try:
        return [json.loads(x) for x in path.read_text().splitlines() if x.strip()]
    except (OSError, json.JSONDecodeError) as e:
        raise SystemExit(f"study_table: cannot read {path}: {e}") from None


def _run_evals(lines: list[dict]) -> list[dict]:
    """A `dualm up` run's generation lines as the study's eval records."""
    evals, episodes, wall = [], 0, 0.0
    for g in lines:
        episodes += g["evaluations"]
        wall += g["seconds"]
        if g.get("held_out_mean") is not None:
            evals.append({"episodes": episodes, "generation": g["generation"], "wall": wall,
                          "held_mean": g["held_out_mean"], "fall": g["held_out_fell"],
                          "dist": g["held_out_distance"]})
    return evals


def evals_of(path: Path) -> list[dict]:
    lines = _lines(path)
    if lines and lines[0].get("kind") == "generation_summary":
        return _run_evals(lines)
    return [x for x in lines if x.get("type") == "eval"]


def ranking_of(path: Path) -> tuple[list[float], list[float]]:
    """(training episodes, ranking_f) of every generation that recorded its ranking signal."""
    pairs = [(x.get("total_episodes", x.get("episodes")), x["ranking_f"]) for x in _lines(path)
             if x.get("type", "gen") == "gen" and x.get("ranking_f") is not None]
    return [float(e) for e, _ in pairs], [float(f) for _, f in pairs]


def label_of(path: Path) -> str:
    config = next((x for x in _lines(path) if x.get("type") == "config"), {})
    return config.get("label") or (path.name if path.is_dir() else path.stem)


def row(path: Path) -> str:
    evals = evals_of(path)
    last = evals[-1] if evals else None
    return (f"| {label_of(path)} | " + " | ".join(cell(nearest(evals, m)) for m in MARKS)
            + f" | {cell(last)} |")


def plot(paths: list[Path], out: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from dualm.coordinator.plot import smoothed_snr

    signals = {p: ranking_of(p) for p in paths}
    with_signal = any(f for _, f in signals.values())
    fig, axes = plt.subplots(1, 3 if with_signal else 2, figsize=(18 if with_signal else 12, 4.5))
    ax, ax2 = axes[0], axes[1]
    colour = {p: f"C{i % 10}" for i, p in enumerate(paths)}  # one colour per run in every panel
    for p in paths:
        ev = evals_of(p)
        eps = [e["episodes"] for e in ev]
        name = label_of(p)
        ax.plot(eps, [e["held_mean"] for e in ev], "o-", markersize=3, label=name, color=colour[p])
        ax2.plot(eps, [e["dist"] for e in ev], "o-", markersize=3, label=name, color=colour[p])
    ax.set_xlabel("training episodes")
    ax.set_ylabel("held-out return of the CMA mean")
    ax2.set_xlabel("training episodes")
    ax2.set_ylabel("held-out distance walked (world units)")
    if with_signal:  # the ranking's signal-to-noise over 10 generations (coordinator/selection.py)
        for p, (eps, f) in signals.items():
            if f:
                axes[2].plot(eps, smoothed_snr(f), label=label_of(p), color=colour[p])
        axes[2].axhline(1.0, color="k", linewidth=0.6, linestyle="--")
        axes[2].set_xlabel("training episodes")
        axes[2].set_ylabel("ranking SNR on the run's own episodes (10 generations)")
    for a in axes:
        a.grid(alpha=0.3)
    ax.legend(fontsize=7)
    fig.suptitle("learning study: the CMA mean on held-out terrains (full episodes; 32 per point "
                 "in study runs, 16 in service runs)")
    fig.tight_layout()
    save_plot(fig, out)
    plt.close(fig)


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("runs", nargs="+", type=Path,
                    help="learning_study.py JSON lines, or dualm up run directories")
    ap.add_argument("--plot", type=Path, default=None, help="also draw the curves to this PNG")
    args = ap.parse_args(argv)
    print("| configuration | held-out @1,500 episodes | @6,000 | final |")
    print("|---|---|---|---|")
    for p in args.runs:
        print(row(p))
    if args.plot is not None:
        plot(args.runs, args.plot)


if __name__ == "__main__":
    main()
