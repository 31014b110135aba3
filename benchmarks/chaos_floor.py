"""How much of an episode's return is chance: a policy against itself nudged by one float32 ulp.

    python benchmarks/chaos_floor.py P.npy --bundle B --policy-hidden 0 --episodes 64 --workers 2

Every weight of the copy is moved to the next float32 value towards zero (``np.nextafter``), so
its actions differ from the policy's in the last bits only. The walker's contacts amplify that,
and after a while each episode goes its own way: the two policies are the same walker, and
whatever separates their returns on the same held-out terrain is the noise that evolution's
selection sees between two candidates that are equally good. The report gives the per-episode
spread of the returns, that of the paired differences, their correlation, and what it means for
selection: the standard error of a candidate's mean over E episodes (common terrains within a
generation, as in training) from the chaos alone.

With ``--candidates N --sigma S`` it also measures the signal that selection has to find: N
candidates drawn around the policy as isotropic CMA-ES samples them (m + S N(0, I)) are scored on
the same terrains, and a two-way split of the returns, return[c, t] = mu + cand[c] + terr[t] +
resid[c, t], gives the spread of the candidates' true means (std of cand, corrected for the
residual's share of the row means) against the noise of a candidate's E-episode estimate,
std(resid) / sqrt(E) (resid: chaos plus the candidate-by-terrain interaction, both noise for a
ranking on E terrains). Their ratio is the signal-to-noise of one generation's ranking.
"""

from __future__ import annotations

import argparse
import json
from dataclasses import replace
from pathlib import Path

import numpy as np

from dualm.common.bundle import load_bundle
from dualm.common.config import ConfigError
from dualm.common.options import POLICY_FLAGS, add_flags, given
from dualm.common.seeds import held_out_seeds
from dualm.coordinator.selection import no_difference_test, ranking_signal, split
from dualm.worker.evaluate import run_episodes


def nudged(params: np.ndarray) -> np.ndarray:
    """Each nonzero weight one float32 ulp nearer zero (zeros stay zero)."""
    p = np.asarray(params, np.float32)
    return np.nextafter(p, np.float32(0)).astype(np.float32)


def floor_report(a: np.ndarray, b: np.ndarray, per_candidate=(1, 2, 4, 8, 16)) -> dict:
    """Spreads of the returns ``a`` and ``b`` of one walker and its nudged copy on the same
    terrains, and the chaos-only standard error of a candidate's mean over E episodes."""
    diff = b - a
    # Var(b - a) = 2 var(chaos) when both carry the same terrain part and independent chaos.
    chaos = float(diff.std(ddof=1) / np.sqrt(2))
    return {
        "episodes": int(len(a)),
        "mean": [float(a.mean()), float(b.mean())],
        "return_std": [float(a.std(ddof=1)), float(b.std(ddof=1))],
        "paired_diff_mean": float(diff.mean()),
        "paired_diff_std": float(diff.std(ddof=1)),
        "correlation": float(np.corrcoef(a, b)[0, 1]),
        "identical_episodes": int(np.sum(a == b)),
        "chaos_std_per_episode": chaos,
        "candidate_mean_se": {str(e): chaos / np.sqrt(e) for e in per_candidate},
    }


def selection_snr(rows: np.ndarray, sigma: float, per_candidate=(1, 2, 4, 8, 16)) -> dict:
    """Two-way split of ``rows[c, t]`` (candidates x common terrains): the spread of the
    candidates' true means and the noise of an E-episode estimate of one (with an upper 95%
    bound from resampling the terrains)."""
    true_var, resid_var = split(rows)
    # Candidates and terrains are both samples: resampling both gives the upper 95% bound.
    rng = np.random.default_rng(0)
    n_c, n_t = rows.shape
    boot = [split(rows[rng.integers(0, n_c, n_c)][:, rng.integers(0, n_t, n_t)])[0]
            for _ in range(2000)]
    upper = float(np.quantile(boot, 0.95))
    # The spread above is a variance that cannot go below 0, so it reads above 0 by chance: the
    # permutation test says whether the candidates differ at all.
    p, f_null95 = no_difference_test(rows)
    return {
        "f_ratio": ranking_signal(rows).f_ratio, "f_null95": f_null95, "p_no_difference": p,
        "candidates": rows.shape[0], "sigma": sigma, "returns": rows.tolist(),
        "candidate_means": rows.mean(axis=1).tolist(),
        "candidate_means_range": [float(rows.mean(axis=1).min()), float(rows.mean(axis=1).max())],
        "candidate_std": true_var ** 0.5, "candidate_std_upper95": upper ** 0.5,
        "resid_std": resid_var ** 0.5,
        "snr": {str(e): (true_var ** 0.5) / (resid_var ** 0.5 / np.sqrt(e)) for e in per_candidate},
        "snr_upper95": {str(e): (upper ** 0.5) / (resid_var ** 0.5 / np.sqrt(e)) for e in per_candidate},
    }


