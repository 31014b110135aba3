"""CMA-ES over the policy parameters as an I/O-free ask/tell object (Algorithm 1, step 4).

Decisions made here and nowhere else:

* **Fitness sign and NaN policy** (:func:`fitness_from_returns`): the paper maximises the episode
  return; ``cma`` minimises, so fitness = -(mean return over the candidate's episodes), negated in
  that one function. A non-finite mean return maps to :data:`WORST_FITNESS`, on purpose: the
  candidate ranks last instead of poisoning the covariance update.
* **Randomness**: pycma draws its samples through the ``randn`` option; it gets its own seeded
  ``numpy.random.RandomState`` instead of numpy's global generator, so the RNG travels inside the
  pickled strategy and a resumed run samples exactly the candidates an uninterrupted one would.
  (The checkpoint also stores numpy's global RNG state, as a second line of defence.) The
  generator is wrapped in :class:`PrefetchedNormals`, which draws the next generation's normals
  on a thread while the current generation runs: the same values, off the workers' wait.
* **x0 = zeros**: the policy's output layer then gives zero actions; CMA's first generation
  explores around it with ``sigma0``. No random init, so x0 needs no seed.
* **Common random numbers**: all candidates of a generation run on the same episode seeds,
  derived from (run seed, generation, episode index) by ``common.seeds.episode_seeds``, a
  stream disjoint from the held-out evaluation seeds.
"""

from __future__ import annotations

import math
import os
import pickle
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass
from typing import Any

import cma
import numpy as np

from dualm.common.config import ConfigError, EvolutionConfig
from dualm.common.seeds import episode_seeds  # noqa: F401  (the coordinator's seed stream)

WORST_FITNESS = 1.0e9
"""Fitness of a candidate whose mean return is not finite: worse than any real walker's
(returns are bounded by about +-100, fitness = -return)."""


def fitness_from_returns(returns: np.ndarray) -> np.ndarray:
    """(K, E) episode returns -> (K,) float64 fitness for ``cma`` (minimised).

    The only place that negates: fitness = -mean(return); non-finite -> WORST_FITNESS.
    """
    returns = np.asarray(returns, dtype=np.float64)
    with np.errstate(invalid="ignore"):
        fitness = -returns.mean(axis=1)
    fitness[~np.isfinite(fitness)] = WORST_FITNESS
    return fitness


def mean_returns(returns: np.ndarray) -> np.ndarray:
    """(K, E) episode returns -> (K,) mean return per candidate (NaN where any episode is NaN)."""
    return np.asarray(returns, dtype=np.float64).mean(axis=1)


@dataclass(frozen=True)
class GenerationStats:
    """What one ``tell`` reports about the generation it closed."""

    generation: int
    """Index of the generation just told (0-based)."""
    best: float
    """Best candidate mean return in this generation (NaN-free: non-finite counted as -inf)."""
    mean: float
    median: float
    std: float
    worst: float
    sigma: float
    """CMA step size after the update."""
    best_so_far: float
    """Best candidate mean return over all generations so far."""
    best_generation: int
    """Generation in which ``best_so_far`` was reached."""
    nonfinite: int
    """Candidates whose mean return was not finite (ranked worst)."""


_SCRATCH: dict[str, Any] = {"ary": [], "pop_sorted": None, "_tell2_args": {}}
"""pycma attributes written by one tell() and not read by the next ask()/tell() (pycma 4.x sets
``ary = []`` at the next ask; ``pop_sorted`` is read only by integer centring and surrogate
models, and ``_tell2_args`` never), with the value a checkpoint stores for each."""


