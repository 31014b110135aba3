"""A quiet-machine A/B of the encoder's input: uint8 -> float32 as one fused multiply (now) against
a cast and then an in-place scale (before; the same bits), interleaved in one process, each
closed-loop rate against the physics-only ceiling measured around the run.

    python benchmarks/fused_cast_ab.py [--rounds 3] [--bundle results/fast/bundle.pt]
"""

from __future__ import annotations

import argparse

import rollout_throughput as rt  # the sibling script (benchmarks/ is on sys.path)
import torch
import torch.nn.functional as F

from dualm.common.bundle import build_untrained_bundle, load_bundle
from dualm.common.config import load_preset
from dualm.common.vae import VAE, _onednn_conv

FUSED = VAE._features


def cast_then_scale(self, images_uint8):
    """``VAE._features`` before the fused cast (the rollout path: channels-last, oneDNN)."""
    x = images_uint8.unsqueeze(1).to(self.enc_head.weight.dtype, copy=True)
    x.mul_(1.0 / 255.0)
    for conv in self.enc:
        x = F.relu(_onednn_conv(conv, x), inplace=True)
    return x.flatten(1)


def use(fused: bool) -> None:
    VAE._features = FUSED if fused else cast_then_scale  # type: ignore[method-assign]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--bundle", default="results/fast/bundle.pt")
    a = ap.parse_args()
    torch.set_num_threads(1)
    fast = load_bundle(a.bundle)
    paper = build_untrained_bundle(load_preset("paper"), seed=0)
    before = [rt.ceiling(6000) for _ in range(2)]
    for bundle, name, slots, steps in ((fast, "fast", 1, 3000), (fast, "fast", 8, 6000),
                                       (fast, "fast", 32, 9000), (paper, "paper", 8, 3000)):
        rates = rt.interleaved_ab(bundle, slots, steps, a.rounds, use)
        f, c = (sum(rates[v]) / len(rates[v]) for v in (True, False))
        print(f"{name} B={slots}: fused {[round(v) for v in rates[True]]}, cast then scale "
              f"{[round(v) for v in rates[False]]} steps/s; fused / before {f / c:.3f}", flush=True)
    use(True)
    after = [rt.ceiling(6000) for _ in range(2)]
    print(f"ceiling before {[round(v) for v in before]}, after {[round(v) for v in after]} steps/s")


if __name__ == "__main__":
    main()
