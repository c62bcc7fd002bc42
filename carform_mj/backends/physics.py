"""Physics backend: the scenario's cars in MuJoCo, moved only by their wheel and steering servos.

Every control period the decentralized law of :mod:`carform_mj.control` runs on the *measured*
state -- rear-axle pose and yaw from the chassis free joint, β from the steering joint, α from the
``alpha`` site -- never on an ideal model's state. The anti-windup steering state of eq. (19) is
integrated by the controller over each period; the steering position servo tracks its saturated
value, the wheel velocity servos the wheel rates for the commanded v (front drive:
``φ̇ = l3·v/r``; rear drive: the electronic differential), and the command is held until the next
period. See ``docs/physics.md``.

Open loop (``[control] mode = "open_loop"``): no law runs; every control period each car's row
of its input table (:func:`carform_mj.openloop.tables`) goes to the same servos, through
the same limits (:class:`OpenLoopDrive`, :func:`carform_mj.kernels.open_loop_servo_step`), and is
held until the next period.

Any MuJoCo warning (BADQACC, which also silently resets the state, BADQPOS, ...) stops the run
with a :class:`PhysicsError` naming the robot and joint, carrying what was recorded so far.
"""

from __future__ import annotations

import copy
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import mujoco
import mujoco.batch
import numpy as np

from carform_mj import carmodel, estimates, kernels, tyres, world
from carform_mj.backends import law_key, network_key
from carform_mj.control import Controller
from carform_mj.mujoco_car import physical_controller
from carform_mj.network import Channel, batch_channel
from carform_mj.openloop import tables as open_loop_tables
from carform_mj.rollout import Rollout, RolloutError, chassis_distance, make_rollout
from carform_mj.scenario import WORLD_LIMIT, Scenario
from carform_mj.validation import is_multiple

NAME = "physics"
MUJOCO_CARS = True  # stepped in MuJoCo
PACKAGES = ("mujoco",)
COST = estimates.Cost(NAME, "physics.timestep", 2.5e-5, edges=False, sample_bytes=640,
                      batch_bytes=(6 * 4 + 40) * 8)  # fmt: skip
"""A MuJoCo step's time per robot and the float64 values held per robot and recorded sample
(measured on one core, docs/outputs.md); a batch records the kinematic backend's 6 × 4 per robot
and sample, and keeps qpos, qvel and the actuator forces until its end (~40 more)."""
_MIN_SLIP_SPEED = 0.1  # [m/s] below this, slip ratios and angles are not meaningful


class PhysicsError(RolloutError):
    """The simulation diverged or MuJoCo warned; ``rollout`` holds the samples recorded before."""


_BLOCK = 1024  # control instants of m(t), ṁ(t) tabulated at once (same blocks in every loop)
_CONTACT_SLACK = 1.0  # [m] how far a chassis may move in one timestep, for the contact gate


