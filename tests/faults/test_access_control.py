"""The deploy/ TLS + user/password + access-control configs, as shipped, on loopback.

The test makes its own CA and router certificate with ``deploy/make-certs.sh``, fills the
templates' placeholders (host, port, paths, passwords) and checks that
* a run works through the router: coordinator, worker and monitor each with their role's user;
* a client without credentials never gets a session and says so within seconds;
* the worker identity cannot serve tasks (a queryable it declares never sees a query) nor
  publish the generation stream (a monitor never receives what it puts there).
"""

from __future__ import annotations

import re
import shutil
import subprocess
import time
from pathlib import Path

import pytest
from test_service import CLI, EVO, MAX_STEPS, Procs, history, procs  # noqa: F401

from dualm.common.zenoh_config import ZenohConfig, free_port, open_session

DEPLOY = Path(__file__).resolve().parents[2] / "deploy"
USERS = {"coordinator": "pw-c", "worker": "pw-w", "monitor": "pw-m"}


@pytest.fixture
def tls(tmp_path):
    if shutil.which("openssl") is None:
        pytest.skip("openssl is not installed")
    certs = tmp_path / "certs"
    made = subprocess.run(["bash", str(DEPLOY / "make-certs.sh"), str(certs)], capture_output=True,
                          text=True, timeout=60)
    assert made.returncode == 0, made.stderr
    creds = tmp_path / "credentials"
    creds.write_text("".join(f"{u}:{p}\n" for u, p in USERS.items()))
    port = free_port()

    def fill(template: str, out: str, **subs: str) -> Path:
        text = (DEPLOY / template).read_text()
        text = text.replace("ROUTER_HOST", "127.0.0.1").replace(":7447", f":{port}")
        text = text.replace("/etc/dualm/tls", str(certs)).replace("/etc/dualm/credentials", str(creds))
        for key, value in subs.items():
            text = re.sub(rf'{key}: "[^"]*"', f'{key}: "{value}"', text)
        path = tmp_path / out
        path.write_text(text)
        return path

    paths = {"router": fill("tls-router.json5", "router.json5", password="pw-router")}
    for user, password in USERS.items():
        paths[user] = fill("tls-client.json5", f"{user}.json5", user=user, password=password)
    paths["anonymous"] = fill("tls-client.json5", "anonymous.json5")
    # No credentials at all: the whole auth block goes.
    paths["anonymous"].write_text(re.sub(r"auth: \{.*?\n    \},\n", "",
                                         paths["anonymous"].read_text(), flags=re.S))
    return paths


def test_roles_through_the_tls_router(tiny_bundle_path, tmp_path, tls, procs):  # noqa: F811
    router = procs.spawn(["router", "--zenoh-config", str(tls["router"])], "router")
    run = ["--run", "acl", "--runs-dir", str(tmp_path), "--popsize", str(EVO.popsize),
           "--episodes", "1", "--generations", "2", "--max-episode-steps", str(MAX_STEPS)]
    procs.spawn(["worker", "--zenoh-config", str(tls["worker"]), "--slots", "4", "--cache-dir",
                 str(tmp_path / "cache"), "--once"], "worker")
    coordinator = procs.spawn(["coordinator", "--bundle", str(tiny_bundle_path), *run,
                               "--zenoh-config", str(tls["coordinator"])], "coordinator")
    assert coordinator.wait(120) == 0, coordinator.log_path.read_text()[-2000:]
    assert [r["generation"] for r in history(tmp_path / "acl")] == [0, 1]

    # No credentials: no session, and the client says what it waits for.
    anon = subprocess.Popen([*CLI, "worker", "--zenoh-config", str(tls["anonymous"])],
                            stderr=subprocess.PIPE, text=True)
    procs.started.append(anon)
    t0 = time.monotonic()
    line = anon.stderr.readline()
    # Promptly, not never: the 2 s connect wait plus the CLI's start-up (torch's import), which
    # took 10.6 s once on two cores shared with an evolution run.
    assert "no Zenoh connection to tls/127.0.0.1" in line and time.monotonic() - t0 < 30

    # The worker identity cannot serve tasks nor publish the stream.
    def session(user: str):
        return open_session(ZenohConfig(mode="client", config_file=str(tls[user])))

    with session("worker") as w, session("coordinator") as c, session("monitor") as m:
        rogue = w.declare_queryable("dualm/acl2/tasks", lambda q: q.reply("dualm/acl2/tasks", b"x"))
        heard: list[bytes] = []
        sub = m.declare_subscriber("dualm/acl2/stream", lambda s: heard.append(s.payload.to_bytes()))
        time.sleep(1.0)
        assert [r for r in c.get("dualm/acl2/tasks", timeout=2.0) if r.ok is not None] == []
        w.put("dualm/acl2/stream", b"forged summary")
        c.put("dualm/acl2/stream", b"real summary")
        time.sleep(1.0)
        assert heard == [b"real summary"]
        rogue.undeclare()
        sub.undeclare()
    router.terminate()
