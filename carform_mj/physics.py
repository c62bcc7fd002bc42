"""Physics backend: the scenario's cars in MuJoCo, moved only by their wheel and steering servos.

Every control period the decentralized law of :mod:`carform_mj.control` runs on the *measured*
state -- rear-axle pose and yaw from the chassis free joint, β from the steering joint, α from the
``alpha`` site -- never on an ideal model's state. The anti-windup steering state of eq. (19) is
integrated by the controller over each period; the steering position servo tracks its saturated
value, the wheel velocity servos the wheel rates for the commanded v (front drive:
``φ̇ = l3·v/r``; rear drive: the electronic differential), and the command is held until the next
period. See ``docs/physics.md``.

Any MuJoCo warning (BADQACC, which also silently resets the state, BADQPOS, ...) stops the run
with a :class:`PhysicsError` naming the robot and joint, carrying what was recorded so far.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import mujoco
import numba
import numpy as np

from carform_mj import kinematics, world
from carform_mj.kinematic import CompiledLaw
from carform_mj.rollout import Rollout
from carform_mj.scenario import Scenario, is_multiple

_MIN_SLIP_SPEED = 0.1  # [m/s] below this, slip ratios and angles are not meaningful


class PhysicsError(RuntimeError):
    """The simulation diverged or MuJoCo warned; ``rollout`` holds the samples recorded before."""

    def __init__(self, message: str, rollout: Rollout | None) -> None:
        super().__init__(message)
        self.rollout = rollout


def vehicle_params(scenario: Scenario) -> list[world.VehicleParams]:
    """The MuJoCo robot parameters of every robot of ``scenario``.

    A scenario ``max_speed`` (front-wheel speed, m/s) becomes the wheel-speed limit
    ``max_speed / r``; without it the model's own limit stays (``VehicleParams`` default).
    """
    out = []
    for i, v in enumerate(scenario.vehicles):
        extra = {} if v.max_speed is None else {"max_wheel_speed": v.max_speed / v.wheel_radius}
        try:
            out.append(
                world.VehicleParams(
                    model=v.model,
                    l1=v.l1,
                    l3=v.l3,
                    e=v.e,
                    wheel_radius=v.wheel_radius,
                    steer_limit=v.steer_limit,
                    max_wheel_torque=v.max_wheel_torque,
                    max_steer_rate=v.max_steer_rate,
                    drive=v.drive,
                    **extra,
                )
            )
        except ValueError as err:
            raise ValueError(f"robots[{i + 1}]: {err}") from None
    if any(p.model != out[0].model for p in out):
        raise ValueError("robots: the physics backend needs every robot of one vehicle.model")
    return out


def effective_max_speed(scenario: Scenario) -> np.ndarray:
    """``(N,)`` front-wheel speed bound [m/s] the physics cars obey: ``max_speed`` where the
    scenario sets it, else the model's wheel-speed limit times the wheel radius."""
    return np.array([p.max_wheel_speed * p.wheel_radius for p in vehicle_params(scenario)])


def build_spec(scenario: Scenario) -> mujoco.MjSpec:
    """The assembled world of ``scenario``: the scene with one attached robot per car, at its pose."""
    spec = world.build_world(vehicle_params(scenario), scenario.poses)
    spec.option.timestep = scenario.physics.timestep
    for i in range(scenario.num_robots):
        for geom in spec.geoms:
            if geom.name.startswith(f"car{i}/") and geom.name.endswith("_contact"):
                geom.friction[0] = scenario.physics.friction
    return spec


@dataclass
class World:
    """A compiled world with its data and name index, ready to step from the scenario's poses."""

    spec: mujoco.MjSpec
    model: mujoco.MjModel
    data: mujoco.MjData
    index: world.WorldIndex

    @classmethod
    def from_scenario(cls, scenario: Scenario) -> World:
        spec = build_spec(scenario)
        model = spec.compile()
        data = mujoco.MjData(model)
        world.reset_home(model, data)
        return cls(spec, model, data, world.WorldIndex.from_model(model, vehicle_params(scenario)))


@numba.njit(cache=True)
def _contact_forces(geom, efc_address, efc_force, geom_slot, chassis_robot, out):
    """Sum each wheel's contact normal forces into ``out`` (flat robot·wheel slots) and return the
    number of chassis–chassis contacts between two different cars (crashes).

    With elliptic cones the first constraint row of a contact is its normal force; a contact with
    address −1 is excluded from the solver. Compiled: it runs every sample.
    """
    out[:] = 0.0
    crashes = 0
    for c in range(geom.shape[0]):
        a, b = geom[c, 0], geom[c, 1]
        slot = max(geom_slot[a], geom_slot[b])
        if slot >= 0 and efc_address[c] >= 0:
            out[slot] += efc_force[efc_address[c]]
        elif chassis_robot[a] >= 0 and chassis_robot[b] >= 0 and chassis_robot[a] != chassis_robot[b]:
            crashes += 1
    return crashes