class PrefetchedNormals:
    """pycma's ``randn``: the standard normals of one seeded ``RandomState``, in stream order,
    with the next generation's drawn ahead on a thread while the current one runs.

    ``ask`` spends most of its time drawing popsize x n normals (legacy Gaussians, ~8 ms at
    64 x 3,044); the workers wait for it at every generation boundary. The draw does not depend on
    ``tell``, so :meth:`prefetch` draws as many as the last ask consumed in the background (numpy
    releases the GIL while it fills the array). Requests are served from that buffer first and the
    stream continues from the generator, so every call returns exactly what ``rng.randn`` would
    have returned: the legacy stream is one sequence whatever the shapes (tested).

    It pickles as ``RandomState.randn`` of a generator at the position handed out so far -- what
    checkpoints held before there was a prefetch -- so the buffer is never stored, checkpoints do
    not name this class, and :func:`_prefetching` wraps the loaded generator again.
    """

    def __init__(self, rng: np.random.RandomState):
        self._rng = rng  # positioned after the buffer
        self._buf = np.empty(0)
        self._used = 0  # values of the buffer handed out
        self._origin: dict[str, Any] = {}  # the generator's state at the buffer's first value
        self._since = 0  # values handed out since the last prefetch: the next generation's need
        self._pending: Future[None] | None = None

    def __call__(self, *shape: int) -> np.ndarray:
        self._join()
        n = math.prod(shape)
        self._since += n
        if self._used == len(self._buf):  # nothing drawn ahead (a first ask, a resume)
            return self._rng.randn(*shape)
        head = self._buf[self._used : self._used + n]
        self._used += len(head)
        if len(head) == n:
            return head.reshape(shape)  # a view: these values are never handed out again
        return np.concatenate([head, self._rng.randn(n - len(head))]).reshape(shape)

    def prefetch(self) -> None:
        """Draw, on a thread, as many values as were handed out since the last prefetch."""
        self._join()
        n, self._since = self._since, 0
        if n:
            self._pending = _drawer().submit(self._refill, n)

    def _refill(self, n: int) -> None:
        end, origin = self._rng.get_state(legacy=False), self._position()
        try:
            buf = np.concatenate([self._buf[self._used :], self._rng.randn(n)])
        except Exception:  # (out of memory): nothing drawn ahead, the next call draws itself
            self._rng.set_state(end)
            return
        self._buf, self._used, self._origin = buf, 0, origin

    def _position(self) -> dict[str, Any]:
        """The generator's state after the values handed out so far."""
        if self._used == len(self._buf):
            return self._rng.get_state(legacy=False)
        if self._used == 0:
            return self._origin
        rng = np.random.RandomState(0)
        rng.set_state(self._origin)
        rng.randn(self._used)  # replay: only where a prefetch guessed the need wrong
        return rng.get_state(legacy=False)

    def _join(self) -> None:
        if self._pending is not None:
            self._pending.result()  # (cleared only once done: an interrupted wait waits again)
            self._pending = None

    def __reduce__(self) -> tuple[Any, ...]:
        self._join()
        return getattr, (_GeneratorAt(self._rng, self._position()), "randn")


class _GeneratorAt:
    """Pickles as a ``RandomState`` in ``state`` -- numpy's own constructor and state, as the
    generator itself pickles -- without making one (a few hundred microseconds at a boundary)."""

    def __init__(self, rng: np.random.RandomState, state: dict[str, Any]):
        self._reduce = (*rng.__reduce__()[:2], state)

    def __reduce__(self) -> tuple[Any, ...]:
        return self._reduce


_DRAWER: ThreadPoolExecutor | None = None


def _drawer() -> ThreadPoolExecutor:
    """One thread for every strategy of the process: a draw is queued, not a thread started
    (starting one waits for the scheduler, milliseconds on a busy machine)."""
    global _DRAWER
    if _DRAWER is None:
        _DRAWER = ThreadPoolExecutor(max_workers=1, thread_name_prefix="cma-normals")
    return _DRAWER


def _drain_drawer() -> None:
    # Before a fork: no draw in flight, so the child inherits finished buffers and a free
    # generator lock, not a future that its missing thread would never complete.
    if _DRAWER is not None:
        _DRAWER.submit(lambda: None).result()


def _forget_drawer() -> None:
    global _DRAWER
    _DRAWER = None  # a forked child has the executor but not its thread: it makes its own


os.register_at_fork(before=_drain_drawer, after_in_child=_forget_drawer)


@dataclass(frozen=True)
class CovarianceSummary:
    """How far a strategy's covariance has moved from the identity it starts at.

    With n parameters pycma's full-covariance rates are about 2 / n^2 (rank one) and
    2 mu_eff / n^2 (rank mu) a generation, so at a few hundred parameters a few hundred
    generations leave C near the identity and the search is an isotropic ES. sep-CMA adapts its
    diagonal (n + 2) / 3 times faster."""

    generation: int
    n: int
    cma: str
    """``full`` or ``sep``."""
    sigma: float
    c1: float
    """Rank-one learning rate per generation (sep-CMA's own rate for a sep strategy)."""
    cmu: float
    """Rank-mu learning rate per generation (likewise), times ``evolution.rank_mu_rate``."""
    eigenvalues: tuple[float, float, float]
    """min, median and max eigenvalue of C (of its diagonal for sep-CMA)."""
    std_range: tuple[float, float]
    """min and max of sqrt(diag C): the per-parameter step-size multipliers."""

    @property
    def condition(self) -> float:
        return self.eigenvalues[2] / self.eigenvalues[0]


