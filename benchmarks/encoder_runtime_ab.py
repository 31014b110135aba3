"""The encoder's two runtimes (``vae.runtime``: torch / onnxruntime), interleaved in one process.

    python benchmarks/encoder_runtime_ab.py [--bundle FILE] [--presets fast paper] [--rounds 3]
                                            [--steps 3000]

For each preset: first the convolutions alone (``VAE.rollout_convs``, best of 7 repeats, B = 1,
8, 32 images), then the whole closed loop (``rollout_throughput.closed_loop``, random
candidates, the same tasks for both) at B = 1, 8, 32, the two runtimes alternating which goes
first in each round. Prints each runtime's median env-steps/s and the ratio onnxruntime / torch of
each round and their median (above 1: ONNX Runtime is faster), and checks on the way that both runtimes give every image
the same bits at every batch size (``VAE.convs_batch_invariant``) and how far apart they are.
Ratios within one run are what count on a shared machine.
"""

from __future__ import annotations

import argparse
import statistics

import numpy as np
import torch
from call_overhead import per_call_us  # sibling scripts (benchmarks/ is on sys.path)
from rollout_throughput import closed_loop

from dualm.common.bundle import build_untrained_bundle, load_bundle
from dualm.common.config import ENCODER_RUNTIMES, load_preset

RUNTIMES = ENCODER_RUNTIMES  # ("torch", "onnxruntime")


def best_us(fn, calls: int, repeats: int = 7) -> float:
    """Fastest of ``repeats`` per-call times over ``calls`` calls, in microseconds."""
    return min(per_call_us(fn, calls) for _ in range(repeats))


def convs_alone(bundle, name: str) -> None:
    vae = bundle.vae.channels_last()
    shape = bundle.preset.env.image_shape
    rng = np.random.default_rng(0)
    for b in (1, 8, 32):
        images = torch.from_numpy(rng.integers(0, 256, (b, *shape), dtype=np.uint8))
        calls = max(3, 4000 // (b * (1 if shape[0] * shape[1] <= 64 * 160 else 8)))
        convs = {r: vae.rollout_convs(r) for r in RUNTIMES}  # bound once, as the engine does
        with torch.inference_mode():
            times = {r: best_us(lambda f=f, x=images: f(x), calls) for r, f in convs.items()}
            gap = (convs["onnxruntime"](images) - convs["torch"](images)).abs().max().item()
        print(f"{name} convolutions B={b:<3d} torch {times['torch']:8.0f} us   onnxruntime "
              f"{times['onnxruntime']:8.0f} us   ratio {times['torch'] / times['onnxruntime']:4.2f}x"
              f"   max |difference| {gap:.1e}", flush=True)
    for r in RUNTIMES:
        print(f"{name} {r}: the same bits at every batch size up to 32: "
              f"{vae.convs_batch_invariant(shape, 32, runtime=r)}", flush=True)


def loop_ab(bundle, name: str, slots: int, steps: int, rounds: int) -> None:
    rates: dict[str, list[float]] = {r: [] for r in RUNTIMES}
    for k in range(rounds):
        for r in (RUNTIMES if k % 2 == 0 else RUNTIMES[::-1]):
            rates[r].append(closed_loop(bundle, slots, steps, runtime=r)[0])
    med = {r: statistics.median(v) for r, v in rates.items()}
    # the pair of one round saw the same machine: their ratio is the figure, the spread its noise
    paired = [o / t for o, t in zip(rates["onnxruntime"], rates["torch"], strict=True)]
    runs = "  ".join(f"{r} " + "/".join(f"{x:.0f}" for x in v) for r, v in rates.items())
    print(f"{name} closed loop B={slots:<3d} torch {med['torch']:6.0f} steps/s   onnxruntime "
          f"{med['onnxruntime']:6.0f} steps/s   paired ratio median {statistics.median(paired):4.2f}x"
          f" (rounds {', '.join(f'{x:.2f}' for x in paired)})   (steps/s: {runs})", flush=True)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--bundle", default=None, help="a trained bundle (default: untrained nets)")
    parser.add_argument("--presets", nargs="+", default=["fast", "paper"])
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--steps", type=int, default=3000, help="env steps per measurement")
    args = parser.parse_args()
    torch.set_num_threads(1)
    print(f"torch {torch.__version__}, {torch.backends.cpu.get_cpu_capability()}, one thread",
          flush=True)
    for name in args.presets:
        preset = load_preset(name)
        bundle = load_bundle(args.bundle) if args.bundle else None
        if bundle is None or bundle.preset.env.image_shape != preset.env.image_shape:
            bundle = build_untrained_bundle(preset, seed=0)
        convs_alone(bundle, name)
        steps = args.steps if name == "fast" else max(args.steps // 2, 1)
        for slots in (1, 8, 32):
            loop_ab(bundle, name, slots, steps, args.rounds)


if __name__ == "__main__":
    main()
