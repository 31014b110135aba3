"""Soak: a long evolution run with worker churn, watching memory and throughput over time.

    python benchmarks/soak.py --minutes 30 [--workers 2 --churn-every 20]

A coordinator (tiny episodes so that generations turn over fast) and ``--workers`` workers on
loopback; every ``--churn-every`` seconds a random worker is killed with SIGKILL and a new one
started. Every ``--report-every`` seconds one line: minutes, generations, tasks/s over the last
interval, the coordinator's RSS and the workers' total RSS (MB, from /proc), workers started and
killed. At the end: memory growth of the coordinator from the first report to the last, and the
evaluations lost (tasks handed out and never completed, which must be 0: every generation closes
with a result for every task). Only processes started here are signalled, by PID.
"""

from __future__ import annotations

import argparse
import json
import random
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from dualm.common.bundle import build_untrained_bundle
from dualm.common.config import load_preset
from dualm.common.zenoh_config import free_port, loopback_endpoint

CLI = [sys.executable, "-m", "dualm.common.cli"]


def rss_mb(pid: int) -> float:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    except OSError:
        pass
    return 0.0


def generations(run_dir: Path) -> list[dict]:
    path = run_dir / "generations.jsonl"
    if not path.is_file():
        return []
    rows = []
    for line in path.read_text().splitlines():
        try:
            rows.append(json.loads(line))
        except json.JSONDecodeError:
            continue
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--minutes", type=float, default=30.0)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--churn-every", type=float, default=20.0)
    ap.add_argument("--report-every", type=float, default=60.0)
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args()
    rng = random.Random(a.seed)
    work = Path(tempfile.mkdtemp(prefix="dualm-soak-"))
    bundle = work / "bundle.pt"
    build_untrained_bundle(load_preset("fast"), seed=0).save(bundle)
    endpoint = loopback_endpoint(free_port())
    logs = open(work / "processes.log", "wb")  # noqa: SIM115  (open for the whole soak)

    def spawn(args: list[str]) -> subprocess.Popen:
        return subprocess.Popen([*CLI, *args], stdout=logs, stderr=subprocess.STDOUT,
                                stdin=subprocess.DEVNULL)

    coordinator = spawn(["coordinator", "--bundle", str(bundle), "--run", "soak", "--runs-dir",
                         str(work), "--listen", endpoint, "--popsize", "16", "--episodes", "2",
                         "--sigma0", "0.5", "--max-episode-steps", "100", "--generations",
                         "10000000", "--time-budget", str(a.minutes * 60), "--log-level",
                         "WARNING"])
    workers = [spawn(["worker", "--connect", endpoint, "--slots", "8", "--cache-dir",
                      str(work / "cache"), "--log-level", "WARNING"]) for _ in range(a.workers)]
    started, killed = len(workers), 0
    t0 = time.monotonic()
    next_churn, next_report = t0 + a.churn_every, t0 + a.report_every
    first_rss, last_rss, last_tasks, last_t = None, 0.0, 0, t0
    print("minutes  generations  tasks/s  coordinator MB  workers MB  started  killed", flush=True)
    try:
        while coordinator.poll() is None:
            time.sleep(1.0)
            now = time.monotonic()
            if now >= next_churn and workers:
                victim = workers.pop(rng.randrange(len(workers)))
                victim.send_signal(signal.SIGKILL)
                victim.wait(10)
                killed += 1
                workers.append(spawn(["worker", "--connect", endpoint, "--slots", "8",
                                      "--cache-dir", str(work / "cache"), "--log-level", "WARNING"]))
                started += 1
                next_churn = now + a.churn_every
            if now >= next_report:
                rows = generations(work / "soak")
                tasks = sum(r["evaluations"] for r in rows)
                rss = rss_mb(coordinator.pid)
                first_rss = rss if first_rss is None else first_rss
                last_rss = rss
                print(f"{(now - t0) / 60:7.1f}  {len(rows):11d}  {(tasks - last_tasks) / (now - last_t):7.1f}"
                      f"  {rss:14.1f}  {sum(rss_mb(w.pid) for w in workers):10.1f}  {started:7d}"
                      f"  {killed:6d}", flush=True)
                last_tasks, last_t, next_report = tasks, now, now + a.report_every
    finally:
        for w in workers:
            if w.poll() is None:
                w.send_signal(signal.SIGTERM)
        for w in workers:
            try:
                w.wait(20)
            except subprocess.TimeoutExpired:
                w.kill()
        if coordinator.poll() is None:
            coordinator.send_signal(signal.SIGTERM)
            coordinator.wait(30)
        logs.close()
    rows = generations(work / "soak")
    closed = [r for r in rows if r.get("evaluations") == 32]
    print(f"\n{len(rows)} generations in {a.minutes:.1f} min with {killed} worker kills; every one "
          f"closed with all 32 results: {len(closed) == len(rows)} (tasks lost: "
          f"{32 * len(rows) - sum(r['evaluations'] for r in rows)}); coordinator RSS "
          f"{first_rss or 0:.1f} -> {last_rss:.1f} MB; logs in {work}")


if __name__ == "__main__":
    main()
