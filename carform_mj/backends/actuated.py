"""Actuated backend: the ideal car of eq. (2) behind the MuJoCo cars' actuators, compiled with numba.

Between the ideal closed loop (:mod:`carform_mj.backends.kinematic`) and MuJoCo
(:mod:`carform_mj.backends.physics`): the car moves by eq. (2), without slip, but with the actual
steering angle and speed its servos reach, and under the physics backend's control schedule.

* **The law as in physics.** Every ``physics.control_dt`` the law of
  :func:`carform_mj.mujoco_car.physical_controller` (the same controller the physics backend
  builds) runs through :func:`carform_mj.kernels.control_step`, the same compiled step, on the
  model's state read as the physics backend reads MuJoCo's (pose, α, and v for the
  saturation-aware law); its anti-windup state advances by the same explicit-Euler period.
* **The servo targets as in physics.** The steering target moves by at most
  ``max_steer_rate·control_dt``; every wheel gets its no-slip rate at the current β, v scaled
  down so that no driven wheel exceeds its speed limit (:func:`carform_mj.kernels.actuated_targets`,
  :func:`~carform_mj.kernels.servo_targets`'s rules). The targets are held over the period (the
  zero-order hold).
* **The actuators.** Between periods RK4 at ``sim.dt`` integrates the steering position servo on
  the steering inertia and the wheel velocity servos, torque-limited, on the rolling inertia
  (:func:`carform_mj.kernels.actuated_rates`), with the constants of :class:`carform_mj.mujoco_car.Actuators`:
  the servos and limits read from the compiled MJCF, the inertias identified in MuJoCo
  (``carform identify``, models/README.md).
* **The body.** With the slip tyre (``[physics] tyre = "slip"``, the default), the dynamic body:
  the MuJoCo car's planar rigid body on the same slip tyre (:mod:`carform_mj.dynamics`: side slip,
  yaw, every wheel's spin, Dugoff's forces on relaxed deflections, chassis contacts unless
  ``car_contacts = false``; :func:`carform_mj.kernels.dynamic_step`), state ``(B, N, 10 + 3W)``.
  With ``tyre = "contact"``, eq. (2)'s rolling body, as above. The law, the targets and the
  servos are the same for both.

The state per robot (rolling body) is (x, y, θ, β, β̇, v); the law's anti-windup state and the held targets
travel beside it. Batches: ``(B, N, 6)``, one kernel call per segment of control periods, each
entry on numba's thread pool and bitwise equal to its single run. The constants come from a
compiled one-car MuJoCo model of each distinct robot (cached), so this backend imports MuJoCo but
never steps it. See ``docs/actuated-backend.md``.
"""

from __future__ import annotations

import functools
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from carform_mj import dynamics, estimates, kernels, mujoco_car, world
from carform_mj.backends import law_key, network_key, numba_threads
from carform_mj.network import is_ideal
from carform_mj.rollout import DivergenceError, Rollout, make_rollout
from carform_mj.scenario import WORLD_LIMIT, Scenario
from carform_mj.validation import is_multiple
from carform_mj.vehicle import Vehicle

NAME = "actuated"
MUJOCO_CARS = True  # the MuJoCo cars' servos, limits and inertias, read from their compiled MJCF
PACKAGES = ("mujoco",)  # its constants come from MuJoCo's compile
COST = estimates.Cost(NAME, "sim.dt", 1.5e-7, edges=True, sample_bytes=640, batch_bytes=(6 * 4 + 40) * 8)
"""The kinematic RK4's time per step and robot-or-edge, which the actuated step's matches within
a factor 1.6 on 3 and 30 robots (measured: docs/notes/2026-12-24-house-speed.md), and the physics
backend's memory per robot and recorded sample, in a run and in a batch."""
_BLOCK = 1024  # control periods per kernel call: m(t), ṁ(t) are tabulated per block


@functools.lru_cache(maxsize=16)
def body(vehicles: tuple[Vehicle, ...]) -> dynamics.Body:
    """The :class:`~carform_mj.dynamics.Body` of ``vehicles`` (cached, as :func:`plant`)."""
    return dynamics.Body.of_vehicles(vehicles)


