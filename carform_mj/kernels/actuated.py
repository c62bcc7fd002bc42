"""The actuated backend (:mod:`carform_mj.backends.actuated`): the law of
:func:`carform_mj.kernels.control_step` at the physics backend's control period on a model car,
the rolling body of eq. (2) behind the servos (:func:`actuated_rates`) or with the slip tyre the
dynamic body (:func:`carform_mj.kernels.dynamic_step`), in one segment per batch entry
(:func:`actuated_segment`). Tables' rows ``A_*`` and ``D_*``, state columns ``X_*``
(:mod:`.layout`). :mod:`carform_mj.mujoco_car` holds the numpy references.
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
from .integration import rk4_work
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
from .servo import DRIVE_SLIP_GAIN, drive_feedforward, drive_speed, reference_accel


@numba.njit(cache=CACHE)
def actuated_rates(x, b, cmd, act, rate):
    """Rates ``rate`` (N, ACT_STATE) of entry ``b``'s state ``x`` (N, ACT_STATE) under held commands.

    Eq. (2) with the actual steering angle β and input v; the steering position servo (MuJoCo's
    ``position`` actuator: ``kp·(target − β) − kv·β̇`` clipped to its force range, on the steering
    inertia); the wheel velocity servos (``kv_w·(ω_w* − ρ_w·v)`` clipped to each one's force range,
    ``ρ_w`` the wheel's no-slip rate per unit v, :func:`rolling_rate`) on the car's rolling inertia
    referred to v, ``J(β) = A_V_INERTIA + A_V_TURN·sin²β`` (a turning car moves its chassis less per
    unit v); Kane's equation for v is ``J(β)·v̇ + ½·J'(β)·β̇·v = Σ ρ_w·τ_w``, so that steering
    exchanges no energy with the rolling motion. ``cmd`` (:class:`~carform_mj.kernels.Commands`):
    the steering target [rad] and the wheel-rate targets [rad/s], both held over the control
    period; ``act`` (:class:`~carform_mj.kernels.Actuation`): the actuator table and the wheel
    servos' gains (0: an undriven wheel) and torque limits. :func:`carform_mj.mujoco_car.actuated_rates`
    is the numpy reference.
    """
    steer_cmd, wheel_cmd = cmd.steer, cmd.wheel
    a, wheel_kv, wheel_force, wheel_xy = act.table, act.wheel_kv, act.wheel_force, act.wheel_xy
    wheel_steer, ackermann = act.wheel_steer, act.ackermann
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
def actuated_targets(b, x, vu, target, cmd, act, dt, ref_accel, measured=None, slip_gain=0.0):
    """The servo targets of entry ``b`` for the law's ``vu[b]`` and ``target[b]`` (the saturated
    steering state): :func:`servo_targets` on the actuated state ``x`` (B, N, ·). The steering
    target moves from the held one (``cmd.steer``) by at most ``max_steer_rate·dt``; every wheel
    gets its no-slip rate at the current β times v, v scaled down so that no driven wheel exceeds
    ``max_wheel_speed``. Writes ``cmd.steer[b]``, ``cmd.wheel[b]`` (:class:`~carform_mj.kernels.Commands`),
    and the applied v and target into ``vu[b, :, 0]``, ``target[b]``. Where ``A_LEAD`` > 0 (the
    saturation-aware law) each driven wheel's target gets the physics backend's drive feedforward
    (:func:`drive_feedforward`) of the reference's speed change ``ref_accel`` [m/s²]
    (:func:`reference_accel`, the same for every robot), at the wheel's share ``ρ·r/l3`` of the
    front wheel's speed, as :func:`servo_targets` adds it. ``act``: the
    :class:`~carform_mj.kernels.Actuation`. With ``measured`` (N,) each car's measured v [1/s], the
    wheels of those cars turn at :func:`drive_speed` of ``slip_gain`` instead (the dynamic body, as
    physics on the slip tyre)."""
    steer_cmd, wheel_cmd = cmd.steer, cmd.wheel
    a, wheel_kv, wheel_xy = act.table, act.wheel_kv, act.wheel_xy
    wheel_steer, ackermann = act.wheel_steer, act.ackermann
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
        lead = a[A_LEAD, b, i]
        drive = v
        if measured is not None and lead > 0.0:
            drive = drive_speed(v, measured[i], slip_gain)
        for w in range(nw):
            delta = knuckle_angle(beta, wheel_steer[w], l1, l3, ackermann)
            px, py = wheel_xy[b, i, w, 0], wheel_xy[b, i, w, 1]
            rho = rolling_rate(px, py, delta, cb, sb, l3, r)
            omega = rho * drive  # [rad/s] the wheel's no-slip rate
            if lead > 0.0 and wheel_kv[b, i, w] != 0.0:  # as servo_targets adds it
                omega += drive_feedforward(rho * r / l3 * ref_accel, lead, a[A_ACCEL, b, i])
            wheel_cmd[b, i, w] = omega
        vu[b, i, 0] = v
        target[b, i] = goal


@numba.njit(cache=CACHE, inline="always")  # inlined: a call per step is a measurable share of the cheap body
def actuated_step(b, x, h, cmd, act, st):
    """One RK4 step of ``h`` [s] of entry ``b``'s rolling body ``x`` (N, ACT_STATE) in place, under
    the held commands ``cmd``: RK4 of :func:`actuated_rates`, ``st``
    (:class:`~carform_mj.kernels.Stages`) the work arrays. The actuated backend's step, and
    :func:`carform_mj.identify.replay`'s."""
    k1, k2, k3, k4, tmp = st.k1, st.k2, st.k3, st.k4, st.tmp
    n = x.shape[0]
    # the column count a constant: numba unrolls it, and a loop over x.shape[1] slows the cheap body
    actuated_rates(x, b, cmd, act, k1)
    for i in range(n):
        for d in range(ACT_STATE):
            tmp[i, d] = x[i, d] + 0.5 * h * k1[i, d]
    actuated_rates(tmp, b, cmd, act, k2)
    for i in range(n):
        for d in range(ACT_STATE):
            tmp[i, d] = x[i, d] + 0.5 * h * k2[i, d]
    actuated_rates(tmp, b, cmd, act, k3)
    for i in range(n):
        for d in range(ACT_STATE):
            tmp[i, d] = x[i, d] + h * k3[i, d]
    actuated_rates(tmp, b, cmd, act, k4)
    for i in range(n):
        for d in range(ACT_STATE):
            x[i, d] += h / 6.0 * (k1[i, d] + 2.0 * k2[i, d] + 2.0 * k3[i, d] + k4[i, d])


