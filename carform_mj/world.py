"""MuJoCo worlds of car-like robots: robot specs, assembly, state read-out and actuation.

The robot files in ``models/`` hold the paper's default geometry (l1 = 1.5 m, l3 = 3.0 m,
e = 0.5 m); :func:`robot_spec` loads one and edits it for a :class:`VehicleParams`, and
:func:`build_world` attaches one such spec per robot to ``models/arena.xml`` with the prefixes
``car0/``, ``car1/``, ... Conventions (paper, section 2.1, with the corrections of NOTES.md):

* pose ``(x, y, θ, β)``: rear-axle midpoint, heading, steering angle of the (virtual) front wheel;
* ``v`` is the paper's input: the front wheel centre moves at ``l3·v`` along ``θ + β``, the rear-axle
  midpoint at ``l3·cos β·v``, and the yaw rate is ``sin β·v`` (so ``v`` has units 1/s);
* ``α = (x, y) + l3·(cos θ, sin θ) + e·(cos(θ+β), sin(θ+β))``, eq. (6).

The step loop uses a :class:`WorldIndex`, built once from the compiled model, and the helpers
:func:`measured_pose`, :func:`measured_alpha` (or its closed form :func:`alpha_from_qpos`) and
:func:`apply_inputs`, vectorized over the robots with the index's arrays (no name look-ups).
"""

from __future__ import annotations

import math
import os
from collections.abc import Sequence
from dataclasses import dataclass, fields
from functools import cached_property
from pathlib import Path

import mujoco
import numba
import numpy as np
from numpy.typing import ArrayLike

from carform_mj import io, kinematics
from carform_mj._config import key_error
from carform_mj.resources import MODELS_DIR

SCENE_XML = MODELS_DIR / "arena.xml"
ROBOT_XML = {"tricycle": MODELS_DIR / "tricycle.xml", "ackermann": MODELS_DIR / "ackermann.xml"}

DRIVES = ("front", "rear")
# The drive each robot file is written with: the paper's type (1,1) robot is driven by its
# steered wheel, whose rate l3·v/r does not depend on β; the car has a driven rear axle.
NATIVE_DRIVE = {"tricycle": "front", "ackermann": "rear"}

HOME_KEY = "home"
"""Name of the keyframe that :func:`build_world` adds: every robot at its given pose."""

# Wheel bodies of each model, in the column order of WorldIndex's wheel arrays. A wheel body
# "<w>_wheel" has the joint "<w>_roll", the geoms "<w>_tyre" (visual) and "<w>_contact", and the
# actuator "<w>_drive".
WHEELS = {
    "tricycle": ("front", "rear_left", "rear_right"),
    "ackermann": ("front_left", "front_right", "rear_left", "rear_right"),
}
# Steering joints (and their position servos, of the same name), in column order.
STEER_JOINTS = {"tricycle": ("steer",), "ackermann": ("steer_left", "steer_right")}
# Which steering column turns each wheel (-1: the wheel is fixed to the chassis).
_WHEEL_STEER = {"tricycle": (0, -1, -1), "ackermann": (0, 1, -1, -1)}
# The site from which α is read: α itself on the tricycle's knuckle, the front-axle centre on the car.
_ALPHA_SITE = {"tricycle": "alpha", "ackermann": "front_axle"}

# Car i is painted in matplotlib's default colour C{i}, so that videos match the figures.
PALETTE = (
    (0.122, 0.467, 0.706),
    (1.000, 0.498, 0.055),
    (0.173, 0.627, 0.173),
    (0.839, 0.153, 0.157),
    (0.580, 0.404, 0.741),
    (0.549, 0.337, 0.294),
    (0.890, 0.467, 0.761),
    (0.498, 0.498, 0.498),
    (0.737, 0.741, 0.133),
    (0.090, 0.745, 0.812),
)

# Layout of the chassis around the wheels [m], mirrored by the numbers marked [l1 l3 r] in the
# robot files (tests/test_models.py checks that robot_spec(default) reproduces the files).
_CLEARANCE = 0.15  # collision envelope: bottom above the floor
_HEADROOM = 0.35  # collision envelope: top above the wheel tops
_DECK_LIFT = 0.15  # deck / car body centre above the wheel tops
_MIN_L1 = 0.5  # the chassis visuals need a track of at least 1 m

_OPTIONAL_LIMITS = ("steer_limit", "max_steer_rate")  # VehicleParams fields where None means no limit


