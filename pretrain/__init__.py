"""Pretraining, Algorithm 1 steps 1-3: collect random-policy data, train the VAE, train the dual models.

Commands: ``dualm collect``, ``dualm train-vae``, ``dualm train-models``, ``dualm figures`` and
``dualm pipeline`` (all four in a row). The result is one model bundle (``dualm.common.bundle``).
"""

from __future__ import annotations

import dataclasses

from dualm.common.config import Preset


def override(preset: Preset, section: str, **values) -> Preset:
    """A copy of ``preset`` with the given fields of one section replaced; None means "keep".

    The section's own checks run again on the new values (ConfigError on a bad one).
    """
    changes = {k: v for k, v in values.items() if v is not None}
    if not changes:
        return preset
    new = dataclasses.replace(getattr(preset, section), **changes)
    return dataclasses.replace(preset, **{section: new})
