"""How far a run's CMA-ES covariance has moved from where it started (the identity).

    python benchmarks/cma_covariance.py RUN_DIR/checkpoints/gen-000343.ckpt [...]

For each checkpoint: the generation, the step size, pycma's learning rates of the covariance
per generation (c1, the rank-one update, and cmu, the rank-mu update; sep-CMA's own for a sep
run), the eigenvalues of C (min / median / max and the condition number) and the range of the
per-parameter step-size multipliers sqrt(diag C). The rank-mu rate is about 2 mu_eff / n^2 a
generation for n parameters, so in a few hundred generations a full covariance of a few
hundred parameters hardly moves: the search is then an isotropic ES whose metric is the
scaling of the policy's inputs. sep-CMA adapts its diagonal about (n + 2) / 3 times faster.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from dualm.coordinator.checkpoint import load_checkpoint
from dualm.coordinator.evolution import Evolution


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("checkpoints", type=Path, nargs="+")
    for path in ap.parse_args().checkpoints:
        c = Evolution.covariance_of_state(load_checkpoint(path).evolution_state)
        lo, med, hi = c.eigenvalues
        print(f"{path}: generation {c.generation}, n {c.n}, {c.cma}, sigma {c.sigma:.4f}, "
              f"c1 {c.c1:.2e}, cmu {c.cmu:.2e}; eigenvalues of C min {lo:.3f} / median "
              f"{med:.3f} / max {hi:.3f} (condition {c.condition:.2f}); sqrt(diag C) "
              f"{c.std_range[0]:.3f}-{c.std_range[1]:.3f}")


if __name__ == "__main__":
    main()