@dataclass(frozen=True)
class VehicleParams:
    """Geometry and actuator limits of one robot.

    Attributes:
        model: ``"tricycle"`` (the paper's robot: one steered front wheel) or ``"ackermann"``
            (two steered front wheels).
        l1: half the rear track [m] (also half the front track of the Ackermann car).
        l3: wheelbase, rear axle to front wheel [m].
        e: distance of the control point α ahead of the front wheel, along its heading [m];
            must be non-zero (det A = e·l3, eq. 10).
        wheel_radius: wheel radius r [m].
        steer_limit: b* [rad], the steering range |β| <= b*, in (0, π/2); ``None`` for no limit
            (the robot files have no steering stop).
        max_wheel_speed: wheel-speed limit [rad/s], the ctrlrange of every wheel servo.
        max_wheel_torque: wheel-torque limit [N m], the forcerange of every wheel servo.
        max_steer_rate: steering-rate limit [rad/s] that :func:`apply_inputs` applies to the
            steering target; ``None`` for no limit.
        drive: ``"front"`` or ``"rear"``: which wheels are driven, the others roll freely.
            ``None`` (the default) is the robot file's own: front for the tricycle, rear for the
            Ackermann car; it is resolved on construction.

    Raises:
        ValueError: naming the field, for a value out of range.
    """

    model: str = "tricycle"
    l1: float = 1.5
    l3: float = 3.0
    e: float = 0.5
    wheel_radius: float = 0.35
    steer_limit: float | None = None
    max_wheel_speed: float = 40.0
    max_wheel_torque: float = 400.0
    max_steer_rate: float | None = None
    drive: str | None = None

    def __post_init__(self) -> None:
        if not isinstance(self.model, str) or self.model not in ROBOT_XML:
            raise _field_error(
                "model", f"must be one of {', '.join(map(repr, ROBOT_XML))}, got {self.model!r}"
            )
        for f in fields(self):
            value = getattr(self, f.name)
            if f.name in ("model", "drive") or (value is None and f.name in _OPTIONAL_LIMITS):
                continue
            if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
                raise _field_error(f.name, f"must be a finite number, got {value!r}")
        for name in ("l3", "wheel_radius", "max_wheel_speed", "max_wheel_torque", "max_steer_rate"):
            value = getattr(self, name)
            if value is not None and value <= 0:
                raise _field_error(name, f"must be > 0, got {value!r}")
        if self.l1 < _MIN_L1:
            raise _field_error(
                "l1", f"must be >= {_MIN_L1} m (the chassis is modelled for it), got {self.l1!r}"
            )
        if self.e == 0:
            raise _field_error("e", "must be non-zero: det A = e*l3 (eq. 10) vanishes at e = 0")
        if self.steer_limit is not None and not 0 < self.steer_limit < math.pi / 2:
            raise _field_error("steer_limit", f"must be in (0, pi/2) or None, got {self.steer_limit!r}")
        if self.drive is None:
            object.__setattr__(self, "drive", NATIVE_DRIVE[self.model])
        elif self.drive not in DRIVES:
            raise _field_error(
                "drive", f"must be one of {', '.join(map(repr, DRIVES))} or None, got {self.drive!r}"
            )


def _field_error(name: str, message: str) -> ValueError:
    return key_error("VehicleParams", name, message)


def robot_spec(params: VehicleParams | None = None) -> mujoco.MjSpec:
    """Load the robot file of ``params.model`` and edit it to ``params``.

    The file holds the defaults, so ``robot_spec(VehicleParams(model=m))`` is the file itself.
    Edited: body positions (l1, l3), the α site (e), wheel geom sizes, wheel inertias and the
    chassis height (r), the chassis envelope and its inertia (l1, l3, r), steering joint ranges
    and servo ctrlranges (``steer_limit``), wheel servo ctrlrange and forcerange (speed and torque
    limits). An undriven wheel's velocity servo gets zero gain (``kv = 0``: ``gainprm[0]`` and
    ``biasprm[2]``), so it applies no torque and the wheel rolls freely, while every robot keeps
    the same actuators.

    Args:
        params: the robot; ``None`` for ``VehicleParams()``.

    Returns:
        A fresh spec whose chassis has the free joint ``root``.
    """
    p = VehicleParams() if params is None else params
    spec = mujoco.MjSpec.from_file(str(ROBOT_XML[p.model]))
    _edit_chassis(spec, p)
    if p.model == "tricycle":
        _edit_tricycle(spec, p)
    else:
        _edit_ackermann(spec, p)
    _edit_wheels(spec, p)
    _edit_steering(spec, p)
    return spec


def _edit_chassis(spec: mujoco.MjSpec, p: VehicleParams) -> None:
    r, half_width = p.wheel_radius, _tyre_half_width(spec, p)
    spec.body("chassis").pos = [0.0, 0.0, r]
    # The collision envelope encloses the wheels, which touch nothing but the floor, so that
    # cars meet chassis to chassis. Its frame is the chassis frame, at wheel-centre height.
    envelope = spec.geom("chassis_collision")
    envelope.pos = [p.l3 / 2, 0.0, (_CLEARANCE + _HEADROOM) / 2]
    envelope.size = [
        p.l3 / 2 + r + kinematics.CHASSIS_OVERHANG,
        p.l1 + half_width + kinematics.CHASSIS_SIDE_MARGIN,
        r + (_HEADROOM - _CLEARANCE) / 2,
    ]
    chassis = spec.body("chassis")
    chassis.ipos = list(envelope.pos)
    chassis.inertia = _box_inertia(chassis.mass, 2 * np.asarray(envelope.size))
    spec.geom("rear_axle").size = [0.05, p.l1, 0.05]


