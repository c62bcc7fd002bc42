"""MuJoCo worlds of car-like robots: robot specs, assembly, state read-out and actuation.

The robot files in ``models/`` hold the paper's default geometry (l1 = 1.5 m, l3 = 3.0 m,
e = 0.5 m); :func:`carform_mj.robots.robot_spec` loads one and edits it for a
:class:`~carform_mj.vehicle.Vehicle`, and :func:`build_world` attaches one such spec per robot to
``models/arena.xml`` with the prefixes ``car0/``, ``car1/``, ... Conventions (paper, section 2.1,
with the corrections listed in docs/conventions.md):

* pose ``(x, y, θ, β)``: rear-axle midpoint, heading, steering angle of the (virtual) front wheel;
* ``v`` is the paper's input: the front wheel centre moves at ``l3·v`` along ``θ + β``, the rear-axle
  midpoint at ``l3·cos β·v``, and the yaw rate is ``sin β·v`` (so ``v`` has units 1/s);
* ``α = (x, y) + l3·(cos θ, sin θ) + e·(cos(θ+β), sin(θ+β))``, eq. (6).

The step loop uses a :class:`WorldIndex`, built once from the compiled model, and the helpers
:func:`measured_pose`, :func:`measured_alpha` (or its closed form :func:`alpha_from_qpos`) and
:func:`apply_inputs`, vectorized over the robots with the index's arrays (no name look-ups).
"""

from __future__ import annotations

import copy
import functools
import math
import os
from collections.abc import Sequence
from dataclasses import dataclass, fields
from functools import cached_property
from pathlib import Path
from typing import TYPE_CHECKING

import mujoco
import numpy as np
from numpy.typing import ArrayLike

if TYPE_CHECKING:
    from carform_mj.scenario import Scenario

from carform_mj import carmodel, io, kernels, mjlog
from carform_mj.resources import MODELS_DIR
from carform_mj.robots import STEER_JOINTS, WHEELS, check_buildable, fit_tyre, pass_through, robot_spec
from carform_mj.vehicle import Vehicle

SCENE_XML = MODELS_DIR / "arena.xml"

HOME_KEY = "home"
"""Name of the keyframe that :func:`build_world` adds: every robot at its given pose."""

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


def build_world(params: Sequence[Vehicle], poses: ArrayLike, *, friction: float | None = None,
                colours: ArrayLike | None = None, opacity: ArrayLike | None = None,
                ) -> mujoco.MjSpec:  # fmt: skip
    """Assemble the scene with one robot per entry of ``params``, each at its pose.

    Robot ``i`` is ``robot_spec(params[i])`` with its chassis moved to ``(x, y)``, turned by ``θ``
    (the wheels stay on the floor), attached with the prefix ``car{i}/``: that is each free
    joint's ``qpos0``. The keyframe ``home`` (:data:`HOME_KEY`) adds the steering angles ``β``
    (joints and servo targets); start from it with :func:`reset_home`. The cars share their
    materials, one per role of the robot file, colour and opacity (:func:`material_name`), so that
    a world of any size stays within the renderer's limit (999 materials with a skybox).

    Args:
        params: one :class:`Vehicle` per robot, all of the same ``model``.
        poses: array (N, 4) of ``(x [m], y [m], θ [rad], β [rad])``.
        friction: the tyres' sliding friction (the wheel contacts' ``friction[0]``); ``None``: the file's.
        colours: (N,) index into :data:`PALETTE` of each car's paint; default ``i mod 10``.
        opacity: (N,) alpha in (0, 1] of each car's materials; default 1 (opaque).

    Returns:
        The world spec; ``spec.compile()`` gives the model (:func:`assemble` returns both).

    Raises:
        ValueError: for mismatched lengths, mixed models, or a β outside its steering limit.
    """
    return assemble(params, poses, friction=friction, colours=colours, opacity=opacity)[0]


def material_name(role: str, colour: int, opacity: float = 1.0) -> str:
    """The name of the cars' shared material of ``role`` (a material of the robot file: ``"paint"``,
    ``"metal"``, ``"tyre"``, ``"marker"``, ``"glass"``) for cars painted :data:`PALETTE`
    ``[colour]`` with ``opacity``: ``"car_paint_C3"``, ``"car_metal"``, ``"car_tyre_a0.3"``. Only
    the paint depends on the colour."""
    name = f"{_GROUP_PREFIX}_{role}_C{colour}" if role == PAINT else f"{_GROUP_PREFIX}_{role}"
    return name if opacity == 1.0 else f"{name}_a{opacity:g}"


