"""The robot files of ``models/`` edited for a :class:`~carform_mj.vehicle.Vehicle`.

The files hold the paper's default geometry (l1 = 1.5 m, l3 = 3.0 m, e = 0.5 m, r = 0.35 m);
:func:`robot_spec` loads one and edits every number a vehicle sets (body positions, sizes,
inertias, joint ranges, servo limits), and :func:`fit_tyre` fits it with the ``[physics] tyre``
(the slip tyre's frictionless contacts and load sensor). :mod:`carform_mj.world` attaches such
specs to the arena and reads the compiled worlds; the names here (``WHEELS``, ``STEER_JOINTS``) are
the layout its index resolves.
"""

from __future__ import annotations

from collections.abc import Sequence

import mujoco
import numpy as np

from carform_mj import carmodel
from carform_mj.resources import MODELS_DIR
from carform_mj.validation import key_error
from carform_mj.vehicle import Vehicle

ROBOT_XML = {"tricycle": MODELS_DIR / "tricycle.xml", "ackermann": MODELS_DIR / "ackermann.xml"}

# Wheel bodies of each model, in the column order of WorldIndex's wheel arrays. A wheel body
# "<w>_wheel" has the joint "<w>_roll", the geoms "<w>_tyre" (visual) and "<w>_contact", and the
# actuator "<w>_drive".
WHEELS = {
    "tricycle": ("front", "rear_left", "rear_right"),
    "ackermann": ("front_left", "front_right", "rear_left", "rear_right"),
}
# Steering joints (and their position servos, of the same name), in column order.
STEER_JOINTS = {"tricycle": ("steer",), "ackermann": ("steer_left", "steer_right")}
# Layout of the chassis around the wheels [m], mirrored by the numbers marked [l1 l3 r] in the
# robot files (tests/test_models.py checks that robot_spec(default) reproduces the files).
_CLEARANCE = 0.15  # collision envelope: bottom above the floor
_HEADROOM = 0.35  # collision envelope: top above the wheel tops
_DECK_LIFT = 0.15  # deck / car body centre above the wheel tops
MIN_L1 = 0.5  # [m] the chassis visuals need a track of at least 1 m


LOAD_SENSOR = "tyre_loads"
"""The accelerometer (and its site) on each slip-tyre chassis: its data are not used; it makes
``mj_step`` compute ``cfrc_ext``, from which the tyres read their normal loads."""


def fit_tyre(spec: mujoco.MjSpec, wheels: Sequence[str], tyre: str) -> None:
    """Fit a robot spec with ``tyre`` (``[physics] tyre``; :mod:`carform_mj.tyres`): nothing for
    ``"contact"``; for ``"slip"``, make its ``<w>_contact`` geoms (``wheels``: the names ``w``)
    frictionless in the tangent plane (``condim = 1``; their ``priority`` makes that the contact's)
    and add the :data:`LOAD_SENSOR` accelerometer on its chassis."""
    if tyre == "contact":
        return
    if tyre != "slip":
        raise ValueError(f"tyre: {tyre!r} is not a tyre; use 'contact' or 'slip'")
    for wheel in wheels:
        spec.geom(f"{wheel}_contact").condim = 1
    spec.body("chassis").add_site(name=LOAD_SENSOR, size=[0.05, 0.0, 0.0], group=4)
    spec.add_sensor(name=LOAD_SENSOR, type=mujoco.mjtSensor.mjSENS_ACCELEROMETER,
                    objtype=mujoco.mjtObj.mjOBJ_SITE, objname=LOAD_SENSOR)  # fmt: skip


def check_buildable(vehicle: Vehicle) -> None:
    """Raise a ``ValueError`` naming the field if the MuJoCo robot cannot be built for ``vehicle``.

    The kinematic laws accept any :class:`~carform_mj.vehicle.Vehicle`; the robot files' chassis
    visuals need a half track ``l1`` of at least :data:`MIN_L1`.
    """
    if vehicle.l1 < MIN_L1:
        message = f"must be >= {MIN_L1} m (the chassis is modelled for it), got {vehicle.l1!r}"
        raise key_error("Vehicle", "l1", message)


