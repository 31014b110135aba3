"""How much the coordinator can dispatch, and what it costs per generation.

1. Capacity: a real coordinator process (CMA-ES over the 3,044-parameter policy, checkpoints
   every generation) against many *no-op* worker sessions that answer every task at once
   (benchmark-only responders speaking the real protocol: TaskRequest -> TaskBatch with float32
   parameter bytes -> ResultBatch). Reported: tasks/s inside generations (dispatch + collect) and
   end to end (including tell, ask, checkpoint at every boundary). Target >= 10,000 tasks/s.
2. Overhead at popsize 64: ask + tell + checkpoint + dispatch/encode/decode of one generation,
   timed in-process, as a share of a real generation (2 real worker processes, the engine);
   also the coordinator's own accounting (``overhead_s`` of each generation summary) and the
   whole process's CPU split by thread. The real run's workers run the slot count `dualm up`
   would pick on this machine (``--slots measured``; ``--slots default`` for the worker's 8).

    .venv/bin/python benchmarks/coordinator_capacity.py
"""

from __future__ import annotations

import argparse
import contextlib
import multiprocessing as mp
import queue
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from dualm.common import wire
from dualm.common.zenoh_config import (
    ZenohConfig,
    free_port,
    get_every_reply,
    loopback_endpoint,
    open_session,
)

CLI = [sys.executable, "-m", "dualm.common.cli"]


# -- no-op responders ------------------------------------------------------------------------------
def _responder(endpoint: str, run: str, sessions: int, k: int, stop: mp.Event) -> None:
    """``sessions`` worker sessions in threads, each: ask for k tasks, answer them all at once."""
    keys = wire.Keys(run)

    def loop(i: int) -> None:
        worker_id = f"noop-{mp.current_process().pid}-{i}"
        with open_session(ZenohConfig(mode="client", connect=(endpoint,))) as s:
            token = s.liveliness().declare_token(keys.worker(worker_id))
            pub = s.declare_publisher(keys.results, express=True)
            req = wire.encode(wire.TaskRequest(run, worker_id, k, held=0))
            while not stop.is_set():
                for reply in get_every_reply(s, keys.tasks, payload=req, timeout=10.0):
                    if reply.ok is None:
                        continue
                    batch = wire.decode(reply.ok.payload.to_bytes(), "task_batch", run)
                    if batch.finished:
                        stop.set()
                    if batch.tasks:
                        results = tuple(wire.Result(*t.key, episode_return=0.0, steps=1,
                                                    token=t.token) for t in batch.tasks)
                        pub.put(wire.encode(wire.ResultBatch(
                            run, worker_id, results, coordinator_id=batch.coordinator_id)))
            token.undeclare()

    threads = [threading.Thread(target=loop, args=(i,), daemon=True) for i in range(sessions)]
    for t in threads:
        t.start()
    stop.wait()
    for t in threads:
        t.join(timeout=15)


def capacity(bundle: Path, work: Path, popsize: int, episodes: int, generations: int,
             procs: int, sessions: int, k: int) -> dict:
    endpoint = loopback_endpoint(free_port())
    run = "capacity"
    summaries: queue.SimpleQueue = queue.SimpleQueue()
    watch = loopback_endpoint(free_port())
    with open_session(ZenohConfig(mode="peer", listen=(watch,))) as s:
        sub = s.declare_subscriber(wire.Keys(run).stream, lambda x: summaries.put(
            wire.decode(x.payload.to_bytes(), "generation_summary")))
        coord = subprocess.Popen(
            [*CLI, "coordinator", "--bundle", str(bundle), "--run", run, "--runs-dir",
             str(work / "runs"), "--listen", endpoint, "--connect", watch, "--popsize",
             str(popsize), "--episodes", str(episodes), "--generations", str(generations),
             "--log-level", "WARNING"])
        ctx = mp.get_context("spawn")
        stop = ctx.Event()
        responders = [ctx.Process(target=_responder, args=(endpoint, run, sessions, k, stop))
                      for _ in range(procs)]
        for p in responders:
            p.start()
        got = [summaries.get(timeout=300) for _ in range(generations)]
        rc = coord.wait(timeout=120)
        stop.set()
        for p in responders:
            p.join(timeout=20)
            if p.is_alive():
                p.terminate()
        sub.undeclare()
    if rc != 0:
        raise SystemExit(f"coordinator exited with {rc}")
    timed = got[1:]
    tasks = sum(g.evaluations for g in timed)
    return {
        "in_generation": tasks / sum(g.seconds for g in timed),
        "end_to_end": tasks / (got[-1].time - got[0].time),
        "tasks_per_generation": popsize * episodes,
        "overhead_s": float(np.mean([g.overhead_s for g in timed])),
        "gen_s": float(np.mean([g.seconds for g in timed])),
        "duplicates": got[-1].duplicates,
        "sessions": procs * sessions,
    }


