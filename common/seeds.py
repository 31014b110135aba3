"""The two episode-seed streams: training (evolution) and held-out (evaluation).

Seeds are 31-bit integers (``DualMWalker.reset(seed=...)``). The streams are disjoint by
construction, not by chance: a training seed has bit 30 clear, a held-out seed has it set, so no
terrain an evolution run trains on can ever be one it is evaluated on, whatever the run seed and
however many generations it runs (``tests/test_seeds.py``).

* training: seed i of generation g of a run with seed r is drawn from
  ``SeedSequence(r, spawn_key=(g, i))``; all candidates of a generation share them (common random
  numbers), and they do not depend on how many episodes are asked for;
* held-out: seed i is drawn from ``SeedSequence(HELD_OUT_ENTROPY, spawn_key=(i,))``; the same
  list for every run, so every policy is scored on the same terrains.
"""

from __future__ import annotations

import numpy as np

HELD_OUT_BIT = 1 << 30
_LOW_BITS = HELD_OUT_BIT - 1
HELD_OUT_ENTROPY = 0x4845_4C44  # "HELD": the held-out stream's root
START_KINDS = ("pad", "obstacle")


def _draw(entropy: int, key: tuple[int, ...]) -> int:
    return int(np.random.SeedSequence(entropy, spawn_key=key).generate_state(1)[0]) & _LOW_BITS


def episode_seeds(run_seed: int, generation: int, episodes: int) -> list[int]:
    """The training seeds every candidate of ``generation`` shares (bit 30 clear)."""
    return [_draw(run_seed, (generation, i)) for i in range(episodes)]


def held_out_seeds(n: int) -> list[int]:
    """The first ``n`` held-out seeds (bit 30 set): the evaluation terrains."""
    return [_draw(HELD_OUT_ENTROPY, (i,)) | HELD_OUT_BIT for i in range(n)]


def is_held_out(seed: int) -> bool:
    return bool(int(seed) & HELD_OUT_BIT)


def episode_starts(generation: int, episodes: int, obstacle_fraction: float) -> list[str]:
    """Start kind of each training episode of ``generation``: ``obstacle`` for a share
    ``obstacle_fraction`` of all episodes of the run, spread evenly (episode k of the run starts
    before an obstacle when floor(f * (k + 1)) > floor(f * k)), else ``pad``."""
    f = float(obstacle_fraction)
    ks = range(generation * episodes, (generation + 1) * episodes)
    return ["obstacle" if int(f * (k + 1)) > int(f * k) else "pad" for k in ks]
