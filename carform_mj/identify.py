"""``carform identify MODEL``: fit the actuated model's inertias to step responses of the MuJoCo car.

The actuated backend (:mod:`carform_mj.backends.actuated`) takes its servo gains and torque and
speed limits from the compiled MJCF; what it fits are the two inertias those servos drive:

* **J_s**, the steering inertia, from steps of the steering target while the car rolls at a
  steady speed (a small step the servo follows linearly, a large one it follows at its torque limit);
* **J_roll**, the rolling inertia referred to a driven wheel's rate, from steps of the wheel-speed
  target from rest (a small step below the wheel servos' torque limit, a large one that accelerates
  at it).

Each experiment drives one car in MuJoCo through :func:`carform_mj.world.apply_inputs`, every
``physics.control_dt`` with the physics backend's defaults, exactly the servo path of the physics
backend, and records β, β̇ and v at every timestep. The model replays the same held servo targets
from the same state with :func:`carform_mj.kernels.actuated_rates` (the backend's dynamics, RK4 at
the physics timestep), and each inertia minimizes the summed squared error, each experiment's
normalized by its amplitude. The fit's residuals (RMS, and RMS over the amplitude) are written with
the constants; the mass-matrix inertias (:func:`carform_mj.mujoco_car.mass_matrix_inertias`) are
written beside them, to show what the fit adds.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import mujoco
import numpy as np
from scipy.optimize import minimize_scalar

from carform_mj import kernels, mujoco_car, world
from carform_mj.scenario import PhysicsConfig
from carform_mj.vehicle import MODELS, Vehicle

CRUISE_SPEED = 2.0  # [m/s] front-wheel speed the steering steps are made at
SETTLE = 2.0  # [s] driving at CRUISE_SPEED before a steering step


@dataclass(frozen=True)
class Experiment:
    """One step response: ``kind`` ``"steer"`` (steering target 0 → ``amplitude`` [rad] at
    ``CRUISE_SPEED``, after ``SETTLE`` s) or ``"wheel"`` (front-wheel speed target 0 → ``amplitude``
    [m/s] from rest); recorded for ``duration`` [s] after the step."""

    name: str
    kind: str
    amplitude: float
    duration: float


def experiments(model: mujoco.MjModel, index: world.WorldIndex, vehicle: Vehicle) -> list[Experiment]:
    """The four steps of ``vehicle``, sized from its servos: small ones at 30 % (steering) and 70 %
    (wheels) of the torque limit over the gain, large ones that saturate (85 % of the steering
    range; 4 m/s, torque-limited for about a second)."""
    act = mujoco_car.Actuators.from_model(model, index, inertias=(np.ones(1), np.ones(1)))
    driven = act.wheel_kv[0] != 0
    steer_small = 0.3 * act.steer_force[0] / act.steer_kp[0]
    wheel_small = 0.7 * (act.wheel_force[0][driven] / act.wheel_kv[0][driven]).min() * vehicle.wheel_radius
    return [
        Experiment("steer_small", "steer", float(steer_small), 0.6),
        Experiment("steer_large", "steer", 0.85 * vehicle.physical_steer_limit, 0.8),
        Experiment("wheel_small", "wheel", float(wheel_small), 1.0),
        Experiment("wheel_large", "wheel", 4.0, 2.5),
    ]


@dataclass
class Response:
    """A recorded step response: ``t`` (T,) [s] from the step; ``x0`` (6,) the state at the step;
    ``steer_cmd`` (P,) and ``wheel_cmd`` (P, W) the servo targets held over each control period
    (``per_control`` timesteps each); ``beta`` (T,) [rad] and ``v`` (T,) [1/s] measured."""

    t: np.ndarray
    x0: np.ndarray
    steer_cmd: np.ndarray
    wheel_cmd: np.ndarray
    per_control: int
    beta: np.ndarray
    v: np.ndarray


def run_experiment(vehicle: Vehicle, exp: Experiment, physics: PhysicsConfig) -> Response:
    """Drive one car in MuJoCo through ``exp`` and record its response.

    Raises:
        RuntimeError: on a MuJoCo warning (the experiment is then not a valid fit target).
    """
    _, model = world.assemble(
        [vehicle], np.zeros((1, 4)), friction=physics.friction, timestep=physics.timestep
    )
    index = world.WorldIndex.from_model(model, [vehicle])
    data = mujoco.MjData(model)
    world.reset_home(model, data)
    per_control = round(physics.control_dt / physics.timestep)
    l3 = index.l3[0]
    settle = SETTLE if exp.kind == "steer" else 0.0
    n_settle, n_step = round(settle / physics.control_dt), round(exp.duration / physics.control_dt)
    pose, speed = np.empty((1, 4)), np.empty(1)

    def measure() -> tuple[float, float, float]:
        pose[:] = world.pose_from_qpos(index, data.qpos)
        kernels.measure_speed(data.qvel, index.free_dof, pose, index.l3, speed)
        return pose[0, 3], data.qvel[index.steer_dof[0, 0]], speed[0]

    beta_rate = 0.0
    for k in range(n_settle + n_step):
        if k == n_settle:
            beta0, beta_rate, v0 = measure()
            x0 = np.array([*pose[0, :3], beta0, beta_rate, v0])
            t, beta, v, steer_cmd, wheel_cmd = [0.0], [beta0], [v0], [], []
        stepped = k >= n_settle
        front = CRUISE_SPEED if exp.kind == "steer" else (exp.amplitude if stepped else 0.0)
        target = exp.amplitude if (exp.kind == "steer" and stepped) else 0.0
        applied = world.apply_inputs(model, data, index, np.array([front / l3]), np.array([target]),
                                     dt=physics.control_dt)  # fmt: skip
        if stepped:
            steer_cmd.append(applied[0, 1])
            wheel_cmd.append(data.ctrl[index.wheel_actuator[0]].copy())
        for _ in range(per_control):
            mujoco.mj_step(model, data)
            if stepped:
                b, _, s = measure()
                t.append(t[-1] + physics.timestep)
                beta.append(b)
                v.append(s)
        if data.warning.number.any():
            raise RuntimeError(f"identify: MuJoCo warned during {exp.name} of {vehicle.model}")
    return Response(np.array(t), x0, np.array(steer_cmd), np.array(wheel_cmd), per_control, np.array(beta),
                    np.array(v))  # fmt: skip


def replay(act: mujoco_car.Actuators, response: Response, h: float) -> np.ndarray:
    """``(T, 6)`` the actuated model's state along ``response``'s held targets, from its ``x0``, by RK4
    of :func:`carform_mj.kernels.actuated_rates` with step ``h`` (the physics timestep): the actuated
    backend's own step, :func:`carform_mj.kernels.actuated_step`."""
    bundle = mujoco_car.actuation([act])
    stages = kernels.Stages(*(np.empty((1, kernels.ACT_STATE)) for _ in range(5)))
    x = response.x0[None].copy()
    out = np.empty((len(response.t), kernels.ACT_STATE))
    out[0] = x[0]
    row = 1
    for k in range(len(response.steer_cmd)):
        wheel = np.ascontiguousarray(response.wheel_cmd[k][None, None])
        cmd = kernels.Commands(np.array([[response.steer_cmd[k]]]), wheel)
        for _ in range(response.per_control):
            kernels.actuated_step(0, x, h, cmd, bundle, stages)
            out[row] = x[0]
            row += 1
    return out


