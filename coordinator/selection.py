"""How much a generation's ranking can tell: the signal-to-noise of selection (no I/O).

Every candidate of a generation plays the same E training terrains (common random numbers), so
its returns form a table ``returns[c, t]``. A two-way split of it,
return[c, t] = mu + cand[c] + terr[t] + resid[c, t], separates what selection is after, the
spread of the candidates' true means, from what hides it: the residual per episode, which is the
simulation's chaos plus the candidate-by-terrain interaction (both are noise for a ranking on E
terrains). The ratio of the two mean squares, E var(row means) / var(resid), is 1 + SNR^2 in
expectation (after a small correction for its degrees of freedom, below), where SNR, the spread
over the residual / sqrt(E), is the signal-to-noise of the generation's ranking. Near 0 the CMA
mean moves at random and more generations will not help; the SNR grows with sqrt(E).

One generation's estimate is itself noisy, and the SNR, a square root of a spread that cannot go
below 0, reads above 0 even where there is no signal (with 32 candidates x 4 episodes, 0.23 on
average and up to 0.75 in 5% of the generations): read it over many generations. ``f_ratio``
averages to exactly 1 there (for normal residuals) and to 1 + SNR^2 elsewhere, so the mean of
``f_ratio - 1`` over generations is an unbiased square of the SNR; ``dualm plot`` smooths that.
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
    """Spread (std) of the candidates' true mean returns: snr x episode_noise / sqrt(E)."""
    episode_noise: float
    """Residual std of one episode's return: chaos plus the candidate-by-terrain interaction."""
    snr: float
    """The signal-to-noise of a ranking on E episodes, candidate_std / (episode_noise /
    sqrt(E)): sqrt(max(f_ratio - 1, 0))."""
    f_ratio: float
    """E var(candidates' mean returns) / residual variance, times (d - 2) / d with d = (C - 1)
    (E - 1) the residual's degrees of freedom (the expectation of 1 / a variance estimate is d /
    (d - 2) times 1 / the variance): 1 + snr^2 in expectation, and 1 where the candidates do not
    differ; unlike snr it falls below 1 as often as chance makes it."""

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
    out (CMA-ES ranks them last whatever the others score). Undefined below 2 episodes, or where
    the residual has 2 degrees of freedom or fewer (e.g. 3 candidates x 2 episodes)."""
    r = np.asarray(returns, np.float64)
    if r.ndim != 2:
        raise ValueError(f"returns must be (candidates, episodes), got shape {r.shape}")
    r = r[np.isfinite(r).all(axis=1)]
    n_c, n_t = r.shape
    d = (n_c - 1) * (n_t - 1)
    if n_c < 2 or n_t < 2 or d <= 2:
        return UNDEFINED
    _, resid_var = split(r)
    between = n_t * float(r.mean(axis=1).var(ddof=1))
    if resid_var == 0.0:  # every episode told the same story: the ranking is exact (or all tie)
        spread = math.sqrt(between / n_t)
        return RankingSignal(spread, 0.0, math.inf if spread > 0 else math.nan,
                             math.inf if spread > 0 else math.nan)
    f = between / resid_var * (d - 2) / d
    snr = math.sqrt(max(f - 1.0, 0.0))
    noise = math.sqrt(resid_var)
    return RankingSignal(snr * noise / math.sqrt(n_t), noise, snr, f)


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


def late_signal(f_ratios: list[float], last: int = 20) -> str | None:
    """A line on how much the ranking could tell over the run's last ``last`` generations (from
    their ``ranking_f``), or None where no generation had one. The mean of f - 1 is an unbiased
    square of the SNR; where its 95% upper bound is below 0.5 (over 10 generations or more),
    the line says that little was left to select on."""
    f = np.array([x for x in f_ratios[-last:] if x is not None and math.isfinite(x)], np.float64)
    if f.size < 2:
        return None
    mean, se = float(f.mean() - 1.0), float(f.std(ddof=1) / math.sqrt(f.size))
    snr, upper = math.sqrt(max(mean, 0.0)), math.sqrt(max(mean + 1.96 * se, 0.0))
    line = (f"ranking signal-to-noise over the last {f.size} generations: {snr:.2f} "
            f"(95% upper bound {upper:.2f})")
    if f.size >= 10 and upper < 0.5:
        line += ("; little to select on: the ranking told the candidates apart hardly better "
                 "than chance, so more generations would move the mean mostly at random")
    return line