class Plant:
    """B simulations of one layout as the compiled control step sees them.

    Addresses (qpos, actuators, geoms) come from the first :class:`~carform_mj.world.WorldIndex` and
    must be those of every simulation (:attr:`mj_index`, a :class:`~carform_mj.kernels.MjIndex`);
    per-robot parameters are stacked ``(B, N)`` (:attr:`cars`, the :class:`~carform_mj.kernels.Cars`;
    :attr:`laws`, the :class:`~carform_mj.kernels.Laws`), so the simulations may differ in geometry,
    limits, gains and trajectory; the bundles are kept as plain tuples (:mod:`carform_mj.kernels.bundles`).
    ``controllers`` is ``None`` in open loop (no law; :class:`OpenLoopDrive` sets the servos, and
    :meth:`step` is not used).
    """

    def __init__(self, models: Sequence[mujoco.MjModel], indices: Sequence[world.WorldIndex],
                 controllers: Sequence[Controller] | None, *, slip_tyre: bool = False) -> None:  # fmt: skip
        ix = indices[0]
        self.index = ix
        self.indices = list(indices)
        self.nsim, n = len(indices), ix.num_robots

        if controllers is not None:
            laws, self.extensions = kernels.law_tables(list(controllers))  # None: the plain law
            self.feedback = laws.feedback
            self.laws = tuple(laws)
        # Reach of each chassis collision geom from its car's origin, for the contact gate.
        g = ix.chassis_geom
        self.reach = np.stack([
            np.linalg.norm(m.geom_pos[g], axis=-1) + m.geom_rbound[g] + m.geom_margin[g] for m in models
        ]) + 0.5 * _CONTACT_SLACK  # fmt: skip
        # Wheel servos, then steering servos, and each one's torque limit per simulation.
        self.actuators = np.concatenate((ix.wheel_actuator, ix.steer_actuator), axis=1)
        self.force_limit = np.stack(
            [np.abs(m.actuator_forcerange[self.actuators]).max(axis=-1) for m in models]
        )
        self.pose = np.empty((self.nsim, n, 4))
        self.alpha = np.empty((self.nsim, n, 2))
        self.held = np.empty((self.nsim, n))
        self.vu = np.zeros((self.nsim, n, 2))
        self.target = np.zeros((self.nsim, n))
        self.channel: Channel | None = None  # set by the loop for a non-ideal [network]
        # Each car's measured v, for the saturation-aware law's steering (None: not measured).
        aware = controllers is not None and any(c.law == "saturation_aware" for c in controllers)
        self.speed = np.zeros((self.nsim, n)) if aware else None
        # The drive feedforward (kernels.drive_feedforward) is part of the saturation-aware law's
        # bounded-acceleration design; the paper law's cars keep the plain velocity servos.
        laws = ["open_loop"] * self.nsim if controllers is None else [c.law for c in controllers]
        uses_lead = np.array([[law == "saturation_aware"] for law in laws])
        lead = np.where(uses_lead, np.stack([i.drive_lead for i in indices]), 0.0)
        self.md_prev = np.full((self.nsim, 2), np.nan)  # ṁ one period before (the drive lead's)
        # ... and so is closing the drive on the car's speed where the tyre slips (kernels.drive_speed).
        slip = np.where(uses_lead, kernels.DRIVE_SLIP_GAIN if slip_tyre else 0.0, 0.0) * np.ones((1, n))
        # The saturation-aware law's blocked-drive escape: each car's timer, direction and speed along.
        self.blocked = np.zeros((self.nsim, n, 3))
        # The kernels' bundles (Laws above), as plain tuples: these kernels run every control period,
        # and numba's dispatcher reads a named tuple's class and field names at every call.
        self.mj_index = tuple(kernels.mj_index(ix))
        self.cars = tuple(kernels.cars(indices, drive_lead=lead, drive_slip=slip))

    def _loop(self, state: np.ndarray) -> tuple[np.ndarray, ...]:
        """The :class:`~carform_mj.kernels.LoopState` of the loop's anti-windup ``state`` (B, N) and
        this plant's arrays, as a plain tuple."""
        return (self.pose, self.alpha, state, self.held, self.target, self.vu, self.md_prev, self.blocked)

    def measure(self, active: np.ndarray, qpos: np.ndarray, state: np.ndarray) -> None:
        """:func:`carform_mj.kernels.measure_qpos` into ``self.pose`` and ``self.alpha``."""
        kernels.measure_qpos(active, qpos, self.feedback, self.mj_index, self.cars, self._loop(state))

    def connect(self, channel: Channel) -> None:
        """Run the law through ``channel`` (a non-ideal ``[network]``): :meth:`measure_exchange` then
        exchanges compiled, on the channel's own arrays and generators."""
        self.channel = channel
        self._net, self._chan = kernels.net_view(channel), kernels.channel_state(channel)

    def measure_exchange(self, active: np.ndarray, qpos: np.ndarray, state: np.ndarray, k: int | None,
                         t: float) -> None:  # fmt: skip
        """:meth:`measure`, then exchange ``k`` at time ``t`` [s] over the channel unless ``k`` is
        ``None`` (:func:`carform_mj.kernels.measure_exchange`: one compiled call)."""
        kernels.measure_exchange(active, qpos, self.feedback, self.mj_index, self.cars, self._loop(state),
                                 -1 if k is None else k, t, self._net, self._chan)  # fmt: skip

    def step(self, active: np.ndarray, qpos: np.ndarray, qvel: np.ndarray, ctrl: np.ndarray,
             state: np.ndarray, m_tab: np.ndarray, md_tab: np.ndarray, tk: int,
             dt: float) -> None:  # fmt: skip
        """:func:`carform_mj.kernels.physics_control_step` on the live ``qpos``, ``qvel``, ``ctrl``
        (B, nq), (B, nv), (B, nu) arrays. With a channel (:attr:`channel`), the caller measured first
        (:meth:`measure`) and exchanged."""
        net = None if self.channel is None else self._net
        sims, traj = (active, qpos, qvel, ctrl), (m_tab, md_tab)  # kernels.Sims, kernels.Trajectory
        kernels.physics_control_step(sims, self.laws, self.extensions, net, traj, tk, dt, self.mj_index,
                                     self.cars, self._loop(state), self.speed)  # fmt: skip


class OpenLoopDrive:
    """The open-loop input tables of a :class:`Plant`'s B simulations, set on the servos every
    control period (:func:`carform_mj.kernels.open_loop_servo_step`).

    Row r of a simulation's table holds from the first control period at or after its ``t``
    (:func:`carform_mj.openloop.tables`). The plant's ``vu`` gets the applied v and u
    (the rate of the applied steering target), ``held`` the previous target (the ideal steering
    angle, recorded as ``steer_state``) and ``target`` the new one, which starts at each car's
    initial β.
    """

    def __init__(self, scenarios: Sequence[Scenario], plant: Plant, control_dt: float) -> None:
        self.plant = plant
        runs = [(sc.control.inputs, sc.vehicles) for sc in scenarios]
        self.starts, self.v, self.beta = open_loop_tables(runs, control_dt)
        self.entries = np.arange(plant.nsim)
        plant.target[:] = np.stack([sc.poses[:, 3] for sc in scenarios])

    def step(self, active: np.ndarray, qpos: np.ndarray, ctrl: np.ndarray, k: int, dt: float) -> None:
        """Set the servos of the active simulations for control period ``k`` (of ``dt`` [s])."""
        row = (self.starts <= k).sum(axis=1) - 1  # (B,): the row in force at period k
        v = np.ascontiguousarray(self.v[self.entries, row])
        beta = np.ascontiguousarray(self.beta[self.entries, row])
        plant = self.plant
        kernels.open_loop_servo_step(active, qpos, ctrl, v, beta, dt, plant.mj_index, plant.cars, plant.vu,
                                     plant.held, plant.target)  # fmt: skip


