"""Every compiled kernel of carform-mj, with public names: one module, one numba cache.

The backends (:mod:`carform_mj.backends.kinematic`, :mod:`carform_mj.backends.physics`), the
MuJoCo world read-outs (:mod:`carform_mj.world`), the metrics and the dm-control
``PaperController`` call these functions; each has a numpy reference elsewhere that the tests
compare it with on random inputs (``control.py`` for the laws, ``kinematics.py`` for eq. 6 and the
Ackermann relations, ``world.wheel_rates`` for the wheel rates, brute force for the distances).

**The one control step.** :func:`law` is the decentralized law of :mod:`carform_mj.control`
(formation 13 / marching 15, the avoidance field and the CBF filter, A⁻¹ in closed form, the
actuator limits). :func:`control_step` runs it on a measured state and advances the anti-windup
state of eq. (19) by one explicit-Euler period: the physics backend (single and batched, through
:func:`physics_control_step`) and :class:`CompiledLaw` (the envs' ``PaperController``) call it;
the kinematic backend calls :func:`law` at every RK4 stage (:func:`closed_loop_rates`).

**Open loop.** :func:`open_loop_segment` (RK4 of eq. 2 under input tables) and
:func:`open_loop_servo_step` (the tables through :func:`servo_targets`) drive the scenarios that
run no law (:mod:`carform_mj.openloop`).

**The actuated backend.** :func:`actuated_segment` runs the law of :func:`control_step` at the
physics backend's control period on a model car: the rolling body of eq. (2) behind the servos
(:func:`actuated_rates`), or with the slip tyre the dynamic body (:func:`dynamic_step`: the
slip tyre of :func:`tyre_deflection` and :func:`dugoff`, which MuJoCo's :func:`slip_tyre_forces`
also runs, and the chassis contacts of :func:`chassis_contacts`). Their tables' rows are
``A_*`` and ``D_*``, their state columns ``X_*``.

**Layouts.** Per-robot parameters travel as one ``(NUM_PARAMS, B, N)`` table, built by
:func:`param_table`, whose rows are named:

==================  ==========================================================================
``P_L3, P_E``       wheelbase l3, control-point distance e [m]
``P_STEER_LIMIT``   b* [rad] (``inf``: none)
``P_V_MAX``         bound on |v| [1/s] (``inf``: none); ``P_U_MAX``: bound on |u| [rad/s]
``P_K, P_KS``       law gain k [1/s], anti-windup gain k_s [1/s]
``P_RADIUS``        avoidance radius R [m]; ``P_SAFETY``: safety distance r [m]
``P_GAIN``          avoidance gain [m²/s] (0: no field); ``P_REACH``: sensing reach [m]
``P_SWIRL``         turn of the repulsion [rad]; ``P_MAX_RATE``: its bound [m/s]
``P_CBF_RATE``      CBF rate γ [1/s] (0: no filter)
==================  ==========================================================================

The law's per-robot work array ``scratch`` ``(N, SCRATCH)`` has the columns ``S_AX, S_AY`` (α as
the robot measures it), ``S_CB, S_SB`` (cos/sin of its fed-back β), ``S_CT, S_ST`` (of its measured
θ), ``S_TX, S_TY`` (its true α, which the others sense), three columns from ``S_CBF`` (the CBF
filter's constraint rows) and, last, ``S_HEAD, S_NEXT, S_LIST, S_META`` (the avoidance grid's
buckets, chains, candidate list and cell size, :func:`grid_build`). A non-ideal network travels as
a :class:`NetView`.

Optional features are ``None``-typed arguments (``net``, ``ext``) so that numba compiles the plain
law without their branches: the paper's law costs what it did. Everything is indexed element by
element: an array view in an inner loop costs more reference counting than the arithmetic.
Compiled with ``cache=True``: numba keys its cache on this file, which holds every kernel, so an
edit anywhere here recompiles everything that could depend on it.

Why one module: numba's on-disk cache tracks a function's own source file only. A kernel that
calls a kernel of another file keeps running the old callee's machine code after that file
changes (this project once deleted cache files at import to work around it). With every kernel
in this file, the cache is always consistent, so its length is by design.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import TYPE_CHECKING, NamedTuple

import numba
import numpy as np

if TYPE_CHECKING:
    from carform_mj.control import Controller
    from carform_mj.network import Channel

# Rows of the parameter table (param_table).
P_L3, P_E, P_STEER_LIMIT, P_V_MAX, P_U_MAX, P_K, P_KS = 0, 1, 2, 3, 4, 5, 6
P_RADIUS, P_SAFETY, P_GAIN, P_REACH, P_SWIRL, P_MAX_RATE, P_CBF_RATE = 7, 8, 9, 10, 11, 12, 13
P_AWARE, P_ALPHA_SPEED, P_LATERAL, P_STALL, P_FIELD_STEER = 14, 15, 16, 17, 18
# The saturation-aware law's blocked-drive escape (control.blocked_escape: its constants).
P_BLOCK_COMMAND, P_BLOCK_RATIO, P_BLOCK_TIME, P_ESCAPE_TIME, P_ESCAPE_SPEED = 19, 20, 21, 22, 23
NUM_PARAMS = 24

# The steering angle the law feeds back (``internal`` argument): the measured wheel, the anti-windup
# state, or its saturation, the servo's target (control.STEER_FEEDBACK).
FB_PHYSICAL, FB_INTERNAL, FB_COMMANDED = 0, 1, 2
FEEDBACK = {"physical": FB_PHYSICAL, "internal": FB_INTERNAL, "commanded": FB_COMMANDED}

# Columns of the law's scratch array.
S_AX, S_AY, S_CB, S_SB, S_CT, S_ST, S_TX, S_TY, S_CBF, S_SAT, S_SPD = 0, 1, 2, 3, 4, 5, 6, 7, 8, 11, 12
SCRATCH = 13
# The spatial grid of the avoidance field and the CBF filter (grid_build) keeps its bucket lists in
# four more columns after the law's own, wherever those end.
S_HEAD, S_NEXT, S_LIST, S_META = SCRATCH, SCRATCH + 1, SCRATCH + 2, SCRATCH + 3
SCRATCH += 4
GRID_MIN = 64
"""Robots from which the avoidance field and the CBF filter find the robots within reach on a
spatial grid (O(N) per law call) instead of scanning all pairs (O(N²)); the same result, bitwise."""


class NetView(NamedTuple):
    """What the kernels read of a :class:`carform_mj.network.Channel` (its live arrays).

    Attributes:
        recv: ``(B, E, 2)`` the α last received over each edge [m].
        on: ``(B, E)`` bool, whether each edge is in use now.
        use_own: whether each robot's own α is the delayed ``own`` (``own_delay`` > 0).
        own: ``(B, N, 2)`` each robot's own α as its law sees it [m].
    """

    recv: np.ndarray
    on: np.ndarray
    use_own: bool
    own: np.ndarray


class ChannelState(NamedTuple):
    """The rest of a :class:`carform_mj.network.Channel` that :func:`channel_exchange` needs, beside
    its :class:`NetView` and ``noise`` (built by :func:`channel_state`).

    Attributes:
        history: ``(B, D, N, 2)`` the α sent at the last D exchanges, slot ``k mod D`` [m].
        lag, own_lag: ``(B, E)``, ``(B,)`` the edges' and the own delay in exchanges.
        sender, receiver: ``(E,)`` each edge's robots j → i.
        loss, alpha_sigma, radius: ``(B,)`` loss probability, α noise σ [m], sensing radius [m].
        pose_sigma: ``(B, 3)`` own-pose noise σ (x, y [m], θ [rad]).
        sched_t: ``(B, S)`` the schedule's start times [s] (``inf`` past the last), and
        sched_on: ``(B, S, E)`` its edges in use; ``nsched`` ``(B,)`` entries (0: no schedule).
        period: the exchange period [s].
        rngs: one ``numpy.random.Generator`` per entry (a ``numba.typed.List``): the channel's own
            streams, which the compiled exchange advances as :meth:`~carform_mj.network.Channel.exchange`
            would.
    """

    history: np.ndarray
    lag: np.ndarray
    own_lag: np.ndarray
    sender: np.ndarray
    receiver: np.ndarray
    loss: np.ndarray
    alpha_sigma: np.ndarray
    pose_sigma: np.ndarray
    radius: np.ndarray
    sched_t: np.ndarray
    sched_on: np.ndarray
    nsched: np.ndarray
    period: float
    rngs: object


def net_view(channel: Channel) -> NetView:
    """The :class:`NetView` of ``channel``'s live arrays, which the law reads."""
    return NetView(channel.recv, channel.on, channel.use_own, channel.own)


def channel_state(channel: Channel) -> ChannelState:
    """The :class:`ChannelState` of ``channel``: views of its live arrays, its configurations'
    parameters per entry, and its generators, so that :func:`channel_exchange` continues it."""
    from numba.typed import List

    configs = channel.configs
    b, e = channel.recv.shape[:2]
    nsched = np.array([len(c.schedule) for c in configs], dtype=np.int64)
    sched_t = np.full((b, max(1, int(nsched.max()))), np.inf)
    sched_on = np.ones((b, sched_t.shape[1], e), dtype=np.bool_)
    for k, c in enumerate(configs):
        for j, (start, edges) in enumerate(c.schedule):
            sched_t[k, j], sched_on[k, j] = start, edges
    return ChannelState(
        history=channel.history,
        lag=np.ascontiguousarray(channel.lag, dtype=np.int64),
        own_lag=np.ascontiguousarray(channel.own_lag, dtype=np.int64),
        sender=np.ascontiguousarray(channel.sender, dtype=np.int64),
        receiver=np.ascontiguousarray(channel.receiver, dtype=np.int64),
        loss=np.array([c.loss for c in configs]),
        alpha_sigma=np.array([c.alpha_noise for c in configs]),
        pose_sigma=np.array([c.pose_noise for c in configs], dtype=np.float64).reshape(b, 3),
        radius=np.array([c.sensing_radius for c in configs]),
        sched_t=sched_t,
        sched_on=sched_on,
        nsched=nsched,
        period=float(channel.period),
        rngs=List(channel.generators),
    )


def param_table(controllers: Sequence[Controller]) -> np.ndarray:
    """The ``(NUM_PARAMS, B, N)`` parameter table of B laws on N robots (rows ``P_*`` above)."""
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
            p[P_BLOCK_COMMAND : P_ESCAPE_SPEED + 1, b] = np.array(c.escape)[:, None]
    return p


@numba.njit(cache=True)
def alpha_point(x, y, ct, st, cb, sb, l3, e):
    """Eq. (6), the one compiled form: α = (x, y) + l3·(cos θ, sin θ) + e·(cos(θ+β), sin(θ+β)),
    from cos/sin of θ (``ct``, ``st``) and of β (``cb``, ``sb``), θ+β by the addition formulas.
    :func:`carform_mj.kinematics.alpha` is its numpy reference."""
    return x + l3 * ct + e * (ct * cb - st * sb), y + l3 * st + e * (st * cb + ct * sb)


@numba.njit(cache=True)
def _qp_worst(cons, x, y):
    out = -np.inf
    for k in range(cons.shape[0]):
        out = max(out, cons[k, 2] - cons[k, 0] * x - cons[k, 1] * y)
    return out


