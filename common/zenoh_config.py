"""The one place that builds Zenoh session configs for every process of the service.

Rules it enforces, whatever a JSON5 file says:

* multicast scouting is OFF (``scouting/multicast/enabled: false``) and so is gossip: a session
  only ever talks to the endpoints it was given;
* ``listen`` and ``connect`` endpoints are always explicit. Zenoh's own defaults listen on every
  interface (``tcp/[::]:7447`` for routers, ``tcp/[::]:0`` for peers), so an unset ``listen``
  is written as an empty list, never left to the default;
* the default endpoint is loopback, ``tcp/127.0.0.1:7447``.

A JSON5 file (``deploy/*.json5``, or ``--zenoh-config``) may add everything else (TLS, user and
password authentication, buffer sizes); command-line endpoints then replace the file's.
"""

from __future__ import annotations

import argparse
import json
import socket
import sys
import threading
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import zenoh

from dualm.common.errors import InvalidInput

DEFAULT_PORT = 7447
DEFAULT_ENDPOINT = f"tcp/127.0.0.1:{DEFAULT_PORT}"
MODES = ("peer", "client", "router")


@dataclass(frozen=True)
class ZenohConfig:
    """How one process joins the Zenoh network."""

    mode: str = "client"
    """``client`` (workers, monitor, a coordinator behind a router), ``peer`` (a coordinator that
    listens for workers itself) or ``router``."""
    listen: tuple[str, ...] = ()
    """Endpoints this session accepts connections on, e.g. ``tcp/127.0.0.1:7447``."""
    connect: tuple[str, ...] = ()
    """Endpoints this session connects to (a router, or a listening coordinator)."""
    config_file: str | None = None
    """Optional Zenoh JSON5 file loaded first (TLS, authentication, tuning); the fields above and
    the scouting rule override it."""

    def __post_init__(self) -> None:
        if self.mode not in MODES:
            raise InvalidInput(f"zenoh mode must be one of {', '.join(MODES)}, got {self.mode!r}")
        for endpoint in (*self.listen, *self.connect):
            check_endpoint(endpoint)
        if self.config_file is None:  # a file may supply the endpoints instead
            if self.mode == "client" and not self.connect:
                raise InvalidInput("a zenoh client needs at least one --connect endpoint")
            if self.mode == "router" and not self.listen:
                raise InvalidInput("a zenoh router needs at least one --listen endpoint")


def check_endpoint(endpoint: str) -> str:
    """Raise ValueError naming the endpoint unless it looks like ``proto/address[:port]``."""
    if not isinstance(endpoint, str) or "/" not in endpoint or endpoint.startswith("/"):
        raise InvalidInput(f"bad zenoh endpoint {endpoint!r}; expected e.g. {DEFAULT_ENDPOINT}")
    proto, address = endpoint.split("/", 1)
    if proto not in ("tcp", "tls", "udp", "quic", "unixsock-stream", "ws"):
        raise InvalidInput(f"bad zenoh endpoint {endpoint!r}: unknown protocol {proto!r}")
    if proto in ("tcp", "tls", "udp", "quic"):
        host, _, port = address.split("#", 1)[0].rpartition(":")
        if not host or not port.isdigit() or not 0 < int(port) < 65536:
            raise InvalidInput(f"bad zenoh endpoint {endpoint!r}: expected {proto}/HOST:PORT with "
                               f"a port in 1-65535, e.g. {DEFAULT_ENDPOINT}")
    return endpoint


def for_endpoints(listen: list[str] | tuple[str, ...] | None = None,
                  connect: list[str] | tuple[str, ...] | None = None,
                  config_file: str | None = None, *, server: bool = False) -> ZenohConfig:
    """The command-line rule shared by the entry points.

    ``server`` sessions (the coordinator) listen on the default loopback endpoint unless told to
    connect somewhere (then they are clients of that router); everything else connects to the
    default loopback endpoint unless told otherwise.
    """
    listen = tuple(listen or ())
    connect = tuple(connect or ())
    if config_file is not None and not listen and not connect:
        # The file decides the endpoints; a server that connects somewhere is that router's client.
        mode = json.loads(_load_file(config_file).get_json("mode")) or ("peer" if server else "client")
        return ZenohConfig(mode=mode, config_file=config_file)
    if server:
        if not listen and not connect:
            listen = (DEFAULT_ENDPOINT,)
        mode = "peer" if listen else "client"
    else:
        if not connect and not listen:
            connect = (DEFAULT_ENDPOINT,)
        mode = "client" if connect and not listen else "peer"
    return ZenohConfig(mode=mode, listen=listen, connect=connect, config_file=config_file)


