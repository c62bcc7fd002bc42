"""The slip tyre (``[physics] tyre = "slip"``): lateral and longitudinal forces from slip, inside MuJoCo.

The default ``"contact"`` tyre is MuJoCo's friction cone on the wheel–floor contact, which holds
the wheel to the floor like a rail: the car corners on l3/tan β at any speed (docs/physics.md).
The slip tyre is a brush-type tyre with a cornering stiffness and a friction ellipse instead:

* **The contact carries the normal load only.** The wheel–floor contacts get ``condim = 1``
  (frictionless in the tangent plane, :func:`carform_mj.robots.fit_tyre`); MuJoCo's solver still
  computes their normal forces, and an accelerometer on each chassis (the sensor
  :data:`carform_mj.robots.LOAD_SENSOR`) makes ``mj_step`` compute ``cfrc_ext``, where each wheel
  body's vertical external force is its normal load Fz [N] (the floor is level; the tyre forces are
  horizontal).
* **The tyre force is applied every physics step** by the compiled
  :func:`carform_mj.kernels.slip_tyre_forces` through ``xfrc_applied`` of the wheel body: the force
  at the floor point under the wheel centre plus the moment of its offset from the wheel's centre
  of mass, so the longitudinal force also brakes or drives the wheel's spin. The load is the one
  of the step before (``cfrc_ext`` describes the state at the start of the last step).
* **Slip.** Each wheel's carcass deflection ``u = (u_long, u_lat)`` [m] follows the slip
  velocities of its contact patch, ``u̇ = (φ̇·r − v_long, −v_lat) − |v_long|·u/L`` (Pacejka's
  transient slip with the relaxation length L = :data:`RELAXATION_LENGTH`), integrated exactly over
  each step. The transient slip σ = u/L is, in steady rolling, the slip ratio
  ``(φ̇·r − v_long)/|v_long|`` and ``−tan`` of the slip angle; at standstill u is a spring.
* **Force: Dugoff's tyre** (Dugoff, Fancher & Segel 1970: a brush with uniform contact pressure),
  isotropic: ``F = μ·C_S·Fz·σ·f(λ)``, ``λ = 1/(2·C_S·|σ|)``, ``f = λ(2 − λ)`` for λ < 1 else 1. It is
  linear, with the cornering stiffness μ·C_S·Fz [N/rad], up to half the friction limit and then
  saturates smoothly on the friction ellipse |F| ≤ μ·Fz (a circle: one μ, one stiffness for both
  directions). C_S is commonroad-vehicle-models' convention (its single-track model's lateral force
  is μ·C_S·Fz·α), so its vehicle1 tyre is C_S = 20.89 /rad, μ = 1.0489 (models/README.md). The
  same tyre's longitudinal slip stiffness, p_kx1·Fz = 22.30·Fz, is within 1.8 % of μ·C_S·Fz.

Why applied forces and not MuJoCo's own soft friction: a MuJoCo friction constraint's softness
(solref, solimp, impratio) makes its force a function of the slip *velocity* (and of the solver's
regularization), so the force at a given slip angle grows with speed, where a tyre's is set by the
slip *angle* (velocity over speed) and the load; no choice of those parameters gives a cornering
stiffness per unit load.

Why a relaxation length: with the steady-state slip (velocity over speed), the force is a damper
of coefficient μ·C_S·Fz/|v| on the light wheel spin (1.57 kg·m²), which an explicit force at the
2 ms step makes unstable below ~3 m/s. The deflection turns it into a spring (the tyre carcass),
stable at any speed, at the price of a lag L/|v| (0.1 m: 20 ms at 5 m/s).

:func:`tyre_forces_reference` is the numpy reference of the kernel; :class:`SlipTyres` holds what
the kernel needs for B simulations of one world layout and is what the physics loop calls.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING

import mujoco
import numpy as np

from carform_mj import kernels

if TYPE_CHECKING:
    from carform_mj.world import WorldIndex

RELAXATION_LENGTH = 0.1
"""[m] the tyres' relaxation length L: the shortest that keeps a wheel's spin against its carcass
spring (μ·C_S·Fz·r²/L on 1.57 kg·m²) well below the 2 ms step's limit (ω·h ≈ 0.4 at a 2.1 kN load)."""


