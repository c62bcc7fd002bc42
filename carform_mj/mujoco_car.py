"""The MuJoCo car as the controller and the actuated model see it: its law, actuators and references.

Three things both the physics backend and the actuated backend (:mod:`carform_mj.backends.actuated`)
need, kept here so that neither imports the other:

* :func:`physical_controller`, the scenario's law as the MuJoCo cars run it (their steering range,
  the saturation-aware law's speed bounds);
* :class:`Actuators`, every robot's actuator constants, read from the compiled MJCF (servo gains,
  torque and speed limits, geometry) and from the identified inertias shipped with the models
  (``models/identified_<model>.json``, written by ``carform identify``, see models/README.md);
* the numpy references of the compiled actuated dynamics: :func:`actuated_rates` (of
  :func:`carform_mj.kernels.actuated_rates`) and :func:`servo_commands` (of
  :func:`carform_mj.kernels.actuated_targets`).

The model, per robot (docs/actuated-backend.md): the pose of eq. (2) driven by the actual steering
angle β and input v; β behind the steering position servo (``kp``, ``kv``, its force range) on the
steering inertia J_s; v behind the wheel velocity servos (``kv`` and force range per driven wheel)
on the rolling inertia referred to v, ``J_v = J_roll·(l3/r)²``, ``J_roll`` the inertia referred to a
driven wheel's rate (M·r² + ΣI_wheel for the tricycle). The law runs every ``physics.control_dt``
and its commands are held in between.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import mujoco
import numpy as np

from carform_mj import carmodel, control, kernels, world
from carform_mj.resources import MODELS_DIR
from carform_mj.trajectory import speed_change
from carform_mj.vehicle import GRAVITY, LATERAL_GRIP, Vehicle

if TYPE_CHECKING:
    from carform_mj.control import Controller
    from carform_mj.scenario import Scenario


def identified_path(model: str) -> Path:
    """The shipped identified constants of robot file ``model`` (``"tricycle"``, ``"ackermann"``)."""
    return MODELS_DIR / f"identified_{model}.json"


@functools.cache
def identified(model: str) -> dict[str, Any]:
    """The identified constants of robot file ``model`` (:func:`identified_path`), as written by
    :func:`carform_mj.identify.identify`.

    Raises:
        ValueError: for a model without shipped constants (naming the file and how to write it).
    """
    path = identified_path(model)
    if not path.is_file():
        raise ValueError(f"vehicle.model: no identified actuator constants for {model!r} ({path.name}); "
                         f"write them with `carform identify {model}`")  # fmt: skip
    return json.loads(path.read_text(encoding="utf-8"))


def physical_controller(scenario: Scenario, index: world.WorldIndex | Actuators) -> Controller:
    """The scenario's law as the MuJoCo cars run it, on ``index``'s (N,) ``steer_limit``,
    ``max_wheel_speed``, ``wheel_radius`` and ``l3`` (a world's index, or the robots' actuators).

    A robot without ``steer_limit`` steers within its model's mechanical range
    (:attr:`carform_mj.vehicle.Vehicle.physical_steer_limit`), and the law runs its anti-windup
    at that range. The saturation-aware law also bounds its α̇ by what the wheels can do: its
    ``v_max`` is the cars' effective front-wheel speed bound over l3
    (:func:`carform_mj.world.effective_max_speed`), and a robot without ``max_lateral_accel`` keeps
    its front wheel within :data:`carform_mj.vehicle.LATERAL_GRIP` of the tyres' friction limit;
    its feedback is never faster than the drive can brake from, at its traction limit
    ``drive_accel`` (:func:`carform_mj.control.braking_feedback`).
    The physics and the actuated backends both run this law.
    """
    c = scenario.controller()
    changes: dict[str, Any] = {}
    if not np.array_equal(c.steer_limit, index.steer_limit):
        changes["steer_limit"] = index.steer_limit
    if c.law == "saturation_aware":
        changes["v_max"] = np.minimum(c.v_max, index.max_wheel_speed * index.wheel_radius / index.l3)
        grip = LATERAL_GRIP * scenario.physics.friction * GRAVITY
        changes["lateral_accel"] = np.where(np.isfinite(c.lateral_accel), c.lateral_accel, grip)
        changes["brake_accel"] = np.array(index.drive_accel, dtype=np.float64)
    return dataclasses.replace(c, **changes) if changes else c


@functools.lru_cache(maxsize=16)
def vehicle_world(vehicles: tuple[Vehicle, ...]) -> tuple[mujoco.MjModel, world.WorldIndex]:
    """The compiled world of ``vehicles`` (cars 10 m apart, at rest) and its index: what the actuated
    backend reads its constants from. Cached: a sweep's scenarios share their robots."""
    poses = np.zeros((len(vehicles), 4))
    poses[:, 0] = 10.0 * np.arange(len(vehicles))
    _, model = world.assemble(list(vehicles), poses)
    return model, world.WorldIndex.from_model(model, vehicles)


