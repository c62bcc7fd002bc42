"""The decentralized law and THE control step.

:func:`law` is the law of :mod:`carform_mj.control` (formation 13 / marching 15, the avoidance field
and the CBF filter of :mod:`.avoidance`, A⁻¹ in closed form, the actuator limits), with the
saturation-aware law's parts (:func:`speed_bound`, :func:`shaped_field`, :func:`capped_feedback`,
:func:`aware_inputs`, :func:`blocked_escape`). :func:`control_step` runs it on a measured state and
advances the anti-windup state of eq. (19) by one explicit-Euler period: the physics backend
(:func:`carform_mj.kernels.physics_control_step`), the actuated backend and :class:`CompiledLaw`
(the envs' ``PaperController``) call it; the kinematic backend calls :func:`law` at every RK4 stage
(:func:`carform_mj.kernels.closed_loop_rates`). Per-robot parameters travel as one
``(NUM_PARAMS, B, N)`` table (:func:`param_table`, rows ``P_*`` of :mod:`.layout`).

Optional features are ``None``-typed arguments (``net``, ``extensions``) so that numba compiles the plain
law without their branches: the paper's law costs what it did. Everything is indexed element by
element: an array view in an inner loop costs more reference counting than the arithmetic.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import TYPE_CHECKING

import numba
import numpy as np

from .avoidance import avoidance_field, cbf_filter
from .bundles import Laws, LoopState, Trajectory
from .cache import CACHE
from .layout import (
    FB_COMMANDED,
    FB_INTERNAL,
    FEEDBACK,
    NUM_PARAMS,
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
    P_STALL,
    P_STEER_LIMIT,
    P_U_MAX,
    P_V_MAX,
    S_AX,
    S_AY,
    S_CB,
    S_CT,
    S_SAT,
    S_SB,
    S_SPD,
    S_ST,
    S_TX,
    S_TY,
    SCRATCH,
)
from .network import measure_noisy

if TYPE_CHECKING:
    from carform_mj.control import Controller


def param_table(controllers: Sequence[Controller]) -> np.ndarray:
    """The ``(NUM_PARAMS, B, N)`` parameter table of B laws on N robots (rows ``P_*`` of :mod:`.layout`)."""
    rows = {P_L3: "l3", P_E: "e", P_STEER_LIMIT: "steer_limit", P_V_MAX: "v_max", P_U_MAX: "u_max"}
    p = np.zeros((NUM_PARAMS, len(controllers), controllers[0].num_robots))
    for b, c in enumerate(controllers):
        for r, name in rows.items():
            p[r, b] = getattr(c, name)
        p[P_K, b] = c.k
        p[P_KS, b] = c.ks
        a = c.avoidance
        if a is not None:
            field = (a.radius, a.safety, a.gain, a.reach, a.swirl, a.max_rate)
            p[P_RADIUS : P_MAX_RATE + 1, b] = np.array(field)[:, None]
            p[P_CBF_RATE, b] = a.cbf_rate if a.filter == "cbf" else 0.0
        if c.law == "saturation_aware":
            p[P_AWARE, b] = 1.0
            p[P_ALPHA_SPEED, b] = np.where(np.isfinite(c.v_max), c.l3 * c.v_max, 0.0)
            p[P_LATERAL, b] = np.where(np.isfinite(c.lateral_accel), c.lateral_accel, 0.0)
            p[P_STALL, b] = c.stall_speed
            p[P_FIELD_STEER, b] = c.field_steer_share
            p[P_BLOCK_COMMAND : P_ESCAPE_SPEED + 1, b] = np.array(c.escape[:5])[:, None]
            p[P_BLOCK_DECEL, b] = c.escape[5]
            p[P_BRAKE, b] = np.where(np.isfinite(c.brake_accel), c.brake_accel, 0.0)
    return p


def law_tables(controllers: Sequence[Controller], *, repeat: int = 1) -> tuple[Laws, np.ndarray | None]:
    """The :class:`~carform_mj.kernels.Laws` of B controllers of one graph topology, mode, leader,
    feedforward and steering feedback (the first one's), and the kernels' ``extensions``: ``None`` where
    every law is plain (the paper's law without avoidance: its extensions compiled out), else the
    parameter table. ``repeat``: each controller's entry ``repeat`` times over (B = that many)."""
    c = controllers[0]
    p = param_table(controllers)
    offset = np.stack([k.graph.offsets for k in controllers]).astype(np.float64)
    if repeat > 1:
        p, offset = np.repeat(p, repeat, axis=1), np.repeat(offset, repeat, axis=0)
    laws = Laws(
        params=np.ascontiguousarray(p),
        indptr=np.ascontiguousarray(c.graph.indptr, dtype=np.int64),
        sender=np.ascontiguousarray(c.graph.edges[:, 0], dtype=np.int64),
        offset=np.ascontiguousarray(offset),
        marching=c.mode == "marching",
        leader=int(c.leader),
        feedback=FEEDBACK[c.steer_feedback],
        ff_paper=c.feedforward == "paper",
    )
    return laws, None if all(k.plain for k in controllers) else laws.params


@numba.njit(cache=CACHE)
def law(b, laws, extensions, net, traj, traj_entry, traj_step, scratch, vu):
    """Limited inputs ``vu`` ``(N, 2)`` of the N robots of batch entry ``b`` (the law of control.py).

    Args:
        b: the batch entry: its column of ``laws.params`` and its row of ``laws.offset``.
        laws: the :class:`~carform_mj.kernels.Laws` (parameter table, graph, mode). Robot i reads
            its own row, the rows of its CSR neighbour block, if it is the leader m(t), and with
            avoidance on the α of every robot within its reach (sensed).
        extensions: ``None`` (the paper's law, no robot with avoidance) or anything else (the field
            and filter of the rows ``P_RADIUS`` … ``P_CBF_RATE``, the saturation-aware law's rows).
        net: ``None`` (the neighbours' current α) or a :class:`~carform_mj.kernels.NetView`: the
            neighbours' α are then the values last received over each edge, ``recv[b, q]``, and
            edges with ``on[b, q]`` false drop out (:class:`carform_mj.network.Channel`); the caller
            puts robot i's own α as its law sees it in ``scratch[i, S_AX : S_AY + 1]``
            (:func:`measure_noisy`).
        traj: the :class:`~carform_mj.kernels.Trajectory`; m, ṁ are its row
            ``(traj_entry, traj_step)``.
        traj_entry, traj_step: that row: the trajectory's entry (0 where the batch shares one) and
            the time step of its grid.
        scratch: ``(N, SCRATCH)``, each robot's α as it measures it, cos/sin of its fed-back β and
            of its measured θ, and its true α (what the others sense, for the avoidance field).
        vu: ``(N, 2)`` out: (v [1/s], u [rad/s]).

    ``extensions`` and ``net`` are ``None`` on the plain path so that numba compiles it without those
    branches (it prunes ``is None`` tests of ``None``-typed arguments): the paper's law costs what
    it did. Everything is indexed element by element: an array view in this inner loop costs more
    reference counting than the arithmetic.
    """
    p, indptr, sender, offset = laws.params, laws.indptr, laws.sender, laws.offset
    marching, leader, ff_paper = laws.marching, laws.leader, laws.ff_paper
    m_tab, md_tab = traj.m, traj.m_dot
    for i in range(scratch.shape[0]):
        l3, e, vmax, umax, k = p[P_L3, b, i], p[P_E, b, i], p[P_V_MAX, b, i], p[P_U_MAX, b, i], p[P_K, b, i]
        aware = extensions is not None and p[P_AWARE, b, i] > 0.0
        gx = 0.0
        gy = 0.0
        terms = 0  # the consensus sum's terms in use (the saturation-aware shaping's degree)
        for q in range(indptr[i], indptr[i + 1]):
            j = sender[q]
            if net is not None:  # what robot i last received over edge q (network.Channel), if in use
                if not net.on[b, q]:
                    continue
                ajx, ajy = net.recv[b, q, 0], net.recv[b, q, 1]
            else:
                ajx, ajy = scratch[j, S_AX], scratch[j, S_AY]
            gx += scratch[i, S_AX] - ajx - offset[b, q, 0]
            gy += scratch[i, S_AY] - ajy - offset[b, q, 1]
            terms += 1
        ax = -k * gx
        ay = -k * gy
        fx = 0.0
        fy = 0.0
        if marching:
            if i == leader:
                ax -= k * (scratch[i, S_AX] - m_tab[traj_entry, traj_step, 0])
                ay -= k * (scratch[i, S_AY] - m_tab[traj_entry, traj_step, 1])
                terms += 1
            ff = -0.5 * k if ff_paper else 1.0
            fx = ff * md_tab[traj_entry, traj_step, 0]
            fy = ff * md_tab[traj_entry, traj_step, 1]
            ax += fx
            ay += fy
        if extensions is not None:
            bound = 0.0
            shaped = p[P_GAIN, b, i] > 0.0 or p[P_CBF_RATE, b, i] > 0.0  # a field shapes the approach
            if aware and p[P_BRAKE, b, i] > 0.0 and terms > 0 and not shaped:
                # the feedback no faster than the car can brake before its target (braking_feedback)
                fbx, fby = ax - fx, ay - fy
                fbn = math.hypot(fbx, fby)
                cap = math.sqrt(2.0 * p[P_BRAKE, b, i] * fbn / (k * terms))
                if fbn > cap:
                    ax = fx + fbx * cap / fbn
                    ay = fy + fby * cap / fbn
            if aware:  # α̇ within what the car can do now: capped below, its direction kept
                field = p[P_GAIN, b, i] > 0.0 or p[P_CBF_RATE, b, i] > 0.0
                # without avoidance only the grip bounds α̇, and the speed limit clips v as in the
                # paper's law; with it the speed bound too (docs/laws.md item 1: both measured)
                bound = speed_bound(l3, scratch[i, S_SB], p[P_ALPHA_SPEED, b, i] if field else 0.0,
                                    p[P_LATERAL, b, i])  # fmt: skip
                if bound > 0.0 and field:
                    # with avoidance: the feedback capped beside the whole feedforward before the
                    # field is added, so that a large feedback cannot drown the field (measured)
                    ax, ay = capped_feedback(ax - fx, ay - fy, fx, fy, bound)
            # avoidance of every sensed robot: the field, then the CBF filter
            if p[P_GAIN, b, i] > 0.0:
                rx, ry = avoidance_field(scratch, i, p, b)
                if aware:  # the field's part across the wheel shaped down (docs/laws.md: no chatter)
                    rx, ry = shaped_field(rx, ry, scratch[i, S_CT], scratch[i, S_ST], scratch[i, S_CB],
                                          scratch[i, S_SB], p[P_FIELD_STEER, b, i])  # fmt: skip
                ax += rx
                ay += ry
            if p[P_CBF_RATE, b, i] > 0.0:
                ax, ay = cbf_filter(scratch, i, p, b, ax, ay)
            if bound > 0.0:  # the whole α̇ within the bound, its direction kept
                norm = math.hypot(ax, ay)
                if norm > bound:
                    ax *= bound / norm
                    ay *= bound / norm
        cb, sb, ct, st = scratch[i, S_CB], scratch[i, S_SB], scratch[i, S_CT], scratch[i, S_ST]
        c, s = ct * cb - st * sb, st * cb + ct * sb  # cos, sin of θ + β
        # (v, u) = A⁻¹(θ, β)·α̇ in closed form (det A = e·l3), then the actuator limits.
        v = (c * ax + s * ay) / l3
        u = (-(l3 * s + e * sb * c) * ax + (l3 * c - e * sb * s) * ay) / (e * l3)
        if aware:
            v, u = aware_inputs(v, u, ax, ay, c, s, sb, l3, e, scratch[i, S_SAT], scratch[i, S_SPD],
                                p[P_STALL, b, i])  # fmt: skip
        vu[i, 0] = min(max(v, -vmax), vmax)
        vu[i, 1] = min(max(u, -umax), umax)


@numba.njit(cache=CACHE)
def speed_bound(l3, sin_beta, alpha_speed, lateral):
    """The saturation-aware law's bound on |α̇| [m/s]: ``alpha_speed`` (l3·v_max), and where a lateral
    acceleration bound is set the speed at which the current steering stays within it,
    ``l3·sqrt(lateral / (l3·|sin β|))``; 0 for no bound (:func:`carform_mj.control.speed_bound`)."""
    bound = alpha_speed
    if lateral > 0.0 and sin_beta != 0.0:
        grip = l3 * math.sqrt(lateral / (l3 * abs(sin_beta)))
        bound = grip if bound <= 0.0 else min(bound, grip)
    return bound


@numba.njit(cache=CACHE)
def shaped_field(rx, ry, ct, st, cb, sb, share):
    """The avoidance field ``(rx, ry)`` with its component across the wheel (heading θ + β, from the
    cos/sin of θ and β) scaled by ``share`` (:func:`carform_mj.control.shaped_field`)."""
    dc, ds = ct * cb - st * sb, st * cb + ct * sb
    along = rx * dc + ry * ds
    across = (-rx * ds + ry * dc) * share
    return along * dc - across * ds, along * ds + across * dc


@numba.njit(cache=CACHE)
def capped_feedback(fbx, fby, ffx, ffy, bound):
    """The feedforward ``ff`` plus the feedback ``fb``, the feedback's norm capped at the speed left
    beside the feedforward, ``bound − |ff|`` [m/s] (:func:`carform_mj.control.capped_feedback`)."""
    norm = math.hypot(fbx, fby)
    cap = max(bound - math.hypot(ffx, ffy), 0.0)
    if norm > cap:
        scale = cap / norm
        fbx *= scale
        fby *= scale
    return ffx + fbx, ffy + fby


@numba.njit(cache=CACHE)
def aware_inputs(v, u, ax, ay, c, s, sb, l3, e, side, speed, stall):
    """The saturation-aware allocation of α̇ ``(ax, ay)`` (:func:`carform_mj.control.aware_inputs`).

    ``(v, u)`` is ``A⁻¹ α̇``; ``c, s`` the cos/sin of the wheel's heading θ + β, ``sb`` sin β;
    ``side`` +1/−1 while the anti-windup state is at the upper/lower limit (:func:`steer_side`);
    ``speed`` the car's measured v (NaN where the state has none: the ideal model moves at its
    command); ``stall`` the stall-escape speed as a fraction of the desired |α̇|.
    """
    if speed == speed:  # the measured speed: the steering corrects α's normal motion for it
        u = (-s * ax + c * ay) / e - sb * speed
    if u * side > 0.0:
        # At the limit and u would push further: the wheel holds (u = 0) and v moves α as close to
        # α̇ as the held wheel allows, along g = l3·d + e·sin β·n (d, n: the wheel's heading, normal).
        gx, gy = l3 * c - e * sb * s, l3 * s + e * sb * c
        v = (gx * ax + gy * ay) / (gx * gx + gy * gy)
        u = 0.0
        creep = stall * math.hypot(ax, ay) / l3
        if abs(v) < creep:  # stalled with α̇ across the wheel: drive on around the lock circle
            v = creep
    return v, u


@numba.njit(cache=CACHE)
def steer_side(state, limit):
    """+1 (−1) while the anti-windup state is at or beyond the upper (lower) steering limit, else 0."""
    if state >= limit:
        return 1.0
    if state <= -limit:
        return -1.0
    return 0.0


@numba.njit(cache=CACHE)
def blocked_escape(v, measured, v_max, timer, direction, previous, dt, command, ratio, t_block, t_escape,
                   s_escape, decel):  # fmt: skip
    """The escape from a blocked drive for one car: ``(v, timer, direction, along)``
    (:func:`carform_mj.control.blocked_escape`, its numpy reference, whose constants are
    ``command, ratio, t_block, t_escape, s_escape, decel``: rows ``P_BLOCK_COMMAND`` …
    ``P_BLOCK_DECEL``); ``previous`` is the car's speed along its command one period before, and
    ``along`` the one now."""
    along = measured if v > 0 else -measured  # the car's speed in the commanded direction
    if timer < 0.0:  # backing off
        return -direction * s_escape * v_max, min(timer + dt, 0.0), direction, along
    # moving against its command is braking only while the car slows down as a drive brakes it
    braking = along <= -0.5 * ratio * abs(v) and along - previous > decel * v_max * dt
    if abs(v) > command * v_max and along < ratio * abs(v) and not braking:
        timer += dt
        if timer > t_block:
            return v, -t_escape, 1.0 if v > 0 else -1.0, along
        return v, timer, direction, along
    return v, 0.0, direction, along


@numba.njit(cache=CACHE)
def escape_robots(vu, speed, l3, p, pb, blocked, dt):
    """:func:`blocked_escape` of every robot of one simulation, in place: ``vu`` (N, 2) the law's
    ``(v, u)``, whose v becomes the escape's; ``speed`` (N,) the measured v [1/s]; ``l3`` (N,) [m];
    ``p`` the param table, read at column ``pb``; ``blocked`` (N, 3) the state (timer [s], direction,
    the speed along the command one period before [1/s]), updated; ``dt`` the control period [s].
    The physics backend and the envs' ``PaperController`` both run this."""
    for i in range(vu.shape[0]):
        vu[i, 0], blocked[i, 0], blocked[i, 1], blocked[i, 2] = blocked_escape(
            vu[i, 0], speed[i], p[P_ALPHA_SPEED, pb, i] / l3[i], blocked[i, 0], blocked[i, 1], blocked[i, 2],
            dt, p[P_BLOCK_COMMAND, pb, i], p[P_BLOCK_RATIO, pb, i], p[P_BLOCK_TIME, pb, i],
            p[P_ESCAPE_TIME, pb, i], p[P_ESCAPE_SPEED, pb, i], p[P_BLOCK_DECEL, pb, i])  # fmt: skip


@numba.njit(cache=CACHE)
def control_step(b, laws, extensions, net, traj, traj_entry, traj_step, dt, loop, speed, scratch):
    """One control period of batch entry ``b`` on a measured state: THE control step.

    The physics backend (one simulation or a batch, :func:`physics_control_step`), the actuated
    backend and :class:`CompiledLaw` (the dm-control ``PaperController``) run exactly this; the
    kinematic backend runs the same :func:`law` inside :func:`closed_loop_rates`, where RK4
    integrates the anti-windup state instead of this explicit-Euler step.

    Args:
        b: the batch entry.
        laws: the :class:`~carform_mj.kernels.Laws` (its ``feedback``: the steering angle fed back).
        extensions: ``None`` (no avoidance, the paper's law: the branches are compiled out) or the table
            ``laws.params``.
        net: ``None``, or the channel's :class:`~carform_mj.kernels.NetView` (with the own-pose
            noise ``net.noise``).
        traj: the :class:`~carform_mj.kernels.Trajectory`; the law reads its row
            ``(traj_entry, traj_step)``.
        traj_entry, traj_step: that row.
        dt: the control period [s].
        loop: the :class:`~carform_mj.kernels.LoopState`: reads ``pose`` (the physical β) and
            ``alpha`` (a MuJoCo site, or eq. 6 of the fed-back pose); advances row ``b`` of
            ``state`` by one explicit-Euler step of eq. (19) over ``dt``; writes ``held`` (the
            state the command was computed from), ``target`` (``sat`` of the new state, the
            steering servo's target [rad]) and ``inputs`` (the limited (v, u) of entry ``b``).
        speed: ``None``, or ``(B, N)`` each car's measured v [1/s] (:func:`measure_speed`), which
            the saturation-aware law's steering corrects for.
        scratch: ``(N, SCRATCH)`` work array.
    """
    pose, alpha, state, held, target = loop.pose, loop.alpha, loop.state, loop.held, loop.target
    vu = loop.inputs  # (v, u)
    p, feedback = laws.params, laws.feedback
    if net is not None:  # pruned with net None: the plain law
        noise = net.noise
    n = pose.shape[1]
    for i in range(n):
        if feedback == FB_INTERNAL:
            beta_fb = state[b, i]
        elif feedback == FB_COMMANDED:  # the servo's target, sat of the state
            beta_fb = min(max(state[b, i], -p[P_STEER_LIMIT, b, i]), p[P_STEER_LIMIT, b, i])
        else:
            beta_fb = pose[b, i, 3]
        scratch[i, S_AX] = alpha[b, i, 0]
        scratch[i, S_AY] = alpha[b, i, 1]
        scratch[i, S_CB] = math.cos(beta_fb)
        scratch[i, S_SB] = math.sin(beta_fb)
        scratch[i, S_CT] = math.cos(pose[b, i, 2])
        scratch[i, S_ST] = math.sin(pose[b, i, 2])
        scratch[i, S_TX] = alpha[b, i, 0]
        scratch[i, S_TY] = alpha[b, i, 1]
        if extensions is not None:
            scratch[i, S_SAT] = steer_side(state[b, i], p[P_STEER_LIMIT, b, i])
            scratch[i, S_SPD] = math.nan if speed is None else speed[b, i]
        if net is not None:
            measure_noisy(scratch, i, pose[b, i, 0], pose[b, i, 1], pose[b, i, 2], noise[b, i], net, b)
    law(b, laws, extensions, net, traj, traj_entry, traj_step, scratch, vu[b])
    for i in range(n):
        lim, ks = p[P_STEER_LIMIT, b, i], p[P_KS, b, i]
        s = state[b, i]
        held[b, i] = s
        s_new = s + dt * (vu[b, i, 1] - ks * (s - min(max(s, -lim), lim)))
        state[b, i] = s_new
        target[b, i] = min(max(s_new, -lim), lim)


@numba.njit(cache=CACHE)
def control_steps(active, laws, extensions, traj, traj_step, dt, loop, scratch):
    """:func:`control_step` of every active entry ``b`` (``active`` ``(B,)`` bool), each with its
    own m(t) row ``traj.m[b, traj_step]``; no channel, no measured speed."""
    for b in range(loop.pose.shape[0]):
        if active[b]:
            control_step(b, laws, extensions, None, traj, b, traj_step, dt, loop, None, scratch)


class CompiledLaw:
    """:meth:`carform_mj.control.Controller.command` compiled: :func:`control_step` for a control loop.

    The same law as the numpy reference (tested to 1e-12 over every combination of mode, steering
    feedback, feedforward, limits and avoidance). One call costs microseconds instead of the
    reference's hundreds, which matters where the law runs every control period.

    Args:
        controller: the law.
        batch: evaluate it on this many states at once (B): ``PaperController`` passes each
            robot's own view of the group as one batch entry.
    """

    def __init__(self, controller: Controller, *, batch: int = 1) -> None:
        self.controller = controller
        self.batch = int(batch)
        n = controller.num_robots
        self._laws, self._extensions = law_tables([controller], repeat=self.batch)
        self._active = np.ones(self.batch, dtype=np.bool_)
        self._scratch = np.empty((n, SCRATCH))
        # control_step's LoopState also carries the physical loops' memory, which it does not read
        self._md_prev, self._blocked = np.empty((self.batch, 2)), np.empty((self.batch, n, 2))

    def command(
        self, pose: np.ndarray, steer_state: np.ndarray, m: np.ndarray, m_dot: np.ndarray, alpha: np.ndarray
    ) -> np.ndarray:
        """Limited inputs ``([B,] N, 2)`` (v [1/s], u [rad/s]) from the measured pose ``([B,] N, 4)``,
        anti-windup state ``([B,] N)``, m, ṁ ``([B,] 2)`` [m, m/s] and α ``([B,] N, 2)`` [m]."""
        return self.step(pose, steer_state, m, m_dot, alpha, 0.0)[0]

    def step(
        self,
        pose: np.ndarray,
        steer_state: np.ndarray,
        m: np.ndarray,
        m_dot: np.ndarray,
        alpha: np.ndarray,
        dt: float,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """One control period: the inputs ``([B,] N, 2)``, the anti-windup state after ``dt``
        (explicit Euler of eq. 19, as :func:`carform_mj.control.steer_state_rate`) and the servo
        target ``sat`` of it, both ``([B,] N)``. Shapes as in :meth:`command`."""
        n, nb = self._scratch.shape[0], self.batch
        single = np.ndim(pose) == 2
        pose = np.ascontiguousarray(np.broadcast_to(pose, (nb, n, 4)), dtype=np.float64)
        alpha = np.ascontiguousarray(np.broadcast_to(alpha, (nb, n, 2)), dtype=np.float64)
        state = np.array(np.broadcast_to(steer_state, (nb, n)), dtype=np.float64)
        m_tab = np.ascontiguousarray(np.broadcast_to(m, (nb, 2)), dtype=np.float64)[:, None]
        md_tab = np.ascontiguousarray(np.broadcast_to(m_dot, (nb, 2)), dtype=np.float64)[:, None]
        vu, held, target = np.empty((nb, n, 2)), np.empty((nb, n)), np.empty((nb, n))
        loop = LoopState(pose, alpha, state, held, target, vu, self._md_prev, self._blocked)
        traj = Trajectory(m_tab, md_tab)
        control_steps(self._active, self._laws, self._extensions, traj, 0, dt, loop, self._scratch)
        if single:
            return vu[0], state[0], target[0]
        return vu, state, target
