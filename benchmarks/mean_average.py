"""Averages of a run's CMA-mean trajectory, as policies to score with `dualm evaluate --params`.

    python benchmarks/mean_average.py RUN_means.npy --out DIR [--last 25 50 100] [--ema 10 25 50]

Input: the (generations, n_params) stack that `learning_study.py --save-means` writes (the CMA
mean after every generation). Output, in DIR: ``last<K>.npy`` (the plain average of the last K
means), ``ema<H>.npy`` (the exponential moving average with a half-life of H generations, started
at the first mean) and ``final.npy`` (the last mean itself), with a line each on stdout giving
its distance from the final mean. On a plateau the mean wanders under the selection noise;
an average of its recent positions is a point nearer the middle of where it wandered.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np


def ema(means: np.ndarray, halflife: float) -> np.ndarray:
    """Exponential moving average of the rows, weight 2^(-1/halflife) on the past per row."""
    decay = 0.5 ** (1.0 / halflife)
    avg = means[0].astype(np.float64)
    for m in means[1:]:
        avg = decay * avg + (1.0 - decay) * m
    return avg


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("means", type=Path)
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--last", type=int, nargs="*", default=[25, 50, 100])
    ap.add_argument("--ema", type=float, nargs="*", default=[10, 25, 50])
    a = ap.parse_args()
    means = np.load(a.means).astype(np.float64)
    if means.ndim != 2 or len(means) < 2:
        raise SystemExit(f"{a.means}: expected a (generations, n_params) stack, got {means.shape}")
    a.out.mkdir(parents=True, exist_ok=True)
    final = means[-1]
    policies = {"final": final}
    policies |= {f"last{k}": means[-k:].mean(axis=0) for k in a.last if k <= len(means)}
    policies |= {f"ema{h:g}": ema(means, h) for h in a.ema}
    for name, p in policies.items():
        np.save(a.out / f"{name}.npy", p.astype(np.float32))
        print(f"{name:8s} |p - final| = {np.linalg.norm(p - final):.3f}  (|final| = "
              f"{np.linalg.norm(final):.3f}, {len(means)} generations)")


if __name__ == "__main__":
    main()
