"""One robot's geometry and actuator limits: the one type of the scenario, the laws and the MuJoCo world.

A scenario's ``[vehicle]`` table (overridable per ``[[robots]]`` entry) parses into a
:class:`Vehicle`; the kinematic backend reads its geometry and limits, and
:mod:`carform_mj.world` builds the MuJoCo robot from the same object. Pure Python: importing it
does not import MuJoCo.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, fields
from typing import Any

from carform_mj import validation as cfg

MODELS = ("tricycle", "ackermann")
DRIVES = ("front", "rear")
NATIVE_DRIVE = {"tricycle": "front", "ackermann": "rear"}
"""The drive each robot file is written with: the paper's type (1,1) robot is driven by its
steered wheel, whose rate l3·v/r does not depend on β; the car has a driven rear axle."""

DEFAULT_WHEEL_RADIUS = 0.35  # [m]
DEFAULT_WHEEL_TORQUE = 400.0  # [N·m], the models' servo forcerange (models/README.md)
GRAVITY = 9.81  # [m/s²] MuJoCo's default gravity, which models/arena.xml keeps
LATERAL_GRIP = 0.35
"""The fraction of the tyres' friction limit μ·g that the saturation-aware law uses as lateral
acceleration bound on a MuJoCo car without ``max_lateral_accel`` (docs/laws.md: the front wheel
also drives, and a third of its grip sideways left the cars' drive and steering controllable over
the perturbed starts of Sim 2)."""
MODEL_WHEEL_SPEED = 40.0
"""[rad/s] the robot files' wheel-servo ctrlrange: the wheel-speed limit of a robot without
``max_speed`` (14 m/s at the default 0.35 m wheel; models/README.md)."""

MECHANICAL_STEER_LIMIT = {"tricycle": math.pi / 3, "ackermann": 0.55}
"""[rad] the steering stop of each robot file, the range of a MuJoCo robot without ``steer_limit``
(models/README.md gives the reasons): the tricycle's fork turns ±60°, the car's virtual wheel
±0.55 rad (inner road wheel 41.5°, outer 25.1° at the default geometry)."""

MIN_LENGTH = 1e-3
"""[m] the shortest ``l1``, ``l3``, ``wheel_radius`` and ``|e|`` a vehicle takes: below a millimetre the
decoupling matrix (det A = e·l3, eq. 10) and the wheel rates (l3·v/r) reach absurd magnitudes (e = 1e-300
asks for u ~ 1e302 rad/s)."""
MIN_STEER_LIMIT = 0.01
"""[rad] the smallest ``steer_limit`` (0.57°): below it a 3 m car turns on a radius of more than 300 m
and the anti-windup state of eq. (19) is saturated all the time."""
_LENGTHS = ("l1", "l3", "wheel_radius", "e")

KEY_DOCS = {
    "model": cfg.Key("string", "", "the paper's (1,1) robot (one steered, driven front wheel), or a "
                     "four-wheel car (two steered front wheels, driven rear axle)", choices=MODELS),
    "l1": cfg.Key("float", "m", "half the rear track (also half the front track of the car)", low=MIN_LENGTH,
                  high=cfg.MAX_LENGTH),
    "l3": cfg.Key("float", "m", "wheelbase, rear axle to front wheel", low=MIN_LENGTH, high=cfg.MAX_LENGTH),
    "e": cfg.Key("float", "m", "the control point α lies e ahead of the front wheel, along its heading (so "
                 "l3 + e ahead of the rear axle)", low=MIN_LENGTH, high=cfg.MAX_LENGTH, magnitude=True,
                 note="e < 0 (behind the front wheel) is taken with a warning: the paper's linearization "
                 "has e > 0"),
    "wheel_radius": cfg.Key("float", "m", "wheel radius r", low=MIN_LENGTH, high=cfg.MAX_LENGTH),
    "steer_limit": cfg.Key("float", "rad", "b*, the steering range |β| ≤ b*", default="none: no limit in the "
                           "kinematic backend; a MuJoCo robot keeps its mechanical stop (tricycle π/3, car "
                           f"{MECHANICAL_STEER_LIMIT['ackermann']:g} rad)", low=MIN_STEER_LIMIT,
                           high=math.pi / 2, open_high=True),
    "max_speed": cfg.Key("float", "m/s", "bound on the front-wheel speed l3·|v|", default="none: no "
                         "bound in the kinematic backend; a MuJoCo car keeps its wheel servos' "
                         f"{MODEL_WHEEL_SPEED:g} rad/s limit "
                         f"({MODEL_WHEEL_SPEED * DEFAULT_WHEEL_RADIUS:g} m/s at the default "
                         f"{DEFAULT_WHEEL_RADIUS:g} m wheel)", low=0.0, open_low=True,
                         high=cfg.MAX_SPEED),
    "max_steer_rate": cfg.Key("float", "rad/s", "bound on the steering rate |β̇|", default="none",
                              low=0.0, open_low=True),
    "max_wheel_torque": cfg.Key("float", "N·m", "the torque limit of the MuJoCo car's wheel servos (their "
                                "forcerange)", low=0.0, open_low=True),
    "drive": cfg.Key("string", "", "which wheels the MuJoCo car drives: the steered front wheel(s), or the "
                     "rear axle through an electronic differential; the others roll freely",
                     default="the model's own: " + ", ".join(f'{m} `"{d}"`' for m, d in NATIVE_DRIVE.items()),
                     choices=DRIVES),
    "max_lateral_accel": cfg.Key("float", "m/s²", "`saturation_aware` law only: the front wheel's lateral "
                                 "acceleration l3·v²·|sin β| it keeps within (docs/laws.md)",
                                 default=f"none: no bound in the kinematic backend, {LATERAL_GRIP:g}·μ·g in "
                                 "physics", low=0.0, open_low=True),
}  # fmt: skip
"""What each key of ``[vehicle]`` (and of a ``[[robots]]`` entry) means, its unit and range
(:class:`carform_mj.validation.Key`; docs/scenario-reference.md); :data:`KEYS` are its keys."""
KEYS = tuple(KEY_DOCS)
_OPTIONAL = ("steer_limit", "max_speed", "max_steer_rate", "max_lateral_accel")  # None: no limit


@dataclass(frozen=True)
class Vehicle:
    """Geometry and limits of one robot.

    Attributes:
        model: ``"tricycle"`` (the paper's (1,1) robot: one steered front wheel) or
            ``"ackermann"`` (two steered front wheels).
        l1: half the rear track [m] (also half the front track of the Ackermann car).
        l3: wheelbase, rear axle to front wheel [m].
        e: distance of the control point α ahead of the front wheel, along its heading [m];
            non-zero (det A = e·l3, eq. 10).
        wheel_radius: wheel radius r [m].
        steer_limit: b* [rad], the steering range |β| ≤ b*, in (0, π/2); ``None`` for no limit in
            the kinematic backend, while the MuJoCo robot keeps its mechanical stop
            (:attr:`physical_steer_limit`).
        max_speed: bound on the front-wheel speed l3·|v| [m/s]; ``None`` for none in the kinematic
            backend, while the MuJoCo car keeps its wheel servos' limit
            (:data:`MODEL_WHEEL_SPEED` rad/s, :attr:`max_wheel_speed`).
        max_steer_rate: bound on |u| = |β̇| [rad/s]; ``None`` for none.
        max_wheel_torque: wheel-motor torque limit [N·m] (MuJoCo world).
        max_lateral_accel: the lateral acceleration [m/s²] the saturation-aware law keeps the
            front wheel within, ``l3·v²·|sin β|`` (docs/laws.md); ``None``: none in the kinematic
            backend, and in physics :data:`LATERAL_GRIP` of the tyre friction's limit.
        drive: ``"front"`` or ``"rear"`` driven wheels (MuJoCo world); ``None`` for the model's own
            (:data:`NATIVE_DRIVE`, resolved by :attr:`drive_axle`).

    Raises:
        ValueError: naming the field, for a value out of range.
    """

    model: str = "tricycle"
    l1: float = 1.5
    l3: float = 3.0
    e: float = 0.5
    wheel_radius: float = DEFAULT_WHEEL_RADIUS
    steer_limit: float | None = None
    max_speed: float | None = None
    max_steer_rate: float | None = None
    max_wheel_torque: float = DEFAULT_WHEEL_TORQUE
    drive: str | None = None
    max_lateral_accel: float | None = None

    KEYS = KEYS  # the table keys, also as a class attribute (not a field: no annotation)

    def __post_init__(self) -> None:
        if not isinstance(self.model, str) or self.model not in MODELS:
            raise _error("model", f"must be one of {', '.join(map(repr, MODELS))}, got {self.model!r}")
        if self.drive is not None and self.drive not in DRIVES:
            choices = ", ".join(map(repr, DRIVES))
            raise _error("drive", f"must be one of {choices} or None, got {self.drive!r}")
        for f in fields(self):
            value = getattr(self, f.name)
            if f.name in ("model", "drive") or (value is None and f.name in _OPTIONAL):
                continue
            if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
                raise _error(f.name, f"must be a finite number, got {value!r}")
            if f.name != "e" and value <= 0:
                raise _error(f.name, f"must be > 0, got {value!r}")
        if self.e == 0:
            raise _error("e", "must be non-zero: det A = e*l3 (eq. 10) vanishes at e = 0")
        if self.steer_limit is not None and not self.steer_limit < math.pi / 2:
            message = f"must be below π/2 (a wheel turned 90° cannot roll), got {self.steer_limit!r}"
            raise _error("steer_limit", message)
        _check_scale(vars(self), "Vehicle")

    @property
    def drive_axle(self) -> str:
        """``"front"`` or ``"rear"``: :attr:`drive`, or the model's own when it is ``None``."""
        return NATIVE_DRIVE[self.model] if self.drive is None else self.drive

    @property
    def physical_steer_limit(self) -> float:
        """The steering range b* [rad] of the MuJoCo robot: ``steer_limit``, else the robot file's
        mechanical stop (:data:`MECHANICAL_STEER_LIMIT`). Only the kinematic backend steers
        without a limit."""
        return MECHANICAL_STEER_LIMIT[self.model] if self.steer_limit is None else self.steer_limit

    @property
    def max_wheel_speed(self) -> float:
        """Wheel-speed limit of the MuJoCo car [rad/s]: ``max_speed / r``, else the model's own."""
        return MODEL_WHEEL_SPEED if self.max_speed is None else self.max_speed / self.wheel_radius

    @property
    def effective_max_speed(self) -> float:
        """Front-wheel speed bound [m/s] the MuJoCo car obeys: :attr:`max_wheel_speed` · r."""
        return self.max_wheel_speed * self.wheel_radius

    @classmethod
    def from_config(cls, table: Mapping[str, Any], where: str, base: Vehicle | None = None) -> Vehicle:
        """Parse a ``[vehicle]`` or ``[[robots]]`` table; keys absent from ``table`` keep ``base``'s values.

        Raises:
            ValueError: starting with ``where.key``, for an unknown key or a bad value.
        """
        base = base or cls()
        cfg.check_keys(table, KEYS, where)
        v = dict(
            model=cfg.get_str(table, "model", where, base.model, choices=MODELS),
            l1=cfg.get_float(table, "l1", where, base.l1, positive=True, unit="m"),
            l3=cfg.get_float(table, "l3", where, base.l3, positive=True, unit="m"),
            e=cfg.get_float(table, "e", where, base.e, nonzero=True, unit="m"),
            wheel_radius=cfg.get_float(table, "wheel_radius", where, base.wheel_radius, positive=True),
            steer_limit=cfg.get_float(table, "steer_limit", where, base.steer_limit, positive=True),
            max_speed=cfg.get_float(table, "max_speed", where, base.max_speed, positive=True),
            max_steer_rate=cfg.get_float(table, "max_steer_rate", where, base.max_steer_rate, positive=True),
            max_wheel_torque=cfg.get_float(
                table, "max_wheel_torque", where, base.max_wheel_torque, positive=True
            ),
            drive=cfg.get_str(table, "drive", where, base.drive, choices=DRIVES),
            max_lateral_accel=cfg.get_float(
                table, "max_lateral_accel", where, base.max_lateral_accel, positive=True, unit="m/s²"
            ),
        )
        if v["steer_limit"] is not None and v["steer_limit"] >= math.pi / 2:
            raise cfg.key_error(
                where,
                "steer_limit",
                f"must be below π/2 (a wheel turned 90° cannot roll), got {v['steer_limit']}",
            )
        _check_scale(v, where)
        return cls(**v)


def _check_scale(values: Mapping[str, Any], where: str) -> None:
    """Lengths of at least :data:`MIN_LENGTH` and a steering range of at least :data:`MIN_STEER_LIMIT`."""
    for name in _LENGTHS:
        value = values[name]
        if isinstance(value, int | float) and 0 < abs(value) < MIN_LENGTH:
            raise cfg.key_error(
                where,
                name,
                f"{value:g} m is below {MIN_LENGTH * 1e3:g} mm, where the law's "
                "rates grow without bound; give it in metres (a car is metres long)",
            )
    limit = values["steer_limit"]
    if isinstance(limit, int | float) and 0 < limit < MIN_STEER_LIMIT:
        raise cfg.key_error(
            where,
            "steer_limit",
            f"{limit:g} rad is below the minimum {MIN_STEER_LIMIT} rad "
            "(0.57°), at which the car can hardly turn; raise it, or remove it for no limit",
        )


def _error(name: str, message: str) -> ValueError:
    return cfg.key_error("Vehicle", name, message)
