"""The law's avoidance of sensed robots: the field, the CBF filter and its 2-D QP, and the
spatial grid that finds the robots within reach.

Robot i reads the true α of every robot within its reach from the law's ``scratch`` columns
``S_TX, S_TY``; from :data:`GRID_MIN` robots on they come from a spatial grid (``S_HEAD`` …
``S_META``, :func:`grid_build`) instead of a scan of all pairs, with the same terms in the same
order: the same result, bitwise. Numpy references: :func:`carform_mj.control.avoidance_alpha_rate`,
:func:`carform_mj.control.cbf_filter`, :func:`carform_mj.control.qp2`.
"""

from __future__ import annotations

import math

import numba
import numpy as np

from .cache import CACHE
from .layout import (
    P_CBF_RATE,
    P_GAIN,
    P_MAX_RATE,
    P_RADIUS,
    P_REACH,
    P_SAFETY,
    P_SWIRL,
    S_CBF,
    S_HEAD,
    S_LIST,
    S_META,
    S_NEXT,
    S_TX,
    S_TY,
)

GRID_MIN = 64
"""Robots from which the avoidance field and the CBF filter find the robots within reach on a
spatial grid (O(N) per law call) instead of scanning all pairs (O(N²)); the same result, bitwise."""


@numba.njit(cache=CACHE)
def _qp_worst(cons, x, y):
    out = -np.inf
    for k in range(cons.shape[0]):
        out = max(out, cons[k, 2] - cons[k, 0] * x - cons[k, 1] * y)
    return out


@numba.njit(cache=CACHE)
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


@numba.njit(cache=CACHE)
def first_with(p, row, b):
    """The first robot of entry ``b`` whose parameter ``row`` is > 0 (N if none)."""
    n = p.shape[2]
    for j in range(n):
        if p[row, b, j] > 0.0:
            return j
    return n


@numba.njit(cache=CACHE)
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


@numba.njit(cache=CACHE)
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


@numba.njit(cache=CACHE)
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


@numba.njit(cache=CACHE)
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
