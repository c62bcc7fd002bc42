"""The learning environments' kernels (:mod:`carform_mj.envs`): every observation and the
reward in one read-out (:func:`env_observe`), the input layer (:func:`env_actuate`), the law from
observations only (:func:`observed_law`, the envs' ``PaperController``) and the collision check's
gate (:func:`chassis_spheres_near`).
"""

from __future__ import annotations

import math

import numba
import numpy as np

from .bundles import Cars, EnvInputs, EnvReadout, Laws, LoopState, MjIndex, Observations, Observed, Trajectory
from .cache import CACHE
from .control import control_step, escape_robots
from .geometry import alpha_point
from .layout import FB_COMMANDED, FB_PHYSICAL, P_E, P_L3, P_STEER_LIMIT, SCRATCH
from .readout import alpha_of_free_joint, measure_speed, poses_from_qpos
from .servo import servo_targets
from .tyres import slip_tyre_forces


@numba.njit(cache=CACHE)
def alphas_from_qpos_at(qpos, free_qpos, l3, e, height, ackermann, pose, out):
    """:func:`alphas_from_qpos` for a free joint ``height[i]`` [m] below the α site (the composer
    robots' joint sits on the floor, the chassis frame at the wheel centres' height r above it): the
    rigid chain adds R(q)·(0, 0, height), which the chassis' roll and pitch turn into the plane."""
    for i in range(free_qpos.shape[0]):
        theta, beta = pose[i, 2], pose[i, 3]
        out[i, 0], out[i, 1] = alpha_of_free_joint(qpos, free_qpos[i], l3[i], e[i], theta, beta, height[i],
                                                   ackermann)  # fmt: skip


