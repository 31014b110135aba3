"""The evolution service end to end: real Zenoh sessions on 127.0.0.1, real worker processes.

Every run here is checked against the same evolution computed in-process without Zenoh
(`reference_means`: Evolution + engine.evaluate), which makes "identical with 1 and 2 workers",
"nothing lost after kill -9 of a worker" and "resumed == uninterrupted" one comparison each:
the final CMA mean, bit for bit.
"""

from __future__ import annotations

import json
import queue
import signal
import subprocess
import sys
import threading
import time
from dataclasses import replace
from pathlib import Path

import msgpack
import numpy as np
import pytest
import torch
import zenoh

from dualm.common import wire
from dualm.common.bundle import load_bundle, save_bundle
from dualm.common.config import ConfigError, EvolutionConfig, load_preset
from dualm.common.errors import InvalidInput
from dualm.common.numerics import cpu_vendor, numerics_class
from dualm.common.zenoh_config import ZenohConfig, free_port, loopback_endpoint, open_session
from dualm.coordinator.checkpoint import (
    CheckpointError,
    latest_checkpoint,
    load_checkpoint,
    save_checkpoint,
)
from dualm.coordinator.dispatch import DispatchConfig
from dualm.coordinator.evolution import Evolution, episode_seeds
from dualm.coordinator.service import Coordinator, CoordinatorConfig, note_numerics
from dualm.coordinator.service import main as coordinator_main
from dualm.worker.service import WorkerConfig

# method="thread": a test blocked inside a native Zenoh call still ends (the signal method would
# wait for the call to return).
pytestmark = pytest.mark.timeout(120, method="thread")

FLEET_CLASS = numerics_class(load_preset("fast").vae.runtime)
"""The CPU class the tests' workers report: this machine's, for the fast preset's encoder runtime
(the tiny bundles are built from that preset)."""

CLI = [sys.executable, "-m", "dualm.common.cli"]
EVO = EvolutionConfig(popsize=6, sigma0=0.1, episodes=1, generations=4, cma="sep", seed=7)
MAX_STEPS = 60
SLOTS = 4


# -- fixtures ------------------------------------------------------------------------------------
def reference_run(bundle_path: Path, evo_cfg: EvolutionConfig) -> list[np.ndarray]:
    """CMA mean after each generation of ``evo_cfg``, evaluated in-process (no Zenoh)."""
    from dualm.common.bundle import load_bundle
    from dualm.common.policy import policy_param_count
    from dualm.worker.engine import evaluate

    bundle = load_bundle(bundle_path)
    evo = Evolution(policy_param_count(bundle.preset.policy, bundle), evo_cfg)
    means = []
    for g in range(evo_cfg.generations):
        pop = evo.ask()
        ev = evaluate(bundle, pop, episode_seeds(evo_cfg.seed, g, evo_cfg.episodes), slots=3,
                      policy=bundle.preset.policy, max_episode_steps=MAX_STEPS)
        evo.tell(ev.returns)
        means.append(evo.mean)
    return means


@pytest.fixture(scope="module")
def reference_means(tiny_bundle_path):
    """CMA mean after each of EVO.generations generations, evaluated in-process (no Zenoh)."""
    return reference_run(tiny_bundle_path, EVO)


class Procs:
    """Processes started by a test; all stopped by PID at teardown."""

    def __init__(self, logdir: Path):
        self.logdir = logdir
        self.started: list[subprocess.Popen] = []

    def spawn(self, args: list[str], name: str) -> subprocess.Popen:
        with open(self.logdir / f"{name}.log", "wb") as log:
            p = subprocess.Popen([*CLI, *args], stdout=log, stderr=subprocess.STDOUT,
                                 stdin=subprocess.DEVNULL)
        p.log_path = self.logdir / f"{name}.log"  # type: ignore[attr-defined]
        self.started.append(p)
        return p

    def worker(self, endpoint: str, cache: Path, name: str, *extra: str) -> subprocess.Popen:
        return self.spawn(["worker", "--connect", endpoint, "--slots", str(SLOTS),
                           "--cache-dir", str(cache), "--id", name, *extra], name)

    def stop_all(self) -> None:
        for p in self.started:
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
        for p in self.started:
            try:
                p.wait(timeout=10)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()


@pytest.fixture
def procs(tmp_path):
    pr = Procs(tmp_path)
    yield pr
    pr.stop_all()


@pytest.fixture(scope="module")
def fleet(tmp_path_factory):
    """Two long-lived worker processes on one loopback port; each test's coordinator listens
    there and the workers join whatever run comes up (and wait between runs)."""
    d = tmp_path_factory.mktemp("fleet")
    pr = Procs(d)
    endpoint = loopback_endpoint(free_port())
    for i in range(2):
        pr.worker(endpoint, d / "cache", f"fleet-{i}")
    yield endpoint
    pr.stop_all()


def coord_cfg(bundle: Path, run: str, runs_dir: Path, endpoint: str, *, connect=False,
              **over) -> CoordinatorConfig:
    z = (ZenohConfig(mode="client", connect=(endpoint,)) if connect
         else ZenohConfig(mode="peer", listen=(endpoint,)))
    evo = replace(EVO, **{k: over.pop(k) for k in list(over) if hasattr(EVO, k)})
    return CoordinatorConfig(bundle=str(bundle), run=run, runs_dir=str(runs_dir), evolution=evo,
                             max_episode_steps=MAX_STEPS, zenoh=z,
                             dispatch=DispatchConfig(lease_timeout=60.0), **over)


