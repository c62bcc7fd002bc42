"""``CarLikeRobot``: the project's MJCF car as a dm_control composer robot.

The MJCF comes from :func:`carform_mj.world.robot_spec` (the same robot the physics backend
drives), exported to XML and parsed by ``dm_control.mjcf``, with its free joint ``root`` removed:
the arena attaches the robot with a free joint of its own (``arena.add_free_entity``), which
dm_control names after the robot (``car0/``). Every element keeps the name of the robot file
(``chassis``, ``steer``, ``front_roll``, ...; ``models/README.md``), prefixed ``<name>/``.

Observables (all float64, read from the current MuJoCo state; see ``docs/envs.md``):

==================  =====  ==================================================================
``pose``            (3,)   x [m], y [m], θ [rad] of the rear-axle midpoint (chassis frame)
``steering_angle``  (1,)   β [rad], the physical (virtual, for the Ackermann car) wheel angle
``alpha``           (2,)   control point α [m], from the ``alpha`` / ``front_axle`` site (eq. 6)
``wheel_speeds``    (W,)   wheel spin rates [rad/s], in the order of ``world.WHEELS[model]``
``body_velocity``   (3,)   forward and leftward speed of the rear-axle midpoint [m/s] in the
                           chassis frame, and the yaw rate [rad/s]
``speed``           (1,)   the measured input v [1/s] (front wheel centre's speed along its
                           heading over l3, :func:`carform_mj.kernels.measure_speed`)
==================  =====  ==================================================================

In the tasks the values come from the task's compiled read-out of all robots (``reader``).

Pose, β and α come from :func:`carform_mj.world.measured_pose` and
:func:`~carform_mj.world.measured_alpha` on a one-robot :class:`~carform_mj.world.WorldIndex`,
resolved once per compiled model (``after_compile``), so they are exactly what the physics
backend's controller reads.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import mujoco
import numpy as np
from dm_control import composer, mjcf
from dm_control.composer.observation import observable

from carform_mj import carmodel, kernels, world
from carform_mj.envs import index as world_index
from carform_mj.vehicle import Vehicle


class CarLikeRobotObservables(composer.Observables):
    """The robot's observables; all are enabled by the tasks of :mod:`carform_mj.envs`."""

    def _read(self, name: str, own):
        reader = self._entity.reader
        if reader is None:
            return observable.Generic(own)
        return observable.Generic(lambda physics: reader(physics, name))

    @composer.observable
    def pose(self):
        return self._read("pose", lambda physics: self._entity.measured_pose(physics)[:3])

    @composer.observable
    def steering_angle(self):
        return self._read("steering_angle", lambda physics: self._entity.measured_pose(physics)[3:])

    @composer.observable
    def alpha(self):
        return self._read("alpha", self._entity.measured_alpha)

    @composer.observable
    def wheel_speeds(self):
        return self._read("wheel_speeds", self._entity.wheel_speeds)

    @composer.observable
    def body_velocity(self):
        return self._read("body_velocity", self._entity.body_velocity)

    @composer.observable
    def speed(self):
        return self._read("speed", self._entity.speed)

    @property
    def proprioception(self) -> list:
        return [self.pose, self.steering_angle, self.alpha, self.wheel_speeds, self.body_velocity, self.speed]