@numba.njit(cache=CACHE)
def env_observe(active, qpos, qvel, index, cars, readout, m, m_dot, out):
    """Every observation and the reward of B environments × N robots from their ``qpos`` (B, nq) and
    ``qvel`` (B, nv): the one read-out of :mod:`carform_mj.envs` (single and vector environments).

    ``index`` (:class:`~carform_mj.kernels.MjIndex`), ``cars`` (:class:`~carform_mj.kernels.Cars`,
    one row: every environment has the same cars), ``readout``
    (:class:`~carform_mj.kernels.EnvReadout`), ``m``, ``m_dot`` (B, 2) and ``out``
    (:class:`~carform_mj.kernels.Observations`, the bundles or plain tuples of their fields:
    :mod:`.bundles`). Per active environment ``b`` and robot ``i`` (the state read-out is the
    physics backend's):

    * ``pose[b, i]`` (x, y, θ, β) by :func:`poses_from_qpos`, ``alpha[b, i]`` by :func:`alphas_from_qpos_at`
      (the α site ``height`` (N,) above the free joint),
      ``speed[b, i]`` the measured v [1/s] by :func:`measure_speed`;
    * ``wheels[b, i]`` the spin rates ``qvel[wheel_dof]``; ``body_velocity[b, i]`` the free joint's
      world-frame velocity in the chassis frame (forward, leftward [m/s]) and the yaw rate [rad/s];
    * ``neighbour_alpha[b, i, k]`` = α_j − α_i for j = ``slots[i, k]`` (0 where ``slots`` is −1);
    * the robots sensed within ``radius`` of α_i (|α_j − α_i| < radius, j ≠ i), nearest first (ties by
      index), in the K slots: ``sensed_alpha`` α_j − α_i, ``sensed_heading`` θ_j − θ_i in (−π, π],
      ``sensed_mask`` 1 (padding: 0, 0, 0);
    * ``errors[b, i]`` = α_i − α_ref,i with α_ref,i = m(t) + ``anchor[i]`` (marching: the offsets from
      the leader) or the α-centroid + ``anchor[i]`` (formation: the shape);
      ``robot_rewards[b, i]`` = exp(−|e_i|²/σ²) and ``reward[b]`` their mean;
    * marching: ``reference_velocity[b, i]`` = ṁ (every robot), ``reference_position[b, i]`` = m for
      the leader, 0 for the others.
    """
    index, cars, readout, out = MjIndex(*index), Cars(*cars), EnvReadout(*readout), Observations(*out)
    free_qpos, free_dof, steer_qpos = index.free_qpos, index.free_dof, index.steer_qpos
    wheel_dof = index.wheel_dof
    ackermann, l1, l3, e = index.ackermann, cars.l1[0], cars.l3[0], cars.e[0]
    slots, anchor, height, marching = readout.slots, readout.anchor, readout.height, readout.marching
    leader, sigma, radius = readout.leader, readout.sigma, readout.radius
    pose, alpha, wheels, body_velocity, speed = out.pose, out.alpha, out.wheels, out.body_velocity, out.speed
    neighbour_alpha, sensed_alpha, sensed_heading = out.neighbour_alpha, out.sensed_alpha, out.sensed_heading
    sensed_mask, reference_velocity = out.sensed_mask, out.reference_velocity
    reference_position = out.reference_position
    errors, robot_rewards, reward = out.errors, out.robot_rewards, out.reward
    n = free_qpos.shape[0]
    nk = sensed_mask.shape[2]
    big = radius * radius
    d2 = np.empty(n)
    taken = np.empty(n, dtype=np.bool_)
    for b in range(qpos.shape[0]):
        if not active[b]:
            continue
        poses_from_qpos(qpos[b : b + 1], free_qpos, steer_qpos, l1, l3, ackermann, pose[b : b + 1])
        alphas_from_qpos_at(qpos[b], free_qpos, l3, e, height, ackermann, pose[b], alpha[b])
        measure_speed(qvel[b], free_dof, pose[b], l3, speed[b])
        cx = 0.0
        cy = 0.0
        for i in range(n):
            for w in range(wheel_dof.shape[1]):
                wheels[b, i, w] = qvel[b, wheel_dof[i, w]]
            d = free_dof[i]
            c, s = math.cos(pose[b, i, 2]), math.sin(pose[b, i, 2])
            vx, vy = qvel[b, d], qvel[b, d + 1]
            body_velocity[b, i, 0] = c * vx + s * vy
            body_velocity[b, i, 1] = -s * vx + c * vy
            body_velocity[b, i, 2] = qvel[b, d + 5]
            for k in range(slots.shape[1]):
                j = slots[i, k]
                if j < 0:
                    neighbour_alpha[b, i, k, 0] = 0.0
                    neighbour_alpha[b, i, k, 1] = 0.0
                else:
                    neighbour_alpha[b, i, k, 0] = alpha[b, j, 0] - alpha[b, i, 0]
                    neighbour_alpha[b, i, k, 1] = alpha[b, j, 1] - alpha[b, i, 1]
            cx += alpha[b, i, 0]
            cy += alpha[b, i, 1]
        cx /= n
        cy /= n
        for i in range(n):
            for j in range(n):
                dx, dy = alpha[b, j, 0] - alpha[b, i, 0], alpha[b, j, 1] - alpha[b, i, 1]
                d2[j] = dx * dx + dy * dy
                taken[j] = j == i or not d2[j] < big
            for k in range(nk):  # the nearest robot not yet taken, the lowest index among equals
                best = -1
                for j in range(n):
                    if not taken[j] and (best < 0 or d2[j] < d2[best]):
                        best = j
                if best < 0:
                    sensed_alpha[b, i, k, 0] = 0.0
                    sensed_alpha[b, i, k, 1] = 0.0
                    sensed_heading[b, i, k] = 0.0
                    sensed_mask[b, i, k] = 0.0
                    continue
                taken[best] = True
                sensed_alpha[b, i, k, 0] = alpha[b, best, 0] - alpha[b, i, 0]
                sensed_alpha[b, i, k, 1] = alpha[b, best, 1] - alpha[b, i, 1]
                turn = pose[b, best, 2] - pose[b, i, 2]
                sensed_heading[b, i, k] = math.atan2(math.sin(turn), math.cos(turn))
                sensed_mask[b, i, k] = 1.0
        total = 0.0
        for i in range(n):
            if marching:
                rx, ry = m[b, 0] + anchor[i, 0], m[b, 1] + anchor[i, 1]
                reference_velocity[b, i, 0] = m_dot[b, 0]
                reference_velocity[b, i, 1] = m_dot[b, 1]
                reference_position[b, i, 0] = m[b, 0] if i == leader else 0.0
                reference_position[b, i, 1] = m[b, 1] if i == leader else 0.0
            else:
                rx, ry = cx + anchor[i, 0], cy + anchor[i, 1]
            ex, ey = alpha[b, i, 0] - rx, alpha[b, i, 1] - ry
            errors[b, i, 0] = ex
            errors[b, i, 1] = ey
            robot_rewards[b, i] = math.exp(-(ex * ex + ey * ey) / (sigma * sigma))
            total += robot_rewards[b, i]
        reward[b] = total / n


