"""CMA-ES ask/tell (fitness sign, NaN policy, own RNG, exact state) and checkpoints (no Zenoh)."""

from __future__ import annotations

import math
import os
import pickle
import signal
import threading

import numpy as np
import pytest

from dualm.common.config import ConfigError, EvolutionConfig
from dualm.coordinator.checkpoint import (
    Checkpoint,
    CheckpointError,
    RunIdentity,
    check_resumable,
    latest_checkpoint,
    list_checkpoints,
    load_checkpoint,
    save_checkpoint,
)
from dualm.coordinator.evolution import (
    WORST_FITNESS,
    Evolution,
    PrefetchedNormals,
    _drawer,
    episode_seeds,
    fitness_from_returns,
    set_randn,
)

N = 40


def quadratic_returns(x: np.ndarray, episodes: int) -> np.ndarray:
    """A return to maximise: -(distance to 0.3)^2, the same on every episode."""
    r = -((x.astype(np.float64) - 0.3) ** 2).sum(axis=1, keepdims=True)
    return np.repeat(r, episodes, axis=1)


def test_fitness_negates_mean_return_and_maps_nan_to_worst():
    returns = np.array([[1.0, 3.0], [np.nan, 5.0], [-10.0, -10.0], [np.inf, 1.0]])
    f = fitness_from_returns(returns)
    assert f[0] == -2.0 and f[2] == 10.0
    assert f[1] == WORST_FITNESS and f[3] == WORST_FITNESS
    assert np.argsort(f)[0] == 0  # the best return ranks first for a minimiser


def test_episode_seeds_are_common_and_distinct():
    a = episode_seeds(0, 5, 4)
    assert a == episode_seeds(0, 5, 4) and len(set(a)) == 4
    assert a[:2] == episode_seeds(0, 5, 2)  # independent of how many episodes are asked for
    assert a != episode_seeds(0, 6, 4) and a != episode_seeds(1, 5, 4)
    assert all(0 <= s < 2**31 for s in a)


@pytest.mark.parametrize("cma", ["sep", "full"])
def test_cma_improves_and_is_independent_of_global_rng(cma):
    cfg = EvolutionConfig(popsize=8, sigma0=0.2, episodes=2, generations=30, cma=cma, seed=4)
    a, b = Evolution(N, cfg), Evolution(N, cfg)
    first = None
    for g in range(30):
        np.random.seed(g)  # someone else using the global RNG must not matter
        xa = a.ask()
        np.random.standard_normal(1000)
        xb = b.ask()
        assert xa.dtype == np.float32 and xa.shape == (8, N)
        assert np.array_equal(xa, xb)
        sa = a.tell(quadratic_returns(xa, 2))
        b.tell(quadratic_returns(xb, 2))
        first = first if first is not None else sa.mean
    assert np.array_equal(a.mean, b.mean)
    assert a.best_return > first and sa.best_so_far == a.best_return
    assert a.generation == 30
    # Progress toward the optimum, not just luck: the mean's squared distance to it drops from
    # 3.6 (x0 = 0) to below 1.0 in 240 evaluations; random search's best of the same 240 draws
    # around x0 is about 2.8.
    assert float(((a.mean - 0.3) ** 2).sum()) < 1.0


@pytest.mark.parametrize("cma,mirrored", [("sep", False), ("full", False), ("sep", True)])
def test_state_bytes_resume_is_bit_exact(cma, mirrored):
    cfg = EvolutionConfig(popsize=6, sigma0=0.1, episodes=1, generations=10, seed=9, cma=cma,
                          mirrored=mirrored)
    straight = Evolution(N, cfg)
    stopped = Evolution(N, cfg)
    for g in range(10):
        straight.state_bytes()  # a snapshot leaves the live strategy as it was
        if g == 4:
            stopped = Evolution.from_state_bytes(stopped.state_bytes(), N, cfg)
        for evo in (straight, stopped):
            evo.tell(quadratic_returns(evo.ask(), 1))
    assert np.array_equal(straight.mean, stopped.mean) and straight.sigma == stopped.sigma
    assert np.array_equal(straight.best_params, stopped.best_params)
    with pytest.raises(ValueError):
        Evolution.from_state_bytes(straight.state_bytes(), N + 1, cfg)


def test_state_bytes_leave_out_the_last_population():
    """A sep-CMA checkpoint holds the strategy, not three copies of the last population."""
    n, cfg = 3044, EvolutionConfig(popsize=64, episodes=1, cma="sep", seed=1)
    evo = Evolution(n, cfg)
    evo.ask()
    evo.tell(np.zeros((64, 1)))
    population_bytes = 64 * n * 8
    assert len(evo.state_bytes()) < population_bytes / 2