@functools.lru_cache(maxsize=16)
def plant(vehicles: tuple[Vehicle, ...]) -> mujoco_car.Actuators:
    """The :class:`~carform_mj.mujoco_car.Actuators` of ``vehicles`` (cached: a sweep's scenarios
    share their robots)."""
    return mujoco_car.Actuators.of_vehicles(vehicles)


def check(scenario: Scenario, prefix: str = "") -> None:
    """What this backend cannot run, as a ``ValueError`` that starts with the key.

    Raises:
        ValueError: for a non-ideal ``[network]``, a ``physics.control_dt`` or ``sim.record_dt``
            off the ``sim.dt`` grid, or, with the slip tyre, a ``sim.dt`` above
            :data:`carform_mj.dynamics.MAX_STEP`.
    """
    if scenario.control.open_loop:
        raise ValueError(f"{prefix}control.mode: open_loop is not available on the actuated backend; use "
                         "--backend kinematic or physics")  # fmt: skip
    if not is_ideal([scenario.network]):
        raise ValueError(f"{prefix}network: the actuated backend runs the ideal network only; remove the "
                         "[network] table or use --backend kinematic or physics")  # fmt: skip
    if scenario.physics.tyre == "slip" and scenario.sim.dt > dynamics.MAX_STEP + 1e-12:
        raise ValueError(f"{prefix}sim.dt: {scenario.sim.dt} s is too long for the actuated backend's "
                         f"dynamic body (physics.tyre = \"slip\"): its tyres need sim.dt <= "
                         f"{dynamics.MAX_STEP} s; lower sim.dt")  # fmt: skip
    if not is_multiple(scenario.physics.control_dt, scenario.sim.dt):
        raise ValueError(f"{prefix}physics.control_dt: {scenario.physics.control_dt} s must be a whole "
                         f"multiple of sim.dt = {scenario.sim.dt} s (the actuated step)")  # fmt: skip


def preflight(scenario: Scenario) -> list[str]:
    """What makes a run unsafe to start: nothing; what this backend cannot run is refused by
    :func:`check` (e.g. a ``sim.dt`` too long for the dynamic body's tyres). Its law runs once per
    ``physics.control_dt``, outside the RK4 step whose stability
    :func:`carform_mj.estimates.rk4_bound` bounds on the kinematic backend."""
    return []


def batch_key(scenario: Scenario) -> tuple[Any, ...]:
    """Scenarios with equal keys can share one :func:`simulate_batch` call: one compiled law and
    network (:func:`~carform_mj.backends.law_key`, :func:`~carform_mj.backends.network_key`), one
    robot model per car (one actuator layout), one time grid (``sim.dt``, ``sim.record_dt``,
    ``physics.control_dt``) and one ``physics.tyre`` (the body's state)."""
    models = tuple(v.model for v in scenario.vehicles)
    timing = (scenario.sim.dt, scenario.sim.record_dt, scenario.physics.control_dt)
    return (*law_key(scenario), models, *timing, network_key(scenario), scenario.physics.tyre)


def simulate(scenario: Scenario, *, progress: Callable[[float], None] | None = None) -> Rollout:
    """Roll ``scenario`` out on the actuated model and return its :class:`~carform_mj.rollout.Rollout`.

    Extras: ``steer_target`` (T, N) the held steering servo target [rad]; with the dynamic body
    (``[physics] tyre = "slip"``) and ``car_contacts``, ``car_contacts`` (T,): 1 while two chassis
    touch (their footprints overlap), as physics counts its contacts, so that a run can end
    ``jammed`` (:func:`carform_mj.metrics.outcome`). ``control`` holds the applied (v, u) as in
    physics (v after the wheel-speed limit), ``pose`` the β the servo reached.

    Raises:
        DivergenceError: the state or an input became non-finite, with the samples recorded before.
        ValueError: for a scenario this backend cannot run (:func:`check`).
    """
    check(scenario)
    out = _simulate([scenario], progress=progress)[0]
    if isinstance(out, DivergenceError):
        raise out
    return out


