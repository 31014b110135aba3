"""The dispatcher as a state machine, driven with explicit times (no Zenoh, no clock)."""

from __future__ import annotations

import pytest

from dualm.coordinator.dispatch import DispatchConfig, Dispatcher, Outcome


def keys(g: int, n: int, episodes: int = 1):
    return [(g, c, e) for c in range(n) for e in range(episodes)]


def finish(d: Dispatcher, worker: str, key) -> Outcome:
    """The result of ``key`` from ``worker``, echoing the token of its lease."""
    return d.complete(worker, key, d.token_of(key, worker))


def make(n=6, lease=10.0, copies=2, g=0, backup_after=0.0) -> Dispatcher:
    d = Dispatcher(DispatchConfig(lease_timeout=lease, max_copies=copies,
                                  backup_after=backup_after))
    d.start_generation(g, keys(g, n))
    return d


def test_pull_in_order_and_first_result_wins():
    d = make(4)
    assert d.request("a", 2, now=0) == [(0, 0, 0), (0, 1, 0)]
    assert d.request("b", 2, now=0) == [(0, 2, 0), (0, 3, 0)]
    assert finish(d, "a", (0, 0, 0)) is Outcome.ACCEPTED
    assert finish(d, "a", (0, 0, 0)) is Outcome.DUPLICATE
    assert d.remaining == 3 and not d.done
    for w, k in [("a", (0, 1, 0)), ("b", (0, 2, 0)), ("b", (0, 3, 0))]:
        # the token is the proof of the lease, not the name the sender gives itself
        assert d.complete("x", k, d.token_of(k, w)) is Outcome.ACCEPTED
    assert d.done and d.stats.completed == 4 and d.stats.duplicates == 1
    assert d.stats.per_worker_completed == {"a": 2, "b": 2}


def test_results_without_an_issued_token_are_rejected():
    d = make(3)
    d.request("a", 2, now=0)
    token = d.token_of((0, 0, 0), "a")
    assert d.complete("a", (0, 0, 0), token + 1) is Outcome.UNLEASED  # forged
    assert d.complete("a", (0, 2, 0), token) is Outcome.UNLEASED  # another task's token
    assert d.complete("intruder", (0, 2, 0), 0) is Outcome.UNLEASED  # never handed out
    assert d.stats.unleased == 3 and d.remaining == 3
    assert d.complete("a", (0, 0, 0), token) is Outcome.ACCEPTED
    d.start_generation(1, keys(1, 3))
    d.request("a", 1, now=1)
    assert d.complete("a", (1, 0, 0), token) is Outcome.UNLEASED  # last generation's token


def test_stale_and_unknown_results_are_counted():
    d = make(2, g=3)
    assert d.complete("a", (2, 0, 0), 1) is Outcome.STALE
    assert d.complete("a", (3, 9, 0), 1) is Outcome.UNKNOWN
    assert d.complete("a", (3, 0, 5), 1) is Outcome.UNKNOWN
    assert d.stats.stale == 1 and d.stats.unknown == 2 and d.remaining == 2


def test_lease_timeout_reissues_to_the_front():
    d = make(3, lease=10.0, copies=1)
    assert d.request("a", 1, now=0) == [(0, 0, 0)]
    assert d.next_deadline() == 10.0
    assert d.expire(now=9.9) == 0
    assert d.expire(now=10.0) == 1
    assert d.stats.expired == 1 and d.stats.reissued == 1
    assert d.request("b", 1, now=11) == [(0, 0, 0)]  # the re-issued task goes first
    # a's late result still counts (first result wins), b's is then a duplicate
    assert finish(d, "a", (0, 0, 0)) is Outcome.ACCEPTED
    assert finish(d, "b", (0, 0, 0)) is Outcome.DUPLICATE


def test_lost_worker_releases_its_tasks():
    d = make(4, copies=1)
    d.request("a", 3, now=0)
    d.request("b", 1, now=0)
    finish(d, "a", (0, 0, 0))
    assert d.worker_lost("a") == 2  # (0,1,0) and (0,2,0) go back, in order
    assert d.stats.lost == 2
    assert d.request("b", 5, now=1) == [(0, 1, 0), (0, 2, 0)]
    assert d.worker_lost("nobody") == 0