# The prefix under which the groups of robots are attached (robot i's own is "{i}/" in its group),
# so that their elements are named car{i}/…; the shared materials start with it too (see assemble).
_GROUP_PREFIX = "car"
PAINT = "paint"
"""The robot files' material that carries the car's colour (:data:`PALETTE`)."""
_MATERIAL_FIELDS = ("rgba", "emission", "specular", "shininess", "reflectance", "metallic", "roughness",
                    "texrepeat", "texuniform")  # fmt: skip


@dataclass(frozen=True, eq=False)
class _Template:
    """One robot edited once (:func:`robot_spec`, the tyre friction) without its materials: ``uses``
    are the ``(kind, name, role)`` of the geoms and sites that had one, ``materials`` each role's."""

    spec: mujoco.MjSpec
    uses: tuple[tuple[str, str, str], ...]
    materials: dict[str, dict[str, object]]


def physical_robot_spec(
    p: Vehicle, friction: float | None = None, tyre: str = "contact", car_contacts: bool = True
) -> mujoco.MjSpec:
    """:func:`robot_spec` with the scenario's ``[physics]`` edits, for a world and for the dm-control
    entity alike: the wheels' sliding coefficient ``friction`` (``None``: the file's), the ``tyre``
    (:func:`carform_mj.robots.fit_tyre`) and, without ``car_contacts``, :func:`pass_through`."""
    spec = robot_spec(p)
    if friction is not None:
        for wheel in WHEELS[p.model]:
            spec.geom(f"{wheel}_contact").friction[0] = friction
    fit_tyre(spec, WHEELS[p.model], tyre)
    if not car_contacts:
        pass_through(spec)
    return spec


def _template(
    p: Vehicle, friction: float | None, tyre: str = "contact", car_contacts: bool = True
) -> _Template:
    spec = physical_robot_spec(p, friction, tyre, car_contacts)
    uses = []
    for kind, elements in (("geom", spec.geoms), ("site", spec.sites)):
        for element in elements:
            if element.material:
                uses.append((kind, element.name, element.material))
                element.material = ""
    materials = {}
    for material in list(spec.materials):
        materials[material.name] = {f: copy.copy(getattr(material, f)) for f in _MATERIAL_FIELDS}
        spec.delete(material)
    return _Template(spec, tuple(uses), materials)


