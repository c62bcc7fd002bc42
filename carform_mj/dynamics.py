"""The actuated backend's dynamic body: the car as a planar rigid body on slip tyres.

With ``[physics] tyre = "slip"`` the actuated backend (:mod:`carform_mj.backends.actuated`) drops
eq. (2)'s rolling constraint: its car is the MuJoCo car's planar rigid body, and the slip tyre of
:mod:`carform_mj.tyres` (Dugoff's force on a relaxed carcass deflection, the same compiled step,
:func:`carform_mj.kernels.tyre_deflection` and :func:`~carform_mj.kernels.dugoff`) carries it. So it
can side-slip, yaw on its own, spin a wheel and slide, which the rolling body cannot
(docs/actuated-backend.md, "The dynamic body").

Per robot (chassis frame: origin at the rear-axle midpoint, x forward; c the centre of mass):

==========================  =======================================================================
state (columns ``X_*``)     pose (x, y, θ) of the origin, β, β̇ as the rolling body; the centre of
                            mass's velocity (u, w) [m/s] and the yaw rate r [rad/s]; the last
                            step's load-transfer acceleration (a_x, a_y) [m/s²] (the loads row);
                            per wheel its spin ω
                            [rad/s] and carcass deflection (u_long, u_lat) [m]
rigid body                  ``M·(u̇ − r·w) = ΣF_x``, ``M·(ẇ + r·u) = ΣF_y``, ``I_z·ṙ = Σ (p_w − c) × F_w``
wheel spin                  ``J_w·ω̇ = clip(kv·(ω* − ω), ±τ_max) − d_w·ω − r_w·F_long``
loads                       ``Fz = Fz⁰ − M·h_c·(P_x·a_x + P_y·a_y)``, clipped at 0: static loads and
                            the quasi-static transfer of the last step's moments, ``a`` the forces'
                            acceleration of c with each contact force scaled by ``1 − z_box/h_c``
                            (it acts at the box centre's height z_box, not at the floor), plus the
                            wheels' spin momentum change ``Σ J_w·ω̇_w·(cos δ_w, sin δ_w)/(M·h_c)``
steering                    the position servo on J_s, as the rolling body
chassis contacts            where two chassis boxes overlap by δ (separating axes), at the corners
                            of either box inside the other: MuJoCo's soft contact, the forces that
                            minimise ``½·fᵀ·(A + R)·f + fᵀ·(J·a₀ − a_ref)`` within the friction
                            cones, with the chassis geom's solref, solimp and μ, the model's
                            impratio and the bodies' ``body_invweight0`` (:func:`contact_problems`);
                            none with ``[physics] car_contacts = false``
==========================  =======================================================================

Each step of ``sim.dt`` first advances the tyres (deflections, forces) and the chassis contacts
(held over the step, as MuJoCo holds ``xfrc_applied``) and then integrates the rest by RK4. The
pairs that could touch are listed once per control period
(:func:`carform_mj.kernels.contact_pairs`). The constants (:class:`Body`) come from the compiled
one-car MuJoCo model: M and c are the chassis subtree's mass and centre, I_z the yaw entry of
MuJoCo's joint-space inertia about c, h_c the centre's height, J_w and d_w each rolling joint's
inertia (with armature) and damping. The load map ``(Fz⁰, P)`` is the least-norm split of the weight
and of the transfer moments over the wheels: exact for the three-wheeled car, and for the
four-wheeled one it leaves out the diagonal (warp) mode that a rigid chassis does not fix.

Not modelled: roll and pitch (the loads follow the forces at once, and a contact force does not
lift a car), the steering's reaction to yaw and the tyres' aligning torque, and
wheel lift beyond a zero load (the car never tips).

:func:`tyre_step`, :func:`contact_forces` and :func:`body_rates` are the numpy references of
:func:`carform_mj.kernels.dynamic_tyres`, :func:`~carform_mj.kernels.chassis_contacts` and
:func:`~carform_mj.kernels.dynamic_rates`.
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Sequence
from dataclasses import dataclass

import mujoco
import numpy as np

from carform_mj import kernels, mujoco_car, tyres, world
from carform_mj.vehicle import GRAVITY, Vehicle

RELAXATION_LENGTH = tyres.RELAXATION_LENGTH
"""[m] the tyres' relaxation length, the slip tyre's in MuJoCo."""
MAX_STEP = 0.002
"""[s] the longest ``sim.dt`` of the dynamic body: the MuJoCo timestep its tyres are designed for. A
wheel's spin against its carcass spring (μ·C_S·Fz·r²/L on J_w) rings at ~160 rad/s at a 2.1 kN
load, and the tyre forces are held over each step (:func:`tyre_step`), which stays stable for
ω·h < 2."""


@dataclass(frozen=True, eq=False)
class Body:
    """Every robot's rigid body and wheels, ``(N,)`` unless noted (W wheels per robot).

    Attributes:
        mass: M [kg], the car's whole mass (chassis, knuckles, wheels).
        yaw_inertia: I_z [kg·m²] about the centre of mass.
        cg: ``(N, 2)`` the centre of mass in the chassis frame [m]; cg_height: its height [m].
        spin_inertia, spin_damping: ``(N, W)`` each rolling joint's inertia [kg·m²] (with its
            armature) and damping [N·m·s/rad].
        load_map: ``(N, W, 3)`` each wheel's load ``Fz = load_map·(1, a_x, a_y)`` [N, N·s²/m]: its
            static load and its change with the centre of mass's acceleration (chassis frame).
        box: ``(N, 3)`` the chassis collision box's centre x, half length and half width [m]
            (``chassis_collision``, the footprint of :func:`carform_mj.carmodel.footprint`).
        box_friction: its sliding friction; box_solref: ``(N, 2)`` its MuJoCo ``solref``
            (time constant [s], damping ratio); box_solimp: ``(N, 5)`` its ``solimp``.
        invweight: the chassis body's translational inverse weight [1/kg] (MuJoCo's
            ``body_invweight0``, which scales the contact's regulariser R).
        impratio: the model's ``opt.impratio``, the ratio of the contact's normal to frictional R.
        box_height: the collision box centre's height above the floor [m] (at home), where the
            contact forces act.
    """

    mass: np.ndarray
    yaw_inertia: np.ndarray
    cg: np.ndarray
    cg_height: np.ndarray
    spin_inertia: np.ndarray
    spin_damping: np.ndarray
    load_map: np.ndarray
    box: np.ndarray
    box_friction: np.ndarray
    box_solref: np.ndarray
    box_solimp: np.ndarray
    invweight: np.ndarray
    impratio: np.ndarray
    box_height: np.ndarray

    @classmethod
    def from_model(cls, model: mujoco.MjModel, index: world.WorldIndex) -> Body:
        """Read the bodies of ``index``'s robots from ``model`` at its home keyframe (level, at rest)."""
        data = mujoco.MjData(model)
        world.reset_home(model, data)
        mujoco.mj_forward(model, data)
        full = np.zeros((model.nv, model.nv))
        mujoco.mj_fullM(model, data, full)
        n = index.num_robots
        mass, yaw, height = np.empty(n), np.empty(n), np.empty(n)
        cg = np.empty((n, 2))
        for i in range(n):
            chassis = index.chassis_body[i]
            a = index.free_qpos[i]
            origin, quat = data.qpos[a : a + 3], data.qpos[a + 3 : a + 7]
            rot = np.empty(9)
            mujoco.mju_quat2Mat(rot, quat)
            offset = rot.reshape(3, 3).T @ (data.subtree_com[chassis] - origin)
            mass[i] = model.body_subtreemass[chassis]
            cg[i] = offset[:2]
            height[i] = data.subtree_com[chassis][2]
            d = index.free_dof[i] + 5  # the free joint's yaw rate (body frame; the car stands level)
            yaw[i] = full[d, d] - mass[i] * (cg[i] @ cg[i])  # about the origin's z, then about c's
        dof = index.wheel_dof
        spin = full[dof, dof]
        geom = index.chassis_geom
        box = np.stack([model.geom_pos[geom, 0], model.geom_size[geom, 0], model.geom_size[geom, 1]], axis=-1)
        return cls(mass=mass, yaw_inertia=yaw, cg=cg, cg_height=height, spin_inertia=spin,
                   spin_damping=model.dof_damping[dof].copy(),
                   load_map=load_map(index.wheel_xy, cg, height, mass), box=box,
                   box_friction=model.geom_friction[geom, 0].copy(),
                   box_solref=model.geom_solref[geom].copy(), box_solimp=model.geom_solimp[geom].copy(),
                   invweight=model.body_invweight0[index.chassis_body, 0].copy(),
                   impratio=np.full(n, model.opt.impratio),
                   box_height=data.geom_xpos[geom, 2].copy())  # fmt: skip

    @classmethod
    def of_vehicles(cls, vehicles: Sequence[Vehicle]) -> Body:
        """The bodies of robots ``vehicles``, each from a one-car world of its own parameters (cached)."""
        parts = [vehicle_body(v) for v in vehicles]
        fields = dataclasses.fields(cls)
        return cls(**{f.name: np.concatenate([getattr(p, f.name) for p in parts]) for f in fields})


