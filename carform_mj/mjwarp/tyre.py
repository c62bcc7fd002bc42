"""The slip tyre as a Warp kernel: one physics step of the tyre forces of every world and car.

The Warp port of :func:`carform_mj.kernels.slip_tyre_forces` for the worlds of one MuJoCo Warp
model, in float32 (MuJoCo Warp's ``float``); its numpy reference is
:func:`carform_mj.tyres.tyre_forces_reference` (the physics is in :mod:`carform_mj.tyres`). One
launch per physics step, before ``mjw.step``, one thread per world and car looping over the car's
wheels: each wheel's carcass deflection relaxes towards its slip velocities over the step
(:func:`tyre_deflection`), its Dugoff force (:func:`dugoff`) on the wheel's load of the step before
(``cfrc_ext``) goes, at the floor point under the wheel centre, into the wheel body's row of
``xfrc_applied``. Every world computes what the numba kernel computes for an active simulation;
there is no ``active`` mask (MuJoCo Warp steps every world).

:class:`DeviceTyres` holds the kernel's arrays on a Warp device, built from the
:class:`~carform_mj.tyres.SlipTyres` of the same worlds, and the deflections (the tyres' state).
"""

from __future__ import annotations

import numpy as np
import warp as wp

from carform_mj.kernels.tyres import TYRE_MIN_LAMBDA
from carform_mj.mjwarp.control import float_array, int_array
from carform_mj.tyres import RELAXATION_LENGTH, SlipTyres

_TYRE_MIN_LAMBDA = wp.constant(wp.float32(TYRE_MIN_LAMBDA))

_SERIES_BELOW = wp.constant(wp.float32(0.1))
"""|x| below which :func:`expm1` sums its series (see there)."""


@wp.func
def expm1(x: float) -> float:
    """``e^x − 1`` accurate in float32 near 0.

    ``exp(x) − 1`` loses the digits that ``exp(x)`` has in common with 1: its rounding, half an ulp
    of 1 (6e-8), is relative ``6e-8 / |x|`` of the result (6e-5 at |x| = 1e-3, where the tyre's
    relaxation runs at |v_long| = 5 cm/s). Below |x| = 0.1 the series to x⁴ (its next term is relative
    x⁴/120 < 1e-6) is used instead, and above it the subtraction (relative ≤ 6e-7): ≤ 1e-6 everywhere,
    where the series to x³ below |x| = 1e-3 would leave up to 9e-5 just above it (the relaxation's
    gain off by as much for a wheel at |v_long| ≈ 5 cm/s).
    """
    if wp.abs(x) < _SERIES_BELOW:
        return x * (1.0 + x * (0.5 + x * (1.0 / 6.0 + x * (1.0 / 24.0))))
    return wp.exp(x) - 1.0


@wp.func
def tyre_deflection(
    ux: float,
    uy: float,
    slip_x: float,
    slip_y: float,
    v_long: float,
    relaxation: float,
    h: float,
    limit: float,
) -> wp.vec3:
    """One wheel's carcass deflection ``(u_long, u_lat, |u|)`` [m] after ``h`` [s] of
    ``u̇ = slip − |v_long|·u/L`` from ``(ux, uy)``, exact for the slip velocities ``(slip_x, slip_y)``
    [m/s] and ``v_long`` [m/s] held over the step, then clipped to ``|u| ≤ limit``
    (:func:`carform_mj.kernels.tyre_deflection`)."""
    # u(t + h) = u e^{-kh} + slip (1 − e^{-kh}) / k, k = |v_long| / L (→ slip·h as k → 0)
    rate = wp.abs(v_long) / relaxation
    gain = float(h)
    keep = 1.0
    if rate * h >= 1.0e-9:
        gain = -expm1(-rate * h) / rate
        keep = wp.exp(-rate * h)
    ux = ux * keep + slip_x * gain
    uy = uy * keep + slip_y * gain
    size = wp.sqrt(ux * ux + uy * uy)
    if size > limit:
        # the numba kernel's |u| is then `limit` itself, not the norm of the scaled vector
        ux = ux * limit / size
        uy = uy * limit / size
        size = limit
    return wp.vec3(ux, uy, size)