@numba.njit(cache=CACHE)
def actuated_entry(b, seg, laws, extensions, traj, act, dyn, x, cmd, loop, speed, record):
    """Advance entry ``b`` of the actuated closed loop ``seg.nsteps`` RK4 steps of ``seg.h`` from
    step ``seg.step0`` (:class:`~carform_mj.kernels.Segment`).

    At every step ``g`` that is a multiple of ``seg.per_control`` (the control period
    ``per_control·h``) the law runs as :func:`physics_control_step` runs it: the measured pose and
    α of the state into ``loop.pose``, ``loop.alpha`` (:func:`measure_qpos`'s rules for the
    feedback ``laws.feedback``), each car's v for the saturation-aware law (``speed``, or ``None``),
    :func:`control_step` with m, ṁ at row ``g // per_control − seg.k0`` of ``traj``, then
    :func:`actuated_targets` with the drive lead's :func:`reference_accel` (marching only) from ṁ
    now and ``loop.md_prev[b]`` (2,), ṁ one control instant before (NaN before the first; updated
    here, so it carries across segments); the commands ``cmd`` (:class:`~carform_mj.kernels.Commands`)
    are held until the next period (the zero-order hold). At every multiple of ``seg.every`` the
    pose, the state the command was computed from, the applied (v, u) and the steering target are
    recorded at row ``g // every`` of ``record`` (:class:`~carform_mj.kernels.Record`). RK4 then
    integrates the body under the held commands. With ``seg.final`` the step ``step0 + nsteps`` is
    also controlled and recorded (the run's last sample).

    With ``speed`` (the saturation-aware law) each car's v then passes the physics backend's
    blocked-drive escape (:func:`escape_robots`; ``loop.blocked`` (B, N, 3) its state, updated
    here). ``act`` is the :class:`~carform_mj.kernels.Actuation`. ``dyn``: ``None`` (the rolling
    body of :func:`actuated_step`, ``x`` (B, N, ACT_STATE); compiled out) or the
    :class:`~carform_mj.kernels.DynamicBody` of :func:`dynamic_step` on the slip tyre: ``x`` is
    (B, N, DYN_BASE + 3W), and the saturation-aware law's v is :func:`dynamic_speed`.
    """
    step0, nsteps, final, h, every = seg.step0, seg.nsteps, seg.final, seg.h, seg.every
    per_control, k0 = seg.per_control, seg.k0
    p, feedback, marching, a = laws.params, laws.feedback, laws.marching, act.table
    pose, alpha, state, held, target = loop.pose, loop.alpha, loop.state, loop.held, loop.target
    vu = loop.inputs  # (v, u)
    md_tab, md_prev = traj.m_dot, loop.md_prev
    out_pose, out_held, out_vu, out_target = record.pose, record.held, record.inputs, record.target
    if dyn is not None:  # pruned for the rolling body
        dyn_table = dyn.table
    n = x.shape[1]
    st = rk4_work(n, x.shape[2])
    force = np.empty((n, act.wheel_xy.shape[2], 3))
    contact = np.zeros((n, 3))
    capacity = 1  # the candidate contact pairs: the dynamic body's only
    if dyn is not None:
        capacity = max(n * (n - 1) // 2, 1)
    pairs = np.empty((capacity, 2), dtype=np.int64)
    npairs = 0
    scratch = np.empty((n, SCRATCH))
    traj_entry = b if traj.m.shape[0] > 1 else 0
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
                if feedback == FB_INTERNAL:
                    beta = state[b, i]
                elif feedback == FB_COMMANDED:
                    beta = min(max(state[b, i], -p[P_STEER_LIMIT, b, i]), p[P_STEER_LIMIT, b, i])
                ax, ay = alpha_point(xb[i, X_X], xb[i, X_Y], math.cos(th), math.sin(th), math.cos(beta),
                                     math.sin(beta), p[P_L3, b, i], p[P_E, b, i])  # fmt: skip
                alpha[b, i, 0], alpha[b, i, 1] = ax, ay
                if speed is not None:
                    if dyn is None:
                        speed[b, i] = xb[i, X_V]
                    else:
                        cx, cy = dyn_table[D_CG_X, b, i], dyn_table[D_CG_Y, b, i]
                        speed[b, i] = dynamic_speed(xb, i, a[A_L3, b, i], cx, cy)
            traj_step = g // per_control - k0
            # The drive lead's reference speed change, as physics_control_step takes it: ṁ of the
            # last control instant lives in md_prev[b] across segments (their tables start anew).
            a_ref = reference_accel(md_tab[traj_entry, traj_step], md_prev[b], dt) if marching else 0.0
            md_prev[b, 0], md_prev[b, 1] = md_tab[traj_entry, traj_step, 0], md_tab[traj_entry, traj_step, 1]
            control_step(b, laws, extensions, None, traj, traj_entry, traj_step, dt, loop, speed, scratch)
            if speed is not None:  # the saturation-aware law: a car held by another backs off, as in physics
                escape_robots(vu[b], speed[b], a[A_L3, b], p, b, loop.blocked[b], dt)
            if dyn is not None and speed is not None:  # the slip tyre's drive closes on the car's speed
                actuated_targets(b, x, vu, target, cmd, act, dt, a_ref, speed[b], DRIVE_SLIP_GAIN)
            else:
                actuated_targets(b, x, vu, target, cmd, act, dt, a_ref)
            if dyn is not None:  # the pairs that could touch before the next period
                npairs = contact_pairs(b, xb, dyn_table, 2.0 * CONTACT_REACH_SPEED * dt, pairs)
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
            dynamic_step(b, xb, h, cmd, act, dyn, pairs, npairs, force, contact, st)
            continue
        actuated_step(b, xb, h, cmd, act, st)


@numba.njit(cache=CACHE, parallel=True)
def actuated_segment(active, seg, laws, extensions, traj, act, dyn, x, cmd, loop, speed, record):
    """:func:`actuated_entry` for every active batch entry (``active`` ``(B,)`` bool) on numba's
    thread pool (one thread: one after the other). The entries share only read-only inputs and
    write their own rows, so the result is bitwise the same at any thread count."""
    for j in numba.prange(x.shape[0]):
        b = np.int64(j)
        if active[b]:
            actuated_entry(b, seg, laws, extensions, traj, act, dyn, x, cmd, loop, speed, record)