class Recorder:
    """Raw state of B simulations at each recorded instant, turned into rollouts at the end.

    Per sample only whole-array copies are taken (qpos, qvel, actuator forces, commands; per-wheel
    normal forces and car–car contacts where the loop fills them); poses, α, slip and saturation
    are derived afterwards, vectorized over time, so that recording costs little next to ``mj_step``.
    """

    def __init__(self, model: mujoco.MjModel, plant: Plant, capacity: int, *, normal_forces: bool) -> None:
        ix, b = plant.index, plant.nsim
        n, w = ix.wheel_geom.shape
        self.plant = plant
        self.qpos = np.empty((capacity, b, model.nq))
        self.qvel = np.empty((capacity, b, model.nv))
        self.control = np.empty((capacity, b, n, 2))
        self.steer_state = np.empty((capacity, b, n))
        self.steer_target = np.empty((capacity, b, n))
        self.force = np.empty((capacity, b, model.nu))  # all actuators: a plain copy per sample
        self.normal = np.zeros((capacity, b, n * w)) if normal_forces else None
        self._discard = np.empty(n * w)  # the normal forces of a contact check that does not keep them
        # geom id -> flat (robot, wheel) slot, -1 for every geom that is not a wheel contact
        self.geom_slot = np.full(model.ngeom, -1)
        self.geom_slot[ix.wheel_geom.ravel()] = np.arange(n * w)
        self.chassis_robot = np.full(model.ngeom, -1)  # geom id -> robot, for chassis envelopes
        self.chassis_robot[ix.chassis_geom] = np.arange(n)
        self.car_contacts = np.zeros((capacity, b), dtype=np.int64)
        self.rows = 0
        self.rows_of = np.full(b, -1)  # rows of a simulation stopped early, -1 while it runs

    def sample(self, qpos: np.ndarray, qvel: np.ndarray, force: np.ndarray) -> None:
        r, plant = self.rows, self.plant
        self.qpos[r] = qpos
        self.qvel[r] = qvel
        self.force[r] = force
        self.control[r] = plant.vu
        self.steer_state[r] = plant.held
        self.steer_target[r] = plant.target
        self.rows += 1

    def contacts(self, data: mujoco.MjData, b: int, row: int | None = None) -> None:
        """Fill row ``row`` (default: the current one) of simulation ``b``'s contact diagnostics from
        its ``data``.

        The contacts are those of the last step's start (mj_step does not recompute them after
        integrating): the forces lag the other samples by one timestep.
        """
        if data.ncon:
            row = self.rows - 1 if row is None else row
            contact = data.contact
            normal = self.normal[row, b] if self.normal is not None else self._discard
            self.car_contacts[row, b] = kernels.contact_forces(
                contact.geom, contact.efc_address, data.efc_force, self.geom_slot, self.chassis_robot, normal
            )

    def rollout(self, scenario: Scenario, record_dt: float, b: int = 0) -> Rollout:
        """The rollout contract of simulation ``b``'s samples, with the physics diagnostics as extras."""
        ix = self.plant.indices[b]
        rows = self.rows if self.rows_of[b] < 0 else self.rows_of[b]
        n, w = ix.wheel_geom.shape
        qpos, qvel = self.qpos[:rows, b], self.qvel[:rows, b]
        pose = world.pose_from_qpos(ix, qpos)
        slip, slip_angle = np.empty((rows, n, w)), np.empty((rows, n, w))
        states = np.ascontiguousarray(qpos), np.ascontiguousarray(qvel)
        kernels.wheel_slips(*states, kernels.mj_index(ix), ix.wheel_xy, ix.wheel_radius, pose,
                            _MIN_SLIP_SPEED, slip, slip_angle)  # fmt: skip
        force = self.force[:rows, b]
        force_limit = self.plant.force_limit[b]
        extras = {"wheel_slip": slip, "wheel_slip_angle": slip_angle}
        if self.normal is not None:
            extras["wheel_normal_force"] = self.normal[:rows, b].reshape(rows, n, w)
        extras.update(
            actuator_saturated=np.abs(force[:, self.plant.actuators]) >= 0.999 * force_limit,
            steer_target=self.steer_target[:rows, b],
            car_contacts=self.car_contacts[:rows, b],
        )
        t = np.arange(rows) * record_dt
        return make_rollout(scenario, t, pose, self.steer_state[:rows, b], self.control[:rows, b],
                            alpha=world.alpha_from_qpos(ix, qpos), extras=extras,
                            steer_limit=ix.steer_limit)  # fmt: skip


def _warning_message(model: mujoco.MjModel, counts: np.ndarray, lastinfo: np.ndarray, t: float) -> str:
    """One line naming the MuJoCo warnings raised so far, the time, and the robot/joint if known."""
    kinds = [mujoco.mjtWarning(k).name.removeprefix("mjWARN_") for k in np.flatnonzero(counts)]
    where = ""
    for k in np.flatnonzero(counts):
        info = int(lastinfo[k])
        if mujoco.mjtWarning(k) in (mujoco.mjtWarning.mjWARN_BADQACC, mujoco.mjtWarning.mjWARN_BADQVEL) and (
            0 <= info < model.nv
        ):
            name = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_JOINT, int(model.dof_jntid[info])) or "?"
            robot, _, joint = name.partition("/")
            # Robots are numbered from 1 (files, metrics, messages); the prefix car{i}/ is 0-based.
            number = f"robot {int(robot[3:]) + 1}" if robot[3:].isdigit() else robot
            where = f" at {number} (car prefix {robot}/), joint {joint!r}"
            break
    return (
        f"physics: MuJoCo warning {', '.join(kinds)} at t = {t:.3f} s{where}; the state was not "
        "trusted past this point (try a smaller physics.timestep, lower gains or limits)"
    )


