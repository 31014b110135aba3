"""A hand-written gait under the evolved policy (``policy.base_gait``; a deviation, off by default).

With ``base_gait = "gated"`` the action is ``g gait(s_t) + (1 - g) policy(...)`` instead, with a
learned gate ``g`` on the policy's inputs (the engine runs this gait in every slot either way).
With ``base_gait = "heuristic"`` the walker's action is ``clip(gait(s_t) + policy(...), -1, 1)``:
gymnasium's state-machine walking controller (``BipedalWalkerHeuristics``) proposes the torques
and the evolved network adds a correction (residual policy learning). At x0 = 0 the policy
outputs zeros, so evolution starts from a walker that already walks at 4.15 units per 100 steps
(every evolved walker so far: 0.8-2.3) and searches for what makes it pass obstacles instead of
for a gait. The controller is run blind, on the 14 self-state values only (the lidar it was
written for is not part of this walker's observation; it reads zeros), one controller per slot,
reset with the episode.
"""

from __future__ import annotations

import numpy as np
from gymnasium.envs.box2d.bipedal_walker import BipedalWalkerHeuristics

_NO_LIDAR = np.zeros(10)


class HeuristicGait:
    """gymnasium's walking state machine for one episode: ``act(s_t)`` -> float32[4] torques."""

    __slots__ = ("_controller", "_started")

    def __init__(self) -> None:
        self._controller = BipedalWalkerHeuristics()
        # The class keeps its last action in a class-level array until the first step rebinds
        # it; an own copy keeps concurrent episodes from sharing it.
        self._controller.a = np.zeros(4)
        self._started = False

    def act(self, state: np.ndarray) -> np.ndarray:
        if not self._started:  # as gymnasium's demo: no torque on the first step
            self._started = True
            return np.zeros(4, np.float32)
        return self._controller.step_heuristic(np.concatenate([state, _NO_LIDAR])).astype(np.float32)
