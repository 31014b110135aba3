"""Faults over a whole run, each bounded in count and time, each ending identical (bit for bit)
to the same evolution computed in-process.

* worker churn: a random worker is killed with SIGKILL at a random instant of a generation, and
  a new one started, up to six times;
* coordinator kills at random instants -- between generations, inside one, inside the checkpoint
  write -- each followed by ``--resume``.
"""

from __future__ import annotations

import json
import random
import signal
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from test_service import (  # the service tests' fixtures and in-process reference
    EVO,
    MAX_STEPS,
    SLOTS,
    CoordinatorThread,
    Procs,  # noqa: F401  (used by the procs fixture)
    coord_cfg,
    history,
    procs,  # noqa: F401
    reference_run,
)

from dualm.common.zenoh_config import free_port, loopback_endpoint
from dualm.coordinator.checkpoint import latest_checkpoint, load_checkpoint
from dualm.coordinator.evolution import Evolution

KILLS = 6
# Each coordinator kill comes after the killed instance has recorded a new generation, so every
# attempt makes progress and the run cannot end before the kills: KILLS kills fit in KILLS + 4
# generations even when a kill lands after nearly two of them. The churn run is as long and its
# kills are timed the same way.
KILL_EVO = replace(EVO, generations=KILLS + 4)


@pytest.fixture(scope="module")
def kill_reference(tiny_bundle_path):
    return reference_run(tiny_bundle_path, KILL_EVO)



def recorded_generations(run_dir: Path) -> list[dict]:
    """The complete lines of ``generations.jsonl`` as a live coordinator writes it."""
    try:
        text = (run_dir / "generations.jsonl").read_text()
    except FileNotFoundError:
        return []
    return [json.loads(line) for line in text.splitlines(keepends=True) if line.endswith("\n")]


def wait_for_new_generation(alive, run_dir: Path, after: int, timeout: float) -> list[dict]:
    """The records once a generation past ``after`` is recorded; [] if ``alive()`` ends first."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        records = recorded_generations(run_dir)
        if records and records[-1]["generation"] > after:
            return records
        if not alive():
            return []
        time.sleep(0.02)
    raise AssertionError(f"no generation past {after} within {timeout} s")


def steady_generation_seconds(records: list[dict]) -> float:
    """The shortest generation so far: the first after a start also waits for the fleet to join
    (1-2 s against 0.1 s), and a kill timed by it would often land after the run's end."""
    return min(float(r["seconds"]) for r in records)


def test_worker_churn_loses_nothing(tiny_bundle_path, tmp_path, procs, kill_reference):  # noqa: F811
    endpoint = loopback_endpoint(free_port())
    rng = random.Random(0)
    live = [procs.worker(endpoint, tmp_path / "cache", f"w{i}") for i in range(2)]
    ct = CoordinatorThread(coord_cfg(tiny_bundle_path, "churn", tmp_path, endpoint,
                                     generations=KILL_EVO.generations))
    assert ct.ready.wait(60)
    # Each kill lands at a random instant of the generation after a recorded one, so the kills
    # cannot all miss the run however fast the machine is; the first waits for generation 1,
    # since generation 0 also timed the fleet's start.
    killed, started, last = 0, 2, 0
    while killed < KILLS:
        records = wait_for_new_generation(ct.thread.is_alive, tmp_path / "churn", last, 120)
        if not records or not ct.thread.is_alive():
            break
        last = records[-1]["generation"]
        time.sleep(rng.uniform(0.0, steady_generation_seconds(records)))
        if not ct.thread.is_alive():
            break  # a kill after the run's end would test nothing
        victim = live.pop(rng.randrange(len(live)))
        victim.send_signal(signal.SIGKILL)
        victim.wait(10)
        killed += 1
        live.append(procs.worker(endpoint, tmp_path / "cache", f"w{started}"))
        started += 1
    out = ct.result(timeout=180)
    assert killed >= 2, "the run ended before the churn started: nothing was tested"
    assert out.generation == KILL_EVO.generations
    assert np.array_equal(out.mean, kill_reference[-1])
    assert [r["generation"] for r in history(tmp_path / "churn")] == \
        list(range(KILL_EVO.generations))


