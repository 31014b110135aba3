"""The closed loop with the ONNX Runtime encoder in cache-sized chunks against whole blocks.

    python benchmarks/encoder_chunk_ab.py [--presets paper fast] [--slots 8 32] [--rounds 4]
                                          [--steps 3000] [--bundle FILE]

``common/encoder_runtime.py`` runs a block's images through the session ``cache_chunk`` images
at a time. Every image gets the same bits at every batch size, so the chunks change no bit
(checked here on every block before timing); only where each stage's maps live between stages.
Both variants run interleaved in one process (``rollout_throughput.interleaved_ab``, alternating
which goes first; the encoder on ONNX Runtime whatever the bundle's own runtime), on untrained
bundles of each preset (or ``--bundle``), random candidates;
printed: each variant's median env-steps/s, the physics-only ceiling, and the paired ratio
chunked / whole of each round with their median (above 1: the chunks are faster).
"""

from __future__ import annotations

import argparse
import statistics

import numpy as np
import rollout_throughput as rt  # the sibling script (benchmarks/ is on sys.path)
import torch

from dualm.common import encoder_runtime
from dualm.common.bundle import build_untrained_bundle, load_bundle
from dualm.common.config import load_preset

WHOLE = 1 << 62
"""A chunk budget no block reaches: the session runs every block whole (the form before)."""
BUDGET = encoder_runtime.CHUNK_BYTES


def use_chunks(bundle, chunked: bool) -> None:
    """Switch the encoder between chunks and whole blocks: the session is built anew (the VAE
    caches it) with the module's budget, which ``cache_chunk`` reads."""
    encoder_runtime.CHUNK_BYTES = BUDGET if chunked else WHOLE
    bundle.vae._onnx = None


def same_bits(bundle, slots: int) -> bool:
    """Whether the chunked session gives a block of ``slots`` random images the whole one's bits."""
    g = torch.Generator().manual_seed(0)
    images = torch.randint(0, 256, (slots, *bundle.vae.image_shape), dtype=torch.uint8, generator=g)
    out = {}
    for chunked in (True, False):
        use_chunks(bundle, chunked)
        with torch.inference_mode():
            out[chunked] = bundle.vae.rollout_convs("onnxruntime")(images)
    return bool(torch.equal(out[True], out[False]))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--presets", nargs="+", default=["paper", "fast"])
    ap.add_argument("--slots", nargs="+", type=int, default=[8, 32])
    ap.add_argument("--rounds", type=int, default=4)
    ap.add_argument("--steps", type=int, default=3000)
    ap.add_argument("--bundle", default=None, help="a trained bundle instead of untrained ones")
    a = ap.parse_args()
    bundles = ({"bundle": load_bundle(a.bundle)} if a.bundle else
               {p: build_untrained_bundle(load_preset(p), seed=0) for p in a.presets})
    for name, bundle in bundles.items():
        chunk = encoder_runtime.cache_chunk(bundle.vae)
        for slots in a.slots:
            if not same_bits(bundle, slots):
                raise SystemExit(f"{name} B={slots}: the chunks changed the bits; nothing timed")
            ceiling = [rt.ceiling(a.steps)]
            # the encoder on ONNX Runtime whatever the bundle's own runtime (a committed bundle
            # may predate the setting)
            rates = rt.interleaved_ab(bundle, slots, a.steps, a.rounds,
                                      lambda chunked, b=bundle: use_chunks(b, chunked),
                                      runtime="onnxruntime")
            ceiling.append(rt.ceiling(a.steps))
            ratios = [c / w for c, w in zip(rates[True], rates[False], strict=True)]
            top = float(np.mean(ceiling))
            print(f"{name} B={slots} chunk {chunk}: chunked {statistics.median(rates[True]):6.0f} "
                  f"({statistics.median(rates[True]) / top:.2f}x)  whole "
                  f"{statistics.median(rates[False]):6.0f} ({statistics.median(rates[False]) / top:.2f}x)  "
                  f"ceiling {top:.0f}  paired chunked / whole {statistics.median(ratios):.3f} "
                  f"(range {min(ratios):.3f}-{max(ratios):.3f})", flush=True)


if __name__ == "__main__":
    main()