# -- overhead at popsize 64 ------------------------------------------------------------------------
def component_overhead(n_params: int, popsize: int, episodes: int, work: Path, reps: int = 5):
    """Seconds per generation of ask+tell, checkpoint, and dispatch (+ wire encode/decode)."""
    from dualm.common.config import EvolutionConfig
    from dualm.coordinator.checkpoint import Checkpoint, save_checkpoint
    from dualm.coordinator.dispatch import Dispatcher
    from dualm.coordinator.evolution import Evolution

    evo = Evolution(n_params, EvolutionConfig(popsize=popsize, episodes=episodes, cma="sep"))
    rng = np.random.default_rng(0)
    t_cma = t_ckpt = t_disp = 0.0
    pop = evo.ask()
    for g in range(reps):
        t = time.perf_counter()
        d = Dispatcher()
        keys = [(g, c, e) for c in range(popsize) for e in range(episodes)]
        d.start_generation(g, keys)
        for i in range(0, len(keys), 10):  # workers ask for ~10 tasks at a time
            w = f"w{i % 2}"
            got = d.request(w, 10, now=0.0)
            batch = wire.TaskBatch("bench", g, n_params, tuple(
                wire.Task(*key, 1, pop[key[1]], token=d.token_of(key, w)) for key in got),
                coordinator_id="c1")
            tasks = wire.decode(wire.encode(batch), "task_batch", "bench").tasks
            res = wire.ResultBatch("bench", w, tuple(wire.Result(*t.key, 1.0, 100, token=t.token)
                                                     for t in tasks), coordinator_id="c1")
            for r in wire.decode(wire.encode(res), "result_batch", "bench").results:
                d.complete(w, r.key, r.token)
        t_disp += time.perf_counter() - t
        # The episodes run on the workers (seconds in a real run); the next generation's
        # normals are drawn meanwhile, so the boundary below is what the workers wait for.
        time.sleep(0.1)
        t = time.perf_counter()
        evo.tell(rng.normal(size=(popsize, episodes)))
        t_cma += time.perf_counter() - t
        t = time.perf_counter()
        ck = Checkpoint(run="bench", identity={}, generation=g + 1,
                        evolution_state=evo.state_bytes(), numpy_rng_state=np.random.get_state(),
                        best_return=evo.best_return, best_params=evo.best_params,
                        best_generation=evo.best_generation, elapsed_s=0.0, evaluations=0)
        save_checkpoint(work / "ckpt-bench", ck)
        t_ckpt += time.perf_counter() - t
        t = time.perf_counter()
        pop = evo.ask()
        t_cma += time.perf_counter() - t
    return t_cma / reps, t_ckpt / reps, t_disp / reps


class ThreadCPU:
    """CPU seconds this process spent in each of its threads between two snapshots, grouped by
    role: the coordinator's loop (the main thread), its Zenoh callbacks (pyo3 threads: decode,
    enqueue), the CMA normals thread, the run-directory writer, and everything else -- Zenoh's
    own runtime (Rust threads with no Python identity: the process total minus the rest).

    Python threads are read from their own CPU clocks (``pthread_getcpuclockid``, nanoseconds);
    the snapshots are taken by a polling thread, whose own CPU is left out of every group."""

    GROUPS = ("loop", "zenoh callbacks", "cma normals", "writer", "zenoh runtime")

    def __init__(self) -> None:
        self.marks: list[tuple[float, float, dict[int, tuple[str, float]]]] = []

    def snapshot(self) -> None:
        threads = {}
        for t in threading.enumerate():
            if t.ident is None or t is threading.current_thread():
                continue
            with contextlib.suppress(OSError, ProcessLookupError):  # it ended meanwhile
                threads[t.ident] = (self._group(t), time.clock_gettime(
                    time.pthread_getcpuclockid(t.ident)))
        own = time.thread_time()
        self.marks.append((time.perf_counter(), time.process_time() - own, threads))

    @staticmethod
    def _group(t: threading.Thread) -> str:
        if t is threading.main_thread():
            return "loop"
        if "pyo3" in t.name:
            return "zenoh callbacks"
        if t.name.startswith("cma-normals"):
            return "cma normals"
        return "writer" if t.name.startswith("run-writer") else "other python"

    def split(self) -> tuple[float, float, dict[str, float]]:
        """(wall seconds, process CPU seconds, CPU seconds per group) between the first and the
        last snapshot."""
        (w0, p0, a), (w1, p1, b) = self.marks[0], self.marks[-1]
        groups = dict.fromkeys(self.GROUPS, 0.0)
        for ident, (group, cpu) in b.items():
            groups[group] = groups.get(group, 0.0) + cpu - a.get(ident, (group, 0.0))[1]
        python = sum(v for k, v in groups.items() if k != "zenoh runtime")
        groups["zenoh runtime"] = (p1 - p0) - python  # threads with no Python identity
        return w1 - w0, p1 - p0, groups


