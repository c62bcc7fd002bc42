"""The MuJoCo cars' servo targets and the physics backend's control period.

:func:`servo_targets` turns the inputs (v, β target) into the steering and wheel servos' targets
(:func:`carform_mj.world.apply_inputs` is the reference), with the drive feedforward of
:func:`drive_feedforward`; :func:`physics_control_step` is one whole control period of the physics
backend (read-out, :func:`carform_mj.kernels.control_step`, servo targets) and
:func:`open_loop_servo_step` the open loop's.
"""

from __future__ import annotations

import math

import numba
import numpy as np

from .bundles import Cars, Laws, LoopState, MjIndex, Sims, Trajectory
from .cache import CACHE
from .control import control_step, escape_robots
from .geometry import ackermann_beta
from .layout import SCRATCH
from .readout import measure_qpos, measure_speed


@numba.njit(cache=CACHE)
def servo_targets(v, beta_cmd, dt, ctrl, qpos, index, cars, b, ref_accel, applied, measured=None):
    """The body of :func:`apply_inputs`, compiled: it runs every control period, and on a few robots
    numpy's per-call overhead was as large as the MuJoCo steps between two periods.

    Args:
        v: ``(N,)`` the inputs v [1/s].
        beta_cmd: ``(N,)`` the steering targets [rad].
        dt: the time since the previous call [s] (the steering rate limit's step).
        ctrl: ``(nu,)`` one simulation's actuator targets, written.
        qpos: ``(nq,)`` its positions (the measured steering angles).
        index: its :class:`~carform_mj.kernels.MjIndex`.
        cars: the :class:`~carform_mj.kernels.Cars`, read at row ``b``.
        b: that row.
        ref_accel: ``(N,)`` the rate of change of speed the reference asks [m/s²], fed forward
            where ``cars.drive_lead`` > 0 (:func:`drive_feedforward`).
        applied: ``(N, 2)`` out: the applied (v, steering target).
        measured: ``(N,)`` each car's measured v [1/s], or ``None``: with it the wheels of the cars
            whose ``cars.drive_slip`` > 0 turn at :func:`drive_speed` of the applied v.

    The Ackermann relations are those of :func:`carform_mj.carmodel.ackermann_angles` and
    :func:`~carform_mj.carmodel.ackermann_beta`, written for scalars (tested equal).
    """
    steer_actuator, steer_qpos, wheel_actuator = index.steer_actuator, index.steer_qpos, index.wheel_actuator
    wheel_steer, ackermann = index.wheel_steer, index.ackermann
    l1, l3, r = cars.l1[b], cars.l3[b], cars.wheel_radius[b]
    wheel_xy, driven = cars.wheel_xy[b], cars.driven[b]
    steer_limit, max_steer_rate = cars.steer_limit[b], cars.max_steer_rate[b]
    max_wheel_speed = cars.max_wheel_speed[b]
    lead, accel, slip = cars.drive_lead[b], cars.drive_accel[b], cars.drive_slip[b]
    for i in range(v.shape[0]):
        target = min(max(beta_cmd[i], -steer_limit[i]), steer_limit[i])
        if math.isfinite(max_steer_rate[i]):
            if ackermann:
                previous = ackermann_beta(
                    ctrl[steer_actuator[i, 0]], ctrl[steer_actuator[i, 1]], l1[i], l3[i]
                )
            else:
                previous = ctrl[steer_actuator[i, 0]]
            step = max_steer_rate[i] * dt
            target = previous + min(max(target - previous, -step), step)
        if ackermann:
            s, c = math.sin(target), math.cos(target)
            ctrl[steer_actuator[i, 0]] = math.atan2(l3[i] * s, l3[i] * c - l1[i] * s)
            ctrl[steer_actuator[i, 1]] = math.atan2(l3[i] * s, l3[i] * c + l1[i] * s)
            beta = ackermann_beta(qpos[steer_qpos[i, 0]], qpos[steer_qpos[i, 1]], l1[i], l3[i])
        else:
            ctrl[steer_actuator[i, 0]] = target
            beta = qpos[steer_qpos[i, 0]]
        # No-slip rate per unit v of every wheel (see wheel_rates), and the fastest driven one.
        sb, cb = math.sin(beta), math.cos(beta)
        peak = 0.0
        nw = wheel_actuator.shape[1]
        rates = np.empty(nw)
        for w in range(nw):
            px, py = wheel_xy[i, w, 0], wheel_xy[i, w, 1]
            vx = l3[i] * cb - py * sb
            vy = px * sb
            delta = qpos[steer_qpos[i, wheel_steer[w]]] if wheel_steer[w] >= 0 else 0.0
            rates[w] = (vx * math.cos(delta) + vy * math.sin(delta)) / r[i]
            if driven[i, w]:
                peak = max(peak, abs(rates[w]))
        vi = v[i]
        if peak * abs(vi) > max_wheel_speed[i]:
            vi *= max_wheel_speed[i] / (peak * abs(vi))
        drive = vi
        if measured is not None and slip[i] > 0.0:
            drive = drive_speed(vi, measured[i], slip[i])
        for w in range(nw):
            ctrl[wheel_actuator[i, w]] = rates[w] * drive
            if lead[i] > 0.0 and driven[i, w]:
                # The reference's speed change, at this wheel's share of the front wheel's speed.
                wheel_accel = rates[w] * r[i] / l3[i] * ref_accel[i]
                ctrl[wheel_actuator[i, w]] += drive_feedforward(wheel_accel, lead[i], accel[i])
        applied[i, 0] = vi
        applied[i, 1] = target