@pytest.mark.parametrize("cma_kind, mirrored, scaled",
                         [("sep", False, False), ("full", False, False), ("sep", True, False),
                          ("sep", False, True)])
def test_without_pycmas_archive_the_search_is_bit_identical(cma_kind, mirrored, scaled):
    """The archive of sent solutions is dropped (its hashing was ~15% of ask+tell); pycma's own
    strategy with the archive kept samples and updates exactly as ours does -- at the policy's
    size, where a sample now and then lies past the norm that pycma repairs unknown points to."""
    import cma

    n = 3044 if cma_kind == "sep" else 200  # full CMA: an n x n matrix per generation
    cfg = EvolutionConfig(popsize=64, sigma0=0.5, episodes=1, cma=cma_kind, mirrored=mirrored,
                          seed=5)
    stds = np.linspace(0.5, 2.0, n) if scaled else None
    ours = Evolution(n, cfg, stds=stds)
    kept = Evolution(n, cfg, stds=stds)
    kept._es.sent_solutions = cma.evolution_strategy.get_CMASolutionDict(True)()
    limit = n ** 0.5 + 2 * n / (n + 2)  # pycma's repair_genotype threshold
    beyond = 0
    for _ in range(30):
        pop = ours.ask()
        assert np.array_equal(pop, kept.ask())
        assert len(ours._es.sent_solutions) == 0 < len(kept._es.sent_solutions)
        beyond += sum(kept._es.mahalanobis_norm(x - kept._es.mean) > limit for x in kept._asked)
        returns = quadratic_returns(pop, cfg.episodes)
        ours.tell(returns)
        kept.tell(returns)
    assert np.array_equal(ours.mean, kept.mean) and ours.sigma == kept.sigma
    if cma_kind == "sep" and not mirrored:
        assert beyond > 0, "no sample needed a repair: the test would not see one"


def test_prefetched_normals_are_the_generators_own_stream():
    """Whatever the shapes asked for, and however well a prefetch guessed the next need, the
    values are those of ``RandomState.randn`` in stream order; a pickle is the generator's own
    ``randn`` at the position handed out, not at the end of what was drawn ahead."""
    ours, plain = PrefetchedNormals(np.random.RandomState(3)), np.random.RandomState(3)
    for shape in [(5, 7), (1, 7), (4, 7), (3,), (1, 7), (6, 7), (2, 7), (9,)]:
        assert np.array_equal(ours(*shape), plain.randn(*shape))
        ours.prefetch()  # the next request may be smaller, larger or the same
    ours.prefetch()
    ours(2, 3)  # part of a prefetched buffer handed out
    plain.randn(2, 3)
    data = pickle.dumps(ours)
    assert b"PrefetchedNormals" not in data  # checkpoints look as they did before the prefetch
    resumed = pickle.loads(data)
    expected = plain.randn(50)
    assert np.array_equal(resumed(50), expected)
    assert np.array_equal(ours(50), expected)  # the pickle left the live sampler as it was


def _blocked_drawer():
    """Hold the drawer thread until the returned event is set (a draw queued behind it is then
    still pending when the test goes on)."""
    gate = threading.Event()
    _drawer().submit(gate.wait, 30)
    return gate


def test_a_pickle_or_a_fork_waits_for_the_draw_in_flight():
    ours, plain = PrefetchedNormals(np.random.RandomState(4)), np.random.RandomState(4)
    assert np.array_equal(ours(8, 9), plain.randn(8, 9))
    gate = _blocked_drawer()
    ours.prefetch()
    threading.Timer(0.2, gate.set).start()
    resumed = pickle.loads(pickle.dumps(ours))  # taken while the draw was queued
    expected = plain.randn(8, 9)
    assert np.array_equal(resumed(8, 9), expected) and np.array_equal(ours(8, 9), expected)

    if not hasattr(os, "fork"):
        return
    gate = _blocked_drawer()
    ours.prefetch()
    threading.Timer(0.2, gate.set).start()
    expected = plain.randn(8, 9)
    pid = os.fork()  # the fork hook drains the drawer first
    if pid == 0:
        signal.alarm(20)  # a hang in the child ends it, and the test fails
        os._exit(0 if np.array_equal(ours(8, 9), expected) and np.array_equal(
            ours(3), plain.randn(3)) else 1)
    _, status = os.waitpid(pid, 0)
    assert os.waitstatus_to_exitcode(status) == 0
    assert np.array_equal(ours(8, 9), expected)