def _edit_tricycle(spec: mujoco.MjSpec, p: VehicleParams) -> None:
    r, l1, l3, half_width = p.wheel_radius, p.l1, p.l3, _tyre_half_width(spec, p)
    deck_z = r + _DECK_LIFT
    spec.geom("deck").pos = [0.2, 0.0, deck_z]
    spec.geom("deck").size = [0.7, l1 - half_width - 0.1, 0.1]
    spec.geom("spine").pos = [l3 / 2, 0.0, deck_z]
    spec.geom("spine").size = [l3 / 2, 0.12, 0.06]
    spec.geom("steer_head").pos = [l3, 0.0, deck_z]
    spec.body("front_knuckle").pos = [l3, 0.0, 0.0]
    # The fork's legs reach from the axle to just above the tyre.
    leg = (r + 0.05) / 2
    for side, sign in (("left", 1.0), ("right", -1.0)):
        spec.geom(f"fork_{side}").pos = [0.0, sign * (half_width + 0.04), leg]
        spec.geom(f"fork_{side}").size = [0.03, 0.02, leg]
    spec.geom("fork_crown").pos = [0.0, 0.0, r + 0.05]
    spec.site("alpha").pos = [p.e, 0.0, 0.0]


def _edit_ackermann(spec: mujoco.MjSpec, p: VehicleParams) -> None:
    r, l1, l3, half_width = p.wheel_radius, p.l1, p.l3, _tyre_half_width(spec, p)
    spec.geom("front_axle").pos = [l3, 0.0, 0.0]
    spec.geom("front_axle").size = [0.05, l1, 0.05]
    spec.geom("body").pos = [l3 / 2, 0.0, r + _DECK_LIFT]
    spec.geom("body").size = [l3 / 2 + 0.4, l1 - half_width - 0.1, 0.1]
    spec.geom("cabin").pos = [l3 / 2 - 0.4, 0.0, r + _DECK_LIFT + 0.1]
    spec.geom("cabin").size = [0.9, l1 - half_width - 0.3, 0.075]
    spec.site("front_axle").pos = [l3, 0.0, 0.0]
    spec.body("front_left_knuckle").pos = [l3, l1, 0.0]
    spec.body("front_right_knuckle").pos = [l3, -l1, 0.0]


def _edit_wheels(spec: mujoco.MjSpec, p: VehicleParams) -> None:
    r = p.wheel_radius
    spec.body("rear_left_wheel").pos = [0.0, p.l1, 0.0]
    spec.body("rear_right_wheel").pos = [0.0, -p.l1, 0.0]
    kv = spec.find_default("drive").actuator.gainprm[0]
    for wheel in WHEELS[p.model]:
        tyre = spec.geom(f"{wheel}_tyre")
        tyre.size = [r, tyre.size[1], 0.0]
        spec.geom(f"{wheel}_contact").size = [r, 0.0, 0.0]
        body = spec.body(f"{wheel}_wheel")
        # Solid cylinder of the tyre's width, axis along y.
        axial = body.mass * r**2 / 2
        diametral = body.mass * (3 * r**2 + (2 * tyre.size[1]) ** 2) / 12
        body.inertia = [diametral, axial, diametral]
        motor = spec.actuator(f"{wheel}_drive")
        motor.ctrlrange = [-p.max_wheel_speed, p.max_wheel_speed]
        motor.forcerange = [-p.max_wheel_torque, p.max_wheel_torque]
        gain = kv if wheel.startswith(p.drive) else 0.0
        motor.gainprm[0] = gain
        motor.biasprm[2] = -gain


def _edit_steering(spec: mujoco.MjSpec, p: VehicleParams) -> None:
    if p.steer_limit is None:
        return
    if p.model == "tricycle":
        ranges = {"steer": (-p.steer_limit, p.steer_limit)}
    else:
        # The virtual range ±b* maps to an asymmetric range of each knuckle: the wheel on the
        # inside of the turn steers further.
        left, right = np.moveaxis(
            kinematics.ackermann_angles(np.array([-p.steer_limit, p.steer_limit]), p.l1, p.l3), -1, 0
        )
        ranges = {"steer_left": tuple(left), "steer_right": tuple(right)}
    for name, bounds in ranges.items():
        joint = spec.joint(name)
        joint.range = bounds
        joint.limited = mujoco.mjtLimited.mjLIMITED_TRUE
        servo = spec.actuator(name)
        servo.ctrlrange = bounds
        servo.ctrllimited = mujoco.mjtLimited.mjLIMITED_TRUE


def _tyre_half_width(spec: mujoco.MjSpec, p: VehicleParams) -> float:
    return float(spec.geom(f"{WHEELS[p.model][0]}_tyre").size[1])


def _box_inertia(mass: float, dims: np.ndarray) -> list[float]:
    """Principal moments of a uniform solid box of full side lengths ``dims``."""
    sq = np.asarray(dims) ** 2
    return [mass * (sq[1] + sq[2]) / 12, mass * (sq[0] + sq[2]) / 12, mass * (sq[0] + sq[1]) / 12]