DRIVE_SLIP_GAIN = 4.0
"""The gain of :func:`drive_speed` on the slip tyre (the saturation-aware law's cars)."""
DRIVE_SLIP_CAP = 0.1
""":func:`drive_speed`'s correction is at most this share of the commanded |v|."""


@numba.njit(cache=CACHE)
def drive_speed(v, measured, gain):
    """The speed [1/s] a car's wheels are driven at for the law's ``v`` [1/s], given its ``measured``
    v [1/s] (:func:`carform_mj.kernels.measure_speed`):
    ``v + clip(gain·(v − measured), ±DRIVE_SLIP_CAP·|v|)``.

    A tyre that transmits force by slipping (the slip tyre) rolls the car slower than its wheels
    turn: driving the wheels at the no-slip rate of v leaves the car a few per cent short of v, and
    the marching law turns a speed deficit δ that the whole group shares into a steady α error of
    about 4δ/k in Sim 2's graph. Closing the drive's loop on the car's measured speed makes the
    deficit ``1 + gain·(1 − κ)`` times smaller (κ the longitudinal slip); the cap keeps the loop to
    slip-sized corrections, so that it does not drive harder in a saturated transient, where the
    servo is at its torque limit anyway. Numpy reference: :func:`carform_mj.world.drive_speed`.
    """
    cap = DRIVE_SLIP_CAP * abs(v)
    return v + min(max(gain * (v - measured), -cap), cap)


@numba.njit(cache=CACHE)
def drive_feedforward(wheel_accel, lead, accel):
    """The wheel-rate lead [rad/s] of a driven wheel's velocity servo while the car accelerates.

    A velocity servo ``τ = kv·(φ̇_target − φ̇)`` delivers torque only from a rate deficit:
    accelerating the car's rolling mass M at ``a`` takes ``M·r·a`` of wheel torque in all, so
    without a lead each of the ``n`` driven wheels lags its target by ``M·r·a/(n·kv)``, and the car
    lags the speed the law commands. The lead adds that deficit to the target: ``lead·a`` with
    ``lead = M·r/Σkv`` [s] (:attr:`carform_mj.world.WorldIndex.drive_lead`) and ``a`` =
    ``wheel_accel``, the wheel's rolling acceleration [m/s²] the reference asks (the
    saturation-aware law: d|ṁ|/dt, :func:`reference_accel`), clipped to the motors' traction limit
    ``accel`` [m/s²] (beyond it the servo saturates in any case).
    """
    return lead * min(max(wheel_accel, -accel), accel)


@numba.njit(cache=CACHE)
def reference_accel(md_now, md_prev, dt):
    """d|ṁ|/dt [m/s²] over one control period ``dt`` from ṁ now and one period before (each
    ``(2,)`` [m/s]; NaN before the first period: 0). Every robot's α follows a translated copy of
    m(t), so this is the speed change the reference asks of each car
    (:func:`carform_mj.trajectory.speed_change` is the numpy reference)."""
    if md_prev[0] != md_prev[0]:
        return 0.0
    return (math.hypot(md_now[0], md_now[1]) - math.hypot(md_prev[0], md_prev[1])) / dt