class CoordinatorThread:
    """``coordinator.service.main`` in a thread of the test process (state inspectable)."""

    def __init__(self, cfg: CoordinatorConfig, wait_workers: int = 0,
                 hold: threading.Event | None = None):
        self.hold = hold
        """If given, the first generation waits until it is set (a test sends its messages
        first, so they meet generation 0 whatever the machine's speed)."""
        self.wait_workers = wait_workers
        """Hold the first generation until this many workers hold liveliness tokens (a fleet
        under load may take seconds to join, and a tiny run is over in less)."""
        self.ready = threading.Event()
        self.coord = None
        self.outcome = None
        self.error: BaseException | None = None
        self.summaries: queue.SimpleQueue = queue.SimpleQueue()
        """Every published GenerationSummary (subscribed before the first generation starts)."""
        self.thread = threading.Thread(target=self._run, args=(cfg,), daemon=True)
        self.thread.start()

    def _run(self, cfg):
        def on_ready(c):
            self.coord = c
            self._sub = c.session.declare_subscriber(c.keys.stream, lambda x: self.summaries.put(
                wire.decode(x.payload.to_bytes(), "generation_summary")))
            deadline = time.monotonic() + 60
            while (len(list(c.session.liveliness().get(c.keys.workers, timeout=1.0)))
                   < self.wait_workers and time.monotonic() < deadline):
                time.sleep(0.2)
            self.ready.set()
            if self.hold is not None:
                self.hold.wait(60)

        try:
            self.outcome = coordinator_main(cfg, on_ready=on_ready)
        except BaseException as exc:  # surfaced by result()
            self.error = exc
            self.ready.set()

    def result(self, timeout: float = 90.0):
        self.thread.join(timeout)
        if self.thread.is_alive():
            self.coord.stop("test timeout")
            self.thread.join(10)
            raise AssertionError("coordinator did not finish in time")
        if self.error is not None:
            raise self.error
        return self.outcome


def history(run_dir: Path) -> list[dict]:
    return [json.loads(line) for line in (run_dir / "generations.jsonl").read_text().splitlines()]


# -- end to end ----------------------------------------------------------------------------------
def test_two_workers_evaluate_every_candidate_once_and_match_in_process(
        tiny_bundle_path, tmp_path, fleet, reference_means):
    ct = CoordinatorThread(coord_cfg(tiny_bundle_path, "e2e", tmp_path, fleet, generations=3),
                           wait_workers=2)
    out = ct.result()
    st = ct.coord.dispatcher.stats
    assert out.generation == 3 and out.stop_reason == "generations"
    assert st.completed == 3 * EVO.popsize * EVO.episodes == out.evaluations
    assert sum(st.per_worker_completed.values()) == st.completed
    assert np.array_equal(out.mean, reference_means[2])
    # both workers said their CPU class: this machine's, one class, so no mixed-fleet warning
    assert ct.coord.numerics.keys() == {FLEET_CLASS}
    rows = history(tmp_path / "e2e")
    assert [r["generation"] for r in rows] == [0, 1, 2] and rows[-1]["final"]
    assert rows[-1]["live_workers"] == 2 and all(r["evaluations"] == 6 for r in rows)
    assert [p.name for p in sorted((tmp_path / "e2e" / "checkpoints").iterdir())] == [
        "gen-000001.ckpt", "gen-000002.ckpt", "gen-000003.ckpt"]


def stall_reference(bundle_path: Path, evo_cfg: EvolutionConfig, stalls: bool = True) -> np.ndarray:
    """Final CMA mean of ``evo_cfg`` in-process through ``Generation`` (the learning study's
    path), with the engine's early-stop rule on: what the fleet must compute."""
    from dualm.common.bundle import load_bundle
    from dualm.common.policy import policy_param_count
    from dualm.coordinator.generation import Generation
    from dualm.worker.engine import EpisodeTask, RolloutEngine

    bundle = load_bundle(bundle_path)
    evo = Evolution(policy_param_count(bundle.preset.policy, bundle), evo_cfg)
    engine = RolloutEngine(bundle, bundle.preset.policy, slots=3,
                           early_stop_steps=evo_cfg.early_stop_steps or None, max_episode_steps=MAX_STEPS,
                           stall_progress=evo_cfg.stall_progress)
    stalled = 0
    for g in range(evo_cfg.generations):
        gen = Generation(g, evo_cfg, evo.ask(), evo.mean)
        tasks = [gen.task(k) for k in gen.task_keys()]
        results = engine.run([EpisodeTask.of(t) for t in tasks])
        for r in results:
            gen.accept(r.as_result())
            stalled += r.stalled
        evo.tell(gen.training_returns())
    assert stalled or not stalls  # the rule fired, so the penalty had something to change
    return evo.mean


def test_the_obstacle_curriculum_reaches_the_fleets_courses(tiny_bundle_path, tmp_path, fleet):
    # Starts before an obstacle: the lowered one is in view (and in reach) within the short
    # episodes, so the scale changes the returns.
    curriculum = dict(obstacle_starts=1.0, obstacle_scale=0.3, obstacle_scale_until=10_000,
                      generations=2)
    want = stall_reference(tiny_bundle_path, replace(EVO, **curriculum), stalls=False)
    full = stall_reference(tiny_bundle_path, replace(EVO, **dict(curriculum, obstacle_scale=1.0)),
                           stalls=False)
    assert not np.array_equal(want, full)
    cfg = coord_cfg(tiny_bundle_path, "curriculum", tmp_path, fleet, **curriculum)
    out = CoordinatorThread(cfg, wait_workers=2).result()
    assert out.generation == 2 and np.array_equal(out.mean, want)
    per_generation = EVO.popsize * EVO.episodes * 0.7 / 10_000  # the scale's rise per generation
    assert [h["obstacle_scale"] for h in history(tmp_path / "curriculum")] == [
        0.3, round(0.3 + per_generation, 3)]


