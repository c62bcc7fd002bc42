"""The actuated backend (:mod:`carform_mj.backends.actuated`): the law of
:func:`carform_mj.kernels.control_step` at the physics backend's control period on a model car,
the rolling body of eq. (2) behind the servos (:func:`actuated_rates`) or with the slip tyre the
dynamic body (:func:`carform_mj.kernels.dynamic_step`), in one segment per batch entry
(:func:`actuated_segment`). Tables' rows ``A_*`` and ``D_*``, state columns ``X_*``
(:mod:`.layout`). :mod:`carform_mj.actuators` holds the numpy references.
"""

from __future__ import annotations

import math

import numba
import numpy as np

from .cache import CACHE
from .contacts import CONTACT_REACH_SPEED, contact_pairs
from .control import control_step, escape_robots
from .dynamics import dynamic_speed, dynamic_step
from .geometry import alpha_point, knuckle_angle, rolling_rate
from .layout import (
    A_ACCEL,
    A_L1,
    A_L3,
    A_LEAD,
    A_MAX_STEER_RATE,
    A_MAX_WHEEL_SPEED,
    A_RADIUS,
    A_STEER_FORCE,
    A_STEER_INERTIA,
    A_STEER_KP,
    A_STEER_KV,
    A_STEER_LIMIT,
    A_V_INERTIA,
    A_V_TURN,
    ACT_STATE,
    D_CG_X,
    D_CG_Y,
    FB_COMMANDED,
    FB_INTERNAL,
    P_E,
    P_L3,
    P_STEER_LIMIT,
    SCRATCH,
    X_BETA,
    X_BETA_RATE,
    X_THETA,
    X_V,
    X_X,
    X_Y,
)
from .servo import drive_feedforward, reference_accel


@numba.njit(cache=CACHE)
def actuated_rates(x, steer_cmd, wheel_cmd, a, b, wheel_kv, wheel_force, wheel_xy, wheel_steer, ackermann,
                   rate):  # fmt: skip
    """Rates ``rate`` (N, ACT_STATE) of entry ``b``'s state ``x`` (N, ACT_STATE) under held commands.

    Eq. (2) with the actual steering angle β and input v; the steering position servo (MuJoCo's
    ``position`` actuator: ``kp·(target − β) − kv·β̇`` clipped to its force range, on the steering
    inertia); the wheel velocity servos (``kv_w·(ω_w* − ρ_w·v)`` clipped to each one's force range,
    ``ρ_w`` the wheel's no-slip rate per unit v, :func:`rolling_rate`) on the car's rolling inertia
    referred to v, ``J(β) = A_V_INERTIA + A_V_TURN·sin²β`` (a turning car moves its chassis less per
    unit v); Kane's equation for v is ``J(β)·v̇ + ½·J'(β)·β̇·v = Σ ρ_w·τ_w``, so that steering
    exchanges no energy with the rolling motion. ``steer_cmd`` (B, N) the steering target [rad], ``wheel_cmd``
    (B, N, W) the wheel-rate targets [rad/s], both held over the control period;
    ``wheel_kv``/``wheel_force`` (B, N, W) the servos' gains [N·m·s/rad] (0: an undriven wheel) and
    torque limits [N·m]. :func:`carform_mj.actuators.actuated_rates` is the numpy reference.
    """
    for i in range(x.shape[0]):
        th, beta, beta_rate, v = x[i, X_THETA], x[i, X_BETA], x[i, X_BETA_RATE], x[i, X_V]
        l3 = a[A_L3, b, i]
        cb, sb = math.cos(beta), math.sin(beta)
        speed = l3 * cb * v
        rate[i, X_X] = speed * math.cos(th)
        rate[i, X_Y] = speed * math.sin(th)
        rate[i, X_THETA] = sb * v
        rate[i, X_BETA] = beta_rate
        f = a[A_STEER_FORCE, b, i]
        torque = a[A_STEER_KP, b, i] * (steer_cmd[b, i] - beta) - a[A_STEER_KV, b, i] * beta_rate
        rate[i, X_BETA_RATE] = min(max(torque, -f), f) / a[A_STEER_INERTIA, b, i]
        force = 0.0  # generalized force on v: Σ ρ_w·τ_w
        for w in range(wheel_kv.shape[2]):
            kv = wheel_kv[b, i, w]
            if kv == 0.0:
                continue
            delta = knuckle_angle(beta, wheel_steer[w], a[A_L1, b, i], l3, ackermann)
            px, py = wheel_xy[b, i, w, 0], wheel_xy[b, i, w, 1]
            rho = rolling_rate(px, py, delta, cb, sb, l3, a[A_RADIUS, b, i])
            fw = wheel_force[b, i, w]
            force += rho * min(max(kv * (wheel_cmd[b, i, w] - rho * v), -fw), fw)
        turn = a[A_V_TURN, b, i]
        rate[i, X_V] = (force - turn * sb * cb * beta_rate * v) / (a[A_V_INERTIA, b, i] + turn * sb * sb)