def test_a_failed_draw_ahead_leaves_the_stream_to_the_next_call():
    class OutOfMemoryOnce(np.random.RandomState):
        failed = False

        def randn(self, *shape):
            values = super().randn(*shape)
            if threading.current_thread() is not threading.main_thread() and not self.failed:
                self.failed = True  # after the draw: the generator has moved on
                raise MemoryError("no room for the next generation's normals")
            return values

    ours, plain = PrefetchedNormals(OutOfMemoryOnce(5)), np.random.RandomState(5)
    for _ in range(3):
        assert np.array_equal(ours(6, 11), plain.randn(6, 11))
        ours.prefetch()
    assert ours._rng.failed


@pytest.mark.parametrize("cma_kind, mirrored", [("sep", False), ("full", False), ("sep", True)])
def test_prefetching_samples_what_pycma_samples_from_its_generator(cma_kind, mirrored):
    """The next generation's normals are drawn on a thread while the current one runs; the
    populations, the means and a resume from a checkpoint written before there was a prefetch
    (``RandomState.randn`` itself in the pickled strategy) are bit for bit those of pycma drawing
    from the generator directly."""
    n = 400 if cma_kind == "sep" else 60
    cfg = EvolutionConfig(popsize=16, sigma0=0.5, episodes=1, cma=cma_kind, mirrored=mirrored,
                          seed=7)
    ours, direct = Evolution(n, cfg), Evolution(n, cfg)
    set_randn(direct._es, np.random.RandomState(cfg.seed).randn)  # pycma drawing itself
    for g in range(12):
        if g == 6:  # an old checkpoint resumes onto the prefetching sampler
            direct = Evolution.from_state_bytes(direct.state_bytes(), n, cfg)
            assert isinstance(direct._es.opts["randn"], PrefetchedNormals)
        pop = ours.ask()
        assert np.array_equal(pop, direct.ask()), f"generation {g}"
        returns = quadratic_returns(pop, 1)
        ours.tell(returns)
        direct.tell(returns)
    assert np.array_equal(ours.mean, direct.mean) and ours.sigma == direct.sigma


def test_x0_starts_the_search_from_a_given_policy():
    """A warm start (a policy evolved on an earlier bundle): the first population is centred on
    x0, and a wrong-sized or non-finite x0 is refused."""
    x0 = np.linspace(-1, 1, N)
    cfg = EvolutionConfig(popsize=64, sigma0=0.01, episodes=1, seed=3)
    evo = Evolution(N, cfg, x0=x0)
    assert np.array_equal(evo.mean, x0)
    assert np.abs(evo.ask().mean(0) - x0).max() < 0.01
    for bad in (np.zeros(N + 1), np.full(N, np.nan)):
        with pytest.raises(ValueError, match="x0"):
            Evolution(N, cfg, x0=bad)


def test_a_mean_norm_bound_keeps_the_mean_on_its_ball_and_off_is_the_plain_search():
    """``mean_norm_bound``: a mean pulled far out by the returns (the optimum at 0.3 per entry,
    norm 1.9) stays within the bound after every update and is sampled around there; a bound
    the mean never reaches, and 0, give the plain search bit for bit."""
    def run(bound: float, generations: int = 15) -> tuple[list[float], np.ndarray]:
        cfg = EvolutionConfig(popsize=8, sigma0=0.3, episodes=1, seed=5, mean_norm_bound=bound)
        evo, norms = Evolution(N, cfg), []
        for _ in range(generations):
            evo.tell(quadratic_returns(evo.ask(), 1))
            norms.append(float(np.linalg.norm(evo.mean)))
        return norms, evo.ask()

    bounded, population = run(0.5)
    assert max(bounded) <= 0.5 + 1e-12 and bounded[-1] == pytest.approx(0.5)
    assert np.linalg.norm(population.mean(0)) < 0.5 + 3 * 0.3 * np.sqrt(N / 8)
    plain, plain_population = run(0.0)
    assert max(plain) > 0.5
    far, far_population = run(1e6)
    assert far == plain and np.array_equal(far_population, plain_population)
    for bad in (-1.0, float("nan"), float("inf")):
        with pytest.raises(ConfigError, match="mean_norm_bound must be a finite number >= 0"):
            EvolutionConfig(mean_norm_bound=bad)


