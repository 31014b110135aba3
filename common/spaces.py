"""Sizes of the walker's spaces and the paper's fall reward, importable without the physics.

The coordinator, the bundle and the wire need these numbers but not Box2D or OpenCV; the env
(``common/env.py``) takes them from here.
"""

N_STATE = 14
"""Hull angle, angular velocity, vx, vy, four joints x (angle, speed), two foot contacts."""
N_ACTION = 4
"""Torques of the four leg joints, in [-1, 1]."""
FALL_PENALTY = -10.0
"""The paper's fall reward: a fall gives -10 and ends the episode (section IV.A)."""
N_LIDAR = 10
"""gymnasium's lidar rays (its observation's last ten values), which the paper replaces with the
camera image; only the ``policy.lidar`` diagnostic observes them."""
N_CLOCK = 2
"""The clock's inputs, sin and cos of the episode's phase (only the ``policy.clock_period``
deviation observes them)."""