@numba.njit(cache=CACHE)
def actuated_targets(b, x, vu, target, steer_cmd, wheel_cmd, a, dt, wheel_kv, wheel_xy, wheel_steer,
                     ackermann, ref_accel):  # fmt: skip
    """The servo targets of entry ``b`` for the law's ``vu[b]`` and ``target[b]`` (the saturated
    steering state): :func:`servo_targets` on the actuated state. The steering target moves from
    the held one (``steer_cmd``) by at most ``max_steer_rate·dt``; every wheel gets its no-slip rate
    at the current β times v, v scaled down so that no driven wheel exceeds ``max_wheel_speed``.
    Writes ``steer_cmd[b]``, ``wheel_cmd[b]``, and the applied v and target into ``vu[b, :, 0]``,
    ``target[b]``. Where ``A_LEAD`` > 0 (the saturation-aware law) each driven wheel's target gets
    the physics backend's drive feedforward (:func:`drive_feedforward`) of the reference's speed
    change ``ref_accel`` [m/s²] (:func:`reference_accel`, the same for every robot), at the wheel's
    share ``ρ·r/l3`` of the front wheel's speed, as :func:`servo_targets` adds it."""
    nw = wheel_cmd.shape[2]
    for i in range(x.shape[1]):
        lim = a[A_STEER_LIMIT, b, i]
        goal = min(max(target[b, i], -lim), lim)
        rate = a[A_MAX_STEER_RATE, b, i]
        if math.isfinite(rate):
            held_goal = steer_cmd[b, i]
            goal = held_goal + min(max(goal - held_goal, -rate * dt), rate * dt)
        steer_cmd[b, i] = goal
        beta = x[b, i, X_BETA]
        cb, sb = math.cos(beta), math.sin(beta)
        l1, l3, r = a[A_L1, b, i], a[A_L3, b, i], a[A_RADIUS, b, i]
        peak = 0.0
        for w in range(nw):
            if wheel_kv[b, i, w] != 0.0:
                delta = knuckle_angle(beta, wheel_steer[w], l1, l3, ackermann)
                px, py = wheel_xy[b, i, w, 0], wheel_xy[b, i, w, 1]
                peak = max(peak, abs(rolling_rate(px, py, delta, cb, sb, l3, r)))
        v = vu[b, i, 0]
        if peak * abs(v) > a[A_MAX_WHEEL_SPEED, b, i]:
            v *= a[A_MAX_WHEEL_SPEED, b, i] / (peak * abs(v))
        for w in range(nw):
            delta = knuckle_angle(beta, wheel_steer[w], l1, l3, ackermann)
            px, py = wheel_xy[b, i, w, 0], wheel_xy[b, i, w, 1]
            rho = rolling_rate(px, py, delta, cb, sb, l3, r)
            omega = rho * v  # [rad/s] the wheel's no-slip rate
            lead = a[A_LEAD, b, i]
            if lead > 0.0 and wheel_kv[b, i, w] != 0.0:  # as servo_targets adds it
                omega += drive_feedforward(rho * r / l3 * ref_accel, lead, a[A_ACCEL, b, i])
            wheel_cmd[b, i, w] = omega
        vu[b, i, 0] = v
        target[b, i] = goal