def build_world(params: Sequence[VehicleParams], poses: ArrayLike) -> mujoco.MjSpec:
    """Assemble the scene with one robot per entry of ``params``, each at its pose.

    Robot ``i`` is ``robot_spec(params[i])`` with its chassis moved to ``(x, y)``, turned by ``θ``
    (the wheels stay on the floor), attached with the prefix ``car{i}/``: that is each free
    joint's ``qpos0``. The keyframe ``home`` (:data:`HOME_KEY`) adds the steering angles ``β``
    (joints and servo targets); start from it with :func:`reset_home`. Car ``i``'s paint is
    :data:`PALETTE` ``[i]``.

    Args:
        params: one :class:`VehicleParams` per robot, all of the same ``model``.
        poses: array (N, 4) of ``(x [m], y [m], θ [rad], β [rad])``.

    Returns:
        The world spec; ``spec.compile()`` gives the model.

    Raises:
        ValueError: for mismatched lengths, mixed models, or a β outside its steering limit.
    """
    params = tuple(params)
    poses = np.asarray(poses, dtype=np.float64)
    if not params:
        raise ValueError("params: give at least one VehicleParams")
    if poses.shape != (len(params), 4):
        raise ValueError(
            f"poses: expected shape ({len(params)}, 4) for {len(params)} robots, got {poses.shape}"
        )
    if not np.all(np.isfinite(poses)):
        raise ValueError("poses: every entry must be finite")
    for i, p in enumerate(params):
        if not isinstance(p, VehicleParams):
            raise ValueError(f"params[{i}]: expected VehicleParams, got {type(p).__name__}")
        if p.model != params[0].model:
            raise ValueError(
                f"params[{i}].model: {p.model!r} differs from params[0].model {params[0].model!r}; "
                "a world holds robots of one model"
            )
        if p.steer_limit is not None and abs(poses[i, 3]) > p.steer_limit:
            raise ValueError(
                f"poses[{i}][3]: |β| = {abs(poses[i, 3])!r} exceeds steer_limit {p.steer_limit!r}"
            )

    world = mujoco.MjSpec.from_file(str(SCENE_XML))
    for i, (p, (x, y, theta, _)) in enumerate(zip(params, poses, strict=True)):
        robot = robot_spec(p)
        # The pose goes on the chassis itself rather than on the attachment frame: the saved
        # MJCF then has no <frame> elements, which dm_control's parser does not know.
        chassis = robot.body("chassis")
        chassis.pos = [x, y, chassis.pos[2]]
        chassis.quat = _yaw_quat(theta)
        world.attach(robot, frame=world.worldbody.add_frame(), prefix=_prefix(i))
        world.material(f"{_prefix(i)}paint").rgba = [*PALETTE[i % len(PALETTE)], 1.0]

    # The keyframe needs the compiled layout of qpos and ctrl.
    model = world.compile()
    index = WorldIndex.from_model(model, params)
    qpos, ctrl = model.qpos0.copy(), np.zeros(model.nu)
    angles = _knuckle_angles(index, poses[:, 3])
    qpos[index.steer_qpos] = angles
    ctrl[index.steer_actuator] = angles
    world.add_key(name=HOME_KEY, qpos=qpos, ctrl=ctrl)
    return world


def reset_home(model: mujoco.MjModel, data: mujoco.MjData) -> None:
    """Reset ``data`` to the keyframe ``home`` of :func:`build_world` and compute its kinematics."""
    mujoco.mj_resetDataKeyframe(model, data, model.key(HOME_KEY).id)
    mujoco.mj_forward(model, data)


def export_xml(spec: mujoco.MjSpec, path: str | os.PathLike[str]) -> Path:
    """Write ``spec`` (compiled values, see ``MjSpec.to_xml``) as a self-contained MJCF file, atomically.

    MuJoCo loads the file as is; ``dm_control.mjcf.from_path`` needs ``escape_separators=True``,
    as dm_control reserves the ``/`` of the ``car{i}/`` prefixes for its own scopes.
    """
    return io.write_bytes(path, spec.to_xml().encode())


def _prefix(i: int) -> str:
    return f"car{i}/"


def _yaw_quat(theta: float) -> list[float]:
    return [math.cos(theta / 2), 0.0, 0.0, math.sin(theta / 2)]