class _Recorder:
    """Raw state at each recorded instant, turned into the rollout contract and diagnostics at the end.

    Per sample only copies are taken (qpos, qvel, actuator forces, α sites, per-wheel normal
    forces); poses, slip and saturation are derived afterwards, vectorized over time, so that the
    control loop costs little next to ``mj_step``.
    """

    def __init__(self, model: mujoco.MjModel, index: world.WorldIndex, capacity: int) -> None:
        self.index = index
        n, w = index.wheel_geom.shape
        self.qpos = np.empty((capacity, model.nq))
        self.qvel = np.empty((capacity, model.nv))
        self.alpha = np.empty((capacity, n, 2))
        self.normal = np.zeros((capacity, n * w))
        self.control = np.empty((capacity, n, 2))
        self.steer_state = np.empty((capacity, n))
        self.steer_target = np.empty((capacity, n))
        self.actuators = np.concatenate((index.wheel_actuator, index.steer_actuator), axis=1)
        self.force = np.empty((capacity, model.nu))  # all actuators: a plain copy per sample
        self.force_limit = np.abs(model.actuator_forcerange[self.actuators]).max(axis=-1)
        # geom id -> flat (robot, wheel) slot, -1 for every geom that is not a wheel contact
        self.geom_slot = np.full(model.ngeom, -1)
        self.geom_slot[index.wheel_geom.ravel()] = np.arange(n * w)
        self.chassis_robot = np.full(model.ngeom, -1)  # geom id -> robot, for chassis envelopes
        self.chassis_robot[index.chassis_geom] = np.arange(n)
        self.car_contacts = np.zeros(capacity, dtype=np.int64)
        self.rows = 0

    def sample(self, model: mujoco.MjModel, data: mujoco.MjData, control: np.ndarray,
               steer_state: np.ndarray, steer_target: np.ndarray) -> None:  # fmt: skip
        r = self.rows
        self.qpos[r] = data.qpos
        self.qvel[r] = data.qvel
        self.alpha[r] = world.measured_alpha(model, data, self.index, refresh=False)
        self.force[r] = data.actuator_force
        self.control[r] = control
        self.steer_state[r] = steer_state
        self.steer_target[r] = steer_target
        ncon = data.ncon
        if ncon:
            # The contacts are those of the last step's start (mj_step does not recompute them
            # after integrating): the forces lag the other samples by one timestep.
            contact = data.contact
            self.car_contacts[r] = _contact_forces(
                contact.geom,
                contact.efc_address,
                data.efc_force,
                self.geom_slot,
                self.chassis_robot,
                self.normal[r],
            )
        self.rows += 1

    def rollout(self, scenario: Scenario, record_dt: float) -> Rollout:
        """The rollout contract of the samples so far, with the physics diagnostics as extras."""
        from carform_mj.runner import make_rollout  # runner imports this module lazily

        ix, rows = self.index, self.rows
        n, w = ix.wheel_geom.shape
        qpos, qvel = self.qpos[:rows], self.qvel[:rows]
        pose = world.pose_from_qpos(ix, qpos)
        knuckles = qpos[:, ix.steer_qpos]  # (T, N, S)
        quat = qpos[:, ix.free_qpos[:, None] + np.arange(3, 7)].reshape(-1, 4)

        # Wheel-centre velocities: the chassis's linear velocity (world frame) plus its angular
        # velocity (body frame in qvel, rotated to the world) crossed with the fixed wheel offset.
        v_origin = qvel[:, ix.free_dof[:, None] + np.arange(3)]
        omega_local = qvel[:, ix.free_dof[:, None] + np.arange(3, 6)]
        rot = np.empty((quat.shape[0], 9))
        for k in range(quat.shape[0]):  # mju_quat2Mat is per quaternion; T·N small matrices
            mujoco.mju_quat2Mat(rot[k], quat[k])
        rot = rot.reshape(rows, n, 3, 3)
        omega = np.einsum("tnij,tnj->tni", rot, omega_local)
        offset = np.concatenate((ix.wheel_xy, np.zeros((n, w, 1))), axis=-1)  # (N, W, 3) chassis frame
        arm = np.einsum("tnij,nwj->tnwi", rot, offset)
        v_wheel = v_origin[:, :, None] + np.cross(omega[:, :, None], arm)
        delta = np.where(ix.wheel_steer >= 0, knuckles[..., np.maximum(ix.wheel_steer, 0)], 0.0)
        heading = pose[..., 2:3] + delta
        v_long = v_wheel[..., 0] * np.cos(heading) + v_wheel[..., 1] * np.sin(heading)
        v_lat = -v_wheel[..., 0] * np.sin(heading) + v_wheel[..., 1] * np.cos(heading)
        rim = qvel[:, ix.wheel_dof] * ix.wheel_radius[:, None]
        extras = {
            "wheel_slip": (rim - v_long)
            / np.maximum(np.maximum(np.abs(v_long), np.abs(rim)), _MIN_SLIP_SPEED),
            "wheel_slip_angle": np.arctan2(v_lat, np.maximum(np.abs(v_long), _MIN_SLIP_SPEED)),
            "wheel_normal_force": self.normal[:rows].reshape(rows, n, w),
            "actuator_saturated": np.abs(self.force[:rows][:, self.actuators]) >= 0.999 * self.force_limit,
            "steer_target": self.steer_target[:rows],
            "car_contacts": self.car_contacts[:rows],
        }
        t = np.arange(rows) * record_dt
        return make_rollout(scenario, t, pose, self.steer_state[:rows], self.control[:rows],
                            alpha=self.alpha[:rows], extras=extras)  # fmt: skip


