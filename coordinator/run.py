"""One run's evolution from boundary to boundary: I/O-free, clock-free, driven like ``Dispatcher``.

:class:`EvolutionRun` owns what a checkpoint must hold -- the CMA-ES state, the generation in
progress and its partial results, the validated pick (early stopping), the episode count -- and
nothing about Zenoh, files or time: callers pass the elapsed seconds in. ``begin()`` a
generation, ``accept()`` its results (``Generation.accept``), ``close()`` it into the statistics,
the held-out score, the policies to keep and the boundary checkpoint; ``checkpoint(partial=True)``
at any moment keeps what an unfinished generation already has. The coordinator is a Zenoh
adapter around it; tests and benchmarks drive the same object in-process.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from dualm.common.config import EvolutionConfig
from dualm.coordinator.checkpoint import Checkpoint
from dualm.coordinator.evolution import Evolution, GenerationStats
from dualm.coordinator.generation import Generation


@dataclass(frozen=True)
class Closed:
    """What closing a generation produced (the caller writes it, in this order: summary line,
    checkpoint, policies)."""

    generation: Generation
    stats: GenerationStats
    held_out: Any
    """The validation score of the CMA mean the generation was drawn around (None: not a
    held-out generation)."""
    checkpoint: Checkpoint
    """The boundary: state after tell, before the next ask."""
    mean: np.ndarray
    """The CMA mean after tell (``mean_params.npy``)."""
    best: np.ndarray | None
    """The best candidate, when this generation produced a new best-so-far."""
    validated: np.ndarray | None
    """The CMA mean that just scored best on validation terrains (``validated_params.npy``)."""


class EvolutionRun:
    """The evolution state of one run, between and within generations."""

    def __init__(self, run: str, identity: dict[str, Any], cfg: EvolutionConfig,
                 evolution: Evolution, resumed: Checkpoint | None = None):
        self.run = run
        self.identity = identity
        self.cfg = cfg
        self.evo = evolution
        self.evaluations = resumed.evaluations if resumed else 0
        """Training episodes of all closed generations (resumes included)."""
        self.elapsed_before = resumed.elapsed_s if resumed else 0.0
        """Wall seconds of the invocations before this one."""
        self.best_validated = resumed.best_validated if resumed else -math.inf
        self._partial = dict(resumed.partial) if resumed else {}
        self.numerics: dict[str, str] = \
            dict.fromkeys(resumed.numerics, "the run before this resume") if resumed else {}
        """CPU class -> who asked for tasks on it first, in arrival order (checkpointed as the
        classes; the service's ``note_numerics`` adds to it)."""
        self._boundary_state = evolution.state_bytes()
        self._boundary_rng = np.random.get_state()
        self.current: Generation | None = None
        """The generation in progress (None before the first ``begin``)."""

    @property
    def index(self) -> int:
        """Index of the generation asked next or in progress."""
        return self.evo.generation

    def begin(self) -> tuple[Generation, dict]:
        """Ask the next generation; returns it and the results a resumed checkpoint kept of it."""
        mean = self.evo.mean  # before ask: the mean this generation's candidates are drawn around
        gen = Generation(self.evo.generation, self.cfg, self.evo.ask(), mean)
        done = gen.restore(self._partial)
        self._partial = {}
        self.current = gen
        return gen, done

    def close(self, elapsed_s: float) -> Closed:
        """Tell the finished generation; the boundary checkpoint is taken after tell, with numpy's
        global RNG, before anything asks again."""
        gen = self._current()
        stats = self.evo.tell(gen.training_returns())
        held = gen.held_out_score()
        validated = None
        if held is not None and held.mean > self.best_validated:
            # The best CMA mean on the validation terrains so far: the run's pick (early
            # stopping), scored on other terrains by `dualm evaluate`.
            self.best_validated, validated = held.mean, gen.cma_mean.copy()
        self.evaluations += gen.training_episodes
        self._boundary_state = self.evo.state_bytes()
        self._boundary_rng = np.random.get_state()
        best = self.evo.best_params.copy() \
            if self.evo.best_generation == gen.index and self.evo.best_params is not None else None
        return Closed(gen, stats, held, self.checkpoint(elapsed_s, generation=gen.index + 1),
                      self.evo.mean, best, validated)

    def checkpoint(self, elapsed_s: float, partial: bool = False,
                   generation: int | None = None) -> Checkpoint:
        """The last boundary's state; with ``partial``, plus the results the generation in
        progress already has."""
        got = self.current.partial() if partial and self.current is not None else {}
        return Checkpoint(
            run=self.run, identity=self.identity,
            generation=self.evo.generation if generation is None else generation,
            evolution_state=self._boundary_state, numpy_rng_state=self._boundary_rng,
            best_return=self.evo.best_return, best_params=self.evo.best_params,
            best_generation=self.evo.best_generation, elapsed_s=elapsed_s,
            evaluations=self.evaluations, partial=got, best_validated=self.best_validated,
            numerics=tuple(self.numerics),
        )

    def finished(self, target_return: float | None) -> str | None:
        """The stop rule the evolution itself has reached (the time budget is the caller's)."""
        if self.evo.generation >= self.cfg.generations:
            return "generations"
        if target_return is not None and self.evo.best_return >= target_return:
            return "target_return"
        return None

    def _current(self) -> Generation:
        if self.current is None:
            raise RuntimeError("no generation has begun")
        return self.current