@numba.njit(cache=CACHE)
def env_actuate(active, action, inputs, steer_state, ctrl, qpos, index, cars, ref_accel, applied, qvel=None,
                speed=None):  # fmt: skip
    """The environments' input layer for B environments at once: actions ``(B, 2N)`` = (v_0, u_0, …)
    clipped to ``±inputs.v_max``, ``±inputs.u_max`` (N,), the anti-windup state ``steer_state``
    (B, N) advanced by one explicit-Euler period ``inputs.dt`` of eq. (19) with the gain
    ``inputs.ks`` in place (:func:`carform_mj.control.steer_state_rate`), then :func:`servo_targets`
    of v and sat(β_s) into ``ctrl[b]`` (B, nu) from ``qpos[b]`` (B, nq), with the cars' drive
    feedforward of the reference's speed change ``ref_accel`` (B,) [m/s²]; ``applied`` (B, N, 2)
    gets (v, target). ``inputs`` (:class:`~carform_mj.kernels.EnvInputs`), ``index``
    (:class:`~carform_mj.kernels.MjIndex`), ``cars`` (:class:`~carform_mj.kernels.Cars`, one row):
    the bundles or plain tuples of their fields (:mod:`.bundles`). With ``qvel`` (B, nv), each
    car's v [1/s] is measured (:func:`measure_speed`, into ``speed`` (B, N)) and the drive closes
    on it where the cars' ``drive_slip`` > 0 (:func:`drive_speed`, as in the physics backend)."""
    inputs, index, cars = EnvInputs(*inputs), MjIndex(*index), Cars(*cars)
    v_max, u_max, ks, dt, steer_limit = inputs.v_max, inputs.u_max, inputs.ks, inputs.dt, cars.steer_limit[0]
    n = v_max.shape[0]
    v = np.empty(n)
    beta = np.empty(n)
    ref = np.empty(n)  # the reference's speed change, the same for every robot
    pose = np.empty((1, n, 4))
    for b in range(action.shape[0]):
        if not active[b]:
            continue
        if qvel is not None:  # the measured speed, of the state the targets are written from
            poses_from_qpos(qpos[b : b + 1], index.free_qpos, index.steer_qpos, cars.l1[0], cars.l3[0],
                            index.ackermann, pose)  # fmt: skip
            measure_speed(qvel[b], index.free_dof, pose[0], cars.l3[0], speed[b])
        for i in range(n):
            ref[i] = ref_accel[b]
            v[i] = min(max(action[b, 2 * i], -v_max[i]), v_max[i])
            u = min(max(action[b, 2 * i + 1], -u_max[i]), u_max[i])
            s, lim = steer_state[b, i], steer_limit[i]
            s = s + dt * (u - ks * (s - min(max(s, -lim), lim)))
            steer_state[b, i] = s
            beta[i] = min(max(s, -lim), lim)
        if qvel is not None:
            servo_targets(v, beta, dt, ctrl[b], qpos[b], index, cars, 0, ref, applied[b], speed[b])
        else:
            servo_targets(v, beta, dt, ctrl[b], qpos[b], index, cars, 0, ref, applied[b])