def _warning_message(model: mujoco.MjModel, data: mujoco.MjData, t: float) -> str:
    """One line naming the MuJoCo warnings raised so far, the time, and the robot/joint if known."""
    counts = data.warning.number
    kinds = [mujoco.mjtWarning(k).name.removeprefix("mjWARN_") for k in np.flatnonzero(counts)]
    where = ""
    for k in np.flatnonzero(counts):
        info = int(data.warning.lastinfo[k])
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
    # MuJoCo's default handler would print each warning to stderr and append it to MUJOCO_LOG.TXT
    # in the working directory; the run reports it itself (data.warning -> PhysicsError).
    previous = mujoco.get_mju_user_warning()
    mujoco.set_mju_user_warning(lambda message: None)
    try:
        return _simulate(scenario, progress)
    finally:
        mujoco.set_mju_user_warning(previous)


def _simulate(scenario: Scenario, progress: Callable[[float], None] | None) -> Rollout:
    sim, phys = scenario.sim, scenario.physics
    if not is_multiple(sim.record_dt, phys.timestep):
        raise ValueError(
            f"sim.record_dt: {sim.record_dt} must be a whole multiple of physics.timestep = {phys.timestep}"
        )
    w = World.from_scenario(scenario)
    model, data, index = w.model, w.data, w.index
    ctrl = scenario.controller()
    law = CompiledLaw(ctrl)
    internal = ctrl.steer_feedback == "internal"

    per_record = round(sim.record_dt / phys.timestep)
    per_control = round(phys.control_dt / phys.timestep)
    n_rec = round(scenario.duration / sim.record_dt)
    total = n_rec * per_record
    recorder = _Recorder(model, index, n_rec + 1)
    # m(t), ṁ(t) at every control instant, evaluated at once.
    t_control = np.arange(total // per_control + 1) * phys.control_dt
    if scenario.trajectory is not None:
        m_tab, md_tab = scenario.trajectory.sample(t_control)
    else:
        m_tab = md_tab = np.zeros((len(t_control), 2))

    steer_state = scenario.poses[:, 3].copy()
    warnings = data.warning.number  # a live view of MuJoCo's counters: one read per chunk is cheap
    step = 0
    while True:
        mujoco.mj_kinematics(model, data)  # site positions at this instant, for control and record
        if step % per_control == 0:
            k = step // per_control
            pose = world.measured_pose(model, data, index)
            if internal:  # the law's α is then the point of the fed-back pose, not the site
                fb = ctrl.feedback_pose(pose, steer_state)
                alpha = kinematics.alpha(fb, ctrl.l3, ctrl.e)
            else:
                alpha = world.measured_alpha(model, data, index, refresh=False)
            # The law, then eq. (19) over the coming period; the servo tracks the saturated state.
            # The record keeps the state the command was computed from (held with the command).
            steer_held = steer_state
            command, steer_state, target = law.step(
                pose, steer_state, m_tab[k], md_tab[k], alpha, phys.control_dt
            )
            applied = world.apply_inputs(model, data, index, command[:, 0], target, dt=phys.control_dt)
            command[:, 0] = applied[:, 0]
            target = applied[:, 1]
        if step % per_record == 0:
            recorder.sample(model, data, command, steer_held, target)
            if progress is not None and recorder.rows % 500 == 0:
                progress(step * phys.timestep)
        if step == total:
            break
        nxt = min((step // per_control + 1) * per_control, (step // per_record + 1) * per_record, total)
        mujoco.mj_step(model, data, nstep=nxt - step)
        step = nxt
        # Checked after every chunk, before the state is recorded or acted on. A non-finite state
        # raises BADQPOS/BADQVEL/BADQACC, so the warnings cover divergence too.
        if warnings.any():
            message = _warning_message(model, data, step * phys.timestep)
            raise PhysicsError(message, recorder.rollout(scenario, sim.record_dt))
    if progress is not None:
        progress(scenario.duration)
    return recorder.rollout(scenario, sim.record_dt)