def _sample_cpu(holder: dict, cpu: ThreadCPU, first: int, stop: threading.Event) -> None:
    """Snapshot the process's CPU once ``first`` generations have closed, then after every later
    one (the last snapshot ends the window)."""
    seen = -1
    while not stop.wait(0.002):
        c = holder.get("c")
        n = len(c.summaries) if c is not None else 0
        if n >= first and n != seen:
            seen = n
            cpu.snapshot()


def real_generation(bundle: Path, work: Path, popsize: int, episodes: int, generations: int,
                    max_steps: int, workers: int, worker_args: tuple[str, ...] = (),
                    cpu: ThreadCPU | None = None, cpu_from: int = 2) -> list:
    from dualm.common.config import EvolutionConfig
    from dualm.coordinator.service import CoordinatorConfig
    from dualm.coordinator.service import main as coordinator_main

    endpoint = loopback_endpoint(free_port())
    procs = [subprocess.Popen([*CLI, "worker", "--connect", endpoint, "--once", "--cache-dir",
                               str(work / "cache"), "--log-level", "WARNING", *worker_args])
             for _ in range(workers)]
    holder: dict = {}
    stop = threading.Event()
    if cpu is not None:
        threading.Thread(target=_sample_cpu, args=(holder, cpu, cpu_from, stop), daemon=True,
                         name="cpu-sampler").start()
    try:
        cfg = CoordinatorConfig(
            bundle=str(bundle), run="overhead", runs_dir=str(work / "runs"),
            evolution=EvolutionConfig(popsize=popsize, episodes=episodes,
                                      generations=generations, cma="sep"),
            max_episode_steps=max_steps, zenoh=ZenohConfig(mode="peer", listen=(endpoint,)))
        coordinator_main(cfg, on_ready=lambda c: holder.setdefault("c", c))
    finally:
        stop.set()
        for p in procs:
            if p.poll() is None:
                p.terminate()
            p.wait(timeout=20)
    c = holder["c"]
    print(f"  real run: {c.replies / max(1, len(c.summaries)):.1f} task replies per generation",
          flush=True)
    return c.summaries


