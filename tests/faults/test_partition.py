"""A network partition, with a network namespace and a veth pair made by the test itself.

A worker in its own namespace reaches the coordinator over the veth link only. Mid-generation the
link is cut (no TCP reset: the worker's packets just vanish), a second worker joins on loopback,
and the cut worker's leases end (by the coordinator's lease timeout or Zenoh's transport lease):
its tasks are handed out again. The link is healed later; whatever the cut worker then sends is
late and dropped. The run ends bit-identical to the in-process reference.
Skipped, with the reason, where network namespaces cannot be made (no root, no iproute2).
"""

from __future__ import annotations

import os
import shutil
import subprocess
import time

import numpy as np
import pytest
from test_service import (
    CLI,
    SLOTS,
    CoordinatorThread,
    Procs,  # noqa: F401
    coord_cfg,
    procs,  # noqa: F401
    reference_means,  # noqa: F401
)

from dualm.common.zenoh_config import ZenohConfig, free_port, loopback_endpoint
from dualm.coordinator.dispatch import DispatchConfig

NS = f"dualm{os.getpid() % 100000}"
HOST_IF, NS_IF = f"vh{os.getpid() % 100000}", f"vn{os.getpid() % 100000}"
HOST_IP, NS_IP = "10.77.0.1", "10.77.0.2"


def _ip(*args: str, ns: bool = False) -> subprocess.CompletedProcess:
    cmd = ["ip", "netns", "exec", NS, "ip", *args] if ns else ["ip", *args]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=20)


@pytest.fixture
def netns():
    if shutil.which("ip") is None:
        pytest.skip("iproute2 (ip) is not installed")
    made = _ip("netns", "add", NS)
    if made.returncode != 0:
        pytest.skip(f"cannot create a network namespace here: {made.stderr.strip()}")
    try:
        steps = [(("link", "add", HOST_IF, "type", "veth", "peer", "name", NS_IF), False),
                 (("link", "set", NS_IF, "netns", NS), False),
                 (("addr", "add", f"{HOST_IP}/24", "dev", HOST_IF), False),
                 (("link", "set", HOST_IF, "up"), False),
                 (("addr", "add", f"{NS_IP}/24", "dev", NS_IF), True),
                 (("link", "set", NS_IF, "up"), True), (("link", "set", "lo", "up"), True)]
        for args, in_ns in steps:
            r = _ip(*args, ns=in_ns)
            if r.returncode != 0:
                pytest.skip(f"cannot set up the veth pair: ip {' '.join(args)}: {r.stderr.strip()}")
        yield
    finally:
        _ip("netns", "del", NS)
        _ip("link", "del", HOST_IF)


def test_a_partitioned_worker_loses_its_leases_and_its_late_results_are_dropped(
        tiny_bundle_path, tmp_path, netns, procs, reference_means):  # noqa: F811
    port = free_port()
    far, near = f"tcp/{HOST_IP}:{port}", loopback_endpoint(free_port())
    cfg = coord_cfg(tiny_bundle_path, "cut", tmp_path, near)
    cfg = type(cfg)(**{**cfg.__dict__, "zenoh": ZenohConfig(mode="peer", listen=(far, near)),
                       # No backup copies: the far worker's tasks must come back through
                       # its leases ending, not through a backup that an idle worker won.
                       "dispatch": DispatchConfig(lease_timeout=4.0, max_copies=1)})
    ct = CoordinatorThread(cfg)
    assert ct.ready.wait(60)
    with open(tmp_path / "far-worker.log", "wb") as log:
        far_worker = subprocess.Popen(
            ["ip", "netns", "exec", NS, *CLI, "worker", "--connect", far, "--slots", str(SLOTS),
             "--cache-dir", str(tmp_path / "cache-far"), "--id", "far"],
            stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL)
    procs.started.append(far_worker)
    assert ct.summaries.get(timeout=90).generation == 0  # the far worker alone did it
    _ip("link", "set", HOST_IF, "down")  # the cut: its leases of generation 1 are out there
    procs.worker(near, tmp_path / "cache", "near")
    time.sleep(12)  # longer than the lease timeout and Zenoh's transport lease
    _ip("link", "set", HOST_IF, "up")
    out = ct.result(timeout=180)
    st = ct.coord.dispatcher.stats
    assert st.expired + st.lost > 0 and st.reissued > 0, st
    assert {"far", "near"} <= set(st.per_worker_completed)
    assert np.array_equal(out.mean, reference_means[-1])