@pytest.mark.parametrize("pace", [{}, {"stall_progress": 0.02}], ids=["1cm", "paced"])
def test_the_stall_penalty_reaches_the_fleets_returns(tiny_bundle_path, tmp_path, fleet, pace):
    # sigma0 0.5: some candidates fall (-10) and some stall, so a -50 stall changes the ranks;
    # a stall rule that asks for 2 cm per 20 steps travels in the run info to the workers
    stall = dict(sigma0=0.5, early_stop_steps=20, train_stall_penalty=-50.0, generations=2, **pace)
    want = stall_reference(tiny_bundle_path, replace(EVO, **stall))
    unpenalised = stall_reference(tiny_bundle_path, replace(EVO, **dict(stall, train_stall_penalty=0.0)))
    assert not np.array_equal(want, unpenalised)
    if pace:
        assert not np.array_equal(want, stall_reference(tiny_bundle_path, replace(EVO, **dict(
            stall, stall_progress=0.01))))
    cfg = coord_cfg(tiny_bundle_path, "stall", tmp_path, fleet, **stall)
    out = CoordinatorThread(replace(cfg, early_stop_steps=20), wait_workers=2).result()
    assert out.generation == 2 and np.array_equal(out.mean, want)


@pytest.mark.parametrize("change", [{"base_gait": "heuristic"}, {"lidar": True}, {"hidden": 0}],
                         ids=["base_gait", "lidar", "linear"])
def test_the_policy_settings_reach_the_fleets_engines(tiny_bundle_path, tmp_path, fleet, change):
    """The base gait, the lidar diagnostic and a linear policy travel in the run info to every
    worker's engine."""
    from dualm.common.bundle import load_bundle
    from dualm.common.policy import policy_param_count
    from dualm.worker.engine import evaluate

    bundle = load_bundle(tiny_bundle_path)
    policy = replace(bundle.preset.policy, **change)
    evo = Evolution(policy_param_count(policy, bundle), replace(EVO, generations=1))
    ev = evaluate(bundle, evo.ask(), episode_seeds(EVO.seed, 0, EVO.episodes), slots=3,
                  policy=policy, max_episode_steps=MAX_STEPS)
    evo.tell(ev.returns)
    assert not np.array_equal(evo.mean, reference_run(tiny_bundle_path, replace(EVO, generations=1))[0])
    cfg = coord_cfg(tiny_bundle_path, next(iter(change)).replace("_", "-"), tmp_path, fleet,
                    generations=1, policy=policy)
    out = CoordinatorThread(cfg, wait_workers=2).result()
    assert out.generation == 1 and np.array_equal(out.mean, evo.mean)


def test_a_mixed_fleet_is_warned_about_once_per_new_cpu_class(tmp_path):
    seen: dict[str, str] = {}
    assert note_numerics(seen, "w1", "x86_64 AuthenticAMD AVX2") is None
    assert note_numerics(seen, "w2", "x86_64 AuthenticAMD AVX2") is None  # same class
    assert note_numerics(seen, "w3", "") is None  # a worker that does not say
    warning = note_numerics(seen, "w4", "x86_64 GenuineIntel AVX512")
    assert "w4" in warning and "w1" in warning and "AVX2" in warning and "bit for bit" in warning
    assert note_numerics(seen, "w5", "x86_64 GenuineIntel AVX512") is None  # said once
    assert seen == {"x86_64 AuthenticAMD AVX2": "worker w1", "x86_64 GenuineIntel AVX512": "worker w4"}
    cpuinfo = tmp_path / "cpuinfo"
    cpuinfo.write_text("processor\t: 0\nvendor_id\t: GenuineIntel\nflags\t: fpu avx2\n")
    assert cpu_vendor(cpuinfo) == "GenuineIntel"
    capability = torch.backends.cpu.get_cpu_capability().replace(" ", "_")
    assert numerics_class().split()[2] == capability and len(numerics_class()) <= wire.MAX_CLASS_LEN
    import onnxruntime

    with_ort = numerics_class("onnxruntime")  # its kernels set the encoder's bits there
    assert with_ort == f"{numerics_class()} onnxruntime-{onnxruntime.__version__}"
    assert len(with_ort) <= wire.MAX_CLASS_LEN
    with pytest.raises(ValueError, match="runtime"):
        numerics_class("onnx")


def test_x0_starts_the_run_from_a_given_policy_and_is_part_of_its_identity(
        tiny_bundle_path, tmp_path, fleet, reference_means):
    """--x0 (a policy evolved on an earlier bundle): the search starts there, run.json names
    the file, a resume without --x0 continues, a resume with another file is refused."""
    x0 = np.full(len(reference_means[0]), 2.0, np.float32)  # far from CMA's default zeros
    np.save(tmp_path / "x0.npy", x0)
    cfg = coord_cfg(tiny_bundle_path, "warm", tmp_path, fleet, generations=1,
                    x0=str(tmp_path / "x0.npy"))
    out = CoordinatorThread(cfg, wait_workers=2).result()
    assert np.abs(out.mean - x0).max() < 5 * EVO.sigma0  # one step of sigma 0.1 from x0
    settings = json.loads((tmp_path / "warm" / "run.json").read_text())
    assert settings["x0"] == str(tmp_path / "x0.npy") and settings["identity"]["x0_sha256"]
    more = CoordinatorThread(replace(cfg, x0=None, resume=True,
                                     evolution=replace(cfg.evolution, generations=2))).result()
    assert more.generation == 2
    sha = settings["identity"]["x0_sha256"]
    assert load_checkpoint(latest_checkpoint(tmp_path / "warm")).identity["x0_sha256"] == sha
    again = CoordinatorThread(replace(cfg, resume=True,  # the same file again: accepted
                                      evolution=replace(cfg.evolution, generations=3))).result()
    assert again.generation == 3
    np.save(tmp_path / "other.npy", np.zeros_like(x0))
    with pytest.raises(CheckpointError, match="x0_sha256"):
        CoordinatorThread(replace(cfg, x0=str(tmp_path / "other.npy"), resume=True)).result()
    np.save(tmp_path / "short.npy", x0[:5])
    with pytest.raises(InvalidInput, match="--x0"):
        CoordinatorThread(replace(cfg, run="warm2", x0=str(tmp_path / "short.npy"))).result()


