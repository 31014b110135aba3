"""One generation as data: the tasks it hands out and the results it has received (no I/O).

A generation of ``popsize`` candidates x ``episodes`` training episodes, all on the same seeds
(common random numbers), plus -- every ``held_out_every`` generations -- ``held_out_episodes``
full episodes of the CMA mean that generated it, on held-out terrains. Those are ordinary tasks
for the fleet (so they are spread over it), keyed as candidate ``popsize``, and never enter
CMA-ES: they are the run's learning curve.

Task keys are (generation, candidate, episode); the held-out tasks come first in the hand-out
order, since they are the generation's longest episodes.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from dualm.common.config import EvolutionConfig
from dualm.common.seeds import episode_seeds, episode_starts, validation_seeds
from dualm.common.spaces import FALL_PENALTY, N_ACTION
from dualm.common.wire import Result, Task, TaskKey

Outcome = tuple[float, int, bool, float, bool, float]
"""(return, steps, fell, distance, stalled, effort) of one task."""
Partial = dict[TaskKey, Outcome]
"""Results already received."""


@dataclass(frozen=True)
class HeldOut:
    """Held-out score of one CMA mean (full episodes, held-out terrains)."""

    episodes: int
    mean: float
    ci95: float
    fell: float
    distance: float


class Generation:
    """The tasks of generation ``index`` and the results received for them."""

    def __init__(self, index: int, cfg: EvolutionConfig, population: np.ndarray,
                 cma_mean: np.ndarray):
        self.index = index
        self.cfg = cfg
        self.population = population
        """(popsize, n_params) float32 candidates."""
        self.cma_mean = np.asarray(cma_mean, np.float32)
        """The distribution mean the candidates were drawn around (scored on held-out terrains)."""
        self.seeds = episode_seeds(cfg.seed, index, cfg.episodes)
        flat = cfg.flat_starts
        if cfg.flat_starts_until and index * cfg.popsize * cfg.episodes >= cfg.flat_starts_until:
            flat = 0.0  # the gait curriculum is over: the course's own terrain from here on
        self.starts = episode_starts(index, cfg.episodes, cfg.obstacle_starts, flat, cfg.pit_starts)
        self.obstacle_scale = cfg.obstacle_scale_at(index)
        """The training courses' obstacle heights (a curriculum; held-out tasks keep 1)."""
        every = cfg.held_out_every
        # The run's learning curve: validation terrains (held out from training and from the
        # test terrains `dualm evaluate` reports on, common/seeds.py).
        self.held_out = validation_seeds(cfg.held_out_episodes) if every and index % every == 0 else []
        shape = (cfg.popsize + 1, max(cfg.episodes, len(self.held_out)))
        self._returns = np.full(shape, np.nan)
        self._steps = np.zeros(shape, np.int64)
        self._fell = np.zeros(shape, bool)
        self._distance = np.zeros(shape)
        self._stalled = np.zeros(shape, bool)
        self._effort = np.zeros(shape)
        self._got = np.zeros(shape, bool)

    # -- tasks ------------------------------------------------------------------------------------
    def task_keys(self) -> list[TaskKey]:
        """Every task of the generation, held-out ones first."""
        g, pop = self.index, self.cfg.popsize
        held = [(g, pop, e) for e in range(len(self.held_out))]
        return held + [(g, c, e) for c in range(pop) for e in range(self.cfg.episodes)]

    def is_task(self, key: TaskKey) -> bool:
        g, c, e = key
        if g != self.index:
            return False
        if c == self.cfg.popsize:
            return e < len(self.held_out)
        return 0 <= c < self.cfg.popsize and 0 <= e < self.cfg.episodes

    def task(self, key: TaskKey, token: int = 0) -> Task:
        """The task of ``key``, carrying lease ``token`` (built with it: a frozen copy per reply
        would cost three times as much, on the coordinator's loop)."""
        g, c, e = key
        if c == self.cfg.popsize:
            return Task(g, c, e, self.held_out[e], self.cma_mean, "pad", full=True, token=token)
        return Task(g, c, e, self.seeds[e], self.population[c], self.starts[e], token=token,
                    obstacle_scale=self.obstacle_scale)

    # -- results ----------------------------------------------------------------------------------
    def accept(self, r: Result) -> None:
        """Record the result of one of this generation's tasks (the dispatcher decided it counts)."""
        self._put(r.key, (r.episode_return, r.steps, r.fell, r.distance, r.stalled, r.effort))

    def _put(self, key: TaskKey, value: Outcome) -> None:
        _, c, e = key
        (self._returns[c, e], self._steps[c, e], self._fell[c, e], self._distance[c, e],
         self._stalled[c, e], self._effort[c, e]) = value
        self._got[c, e] = True

    def restore(self, partial: Partial) -> list[TaskKey]:
        """Take this generation's results from a checkpoint's ``partial``; returns their keys."""
        done = [k for k in partial if self.is_task(k)]
        for k in done:
            self._put(k, partial[k])
        return done

    def partial(self) -> Partial:
        """The results received so far (what a mid-generation checkpoint keeps)."""
        return {(self.index, int(c), int(e)): (float(self._returns[c, e]), int(self._steps[c, e]),
                                               bool(self._fell[c, e]), float(self._distance[c, e]),
                                               bool(self._stalled[c, e]),
                                               float(self._effort[c, e]))
                for c, e in zip(*np.nonzero(self._got), strict=True)}

    @property
    def training_slice(self) -> tuple[slice, slice]:
        return slice(0, self.cfg.popsize), slice(0, self.cfg.episodes)

    def training_returns(self) -> np.ndarray:
        """(popsize, episodes) returns CMA-ES ranks: the env's returns, with the paper's fall
        penalty swapped for ``train_fall_penalty``, ``train_stall_penalty`` added to stalled
        episodes, ``train_step_cost`` per step, ``train_torque_cost`` per unit of motor effort and
        ``train_weight_cost`` per unit of the candidate's squared norm (all five the paper's rule
        by default)."""
        rows, cols = self.training_slice
        swap = self.cfg.train_fall_penalty - FALL_PENALTY
        returns = (self._returns[rows, cols] + swap * self._fell[rows, cols]
                   + self.cfg.train_stall_penalty * self._stalled[rows, cols]
                   + self.cfg.train_step_cost * self._steps[rows, cols]
                   + self.cfg.train_torque_cost * self._effort[rows, cols])
        if self.cfg.train_weight_cost:
            norms = np.square(self.population[rows].astype(np.float64)).sum(axis=1)
            returns = returns + self.cfg.train_weight_cost * norms[:, None]
        return returns

    @property
    def training_episodes(self) -> int:
        return self.cfg.popsize * self.cfg.episodes

    def training_steps(self) -> int:
        rows, cols = self.training_slice
        return int(self._steps[rows, cols].sum())

    def abs_action(self) -> float:
        """Mean of min(|a|, 1) over the training episodes' steps and joints (NaN before any step)."""
        rows, cols = self.training_slice
        steps = self.training_steps()
        return float(self._effort[rows, cols].sum()) / (N_ACTION * steps) if steps else math.nan

    def held_out_score(self) -> HeldOut | None:
        n = len(self.held_out)
        if n == 0:
            return None
        pop = self.cfg.popsize
        r = self._returns[pop, :n]
        ci = 1.96 * float(r.std(ddof=1)) / math.sqrt(n) if n > 1 else math.nan
        return HeldOut(episodes=n, mean=float(r.mean()), ci95=ci,
                       fell=float(self._fell[pop, :n].mean()),
                       distance=float(self._distance[pop, :n].mean()))
