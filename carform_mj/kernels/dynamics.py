"""The actuated backend's dynamic body (``[physics] tyre = "slip"``,
:mod:`carform_mj.dynamics`): the car as a planar rigid body on slip tyres, its tyres, rates and
one step (:func:`dynamic_step`). Its table's rows are ``D_*``, its state's columns ``X_*``
(:mod:`.layout`). Numpy references in :mod:`carform_mj.dynamics`.
"""

from __future__ import annotations

import math

import numba

from .cache import CACHE
from .contacts import chassis_contacts
from .geometry import knuckle_angle
from .layout import (
    A_L1,
    A_L3,
    A_RADIUS,
    A_STEER_FORCE,
    A_STEER_INERTIA,
    A_STEER_KP,
    A_STEER_KV,
    D_BOX_HEIGHT,
    D_CG_HEIGHT,
    D_CG_X,
    D_CG_Y,
    D_FRICTION,
    D_MASS,
    D_STIFFNESS,
    D_YAW_INERTIA,
    X_AX,
    X_AY,
    X_BETA,
    X_BETA_RATE,
    X_R,
    X_SPIN,
    X_THETA,
    X_U,
    X_W,
    X_X,
    X_Y,
)
from .tyres import TYRE_MIN_LAMBDA, dugoff, tyre_deflection


@numba.njit(cache=CACHE)
def dynamic_tyres(b, x, act, dyn, h, force):
    """The slip tyres of entry ``b``'s dynamic body for one step of ``h`` [s]: advance every wheel's
    carcass deflection in ``x`` (N, DYN_BASE + 3W) and write its force into ``force`` (N, W, 3):
    ``(F_x, F_y)`` in the chassis frame and ``F_long`` along the wheel [N]; then ``x[:, X_AX:X_AY+1]``
    gets ΣF/M, the centre of mass's acceleration that sets the next step's loads.

    As :func:`slip_tyre_forces` does in MuJoCo: the wheel centre's velocity (chassis frame, from the
    centre of mass's ``(X_U, X_W)`` and the yaw rate), its components along and across the wheel's
    knuckle angle (:func:`knuckle_angle`), the slip velocities ``(ω·r − v_long, −v_lat)``, the
    relaxed deflection (:func:`tyre_deflection`) and Dugoff's force (:func:`dugoff`). The load of
    each wheel is ``dyn.load_map[b, i, w] · (1, a_x, a_y)``, clipped at 0: the static load and the
    quasi-static load transfer of the last step's acceleration (the MuJoCo tyre also reads the load
    of the step before). ``act``: the :class:`~carform_mj.kernels.Actuation`; ``dyn``: the
    :class:`~carform_mj.kernels.DynamicBody`. :func:`carform_mj.dynamics.tyre_step` is the numpy
    reference."""
    a, wheel_xy, wheel_steer, ackermann = act.table, act.wheel_xy, act.wheel_steer, act.ackermann
    load_map, relaxation = dyn.load_map, dyn.relaxation
    table = dyn.table
    nw = wheel_xy.shape[2]
    for i in range(x.shape[0]):
        mass, cx, cy = table[D_MASS, b, i], table[D_CG_X, b, i], table[D_CG_Y, b, i]
        c_s, mu = table[D_STIFFNESS, b, i], table[D_FRICTION, b, i]
        limit = relaxation / (2.0 * c_s * TYRE_MIN_LAMBDA)
        beta, u, w, r = x[i, X_BETA], x[i, X_U], x[i, X_W], x[i, X_R]
        ax, ay = x[i, X_AX], x[i, X_AY]
        fx_sum = fy_sum = 0.0
        for k in range(nw):
            px, py = wheel_xy[b, i, k, 0], wheel_xy[b, i, k, 1]
            vx, vy = u - r * (py - cy), w + r * (px - cx)
            delta = knuckle_angle(beta, wheel_steer[k], a[A_L1, b, i], a[A_L3, b, i], ackermann)
            c, s = math.cos(delta), math.sin(delta)
            v_long, v_lat = vx * c + vy * s, -vx * s + vy * c
            slip_x = x[i, X_SPIN + k] * a[A_RADIUS, b, i] - v_long
            col_x, col_y = X_SPIN + nw + k, X_SPIN + 2 * nw + k
            ux, uy, size = tyre_deflection(x[i, col_x], x[i, col_y], slip_x, -v_lat, v_long, relaxation, h,
                                           limit)  # fmt: skip
            x[i, col_x], x[i, col_y] = ux, uy
            load = max(load_map[b, i, k, 0] + load_map[b, i, k, 1] * ax + load_map[b, i, k, 2] * ay, 0.0)
            f_long = f_lat = 0.0
            if size > 0.0 and load > 0.0:
                f_long, f_lat = dugoff(ux, uy, size, load, c_s, mu, relaxation)
            fx, fy = f_long * c - f_lat * s, f_long * s + f_lat * c
            force[i, k, 0], force[i, k, 1], force[i, k, 2] = fx, fy, f_long
            fx_sum += fx
            fy_sum += fy
        x[i, X_AX], x[i, X_AY] = fx_sum / mass, fy_sum / mass


