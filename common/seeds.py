"""The two episode-seed streams: training (evolution) and held-out (evaluation).

Seeds are 31-bit integers (``DualMWalker.reset(seed=...)``). The streams are disjoint by
construction, not by chance: a training seed has bit 30 clear, a held-out seed has it set, so no
terrain an evolution run trains on can ever be one it is evaluated on, whatever the run seed and
however many generations it runs (``tests/test_seeds.py``).

* training: seed i of generation g of a run with seed r is drawn from
  ``SeedSequence(r, spawn_key=(g, i))``; all candidates of a generation share them (common random
  numbers), and they do not depend on how many episodes are asked for;
* held-out (test): seed i is drawn from ``SeedSequence(HELD_OUT_ENTROPY, spawn_key=(i,))``;
  the same list for every run, so every policy is scored on the same terrains (`dualm evaluate`);
* validation: held-out too (bit 30 set), from a root of its own, and never one of the first
  ``TEST_RESERVE`` test seeds. A run scores its CMA mean on these while it evolves (the
  learning curve) and keeps the best-scoring mean: choosing by validation terrains does not
  bias the test terrains' report.
"""

from __future__ import annotations

import numpy as np

HELD_OUT_BIT = 1 << 30
_LOW_BITS = HELD_OUT_BIT - 1
HELD_OUT_ENTROPY = 0x4845_4C44  # "HELD": the held-out stream's root
VALIDATION_ENTROPY = 0x5641_4C49  # "VALI"
TEST_RESERVE = 4096
"""The first this-many held-out seeds are test seeds; validation seeds never equal one."""
START_KINDS = ("pad", "obstacle", "flat", "pits")
"""Where a training episode starts: the course's start pad, the grass just before one of its
obstacles, the pad of the same seed's obstacle-free course, or the pad of the same seed's
course with every obstacle a pit (``DualMWalker.reset``)."""


def _draw(entropy: int, key: tuple[int, ...]) -> int:
    return int(np.random.SeedSequence(entropy, spawn_key=key).generate_state(1)[0]) & _LOW_BITS


def episode_seeds(run_seed: int, generation: int, episodes: int) -> list[int]:
    """The training seeds every candidate of ``generation`` shares (bit 30 clear)."""
    return [_draw(run_seed, (generation, i)) for i in range(episodes)]


def held_out_seeds(n: int) -> list[int]:
    """The first ``n`` held-out seeds (bit 30 set): the evaluation terrains."""
    return [_draw(HELD_OUT_ENTROPY, (i,)) | HELD_OUT_BIT for i in range(n)]


def validation_seeds(n: int) -> list[int]:
    """The first ``n`` validation seeds (held-out half, disjoint from the test seeds)."""
    test = set(held_out_seeds(TEST_RESERVE))
    out: list[int] = []
    i = 0
    while len(out) < n:
        seed = _draw(VALIDATION_ENTROPY, (i,)) | HELD_OUT_BIT
        if seed not in test:
            out.append(seed)
        i += 1
    return out


def is_held_out(seed: int) -> bool:
    return bool(int(seed) & HELD_OUT_BIT)


def episode_starts(generation: int, episodes: int, obstacle_fraction: float,
                   flat_fraction: float = 0.0, pit_fraction: float = 0.0) -> list[str]:
    """Start kind of each training episode of ``generation`` (see ``START_KINDS``).

    Episode k of the run (k = generation * episodes + i) gets u_k = frac(k / golden ratio), a
    low-discrepancy sequence, cut into consecutive shares: ``obstacle`` below obstacle_fraction,
    then ``flat`` for the next flat_fraction, ``pits`` for the next pit_fraction, else ``pad``.
    Any stretch of the run hits the shares within a few episodes, and the choice depends only
    on (generation, i).
    """
    shares = (("obstacle", obstacle_fraction), ("flat", flat_fraction), ("pits", pit_fraction))
    if min(f for _, f in shares) < 0 or sum(f for _, f in shares) > 1:
        raise ValueError("start fractions must be >= 0 and sum to at most 1")
    kinds = []
    for k in range(generation * episodes, (generation + 1) * episodes):
        u = (k * _INV_GOLDEN) % 1.0
        kind, edge = "pad", 0.0
        for name, share in shares:
            edge += share
            if u < edge:
                kind = name
                break
        kinds.append(kind)
    return kinds


_INV_GOLDEN = (5**0.5 - 1) / 2