@numba.njit(cache=CACHE)
def physics_control_step(sims, laws, extensions, net, traj, traj_step, dt, index, cars, loop, speed):
    """One control period of every active simulation ``b``: the whole controller, compiled.

    From ``qpos[b]`` (nq,) alone: the measured pose (:func:`carform_mj.world.pose_from_qpos`) and α
    (:func:`carform_mj.world.alpha_from_qpos`, or with the feedback ``laws.feedback`` the point of
    the pose with the anti-windup state as β), the law (:func:`control_step`) with m, ṁ at row
    ``(b, traj_step)`` of ``traj``, one explicit-Euler step of eq. (19) over ``dt`` (the anti-windup
    ``loop.state`` (B, N) is updated in place, ``loop.held`` keeps the state the command was
    computed from), and the servo targets written to ``ctrl[b]``
    (:func:`carform_mj.world.apply_inputs`); ``loop.inputs`` (B, N, 2) gets the applied v,
    ``loop.target`` (B, N) the applied steering target. One body for one simulation and for a
    batch, which is why the two agree bit for bit.

    Args:
        sims: the :class:`~carform_mj.kernels.Sims` (``active``, ``qpos``, ``qvel``, ``ctrl``).
        laws, extensions: the law (:func:`control_step`).
        net: ``None``, or the channel's :class:`~carform_mj.kernels.NetView`: then the caller has
            measured and exchanged (:func:`measure_exchange`), and the law reads the channel.
        traj: the :class:`~carform_mj.kernels.Trajectory` of this block of control instants.
        traj_step: the row of this period in it.
        dt: the control period [s].
        index: the :class:`~carform_mj.kernels.MjIndex`.
        cars: the :class:`~carform_mj.kernels.Cars`; their ``drive_lead`` (0: none) feeds the
            reference's speed change :func:`reference_accel` (marching only) forward
            (:func:`drive_feedforward`), from ṁ now and ``loop.md_prev`` (B, 2), ṁ one period
            before (NaN at the start; updated here); with ``speed``, their ``drive_slip`` closes
            the drive on the measured speed (:func:`drive_speed`).
        loop: the :class:`~carform_mj.kernels.LoopState`.
        speed: ``None``, or ``(B, N)`` (the saturation-aware law): each car's v is first measured
            from ``qvel`` (:func:`measure_speed`), and a car whose drive is blocked backs off
            (:func:`blocked_escape`, its state ``loop.blocked`` (B, N, 3): timer, direction, the
            speed along the command one period before; zero at the start; updated here).

    ``sims``, ``laws``, ``traj``, ``index``, ``cars`` and ``loop`` may also come as plain tuples of
    their fields (:mod:`.bundles`: this runs every control period).
    """
    sims, laws, traj = Sims(*sims), Laws(*laws), Trajectory(*traj)
    index, cars, loop = MjIndex(*index), Cars(*cars), LoopState(*loop)
    active, qpos, qvel, ctrl = sims.active, sims.qpos, sims.qvel, sims.ctrl
    md_tab, md_prev, vu, target = traj.m_dot, loop.md_prev, loop.inputs, loop.target
    n = index.free_qpos.shape[0]
    ref = np.empty(n)  # the reference's speed change, the same for every robot
    applied = np.empty((n, 2))
    scratch = np.empty((n, SCRATCH))
    if net is None:  # with a channel the caller measured before the exchange
        measure_qpos(active, qpos, laws.feedback, index, cars, loop)
    for b in range(qpos.shape[0]):
        if not active[b]:
            continue
        if speed is not None:
            measure_speed(qvel[b], index.free_dof, loop.pose[b], cars.l3[b], speed[b])
        a_ref = reference_accel(md_tab[b, traj_step], md_prev[b], dt) if laws.marching else 0.0
        md_prev[b, 0], md_prev[b, 1] = md_tab[b, traj_step, 0], md_tab[b, traj_step, 1]
        for i in range(n):
            ref[i] = a_ref
        control_step(b, laws, extensions, net, traj, b, traj_step, dt, loop, speed, scratch)
        if speed is not None:  # the saturation-aware law: a car held by another backs off
            escape_robots(vu[b], speed[b], cars.l3[b], laws.params, b, loop.blocked[b], dt)
            servo_targets(
                vu[b, :, 0], target[b], dt, ctrl[b], qpos[b], index, cars, b, ref, applied, speed[b]
            )  # the slip tyre's drive closes on the measured speed (drive_speed)
        else:
            servo_targets(vu[b, :, 0], target[b], dt, ctrl[b], qpos[b], index, cars, b, ref, applied)
        for i in range(n):
            vu[b, i, 0] = applied[i, 0]
            target[b, i] = applied[i, 1]


@numba.njit(cache=CACHE)
def open_loop_servo_step(active, qpos, ctrl, v, beta, dt, index, cars, vu, held, target):
    """One open-loop control period of every active simulation ``b``: the inputs ``v`` (B, N) [1/s]
    and steering targets ``beta`` (B, N) [rad] through :func:`servo_targets` into ``ctrl[b]`` (the
    same wheel-speed, steering and rate limits as the law's commands; no drive feedforward: the
    cars' ``drive_lead`` is 0 in open loop).

    Outputs: ``vu`` (B, N, 2) the applied v and u = (new − previous applied target)/``dt``;
    ``held`` (B, N) the previous applied target (the ideal steering angle at this instant);
    ``target`` (B, N), on entry the previous applied target, on return the new one. ``index``,
    ``cars``: the bundles or plain tuples of their fields (:mod:`.bundles`). Reference:
    :func:`carform_mj.world.apply_inputs` of each simulation.
    """
    index, cars = MjIndex(*index), Cars(*cars)
    n = v.shape[1]
    no_accel = np.zeros(n)
    applied = np.empty((n, 2))
    for b in range(qpos.shape[0]):
        if not active[b]:
            continue
        servo_targets(v[b], beta[b], dt, ctrl[b], qpos[b], index, cars, b, no_accel, applied)
        for i in range(n):
            held[b, i] = target[b, i]
            vu[b, i, 0] = applied[i, 0]
            vu[b, i, 1] = (applied[i, 1] - target[b, i]) / dt
            target[b, i] = applied[i, 1]