@functools.lru_cache(maxsize=64)
def vehicle_body(vehicle: Vehicle) -> Body:
    """The (1-robot) :class:`Body` of ``vehicle``, from its one-car world (cached)."""
    return Body.from_model(*mujoco_car.vehicle_world((vehicle,)))


def load_map(wheel_xy: np.ndarray, cg: np.ndarray, height: np.ndarray, mass: np.ndarray) -> np.ndarray:
    """``(N, W, 3)`` each wheel's load as ``load_map·(1, a_x, a_y)`` [N].

    The loads balance the weight and the moments of the inertial force ``−M·a`` at the centre of
    mass, ``h`` above the floor: ``ΣFz = M·g``, ``Σ Fz·(x_w − c_x) = −M·h·a_x``,
    ``Σ Fz·(y_w − c_y) = −M·h·a_y``; the least-norm solution (exact for three wheels).

    Args:
        wheel_xy: ``(N, W, 2)`` wheel centres [m]; cg: ``(N, 2)`` the centre of mass [m];
        height: ``(N,)`` its height [m]; mass: ``(N,)`` [kg].
    """
    rel = wheel_xy - cg[:, None, :]
    rows = np.concatenate([np.ones((*rel.shape[:2], 1)), rel], axis=-1).transpose(0, 2, 1)  # (N, 3, W)
    split = np.linalg.pinv(rows)  # (N, W, 3): the least-norm loads per unit of each balance
    scale = np.stack([mass * GRAVITY, -mass * height, -mass * height], axis=-1)  # (N, 3)
    return split * scale[:, None, :]