def assemble(
    params: Sequence[Vehicle],
    poses: ArrayLike,
    *,
    friction: float | None = None,
    timestep: float | None = None,
    colours: ArrayLike | None = None,
    opacity: ArrayLike | None = None,
    tyre: str = "contact",
    car_contacts: bool = True,
) -> tuple[mujoco.MjSpec, mujoco.MjModel]:
    """:func:`build_world` and its compiled model, compiled once; ``timestep`` [s] sets the world's
    ``option.timestep`` (``None``: the arena's), ``tyre`` the tyres (``"slip"``: :mod:`carform_mj.tyres`),
    ``car_contacts = False`` lets the cars pass through each other (:func:`carform_mj.robots.pass_through`).

    The model is bit for bit ``spec.compile()`` (tested): the ``home`` keyframe is written into it as
    into the spec, so that no caller compiles twice (MuJoCo's compiler grows fastest with N).

    Why the robots are attached in groups: ``MjSpec.attach`` re-indexes every element of the parent
    spec, so attaching N robots one by one costs O(N²) (17 s at 1000 robots). They are attached ~√N
    at a time into a group spec, and each group into the world: O(N^1.5), with the element order,
    names and model of attaching them one by one (tested). Each group adds an empty default class
    named for its cars, ``car{first}-{last}/``, that the robots' classes (``car{i}/main`` …) nest in.
    """
    params = tuple(params)
    poses, n = _checked_poses(params, poses), len(params)
    colours = np.arange(n) % len(PALETTE) if colours is None else np.asarray(colours)
    if colours.shape != (n,) or colours.dtype.kind not in "iu" or not np.all((colours >= 0) & (colours < 10)):
        raise ValueError(f"colours: expected ({n},) integers in [0, {len(PALETTE)}), got {colours!r}")
    opacity = np.ones(n) if opacity is None else np.asarray(opacity, dtype=np.float64)
    if opacity.shape != (n,) or not np.all((opacity > 0.0) & (opacity <= 1.0)):
        raise ValueError(f"opacity: expected ({n},) values in (0, 1], got {opacity!r}")

    # one template per distinct robot
    templates = {p: _template(p, friction, tyre, car_contacts) for p in dict.fromkeys(params)}
    world = mujoco.MjSpec.from_file(str(SCENE_XML))
    if timestep is not None:
        world.option.timestep = timestep
    shared: dict[str, str] = {}  # shared material name -> role, for every material a car uses

    def material_of(i: int, role: str) -> str:
        name = material_name(role, int(colours[i]), float(opacity[i]))
        if name not in shared:
            shared[name] = role
            material = world.add_material(name=name)
            for field, value in templates[params[i]].materials[role].items():
                setattr(material, field, value)
            rgba = list(material.rgba)
            if role == PAINT:
                rgba[:3] = PALETTE[colours[i]]
            rgba[3] = opacity[i]
            material.rgba = rgba
        return name

    per_group = math.isqrt(n - 1) + 1  # ⌈√N⌉
    for first in range(0, n, per_group):
        last = min(first + per_group, n) - 1
        group = mujoco.MjSpec()
        group.default.name = f"{first}-{last}/"  # prefixed below: car{first}-{last}/
        for i in range(first, last + 1):
            template = templates[params[i]]
            robot = template.spec.copy()
            # The pose goes on the chassis itself rather than on the attachment frame: the saved
            # MJCF then has no <frame> elements, which dm_control's parser does not know.
            chassis = robot.body("chassis")
            x, y, theta = poses[i, :3]
            chassis.pos = [x, y, chassis.pos[2]]
            chassis.quat = _yaw_quat(theta)
            group.attach(robot, frame=group.worldbody.add_frame(), prefix=f"{i}/")
            # Each reference is set in the group, whose name look-ups are short (MjSpec searches
            # by name linearly); attaching the group prefixes it to the world's material.
            for kind, name, role in template.uses:
                reference = material_of(i, role).removeprefix(_GROUP_PREFIX)
                getattr(group, kind)(f"{i}/{name}").material = reference
        world.attach(group, frame=world.worldbody.add_frame(), prefix=_GROUP_PREFIX)

    # The keyframe needs the compiled layout of qpos and ctrl: it is compiled with qpos0 and no
    # control, then the steering angles are written into both the spec and the compiled model.
    home = world.add_key(name=HOME_KEY)
    model = world.compile()
    index = WorldIndex.from_model(model, params)
    qpos, ctrl = model.qpos0.copy(), np.zeros(model.nu)
    angles = _knuckle_angles(index, poses[:, 3])
    qpos[index.steer_qpos] = angles
    ctrl[index.steer_actuator] = angles
    home.qpos, home.ctrl = qpos, ctrl
    model.key_qpos[0], model.key_ctrl[0] = qpos, ctrl
    return world, model


def _checked_poses(params: tuple[Vehicle, ...], poses: ArrayLike) -> np.ndarray:
    """``poses`` as a float array (N, 4), checked against the robots ``params``.

    Raises:
        ValueError: naming the argument (``params[i]``, ``poses[i][3]``) and what is wrong.
    """
    poses, n = np.asarray(poses, dtype=np.float64), len(params)
    if not params:
        raise ValueError("params: give at least one Vehicle")
    if poses.shape != (n, 4):
        raise ValueError(f"poses: expected shape ({n}, 4) for {n} robots, got {poses.shape}")
    if not np.all(np.isfinite(poses)):
        raise ValueError("poses: every entry must be finite")
    for i, p in enumerate(params):
        if not isinstance(p, Vehicle):
            raise ValueError(f"params[{i}]: expected Vehicle, got {type(p).__name__}")
        if p.model != params[0].model:
            raise ValueError(
                f"params[{i}].model: {p.model!r} differs from params[0].model {params[0].model!r}; "
                "a world holds robots of one model"
            )
        limit = p.physical_steer_limit
        if abs(poses[i, 3]) > limit:
            message = f"|β| = {float(abs(poses[i, 3])):.6g} rad exceeds the steering range {limit:.6g} rad"
            raise ValueError(f"poses[{i}][3]: {message}")
    return poses


