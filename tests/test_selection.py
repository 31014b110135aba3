"""The ranking signal-to-noise of a generation (coordinator/selection.py)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from dualm.coordinator.selection import ranking_signal, split


def table(n_c=400, n_t=16, spread=1.0, noise=4.0, terrain=5.0, seed=0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return (rng.normal(0, spread, (n_c, 1)) + rng.normal(0, terrain, (1, n_t))
            + rng.normal(0, noise, (n_c, n_t)))


def test_it_recovers_a_known_spread_and_noise():
    sig = ranking_signal(table())
    assert sig.candidate_std == pytest.approx(1.0, abs=0.15)
    assert sig.episode_noise == pytest.approx(4.0, abs=0.1)
    assert sig.snr == pytest.approx(1.0 / (4.0 / 4.0), abs=0.2)  # sqrt(16) = 4
    assert sig.f_ratio == pytest.approx(1 + sig.snr ** 2)


def test_shared_terrains_cancel_and_the_snr_grows_with_the_episodes():
    base = table(n_t=64, seed=1)
    harder = base + np.linspace(-30, 30, 64)[None, :]  # each terrain's difficulty: common to all
    assert split(harder) == pytest.approx(split(base))
    four, sixty_four = ranking_signal(base[:, :4]), ranking_signal(base)
    assert sixty_four.snr / four.snr == pytest.approx(4.0, rel=0.35)  # sqrt(64 / 4)


def test_pure_noise_has_no_signal_on_average():
    sig = ranking_signal(table(spread=0.0, seed=2))
    assert sig.snr < 0.25 and sig.episode_noise == pytest.approx(4.0, abs=0.1)
    # One generation of 32 x 4 reads above 0 by chance; the ratio of mean squares averages to 1.
    for n_t in (2, 4):  # the raw ratio of mean squares would average 31/29 = 1.07 at 32 x 2
        gens = [ranking_signal(table(n_c=32, n_t=n_t, spread=0.0, seed=s)) for s in range(600)]
        assert np.mean([g.snr for g in gens]) > 0.15
        assert np.mean([g.f_ratio for g in gens]) == pytest.approx(1.0, abs=0.035)
    assert all(g.snr ** 2 == pytest.approx(max(g.f_ratio - 1, 0.0)) for g in gens)


def test_undefined_where_a_split_is_impossible():
    for r in (table(n_t=1), table(n_c=1), np.full((3, 4), np.nan), table(n_c=3, n_t=2)):
        sig = ranking_signal(r)
        assert all(math.isnan(v) for v in sig.fields().values())
    with pytest.raises(ValueError, match="candidates, episodes"):
        ranking_signal(np.zeros(8))


def test_candidates_with_a_non_finite_return_are_left_out():
    r = table(n_c=20, n_t=4, seed=3)
    with_bad = np.vstack([r, [[np.nan, 1.0, 2.0, 3.0]], [[np.inf, 0, 0, 0]]])
    assert ranking_signal(with_bad) == ranking_signal(r)


def test_noiseless_returns_rank_exactly():
    r = np.arange(5.0)[:, None] + np.arange(3.0)[None, :]  # candidate + terrain, nothing else
    sig = ranking_signal(r)
    assert sig.episode_noise == 0.0 and math.isinf(sig.snr)
    assert sig.candidate_std == pytest.approx(np.arange(5.0).std(ddof=1))


def test_the_plot_shows_the_ranking_signal_when_the_run_has_it(tmp_path, monkeypatch):
    import json

    from dualm.coordinator import plot

    def run_dir(name: str, with_signal: bool):
        rng = np.random.default_rng(5)
        rows = [{"run": name, "generation": g, "best": 2.0, "mean": 1.0, "median": 1.0, "std": 0.5,
                 "best_so_far": 2.0, "sigma": 0.1, "evaluations_per_s": 9.0,
                 "ranking_snr": float(rng.uniform(0, 0.6)) if with_signal and g != 3 else None,
                 "ranking_f": float(rng.uniform(0.7, 1.4)) if with_signal and g != 3 else None}
                for g in range(12)]
        (tmp_path / name).mkdir()
        (tmp_path / name / "generations.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
        return tmp_path / name

    axes: list[int] = []
    monkeypatch.setattr(plot, "save_plot", lambda fig, out: axes.append(len(fig.axes)))
    plot.main(plot.PlotConfig(run_dir=run_dir("e2", True)))
    plot.main(plot.PlotConfig(run_dir=run_dir("e1", False)))  # one episode per candidate
    assert axes == [4, 3]  # returns, sigma (+ its eval/s axis), ranking SNR; no SNR panel for e1
    smooth = plot.running_mean(np.array([np.nan, 1.0, 3.0, np.nan, 2.0]), window=2)
    assert np.isnan(smooth[0]) and list(smooth[1:]) == [1.0, 2.0, 3.0, 2.0]  # means of <= 2


def test_the_permutation_test_tells_no_difference_from_a_small_one():
    from dualm.coordinator.selection import no_difference_test

    p_none, null95 = no_difference_test(table(n_c=32, n_t=32, spread=0.0, seed=6), permutations=300)
    p_some, _ = no_difference_test(table(n_c=32, n_t=32, spread=1.5, seed=6), permutations=300)
    assert p_none > 0.05 and 1.0 < null95 < 2.0 and p_some < 0.01


def test_the_run_ends_with_a_word_on_its_late_signal():
    from dualm.coordinator.selection import late_signal

    noise = [ranking_signal(table(n_c=32, n_t=4, spread=0.0, seed=s)).f_ratio for s in range(100, 120)]
    signal = [ranking_signal(table(n_c=32, n_t=4, spread=3.0, seed=s)).f_ratio for s in range(20)]
    flat, climbing = late_signal(noise), late_signal(signal)
    assert flat is not None and "last 20 generations" in flat and "at random" in flat
    assert climbing is not None and "at random" not in climbing
    assert "at random" not in late_signal(noise[:5])  # too few generations to say
    assert late_signal([None, math.nan, 1.2]) is None  # one episode per candidate: nothing to say