def test_backups_when_queue_empty_oldest_first_and_bounded():
    d = make(3, copies=2)
    d.request("a", 2, now=0)
    d.request("b", 1, now=1)
    # queue empty: c gets backup copies of the oldest outstanding tasks
    assert d.request("c", 2, now=2) == [(0, 0, 0), (0, 1, 0)]
    assert d.stats.backups == 2
    # every task has max_copies holders or is held by the asker: nothing for a or c
    assert d.request("c", 5, now=3) == [(0, 2, 0)]
    assert d.request("a", 5, now=3) == []
    assert not d.has_work_for("a", now=3)
    assert d.holders((0, 0, 0)) == {"a", "c"}


def test_completion_cancels_other_copies():
    d = make(2, copies=2)
    d.request("a", 2, now=0)
    d.request("b", 2, now=0)  # backups of both
    assert finish(d, "b", (0, 1, 0)) is Outcome.ACCEPTED
    assert d.take_cancellations("a") == [(0, 1, 0)]
    assert d.take_cancellations("a") == []
    assert d.holders((0, 1, 0)) == set()


def test_backup_copy_survives_loss_of_the_original():
    d = make(1, copies=2)
    d.request("a", 1, now=0)
    d.request("b", 1, now=0)
    assert d.worker_lost("a") == 0  # b still holds a copy: nothing to re-queue
    assert finish(d, "b", (0, 0, 0)) is Outcome.ACCEPTED and d.done


def test_expiry_ignores_ended_leases():
    d = make(2, lease=5.0, copies=1)
    d.request("a", 2, now=0)
    finish(d, "a", (0, 0, 0))
    assert d.expire(now=100) == 1
    assert d.next_deadline() is None


def test_release_after_failed_reply():
    d = make(3, copies=1)
    got = d.request("a", 2, now=0)
    assert d.release("a", got) == 2
    assert d.request("b", 3, now=1) == [(0, 0, 0), (0, 1, 0), (0, 2, 0)]


def test_new_generation_resets_and_restores_partial_results():
    d = make(3, g=0)
    d.request("a", 3, now=0)
    d.start_generation(1, keys(1, 3), done=[(1, 1, 0)])
    assert d.remaining == 2 and d.queued == 2 and d.outstanding == 0
    assert d.request("a", 5, now=1) == [(1, 0, 0), (1, 2, 0)]
    assert d.complete("a", (0, 2, 0), 1) is Outcome.STALE
    with pytest.raises(ValueError):
        d.start_generation(2, keys(1, 2))


def test_config_is_validated():
    with pytest.raises(ValueError):
        DispatchConfig(lease_timeout=0)
    with pytest.raises(ValueError):
        DispatchConfig(max_copies=0)


def test_only_idle_workers_get_backups():
    d = make(3, copies=2)
    d.request("a", 2, now=0)
    assert d.request("b", 5, now=1) == [(0, 2, 0)]  # the last queued task, no backups on top
    assert d.request("b", 5, now=2, idle=False) == []  # busy: no backup copies
    assert not d.has_work_for("b", 2, idle=False) and d.has_work_for("b", 2, idle=True)
    assert d.request("b", 5, now=3, idle=True) == [(0, 0, 0), (0, 1, 0)]


def test_backups_only_for_tasks_out_long_enough():
    d = make(2, copies=2, backup_after=5.0)
    d.request("a", 1, now=0)
    d.request("a", 1, now=3)
    assert d.next_backup_time() == 5.0
    assert d.request("b", 5, now=4) == []
    assert d.request("b", 5, now=5) == [(0, 0, 0)]  # the older one only
    assert d.next_backup_time() == 8.0
    assert d.request("c", 5, now=8) == [(0, 1, 0)]
    assert d.next_backup_time() is None  # every task has its max_copies holders
    with pytest.raises(ValueError):
        DispatchConfig(backup_after=-1)