START_FIELDS = ("body_pos", "body_quat", "qpos0", "qpos_spring", "key_qpos", "key_ctrl")
"""The model fields that the robots' start poses set in a world of :func:`assemble`
(:func:`start_fields`); ``mj_setConst`` derives the rest of what depends on them."""


def start_fields(model: mujoco.MjModel, params: Sequence[Vehicle], poses: ArrayLike, *,
                 index: WorldIndex | None = None) -> dict[str, np.ndarray]:  # fmt: skip
    """The :data:`START_FIELDS` of ``model``, a world of :func:`assemble` of the robots ``params``,
    for the start ``poses`` (N, 4) ``(x [m], y [m], θ [rad], β [rad])`` instead of its own.

    With these written into a copy of ``model`` (or a batch's per-simulation fields) and
    ``mj_setConst`` run on it, every array of the model is bit for bit that of :func:`assemble` at
    ``poses`` (tested): worlds that differ only in their start poses share one compile. (The
    compiler's ``stat.meaninertia`` keeps ``model``'s value; MuJoCo's dynamics no longer read it.)
    ``index``: ``model``'s :class:`WorldIndex` for ``params``, where the caller has one (else resolved).

    Raises:
        ValueError: for poses :func:`assemble` refuses (the same messages).
    """
    poses = _checked_poses(tuple(params), poses)
    index = WorldIndex.from_model(model, params) if index is None else index
    out = {name: getattr(model, name).copy() for name in START_FIELDS}
    body = index.chassis_body
    out["body_pos"][body, :2] = poses[:, :2]
    out["body_quat"][body] = [_yaw_quat(theta) for theta in poses[:, 2]]
    placement = np.concatenate((out["body_pos"][body], out["body_quat"][body]), axis=1)
    for name in ("qpos0", "qpos_spring"):  # a free joint's qpos0 is its body's placement
        out[name][index.free_qpos[:, None] + np.arange(7)] = placement
    home = model.key(HOME_KEY).id
    angles = _knuckle_angles(index, poses[:, 3])
    out["key_qpos"][home] = out["qpos0"]
    out["key_qpos"][home, index.steer_qpos] = angles
    out["key_ctrl"][home] = 0.0
    out["key_ctrl"][home, index.steer_actuator] = angles
    return out


def vehicles(scenario: Scenario) -> list[Vehicle]:
    """The robots of ``scenario``, checked buildable as MuJoCo robots of one model.

    Raises:
        ValueError: naming the robot (``robots[i]: ...``, numbered from 1) and the field.
    """
    out = list(scenario.vehicles)
    for i, v in enumerate(out):
        try:
            check_buildable(v)
        except ValueError as err:
            raise ValueError(f"robots[{i + 1}]: {err}") from None
    if any(v.model != out[0].model for v in out):
        raise ValueError("robots: a MuJoCo world needs every robot of one vehicle.model")
    return out


def effective_max_speed(scenario: Scenario) -> np.ndarray:
    """``(N,)`` front-wheel speed bound [m/s] the MuJoCo cars obey: ``max_speed`` where the
    scenario sets it, else the model's wheel-speed limit times the wheel radius."""
    return np.array([v.effective_max_speed for v in vehicles(scenario)])


@functools.lru_cache(maxsize=64)
def traction_limit(vehicle: Vehicle) -> float:
    """The longitudinal acceleration [m/s²] the robot's driven wheels can give it on level ground,
    ``Σ τ_max / (M·r)`` (:attr:`WorldIndex.drive_accel`), read off a one-robot world of it."""
    _, model = assemble([vehicle], np.zeros((1, 4)))
    return float(WorldIndex.from_model(model, [vehicle]).drive_accel[0])


def build_spec(scenario: Scenario) -> mujoco.MjSpec:
    """The assembled world of ``scenario``: the arena, one robot per car at its pose, its ``[physics]``."""
    return assemble_scenario(scenario)[0]


def assemble_scenario(scenario: Scenario) -> tuple[mujoco.MjSpec, mujoco.MjModel]:
    """:func:`build_spec` and its compiled model, compiled once (:func:`assemble`)."""
    p = scenario.physics
    return assemble(vehicles(scenario), scenario.poses, friction=p.friction, timestep=p.timestep, tyre=p.tyre,
                    car_contacts=p.car_contacts)  # fmt: skip