def test_pit_starts_need_pits_in_the_bundles_terrain(tiny_bundle_path, tmp_path):
    b = load_bundle(tiny_bundle_path)
    env = replace(b.preset.env, terrain=("grass", "stairs_up"))
    pitless = tmp_path / "pitless.pt"
    save_bundle(replace(b.preset, env=env), b.networks, b.provenance, pitless)
    cfg = coord_cfg(pitless, "pits", tmp_path, loopback_endpoint(free_port()), generations=1)
    with pytest.raises(ConfigError, match="--pit-starts 0.5: the bundle's terrain .* has no pits"):
        CoordinatorThread(replace(cfg, evolution=replace(cfg.evolution, pit_starts=0.5))).result()
    assert not (tmp_path / "pits" / "checkpoints").exists()  # refused before anything is written


def test_one_worker_gives_the_same_final_mean(tiny_bundle_path, tmp_path, procs, reference_means):
    endpoint = loopback_endpoint(free_port())
    procs.worker(endpoint, tmp_path / "cache", "solo", "--once")
    out = CoordinatorThread(coord_cfg(tiny_bundle_path, "solo", tmp_path, endpoint,
                                      generations=3)).result()
    assert np.array_equal(out.mean, reference_means[2])


def test_auto_slots_are_measured_once_per_bundle_and_change_no_return(
        tiny_bundle_path, tmp_path, procs, reference_means):
    endpoint = loopback_endpoint(free_port())
    logs = []
    for run in ("auto1", "auto2"):  # the second run reuses the first one's measurement
        worker = procs.worker(endpoint, tmp_path / "cache", run, "--once", "--slots", "auto")
        out = CoordinatorThread(coord_cfg(tiny_bundle_path, run, tmp_path, endpoint,
                                          generations=3)).result()
        assert np.array_equal(out.mean, reference_means[2])
        assert worker.wait(timeout=30) == 0
        logs.append(worker.log_path.read_text())
    assert "slots (measured: 8:" in logs[0] and "env-steps/s" in logs[0]
    assert "slots (kept in" in logs[1] and "slots (measured" not in logs[1]
    kept = json.loads(next((tmp_path / "cache").glob("*.slots.json")).read_text())
    assert kept["numerics"] == FLEET_CLASS
    [choice] = kept["choices"].values()  # one entry: the run's policy
    assert choice["slots"] in (8, 16, 32)


def test_results_go_out_together_while_the_queue_is_long(tiny_bundle_path, tmp_path, procs):
    """32 tasks a generation for one 4-slot worker: most of each generation is spent with a long
    queue, where finished results are held and sent together instead of one message per
    episode; every task is still evaluated exactly once."""
    endpoint = loopback_endpoint(free_port())
    procs.worker(endpoint, tmp_path / "cache", "batcher", "--once")
    go = threading.Event()
    cfg = coord_cfg(tiny_bundle_path, "hold", tmp_path, endpoint, popsize=16, episodes=2,
                    generations=2, sigma0=1.0)
    # Long enough episodes that they end at different steps (falls, the stall rule).
    ct = CoordinatorThread(replace(cfg, max_episode_steps=400), wait_workers=1, hold=go)
    assert ct.ready.wait(60)
    batches: list[int] = []
    sub = ct.coord.session.declare_subscriber(ct.coord.keys.results, lambda x: batches.append(
        len(wire.decode(x.payload.to_bytes(), "result_batch", "hold").results)))
    go.set()
    out = ct.result()
    sub.undeclare()
    st = ct.coord.dispatcher.stats
    assert out.generation == 2 and st.completed == 64 == sum(batches)
    assert st.duplicates == 0 and st.reissued == 0
    assert len(batches) < 64 * 0.75, batches  # one message per episode without the hold
    # Two episodes per candidate: each generation's line carries its ranking signal-to-noise.
    rows = history(tmp_path / "hold")
    assert all(r["ranking_snr"] >= 0 and r["episode_noise"] > 0 for r in rows), rows
    # ... and the population's mean |action|, from the motor effort the workers report.
    assert all(0 < r["abs_action"] <= 1 for r in rows), rows


def test_kill_9_of_a_worker_mid_generation_loses_nothing(
        tiny_bundle_path, tmp_path, procs, reference_means):
    endpoint = loopback_endpoint(free_port())
    victim = procs.worker(endpoint, tmp_path / "cache", "victim")
    ct = CoordinatorThread(coord_cfg(tiny_bundle_path, "kill-w", tmp_path, endpoint))
    # Generation 0 done by the victim alone: generation 1 is being handed to it right now.
    assert ct.summaries.get(timeout=60).generation == 0
    victim.send_signal(signal.SIGKILL)
    procs.worker(endpoint, tmp_path / "cache", "survivor")
    out = ct.result()
    st = ct.coord.dispatcher.stats
    assert victim.wait(5) == -signal.SIGKILL
    assert st.lost > 0 and st.reissued > 0  # it held leases when it died; they were re-issued
    assert out.generation == EVO.generations and out.evaluations == 24
    assert set(st.per_worker_completed) == {"victim", "survivor"}
    assert np.array_equal(out.mean, reference_means[-1])