TURN_BETA = 0.4
"""[rad] the steering angle at which :func:`mass_matrix_inertias` evaluates the turning car's
rolling inertia (J(β) = J(0) + J_turn·sin²β holds exactly for both robot files, tested)."""


def rolling_inertia(model: mujoco.MjModel, index: world.WorldIndex, beta: float) -> np.ndarray:
    """``(N,)`` ``u(β)ᵀ·M·u(β)`` [kg·m²]: the rolling inertia referred to v [1/s] at steering angle
    ``beta`` [rad], from MuJoCo's joint-space inertia M with the knuckles turned to ``beta``; ``u`` is
    the motion of eq. (2) per unit v (the rear axle at l3·cos β along the heading, the yaw rate
    sin β, every wheel at its no-slip rate, no steering motion)."""
    data = mujoco.MjData(model)
    world.reset_home(model, data)
    n = index.num_robots
    betas = np.full(n, float(beta))
    knuckles = (
        carmodel.ackermann_angles(betas, index.l1, index.l3) if index.model == "ackermann" else betas[:, None]
    )
    data.qpos[index.steer_qpos] = knuckles
    mujoco.mj_forward(model, data)
    full = np.zeros((model.nv, model.nv))
    mujoco.mj_fullM(model, data, full)
    rates = world.wheel_rates(index, betas, knuckles)
    out = np.empty(n)
    for i in range(n):
        u = np.zeros(model.nv)
        d = index.free_dof[i]
        u[d] = index.l3[i] * math.cos(beta)  # the car stands at θ = 0 (vehicle_world)
        u[d + 5] = math.sin(beta)  # the free joint's angular velocity is in the body frame
        u[index.wheel_dof[i]] = rates[i]
        out[i] = u @ full @ u
    return out