def _slot_flags(slots: str, bundle: Path) -> tuple[str, ...]:
    """``--slots N`` for the real run's workers: ``measured`` picks what `dualm up` would (the
    fastest slot count on this machine, ``worker/calibrate.py``), ``default`` adds nothing."""
    if slots == "default":
        return ()
    if slots == "measured":
        from dualm.worker.calibrate import fastest_slots

        best, rates = fastest_slots(str(bundle))
        print(f"  real run: {best} slots per worker, as `dualm up` picks here (env-steps/s by slot "
              f"count: {', '.join(f'{k}: {v:,.0f}' for k, v in rates.items())})", flush=True)
        return ("--slots", str(best))
    return ("--slots", str(int(slots)))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--bundle", default=None, help="model bundle (default: untrained fast)")
    ap.add_argument("--popsize", type=int, default=128, help="capacity run popsize")
    ap.add_argument("--episodes", type=int, default=32, help="capacity run episodes/candidate")
    ap.add_argument("--generations", type=int, default=6)
    ap.add_argument("--responder-procs", type=int, default=2)
    ap.add_argument("--sessions", type=int, default=4, help="no-op sessions per responder process")
    ap.add_argument("--k", type=int, default=512, help="tasks asked for per query")
    ap.add_argument("--overhead-generations", type=int, default=10,
                    help="generations of the real run; the first two (workers starting, first "
                         "calls into every code path) are not counted")
    ap.add_argument("--overhead-max-steps", type=int, default=200)
    ap.add_argument("--skip-real", action="store_true", help="skip the run with real workers")
    ap.add_argument("--slots", default="measured", metavar="N|measured|default",
                    help="slots of the real run's workers: the count `dualm up` would pick here "
                         "(measured, the default), the worker's own default (8), or N")
    ap.add_argument("--worker-args", default="", metavar="ARGS",
                    help='extra flags of the real run\'s workers, e.g. "--prefetch 8"')
    ap.add_argument("--no-prefetch-normals", action="store_true",
                    help="draw CMA's normals at ask time, while the workers wait (the coordinator "
                         "before PrefetchedNormals, for an A/B in one quiet window)")
    args = ap.parse_args(argv)
    if args.no_prefetch_normals:
        from dualm.coordinator.evolution import PrefetchedNormals

        PrefetchedNormals.prefetch = lambda self: None  # type: ignore[method-assign]
        print("CMA normals drawn at ask time (--no-prefetch-normals)")
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        bundle = Path(args.bundle) if args.bundle else work / "untrained-fast.pt"
        if not args.bundle:
            from dualm.common.bundle import build_untrained_bundle
            from dualm.common.config import load_preset

            build_untrained_bundle(load_preset("fast"), seed=0).save(bundle)
        from dualm.common.bundle import load_bundle
        from dualm.common.policy import policy_param_count

        b = load_bundle(bundle)
        n_params = policy_param_count(b.preset.policy, b)
        cap = capacity(bundle, work, args.popsize, args.episodes, args.generations,
                       args.responder_procs, args.sessions, args.k)
        print(f"capacity: {cap['sessions']} no-op sessions, {cap['tasks_per_generation']} tasks "
              f"per generation ({args.popsize} candidates x {args.episodes} episodes, "
              f"{n_params} float32 parameters each), {args.k} tasks per query")
        print(f"  dispatched+collected inside generations: {cap['in_generation']:,.0f} tasks/s "
              f"(target >= 10,000)")
        print(f"  end to end incl. tell/ask/checkpoint:   {cap['end_to_end']:,.0f} tasks/s")
        print(f"  generation {cap['gen_s'] * 1000:.1f} ms, coordinator overhead "
              f"{cap['overhead_s'] * 1000:.1f} ms; duplicates {cap['duplicates']}")
        t_cma, t_ckpt, t_disp = component_overhead(n_params, 64, 2, work)
        total = t_cma + t_ckpt + t_disp
        print(f"overhead at popsize 64 x 2 episodes, {n_params} parameters (sep-CMA): ask+tell "
              f"{t_cma * 1000:.1f} ms, checkpoint {t_ckpt * 1000:.1f} ms, dispatch+wire "
              f"{t_disp * 1000:.1f} ms = {total * 1000:.1f} ms per generation")
        if not args.skip_real:
            worker_args = (*_slot_flags(args.slots, bundle), *args.worker_args.split())
            cpu = ThreadCPU()
            sums = real_generation(bundle, work, 64, 2, max(args.overhead_generations, 4),
                                   args.overhead_max_steps, workers=2,
                                   worker_args=worker_args, cpu=cpu)[2:]
            gen_s = float(np.mean([s.seconds for s in sums]))
            # a generation's cycle: from the previous summary to its own (its ask included)
            cycles = np.diff([s.time for s in sums])
            shares = 100 * np.array([s.overhead_s for s in sums[1:]]) / cycles
            ovh = float(np.mean([s.overhead_s for s in sums[1:]]))
            print(f"  real generation (2 workers {' '.join(worker_args) or '(default flags)'}, <= "
                  f"{args.overhead_max_steps} steps): "
                  f"{gen_s:.2f} s; components / generation = {100 * total / gen_s:.2f}%")
            print(f"  coordinator's own accounting over {len(cycles)} generations: "
                  f"{ovh * 1000:.1f} ms per generation = {100 * ovh / float(np.mean(cycles)):.2f}% "
                  f"of the generation cycle (per generation: median {np.median(shares):.2f}%, "
                  f"range {shares.min():.2f}-{shares.max():.2f}%; target <= 1%)")
            if len(cpu.marks) >= 2:
                wall, total, groups = cpu.split()
                n = len(cpu.marks) - 1
                parts = ", ".join(f"{k} {1000 * v / n:.1f}" for k, v in groups.items() if v > 0)
                print(f"  the coordinator process's CPU over {n} generations: "
                      f"{1000 * total / n:.1f} ms per generation = {100 * total / wall:.2f}% of a "
                      f"core ({parts} ms)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
