"""A/B of the engine's convolutions in one call over every slot's image against one call per block
of 8, interleaved in one process (`worker/engine.py` `AT_ONCE_PIXELS` picks between them).

    python benchmarks/convs_at_once_ab.py [--rounds 3] [--steps 3000] [--cases fast:32 paper:32]

Both give the same bits (``tests/test_engine.py``); this prints env-steps/s of the closed loop
(random candidates, untrained networks of each preset) and the ratio at-once / per-block, forcing
each variant whatever the engine would pick.
"""

from __future__ import annotations

import argparse

import numpy as np
import torch
from rollout_throughput import interleaved_ab  # the sibling script (benchmarks/ is on sys.path)

from dualm.common.bundle import build_untrained_bundle
from dualm.common.config import load_preset
from dualm.worker import engine as engine_module

_INIT = engine_module.RolloutEngine.__init__


def forcing(at_once: bool):
    """An engine constructor that sets the convolution path to ``at_once`` after the engine's own
    start-up check (``at_once`` only where that check allows the path at all)."""
    def init(self, *args, **kwargs):
        _INIT(self, *args, **kwargs)
        allowed = self._gather and self.bundle.vae.convs_batch_invariant(
            self.bundle.preset.env.image_shape, len(self._slots))
        self._convs_at_once = at_once and allowed
    return init


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--steps", type=int, default=3000)
    parser.add_argument("--cases", nargs="+", default=["fast:32", "paper:32"])
    args = parser.parse_args()
    torch.set_num_threads(1)
    for case in args.cases:
        name, slots = case.split(":")
        bundle = build_untrained_bundle(load_preset(name), seed=0)
        def use(at_once: bool) -> None:
            engine_module.RolloutEngine.__init__ = forcing(at_once)  # type: ignore[method-assign]

        rates = interleaved_ab(bundle, int(slots), args.steps, args.rounds, use)
        engine_module.RolloutEngine.__init__ = _INIT  # type: ignore[method-assign]
        ratio = np.mean(rates[True]) / np.mean(rates[False])
        print(f"{name:5s} B={slots:>2s}: at once {[round(v) for v in rates[True]]}, per block "
              f"{[round(v) for v in rates[False]]} steps/s, at-once / per-block {ratio:.3f}", flush=True)


if __name__ == "__main__":
    main()
