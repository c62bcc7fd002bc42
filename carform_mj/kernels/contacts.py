"""The actuated backend's chassis–chassis contacts: the candidate pairs, the boxes' overlap
and contact points, and MuJoCo's soft contact forces solved per pair (:func:`chassis_contacts`,
:func:`nonnegative_qp`). :func:`carform_mj.dynamics.contact_forces` is the numpy reference.
"""

from __future__ import annotations

import math

import numba
import numpy as np

from .cache import CACHE
from .layout import (
    D_BOX_DAMPRATIO,
    D_BOX_FRICTION,
    D_BOX_HALF_LENGTH,
    D_BOX_HALF_WIDTH,
    D_BOX_TIMECONST,
    D_BOX_X,
    D_CG_X,
    D_CG_Y,
    D_CONTACTS,
    D_IMP_MAX,
    D_IMP_MID,
    D_IMP_MIN,
    D_IMP_POWER,
    D_IMP_WIDTH,
    D_IMPRATIO,
    D_INVWEIGHT,
    D_MASS,
    D_YAW_INERTIA,
    X_R,
    X_THETA,
    X_U,
    X_W,
    X_X,
    X_Y,
)

MAX_CONTACT_POINTS = 8  # the corners of two boxes


CONTACT_REACH_SPEED = 40.0  # [m/s] faster than any point of a car's box moves (14 m/s cars, yaw included)


@numba.njit(cache=CACHE)
def box_centre(b, x, dyn, i):
    """Robot ``i``'s chassis box centre (world frame) [m] and its heading's cos, sin."""
    c, s = math.cos(x[i, X_THETA]), math.sin(x[i, X_THETA])
    return x[i, X_X] + c * dyn[D_BOX_X, b, i], x[i, X_Y] + s * dyn[D_BOX_X, b, i], c, s


@numba.njit(cache=CACHE)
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


@numba.njit(cache=CACHE)
def _inside(px, py, cx, cy, c, s, hl, hw):
    """Whether the point (px, py) lies in the box at (cx, cy), heading (c, s), half extents hl, hw."""
    dx, dy = px - cx, py - cy
    return abs(dx * c + dy * s) <= hl and abs(-dx * s + dy * c) <= hw


@numba.njit(cache=CACHE)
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


@numba.njit(cache=CACHE)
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


@numba.njit(cache=CACHE)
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


@numba.njit(cache=CACHE)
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


@numba.njit(cache=CACHE)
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