def simulate_batch(
    scenarios: Sequence[Scenario], *, nthread: int | None = None
) -> list[Rollout | DivergenceError]:
    """Roll many scenarios out in one batched kernel call per segment; each equals :func:`simulate`
    bit for bit.

    Args:
        scenarios: B scenarios sharing :func:`batch_key` (robot count and model, graph topology,
            mode, leader, time grid); gains, poses, geometry, limits and trajectories may differ.
        nthread: numba threads for the batch entries (``None``: numba's current setting; the
            result does not depend on it).

    Returns:
        One entry per scenario: its rollout, or the :class:`~carform_mj.rollout.DivergenceError`
        that stopped it.

    Raises:
        ValueError: for scenarios that cannot share a batch, or that this backend cannot run.
    """
    scenarios = list(scenarios)
    if not scenarios:
        return []
    key = batch_key(scenarios[0])
    for i, sc in enumerate(scenarios):
        check(sc, f"scenarios[{i}].")
        if batch_key(sc) != key:
            raise ValueError(f"scenarios[{i}]: an actuated batch needs the robot count and model, graph "
                             "topology, mode, leader, time grid and physics.tyre of "
                             "scenarios[0]")  # fmt: skip
    with numba_threads(nthread):
        return _simulate(scenarios, progress=None)