@numba.njit(cache=CACHE)
def observed_law(obs, slots, speed, laws, extensions, far, blocked, dt, vu_out):
    """The law of :func:`control_step` for every robot of B environments from its observations only:
    the envs' ``PaperController``, in one call.

    For environment ``b`` and robot ``i`` a local view of the group is built in which row i holds robot
    i's own pose ``obs.pose`` (B, N, 4), anti-windup state ``obs.steer_state`` (B, N), α ``obs.alpha``
    (B, N, 2) (with the feedback ``laws.feedback`` :data:`FB_INTERNAL` or :data:`FB_COMMANDED`: the
    point of the fed-back pose, eq. 6) and measured ``speed`` (B, N, or ``None``); the row of the
    robot in its neighbour slot k (``slots[i, k]``, −1 for padding) holds
    ``α_i + obs.neighbour_alpha[b, i, k]``; with avoidance (``extensions`` not ``None``) every sensed robot
    (``obs.sensed_mask`` 1) that is not a graph neighbour (its relative α differs from every neighbour
    slot's) takes one of the remaining rows at ``α_i + obs.sensed_alpha[b, i, k]``, and the rows left
    over sit ``far`` [m] apart, beyond any reach; without avoidance they hold robot i's own values
    (unread by row i). m(t) and ṁ(t) are robot i's own ``obs.m[b, i]``, ``obs.m_dot[b, i]``
    (B, N, 2). ``vu_out[b, i]`` is row i of :func:`control_step` on that view, with ``laws`` the
    law's :class:`~carform_mj.kernels.Laws` of one entry (``params`` (NUM_PARAMS, 1, N), ``offset``
    (1, E, 2)). With ``blocked`` (B, N, 3) (the saturation-aware law, with ``speed``) each robot's v
    then passes its blocked-drive escape (:func:`escape_robots`, the physics backend's) over the
    control period ``dt`` [s], and ``blocked`` is updated; ``None``: no escape. ``obs``
    (:class:`~carform_mj.kernels.Observed`) and ``laws``: the bundles or plain tuples of their
    fields (:mod:`.bundles`).
    """
    obs, laws = Observed(*obs), Laws(*laws)
    pose, steer_state, alpha, sensed_mask = obs.pose, obs.steer_state, obs.alpha, obs.sensed_mask
    neighbour_alpha, sensed_alpha, m, m_dot = obs.neighbour_alpha, obs.sensed_alpha, obs.m, obs.m_dot
    p, feedback = laws.params, laws.feedback
    nb, n = pose.shape[0], pose.shape[1]
    v_pose = np.empty((1, n, 4))
    v_alpha = np.empty((1, n, 2))
    v_state = np.empty((1, n))
    v_speed = np.empty((1, n))
    m_tab = np.empty((1, 1, 2))
    md_tab = np.empty((1, 1, 2))
    vu = np.empty((1, n, 2))
    held = np.empty((1, n))
    target = np.empty((1, n))
    traj = Trajectory(m_tab, md_tab)
    # the view's LoopState; control_step reads neither md_prev nor blocked
    loop = LoopState(v_pose, v_alpha, v_state, held, target, vu, np.empty((1, 2)), np.empty((1, n, 2)))
    scratch = np.empty((n, SCRATCH))
    used = np.empty(n, dtype=np.bool_)
    for b in range(nb):
        for i in range(n):
            ax, ay = alpha[b, i, 0], alpha[b, i, 1]
            if feedback != FB_PHYSICAL:  # the law's own α is the point of the fed-back pose
                th, st = pose[b, i, 2], steer_state[b, i]
                if feedback == FB_COMMANDED:
                    st = min(max(st, -p[P_STEER_LIMIT, 0, i]), p[P_STEER_LIMIT, 0, i])
                ax, ay = alpha_point(pose[b, i, 0], pose[b, i, 1], math.cos(th), math.sin(th), math.cos(st),
                                     math.sin(st), p[P_L3, 0, i], p[P_E, 0, i])  # fmt: skip
            for j in range(n):
                for c in range(4):
                    v_pose[0, j, c] = pose[b, i, c]
                v_state[0, j] = steer_state[b, i]
                if speed is not None:
                    v_speed[0, j] = speed[b, i]
                offset = far * (j + 1) if extensions is not None and j != i else 0.0
                v_alpha[0, j, 0] = ax + offset
                v_alpha[0, j, 1] = ay
                used[j] = j == i
            for k in range(slots.shape[1]):
                j = slots[i, k]
                if j >= 0:
                    v_alpha[0, j, 0] = alpha[b, i, 0] + neighbour_alpha[b, i, k, 0]
                    v_alpha[0, j, 1] = alpha[b, i, 1] + neighbour_alpha[b, i, k, 1]
                    used[j] = True
            if extensions is not None:
                free = 0
                for k in range(sensed_mask.shape[2]):
                    if sensed_mask[b, i, k] == 0.0:
                        continue
                    rx, ry = sensed_alpha[b, i, k, 0], sensed_alpha[b, i, k, 1]
                    known = False
                    for q in range(slots.shape[1]):
                        if (
                            slots[i, q] >= 0
                            and neighbour_alpha[b, i, q, 0] == rx
                            and (neighbour_alpha[b, i, q, 1] == ry)
                        ):
                            known = True
                    if known:
                        continue
                    while used[free]:
                        free += 1
                    used[free] = True
                    v_alpha[0, free, 0] = alpha[b, i, 0] + rx
                    v_alpha[0, free, 1] = alpha[b, i, 1] + ry
            m_tab[0, 0, 0], m_tab[0, 0, 1] = m[b, i, 0], m[b, i, 1]
            md_tab[0, 0, 0], md_tab[0, 0, 1] = m_dot[b, i, 0], m_dot[b, i, 1]
            if speed is None:
                control_step(0, laws, extensions, None, traj, 0, 0, 0.0, loop, None, scratch)
            else:
                control_step(0, laws, extensions, None, traj, 0, 0, 0.0, loop, v_speed, scratch)
            vu_out[b, i, 0] = vu[0, i, 0]
            vu_out[b, i, 1] = vu[0, i, 1]
        if blocked is not None and speed is not None:
            escape_robots(vu_out[b], speed[b], p[P_L3, 0], p, 0, blocked[b], dt)