def covariance_summary(es: cma.CMAEvolutionStrategy) -> CovarianceSummary:
    """The :class:`CovarianceSummary` of a pycma strategy (full or sep)."""
    sep = bool(es.opts["CMA_diagonal"])
    eig: np.ndarray
    sd: np.ndarray
    if sep:  # pycma 4 keeps sep-CMA's diagonal in sigma_vec's scaling; its C stays 1
        sd = np.broadcast_to(np.asarray(es.sigma_vec.scaling, np.float64), (int(es.N),))
        eig = sd ** 2
    else:
        c = np.asarray(es.sm.C, np.float64)
        eig, sd = np.linalg.eigvalsh(c), np.sqrt(np.diag(c))
    c1, cmu = _rates(es)
    return CovarianceSummary(
        generation=int(es.countiter), n=int(es.N), cma="sep" if sep else "full",
        sigma=float(es.sigma), c1=c1, cmu=cmu,
        eigenvalues=(float(eig.min()), float(np.median(eig)), float(eig.max())),
        std_range=(float(sd.min()), float(sd.max())))


def _rates(es: cma.CMAEvolutionStrategy) -> tuple[float, float]:
    """(c1, cmu) a generation as ``tell`` applies them: for full CMA the sampler's defaults
    times ``CMA_rankone`` / ``CMA_rankmu`` (pycma's ``sp.cmu`` holds the multiplier once more
    and is not what the update uses), for sep-CMA its own rates."""
    if es.opts["CMA_diagonal"]:
        return float(es.sp.c1_sep), float(es.sp.cmu_sep)
    c1 = es.sm.parameters(mueff=es.sp.weights.mueff, lam=es.sp.weights.lambda_)["c1"]
    cmu = es.sm.parameters()["cmu"]
    return float(c1 * es.opts["CMA_rankone"]), float(cmu * es.opts["CMA_rankmu"])


def _check_rates(es: cma.CMAEvolutionStrategy) -> None:
    """pycma does not clip full CMA's multiplied rate: c1 + cmu >= 1 would make C indefinite."""
    c1, cmu = _rates(es)
    if not es.opts["CMA_diagonal"] and c1 + cmu >= 1.0:
        raise ConfigError(f"evolution.rank_mu_rate {es.opts['CMA_rankmu']:g} makes c1 + cmu = "
                          f"{c1 + cmu:.3g} at {es.N} parameters; it must stay below 1")


def set_randn(es: cma.CMAEvolutionStrategy, randn: Any) -> None:
    """Make ``randn`` the strategy's sampler of standard normals, everywhere pycma keeps one: its
    options, the options it was given and its sampler."""
    es.opts["randn"] = es.inputargs["inopts"]["randn"] = es.sm.randn = randn


def _prefetching(es: cma.CMAEvolutionStrategy) -> PrefetchedNormals:
    """The strategy's ``randn`` as a :class:`PrefetchedNormals`; a checkpoint written before
    there was one holds ``RandomState.randn`` itself, and is rewired at the same position."""
    randn = es.opts["randn"]
    if not isinstance(randn, PrefetchedNormals):
        randn = PrefetchedNormals(randn.__self__)
        set_randn(es, randn)
    return randn


def _without_archive(es: cma.CMAEvolutionStrategy) -> cma.CMAEvolutionStrategy:
    """Drop pycma's archive of sent solutions where its genotype-phenotype map is the identity
    (ours always is: no bounds, no variable scaling; ``CMA_stds`` scales sigma, not the map).

    The archive maps each asked phenotype back to its genotype by hashing the 3,044 values of
    every candidate in ``ask`` and again in ``tell`` (~1.3 ms of a 9 ms popsize-64 generation).
    Under the identity its lookup falls back to the phenotype itself; a point it does not know
    is also repaired (clipped to a Mahalanobis norm, about one sample in 400 at n = 3,044), so
    ``tell`` says ``check_points=False``: all told points are asked ones, never repaired, as with
    the archive. Samples, means and step sizes stay bit for bit the same (tested); old
    checkpoints load either way."""
    if es.gp.isidentity:
        es.sent_solutions = cma.evolution_strategy.get_CMASolutionDict(False)()
    return es