def test_nan_candidates_rank_last_and_stats_ignore_them():
    cfg = EvolutionConfig(popsize=4, sigma0=0.1, episodes=1, generations=1)
    evo = Evolution(N, cfg)
    evo.ask()
    stats = evo.tell(np.array([[1.0], [np.nan], [2.0], [-1.0]]))
    assert stats.nonfinite == 1 and stats.best == 2.0 and math.isclose(stats.mean, 2 / 3)
    assert evo.best_return == 2.0 and evo.best_generation == 0
    with pytest.raises(ValueError):
        evo.ask()
        evo.tell(np.zeros((3, 1)))


def identity(**over) -> RunIdentity:
    base = dict(bundle_sha256="ab" * 32, n_params=N, policy_kind="dualm", policy_hidden=32,
                popsize=6, sigma0=0.1, episodes=1, cma="sep", seed=0, max_episode_steps=60,
                early_stop_steps=None)
    return RunIdentity(**{**base, **over})


def checkpoint(g: int, ident: RunIdentity) -> Checkpoint:
    evo = Evolution(N, EvolutionConfig(popsize=6, episodes=1))
    return Checkpoint(run="r1", identity=ident.to_dict(), generation=g,
                      evolution_state=evo.state_bytes(), numpy_rng_state=np.random.get_state(),
                      best_return=-math.inf, best_params=None, best_generation=-1,
                      elapsed_s=1.0, evaluations=6 * g, partial={(g, 0, 0): (1.5, 60)})


def test_the_covariance_summary_starts_at_the_identity_and_sees_sep_adapt_its_diagonal():
    scales = np.logspace(0, 2, N)  # an ill-scaled bowl: the per-parameter step sizes should part
    summaries = {}
    for kind in ("full", "sep"):
        evo = Evolution(N, EvolutionConfig(popsize=8, sigma0=0.3, episodes=1, seed=3, cma=kind))
        start = evo.covariance()
        assert (start.generation, start.n, start.cma) == (0, N, kind)
        assert start.eigenvalues == pytest.approx((1, 1, 1), abs=1e-3)
        assert start.std_range == pytest.approx((1, 1), abs=1e-3)
        for _ in range(150):
            x = evo.ask().astype(np.float64)
            evo.tell(-((scales * (x - 0.3)) ** 2).sum(axis=1, keepdims=True))
        summaries[kind] = evo.covariance()
        assert Evolution.covariance_of_state(evo.state_bytes()) == summaries[kind]
    full, sep = summaries["full"], summaries["sep"]
    assert full.generation == sep.generation == 150
    # sep-CMA's rates are (n + 2) / 3 times the full ones: it moves much further in as many steps
    assert sep.cmu / full.cmu == pytest.approx((N + 2) / 3, rel=0.2)
    assert sep.std_range[0] < 0.5 * sep.std_range[1]
    assert sep.condition > full.condition > 1.0


def test_rank_mu_rate_multiplies_full_cmas_cmu_and_lets_its_covariance_adapt():
    scales = np.logspace(0, 2, N)
    summaries = {}
    for rate in (1.0, 20.0):
        evo = Evolution(N, EvolutionConfig(popsize=8, sigma0=0.3, episodes=1, seed=3, cma="full",
                                           rank_mu_rate=rate))
        for _ in range(60):
            x = evo.ask().astype(np.float64)
            evo.tell(-((scales * (x - 0.3)) ** 2).sum(axis=1, keepdims=True))
        summaries[rate] = evo.covariance()
    plain, fast = summaries[1.0], summaries[20.0]
    assert (fast.c1 / plain.c1, fast.cmu / plain.cmu) == pytest.approx((1, 20))
    assert fast.condition > 10 * plain.condition
    with pytest.raises(ConfigError, match="c1 \\+ cmu"):  # a rate pycma would not clip
        Evolution(N, EvolutionConfig(popsize=8, sigma0=0.3, episodes=1, cma="full", rank_mu_rate=1000))
    with pytest.raises(ConfigError, match="rank_mu_rate"):
        EvolutionConfig(cma="full", rank_mu_rate=0.0)
    with pytest.raises(ConfigError, match="needs cma 'full'"):
        EvolutionConfig(cma="sep", rank_mu_rate=5.0)