def dyn_table(bodies: Sequence[Body], stiffness: Sequence[float], friction: Sequence[float],
              contacts: Sequence[bool] | None = None) -> np.ndarray:  # fmt: skip
    """The ``(NUM_DYN, B, N)`` table of B batch entries' bodies and tyres (rows ``kernels.D_*``):
    ``stiffness`` C_S [1/rad], ``friction`` μ and ``contacts`` (``[physics] car_contacts``; default
    all) per entry."""
    n = len(bodies[0].mass)
    out = np.zeros((kernels.NUM_DYN, len(bodies), n))
    for b, body in enumerate(bodies):
        out[kernels.D_MASS, b] = body.mass
        out[kernels.D_YAW_INERTIA, b] = body.yaw_inertia
        out[kernels.D_CG_X, b], out[kernels.D_CG_Y, b] = body.cg[:, 0], body.cg[:, 1]
        out[kernels.D_CG_HEIGHT, b] = body.cg_height
        out[kernels.D_STIFFNESS, b] = stiffness[b]
        out[kernels.D_FRICTION, b] = friction[b]
        out[kernels.D_BOX_X, b], out[kernels.D_BOX_HALF_LENGTH, b] = body.box[:, 0], body.box[:, 1]
        out[kernels.D_BOX_HALF_WIDTH, b] = body.box[:, 2]
        out[kernels.D_BOX_FRICTION, b] = body.box_friction
        out[kernels.D_BOX_TIMECONST, b], out[kernels.D_BOX_DAMPRATIO, b] = body.box_solref.T
        out[kernels.D_CONTACTS, b] = 1.0 if contacts is None or contacts[b] else 0.0
        out[kernels.D_IMP_MIN : kernels.D_IMP_POWER + 1, b] = body.box_solimp.T
        out[kernels.D_IMPRATIO, b] = body.impratio
        out[kernels.D_INVWEIGHT, b] = body.invweight
        out[kernels.D_BOX_HEIGHT, b] = body.box_height
    return out