class QuietWarnings:
    """MuJoCo's default handler would print each warning to stderr and append it to MUJOCO_LOG.TXT
    in the working directory; the runs report warnings themselves (``PhysicsError``)."""

    def __enter__(self) -> None:
        self.previous = mujoco.get_mju_user_warning()
        mujoco.set_mju_user_warning(lambda message: None)

    def __exit__(self, *exc: object) -> None:
        mujoco.set_mju_user_warning(self.previous)


def check(scenario: Scenario, prefix: str = "") -> None:
    """What this backend cannot run, as a ``ValueError`` that starts with ``prefix`` and the key.

    Raises:
        ValueError: for a ``sim.record_dt`` off the ``physics.timestep`` grid (the recording grid
            must fall on physics steps), or robots MuJoCo cannot build (:func:`carform_mj.world.vehicles`:
            ``robots[i]: ...`` naming the field, or robots of more than one ``vehicle.model``).
    """
    if not is_multiple(scenario.sim.record_dt, scenario.physics.timestep):
        raise ValueError(
            f"{prefix}sim.record_dt: {scenario.sim.record_dt} must be a whole multiple of "
            f"physics.timestep = {scenario.physics.timestep}"
        )
    try:
        world.vehicles(scenario)
    except ValueError as err:
        raise ValueError(f"{prefix}{err}") from None


def preflight(scenario: Scenario) -> list[str]:
    """What makes a run unsafe to start: robots whose chassis overlap at t = 0
    (:func:`overlapping_start`: MuJoCo would push them apart at once), unless the cars pass through
    each other (``[physics] car_contacts = false``)."""
    if scenario.num_robots < 2 or not scenario.physics.car_contacts:
        return []
    problem = overlapping_start(scenario)
    return [] if problem is None else [problem]


def overlapping_start(scenario: Scenario) -> str | None:
    """A message naming two robots whose chassis footprints overlap at t = 0, or ``None``."""
    shape = carmodel.footprint(*(scenario.vehicle_array(k) for k in ("l1", "l3", "wheel_radius")))
    pose = scenario.poses.copy()
    pose[:, 3] = 0.0  # the chassis does not turn with the steering
    gap, pair = chassis_distance(pose[None], shape)
    if not gap[0] <= 0.0:
        return None
    a, b = (int(i) + 1 for i in pair[0])
    same = (
        " (identical poses)" if np.array_equal(scenario.poses[a - 1, :3], scenario.poses[b - 1, :3]) else ""
    )
    return (
        f"robots[{a}].pose: robots {a} and {b} start with overlapping chassis{same}, which physics "
        "pushes apart at t = 0; move them apart (carmodel.footprint gives each chassis)"
    )


def batch_key(scenario: Scenario) -> tuple[Any, ...]:
    """Scenarios with equal keys can share one :func:`simulate_batch` call: one compiled law and
    network (:func:`~carform_mj.backends.law_key`, :func:`~carform_mj.backends.network_key`), one
    world layout (the robot model of each car), and one ``sim.record_dt``, ``physics.timestep``,
    ``physics.control_dt`` and ``physics.tyre``."""
    models = tuple(v.model for v in scenario.vehicles)
    phys = scenario.physics
    return (*law_key(scenario), models, scenario.sim.record_dt, phys.timestep, phys.control_dt,
            network_key(scenario), phys.tyre)  # fmt: skip


def simulate(scenario: Scenario, *, progress: Callable[[float], None] | None = None) -> Rollout:
    """Roll the scenario out in MuJoCo and record the rollout contract plus diagnostics.

    Extras: ``wheel_slip`` (T, N, W) longitudinal slip ratio ``(ω·r − v_x)/max(|v_x|, |ω·r|)``,
    ``wheel_slip_angle`` (T, N, W) [rad], ``wheel_normal_force`` (T, N, W) [N],
    ``actuator_saturated`` (T, N, W+S) bool (wheel servos, then steering servos, at their torque
    limit), ``steer_target`` (T, N) [rad], ``car_contacts`` (T,) number of chassis–chassis contacts
    between different cars (crashes). Wheels in the order of :data:`carform_mj.world.WHEELS`.

    Raises:
        PhysicsError: on any MuJoCo warning, with the samples recorded so far.
        ValueError: for a scenario the physics backend cannot build.
    """
    check(scenario)
    w = world.World.from_scenario(scenario)
    with QuietWarnings():
        out = run_loop(SingleSim(w), [scenario], progress, normal_forces=True)[0]
    if isinstance(out, PhysicsError):
        raise out
    return out


