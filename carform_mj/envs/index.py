"""A :class:`carform_mj.world.WorldIndex` for robots attached to a dm_control arena.

``WorldIndex.from_model`` resolves the names ``car{i}/...`` of a world assembled by
:func:`carform_mj.world.build_world`, where each chassis carries its own free joint ``car{i}/root``.
In a composer arena the free joint belongs to the attachment frame instead (dm_control names it
after the frame, ``car{i}/``), and an extra frame body shifts every id. So the index is built on
a *template*: the same robots assembled by ``build_world`` (compiled once per parameter set),
whose ``WorldIndex`` supplies every geometry field, and whose ids and addresses are then mapped
by name into the dm_control model. Every helper of :mod:`carform_mj.world` (``measured_pose``,
``measured_alpha``, ``apply_inputs``, ``steering_angle``) then runs unchanged on the composer
physics; nothing of their maths is repeated here.
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Sequence

import mujoco
import numpy as np
from dm_control import mjcf

from carform_mj import world
from carform_mj.vehicle import Vehicle

_OBJ = mujoco.mjtObj
# How each WorldIndex field is carried over from the template: element ids of a type, qpos or dof
# addresses (mapped through their joint), or copied as is (geometry, limits, model name).
_ID_FIELDS = {
    "steer_actuator": _OBJ.mjOBJ_ACTUATOR,
    "wheel_actuator": _OBJ.mjOBJ_ACTUATOR,
    "wheel_geom": _OBJ.mjOBJ_GEOM,
    "chassis_body": _OBJ.mjOBJ_BODY,
    "chassis_geom": _OBJ.mjOBJ_GEOM,
    "alpha_site": _OBJ.mjOBJ_SITE,
}
_QPOS_FIELDS = ("free_qpos", "steer_qpos")
_DOF_FIELDS = ("free_dof", "steer_dof", "wheel_dof")
_FRAME_FIELDS = ("chassis_offset",)  # where the attachment frame puts the chassis: computed here
_COPIED_FIELDS = (
    "model",
    "driven",
    "wheel_xy",
    "wheel_steer",
    "alpha_offset",
    "l1",
    "l3",
    "e",
    "wheel_radius",
    "steer_limit",
    "max_wheel_speed",
    "max_steer_rate",
    "rolling_mass",
    "drive_lead",
    "drive_accel",
)
_TEMPLATE_ROOT = "root"  # the free joint of robot_spec, stripped from the dm_control entities


def _check_fields() -> None:
    known = {*_ID_FIELDS, *_QPOS_FIELDS, *_DOF_FIELDS, *_COPIED_FIELDS, *_FRAME_FIELDS}
    names = {f.name for f in dataclasses.fields(world.WorldIndex)}
    if names != known:
        raise TypeError(
            "carform_mj.envs: WorldIndex fields changed "
            f"(new: {sorted(names - known)}, gone: {sorted(known - names)}); classify them in envs/index.py"
        )


@functools.lru_cache(maxsize=16)
def _template(params: tuple[Vehicle, ...]) -> tuple[mujoco.MjModel, world.WorldIndex]:
    """``build_world`` of ``params`` (all at the origin: it is only compiled) and its index."""
    _check_fields()
    model = world.build_world(params, np.zeros((len(params), 4))).compile()
    return model, world.WorldIndex.from_model(model, params)


def _chassis_offset(model: mujoco.MjModel, free_joint: int, chassis: int) -> np.ndarray:
    """The chassis body's origin in the frame of the body that holds ``free_joint`` [m], (3,).

    Raises:
        ValueError: unless the chassis is that body or its child, unrotated (as ``add_free_entity``
            attaches a robot).
    """
    holder = int(model.jnt_bodyid[free_joint])
    if chassis == holder:
        return np.zeros(3)
    if int(model.body_parentid[chassis]) != holder or not np.array_equal(
        model.body_quat[chassis], [1, 0, 0, 0]
    ):
        name = mujoco.mj_id2name(model, _OBJ.mjOBJ_BODY, int(chassis))
        raise ValueError(f"robots: {name!r} must be the free joint's body or its unrotated child")
    return model.body_pos[chassis].copy()


def world_index(physics: mjcf.Physics, robots: Sequence) -> world.WorldIndex:
    """The :class:`~carform_mj.world.WorldIndex` of ``robots`` (``CarLikeRobot``) in ``physics``.

    Row ``i`` of every array is ``robots[i]``, whatever its name; each robot must be attached with
    a free joint on its attachment frame (``arena.add_free_entity``). Ids are resolved once, here.

    Raises:
        ValueError: if a robot is not attached with a free joint or lacks one of its elements.
    """
    params = tuple(r.params for r in robots)
    tpl_model, tpl = _template(params)
    model = physics.model.ptr
    prefixes, free_joints = [], []
    for i, robot in enumerate(robots):
        joint = mjcf.get_frame_freejoint(robot.mjcf_model)
        if joint is None:
            raise ValueError(f"robots[{i}]: attach it with a free joint (arena.add_free_entity)")
        free_joints.append(int(physics.bind(joint).element_id))
        prefixes.append(robot.mjcf_model.find("body", "chassis").full_identifier[: -len("chassis")])

    def map_id(obj: mujoco.mjtObj, tpl_id: int) -> int:
        name = mujoco.mj_id2name(tpl_model, obj, int(tpl_id))
        head, _, local = name.partition("/")
        i = int(head.removeprefix("car"))
        if obj == _OBJ.mjOBJ_JOINT and local == _TEMPLATE_ROOT:
            return free_joints[i]
        found = mujoco.mj_name2id(model, obj, prefixes[i] + local)
        if found < 0:
            raise ValueError(
                f"robots[{i}]: no {obj.name.removeprefix('mjOBJ_').lower()} {prefixes[i] + local!r}"
            )
        return found

    def map_ids(obj: mujoco.mjtObj, ids: np.ndarray) -> np.ndarray:
        return np.vectorize(lambda k: map_id(obj, k), otypes=[np.int64])(ids).reshape(ids.shape)

    def map_address(ids: np.ndarray, tpl_adr: np.ndarray, adr: np.ndarray) -> np.ndarray:
        # The joint that starts at each address of the template, mapped to its address here.
        joint_at = {int(a): j for j, a in enumerate(tpl_adr)}
        joints = np.vectorize(lambda a: joint_at[int(a)], otypes=[np.int64])(ids).reshape(ids.shape)
        return adr[map_ids(_OBJ.mjOBJ_JOINT, joints)]

    fields = {name: getattr(tpl, name) for name in _COPIED_FIELDS}
    for name, obj in _ID_FIELDS.items():
        fields[name] = map_ids(obj, getattr(tpl, name))
    for name in _QPOS_FIELDS:
        fields[name] = map_address(getattr(tpl, name), tpl_model.jnt_qposadr, model.jnt_qposadr)
    for name in _DOF_FIELDS:
        fields[name] = map_address(getattr(tpl, name), tpl_model.jnt_dofadr, model.jnt_dofadr)
    fields["chassis_offset"] = np.array([_chassis_offset(model, free_joints[i], c)
                                         for i, c in enumerate(fields["chassis_body"])])  # fmt: skip
    fields = {k: np.array(v) if isinstance(v, np.ndarray) else v for k, v in fields.items()}
    driven = model.actuator_gainprm[fields["wheel_actuator"], 0] != 0
    if not np.array_equal(driven, tpl.driven):
        raise ValueError("robots: the wheel servos' gains differ from robot_spec's; rebuild the robots")
    return world.WorldIndex(**fields)
