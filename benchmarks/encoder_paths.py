"""The encoder's convolutions through other CPU paths than the engine's, timed in one process.

    python benchmarks/encoder_paths.py [--presets fast paper] [--batches 1 8 32] [--rounds 3]

The engine runs the encoder's convolution stages through oneDNN directly, channels-last, with
in-place ReLUs (``VAE.conv_features``). Issue 9 lists other routes; this times three of them
against it on the same uint8 images, rounds interleaved (which variant runs first alternates),
and says whether each gives the engine's bits:
- ``compile``: ``torch.compile`` of the same stages (inductor on the CPU; it keeps oneDNN for
  the convolutions and fuses the pointwise work around them);
- ``mkldnn``: the stages as ``torch.utils.mkldnn`` modules on oneDNN's blocked tensors (the
  weights reordered once, no layout conversion between the stages);
- ``s2d``: the first stage, whose kernel equals its stride (non-overlapping patches), as a
  space-to-depth view of the uint8 image and one GEMM (the 1/255 folded into the weights); the
  other stages as the engine runs them.
A route that is not bit-identical would change every committed return (a numerics change); one
that is slower is not worth that. Prints microseconds per call and the ratio engine / route
(above 1: the route is faster).
"""

from __future__ import annotations

import argparse
from collections.abc import Callable
from typing import cast

import torch
import torch.nn.functional as F
from call_overhead import per_call_us  # the sibling script (benchmarks/ is on sys.path)
from torch import nn
from torch.utils import mkldnn

from dualm.common.config import load_preset
from dualm.common.vae import VAE, _onednn_conv


def warm_us(fn: Callable[[], torch.Tensor]) -> float:
    """Time of one call, warm, over about a second of calls (their cost spans 0.3-30 ms)."""
    return per_call_us(fn, max(10, round(1e6 / per_call_us(fn, 3))))


def _plain_copy(conv: nn.Module) -> nn.Conv2d:
    c = cast(nn.Conv2d, conv)  # the encoder's stages
    out = nn.Conv2d(c.in_channels, c.out_channels, c.kernel_size, c.stride, c.padding)
    out.load_state_dict(c.state_dict())
    return out.eval()


def routes(vae: VAE, images: torch.Tensor) -> dict[str, Callable[[], torch.Tensor]]:
    """name -> a call that maps the uint8 images to the flattened bottom feature map."""
    convs = list(vae.enc)

    def eager_stages(x: torch.Tensor) -> torch.Tensor:
        h = x.unsqueeze(1).to(torch.float32) * (1.0 / 255.0)
        for conv in convs:
            h = F.relu(conv(h))
        return h.flatten(1)

    compiled = torch.compile(eager_stages, dynamic=False)
    blocked = [mkldnn.to_mkldnn(_plain_copy(c)) for c in convs]

    def on_blocked() -> torch.Tensor:
        h = images.unsqueeze(1).to(torch.float32).mul_(1.0 / 255.0).to_mkldnn()
        for conv in blocked:
            h = torch.relu(conv(h))
        return h.to_dense().flatten(1)

    first = cast(nn.Conv2d, convs[0])
    k = first.kernel_size[0]
    s2d = None
    if first.kernel_size == first.stride == (k, k) and first.padding == (0, 0):
        c_out = first.out_channels
        w = (first.weight.detach().reshape(c_out, k * k).t() / 255.0).contiguous()
        b = first.bias.detach()
        n, height, width = images.shape
        h_out, w_out = height // k, width // k

        def space_to_depth() -> torch.Tensor:
            patches = images[:, : h_out * k, : w_out * k].reshape(n, h_out, k, w_out, k)
            rows = patches.permute(0, 1, 3, 2, 4).to(torch.float32).reshape(-1, k * k)
            h = torch.addmm(b, rows, w).relu_().view(n, h_out, w_out, c_out).permute(0, 3, 1, 2)
            for conv in convs[1:]:
                h = F.relu(_onednn_conv(conv, h), inplace=True)
            return h.flatten(1)
        s2d = space_to_depth

    out: dict[str, Callable[[], torch.Tensor]] = {
        "engine": lambda: vae.conv_features(images),
        "compile": lambda: compiled(images),
        "mkldnn": on_blocked,
    }
    if s2d is not None:
        out["s2d"] = s2d
    return out


def measure(preset: str, batch: int, rounds: int) -> None:
    cfg = load_preset(preset)
    torch.manual_seed(0)
    vae = VAE(tuple(cfg.env.image_shape), cfg.vae).eval().channels_last()
    images = torch.randint(0, 256, (batch, *cfg.env.image_shape), dtype=torch.uint8)
    with torch.inference_mode():
        calls = routes(vae, images)
        reference = calls["engine"]()
        same = {name: torch.equal(call(), reference) for name, call in calls.items()}
        times: dict[str, list[float]] = {name: [] for name in calls}
        for r in range(rounds):
            order = list(calls) if r % 2 == 0 else list(reversed(calls))
            for name in order:
                times[name].append(warm_us(calls[name]))
    engine = min(times["engine"])
    for name, ts in times.items():
        print(f"{preset:5s} B={batch:<3d} {name:8s} {min(ts):8.0f} us/call (rounds "
              f"{min(ts):.0f}-{max(ts):.0f})   engine / route {engine / min(ts):4.2f}x   "
              f"same bits as the engine: {'yes' if same[name] else 'no'}", flush=True)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--presets", nargs="+", default=["fast", "paper"])
    parser.add_argument("--batches", nargs="+", type=int, default=[1, 8, 32])
    parser.add_argument("--rounds", type=int, default=3)
    args = parser.parse_args()
    torch.set_num_threads(1)  # as a worker runs: one core per process
    for preset in args.presets:
        for batch in args.batches:
            measure(preset, batch, args.rounds)


if __name__ == "__main__":
    main()
