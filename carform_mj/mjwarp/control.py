"""The physics backend's control period as Warp kernels: read-out, the law, anti-windup, servos.

The Warp port of :func:`carform_mj.kernels.physics_control_step` for the worlds of one MuJoCo Warp
model, in float32 (MuJoCo Warp's ``float``). Two launches per control period (three with a
network channel: :func:`carform_mj.mjwarp.network.exchange` between them), one thread per world
and robot:

1. :func:`measure` reads each car's pose ``(x, y, θ, β)`` and α from ``qpos`` (eq. 6 at the ``alpha``
   site's offset, or of the fed-back steering angle), its measured v from ``qvel`` where the
   saturation-aware law runs, and (robot 0's thread) the reference's speed change d|ṁ|/dt;
2. :func:`command` runs the law of robot i on its own state and its neighbours' α: formation (13) or
   marching (15) with the paper's or the unit feedforward, the avoidance field and the CBF filter of
   every robot within its reach, the saturation-aware law's braking cap, speed and grip bounds,
   shaped field and allocation, the actuator limits, one explicit-Euler step of the anti-windup state
   (19), the blocked-drive escape, then the servo targets: the steering target within its rate
   limit (the Ackermann knuckles), the wheel rates of the applied v within the wheel-speed limit,
   closed on the measured speed on the slip tyre, with the drive lead.

The pose read-out (:func:`pose_from_qpos`), the measured speed (:func:`measure_speed`) and the servo
targets (:func:`servo_targets`) are ``wp.func`` that the environments' input layer
(:mod:`carform_mj.envs.warp_inputs`) shares.

Numpy and numba references: :mod:`carform_mj.control` (the law), :func:`carform_mj.kernels.control_step`,
:func:`carform_mj.kernels.servo_targets`, :func:`carform_mj.kernels.blocked_escape`,
:func:`carform_mj.world.pose_from_qpos`, :func:`carform_mj.world.alpha_from_qpos`; the tests compare
these kernels with the numba step on the same states.

A non-ideal ``[network]`` runs its exchange between the two (:mod:`.network`), and :func:`command`
reads the channel. Not ported (the backend refuses it, :func:`carform_mj.backends.warp.check`): the
open loop. Every argument is a device array so that the period can be
captured once in a CUDA graph: ``clock[0]`` is the period's row of the trajectory tables.

Why one module: it is the port of one numba step, :func:`carform_mj.kernels.physics_control_step`;
its two kernels inline the same ``wp.func`` parts (the read-out, the law's pieces, the servo
targets, which the environments' input layer imports from here too), and :class:`DeviceControl`
holds the arguments they share; apart, a kernel would sit away from the functions it inlines.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING

import numpy as np
import warp as wp

from carform_mj.kernels.layout import (
    FB_COMMANDED,
    FB_INTERNAL,
    P_ALPHA_SPEED,
    P_AWARE,
    P_BLOCK_COMMAND,
    P_BLOCK_DECEL,
    P_BLOCK_RATIO,
    P_BLOCK_TIME,
    P_BRAKE,
    P_CBF_RATE,
    P_E,
    P_ESCAPE_SPEED,
    P_ESCAPE_TIME,
    P_FIELD_STEER,
    P_GAIN,
    P_K,
    P_KS,
    P_L3,
    P_LATERAL,
    P_MAX_RATE,
    P_RADIUS,
    P_REACH,
    P_SAFETY,
    P_STALL,
    P_STEER_LIMIT,
    P_SWIRL,
    P_U_MAX,
    P_V_MAX,
)
from carform_mj.kernels.servo import DRIVE_SLIP_CAP
from carform_mj.mjwarp.network import placeholders

if TYPE_CHECKING:
    from carform_mj.backends.physics import Plant
    from carform_mj.mjwarp.network import DeviceChannel

_FB_INTERNAL = wp.constant(FB_INTERNAL)
_FB_COMMANDED = wp.constant(FB_COMMANDED)
_P_L3, _P_E, _P_STEER_LIMIT = wp.constant(P_L3), wp.constant(P_E), wp.constant(P_STEER_LIMIT)
_P_V_MAX, _P_U_MAX, _P_K, _P_KS = (
    wp.constant(P_V_MAX),
    wp.constant(P_U_MAX),
    wp.constant(P_K),
    wp.constant(P_KS),
)
_P_AWARE, _P_ALPHA_SPEED, _P_LATERAL = (
    wp.constant(P_AWARE),
    wp.constant(P_ALPHA_SPEED),
    wp.constant(P_LATERAL),
)
_P_STALL, _P_BRAKE = wp.constant(P_STALL), wp.constant(P_BRAKE)
_P_BLOCK_COMMAND, _P_BLOCK_RATIO = wp.constant(P_BLOCK_COMMAND), wp.constant(P_BLOCK_RATIO)
_P_BLOCK_TIME, _P_ESCAPE_TIME = wp.constant(P_BLOCK_TIME), wp.constant(P_ESCAPE_TIME)
_P_ESCAPE_SPEED, _P_BLOCK_DECEL = wp.constant(P_ESCAPE_SPEED), wp.constant(P_BLOCK_DECEL)
_DRIVE_SLIP_CAP = wp.constant(DRIVE_SLIP_CAP)
_P_GAIN, _P_CBF_RATE = wp.constant(P_GAIN), wp.constant(P_CBF_RATE)
_P_FIELD_STEER = wp.constant(P_FIELD_STEER)
_P_RADIUS, _P_SAFETY, _P_REACH = wp.constant(P_RADIUS), wp.constant(P_SAFETY), wp.constant(P_REACH)
_P_SWIRL, _P_MAX_RATE = wp.constant(P_SWIRL), wp.constant(P_MAX_RATE)
_QP_TOL = wp.constant(1e-5)  # the CBF filter's feasibility tolerance, relative (see _cbf_filter)


@wp.func
def sat(x: float, limit: float) -> float:
    """``x`` clipped to ±``limit``."""
    return wp.min(wp.max(x, -limit), limit)


@wp.func
def hypot(x: float, y: float) -> float:
    """√(x² + y²)."""
    return wp.sqrt(x * x + y * y)


@wp.func
def ackermann_beta(left: float, right: float, l1: float, l3: float) -> float:
    """The car's steering angle from its two knuckle angles (:func:`carform_mj.carmodel.ackermann_beta`)."""
    from_left = wp.atan2(l3 * wp.sin(left), l3 * wp.cos(left) + l1 * wp.sin(left))
    from_right = wp.atan2(l3 * wp.sin(right), l3 * wp.cos(right) - l1 * wp.sin(right))
    return 0.5 * (from_left + from_right)


