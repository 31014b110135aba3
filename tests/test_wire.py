"""Wire messages: round trips, and every kind of bad message rejected with its reason."""

from __future__ import annotations

import math

import msgpack
import numpy as np
import pytest

from dualm.common import wire
from dualm.common.wire import (
    GenerationSummary,
    Keys,
    RejectCounter,
    Result,
    ResultBatch,
    RunInfo,
    Task,
    TaskBatch,
    TaskRequest,
    WireError,
    decode,
    encode,
)

SHA = "ab" * 32


def summary(**over) -> GenerationSummary:
    base = dict(run="r1", generation=3, best=1.5, mean=0.2, median=0.1, std=0.3, worst=-10.0,
                sigma=0.09, best_so_far=2.0, best_generation=1, evaluations=12, env_steps=600,
                seconds=1.2, evaluations_per_s=10.0, env_steps_per_s=500.0, live_workers=2,
                eta_s=math.nan, overhead_s=0.01, duplicates=1, rejected=0, reissued=0)
    return GenerationSummary(**{**base, **over})


def task_batch(n: int = 5, params=None) -> TaskBatch:
    rng = np.random.default_rng(0)
    p = [rng.normal(size=n).astype(np.float32) for _ in range(2)] if params is None else params
    tasks = (Task(4, 0, 0, 11, p[0], token=5), Task(4, 0, 1, 12, p[0], "obstacle", token=6),
             Task(4, 1, 0, 11, p[1], full=True, token=wire.MAX_TOKEN),
             Task(4, 1, 1, 12, p[1], "pits", token=7, obstacle_scale=0.35))
    return TaskBatch(run="r1", generation=4, n_params=n, tasks=tasks, cancel=((3, 2, 1),),
                     coordinator_id="c1")


def test_round_trips():
    info = RunInfo("r1", "c1", SHA, 1234, "dualm", 32, 3044, 6, 2, max_episode_steps=60)
    assert decode(encode(info), "run_info") == info
    req = TaskRequest("r1", "w-1", 8)
    assert decode(encode(req), "task_request", "r1") == req
    req = TaskRequest("r1", "w-1", 8, numerics="x86_64 AuthenticAMD AVX2 torch-2.13.0+cpu")
    assert decode(encode(req), "task_request", "r1") == req
    res = ResultBatch("r1", "w-1", (Result(0, 1, 0, 3.25, 60, True, 1.5, token=9),
                                    Result(0, 2, 1, math.nan, 7, token=3),
                                    Result(0, 3, 0, 4.5, 100, False, 4.0, token=2, stalled=True,
                                           effort=312.5)),
                      coordinator_id="c1")
    back = decode(encode(res), "result_batch", "r1")
    assert back.results[0] == res.results[0] and back.results[2] == res.results[2]
    assert math.isnan(back.results[1].episode_return)  # nil on the wire = non-finite engine return
    s = summary(ranking_snr=0.31, ranking_f=1.0961, candidate_std=0.9, episode_noise=8.2,
                abs_action=0.93, obstacle_scale=0.475)
    back = decode(encode(s), "generation_summary")
    assert back.obstacle_scale == 0.475
    assert back.best == s.best and math.isnan(back.eta_s) and back.generation == 3
    assert (back.ranking_snr, back.candidate_std, back.episode_noise) == (0.31, 0.9, 8.2)
    assert back.abs_action == 0.93
    # A coordinator from before the ranking fields: its summaries still decode, as NaN there.
    old = {k: v for k, v in msgpack.unpackb(encode(s)).items()
           if k not in ("ranking_snr", "ranking_f", "candidate_std", "episode_noise", "abs_action",
                        "obstacle_scale")}
    back = decode(msgpack.packb(old), "generation_summary")
    assert math.isnan(back.ranking_snr) and math.isnan(back.abs_action)
    assert back.obstacle_scale == 1.0  # an older coordinator's courses: full height


def test_task_batch_round_trip_sends_each_candidate_once():
    batch = task_batch()
    data = encode(batch)
    raw = msgpack.unpackb(data)
    assert len(raw["params"]) == 2 and len(raw["tasks"]) == 4
    assert all(len(p[2]) == 4 * 5 for p in raw["params"])  # raw float32 bytes
    back = decode(data, "task_batch", "r1")
    assert back.tasks == batch.tasks  # keys, seeds, starts and full flags (params compared below)
    for a, b in zip(back.tasks, batch.tasks, strict=True):
        assert a.params.dtype == np.float32 and np.array_equal(a.params, b.params)
        assert a.params.flags.writeable
    assert back.cancel == ((3, 2, 1),)


def test_keys_are_built_in_one_place():
    k = Keys("r1")
    assert k.tasks == "dualm/r1/tasks" and k.results == "dualm/r1/results"
    assert k.stream == "dualm/r1/stream" and k.coordinator == "dualm/r1/coordinator"
    assert k.bundle(SHA) == f"dualm/r1/bundle/{SHA}" and k.worker("w-1") == "dualm/r1/workers/w-1"
    assert wire.run_of_key(k.coordinator) == "r1" and wire.worker_of_key(k.worker("w-1")) == "w-1"
    for bad in ("", "a/b", "a*", "x" * 65, "a b"):
        with pytest.raises(ValueError):
            Keys(bad)
    with pytest.raises(ValueError):
        k.bundle("not-a-sha")