@dataclass(frozen=True, eq=False)
class WorldIndex:
    """Model addresses and geometry of the N robots of a world, resolved once by name.

    Integer arrays index ``data.qpos``, ``data.qvel``, ``data.ctrl``, ``model.body_*`` etc.;
    float arrays are per-robot parameters. S = steering joints per robot (tricycle 1, Ackermann
    2: left, right); W = wheels per robot in the order of :data:`WHEELS` (tricycle: front,
    rear left, rear right; Ackermann: front left, front right, rear left, rear right).
    All arrays are read-only.

    Attributes:
        model: the robot model of every robot, ``"tricycle"`` or ``"ackermann"``.
        free_qpos: (N,) qpos address of each free joint (x, y, z, qw, qx, qy, qz).
        free_dof: (N,) dof address of each free joint.
        steer_qpos, steer_dof, steer_actuator: (N, S) steering joints and their position servos.
        wheel_dof, wheel_actuator, wheel_geom: (N, W) rolling joints, velocity servos, and
            collision geoms of the wheels.
        driven: (N, W) bool, whether each wheel's servo has a gain.
        wheel_xy: (N, W, 2) wheel centres in the chassis frame [m].
        wheel_steer: (W,) the steering column that turns each wheel, -1 for a fixed wheel.
        chassis_body, chassis_geom: (N,) chassis body and its collision envelope.
        alpha_site: (N,) site such that ``α = site_xy + alpha_offset·(cos(θ+β), sin(θ+β))``.
        alpha_offset: (N,) 0 where the site is α itself (tricycle), e at the front-axle centre.
        l1, l3, e, wheel_radius: (N,) geometry [m].
        steer_limit: (N,) b* [rad], ``inf`` without limit.
        max_wheel_speed: (N,) [rad/s].
        max_steer_rate: (N,) [rad/s], ``inf`` without limit.
    """

    model: str
    free_qpos: np.ndarray
    free_dof: np.ndarray
    steer_qpos: np.ndarray
    steer_dof: np.ndarray
    steer_actuator: np.ndarray
    wheel_dof: np.ndarray
    wheel_actuator: np.ndarray
    wheel_geom: np.ndarray
    driven: np.ndarray
    wheel_xy: np.ndarray
    wheel_steer: np.ndarray
    chassis_body: np.ndarray
    chassis_geom: np.ndarray
    alpha_site: np.ndarray
    alpha_offset: np.ndarray
    l1: np.ndarray
    l3: np.ndarray
    e: np.ndarray
    wheel_radius: np.ndarray
    steer_limit: np.ndarray
    max_wheel_speed: np.ndarray
    max_steer_rate: np.ndarray

    def __post_init__(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            if isinstance(value, np.ndarray):
                value.flags.writeable = False

    @property
    def num_robots(self) -> int:
        """Number of robots N."""
        return self.free_qpos.shape[0]

    # Derived index arrays, computed once: the control loop uses them every period.
    @cached_property
    def wheel_knuckle(self) -> np.ndarray:
        """(W,) steering column of each wheel, 0 for a fixed wheel (masked by ``wheel_steered``)."""
        return np.maximum(self.wheel_steer, 0)

    @cached_property
    def wheel_steered(self) -> np.ndarray:
        """(W,) 1.0 for a steered wheel, 0.0 for a fixed one."""
        return (self.wheel_steer >= 0).astype(np.float64)

    @cached_property
    def rate_limited(self) -> np.ndarray:
        """(N,) bool: robots with a finite ``max_steer_rate``."""
        return np.isfinite(self.max_steer_rate)

    @classmethod
    def from_model(cls, model: mujoco.MjModel, params: Sequence[VehicleParams]) -> WorldIndex:
        """Resolve the names of robots ``car0/`` … ``car{N-1}/`` in ``model`` (N = ``len(params)``).

        Args:
            model: compiled from :func:`build_world` with the same ``params``.
            params: the robots' parameters, for the geometry and limits.

        Raises:
            ValueError: if a robot or one of its elements is missing from ``model``.
        """
        params = tuple(params)
        if not params:
            raise ValueError("params: give at least one VehicleParams")
        kind = params[0].model
        if any(p.model != kind for p in params):
            raise ValueError("params: a world holds robots of one model")
        wheels, steers = WHEELS[kind], STEER_JOINTS[kind]

        def ids(obj: mujoco.mjtObj, names: Sequence[str]) -> list[list[int]]:
            out = []
            for i in range(len(params)):
                row = []
                for name in names:
                    full = f"{_prefix(i)}{name}"
                    found = mujoco.mj_name2id(model, obj, full)
                    if found < 0:
                        raise ValueError(
                            f"model: no {obj.name.removeprefix('mjOBJ_').lower()} named {full!r}"
                        )
                    row.append(found)
                out.append(row)
            return out

        joint = mujoco.mjtObj.mjOBJ_JOINT
        free = np.array(ids(joint, ["root"]))[:, 0]
        steer = np.array(ids(joint, steers))
        roll = np.array(ids(joint, [f"{w}_roll" for w in wheels]))
        wheel_actuator = np.array(ids(mujoco.mjtObj.mjOBJ_ACTUATOR, [f"{w}_drive" for w in wheels]))

        def xy(p: VehicleParams) -> list[tuple[float, float]]:
            front = [(p.l3, 0.0)] if kind == "tricycle" else [(p.l3, p.l1), (p.l3, -p.l1)]
            return [*front, (0.0, p.l1), (0.0, -p.l1)]

        def per_robot(get) -> np.ndarray:
            return np.array([get(p) for p in params], dtype=np.float64)

        return cls(
            model=kind,
            free_qpos=model.jnt_qposadr[free],
            free_dof=model.jnt_dofadr[free],
            steer_qpos=model.jnt_qposadr[steer],
            steer_dof=model.jnt_dofadr[steer],
            steer_actuator=np.array(ids(mujoco.mjtObj.mjOBJ_ACTUATOR, steers)),
            wheel_dof=model.jnt_dofadr[roll],
            wheel_actuator=wheel_actuator,
            wheel_geom=np.array(ids(mujoco.mjtObj.mjOBJ_GEOM, [f"{w}_contact" for w in wheels])),
            driven=model.actuator_gainprm[wheel_actuator, 0] != 0,
            wheel_xy=per_robot(xy),
            wheel_steer=np.array(_WHEEL_STEER[kind]),
            chassis_body=np.array(ids(mujoco.mjtObj.mjOBJ_BODY, ["chassis"]))[:, 0],
            chassis_geom=np.array(ids(mujoco.mjtObj.mjOBJ_GEOM, ["chassis_collision"]))[:, 0],
            alpha_site=np.array(ids(mujoco.mjtObj.mjOBJ_SITE, [_ALPHA_SITE[kind]]))[:, 0],
            alpha_offset=per_robot(lambda p: 0.0 if kind == "tricycle" else p.e),
            l1=per_robot(lambda p: p.l1),
            l3=per_robot(lambda p: p.l3),
            e=per_robot(lambda p: p.e),
            wheel_radius=per_robot(lambda p: p.wheel_radius),
            steer_limit=per_robot(lambda p: math.inf if p.steer_limit is None else p.steer_limit),
            max_wheel_speed=per_robot(lambda p: p.max_wheel_speed),
            max_steer_rate=per_robot(lambda p: math.inf if p.max_steer_rate is None else p.max_steer_rate),
        )


def _knuckle_angles(index: WorldIndex, beta: np.ndarray) -> np.ndarray:
    """Steering joint angles (N, S) that realise the (virtual) steering angles ``beta`` (N,)."""
    if index.model == "tricycle":
        return beta[:, None]
    return kinematics.ackermann_angles(beta, index.l1, index.l3)


def steering_angle(index: WorldIndex, knuckles: np.ndarray) -> np.ndarray:
    """(Virtual) steering angles ``(..., N)`` of steering joint angles ``(..., N, S)``."""
    if index.model == "tricycle":
        return knuckles[..., 0]
    return kinematics.ackermann_beta(knuckles[..., 0], knuckles[..., 1], index.l1, index.l3)


def pose_from_qpos(index: WorldIndex, qpos: np.ndarray) -> np.ndarray:
    """Pose ``(x, y, θ, β)`` of every robot, shape ``(..., N, 4)``, from ``qpos`` ``(..., nq)``.

    ``(x, y)`` and the heading θ (the yaw of the chassis quaternion, in (−π, π]) come from the free
    joint, whose body frame is the rear-axle midpoint; β from the steering joint (Ackermann: the
    virtual angle of the two knuckles, :func:`carform_mj.kinematics.ackermann_beta`). Works on one
    state or on a recorded sequence of them.
    """
    qpos = np.asarray(qpos, dtype=np.float64)
    flat = np.ascontiguousarray(qpos.reshape(-1, qpos.shape[-1]))
    out = np.empty((flat.shape[0], index.num_robots, 4))
    _poses(flat, index.free_qpos, index.steer_qpos, index.l1, index.l3, index.model == "ackermann", out)
    return out.reshape(*qpos.shape[:-1], index.num_robots, 4)


@numba.njit(cache=True)
def _ackermann_beta(left, right, l1, l3):
    """Scalar :func:`carform_mj.kinematics.ackermann_beta` for the compiled loops below."""
    from_left = math.atan2(l3 * math.sin(left), l3 * math.cos(left) + l1 * math.sin(left))
    from_right = math.atan2(l3 * math.sin(right), l3 * math.cos(right) - l1 * math.sin(right))
    return 0.5 * (from_left + from_right)


@numba.njit(cache=True)
def _poses(qpos, free_qpos, steer_qpos, l1, l3, ackermann, out):
    """The body of :func:`pose_from_qpos` for ``(M, nq)`` states, compiled: the control loop reads
    the pose every period, where numpy's per-call overhead rivalled the MuJoCo steps."""
    for m in range(qpos.shape[0]):
        for i in range(free_qpos.shape[0]):
            a = free_qpos[i]
            w, qx, qy, qz = qpos[m, a + 3], qpos[m, a + 4], qpos[m, a + 5], qpos[m, a + 6]
            out[m, i, 0] = qpos[m, a]
            out[m, i, 1] = qpos[m, a + 1]
            # Yaw of the quaternion; this form is exact for any norm, not only for unit quaternions.
            out[m, i, 2] = math.atan2(2 * (w * qz + qx * qy), w * w + qx * qx - qy * qy - qz * qz)
            if ackermann:
                out[m, i, 3] = _ackermann_beta(
                    qpos[m, steer_qpos[i, 0]], qpos[m, steer_qpos[i, 1]], l1[i], l3[i]
                )
            else:
                out[m, i, 3] = qpos[m, steer_qpos[i, 0]]


def alpha_from_qpos(index: WorldIndex, qpos: np.ndarray) -> np.ndarray:
    """Control point α ``(..., N, 2)`` of every robot from ``qpos`` ``(..., nq)``, without MuJoCo.

    The rigid chain chassis → steering knuckle → ``alpha`` site of :func:`measured_alpha`, in closed
    form: α = p + R(q)·(l3 + e·cos β, e·sin β, 0) for the tricycle (β the steering joint, q the
    chassis quaternion with its roll and pitch), and the front-axle centre p + R(q)·(l3, 0, 0) plus
    ``e·(cos(θ+β), sin(θ+β))`` for the Ackermann car. Equal to the site read-out to rounding
    (tested to 1e-12 m), and current right after ``mj_step``, so the physics loop needs no
    ``mj_kinematics`` per control period.
    """
    qpos = np.asarray(qpos, dtype=np.float64)
    flat = np.ascontiguousarray(qpos.reshape(-1, qpos.shape[-1]))
    n = index.num_robots
    pose = np.empty((flat.shape[0], n, 4))
    out = np.empty((flat.shape[0], n, 2))
    ackermann = index.model == "ackermann"
    _poses(flat, index.free_qpos, index.steer_qpos, index.l1, index.l3, ackermann, pose)
    _alphas_many(flat, index.free_qpos, index.l3, index.e, ackermann, pose, out)
    return out.reshape(*qpos.shape[:-1], n, 2)


@numba.njit(cache=True)
def _alphas_many(qpos, free_qpos, l3, e, ackermann, pose, out):
    for m in range(qpos.shape[0]):
        _alphas(qpos[m], free_qpos, l3, e, ackermann, pose[m], out[m])


@numba.njit(cache=True)
def _alphas(qpos, free_qpos, l3, e, ackermann, pose, out):
    """The body of :func:`alpha_from_qpos` for one state ``qpos`` (nq,) with its ``pose`` (N, 4)."""
    for i in range(free_qpos.shape[0]):
        a = free_qpos[i]
        w, qx, qy, qz = qpos[a + 3], qpos[a + 4], qpos[a + 5], qpos[a + 6]
        # MuJoCo normalizes the free joint's quaternion before using it; so does this.
        norm = math.sqrt(w * w + qx * qx + qy * qy + qz * qz)
        w, qx, qy, qz = w / norm, qx / norm, qy / norm, qz / norm
        r00 = 1.0 - 2.0 * (qy * qy + qz * qz)
        r01 = 2.0 * (qx * qy - w * qz)
        r10 = 2.0 * (qx * qy + w * qz)
        r11 = 1.0 - 2.0 * (qx * qx + qz * qz)
        if ackermann:
            vx, vy = l3[i], 0.0
        else:
            beta = pose[i, 3]
            vx, vy = l3[i] + e[i] * math.cos(beta), e[i] * math.sin(beta)
        out[i, 0] = qpos[a] + r00 * vx + r01 * vy
        out[i, 1] = qpos[a + 1] + r10 * vx + r11 * vy
        if ackermann:
            heading = pose[i, 2] + pose[i, 3]
            out[i, 0] += e[i] * math.cos(heading)
            out[i, 1] += e[i] * math.sin(heading)


def measured_pose(model: mujoco.MjModel, data: mujoco.MjData, index: WorldIndex) -> np.ndarray:
    """Pose ``(x, y, θ, β)`` of every robot, shape (N, 4), at ``data.time`` (:func:`pose_from_qpos`).

    Read from ``data.qpos``, so the pose is current right after ``mj_step`` too. ``model`` is not
    needed today; it is taken so that every helper has mujoco's ``(model, data)`` order.
    """
    del model  # see the docstring
    return pose_from_qpos(index, data.qpos)


def measured_alpha(
    model: mujoco.MjModel, data: mujoco.MjData, index: WorldIndex, *, refresh: bool = True
) -> np.ndarray:
    """Control point α of every robot, shape (N, 2), from its site, at ``data.time``.

    Tricycle: the ``alpha`` site on the steering knuckle (at wheel-centre height; x, y are α).
    Ackermann: the ``front_axle`` site plus ``e·(cos(θ+β), sin(θ+β))`` with the measured virtual β.
    ``mj_step`` leaves ``site_xpos`` at the start of the step, so by default this runs
    ``mj_kinematics`` first (positions only; the state and the next step are unchanged). Pass
    ``refresh=False`` when the caller already ran it at this state.
    """
    if refresh:
        mujoco.mj_kinematics(model, data)
    alpha = data.site_xpos[index.alpha_site, :2]
    if index.model == "tricycle":
        return alpha.copy()
    pose = measured_pose(model, data, index)
    heading = pose[:, 2] + pose[:, 3]
    return alpha + index.alpha_offset[:, None] * np.stack([np.cos(heading), np.sin(heading)], axis=1)


def wheel_rates(index: WorldIndex, beta: ArrayLike, knuckles: ArrayLike) -> np.ndarray:
    """Wheel rates per unit ``v`` [rad/s per 1/s], shape (N, W), for rolling without slip.

    The chassis moves as in eq. (2): the rear-axle midpoint at ``l3·cos β`` along x and the yaw rate
    ``sin β`` per unit v. A wheel centre at ``(px, py)`` then moves at ``(l3 cos β − py sin β,
    px sin β)``, and its rate is the component along the wheel's heading (its knuckle angle, 0 for a
    fixed wheel) over r. This gives the paper's rates: front wheel ``l3/r``, rear left
    ``(l3 cos β − l1 sin β)/r``, rear right ``(l3 cos β + l1 sin β)/r``. :func:`apply_inputs`
    computes the same rates in its compiled loop; this vectorized form is the reference it is
    tested against.

    Args:
        index: the world.
        beta: (N,) (virtual) steering angles [rad].
        knuckles: (N, S) steering joint angles [rad].
    """
    beta = np.asarray(beta, dtype=np.float64)[:, None]
    knuckles = np.asarray(knuckles, dtype=np.float64)
    sb, cb = np.sin(beta), np.cos(beta)
    vx = index.l3[:, None] * cb - index.wheel_xy[..., 1] * sb
    vy = index.wheel_xy[..., 0] * sb
    # A fixed wheel (wheel_steer −1) has heading 0: multiplying by the mask keeps this branch-free.
    delta = knuckles[:, index.wheel_knuckle] * index.wheel_steered
    return (vx * np.cos(delta) + vy * np.sin(delta)) / index.wheel_radius[:, None]


@numba.njit(cache=True)
def _servo_targets(v, beta_cmd, dt, ctrl, qpos, steer_actuator, steer_qpos, wheel_actuator, wheel_xy,
                   wheel_steer, driven, l1, l3, r, steer_limit, max_steer_rate, max_wheel_speed, ackermann,
                   applied):  # fmt: skip
    """The body of :func:`apply_inputs`, compiled: it runs every control period, and on a few robots
    numpy's per-call overhead was as large as the MuJoCo steps between two periods.

    The Ackermann relations are those of :func:`carform_mj.kinematics.ackermann_angles` and
    :func:`~carform_mj.kinematics.ackermann_beta`, written for scalars (tested equal).
    """
    for i in range(v.shape[0]):
        target = min(max(beta_cmd[i], -steer_limit[i]), steer_limit[i])
        if math.isfinite(max_steer_rate[i]):
            if ackermann:
                previous = _ackermann_beta(
                    ctrl[steer_actuator[i, 0]], ctrl[steer_actuator[i, 1]], l1[i], l3[i]
                )
            else:
                previous = ctrl[steer_actuator[i, 0]]
            step = max_steer_rate[i] * dt
            target = previous + min(max(target - previous, -step), step)
        if ackermann:
            s, c = math.sin(target), math.cos(target)
            ctrl[steer_actuator[i, 0]] = math.atan2(l3[i] * s, l3[i] * c - l1[i] * s)
            ctrl[steer_actuator[i, 1]] = math.atan2(l3[i] * s, l3[i] * c + l1[i] * s)
            beta = _ackermann_beta(qpos[steer_qpos[i, 0]], qpos[steer_qpos[i, 1]], l1[i], l3[i])
        else:
            ctrl[steer_actuator[i, 0]] = target
            beta = qpos[steer_qpos[i, 0]]
        # No-slip rate per unit v of every wheel (see wheel_rates), and the fastest driven one.
        sb, cb = math.sin(beta), math.cos(beta)
        peak = 0.0
        nw = wheel_actuator.shape[1]
        rates = np.empty(nw)
        for w in range(nw):
            px, py = wheel_xy[i, w, 0], wheel_xy[i, w, 1]
            vx = l3[i] * cb - py * sb
            vy = px * sb
            delta = qpos[steer_qpos[i, wheel_steer[w]]] if wheel_steer[w] >= 0 else 0.0
            rates[w] = (vx * math.cos(delta) + vy * math.sin(delta)) / r[i]
            if driven[i, w]:
                peak = max(peak, abs(rates[w]))
        vi = v[i]
        if peak * abs(vi) > max_wheel_speed[i]:
            vi *= max_wheel_speed[i] / (peak * abs(vi))
        for w in range(nw):
            ctrl[wheel_actuator[i, w]] = rates[w] * vi
        applied[i, 0] = vi
        applied[i, 1] = target


def apply_inputs(
    model: mujoco.MjModel,
    data: mujoco.MjData,
    index: WorldIndex,
    v: ArrayLike,
    beta_cmd: ArrayLike,
    *,
    dt: float | None = None,
) -> np.ndarray:
    """Write the servo targets in ``data.ctrl`` for the inputs ``v`` and steering targets ``beta_cmd``.

    Steering: ``beta_cmd`` (the integrated ``u``) is clipped to ±b* and, for robots with a
    ``max_steer_rate``, moved from the previous target (the servo's current ctrl) by at most
    ``max_steer_rate·dt``; the Ackermann knuckles get :func:`carform_mj.kinematics.ackermann_angles` of it.
    Wheels: every wheel servo gets the rate :func:`wheel_rates` for the measured steering, so that
    driven wheels (front: ``l3·v/r``; rear: the electronic differential) and freely rolling ones
    agree. If a driven wheel would exceed ``max_wheel_speed``, ``v`` is scaled down for the whole
    robot, which keeps the wheel rates in ratio and the path unchanged.

    Args:
        model, data: the world.
        index: its :class:`WorldIndex`.
        v: (N,) paper input v [1/s].
        beta_cmd: (N,) steering targets [rad].
        dt: time since the previous call [s]; required if a robot has a ``max_steer_rate``.

    Returns:
        (N, 2) the applied ``(v, β target)`` after the limits.
    """
    del model  # kept for mujoco's (model, data) order; the index holds every address
    v = np.asarray(v, dtype=np.float64)
    beta_cmd = np.asarray(beta_cmd, dtype=np.float64)
    n = index.num_robots
    if v.shape != (n,) or beta_cmd.shape != (n,):
        raise ValueError(
            f"v, beta_cmd: expected shapes ({n},) for {n} robots, got {v.shape} and {beta_cmd.shape}"
        )

    if index.rate_limited.any() and (dt is None or not dt > 0):
        raise ValueError(f"dt: give the control period (> 0) when a robot has max_steer_rate, got {dt!r}")
    applied = np.empty((n, 2))
    _servo_targets(
        v, beta_cmd, 0.0 if dt is None else float(dt), data.ctrl, data.qpos, index.steer_actuator,
        index.steer_qpos, index.wheel_actuator, index.wheel_xy, index.wheel_steer, index.driven, index.l1,
        index.l3, index.wheel_radius, index.steer_limit, index.max_steer_rate, index.max_wheel_speed,
        index.model == "ackermann", applied,
    )  # fmt: skip
    return applied