def test_mirrored_sampling_pairs_every_candidate_with_its_twin():
    cfg = EvolutionConfig(popsize=8, sigma0=0.3, episodes=1, seed=2, mirrored=True)
    evo = Evolution(N, cfg)
    for _ in range(3):
        x, m = evo.ask().astype(np.float64), evo.mean
        assert np.allclose(x[0::2] - m, -(x[1::2] - m), atol=1e-6)
        evo.tell(quadratic_returns(evo.ask(), 1))
    plain = Evolution(N, EvolutionConfig(popsize=8, sigma0=0.3, episodes=1, seed=2))
    assert not np.allclose(plain.ask()[0], -plain.ask()[1])
    with pytest.raises(ValueError, match="even popsize"):
        EvolutionConfig(popsize=7, mirrored=True)


def test_a_checkpoint_older_than_a_setting_resumes_with_its_default(tmp_path):
    path = save_checkpoint(tmp_path, checkpoint(2, identity()))
    ck = load_checkpoint(path)
    del ck.identity["mirrored"]  # written before the option existed
    check_resumable(ck, path, "r1", identity())  # mirrored=False is what it ran
    with pytest.raises(CheckpointError, match="mirrored"):
        check_resumable(ck, path, "r1", identity(mirrored=True))


def test_checkpoints_are_atomic_kept_and_reloaded(tmp_path):
    ident = identity()
    for g in range(1, 6):
        save_checkpoint(tmp_path, checkpoint(g, ident), keep=3)
    assert [g for g, _ in list_checkpoints(tmp_path)] == [3, 4, 5]
    assert not [p for p in os.listdir(tmp_path / "checkpoints") if p.startswith(".")]  # no temp left
    path = latest_checkpoint(tmp_path)
    ck = load_checkpoint(path)
    assert ck.generation == 5 and ck.partial == {(5, 0, 0): (1.5, 60)}
    check_resumable(ck, path, "r1", ident)  # same identity: fine


@pytest.mark.parametrize("field,value", [("bundle_sha256", "cd" * 32), ("popsize", 8),
                                          ("cma", "full"), ("max_episode_steps", None),
                                          ("block_sigma", "W2=10,b2=10"),
                                          ("policy_action_repeat", 2),
                                          ("mean_norm_bound", 15.0)])
def test_resume_refuses_other_bundle_or_settings(tmp_path, field, value):
    path = save_checkpoint(tmp_path, checkpoint(2, identity()))
    with pytest.raises(CheckpointError) as exc:
        check_resumable(load_checkpoint(path), path, "r1", identity(**{field: value}))
    msg = str(exc.value)
    assert field in msg and "\n" not in msg
    with pytest.raises(CheckpointError, match="belongs to run"):
        check_resumable(load_checkpoint(path), path, "other", identity())


def test_corrupt_checkpoint_is_a_clear_error(tmp_path):
    p = tmp_path / "checkpoints" / "gen-000001.ckpt"
    p.parent.mkdir()
    p.write_bytes(b"not a pickle")
    with pytest.raises(CheckpointError, match="unreadable"):
        load_checkpoint(p)


def test_every_single_bit_flip_of_the_newest_checkpoint_is_caught_and_the_older_one_used(
        tmp_path, caplog):
    from dualm.coordinator.checkpoint import latest_good_checkpoint

    ident = identity()
    for g in range(1, 4):
        save_checkpoint(tmp_path, checkpoint(g, ident), keep=3)
    newest = latest_checkpoint(tmp_path)
    good = newest.read_bytes()
    rng = np.random.default_rng(0)
    for bit in rng.choice(len(good) * 8, 200, replace=False):
        bad = bytearray(good)
        bad[bit // 8] ^= 1 << (bit % 8)
        newest.write_bytes(bytes(bad))
        with pytest.raises(CheckpointError) as exc:
            load_checkpoint(newest)
        assert "\n" not in str(exc.value)
    newest.write_bytes(good[: len(good) // 2])  # torn
    with caplog.at_level("WARNING"):
        path, ck = latest_good_checkpoint(tmp_path)
    assert ck.generation == 2 and path.name == "gen-000002.ckpt"
    assert "falling back" in caplog.text and "gen-000003" in caplog.text


def test_a_cma_version_that_cannot_read_the_state_is_named(tmp_path):
    from dualm.coordinator.checkpoint import restore_evolution

    ck = checkpoint(1, identity())
    ck.cma_version = "0.0.1"
    ck.evolution_state = b"\x80\x05not the pickle another pycma would need"
    with pytest.raises(CheckpointError, match="written by pycma 0.0.1 and does not load under pycma"):
        restore_evolution(ck, tmp_path / "gen-000001.ckpt", N, EvolutionConfig(popsize=6, episodes=1))
