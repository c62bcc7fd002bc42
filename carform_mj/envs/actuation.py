"""The paper's inputs (v, u) through the physics backend's actuator layer, for composer robots.

:class:`InputLayer` does, per control period and for every robot at once, what
:func:`carform_mj.backends.physics.simulate` does after its controller has produced (v, u):

0. the action is clipped to the action spec's bounds;
1. the anti-windup steering state of eq. (19) is integrated over the coming period by explicit
   Euler, ``β_s ← β_s + Δt·(u − k_s (β_s − sat(β_s)))`` (:func:`carform_mj.control.steer_state_rate`);
2. :func:`carform_mj.world.apply_inputs` writes the servo targets: the steering position servo
   tracks ``sat(β_s)`` (:func:`carform_mj.control.sat`; the Ackermann knuckles their Ackermann
   angles; slew-limited by the vehicle's ``max_steer_rate``), every wheel velocity servo gets the
   no-slip wheel rate for v at the measured steering, and v is scaled down for the whole robot if
   a driven wheel would exceed its speed limit; with ``drive_lead`` (the saturation-aware law's
   cars) each driven wheel's target leads by :func:`carform_mj.kernels.drive_feedforward`, and with
   ``drive_slip`` (theirs on the slip tyre) the drive closes on the car's measured speed
   (:func:`carform_mj.kernels.drive_speed`).

The targets are then held for the period (the composer environment steps the physics
``control_dt / timestep`` times).
"""

from __future__ import annotations

from typing import Any

import numpy as np
from dm_control import mjcf
from numpy.typing import ArrayLike

from carform_mj import kernels, world


