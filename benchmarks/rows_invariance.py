"""Could the engine run the encoder's head, both LSTM cells and the policy on a block's live rows
only, as it runs the convolutions where that keeps the bits? Checks, for 1 to 7 rows against the
same rows in a full block of ``KERNEL_BATCH``, whether each gives the same bits, and times each at
1 row and at a full block.

    python benchmarks/rows_invariance.py --bundle results/fast/bundle.pt
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch

from dualm.common.bundle import load_bundle
from dualm.common.config import PolicyConfig
from dualm.common.policy import BatchedWeights, policy_shape
from dualm.worker.engine import KERNEL_BATCH


def _us(f, reps: int) -> float:
    for _ in range(20):
        f()
    t = time.perf_counter()
    for _ in range(reps):
        f()
    return (time.perf_counter() - t) / reps * 1e6


def _same_rows(f, x: torch.Tensor) -> list[int]:
    """The row counts n < len(x) at which f gives every block of n consecutive rows of x the
    bits it gives them inside the whole x. ``f(x, rows)`` computes the rows ``rows`` (a slice)."""
    whole = f(x, slice(0, len(x)))
    return [n for n in range(1, len(x))
            if all(torch.equal(f(x[i:i + n], slice(i, i + n)), whole[i:i + n])
                   for i in range(len(x) - n + 1))]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--bundle", required=True)
    ap.add_argument("--reps", type=int, default=2000)
    a = ap.parse_args()
    torch.set_num_threads(1)
    b = load_bundle(a.bundle)
    g = torch.Generator().manual_seed(0)
    shape = policy_shape(PolicyConfig(hidden=b.preset.policy.hidden), b.preset)
    weights = BatchedWeights(shape, KERNEL_BATCH)
    rng = np.random.default_rng(0)
    for r in range(KERNEL_BATCH):
        weights.load(r, rng.normal(0, 0.3, shape.n_params).astype(np.float32))

    def lstm(model, nx: int):
        h = model.hidden

        def f(x, rows):  # the same weights for every row
            return torch.cat(model.advance(x[:, :nx], x[:, nx:nx + 4],
                                           (x[:, nx + 4:nx + 4 + h].contiguous(),
                                            x[:, nx + 4 + h:].contiguous())), 1)
        return f, nx + 4 + 2 * h

    nets = {
        "encoder head": (lambda x, rows: b.vae.mean_head(x), b.vae.enc_head.weight.shape[1]),
        "state model cell": lstm(b.state_model, b.state_model.n_x),
        "observation model cell": lstm(b.obs_model, b.obs_model.n_x),
        # row r's own candidate: a block of n rows from row i uses slots i .. i + n - 1
        "policy": (lambda x, rows: weights.forward(x, rows), shape.n_in),
    }
    print(f"torch {torch.__version__}, 1 thread, block of {KERNEL_BATCH} rows")
    with torch.inference_mode():
        for name, (f, n_in) in nets.items():
            x = torch.randn(KERNEL_BATCH, n_in, generator=g)
            same = _same_rows(f, x)
            one = _us(lambda f=f, x=x: f(x[:1], slice(0, 1)), a.reps)
            block = _us(lambda f=f, x=x: f(x, slice(0, KERNEL_BATCH)), a.reps)
            print(f"{name:24s} rows with the block's bits: {','.join(map(str, same)) or 'none':14s}"
                  f"  1 row {one:6.1f} us  {KERNEL_BATCH} rows {block:6.1f} us  "
                  f"(saves {block - one:5.1f} us a step at B = 1)")


if __name__ == "__main__":
    main()