def simulate_batch(
    scenarios: Sequence[Scenario],
    *,
    nthread: int | None = None,
    normal_forces: bool = False,
    progress: Callable[[float], None] | None = None,
) -> list[Rollout | PhysicsError]:
    """Roll many scenarios of one world layout out at once on :class:`mujoco.batch.Batch`.

    Every simulation steps on the batch's thread pool; between steps, one compiled call runs the
    controller of every simulation (:func:`carform_mj.kernels.physics_control_step`, vectorized over
    simulations × robots) and one copy per field records them. Each result equals :func:`simulate`
    of the same scenario **bit for bit**, at any ``nthread``: the controller is the same compiled
    body, MuJoCo's batch steps bit-identically to ``mj_step``, and the car–car contact count reads
    the same contacts.

    The scenarios must share the robot count, vehicle model, graph topology, mode, leader,
    feedforward and steering interpretation, the timing (duration, ``sim.record_dt``,
    ``physics.timestep``, ``physics.control_dt``) and ``physics.tyre``. Anything else may differ:
    initial poses, gains, trajectory, steering limits, geometry, friction, tyre stiffness. Each
    world layout is compiled once; the start poses are per-simulation fields of it
    (:func:`carform_mj.world.start_fields`, then ``mj_setConst``), so a batch of one layout steps
    one model (several layouts: a copy per simulation, ``Batch.set_models``).

    Args:
        scenarios: the B scenarios.
        nthread: the batch's threads (``None`` or 0: all CPUs).
        normal_forces: also record ``wheel_normal_force``, which needs each simulation's contacts
            at every sample (a copy of its ``MjData``, about a step's cost); off by default, the
            other diagnostics are always recorded.
        progress: called with the simulated time reached, every ~500 samples.

    Returns:
        One entry per scenario: its :class:`~carform_mj.rollout.Rollout`, or the
        :class:`PhysicsError` that stopped it (with the rollout recorded before); the others run on.

    Raises:
        ValueError: for scenarios that cannot share a batch (naming the entry and the field).
    """
    scenarios = list(scenarios)
    per_sim, starts = batch_models(scenarios)
    with QuietWarnings():
        sim = BatchSim(per_sim, 0 if nthread is None else nthread, persistent=normal_forces, starts=starts)
        return run_loop(sim, scenarios, progress, normal_forces=normal_forces)


def batch_models(scenarios: Sequence[Scenario]) -> tuple[list[mujoco.MjModel], list[dict[str, np.ndarray]]]:
    """The compiled model of each scenario of a batch and its start fields
    (:data:`carform_mj.world.START_FIELDS`, :func:`carform_mj.world.start_fields`): one compile per
    world layout, the same model object for the scenarios of one layout.

    Raises:
        ValueError: for no scenarios, one this backend cannot run (:func:`check`), or scenarios of
            another timing or tyre than the first (naming the entry and the field).
    """
    if not scenarios:
        raise ValueError("scenarios: give at least one scenario")
    for i, sc in enumerate(scenarios):
        check(sc, f"scenarios[{i}].")
    ref = scenarios[0]
    timing = ("duration", "sim.record_dt", "physics.timestep", "physics.control_dt")

    def values(sc: Scenario) -> tuple[float, ...]:
        return (sc.duration, sc.sim.record_dt, sc.physics.timestep, sc.physics.control_dt)

    for i, sc in enumerate(scenarios):
        for key, a, b in zip(timing, values(ref), values(sc), strict=True):
            if a != b:
                raise ValueError(f"scenarios[{i}].{key}: {b!r} differs from scenarios[0]'s {a!r}; "
                                 "a batch steps every simulation on one schedule")  # fmt: skip
        if sc.physics.tyre != ref.physics.tyre:
            raise ValueError(f"scenarios[{i}].physics.tyre: {sc.physics.tyre!r} differs from scenarios[0]'s "
                             f"{ref.physics.tyre!r}; a batch runs one tyre model")  # fmt: skip
    # One compile per world layout; each simulation's start poses are model fields of their own
    # (world.start_fields, then mj_setConst), bit for bit the compile at those poses.
    models: dict[tuple[Any, ...], tuple[mujoco.MjModel, world.WorldIndex]] = {}
    per_sim, starts = [], []
    for sc in scenarios:
        cars = tuple(world.vehicles(sc))
        key = (cars, sc.physics.timestep, sc.physics.friction, sc.physics.tyre, sc.physics.car_contacts)
        if key not in models:
            model = world.assemble_scenario(sc)[1]
            models[key] = (model, world.WorldIndex.from_model(model, cars))
        model, index = models[key]
        per_sim.append(model)
        starts.append(world.start_fields(model, cars, sc.poses, index=index))
    return per_sim, starts


def with_fields(model: mujoco.MjModel, fields: Mapping[str, np.ndarray]) -> mujoco.MjModel:
    """A copy of ``model`` with ``fields`` written into it and ``mj_setConst`` run on it."""
    out = copy.copy(model)
    for name, value in fields.items():
        getattr(out, name)[:] = value
    mujoco.mj_setConst(out, mujoco.MjData(out))
    return out


_NO_ERRORS: dict[int, str] = {}
_FIRST, _NONE = (0,), ()


class SingleSim:
    """One simulation on one ``MjData``, stepped with ``mj_step``: the (1, ...) views of the loop."""

    def __init__(self, w: world.World) -> None:
        self.models, self.data = [w.model], w.data
        self.qpos, self.qvel, self.ctrl = w.data.qpos[None], w.data.qvel[None], w.data.ctrl[None]
        self.force = w.data.actuator_force[None]
        self._warnings = w.data.warning.number  # a live view of MuJoCo's counters
        self.tyres: tyres.SlipTyres | None = None  # the slip tyre (use_tyres)

    def use_tyres(self, slip: tyres.SlipTyres) -> None:
        """Step with the slip tyre: its forces before every step, from the loads of ``cfrc_ext``
        (current since :func:`carform_mj.world.reset_home`'s ``mj_forward``)."""
        self.tyres = slip

    def step(self, active: np.ndarray, nstep: int) -> dict[int, str]:
        if self.tyres is None:
            mujoco.mj_step(self.models[0], self.data, nstep=nstep)
            return _NO_ERRORS
        # The slip tyre: its forces before every step (tyres.SlipTyres), from the state it starts at.
        d, cfrc, xfrc = self.data, self.data.cfrc_ext[None], self.data.xfrc_applied[None]
        for _ in range(nstep):
            self.tyres.apply(active, self.qpos, self.qvel, cfrc, xfrc)
            mujoco.mj_step(self.models[0], d)
        return _NO_ERRORS

    def warned(self, active: np.ndarray) -> Sequence[int]:
        """The active simulations whose MuJoCo warning counters are set: ``[0]`` or ``[]``."""
        return _FIRST if self._warnings.any() else _NONE

    def warning_stat(self, b: int) -> tuple[np.ndarray, np.ndarray]:
        return self.data.warning.number.copy(), self.data.warning.lastinfo.copy()

    def contacts(self, recorder: Recorder, active: np.ndarray, plant: Plant) -> None:
        recorder.contacts(self.data, 0)


