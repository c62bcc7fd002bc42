"""Kinematic backend: fixed-step RK4 of the ideal closed loop (eq. 2 + 19), compiled with numba.

Why compiled: a numpy RK4 step over 3 robots costs ~50 µs in call overhead alone, so the paper's
250 s scenario at the 1 ms step it needs for accuracy would take ~14 s. The kernel below is the
same closed loop as :meth:`carform_mj.control.Controller.closed_loop_rate` (the numpy reference,
which the tests compare it with to 1e-12) written as scalar loops, so one step over N robots costs
a few hundred nanoseconds per robot and the paper scenario runs in tens of milliseconds. The
kernel is cached on disk by numba (``cache=True``): only the first run on a checkout pays the
~7 s compilation. See ``docs/kinematic-backend.md``.

Decentralization is kept inside the kernel: robot i's inputs are computed from its own state, the
α of the robots in its CSR neighbour block, and m(t) only if it is the leader.

Batches: the state has shape ``(B, N, 4)``; every per-robot parameter is ``(B, N)``, so B
simulations of one graph (e.g. a gain sweep) run in one call and bit-for-bit equal B single runs.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numba
import numpy as np

from carform_mj.control import Controller
from carform_mj.network import Channel, is_ideal
from carform_mj.scenario import NetworkConfig
from carform_mj.trajectory import Trajectory

DEFAULT_DT = 1e-3  # [s]: α error within 1e-6 relative of the closed form on the paper scenario
DEFAULT_RECORD_DT = 1e-2  # [s]
_SEGMENT_STEPS = 2000  # trajectory samples are tabulated per segment to bound memory for batches
# Columns of the law's per-robot scratch: α as measured (0, 1), cos/sin of the fed-back β (2, 3)
# and of the measured θ (4, 5), the true α (6, 7), and the CBF filter's constraint rows (8..10).
SCRATCH = 11


@numba.njit(cache=True)
def _worst(cons, x, y):
    out = -np.inf
    for k in range(cons.shape[0]):
        out = max(out, cons[k, 2] - cons[k, 0] * x - cons[k, 1] * y)
    return out


@numba.njit(cache=True)
def _qp2(ux, uy, cons):
    """:func:`carform_mj.control._qp2` compiled: ``argmin |x − u|²`` s.t. ``cons[k, :2]·x ≥ cons[k, 2]``,
    by enumerating the active sets of the 2-D QP (the same candidates in the same order)."""
    m = cons.shape[0]
    scale = 1.0
    for k in range(m):
        for c in range(3):
            scale = max(scale, abs(cons[k, c]))
    tol = 1e-12 * scale
    if _worst(cons, ux, uy) <= tol:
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
        w = _worst(cons, x, y)
        cost = (x - ux) ** 2 + (y - uy) ** 2
        if w <= tol and cost < best_cost:
            bx, by, best_cost = x, y, cost
        if w < least_worst:
            lx, ly, least_worst = x, y, w
    if best_cost < np.inf:
        return bx, by
    return lx, ly


@numba.njit(cache=True)
def _field(scratch, i, p, b):
    """Robot i's avoidance field (:func:`carform_mj.control.avoidance_alpha_rate`): the sum over the
    robots within its reach (true α in ``scratch[:, 6:8]``), turned by the swirl, bounded."""
    big, small, reach = p[7, b, i] ** 2, p[8, b, i] ** 2, p[10, b, i] ** 2
    px = 0.0
    py = 0.0
    for j in range(scratch.shape[0]):
        dx = scratch[i, 6] - scratch[j, 6]
        dy = scratch[i, 7] - scratch[j, 7]
        d2 = dx * dx + dy * dy
        if j != i and d2 < reach:
            den = max(d2 - small, 1e-3 * (big - small))
            coef = 4.0 * (big - d2) * (big - small) / den**3
            px += coef * dx
            py += coef * dy
    cs, sn, gain = math.cos(p[11, b, i]), math.sin(p[11, b, i]), p[9, b, i]
    rx = gain * (cs * px - sn * py)
    ry = gain * (sn * px + cs * py)
    norm = math.hypot(rx, ry)
    if norm > p[12, b, i]:
        scale = p[12, b, i] / norm
        rx *= scale
        ry *= scale
    return rx, ry


@numba.njit(cache=True)
def _cbf(scratch, i, p, b, ax, ay):
    """Robot i's desired α̇ through the CBF filter (:func:`carform_mj.control.cbf_filter`); the
    constraint rows go in ``scratch[:, 8:11]``."""
    small, reach = p[8, b, i] ** 2, p[10, b, i] ** 2
    m = 0
    for j in range(scratch.shape[0]):
        dx = scratch[i, 6] - scratch[j, 6]
        dy = scratch[i, 7] - scratch[j, 7]
        d2 = dx * dx + dy * dy
        if j != i and d2 < reach:
            scratch[m, 8] = 2.0 * dx
            scratch[m, 9] = 2.0 * dy
            scratch[m, 10] = -0.5 * p[13, b, i] * (d2 - small)
            m += 1
    if m == 0:
        return ax, ay
    return _qp2(ax, ay, scratch[:m, 8:11])


@numba.njit(cache=True)
def _law(scratch, m_tab, md_tab, bm, tm, p, b, indptr, nbr, off, marching, leader, ff_paper, net, av, vu):
    """Limited inputs ``vu`` ``(N, 2)`` of the N robots of batch entry ``b`` (the law of control.py).

    ``scratch`` ``(N, 8)`` holds each robot's α as it measures it, cos/sin of its fed-back β and of
    its measured θ, and its true α (what the others sense, for the avoidance field); m, ṁ are
    ``m_tab[bm, tm]``, ``md_tab[bm, tm]``; ``p`` is the ``(13, B, N)`` parameter table of
    :func:`_param_table`. Robot i reads its own row, the rows of its CSR neighbour block, if it is
    the leader m(t), and with avoidance on the α of every robot within its reach (sensed).
    ``net``: ``None`` (the neighbours' current α) or ``(True, recv, on, use_own, own)``: the
    neighbours' α are then the values last received over each edge, ``recv[b, q]``, and edges with
    ``on[b, q]`` false drop out (:class:`carform_mj.network.Channel`); the caller puts robot i's
    own α as its law sees it in ``scratch[i, 0:2]`` (:func:`_measure_noisy`). ``av``: ``None``
    (no robot has avoidance) or anything else (the field and filter of the table rows 7-13).
    Both are ``None`` on the plain path so that numba compiles it without those branches (it
    prunes ``is None`` tests of ``None``-typed arguments): the paper's law costs what it did.

    Everything is indexed element by element: an array view in this inner loop costs more
    reference counting than the arithmetic.
    """
    for i in range(scratch.shape[0]):
        l3, e, vmax, umax, k = p[0, b, i], p[1, b, i], p[3, b, i], p[4, b, i], p[5, b, i]
        gx = 0.0
        gy = 0.0
        for q in range(indptr[i], indptr[i + 1]):
            j = nbr[q]
            if net is not None:  # what robot i last received over edge q (network.Channel), if in use
                if not net[2][b, q]:
                    continue
                ajx, ajy = net[1][b, q, 0], net[1][b, q, 1]
            else:
                ajx, ajy = scratch[j, 0], scratch[j, 1]
            gx += scratch[i, 0] - ajx - off[b, q, 0]
            gy += scratch[i, 1] - ajy - off[b, q, 1]
        ax = -k * gx
        ay = -k * gy
        if marching:
            if i == leader:
                ax -= k * (scratch[i, 0] - m_tab[bm, tm, 0])
                ay -= k * (scratch[i, 1] - m_tab[bm, tm, 1])
            ff = -0.5 * k if ff_paper else 1.0
            ax += ff * md_tab[bm, tm, 0]
            ay += ff * md_tab[bm, tm, 1]
        if av is not None:  # avoidance of every sensed robot: the field, then the CBF filter
            if p[9, b, i] > 0.0:
                rx, ry = _field(scratch, i, p, b)
                ax += rx
                ay += ry
            if p[13, b, i] > 0.0:
                ax, ay = _cbf(scratch, i, p, b, ax, ay)
        cb, sb, ct, st = scratch[i, 2], scratch[i, 3], scratch[i, 4], scratch[i, 5]
        c, s = ct * cb - st * sb, st * cb + ct * sb  # cos, sin of θ + β
        # (v, u) = A⁻¹(θ, β)·α̇ in closed form (det A = e·l3), then the actuator limits.
        v = (c * ax + s * ay) / l3
        u = (-(l3 * s + e * sb * c) * ax + (l3 * c - e * sb * s) * ay) / (e * l3)
        vu[i, 0] = min(max(v, -vmax), vmax)
        vu[i, 1] = min(max(u, -umax), umax)


@numba.njit(cache=True)
def _measure_noisy(scratch, i, x, y, theta, noise, net, b):
    """Robot i's own measurement with pose error ``noise`` (x, y, θ): α becomes
    ``(p + n_xy) + R(n_θ)·(α − p)`` and the heading ``θ + n_θ`` (network.py), with α its own α of
    ``own_delay`` earlier when ``net`` has one. The true α stays in columns 6 and 7."""
    c, s = math.cos(noise[2]), math.sin(noise[2])
    ax, ay = scratch[i, 6], scratch[i, 7]
    if net[3]:
        ax, ay = net[4][b, i, 0], net[4][b, i, 1]
    dx, dy = ax - x, ay - y
    scratch[i, 0] = x + noise[0] + c * dx - s * dy
    scratch[i, 1] = y + noise[1] + s * dx + c * dy
    scratch[i, 4] = math.cos(theta + noise[2])
    scratch[i, 5] = math.sin(theta + noise[2])


@numba.njit(cache=True)
def _rates(state, m_tab, md_tab, bm, tm, p, b, indptr, nbr, off, marching, leader, internal, ff_paper,
           net, av, noise, scratch, rate, vu):  # fmt: skip
    """Closed-loop rates ``rate`` ``(N, 4)`` and inputs ``vu`` of batch entry ``b`` at one RK stage.

    ``state`` ``(N, 4)`` is (x, y, θ, β_state). Four trigonometric calls per robot (cos/sin of θ
    and of the fed-back β; θ+β by the addition formulas) keep this at tens of nanoseconds.
    """
    n = state.shape[0]
    # Every robot's own α: what it broadcasts to its neighbours.
    for i in range(n):
        l3, e, lim = p[0, b, i], p[1, b, i], p[2, b, i]
        beta_fb = state[i, 3] if internal else min(max(state[i, 3], -lim), lim)
        ct, st = math.cos(state[i, 2]), math.sin(state[i, 2])
        cb, sb = math.cos(beta_fb), math.sin(beta_fb)
        scratch[i, 0] = state[i, 0] + l3 * ct + e * (ct * cb - st * sb)
        scratch[i, 1] = state[i, 1] + l3 * st + e * (st * cb + ct * sb)
        scratch[i, 2] = cb
        scratch[i, 3] = sb
        scratch[i, 4] = ct
        scratch[i, 5] = st
        if net is not None or av is not None:  # the true α, which the others sense
            scratch[i, 6] = scratch[i, 0]
            scratch[i, 7] = scratch[i, 1]
        if net is not None:
            _measure_noisy(scratch, i, state[i, 0], state[i, 1], state[i, 2], noise[b, i], net, b)
    _law(scratch, m_tab, md_tab, bm, tm, p, b, indptr, nbr, off, marching, leader, ff_paper, net, av, vu)
    # The car moves with the physical angle sat(β_state): eq. (2), and the anti-windup (19).
    for i in range(n):
        l3, lim, ks = p[0, b, i], p[2, b, i], p[6, b, i]
        cb, sb, ct, st = scratch[i, 2], scratch[i, 3], scratch[i, 4], scratch[i, 5]
        if net is not None:  # the law saw the measured heading; the car turns with its true one
            ct, st = math.cos(state[i, 2]), math.sin(state[i, 2])
        beta_state = state[i, 3]
        beta = min(max(beta_state, -lim), lim)
        if internal:
            cb, sb = math.cos(beta), math.sin(beta)
        v = vu[i, 0]
        speed = l3 * cb * v
        rate[i, 0] = speed * ct
        rate[i, 1] = speed * st
        rate[i, 2] = sb * v
        rate[i, 3] = vu[i, 1] - ks * (beta_state - beta)


@numba.njit(cache=True)
def _measured_law(pose, alpha, steer_state, m_tab, md_tab, p, indptr, nbr, off, marching, leader, internal,
                  ff_paper, net, av, scratch, vu):  # fmt: skip
    """The law on a measured state: pose ``(N, 4)`` with the physical β, α ``(N, 2)`` as measured
    (e.g. a MuJoCo site), the anti-windup state ``(N,)``; m, ṁ are ``m_tab[0, 0]``, ``md_tab[0, 0]``."""
    for i in range(pose.shape[0]):
        beta_fb = steer_state[i] if internal else pose[i, 3]
        scratch[i, 0] = alpha[i, 0]
        scratch[i, 1] = alpha[i, 1]
        scratch[i, 2] = math.cos(beta_fb)
        scratch[i, 3] = math.sin(beta_fb)
        scratch[i, 4] = math.cos(pose[i, 2])
        scratch[i, 5] = math.sin(pose[i, 2])
        scratch[i, 6] = alpha[i, 0]
        scratch[i, 7] = alpha[i, 1]
    _law(scratch, m_tab, md_tab, 0, 0, p, 0, indptr, nbr, off, marching, leader, ff_paper, net, av, vu)


@numba.njit(cache=True)
def _measured_step(pose, alpha, steer_state, m_tab, md_tab, p, indptr, nbr, off, marching, leader, internal,
                   ff_paper, net, av, dt, scratch, vu, out_state, out_target):  # fmt: skip
    """:func:`_measured_law`, then one explicit-Euler step of eq. (19) per robot over ``dt`` and the
    saturated servo target, in one compiled call (the physics loop's whole controller)."""
    _measured_law(pose, alpha, steer_state, m_tab, md_tab, p, indptr, nbr, off, marching, leader, internal,
                  ff_paper, net, av, scratch, vu)  # fmt: skip
    for i in range(steer_state.shape[0]):
        lim, ks = p[2, 0, i], p[6, 0, i]
        s = steer_state[i]
        s_new = s + dt * (vu[i, 1] - ks * (s - min(max(s, -lim), lim)))
        out_state[i] = s_new
        out_target[i] = min(max(s_new, -lim), lim)


class CompiledLaw:
    """:meth:`Controller.command` compiled: the same law (tested to 1e-12) for a control loop.

    One call costs a few microseconds instead of the numpy reference's ~200 µs, which matters in
    the physics backend where the law runs every control period between MuJoCo steps.
    """

    def __init__(self, controller: Controller) -> None:
        self.controller = controller
        n = controller.num_robots
        g = controller.graph
        self._p = _param_table([controller])
        self._av = None if controller.avoidance is None else self._p  # see _law: None prunes it
        self._indptr = np.ascontiguousarray(g.indptr, dtype=np.int64)
        self._nbr = np.ascontiguousarray(g.edges[:, 0], dtype=np.int64)
        self._off = np.ascontiguousarray(g.offsets[None])
        c = controller
        self._flags = (
            c.mode == "marching",
            c.leader,
            c.steer_feedback == "internal",
            c.feedforward == "paper",
        )
        self._m = np.zeros((1, 1, 2))
        self._md = np.zeros((1, 1, 2))
        self._scratch = np.empty((n, SCRATCH))

    def command(
        self, pose: np.ndarray, steer_state: np.ndarray, m: np.ndarray, m_dot: np.ndarray, alpha: np.ndarray
    ) -> np.ndarray:
        """Limited inputs ``(N, 2)`` (v, u) from the measured pose, anti-windup state and α."""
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
        """One control period: the inputs ``(N, 2)``, the anti-windup state after ``dt`` (explicit
        Euler of eq. 19, as ``control.steer_state_rate``) and the servo target ``sat`` of it."""
        marching, leader, internal, ff_paper = self._flags
        self._m[0, 0] = m
        self._md[0, 0] = m_dot
        n = self._scratch.shape[0]
        vu, new_state, target = np.empty((n, 2)), np.empty(n), np.empty(n)
        pose, alpha, steer_state = (
            np.ascontiguousarray(a, dtype=np.float64) for a in (pose, alpha, steer_state)
        )
        graph = (self._indptr, self._nbr, self._off)
        _measured_step(pose, alpha, steer_state, self._m, self._md, self._p, *graph, marching, leader,
                       internal, ff_paper, None, self._av, dt, self._scratch, vu, new_state,
                       target)  # fmt: skip
        return vu, new_state, target


@numba.njit(cache=True)
def _rk4_entry(
    b, state, step0, nsteps, h, every, m_tab, md_tab, p, indptr, nbr, off,
    marching, leader, internal, ff_paper, net, av, noise, out_state, out_vu,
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
        _rates(x, m_tab, md_tab, bm, 2 * s, p, b, indptr, nbr, off,
               marching, leader, internal, ff_paper, net, av, noise, scratch, k1, vu)  # fmt: skip
        if g % every == 0:
            out_state[b, g // every] = x
            out_vu[b, g // every] = vu
        if nsteps == 0:
            break
        for i in range(n):
            for d in range(4):
                tmp[i, d] = x[i, d] + 0.5 * h * k1[i, d]
        _rates(tmp, m_tab, md_tab, bm, 2 * s + 1, p, b, indptr, nbr, off,
               marching, leader, internal, ff_paper, net, av, noise, scratch, k2, vu_tmp)  # fmt: skip
        for i in range(n):
            for d in range(4):
                tmp[i, d] = x[i, d] + 0.5 * h * k2[i, d]
        _rates(tmp, m_tab, md_tab, bm, 2 * s + 1, p, b, indptr, nbr, off,
               marching, leader, internal, ff_paper, net, av, noise, scratch, k3, vu_tmp)  # fmt: skip
        for i in range(n):
            for d in range(4):
                tmp[i, d] = x[i, d] + h * k3[i, d]
        _rates(tmp, m_tab, md_tab, bm, 2 * s + 2, p, b, indptr, nbr, off,
               marching, leader, internal, ff_paper, net, av, noise, scratch, k4, vu_tmp)  # fmt: skip
        for i in range(n):
            for d in range(4):
                x[i, d] += h / 6.0 * (k1[i, d] + 2.0 * k2[i, d] + 2.0 * k3[i, d] + k4[i, d])


@numba.njit(cache=True)
def _alphas_now(state, p, internal, out):
    """Every robot's α ``(B, N, 2)`` at ``state`` ``(B, N, 4)``, as :func:`_rates` computes it for
    the law (the physical β ``sat(β_state)``, or the state itself with ``internal``)."""
    for b in range(state.shape[0]):
        for i in range(state.shape[1]):
            l3, e, lim = p[0, b, i], p[1, b, i], p[2, b, i]
            beta = state[b, i, 3] if internal else min(max(state[b, i, 3], -lim), lim)
            ct, st = math.cos(state[b, i, 2]), math.sin(state[b, i, 2])
            cb, sb = math.cos(beta), math.sin(beta)
            out[b, i, 0] = state[b, i, 0] + l3 * ct + e * (ct * cb - st * sb)
            out[b, i, 1] = state[b, i, 1] + l3 * st + e * (st * cb + ct * sb)


@numba.njit(cache=True)
def _rk4_segment(state, step0, nsteps, h, every, m_tab, md_tab, p, indptr, nbr, off,
                 marching, leader, internal, ff_paper, net, av, noise, out_state, out_vu):  # fmt: skip
    """:func:`_rk4_entry` for every batch entry, one after the other."""
    for b in range(state.shape[0]):
        _rk4_entry(b, state, step0, nsteps, h, every, m_tab, md_tab, p, indptr, nbr, off,
                   marching, leader, internal, ff_paper, net, av, noise, out_state, out_vu)  # fmt: skip


@numba.njit(cache=True, parallel=True)
def _rk4_segment_parallel(state, step0, nsteps, h, every, m_tab, md_tab, p, indptr, nbr, off,
                          marching, leader, internal, ff_paper, net, av, noise, out_state,
                          out_vu):  # fmt: skip
    """:func:`_rk4_entry` for every batch entry on numba's thread pool. The entries share nothing
    but read-only inputs, so the result is bitwise that of :func:`_rk4_segment` at any thread count."""
    for j in numba.prange(state.shape[0]):
        b = np.int64(j)  # prange's index is unsigned; mixed with int64 it would widen to float
        _rk4_entry(b, state, step0, nsteps, h, every, m_tab, md_tab, p, indptr, nbr, off,
                   marching, leader, internal, ff_paper, net, av, noise, out_state, out_vu)  # fmt: skip


@dataclass(frozen=True, eq=False)
class KinematicResult:
    """Recorded ideal closed loop: ``t`` (T,), ``state`` (B, T, N, 4) with the anti-windup steering
    state in the last column, ``control`` (B, T, N, 2) applied (v, u)."""

    t: np.ndarray
    state: np.ndarray
    control: np.ndarray


def _param_table(controllers: list[Controller]) -> np.ndarray:
    """``(14, B, N)``: l3, e, b*, v_max, u_max, k, ks, then the avoidance field's radius, safety
    distance, gain (0: off), reach, swirl and max_rate, and the CBF filter's γ (0: off)."""
    rows = ("l3", "e", "steer_limit", "v_max", "u_max")
    p = np.zeros((14, len(controllers), controllers[0].num_robots))
    for b, c in enumerate(controllers):
        for r, name in enumerate(rows):
            p[r, b] = getattr(c, name)
        p[5, b] = c.k
        p[6, b] = c.ks
        a = c.avoidance
        if a is not None:
            p[7:13, b] = np.array([a.radius, a.safety, a.gain, a.reach, a.swirl, a.max_rate])[:, None]
            p[13, b] = a.cbf_rate if a.filter == "cbf" else 0.0
    return p


def simulate(
    controller: Controller | list[Controller],
    trajectory: Trajectory | list[Trajectory] | None,
    state0: np.ndarray,
    duration: float,
    *,
    dt: float = DEFAULT_DT,
    record_dt: float = DEFAULT_RECORD_DT,
    progress: Callable[[float], None] | None = None,
    parallel: bool = True,
    network: NetworkConfig | Sequence[NetworkConfig] | None = None,
    seed: int | Sequence[int] = 0,
) -> KinematicResult:
    """Integrate the ideal closed loop with fixed-step RK4.

    Args:
        controller: the law, or one per batch entry (all on the same graph topology, mode, leader,
            feedforward and steering interpretation; gains, offsets and vehicle parameters may differ).
        trajectory: m(t) for marching (one, or one per batch entry); ``None`` in formation mode.
        state0: ``(N, 4)`` or ``(B, N, 4)`` initial (x, y, θ, β) [m, m, rad, rad]; β is the initial
            anti-windup state (the physical angle is its saturation).
        duration: simulated time [s], a multiple of ``record_dt``.
        dt: RK4 step [s]; must divide ``record_dt``.
        record_dt: recording interval [s].
        progress: called with the simulated time reached after each segment.
        parallel: run batch entries on numba's thread pool (``numba.set_num_threads`` sets its
            size); the result is bitwise the same either way.
        network: imperfect communication and sensing (:mod:`carform_mj.network`), one for all or
            one per batch entry (sharing ``period``); ``None`` or ideal ones: the plain law.
        seed: the scenario seed of each entry (or one for all): the network's random stream.

    Returns:
        A :class:`KinematicResult` with ``T = duration / record_dt + 1`` samples.
    """
    controllers = list(controller) if isinstance(controller, list | tuple) else [controller]
    state = np.array(state0, dtype=np.float64, order="C")
    if state.ndim == 2:
        state = state[None]
    nb, n = state.shape[0], state.shape[1]
    if state.shape[2:] != (4,):
        raise ValueError(f"state0: expected shape (N, 4) or (B, N, 4), got {np.shape(state0)}")
    if len(controllers) == 1 and nb > 1:
        controllers = controllers * nb
    if len(controllers) != nb:
        raise ValueError(f"controller: got {len(controllers)} controllers for {nb} batch entries")
    ref = controllers[0]
    for c in controllers:
        if c.num_robots != n:
            raise ValueError(f"state0: {n} robots but the controller has {c.num_robots}")
        same = (c.mode, c.leader, c.feedforward, c.steer_feedback) == (
            ref.mode, ref.leader, ref.feedforward, ref.steer_feedback)  # fmt: skip
        if not same or not np.array_equal(c.graph.edges, ref.graph.edges):
            raise ValueError("controller: batched controllers must share graph topology, mode and leader")
    marching = ref.mode == "marching"
    trajectories = list(trajectory) if isinstance(trajectory, list | tuple) else [trajectory]
    if marching and any(tr is None for tr in trajectories):
        raise ValueError("trajectory: marching mode needs m(t)")
    if len(trajectories) not in (1, nb):
        raise ValueError(f"trajectory: got {len(trajectories)} trajectories for {nb} batch entries")

    every = round(record_dt / dt)
    if every < 1 or not math.isclose(every * dt, record_dt, rel_tol=1e-9):
        raise ValueError(f"sim.dt: the step {dt} s must divide record_dt = {record_dt} s")
    n_rec = round(duration / record_dt)
    if n_rec < 1 or not math.isclose(n_rec * record_dt, duration, rel_tol=1e-9):
        raise ValueError(f"duration: {duration} s must be a positive multiple of record_dt = {record_dt} s")
    total = n_rec * every

    p = _param_table(controllers)
    off = np.ascontiguousarray(np.stack([c.graph.offsets for c in controllers]))
    indptr = np.ascontiguousarray(ref.graph.indptr, dtype=np.int64)
    nbr = np.ascontiguousarray(ref.graph.edges[:, 0], dtype=np.int64)
    out_state = np.empty((nb, n_rec + 1, n, 4))
    out_vu = np.empty((nb, n_rec + 1, n, 2))
    flags = (marching, ref.leader, ref.steer_feedback == "internal", ref.feedforward == "paper")
    # Threads only pay for several entries; one rollout stays on the serial kernel.
    segment = _rk4_segment_parallel if parallel and nb > 1 else _rk4_segment

    configs = [] if network is None else (list(network) if isinstance(network, list | tuple) else [network])
    channel = None
    if configs and not is_ideal(configs):
        configs = configs * nb if len(configs) == 1 else configs
        seeds = [seed] * nb if isinstance(seed, int) else list(seed)
        channel = Channel(configs, ref.graph, seeds)
        per_exchange = round(channel.period / dt)
        if per_exchange < 1 or not math.isclose(per_exchange * dt, channel.period, rel_tol=1e-9):
            raise ValueError(f"network.period: {channel.period} s must be a multiple of sim.dt = {dt} s")
    net = noise = None  # no channel: the law reads the neighbours' current α (see _law)
    av = p if any(c.avoidance is not None for c in controllers) else None
    if channel is not None:
        net, noise = (True, channel.recv, channel.on, channel.use_own, channel.own), channel.noise
        alpha_now = np.empty((nb, n, 2))

    step = 0
    table_start, table_steps = 0, -1  # the m(t), ṁ(t) tables cover steps [start, start + steps)
    while True:
        nsteps = min(_SEGMENT_STEPS, total - step)
        if channel is not None:
            if step % per_exchange == 0:  # every robot's α now (what the plain law would read), sent
                _alphas_now(state, p, flags[2], alpha_now)
                channel.exchange(step * dt, alpha_now)
            nsteps = min(nsteps, per_exchange - step % per_exchange)
        if step + nsteps > table_start + table_steps:
            # Half-step grid computed from the global step index, so segmenting never shifts a sample
            # time; tabulated for up to _SEGMENT_STEPS steps at once, sliced for shorter segments.
            table_start, table_steps = step, min(_SEGMENT_STEPS, total - step)
            t_half = (2 * step + np.arange(2 * table_steps + 1)) * (0.5 * dt)
            if marching:
                m_all = np.stack([tr.position(t_half) for tr in trajectories])
                md_all = np.stack([tr.velocity(t_half) for tr in trajectories])
            else:
                m_all = md_all = np.zeros((1, 2 * table_steps + 1, 2))
        first = 2 * (step - table_start)
        m_tab = np.ascontiguousarray(m_all[:, first : first + 2 * nsteps + 1])
        md_tab = np.ascontiguousarray(md_all[:, first : first + 2 * nsteps + 1])
        segment(state, step, nsteps, dt, every, m_tab, md_tab, p, indptr, nbr, off, *flags, net, av, noise,
                out_state, out_vu)  # fmt: skip
        step += nsteps
        if progress is not None:
            progress(step * dt)
        if nsteps == 0:
            break
    t = np.arange(n_rec + 1) * record_dt
    return KinematicResult(t=t, state=out_state, control=out_vu)