class InputLayer:
    """(v, u) → servo targets of N robots in B environments, with the anti-windup steering state.

    One compiled call per control period (:func:`carform_mj.kernels.env_actuate`) for every
    environment: the single environment's layer has B = 1, the vector environment's B = ``num_envs``.

    Args:
        index: the robots' :class:`~carform_mj.world.WorldIndex` in the physics
            (:func:`carform_mj.envs.index.world_index`, or ``CarLikeRobot.index`` for one robot).
        ks: anti-windup gain k_s [1/s] (``scenario.control.ks``).
        control_dt: the control period Δt [s].
        v_max, u_max: ``(N,)`` bounds of the inputs [1/s], [rad/s]; actions are clipped to them
            (``inf``: none).
        num_envs: B.
        drive_lead: the driven wheels lead their servos under acceleration as the saturation-aware
            law's cars do in the physics backend (:attr:`carform_mj.world.WorldIndex.drive_lead`).
        drive_slip: with ``drive_lead``, the drive closes on the car's measured speed as the
            saturation-aware law's cars do on the slip tyre (:func:`carform_mj.kernels.drive_speed`);
            :meth:`actuate` then needs ``qvel``.
    """

    def __init__(self, index: world.WorldIndex, *, ks: float, control_dt: float, v_max: ArrayLike = np.inf,
                 u_max: ArrayLike = np.inf, num_envs: int = 1, drive_lead: bool = False,
                 drive_slip: bool = False) -> None:  # fmt: skip
        n = index.num_robots
        self.lead = np.ascontiguousarray(index.drive_lead if drive_lead else np.zeros(n))
        self.index = index
        self.ks = float(ks)
        self.control_dt = float(control_dt)
        self.steer_limit = index.steer_limit
        self.v_max = np.ascontiguousarray(np.broadcast_to(np.asarray(v_max, dtype=np.float64), (n,)))
        self.u_max = np.ascontiguousarray(np.broadcast_to(np.asarray(u_max, dtype=np.float64), (n,)))
        self.num_envs = int(num_envs)
        self.steer_state = np.zeros((self.num_envs, n))
        self.applied = np.zeros((self.num_envs, n, 2))
        self._all = np.ones(self.num_envs, dtype=np.bool_)
        self._no_accel = np.zeros(self.num_envs)
        # The kernel's bundles (one row of cars: every environment has the same), as plain tuples: it
        # runs every control period, and numba's dispatcher reads a named tuple's class and field
        # names at every call (carform_mj/kernels/bundles.py).
        self._inputs = tuple(kernels.EnvInputs(self.v_max, self.u_max, self.ks, self.control_dt))
        self._index = tuple(kernels.mj_index(index))
        self._slip = bool(drive_lead and drive_slip)
        slip = np.full((1, n), kernels.DRIVE_SLIP_GAIN if self._slip else 0.0)
        self._cars = tuple(kernels.cars([index], drive_lead=self.lead[None], drive_slip=slip))
        self._speed = np.zeros((self.num_envs, n))  # each car's measured v, where the drive closes on it
        self._ref = np.zeros(1)  # the single environment's reference speed change [m/s²]
        self._views: tuple[Any, tuple[np.ndarray, ...]] = (None, ())  # (MjData, its (1, ...) views)

    def reset(self, beta: ArrayLike, env: int = 0) -> None:
        """Start environment ``env``'s anti-windup state at the robots' steering angles β ``(N,)`` [rad]."""
        self.steer_state[env] = np.asarray(beta, dtype=np.float64).reshape(self.index.num_robots)
        self.applied[env] = 0.0

    def apply(self, physics: mjcf.Physics, v: ArrayLike, u: ArrayLike) -> np.ndarray:
        """Integrate the steering state over one period and write the servo targets (B = 1).

        Args:
            physics: the composer physics.
            v: ``(N,)`` paper input v [1/s]; u: ``(N,)`` steering-state rate input [rad/s].

        Returns:
            ``(N, 2)`` the applied ``(v, steering target)`` of :func:`carform_mj.world.apply_inputs`.
        """
        action = np.stack([np.asarray(v, dtype=np.float64), np.asarray(u, dtype=np.float64)], axis=-1)
        return self.apply_action(physics, action.ravel())

    def apply_action(self, physics: mjcf.Physics, action: np.ndarray, ref_accel: float = 0.0) -> np.ndarray:
        """:meth:`actuate` of the ``(2N,)`` action ``(v_0, u_0, v_1, …)`` on the single ``physics``;
        returns the applied ``(N, 2)`` (a copy)."""
        self.step_single(physics, action, ref_accel)
        return self.applied[0].copy()

    def step_single(self, physics: mjcf.Physics, action: np.ndarray, ref_accel: float) -> None:
        """:meth:`apply_action` without the copy of what it applied: the single environment's step."""
        data = physics.data.ptr
        if self._views[0] is not data:  # (1, ...) views of its MjData, made once per MjData
            self._views = (data, (data.ctrl[None], data.qpos[None], data.qvel[None]))
        ctrl, qpos, qvel = self._views[1]
        self._ref[0] = ref_accel
        action = np.asarray(action, dtype=np.float64).reshape(1, -1)
        self.actuate(self._all, action, ctrl, qpos, self._ref, qvel)

    def actuate(self, active: np.ndarray, action: np.ndarray, ctrl: np.ndarray, qpos: np.ndarray,
                ref_accel: np.ndarray | None = None, qvel: np.ndarray | None = None) -> None:  # fmt: skip
        """Clip the actions ``(B, 2N)`` to the bounds, integrate the steering states, write ``ctrl`` (B, nu)
        from ``qpos`` (B, nq) for the ``active`` environments (B,); with ``drive_lead`` the driven
        wheels lead by the reference's speed change ``ref_accel`` (B,) [m/s²]
        (:func:`carform_mj.trajectory.speed_change`; ``None``: 0); with ``drive_slip`` the drive
        closes on each car's speed measured from ``qvel`` (B, nv) (:func:`carform_mj.kernels.measure_speed`).

        Raises:
            ValueError: with ``drive_slip`` and no ``qvel``.
        """
        ref_accel = self._no_accel if ref_accel is None else np.ascontiguousarray(ref_accel, dtype=np.float64)
        action = np.ascontiguousarray(action, dtype=np.float64)
        if not self._slip:
            kernels.env_actuate(active, action, self._inputs, self.steer_state, ctrl, qpos, self._index,
                                self._cars, ref_accel, self.applied)  # fmt: skip
            return
        if qvel is None:
            raise ValueError("qvel: the drive closes on the measured speed (drive_slip); pass the velocities")
        kernels.env_actuate(active, action, self._inputs, self.steer_state, ctrl, qpos, self._index,
                            self._cars, ref_accel, self.applied, qvel, self._speed)  # fmt: skip
