"""The learning environments' input layer as Warp kernels: actions to servo targets on the device.

The Warp port of :func:`carform_mj.kernels.env_actuate` (:class:`carform_mj.envs.actuation.InputLayer`)
for B environments that step as the B worlds of one MuJoCo Warp model, in float32 (MuJoCo Warp's
``float``). One launch per control step, one thread per environment and robot:

* :func:`actuate` (the ``"inputs"`` action mode): the action's (v, u) clipped to the input bounds,
  one explicit-Euler period of the anti-windup state (19), then the servo targets of v and sat(β_s)
  (:func:`carform_mj.mjwarp.control.servo_targets`, the physics backend's: the steering target within
  its rate limit, the Ackermann knuckles, the wheel rates within the wheel-speed limit, the drive
  lead of the reference's speed change and, on the slip tyre, the drive closed on the speed measured
  from ``qvel``);
* :func:`clip_raw` (the ``"raw"`` action mode): the actions clipped to the actuators' bounds.

:class:`DeviceInputs` holds an :class:`~carform_mj.envs.actuation.InputLayer`'s constants and the
anti-windup state on the device. Every argument is a device array, so that a step can be captured
in a CUDA graph. Numba reference: :func:`carform_mj.kernels.env_actuate`; the tests compare the two on
the same states.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
import warp as wp

from carform_mj import kernels
from carform_mj.mjwarp.control import (
    float_array,
    int_array,
    measure_speed,
    pose_from_qpos,
    sat,
    servo_targets,
)

if TYPE_CHECKING:
    from carform_mj.envs.actuation import InputLayer


@wp.kernel
def actuate(
    active: wp.array(dtype=int),
    actions: wp.array2d(dtype=float),
    v_max: wp.array(dtype=float),
    u_max: wp.array(dtype=float),
    ks: float,
    dt: float,
    steer_state: wp.array2d(dtype=float),
    qpos: wp.array2d(dtype=float),
    qvel: wp.array2d(dtype=float),
    ref_accel: wp.array(dtype=float),
    closed: int,
    free_qpos: wp.array(dtype=int),
    free_dof: wp.array(dtype=int),
    steer_qpos: wp.array2d(dtype=int),
    steer_actuator: wp.array2d(dtype=int),
    wheel_actuator: wp.array2d(dtype=int),
    wheel_steer: wp.array(dtype=int),
    ackermann: int,
    l1: wp.array2d(dtype=float),
    l3: wp.array2d(dtype=float),
    steer_limit: wp.array2d(dtype=float),
    radius: wp.array2d(dtype=float),
    max_steer_rate: wp.array2d(dtype=float),
    max_wheel_speed: wp.array2d(dtype=float),
    wheel_xy: wp.array4d(dtype=float),
    driven: wp.array3d(dtype=int),
    drive_lead: wp.array2d(dtype=float),
    drive_accel: wp.array2d(dtype=float),
    drive_slip: wp.array2d(dtype=float),
    ctrl: wp.array2d(dtype=float),
    applied: wp.array3d(dtype=float),
):
    """Robot i of environment b (:func:`carform_mj.kernels.env_actuate`), where ``active[b]`` ≠ 0:
    ``actions[b]`` ``(B, 2N)`` = (v_0, u_0, v_1, …) clipped to ±``v_max``, ±``u_max`` ``(N,)``
    [1/s, rad/s]; ``steer_state`` ``(B, N)`` [rad] advanced by one explicit-Euler period ``dt`` [s] of
    eq. (19) with the gain ``ks`` [1/s] in place; then the servo targets of v and sat(β_s) into
    ``ctrl[b]`` ``(B, nu)`` from ``qpos[b]`` ``(B, nq)``, with the drive lead of the reference's speed
    change ``ref_accel[b]`` ``(B,)`` [m/s²] and, with ``closed``, the drive closed on the speed
    measured from ``qvel[b]`` ``(B, nv)`` (read only then). ``applied`` ``(B, N, 2)`` gets (v,
    target). The addresses are :class:`~carform_mj.kernels.MjIndex`'s, the cars'
    :class:`~carform_mj.kernels.Cars`' arrays of one row (every environment has the same cars).
    Launch ``dim=(B, N)``."""
    b, i = wp.tid()
    if active[b] == 0:
        return
    measured = float(wp.nan)
    if closed != 0:  # the measured speed, of the state the targets are written from
        pose = pose_from_qpos(qpos, b, free_qpos, steer_qpos, i, ackermann, l1[0, i], l3[0, i])
        measured = measure_speed(qvel, b, free_dof[i], pose[2], pose[3], l3[0, i])
    v = sat(actions[b, 2 * i], v_max[i])
    u = sat(actions[b, 2 * i + 1], u_max[i])
    lim = steer_limit[0, i]
    s = float(steer_state[b, i])
    s = s + dt * (u - ks * (s - sat(s, lim)))
    steer_state[b, i] = s
    out = servo_targets(qpos, ctrl, b, i, 0, v, sat(s, lim), dt, closed, measured, ref_accel[b],
                        steer_actuator, steer_qpos, wheel_actuator, wheel_steer, ackermann, l1, l3,
                        steer_limit, radius, max_steer_rate, max_wheel_speed, wheel_xy, driven, drive_lead,
                        drive_accel, drive_slip)  # fmt: skip
    applied[b, i, 0] = out[0]
    applied[b, i, 1] = out[1]


@wp.kernel
def clip_raw(
    active: wp.array(dtype=int),
    actions: wp.array2d(dtype=float),
    low: wp.array(dtype=float),
    high: wp.array(dtype=float),
    ctrl: wp.array2d(dtype=float),
):
    """The raw action mode: ``ctrl[b, j]`` = ``actions[b, j]`` ``(B, nu)`` clipped to
    [``low[j]``, ``high[j]``] ``(nu,)`` (the actuators' control ranges) where ``active[b]`` ≠ 0.
    Launch ``dim=(B, nu)``."""
    b, j = wp.tid()
    if active[b] == 0:
        return
    ctrl[b, j] = wp.min(wp.max(actions[b, j], low[j]), high[j])


class DeviceInputs:
    """An :class:`~carform_mj.envs.actuation.InputLayer` for B environments on a warp device.

    The layer's constants (its input bounds, gain and period, addresses and one row of cars, float64
    on the host) are copied once, in float32; the state lives on the device: :attr:`steer_state`
    ``(B, N)`` the anti-windup states [rad] (zero at the start: the environment writes each one at
    its reset) and :attr:`applied` ``(B, N, 2)`` the last applied (v [1/s], steering target [rad]).
    With the layer's ``drive_slip`` the drive closes on the speed measured from ``qvel``.

    Args:
        layer: the input layer whose constants are copied (any ``num_envs``: its state is not).
        num_envs: B.
        device: the warp device (``None``: the current one).
    """

    def __init__(
        self, layer: InputLayer, num_envs: int, device: wp.context.Device | str | None = None
    ) -> None:
        inputs, index = kernels.EnvInputs(*layer._inputs), kernels.MjIndex(*layer._index)
        cars = kernels.Cars(*layer._cars)
        n = index.free_qpos.shape[0]
        self.num_envs, self.num_robots = int(num_envs), n
        self.device = wp.get_device(device)
        self.slip = bool(layer._slip)
        f, i = (lambda a: float_array(a, self.device)), (lambda a: int_array(a, self.device))
        self.steer_state = f(np.zeros((self.num_envs, n)))
        self.applied = f(np.zeros((self.num_envs, n, 2)))
        self._no_qvel = f(np.zeros((1, 1)))  # read by no thread without drive_slip
        self._no_accel = f(np.zeros(self.num_envs))
        self._head = [f(inputs.v_max), f(inputs.u_max), float(inputs.ks), float(inputs.dt), self.steer_state]
        self._tail = [int(self.slip), i(index.free_qpos), i(index.free_dof), i(index.steer_qpos),
                      i(index.steer_actuator), i(index.wheel_actuator), i(index.wheel_steer),
                      int(bool(index.ackermann)), f(cars.l1), f(cars.l3), f(cars.steer_limit),
                      f(cars.wheel_radius), f(cars.max_steer_rate), f(cars.max_wheel_speed),
                      f(cars.wheel_xy), i(cars.driven), f(cars.drive_lead), f(cars.drive_accel),
                      f(cars.drive_slip)]  # fmt: skip

    def launch(self, active: wp.array, actions: wp.array, ctrl: wp.array, qpos: wp.array,
               qvel: wp.array | None = None, ref_accel: wp.array | None = None) -> None:  # fmt: skip
        """One control step of :func:`actuate`: the ``actions`` ``(B, 2N)`` of the ``active``
        environments ``(B,)`` int into ``ctrl`` ``(B, nu)`` from ``qpos`` ``(B, nq)``, advancing
        :attr:`steer_state` and writing :attr:`applied`; the drive leads by ``ref_accel`` ``(B,)``
        [m/s²] (``None``: 0) and, with ``drive_slip``, closes on the speed measured from ``qvel``
        ``(B, nv)``. Device arrays of float32 (``active``: int32) on :attr:`device`.

        Raises:
            ValueError: with ``drive_slip`` and no ``qvel``.
        """
        if qvel is None:
            if self.slip:
                raise ValueError(
                    "qvel: the drive closes on the measured speed (drive_slip); pass the velocities"
                )
            qvel = self._no_qvel
        ref_accel = self._no_accel if ref_accel is None else ref_accel
        inputs = [active, actions, *self._head, qpos, qvel, ref_accel, *self._tail, ctrl, self.applied]
        wp.launch(actuate, dim=(self.num_envs, self.num_robots), inputs=inputs, device=self.device)
