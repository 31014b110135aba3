"""Do the candidates of a ``chaos_floor.py --candidates`` report differ at all? A permutation test
on the saved returns, with no episode run.

    python benchmarks/ranking_null.py results/study/round29/snr/*.json

A report's spread of the candidates' true means is a variance estimate truncated at 0, so it
reads above 0 even where no candidate is better than another (with 32 x 32 returns and the
residuals measured at the plateau, by about 0.5). Here the candidates are shuffled within each
terrain (exchangeable when none is better) and the observed ratio of mean squares (1 + the
squared SNR on all the terrains) is set against the shuffled ones' (``coordinator/selection.py``).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from dualm.coordinator.selection import no_difference_test, ranking_signal


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("reports", type=Path, nargs="+", help="chaos_floor.py --json files with candidates")
    ap.add_argument("--permutations", type=int, default=2000)
    a = ap.parse_args()
    print(f"{'report':<22} {'table':>7} {'sigma':>6} {'F':>6} {'F null 95%':>10} {'p':>6} "
          f"{'SNR on all':>10} {'SNR on 4':>8}")
    for path in a.reports:
        sel = json.loads(path.read_text()).get("selection") or {}
        if "returns" not in sel:
            raise SystemExit(f"{path}: no candidates' returns (run chaos_floor.py with --candidates)")
        rows = np.array(sel["returns"], np.float64)
        sig = ranking_signal(rows)
        p, null95 = no_difference_test(rows, a.permutations)
        on4 = sig.snr / np.sqrt(rows.shape[1] / 4)
        print(f"{path.stem:<22} {rows.shape[0]:>3}x{rows.shape[1]:<3} {sel['sigma']:>6.2f} "
              f"{sig.f_ratio:>6.3f} {null95:>10.3f} {p:>6.3f} {sig.snr:>10.2f} {on4:>8.2f}")


if __name__ == "__main__":
    main()