class Evolution:
    """CMA-ES ask/tell over ``n_params`` policy parameters; no I/O, no clocks.

    ``ask()`` returns the current generation's population (asking twice before ``tell`` returns
    the same population); ``tell(returns)`` takes the (popsize, episodes) episode returns.
    """

    def __init__(self, n_params: int, cfg: EvolutionConfig, stds: np.ndarray | None = None,
                 x0: np.ndarray | None = None):
        """``stds``: per-parameter multipliers of sigma0 (pycma's ``CMA_stds``), or None.
        ``x0``: the initial mean (default zeros), e.g. a policy evolved on an earlier bundle."""
        if n_params <= 0:
            raise ValueError(f"n_params must be positive, got {n_params}")
        self.n_params = int(n_params)
        self.cfg = cfg
        self.generation = 0
        """Number of generations told so far (= index of the next generation to ask)."""
        self.best_return = -math.inf
        self.best_params: np.ndarray | None = None
        self.best_generation = -1
        self._asked: list[np.ndarray] | None = None
        self._population = np.empty((0, self.n_params), np.float32)
        rng = np.random.RandomState(cfg.seed)
        opts: dict[str, Any] = {
            "popsize": cfg.popsize,
            "randn": PrefetchedNormals(rng),
            "seed": np.nan,  # pycma: no global seeding; sampling goes through ``randn`` above
            # a bool: an integer k would switch to a full sampler after k iterations, and pycma
            # makes that one without our ``randn`` (it would draw from numpy's global generator)
            "CMA_diagonal": cfg.cma == "sep",
            "verbose": -9,
            "verb_disp": 0,
            "verb_log": 0,
            "verb_filenameprefix": "",
        }
        if cfg.rank_mu_rate != 1.0:
            opts["CMA_rankmu"] = cfg.rank_mu_rate
        if cfg.mirrored:
            # Every candidate's antithetic twin, unconditionally (pycma's default mirrors only
            # populations under 6, selectively).
            opts.update(CMA_mirrors=cfg.popsize // 2, CMA_mirrormethod=0)
        if x0 is None:
            x0 = np.zeros(self.n_params)
        elif np.shape(x0) != (self.n_params,) or not np.isfinite(x0).all():
            raise ValueError(f"x0 must be {self.n_params} finite values, got shape {np.shape(x0)}")
        x0 = np.asarray(x0, np.float64)
        self._free: np.ndarray | None = None
        """Indices CMA-ES searches where some are held at x0 (a step-size factor of 0), else None."""
        self._held = x0.copy()
        if stds is not None:
            stds = np.asarray(stds, np.float64)
            if stds.shape != (self.n_params,):
                raise ValueError(f"stds must have {self.n_params} entries, got {stds.shape}")
            if (stds == 0.0).any():
                if not (stds > 0.0).any():
                    raise ValueError("every parameter is held at x0: nothing to search")
                self._free = np.flatnonzero(stds > 0.0)
                stds, x0 = stds[self._free], x0[self._free]
            opts["CMA_stds"] = stds
        self._es = _without_archive(cma.CMAEvolutionStrategy(x0, cfg.sigma0, opts))
        self._normals = _prefetching(self._es)
        _check_rates(self._es)

    # -- ask / tell ------------------------------------------------------------------------------
    def ask(self) -> np.ndarray:
        """(popsize, n_params) float32 candidates of generation ``self.generation``: converted
        once, the same array until ``tell`` (callers must not write to it; it stays writeable
        because ``torch.from_numpy`` warns on a read-only one)."""
        if self._asked is None:
            self._asked = self._es.ask()
            self._normals.prefetch()  # the next generation's samples, while this one runs
            self._population = self._whole(np.asarray(self._asked)).astype(np.float32)
        return self._population

    def _whole(self, searched: np.ndarray) -> np.ndarray:
        """Full parameter vectors (float64, ..., n_params) from the searched coordinates."""
        if self._free is None:
            return searched
        whole = np.broadcast_to(self._held, (*searched.shape[:-1], self.n_params)).copy()
        whole[..., self._free] = searched
        return whole

    def tell(self, returns: np.ndarray) -> GenerationStats:
        """Update CMA with the episode returns of the asked population; returns the stats."""
        if self._asked is None:
            raise RuntimeError("tell() before ask()")
        returns = np.asarray(returns, dtype=np.float64)
        if returns.shape != (self.cfg.popsize, self.cfg.episodes):
            raise ValueError(
                f"returns must be ({self.cfg.popsize}, {self.cfg.episodes}), got {returns.shape}"
            )
        fitness = fitness_from_returns(returns)
        population = self.ask()
        # check_points=False: every told point is one we asked, so none is repaired -- what the
        # archive's lookup gave (an unknown point would be clipped to a Mahalanobis norm).
        self._es.tell(self._asked, fitness.tolist(), check_points=False)
        self._asked = None
        self._bound_mean()
        means = mean_returns(returns)
        finite = np.isfinite(means)
        ranked = np.where(finite, means, -np.inf)
        best_i = int(np.argmax(ranked))
        if finite[best_i] and means[best_i] > self.best_return:
            self.best_return = float(means[best_i])
            self.best_params = population[best_i].copy()
            self.best_generation = self.generation
        vals = means[finite] if finite.any() else np.array([math.nan])
        stats = GenerationStats(
            generation=self.generation,
            best=float(ranked[best_i]) if finite.any() else math.nan,
            mean=float(vals.mean()),
            median=float(np.median(vals)),
            std=float(vals.std()),
            worst=float(vals.min()),
            sigma=float(self._es.sigma),
            best_so_far=self.best_return,
            best_generation=self.best_generation,
            nonfinite=int((~finite).sum()),
        )
        self.generation += 1
        return stats

    def _bound_mean(self) -> None:
        """``mean_norm_bound``: the updated mean scaled back onto the ball, in place (pycma
        samples the next generation around ``es.mean``; its paths keep the unbounded step).
        With held blocks the norm is that of the searched coordinates, the part that moves."""
        bound = self.cfg.mean_norm_bound
        norm = float(np.linalg.norm(self._es.mean))
        if bound > 0.0 and norm > bound:
            self._es.mean *= bound / norm

    # -- state -----------------------------------------------------------------------------------
    @property
    def mean(self) -> np.ndarray:
        """Current CMA distribution mean (float64, n_params; held coordinates at x0)."""
        return self._whole(np.array(self._es.mean, dtype=np.float64))

    @property
    def sigma(self) -> float:
        return float(self._es.sigma)

    def covariance(self) -> CovarianceSummary:
        """How far the covariance has moved from the identity (:class:`CovarianceSummary`)."""
        return covariance_summary(self._es)

    @staticmethod
    def covariance_of_state(data: bytes) -> CovarianceSummary:
        """:meth:`covariance` of a :meth:`state_bytes` snapshot (a checkpoint's), without the
        run's config."""
        return covariance_summary(pickle.loads(data)["es"])

    def state_bytes(self) -> bytes:
        """Everything needed to continue exactly: pycma's strategy (with its RNG) and bookkeeping.

        Taken at a generation boundary (after ``tell``, before the next ``ask``).
        """
        if self._asked is not None:
            raise RuntimeError("state is taken between tell() and the next ask()")
        es = self._es.__dict__
        # The last iteration's scratch arrays (three popsize x n copies of the population: 90% of
        # a sep-CMA state) are not read again: the next ask() starts from empty ones.
        scratch = {k: es[k] for k in _SCRATCH if k in es}
        es.update(_SCRATCH)  # (before the first tell some of them do not exist yet)
        try:
            return pickle.dumps(
                {
                    "es": self._es,
                    "generation": self.generation,
                    "best_return": self.best_return,
                    "best_params": self.best_params,
                    "best_generation": self.best_generation,
                    "free": self._free,
                    "held": self._held if self._free is not None else None,
                },
                protocol=pickle.HIGHEST_PROTOCOL,
            )
        finally:
            for k in _SCRATCH.keys() - scratch.keys():
                del es[k]
            es.update(scratch)

    @classmethod
    def from_state_bytes(cls, data: bytes, n_params: int, cfg: EvolutionConfig) -> Evolution:
        """Rebuild from :meth:`state_bytes` (the checkpoint checks config and bundle first)."""
        state = pickle.loads(data)
        self = cls.__new__(cls)
        self.n_params = int(n_params)
        self.cfg = cfg
        self._es = _without_archive(state["es"])
        self._normals = _prefetching(self._es)
        self.generation = int(state["generation"])
        self.best_return = float(state["best_return"])
        self.best_params = state["best_params"]
        self.best_generation = int(state["best_generation"])
        self._asked = None
        self._population = np.empty((0, self.n_params), np.float32)
        self._free = state.get("free")  # (a checkpoint from before held blocks has none)
        held = state.get("held")
        self._held = np.zeros(self.n_params) if held is None else np.asarray(held, np.float64)
        searched = self.n_params if self._free is None else len(self._free)
        if int(self._es.N) != searched or self._held.shape != (self.n_params,):
            raise ValueError(f"saved CMA state has {self._es.N} parameters, expected {n_params}")
        return self