def state_size(num_wheels: int) -> int:
    """The dynamic body's state columns per robot: ``DYN_BASE`` and three per wheel."""
    return kernels.DYN_BASE + 3 * num_wheels


def initial_state(poses: np.ndarray, num_wheels: int) -> np.ndarray:
    """``(..., N, state_size)``: at ``poses`` (..., N, 4) (x, y, θ, β), at rest, tyres relaxed."""
    x = np.zeros((*poses.shape[:-1], state_size(num_wheels)))
    x[..., :4] = poses
    return x


def tyre_step(body: Body, act: mujoco_car.Actuators, x: np.ndarray, stiffness: float, friction: float,
              h: float) -> tuple[np.ndarray, np.ndarray]:  # fmt: skip
    """The tyres of one step, the numpy reference of :func:`carform_mj.kernels.dynamic_tyres`.

    Args:
        body, act: the N robots' bodies and actuators.
        x: ``(N, state_size)`` the state before the step.
        stiffness, friction: C_S [1/rad] and μ; h: the step [s].

    Returns:
        ``(x, force)``: the state with the new deflections and acceleration, and the forces
        ``(N, W, 3)`` (F_x, F_y in the chassis frame, F_long along the wheel) [N].
    """
    x = np.array(x, dtype=np.float64)
    nw = act.wheel_xy.shape[1]
    u, w, r = x[:, kernels.X_U, None], x[:, kernels.X_W, None], x[:, kernels.X_R, None]
    rel = act.wheel_xy - body.cg[:, None, :]
    vx, vy = u - r * rel[..., 1], w + r * rel[..., 0]
    delta = mujoco_car.knuckle_angles(act, x[:, kernels.X_BETA])
    c, s = np.cos(delta), np.sin(delta)
    v_long, v_lat = vx * c + vy * s, -vx * s + vy * c
    spin = x[:, kernels.X_SPIN : kernels.X_SPIN + nw]
    deflection = np.stack([x[:, kernels.X_SPIN + nw : kernels.X_SPIN + 2 * nw],
                           x[:, kernels.X_SPIN + 2 * nw : kernels.X_SPIN + 3 * nw]], axis=-1)  # fmt: skip
    slip = np.stack([spin * act.wheel_radius[:, None] - v_long, -v_lat], axis=-1)
    deflection = tyres.relax(deflection, slip, v_long, RELAXATION_LENGTH, h)
    limit = RELAXATION_LENGTH / (2.0 * stiffness * kernels.TYRE_MIN_LAMBDA)
    size = np.linalg.norm(deflection, axis=-1, keepdims=True)
    deflection = np.where(size > limit, deflection * limit / np.where(size > 0, size, 1.0), deflection)
    accel = np.stack([np.ones(len(x)), x[:, kernels.X_AX], x[:, kernels.X_AY]], axis=-1)
    load = np.maximum(np.einsum("nwk,nk->nw", body.load_map, accel), 0.0)
    f = tyres.dugoff_force(deflection / RELAXATION_LENGTH, load, stiffness, friction)
    fx, fy = f[..., 0] * c - f[..., 1] * s, f[..., 0] * s + f[..., 1] * c
    x[:, kernels.X_SPIN + nw : kernels.X_SPIN + 2 * nw] = deflection[..., 0]
    x[:, kernels.X_SPIN + 2 * nw : kernels.X_SPIN + 3 * nw] = deflection[..., 1]
    x[:, kernels.X_AX] = fx.sum(axis=1) / body.mass
    x[:, kernels.X_AY] = fy.sum(axis=1) / body.mass
    return x, np.stack([fx, fy, f[..., 0]], axis=-1)


