"""Plot ``chaos_floor.py --candidates`` reports: each candidate's mean return on the common
terrains, sorted, against the band that candidates with no true difference would fill.

    python benchmarks/snr_plot.py results/study/round29/snr/*.json --out snr.png

The band is the candidates' grand mean +- 1.96 residual / sqrt(terrains): where 95% of the means
would lie if every candidate were as good as every other. Points inside it are what selection
ranks on when the signal is that small.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("reports", type=Path, nargs="+", help="chaos_floor.py --json files with candidates")
    ap.add_argument("--out", type=Path, required=True)
    a = ap.parse_args()
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from dualm.coordinator.plot import save_plot

    fig, axes = plt.subplots(1, len(a.reports), figsize=(3.6 * len(a.reports), 3.6), sharey=True,
                             squeeze=False)
    for ax, path in zip(axes[0], a.reports, strict=True):
        report = json.loads(path.read_text())
        sel = report.get("selection")
        if sel is None or "returns" not in sel:
            raise SystemExit(f"{path}: no candidates' returns (run chaos_floor.py with --candidates)")
        rows = np.array(sel["returns"])
        means = np.sort(rows.mean(axis=1))
        half = 1.96 * sel["resid_std"] / np.sqrt(rows.shape[1])
        grand = means.mean()
        ax.axhspan(grand - half, grand + half, color="0.85", label="no true difference (95%)")
        ax.plot(np.arange(len(means)), means, "o", ms=4, label="candidates")
        ax.axhline(report["mean"][0], color="C3", lw=1, label="the policy")
        ax.set_title(f"{path.stem}\nspread {sel['candidate_std']:.2f} (<= {sel['candidate_std_upper95']:.2f}), "
                     f"SNR@4 {sel['snr']['4']:.2f}", fontsize=8)
        ax.set_xlabel(f"candidate (sorted), {rows.shape[1]} terrains each")
    axes[0][0].set_ylabel("mean held-out return")
    axes[0][0].legend(fontsize=7, loc="lower right")
    fig.tight_layout()
    save_plot(fig, a.out)
    print(f"{a.out}: {len(a.reports)} panels")


if __name__ == "__main__":
    main()