class BatchSim:
    """B simulations on a :class:`mujoco.batch.Batch`, reset to each model's ``home`` keyframe.

    ``starts`` (one mapping of :data:`carform_mj.world.START_FIELDS` per simulation) sets each
    simulation's start poses: on one model, as the batch's per-simulation fields; on several, in a
    copy of its model each.

    ``persistent`` keeps one ``MjData`` per simulation, whose contacts are then read back after
    each chunk. Without it (what :func:`simulate_batch` uses unless the wheel normal forces are
    recorded) the batch steps every simulation on one ``MjData`` per thread, which costs less CPU
    per step (hundreds of persistent ``MjData`` do not stay in the cache between calls); the
    contacts a sample records, those ``mj_step`` found at the start of the chunk's last substep,
    are then recomputed there (``mj_forward`` of that state, bit for bit ``mj_step``'s) for the
    simulations whose chassis are near enough to touch, which takes the chunk in two calls.
    """

    def __init__(self, models: Sequence[mujoco.MjModel], nthread: int, *, persistent: bool = True,
                 starts: Sequence[Mapping[str, np.ndarray]] | None = None) -> None:  # fmt: skip
        first = models[0]
        for i, m in enumerate(models):
            sizes = ("nq", "nv", "nu", "nbody", "ngeom", "nsite")
            for size in sizes:
                if getattr(m, size) != getattr(first, size):
                    raise ValueError(f"scenarios[{i}]: its world has another layout ({size} "
                                     f"{getattr(m, size)} vs {getattr(first, size)}); batch worlds of "
                                     "one robot count and vehicle model")  # fmt: skip
        self.persistent = persistent
        self.batch = mujoco.batch.Batch(first, len(models), nthread=nthread, persistent=persistent)
        if starts is not None and all(m is first for m in models):
            # One model: the start fields become the batch's per-simulation values.
            for name in world.START_FIELDS:
                self.batch.expand(name)[:] = [fields[name] for fields in starts]
            self.batch.set_const()
        elif starts is not None:  # several layouts: a copy of its layout's model per simulation
            models = [with_fields(m, fields) for m, fields in zip(models, starts, strict=True)]
        # What the loop reads of a model (addresses, geometry, names) does not depend on the start
        # poses; the contacts a sample records do (model_of).
        self.models = list(models)
        self._exact: dict[int, mujoco.MjModel] = {}
        if any(m is not first for m in models):
            self.batch.set_models(self.models)
        self.batch.reset(keyframe=np.array([m.key(world.HOME_KEY).id for m in models]))
        b = self.batch
        self.qpos, self.qvel, self.ctrl = b.bind("qpos"), b.bind("qvel"), b.bind("ctrl")
        self.force = b.bind("actuator_force")
        self._scratch = mujoco.MjData(first)
        self._near = np.zeros(len(models), dtype=np.bool_)
        self._mask = np.zeros(len(models), dtype=np.bool_)
        self._steps = 0
        self._schedule: tuple[Plant, Recorder, int] | None = None
        self.tyres: tyres.SlipTyres | None = None  # the slip tyre (use_tyres)

    def use_tyres(self, slip: tyres.SlipTyres) -> None:
        """Step with the slip tyre (:class:`SingleSim`'s). ``cfrc_ext`` is bound now and filled by
        ``mj_forward`` of the reset state (bit for bit the reset's), so the first step has its loads."""
        self.tyres = slip
        self._cfrc, self._xfrc = self.batch.bind("cfrc_ext"), self.batch.bind("xfrc_applied")
        self.batch.forward()

    def prepare(self, plant: Plant, recorder: Recorder, per_record: int) -> None:
        """Tell the batch the loop's plant, recorder and recording interval [steps]."""
        self._schedule = (plant, recorder, per_record)

    def step(self, active: np.ndarray, nstep: int) -> dict[int, str]:
        """Step the active simulations; return ``{sim: message}`` for those MuJoCo raised in."""
        ids = np.flatnonzero(active)
        self._steps += nstep
        if self.persistent or self._schedule is None or self._steps % self._schedule[2]:
            return self._call(ids, nstep)
        # A sample follows: read the contacts at the start of the last substep, then take it.
        errors = self._call(ids, nstep - 1) if nstep > 1 else {}
        if errors:
            ids = np.array([b for b in ids if b not in errors], dtype=np.int64)
        self._read_contacts(ids, self._schedule[1].rows)
        errors.update(self._call(ids, 1))
        return errors

    def _call(self, ids: np.ndarray, nstep: int) -> dict[int, str]:
        if self.tyres is not None:
            return self._call_slip(ids, nstep)
        try:
            self.batch.step(ids=self._all(ids), nstep=nstep)
        except mujoco.batch.SimulationError as err:
            return {int(i): self.batch.error(int(i)) for i in err.ids}
        return {}

    def _call_slip(self, ids: np.ndarray, nstep: int) -> dict[int, str]:
        """:meth:`_call` with the slip tyre: one step at a time, its forces before each (as
        :class:`SingleSim`); a simulation that raises is not stepped further."""
        b, cfrc, xfrc = self.batch, self._cfrc, self._xfrc
        stepping = np.zeros(len(self.models), dtype=np.bool_)
        stepping[ids] = True
        errors: dict[int, str] = {}
        for _ in range(nstep):
            self.tyres.apply(stepping, self.qpos, self.qvel, cfrc, xfrc)
            try:
                b.step(ids=self._all(ids), nstep=1)
            except mujoco.batch.SimulationError as err:
                errors.update({int(i): b.error(int(i)) for i in err.ids})
                stepping[list(errors)] = False
                ids = np.flatnonzero(stepping)
        return errors

    def _all(self, ids: np.ndarray) -> np.ndarray | None:
        """``ids``, or ``None`` where they are every simulation (the batch then checks none)."""
        return None if len(ids) == len(self.models) else ids

    def _read_contacts(self, ids: np.ndarray, row: int) -> None:
        """Recorder row ``row``'s contact diagnostics of the simulations ``ids`` (a non-persistent
        batch), from ``mj_forward`` of each one's current state where the gate lets it through."""
        plant, recorder, _ = self._schedule
        self._mask[:] = False
        self._mask[ids] = True
        if recorder.normal is None:
            kernels.chassis_near(self.qpos, self._mask, plant.index.free_qpos, plant.reach, self._near)
            which = np.flatnonzero(self._near)
        else:
            which = ids
        for b in which:
            self.batch.get_data(int(b), self._scratch)
            mujoco.mj_forward(self.model_of(int(b)), self._scratch)
            recorder.contacts(self._scratch, int(b), row)

    def model_of(self, b: int) -> mujoco.MjModel:
        """Simulation ``b``'s whole model, its per-simulation fields included (copied once)."""
        if self.batch.models is not None:
            return self.models[b]
        if b not in self._exact:
            self._exact[b] = self.batch.get_model(b)
        return self._exact[b]

    def warned(self, active: np.ndarray) -> Sequence[int]:
        """The active simulations whose MuJoCo warning counters are set."""
        return np.flatnonzero(self.batch.warning[:, :, 1].any(axis=1) & active)

    def warning_stat(self, b: int) -> tuple[np.ndarray, np.ndarray]:
        return self.batch.warning[b, :, 1].copy(), self.batch.warning[b, :, 0].copy()

    def contacts(self, recorder: Recorder, active: np.ndarray, plant: Plant) -> None:
        if not self.persistent:  # read in step, before the chunk's last substep; at the start here
            if self._steps == 0:
                self._read_contacts(np.flatnonzero(active), recorder.rows - 1)
            return
        # Copying a simulation's MjData costs about a step, so only where two chassis are near
        # enough to touch (exact: a contact needs their bounding spheres to overlap), or always
        # when the wheel normal forces are recorded.
        if recorder.normal is None:
            kernels.chassis_near(self.qpos, active, plant.index.free_qpos, plant.reach, self._near)
            which = np.flatnonzero(self._near)
        else:
            which = np.flatnonzero(active)
        for b in which:
            self.batch.get_data(int(b), self._scratch)
            recorder.contacts(self._scratch, int(b))