@wp.func
def _speed_bound(l3: float, sin_beta: float, alpha_speed: float, lateral: float) -> float:
    """:func:`carform_mj.kernels.speed_bound`: the bound on |α̇| [m/s] (0: none)."""
    bound = alpha_speed
    if lateral > 0.0 and sin_beta != 0.0:
        grip = l3 * wp.sqrt(lateral / (l3 * wp.abs(sin_beta)))
        if bound <= 0.0:
            bound = grip
        else:
            bound = wp.min(bound, grip)
    return bound


@wp.func
def _avoidance_field(alpha: wp.array3d(dtype=float), p: wp.array3d(dtype=float), w: int, i: int) -> wp.vec2:
    """Robot i's avoidance field (:func:`carform_mj.kernels.avoidance_field`) from the α of every
    robot within its reach, in increasing j (the numba kernel's order; it finds them on a grid from
    64 robots on, with the same terms in the same order), turned by the swirl, bounded."""
    big = p[_P_RADIUS, w, i] * p[_P_RADIUS, w, i]
    small = p[_P_SAFETY, w, i] * p[_P_SAFETY, w, i]
    reach = p[_P_REACH, w, i] * p[_P_REACH, w, i]
    px = float(0.0)
    py = float(0.0)
    for j in range(alpha.shape[1]):
        dx = alpha[w, i, 0] - alpha[w, j, 0]
        dy = alpha[w, i, 1] - alpha[w, j, 1]
        d2 = dx * dx + dy * dy
        if j != i and d2 < reach:
            den = wp.max(d2 - small, 1e-3 * (big - small))
            coef = 4.0 * (big - d2) * (big - small) / (den * den * den)
            px += coef * dx
            py += coef * dy
    swirl, gain = p[_P_SWIRL, w, i], p[_P_GAIN, w, i]
    cs = float(1.0)
    sn = swirl  # cos, sin of ±0 exactly
    if swirl != 0.0:
        cs = wp.cos(swirl)
        sn = wp.sin(swirl)
    rx = gain * (cs * px - sn * py)
    ry = gain * (sn * px + cs * py)
    bound = p[_P_MAX_RATE, w, i]
    norm = hypot(rx, ry)
    if norm > bound:
        rx *= bound / norm
        ry *= bound / norm
    return wp.vec2(rx, ry)


@wp.func
def _qp_worst(cbf: wp.array4d(dtype=float), w: int, i: int, m: int, x: float, y: float) -> float:
    out = float(-wp.inf)
    for q in range(m):
        out = wp.max(out, cbf[w, i, q, 2] - cbf[w, i, q, 0] * x - cbf[w, i, q, 1] * y)
    return out