def _simulate(
    scenarios: list[Scenario], *, progress: Callable[[float], None] | None
) -> list[Rollout | DivergenceError]:
    ref = scenarios[0]
    plants = [plant(tuple(world.vehicles(sc))) for sc in scenarios]
    controllers = [mujoco_car.physical_controller(sc, act) for sc, act in zip(scenarios, plants, strict=True)]
    nb, n = len(scenarios), ref.num_robots
    laws, extensions = kernels.law_tables(controllers)  # None: the plain law, extensions compiled out
    act = mujoco_car.actuation(plants, [c.law for c in controllers])
    wheel_kv = act.wheel_kv

    poses = np.stack([sc.poses for sc in scenarios])
    dynamic = ref.physics.tyre == "slip"  # the batch key holds one tyre
    if dynamic:  # the planar rigid body on slip tyres (carform_mj.dynamics)
        bodies = [body(tuple(world.vehicles(sc))) for sc in scenarios]
        table = dynamics.dyn_table(bodies, [sc.physics.tyre_stiffness for sc in scenarios],
                                   [sc.physics.friction for sc in scenarios],
                                   [sc.physics.car_contacts for sc in scenarios])  # fmt: skip
        spin = np.ascontiguousarray(np.stack([np.stack([bd.spin_inertia for bd in bodies]),
                                              np.stack([bd.spin_damping for bd in bodies])]))  # fmt: skip
        load_map = np.ascontiguousarray(np.stack([bd.load_map for bd in bodies]))
        dyn = kernels.DynamicBody(table, spin, load_map, dynamics.RELAXATION_LENGTH)
        x = dynamics.initial_state(poses, wheel_kv.shape[2])
    else:  # the rolling body of eq. (2)
        dyn = None
        x = np.zeros((nb, n, kernels.ACT_STATE))
        x[..., :4] = poses  # at rest, steered to the initial β, as the physics world's home keyframe
    state = np.ascontiguousarray(poses[..., 3])
    cmd = kernels.Commands(state.copy(), np.zeros(wheel_kv.shape))  # the held servo targets
    md_prev = np.full((nb, 2), np.nan)  # ṁ one control instant before (the drive lead's), as physics' Plant
    blocked = np.zeros((nb, n, 3))  # the saturation-aware law's blocked-drive escape: timer, direction, along
    loop = kernels.LoopState(np.zeros((nb, n, 4)), np.zeros((nb, n, 2)), state, np.zeros((nb, n)),
                             np.zeros((nb, n)), np.zeros((nb, n, 2)), md_prev, blocked)  # fmt: skip
    speed = np.zeros((nb, n)) if any(c.law == "saturation_aware" for c in controllers) else None

    h, control_dt, record_dt = ref.sim.dt, ref.physics.control_dt, ref.sim.record_dt
    per_control, every = round(control_dt / h), round(record_dt / h)
    n_rec = round(ref.duration / record_dt)
    total = n_rec * every
    out_pose, out_vu = np.full((nb, n_rec + 1, n, 4), np.nan), np.full((nb, n_rec + 1, n, 2), np.nan)
    out_held, out_target = np.full((nb, n_rec + 1, n), np.nan), np.full((nb, n_rec + 1, n), np.nan)
    record = kernels.Record(out_pose, out_held, out_vu, out_target)
    trajectories = [sc.trajectory for sc in scenarios]
    active = np.ones(nb, dtype=np.bool_)
    valid = np.full(nb, n_rec + 1, dtype=np.int64)
    escaped = np.zeros(nb, dtype=bool)  # stopped for leaving the world (finite but beyond WORLD_LIMIT)
    m_tab = md_tab = np.zeros((1, _BLOCK + 1, 2))
    step = 0
    while True:
        k0 = step // per_control
        nsteps = min(_BLOCK * per_control, total - step)
        final = step + nsteps == total
        if trajectories[0] is not None:  # m(t), ṁ(t) at this block's control instants
            tabs = [tr.sample((k0 + np.arange(_BLOCK + 1)) * control_dt) for tr in trajectories]
            m_tab = np.ascontiguousarray(np.stack([m for m, _ in tabs]))
            md_tab = np.ascontiguousarray(np.stack([md for _, md in tabs]))
        seg = kernels.Segment(step, nsteps, float(h), every, final, per_control, k0)
        traj = kernels.Trajectory(m_tab, md_tab)
        kernels.actuated_segment(active, seg, laws, extensions, traj, act, dyn, x, cmd, loop, speed, record)
        lo, hi = -(-step // every), (step + nsteps) // every + (1 if final else 0)
        hi = max(hi, lo)
        finite = np.isfinite(out_pose[:, lo:hi]).all(axis=(-1, -2)) & np.isfinite(out_vu[:, lo:hi]).all(
            axis=(-1, -2)
        )
        # the bounded world: a runaway state stays finite long before it overflows (NaN is outside too)
        rows = finite & (np.abs(out_pose[:, lo:hi, :, :2]) <= WORLD_LIMIT).all(axis=(-1, -2))
        for b in np.flatnonzero(active & ~(rows.all(axis=1) & np.isfinite(x).all(axis=(1, 2)))):
            bad = np.flatnonzero(~rows[b])
            valid[b] = lo + bad[0] if bad.size else hi
            escaped[b] = bool(bad.size and finite[b, bad[0]])
            active[b] = False
        step += nsteps
        if progress is not None:
            progress(step * h)
        if final or not active.any():
            break
    out: list[Rollout | DivergenceError] = []
    t = np.arange(n_rec + 1) * record_dt
    for b, sc in enumerate(scenarios):
        keep = max(1, int(valid[b]))
        extras = {"steer_target": out_target[b, :keep].copy()}
        rollout = make_rollout(sc, t[:keep], out_pose[b, :keep].copy(), out_held[b, :keep].copy(),
                               out_vu[b, :keep].copy(), extras=extras,
                               steer_limit=plants[b].steer_limit)  # fmt: skip
        if dynamic and sc.physics.car_contacts:  # the boxes push exactly while the footprints overlap
            rollout.extras["car_contacts"] = (rollout.extras["chassis_distance"] <= 0.0).astype(np.int64)
        if valid[b] <= n_rec:
            what = (
                f"a robot left the world (|x| or |y| beyond {WORLD_LIMIT:g} m, docs/scenarios.md, Limits)"
                if escaped[b]
                else "the state or inputs became non-finite"
            )
            message = (
                f"actuated: {what} (the closed loop diverged) by "
                f"t = {t[min(int(valid[b]), n_rec)]:.3f} s; the record up to t = {t[keep - 1]:.3f} s is kept "
                "(lower control.k or physics.control_dt, or set vehicle limits)"
            )
            out.append(DivergenceError(message, rollout))
        else:
            out.append(rollout)
    return out
