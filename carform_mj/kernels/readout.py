"""MuJoCo read-outs: each car's pose and α from ``qpos``, its measured speed from ``qvel``,
wheel slips, contact forces and the chassis proximity gate.

Numpy references: :func:`carform_mj.world.pose_from_qpos`, :func:`carform_mj.world.alpha_from_qpos`;
tests/test_physics_loop.py for the wheel slips.
"""

from __future__ import annotations

import math

import numba

from .bundles import Cars, LoopState, MjIndex
from .cache import CACHE
from .geometry import ackermann_beta, alpha_point, free_rotation
from .layout import FB_COMMANDED, FB_PHYSICAL


@numba.njit(cache=CACHE)
def poses_from_qpos(qpos, free_qpos, steer_qpos, l1, l3, ackermann, out):
    """The body of :func:`pose_from_qpos` for ``(M, nq)`` states, compiled: the control loop reads
    the pose every period, where numpy's per-call overhead rivalled the MuJoCo steps."""
    for m in range(qpos.shape[0]):
        for i in range(free_qpos.shape[0]):
            a = free_qpos[i]
            w, qx, qy, qz = qpos[m, a + 3], qpos[m, a + 4], qpos[m, a + 5], qpos[m, a + 6]
            out[m, i, 0] = qpos[m, a]
            out[m, i, 1] = qpos[m, a + 1]
            # Yaw of the quaternion; this form is exact for any norm, not only for unit quaternions.
            out[m, i, 2] = math.atan2(2 * (w * qz + qx * qy), w * w + qx * qx - qy * qy - qz * qz)
            if ackermann:
                out[m, i, 3] = ackermann_beta(
                    qpos[m, steer_qpos[i, 0]], qpos[m, steer_qpos[i, 1]], l1[i], l3[i]
                )
            else:
                out[m, i, 3] = qpos[m, steer_qpos[i, 0]]


@numba.njit(cache=CACHE)
def alpha_of_free_joint(qpos, a, l3, e, theta, beta, height, ackermann):
    """α ``(x, y)`` of one robot whose free joint's qpos starts at ``a``, ``height`` [m] below the α
    site (0 for the backend's robots): the site's offset (l3 + e·cos β, e·sin β, height) in the chassis
    frame turned by the joint's quaternion (Ackermann: the offset (l3, 0, height), then e along θ + β)."""
    w, qx, qy, qz = qpos[a + 3], qpos[a + 4], qpos[a + 5], qpos[a + 6]
    # MuJoCo normalizes the free joint's quaternion before using it; so does this.
    norm = math.sqrt(w * w + qx * qx + qy * qy + qz * qz)
    w, qx, qy, qz = w / norm, qx / norm, qy / norm, qz / norm
    r00 = 1.0 - 2.0 * (qy * qy + qz * qz)
    r01 = 2.0 * (qx * qy - w * qz)
    r02 = 2.0 * (qx * qz + w * qy)
    r10 = 2.0 * (qx * qy + w * qz)
    r11 = 1.0 - 2.0 * (qx * qx + qz * qz)
    r12 = 2.0 * (qy * qz - w * qx)
    if ackermann:
        vx, vy = l3, 0.0
    else:
        vx, vy = l3 + e * math.cos(beta), e * math.sin(beta)
    x = qpos[a] + r00 * vx + r01 * vy + r02 * height  # + 0.0 exactly where height is 0
    y = qpos[a + 1] + r10 * vx + r11 * vy + r12 * height
    if ackermann:
        x += e * math.cos(theta + beta)
        y += e * math.sin(theta + beta)
    return x, y


@numba.njit(cache=CACHE)
def alphas_from_qpos(qpos, free_qpos, l3, e, ackermann, pose, out):
    """The body of :func:`alpha_from_qpos` for one state ``qpos`` (nq,) with its ``pose`` (N, 4)."""
    for i in range(free_qpos.shape[0]):
        th, b = pose[i, 2], pose[i, 3]
        out[i, 0], out[i, 1] = alpha_of_free_joint(qpos, free_qpos[i], l3[i], e[i], th, b, 0.0, ackermann)