def dugoff_force(sigma: np.ndarray, load: np.ndarray, stiffness: float, friction: float) -> np.ndarray:
    """Dugoff's isotropic tyre force ``(..., 2)`` [N] of the transient slip ``sigma`` ``(..., 2)``.

    ``F = μ·C_S·Fz·σ·f(λ)``, ``λ = 1/(2·C_S·|σ|)``, ``f = λ(2 − λ)`` for λ < 1 else 1; zero at σ = 0
    or Fz ≤ 0. ``load`` Fz [N], ``stiffness`` C_S [1/rad] and ``friction`` μ broadcast against
    ``sigma[..., 0]``.
    """
    size = np.linalg.norm(sigma, axis=-1)
    lam = 1.0 / (2.0 * stiffness * np.where(size > 0, size, 1.0))
    f = np.where(lam < 1.0, lam * (2.0 - lam), 1.0)
    scale = np.where((size > 0) & (load > 0), friction * stiffness * np.maximum(load, 0.0) * f, 0.0)
    return scale[..., None] * sigma


def relax(deflection: np.ndarray, slip: np.ndarray, speed: np.ndarray, length: float, h: float) -> np.ndarray:
    """The carcass deflection ``(..., 2)`` [m] after ``h`` [s] of ``u̇ = slip − |speed|·u/L``, exact
    for constant ``slip`` ``(..., 2)`` [m/s] and ``speed`` ``(...)`` [m/s]."""
    rate = np.abs(speed) / length
    small = rate * h < 1e-9
    safe = np.where(small, 1.0, rate)
    gain = np.where(small, h, -np.expm1(-safe * h) / safe)
    keep = np.where(small, 1.0, np.exp(-safe * h))
    return deflection * keep[..., None] + slip * gain[..., None]


def tyre_forces_reference(index: WorldIndex, wheel_body: np.ndarray, qpos: np.ndarray, qvel: np.ndarray,
                          cfrc_ext: np.ndarray, deflection: np.ndarray, stiffness: float, friction: float,
                          h: float, length: float = RELAXATION_LENGTH,
                          ) -> tuple[np.ndarray, np.ndarray]:  # fmt: skip
    """The numpy reference of :func:`carform_mj.kernels.slip_tyre_forces` for one simulation.

    Args:
        index: the world's robots.
        wheel_body: (N, W) body id of each wheel.
        qpos, qvel: (nq,), (nv,) the state.
        cfrc_ext: (nbody, 6) MuJoCo's external forces; ``[:, 5]`` is the vertical force.
        deflection: (N, W, 2) the carcass deflections before the step [m].
        stiffness, friction: C_S [1/rad] and μ.
        h: the step [s]; ``length``: the relaxation length L [m].

    Returns:
        ``(xfrc, deflection)``: the ``xfrc_applied`` rows (N, W, 6) of the wheel bodies and the new
        deflections (N, W, 2).
    """
    n = index.wheel_geom.shape[0]
    quat = qpos[index.free_qpos[:, None] + np.arange(3, 7)]
    qw, qx, qy, qz = (quat / np.linalg.norm(quat, axis=-1, keepdims=True)).T
    rot = np.stack([
        1 - 2 * (qy * qy + qz * qz), 2 * (qx * qy - qw * qz), 2 * (qx * qz + qw * qy),
        2 * (qx * qy + qw * qz), 1 - 2 * (qx * qx + qz * qz), 2 * (qy * qz - qw * qx),
        2 * (qx * qz - qw * qy), 2 * (qy * qz + qw * qx), 1 - 2 * (qx * qx + qy * qy),
    ], axis=-1).reshape(n, 3, 3)  # fmt: skip
    theta = np.arctan2(2 * (qw * qz + qx * qy), qw * qw + qx * qx - qy * qy - qz * qz)
    omega = np.einsum("nij,nj->ni", rot, qvel[index.free_dof[:, None] + np.arange(3, 6)])
    arm = np.einsum("nij,nwj->nwi", rot, wheel_centres(index))
    v = qvel[index.free_dof[:, None] + np.arange(3)][:, None] + np.cross(omega[:, None], arm)
    knuckles = qpos[index.steer_qpos]
    delta = np.where(index.wheel_steer >= 0, knuckles[:, np.maximum(index.wheel_steer, 0)], 0.0)
    heading = theta[:, None] + delta
    c, s = np.cos(heading), np.sin(heading)
    v_long, v_lat = v[..., 0] * c + v[..., 1] * s, -v[..., 0] * s + v[..., 1] * c
    rim = qvel[index.wheel_dof] * index.wheel_radius[:, None]
    u = relax(deflection, np.stack((rim - v_long, -v_lat), axis=-1), v_long, length, h)
    limit = length / (2.0 * stiffness * kernels.TYRE_MIN_LAMBDA)
    size = np.linalg.norm(u, axis=-1, keepdims=True)
    u = np.where(size > limit, u * limit / np.where(size > 0, size, 1.0), u)
    force = dugoff_force(u / length, cfrc_ext[wheel_body, 5], stiffness, friction)
    fx = force[..., 0] * c - force[..., 1] * s
    fy = force[..., 0] * s + force[..., 1] * c
    height = qpos[index.free_qpos + 2][:, None] + arm[..., 2]
    zero = np.zeros_like(fx)
    return np.stack((fx, fy, zero, height * fy, -height * fx, zero), axis=-1), u


