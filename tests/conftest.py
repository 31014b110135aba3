"""Shared fixtures. Keep this file small: anything slow belongs in the test module that needs it."""

from __future__ import annotations

import pytest

from dualm.common.bundle import build_untrained_bundle
from dualm.common.config import load_preset


@pytest.fixture(scope="session")
def tiny_bundle_path(tmp_path_factory):
    """A freshly initialised (untrained) `fast` bundle written to a temp file; seed 0."""
    path = tmp_path_factory.mktemp("bundle") / "untrained-fast.pt"
    build_untrained_bundle(load_preset("fast"), seed=0).save(path)
    return path
