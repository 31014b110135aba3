"""Faults over a whole run, each bounded in count and time, each ending identical (bit for bit)
to the same evolution computed in-process.

* worker churn: a random worker is killed with SIGKILL every second or so and a new one started;
* coordinator kills at random instants -- between generations, inside one, inside the checkpoint
  write -- each followed by ``--resume``.
"""

from __future__ import annotations

import random
import signal
import time

import numpy as np
from test_service import (  # the service tests' fixtures and in-process reference
    EVO,
    MAX_STEPS,
    CoordinatorThread,
    Procs,  # noqa: F401  (used by the procs fixture)
    coord_cfg,
    history,
    procs,  # noqa: F401
    reference_means,  # noqa: F401
)

from dualm.common.zenoh_config import free_port, loopback_endpoint
from dualm.coordinator.checkpoint import latest_checkpoint, load_checkpoint
from dualm.coordinator.evolution import Evolution

KILLS = 6


def test_worker_churn_loses_nothing(tiny_bundle_path, tmp_path, procs, reference_means):  # noqa: F811
    endpoint = loopback_endpoint(free_port())
    rng = random.Random(0)
    live = [procs.worker(endpoint, tmp_path / "cache", f"w{i}") for i in range(2)]
    ct = CoordinatorThread(coord_cfg(tiny_bundle_path, "churn", tmp_path, endpoint))
    assert ct.ready.wait(60)
    killed, started = 0, 2
    deadline = time.monotonic() + 120
    while ct.thread.is_alive() and killed < KILLS and time.monotonic() < deadline:
        time.sleep(rng.uniform(0.5, 1.5))
        victim = live.pop(rng.randrange(len(live)))
        victim.send_signal(signal.SIGKILL)
        victim.wait(10)
        killed += 1
        live.append(procs.worker(endpoint, tmp_path / "cache", f"w{started}"))
        started += 1
    out = ct.result(timeout=180)
    assert killed >= 2, "the run ended before the churn started: nothing was tested"
    assert out.generation == EVO.generations
    assert np.array_equal(out.mean, reference_means[-1])
    assert [r["generation"] for r in history(tmp_path / "churn")] == list(range(EVO.generations))


def test_coordinator_kill_9_at_random_instants_then_resume_is_identical(
        tiny_bundle_path, tmp_path, procs, reference_means):  # noqa: F811
    endpoint = loopback_endpoint(free_port())
    for i in range(2):
        procs.worker(endpoint, tmp_path / "cache", f"fleet-{i}")
    args = ["coordinator", "--bundle", str(tiny_bundle_path), "--run", "kills", "--runs-dir",
            str(tmp_path), "--listen", endpoint, "--popsize", str(EVO.popsize), "--episodes",
            str(EVO.episodes), "--generations", str(EVO.generations), "--seed", str(EVO.seed),
            "--sigma0", str(EVO.sigma0), "--cma", EVO.cma, "--max-episode-steps", str(MAX_STEPS)]
    rng = random.Random(1)
    kills = 0
    for attempt in range(KILLS + 1):
        resume = ["--resume"] if latest_checkpoint(tmp_path / "kills") else []
        c = procs.spawn([*args, *resume], f"coordinator-{attempt}")
        if attempt < KILLS:
            try:
                c.wait(rng.uniform(1.0, 4.0))  # dies at a random instant of its work ...
            except Exception:
                c.send_signal(signal.SIGKILL)  # ... unless it finished first
                c.wait(10)
                kills += 1
                continue
        assert c.wait(120) == 0, c.log_path.read_text()[-2000:]
        if c.returncode == 0 and load_checkpoint(latest_checkpoint(tmp_path / "kills")).generation \
                == EVO.generations:
            break
    assert kills >= 2, "the run finished before it was killed: nothing was tested"
    ck = load_checkpoint(latest_checkpoint(tmp_path / "kills"))
    assert ck.generation == EVO.generations
    mean = Evolution.from_state_bytes(ck.evolution_state, ck.identity["n_params"], EVO).mean
    assert np.array_equal(mean, reference_means[-1])
    assert [r["generation"] for r in history(tmp_path / "kills")] == list(range(EVO.generations))