@numba.njit(cache=CACHE)
def dynamic_rates(x, b, cmd, act, dyn, force, contact, rate):
    """Rates ``rate`` (N, DYN_BASE + 3W) of entry ``b``'s dynamic body ``x`` under the held servo
    targets ``cmd`` (:class:`~carform_mj.kernels.Commands`), the step's tyre forces ``force``
    (N, W, 3) (:func:`dynamic_tyres`) and chassis contact forces ``contact`` (N, 3)
    (:func:`chassis_contacts`).

    The planar rigid body (mass M, yaw inertia I_z about the centre of mass c, chassis frame):
    ``M·(u̇ − r·w) = ΣF_x``, ``M·(ẇ + r·u) = ΣF_y``, ``I_z·ṙ = Σ (p − c) × F``; the pose moves with
    the rear-axle origin's velocity ``(u + r·c_y, w − r·c_x)``; the steering servo as in
    :func:`actuated_rates`; each wheel's spin ``J_w·ω̇ = clip(kv·(ω* − ω), ±F_w) − d_w·ω − r·F_long``
    (``dyn.spin`` (2, B, N, W): J_w [kg·m²], the joint damping d_w [N·m·s/rad]). The deflections
    and the stored acceleration do not change here. ``act``: the
    :class:`~carform_mj.kernels.Actuation`; ``dyn``: the :class:`~carform_mj.kernels.DynamicBody`.
    :func:`carform_mj.dynamics.body_rates` is the numpy reference."""
    steer_cmd, wheel_cmd = cmd.steer, cmd.wheel
    a, wheel_kv, wheel_force, wheel_xy = act.table, act.wheel_kv, act.wheel_force, act.wheel_xy
    spin, table = dyn.spin, dyn.table
    nw = wheel_xy.shape[2]
    for i in range(x.shape[0]):
        mass, cx, cy = table[D_MASS, b, i], table[D_CG_X, b, i], table[D_CG_Y, b, i]
        th, beta, beta_rate = x[i, X_THETA], x[i, X_BETA], x[i, X_BETA_RATE]
        u, w, r = x[i, X_U], x[i, X_W], x[i, X_R]
        vx, vy = u + r * cy, w - r * cx  # the rear-axle origin
        ct, st = math.cos(th), math.sin(th)
        rate[i, X_X] = vx * ct - vy * st
        rate[i, X_Y] = vx * st + vy * ct
        rate[i, X_THETA] = r
        rate[i, X_BETA] = beta_rate
        f = a[A_STEER_FORCE, b, i]
        torque = a[A_STEER_KP, b, i] * (steer_cmd[b, i] - beta) - a[A_STEER_KV, b, i] * beta_rate
        rate[i, X_BETA_RATE] = min(max(torque, -f), f) / a[A_STEER_INERTIA, b, i]
        fx_sum, fy_sum, moment = contact[i, 0], contact[i, 1], contact[i, 2]
        for k in range(nw):
            fx, fy = force[i, k, 0], force[i, k, 1]
            fx_sum += fx
            fy_sum += fy
            moment += (wheel_xy[b, i, k, 0] - cx) * fy - (wheel_xy[b, i, k, 1] - cy) * fx
            omega = x[i, X_SPIN + k]
            kv, fw = wheel_kv[b, i, k], wheel_force[b, i, k]
            drive = min(max(kv * (wheel_cmd[b, i, k] - omega), -fw), fw) if kv != 0.0 else 0.0
            torque = drive - spin[1, b, i, k] * omega - a[A_RADIUS, b, i] * force[i, k, 2]
            rate[i, X_SPIN + k] = torque / spin[0, b, i, k]
            rate[i, X_SPIN + nw + k] = 0.0
            rate[i, X_SPIN + 2 * nw + k] = 0.0
        rate[i, X_U] = fx_sum / mass + r * w
        rate[i, X_W] = fy_sum / mass - r * u
        rate[i, X_R] = moment / table[D_YAW_INERTIA, b, i]
        rate[i, X_AX] = 0.0
        rate[i, X_AY] = 0.0