@wp.func
def dugoff(
    ux: float, uy: float, size: float, load: float, c_s: float, mu: float, relaxation: float
) -> wp.vec2:
    """Dugoff's force ``(F_long, F_lat)`` [N] of a carcass deflection ``(ux, uy)`` of length
    ``size`` > 0 [m] (the transient slip σ = u/L) on the load ``load`` > 0 [N]
    (:func:`carform_mj.kernels.dugoff`)."""
    lam = relaxation / (2.0 * c_s * size)  # Dugoff's λ = 1 / (2 C_S |σ|)
    f = 1.0
    if lam < 1.0:
        f = lam * (2.0 - lam)
    scale = mu * c_s * load / relaxation * f
    return wp.vec2(scale * ux, scale * uy)


@wp.kernel
def slip_tyre_step(
    qpos: wp.array2d(dtype=float),
    qvel: wp.array2d(dtype=float),
    cfrc_ext: wp.array2d(dtype=wp.spatial_vector),
    free_qpos: wp.array(dtype=int),
    free_dof: wp.array(dtype=int),
    wheel_dof: wp.array2d(dtype=int),
    steer_qpos: wp.array2d(dtype=int),
    wheel_steer: wp.array(dtype=int),
    wheel_body: wp.array2d(dtype=int),
    wheel_xyz: wp.array4d(dtype=float),
    radius: wp.array2d(dtype=float),
    stiffness: wp.array(dtype=float),
    friction: wp.array(dtype=float),
    relaxation: float,
    h: float,
    deflection: wp.array4d(dtype=float),
    xfrc_applied: wp.array2d(dtype=wp.spatial_vector),
):
    """Car i of world b: advance its wheels' deflections and write their tyre forces.

    Launched with ``dim = (nworld, N)``. Per wheel, as :func:`carform_mj.kernels.slip_tyre_forces`:
    the wheel centre's velocity, its components along and across the wheel's heading θ + δ and the
    rim speed φ̇·r give the slip velocities ``(φ̇·r − v_long, −v_lat)`` [m/s]; the deflection relaxes
    towards them over ``h`` [s] (clipped where Dugoff's λ reaches ``TYRE_MIN_LAMBDA``); the Dugoff
    force of the load ``Fz = max(cfrc_ext[b, body][5], 0)`` [N], horizontal at the floor point under
    the wheel centre, goes into ``xfrc_applied[b, body]`` as ``(fx, fy, 0, z·fy, −z·fx, 0)`` with z the
    wheel centre's height: the moment about the wheel's centre of mass.

    Args:
        qpos, qvel: ``(nworld, nq)``, ``(nworld, nv)`` the state.
        cfrc_ext: ``(nworld, nbody)`` MuJoCo's com-based external forces (torque, force); element 5
            is the vertical force [N].
        free_qpos, free_dof: ``(N,)`` each car's free joint: its qpos address (x, y, z, qw, qx, qy,
            qz) and dof address (linear velocity in the world frame, angular in the chassis frame).
        wheel_dof: ``(N, W)`` the rolling joints' dofs.
        steer_qpos: ``(N, S)`` the steering joints' qpos addresses.
        wheel_steer: ``(W,)`` the steering column that turns each wheel (−1: fixed).
        wheel_body: ``(N, W)`` each wheel's body id.
        wheel_xyz: ``(nworld, N, W, 3)`` the wheel centres in the free joint's frame [m].
        radius: ``(nworld, N)`` the wheel radius [m].
        stiffness, friction: ``(nworld,)`` the slip stiffness C_S [1/rad] and the friction μ.
        relaxation: the relaxation length L [m].
        h: the physics step [s].
        deflection: ``(nworld, N, W, 2)`` the carcass deflections [m], advanced in place.
        xfrc_applied: ``(nworld, nbody)`` the applied forces (force, torque) [N, N·m]; only the
            rows of the wheel bodies are written.
    """
    b, i = wp.tid()
    c_s = stiffness[b]
    mu = friction[b]
    limit = relaxation / (2.0 * c_s * _TYRE_MIN_LAMBDA)  # the largest |u|: Dugoff's λ at its floor
    a = free_qpos[i]
    d = free_dof[i]
    # the free joint's normalized quaternion and rotation (carform_mj.kernels.free_rotation)
    qw = qpos[b, a + 3]
    qx = qpos[b, a + 4]
    qy = qpos[b, a + 5]
    qz = qpos[b, a + 6]
    norm = wp.sqrt(qw * qw + qx * qx + qy * qy + qz * qz)
    qw, qx, qy, qz = qw / norm, qx / norm, qy / norm, qz / norm
    r00 = 1.0 - 2.0 * (qy * qy + qz * qz)
    r01 = 2.0 * (qx * qy - qw * qz)
    r02 = 2.0 * (qx * qz + qw * qy)
    r10 = 2.0 * (qx * qy + qw * qz)
    r11 = 1.0 - 2.0 * (qx * qx + qz * qz)
    r12 = 2.0 * (qy * qz - qw * qx)
    r20 = 2.0 * (qx * qz - qw * qy)
    r21 = 2.0 * (qy * qz + qw * qx)
    r22 = 1.0 - 2.0 * (qx * qx + qy * qy)
    theta = wp.atan2(2.0 * (qw * qz + qx * qy), qw * qw + qx * qx - qy * qy - qz * qz)
    # the angular velocity, chassis frame to world
    lx = qvel[b, d + 3]
    ly = qvel[b, d + 4]
    lz = qvel[b, d + 5]
    ox = r00 * lx + r01 * ly + r02 * lz
    oy = r10 * lx + r11 * ly + r12 * lz
    oz = r20 * lx + r21 * ly + r22 * lz
    for w in range(wheel_dof.shape[1]):
        px = wheel_xyz[b, i, w, 0]
        py = wheel_xyz[b, i, w, 1]
        pz = wheel_xyz[b, i, w, 2]
        ax = r00 * px + r01 * py + r02 * pz
        ay = r10 * px + r11 * py + r12 * pz
        az = r20 * px + r21 * py + r22 * pz
        vx = qvel[b, d] + (oy * az - oz * ay)
        vy = qvel[b, d + 1] + (oz * ax - ox * az)
        k = wheel_steer[w]
        heading = theta
        if k >= 0:
            heading = theta + qpos[b, steer_qpos[i, k]]
        c = wp.cos(heading)
        s = wp.sin(heading)
        v_long = vx * c + vy * s
        v_lat = -vx * s + vy * c
        slip_x = qvel[b, wheel_dof[i, w]] * radius[b, i] - v_long
        slip_y = -v_lat
        u = tyre_deflection(
            deflection[b, i, w, 0], deflection[b, i, w, 1], slip_x, slip_y, v_long, relaxation, h, limit
        )
        deflection[b, i, w, 0] = u[0]
        deflection[b, i, w, 1] = u[1]
        body = wheel_body[i, w]
        load = wp.max(cfrc_ext[b, body][5], 0.0)
        fx = 0.0
        fy = 0.0
        if u[2] > 0.0 and load > 0.0:
            f = dugoff(u[0], u[1], u[2], load, c_s, mu, relaxation)
            fx = f[0] * c - f[1] * s
            fy = f[0] * s + f[1] * c
        height = qpos[b, a + 2] + r20 * px + r21 * py + r22 * pz  # the wheel centre above the floor
        xfrc_applied[b, body] = wp.spatial_vector(fx, fy, 0.0, height * fy, -height * fx, 0.0)