def _error(act: mujoco_car.Actuators, exp: Experiment, response: Response, h: float, l3: float) -> np.ndarray:
    """The model's error along ``response``: β [rad] for a steering step, front-wheel speed l3·v
    [m/s] for a wheel step."""
    x = replay(act, response, h)
    if exp.kind == "steer":
        return x[:, kernels.X_BETA] - response.beta
    return l3 * (x[:, kernels.X_V] - response.v)


def identify(model_name: str, *, physics: PhysicsConfig | None = None) -> dict[str, Any]:
    """Identify J_s and J_roll of the shipped robot ``model_name`` (``"tricycle"``, ``"ackermann"``).

    Returns:
        The JSON-ready record: the inertias (``value``, ``mass_matrix``, residuals per experiment
        in rad or m/s and over the amplitude), the MJCF servo constants they go with, the
        experiments and the physics settings.

    Raises:
        ValueError: for an unknown model.
    """
    if model_name not in MODELS:
        raise ValueError(f"model: {model_name!r} is not a robot file; use one of {MODELS}")
    physics = physics or PhysicsConfig()
    vehicle = Vehicle(model=model_name)
    model, index = mujoco_car.vehicle_world((vehicle,))
    steer_mm, roll_mm, _ = (float(x[0]) for x in mujoco_car.mass_matrix_inertias(model, index))
    exps = experiments(model, index, vehicle)
    responses = {e.name: run_experiment(vehicle, e, physics) for e in exps}
    h, l3 = physics.timestep, float(index.l3[0])
    record: dict[str, Any] = {
        "model": model_name,
        "source": f"carform identify {model_name} (carform_mj.identify), MuJoCo {mujoco.__version__}",
        "physics": {
            "timestep": physics.timestep,
            "control_dt": physics.control_dt,
            "friction": physics.friction,
        },
    }
    fits = {}
    for name, kind, start in (("steer_inertia", "steer", steer_mm), ("roll_inertia", "wheel", roll_mm)):
        chosen = [e for e in exps if e.kind == kind]

        def act_of(j: float, name: str = name) -> mujoco_car.Actuators:
            inertias = (np.array([j if name == "steer_inertia" else steer_mm]),
                        np.array([j if name == "roll_inertia" else roll_mm]))  # fmt: skip
            return mujoco_car.Actuators.from_model(model, index, inertias=inertias)

        def cost(log_j: float, chosen: list[Experiment] = chosen, act_of=act_of) -> float:
            act = act_of(math.exp(log_j))
            return sum(
                float(np.mean((_error(act, e, responses[e.name], h, l3) / e.amplitude) ** 2)) for e in chosen
            )

        best = minimize_scalar(cost, bounds=(math.log(0.3 * start), math.log(3.0 * start)), method="bounded",
                               options={"xatol": 1e-5})  # fmt: skip
        value = math.exp(best.x)
        act = act_of(value)
        rms = {e.name: float(np.sqrt(np.mean(_error(act, e, responses[e.name], h, l3) ** 2))) for e in chosen}
        fits[name] = {
            "value": round(value, 6),
            "mass_matrix": round(start, 6),
            "unit": "kg m^2",
            "residual_rms": {k: round(v, 8) for k, v in rms.items()},
            "residual_relative": {e.name: round(rms[e.name] / e.amplitude, 6) for e in chosen},
            "residual_unit": "rad" if kind == "steer" else "m/s (front-wheel speed)",
        }
    act = mujoco_car.Actuators.from_model(model, index, inertias=(np.ones(1), np.ones(1)))  # the MJCF servos
    record.update(fits)
    record["servos"] = {
        "steer_kp": float(act.steer_kp[0]), "steer_kv": float(act.steer_kv[0]),
        "steer_force": float(act.steer_force[0]),
        "wheel_kv": [float(k) for k in act.wheel_kv[0]],
        "wheel_force": [float(f) for f in act.wheel_force[0]],
    }  # fmt: skip
    record["experiments"] = [
        {"name": e.name, "kind": e.kind, "amplitude": round(e.amplitude, 6),
         "unit": "rad" if e.kind == "steer" else "m/s", "duration": e.duration} for e in exps
    ]  # fmt: skip
    return record