def test_kill_9_of_the_coordinator_then_resume_is_identical(
        tiny_bundle_path, tmp_path, fleet, procs, reference_means):
    args = ["coordinator", "--bundle", str(tiny_bundle_path), "--run", "kill-c", "--runs-dir",
            str(tmp_path), "--listen", fleet, "--popsize", str(EVO.popsize), "--episodes",
            str(EVO.episodes), "--generations", str(EVO.generations), "--seed", str(EVO.seed),
            "--sigma0", str(EVO.sigma0), "--cma", EVO.cma, "--max-episode-steps", str(MAX_STEPS)]
    # The test listens and the coordinator connects to it as well as listening for the fleet:
    # the subscription is in place before the coordinator starts, so no summary is missed.
    watch = loopback_endpoint(free_port())
    with open_session(ZenohConfig(mode="peer", listen=(watch,))) as s:
        summaries: queue.SimpleQueue = queue.SimpleQueue()
        sub = s.declare_subscriber(wire.Keys("kill-c").stream, lambda x: summaries.put(
            wire.decode(x.payload.to_bytes(), "generation_summary")))
        first = procs.spawn([*args, "--connect", watch], "coordinator-1")
        while summaries.get(timeout=60).generation < 1:
            pass
        first.send_signal(signal.SIGKILL)
        assert first.wait(10) == -signal.SIGKILL
        sub.undeclare()
    before = load_checkpoint(latest_checkpoint(tmp_path / "kill-c"))
    assert 2 <= before.generation < EVO.generations
    assert before.numerics == (FLEET_CLASS,)  # the fleet's CPU class, recorded
    # As if the run so far had been computed on another CPU class: the resume says so.
    other = "x86_64 OtherVendor AVX512 torch-0"
    save_checkpoint(tmp_path / "kill-c", replace(before, numerics=(other,)))
    second = procs.spawn([*args, "--resume"], "coordinator-2")
    assert second.wait(90) == 0, second.log_path.read_text()
    log = second.log_path.read_text()
    assert f"but the run before this resume ran on {other!r}" in log and "bit for bit" in log
    ck = load_checkpoint(latest_checkpoint(tmp_path / "kill-c"))
    assert ck.generation == EVO.generations and ck.numerics == (other, FLEET_CLASS)
    mean = Evolution.from_state_bytes(ck.evolution_state, ck.identity["n_params"], EVO).mean
    assert np.array_equal(mean, reference_means[-1])
    assert [r["generation"] for r in history(tmp_path / "kill-c")] == list(range(EVO.generations))


def test_stop_mid_generation_keeps_partial_results_and_resume_is_identical(
        tiny_bundle_path, tmp_path, fleet, reference_means):
    ct = CoordinatorThread(coord_cfg(tiny_bundle_path, "part", tmp_path, fleet))
    assert ct.ready.wait(60)
    coord = ct.coord
    handle = coord._on_result_batch

    def stop_inside_generation_2(batch):
        # In the coordinator's thread: a stop right after the first results of generation 2
        # (a batch holds at most one worker's 4 slots, fewer than the generation's 6 tasks).
        handle(batch)
        if any(r.generation == 2 for r in batch.results):
            coord._stop_reason = "test"

    coord._on_result_batch = stop_inside_generation_2
    out = ct.result()
    assert out.stop_reason == "test" and out.generation == 2
    ck = load_checkpoint(latest_checkpoint(tmp_path / "part"))
    assert ck.generation == 2 and 1 <= len(ck.partial) < EVO.popsize
    resumed = CoordinatorThread(coord_cfg(tiny_bundle_path, "part", tmp_path, fleet, resume=True))
    out = resumed.result()
    assert np.array_equal(out.mean, reference_means[-1])
    # the partial results were used, not recomputed
    assert resumed.coord.dispatcher.stats.completed == 2 * EVO.popsize - len(ck.partial)
    assert out.evaluations == EVO.generations * EVO.popsize


def test_target_return_and_time_budget_stop_the_run(tiny_bundle_path, tmp_path, fleet):
    out = CoordinatorThread(coord_cfg(tiny_bundle_path, "target", tmp_path, fleet,
                                      generations=50, target_return=-1000.0)).result()
    assert out.stop_reason == "target_return" and out.generation == 1
    lonely = loopback_endpoint(free_port())  # no worker there: nothing completes
    out = CoordinatorThread(coord_cfg(tiny_bundle_path, "budget", tmp_path, lonely,
                                      time_budget=0.5)).result()
    assert out.stop_reason == "time_budget" and out.generation == 0
    assert load_checkpoint(latest_checkpoint(tmp_path / "budget")).generation == 0


def test_coordinator_exits_cleanly_on_sigterm(tiny_bundle_path, tmp_path, procs):
    watch = loopback_endpoint(free_port())
    with open_session(ZenohConfig(mode="peer", listen=(watch,))) as s:
        up: queue.SimpleQueue = queue.SimpleQueue()
        live = s.liveliness().declare_subscriber(wire.Keys("term").coordinator,
                                                 lambda x: up.put(x.kind), history=True)
        coord = procs.spawn(["coordinator", "--bundle", str(tiny_bundle_path), "--run", "term",
                             "--runs-dir", str(tmp_path), "--listen",
                             loopback_endpoint(free_port()), "--connect", watch], "coordinator")
        up.get(timeout=60)  # declared (signal handlers are in place before that)
        coord.send_signal(signal.SIGTERM)
        assert coord.wait(30) == 0, coord.log_path.read_text()
        live.undeclare()
    assert "stopped by sigterm" in coord.log_path.read_text()
    assert load_checkpoint(latest_checkpoint(tmp_path / "term")).generation == 0