@numba.njit(cache=CACHE)
def chassis_spheres_near(qpos, active, free_qpos, offset, reach, out):
    """``out[b]``: whether the bounding spheres of two cars' chassis envelopes overlap in state
    ``qpos[b]`` (B, nq), for the ``active`` states: a necessary condition of their contact.

    The centre of car i's envelope is its free joint's position plus the joint's rotation (its
    quaternion, normalized) of ``offset[i]`` (3,) (the envelope's centre in the joint's frame); the
    spheres' radii are ``reach[i]`` (the envelope's bounding radius and margin, with some slack).
    """
    n = free_qpos.shape[0]
    cx = np.empty(n)
    cy = np.empty(n)
    for b in range(qpos.shape[0]):
        out[b] = False
        if not active[b]:
            continue
        for i in range(n):
            a = free_qpos[i]
            w, qx, qy, qz = qpos[b, a + 3], qpos[b, a + 4], qpos[b, a + 5], qpos[b, a + 6]
            norm = w * w + qx * qx + qy * qy + qz * qz
            ox, oy, oz = offset[i, 0], offset[i, 1], offset[i, 2]
            r00 = 1.0 - 2.0 * (qy * qy + qz * qz) / norm
            r01 = 2.0 * (qx * qy - w * qz) / norm
            r02 = 2.0 * (qx * qz + w * qy) / norm
            r10 = 2.0 * (qx * qy + w * qz) / norm
            r11 = 1.0 - 2.0 * (qx * qx + qz * qz) / norm
            r12 = 2.0 * (qy * qz - w * qx) / norm
            cx[i] = qpos[b, a] + r00 * ox + r01 * oy + r02 * oz
            cy[i] = qpos[b, a + 1] + r10 * ox + r11 * oy + r12 * oz
        for i in range(n):
            for j in range(i + 1, n):
                dx, dy = cx[j] - cx[i], cy[j] - cy[i]
                limit = reach[i] + reach[j]
                if dx * dx + dy * dy < limit * limit:
                    out[b] = True
                    break
            if out[b]:
                break


SUBSTEP_WARNED = 1
"""Bit of :func:`env_after_substep`'s result: a MuJoCo warning counter rose."""
SUBSTEP_NEAR = 2
"""Bit of :func:`env_after_substep`'s result: two chassis are near enough to touch."""
SUBSTEP_LEFT = 4
"""Bit of :func:`env_after_substep`'s result: a car is beyond the bounded world."""


@numba.njit(cache=CACHE)
def env_after_substep(qpos, qvel, cfrc_ext, xfrc, warnings, before, active, gate, tyre, bounds, near):
    """What a single environment does after each physics substep, in one call: the collision gate
    on the new state (:func:`chassis_spheres_near` with ``gate`` = ``(free_qpos, offset, reach)``,
    into ``near`` (1,)), the check of MuJoCo's ``warnings`` counters (nwarn,) against ``before``,
    and, unless one rose, the slip tyre's forces for the next substep (:func:`slip_tyre_forces`
    with ``tyre`` = ``(index, table, deflection)``; ``None``: none, the contact tyre or the last
    substep) and the bounded world (``bounds`` = ``(world_xy, limit)``: whether ``|qpos[0, j]|``
    exceeds ``limit`` [m] at a free joint's x or y, ``world_xy``; ``None``: not checked, as before the
    last substep). ``qpos`` … ``xfrc`` are the (1, ...) views of the environment's ``MjData``.

    Returns:
        :data:`SUBSTEP_NEAR` where the gate let the state through, plus :data:`SUBSTEP_WARNED`
        where a counter rose (nothing else is done then), plus :data:`SUBSTEP_LEFT` where a car
        left the world.
    """
    chassis_spheres_near(qpos, active, gate[0], gate[1], gate[2], near)
    flags = SUBSTEP_NEAR if near[0] else 0
    for k in range(warnings.shape[0]):
        if warnings[k] > before[k]:
            return flags | SUBSTEP_WARNED
    if tyre is not None:
        slip_tyre_forces(active, qpos, qvel, cfrc_ext, xfrc, tyre[0], tyre[1], tyre[2])
    if bounds is not None:
        world_xy, limit = bounds
        for j in world_xy:
            if abs(qpos[0, j]) > limit:
                return flags | SUBSTEP_LEFT
    return flags