def test_coordinator_kill_9_at_random_instants_then_resume_is_identical(
        tiny_bundle_path, tmp_path, procs, kill_reference):  # noqa: F811
    endpoint = loopback_endpoint(free_port())
    for i in range(2):
        procs.worker(endpoint, tmp_path / "cache", f"fleet-{i}")
    run_dir = tmp_path / "kills"
    args = ["coordinator", "--bundle", str(tiny_bundle_path), "--run", "kills", "--runs-dir",
            str(tmp_path), "--listen", endpoint, "--popsize", str(KILL_EVO.popsize), "--episodes",
            str(KILL_EVO.episodes), "--generations", str(KILL_EVO.generations), "--seed",
            str(KILL_EVO.seed), "--sigma0", str(KILL_EVO.sigma0), "--cma", KILL_EVO.cma,
            "--max-episode-steps", str(MAX_STEPS)]
    rng = random.Random(1)
    kills = 0
    for attempt in range(KILLS + 1):
        resume = ["--resume"] if latest_checkpoint(run_dir) else []
        records = recorded_generations(run_dir)
        c = procs.spawn([*args, *resume], f"coordinator-{attempt}")
        # The first instance waits for generation 1 (generation 0 also timed the fleet's join).
        after = records[-1]["generation"] if records else 0
        if attempt < KILLS:
            records = wait_for_new_generation(lambda p=c: p.poll() is None, run_dir, after, 120)
            # A random instant of the next generation: between two, inside one, or inside the
            # checkpoint write. (No new record: the instance ended -- a predecessor was killed
            # after the last line, and this one only finished the run.)
            time.sleep(rng.uniform(0.0, steady_generation_seconds(records)) if records else 0.0)
            if records and c.poll() is None:
                c.send_signal(signal.SIGKILL)
                c.wait(10)
                kills += 1
                continue
        assert c.wait(120) == 0, c.log_path.read_text()[-2000:]
        if load_checkpoint(latest_checkpoint(run_dir)).generation == KILL_EVO.generations:
            break
    assert kills >= 2, "the run finished before it was killed: nothing was tested"
    ck = load_checkpoint(latest_checkpoint(run_dir))
    assert ck.generation == KILL_EVO.generations
    mean = Evolution.from_state_bytes(ck.evolution_state, ck.identity["n_params"], KILL_EVO).mean
    assert np.array_equal(mean, kill_reference[-1])
    assert [r["generation"] for r in history(run_dir)] == list(range(KILL_EVO.generations))


def test_a_worker_suspended_past_the_transport_lease_rejoins_and_the_run_ends_identical(
        tiny_bundle_path, tmp_path, procs, kill_reference):  # noqa: F811
    """A laptop lid closed, a VM paused: SIGSTOP a worker started as ``dualm up`` starts them for
    longer than Zenoh's 10 s transport lease, then SIGCONT. Both sides have declared the other
    gone; the worker must wait for the coordinator and rejoin, or the run would wait for workers
    forever (``dualm up`` once started them with ``--once``, which exits there)."""
    from dualm.coordinator import up

    endpoint = loopback_endpoint(free_port())
    cmd = up.worker_command(endpoint, "suspend", SLOTS, cache_dir=str(tmp_path / "cache"))
    worker = procs.spawn([*cmd, "--id", "sleeper"], "sleeper")
    ct = CoordinatorThread(coord_cfg(tiny_bundle_path, "suspend", tmp_path, endpoint,
                                     generations=KILL_EVO.generations), wait_workers=1)
    assert ct.ready.wait(60)
    records = wait_for_new_generation(ct.thread.is_alive, tmp_path / "suspend", 0, 120)
    assert records, "the run ended before the suspension: nothing was tested"
    worker.send_signal(signal.SIGSTOP)
    try:
        deadline = time.monotonic() + 30
        while ct.coord.live_workers and time.monotonic() < deadline:
            time.sleep(0.2)
        assert not ct.coord.live_workers, "the coordinator never saw the worker go"
    finally:
        worker.send_signal(signal.SIGCONT)
    out = ct.result(timeout=60)  # ~3 s of work left; a worker that exited never ends it
    assert out.generation == KILL_EVO.generations
    assert np.array_equal(out.mean, kill_reference[-1])
    log = worker.log_path.read_text()
    assert "left run suspend (coordinator gone)" in log, log[-2000:]
    # twice at least: a late delete of the coordinator's old token can make it leave once more
    # and rejoin when it asks who is up (worker/service.py LIVELINESS_POLL_S)
    assert log.count("joined run suspend") >= 2, log[-2000:]