def batch_plant(models: Sequence[mujoco.MjModel], scenarios: Sequence[Scenario],
                ) -> tuple[Plant, list[Controller] | None, tyres.SlipTyres | None]:  # fmt: skip
    """The :class:`Plant` of a batch's simulations (one model and scenario each), their controllers
    (``None`` in open loop) and, on the slip tyre, their :class:`~carform_mj.tyres.SlipTyres`: what
    the physics loop and the warp backend's device loop step.

    Raises:
        ValueError: for a batch open-loop in some entries only, or whose laws differ in graph
            topology, mode, leader, feedforward or steer_feedback.
    """
    phys = scenarios[0].physics
    resolved: dict[tuple[int, tuple[Any, ...]], world.WorldIndex] = {}  # one per model and cars
    indices = []
    for m, sc in zip(models, scenarios, strict=True):
        cars = tuple(world.vehicles(sc))
        if (id(m), cars) not in resolved:
            resolved[id(m), cars] = world.WorldIndex.from_model(m, cars)
        indices.append(resolved[id(m), cars])
    open_loop = [sc.control.open_loop for sc in scenarios]
    if any(open_loop) and not all(open_loop):
        raise ValueError("scenarios: a batch is open-loop for every entry or for none")
    controllers = None
    if not open_loop[0]:
        controllers = [physical_controller(sc, ix) for sc, ix in zip(scenarios, indices, strict=True)]
        c0 = controllers[0]
        for i, c in enumerate(controllers):
            same = (c.mode, c.leader, c.feedforward, c.steer_feedback) == (
                c0.mode, c0.leader, c0.feedforward, c0.steer_feedback)  # fmt: skip
            if not same or not np.array_equal(c.graph.edges, c0.graph.edges):
                raise ValueError(f"scenarios[{i}]: a batch shares the graph topology, mode, leader, "
                                 "feedforward and steer_feedback of scenarios[0]")  # fmt: skip
    plant = Plant(models, indices, controllers, slip_tyre=phys.tyre == "slip")
    slip = None
    if phys.tyre == "slip":
        slip = tyres.SlipTyres(models, indices, [sc.physics.tyre_stiffness for sc in scenarios],
                               [sc.physics.friction for sc in scenarios], phys.timestep)  # fmt: skip
    return plant, controllers, slip