@numba.njit(cache=True)
def qp2(ux, uy, cons):
    """:func:`carform_mj.control.qp2` compiled: ``argmin |x − u|²`` s.t. ``cons[k, :2]·x ≥ cons[k, 2]``,
    by enumerating the active sets of the 2-D QP (the same candidates in the same order)."""
    m = cons.shape[0]
    scale = 1.0
    for k in range(m):
        for c in range(3):
            scale = max(scale, abs(cons[k, c]))
    tol = 1e-12 * scale
    if _qp_worst(cons, ux, uy) <= tol:
        return ux, uy
    bx, by, best_cost = ux, uy, np.inf
    lx, ly, least_worst = ux, uy, np.inf
    for k in range(m + m * (m - 1) // 2):
        if k < m:  # projection onto constraint line k
            ax, ay, c = cons[k, 0], cons[k, 1], cons[k, 2]
            nn = ax * ax + ay * ay
            if not nn > 0.0:
                continue
            t = (c - ax * ux - ay * uy) / nn
            x, y = ux + t * ax, uy + t * ay
        else:  # vertex of constraint lines (q, r), in the order of control._qp2
            idx = k - m
            q = 0
            while idx >= m - 1 - q:
                idx -= m - 1 - q
                q += 1
            r = q + 1 + idx
            a0, a1, c0 = cons[q, 0], cons[q, 1], cons[q, 2]
            b0, b1, c1 = cons[r, 0], cons[r, 1], cons[r, 2]
            det = a0 * b1 - a1 * b0
            if not abs(det) > 1e-12 * scale * scale:
                continue
            x, y = (c0 * b1 - a1 * c1) / det, (a0 * c1 - c0 * b0) / det
        w = _qp_worst(cons, x, y)
        cost = (x - ux) ** 2 + (y - uy) ** 2
        if w <= tol and cost < best_cost:
            bx, by, best_cost = x, y, cost
        if w < least_worst:
            lx, ly, least_worst = x, y, w
    if best_cost < np.inf:
        return bx, by
    return lx, ly


@numba.njit(cache=True)
def first_with(p, row, b):
    """The first robot of entry ``b`` whose parameter ``row`` is > 0 (N if none)."""
    n = p.shape[2]
    for j in range(n):
        if p[row, b, j] > 0.0:
            return j
    return n


@numba.njit(cache=True)
def grid_build(scratch, p, b):
    """Put every robot's true α (``S_TX, S_TY``) of entry ``b`` on a grid of at most N square cells
    at least a little wider than the largest sensing reach: ``S_HEAD`` holds each cell's first
    robot, ``S_NEXT`` the next one in its cell (−1 at the end; each list in increasing j), and
    ``S_META`` rows 0-6 the cell size, the grid's corner, its columns and rows, and the robot whose
    candidates ``S_LIST`` holds (−1: none) and their number. Every robot
    within reach of robot i is then in one of the 9 cells around i's. A non-finite position or
    reach leaves the cell size 0: :func:`grid_candidates` then says "scan all pairs"."""
    n = scratch.shape[0]
    reach = 0.0
    for j in range(n):
        reach = max(reach, p[P_REACH, b, j])
    x0, y0, x1, y1 = np.inf, np.inf, -np.inf, -np.inf
    for j in range(n):
        x0, x1 = min(x0, scratch[j, S_TX]), max(x1, scratch[j, S_TX])
        y0, y1 = min(y0, scratch[j, S_TY]), max(y1, scratch[j, S_TY])
    width, height = x1 - x0, y1 - y0
    # |Δx| < reach ≤ cell/1.001: the two cells' indices differ by at most 1 after rounding.
    cell = reach * 1.001
    if not (math.isfinite(cell) and cell > 0.0 and math.isfinite(width) and math.isfinite(height)):
        scratch[0, S_META] = 0.0
        return
    cell = max(cell, 1e-9 * max(width, height))  # the cell indices stay far within an int64
    cols, rows = np.int64(width / cell) + 1, np.int64(height / cell) + 1
    while cols * rows > n:  # at most N cells: one column of the scratch array holds their heads
        cell *= 1.25
        cols, rows = np.int64(width / cell) + 1, np.int64(height / cell) + 1
    scratch[0, S_META], scratch[1, S_META], scratch[2, S_META] = cell, x0, y0
    scratch[3, S_META], scratch[4, S_META] = cols, rows
    scratch[5, S_META] = -1.0  # no robot's candidates in S_LIST yet (see cbf_filter)
    for h in range(cols * rows):
        scratch[h, S_HEAD] = -1.0
    for j in range(n - 1, -1, -1):  # pushed in decreasing j: each cell's list in increasing j
        h = np.int64((scratch[j, S_TX] - x0) / cell) * rows + np.int64((scratch[j, S_TY] - y0) / cell)
        scratch[j, S_NEXT] = scratch[h, S_HEAD]
        scratch[h, S_HEAD] = j


@numba.njit(cache=True)
def grid_candidates(scratch, i, reach2):
    """The robots j ≠ i whose true α is within ``sqrt(reach2)`` of robot i's (the all-pairs test,
    ``d2 < reach2``, on the same numbers), in increasing j in ``S_LIST`` rows 0 … k−1: returns k, or
    −1 without a usable grid (:func:`grid_build`)."""
    cell = scratch[0, S_META]
    if cell == 0.0:
        return -1
    x0, y0 = scratch[1, S_META], scratch[2, S_META]
    cols, rows = np.int64(scratch[3, S_META]), np.int64(scratch[4, S_META])
    xi, yi = scratch[i, S_TX], scratch[i, S_TY]
    cx, cy = np.int64((xi - x0) / cell), np.int64((yi - y0) / cell)
    k = 0
    for gx in range(max(cx - 1, 0), min(cx + 2, cols)):
        for gy in range(max(cy - 1, 0), min(cy + 2, rows)):
            j = np.int64(scratch[gx * rows + gy, S_HEAD])
            while j >= 0:
                dx = xi - scratch[j, S_TX]
                dy = yi - scratch[j, S_TY]
                if j != i and dx * dx + dy * dy < reach2:
                    at = k  # insertion: the list stays in increasing j, the all-pairs order
                    while at > 0 and scratch[at - 1, S_LIST] > j:
                        scratch[at, S_LIST] = scratch[at - 1, S_LIST]
                        at -= 1
                    scratch[at, S_LIST] = j
                    k += 1
                j = np.int64(scratch[j, S_NEXT])
    return k


@numba.njit(cache=True)
def avoidance_field(scratch, i, p, b):
    """Robot i's avoidance field (:func:`carform_mj.control.avoidance_alpha_rate`): the sum over the
    robots within its reach (true α in ``scratch[:, S_TX : S_TY + 1]``), turned by the swirl, bounded.

    From :data:`GRID_MIN` robots on, the robots within reach come from the spatial grid
    (:func:`grid_candidates`), built at the first avoidance call of each law call (the law visits
    the robots in order, the field before the filter), and are summed in increasing j as the
    all-pairs scan does: the same terms in the same order, so the same result, bitwise.
    """
    big, small, reach = p[P_RADIUS, b, i] ** 2, p[P_SAFETY, b, i] ** 2, p[P_REACH, b, i] ** 2
    n = scratch.shape[0]
    k = -1
    if n >= GRID_MIN:
        if i == first_with(p, P_GAIN, b) and i <= first_with(p, P_CBF_RATE, b):
            grid_build(scratch, p, b)
        k = grid_candidates(scratch, i, reach)
        scratch[5, S_META], scratch[6, S_META] = i, k  # the filter, next, reuses robot i's candidates
    px = 0.0
    py = 0.0
    for m in range(n if k < 0 else k):
        j = m if k < 0 else np.int64(scratch[m, S_LIST])
        dx = scratch[i, S_TX] - scratch[j, S_TX]
        dy = scratch[i, S_TY] - scratch[j, S_TY]
        d2 = dx * dx + dy * dy
        if j != i and d2 < reach:
            den = max(d2 - small, 1e-3 * (big - small))
            coef = 4.0 * (big - d2) * (big - small) / den**3
            px += coef * dx
            py += coef * dy
    swirl, gain = p[P_SWIRL, b, i], p[P_GAIN, b, i]
    cs, sn = (1.0, swirl) if swirl == 0.0 else (math.cos(swirl), math.sin(swirl))  # cos, sin of ±0 exactly
    rx = gain * (cs * px - sn * py)
    ry = gain * (sn * px + cs * py)
    bound = p[P_MAX_RATE, b, i]
    if not rx * rx + ry * ry < 0.98 * bound * bound:  # else |r| ≤ bound for sure: no hypot needed
        norm = math.hypot(rx, ry)
        if norm > bound:
            scale = bound / norm
            rx *= scale
            ry *= scale
    return rx, ry


@numba.njit(cache=True)
def cbf_filter(scratch, i, p, b, ax, ay):
    """Robot i's desired α̇ through the CBF filter (:func:`carform_mj.control.cbf_filter`); the
    constraint rows go in ``scratch[:, S_CBF : S_CBF + 3]``, one per robot within reach in
    increasing j, found on the spatial grid from :data:`GRID_MIN` robots on (see
    :func:`avoidance_field`; the grid is built here when no field call came first)."""
    small, reach = p[P_SAFETY, b, i] ** 2, p[P_REACH, b, i] ** 2
    n = scratch.shape[0]
    k = -1
    if n >= GRID_MIN:
        if i == first_with(p, P_CBF_RATE, b) and i < first_with(p, P_GAIN, b):
            grid_build(scratch, p, b)
        if scratch[5, S_META] == i:  # the field's candidates for robot i, a moment ago
            k = np.int64(scratch[6, S_META])
        else:
            k = grid_candidates(scratch, i, reach)
    m = 0
    scale = 1.0  # qp2's scale and its worst constraint at (ax, ay), in its order: as it would find
    worst = -np.inf
    for q in range(n if k < 0 else k):
        j = q if k < 0 else np.int64(scratch[q, S_LIST])
        dx = scratch[i, S_TX] - scratch[j, S_TX]
        dy = scratch[i, S_TY] - scratch[j, S_TY]
        d2 = dx * dx + dy * dy
        if j != i and d2 < reach:
            r0, r1, r2 = 2.0 * dx, 2.0 * dy, -0.5 * p[P_CBF_RATE, b, i] * (d2 - small)
            scratch[m, S_CBF], scratch[m, S_CBF + 1], scratch[m, S_CBF + 2] = r0, r1, r2
            scale = max(max(max(scale, abs(r0)), abs(r1)), abs(r2))
            worst = max(worst, r2 - r0 * ax - r1 * ay)
            m += 1
    if m == 0 or worst <= 1e-12 * scale:  # no constraint is active: qp2 returns (ax, ay) itself
        return ax, ay
    return qp2(ax, ay, scratch[:m, S_CBF : S_CBF + 3])


@numba.njit(cache=True)
def law(scratch, m_tab, md_tab, bm, tm, p, b, indptr, nbr, off, marching, leader, ff_paper, net, ext, vu):
    """Limited inputs ``vu`` ``(N, 2)`` of the N robots of batch entry ``b`` (the law of control.py).

    ``scratch`` ``(N, SCRATCH)`` holds each robot's α as it measures it, cos/sin of its fed-back β
    and of its measured θ, and its true α (what the others sense, for the avoidance field); m, ṁ
    are ``m_tab[bm, tm]``, ``md_tab[bm, tm]``; ``p`` is the ``(NUM_PARAMS, B, N)`` parameter table
    of :func:`param_table`. Robot i reads its own row, the rows of its CSR neighbour block, if it is
    the leader m(t), and with avoidance on the α of every robot within its reach (sensed).
    ``net``: ``None`` (the neighbours' current α) or a :class:`NetView`: the
    neighbours' α are then the values last received over each edge, ``recv[b, q]``, and edges with
    ``on[b, q]`` false drop out (:class:`carform_mj.network.Channel`); the caller puts robot i's
    own α as its law sees it in ``scratch[i, S_AX : S_AY + 1]`` (:func:`measure_noisy`). ``ext``:
    ``None`` (no robot has avoidance) or anything else (the field and filter of the rows
    ``P_RADIUS`` … ``P_CBF_RATE``).
    Both are ``None`` on the plain path so that numba compiles it without those branches (it
    prunes ``is None`` tests of ``None``-typed arguments): the paper's law costs what it did.

    Everything is indexed element by element: an array view in this inner loop costs more
    reference counting than the arithmetic.
    """
    for i in range(scratch.shape[0]):
        l3, e, vmax, umax, k = p[P_L3, b, i], p[P_E, b, i], p[P_V_MAX, b, i], p[P_U_MAX, b, i], p[P_K, b, i]
        aware = ext is not None and p[P_AWARE, b, i] > 0.0
        gx = 0.0
        gy = 0.0
        terms = 0  # the consensus sum's terms in use (the saturation-aware shaping's degree)
        for q in range(indptr[i], indptr[i + 1]):
            j = nbr[q]
            if net is not None:  # what robot i last received over edge q (network.Channel), if in use
                if not net.on[b, q]:
                    continue
                ajx, ajy = net.recv[b, q, 0], net.recv[b, q, 1]
            else:
                ajx, ajy = scratch[j, S_AX], scratch[j, S_AY]
            gx += scratch[i, S_AX] - ajx - off[b, q, 0]
            gy += scratch[i, S_AY] - ajy - off[b, q, 1]
            terms += 1
        ax = -k * gx
        ay = -k * gy
        fx = 0.0
        fy = 0.0
        if marching:
            if i == leader:
                ax -= k * (scratch[i, S_AX] - m_tab[bm, tm, 0])
                ay -= k * (scratch[i, S_AY] - m_tab[bm, tm, 1])
                terms += 1
            ff = -0.5 * k if ff_paper else 1.0
            fx = ff * md_tab[bm, tm, 0]
            fy = ff * md_tab[bm, tm, 1]
            ax += fx
            ay += fy
        if ext is not None:
            bound = 0.0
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


@numba.njit(cache=True)
def speed_bound(l3, sin_beta, alpha_speed, lateral):
    """The saturation-aware law's bound on |α̇| [m/s]: ``alpha_speed`` (l3·v_max), and where a lateral
    acceleration bound is set the speed at which the current steering stays within it,
    ``l3·sqrt(lateral / (l3·|sin β|))``; 0 for no bound (:func:`carform_mj.control.speed_bound`)."""
    bound = alpha_speed
    if lateral > 0.0 and sin_beta != 0.0:
        grip = l3 * math.sqrt(lateral / (l3 * abs(sin_beta)))
        bound = grip if bound <= 0.0 else min(bound, grip)
    return bound


@numba.njit(cache=True)
def shaped_field(rx, ry, ct, st, cb, sb, share):
    """The avoidance field ``(rx, ry)`` with its component across the wheel (heading θ + β, from the
    cos/sin of θ and β) scaled by ``share`` (:func:`carform_mj.control.shaped_field`)."""
    dc, ds = ct * cb - st * sb, st * cb + ct * sb
    along = rx * dc + ry * ds
    across = (-rx * ds + ry * dc) * share
    return along * dc - across * ds, along * ds + across * dc


@numba.njit(cache=True)
def blocked_escape(v, measured, v_max, timer, direction, dt, command, ratio, t_block, t_escape, s_escape):
    """The escape from a blocked drive for one car: ``(v, timer, direction)``
    (:func:`carform_mj.control.blocked_escape`, its numpy reference, whose constants are
    ``command, ratio, t_block, t_escape, s_escape``: rows ``P_BLOCK_COMMAND`` … ``P_ESCAPE_SPEED``)."""
    if timer < 0.0:  # backing off
        return -direction * s_escape * v_max, min(timer + dt, 0.0), direction
    along = measured if v > 0 else -measured  # the car's speed in the commanded direction
    if abs(v) > command * v_max and -0.5 * ratio * abs(v) < along < ratio * abs(v):
        timer += dt
        if timer > t_block:
            return v, -t_escape, 1.0 if v > 0 else -1.0
        return v, timer, direction
    return v, 0.0, direction


@numba.njit(cache=True)
def escape_robots(vu, speed, l3, p, pb, blocked, dt):
    """:func:`blocked_escape` of every robot of one simulation, in place: ``vu`` (N, 2) the law's
    ``(v, u)``, whose v becomes the escape's; ``speed`` (N,) the measured v [1/s]; ``l3`` (N,) [m];
    ``p`` the param table, read at column ``pb``; ``blocked`` (N, 2) the state (timer [s], direction),
    updated; ``dt`` the control period [s]. The physics backend and the envs' ``PaperController`` both
    run this."""
    for i in range(vu.shape[0]):
        vu[i, 0], blocked[i, 0], blocked[i, 1] = blocked_escape(
            vu[i, 0], speed[i], p[P_ALPHA_SPEED, pb, i] / l3[i], blocked[i, 0], blocked[i, 1], dt,
            p[P_BLOCK_COMMAND, pb, i], p[P_BLOCK_RATIO, pb, i], p[P_BLOCK_TIME, pb, i],
            p[P_ESCAPE_TIME, pb, i], p[P_ESCAPE_SPEED, pb, i])  # fmt: skip


@numba.njit(cache=True)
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


@numba.njit(cache=True)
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


@numba.njit(cache=True)
def steer_side(state, limit):
    """+1 (−1) while the anti-windup state is at or beyond the upper (lower) steering limit, else 0."""
    if state >= limit:
        return 1.0
    if state <= -limit:
        return -1.0
    return 0.0


@numba.njit(cache=True)
def measure_noisy(scratch, i, x, y, theta, noise, net, b):
    """Robot i's own measurement with pose error ``noise`` (x, y, θ): α becomes
    ``(p + n_xy) + R(n_θ)·(α − p)`` and the heading ``θ + n_θ`` (network.py), with α its own α of
    ``own_delay`` earlier when ``net`` has one. The true α stays in ``S_TX``, ``S_TY``."""
    c, s = math.cos(noise[2]), math.sin(noise[2])
    ax, ay = scratch[i, S_TX], scratch[i, S_TY]
    if net.use_own:
        ax, ay = net.own[b, i, 0], net.own[b, i, 1]
    dx, dy = ax - x, ay - y
    scratch[i, S_AX] = x + noise[0] + c * dx - s * dy
    scratch[i, S_AY] = y + noise[1] + s * dx + c * dy
    scratch[i, S_CT] = math.cos(theta + noise[2])
    scratch[i, S_ST] = math.sin(theta + noise[2])


@numba.njit(cache=True)
def noisy_measurement(x, y, theta, ct, st, ax, ay, nx, ny, nt, c, s):
    """:func:`measure_noisy` on scalars: robot i's α ``(ax, ay)`` and heading θ (cos/sin ``ct``,
    ``st``) measured with the pose error ``(nx, ny, nt)`` (cos/sin ``c``, ``s``) about its rear
    axle ``(x, y)``: the measured α and cos, sin of θ + nt (without a heading error, the true ones:
    θ + 0 is θ, bitwise, but for θ = −0). Scalars only, so that the RK stage inlines it: a call with
    array arguments costs their reference counting, ~0.1 µs per robot and stage."""
    dx, dy = ax - x, ay - y
    mx = x + nx + c * dx - s * dy
    my = y + ny + s * dx + c * dy
    if nt == 0.0 and theta != 0.0:
        return mx, my, ct, st
    return mx, my, math.cos(theta + nt), math.sin(theta + nt)


@numba.njit(cache=True)
def channel_exchange(b, k, t, alpha, net, noise, chan):
    """Exchange ``k`` (at time ``t`` [s]) of entry ``b`` given every robot's true α ``(N, 2)`` now:
    :meth:`carform_mj.network.Channel.exchange`, compiled, bit for bit (the same draws from the
    entry's generator in the same order: losses, α noise, pose noise; the same arithmetic). A
    ``(B, N, 5)`` ``noise`` also gets the cos and sin of each heading error (:func:`closed_loop_rates`)."""
    history, depth = chan.history, chan.history.shape[1]
    n, e = alpha.shape[0], chan.sender.shape[0]
    rng = chan.rngs[b]
    slot_now = k % depth
    for i in range(n):
        for d in range(2):
            if k == 0:  # every slot: α(0) until real messages arrive
                for slot in range(depth):
                    history[b, slot, i, d] = alpha[i, d]
            else:
                history[b, slot_now, i, d] = alpha[i, d]
    lost = rng.random(e) < chan.loss[b]
    jitter = rng.standard_normal((e, 2))
    pose = rng.standard_normal((n, 3))
    for i in range(n):
        for d in range(3):
            noise[b, i, d] = pose[i, d] * chan.pose_sigma[b, d]
        if noise.shape[2] == 5:  # held until the next exchange: computed once, not per RK stage
            noise[b, i, 3], noise[b, i, 4] = math.cos(noise[b, i, 2]), math.sin(noise[b, i, 2])
    own = (k - min(chan.own_lag[b], k)) % depth
    for i in range(n):
        net.own[b, i, 0] = history[b, own, i, 0]
        net.own[b, i, 1] = history[b, own, i, 1]
    current = -1
    if chan.nsched[b] > 0:  # the last schedule entry started by t (np.searchsorted, side "right")
        x = t + 1e-9 * chan.period
        for j in range(chan.nsched[b]):
            if chan.sched_t[b, j] <= x:
                current = j
    for q in range(e):
        if k == 0 or not lost[q]:
            slot = (k - min(chan.lag[b, q], k)) % depth
            j = chan.sender[q]
            net.recv[b, q, 0] = history[b, slot, j, 0] + jitter[q, 0] * chan.alpha_sigma[b]
            net.recv[b, q, 1] = history[b, slot, j, 1] + jitter[q, 1] * chan.alpha_sigma[b]
        on = True
        if current >= 0:
            on = chan.sched_on[b, current, q]
        if math.isfinite(chan.radius[b]):
            i, j = chan.receiver[q], chan.sender[q]
            on = on and np.hypot(alpha[i, 0] - alpha[j, 0], alpha[i, 1] - alpha[j, 1]) <= chan.radius[b]
        net.on[b, q] = on


@numba.njit(cache=True)
def measure_exchange(active, qpos, state, internal, free_qpos, steer_qpos, l1, l3, e, steer_limit, ackermann,
                     pose, alpha, exchange, k, t, net, noise, chan):  # fmt: skip
    """The physics loop's channel step before the law: :func:`measure_qpos`, then with ``exchange``
    exchange ``k`` at time ``t`` [s] of every active simulation (:func:`channel_exchange` of the
    measured α) -- one call where the loop measured, then ran the channel in numpy."""
    measure_qpos(active, qpos, state, internal, free_qpos, steer_qpos, l1, l3, e, steer_limit, ackermann,
                 pose, alpha)  # fmt: skip
    if exchange:
        for b in range(qpos.shape[0]):
            if active[b]:
                channel_exchange(b, k, t, alpha[b], net, noise, chan)


@numba.njit(cache=True)
def closed_loop_rates(state, m_tab, md_tab, bm, tm, p, b, indptr, nbr, off, marching, leader, internal,
                      ff_paper, net, ext, noise, scratch, rate, vu):  # fmt: skip
    """Closed-loop rates ``rate`` ``(N, 4)`` and inputs ``vu`` of batch entry ``b`` at one RK stage.

    ``state`` ``(N, 4)`` is (x, y, θ, β_state). Four trigonometric calls per robot (cos/sin of θ
    and of the fed-back β; θ+β by the addition formulas) keep this at tens of nanoseconds.
    """
    n = state.shape[0]
    # Every robot's own α: what it broadcasts to its neighbours.
    for i in range(n):
        l3, e, lim = p[P_L3, b, i], p[P_E, b, i], p[P_STEER_LIMIT, b, i]
        beta_fb = state[i, 3] if internal == FB_INTERNAL else min(max(state[i, 3], -lim), lim)
        ct, st = math.cos(state[i, 2]), math.sin(state[i, 2])
        cb, sb = math.cos(beta_fb), math.sin(beta_fb)
        scratch[i, S_AX], scratch[i, S_AY] = alpha_point(state[i, 0], state[i, 1], ct, st, cb, sb, l3, e)
        scratch[i, S_CB] = cb
        scratch[i, S_SB] = sb
        scratch[i, S_CT] = ct
        scratch[i, S_ST] = st
        if ext is not None:
            scratch[i, S_SAT] = steer_side(state[i, 3], lim)
            scratch[i, S_SPD] = math.nan
        if net is not None or ext is not None:  # the true α, which the others sense
            scratch[i, S_TX] = scratch[i, S_AX]
            scratch[i, S_TY] = scratch[i, S_AY]
        if net is not None:  # its own measurement (measure_noisy), with the errors drawn at the exchange
            rate[i, 0], rate[i, 1] = ct, st  # the true heading's, kept for the motion below
            ax, ay = scratch[i, S_TX], scratch[i, S_TY]
            if net.use_own:
                ax, ay = net.own[b, i, 0], net.own[b, i, 1]
            nt = noise[b, i, 2]
            if noise.shape[2] == 5:  # cos, sin of the heading error, computed at the exchange
                c, s = noise[b, i, 3], noise[b, i, 4]
            else:
                c, s = math.cos(nt), math.sin(nt)
            x, y, nx, ny = state[i, 0], state[i, 1], noise[b, i, 0], noise[b, i, 1]
            measured = noisy_measurement(x, y, state[i, 2], ct, st, ax, ay, nx, ny, nt, c, s)
            scratch[i, S_AX], scratch[i, S_AY], scratch[i, S_CT], scratch[i, S_ST] = measured
    law(scratch, m_tab, md_tab, bm, tm, p, b, indptr, nbr, off, marching, leader, ff_paper, net, ext, vu)
    # The car moves with the physical angle sat(β_state): eq. (2), and the anti-windup (19).
    for i in range(n):
        l3, lim, ks = p[P_L3, b, i], p[P_STEER_LIMIT, b, i], p[P_KS, b, i]
        cb, sb, ct, st = scratch[i, S_CB], scratch[i, S_SB], scratch[i, S_CT], scratch[i, S_ST]
        if net is not None:  # the law saw the measured heading; the car turns with its true one
            ct, st = rate[i, 0], rate[i, 1]
        beta_state = state[i, 3]
        beta = min(max(beta_state, -lim), lim)
        if internal == FB_INTERNAL:
            cb, sb = math.cos(beta), math.sin(beta)
        v = vu[i, 0]
        speed = l3 * cb * v
        rate[i, 0] = speed * ct
        rate[i, 1] = speed * st
        rate[i, 2] = sb * v
        rate[i, 3] = vu[i, 1] - ks * (beta_state - beta)


@numba.njit(cache=True)
def control_step(b, pose, alpha, state, m_tab, md_tab, bm, tm, p, indptr, nbr, off, marching, leader,
                 internal, ff_paper, net, ext, noise, dt, scratch, vu, held, target, speed):  # fmt: skip
    """One control period of batch entry ``b`` on a measured state: THE control step.

    The physics backend (one simulation or a batch, :func:`physics_control_step`) and
    :class:`CompiledLaw` (the dm-control ``PaperController``) run exactly this; the kinematic
    backend runs the same :func:`law` inside :func:`closed_loop_rates`, where RK4 integrates the
    anti-windup state instead of this explicit-Euler step.

    Args:
        b: the batch entry.
        pose: ``(B, N, 4)`` measured (x, y, θ, β) with the physical β [m, m, rad, rad].
        alpha: ``(B, N, 2)`` measured α [m] (a MuJoCo site, or eq. 6 of the fed-back pose).
        state: ``(B, N)`` anti-windup steering states β of eq. (19) [rad]; row ``b`` is advanced by
            one explicit-Euler step over ``dt`` in place.
        m_tab, md_tab: m(t), ṁ(t) tables; the law reads ``m_tab[bm, tm]``, ``md_tab[bm, tm]``.
        p: ``(NUM_PARAMS, B, N)`` parameter table (:func:`param_table`, rows ``P_*``).
        indptr, nbr, off: the graph in CSR form by receiving robot, and ``(B, E, 2)`` offsets.
        marching, leader, internal, ff_paper: mode, leader (0-based), the steering feedback
            (:data:`FEEDBACK` code), paper-literal feedforward.
        net: ``None``, or the channel's :class:`NetView`; ``noise``: ``(B, N, 3)`` own-pose noise.
        ext: ``None`` (no avoidance: the branch is compiled out) or the table ``p``.
        dt: the control period [s].
        scratch: ``(N, SCRATCH)`` work array.
        vu: ``(B, N, 2)`` out: the limited inputs (v [1/s], u [rad/s]) of entry ``b``.
        held: ``(B, N)`` out: the state the command was computed from.
        target: ``(B, N)`` out: ``sat`` of the new state, the steering servo's target [rad].
        speed: ``None``, or ``(B, N)`` each car's measured v [1/s] (:func:`measure_speed`), which
            the saturation-aware law's steering corrects for.
    """
    n = pose.shape[1]
    for i in range(n):
        if internal == FB_INTERNAL:
            beta_fb = state[b, i]
        elif internal == FB_COMMANDED:  # the servo's target, sat of the state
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
        if ext is not None:
            scratch[i, S_SAT] = steer_side(state[b, i], p[P_STEER_LIMIT, b, i])
            scratch[i, S_SPD] = math.nan if speed is None else speed[b, i]
        if net is not None:
            measure_noisy(scratch, i, pose[b, i, 0], pose[b, i, 1], pose[b, i, 2], noise[b, i], net, b)
    law(scratch, m_tab, md_tab, bm, tm, p, b, indptr, nbr, off, marching, leader, ff_paper, net, ext, vu[b])
    for i in range(n):
        lim, ks = p[P_STEER_LIMIT, b, i], p[P_KS, b, i]
        s = state[b, i]
        held[b, i] = s
        s_new = s + dt * (vu[b, i, 1] - ks * (s - min(max(s, -lim), lim)))
        state[b, i] = s_new
        target[b, i] = min(max(s_new, -lim), lim)


@numba.njit(cache=True)
def control_steps(active, pose, alpha, state, m_tab, md_tab, tm, p, indptr, nbr, off, marching, leader,
                  internal, ff_paper, net, ext, noise, dt, scratch, vu, held, target):  # fmt: skip
    """:func:`control_step` of every active entry ``b``, each with its own m(t) row ``m_tab[b, tm]``."""
    for b in range(pose.shape[0]):
        if active[b]:
            control_step(b, pose, alpha, state, m_tab, md_tab, b, tm, p, indptr, nbr, off, marching, leader,
                         internal, ff_paper, net, ext, noise, dt, scratch, vu, held, target,
                         None)  # fmt: skip


@numba.njit(cache=True)
def rk4_entry(
    b, state, step0, nsteps, h, every, m_tab, md_tab, p, indptr, nbr, off,
    marching, leader, internal, ff_paper, net, ext, noise, out_state, out_vu,
):  # fmt: skip
    """Advance batch entry ``b`` ``nsteps`` RK4 steps in place, recording every ``every`` steps.

    ``m_tab``/``md_tab`` hold m and ṁ at the half-step grid of this segment, ``(Bm, 2·nsteps+1, 2)``
    with ``Bm`` 1 (shared trajectory) or B. A step with global index s is recorded (state and the
    inputs of its first stage) at row ``s // every`` when ``s % every == 0``; ``nsteps = 0`` only
    records the current state. Each entry has its own scratch, so entries may run in parallel.
    """
    n = state.shape[1]
    k1 = np.empty((n, 4))
    k2 = np.empty((n, 4))
    k3 = np.empty((n, 4))
    k4 = np.empty((n, 4))
    tmp = np.empty((n, 4))
    vu = np.empty((n, 2))
    vu_tmp = np.empty((n, 2))
    scratch = np.empty((n, SCRATCH))
    bm = b if m_tab.shape[0] > 1 else 0
    x = state[b]
    for s in range(max(nsteps, 1)):
        g = step0 + s
        closed_loop_rates(x, m_tab, md_tab, bm, 2 * s, p, b, indptr, nbr, off,
               marching, leader, internal, ff_paper, net, ext, noise, scratch, k1, vu)  # fmt: skip
        if g % every == 0:
            out_state[b, g // every] = x
            out_vu[b, g // every] = vu
        if nsteps == 0:
            break
        for i in range(n):
            for d in range(4):
                tmp[i, d] = x[i, d] + 0.5 * h * k1[i, d]
        closed_loop_rates(tmp, m_tab, md_tab, bm, 2 * s + 1, p, b, indptr, nbr, off,
               marching, leader, internal, ff_paper, net, ext, noise, scratch, k2, vu_tmp)  # fmt: skip
        for i in range(n):
            for d in range(4):
                tmp[i, d] = x[i, d] + 0.5 * h * k2[i, d]
        closed_loop_rates(tmp, m_tab, md_tab, bm, 2 * s + 1, p, b, indptr, nbr, off,
               marching, leader, internal, ff_paper, net, ext, noise, scratch, k3, vu_tmp)  # fmt: skip
        for i in range(n):
            for d in range(4):
                tmp[i, d] = x[i, d] + h * k3[i, d]
        closed_loop_rates(tmp, m_tab, md_tab, bm, 2 * s + 2, p, b, indptr, nbr, off,
               marching, leader, internal, ff_paper, net, ext, noise, scratch, k4, vu_tmp)  # fmt: skip
        for i in range(n):
            for d in range(4):
                x[i, d] += h / 6.0 * (k1[i, d] + 2.0 * k2[i, d] + 2.0 * k3[i, d] + k4[i, d])


@numba.njit(cache=True)
def alphas_now(state, p, internal, out):
    """Every robot's α ``(B, N, 2)`` at ``state`` ``(B, N, 4)``, as :func:`closed_loop_rates` computes it for
    the law (the physical β ``sat(β_state)``, or the state itself with ``internal``)."""
    for b in range(state.shape[0]):
        for i in range(state.shape[1]):
            l3, e, lim = p[P_L3, b, i], p[P_E, b, i], p[P_STEER_LIMIT, b, i]
            beta = state[b, i, 3] if internal == FB_INTERNAL else min(max(state[b, i, 3], -lim), lim)
            ct, st = math.cos(state[b, i, 2]), math.sin(state[b, i, 2])
            cb, sb = math.cos(beta), math.sin(beta)
            out[b, i, 0], out[b, i, 1] = alpha_point(state[b, i, 0], state[b, i, 1], ct, st, cb, sb, l3, e)


@numba.njit(cache=True)
def rk4_segment(state, step0, nsteps, h, every, m_tab, md_tab, p, indptr, nbr, off,
                 marching, leader, internal, ff_paper, net, ext, noise, out_state, out_vu):  # fmt: skip
    """:func:`rk4_entry` for every batch entry, one after the other."""
    for b in range(state.shape[0]):
        rk4_entry(b, state, step0, nsteps, h, every, m_tab, md_tab, p, indptr, nbr, off,
                   marching, leader, internal, ff_paper, net, ext, noise, out_state, out_vu)  # fmt: skip


@numba.njit(cache=True, parallel=True)
def rk4_segment_parallel(state, step0, nsteps, h, every, m_tab, md_tab, p, indptr, nbr, off,
                          marching, leader, internal, ff_paper, net, ext, noise, out_state,
                          out_vu):  # fmt: skip
    """:func:`rk4_entry` for every batch entry on numba's thread pool. The entries share nothing
    but read-only inputs, so the result is bitwise that of :func:`rk4_segment` at any thread count."""
    for j in numba.prange(state.shape[0]):
        b = np.int64(j)  # prange's index is unsigned; mixed with int64 it would widen to float
        rk4_entry(b, state, step0, nsteps, h, every, m_tab, md_tab, p, indptr, nbr, off,
                   marching, leader, internal, ff_paper, net, ext, noise, out_state, out_vu)  # fmt: skip


@numba.njit(cache=True)
def rk4_channel_entry(b, state, step0, nsteps, h, every, per_exchange, m_tab, md_tab, p, indptr, nbr, off,
                      marching, leader, internal, ff_paper, net, ext, noise, chan, alpha, out_state,
                      out_vu):  # fmt: skip
    """:func:`rk4_entry` through a network channel: at every step ``g`` that is a multiple of
    ``per_exchange`` (the channel's period in steps) entry ``b`` first sends every robot's α at its
    state (:func:`alphas_now`, into ``alpha`` ``(B, N, 2)``) over :func:`channel_exchange` (exchange
    ``g // per_exchange`` at ``g·h``), then integrates on to the next one. Bit for bit the loop that
    stopped the compiled segment at every exchange to run the channel in numpy, without leaving it."""
    g, end = step0, step0 + nsteps
    while True:
        if g % per_exchange == 0:
            alphas_now(state[b : b + 1], p[:, b : b + 1], internal, alpha[b : b + 1])
            channel_exchange(b, g // per_exchange, g * h, alpha[b], net, noise, chan)
        ns = min(end - g, per_exchange - g % per_exchange)
        first = 2 * (g - step0)
        rk4_entry(b, state, g, ns, h, every, m_tab[:, first:], md_tab[:, first:], p, indptr, nbr, off,
                  marching, leader, internal, ff_paper, net, ext, noise, out_state, out_vu)  # fmt: skip
        g += ns
        if g >= end:
            break


@numba.njit(cache=True)
def rk4_channel_segment(state, step0, nsteps, h, every, per_exchange, m_tab, md_tab, p, indptr, nbr, off,
                        marching, leader, internal, ff_paper, net, ext, noise, chan, alpha, out_state,
                        out_vu):  # fmt: skip
    """:func:`rk4_channel_entry` for every batch entry, one after the other."""
    for b in range(state.shape[0]):
        rk4_channel_entry(b, state, step0, nsteps, h, every, per_exchange, m_tab, md_tab, p, indptr, nbr, off,
                          marching, leader, internal, ff_paper, net, ext, noise, chan, alpha, out_state,
                          out_vu)  # fmt: skip


@numba.njit(cache=True, parallel=True)
def rk4_channel_segment_parallel(state, step0, nsteps, h, every, per_exchange, m_tab, md_tab, p, indptr, nbr,
                                 off, marching, leader, internal, ff_paper, net, ext, noise, chan, alpha,
                                 out_state, out_vu):  # fmt: skip
    """:func:`rk4_channel_entry` for every batch entry on numba's thread pool: each entry draws from
    its own generator and writes its own rows, so the result is bitwise the serial one."""
    for j in numba.prange(state.shape[0]):
        b = np.int64(j)
        rk4_channel_entry(b, state, step0, nsteps, h, every, per_exchange, m_tab, md_tab, p, indptr, nbr, off,
                          marching, leader, internal, ff_paper, net, ext, noise, chan, alpha, out_state,
                          out_vu)  # fmt: skip


@numba.njit(cache=True)
def open_loop_rates(x, vu, l3, out):
    """Rates ``out`` ``(N, 4)`` of eq. (2) with β̇ = u at the state ``x`` ``(N, 4)`` (x, y, θ, β) and
    inputs ``vu`` ``(N, 2)`` (v [1/s], u [rad/s]): :func:`carform_mj.kinematics.pose_rate`, compiled."""
    for i in range(x.shape[0]):
        v = vu[i, 0]
        speed = l3[i] * math.cos(x[i, 3]) * v
        out[i, 0] = speed * math.cos(x[i, 2])
        out[i, 1] = speed * math.sin(x[i, 2])
        out[i, 2] = math.sin(x[i, 3]) * v
        out[i, 3] = vu[i, 1]


@numba.njit(cache=True)
def open_loop_entry(b, state, step0, nsteps, h, every, starts, v_tab, beta_tab, l3, u_max, out_state,
                    out_vu):  # fmt: skip
    """Advance batch entry ``b`` of the ideal open loop ``nsteps`` RK4 steps in place (eq. 2).

    Row ``r`` of the entry's input table holds from global step ``starts[b, r]`` on (``starts``
    ``(B, K)`` increasing, padded with a step never reached): v = ``v_tab[b, r]`` [1/s] and the
    steering target ``beta_tab[b, r]`` [rad] ``(B, K, N)``. Over each step the steering rate is
    held at ``u = clip((target − β)/h, ±u_max)`` (``u_max`` ``(B, N)``, ``inf``: the target is
    reached in one step), :func:`carform_mj.kinematics.open_loop_steer_rate`. Recorded like
    :func:`rk4_entry`: at step s with ``s % every == 0``, the state and that step's inputs.
    """
    n = state.shape[1]
    k1 = np.empty((n, 4))
    k2 = np.empty((n, 4))
    k3 = np.empty((n, 4))
    k4 = np.empty((n, 4))
    tmp = np.empty((n, 4))
    vu = np.empty((n, 2))
    x = state[b]
    r = 0
    for s in range(max(nsteps, 1)):
        g = step0 + s
        while r + 1 < starts.shape[1] and starts[b, r + 1] <= g:
            r += 1
        for i in range(n):
            vu[i, 0] = v_tab[b, r, i]
            vu[i, 1] = min(max((beta_tab[b, r, i] - x[i, 3]) / h, -u_max[b, i]), u_max[b, i])
        if g % every == 0:
            out_state[b, g // every] = x
            out_vu[b, g // every] = vu
        if nsteps == 0:
            break
        open_loop_rates(x, vu, l3[b], k1)
        for i in range(n):
            for d in range(4):
                tmp[i, d] = x[i, d] + 0.5 * h * k1[i, d]
        open_loop_rates(tmp, vu, l3[b], k2)
        for i in range(n):
            for d in range(4):
                tmp[i, d] = x[i, d] + 0.5 * h * k2[i, d]
        open_loop_rates(tmp, vu, l3[b], k3)
        for i in range(n):
            for d in range(4):
                tmp[i, d] = x[i, d] + h * k3[i, d]
        open_loop_rates(tmp, vu, l3[b], k4)
        for i in range(n):
            for d in range(4):
                x[i, d] += h / 6.0 * (k1[i, d] + 2.0 * k2[i, d] + 2.0 * k3[i, d] + k4[i, d])


@numba.njit(cache=True)
def open_loop_segment(state, step0, nsteps, h, every, starts, v_tab, beta_tab, l3, u_max, out_state,
                      out_vu):  # fmt: skip
    """:func:`open_loop_entry` for every batch entry, one after the other."""
    for b in range(state.shape[0]):
        open_loop_entry(b, state, step0, nsteps, h, every, starts, v_tab, beta_tab, l3, u_max, out_state,
                        out_vu)  # fmt: skip


@numba.njit(cache=True, parallel=True)
def open_loop_segment_parallel(state, step0, nsteps, h, every, starts, v_tab, beta_tab, l3, u_max, out_state,
                               out_vu):  # fmt: skip
    """:func:`open_loop_entry` for every batch entry on numba's thread pool (bitwise the serial one)."""
    for j in numba.prange(state.shape[0]):
        b = np.int64(j)
        open_loop_entry(b, state, step0, nsteps, h, every, starts, v_tab, beta_tab, l3, u_max, out_state,
                        out_vu)  # fmt: skip


@numba.njit(cache=True)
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


@numba.njit(cache=True)
def ackermann_beta(left, right, l1, l3):
    """Scalar :func:`carform_mj.kinematics.ackermann_beta` for the compiled loops below."""
    from_left = math.atan2(l3 * math.sin(left), l3 * math.cos(left) + l1 * math.sin(left))
    from_right = math.atan2(l3 * math.sin(right), l3 * math.cos(right) - l1 * math.sin(right))
    return 0.5 * (from_left + from_right)


@numba.njit(cache=True)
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


@numba.njit(cache=True)
def alphas_from_qpos_many(qpos, free_qpos, l3, e, ackermann, pose, out):
    for m in range(qpos.shape[0]):
        alphas_from_qpos(qpos[m], free_qpos, l3, e, ackermann, pose[m], out[m])


@numba.njit(cache=True)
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


@numba.njit(cache=True)
def alphas_from_qpos(qpos, free_qpos, l3, e, ackermann, pose, out):
    """The body of :func:`alpha_from_qpos` for one state ``qpos`` (nq,) with its ``pose`` (N, 4)."""
    for i in range(free_qpos.shape[0]):
        th, b = pose[i, 2], pose[i, 3]
        out[i, 0], out[i, 1] = alpha_of_free_joint(qpos, free_qpos[i], l3[i], e[i], th, b, 0.0, ackermann)


@numba.njit(cache=True)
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


@numba.njit(cache=True)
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


@numba.njit(cache=True)
def reference_accel(md_now, md_prev, dt):
    """d|ṁ|/dt [m/s²] over one control period ``dt`` from ṁ now and one period before (each
    ``(2,)`` [m/s]; NaN before the first period: 0). Every robot's α follows a translated copy of
    m(t), so this is the speed change the reference asks of each car
    (:func:`carform_mj.trajectory.speed_change` is the numpy reference)."""
    if md_prev[0] != md_prev[0]:
        return 0.0
    return (math.hypot(md_now[0], md_now[1]) - math.hypot(md_prev[0], md_prev[1])) / dt


@numba.njit(cache=True)
def measure_qpos(active, qpos, state, internal, free_qpos, steer_qpos, l1, l3, e, steer_limit, ackermann,
                 pose, alpha):  # fmt: skip
    """Pose ``(B, N, 4)`` and α ``(B, N, 2)`` of every active simulation from ``qpos[b]`` alone:
    :func:`carform_mj.world.pose_from_qpos` and :func:`carform_mj.world.alpha_from_qpos`. With the
    feedback ``internal`` (:data:`FB_INTERNAL`) α is the point of the pose with the anti-windup state
    as β, with :data:`FB_COMMANDED` with its saturation ``steer_limit`` (B, N), the servo's target."""
    n = free_qpos.shape[0]
    for b in range(qpos.shape[0]):
        if not active[b]:
            continue
        poses_from_qpos(qpos[b : b + 1], free_qpos, steer_qpos, l1[b], l3[b], ackermann, pose[b : b + 1])
        if internal != FB_PHYSICAL:  # α is then the point of the fed-back pose, not the site
            for i in range(n):
                th, s = pose[b, i, 2], state[b, i]
                if internal == FB_COMMANDED:
                    s = min(max(s, -steer_limit[b, i]), steer_limit[b, i])
                alpha[b, i, 0], alpha[b, i, 1] = alpha_point(pose[b, i, 0], pose[b, i, 1], math.cos(th),
                                                             math.sin(th), math.cos(s), math.sin(s), l3[b, i],
                                                             e[b, i])  # fmt: skip
        else:
            alphas_from_qpos(qpos[b], free_qpos, l3[b], e[b], ackermann, pose[b], alpha[b])


@numba.njit(cache=True)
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


@numba.njit(cache=True)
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


@numba.njit(cache=True)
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


@numba.njit(cache=True)
def free_rotation(qpos, a):
    """The normalized quaternion (w, x, y, z) of the free joint at qpos address ``a`` in ``qpos``
    (nq,) and its rotation matrix, row by row: ``(qw, qx, qy, qz, r00, r01, r02, r10, …, r22)``
    (body frame to world)."""
    qw, qx, qy, qz = qpos[a + 3], qpos[a + 4], qpos[a + 5], qpos[a + 6]
    norm = math.sqrt(qw * qw + qx * qx + qy * qy + qz * qz)
    qw, qx, qy, qz = qw / norm, qx / norm, qy / norm, qz / norm
    r00, r01 = 1.0 - 2.0 * (qy * qy + qz * qz), 2.0 * (qx * qy - qw * qz)
    r10, r11 = 2.0 * (qx * qy + qw * qz), 1.0 - 2.0 * (qx * qx + qz * qz)
    r20, r21 = 2.0 * (qx * qz - qw * qy), 2.0 * (qy * qz + qw * qx)
    r02, r12 = 2.0 * (qx * qz + qw * qy), 2.0 * (qy * qz - qw * qx)
    r22 = 1.0 - 2.0 * (qx * qx + qy * qy)
    return qw, qx, qy, qz, r00, r01, r02, r10, r11, r12, r20, r21, r22


@numba.njit(cache=True)
def wheel_slips(qpos, qvel, free_qpos, free_dof, wheel_dof, steer_qpos, wheel_xy, wheel_steer, radius, pose,
                min_speed, slip, slip_angle):  # fmt: skip
    """Each wheel's longitudinal slip ratio and slip angle at every recorded state, ``(T, N, W)``.

    A wheel centre at ``wheel_xy[i, w]`` (chassis frame) moves at the chassis origin's velocity
    (world frame in ``qvel``) plus its angular velocity (chassis frame, rotated to the world by the
    normalized free-joint quaternion) × the offset; ``v_long``, ``v_lat`` are its components along
    and across the wheel's heading θ + δ (δ its knuckle angle, 0 for a fixed wheel), and the rim
    moves at ``φ̇·r``: slip = (rim − v_long) / max(|v_long|, |rim|, min_speed), slip angle =
    atan2(v_lat, max(|v_long|, min_speed)) (``min_speed`` [m/s]: below it slips mean nothing).
    Compiled: vectorized over (T, N, W) with numpy it took ~5 % of a 100-robot run;
    tests/test_physics_loop.py has the numpy reference.
    """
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


@numba.njit(cache=True)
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


@numba.njit(cache=True)
def _segment_distance(px, py, ax, ay, bx, by):
    dx, dy = bx - ax, by - ay
    length2 = dx * dx + dy * dy
    s = 0.0 if length2 == 0.0 else min(max(((px - ax) * dx + (py - ay) * dy) / length2, 0.0), 1.0)
    ex, ey = px - ax - s * dx, py - ay - s * dy
    return math.sqrt(ex * ex + ey * ey)


@numba.njit(cache=True)
def _separated(a, b):
    """Whether convex quadrilaterals ``a`` and ``b`` (4, 2) have a separating edge normal."""
    for poly, other in ((a, b), (b, a)):
        for k in range(4):
            nx, ny = poly[(k + 1) % 4, 1] - poly[k, 1], poly[k, 0] - poly[(k + 1) % 4, 0]
            lo_p = hi_p = poly[0, 0] * nx + poly[0, 1] * ny
            for m in range(1, 4):
                v = poly[m, 0] * nx + poly[m, 1] * ny
                lo_p, hi_p = min(lo_p, v), max(hi_p, v)
            lo_o = hi_o = other[0, 0] * nx + other[0, 1] * ny
            for m in range(1, 4):
                v = other[m, 0] * nx + other[m, 1] * ny
                lo_o, hi_o = min(lo_o, v), max(hi_o, v)
            if hi_o < lo_p or hi_p < lo_o:
                return True
    return False


@numba.njit(cache=True)
def quad_distance(a, b):
    """Distance between convex quadrilaterals ``a``, ``b`` (4, 2): 0 if they overlap, else the
    smallest corner-to-edge distance."""
    if not _separated(a, b):
        return 0.0
    d = np.inf
    for poly, other in ((a, b), (b, a)):
        for m in range(4):
            for k in range(4):
                q = (k + 1) % 4
                d = min(d, _segment_distance(poly[m, 0], poly[m, 1], other[k, 0], other[k, 1], other[q, 0],
                                             other[q, 1]))  # fmt: skip
    return d


@numba.njit(cache=True)
def chassis_distance(corners, centre, radius, dist, pair):
    n = corners.shape[1]
    for t in range(corners.shape[0]):
        best = np.inf
        for i in range(n):
            for j in range(i + 1, n):
                dx, dy = centre[t, i, 0] - centre[t, j, 0], centre[t, i, 1] - centre[t, j, 1]
                if math.sqrt(dx * dx + dy * dy) - radius[i] - radius[j] >= best:
                    continue
                d = quad_distance(corners[t, i], corners[t, j])
                if d < best:
                    best = d
                    pair[t, 0], pair[t, 1] = i, j
        dist[t] = best


@numba.njit(cache=True)
def min_pair_distance(points):
    """:func:`carform_mj.metrics.min_pair_distance` compiled: ``(distance, time index, a, b)`` of the
    closest two of ``(T, N, 2)`` points over all samples, the same numbers as its numpy reference.

    Pairs are visited in its order (sample, then ``a < b`` as ``numpy.triu_indices``) and a pair
    replaces the best only if strictly closer, so ties go to the first, as ``argmin``; distances are
    ``math.hypot`` of the same differences (libm's, as ``numpy.hypot``). The squared distance only
    screens pairs, with a margin far above its rounding, so that no candidate is missed. NaN
    points never count. ``(inf, -1, -1, -1)`` if no pair is finite.
    """
    n_t, n = points.shape[0], points.shape[1]
    best, bt, ba, bb = np.inf, -1, -1, -1
    bound = np.inf
    for ti in range(n_t):
        for a in range(n - 1):
            ax, ay = points[ti, a, 0], points[ti, a, 1]
            for b in range(a + 1, n):
                dx = ax - points[ti, b, 0]
                dy = ay - points[ti, b, 1]
                sq = dx * dx + dy * dy
                if sq <= bound or (sq == np.inf and dx == dx and dy == dy):
                    d = math.hypot(dx, dy)
                    if d < best:
                        best, bt, ba, bb = d, ti, a, b
                        bound = best * best * (1.0 + 1e-9)
    return best, bt, ba, bb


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
        n, g = controller.num_robots, controller.graph
        self._p = np.ascontiguousarray(np.repeat(param_table([controller]), self.batch, axis=1))
        self._ext = None if controller.plain else self._p  # None compiles the extensions out
        self._indptr = np.ascontiguousarray(g.indptr, dtype=np.int64)
        self._nbr = np.ascontiguousarray(g.edges[:, 0], dtype=np.int64)
        self._off = np.ascontiguousarray(np.broadcast_to(g.offsets, (self.batch, *g.offsets.shape)))
        c = controller
        self._flags = (
            c.mode == "marching",
            c.leader,
            FEEDBACK[c.steer_feedback],
            c.feedforward == "paper",
        )
        self._active = np.ones(self.batch, dtype=np.bool_)
        self._scratch = np.empty((n, SCRATCH))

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
        marching, leader, internal, ff_paper = self._flags
        graph = (self._indptr, self._nbr, self._off)
        control_steps(self._active, pose, alpha, state, m_tab, md_tab, 0, self._p, *graph, marching, leader,
                      internal, ff_paper, None, self._ext, None, dt, self._scratch, vu, held,
                      target)  # fmt: skip
        if single:
            return vu[0], state[0], target[0]
        return vu, state, target


# -- the learning environments (carform_mj.envs) -------------------------------------------------------------


@numba.njit(cache=True)
def alphas_from_qpos_at(qpos, free_qpos, l3, e, height, ackermann, pose, out):
    """:func:`alphas_from_qpos` for a free joint ``height[i]`` [m] below the α site (the composer
    robots' joint sits on the floor, the chassis frame at the wheel centres' height r above it): the
    rigid chain adds R(q)·(0, 0, height), which the chassis' roll and pitch turn into the plane."""
    for i in range(free_qpos.shape[0]):
        theta, beta = pose[i, 2], pose[i, 3]
        out[i, 0], out[i, 1] = alpha_of_free_joint(qpos, free_qpos[i], l3[i], e[i], theta, beta, height[i],
                                                   ackermann)  # fmt: skip


@numba.njit(cache=True)
def env_observe(active, qpos, qvel, free_qpos, free_dof, steer_qpos, wheel_dof, l1, l3, e, height, ackermann,
                slots, anchor, marching, m, m_dot, leader, sigma, radius, pose, alpha, wheels, body_velocity,
                speed, neighbour_alpha, sensed_alpha, sensed_heading, sensed_mask, reference_velocity,
                reference_position, errors, robot_rewards, reward):  # fmt: skip
    """Every observation and the reward of B environments × N robots from their ``qpos`` (B, nq) and
    ``qvel`` (B, nv): the one read-out of :mod:`carform_mj.envs` (single and vector environments).

    Per active environment ``b`` and robot ``i`` (the state read-out is the physics backend's):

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
      the leader, 0 for the others; ``m``, ``m_dot`` are (B, 2).
    """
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


@numba.njit(cache=True)
def env_actuate(active, action, v_max, u_max, ks, dt, steer_state, ctrl, qpos, steer_actuator, steer_qpos,
                wheel_actuator, wheel_xy, wheel_steer, driven, l1, l3, r, steer_limit, max_steer_rate,
                max_wheel_speed, ackermann, lead, accel, ref_accel, applied):  # fmt: skip
    """The environments' input layer for B environments at once: actions ``(B, 2N)`` = (v_0, u_0, …)
    clipped to ``±v_max``, ``±u_max`` (N,), the anti-windup state ``steer_state`` (B, N) advanced by one
    explicit-Euler period of eq. (19) in place (:func:`carform_mj.control.steer_state_rate`), then
    :func:`servo_targets` of v and sat(β_s) into ``ctrl[b]``, with the drive feedforward ``lead``,
    ``accel`` (N,) of the reference's speed change ``ref_accel`` (B,) [m/s²]; ``applied``
    (B, N, 2) gets (v, target)."""
    n = v_max.shape[0]
    v = np.empty(n)
    beta = np.empty(n)
    ref = np.empty(n)  # the reference's speed change, the same for every robot
    for b in range(action.shape[0]):
        if not active[b]:
            continue
        for i in range(n):
            ref[i] = ref_accel[b]
            v[i] = min(max(action[b, 2 * i], -v_max[i]), v_max[i])
            u = min(max(action[b, 2 * i + 1], -u_max[i]), u_max[i])
            s, lim = steer_state[b, i], steer_limit[i]
            s = s + dt * (u - ks * (s - min(max(s, -lim), lim)))
            steer_state[b, i] = s
            beta[i] = min(max(s, -lim), lim)
        servo_targets(v, beta, dt, ctrl[b], qpos[b], steer_actuator, steer_qpos, wheel_actuator, wheel_xy,
                      wheel_steer, driven, l1, l3, r, steer_limit, max_steer_rate, max_wheel_speed, ackermann,
                      lead, accel, ref, applied[b])  # fmt: skip


@numba.njit(cache=True)
def observed_law(pose, steer_state, alpha, neighbour_alpha, slots, sensed_alpha, sensed_mask, m, m_dot, speed,
                 p, indptr, nbr, off, marching, leader, internal, ff_paper, ext, far, blocked, dt,
                 vu_out):  # fmt: skip
    """The law of :func:`control_step` for every robot of B environments from its observations only:
    the envs' ``PaperController``, in one call.

    For environment ``b`` and robot ``i`` a local view of the group is built in which row i holds robot
    i's own pose (B, N, 4), anti-windup state (B, N), α (B, N, 2) (with the feedback ``internal``
    :data:`FB_INTERNAL` or :data:`FB_COMMANDED`: the point of the fed-back pose, eq. 6) and measured
    ``speed`` (B, N, or ``None``); the row of the robot in its neighbour slot k (``slots[i, k]``, −1 for
    padding) holds ``α_i + neighbour_alpha[b, i, k]``; with avoidance (``ext`` not ``None``) every sensed
    robot (``sensed_mask`` 1) that is not a graph neighbour (its relative α differs from every neighbour
    slot's) takes one of the remaining rows at ``α_i + sensed_alpha[b, i, k]``, and the rows left over sit
    ``far`` [m] apart, beyond any reach; without avoidance they hold robot i's own values (unread by row
    i). m(t) and ṁ(t) are robot i's own ``m[b, i]``, ``m_dot[b, i]`` (B, N, 2). ``vu_out[b, i]`` is row i
    of :func:`control_step` on that view, with ``p`` (NUM_PARAMS, 1, N) and ``off`` (1, E, 2) the law's
    tables. With ``blocked`` (B, N, 2) (the saturation-aware law, with ``speed``) each robot's v then
    passes its blocked-drive escape (:func:`escape_robots`, the physics backend's) over the control
    period ``dt`` [s], and ``blocked`` is updated; ``None``: no escape.
    """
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
    scratch = np.empty((n, SCRATCH))
    used = np.empty(n, dtype=np.bool_)
    for b in range(nb):
        for i in range(n):
            ax, ay = alpha[b, i, 0], alpha[b, i, 1]
            if internal != FB_PHYSICAL:  # the law's own α is the point of the fed-back pose
                th, st = pose[b, i, 2], steer_state[b, i]
                if internal == FB_COMMANDED:
                    st = min(max(st, -p[P_STEER_LIMIT, 0, i]), p[P_STEER_LIMIT, 0, i])
                ax, ay = alpha_point(pose[b, i, 0], pose[b, i, 1], math.cos(th), math.sin(th), math.cos(st),
                                     math.sin(st), p[P_L3, 0, i], p[P_E, 0, i])  # fmt: skip
            for j in range(n):
                for c in range(4):
                    v_pose[0, j, c] = pose[b, i, c]
                v_state[0, j] = steer_state[b, i]
                if speed is not None:
                    v_speed[0, j] = speed[b, i]
                offset = far * (j + 1) if ext is not None and j != i else 0.0
                v_alpha[0, j, 0] = ax + offset
                v_alpha[0, j, 1] = ay
                used[j] = j == i
            for k in range(slots.shape[1]):
                j = slots[i, k]
                if j >= 0:
                    v_alpha[0, j, 0] = alpha[b, i, 0] + neighbour_alpha[b, i, k, 0]
                    v_alpha[0, j, 1] = alpha[b, i, 1] + neighbour_alpha[b, i, k, 1]
                    used[j] = True
            if ext is not None:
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
                control_step(0, v_pose, v_alpha, v_state, m_tab, md_tab, 0, 0, p, indptr, nbr, off, marching,
                             leader, internal, ff_paper, None, ext, None, 0.0, scratch, vu, held, target,
                             None)  # fmt: skip
            else:
                control_step(0, v_pose, v_alpha, v_state, m_tab, md_tab, 0, 0, p, indptr, nbr, off, marching,
                             leader, internal, ff_paper, None, ext, None, 0.0, scratch, vu, held, target,
                             v_speed)  # fmt: skip
            vu_out[b, i, 0] = vu[0, i, 0]
            vu_out[b, i, 1] = vu[0, i, 1]
        if blocked is not None and speed is not None:
            escape_robots(vu_out[b], speed[b], p[P_L3, 0], p, 0, blocked[b], dt)


@numba.njit(cache=True)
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


TYRE_MIN_LAMBDA = 0.05
"""The smallest Dugoff λ = 1 / (2·C_S·|σ|) a slip tyre's carcass reaches (:func:`slip_tyre_forces`):
there its force is 97.5 % of μ·Fz, and a deflection beyond it would only be slid off again."""


@numba.njit(cache=True)
def tyre_deflection(ux, uy, slip_x, slip_y, v_long, relaxation, h, limit):
    """One wheel's carcass deflection ``(u_long, u_lat, |u|)`` [m] after ``h`` [s] of
    ``u̇ = slip − |v_long|·u/L`` from ``(ux, uy)``, exact for the slip velocities ``(slip_x, slip_y)``
    [m/s] and ``v_long`` [m/s] held over the step, then clipped to ``|u| ≤ limit`` (sliding: the
    carcass deflects no further). The slip tyre's step, in MuJoCo (:func:`slip_tyre_forces`) and in
    the actuated backend's dynamic body (:func:`dynamic_tyres`); numpy: :func:`carform_mj.tyres.relax`."""
    # u(t + h) = u e^{-kh} + slip (1 − e^{-kh}) / k, k = |v_long| / L (→ slip·h as k → 0)
    rate = abs(v_long) / relaxation
    if rate * h < 1e-9:
        gain, keep = h, 1.0
    else:
        gain, keep = -math.expm1(-rate * h) / rate, math.exp(-rate * h)
    ux = ux * keep + slip_x * gain
    uy = uy * keep + slip_y * gain
    size = math.sqrt(ux * ux + uy * uy)
    if size > limit:
        ux, uy, size = ux * limit / size, uy * limit / size, limit
    return ux, uy, size


@numba.njit(cache=True)
def dugoff(ux, uy, size, load, c_s, mu, relaxation):
    """Dugoff's force ``(F_long, F_lat)`` [N] of a carcass deflection ``(ux, uy)`` of length ``size``
    [m] (the transient slip σ = u/L) on the load ``load`` > 0 [N]: ``μ·C_S·Fz·σ·f(λ)``,
    ``λ = 1/(2·C_S·|σ|)``, ``f = λ(2 − λ)`` for λ < 1 else 1 (numpy:
    :func:`carform_mj.tyres.dugoff_force`)."""
    lam = relaxation / (2.0 * c_s * size)  # Dugoff's λ = 1 / (2 C_S |σ|)
    scale = mu * c_s * load / relaxation * (lam * (2.0 - lam) if lam < 1.0 else 1.0)
    return scale * ux, scale * uy


@numba.njit(cache=True)
def slip_tyre_forces(active, qpos, qvel, cfrc_ext, xfrc, free_qpos, free_dof, wheel_dof, wheel_body,
                     steer_qpos, wheel_xyz, wheel_steer, radius, stiffness, friction, relaxation, h,
                     deflection):  # fmt: skip
    """The slip tyre of :mod:`carform_mj.tyres` for one physics step of B simulations: advance each
    wheel's carcass deflection and write its tyre force, at the contact point, into ``xfrc``.

    Per wheel (N robots × W wheels): the wheel centre's velocity (as :func:`wheel_slips`), its
    components along and across the wheel's heading θ + δ, and the rim speed φ̇·r give the slip
    velocities ``(φ̇·r − v_long, −v_lat)`` [m/s]; the deflection ``u`` [m] (B, N, W, 2) relaxes
    towards them, ``u̇ = slip − |v_long|·u/L``, exactly over ``h`` [s]; the transient slip σ = u/L
    gives the Dugoff force of load ``Fz`` (``cfrc_ext[b, body, 5]``, the floor's normal force on the
    wheel body) and ``xfrc[b, body]`` gets it, horizontal at the floor point under the wheel centre,
    with its moment about the wheel's centre of mass. ``stiffness`` C_S [1/rad], ``friction`` μ:
    (B,); ``radius`` (B, N); ``wheel_xyz`` (B, N, W, 3) the wheel centres in the free joint's frame
    (:func:`carform_mj.tyres.wheel_centres`); ``relaxation`` L [m]. Inactive simulations
    are left as they are. Compiled: it runs at every physics step. The numpy reference is
    :func:`carform_mj.tyres.tyre_forces_reference`.
    """
    nsim, n, nw = deflection.shape[0], deflection.shape[1], deflection.shape[2]
    for b in range(nsim):
        if not active[b]:
            continue
        c_s, mu = stiffness[b], friction[b]
        limit = relaxation / (2.0 * c_s * TYRE_MIN_LAMBDA)  # the largest |u|: Dugoff's λ at its floor
        for i in range(n):
            a, d = free_qpos[i], free_dof[i]
            qw, qx, qy, qz, r00, r01, r02, r10, r11, r12, r20, r21, r22 = free_rotation(qpos[b], a)
            theta = math.atan2(2 * (qw * qz + qx * qy), qw * qw + qx * qx - qy * qy - qz * qz)
            lx, ly, lz = qvel[b, d + 3], qvel[b, d + 4], qvel[b, d + 5]
            ox = r00 * lx + r01 * ly + r02 * lz
            oy = r10 * lx + r11 * ly + r12 * lz
            oz = r20 * lx + r21 * ly + r22 * lz
            for w in range(nw):
                px, py, pz = wheel_xyz[b, i, w, 0], wheel_xyz[b, i, w, 1], wheel_xyz[b, i, w, 2]
                ax = r00 * px + r01 * py + r02 * pz
                ay = r10 * px + r11 * py + r12 * pz
                az = r20 * px + r21 * py + r22 * pz
                vx = qvel[b, d] + (oy * az - oz * ay)
                vy = qvel[b, d + 1] + (oz * ax - ox * az)
                k = wheel_steer[w]
                heading = theta + (qpos[b, steer_qpos[i, k]] if k >= 0 else 0.0)
                c, s = math.cos(heading), math.sin(heading)
                v_long = vx * c + vy * s
                v_lat = -vx * s + vy * c
                slip_x = qvel[b, wheel_dof[i, w]] * radius[b, i] - v_long
                slip_y = -v_lat
                ux, uy, size = tyre_deflection(deflection[b, i, w, 0], deflection[b, i, w, 1], slip_x, slip_y,
                                               v_long, relaxation, h, limit)  # fmt: skip
                deflection[b, i, w, 0], deflection[b, i, w, 1] = ux, uy
                body = wheel_body[i, w]
                load = max(cfrc_ext[b, body, 5], 0.0)
                fx = fy = 0.0
                if size > 0.0 and load > 0.0:
                    f_long, f_lat = dugoff(ux, uy, size, load, c_s, mu, relaxation)
                    fx, fy = f_long * c - f_lat * s, f_long * s + f_lat * c
                # the wheel centre above the floor (summed in this order: the bits of a world's cars,
                # whose pz is 0, stay those of the planar sum)
                height = qpos[b, a + 2] + r20 * px + r21 * py + r22 * pz
                xfrc[b, body, 0], xfrc[b, body, 1], xfrc[b, body, 2] = fx, fy, 0.0
                xfrc[b, body, 3], xfrc[b, body, 4], xfrc[b, body, 5] = height * fy, -height * fx, 0.0


# The actuated backend (carform_mj.backends.actuated): the ideal car of eq. (2) behind its actuators.
# Rows of its per-robot actuator table ``a`` (NUM_ACT, B, N), built by carform_mj.actuators.act_table.
A_STEER_INERTIA, A_STEER_KP, A_STEER_KV, A_STEER_FORCE, A_V_INERTIA, A_V_TURN = 0, 1, 2, 3, 4, 5
A_L1, A_L3, A_RADIUS, A_STEER_LIMIT, A_MAX_STEER_RATE, A_MAX_WHEEL_SPEED = 6, 7, 8, 9, 10, 11
A_LEAD, A_ACCEL = 12, 13  # the drive feedforward's lead [s] (0: none) and traction limit [m/s²]
NUM_ACT = 14
# Columns of its state ``x`` (B, N, ACT_STATE): the pose of eq. (2), the steering rate, the input v.
X_X, X_Y, X_THETA, X_BETA, X_BETA_RATE, X_V = 0, 1, 2, 3, 4, 5
ACT_STATE = 6


@numba.njit(cache=True)
def knuckle_angle(beta, wheel_steer, l1, l3, ackermann):
    """The steering-joint angle [rad] that turns a wheel with steering column ``wheel_steer`` (−1:
    a fixed wheel, 0 rad) when the car's (virtual) steering angle is ``beta``: β itself on the
    tricycle, the Ackermann left (column 0) and right (1) angles of
    :func:`carform_mj.kinematics.ackermann_angles` (the scalar forms of :func:`servo_targets`)."""
    if wheel_steer < 0:
        return 0.0
    if not ackermann:
        return beta
    s, c = math.sin(beta), math.cos(beta)
    if wheel_steer == 0:
        return math.atan2(l3 * s, l3 * c - l1 * s)
    return math.atan2(l3 * s, l3 * c + l1 * s)


@numba.njit(cache=True)
def rolling_rate(px, py, delta, cb, sb, l3, r):
    """A wheel's no-slip rate per unit v [rad/s per 1/s]: the wheel centre ``(px, py)`` moves at
    ``(l3 cos β − py sin β, px sin β)`` (eq. 2), its component along the wheel's heading ``delta``
    over r (:func:`carform_mj.world.wheel_rates` is the reference; :func:`servo_targets` inlines it)."""
    return ((l3 * cb - py * sb) * math.cos(delta) + px * sb * math.sin(delta)) / r


@numba.njit(cache=True)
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


@numba.njit(cache=True)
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


# The actuated backend's dynamic body (with ``[physics] tyre = "slip"``, :mod:`carform_mj.dynamics`):
# the car as a planar rigid body on slip tyres. Rows of its per-robot table ``dyn`` (NUM_DYN, B, N):
D_MASS, D_YAW_INERTIA, D_CG_X, D_CG_Y, D_CG_HEIGHT, D_STIFFNESS, D_FRICTION = 0, 1, 2, 3, 4, 5, 6
# the chassis box (centre x, half length, half width [m], chassis frame), its contact's friction,
# MuJoCo solref (time constant [s], damping ratio), and whether the entry's cars collide (1) or not (0);
# then the contact's MuJoCo solimp (d_min, d_max, width [m], midpoint, power), the model's impratio and
# the chassis body's translational inverse weight [1/kg] (MuJoCo's body_invweight0, which sets R);
# and the box centre's height above the floor [m], where the contact forces act
D_BOX_X, D_BOX_HALF_LENGTH, D_BOX_HALF_WIDTH = 7, 8, 9
D_BOX_FRICTION, D_BOX_TIMECONST, D_BOX_DAMPRATIO, D_CONTACTS = 10, 11, 12, 13
D_IMP_MIN, D_IMP_MAX, D_IMP_WIDTH, D_IMP_MID, D_IMP_POWER = 14, 15, 16, 17, 18
D_IMPRATIO, D_INVWEIGHT, D_BOX_HEIGHT = 19, 20, 21
NUM_DYN = 22
MAX_CONTACT_POINTS = 8  # the corners of two boxes
CONTACT_REACH_SPEED = 40.0  # [m/s] faster than any point of a car's box moves (14 m/s cars, yaw included)
# Columns of its state (B, N, DYN_BASE + 3·W) after the pose, β and β̇ (X_X … X_BETA_RATE): the centre
# of mass's velocity in the chassis frame [m/s] and the yaw rate [rad/s]; the last step's acceleration
# whose quasi-static transfer the loads carry, chassis frame [m/s²] (the forces', a contact's scaled
# to its height, and the wheels' spin momentum change: dynamics.transfer_acceleration); then per wheel
# w its spin [rad/s] at X_SPIN + w and its carcass deflection [m] at X_SPIN + W + w (along the wheel)
# and X_SPIN + 2·W + w (across).
X_U, X_W, X_R, X_AX, X_AY, X_SPIN = 5, 6, 7, 8, 9, 10
DYN_BASE = X_SPIN  # the body's columns; the per-wheel ones follow


@numba.njit(cache=True)
def dynamic_tyres(b, x, a, dyn, load_map, wheel_xy, wheel_steer, ackermann, relaxation, h, force):
    """The slip tyres of entry ``b``'s dynamic body for one step of ``h`` [s]: advance every wheel's
    carcass deflection in ``x`` (N, DYN_BASE + 3W) and write its force into ``force`` (N, W, 3):
    ``(F_x, F_y)`` in the chassis frame and ``F_long`` along the wheel [N]; then ``x[:, X_AX:X_AY+1]``
    gets ΣF/M, the centre of mass's acceleration that sets the next step's loads.

    As :func:`slip_tyre_forces` does in MuJoCo: the wheel centre's velocity (chassis frame, from the
    centre of mass's ``(X_U, X_W)`` and the yaw rate), its components along and across the wheel's
    knuckle angle (:func:`knuckle_angle`), the slip velocities ``(ω·r − v_long, −v_lat)``, the
    relaxed deflection (:func:`tyre_deflection`) and Dugoff's force (:func:`dugoff`). The load of
    each wheel is ``load_map[b, i, w] · (1, a_x, a_y)``, clipped at 0: the static load and the quasi-
    static load transfer of the last step's acceleration (the MuJoCo tyre also reads the load of the
    step before). :func:`carform_mj.dynamics.tyre_step` is the numpy reference."""
    nw = wheel_xy.shape[2]
    for i in range(x.shape[0]):
        mass, cx, cy = dyn[D_MASS, b, i], dyn[D_CG_X, b, i], dyn[D_CG_Y, b, i]
        c_s, mu = dyn[D_STIFFNESS, b, i], dyn[D_FRICTION, b, i]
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


@numba.njit(cache=True)
def box_centre(b, x, dyn, i):
    """Robot ``i``'s chassis box centre (world frame) [m] and its heading's cos, sin."""
    c, s = math.cos(x[i, X_THETA]), math.sin(x[i, X_THETA])
    return x[i, X_X] + c * dyn[D_BOX_X, b, i], x[i, X_Y] + s * dyn[D_BOX_X, b, i], c, s


@numba.njit(cache=True)
def contact_pairs(b, x, dyn, margin, pairs):
    """The pairs of entry ``b``'s robots whose chassis boxes' circumcircles come within ``margin`` [m]:
    written into ``pairs`` (P, 2); returns their count. Called once per control period with a
    margin the cars cannot close within it, so that :func:`chassis_contacts` checks only these."""
    n, count = x.shape[0], 0
    for i in range(n):
        xi, yi, _, _ = box_centre(b, x, dyn, i)
        ri = math.hypot(dyn[D_BOX_HALF_LENGTH, b, i], dyn[D_BOX_HALF_WIDTH, b, i])
        for j in range(i + 1, n):
            xj, yj, _, _ = box_centre(b, x, dyn, j)
            dx, dy = xj - xi, yj - yi
            rj = math.hypot(dyn[D_BOX_HALF_LENGTH, b, j], dyn[D_BOX_HALF_WIDTH, b, j])
            if math.sqrt(dx * dx + dy * dy) < ri + rj + margin:
                pairs[count, 0], pairs[count, 1] = i, j
                count += 1
    return count


@numba.njit(cache=True)
def _inside(px, py, cx, cy, c, s, hl, hw):
    """Whether the point (px, py) lies in the box at (cx, cy), heading (c, s), half extents hl, hw."""
    dx, dy = px - cx, py - cy
    return abs(dx * c + dy * s) <= hl and abs(-dx * s + dy * c) <= hw


@numba.njit(cache=True)
def contact_velocity(b, x, dyn, i, j, px, py):
    """The velocity (world frame) [m/s] of robot j's body relative to robot i's at the point
    (px, py), and the lever arms ``(rax, ray, rbx, rby)`` [m] from their centres of mass to it."""
    ca, sa = math.cos(x[i, X_THETA]), math.sin(x[i, X_THETA])
    cb, sb = math.cos(x[j, X_THETA]), math.sin(x[j, X_THETA])
    rax = px - (x[i, X_X] + ca * dyn[D_CG_X, b, i] - sa * dyn[D_CG_Y, b, i])
    ray = py - (x[i, X_Y] + sa * dyn[D_CG_X, b, i] + ca * dyn[D_CG_Y, b, i])
    rbx = px - (x[j, X_X] + cb * dyn[D_CG_X, b, j] - sb * dyn[D_CG_Y, b, j])
    rby = py - (x[j, X_Y] + sb * dyn[D_CG_X, b, j] + cb * dyn[D_CG_Y, b, j])
    wa, wb = x[i, X_R], x[j, X_R]
    vx = cb * x[j, X_U] - sb * x[j, X_W] - wb * rby - (ca * x[i, X_U] - sa * x[i, X_W] - wa * ray)
    vy = sb * x[j, X_U] + cb * x[j, X_W] + wb * rbx - (sa * x[i, X_U] + ca * x[i, X_W] + wa * rax)
    return vx, vy, rax, ray, rbx, rby


@numba.njit(cache=True)
def add_contact_force(x, i, j, fx, fy, rax, ray, rbx, rby, out):
    """Add the force (fx, fy) [N] (world frame) on robot j at lever arm ``rb``, and its opposite on
    robot i at ``ra``, to ``out`` (N, 3) in each one's chassis frame."""
    ca, sa = math.cos(x[i, X_THETA]), math.sin(x[i, X_THETA])
    cb, sb = math.cos(x[j, X_THETA]), math.sin(x[j, X_THETA])
    out[j, 0] += cb * fx + sb * fy
    out[j, 1] += -sb * fx + cb * fy
    out[j, 2] += rbx * fy - rby * fx
    out[i, 0] -= ca * fx + sa * fy
    out[i, 1] -= -sa * fx + ca * fy
    out[i, 2] -= rax * fy - ray * fx


@numba.njit(cache=True)
def impedance(dyn, b, i, depth):
    """MuJoCo's impedance d ∈ (0, 1) of robot ``i``'s chassis contact at penetration ``depth`` [m]:
    its solimp's sigmoid from d_min at 0 to d_max at ``width`` and beyond."""
    d0, d1, width = dyn[D_IMP_MIN, b, i], dyn[D_IMP_MAX, b, i], dyn[D_IMP_WIDTH, b, i]
    if d0 == d1 or width <= 0.0 or depth >= width:
        return d1
    x, mid, power = depth / width, dyn[D_IMP_MID, b, i], dyn[D_IMP_POWER, b, i]
    if x <= mid:
        y = x**power / mid ** (power - 1.0)
    else:
        y = 1.0 - (1.0 - x) ** power / (1.0 - mid) ** (power - 1.0)
    return d0 + y * (d1 - d0)


@numba.njit(cache=True)
def nonnegative_qp(g, c, m, lam, passive, z, chol):
    """The minimiser ``lam[:m]`` of ``½·λᵀ·G·λ + cᵀ·λ`` over ``λ ≥ 0`` (``g`` (≥m, ≥m) positive
    definite): Lawson and Hanson's active-set method (their NNLS, on the quadratic), exact in
    finitely many steps. ``passive`` (bool), ``z`` and ``chol`` are work arrays of m, m and m × m."""
    scale = 0.0
    for k in range(m):
        lam[k] = 0.0
        passive[k] = False
        scale = max(scale, abs(c[k]))
    tol = 1e-13 * scale
    for _ in range(3 * m):
        best, enter = tol, -1  # the bound variable whose gradient most wants it to grow
        for k in range(m):
            if not passive[k]:
                w = -c[k]
                for q in range(m):
                    w -= g[k, q] * lam[q]
                if w > best:
                    best, enter = w, k
        if enter < 0:
            break
        passive[enter] = True
        for _ in range(3 * m):
            # z: the unconstrained minimiser over the passive set (Cholesky of G on it)
            for r in range(m):
                for q in range(r + 1):
                    if passive[r] and passive[q]:
                        v = g[r, q]
                        for k in range(q):
                            if passive[k]:
                                v -= chol[r, k] * chol[q, k]
                        chol[r, q] = math.sqrt(v) if r == q else v / chol[q, q]
            for r in range(m):
                if passive[r]:
                    v = -c[r]
                    for k in range(r):
                        if passive[k]:
                            v -= chol[r, k] * z[k]
                    z[r] = v / chol[r, r]
                else:
                    z[r] = 0.0
            for r in range(m - 1, -1, -1):
                if passive[r]:
                    v = z[r]
                    for k in range(r + 1, m):
                        if passive[k]:
                            v -= chol[k, r] * z[k]
                    z[r] = v / chol[r, r]
            alpha, block = 1.0, -1
            for r in range(m):
                if passive[r] and z[r] <= 0.0:
                    ratio = lam[r] / (lam[r] - z[r])
                    if ratio < alpha:
                        alpha, block = ratio, r
            if block < 0:
                for r in range(m):
                    lam[r] = z[r]
                break
            for r in range(m):  # step back to the boundary and release the variables that reach it
                lam[r] += alpha * (z[r] - lam[r])
                if passive[r] and (r == block or lam[r] <= 0.0):  # exactly, whatever the rounding
                    lam[r] = 0.0
                    passive[r] = False


@numba.njit(cache=True)
def chassis_contacts(b, x, dyn, pairs, npairs, h, force, wheel_xy, out):
    """Entry ``b``'s chassis–chassis contact forces, written into ``out`` (N, 3): each robot's
    ``(F_x, F_y)`` [N] in its chassis frame and moment ``M_z`` [N·m] about its centre of mass.

    For each candidate pair (:func:`contact_pairs`) whose boxes overlap (the separating-axis test
    on their four edge normals), the axis of least overlap is the normal n (from i to j) and the
    overlap the depth δ; the contact points are the corners of either box inside the other (the
    centres' midpoint if none is), as MuJoCo's box–box contacts are several points.

    Their forces are MuJoCo's soft contacts (elliptic cones), solved for the pair: each point k has
    a normal and a tangential row with the Jacobian of j's velocity relative to i's at the point,
    and the forces ``f`` (K, 2) minimise ``½·fᵀ·(A + R)·f + fᵀ·(J·a₀ − a_ref)`` subject to
    ``|f_t| ≤ μ·f_n`` at every point, the dual of MuJoCo's constraint problem:

    * ``A = J·M⁻¹·Jᵀ`` over the two planar bodies (mass, yaw inertia about the centre of mass);
    * ``a₀`` the bodies' accelerations from the step's tyre forces ``force`` (N, W, 3) at
      ``wheel_xy`` alone;
    * ``a_ref = −B·v − K·d·(−δ)`` (normal rows) and ``−B·v`` (tangential), v the rows' velocities,
      ``B = 2/(d_max·τ)``, ``K = 1/(d_max²·τ²·ζ²)`` from the chassis geom's solref (τ ≥ 2h, as
      MuJoCo keeps it) and solimp, d its impedance at δ (:func:`impedance`);
    * ``R`` diagonal: ``(1 − d)/d`` times the pair's translational inverse weights (MuJoCo's
      ``body_invweight0``) on the normal rows, that over ``impratio`` on the tangential ones.

    So a contact sliding fast wants a large friction force, and the cone raises the normal force to
    carry it: sliding chassis push each other apart, as MuJoCo's convex contacts do (and as
    classical Coulomb friction does not). In the plane each cone is the hull of its two edges
    ``(1, ±μ)``, so the problem is a quadratic in their nonnegative weights, solved exactly by
    :func:`nonnegative_qp` (the pair's points are nearly dependent, which slows iterative
    solvers to thousands of sweeps). Where either robot's
    ``D_CONTACTS`` is 0 the pair passes through. :func:`carform_mj.dynamics.contact_forces` is the
    numpy reference."""
    n, nw = x.shape[0], wheel_xy.shape[2]
    for i in range(n):
        out[i, 0] = out[i, 1] = out[i, 2] = 0.0
    # work arrays, sized at the first overlapping pair (most steps have none)
    rows = 2 * MAX_CONTACT_POINTS
    points = jac = hess = gram = chol = accel = np.empty((0, 0))
    rhs = lin = lam = z = np.empty(0)
    passive = np.empty(0, dtype=np.bool_)
    for p in range(npairs):
        i, j = pairs[p, 0], pairs[p, 1]
        if dyn[D_CONTACTS, b, i] == 0.0 or dyn[D_CONTACTS, b, j] == 0.0:
            continue
        ax, ay, ca, sa = box_centre(b, x, dyn, i)
        bx, by, cb, sb = box_centre(b, x, dyn, j)
        hla, hwa = dyn[D_BOX_HALF_LENGTH, b, i], dyn[D_BOX_HALF_WIDTH, b, i]
        hlb, hwb = dyn[D_BOX_HALF_LENGTH, b, j], dyn[D_BOX_HALF_WIDTH, b, j]
        depth, nx, ny = np.inf, 0.0, 0.0
        for k in range(4):  # the axes: A's x, A's y, B's x, B's y
            if k == 0:
                ux, uy = ca, sa
            elif k == 1:
                ux, uy = -sa, ca
            elif k == 2:
                ux, uy = cb, sb
            else:
                ux, uy = -sb, cb
            ra = hla * abs(ca * ux + sa * uy) + hwa * abs(-sa * ux + ca * uy)
            rb = hlb * abs(cb * ux + sb * uy) + hwb * abs(-sb * ux + cb * uy)
            d = (bx - ax) * ux + (by - ay) * uy
            overlap = ra + rb - abs(d)
            if overlap <= 0.0:
                depth = -1.0
                break
            if overlap < depth:
                depth = overlap
                nx, ny = (ux, uy) if d >= 0.0 else (-ux, -uy)  # from A towards B
        if depth <= 0.0:
            continue
        if points.shape[0] == 0:
            points, jac, accel = np.empty((MAX_CONTACT_POINTS, 2)), np.empty((rows, 6)), np.empty((2, 3))
            hess, gram, chol = np.empty((rows, rows)), np.empty((rows, rows)), np.empty((rows, rows))
            rhs, lin, lam, z = np.empty(rows), np.empty(rows), np.empty(rows), np.empty(rows)
            passive = np.empty(rows, dtype=np.bool_)
        # the contact points: the corners of either box inside the other (the centres' midpoint if none)
        count = 0
        for k in range(4):
            lx, ly = (1.0 if k in (1, 2) else -1.0), (1.0 if k >= 2 else -1.0)
            qx, qy = bx + cb * lx * hlb - sb * ly * hwb, by + sb * lx * hlb + cb * ly * hwb
            if _inside(qx, qy, ax, ay, ca, sa, hla, hwa):
                points[count, 0], points[count, 1] = qx, qy
                count += 1
            qx, qy = ax + ca * lx * hla - sa * ly * hwa, ay + sa * lx * hla + ca * ly * hwa
            if _inside(qx, qy, bx, by, cb, sb, hlb, hwb):
                points[count, 0], points[count, 1] = qx, qy
                count += 1
        if count == 0:
            points[0, 0], points[0, 1] = 0.5 * (ax + bx), 0.5 * (ay + by)
            count = 1
        # the tyres' acceleration of each body's centre of mass (world frame) and its yaw: a₀
        for side, r in ((0, i), (1, j)):
            c, s = math.cos(x[r, X_THETA]), math.sin(x[r, X_THETA])
            fx = fy = moment = 0.0
            for k in range(nw):
                fx += force[r, k, 0]
                fy += force[r, k, 1]
                moment += (wheel_xy[b, r, k, 0] - dyn[D_CG_X, b, r]) * force[r, k, 1]
                moment -= (wheel_xy[b, r, k, 1] - dyn[D_CG_Y, b, r]) * force[r, k, 0]
            accel[side, 0] = (c * fx - s * fy) / dyn[D_MASS, b, r]
            accel[side, 1] = (s * fx + c * fy) / dyn[D_MASS, b, r]
            accel[side, 2] = moment / dyn[D_YAW_INERTIA, b, r]
        # MuJoCo's reference acceleration and regulariser (the normal's; i's parameters, as both
        # cars carry the same chassis geom)
        tau = max(dyn[D_BOX_TIMECONST, b, i], 2.0 * h)
        zeta, d_max = dyn[D_BOX_DAMPRATIO, b, i], dyn[D_IMP_MAX, b, i]
        stiff, damp = 1.0 / (d_max * d_max * tau * tau * zeta * zeta), 2.0 / (d_max * tau)
        imp = impedance(dyn, b, i, depth)
        reg_n = (1.0 - imp) / imp * (dyn[D_INVWEIGHT, b, i] + dyn[D_INVWEIGHT, b, j])
        reg_t = reg_n / dyn[D_IMPRATIO, b, i]
        mu = max(dyn[D_BOX_FRICTION, b, i], dyn[D_BOX_FRICTION, b, j])  # MuJoCo takes the larger
        tx, ty = -ny, nx
        m = 2 * count
        for k in range(count):
            vx, vy, rax, ray, rbx, rby = contact_velocity(b, x, dyn, i, j, points[k, 0], points[k, 1])
            for row, dx, dy in ((2 * k, nx, ny), (2 * k + 1, tx, ty)):
                jac[row, 0], jac[row, 1], jac[row, 2] = -dx, -dy, -(rax * dy - ray * dx)
                jac[row, 3], jac[row, 4], jac[row, 5] = dx, dy, rbx * dy - rby * dx
                a0 = 0.0
                for col in range(3):
                    a0 += jac[row, col] * accel[0, col] + jac[row, 3 + col] * accel[1, col]
                v = vx * dx + vy * dy
                rhs[row] = a0 + damp * v - (stiff * imp * depth if row == 2 * k else 0.0)
        for r in range(m):
            for q in range(m):
                hess[r, q] = (
                    (jac[r, 0] * jac[q, 0] + jac[r, 1] * jac[q, 1]) / dyn[D_MASS, b, i]
                    + jac[r, 2] * jac[q, 2] / dyn[D_YAW_INERTIA, b, i]
                    + (jac[r, 3] * jac[q, 3] + jac[r, 4] * jac[q, 4]) / dyn[D_MASS, b, j]
                    + jac[r, 5] * jac[q, 5] / dyn[D_YAW_INERTIA, b, j]
                )
            hess[r, r] += reg_n if r % 2 == 0 else reg_t
        # the 2-D cone is the hull of its edges e± = (1, ±μ): f_k = λ₊·e₊ + λ₋·e₋ with λ ≥ 0
        for r in range(m):
            er_t = mu if r % 2 == 0 else -mu  # the edge's tangential part (its normal part is 1)
            rk = 2 * (r // 2)
            for q in range(m):
                eq_t = mu if q % 2 == 0 else -mu
                qk = 2 * (q // 2)
                gram[r, q] = (hess[rk, qk] + er_t * hess[rk + 1, qk] + eq_t * hess[rk, qk + 1]
                              + er_t * eq_t * hess[rk + 1, qk + 1])  # fmt: skip
            lin[r] = rhs[rk] + er_t * rhs[rk + 1]
        nonnegative_qp(gram, lin, m, lam, passive, z, chol)
        for k in range(count):
            fn, ft = lam[2 * k] + lam[2 * k + 1], mu * (lam[2 * k] - lam[2 * k + 1])  # back on the cone
            if fn == 0.0 and ft == 0.0:
                continue
            _, _, rax, ray, rbx, rby = contact_velocity(b, x, dyn, i, j, points[k, 0], points[k, 1])
            add_contact_force(x, i, j, fn * nx + ft * tx, fn * ny + ft * ty, rax, ray, rbx, rby, out)


@numba.njit(cache=True)
def dynamic_rates(x, force, contact, steer_cmd, wheel_cmd, a, b, dyn, spin, wheel_kv, wheel_force, wheel_xy,
                  rate):  # fmt: skip
    """Rates ``rate`` (N, DYN_BASE + 3W) of entry ``b``'s dynamic body ``x`` under held servo targets,
    the step's tyre forces ``force`` (N, W, 3) (:func:`dynamic_tyres`) and chassis contact forces
    ``contact`` (N, 3) (:func:`chassis_contacts`).

    The planar rigid body (mass M, yaw inertia I_z about the centre of mass c, chassis frame):
    ``M·(u̇ − r·w) = ΣF_x``, ``M·(ẇ + r·u) = ΣF_y``, ``I_z·ṙ = Σ (p − c) × F``; the pose moves with
    the rear-axle origin's velocity ``(u + r·c_y, w − r·c_x)``; the steering servo as in
    :func:`actuated_rates`; each wheel's spin ``J_w·ω̇ = clip(kv·(ω* − ω), ±F_w) − d_w·ω − r·F_long``
    (``spin`` (2, B, N, W): J_w [kg·m²], the joint damping d_w [N·m·s/rad]). The deflections and the
    stored acceleration do not change here. :func:`carform_mj.dynamics.body_rates` is the numpy
    reference."""
    nw = wheel_xy.shape[2]
    for i in range(x.shape[0]):
        mass, cx, cy = dyn[D_MASS, b, i], dyn[D_CG_X, b, i], dyn[D_CG_Y, b, i]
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
        rate[i, X_R] = moment / dyn[D_YAW_INERTIA, b, i]
        rate[i, X_AX] = 0.0
        rate[i, X_AY] = 0.0


@numba.njit(cache=True)
def dynamic_step(b, xb, h, steer_cmd, wheel_cmd, a, dyn, spin, load_map, wheel_kv, wheel_force, wheel_xy,
                 wheel_steer, ackermann, relaxation, pairs, npairs, force, contact, k1, k2, k3, k4,
                 tmp):  # fmt: skip
    """One step of ``h`` [s] of entry ``b``'s dynamic body ``xb`` (N, DYN_BASE + 3W): the tyres
    (:func:`dynamic_tyres`) and the chassis contacts of the ``npairs`` candidate ``pairs``
    (:func:`chassis_contacts`), their forces held over the step as MuJoCo holds ``xfrc_applied``
    (the stored acceleration, which sets the next loads, then includes the contacts', each scaled by
    ``1 − z_box/h_c``: a force at the box's height tilts the car less than one at the floor), then RK4 of
    :func:`dynamic_rates`; last the stored acceleration adds the wheels' spin momentum change,
    ``Σ J_w·ω̇_w·(cos δ_w, sin δ_w)/(M·h_c)``, which the loads carry as the chassis would (a wheel that
    spins down after a crash pushes its moment onto the front wheel). ``force`` (N, W, 3),
    ``contact`` (N, 3) and ``k1``… ``tmp`` (N, DYN_BASE + 3W) are work arrays."""
    n, m = xb.shape[0], xb.shape[1]
    dynamic_tyres(b, xb, a, dyn, load_map, wheel_xy, wheel_steer, ackermann, relaxation, h, force)
    chassis_contacts(b, xb, dyn, pairs, npairs, h, force, wheel_xy, contact)
    for i in range(n):  # a contact force acts at the box's height, not the floor's: it tilts the car less
        lever = (1.0 - dyn[D_BOX_HEIGHT, b, i] / dyn[D_CG_HEIGHT, b, i]) / dyn[D_MASS, b, i]
        xb[i, X_AX] += contact[i, 0] * lever
        xb[i, X_AY] += contact[i, 1] * lever
    dynamic_rates(
        xb, force, contact, steer_cmd, wheel_cmd, a, b, dyn, spin, wheel_kv, wheel_force, wheel_xy, k1
    )
    for i in range(n):
        for d in range(m):
            tmp[i, d] = xb[i, d] + 0.5 * h * k1[i, d]
    dynamic_rates(
        tmp, force, contact, steer_cmd, wheel_cmd, a, b, dyn, spin, wheel_kv, wheel_force, wheel_xy, k2
    )
    for i in range(n):
        for d in range(m):
            tmp[i, d] = xb[i, d] + 0.5 * h * k2[i, d]
    dynamic_rates(
        tmp, force, contact, steer_cmd, wheel_cmd, a, b, dyn, spin, wheel_kv, wheel_force, wheel_xy, k3
    )
    for i in range(n):
        for d in range(m):
            tmp[i, d] = xb[i, d] + h * k3[i, d]
    dynamic_rates(
        tmp, force, contact, steer_cmd, wheel_cmd, a, b, dyn, spin, wheel_kv, wheel_force, wheel_xy, k4
    )
    for i in range(n):
        for d in range(m):
            xb[i, d] += h / 6.0 * (k1[i, d] + 2.0 * k2[i, d] + 2.0 * k3[i, d] + k4[i, d])
    # the wheels' spin momentum: its change is a pitch (and roll) moment the loads carry too
    nw = wheel_xy.shape[2]
    for i in range(n):
        scale = 1.0 / (dyn[D_MASS, b, i] * dyn[D_CG_HEIGHT, b, i])
        for k in range(nw):
            c = X_SPIN + k
            spin_rate = (k1[i, c] + 2.0 * k2[i, c] + 2.0 * k3[i, c] + k4[i, c]) / 6.0
            delta = knuckle_angle(xb[i, X_BETA], wheel_steer[k], a[A_L1, b, i], a[A_L3, b, i], ackermann)
            torque = spin[0, b, i, k] * spin_rate * scale
            xb[i, X_AX] += torque * math.cos(delta)
            xb[i, X_AY] += torque * math.sin(delta)


@numba.njit(cache=True)
def dynamic_speed(xb, i, l3, cx, cy):
    """Robot ``i``'s measured input v [1/s] of the dynamic body ``xb``, as :func:`measure_speed` reads
    MuJoCo's: the velocity of the point l3 ahead of the rear-axle origin along the heading θ + β, over
    l3 (chassis frame: the origin moves at ``(u + r·c_y, w − r·c_x)``, :func:`dynamic_rates`; ``cx, cy``
    the centre of mass [m])."""
    beta, u, w, r = xb[i, X_BETA], xb[i, X_U], xb[i, X_W], xb[i, X_R]
    return ((u + r * cy) * math.cos(beta) + (w - r * cx + r * l3) * math.sin(beta)) / l3


@numba.njit(cache=True)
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


@numba.njit(cache=True, parallel=True)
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
