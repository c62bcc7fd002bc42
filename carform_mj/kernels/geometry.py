"""The kernels' geometry: eq. (6), the Ackermann and wheel-rate relations, the free joint's
rotation, and the distances between cars' chassis that the metrics take.

Numpy references: :func:`carform_mj.carmodel.alpha` (eq. 6), :mod:`carform_mj.carmodel`'
Ackermann relations, :func:`carform_mj.world.wheel_rates`, brute force for the distances
(:func:`carform_mj.metrics.min_pair_distance`).
"""

from __future__ import annotations

import math

import numba
import numpy as np

from .cache import CACHE


@numba.njit(cache=CACHE)
def alpha_point(x, y, ct, st, cb, sb, l3, e):
    """Eq. (6), the one compiled form: α = (x, y) + l3·(cos θ, sin θ) + e·(cos(θ+β), sin(θ+β)),
    from cos/sin of θ (``ct``, ``st``) and of β (``cb``, ``sb``), θ+β by the addition formulas.
    :func:`carform_mj.carmodel.alpha` is its numpy reference."""
    return x + l3 * ct + e * (ct * cb - st * sb), y + l3 * st + e * (st * cb + ct * sb)


@numba.njit(cache=CACHE)
def ackermann_beta(left, right, l1, l3):
    """Scalar :func:`carform_mj.carmodel.ackermann_beta` for the compiled read-outs and servo targets."""
    from_left = math.atan2(l3 * math.sin(left), l3 * math.cos(left) + l1 * math.sin(left))
    from_right = math.atan2(l3 * math.sin(right), l3 * math.cos(right) - l1 * math.sin(right))
    return 0.5 * (from_left + from_right)


@numba.njit(cache=CACHE)
def knuckle_angle(beta, wheel_steer, l1, l3, ackermann):
    """The steering-joint angle [rad] that turns a wheel with steering column ``wheel_steer`` (−1:
    a fixed wheel, 0 rad) when the car's (virtual) steering angle is ``beta``: β itself on the
    tricycle, the Ackermann left (column 0) and right (1) angles of
    :func:`carform_mj.carmodel.ackermann_angles` (the scalar forms of :func:`servo_targets`)."""
    if wheel_steer < 0:
        return 0.0
    if not ackermann:
        return beta
    s, c = math.sin(beta), math.cos(beta)
    if wheel_steer == 0:
        return math.atan2(l3 * s, l3 * c - l1 * s)
    return math.atan2(l3 * s, l3 * c + l1 * s)


@numba.njit(cache=CACHE)
def rolling_rate(px, py, delta, cb, sb, l3, r):
    """A wheel's no-slip rate per unit v [rad/s per 1/s]: the wheel centre ``(px, py)`` moves at
    ``(l3 cos β − py sin β, px sin β)`` (eq. 2), its component along the wheel's heading ``delta``
    over r (:func:`carform_mj.world.wheel_rates` is the reference; :func:`servo_targets` inlines it)."""
    return ((l3 * cb - py * sb) * math.cos(delta) + px * sb * math.sin(delta)) / r


@numba.njit(cache=CACHE)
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


@numba.njit(cache=CACHE)
def _segment_distance(px, py, ax, ay, bx, by):
    dx, dy = bx - ax, by - ay
    length2 = dx * dx + dy * dy
    s = 0.0 if length2 == 0.0 else min(max(((px - ax) * dx + (py - ay) * dy) / length2, 0.0), 1.0)
    ex, ey = px - ax - s * dx, py - ay - s * dy
    return math.sqrt(ex * ex + ey * ey)


@numba.njit(cache=CACHE)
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


@numba.njit(cache=CACHE)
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


@numba.njit(cache=CACHE)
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


@numba.njit(cache=CACHE)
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
