"""A full disk while the run writes its checkpoint: the coordinator stops with one line naming
the problem, and the checkpoints written before are intact (a resume continues from them)."""

from __future__ import annotations

import errno

import pytest
from test_service import CoordinatorThread, coord_cfg, fleet  # noqa: F401

from dualm.common.errors import StorageError
from dualm.coordinator import service
from dualm.coordinator.checkpoint import latest_good_checkpoint


def test_enospc_on_a_checkpoint_is_one_line_and_loses_nothing_written(
        tiny_bundle_path, tmp_path, fleet, monkeypatch):  # noqa: F811
    real = service.save_checkpoint
    calls = []

    def full_disk(run_dir, ckpt, keep=3):
        calls.append(ckpt.generation)
        if len(calls) >= 2:
            raise OSError(errno.ENOSPC, "No space left on device", str(run_dir / "checkpoints"))
        return real(run_dir, ckpt, keep)

    monkeypatch.setattr(service, "save_checkpoint", full_disk)
    ct = CoordinatorThread(coord_cfg(tiny_bundle_path, "full", tmp_path, fleet))
    with pytest.raises(StorageError) as exc:
        ct.result()
    msg = str(exc.value)
    assert "No space left on device" in msg and "intact" in msg and "\n" not in msg
    path, ck = latest_good_checkpoint(tmp_path / "full")
    assert ck.generation == 1  # the first boundary's checkpoint, complete and verified