@numba.njit(cache=CACHE)
def dynamic_step(b, xb, h, cmd, act, dyn, pairs, npairs, force, contact, st):
    """One step of ``h`` [s] of entry ``b``'s dynamic body ``xb`` (N, DYN_BASE + 3W) under the held
    commands ``cmd`` (:class:`~carform_mj.kernels.Commands`): the tyres (:func:`dynamic_tyres`) and
    the chassis contacts of the ``npairs`` candidate ``pairs`` (:func:`chassis_contacts`), their
    forces held over the step as MuJoCo holds ``xfrc_applied`` (the stored acceleration, which sets
    the next loads, then includes the contacts', each scaled by ``1 − z_box/h_c``: a force at the
    box's height tilts the car less than one at the floor), then RK4 of :func:`dynamic_rates`; last
    the stored acceleration adds the wheels' spin
    momentum change, ``Σ J_w·ω̇_w·(cos δ_w, sin δ_w)/(M·h_c)``, which the loads carry as the chassis
    would (a wheel that spins down after a crash pushes its moment onto the front wheel). ``act``:
    the :class:`~carform_mj.kernels.Actuation`; ``dyn``: the :class:`~carform_mj.kernels.DynamicBody`;
    ``force`` (N, W, 3), ``contact`` (N, 3) and ``st`` (:class:`~carform_mj.kernels.Stages`,
    (N, DYN_BASE + 3W) each) are work arrays."""
    n, m = xb.shape[0], xb.shape[1]
    table, wheel_xy, wheel_steer, ackermann = dyn.table, act.wheel_xy, act.wheel_steer, act.ackermann
    k1, k2, k3, k4, tmp = st.k1, st.k2, st.k3, st.k4, st.tmp
    dynamic_tyres(b, xb, act, dyn, h, force)
    chassis_contacts(b, xb, table, pairs, npairs, h, force, wheel_xy, contact)
    for i in range(n):  # a contact force acts at the box's height, not the floor's: it tilts the car less
        lever = (1.0 - table[D_BOX_HEIGHT, b, i] / table[D_CG_HEIGHT, b, i]) / table[D_MASS, b, i]
        xb[i, X_AX] += contact[i, 0] * lever
        xb[i, X_AY] += contact[i, 1] * lever
    dynamic_rates(xb, b, cmd, act, dyn, force, contact, k1)
    for i in range(n):
        for d in range(m):
            tmp[i, d] = xb[i, d] + 0.5 * h * k1[i, d]
    dynamic_rates(tmp, b, cmd, act, dyn, force, contact, k2)
    for i in range(n):
        for d in range(m):
            tmp[i, d] = xb[i, d] + 0.5 * h * k2[i, d]
    dynamic_rates(tmp, b, cmd, act, dyn, force, contact, k3)
    for i in range(n):
        for d in range(m):
            tmp[i, d] = xb[i, d] + h * k3[i, d]
    dynamic_rates(tmp, b, cmd, act, dyn, force, contact, k4)
    for i in range(n):
        for d in range(m):
            xb[i, d] += h / 6.0 * (k1[i, d] + 2.0 * k2[i, d] + 2.0 * k3[i, d] + k4[i, d])
    # the wheels' spin momentum: its change is a pitch (and roll) moment the loads carry too
    nw = wheel_xy.shape[2]
    a, spin = act.table, dyn.spin
    for i in range(n):
        scale = 1.0 / (table[D_MASS, b, i] * table[D_CG_HEIGHT, b, i])
        for k in range(nw):
            c = X_SPIN + k
            spin_rate = (k1[i, c] + 2.0 * k2[i, c] + 2.0 * k3[i, c] + k4[i, c]) / 6.0
            delta = knuckle_angle(xb[i, X_BETA], wheel_steer[k], a[A_L1, b, i], a[A_L3, b, i], ackermann)
            torque = spin[0, b, i, k] * spin_rate * scale
            xb[i, X_AX] += torque * math.cos(delta)
            xb[i, X_AY] += torque * math.sin(delta)


@numba.njit(cache=CACHE)
def dynamic_speed(xb, i, l3, cx, cy):
    """Robot ``i``'s measured input v [1/s] of the dynamic body ``xb``, as :func:`measure_speed` reads
    MuJoCo's: the velocity of the point l3 ahead of the rear-axle origin along the heading θ + β, over
    l3 (chassis frame: the origin moves at ``(u + r·c_y, w − r·c_x)``, :func:`dynamic_rates`; ``cx, cy``
    the centre of mass [m])."""
    beta, u, w, r = xb[i, X_BETA], xb[i, X_U], xb[i, X_W], xb[i, X_R]
    return ((u + r * cy) * math.cos(beta) + (w - r * cx + r * l3) * math.sin(beta)) / l3