def mass_matrix_inertias(
    model: mujoco.MjModel, index: world.WorldIndex
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(J_s, J_roll, J_turn)`` (N,) [kg·m²] of every robot from MuJoCo's joint-space inertia: the
    steering joint's diagonal entry (the first steering joint) at rest; the rolling inertia at β = 0
    referred to a driven wheel's rate, :func:`rolling_inertia` times (r/l3)²; and the change of that
    rolling inertia per sin²β (negative: a turning car's chassis moves less per unit v), evaluated
    at :data:`TURN_BETA`."""
    data = mujoco.MjData(model)
    world.reset_home(model, data)
    full = np.zeros((model.nv, model.nv))
    mujoco.mj_fullM(model, data, full)
    steer = full[index.steer_dof[:, 0], index.steer_dof[:, 0]]
    scale = (index.wheel_radius / index.l3) ** 2
    straight = rolling_inertia(model, index, 0.0)
    turn = (rolling_inertia(model, index, TURN_BETA) - straight) / math.sin(TURN_BETA) ** 2
    return steer, straight * scale, turn * scale


@dataclass(frozen=True, eq=False)
class Actuators:
    """Every robot's actuator constants, ``(N,)`` unless noted (N robots, W wheels per robot).

    Attributes:
        steer_inertia: J_s [kg·m²]; steer_kp [N·m/rad], steer_kv [N·m·s/rad], steer_force [N·m]:
            the steering position servo (MJCF ``position``: kp, kv, forcerange).
        roll_inertia: J_roll [kg·m²], the rolling inertia referred to a driven wheel's rate (β = 0).
        roll_turn: its change per sin²β [kg·m²] (:func:`mass_matrix_inertias`).
        wheel_kv, wheel_force: ``(N, W)`` each wheel servo's gain [N·m·s/rad] (0: not driven) and
            torque limit [N·m] (MJCF ``velocity``).
        wheel_xy: ``(N, W, 2)`` wheel centres [m]; wheel_steer: ``(W,)`` their steering columns.
        l1, l3, wheel_radius [m]; steer_limit [rad]; max_steer_rate [rad/s] (``inf``: none);
            max_wheel_speed [rad/s].
        drive_lead [s], drive_accel [m/s²]: the physics backend's drive feedforward for the
            saturation-aware law (:func:`carform_mj.kernels.drive_feedforward`, ``WorldIndex``).
        ackermann: whether the robots are Ackermann cars.
    """

    steer_inertia: np.ndarray
    steer_kp: np.ndarray
    steer_kv: np.ndarray
    steer_force: np.ndarray
    roll_inertia: np.ndarray
    roll_turn: np.ndarray
    wheel_kv: np.ndarray
    wheel_force: np.ndarray
    wheel_xy: np.ndarray
    wheel_steer: np.ndarray
    l1: np.ndarray
    l3: np.ndarray
    wheel_radius: np.ndarray
    steer_limit: np.ndarray
    max_steer_rate: np.ndarray
    max_wheel_speed: np.ndarray
    drive_lead: np.ndarray
    drive_accel: np.ndarray
    ackermann: bool

    @classmethod
    def from_model(cls, model: mujoco.MjModel, index: world.WorldIndex,
                   inertias: tuple[np.ndarray, np.ndarray] | None = None) -> Actuators:  # fmt: skip
        """Read the servos and limits of ``index``'s robots from ``model``.

        Args:
            inertias: ``(J_s, J_roll)`` (N,) to use; ``None``: the identified ones of the robot file
                (:func:`identified`), scaled by the ratio of this model's mass-matrix inertias to
                those of the shipped file (:func:`mass_matrix_inertias`), so that a robot with
                another geometry keeps the identified correction. ``J_turn`` is the mass matrix's,
                scaled as ``J_roll``.
        """
        steer_mm, roll_mm, turn_mm = mass_matrix_inertias(model, index)
        if inertias is None:
            fit = identified(index.model)
            steer = fit["steer_inertia"]["value"] * steer_mm / fit["steer_inertia"]["mass_matrix"]
            roll = fit["roll_inertia"]["value"] * roll_mm / fit["roll_inertia"]["mass_matrix"]
        else:
            steer, roll = (np.asarray(x, dtype=np.float64) for x in inertias)
        s, w = index.steer_actuator[:, 0], index.wheel_actuator
        return cls(
            steer_inertia=np.asarray(steer, dtype=np.float64),
            steer_kp=model.actuator_gainprm[s, 0].copy(),
            steer_kv=-model.actuator_biasprm[s, 2],  # MuJoCo's position servo: bias −kp·q − kv·q̇
            steer_force=np.abs(model.actuator_forcerange[s]).max(axis=-1),
            roll_inertia=np.asarray(roll, dtype=np.float64),
            roll_turn=turn_mm * np.asarray(roll, dtype=np.float64) / roll_mm,
            wheel_kv=model.actuator_gainprm[w, 0].copy(),
            wheel_force=np.abs(model.actuator_forcerange[w]).max(axis=-1),
            wheel_xy=np.array(index.wheel_xy),
            wheel_steer=np.array(index.wheel_steer, dtype=np.int64),
            l1=np.array(index.l1),
            l3=np.array(index.l3),
            wheel_radius=np.array(index.wheel_radius),
            steer_limit=np.array(index.steer_limit),
            max_steer_rate=np.array(index.max_steer_rate),
            max_wheel_speed=np.array(index.max_wheel_speed),
            drive_lead=np.array(index.drive_lead),
            drive_accel=np.array(index.drive_accel),
            ackermann=index.model == "ackermann",
        )

    @classmethod
    def of_vehicles(cls, vehicles: Sequence[Vehicle]) -> Actuators:
        """The actuators of robots ``vehicles`` (of one model), each read from a one-car world of its
        own parameters (:func:`vehicle_actuators`, cached): the cost does not grow with N² as one
        world's mass matrix would."""
        parts = [vehicle_actuators(v) for v in vehicles]
        if any(p.ackermann != parts[0].ackermann for p in parts):
            raise ValueError("robots: the actuated backend needs every robot of one vehicle.model")
        arrays = {f.name: np.concatenate([getattr(p, f.name) for p in parts]) for f in dataclasses.fields(cls)
                  if f.name not in ("wheel_steer", "ackermann")}  # fmt: skip
        return cls(**arrays, wheel_steer=parts[0].wheel_steer, ackermann=parts[0].ackermann)

    @property
    def v_inertia(self) -> np.ndarray:
        """``(N,)`` J_v = J_roll·(l3/r)² [kg·m²]: the rolling inertia referred to v [1/s] at β = 0."""
        return self.roll_inertia * (self.l3 / self.wheel_radius) ** 2

    @property
    def v_turn(self) -> np.ndarray:
        """``(N,)`` the change of J_v per sin²β [kg·m²]: ``J_v(β) = v_inertia + v_turn·sin²β``."""
        return self.roll_turn * (self.l3 / self.wheel_radius) ** 2


@functools.lru_cache(maxsize=64)
def vehicle_actuators(vehicle: Vehicle) -> Actuators:
    """The (1-robot) :class:`Actuators` of ``vehicle``, from its one-car world (cached)."""
    return Actuators.from_model(*vehicle_world((vehicle,)))


def act_table(actuators: list[Actuators], laws: Sequence[str] | None = None) -> np.ndarray:
    """The ``(NUM_ACT, B, N)`` table of B batch entries' actuators (rows ``kernels.A_*``); the drive
    feedforward's lead only for entries whose law (``laws``, default none) is saturation-aware,
    as in the physics backend."""
    rows = {
        kernels.A_STEER_INERTIA: "steer_inertia", kernels.A_STEER_KP: "steer_kp",
        kernels.A_STEER_KV: "steer_kv", kernels.A_STEER_FORCE: "steer_force",
        kernels.A_V_INERTIA: "v_inertia", kernels.A_V_TURN: "v_turn", kernels.A_L1: "l1", kernels.A_L3: "l3",
        kernels.A_RADIUS: "wheel_radius", kernels.A_STEER_LIMIT: "steer_limit",
        kernels.A_MAX_STEER_RATE: "max_steer_rate", kernels.A_MAX_WHEEL_SPEED: "max_wheel_speed",
        kernels.A_LEAD: "drive_lead", kernels.A_ACCEL: "drive_accel",
    }  # fmt: skip
    a = np.zeros((kernels.NUM_ACT, len(actuators), len(actuators[0].l3)))
    for b, act in enumerate(actuators):
        for r, name in rows.items():
            a[r, b] = getattr(act, name)
        if laws is None or laws[b] != "saturation_aware":
            a[kernels.A_LEAD, b] = 0.0
    return a


def actuation(actuators: list[Actuators], laws: Sequence[str] | None = None) -> kernels.Actuation:
    """The :class:`~carform_mj.kernels.Actuation` of B batch entries' actuators: :func:`act_table`
    (``laws`` as there) and the wheel servos, stacked; the steering model is the first entry's."""
    return kernels.Actuation(
        table=act_table(actuators, laws),
        wheel_kv=np.ascontiguousarray(np.stack([act.wheel_kv for act in actuators])),
        wheel_force=np.ascontiguousarray(np.stack([act.wheel_force for act in actuators])),
        wheel_xy=np.ascontiguousarray(np.stack([act.wheel_xy for act in actuators])),
        wheel_steer=np.ascontiguousarray(actuators[0].wheel_steer, dtype=np.int64),
        ackermann=actuators[0].ackermann,
    )


def knuckle_angles(act: Actuators, beta: np.ndarray) -> np.ndarray:
    """``(N, W)`` each wheel's steering-joint angle [rad] at the steering angles ``beta`` (N,)."""
    if act.ackermann:
        knuckles = carmodel.ackermann_angles(beta, act.l1, act.l3)
    else:
        knuckles = beta[:, None]
    steered = act.wheel_steer >= 0
    return np.where(steered, knuckles[:, np.maximum(act.wheel_steer, 0)], 0.0)


def rolling_rates(act: Actuators, beta: np.ndarray) -> np.ndarray:
    """``(N, W)`` every wheel's no-slip rate per unit v [rad] at ``beta`` (N,): the car moves as in
    eq. (2) and each wheel rolls along its heading (:func:`carform_mj.world.wheel_rates`)."""
    sb, cb = np.sin(beta)[:, None], np.cos(beta)[:, None]
    vx = act.l3[:, None] * cb - act.wheel_xy[..., 1] * sb
    vy = act.wheel_xy[..., 0] * sb
    delta = knuckle_angles(act, beta)
    return (vx * np.cos(delta) + vy * np.sin(delta)) / act.wheel_radius[:, None]


def actuated_rates(act: Actuators, x: np.ndarray, steer_cmd: np.ndarray, wheel_cmd: np.ndarray) -> np.ndarray:
    """The actuated car's rates, the numpy reference of :func:`carform_mj.kernels.actuated_rates`.

    Args:
        act: the N robots' actuators.
        x: ``(N, 6)`` state (x, y, θ, β, β̇, v) [m, m, rad, rad, rad/s, 1/s].
        steer_cmd: ``(N,)`` held steering targets [rad].
        wheel_cmd: ``(N, W)`` held wheel-rate targets [rad/s].

    Returns:
        ``(N, 6)`` the time derivative of ``x``.
    """
    th, beta, beta_rate, v = x[:, 2], x[:, 3], x[:, 4], x[:, 5]
    speed = act.l3 * np.cos(beta) * v
    torque = np.clip(act.steer_kp * (steer_cmd - beta) - act.steer_kv * beta_rate, -act.steer_force,
                     act.steer_force)  # fmt: skip
    rho = rolling_rates(act, beta)
    wheel = np.clip(act.wheel_kv * (wheel_cmd - rho * v[:, None]), -act.wheel_force, act.wheel_force)
    force = (rho * wheel * (act.wheel_kv != 0)).sum(axis=1)
    sb, cb = np.sin(beta), np.cos(beta)
    accel = (force - act.v_turn * sb * cb * beta_rate * v) / (act.v_inertia + act.v_turn * sb**2)
    return np.stack([speed * np.cos(th), speed * np.sin(th), sb * v, beta_rate, torque / act.steer_inertia,
                     accel], axis=1)  # fmt: skip


def servo_commands(act: Actuators, x: np.ndarray, v: np.ndarray, target: np.ndarray, steer_cmd: np.ndarray,
                   dt: float, ref_accel: float | None = None, measured: np.ndarray | None = None,
                   slip_gain: float = 0.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:  # fmt: skip
    """The servo targets for the law's ``v`` (N,) [1/s] and steering ``target`` (N,) [rad], the numpy
    reference of :func:`carform_mj.kernels.actuated_targets` (that of
    :func:`carform_mj.world.apply_inputs` on the actuated state ``x`` (N, 6)).

    With ``ref_accel``, the reference's speed change d|ṁ|/dt [m/s²]
    (:func:`carform_mj.trajectory.speed_change`), each driven wheel's target also gets the drive
    feedforward ``drive_lead·clip(ρ·r/l3·ref_accel, ±drive_accel)``, and with ``measured`` (N,) each
    car's measured v [1/s], its wheels turn at :func:`carform_mj.world.drive_speed` of ``slip_gain``
    (the dynamic body's cars, as the physics backend's on the slip tyre).

    Returns:
        ``(steer_cmd, wheel_cmd, v)``: the new steering target (moved from the held ``steer_cmd``
        by at most ``max_steer_rate·dt``), the wheel-rate targets (N, W) [rad/s], the applied v.
    """
    goal = np.clip(target, -act.steer_limit, act.steer_limit)
    step = act.max_steer_rate * dt
    limited = np.isfinite(act.max_steer_rate)
    goal = np.where(limited, steer_cmd + np.clip(goal - steer_cmd, -step, step), goal)
    rho = rolling_rates(act, x[:, 3])
    peak = np.where(act.wheel_kv != 0, np.abs(rho), 0.0).max(axis=1)
    over = peak * np.abs(v) > act.max_wheel_speed
    v = np.where(over, v * act.max_wheel_speed / np.where(over, peak * np.abs(v), 1.0), v)
    drive = v
    if ref_accel is not None and measured is not None:
        drive = world.drive_speed(v, measured, slip_gain)
    wheel = rho * drive[:, None]
    if ref_accel is not None:
        accel = np.clip(rho * (act.wheel_radius / act.l3)[:, None] * ref_accel, -act.drive_accel[:, None],
                        act.drive_accel[:, None])  # fmt: skip
        wheel = wheel + np.where(act.wheel_kv != 0, act.drive_lead[:, None] * accel, 0.0)
    return goal, wheel, v


def reference_rollout(controller: Controller, act: Actuators, trajectory: Any, poses: np.ndarray,
                      duration: float, *, h: float,
                      control_dt: float) -> tuple[np.ndarray, np.ndarray]:  # fmt: skip
    """The actuated closed loop in numpy: the reference of :func:`carform_mj.kernels.actuated_entry`.

    Every ``control_dt`` (a multiple of ``h``): :meth:`~carform_mj.control.Controller.command` on
    the state's pose (α by eq. 6 of the fed-back pose; v measured for the saturation-aware law, and
    its v through :func:`carform_mj.control.blocked_escape`),
    one explicit-Euler period of the anti-windup state, :func:`servo_commands`; in between, RK4 of
    :func:`actuated_rates` with step ``h`` under the held targets. Slow (numpy per step): for tests.

    Args:
        controller: the law (:func:`physical_controller`); act: the N robots' actuators.
        trajectory: m(t) (``sample(t) -> (m, ṁ)``), or ``None`` in formation mode.
        poses: ``(N, 4)`` start poses, β the initial steering angle and anti-windup state.

    Returns:
        ``(t, x)``: the control instants ``(K,)`` [s] and the state ``(K, N, 6)`` at each, before
        its control step.
    """
    x = np.zeros((len(poses), kernels.ACT_STATE))
    x[:, :4] = poses
    state = np.array(poses[:, 3], dtype=np.float64)
    steer_cmd, wheel_cmd = state.copy(), np.zeros(act.wheel_kv.shape)
    timer, direction, along = np.zeros(len(poses)), np.zeros(len(poses)), np.zeros(len(poses))  # the escape
    per_control = round(control_dt / h)
    times, states = [], []
    ks = controller.ks
    steps = round(duration / control_dt) + 1
    if trajectory is None:
        m_tab, md_tab = np.zeros((steps, 2)), np.zeros((steps, 2))
    else:
        m_tab, md_tab = (
            np.asarray(tab).reshape(-1, 2) for tab in trajectory.sample(np.arange(steps) * control_dt)
        )
    # The drive lead follows the reference's speed change (0 at the first instant and in formation).
    lead = controller.mode == "marching" and controller.law == "saturation_aware"
    ref_accel = speed_change(md_tab, control_dt) if lead else None
    for k in range(steps):
        times.append(k * control_dt)
        states.append(x.copy())
        m, m_dot = m_tab[k], md_tab[k]
        speed = x[:, kernels.X_V] if controller.law == "saturation_aware" else None
        v, u = controller.command(x[:, :4], state, m, m_dot, speed=speed)
        if speed is not None:  # a car held by another backs off, as in physics
            v_max = np.where(np.isfinite(controller.v_max), controller.v_max, 0.0)
            v, timer, direction, along = control.blocked_escape(v, speed, v_max, timer, direction, along,
                                                                control_dt, controller.escape)  # fmt: skip
        limit = controller.steer_limit
        state = state + control_dt * (u - ks * (state - np.clip(state, -limit, limit)))
        lead_k = None if ref_accel is None else ref_accel[k]
        steer_cmd, wheel_cmd, _ = servo_commands(act, x, v, np.clip(state, -limit, limit), steer_cmd,
                                                 control_dt, lead_k)  # fmt: skip
        for _ in range(per_control):
            k1 = actuated_rates(act, x, steer_cmd, wheel_cmd)
            k2 = actuated_rates(act, x + 0.5 * h * k1, steer_cmd, wheel_cmd)
            k3 = actuated_rates(act, x + 0.5 * h * k2, steer_cmd, wheel_cmd)
            k4 = actuated_rates(act, x + h * k3, steer_cmd, wheel_cmd)
            x = x + h / 6.0 * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
    return np.array(times), np.array(states)