class CarLikeRobot(composer.Robot):
    """A car-like robot of the paper (tricycle) or a four-wheel Ackermann car.

    Args (of the constructor, through ``_build``):
        params: geometry and actuator limits (:class:`carform_mj.vehicle.Vehicle`: model
            ``tricycle``/``ackermann``, l1, l3, e, wheel radius, steering limit, wheel speed and
            torque limits, steering-rate limit, drive). ``None``: the paper's tricycle.
        name: the MJCF model name, which prefixes every element (``car0/chassis``).
        rgba: paint colour of the body, or ``None`` for the robot file's.
        friction: tyre-floor sliding friction coefficient, or ``None`` for the file's (1.0).
        tyre: ``"contact"`` or ``"slip"`` (:func:`carform_mj.robots.fit_tyre`; the task applies the
            slip tyre's forces).
        car_contacts: ``False``: its chassis passes through other cars'
            (:func:`carform_mj.robots.pass_through`).
        reader: ``None`` (the observables compute their values), or ``reader(physics, name)`` giving
            them (the tasks pass their compiled read-out of every robot at once).
    """

    def _build(
        self,
        params: Vehicle | None = None,
        *,
        name: str = "car",
        rgba: Sequence[float] | None = None,
        friction: float | None = None,
        reader=None,
        tyre: str = "contact",
        car_contacts: bool = True,
    ) -> None:
        self._reader = reader
        self._params = Vehicle() if params is None else params
        spec = world.physical_robot_spec(self._params, friction, tyre, car_contacts)  # as a world's cars
        root = mjcf.from_xml_string(spec.to_xml())
        root.find("joint", "root").remove()
        _restore_precision(root, spec)
        root.model = name
        if rgba is not None:
            root.find("material", "paint").rgba = list(rgba)
        self._mjcf_root = root
        wheels = world.WHEELS[self._params.model]
        steers = world.STEER_JOINTS[self._params.model]
        self._chassis = root.find("body", "chassis")
        self._steer_joints = tuple(root.find("joint", s) for s in steers)
        self._steer_servos = tuple(root.find("actuator", s) for s in steers)
        self._wheel_joints = tuple(root.find("joint", f"{w}_roll") for w in wheels)
        self._wheel_servos = tuple(root.find("actuator", f"{w}_drive") for w in wheels)
        self._chassis_geom = root.find("geom", "chassis_collision")
        self._index_cache: tuple[object, world.WorldIndex, np.ndarray] | None = None
        self._pose_cache: tuple[bytes, np.ndarray] = (b"", np.zeros(4))

    def _build_observables(self) -> CarLikeRobotObservables:
        return CarLikeRobotObservables(self)

    # -- elements ----------------------------------------------------------------------------------

    @property
    def mjcf_model(self) -> mjcf.RootElement:
        return self._mjcf_root

    @property
    def reader(self):
        """The task's read-out of this robot's observables, or ``None``."""
        return self._reader

    @property
    def params(self) -> Vehicle:
        """The robot's :class:`~carform_mj.vehicle.Vehicle`."""
        return self._params

    @property
    def actuators(self) -> tuple:
        """Wheel velocity servos (order of ``world.WHEELS``), then the steering position servos."""
        return (*self._wheel_servos, *self._steer_servos)

    @property
    def root_body(self) -> mjcf.Element:
        return self._chassis

    @property
    def chassis_geom(self) -> mjcf.Element:
        """The chassis collision envelope (the geom of car-car contacts)."""
        return self._chassis_geom

    @property
    def steer_joints(self) -> tuple:
        return self._steer_joints

    @property
    def wheel_joints(self) -> tuple:
        return self._wheel_joints

    # -- state -------------------------------------------------------------------------------------

    def after_compile(self, physics: mjcf.Physics, random_state: np.random.RandomState) -> None:
        del random_state
        self.index(physics)

    def index(self, physics: mjcf.Physics) -> world.WorldIndex:
        """This robot's one-row :class:`~carform_mj.world.WorldIndex` in ``physics`` (cached per model)."""
        model = physics.model.ptr
        if self._index_cache is None or self._index_cache[0] is not model:
            ix = world_index.world_index(physics, [self])
            # The qpos entries the pose is a function of: the free joint and the steering joints.
            state = np.concatenate([ix.free_qpos[0] + np.arange(7), ix.steer_qpos[0]])
            self._index_cache = (model, ix, state)
            self._pose_cache = (b"", np.zeros(4))
        return self._index_cache[1]

    def measured_pose(self, physics: mjcf.Physics) -> np.ndarray:
        """(x, y, θ, β), shape (4,), as :func:`carform_mj.world.measured_pose`.

        Cached on the exact qpos entries it depends on, so the observables that share it
        (``pose``, ``steering_angle``, ``body_velocity``) compute it once per state.
        """
        ix = self.index(physics)
        key = physics.data.qpos[self._index_cache[2]].tobytes()
        if key != self._pose_cache[0]:
            pose = world.measured_pose(physics.model.ptr, physics.data.ptr, ix)[0]
            self._pose_cache = (key, pose)
        return self._pose_cache[1].copy()

    def measured_alpha(self, physics: mjcf.Physics) -> np.ndarray:
        """α, shape (2,), as :func:`carform_mj.world.measured_alpha`.

        ``refresh=False``: dm_control's ``Physics.step`` (with ``legacy_step=True``, which
        :func:`carform_mj.envs.load` keeps) and its ``reset_context`` leave the kinematics of the
        current state in ``data``, so the site is where the robot is now.
        """
        return world.measured_alpha(physics.model.ptr, physics.data.ptr, self.index(physics), refresh=False)[
            0
        ]

    def wheel_speeds(self, physics: mjcf.Physics) -> np.ndarray:
        """Wheel spin rates [rad/s], shape (W,)."""
        return physics.data.qvel[self.index(physics).wheel_dof[0]].copy()

    def body_velocity(self, physics: mjcf.Physics) -> np.ndarray:
        """(forward [m/s], leftward [m/s], yaw rate [rad/s]) of the rear-axle midpoint, chassis frame."""
        ix = self.index(physics)
        dof = ix.free_dof[0]
        qvel = physics.data.qvel
        # A free joint's qvel is the world-frame linear velocity of its origin (the rear-axle
        # midpoint on the floor), then the angular velocity in the body frame.
        theta = self.measured_pose(physics)[2]
        c, s = math.cos(theta), math.sin(theta)
        vx, vy = qvel[dof], qvel[dof + 1]
        return np.array([c * vx + s * vy, -s * vx + c * vy, qvel[dof + 5]])

    def speed(self, physics: mjcf.Physics) -> np.ndarray:
        """The measured input v [1/s], shape (1,): :func:`carform_mj.kernels.measure_speed`."""
        ix = self.index(physics)
        out = np.zeros(1)
        pose = self.measured_pose(physics)[None]
        kernels.measure_speed(physics.data.qvel, ix.free_dof, pose, ix.l3, out)
        return out

    def set_planar_pose(self, physics: mjcf.Physics, pose: Sequence[float]) -> None:
        """Place the robot at ``(x, y, θ, β)`` at rest, wheels on the floor, steering servo at β.

        As :func:`carform_mj.world.build_world` and its ``home`` keyframe do: the free joint at
        ``(x, y, 0)`` with yaw θ (the chassis body sits at z = r above it), the steering joints and
        their servo targets at the knuckle angles of β, every velocity zero.
        """
        ix = self.index(physics)
        data = physics.data
        self.write_planar_pose(
            ix.free_qpos[0],
            ix.free_dof[0],
            ix.steer_qpos[0],
            ix.steer_dof[0],
            ix.wheel_dof[0],
            ix.steer_actuator[0],
            ix.wheel_actuator[0],
            data.qpos,
            data.qvel,
            data.ctrl,
            pose,
        )

    def write_planar_pose(
        self,
        free_qpos: int,
        free_dof: int,
        steer_qpos: np.ndarray,
        steer_dof: np.ndarray,
        wheel_dof: np.ndarray,
        steer_actuator: np.ndarray,
        wheel_actuator: np.ndarray,
        qpos: np.ndarray,
        qvel: np.ndarray,
        ctrl: np.ndarray,
        pose: Sequence[float],
    ) -> None:
        """:meth:`set_planar_pose` on the arrays of one state, at this robot's addresses (the vector
        environment writes its batch's rows with it)."""
        x, y, theta, beta = (float(p) for p in pose)
        qa, da = int(free_qpos), int(free_dof)
        qpos[qa : qa + 7] = [x, y, 0.0, math.cos(theta / 2), 0.0, 0.0, math.sin(theta / 2)]
        qvel[da : da + 6] = 0.0
        knuckles = self.knuckle_angles(beta)
        qpos[steer_qpos] = knuckles
        qvel[steer_dof] = 0.0
        qvel[wheel_dof] = 0.0
        ctrl[steer_actuator] = knuckles
        ctrl[wheel_actuator] = 0.0

    def knuckle_angles(self, beta: float) -> np.ndarray:
        """Steering joint angles that realise the (virtual) steering angle β, shape (S,)."""
        if self._params.model == "tricycle":
            return np.array([beta])
        return carmodel.ackermann_angles(beta, self._params.l1, self._params.l3)


