"""How much a generation's ranking can tell: the signal-to-noise of selection (no I/O).

Every candidate of a generation plays the same E training terrains (common random numbers), so
its returns form a table ``returns[c, t]``. A two-way split of it,
return[c, t] = mu + cand[c] + terr[t] + resid[c, t], separates what selection is after, the
spread of the candidates' true means (std of cand, corrected for the share of the residual that
a row mean over E episodes still carries), from what hides it: the residual per episode, which is
the simulation's chaos plus the candidate-by-terrain interaction (both are noise for a ranking on
E terrains). Their ratio over sqrt(E) is the signal-to-noise of the generation's ranking. Near 0
the CMA mean moves at random (the learning study's round 29 found 0.07-0.35 at its plateau, on 4
episodes); the remedy is more episodes per candidate (the SNR grows with sqrt(E)), not another
step size. One generation's estimate is itself noisy, and since a spread cannot be negative it
reads above 0 even where there is no signal (with 32 candidates, up to about 0.5 by chance): read
it over many generations. ``f_ratio``, the candidates' mean square over the residual's (1 where
there is no signal), averages without that bias; ``dualm plot`` smooths it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class RankingSignal:
    """The split of one generation's returns (NaN where it is undefined: fewer than 2 episodes
    per candidate or fewer than 2 candidates with finite returns)."""

    candidate_std: float
    """Spread (std) of the candidates' true mean returns."""
    episode_noise: float
    """Residual std of one episode's return: chaos plus the candidate-by-terrain interaction."""
    snr: float
    """candidate_std / (episode_noise / sqrt(E)): the signal-to-noise of a ranking on E
    episodes, sqrt(max(f_ratio - 1, 0))."""
    f_ratio: float
    """E var(candidates' mean returns) / residual variance: 1 + snr^2 in expectation, and 1 (on
    average) where the candidates do not differ; unlike snr it can fall below 1."""

    def fields(self) -> dict[str, float]:
        """The generation summary's names for these (``GenerationSummary.ranking_snr``, ...)."""
        return {"ranking_snr": self.snr, "ranking_f": self.f_ratio,
                "candidate_std": self.candidate_std, "episode_noise": self.episode_noise}


UNDEFINED = RankingSignal(math.nan, math.nan, math.nan, math.nan)


def split(returns: np.ndarray) -> tuple[float, float]:
    """(variance of the candidates' true means, residual variance per episode) of
    ``returns[c, t]``, at least 2 x 2 and all finite."""
    n_c, n_t = returns.shape
    grand = returns.mean()
    rows = returns.mean(axis=1)
    resid = returns - rows[:, None] - returns.mean(axis=0)[None, :] + grand
    resid_var = float((resid ** 2).sum() / ((n_c - 1) * (n_t - 1)))
    # A row mean over T episodes carries resid_var / T of noise on top of the true spread.
    return max(float(rows.var(ddof=1)) - resid_var / n_t, 0.0), resid_var


def ranking_signal(returns: np.ndarray) -> RankingSignal:
    """The signal-to-noise of ranking the candidates by their mean over the generation's own
    ``returns[c, t]`` (candidates x shared episodes). Candidates with a non-finite return are left
    out (CMA-ES ranks them last whatever the others score)."""
    r = np.asarray(returns, np.float64)
    if r.ndim != 2:
        raise ValueError(f"returns must be (candidates, episodes), got shape {r.shape}")
    r = r[np.isfinite(r).all(axis=1)]
    if r.shape[0] < 2 or r.shape[1] < 2:
        return UNDEFINED
    true_var, resid_var = split(r)
    n_t = r.shape[1]
    f = n_t * float(r.mean(axis=1).var(ddof=1)) / resid_var if resid_var > 0 else math.inf
    if resid_var == 0.0:  # every episode told the same story: the ranking is exact (or all tie)
        return RankingSignal(math.sqrt(true_var), 0.0, math.inf if true_var > 0 else math.nan,
                             f if true_var > 0 else math.nan)
    noise = math.sqrt(resid_var)
    return RankingSignal(math.sqrt(true_var), noise, math.sqrt(true_var) / (noise / math.sqrt(n_t)), f)


def no_difference_test(returns: np.ndarray, permutations: int = 2000,
                       seed: int = 0) -> tuple[float, float]:
    """(p, 95th percentile of f_ratio) under the hypothesis that no candidate is truly better
    than another: the candidates are then exchangeable on each terrain, so shuffling each
    terrain's column gives tables as likely as the observed one. p is the share of shuffled
    tables whose f_ratio reaches the observed one's. A diagnostic for a large table (e.g. 32
    candidates x 32 terrains, ``benchmarks/chaos_floor.py``), not for a generation's 4 episodes."""
    r = np.asarray(returns, np.float64)
    r = r[np.isfinite(r).all(axis=1)]
    observed = ranking_signal(r).f_ratio
    rng = np.random.default_rng(seed)
    null = np.array([ranking_signal(np.take_along_axis(r, rng.random(r.shape).argsort(axis=0), 0)).f_ratio
                     for _ in range(permutations)])
    return float(np.mean(null >= observed)), float(np.quantile(null, 0.95))
