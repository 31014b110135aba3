"""What both sides need: the image walker env, the networks, the model bundle, configs, the wire.

Importing this package registers ``DualMWalker-v0`` with gymnasium (by name only: the env module
itself is imported when an env is made). gymnasium 1.x has no plugin entry points, so
``gymnasium.make("dualm.common:DualMWalker-v0")`` is the form that needs no import first.
"""

import gymnasium as _gym

ENV_ID = "DualMWalker-v0"

if ENV_ID not in _gym.registry:
    _gym.register(id=ENV_ID, entry_point="dualm.common.env:DualMWalker")
