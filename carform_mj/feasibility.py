"""What a marching scenario's reference asks of the cars, against what they can do (docs/laws.md).

Not every reference m(t) can be tracked by any law. Two necessary conditions, computed from the
scenario alone:

* **geometry**: the car's tightest turn, the radius ``l3 / tan b*`` of its rear-axle path at full
  steering, must not exceed the tightest bend of the reference, its smallest radius of curvature
  ``ρ_min`` (the ellipse (21) bends down to ``b²/a`` at the ends of its major axis). Every robot
  follows a translated copy of m(t), so this holds for the whole formation. With the wheel held at
  b*, the control point α itself circles at radius
  ``R_α = √((l3 + e cos b*)² + (l3/tan b* − e sin b*)²)`` (:func:`alpha_turn_radius`), reported
  beside it;
* **speed**: the reference must move slower than the cars can, ``max |ṁ| ≤ l3·v_max`` for each
  robot (physics: the wheels' limit, :func:`carform_mj.world.effective_max_speed`);
* **acceleration** (physics only: the ideal model has no inertia): the reference's speed must
  change no faster than the motors can change the car's, ``max |d|ṁ|/dt| ≤ Σ τ_max/(M·r)``
  (:func:`carform_mj.world.traction_limit`: the wheel-torque limit over the rolling mass), and
  it must bend no harder than the tyres hold, ``max |m̈| ≤ μ·g``.

A node that fails any can at best be tracked transiently.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from carform_mj.vehicle import GRAVITY

if TYPE_CHECKING:
    from carform_mj.scenario import Scenario
    from carform_mj.trajectory import Trajectory

SAMPLES = 20_000  # points of m(t) the curvature and speed are sampled at, over the run


def alpha_turn_radius(l3: float, e: float, steer_limit: float) -> float:
    """Radius [m] of the circle α runs on with the wheel held at ``steer_limit`` (inf for none)."""
    if not math.isfinite(steer_limit) or steer_limit <= 0:
        return math.inf
    return math.hypot(l3 + e * math.cos(steer_limit), l3 / math.tan(steer_limit) - e * math.sin(steer_limit))


def turn_radius(l3: float, steer_limit: float) -> float:
    """The car's tightest turn: its rear-axle path's radius [m] at full steering, ``l3 / tan b*``."""
    if not math.isfinite(steer_limit):
        return 0.0
    return l3 / math.tan(steer_limit)


def reference_profile(trajectory: Trajectory, duration: float, samples: int = SAMPLES) -> Profile:
    """What m(t) asks over ``[0, duration]`` (m̈ by central differences of the analytic ṁ)."""
    t = np.linspace(0.0, duration, samples)
    vel = trajectory.velocity(t)
    acc = np.gradient(vel, t, axis=0)
    speed = np.hypot(vel[:, 0], vel[:, 1])
    cross = np.abs(vel[:, 0] * acc[:, 1] - vel[:, 1] * acc[:, 0])
    moving = speed > 1e-9
    with np.errstate(divide="ignore", invalid="ignore"):
        radius = np.where(moving & (cross > 0), speed**3 / np.where(cross > 0, cross, 1.0), math.inf)
        along = np.where(moving, (vel * acc).sum(axis=1) / np.where(moving, speed, 1.0), 0.0)
    return Profile(
        radius=float(radius.min()),
        speed=float(speed.max()),
        tangential=float(np.abs(along).max()),
        acceleration=float(np.hypot(acc[:, 0], acc[:, 1]).max()),
    )


@dataclass(frozen=True)
class Profile:
    """What a reference m(t) asks of the cars (:func:`reference_profile`).

    Attributes:
        radius: ρ_min, its smallest radius of curvature ``|ṁ|³ / |ṁ × m̈|`` [m].
        speed: its top speed max |ṁ| [m/s].
        tangential: its largest rate of change of speed, max |d|ṁ|/dt| [m/s²].
        acceleration: its largest acceleration max |m̈| [m/s²].
    """

    radius: float
    speed: float
    tangential: float
    acceleration: float


@dataclass(frozen=True)
class Feasibility:
    """Whether a marching scenario's reference is trackable (:func:`feasibility`).

    Attributes:
        geometry: every robot's tightest turn fits the reference's tightest bend.
        speed: every robot can move faster than the reference.
        acceleration: every robot's motors and tyres can give the reference's accelerations
            (always true on the kinematic backend).
        turn_radius: ``(N,)`` the robots' tightest rear-axle turn [m].
        alpha_radius: ``(N,)`` the radius α circles at with the wheel held at b* [m].
        reference_radius: ρ_min of m(t) [m]; reference_speed: its top speed [m/s].
        reference_tangential, reference_acceleration: max |d|ṁ|/dt| and max |m̈| [m/s²].
        speed_limit: ``(N,)`` the robots' front-wheel speed bound [m/s] (inf: none).
        traction_limit: ``(N,)`` the robots' longitudinal acceleration bound [m/s²] (inf: none).
        grip_limit: the tyres' acceleration bound μ·g [m/s²] (inf: none).
    """

    geometry: bool
    speed: bool
    acceleration: bool
    turn_radius: np.ndarray
    alpha_radius: np.ndarray
    reference_radius: float
    reference_speed: float
    reference_tangential: float
    reference_acceleration: float
    speed_limit: np.ndarray
    traction_limit: np.ndarray
    grip_limit: float

    @property
    def feasible(self) -> bool:
        """All three conditions."""
        return self.geometry and self.speed and self.acceleration


def feasibility(scenario: Scenario, *, mujoco_cars: bool = False) -> Feasibility:
    """The conditions of the module docstring for ``scenario``.

    Args:
        scenario: a marching scenario.
        mujoco_cars: on a backend that drives the MuJoCo cars (its ``MUJOCO_CARS``: physics and
            actuated), a robot without ``steer_limit`` steers within its mechanical range, moves
            no faster than its wheels allow and accelerates no harder than its motors and tyres
            allow; without (the kinematic backend) the scenario's limits are all.

    Raises:
        ValueError: for a scenario without a trajectory (formation mode).
    """
    if scenario.trajectory is None:
        raise ValueError("feasibility: a formation scenario has no reference m(t) to track")
    l3, e = scenario.vehicle_array("l3"), scenario.vehicle_array("e")
    n = len(scenario.vehicles)
    if mujoco_cars:
        from carform_mj import world  # the MuJoCo model's masses and motors

        limits = np.array([v.physical_steer_limit for v in scenario.vehicles])
        speed_limit = np.array([v.effective_max_speed for v in scenario.vehicles])
        traction = np.array([world.traction_limit(v) for v in scenario.vehicles])
        grip = scenario.physics.friction * GRAVITY
    else:
        limits = scenario.vehicle_array("steer_limit")
        speed_limit = scenario.vehicle_array("max_speed")
        traction, grip = np.full(n, math.inf), math.inf
    ref = reference_profile(scenario.trajectory, scenario.duration)
    turns = np.array([turn_radius(a, b) for a, b in zip(l3, limits, strict=True)])
    alpha = np.array([alpha_turn_radius(a, c, b) for a, c, b in zip(l3, e, limits, strict=True)])
    accelerable = bool(np.all(ref.tangential <= traction)) and ref.acceleration <= grip
    fits, fast = bool(np.all(turns <= ref.radius)), bool(np.all(ref.speed <= speed_limit))
    return Feasibility(geometry=fits, speed=fast, acceleration=accelerable, turn_radius=turns,
                       alpha_radius=alpha, reference_radius=ref.radius, reference_speed=ref.speed,
                       reference_tangential=ref.tangential, reference_acceleration=ref.acceleration,
                       speed_limit=speed_limit, traction_limit=traction, grip_limit=grip)  # fmt: skip