@numba.njit(cache=CACHE)
def actuated_entry(b, x, state, steer_cmd, wheel_cmd, step0, nsteps, final, h, per_control, every, m_tab,
                   md_tab, k0, p, indptr, nbr, off, marching, leader, internal, ff_paper, ext, a, wheel_kv,
                   wheel_force, wheel_xy, wheel_steer, ackermann, pose, alpha, vu, held, target, speed,
                   md_prev, out_pose, out_held, out_vu, out_target, dyn, spin, load_map,
                   relaxation, blocked):  # fmt: skip
    """Advance entry ``b`` of the actuated closed loop ``nsteps`` RK4 steps of ``h`` from step ``step0``.

    At every step ``g`` that is a multiple of ``per_control`` (the control period ``per_control·h``)
    the law runs as :func:`physics_control_step` runs it: the measured pose and α of the state
    (:func:`measure_qpos`'s rules for the feedback ``internal``), each car's v for the
    saturation-aware law (``speed``, or ``None``), :func:`control_step` with m, ṁ =
    ``m_tab[bm, g // per_control − k0]``, then :func:`actuated_targets` with the drive lead's
    :func:`reference_accel` (marching only) from ṁ now and ``md_prev[b]`` (2,), ṁ one control
    instant before (NaN before the first; updated here, so it carries across segments); the commands are held
    until the next period (the zero-order hold). At every multiple of ``every`` the pose, the
    state the command was computed from, the applied (v, u) and the steering target are recorded
    at row ``g // every``. RK4 then integrates :func:`actuated_rates` under the held commands.
    With ``final`` the step ``step0 + nsteps`` is also controlled and recorded (the run's last sample).

    With ``speed`` (the saturation-aware law) each car's v then passes the physics backend's
    blocked-drive escape (:func:`escape_robots`; ``blocked`` (B, N, 2) its state, updated here).
    With ``dyn`` (``None``: the rolling body, compiled out) the body is the dynamic one of
    :func:`dynamic_step` on the slip tyre (``spin``, ``load_map``, ``relaxation`` L [m]): ``x`` is
    (B, N, DYN_BASE + 3W), and the saturation-aware law's v is :func:`dynamic_speed`.
    """
    n = x.shape[1]
    k1 = np.empty((n, x.shape[2]))
    k2 = np.empty((n, x.shape[2]))
    k3 = np.empty((n, x.shape[2]))
    k4 = np.empty((n, x.shape[2]))
    tmp = np.empty((n, x.shape[2]))
    force = np.empty((n, wheel_xy.shape[2], 3))
    contact = np.zeros((n, 3))
    capacity = 1  # the candidate contact pairs: the dynamic body's only
    if dyn is not None:
        capacity = max(n * (n - 1) // 2, 1)
    pairs = np.empty((capacity, 2), dtype=np.int64)
    npairs = 0
    scratch = np.empty((n, SCRATCH))
    bm = b if m_tab.shape[0] > 1 else 0
    dt = per_control * h
    xb = x[b]
    for s in range(nsteps + 1):
        if s == nsteps and not final:
            break
        g = step0 + s
        if g % per_control == 0:
            for i in range(n):
                for d in range(4):
                    pose[b, i, d] = xb[i, d]
                th, beta = xb[i, X_THETA], xb[i, X_BETA]
                if internal == FB_INTERNAL:
                    beta = state[b, i]
                elif internal == FB_COMMANDED:
                    beta = min(max(state[b, i], -p[P_STEER_LIMIT, b, i]), p[P_STEER_LIMIT, b, i])
                ax, ay = alpha_point(xb[i, X_X], xb[i, X_Y], math.cos(th), math.sin(th), math.cos(beta),
                                     math.sin(beta), p[P_L3, b, i], p[P_E, b, i])  # fmt: skip
                alpha[b, i, 0], alpha[b, i, 1] = ax, ay
                if speed is not None:
                    if dyn is None:
                        speed[b, i] = xb[i, X_V]
                    else:
                        cx, cy = dyn[D_CG_X, b, i], dyn[D_CG_Y, b, i]
                        speed[b, i] = dynamic_speed(xb, i, a[A_L3, b, i], cx, cy)
            tk = g // per_control - k0
            # The drive lead's reference speed change, as physics_control_step takes it: ṁ of the
            # last control instant lives in md_prev[b] across segments (their tables start anew).
            a_ref = reference_accel(md_tab[bm, tk], md_prev[b], dt) if marching else 0.0
            md_prev[b, 0], md_prev[b, 1] = md_tab[bm, tk, 0], md_tab[bm, tk, 1]
            control_step(b, pose, alpha, state, m_tab, md_tab, bm, tk, p, indptr, nbr, off, marching,
                         leader, internal, ff_paper, None, ext, None, dt, scratch, vu, held, target,
                         speed)  # fmt: skip
            if speed is not None:  # the saturation-aware law: a car held by another backs off, as in physics
                escape_robots(vu[b], speed[b], a[A_L3, b], p, b, blocked[b], dt)
            actuated_targets(b, x, vu, target, steer_cmd, wheel_cmd, a, dt, wheel_kv, wheel_xy, wheel_steer,
                             ackermann, a_ref)  # fmt: skip
            if dyn is not None:  # the pairs that could touch before the next period
                npairs = contact_pairs(b, xb, dyn, 2.0 * CONTACT_REACH_SPEED * dt, pairs)
        if g % every == 0:
            row = g // every
            for i in range(n):
                for d in range(4):
                    out_pose[b, row, i, d] = xb[i, d]
                out_held[b, row, i] = held[b, i]
                out_vu[b, row, i, 0] = vu[b, i, 0]
                out_vu[b, row, i, 1] = vu[b, i, 1]
                out_target[b, row, i] = target[b, i]
        if s == nsteps:
            break
        if dyn is not None:
            dynamic_step(b, xb, h, steer_cmd, wheel_cmd, a, dyn, spin, load_map, wheel_kv, wheel_force,
                         wheel_xy, wheel_steer, ackermann, relaxation, pairs, npairs, force, contact, k1, k2,
                         k3, k4, tmp)  # fmt: skip
            continue
        actuated_rates(xb, steer_cmd, wheel_cmd, a, b, wheel_kv, wheel_force, wheel_xy, wheel_steer,
                       ackermann, k1)  # fmt: skip
        for i in range(n):
            for d in range(ACT_STATE):
                tmp[i, d] = xb[i, d] + 0.5 * h * k1[i, d]
        actuated_rates(tmp, steer_cmd, wheel_cmd, a, b, wheel_kv, wheel_force, wheel_xy, wheel_steer,
                       ackermann, k2)  # fmt: skip
        for i in range(n):
            for d in range(ACT_STATE):
                tmp[i, d] = xb[i, d] + 0.5 * h * k2[i, d]
        actuated_rates(tmp, steer_cmd, wheel_cmd, a, b, wheel_kv, wheel_force, wheel_xy, wheel_steer,
                       ackermann, k3)  # fmt: skip
        for i in range(n):
            for d in range(ACT_STATE):
                tmp[i, d] = xb[i, d] + h * k3[i, d]
        actuated_rates(tmp, steer_cmd, wheel_cmd, a, b, wheel_kv, wheel_force, wheel_xy, wheel_steer,
                       ackermann, k4)  # fmt: skip
        for i in range(n):
            for d in range(ACT_STATE):
                xb[i, d] += h / 6.0 * (k1[i, d] + 2.0 * k2[i, d] + 2.0 * k3[i, d] + k4[i, d])


@numba.njit(cache=CACHE, parallel=True)
def actuated_segment(active, x, state, steer_cmd, wheel_cmd, step0, nsteps, final, h, per_control, every,
                     m_tab, md_tab, k0, p, indptr, nbr, off, marching, leader, internal, ff_paper, ext, a,
                     wheel_kv, wheel_force, wheel_xy, wheel_steer, ackermann, pose, alpha, vu, held, target,
                     speed, md_prev, out_pose, out_held, out_vu, out_target, dyn, spin, load_map,
                     relaxation, blocked):  # fmt: skip
    """:func:`actuated_entry` for every active batch entry on numba's thread pool (one thread:
    one after the other). The entries share only read-only inputs and write their own rows, so
    the result is bitwise the same at any thread count."""
    for j in numba.prange(x.shape[0]):
        b = np.int64(j)
        if active[b]:
            actuated_entry(b, x, state, steer_cmd, wheel_cmd, step0, nsteps, final, h, per_control, every,
                           m_tab, md_tab, k0, p, indptr, nbr, off, marching, leader, internal, ff_paper, ext,
                           a, wheel_kv, wheel_force, wheel_xy, wheel_steer, ackermann, pose, alpha, vu, held,
                           target, speed, md_prev, out_pose, out_held, out_vu, out_target, dyn, spin,
                           load_map, relaxation, blocked)  # fmt: skip