def _box(body: Body, x: np.ndarray, i: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Robot ``i``'s box: centre (2,), axes (2, 2) (rows: along, across), half extents (2,)."""
    c, s = np.cos(x[i, kernels.X_THETA]), np.sin(x[i, kernels.X_THETA])
    axes = np.array([[c, s], [-s, c]])
    return x[i, :2] + body.box[i, 0] * axes[0], axes, body.box[i, 1:]


def _relative(
    body: Body, x: np.ndarray, i: int, j: int, p: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Robot j's velocity relative to robot i's at the point ``p`` (world frame), and the lever
    arms from their centres of mass to it."""
    ga, gb = (x[k, :2] + body.cg[k] @ _box(body, x, k)[1] for k in (i, j))
    ra, rb = p - ga, p - gb

    def velocity(k: int, r: np.ndarray) -> np.ndarray:
        c, s = np.cos(x[k, kernels.X_THETA]), np.sin(x[k, kernels.X_THETA])
        u, w, yaw = x[k, kernels.X_U], x[k, kernels.X_W], x[k, kernels.X_R]
        return np.array([c * u - s * w - yaw * r[1], s * u + c * w + yaw * r[0]])

    return velocity(j, rb) - velocity(i, ra), ra, rb


def _impedance(body: Body, i: int, depth: float) -> float:
    """MuJoCo's impedance of robot ``i``'s chassis contact at penetration ``depth`` [m] (its solimp)."""
    d0, d1, width, mid, power = body.box_solimp[i]
    if d0 == d1 or width <= 0 or depth >= width:
        return float(d1)
    x = depth / width
    y = x**power / mid ** (power - 1) if x <= mid else 1 - (1 - x) ** power / (1 - mid) ** (power - 1)
    return float(d0 + y * (d1 - d0))


@dataclass(frozen=True)
class ContactProblem:
    """One overlapping pair's contact problem: minimise ``½·fᵀ·H·f + fᵀ·q`` over ``f`` (K, 2) (per
    point its normal and tangential force [N]) subject to ``|f_t| ≤ mu·f_n``.

    Attributes:
        i, j: the robots (the force acts on j, its opposite on i); points: ``(K, 2)`` world [m].
        normal: (2,) from i towards j; tangent: (2,) the normal turned by +90°.
        hess: ``(2K, 2K)`` H = A + R [1/kg]; q: ``(2K,)`` J·a₀ − a_ref [m/s²]; mu: the friction.
    """

    i: int
    j: int
    points: np.ndarray
    normal: np.ndarray
    tangent: np.ndarray
    hess: np.ndarray
    q: np.ndarray
    mu: float


def contact_problems(body: Body, x: np.ndarray, h: float, tyre_force: np.ndarray,
                     wheel_xy: np.ndarray) -> list[ContactProblem]:  # fmt: skip
    """The contact problem of every overlapping pair of robots (no candidate list), as
    :func:`carform_mj.kernels.chassis_contacts` sets it up: ``tyre_force`` (N, W, 3) the step's tyre
    forces (chassis frame) at ``wheel_xy`` (N, W, 2), which give the bodies' accelerations a₀."""
    n = len(x)
    c, s = np.cos(x[:, kernels.X_THETA]), np.sin(x[:, kernels.X_THETA])
    total = tyre_force[..., :2].sum(axis=1)
    arm = wheel_xy - body.cg[:, None, :]
    moment = (arm[..., 0] * tyre_force[..., 1] - arm[..., 1] * tyre_force[..., 0]).sum(axis=1)
    world_total = np.stack([c * total[:, 0] - s * total[:, 1], s * total[:, 0] + c * total[:, 1]], -1)
    accel = np.concatenate([world_total / body.mass[:, None], (moment / body.yaw_inertia)[:, None]], -1)
    corners = np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]], dtype=np.float64)
    out = []
    for i in range(n):
        for j in range(i + 1, n):
            (ca, axa, ha), (cb, axb, hb) = _box(body, x, i), _box(body, x, j)
            best, normal = np.inf, None
            for u in (*axa, *axb):
                ra, rb = np.abs(axa @ u) @ ha, np.abs(axb @ u) @ hb
                d = (cb - ca) @ u
                overlap = ra + rb - abs(d)
                if overlap <= 0:
                    best = None
                    break
                if overlap < best:
                    best, normal = overlap, (u if d >= 0 else -u)
            if best is None:
                continue
            pb = cb + (corners * hb) @ axb  # (4, 2) world corners
            pa = ca + (corners * ha) @ axa
            points = []  # in the kernel's order: B's corner k, then A's
            for qb, qa in zip(pb, pa, strict=True):
                points += [qb] if (np.abs(axa @ (qb - ca)) <= ha).all() else []
                points += [qa] if (np.abs(axb @ (qa - cb)) <= hb).all() else []
            points = np.array(points or [0.5 * (ca + cb)])
            tangent = np.array([-normal[1], normal[0]])
            tau, zeta = max(body.box_solref[i, 0], 2 * h), body.box_solref[i, 1]
            d_max, imp = body.box_solimp[i, 1], _impedance(body, i, best)
            stiff, damp = 1 / (d_max * tau * zeta) ** 2, 2 / (d_max * tau)
            reg_n = (1 - imp) / imp * (body.invweight[i] + body.invweight[j])
            jac, q = [], []
            for p in points:
                v, ra, rb = _relative(body, x, i, j, p)
                for k, direction in enumerate((normal, tangent)):
                    cross_a = ra[0] * direction[1] - ra[1] * direction[0]
                    cross_b = rb[0] * direction[1] - rb[1] * direction[0]
                    row = np.array([*(-direction), -cross_a, *direction, cross_b])
                    jac.append(row)
                    a0 = row[:3] @ accel[i] + row[3:] @ accel[j]
                    q.append(a0 + damp * (v @ direction) - (stiff * imp * best if k == 0 else 0.0))
            jac = np.array(jac)
            inv_mass = np.array([1 / body.mass[i], 1 / body.mass[i], 1 / body.yaw_inertia[i],
                                 1 / body.mass[j], 1 / body.mass[j], 1 / body.yaw_inertia[j]])  # fmt: skip
            reg = np.tile([reg_n, reg_n / body.impratio[i]], len(points))
            hess = (jac * inv_mass) @ jac.T + np.diag(reg)
            mu = float(max(body.box_friction[i], body.box_friction[j]))
            out.append(ContactProblem(i, j, points, normal, tangent, hess, np.array(q), mu))
    return out