def build(cfg: ZenohConfig) -> zenoh.Config:
    """A :class:`zenoh.Config` for ``cfg`` with multicast scouting and gossip forced off."""
    conf = _load_file(cfg.config_file) if cfg.config_file else zenoh.Config()
    conf.insert_json5("mode", json.dumps(cfg.mode))
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("scouting/gossip/enabled", "false")
    # A file may name endpoints; the command line (when given) replaces them. An endpoint list
    # missing everywhere becomes [] rather than Zenoh's listen-on-every-interface default.
    file_listen = _file_list(conf, "listen/endpoints") if cfg.config_file else []
    file_connect = _file_list(conf, "connect/endpoints") if cfg.config_file else []
    conf.insert_json5("listen/endpoints", json.dumps(list(cfg.listen) or file_listen))
    conf.insert_json5("connect/endpoints", json.dumps(list(cfg.connect) or file_connect))
    if cfg.mode == "client":
        # A client waits for its endpoint instead of failing at start (a worker may start before
        # the coordinator it connects to) and reconnects after the endpoint restarts.
        if json.loads(conf.get_json("connect/timeout_ms")) is None:
            conf.insert_json5("connect/timeout_ms", "-1")
        if json.loads(conf.get_json("connect/retry")) is None:
            conf.insert_json5("connect/retry", json.dumps(_RETRY))
    return conf


_RETRY = {"period_init_ms": 100, "period_max_ms": 1000, "period_increase_factor": 2}


def _load_file(config_file: str) -> zenoh.Config:
    path = Path(config_file)
    if not path.is_file():
        raise InvalidInput(f"zenoh config file not found: {path}")
    try:
        return zenoh.Config.from_file(str(path))
    except Exception as exc:  # zenoh raises ZError with the parser's message
        msg = str(exc).strip().splitlines()
        raise InvalidInput(f"zenoh config file {path} is invalid: {msg[0] if msg else exc}") from None


def _file_list(conf: zenoh.Config, key: str) -> list[str]:
    value = json.loads(conf.get_json(key))
    # Zenoh's defaults are per-mode maps ({"router": [...], "peer": [...]}); only a plain list
    # written by the file counts.
    return list(value) if isinstance(value, list) else []


WAIT_NOTICE_S = (2.0, 15.0)
"""A client still connecting says so after the first delay, then every second one."""


def open_session(cfg: ZenohConfig) -> zenoh.Session:
    """Open a session; a failure (port taken, bad endpoint) becomes a one-line InvalidInput.

    A client waits for its endpoint (a coordinator or router not up yet is normal), but not
    silently: while it waits it says on stderr what it waits for (a wrong port, a refused TLS
    handshake or wrong credentials look the same from here: nothing to connect to).
    """
    conf = build(cfg)
    # Name the endpoints in force (a config file's when the command line gave none).
    where = ", ".join(_file_list(conf, "listen/endpoints") or _file_list(conf, "connect/endpoints"))
    done = threading.Event()
    if cfg.mode == "client":
        threading.Thread(target=_say_while_waiting, args=(where, done), daemon=True).start()
    try:
        return zenoh.open(conf)
    except zenoh.ZError as exc:
        raise InvalidInput(f"cannot open zenoh session ({cfg.mode} on {where}): {exc}") from None
    finally:
        done.set()


def get_every_reply(session: zenoh.Session, selector: str, handler: Any = None, **kw: Any):
    """``session.get`` that delivers every reply as it arrives (no consolidation).

    Zenoh's default keeps only the latest reply per key and holds replies until the query ends,
    so a second replier on a key (a rogue, a stale instance of a run) answering after the one
    that counts would displace it: the caller's checks (coordinator instance, bundle hash) can
    only pick the right reply if they see them all.
    """
    return session.get(selector, handler, consolidation=zenoh.ConsolidationMode.NONE, **kw)


def _say_while_waiting(where: str, done: threading.Event) -> None:
    first, every = WAIT_NOTICE_S
    waited = first
    while not done.wait(first if waited == first else every):
        print(f"dualm: no Zenoh connection to {where} after {waited:.0f} s: waiting for it to come "
              "up (check the endpoint, and the TLS/credential settings if any; Ctrl-C to stop)",
              file=sys.stderr, flush=True)
        waited += every


def free_port(host: str = "127.0.0.1") -> int:
    """A TCP port on loopback that nothing listens on right now (for tests and ``dualm up``)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        return int(s.getsockname()[1])


def loopback_endpoint(port: int) -> str:
    return f"tcp/127.0.0.1:{port}"


def add_zenoh_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--listen", action="append", metavar="ENDPOINT",
                        help="zenoh endpoint to listen on (repeatable), e.g. tcp/127.0.0.1:7447")
    parser.add_argument("--connect", action="append", metavar="ENDPOINT",
                        help="zenoh endpoint to connect to (repeatable): a router or a coordinator")
    parser.add_argument("--zenoh-config", metavar="FILE",
                        help="zenoh JSON5 config (deploy/*.json5); --listen/--connect override it")
