"""The slip tyre: the carcass deflection's relaxation and Dugoff's force, one step of
MuJoCo's tyre forces (:func:`slip_tyre_forces`); the actuated backend's dynamic body runs the same
step (:func:`carform_mj.kernels.dynamic_tyres`). Numpy references in :mod:`carform_mj.tyres`.
"""

from __future__ import annotations

import math

import numba

from .bundles import MjIndex, TyreTable
from .cache import CACHE
from .geometry import free_rotation

TYRE_MIN_LAMBDA = 0.05
"""The smallest Dugoff λ = 1 / (2·C_S·|σ|) a slip tyre's carcass reaches (:func:`slip_tyre_forces`):
there its force is 97.5 % of μ·Fz, and a deflection beyond it would only be slid off again."""


@numba.njit(cache=CACHE)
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


@numba.njit(cache=CACHE)
def dugoff(ux, uy, size, load, c_s, mu, relaxation):
    """Dugoff's force ``(F_long, F_lat)`` [N] of a carcass deflection ``(ux, uy)`` of length ``size``
    [m] (the transient slip σ = u/L) on the load ``load`` > 0 [N]: ``μ·C_S·Fz·σ·f(λ)``,
    ``λ = 1/(2·C_S·|σ|)``, ``f = λ(2 − λ)`` for λ < 1 else 1 (numpy:
    :func:`carform_mj.tyres.dugoff_force`)."""
    lam = relaxation / (2.0 * c_s * size)  # Dugoff's λ = 1 / (2 C_S |σ|)
    scale = mu * c_s * load / relaxation * (lam * (2.0 - lam) if lam < 1.0 else 1.0)
    return scale * ux, scale * uy


@numba.njit(cache=CACHE)
def slip_tyre_forces(active, qpos, qvel, cfrc_ext, xfrc, index, tyres, deflection):
    """The slip tyre of :mod:`carform_mj.tyres` for one physics step of B simulations: advance each
    wheel's carcass deflection and write its tyre force, at the contact point, into ``xfrc``.

    Per wheel (N robots × W wheels): the wheel centre's velocity (as :func:`wheel_slips`), its
    components along and across the wheel's heading θ + δ, and the rim speed φ̇·r give the slip
    velocities ``(φ̇·r − v_long, −v_lat)`` [m/s]; the deflection ``u`` [m] (B, N, W, 2) relaxes
    towards them, ``u̇ = slip − |v_long|·u/L``, exactly over ``h`` [s]; the transient slip σ = u/L
    gives the Dugoff force of load ``Fz`` (``cfrc_ext[b, body, 5]``, the floor's normal force on the
    wheel body) and ``xfrc[b, body]`` gets it, horizontal at the floor point under the wheel centre,
    with its moment about the wheel's centre of mass. ``index``: the robots'
    :class:`~carform_mj.kernels.MjIndex`; ``tyres``: the :class:`~carform_mj.kernels.TyreTable`
    (``wheel_xyz`` the wheel centres in the free joint's frame, :func:`carform_mj.tyres.wheel_centres`;
    ``relaxation`` L, ``h``); both may come as plain tuples of their fields (:mod:`.bundles`: this
    runs every physics step). Inactive simulations are left as they are. Compiled: it runs at every
    physics step. The numpy reference is :func:`carform_mj.tyres.tyre_forces_reference`.
    """
    index, tyres = MjIndex(*index), TyreTable(*tyres)
    free_qpos, free_dof, wheel_dof = index.free_qpos, index.free_dof, index.wheel_dof
    steer_qpos, wheel_steer = index.steer_qpos, index.wheel_steer
    wheel_body, wheel_xyz, radius = tyres.wheel_body, tyres.wheel_xyz, tyres.radius
    stiffness, friction, relaxation, h = tyres.stiffness, tyres.friction, tyres.relaxation, tyres.h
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