@dataclass
class World:
    """A compiled world with its data and name index, ready to step from the scenario's poses.

    Attributes:
        spec: the assembled :class:`mujoco.MjSpec` (:func:`build_spec`).
        model: its compiled model.
        data: its data, reset to the ``home`` keyframe (:func:`reset_home`).
        index: the robots' addresses and geometry (:class:`WorldIndex`).
    """

    spec: mujoco.MjSpec
    model: mujoco.MjModel
    data: mujoco.MjData
    index: WorldIndex

    @classmethod
    def from_scenario(cls, scenario: Scenario) -> World:
        """Build, compile and reset the world of ``scenario``."""
        spec, model = assemble_scenario(scenario)
        data = mujoco.MjData(model)
        reset_home(model, data)
        return cls(spec, model, data, WorldIndex.from_model(model, vehicles(scenario)))


def reset_home(model: mujoco.MjModel, data: mujoco.MjData) -> None:
    """Reset ``data`` to the keyframe ``home`` of :func:`build_world` and compute its kinematics."""
    mujoco.mj_resetDataKeyframe(model, data, model.key(HOME_KEY).id)
    with mjlog.mujoco_warnings():  # a warning here also stays in data.warning, where the backend reads it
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
        chassis_offset: (N, 3) the chassis frame's origin in its free joint's frame [m]: zero in a
            world of :func:`assemble` (the free joint is the chassis'), the chassis' offset from the
            attachment frame that holds the free joint in the dm-control environments.
        wheel_steer: (W,) the steering column that turns each wheel, -1 for a fixed wheel.
        chassis_body, chassis_geom: (N,) chassis body and its collision envelope.
        alpha_site: (N,) site such that ``α = site_xy + alpha_offset·(cos(θ+β), sin(θ+β))``.
        alpha_offset: (N,) 0 where the site is α itself (tricycle), e at the front-axle centre.
        l1, l3, e, wheel_radius: (N,) geometry [m].
        steer_limit: (N,) b* [rad]: ``steer_limit``, else the robot file's mechanical stop.
        max_wheel_speed: (N,) [rad/s].
        max_steer_rate: (N,) [rad/s], ``inf`` without limit.
        rolling_mass: (N,) M [kg], the mass that rolling straight moves: the robot's bodies plus
            each wheel's axle inertia and armature over r² (:func:`rolling_mass`).
        drive_lead: (N,) ``M·r/Σkv`` [s] over the driven wheels' velocity-servo gains: the
            feedforward that cancels their rate deficit under acceleration
            (:func:`carform_mj.kernels.drive_feedforward`).
        drive_accel: (N,) the driven wheels' traction limit ``Σ τ_max/(M·r)`` [m/s²].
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
    chassis_offset: np.ndarray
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
    rolling_mass: np.ndarray
    drive_lead: np.ndarray
    drive_accel: np.ndarray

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
    def from_model(cls, model: mujoco.MjModel, params: Sequence[Vehicle]) -> WorldIndex:
        """Resolve the names of robots ``car0/`` … ``car{N-1}/`` in ``model`` (N = ``len(params)``).

        Args:
            model: compiled from :func:`build_world` with the same ``params``.
            params: the robots' parameters, for the geometry and limits.

        Raises:
            ValueError: if a robot or one of its elements is missing from ``model``.
        """
        params = tuple(params)
        if not params:
            raise ValueError("params: give at least one Vehicle")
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

        def xy(p: Vehicle) -> list[tuple[float, float]]:
            front = [(p.l3, 0.0)] if kind == "tricycle" else [(p.l3, p.l1), (p.l3, -p.l1)]
            return [*front, (0.0, p.l1), (0.0, -p.l1)]

        def per_robot(get) -> np.ndarray:
            return np.array([get(p) for p in params], dtype=np.float64)

        radius = per_robot(lambda p: p.wheel_radius)
        mass = rolling_mass(model, free, roll, radius)
        driven = model.actuator_gainprm[wheel_actuator, 0] != 0
        kv = np.where(driven, model.actuator_gainprm[wheel_actuator, 0], 0.0).sum(axis=1)
        torque = np.where(driven, np.abs(model.actuator_forcerange[wheel_actuator]).min(axis=-1), 0.0)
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
            driven=driven,
            wheel_xy=per_robot(xy),
            chassis_offset=np.zeros((len(params), 3)),
            wheel_steer=np.array(_WHEEL_STEER[kind]),
            chassis_body=np.array(ids(mujoco.mjtObj.mjOBJ_BODY, ["chassis"]))[:, 0],
            chassis_geom=np.array(ids(mujoco.mjtObj.mjOBJ_GEOM, ["chassis_collision"]))[:, 0],
            alpha_site=np.array(ids(mujoco.mjtObj.mjOBJ_SITE, [_ALPHA_SITE[kind]]))[:, 0],
            alpha_offset=per_robot(lambda p: 0.0 if kind == "tricycle" else p.e),
            l1=per_robot(lambda p: p.l1),
            l3=per_robot(lambda p: p.l3),
            e=per_robot(lambda p: p.e),
            wheel_radius=radius,
            steer_limit=per_robot(lambda p: p.physical_steer_limit),
            max_wheel_speed=per_robot(lambda p: p.max_wheel_speed),
            max_steer_rate=per_robot(lambda p: math.inf if p.max_steer_rate is None else p.max_steer_rate),
            rolling_mass=mass,
            drive_lead=mass * radius / kv,
            drive_accel=torque.sum(axis=1) / (mass * radius),
        )