def run_loop(sim: SingleSim | BatchSim, scenarios: list[Scenario], progress: Callable[[float], None] | None,
         *, normal_forces: bool) -> list[Rollout | PhysicsError]:  # fmt: skip
    """The physics loop of :func:`simulate` and :func:`simulate_batch`, for B simulations at once."""
    ref = scenarios[0]
    sim_cfg, phys = ref.sim, ref.physics
    plant, controllers, slip = batch_plant(sim.models, scenarios)
    drive = OpenLoopDrive(scenarios, plant, phys.control_dt) if controllers is None else None
    if slip is not None:
        sim.use_tyres(slip)
    graph = None if controllers is None else controllers[0].graph  # the open loop: no law, no channel
    channel, per_exchange = batch_channel([sc.network for sc in scenarios], graph,
                                          [sc.seed for sc in scenarios], phys.control_dt)  # fmt: skip
    if channel is not None:
        plant.connect(channel)
    nsim = plant.nsim

    per_record = round(sim_cfg.record_dt / phys.timestep)
    per_control = round(phys.control_dt / phys.timestep)
    n_rec = round(ref.duration / sim_cfg.record_dt)
    total = n_rec * per_record
    recorder = Recorder(sim.models[0], plant, n_rec + 1, normal_forces=normal_forces)
    if isinstance(sim, BatchSim):
        sim.prepare(plant, recorder, per_record)
    trajectories = [sc.trajectory for sc in scenarios]
    state = np.ascontiguousarray(np.stack([sc.poses[:, 3] for sc in scenarios]))
    active = np.ones(nsim, dtype=np.bool_)
    out: list[Rollout | PhysicsError | None] = [None] * nsim
    m_tab = md_tab = np.zeros((nsim, _BLOCK, 2))
    k0 = -_BLOCK
    step = 0
    running = nsim
    while True:
        if step % per_control == 0:
            k = step // per_control
            if k >= k0 + _BLOCK:  # m(t), ṁ(t) at the next block of control instants, per simulation
                k0 = k
                t_block = np.arange(k0, k0 + _BLOCK) * phys.control_dt
                if trajectories[0] is not None:
                    tabs = [tr.sample(t_block) for tr in trajectories]
                    m_tab = np.ascontiguousarray(np.stack([a for a, _ in tabs]))
                    md_tab = np.ascontiguousarray(np.stack([b for _, b in tabs]))
            if drive is not None:  # open loop: the input tables, no law
                drive.step(active, sim.qpos, sim.ctrl, k, phys.control_dt)
            else:
                if plant.channel is not None:  # measure, exchange over the channel, then the law
                    exchange = k // per_exchange if k % per_exchange == 0 else None
                    plant.measure_exchange(active, sim.qpos, state, exchange, k * phys.control_dt)
                plant.step(
                    active, sim.qpos, sim.qvel, sim.ctrl, state, m_tab, md_tab, k - k0, phys.control_dt
                )
        if step % per_record == 0:
            recorder.sample(sim.qpos, sim.qvel, sim.force)
            sim.contacts(recorder, active, plant)
            if progress is not None and recorder.rows % 500 == 0:
                progress(step * phys.timestep)
        if step == total or not running:
            break
        nxt = min((step // per_control + 1) * per_control, (step // per_record + 1) * per_record, total)
        raised = sim.step(active, nxt - step)
        step = nxt
        # Checked after every chunk, before the state is recorded or acted on. A non-finite state
        # raises BADQPOS/BADQVEL/BADQACC, so the warnings cover divergence too.
        stopped = {b: msg for b, msg in raised.items() if active[b]}
        for b in sim.warned(active):
            if b not in stopped:
                counts, lastinfo = sim.warning_stat(int(b))
                stopped[int(b)] = _warning_message(sim.models[b], counts, lastinfo, step * phys.timestep)
        # The bounded world: a runaway car stays finite (no MuJoCo warning) long before it overflows.
        free = plant.index.free_qpos
        inside = (np.abs(sim.qpos[:, free]) <= WORLD_LIMIT) & (np.abs(sim.qpos[:, free + 1]) <= WORLD_LIMIT)
        for b in np.flatnonzero(active & ~inside.all(axis=1)):
            if int(b) not in stopped:
                robot = int(np.flatnonzero(~inside[b])[0]) + 1
                stopped[int(b)] = (
                    f"physics: robot {robot} left the world (|x| or |y| beyond {WORLD_LIMIT:g} m, "
                    f"docs/scenarios.md, Limits) by t = {step * phys.timestep:.3f} s (the simulation "
                    "diverged)"
                )
        for b, message in stopped.items():
            if not message.startswith("physics:"):
                message = f"physics: MuJoCo error at t = {step * phys.timestep:.3f} s: {message}"
            active[b] = False
            running -= 1
            recorder.rows_of[b] = recorder.rows
            out[b] = PhysicsError(message, recorder.rollout(scenarios[b], sim_cfg.record_dt, b))
    if progress is not None:
        progress(ref.duration)
    for b in range(nsim):
        if out[b] is None:
            out[b] = recorder.rollout(scenarios[b], sim_cfg.record_dt, b)
    return out  # type: ignore[return-value]