# Attributes that robot_spec edits, per element kind: MjSpec.to_xml writes numbers with 6
# significant digits (π/8 becomes 0.392699, a 28.5714... rad/s wheel limit 28.5714), so they are
# copied back from the spec at full precision. Orientations are left as written (only the visual
# tyres have one that is not the identity).
_PRECISE = {
    "body": ("pos",),
    "geom": ("pos", "size", "friction"),
    "site": ("pos", "size"),
    "joint": ("pos", "axis", "range"),
    "actuator": ("ctrlrange", "forcerange", "gainprm", "biasprm", "gear"),
}


def _restore_precision(root: mjcf.RootElement, spec: mujoco.MjSpec) -> None:
    """Overwrite the rounded numbers of ``spec.to_xml()``'s elements with the spec's own values."""
    for kind, attributes in _PRECISE.items():
        lookup = getattr(spec, kind)
        for element in root.find_all(kind):
            source = lookup(element.name)
            for attribute in attributes:
                written = getattr(element, attribute)
                if written is not None:
                    exact = np.asarray(getattr(source, attribute), dtype=np.float64).ravel()
                    setattr(element, attribute, exact[: np.size(written)])
            if kind == "body" and element.inertial is not None:
                element.inertial.pos = np.asarray(source.ipos, dtype=np.float64)
                element.inertial.mass = float(source.mass)
                element.inertial.diaginertia = np.asarray(source.inertia, dtype=np.float64)