def robot_spec(params: Vehicle | None = None) -> mujoco.MjSpec:
    """Load the robot file of ``params.model`` and edit it to ``params``.

    The file holds the defaults, so ``robot_spec(Vehicle(model=m))`` is the file itself.
    Edited: body positions (l1, l3), the α site (e), wheel geom sizes, wheel inertias and the
    chassis height (r), the chassis envelope and its inertia (l1, l3, r), steering joint ranges
    and servo ctrlranges (``steer_limit``), wheel servo ctrlrange and forcerange (speed and torque
    limits). An undriven wheel's velocity servo gets zero gain (``kv = 0``: ``gainprm[0]`` and
    ``biasprm[2]``), so it applies no torque and the wheel rolls freely, while every robot keeps
    the same actuators.

    Args:
        params: the robot; ``None`` for ``Vehicle()``.

    Returns:
        A fresh spec whose chassis has the free joint ``root``.
    """
    p = Vehicle() if params is None else params
    check_buildable(p)
    spec = mujoco.MjSpec.from_file(str(ROBOT_XML[p.model]))
    _edit_chassis(spec, p)
    if p.model == "tricycle":
        _edit_tricycle(spec, p)
    else:
        _edit_ackermann(spec, p)
    _edit_wheels(spec, p)
    _edit_steering(spec, p)
    return spec


WORLD_BIT = 1
"""The collision bit of the world (the floor keeps MuJoCo's default contype = conaffinity = 1);
the chassis envelopes have bit 2 (the robot files' ``chassis`` class, models/README.md)."""


def pass_through(spec: mujoco.MjSpec) -> None:
    """Let a robot's chassis pass through other cars' (``[physics] car_contacts = false``), in place.

    Its collision envelope keeps its type bit 2 but is left affine to the world's bit alone: it
    still rests on the floor, and two envelopes, each of type 2 and neither affine to 2, never
    collide (MuJoCo collides two geoms if ``contype1 & conaffinity2 || contype2 & conaffinity1``).
    """
    spec.geom("chassis_collision").conaffinity = WORLD_BIT


def _edit_chassis(spec: mujoco.MjSpec, p: Vehicle) -> None:
    r, half_width = p.wheel_radius, _tyre_half_width(spec, p)
    spec.body("chassis").pos = [0.0, 0.0, r]
    # The collision envelope encloses the wheels, which touch nothing but the floor, so that
    # cars meet chassis to chassis. Its frame is the chassis frame, at wheel-centre height.
    envelope = spec.geom("chassis_collision")
    envelope.pos = [p.l3 / 2, 0.0, (_CLEARANCE + _HEADROOM) / 2]
    envelope.size = [
        p.l3 / 2 + r + carmodel.CHASSIS_OVERHANG,
        p.l1 + half_width + carmodel.CHASSIS_SIDE_MARGIN,
        r + (_HEADROOM - _CLEARANCE) / 2,
    ]
    chassis = spec.body("chassis")
    chassis.ipos = list(envelope.pos)
    chassis.inertia = _box_inertia(chassis.mass, 2 * np.asarray(envelope.size))
    spec.geom("rear_axle").size = [0.05, p.l1, 0.05]


def _edit_tricycle(spec: mujoco.MjSpec, p: Vehicle) -> None:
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


def _edit_ackermann(spec: mujoco.MjSpec, p: Vehicle) -> None:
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


def _edit_wheels(spec: mujoco.MjSpec, p: Vehicle) -> None:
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
        gain = kv if wheel.startswith(p.drive_axle) else 0.0
        motor.gainprm[0] = gain
        motor.biasprm[2] = -gain


def _edit_steering(spec: mujoco.MjSpec, p: Vehicle) -> None:
    limit = p.physical_steer_limit
    if p.model == "tricycle":
        ranges = {"steer": (-limit, limit)}
    else:
        # The virtual range ±b* maps to an asymmetric range of each knuckle: the wheel on the
        # inside of the turn steers further.
        left, right = np.moveaxis(carmodel.ackermann_angles(np.array([-limit, limit]), p.l1, p.l3), -1, 0)
        ranges = {"steer_left": tuple(left), "steer_right": tuple(right)}
    for name, bounds in ranges.items():
        # The files' joints and servos carry their mechanical range, so the compiler's autolimits
        # already make them limited.
        spec.joint(name).range = bounds
        spec.actuator(name).ctrlrange = bounds


def _tyre_half_width(spec: mujoco.MjSpec, p: Vehicle) -> float:
    return float(spec.geom(f"{WHEELS[p.model][0]}_tyre").size[1])


def _box_inertia(mass: float, dims: np.ndarray) -> list[float]:
    """Principal moments of a uniform solid box of full side lengths ``dims``."""
    sq = np.asarray(dims) ** 2
    return [mass * (sq[1] + sq[2]) / 12, mass * (sq[0] + sq[2]) / 12, mass * (sq[0] + sq[1]) / 12]