@wp.func
def _cbf_filter(
    alpha: wp.array3d(dtype=float), p: wp.array3d(dtype=float), w: int, i: int, ax: float, ay: float,
    cbf: wp.array4d(dtype=float),
) -> wp.vec2:  # fmt: skip
    """Robot i's α̇ through the CBF filter (:func:`carform_mj.kernels.cbf_filter`): one constraint
    row per robot within reach in ``cbf[w, i]`` ``(N, 3)``, then the 2-D QP by enumerating its active
    sets in :func:`carform_mj.kernels.qp2`'s order. Its feasibility tolerance is float32's: 1e-5 of
    the rows' scale (float64's 1e-12 is below float32's rounding of the same products)."""
    small = p[_P_SAFETY, w, i] * p[_P_SAFETY, w, i]
    reach = p[_P_REACH, w, i] * p[_P_REACH, w, i]
    rate = p[_P_CBF_RATE, w, i]
    m = int(0)
    scale = float(1.0)
    for j in range(alpha.shape[1]):
        dx = alpha[w, i, 0] - alpha[w, j, 0]
        dy = alpha[w, i, 1] - alpha[w, j, 1]
        d2 = dx * dx + dy * dy
        if j != i and d2 < reach:
            cbf[w, i, m, 0] = 2.0 * dx
            cbf[w, i, m, 1] = 2.0 * dy
            cbf[w, i, m, 2] = -0.5 * rate * (d2 - small)
            scale = wp.max(scale, wp.max(wp.abs(2.0 * dx), wp.max(wp.abs(2.0 * dy), wp.abs(cbf[w, i, m, 2]))))
            m += 1
    tol = _QP_TOL * scale
    if m == 0 or _qp_worst(cbf, w, i, m, ax, ay) <= tol:  # no active constraint: α̇ itself
        return wp.vec2(ax, ay)
    # One assignment per name: Warp does not carry a tuple assignment's targets through a loop.
    bx = float(ax)
    by = float(ay)
    best = float(wp.inf)
    lx = float(ax)
    ly = float(ay)
    least = float(wp.inf)
    for k in range(m + m * (m - 1) // 2):
        x = float(0.0)
        y = float(0.0)
        ok = bool(True)
        if k < m:  # the projection onto constraint line k
            a0, a1, c0 = cbf[w, i, k, 0], cbf[w, i, k, 1], cbf[w, i, k, 2]
            nn = a0 * a0 + a1 * a1
            if nn > 0.0:
                t = (c0 - a0 * ax - a1 * ay) / nn
                x = ax + t * a0
                y = ay + t * a1
            else:
                ok = False
        else:  # the vertex of constraint lines (q, r)
            idx = k - m
            q = int(0)
            while idx >= m - 1 - q:
                idx -= m - 1 - q
                q += 1
            r = q + 1 + idx
            a0, a1, c0 = cbf[w, i, q, 0], cbf[w, i, q, 1], cbf[w, i, q, 2]
            b0, b1, c1 = cbf[w, i, r, 0], cbf[w, i, r, 1], cbf[w, i, r, 2]
            det = a0 * b1 - a1 * b0
            if wp.abs(det) > 1e-12 * scale * scale:
                x = (c0 * b1 - a1 * c1) / det
                y = (a0 * c1 - c0 * b0) / det
            else:
                ok = False
        if ok:
            worst = _qp_worst(cbf, w, i, m, x, y)
            cost = (x - ax) * (x - ax) + (y - ay) * (y - ay)
            if worst <= tol and cost < best:
                bx = x
                by = y
                best = cost
            if worst < least:
                lx = x
                ly = y
                least = worst
    if best < wp.inf:
        return wp.vec2(bx, by)
    return wp.vec2(lx, ly)


@wp.func
def beta_from_qpos(
    qpos: wp.array2d(dtype=float), w: int, steer_qpos: wp.array2d(dtype=int), i: int, ackermann: int,
    l1: float, l3: float,
) -> float:  # fmt: skip
    """Robot i's measured steering angle β [rad] in world w: its steering joint's, or the Ackermann
    knuckles' (:func:`ackermann_beta`)."""
    if ackermann != 0:
        return ackermann_beta(qpos[w, steer_qpos[i, 0]], qpos[w, steer_qpos[i, 1]], l1, l3)
    return qpos[w, steer_qpos[i, 0]]


@wp.func
def pose_from_qpos(
    qpos: wp.array2d(dtype=float), w: int, free_qpos: wp.array(dtype=int), steer_qpos: wp.array2d(dtype=int),
    i: int, ackermann: int, l1: float, l3: float,
) -> wp.vec4:  # fmt: skip
    """Robot i's pose ``(x, y, θ, β)`` [m, m, rad, rad] in world w
    (:func:`carform_mj.kernels.poses_from_qpos`): the yaw of its free joint's quaternion (exact for
    any norm) and :func:`beta_from_qpos`."""
    a = free_qpos[i]
    qw, qx, qy, qz = qpos[w, a + 3], qpos[w, a + 4], qpos[w, a + 5], qpos[w, a + 6]
    th = wp.atan2(2.0 * (qw * qz + qx * qy), qw * qw + qx * qx - qy * qy - qz * qz)
    beta = beta_from_qpos(qpos, w, steer_qpos, i, ackermann, l1, l3)
    return wp.vec4(qpos[w, a], qpos[w, a + 1], th, beta)


@wp.func
def measure_speed(qvel: wp.array2d(dtype=float), w: int, d: int, th: float, beta: float, l3: float) -> float:
    """The measured v [1/s] of the car whose free joint's dofs start at ``d``, at heading θ and steering
    β [rad] (:func:`carform_mj.kernels.measure_speed`): its front wheel's centre along the wheel's
    heading θ + β, over l3 (eq. 2)."""
    yaw_rate = qvel[w, d + 5]
    fx = qvel[w, d] - yaw_rate * l3 * wp.sin(th)
    fy = qvel[w, d + 1] + yaw_rate * l3 * wp.cos(th)
    return (fx * wp.cos(th + beta) + fy * wp.sin(th + beta)) / l3


@wp.kernel
def measure(
    active: wp.array(dtype=int),
    qpos: wp.array2d(dtype=float),
    qvel: wp.array2d(dtype=float),
    free_qpos: wp.array(dtype=int),
    free_dof: wp.array(dtype=int),
    steer_qpos: wp.array2d(dtype=int),
    ackermann: int,
    feedback: int,
    marching: int,
    use_speed: int,
    l1: wp.array2d(dtype=float),
    l3: wp.array2d(dtype=float),
    e: wp.array2d(dtype=float),
    steer_limit: wp.array2d(dtype=float),
    state: wp.array2d(dtype=float),
    md_tab: wp.array3d(dtype=float),
    clock: wp.array(dtype=int),
    dt: float,
    pose: wp.array3d(dtype=float),
    alpha: wp.array3d(dtype=float),
    speed: wp.array2d(dtype=float),
    md_prev: wp.array2d(dtype=float),
    ref_accel: wp.array(dtype=float),
):
    """Robot i of world w: its pose ``(W, N, 4)``, α ``(W, N, 2)`` and (``use_speed``) measured v
    ``(W, N)`` [1/s]; robot 0 also the reference's speed change ``ref_accel`` ``(W,)`` [m/s²] from
    ṁ now (row ``clock[0]`` of ``md_tab`` ``(W, T, 2)``) and one period before (``md_prev``, NaN at
    the start; updated). Launch ``dim=(W, N)``."""
    w, i = wp.tid()
    if active[w] == 0:
        return
    a = free_qpos[i]
    xytb = pose_from_qpos(qpos, w, free_qpos, steer_qpos, i, ackermann, l1[w, i], l3[w, i])
    th, beta = xytb[2], xytb[3]
    pose[w, i, 0] = xytb[0]
    pose[w, i, 1] = xytb[1]
    pose[w, i, 2] = th
    pose[w, i, 3] = beta
    ax = float(0.0)
    ay = float(0.0)
    if feedback != 0:  # α of the pose with the fed-back steering angle (eq. 6)
        s = float(state[w, i])
        if feedback == _FB_COMMANDED:
            s = sat(s, steer_limit[w, i])
        ct, st = wp.cos(th), wp.sin(th)
        cb, sb = wp.cos(s), wp.sin(s)
        ax = qpos[w, a] + l3[w, i] * ct + e[w, i] * (ct * cb - st * sb)
        ay = qpos[w, a + 1] + l3[w, i] * st + e[w, i] * (st * cb + ct * sb)
    else:  # the alpha site: (l3 + e cos β, e sin β) in the chassis frame (Ackermann: l3, then e along θ + β)
        qw, qx, qy, qz = (
            float(qpos[w, a + 3]),
            float(qpos[w, a + 4]),
            float(qpos[w, a + 5]),
            float(qpos[w, a + 6]),
        )
        norm = wp.sqrt(qw * qw + qx * qx + qy * qy + qz * qz)
        qw, qx, qy, qz = qw / norm, qx / norm, qy / norm, qz / norm
        r00 = 1.0 - 2.0 * (qy * qy + qz * qz)
        r01 = 2.0 * (qx * qy - qw * qz)
        r10 = 2.0 * (qx * qy + qw * qz)
        r11 = 1.0 - 2.0 * (qx * qx + qz * qz)
        vx = float(l3[w, i])
        vy = float(0.0)
        if ackermann == 0:
            vx = l3[w, i] + e[w, i] * wp.cos(beta)
            vy = e[w, i] * wp.sin(beta)
        ax = qpos[w, a] + r00 * vx + r01 * vy
        ay = qpos[w, a + 1] + r10 * vx + r11 * vy
        if ackermann != 0:
            ax += e[w, i] * wp.cos(th + beta)
            ay += e[w, i] * wp.sin(th + beta)
    alpha[w, i, 0] = ax
    alpha[w, i, 1] = ay
    if use_speed != 0:
        speed[w, i] = measure_speed(qvel, w, free_dof[i], th, beta, l3[w, i])
    if i == 0:
        k = clock[0]
        ref = float(0.0)
        if marching != 0 and md_prev[w, 0] == md_prev[w, 0]:  # NaN before the first period
            now = hypot(md_tab[w, k, 0], md_tab[w, k, 1])
            ref = (now - hypot(md_prev[w, 0], md_prev[w, 1])) / dt
        ref_accel[w] = ref
        md_prev[w, 0] = md_tab[w, k, 0]
        md_prev[w, 1] = md_tab[w, k, 1]


@wp.func
def _aware_inputs(
    v: float, u: float, ax: float, ay: float, c: float, s: float, sb: float, l3: float, e: float,
    side: float, speed: float, stall: float,
):  # fmt: skip
    """:func:`carform_mj.kernels.aware_inputs`: ``(v, u)``."""
    if speed == speed:  # measured: the steering corrects α's normal motion for it
        u = (-s * ax + c * ay) / e - sb * speed
    if u * side > 0.0:  # at the limit and pushing further: the wheel holds, v moves α along g
        gx = l3 * c - e * sb * s
        gy = l3 * s + e * sb * c
        v = (gx * ax + gy * ay) / (gx * gx + gy * gy)
        u = 0.0
        creep = stall * hypot(ax, ay) / l3
        if wp.abs(v) < creep:
            v = creep
    return v, u


@wp.func
def _wheel_rate(
    qpos: wp.array2d(dtype=float), w: int, i: int, c: int, wh: int, wheel_xy: wp.array4d(dtype=float),
    wheel_steer: wp.array(dtype=int), steer_qpos: wp.array2d(dtype=int), l3: float, sb: float, cb: float,
    r: float,
) -> float:  # fmt: skip
    """Wheel ``wh``'s no-slip rate per unit v [rad/s per 1/s] at the measured β (``sb``, ``cb``) of
    robot i in world w, the car of row c."""
    px, py = wheel_xy[c, i, wh, 0], wheel_xy[c, i, wh, 1]
    vx = l3 * cb - py * sb
    vy = px * sb
    delta = float(0.0)
    if wheel_steer[wh] >= 0:
        delta = qpos[w, steer_qpos[i, wheel_steer[wh]]]
    return (vx * wp.cos(delta) + vy * wp.sin(delta)) / r


@wp.func
def servo_targets(
    qpos: wp.array2d(dtype=float), ctrl: wp.array2d(dtype=float), w: int, i: int, c: int, v: float,
    beta_cmd: float, dt: float, closed: int, measured: float, ref_accel: float,
    steer_actuator: wp.array2d(dtype=int), steer_qpos: wp.array2d(dtype=int),
    wheel_actuator: wp.array2d(dtype=int), wheel_steer: wp.array(dtype=int), ackermann: int,
    l1: wp.array2d(dtype=float), l3: wp.array2d(dtype=float), steer_limit: wp.array2d(dtype=float),
    radius: wp.array2d(dtype=float), max_steer_rate: wp.array2d(dtype=float),
    max_wheel_speed: wp.array2d(dtype=float), wheel_xy: wp.array4d(dtype=float),
    driven: wp.array3d(dtype=int), drive_lead: wp.array2d(dtype=float), drive_accel: wp.array2d(dtype=float),
    drive_slip: wp.array2d(dtype=float),
) -> wp.vec2:  # fmt: skip
    """Robot i's servo targets in world w (:func:`carform_mj.kernels.servo_targets`), its car's
    geometry and limits at row c of the cars' ``(C, N, ...)`` arrays (c = w: one car per world; 0:
    every world has the same cars).

    The steering target sat(``beta_cmd``) within the car's steering limit [rad], moved at most
    ``max_steer_rate``·``dt`` from the previous target in ``ctrl[w]`` (the Ackermann knuckles: their
    angles and their β); every wheel's no-slip rate of v [1/s] at the steering measured in
    ``qpos[w]``, v scaled down where a driven wheel would pass ``max_wheel_speed``; with ``closed``
    and ``drive_slip`` > 0 the drive closes on the ``measured`` v [1/s]
    (:func:`carform_mj.kernels.drive_speed`), and with ``drive_lead`` > 0 each driven wheel leads by
    the reference's speed change ``ref_accel`` [m/s²] (:func:`carform_mj.kernels.drive_feedforward`).
    Writes ``ctrl[w]``'s actuators of robot i; returns the applied ``(v, steering target)``.
    """
    car_l3 = l3[c, i]
    tgt = sat(beta_cmd, steer_limit[c, i])
    l1i = l1[c, i]
    if wp.isfinite(max_steer_rate[c, i]):
        previous_target = float(ctrl[w, steer_actuator[i, 0]])
        if ackermann != 0:
            previous_target = ackermann_beta(
                ctrl[w, steer_actuator[i, 0]], ctrl[w, steer_actuator[i, 1]], l1i, car_l3
            )
        step = max_steer_rate[c, i] * dt
        tgt = previous_target + sat(tgt - previous_target, step)
    if ackermann != 0:
        ts, tc = wp.sin(tgt), wp.cos(tgt)
        ctrl[w, steer_actuator[i, 0]] = wp.atan2(car_l3 * ts, car_l3 * tc - l1i * ts)
        ctrl[w, steer_actuator[i, 1]] = wp.atan2(car_l3 * ts, car_l3 * tc + l1i * ts)
    else:
        ctrl[w, steer_actuator[i, 0]] = tgt
    beta = beta_from_qpos(qpos, w, steer_qpos, i, ackermann, l1i, car_l3)
    sbm, cbm = wp.sin(beta), wp.cos(beta)
    r = radius[c, i]
    nw = wheel_actuator.shape[1]
    # Each wheel's no-slip rate per unit v, computed once: its target holds it until the drive is known.
    peak = float(0.0)
    for wh in range(nw):
        rate = _wheel_rate(qpos, w, i, c, wh, wheel_xy, wheel_steer, steer_qpos, car_l3, sbm, cbm, r)
        ctrl[w, wheel_actuator[i, wh]] = rate
        if driven[c, i, wh] != 0:
            peak = wp.max(peak, wp.abs(rate))
    if peak * wp.abs(v) > max_wheel_speed[c, i]:
        v *= max_wheel_speed[c, i] / (peak * wp.abs(v))
    drive = v
    slip = drive_slip[c, i]
    if closed != 0 and slip > 0.0:  # closed on the measured speed (carform_mj.kernels.drive_speed)
        cap = _DRIVE_SLIP_CAP * wp.abs(v)
        drive = v + sat(slip * (v - measured), cap)
    lead = drive_lead[c, i]
    for wh in range(nw):
        rate = ctrl[w, wheel_actuator[i, wh]]
        value = rate * drive
        if lead > 0.0 and driven[c, i, wh] != 0:  # the reference's speed change, this wheel's share
            wheel_accel = rate * r / car_l3 * ref_accel
            value += lead * sat(wheel_accel, drive_accel[c, i])
        ctrl[w, wheel_actuator[i, wh]] = value
    return wp.vec2(v, tgt)


@wp.kernel
def command(
    active: wp.array(dtype=int),
    qpos: wp.array2d(dtype=float),
    params: wp.array3d(dtype=float),
    indptr: wp.array(dtype=int),
    sender: wp.array(dtype=int),
    offset: wp.array3d(dtype=float),
    marching: int,
    leader: int,
    ff_paper: int,
    feedback: int,
    use_speed: int,
    m_tab: wp.array3d(dtype=float),
    md_tab: wp.array3d(dtype=float),
    clock: wp.array(dtype=int),
    dt: float,
    steer_actuator: wp.array2d(dtype=int),
    steer_qpos: wp.array2d(dtype=int),
    wheel_actuator: wp.array2d(dtype=int),
    wheel_steer: wp.array(dtype=int),
    ackermann: int,
    l1: wp.array2d(dtype=float),
    car_l3: wp.array2d(dtype=float),
    car_steer_limit: wp.array2d(dtype=float),
    radius: wp.array2d(dtype=float),
    max_steer_rate: wp.array2d(dtype=float),
    max_wheel_speed: wp.array2d(dtype=float),
    wheel_xy: wp.array4d(dtype=float),
    driven: wp.array3d(dtype=int),
    drive_lead: wp.array2d(dtype=float),
    drive_accel: wp.array2d(dtype=float),
    drive_slip: wp.array2d(dtype=float),
    pose: wp.array3d(dtype=float),
    alpha: wp.array3d(dtype=float),
    speed: wp.array2d(dtype=float),
    ref_accel: wp.array(dtype=float),
    state: wp.array2d(dtype=float),
    held: wp.array2d(dtype=float),
    target: wp.array2d(dtype=float),
    vu: wp.array3d(dtype=float),
    blocked: wp.array3d(dtype=float),
    cbf: wp.array4d(dtype=float),
    network: int,
    use_own: int,
    recv: wp.array3d(dtype=float),
    on: wp.array2d(dtype=int),
    noise: wp.array3d(dtype=float),
    own: wp.array2d(dtype=wp.vec2),
    ctrl: wp.array2d(dtype=float),
):
    """Robot i of world w: the law, anti-windup, escape and servo targets into ``ctrl`` ``(W, nu)``;
    ``vu`` ``(W, N, 2)`` gets the applied v and the law's u, ``held`` the anti-windup state the
    command came from, ``state`` its next value, ``target`` the applied steering target, all
    ``(W, N)``; ``blocked`` ``(W, N, 3)`` the escape's state. After :func:`measure`; ``dim=(W, N)``.

    With ``network`` (a non-ideal ``[network]``, after :func:`carform_mj.mjwarp.network.exchange`)
    the law reads the channel as :func:`carform_mj.kernels.control_step` does: each neighbour's α
    is ``recv[w, q]`` of its edge q, edges with ``on[w, q]`` 0 drop out, and robot i's own α and
    heading are measured with its pose error ``noise[w, i]`` (x, y [m], θ [rad]) about its rear axle
    (:func:`carform_mj.kernels.measure_noisy`), its α that of ``own[w, i]`` (``use_own``: the own
    delay). The avoidance field and filter sense the true α. Without it (0) these are not read."""
    w, i = wp.tid()
    if active[w] == 0:
        return
    k_row = clock[0]
    l3 = params[_P_L3, w, i]
    e = params[_P_E, w, i]
    vmax = params[_P_V_MAX, w, i]
    umax = params[_P_U_MAX, w, i]
    k = params[_P_K, w, i]
    lim = params[_P_STEER_LIMIT, w, i]
    aware = params[_P_AWARE, w, i] > 0.0
    # The law (carform_mj.kernels.law), on α as measured (:func:`measure`).
    own_x, own_y = float(alpha[w, i, 0]), float(alpha[w, i, 1])
    if network != 0:  # its own α as its law sees it: delayed, with the pose error (measure_noisy)
        if use_own != 0:
            own_x = own[w, i][0]
            own_y = own[w, i][1]
        px, py, nt = pose[w, i, 0], pose[w, i, 1], noise[w, i, 2]
        cn, sn = wp.cos(nt), wp.sin(nt)
        dx = own_x - px
        dy = own_y - py
        own_x = px + noise[w, i, 0] + cn * dx - sn * dy
        own_y = py + noise[w, i, 1] + sn * dx + cn * dy
    gx = float(0.0)
    gy = float(0.0)
    terms = int(0)
    for q in range(indptr[i], indptr[i + 1]):
        j = sender[q]
        if network == 0:
            gx += own_x - alpha[w, j, 0] - offset[w, q, 0]
            gy += own_y - alpha[w, j, 1] - offset[w, q, 1]
            terms += 1
        elif on[w, q] != 0:  # what robot i last received over edge q, if the edge is in use
            gx += own_x - recv[w, q, 0] - offset[w, q, 0]
            gy += own_y - recv[w, q, 1] - offset[w, q, 1]
            terms += 1
    ax = -k * gx
    ay = -k * gy
    fx = float(0.0)
    fy = float(0.0)
    if marching != 0:
        if i == leader:
            ax -= k * (own_x - m_tab[w, k_row, 0])
            ay -= k * (own_y - m_tab[w, k_row, 1])
            terms += 1
        ff = float(1.0)
        if ff_paper != 0:
            ff = -0.5 * k
        fx = ff * md_tab[w, k_row, 0]
        fy = ff * md_tab[w, k_row, 1]
        ax += fx
        ay += fy
    state_now = float(state[w, i])
    beta_fb = float(pose[w, i, 3])
    if feedback == _FB_INTERNAL:
        beta_fb = state_now
    elif feedback == _FB_COMMANDED:
        beta_fb = sat(state_now, lim)
    cb, sb = wp.cos(beta_fb), wp.sin(beta_fb)
    ct, st = wp.cos(pose[w, i, 2]), wp.sin(pose[w, i, 2])
    if network != 0:  # the measured heading θ + n_θ
        ct = wp.cos(pose[w, i, 2] + noise[w, i, 2])
        st = wp.sin(pose[w, i, 2] + noise[w, i, 2])
    gain, cbf_rate = params[_P_GAIN, w, i], params[_P_CBF_RATE, w, i]
    field = gain > 0.0 or cbf_rate > 0.0  # a field or a filter shapes the approach
    bound = float(0.0)
    if aware:
        brake = params[_P_BRAKE, w, i]
        if brake > 0.0 and terms > 0 and not field:  # no faster than the car can brake before its target
            fbx = ax - fx
            fby = ay - fy
            fbn = hypot(fbx, fby)
            cap = wp.sqrt(2.0 * brake * fbn / (k * float(terms)))
            if fbn > cap:
                ax = fx + fbx * cap / fbn
                ay = fy + fby * cap / fbn
        # without avoidance only the grip bounds α̇; with it the speed bound too
        alpha_speed = float(0.0)
        if field:
            alpha_speed = params[_P_ALPHA_SPEED, w, i]
        bound = _speed_bound(l3, sb, alpha_speed, params[_P_LATERAL, w, i])
        if bound > 0.0 and field:  # the feedback capped beside the feedforward, before the field
            fbx = ax - fx
            fby = ay - fy
            norm = hypot(fbx, fby)
            room = wp.max(bound - hypot(fx, fy), 0.0)
            if norm > room:
                fbx *= room / norm
                fby *= room / norm
            ax = fx + fbx
            ay = fy + fby
    if gain > 0.0:  # the avoidance field of every sensed robot
        repulsion = _avoidance_field(alpha, params, w, i)
        rx, ry = repulsion[0], repulsion[1]
        if aware:  # its part across the wheel shaped down (carform_mj.kernels.shaped_field)
            dc = ct * cb - st * sb
            ds = st * cb + ct * sb
            along = rx * dc + ry * ds
            across = (-rx * ds + ry * dc) * params[_P_FIELD_STEER, w, i]
            rx = along * dc - across * ds
            ry = along * ds + across * dc
        ax += rx
        ay += ry
    if cbf_rate > 0.0:
        filtered = _cbf_filter(alpha, params, w, i, ax, ay, cbf)
        ax, ay = filtered[0], filtered[1]
    if bound > 0.0:  # the whole α̇ within the bound, its direction kept
        norm = hypot(ax, ay)
        if norm > bound:
            ax *= bound / norm
            ay *= bound / norm
    c = ct * cb - st * sb  # cos, sin of θ + β
    s = st * cb + ct * sb
    v = (c * ax + s * ay) / l3  # (v, u) = A⁻¹(θ, β)·α̇ in closed form (det A = e·l3)
    u = (-(l3 * s + e * sb * c) * ax + (l3 * c - e * sb * s) * ay) / (e * l3)
    measured = float(wp.nan)
    if use_speed != 0:
        measured = float(speed[w, i])
    if aware:
        side = float(0.0)
        if state_now >= lim:
            side = float(1.0)
        elif state_now <= -lim:
            side = -1.0
        v, u = _aware_inputs(v, u, ax, ay, c, s, sb, l3, e, side, measured, params[_P_STALL, w, i])
    v = sat(v, vmax)
    u = sat(u, umax)
    # Anti-windup (19), one explicit-Euler period.
    held[w, i] = state_now
    s_new = state_now + dt * (u - params[_P_KS, w, i] * (state_now - sat(state_now, lim)))
    state[w, i] = s_new
    beta_cmd = sat(s_new, lim)
    vu[w, i, 1] = u
    # The servo side reads the car's own geometry and limits (carform_mj.kernels.Cars).
    l3 = car_l3[w, i]
    if use_speed != 0:  # the blocked-drive escape (carform_mj.kernels.blocked_escape)
        v_max = params[_P_ALPHA_SPEED, w, i] / l3
        timer, direction, previous = float(blocked[w, i, 0]), float(blocked[w, i, 1]), float(blocked[w, i, 2])
        along = measured
        if v <= 0.0:
            along = -measured
        ratio = params[_P_BLOCK_RATIO, w, i]
        if timer < 0.0:  # backing off
            v = -direction * params[_P_ESCAPE_SPEED, w, i] * v_max
            timer = wp.min(timer + dt, 0.0)
        else:
            braking = along <= -0.5 * ratio * wp.abs(v) and along - previous > (
                params[_P_BLOCK_DECEL, w, i] * v_max * dt
            )
            if (
                wp.abs(v) > params[_P_BLOCK_COMMAND, w, i] * v_max
                and along < ratio * wp.abs(v)
                and not braking
            ):
                timer += dt
                if timer > params[_P_BLOCK_TIME, w, i]:
                    timer = -params[_P_ESCAPE_TIME, w, i]
                    direction = -1.0
                    if v > 0.0:
                        direction = 1.0
            else:
                timer = 0.0
        blocked[w, i, 0] = timer
        blocked[w, i, 1] = direction
        blocked[w, i, 2] = along
    applied = servo_targets(qpos, ctrl, w, i, w, v, beta_cmd, dt, use_speed, measured, ref_accel[w],
                            steer_actuator, steer_qpos, wheel_actuator, wheel_steer, ackermann, l1, car_l3,
                            car_steer_limit, radius, max_steer_rate, max_wheel_speed, wheel_xy, driven,
                            drive_lead, drive_accel, drive_slip)  # fmt: skip
    vu[w, i, 0] = applied[0]
    target[w, i] = applied[1]


@wp.kernel
def tick(clock: wp.array(dtype=int)):
    """The next period's row of the trajectory tables (``clock[0] += 1``); ``dim=1``."""
    clock[0] = clock[0] + 1


def float_array(a: np.ndarray, device: wp.context.Device | str | None = None) -> wp.array:
    """``a`` as a float32 warp array on ``device``."""
    return wp.array(np.ascontiguousarray(a, dtype=np.float32), dtype=float, device=device)


def int_array(a: np.ndarray, device: wp.context.Device | str | None = None) -> wp.array:
    """``a`` as an int32 warp array on ``device``."""
    return wp.array(np.ascontiguousarray(a, dtype=np.int32), dtype=int, device=device)


class DeviceControl:
    """The control period of a :class:`~carform_mj.backends.physics.Plant`'s W worlds on a warp device.

    The plant's law tables, addresses and car parameters (float64 on the host) are copied once, in
    float32; the loop's state lives on the device: :attr:`state` (the anti-windup state, from the
    start poses' β), :attr:`held`, :attr:`target` ``(W, N)``, :attr:`vu` ``(W, N, 2)``, the escape's
    :attr:`blocked` ``(W, N, 3)``, and ṁ one period before. :attr:`m_tab`, :attr:`md_tab`
    ``(W, T, 2)`` hold m(t), ṁ(t) at T control instants, :attr:`clock` ``[row, rows recorded]``.

    Args:
        plant: the physics backend's plant of the batch (its law, addresses and cars).
        start_beta: each world's robots' initial β ``(N,)`` [rad], the anti-windup state's start.
        dt: the control period [s].
        device: the warp device.
        rows: T, the trajectory tables' rows.
        network: the batch's channel on the device (a non-ideal ``[network]``,
            :class:`~carform_mj.mjwarp.network.DeviceChannel`), exchanged between :func:`measure`
            and :func:`command`; ``None``: the plain law.
    """

    def __init__(self, plant: Plant, start_beta: Sequence[np.ndarray], dt: float,
                 device: wp.context.Device | str | None = None, rows: int = 1024,
                 network: DeviceChannel | None = None) -> None:  # fmt: skip
        nworld, n = plant.nsim, plant.index.num_robots
        params, indptr, sender, offset, marching, leader, feedback, ff_paper = plant.laws
        free_qpos, free_dof, steer_qpos, steer_actuator, _, wheel_actuator, wheel_steer, ackermann = (
            plant.mj_index
        )
        (
            l1,
            l3,
            e,
            radius,
            steer_limit,
            max_steer_rate,
            max_wheel_speed,
            wheel_xy,
            driven,
            lead,
            accel,
            slip,
        ) = plant.cars
        f, i = (lambda a: float_array(a, device)), (lambda a: int_array(a, device))
        self.arrays = {"active": i(np.ones(nworld)), "free_qpos": i(free_qpos)}
        self.state = f(np.stack(start_beta))
        self.pose, self.alpha = f(np.zeros((nworld, n, 4))), f(np.zeros((nworld, n, 2)))
        self.speed, self.ref_accel = f(np.zeros((nworld, n))), f(np.zeros(nworld))
        self.md_prev = f(np.full((nworld, 2), np.nan))
        self.held, self.target = f(np.zeros((nworld, n))), f(np.zeros((nworld, n)))
        self.vu, self.blocked = f(np.zeros((nworld, n, 2))), f(np.zeros((nworld, n, 3)))
        self.clock = i(np.zeros(2))
        # The CBF filter's constraint rows, one per robot within reach (a placeholder without it).
        self.cbf = f(np.zeros((nworld, n, n, 3) if (params[P_CBF_RATE] > 0).any() else (1, 1, 1, 3)))
        self.m_tab, self.md_tab = f(np.zeros((nworld, rows, 2))), f(np.zeros((nworld, rows, 2)))
        self.dim = (nworld, n)
        use_speed = int(plant.speed is not None)
        active, car_l1, car_l3 = self.arrays["active"], f(l1), f(l3)
        car_limit, fq = f(steer_limit), self.arrays["free_qpos"]
        sq = i(steer_qpos)
        self._measure = [active, None, None, fq, i(free_dof), sq, int(ackermann), int(feedback),
                         int(marching), use_speed, car_l1, car_l3, f(e), car_limit, self.state, self.md_tab,
                         self.clock, float(dt), self.pose, self.alpha, self.speed, self.md_prev,
                         self.ref_accel]  # fmt: skip
        self._command = [active, None, f(params), i(indptr), i(sender), f(offset), int(marching),
                         int(leader), int(ff_paper), int(feedback), use_speed, self.m_tab, self.md_tab,
                         self.clock, float(dt), i(steer_actuator), sq, i(wheel_actuator), i(wheel_steer),
                         int(ackermann), car_l1, car_l3, car_limit, f(radius), f(max_steer_rate),
                         f(max_wheel_speed), f(wheel_xy), i(driven), f(lead), f(accel), f(slip), self.pose,
                         self.alpha, self.speed, self.ref_accel, self.state, self.held, self.target,
                         self.vu, self.blocked, self.cbf]  # fmt: skip
        self.network = network
        if network is None:
            self._command += [0, 0, *placeholders(device), None]
        else:
            self._command += [1, int(network.use_own), network.recv, network.on, network.noise, network.own,
                              None]  # fmt: skip

    def launch(self, qpos: wp.array, qvel: wp.array, ctrl: wp.array) -> None:
        """One control period on the worlds' ``qpos`` ``(W, nq)``, ``qvel`` ``(W, nv)``, writing
        ``ctrl`` ``(W, nu)``; then the next row of the trajectory tables."""
        self._measure[1], self._measure[2] = qpos, qvel
        self._command[1], self._command[-1] = qpos, ctrl
        wp.launch(measure, dim=self.dim, inputs=self._measure)
        if self.network is not None:
            self.network.launch(self.arrays["active"], self.clock, self.alpha)
        wp.launch(command, dim=self.dim, inputs=self._command)
        wp.launch(tick, dim=1, inputs=[self.clock])