def solve_contact(problem: ContactProblem) -> np.ndarray:
    """``(K, 2)`` the minimiser of ``problem``: each planar cone is the hull of its edges
    ``(1, ±μ)``, so ``f = E·λ`` with ``λ ≥ 0`` and the problem is the nonnegative least-squares
    problem ``min |Lᵀ·λ + L⁻¹·Eᵀ·q|`` (``L·Lᵀ = Eᵀ·H·E``), solved by scipy's NNLS: the numpy
    reference of :func:`carform_mj.kernels.nonnegative_qp` in
    :func:`carform_mj.kernels.chassis_contacts`."""
    from scipy.optimize import nnls

    k = len(problem.points)
    edges = np.kron(np.eye(k), np.array([[1.0, 1.0], [problem.mu, -problem.mu]]))
    gram, lin = edges.T @ problem.hess @ edges, edges.T @ problem.q
    chol = np.linalg.cholesky(gram)
    lam, _ = nnls(chol.T, -np.linalg.solve(chol, lin), maxiter=50 * len(lin))
    return (edges @ lam).reshape(k, 2)


def contact_forces(body: Body, x: np.ndarray, h: float, tyre_force: np.ndarray, wheel_xy: np.ndarray,
                   contacts: bool = True) -> np.ndarray:  # fmt: skip
    """``(N, 3)`` every robot's chassis contact force ``(F_x, F_y)`` [N] (its chassis frame) and
    moment [N·m] about its centre of mass for a step of ``h`` [s] with the step's ``tyre_force``
    (N, W, 3) at ``wheel_xy`` (N, W, 2): the numpy reference of
    :func:`carform_mj.kernels.chassis_contacts` (:func:`contact_problems`, :func:`solve_contact`);
    zero without ``contacts``."""
    out = np.zeros((len(x), 3))
    if not contacts:
        return out
    for problem in contact_problems(body, x, h, tyre_force, wheel_xy):
        i, j = problem.i, problem.j
        for p, (fn, ft) in zip(problem.points, solve_contact(problem), strict=True):
            f = fn * problem.normal + ft * problem.tangent  # on j
            _, ra, rb = _relative(body, x, i, j, p)
            for k, r, sign in ((j, rb, 1.0), (i, ra, -1.0)):
                out[k, :2] += sign * (_box(body, x, k)[1] @ f)
                out[k, 2] += sign * (r[0] * f[1] - r[1] * f[0])
    return out