def _reason(data, kind="result_batch", run="r1") -> str:
    with pytest.raises(WireError) as exc:
        decode(data, kind, run)
    return exc.value.reason


def _results(rows, run="r1"):
    return msgpack.packb({"kind": "result_batch", "version": wire.SCHEMA_VERSION, "run": run,
                          "worker_id": "w", "coordinator_id": "c1",
                          "results": rows})


@pytest.mark.parametrize("data,reason", [
    (b"\xc1\xc1garbage", "malformed"),
    (b"", "malformed"),
    (msgpack.packb([1, 2, 3]), "malformed"),
    (msgpack.packb({"kind": "task_request", "version": wire.SCHEMA_VERSION}), "kind"),
    (msgpack.packb({"kind": "result_batch", "version": 99}), "version"),
    (_results([[0, 0, 0, float("nan"), 5, False, 0.0, 7]]), "nonfinite"),
    (_results([[0, 0, 0, float("inf"), 5, False, 0.0, 7]]), "nonfinite"),
    (_results([[0, 0, 0, "1.0", 5, False, 0.0, 7]]), "malformed"),
    (_results([[0, 0, 0, 1.0, 5]]), "malformed"),
    (_results([[0, 0, 0, 1.0, 5, False, 0.0, 7, 1]]), "malformed"),  # stalled must be a bool
    (_results([[0, 0, 0, 1.0, 5, False, 0.0, 7, False, 0.5, 0]]), "malformed"),
    (_results([[0, 0, 0, 1.0, 5, False, 0.0, 7, False, "2"]]), "malformed"),  # effort: a number
    (_results([[0, 0, 0, 1.0, 5, False, 0.0, 7, False, -0.5]]), "range"),
    (_results([[0, 0, 0, 1.0, 5, False, 0.0, 7, False, float("nan")]]), "nonfinite"),
    (_results([[0, -1, 0, 1.0, 5, False, 0.0, 7]]), "range"),
    (_results([[0, True, 0, 1.0, 5, False, 0.0, 7]]), "malformed"),
    (_results([[0, 0, 0, 1.0, 5, False, 0.0, 7]], run="other"), "run"),
    (_results([[0, 0, 0, 1.0, 5, False, 0.0, 7]], run="bad/run"), "malformed"),
    (_results([[0, 0, 0, 1.0, 5, False, 0.0, 7]] * (wire.MAX_RESULTS_PER_MESSAGE + 1)), "oversized"),
    (b"\x00" * (wire.SIZE_LIMITS["result_batch"] + 1), "oversized"),
])
def test_bad_results_are_rejected_with_reason(data, reason):
    assert _reason(data) == reason


def test_results_of_workers_older_than_the_stall_flag_are_not_stalled():
    back = wire.decode(_results([[0, 1, 0, 1.0, 5, False, 0.5, 7]]), "result_batch", "r1")
    assert back.results == (Result(0, 1, 0, 1.0, 5, False, 0.5, 7, stalled=False),)
    # A 9-entry result (the fuzz tests write them) reads as no effort; a schema-9 worker hears a
    # version mismatch instead (a run with a torque cost would rank it as effortless).
    back = wire.decode(_results([[0, 1, 0, 1.0, 5, False, 0.5, 7, True]]), "result_batch", "r1")
    assert back.results[0].stalled and back.results[0].effort == 0.0


def test_bad_task_batches_are_rejected():
    good = task_batch().to_dict()
    nan = task_batch(params=[np.full(5, np.nan, np.float32), np.zeros(5, np.float32)])
    assert _reason(encode(nan), "task_batch") == "nonfinite"
    short = dict(good, params=[[4, 0, b"\x00" * 16], good["params"][1]])
    assert _reason(msgpack.packb(short), "task_batch") == "length"
    orphan = dict(good, params=good["params"][:1])
    assert _reason(msgpack.packb(orphan), "task_batch") == "malformed"
    bad_seed = dict(good, tasks=[[4, 0, 0, -1, 0, False, 5, 1.0]])
    assert _reason(msgpack.packb(bad_seed), "task_batch") == "range"
    bad_start = dict(good, tasks=[[4, 0, 0, 11, len(wire.START_CODES), False, 5, 1.0]])
    assert _reason(msgpack.packb(bad_start), "task_batch") == "range"
    old_shape = dict(good, tasks=[[4, 0, 0, 11, 0, False]])  # schema 2: no lease token
    assert _reason(msgpack.packb(old_shape), "task_batch") == "malformed"
    no_scale = dict(good, tasks=[[4, 0, 0, 11, 0, False, 5]])  # schema 12: no obstacle scale
    assert _reason(msgpack.packb(no_scale), "task_batch") == "malformed"
    no_token = dict(good, tasks=[[4, 0, 0, 11, 0, False, 0, 1.0]])
    assert _reason(msgpack.packb(no_token), "task_batch") == "range"
    for scale, reason in ((0.05, "range"), (1.5, "range"), (math.nan, "nonfinite"), ("1", "malformed")):
        bad_scale = dict(good, tasks=[[4, 0, 0, 11, 0, False, 5, scale]])
        assert _reason(msgpack.packb(bad_scale), "task_batch") == reason
    too_many = dict(good, n_params=wire.MAX_PARAMS + 1)
    assert _reason(msgpack.packb(too_many), "task_batch") == "range"


