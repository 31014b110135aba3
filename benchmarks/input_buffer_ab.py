"""A/B of the encoder's kept input buffer (``VAE._input_buffer``) against a fresh float image batch per
call, interleaved in one process, against the physics-only ceiling of the same run.

    python benchmarks/input_buffer_ab.py [--rounds 3] [--steps 4000]

Both variants give the same bits (``tests/test_vae.py``); this measures only the speed of the
closed loop (env-steps/s, random candidates) at `fast` and `paper` sizes. Untrained networks of
each preset (a trained bundle costs the same).
"""

from __future__ import annotations

import argparse

import torch
from rollout_throughput import (  # the sibling script (benchmarks/ is on sys.path)
    ceiling,
    closed_loop,
)

from dualm.common.bundle import build_untrained_bundle
from dualm.common.config import load_preset
from dualm.common.vae import VAE

KEPT = VAE._input_buffer


def fresh(self: VAE, images_uint8: torch.Tensor) -> torch.Tensor:
    """The conversion before the kept buffer: a new tensor every call."""
    return images_uint8.unsqueeze(1).to(self.enc_head.weight.dtype, copy=True)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--steps", type=int, default=4000)
    parser.add_argument("--cases", nargs="+", default=["fast:8", "fast:32", "paper:8", "paper:32"])
    args = parser.parse_args()
    torch.set_num_threads(1)
    tops = [ceiling(args.steps) for _ in range(2)]
    for case in args.cases:
        name, slots = case.split(":")
        bundle = build_untrained_bundle(load_preset(name), seed=0)
        rates: dict[str, list[float]] = {"fresh": [], "kept": []}
        for r in range(args.rounds):
            order = (("fresh", fresh), ("kept", KEPT)) if r % 2 == 0 else (("kept", KEPT), ("fresh", fresh))
            for label, fn in order:
                VAE._input_buffer = fn  # type: ignore[method-assign]
                rates[label].append(closed_loop(bundle, int(slots), args.steps)[0])
        VAE._input_buffer = KEPT  # type: ignore[method-assign]
        tops.append(ceiling(args.steps))
        top = sum(tops[-3:]) / 3
        f, k = (sum(v) / len(v) for v in (rates["fresh"], rates["kept"]))
        print(f"{name:5s} B={slots:>2s}: fresh {[round(v) for v in rates['fresh']]} ({f / top:.3f}x), "
              f"kept {[round(v) for v in rates['kept']]} ({k / top:.3f}x), kept/fresh {k / f:.3f} "
              f"(ceiling {top:.0f} steps/s)", flush=True)


if __name__ == "__main__":
    main()
