"""A/B of the rollout encoder's convolutions as packed, ReLU-fused oneDNN calls against plain
oneDNN calls followed by an in-place ReLU, interleaved in one process (`common/vae.py`
`_conv_relu_packed`).

    python benchmarks/fused_conv_ab.py [--rounds 4] [--steps 3000] [--cases fast:1 fast:8 fast:32 paper:8]

Both give the same bits (``tests/test_vae.py``; the committed results replay either way); this
prints env-steps/s of the closed loop (random candidates, untrained networks of each preset) and
the ratio fused / plain, alternating which variant runs first in each round.
"""

from __future__ import annotations

import argparse

import numpy as np
import torch
from rollout_throughput import interleaved_ab  # the sibling script (benchmarks/ is on sys.path)

from dualm.common import vae as vae_module
from dualm.common.bundle import build_untrained_bundle
from dualm.common.config import load_preset


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rounds", type=int, default=4)
    parser.add_argument("--steps", type=int, default=3000)
    parser.add_argument("--cases", nargs="+", default=["fast:1", "fast:8", "fast:32", "paper:8"])
    args = parser.parse_args()
    if not vae_module._POINTWISE:
        raise SystemExit("this torch has no fused oneDNN convolution: nothing to compare")
    torch.set_num_threads(1)
    for case in args.cases:
        name, slots = case.split(":")
        bundle = build_untrained_bundle(load_preset(name), seed=0)
        def use(fused: bool) -> None:
            vae_module._POINTWISE = fused

        rates = interleaved_ab(bundle, int(slots), args.steps, args.rounds, use)
        vae_module._POINTWISE = True
        ratio = np.median(rates[True]) / np.median(rates[False])
        print(f"{name:5s} B={slots:>2s}: fused {[round(v) for v in rates[True]]}, plain "
              f"{[round(v) for v in rates[False]]} steps/s, fused / plain (medians) {ratio:.3f}",
              flush=True)


if __name__ == "__main__":
    main()