def wheel_centres(index: WorldIndex) -> np.ndarray:
    """The wheel centres in their free joint's frame [m], (N, W, 3): ``wheel_xy`` in the chassis
    plane, moved by ``chassis_offset``."""
    n, w = index.wheel_geom.shape
    return np.concatenate((index.wheel_xy, np.zeros((n, w, 1))), axis=-1) + index.chassis_offset[:, None]


class SlipTyres:
    """The slip tyres of B simulations of one world layout, for :func:`kernels.slip_tyre_forces`.

    Addresses come from the first index (every simulation's must be the same); geometry is stacked
    per simulation, the stiffness and friction are per simulation, and :attr:`deflection`
    ``(B, N, W, 2)`` is the tyres' state, zero at the start.
    """

    def __init__(self, models: Sequence[mujoco.MjModel], indices: Sequence[WorldIndex],
                 stiffness: Sequence[float], friction: Sequence[float], timestep: float) -> None:  # fmt: skip
        ix = indices[0]
        self.index = ix
        self.wheel_body = np.ascontiguousarray(models[0].geom_bodyid[ix.wheel_geom])
        self.wheel_xyz = np.ascontiguousarray(np.stack([wheel_centres(i) for i in indices]))
        self.radius = np.ascontiguousarray(np.stack([i.wheel_radius for i in indices]))
        self.stiffness = np.array(stiffness, dtype=np.float64)
        self.friction = np.array(friction, dtype=np.float64)
        self.timestep = float(timestep)
        self.deflection = np.zeros((len(indices), *ix.wheel_geom.shape, 2))
        # The kernel's bundles as plain tuples: it runs every physics step, and numba's dispatcher
        # reads a named tuple's class and field names at every call (kernels/bundles.py).
        self._index = tuple(kernels.mj_index(ix))
        self._table = tuple(kernels.TyreTable(self.wheel_body, self.wheel_xyz, self.radius, self.stiffness,
                                              self.friction, RELAXATION_LENGTH, self.timestep))  # fmt: skip

    @property
    def kernel_args(self) -> tuple[tuple, tuple, np.ndarray]:
        """``(index, table, deflection)``: what :func:`carform_mj.kernels.slip_tyre_forces` takes after
        the state arrays, for a caller that fuses it with other per-step work (the deflection is
        live: the kernel advances it)."""
        return self._index, self._table, self.deflection

    def apply(self, active: np.ndarray, qpos: np.ndarray, qvel: np.ndarray, cfrc_ext: np.ndarray,
              xfrc: np.ndarray) -> None:  # fmt: skip
        """Advance the deflections by one step and write the tyre forces into ``xfrc`` (B, nbody, 6),
        from the live ``qpos`` (B, nq), ``qvel`` (B, nv) and ``cfrc_ext`` (B, nbody, 6)."""
        kernels.slip_tyre_forces(active, qpos, qvel, cfrc_ext, xfrc, self._index, self._table,
                                 self.deflection)  # fmt: skip
