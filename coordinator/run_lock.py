"""One live coordinator per run: a lock on the run directory, and a check of the network.

* The directory: ``RUN_DIR/.lock`` is held with ``flock`` by the live coordinator for as long as
  it runs. The kernel drops the lock when the process dies however it dies (``kill -9``
  included), so a stale lock never blocks a resume, and two coordinators (two ``--resume`` of one
  run, say) can never both write ``generations.jsonl`` and the checkpoints.
* The network: before it declares anything, a coordinator asks Zenoh's liveliness for
  ``dualm/<run>/coordinator``; if another coordinator of that run name is up (whatever its run
  directory), it refuses to start, at once and in one line, instead of mixing two runs' messages.
"""

from __future__ import annotations

import fcntl
import os
import socket
from pathlib import Path

from dualm.common.errors import InvalidInput

LOCK_NAME = ".lock"


class RunLock:
    """``with RunLock(run_dir):`` -- exclusive use of a run directory by this process."""

    def __init__(self, run_dir: str | Path):
        self.path = Path(run_dir) / LOCK_NAME
        self._fd: int | None = None

    def __enter__(self) -> RunLock:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = os.read(fd, 200).decode(errors="replace").strip() or "another process"
            os.close(fd)
            raise InvalidInput(f"run directory {self.path.parent} is in use by a live coordinator "
                               f"({holder}); stop it first, or choose another --run") from None
        os.ftruncate(fd, 0)
        os.write(fd, f"pid {os.getpid()} on {socket.gethostname()}\n".encode())
        self._fd = fd
        return self

    def __exit__(self, *exc) -> None:
        if self._fd is not None:
            fcntl.flock(self._fd, fcntl.LOCK_UN)
            os.close(self._fd)
            self._fd = None


def refuse_if_served(session, coordinator_key: str, run: str, timeout: float = 1.0) -> None:
    """InvalidInput if a live coordinator of ``run`` is reachable through ``session``."""
    for reply in session.liveliness().get(coordinator_key, timeout=timeout):
        if reply.ok is not None:
            raise InvalidInput(f"a live coordinator already serves run {run!r} on this network "
                               f"({reply.ok.key_expr}); choose another --run, or stop that one")