def test_bad_requests_and_info_are_rejected():
    req = TaskRequest("r1", "w", 4).to_dict()
    assert _reason(msgpack.packb(dict(req, max_tasks=0)), "task_request") == "range"
    assert _reason(msgpack.packb(dict(req, worker_id="w/../x")), "task_request") == "malformed"
    assert _reason(msgpack.packb(dict(req, numerics=3)), "task_request") == "malformed"
    assert _reason(msgpack.packb(dict(req, numerics="x" * 129)), "task_request") == "oversized"
    # a worker that does not say its CPU class (an older one) is served as before
    old = {k: v for k, v in req.items() if k != "numerics"}
    assert decode(msgpack.packb(old), "task_request", "r1").numerics == ""
    info = RunInfo("r1", "c", SHA, 10, "dualm", 32, 3044, 6, 1).to_dict()
    assert _reason(msgpack.packb(dict(info, bundle_sha256="zz")), "run_info", None) == "malformed"
    assert _reason(msgpack.packb(dict(info, policy_kind="x")), "run_info", None) == "malformed"
    assert _reason(msgpack.packb(dict(info, policy_base_gait="cpg")), "run_info", None) == "malformed"
    gait = RunInfo("r1", "c", SHA, 10, "dualm", 32, 3044, 6, 1, policy_base_gait="heuristic")
    assert decode(encode(gait), "run_info") == gait
    gated = RunInfo("r1", "c", SHA, 10, "dualm", 0, 455, 6, 1, policy_base_gait="gated")
    assert decode(encode(gated), "run_info") == gated
    assert _reason(msgpack.packb(dict(info, policy_lidar="yes")), "run_info", None) == "malformed"
    lidar = RunInfo("r1", "c", SHA, 10, "dualm", 32, 3364, 6, 1, policy_lidar=True)
    assert decode(encode(lidar), "run_info") == lidar
    assert _reason(msgpack.packb(dict(info, policy_skip=1)), "run_info", None) == "malformed"
    skip = RunInfo("r1", "c", SHA, 10, "dualm", 8, 1124, 6, 1, policy_skip=True)
    assert decode(encode(skip), "run_info") == skip
    held = RunInfo("r1", "c", SHA, 10, "dualm", 0, 364, 6, 1, policy_action_repeat=3)
    assert decode(encode(held), "run_info") == held
    for bad in (0, 17):
        assert _reason(msgpack.packb(dict(info, policy_action_repeat=bad)), "run_info", None) == "range"
    assert _reason(msgpack.packb(dict(info, policy_action_repeat="2")), "run_info", None) == "malformed"
    linear = RunInfo("r1", "c", SHA, 10, "dualm", 0, 364, 6, 1)  # policy.hidden = 0: linear
    assert decode(encode(linear), "run_info") == linear
    assert _reason(msgpack.packb(dict(info, policy_hidden=-1)), "run_info", None) == "range"
    paced = RunInfo("r1", "c", SHA, 10, "dualm", 0, 364, 6, 1, early_stop_steps=100,
                    stall_progress=0.5)
    assert decode(encode(paced), "run_info") == paced
    assert decode(msgpack.packb(info), "run_info").stall_progress == 0.01  # an older coordinator
    for bad in (0.0, -1.0, 11.0, "0.5"):
        assert _reason(msgpack.packb(dict(info, stall_progress=bad)), "run_info", None) == "malformed"


def test_params_bytes_are_little_endian_float32():
    v = np.array([1.0, -2.5, 3.0], np.float32)
    b = wire.params_to_bytes(v)
    assert b == np.array(v, dtype="<f4").tobytes() and len(b) == 12
    assert np.array_equal(wire.params_from_bytes(b, 3), v)
    with pytest.raises(WireError):
        wire.params_from_bytes(b, 4)


def test_reject_counter_counts_all_and_logs_rate_limited(caplog):
    t = [0.0]
    rc = RejectCounter("test", interval=5.0, clock=lambda: t[0])
    with caplog.at_level("WARNING", logger="dualm.wire"):
        for _ in range(100):
            rc.note("malformed", "x")
        t[0] = 6.0
        rc.note("malformed", "x")
        rc.note("nonfinite", "y")
    assert rc.counts == {"malformed": 101, "nonfinite": 1} and rc.total == 102
    lines = [r.getMessage() for r in caplog.records]
    assert len(lines) == 3  # first malformed, the summary 5 s later, first nonfinite
    assert "dropped 100 malformed" in lines[1]