def _knuckle_angles(index: WorldIndex, beta: np.ndarray) -> np.ndarray:
    """Steering joint angles (N, S) that realise the (virtual) steering angles ``beta`` (N,)."""
    if index.model == "tricycle":
        return beta[:, None]
    return carmodel.ackermann_angles(beta, index.l1, index.l3)


def steering_angle(index: WorldIndex, knuckles: np.ndarray) -> np.ndarray:
    """(Virtual) steering angles ``(..., N)`` of steering joint angles ``(..., N, S)``."""
    if index.model == "tricycle":
        return knuckles[..., 0]
    return carmodel.ackermann_beta(knuckles[..., 0], knuckles[..., 1], index.l1, index.l3)


def pose_from_qpos(index: WorldIndex, qpos: np.ndarray) -> np.ndarray:
    """Pose ``(x, y, θ, β)`` of every robot, shape ``(..., N, 4)``, from ``qpos`` ``(..., nq)``.

    ``(x, y)`` and the heading θ (the yaw of the chassis quaternion, in (−π, π]) come from the free
    joint, whose body frame is the rear-axle midpoint; β from the steering joint (Ackermann: the
    virtual angle of the two knuckles, :func:`carform_mj.carmodel.ackermann_beta`). Works on one
    state or on a recorded sequence of them.
    """
    qpos = np.asarray(qpos, dtype=np.float64)
    flat = np.ascontiguousarray(qpos.reshape(-1, qpos.shape[-1]))
    out = np.empty((flat.shape[0], index.num_robots, 4))
    kernels.poses_from_qpos(
        flat, index.free_qpos, index.steer_qpos, index.l1, index.l3, index.model == "ackermann", out
    )
    return out.reshape(*qpos.shape[:-1], index.num_robots, 4)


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
    kernels.poses_from_qpos(flat, index.free_qpos, index.steer_qpos, index.l1, index.l3, ackermann, pose)
    kernels.alphas_from_qpos_many(flat, index.free_qpos, index.l3, index.e, ackermann, pose, out)
    return out.reshape(*qpos.shape[:-1], n, 2)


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