@numba.njit(cache=CACHE)
def alphas_from_qpos_many(qpos, free_qpos, l3, e, ackermann, pose, out):
    for m in range(qpos.shape[0]):
        alphas_from_qpos(qpos[m], free_qpos, l3, e, ackermann, pose[m], out[m])


@numba.njit(cache=CACHE)
def measure_qpos(active, qpos, feedback, index, cars, loop):
    """Pose ``loop.pose`` ``(B, N, 4)`` and α ``loop.alpha`` ``(B, N, 2)`` of every active
    simulation from ``qpos[b]`` alone: :func:`carform_mj.world.pose_from_qpos` and
    :func:`carform_mj.world.alpha_from_qpos`. With the feedback ``feedback`` :data:`FB_INTERNAL`
    α is the point of the pose with the anti-windup state ``loop.state`` as β, with
    :data:`FB_COMMANDED` with its saturation at ``cars.steer_limit``, the servo's target.
    ``index`` (:class:`~carform_mj.kernels.MjIndex`), ``cars`` (:class:`~carform_mj.kernels.Cars`),
    ``loop`` (:class:`~carform_mj.kernels.LoopState`): the bundles or plain tuples of their fields
    (:mod:`.bundles`: this runs every control period)."""
    index, cars, loop = MjIndex(*index), Cars(*cars), LoopState(*loop)
    free_qpos, steer_qpos, ackermann = index.free_qpos, index.steer_qpos, index.ackermann
    l1, l3, e, steer_limit = cars.l1, cars.l3, cars.e, cars.steer_limit
    state, pose, alpha = loop.state, loop.pose, loop.alpha
    n = free_qpos.shape[0]
    for b in range(qpos.shape[0]):
        if not active[b]:
            continue
        poses_from_qpos(qpos[b : b + 1], free_qpos, steer_qpos, l1[b], l3[b], ackermann, pose[b : b + 1])
        if feedback != FB_PHYSICAL:  # α is then the point of the fed-back pose, not the site
            for i in range(n):
                th, s = pose[b, i, 2], state[b, i]
                if feedback == FB_COMMANDED:
                    s = min(max(s, -steer_limit[b, i]), steer_limit[b, i])
                alpha[b, i, 0], alpha[b, i, 1] = alpha_point(pose[b, i, 0], pose[b, i, 1], math.cos(th),
                                                             math.sin(th), math.cos(s), math.sin(s), l3[b, i],
                                                             e[b, i])  # fmt: skip
        else:
            alphas_from_qpos(qpos[b], free_qpos, l3[b], e[b], ackermann, pose[b], alpha[b])


@numba.njit(cache=CACHE)
def measure_speed(qvel, free_dof, pose, l3, out):
    """Each robot's measured input v ``(N,)`` [1/s] from one simulation's ``qvel`` (nv,): the velocity
    of the (virtual) front wheel's centre, l3 ahead of the rear-axle origin of the free joint,
    along the wheel's heading θ + β, over l3 (eq. 2: it moves at l3·v). The free joint's linear
    velocity is in the world frame, its angular velocity in the chassis frame (z: the yaw rate of
    a level chassis)."""
    for i in range(free_dof.shape[0]):
        d = free_dof[i]
        th, beta, yaw_rate = pose[i, 2], pose[i, 3], qvel[d + 5]
        fx = qvel[d] - yaw_rate * l3[i] * math.sin(th)
        fy = qvel[d + 1] + yaw_rate * l3[i] * math.cos(th)
        out[i] = (fx * math.cos(th + beta) + fy * math.sin(th + beta)) / l3[i]


@numba.njit(cache=CACHE)
def chassis_near(qpos, active, free_qpos, reach, out):
    """``out[b]``: whether two chassis of simulation ``b`` are within ``reach[b, i] + reach[b, j]``
    of each other (their rear-axle origins; ``reach`` includes the slack of one step's motion)."""
    n = free_qpos.shape[0]
    for b in range(qpos.shape[0]):
        out[b] = False
        if not active[b]:
            continue
        for i in range(n):
            xi, yi = qpos[b, free_qpos[i]], qpos[b, free_qpos[i] + 1]
            for j in range(i + 1, n):
                dx, dy = qpos[b, free_qpos[j]] - xi, qpos[b, free_qpos[j] + 1] - yi
                limit = reach[b, i] + reach[b, j]
                if dx * dx + dy * dy < limit * limit:
                    out[b] = True
                    break
            if out[b]:
                break


