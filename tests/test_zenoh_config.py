"""The one Zenoh config builder, and the deploy/ configs."""

from __future__ import annotations

import json
import queue
from pathlib import Path

import pytest
import zenoh

from dualm.common import zenoh_config as zc

DEPLOY = Path(__file__).resolve().parent.parent / "deploy"


def get(conf: zenoh.Config, key: str):
    return json.loads(conf.get_json(key))


def test_builder_forces_scouting_off_and_explicit_endpoints():
    conf = zc.build(zc.ZenohConfig(mode="client", connect=("tcp/127.0.0.1:7447",)))
    assert get(conf, "scouting/multicast/enabled") is False
    assert get(conf, "scouting/gossip/enabled") is False
    assert get(conf, "listen/endpoints") == []  # not Zenoh's listen-on-every-interface default
    assert get(conf, "connect/endpoints") == ["tcp/127.0.0.1:7447"]
    assert get(conf, "mode") == "client"


def test_command_line_rule_defaults_to_loopback():
    server = zc.for_endpoints(server=True)
    assert server.mode == "peer" and server.listen == (zc.DEFAULT_ENDPOINT,)
    client = zc.for_endpoints()
    assert client.mode == "client" and client.connect == (zc.DEFAULT_ENDPOINT,)
    behind_router = zc.for_endpoints(connect=["tcp/127.0.0.1:9000"], server=True)
    assert behind_router.mode == "client" and behind_router.listen == ()


def test_bad_endpoints_and_modes_are_one_line_errors():
    for bad in ("127.0.0.1:7447", "bogus/127.0.0.1:1", ""):
        with pytest.raises(ValueError, match="endpoint"):
            zc.ZenohConfig(mode="client", connect=(bad,))
    with pytest.raises(ValueError, match="mode"):
        zc.ZenohConfig(mode="mesh")
    with pytest.raises(ValueError, match="--connect"):
        zc.ZenohConfig(mode="client")
    with pytest.raises(ValueError, match="not found"):
        zc.build(zc.ZenohConfig(mode="peer", config_file="/nonexistent.json5"))


@pytest.mark.parametrize("name", ["local-coordinator", "local-client", "router", "client",
                                  "tls-router", "tls-client"])
def test_deploy_configs_load_and_keep_scouting_off(name):
    path = DEPLOY / f"{name}.json5"
    raw = zenoh.Config.from_file(str(path))  # Zenoh's own parser rejects unknown keys
    # As a stock zenohd reads the file, without our builder: the file itself turns scouting off.
    assert get(raw, "scouting/multicast/enabled") is False, f"{name}: multicast scouting is on"
    assert get(raw, "scouting/gossip/enabled") is False, f"{name}: gossip is on"
    conf = zc.build(zc.for_endpoints(config_file=str(path)))
    assert get(conf, "scouting/multicast/enabled") is False
    assert get(conf, "scouting/gossip/enabled") is False


def test_two_sessions_talk_over_loopback_with_the_builder():
    port = zc.free_port()
    ep = zc.loopback_endpoint(port)
    with zc.open_session(zc.ZenohConfig(mode="peer", listen=(ep,))) as server, \
         zc.open_session(zc.ZenohConfig(mode="client", connect=(ep,))) as client:
        got: queue.SimpleQueue = queue.SimpleQueue()
        seen = client.liveliness().declare_subscriber("dualm/*/coordinator",
                                                      lambda s: got.put(str(s.key_expr)),
                                                      history=True)
        token = server.liveliness().declare_token("dualm/t/coordinator")
        assert got.get(timeout=5) == "dualm/t/coordinator"
        token.undeclare()
        seen.undeclare()


@pytest.mark.parametrize("endpoint", ["tcp/127.0.0.1:notaport", "tcp/127.0.0.1:0",
                                      "tcp/127.0.0.1:70000", "tcp/127.0.0.1", "tls/:7447"])
def test_endpoints_without_a_valid_port_are_refused_at_once(endpoint):
    from dualm.common.errors import InvalidInput
    from dualm.common.zenoh_config import check_endpoint

    with pytest.raises(InvalidInput, match="bad zenoh endpoint"):
        check_endpoint(endpoint)
    assert check_endpoint("tcp/[::1]:7447") == "tcp/[::1]:7447"


def test_a_client_waiting_for_its_endpoint_says_so():
    import subprocess
    import sys

    from dualm.common.zenoh_config import free_port

    port = free_port()  # nothing listens there
    p = subprocess.Popen([sys.executable, "-m", "dualm.common.cli", "worker", "--connect",
                          f"tcp/127.0.0.1:{port}"], stderr=subprocess.PIPE, text=True)
    try:
        line = p.stderr.readline()
        assert f"no Zenoh connection to tcp/127.0.0.1:{port} after 2 s" in line
    finally:
        p.kill()
        p.wait(10)