class DeviceTyres:
    """The slip tyres of nworld worlds of one layout on a Warp device, for :func:`slip_tyre_step`.

    Built from the :class:`~carform_mj.tyres.SlipTyres` of the same worlds (one simulation per
    world, in order): its addresses, wheel geometry, C_S and μ in float32, its step ``timestep``
    and the relaxation length :data:`carform_mj.tyres.RELAXATION_LENGTH`.

    Attributes:
        device: the Warp device the arrays live on.
        nworld: the worlds (the simulations of the ``SlipTyres``).
        ncar: N, the cars per world.
        relaxation: the relaxation length L [m].
        h: the physics step [s].
        deflection: ``(nworld, N, W, 2)`` float32 the carcass deflections [m], the tyres' state,
            copied from ``slip.deflection`` at construction and advanced by every :meth:`launch`.

    The other arrays of :func:`slip_tyre_step` are attributes of the same names (int32 addresses,
    float32 geometry and tyre parameters).
    """

    def __init__(self, slip: SlipTyres, device: str | None = None) -> None:
        """Copy ``slip``'s arrays to ``device`` (Warp's default device when None).

        Raises:
            ValueError: where ``slip``'s per-world arrays disagree on nworld or N.
        """
        self.device = wp.get_device(device)
        ix = slip.index
        self.nworld, self.ncar = int(slip.deflection.shape[0]), int(slip.deflection.shape[1])
        per_world = (self.nworld, self.ncar)
        if slip.wheel_xyz.shape[:2] != per_world or slip.radius.shape != per_world:
            raise ValueError(f"slip: wheel_xyz {slip.wheel_xyz.shape} and radius {slip.radius.shape} are not "
                             f"of the (nworld, N) = {per_world} of slip.deflection")  # fmt: skip
        if slip.stiffness.shape != (self.nworld,) or slip.friction.shape != (self.nworld,):
            raise ValueError(f"slip: stiffness {slip.stiffness.shape} and friction {slip.friction.shape} are "
                             f"not of the nworld = {self.nworld} of slip.deflection")  # fmt: skip
        self.relaxation = float(RELAXATION_LENGTH)
        self.h = float(slip.timestep)
        dev = self.device
        self.free_qpos, self.free_dof = int_array(ix.free_qpos, dev), int_array(ix.free_dof, dev)
        self.wheel_dof, self.steer_qpos = int_array(ix.wheel_dof, dev), int_array(ix.steer_qpos, dev)
        self.wheel_steer, self.wheel_body = int_array(ix.wheel_steer, dev), int_array(slip.wheel_body, dev)
        self.wheel_xyz, self.radius = float_array(slip.wheel_xyz, dev), float_array(slip.radius, dev)
        self.stiffness, self.friction = float_array(slip.stiffness, dev), float_array(slip.friction, dev)
        self.deflection = float_array(slip.deflection, dev)
        # the smallest (nq, nv, nbody) the state arrays may have: warp does not check the indices
        self._needs = (int(np.max(ix.free_qpos)) + 7, int(np.max(ix.free_dof)) + 6,
                       int(np.max(slip.wheel_body)) + 1)  # fmt: skip

    def launch(self, qpos: wp.array, qvel: wp.array, cfrc_ext: wp.array, xfrc_applied: wp.array) -> None:
        """Advance :attr:`deflection` one step and write the wheel bodies' rows of ``xfrc_applied``.

        Args:
            qpos, qvel: ``(nworld, nq)``, ``(nworld, nv)`` float32, a MuJoCo Warp Data's ``qpos`` and
                ``qvel``.
            cfrc_ext: ``(nworld, nbody)`` spatial_vector, its ``cfrc_ext`` (the loads of the step before).
            xfrc_applied: ``(nworld, nbody)`` spatial_vector, its ``xfrc_applied``; the other bodies'
                rows are left as they are.

        Raises:
            ValueError: where an array has another number of worlds, or too few columns for the
                addresses.
        """
        for name, arr, need in (("qpos", qpos, self._needs[0]), ("qvel", qvel, self._needs[1]),
                                ("cfrc_ext", cfrc_ext, self._needs[2]),
                                ("xfrc_applied", xfrc_applied, self._needs[2])):  # fmt: skip
            if arr.ndim != 2 or arr.shape[0] != self.nworld or arr.shape[1] < need:
                raise ValueError(f"{name}: shape {arr.shape}, expected ({self.nworld}, ≥ {need})")
        arrays = [qpos, qvel, cfrc_ext, self.free_qpos, self.free_dof, self.wheel_dof, self.steer_qpos,
                  self.wheel_steer, self.wheel_body, self.wheel_xyz, self.radius, self.stiffness,
                  self.friction]  # fmt: skip
        wp.launch(
            slip_tyre_step,
            dim=(self.nworld, self.ncar),
            inputs=[*arrays, self.relaxation, self.h],
            outputs=[self.deflection, xfrc_applied],
            device=self.device,
        )