@numba.njit(cache=CACHE)
def wheel_slips(qpos, qvel, index, wheel_xy, radius, pose, min_speed, slip, slip_angle):
    """Each wheel's longitudinal slip ratio and slip angle at every recorded state, ``(T, N, W)``.

    A wheel centre at ``wheel_xy[i, w]`` (chassis frame) moves at the chassis origin's velocity
    (world frame in ``qvel``) plus its angular velocity (chassis frame, rotated to the world by the
    normalized free-joint quaternion) × the offset; ``v_long``, ``v_lat`` are its components along
    and across the wheel's heading θ + δ (δ its knuckle angle, 0 for a fixed wheel), and the rim
    moves at ``φ̇·r``: slip = (rim − v_long) / max(|v_long|, |rim|, min_speed), slip angle =
    atan2(v_lat, max(|v_long|, min_speed)) (``min_speed`` [m/s]: below it slips mean nothing).
    ``qpos`` (T, nq), ``qvel`` (T, nv) the states, ``index`` their
    :class:`~carform_mj.kernels.MjIndex`, ``wheel_xy`` (N, W, 2), ``radius`` (N,) the wheel radius
    [m], ``pose`` (T, N, 4). Compiled, as the numpy form's (T, N, W) temporaries were a visible
    share of a large group's run; tests/test_physics_loop.py has the numpy reference.
    """
    free_qpos, free_dof, wheel_dof = index.free_qpos, index.free_dof, index.wheel_dof
    steer_qpos, wheel_steer = index.steer_qpos, index.wheel_steer
    nt, n, nw = slip.shape
    for t in range(nt):
        for i in range(n):
            a, d = free_qpos[i], free_dof[i]
            _, _, _, _, r00, r01, r02, r10, r11, r12, r20, r21, r22 = free_rotation(qpos[t], a)
            lx, ly, lz = qvel[t, d + 3], qvel[t, d + 4], qvel[t, d + 5]
            ox = r00 * lx + r01 * ly + r02 * lz
            oy = r10 * lx + r11 * ly + r12 * lz
            oz = r20 * lx + r21 * ly + r22 * lz
            for w in range(nw):
                px, py = wheel_xy[i, w, 0], wheel_xy[i, w, 1]
                ax, ay, az = r00 * px + r01 * py, r10 * px + r11 * py, r20 * px + r21 * py
                vx = qvel[t, d] + (oy * az - oz * ay)
                vy = qvel[t, d + 1] + (oz * ax - ox * az)
                k = wheel_steer[w]
                heading = pose[t, i, 2] + (qpos[t, steer_qpos[i, k]] if k >= 0 else 0.0)
                c, s = math.cos(heading), math.sin(heading)
                v_long = vx * c + vy * s
                v_lat = -vx * s + vy * c
                rim = qvel[t, wheel_dof[i, w]] * radius[i]
                slip[t, i, w] = (rim - v_long) / max(max(abs(v_long), abs(rim)), min_speed)
                slip_angle[t, i, w] = math.atan2(v_lat, max(abs(v_long), min_speed))


@numba.njit(cache=CACHE)
def contact_forces(geom, efc_address, efc_force, geom_slot, chassis_robot, out):
    """Sum each wheel's contact normal forces into ``out`` (flat robot·wheel slots) and return the
    number of chassis–chassis contacts between two different cars (crashes).

    With elliptic cones the first constraint row of a contact is its normal force; a contact with
    address −1 is excluded from the solver. Compiled: it runs every sample.
    """
    out[:] = 0.0
    crashes = 0
    for c in range(geom.shape[0]):
        a, b = geom[c, 0], geom[c, 1]
        slot = max(geom_slot[a], geom_slot[b])
        if slot >= 0 and efc_address[c] >= 0:
            out[slot] += efc_force[efc_address[c]]
        elif chassis_robot[a] >= 0 and chassis_robot[b] >= 0 and chassis_robot[a] != chassis_robot[b]:
            crashes += 1
    return crashes
