"""The paper's inputs (v, u) through the physics backend's actuator layer, for composer robots.

:class:`InputLayer` does, per control period and for every robot at once, what
:func:`carform_mj.physics.simulate` does after its controller has produced (v, u):

1. the anti-windup steering state of eq. (19) is integrated over the coming period by explicit
   Euler, ``β_s ← β_s + Δt·(u − k_s (β_s − sat(β_s)))`` (:func:`carform_mj.control.steer_state_rate`);
2. :func:`carform_mj.world.apply_inputs` writes the servo targets: the steering position servo
   tracks ``sat(β_s)`` (:func:`carform_mj.control.sat`; the Ackermann knuckles their Ackermann
   angles; slew-limited by the vehicle's ``max_steer_rate``), every wheel velocity servo gets the
   no-slip wheel rate for v at the measured steering, and v is scaled down for the whole robot if
   a driven wheel would exceed its speed limit.

The targets are then held for the period (the composer environment steps the physics
``control_dt / timestep`` times).
"""

from __future__ import annotations

import numpy as np
from dm_control import mjcf
from numpy.typing import ArrayLike

from carform_mj import control, world


class InputLayer:
    """(v, u) → servo targets of N robots, with the anti-windup steering state.

    Args:
        index: the robots' :class:`~carform_mj.world.WorldIndex` in the physics
            (:func:`carform_mj.envs.index.world_index`, or ``CarLikeRobot.index`` for one robot).
        ks: anti-windup gain k_s [1/s] (``scenario.control.ks``).
        control_dt: the control period Δt [s].
    """

    def __init__(self, index: world.WorldIndex, *, ks: float, control_dt: float) -> None:
        self.index = index
        self.ks = float(ks)
        self.control_dt = float(control_dt)
        self.steer_limit = index.steer_limit
        self.steer_state = np.zeros(index.num_robots)
        self.applied = np.zeros((index.num_robots, 2))

    def reset(self, beta: ArrayLike) -> None:
        """Start the anti-windup state at the robots' steering angles β ``(N,)`` [rad]."""
        self.steer_state = np.array(beta, dtype=np.float64).reshape(self.index.num_robots)
        self.applied = np.zeros((self.index.num_robots, 2))

    def apply(self, physics: mjcf.Physics, v: ArrayLike, u: ArrayLike) -> np.ndarray:
        """Integrate the steering state over one period and write the servo targets.

        Args:
            physics: the composer physics.
            v: ``(N,)`` paper input v [1/s]; u: ``(N,)`` steering-state rate input [rad/s].

        Returns:
            ``(N, 2)`` the applied ``(v, steering target)`` of :func:`carform_mj.world.apply_inputs`.
        """
        u = np.asarray(u, dtype=np.float64)
        self.steer_state = self.steer_state + self.control_dt * control.steer_state_rate(
            self.steer_state, u, self.steer_limit, self.ks
        )
        self.applied = world.apply_inputs(
            physics.model.ptr,
            physics.data.ptr,
            self.index,
            np.asarray(v, dtype=np.float64),
            control.sat(self.steer_state, self.steer_limit),
            dt=self.control_dt,
        )
        return self.applied
