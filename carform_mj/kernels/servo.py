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

from .cache import CACHE
from .control import control_step, escape_robots
from .geometry import ackermann_beta
from .readout import measure_qpos, measure_speed


@numba.njit(cache=CACHE)
def servo_targets(v, beta_cmd, dt, ctrl, qpos, steer_actuator, steer_qpos, wheel_actuator, wheel_xy,
                   wheel_steer, driven, l1, l3, r, steer_limit, max_steer_rate, max_wheel_speed, ackermann,
                   lead, accel, ref_accel, applied):  # fmt: skip
    """The body of :func:`apply_inputs`, compiled: it runs every control period, and on a few robots
    numpy's per-call overhead was as large as the MuJoCo steps between two periods.

    The Ackermann relations are those of :func:`carform_mj.kinematics.ackermann_angles` and
    :func:`~carform_mj.kinematics.ackermann_beta`, written for scalars (tested equal). ``lead``,
    ``accel``, ``ref_accel`` (N,): the drive feedforward (:func:`drive_feedforward`; ``lead`` 0:
    none) of the rate of change of speed ``ref_accel`` [m/s²] that the reference asks.
    """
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
        for w in range(nw):
            ctrl[wheel_actuator[i, w]] = rates[w] * vi
            if lead[i] > 0.0 and driven[i, w]:
                # The reference's speed change, at this wheel's share of the front wheel's speed.
                wheel_accel = rates[w] * r[i] / l3[i] * ref_accel[i]
                ctrl[wheel_actuator[i, w]] += drive_feedforward(wheel_accel, lead[i], accel[i])
        applied[i, 0] = vi
        applied[i, 1] = target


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
def physics_control_step(active, qpos, ctrl, state, held, m_tab, md_tab, tk, p, indptr, nbr, off, marching,
                         leader, internal, ff_paper, net, ext, noise, measured, dt, free_qpos, steer_qpos,
                         steer_actuator, wheel_actuator, wheel_steer, wheel_xy, driven, l1, l3, e, r,
                         steer_limit, max_steer_rate, max_wheel_speed, ackermann, lead, accel, scratch,
                         applied, ref, pose, alpha, vu, target, qvel, free_dof, speed,
                         md_prev, blocked):  # fmt: skip
    """One control period of every active simulation ``b``: the whole controller, compiled.

    From ``qpos[b]`` (nq,) alone: the measured pose (:func:`carform_mj.world.pose_from_qpos`) and α
    (:func:`carform_mj.world.alpha_from_qpos`, or with ``internal`` the point of the pose with the
    anti-windup state as β), the law (:func:`control_step`) with m, ṁ =
    ``m_tab[b, tk]``, ``md_tab[b, tk]``, one explicit-Euler step of eq. (19) over ``dt`` (the
    anti-windup ``state`` (B, N) is updated in place, ``held`` keeps the state the command was
    computed from), and the servo targets written to ``ctrl[b]``
    (:func:`carform_mj.world.apply_inputs`). Outputs: ``vu`` (B, N, 2) with the applied v,
    ``target`` (B, N) the applied steering target. With ``speed`` (B, N) (the saturation-aware law)
    each car's v is first measured from ``qvel`` (B, nv) (:func:`measure_speed`). ``lead``, ``accel``
    (B, N): the drive feedforward of :func:`drive_feedforward` (``lead`` 0: none) of the reference's
    speed change :func:`reference_accel` (marching only), from ṁ now and ``md_prev`` (B, 2), ṁ one
    period before (NaN at the start; updated here); ``ref`` (N,) is a work array. With ``speed``,
    ``blocked`` (B, N, 2) is each car's :func:`blocked_escape` state (timer, direction; zero at the
    start; updated here). One body for one simulation and for a batch, which is why the two agree
    bit for bit.
    """
    n = free_qpos.shape[0]
    if not measured:
        measure_qpos(active, qpos, state, internal, free_qpos, steer_qpos, l1, l3, e, steer_limit, ackermann,
                     pose, alpha)  # fmt: skip
    for b in range(qpos.shape[0]):
        if not active[b]:
            continue
        if speed is not None:
            measure_speed(qvel[b], free_dof, pose[b], l3[b], speed[b])
        a_ref = reference_accel(md_tab[b, tk], md_prev[b], dt) if marching else 0.0
        md_prev[b, 0], md_prev[b, 1] = md_tab[b, tk, 0], md_tab[b, tk, 1]
        for i in range(n):
            ref[i] = a_ref
        control_step(b, pose, alpha, state, m_tab, md_tab, b, tk, p, indptr, nbr, off, marching, leader,
                     internal, ff_paper, net, ext, noise, dt, scratch, vu, held, target, speed)  # fmt: skip
        if speed is not None:  # the saturation-aware law: a car held by another backs off
            escape_robots(vu[b], speed[b], l3[b], p, b, blocked[b], dt)
        servo_targets(vu[b, :, 0], target[b], dt, ctrl[b], qpos[b], steer_actuator, steer_qpos,
                      wheel_actuator, wheel_xy[b], wheel_steer, driven[b], l1[b], l3[b], r[b], steer_limit[b],
                      max_steer_rate[b], max_wheel_speed[b], ackermann, lead[b], accel[b], ref,
                      applied)  # fmt: skip
        for i in range(n):
            vu[b, i, 0] = applied[i, 0]
            target[b, i] = applied[i, 1]


@numba.njit(cache=CACHE)
def open_loop_servo_step(active, qpos, ctrl, v, beta, dt, steer_actuator, steer_qpos, wheel_actuator,
                         wheel_xy, wheel_steer, driven, l1, l3, r, steer_limit, max_steer_rate,
                         max_wheel_speed, ackermann, applied, vu, held, target):  # fmt: skip
    """One open-loop control period of every active simulation ``b``: the inputs ``v`` (B, N) [1/s]
    and steering targets ``beta`` (B, N) [rad] through :func:`servo_targets` into ``ctrl[b]`` (the
    same wheel-speed, steering and rate limits as the law's commands).

    Outputs: ``vu`` (B, N, 2) the applied v and u = (new − previous applied target)/``dt``;
    ``held`` (B, N) the previous applied target (the ideal steering angle at this instant);
    ``target`` (B, N), on entry the previous applied target, on return the new one.
    Reference: :func:`carform_mj.world.apply_inputs` of each simulation.
    """
    n = v.shape[1]
    no_lead = np.zeros(n)  # open loop drives the plain servos (no drive feedforward)
    for b in range(qpos.shape[0]):
        if not active[b]:
            continue
        servo_targets(v[b], beta[b], dt, ctrl[b], qpos[b], steer_actuator, steer_qpos, wheel_actuator,
                      wheel_xy[b], wheel_steer, driven[b], l1[b], l3[b], r[b], steer_limit[b],
                      max_steer_rate[b], max_wheel_speed[b], ackermann, no_lead, no_lead, no_lead,
                      applied)  # fmt: skip
        for i in range(n):
            held[b, i] = target[b, i]
            vu[b, i, 0] = applied[i, 0]
            vu[b, i, 1] = (applied[i, 1] - target[b, i]) / dt
            target[b, i] = applied[i, 1]