def test_bad_messages_are_rejected_counted_and_change_nothing(
        tiny_bundle_path, tmp_path, fleet, reference_means):
    hold = threading.Event()
    ct = CoordinatorThread(coord_cfg(tiny_bundle_path, "bad", tmp_path, fleet, generations=3,
                                     park_s=0.5), hold=hold)
    assert ct.ready.wait(60)
    keys = wire.Keys("bad")
    me = ct.coord.coordinator_id

    def results(rows, run="bad", coordinator=me, **over):
        return msgpack.packb({"kind": "result_batch", "version": wire.SCHEMA_VERSION, "run": run,
                              "worker_id": "intruder", "coordinator_id": coordinator,
                              "results": rows, **over})

    def row(c, ret, g=0, token=12345):
        return [g, c, 0, ret, 60, False, 0.0, token]

    junk = {
        "malformed": [b"\xc1 not msgpack", msgpack.packb([1, 2]), results([[0, 0, 0, 1.0]])],
        "oversized": [b"\x00" * (wire.SIZE_LIMITS["result_batch"] + 1)],
        "nonfinite": [results([row(c, float("nan")) for c in range(6)])],
        "run": [results([row(0, 99.0)], run="other")],
        "stale": [results([row(0, 99.0, g=50)])],
        "range": [results([row(99, 99.0)])],
        "version": [results([row(0, 99.0)], version=wire.SCHEMA_VERSION + 1)],
        # well formed, for real tasks, but never handed to the sender: forged fitness
        "unleased": [results([row(c, 1000.0, token=t) for c in range(EVO.popsize)
                              for t in (1, 2**40 + c)])],
        "instance": [results([row(0, 1000.0)], coordinator="c999-deadbeef")],
    }
    with open_session(ZenohConfig(mode="client", connect=(fleet,))) as s:
        for payloads in junk.values():
            for p in payloads:
                # BLOCK, as workers publish: the 4 MB oversized message fills the link's queue,
                # and under zenoh's default (DROP) the puts behind it were lost now and then
                s.put(keys.results, p, congestion_control=zenoh.CongestionControl.BLOCK)
        # bad task queries: garbage, wrong run, wrong-length request; none may get tasks
        for payload in (b"garbage", wire.encode(wire.TaskRequest("other", "intruder", 4)),
                        msgpack.packb({"kind": "task_request", "version": wire.SCHEMA_VERSION,
                                       "run": "bad"})):
            replies = list(s.get(keys.tasks, payload=payload, timeout=2.0))
            assert not [r for r in replies if r.ok is not None]
        # A round trip behind the puts on the same link: they have reached the coordinator's
        # inbox, ahead of generation 0's first event.
        assert [r for r in s.get(keys.info, timeout=5.0) if r.ok is not None]
        hold.set()
        out = ct.result()
    for reason in junk:
        assert out.rejected.get(reason, 0) >= len(junk[reason]), (reason, out.rejected)
    assert out.rejected["malformed"] >= 4 and out.rejected["run"] >= 2
    assert out.rejected["unleased"] >= 2 * EVO.popsize
    assert out.best_return < 1000.0  # no forged return got in
    assert np.array_equal(out.mean, reference_means[2])


def test_a_rogue_tasks_replier_is_ignored_and_changes_nothing(
        tiny_bundle_path, tmp_path, fleet, reference_means):
    """A second queryable on the run's tasks key answers every worker query with its own
    parameter vectors and a "finished" flag, 50 ms late (after the coordinator's immediate
    answers), and never finishes the query: workers follow the instance they joined only, keep
    the coordinator's batch (a get's default consolidation would keep the rogue's, the later
    reply on the same key) and do not wait for the rogue (their query timeout is 30 s; the run
    takes seconds once the fleet has joined)."""
    ct = CoordinatorThread(coord_cfg(tiny_bundle_path, "rogue", tmp_path, fleet), wait_workers=2)
    assert ct.ready.wait(90)
    keys = wire.Keys("rogue")
    n = ct.coord.n_params
    bogus = wire.TaskBatch(run="rogue", generation=0, n_params=n, finished=True,
                           tasks=(wire.Task(0, 0, 0, 1, np.full(n, 9.0, np.float32), token=1),),
                           coordinator_id="c1-rogue")
    held = []  # a Query is finished when it is dropped: these never are, until the run is over

    def reply(query):
        time.sleep(0.05)
        query.reply(keys.tasks, wire.encode(bogus))
        held.append(query)

    with open_session(ZenohConfig(mode="client", connect=(fleet,))) as s:
        rogue = s.declare_queryable(keys.tasks, reply)
        out = ct.result(timeout=WorkerConfig.query_timeout - 5)
        answered = len(held)
        held.clear()
        rogue.undeclare()
    assert answered, "the rogue was never asked: the test did not test anything"
    assert out.generation == EVO.generations
    assert np.array_equal(out.mean, reference_means[-1])


def test_a_rogue_bundle_replier_answering_first_does_not_keep_a_worker_out(
        tiny_bundle_path, tmp_path, procs, reference_means, monkeypatch):
    """A second queryable on the bundle key answers at once with bytes that are not the bundle,
    before the coordinator (held back here): a new worker checks every reply against the run
    info's hash and joins on the real one."""
    real = Coordinator._on_bundle

    def late(self, query):
        time.sleep(0.3)
        real(self, query)

    monkeypatch.setattr(Coordinator, "_on_bundle", late)
    endpoint = loopback_endpoint(free_port())
    ct = CoordinatorThread(coord_cfg(tiny_bundle_path, "rb", tmp_path, endpoint, generations=2))
    assert ct.ready.wait(60)
    key = wire.Keys("rb").bundle(ct.coord.bundle_sha256)
    size = len(tiny_bundle_path.read_bytes())
    asked = []

    def reply(query):
        query.reply(key, b"\0" * size)  # the right size, the wrong bytes
        asked.append(1)

    with open_session(ZenohConfig(mode="client", connect=(endpoint,))) as s:
        rogue = s.declare_queryable(key, reply)
        worker = procs.worker(endpoint, tmp_path / "cache", "fresh", "--once")
        out = ct.result()
        rogue.undeclare()
    assert asked, "the rogue was never asked: the test did not test anything"
    assert worker.wait(30) == 0
    assert "is not the bundle, skipped" in worker.log_path.read_text()  # it came first
    assert np.array_equal(out.mean, reference_means[1])