def body_rates(body: Body, act: mujoco_car.Actuators, x: np.ndarray, force: np.ndarray, steer_cmd: np.ndarray,
               wheel_cmd: np.ndarray, contact: np.ndarray | None = None) -> np.ndarray:  # fmt: skip
    """The dynamic body's rates under held forces, the numpy reference of
    :func:`carform_mj.kernels.dynamic_rates`.

    Args:
        body, act: the N robots' bodies and actuators.
        x: ``(N, state_size)`` the state; force: ``(N, W, 3)`` the step's tyre forces (:func:`tyre_step`).
        steer_cmd: ``(N,)`` held steering targets [rad]; wheel_cmd: ``(N, W)`` wheel-rate targets [rad/s].
        contact: ``(N, 3)`` the step's chassis contact forces (:func:`contact_forces`); ``None``: none.

    Returns:
        ``(N, state_size)`` the time derivative of ``x`` (0 for the deflections and the acceleration).
    """
    nw = act.wheel_xy.shape[1]
    th, beta, beta_rate = x[:, kernels.X_THETA], x[:, kernels.X_BETA], x[:, kernels.X_BETA_RATE]
    u, w, r = x[:, kernels.X_U], x[:, kernels.X_W], x[:, kernels.X_R]
    cx, cy = body.cg[:, 0], body.cg[:, 1]
    vx, vy = u + r * cy, w - r * cx
    out = np.zeros_like(x)
    out[:, kernels.X_X] = vx * np.cos(th) - vy * np.sin(th)
    out[:, kernels.X_Y] = vx * np.sin(th) + vy * np.cos(th)
    out[:, kernels.X_THETA] = r
    out[:, kernels.X_BETA] = beta_rate
    torque = np.clip(act.steer_kp * (steer_cmd - beta) - act.steer_kv * beta_rate, -act.steer_force,
                     act.steer_force)  # fmt: skip
    out[:, kernels.X_BETA_RATE] = torque / act.steer_inertia
    fx, fy = force[..., 0], force[..., 1]
    rel = act.wheel_xy - body.cg[:, None, :]
    extra = np.zeros((len(x), 3)) if contact is None else contact
    out[:, kernels.X_U] = (extra[:, 0] + fx.sum(axis=1)) / body.mass + r * w
    out[:, kernels.X_W] = (extra[:, 1] + fy.sum(axis=1)) / body.mass - r * u
    out[:, kernels.X_R] = (extra[:, 2] + (rel[..., 0] * fy - rel[..., 1] * fx).sum(axis=1)) / body.yaw_inertia
    spin = x[:, kernels.X_SPIN : kernels.X_SPIN + nw]
    drive = np.clip(act.wheel_kv * (wheel_cmd - spin), -act.wheel_force, act.wheel_force)
    torque = drive - body.spin_damping * spin - act.wheel_radius[:, None] * force[..., 2]
    out[:, kernels.X_SPIN : kernels.X_SPIN + nw] = torque / body.spin_inertia
    return out