def rolling_mass(model: mujoco.MjModel, free_joint: np.ndarray, wheel_joint: np.ndarray,
                 radius: np.ndarray) -> np.ndarray:  # fmt: skip
    """The mass [kg] each robot's wheels accelerate when it rolls straight ahead: ``2·KE/v²`` of the
    motion at speed v with every wheel rolling without slip, ``M + Σ_w (I_w + armature_w)/r²``.

    It is read off MuJoCo's joint-space inertia at ``qpos0`` (``qvelᵀ M(q) qvel`` with the free
    joint moving forward at 1 m/s and each wheel's hinge at 1/r rad/s), so every body of the robot
    (chassis, knuckle, wheels) and every armature counts as the model has it.

    Args:
        model: a compiled world.
        free_joint: (N,) each robot's free joint.
        wheel_joint: (N, W) each robot's rolling hinges (axle along the chassis' y: forward rolling
            is a positive rate).
        radius: (N,) wheel radius r [m].
    """
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    inertia_qvel = np.empty(model.nv)
    out = np.empty(len(free_joint))
    for i, (joint, wheels) in enumerate(zip(free_joint, wheel_joint, strict=True)):
        qw, qx, qy, qz = model.qpos0[model.jnt_qposadr[joint] + 3 : model.jnt_qposadr[joint] + 7]
        heading = math.atan2(2.0 * (qw * qz + qx * qy), 1.0 - 2.0 * (qy * qy + qz * qz))
        qvel = np.zeros(model.nv)
        dof = model.jnt_dofadr[joint]
        qvel[dof : dof + 2] = math.cos(heading), math.sin(heading)  # the free joint's world-frame velocity
        qvel[model.jnt_dofadr[wheels]] = 1.0 / radius[i]
        mujoco.mj_mulM(model, data, inertia_qvel, qvel)
        out[i] = qvel @ inertia_qvel
    return out


def apply_inputs(
    model: mujoco.MjModel,
    data: mujoco.MjData,
    index: WorldIndex,
    v: ArrayLike,
    beta_cmd: ArrayLike,
    *,
    dt: float | None = None,
    accel: ArrayLike | None = None,
    measured: ArrayLike | None = None,
    slip_gain: float = 0.0,
) -> np.ndarray:
    """Write the servo targets in ``data.ctrl`` for the inputs ``v`` and steering targets ``beta_cmd``.

    Steering: ``beta_cmd`` (the integrated ``u``) is clipped to ±b* and, for robots with a
    ``max_steer_rate``, moved from the previous target (the servo's current ctrl) by at most
    ``max_steer_rate·dt``; the Ackermann knuckles get :func:`carform_mj.carmodel.ackermann_angles` of it.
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
        accel: (N,) a front-wheel speed change [m/s²]: with it, each driven wheel's target leads
            by the drive feedforward :func:`carform_mj.kernels.drive_feedforward` of
            :attr:`WorldIndex.drive_lead` (what the saturation-aware law's cars run with the
            reference's speed change); ``None``: no lead.
        measured: (N,) each car's measured v [1/s] (:func:`carform_mj.kernels.measure_speed`):
            with a ``slip_gain`` > 0 the wheels turn at :func:`drive_speed` of the applied v (what
            the saturation-aware law's cars run on the slip tyre); ``None``: at v.
        slip_gain: :func:`drive_speed`'s gain.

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
    if accel is None:
        lead, ref = np.zeros(n), np.zeros(n)
    else:
        ref = np.ascontiguousarray(accel, dtype=np.float64)
        if ref.shape != (n,):
            raise ValueError(f"accel: expected shape ({n},) for {n} robots, got {ref.shape}")
        lead = index.drive_lead
    applied = np.empty((n, 2))
    args = (v, beta_cmd, 0.0 if dt is None else float(dt), data.ctrl, data.qpos, kernels.mj_index(index))
    if measured is None:
        cars = kernels.cars([index], drive_lead=lead[None])  # one simulation: row 0
        kernels.servo_targets(*args, cars, 0, ref, applied)
    else:
        measured = np.ascontiguousarray(measured, dtype=np.float64)
        if measured.shape != (n,):
            raise ValueError(f"measured: expected shape ({n},) for {n} robots, got {measured.shape}")
        cars = kernels.cars([index], drive_lead=lead[None], drive_slip=np.full((1, n), float(slip_gain)))
        kernels.servo_targets(*args, cars, 0, ref, applied, measured)
    return applied


def drive_speed(v: ArrayLike, measured: ArrayLike, gain: ArrayLike) -> np.ndarray:
    """The speed [1/s] the wheels are driven at for the law's ``v`` (N,) [1/s] and the car's
    ``measured`` v (N,) [1/s]: ``v + clip(gain·(v − measured), ±DRIVE_SLIP_CAP·|v|)``; the numpy
    reference of :func:`carform_mj.kernels.drive_speed` (why: there)."""
    v = np.asarray(v, dtype=np.float64)
    cap = kernels.DRIVE_SLIP_CAP * np.abs(v)
    error = np.asarray(gain, dtype=np.float64) * (v - np.asarray(measured, dtype=np.float64))
    return v + np.clip(error, -cap, cap)
