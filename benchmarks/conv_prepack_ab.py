"""The encoder's convolutions through oneDNN with a prepacked context (``mkldnn_prepacked``, what
``torch.jit.freeze`` uses) against the engine's call (``torch.mkldnn_convolution`` + in-place ReLU),
per stage, interleaved, with a bit-for-bit check of each stage's output.

At one image a stage costs 75-120 us here while oneDNN's own verbose log times the kernel at 11-25
us: the rest is the call's set-up. A prepacked context builds the primitive once, so it could
skip that set-up; this measures whether it does and whether it keeps the bits.

    python benchmarks/conv_prepack_ab.py --bundle results/fast/bundle.pt --batches 1 8
    python benchmarks/conv_prepack_ab.py --bundle results/fast/bundle.pt --onednn-verbose 2>&1 \
        | grep exec,cpu,convolution     # oneDNN's own time per kernel (ms, the last field)
"""

from __future__ import annotations

import argparse
import time

import torch
import torch.nn.functional as F

from dualm.common.bundle import load_bundle
from dualm.common.vae import _onednn_conv

CL = torch.channels_last


def _timed(f, reps: int) -> float:
    t = time.perf_counter()
    for _ in range(reps):
        f()
    return (time.perf_counter() - t) / reps * 1e6


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--bundle", required=True)
    ap.add_argument("--batches", type=int, nargs="+", default=[1, 8])
    ap.add_argument("--reps", type=int, default=300, help="calls per timing")
    ap.add_argument("--rounds", type=int, default=5, help="interleaved A/B rounds")
    ap.add_argument("--onednn-verbose", action="store_true",
                    help="instead: one warm engine call per stage at the first batch size, with "
                         "oneDNN's verbose log on (its kernel times)")
    a = ap.parse_args()
    torch.set_num_threads(1)
    vae = load_bundle(a.bundle).vae
    vae.channels_last()
    h, w = vae.image_shape
    g = torch.Generator().manual_seed(0)
    print(f"torch {torch.__version__}, 1 thread; us per call, median of {a.rounds} interleaved rounds")
    with torch.inference_mode():
        if a.onednn_verbose:
            images = torch.randint(0, 256, (a.batches[0], h, w), dtype=torch.uint8, generator=g)
            for _ in range(20):
                vae.conv_features(images)
            with torch.backends.mkldnn.verbose(torch.backends.mkldnn.VERBOSE_ON):
                vae.conv_features(images)
            return
        for n in a.batches:
            images = torch.randint(0, 256, (n, h, w), dtype=torch.uint8, generator=g)
            x = images.unsqueeze(1).float().mul_(1.0 / 255.0).contiguous(memory_format=CL)
            for i, conv in enumerate(vae.enc):
                ctx = torch.ops.mkldnn_prepacked.conv2d_prepack(
                    conv.weight, conv.bias, list(conv.stride), list(conv.padding),
                    list(conv.dilation), conv.groups, list(x.shape), "relu")


                def engine(x=x, conv=conv):
                    return F.relu(_onednn_conv(conv, x), inplace=True)

                def prepacked(x=x, ctx=ctx):
                    return torch.ops.mkldnn_prepacked.conv2d_run(x, ctx)

                for f in (engine, prepacked):
                    _timed(f, 20)  # warm: primitives created, caches filled
                times: dict[str, list[float]] = {"engine": [], "prepacked": []}
                for _ in range(a.rounds):
                    times["engine"].append(_timed(engine, a.reps))
                    times["prepacked"].append(_timed(prepacked, a.reps))
                med = {k: sorted(v)[len(v) // 2] for k, v in times.items()}
                ref, new = engine(), prepacked()
                same = torch.equal(ref, new.contiguous(memory_format=CL))
                print(f"B={n:3d} stage {i + 1} {tuple(x.shape)}: engine {med['engine']:7.1f}  "
                      f"prepacked {med['prepacked']:7.1f}  prepacked speed-up "
                      f"{med['engine'] / med['prepacked']:.2f}x  same bits: {same}"
                      f"{'' if same else f' (max diff {(ref - new).abs().max().item():.1e})'}")
                x = ref


if __name__ == "__main__":
    main()