def step(body: Body, act: mujoco_car.Actuators, x: np.ndarray, steer_cmd: np.ndarray, wheel_cmd: np.ndarray,
         stiffness: float, friction: float, h: float, contacts: bool = True) -> np.ndarray:  # fmt: skip
    """One step of ``h`` [s] in numpy, the reference of :func:`carform_mj.kernels.dynamic_step`:
    :func:`tyre_step` and :func:`contact_forces` (added to the stored acceleration at the box's
    height), then RK4 of :func:`body_rates` under their forces, then the wheels' spin momentum
    change added to the stored acceleration."""
    x, force = tyre_step(body, act, x, stiffness, friction, h)
    contact = contact_forces(body, x, h, force, act.wheel_xy, contacts)
    lever = (1.0 - body.box_height / body.cg_height) / body.mass  # the force acts at the box's height
    x[:, kernels.X_AX] += contact[:, 0] * lever
    x[:, kernels.X_AY] += contact[:, 1] * lever
    k1 = body_rates(body, act, x, force, steer_cmd, wheel_cmd, contact)
    k2 = body_rates(body, act, x + 0.5 * h * k1, force, steer_cmd, wheel_cmd, contact)
    k3 = body_rates(body, act, x + 0.5 * h * k2, force, steer_cmd, wheel_cmd, contact)
    k4 = body_rates(body, act, x + h * k3, force, steer_cmd, wheel_cmd, contact)
    rate = (k1 + 2.0 * k2 + 2.0 * k3 + k4) / 6.0
    x = x + h * rate
    nw = act.wheel_xy.shape[1]
    spin_rate = rate[:, kernels.X_SPIN : kernels.X_SPIN + nw]
    x[:, kernels.X_AX : kernels.X_AY + 1] = transfer_acceleration(
        body, act, x[:, kernels.X_AX : kernels.X_AY + 1], spin_rate, x[:, kernels.X_BETA]
    )
    return x


def transfer_acceleration(body: Body, act: mujoco_car.Actuators, accel: np.ndarray, spin_rate: np.ndarray,
                          beta: np.ndarray) -> np.ndarray:  # fmt: skip
    """``(N, 2)`` the acceleration [m/s²] whose quasi-static transfer the loads carry (the input of
    :attr:`Body.load_map`): ``accel`` (N, 2), the centre of mass's acceleration by the forces
    (chassis frame; a chassis contact's already scaled to its height), plus the wheels' spin
    momentum change ``Σ J_w·ω̇_w·(cos δ_w, sin δ_w)/(M·h_c)``: a wheel spinning up by ``spin_rate``
    ω̇_w (N, W) [rad/s²] takes the moment ``J_w·ω̇_w`` about its axle (knuckle angle δ_w at the
    steering angles ``beta`` (N,)) from the chassis, and its wheels' loads balance it."""
    delta = mujoco_car.knuckle_angles(act, beta)
    torque = body.spin_inertia * spin_rate / (body.mass * body.cg_height)[:, None]
    moment = np.stack([(torque * np.cos(delta)).sum(axis=-1), (torque * np.sin(delta)).sum(axis=-1)], -1)
    return accel + moment