def no_difference_line(sel: dict) -> str:
    """The permutation test's verdict on a selection report."""
    return (f"  do the candidates differ at all? ratio of mean squares {sel['f_ratio']:.3f} (1: no "
            f"difference; 95% of shuffled tables below {sel['f_null95']:.3f}), "
            f"p = {sel['p_no_difference']:.3f}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("params", type=Path)
    ap.add_argument("--bundle", required=True)
    add_flags(ap, POLICY_FLAGS)  # --policy-hidden, --action-repeat, --lidar, ...: of the vector
    ap.add_argument("--episodes", type=int, default=64)
    ap.add_argument("--workers", type=int, default=1)
    ap.add_argument("--candidates", type=int, default=0,
                    help="also score this many candidates drawn around the policy (the signal)")
    ap.add_argument("--sigma", type=float, default=0.25, help="their step size")
    ap.add_argument("--seed", type=int, default=0, help="seed of the candidates' draw")
    ap.add_argument("--json", type=Path, default=None)
    a = ap.parse_args()
    try:
        policy = replace(load_bundle(a.bundle).preset.policy, **given(a, POLICY_FLAGS).get("policy", {}))
    except ConfigError as e:
        raise SystemExit(f"chaos_floor: {e}") from None
    params = np.load(a.params)
    seeds = held_out_seeds(a.episodes)
    runs = [np.array([e["return"] for e in run_episodes(a.bundle, policy, p, seeds, a.workers)])
            for p in (params, nudged(params))]
    report = floor_report(*runs)
    print(f"{a.params}: {report['episodes']} held-out terrains, returns {report['mean'][0]:.2f} / "
          f"{report['mean'][1]:.2f} (policy / nudged by one ulp), per-episode std "
          f"{report['return_std'][0]:.2f} / {report['return_std'][1]:.2f}")
    print(f"  paired difference {report['paired_diff_mean']:+.2f}, std {report['paired_diff_std']:.2f}; "
          f"correlation {report['correlation']:.2f}; identical episodes {report['identical_episodes']}")
    print(f"  chaos alone, per episode: std {report['chaos_std_per_episode']:.2f}; a candidate's mean "
          "over E episodes: " + ", ".join(f"E={e}: {se:.2f}" for e, se in
                                          report["candidate_mean_se"].items()))
    if a.candidates:
        rng = np.random.default_rng(a.seed)
        cands = params[None, :] + a.sigma * rng.standard_normal((a.candidates, params.size))
        rows = np.array([[e["return"] for e in run_episodes(a.bundle, policy, c.astype(np.float32),
                                                            seeds, a.workers)] for c in cands])
        report["selection"] = selection_snr(rows, a.sigma)
        sel = report["selection"]
        print(f"  {a.candidates} candidates at sigma {a.sigma:g}: means {sel['candidate_means_range'][0]:.2f}"
              f" to {sel['candidate_means_range'][1]:.2f} (the policy's {report['mean'][0]:.2f}); true "
              f"spread {sel['candidate_std']:.2f} (upper 95% bound {sel['candidate_std_upper95']:.2f}), "
              f"residual per episode {sel['resid_std']:.2f}")
        print("  signal-to-noise of a ranking on E episodes (upper 95% bound): " + ", ".join(
            f"E={e}: {r:.2f} ({sel['snr_upper95'][e]:.2f})" for e, r in sel["snr"].items()))
        print(no_difference_line(sel))
    if a.json:
        a.json.write_text(json.dumps(report, indent=1))


if __name__ == "__main__":
    main()