def test_multi_host_shape_router_and_clients_on_loopback(
        tiny_bundle_path, tmp_path, procs, reference_means):
    endpoint = loopback_endpoint(free_port())
    router = procs.spawn(["router", "--listen", endpoint], "router")
    procs.worker(endpoint, tmp_path / "cache", "remote", "--once")
    monitor = subprocess.Popen([*CLI, "monitor", "--connect", endpoint, "--run", "mh"],
                               stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    procs.started.append(monitor)
    assert monitor.stdout.readline().startswith("watching")  # subscribed: no row can be missed
    out = CoordinatorThread(coord_cfg(tiny_bundle_path, "mh", tmp_path, endpoint, connect=True,
                                      generations=2)).result()
    assert np.array_equal(out.mean, reference_means[1])
    text, _ = monitor.communicate(timeout=30)
    assert monitor.returncode == 0, text
    rows = [ln for ln in text.splitlines() if ln.startswith("mh ")]
    assert len(rows) == 2 and "[generations]" in rows[-1]
    router.send_signal(signal.SIGTERM)
    assert router.wait(10) == 0


# -- command line --------------------------------------------------------------------------------
def cli(*args: str, timeout: float = 60) -> subprocess.CompletedProcess:
    return subprocess.run([*CLI, *args], capture_output=True, text=True, timeout=timeout,
                          stdin=subprocess.DEVNULL)


def test_cli_help_lists_the_service_commands():
    out = cli("--help")
    for name in ("coordinator", "worker", "monitor", "plot", "up", "router"):
        assert name in out.stdout
    assert cli("worker", "--help").returncode == 0


def test_cli_bad_input_is_one_line(tiny_bundle_path, tmp_path):
    r = cli("coordinator", "--bundle", str(tmp_path / "missing.pt"), "--run", "x")
    assert r.returncode == 2 and r.stderr.strip().count("\n") == 0 and "not found" in r.stderr
    r = cli("coordinator", "--bundle", str(tiny_bundle_path), "--run", "bad/name")
    assert r.returncode == 2 and "run name" in r.stderr
    r = cli("coordinator", "--bundle", str(tiny_bundle_path), "--run", "x", "--resume",
            "--runs-dir", str(tmp_path))
    assert r.returncode == 2 and "no checkpoint" in r.stderr


def test_cli_up_runs_and_resume_refuses_other_settings_then_plot(tiny_bundle_path, tmp_path):
    r = cli("up", "--workers", "1", "--bundle", str(tiny_bundle_path), "--run", "upr",
            "--runs-dir", str(tmp_path), "--slots", str(SLOTS), "--popsize", "4",
            "--episodes", "1", "--generations", "2", "--max-episode-steps", "30",
            "--cache-dir", str(tmp_path / "cache"), timeout=90)
    assert r.returncode == 0, r.stderr[-2000:]
    rows = [ln for ln in r.stdout.splitlines() if ln.startswith("upr ")]
    assert len(rows) == 2, r.stdout
    common = ["coordinator", "--bundle", str(tiny_bundle_path), "--run", "upr", "--runs-dir",
              str(tmp_path), "--listen", loopback_endpoint(free_port()), "--episodes", "1",
              "--max-episode-steps", "30"]
    again = cli(*common, "--popsize", "4")
    assert again.returncode == 2 and "--resume" in again.stderr
    other = cli("coordinator", "--bundle", str(tiny_bundle_path), "--listen",
                loopback_endpoint(free_port()), "--episodes", "1", "--max-episode-steps", "30",
                "--popsize", "5", "--resume", str(tmp_path / "upr"))
    assert other.returncode == 2 and "popsize" in other.stderr
    assert other.stderr.strip().count("\n") == 0
    two = cli("coordinator", "--listen", loopback_endpoint(free_port()), "--popsize", "5",
              "--sigma0", "0.3", "--resume", str(tmp_path / "upr"))
    assert two.returncode == 2 and "--popsize 5 (the run has 4)" in two.stderr
    assert "--sigma0 0.3" in two.stderr  # every difference is named
    # No settings repeated: the resume reads them from the run, and only the stop rule changes.
    more = cli("up", "--workers", "1", "--run", "upr", "--runs-dir", str(tmp_path), "--slots",
               str(SLOTS), "--generations", "3", "--resume", "--cache-dir", str(tmp_path / "cache"),
               timeout=90)
    assert more.returncode == 0, more.stderr[-2000:]
    assert [r["generation"] for r in history(tmp_path / "upr")] == [0, 1, 2]
    plot = cli("plot", str(tmp_path / "upr"))
    assert plot.returncode == 0 and (tmp_path / "upr" / "evolution.png").stat().st_size > 1000
    from PIL import Image

    with Image.open(tmp_path / "upr" / "evolution.png") as im:  # a palette PNG, a third the size
        assert im.mode == "P" and len(im.getcolors()) <= 64


def test_cli_router_stops_on_sigterm(tmp_path, procs):
    endpoint = loopback_endpoint(free_port())
    router = procs.spawn(["router", "--listen", endpoint], "router")
    # a client session opens only once it is connected: the router is up and routing
    with open_session(ZenohConfig(mode="client", connect=(endpoint,))) as s:
        assert s.info.routers_zid()
    router.send_signal(signal.SIGTERM)
    assert router.wait(10) == 0


def test_cli_up_ctrl_c_stops_everything_with_a_final_checkpoint(tiny_bundle_path, tmp_path,
                                                                 procs):
    up = subprocess.Popen(
        [*CLI, "up", "--workers", "1", "--bundle", str(tiny_bundle_path), "--run", "ctrlc",
         "--runs-dir", str(tmp_path), "--slots", str(SLOTS), "--popsize", "4", "--episodes", "1",
         "--generations", "1000", "--max-episode-steps", "30", "--cache-dir",
         str(tmp_path / "cache")], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    procs.started.append(up)
    for line in up.stdout:  # the monitor view: wait for a second generation row
        if line.startswith("ctrlc ") and int(line.split()[1]) >= 1:
            break
    up.send_signal(signal.SIGINT)
    out, err = up.communicate(timeout=60)
    assert up.returncode == 0, err[-2000:]
    assert "stopped by SIGINT" in err
    started = json.loads(err.split("workers ")[1].splitlines()[0])  # "... workers [pid]"
    pids = [int(err.split("coordinator pid ")[1].split(",")[0]), *started]
    for pid in pids:  # every child it started is gone (reaped by `up`)
        assert not Path(f"/proc/{pid}").exists() or "zombie" in Path(f"/proc/{pid}/status").read_text()
    ck = load_checkpoint(latest_checkpoint(tmp_path / "ctrlc"))
    assert ck.generation >= 2


def test_a_second_coordinator_of_a_live_run_refuses_to_start(tiny_bundle_path, tmp_path, fleet):
    ct = CoordinatorThread(coord_cfg(tiny_bundle_path, "dup", tmp_path / "a", fleet,
                                     generations=100000))
    assert ct.ready.wait(60)
    try:
        t0 = time.monotonic()
        r = cli("coordinator", "--bundle", str(tiny_bundle_path), "--run", "dup", "--runs-dir",
                str(tmp_path / "b"), "--connect", fleet, "--listen", loopback_endpoint(free_port()),
                timeout=60)
        assert r.returncode == 2 and "already serves run 'dup'" in r.stderr, r.stderr[-2000:]
        assert len(r.stderr.strip().splitlines()) == 1 and time.monotonic() - t0 < 30
        assert not (tmp_path / "b" / "dup" / "checkpoints").exists()
    finally:
        ct.coord.stop("test over")
        ct.result()


def test_run_directory_lock_refuses_a_second_coordinator_and_dies_with_its_holder(
        tiny_bundle_path, tmp_path):
    from dualm.coordinator.run_lock import RunLock

    run_dir = tmp_path / "locked"
    holder = subprocess.Popen([sys.executable, "-c", (
        "import sys, time; from dualm.coordinator.run_lock import RunLock\n"
        f"lock = RunLock({str(run_dir)!r}).__enter__(); print('held', flush=True); time.sleep(120)")],
        stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "held"
        r = cli("coordinator", "--bundle", str(tiny_bundle_path), "--run", "locked", "--runs-dir",
                str(tmp_path), "--listen", loopback_endpoint(free_port()))
        assert r.returncode == 2 and "in use by a live coordinator (pid" in r.stderr, r.stderr
    finally:
        holder.kill()  # kill -9: the kernel releases the lock with the process
        holder.wait(10)
    with RunLock(run_dir):  # no stale lock left behind
        pass


def test_a_damaged_newest_checkpoint_falls_back_and_the_resume_is_identical(
        tiny_bundle_path, tmp_path, fleet, reference_means):
    first = CoordinatorThread(coord_cfg(tiny_bundle_path, "fb", tmp_path, fleet))
    assert first.result().generation == EVO.generations
    newest = latest_checkpoint(tmp_path / "fb")
    data = bytearray(newest.read_bytes())
    data[len(data) // 2] ^= 0x10
    newest.write_bytes(bytes(data))
    again = CoordinatorThread(coord_cfg(tiny_bundle_path, "fb", tmp_path, fleet, resume=True))
    out = again.result()
    assert out.generation == EVO.generations
    assert np.array_equal(out.mean, reference_means[-1])
    assert [r["generation"] for r in history(tmp_path / "fb")] == list(range(EVO.generations))


def test_a_waiting_worker_asks_which_coordinators_are_up_when_the_events_mislead_it(monkeypatch):
    """After a transport outage the old session's delete of a coordinator's token can arrive
    after the new session's put (seen under load in the suspend fault test): a worker that
    trusted the events alone waited for ever for a coordinator that was up. With no event for
    LIVELINESS_POLL_S it asks Zenoh instead."""
    from dualm.common.events import CoordinatorLiveliness
    from dualm.worker import service as worker_service

    monkeypatch.setattr(worker_service, "LIVELINESS_POLL_S", 0.2)
    endpoint = loopback_endpoint(free_port())
    coordinator = open_session(ZenohConfig(mode="peer", listen=(endpoint,)))
    token = coordinator.liveliness().declare_token("dualm/up-r/coordinator")
    session = open_session(ZenohConfig(mode="client", connect=(endpoint,)))
    try:
        worker = worker_service.Worker(WorkerConfig(run="up-r"), session)
        deadline = time.monotonic() + 20
        while "up-r" not in worker.coordinators and time.monotonic() < deadline:
            worker._next_event()  # the subscriber's history: the token is there
        assert worker.coordinators == {"up-r"}
        worker.inbox.put(CoordinatorLiveliness("up-r", False))  # the late, stale delete
        worker._next_event()
        assert worker.coordinators == set()
        # Nothing more comes: it asks. A query may go unanswered within its 2 s on a loaded
        # machine (seen once beside two study runs); the waiting loop then asks again.
        deadline = time.monotonic() + 20
        while worker.coordinators != {"up-r"} and time.monotonic() < deadline:
            worker._next_event()
        assert worker.coordinators == {"up-r"}
        token.undeclare()  # and a coordinator that is really gone stays gone
        time.sleep(0.5)
        while not worker.inbox.empty():
            worker._next_event()
        worker._next_event()
        assert worker.coordinators == set()
        worker._coord_sub.undeclare()
    finally:
        session.close()
        coordinator.close()
