"""Tests of the MuJoCo models (models/*.xml) and of carform_mj.world.

Every simulation here also checks that MuJoCo raised no warning (``data.warning``), as the
Menagerie model tests do.
"""

from __future__ import annotations

import math

import mujoco
import numpy as np
import pytest
from numpy.testing import assert_allclose
from scipy.stats import qmc

from carform_mj import carmodel, kernels, robots, scenario, trajectory, world
from carform_mj.resources import MODELS_DIR
from carform_mj.vehicle import MECHANICAL_STEER_LIMIT, Vehicle

MODELS = ("tricycle", "ackermann")
# One robot in the arena, for the viewer (models/README.md, "Scenes").
SCENE_XML = {kind: MODELS_DIR / f"scene_{kind}.xml" for kind in MODELS}
# The paper's initial poses (section 4), with non-zero steering angles.
PAPER_POSES = np.array(
    [[-30.0, 0.0, math.pi / 10, 0.2], [0.0, 30.0, -math.pi / 10, -0.3], [30.0, 0.0, 3 * math.pi / 10, 0.0]]
)


def compile_world(params, poses):
    """Compile ``build_world(params, poses)``; return model, data (at ``home``) and the index."""
    model = world.build_world(params, poses).compile()
    data = mujoco.MjData(model)
    world.reset_home(model, data)
    return model, data, world.WorldIndex.from_model(model, params)


def assert_no_warnings(data):
    raised = {mujoco.mjtWarning(i).name: data.warning[i].number for i in range(len(data.warning))}
    assert not any(raised.values()), f"MuJoCo warnings: { {k: v for k, v in raised.items() if v} }"


def halton_controls(model, steps):
    """Quasi-random controls (steps, nu) as in Menagerie's model_test: an unscrambled Halton
    sequence spread over each actuator's ctrlrange, or over ±1 (rad, for the steering servos)
    where it has none."""
    low = np.where(model.actuator_ctrllimited, model.actuator_ctrlrange[:, 0], -1.0)
    high = np.where(model.actuator_ctrllimited, model.actuator_ctrlrange[:, 1], 1.0)
    return low + (high - low) * qmc.Halton(d=model.nu, scramble=False).random(steps)


def names(model, obj, count):
    return [mujoco.mj_id2name(model, obj, i) for i in range(count)]


def wrap(angle):
    return (np.asarray(angle) + math.pi) % (2 * math.pi) - math.pi


def formula_alpha(pose, l3, e):
    """Eq. (6)."""
    x, y, theta, beta = np.asarray(pose).T
    return np.stack(
        [
            x + l3 * np.cos(theta) + e * np.cos(theta + beta),
            y + l3 * np.sin(theta) + e * np.sin(theta + beta),
        ],
        axis=-1,
    )


def unexpected_contacts(model, data, index):
    """Contacts other than wheel-floor, chassis-floor and chassis-chassis of different cars."""
    floor = model.geom("floor").id
    owner = {}
    for i in range(index.num_robots):
        owner[int(index.chassis_geom[i])] = ("chassis", i)
        owner.update({int(g): ("wheel", i) for g in index.wheel_geom[i]})

    def kind(geom):
        return ("floor", -1) if geom == floor else owner.get(int(geom), ("other", -1))

    bad = []
    for g1, g2 in data.contact.geom[: data.ncon]:
        (k1, i1), (k2, i2) = sorted([kind(g1), kind(g2)])
        ok = (k1, k2) in {("floor", "wheel"), ("chassis", "floor")} or (k1 == k2 == "chassis" and i1 != i2)
        if not ok:
            bad.append((model.geom(g1).name, model.geom(g2).name))
    return bad


def chassis_contacts(data, index):
    chassis = set(index.chassis_geom.tolist())
    return sum(1 for g1, g2 in data.contact.geom[: data.ncon] if g1 in chassis and g2 in chassis)


def fit_circle(xy):
    """Least-squares circle x² + y² + D x + E y + F = 0 through the points (M, 2): (centre, radius)."""
    a = np.column_stack([xy, np.ones(len(xy))])
    d, e, f = np.linalg.lstsq(a, -(xy**2).sum(axis=1), rcond=None)[0]
    centre = np.array([-d / 2, -e / 2])
    return centre, math.sqrt(centre @ centre - f)


# --- files -------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "path", [world.SCENE_XML, *robots.ROBOT_XML.values(), *SCENE_XML.values()], ids=lambda p: p.name
)
def test_model_files_compile(path):
    model = mujoco.MjModel.from_xml_path(str(path))
    assert model.nbody >= 1


def test_model_files_have_the_same_compiler_settings():
    # A scene includes a robot file and the arena, each with its own <compiler>; MuJoCo applies the
    # last value of each attribute to the whole model (and dm_control refuses differing ones), so
    # the files must agree, or one of them would be read with the other's angle unit.
    def settings(path):
        c = mujoco.MjSpec.from_file(str(path)).compiler
        return (
            c.degree, c.autolimits, list(c.eulerseq), c.inertiafromgeom, c.balanceinertia, c.boundmass,
            c.boundinertia, c.settotalmass, c.fusestatic, c.alignfree, c.discardvisual, c.fitaabb,
        )  # fmt: skip

    arena = settings(world.SCENE_XML)
    assert arena[:2] == (False, True)  # radians, autolimits: what the numbers in the files assume
    for path in robots.ROBOT_XML.values():
        assert settings(path) == arena, path.name


@pytest.mark.parametrize("kind", MODELS)
def test_scene_home_keyframe_rests_on_the_wheels(kind):
    model = mujoco.MjModel.from_xml_path(str(SCENE_XML[kind]))
    data = mujoco.MjData(model)
    key = model.key(world.HOME_KEY)
    r = model.geom_size[model.geom(f"{world.WHEELS[kind][0]}_contact").id, 0]
    free = model.joint("root").qposadr[0]
    assert_allclose(key.qpos[free : free + 7], [0.0, 0.0, r, 1.0, 0.0, 0.0, 0.0])
    assert not np.any(np.delete(key.qpos, np.s_[free : free + 7]))  # steering 0, wheels at 0
    assert not np.any(key.ctrl)
    assert_allclose(key.qpos, model.qpos0)  # so the viewer, which starts at qpos0, opens at home
    # The viewer's free camera looks at the car: the statistic centre is over the chassis.
    envelope = model.geom("chassis_collision")
    assert np.all(np.abs(model.stat.center[:2] - envelope.pos[:2]) < envelope.size[:2])
    assert model.stat.extent < 2 * np.linalg.norm(envelope.size)

    mujoco.mj_resetDataKeyframe(model, data, key.id)
    chassis = model.body("chassis").id
    while data.time < 1.0:
        mujoco.mj_step(model, data)
    # At rest: the tyres sink 0.08 mm (solref 10 ms), and the car does not creep.
    assert data.xpos[chassis, 2] == pytest.approx(r, abs=2e-4)
    assert_allclose(data.xpos[chassis, :2], 0.0, atol=1e-4)
    assert_no_warnings(data)


@pytest.mark.parametrize("kind", MODELS)
def test_scene_steps_under_quasi_random_controls(kind):
    model = mujoco.MjModel.from_xml_path(str(SCENE_XML[kind]))
    data = mujoco.MjData(model)
    mujoco.mj_resetDataKeyframe(model, data, model.key(world.HOME_KEY).id)
    chassis = model.body("chassis").id
    rest = model.key(world.HOME_KEY).qpos[model.joint("root").qposadr[0] + 2]
    height, upright = [], []
    for ctrl in halton_controls(model, 500):
        data.ctrl[:] = ctrl
        mujoco.mj_step(model, data)
        height.append(data.xpos[chassis, 2])
        upright.append(data.xmat[chassis, 8])  # z component of the chassis z axis
    assert_no_warnings(data)
    assert np.all(np.isfinite(data.qpos)) and np.all(np.isfinite(data.qvel))
    # On its wheels: measured within 0.1 mm of the rest height and 0.002 degrees of level.
    assert_allclose(height, rest, atol=1e-3)
    assert min(upright) > math.cos(math.radians(1.0))


@pytest.mark.parametrize("kind", MODELS)
def test_scene_robot_is_robot_spec_of_defaults(kind):
    scene = mujoco.MjModel.from_xml_path(str(SCENE_XML[kind]))
    robot = world.robot_spec(Vehicle(model=kind)).compile()
    for obj, count in [
        (mujoco.mjtObj.mjOBJ_BODY, "nbody"),
        (mujoco.mjtObj.mjOBJ_JOINT, "njnt"),
        (mujoco.mjtObj.mjOBJ_ACTUATOR, "nu"),
        (mujoco.mjtObj.mjOBJ_SITE, "nsite"),
    ]:
        assert names(scene, obj, getattr(scene, count)) == names(robot, obj, getattr(robot, count)), obj.name
    geoms = names(scene, mujoco.mjtObj.mjOBJ_GEOM, scene.ngeom)
    assert [g for g in geoms if g != "floor"] == names(robot, mujoco.mjtObj.mjOBJ_GEOM, robot.ngeom)
    for name in ("body_mass", "body_inertia", "actuator_gainprm", "actuator_biasprm", "actuator_ctrlrange"):
        assert_allclose(getattr(scene, name), getattr(robot, name), rtol=1e-12, err_msg=name)
    assert mujoco.mj_getTotalmass(scene) == pytest.approx({"tricycle": 442.0, "ackermann": 476.0}[kind])
    # And the scene is build_world's world of that car at the origin: same physics, same home.
    built = world.build_world([Vehicle(model=kind)], [[0.0, 0.0, 0.0, 0.0]]).compile()
    for option in ("timestep", "integrator", "cone", "impratio"):
        assert getattr(scene.opt, option) == getattr(built.opt, option), option
    assert_allclose(scene.key(world.HOME_KEY).qpos, built.key(world.HOME_KEY).qpos, atol=1e-12)
    assert_allclose(scene.key(world.HOME_KEY).ctrl, built.key(world.HOME_KEY).ctrl, atol=1e-12)


@pytest.mark.parametrize("kind", MODELS)
def test_robot_spec_of_defaults_is_the_file(kind):
    edited = world.robot_spec(Vehicle(model=kind))
    plain = mujoco.MjSpec.from_file(str(robots.ROBOT_XML[kind]))
    assert edited.to_xml() == plain.to_xml()
    a, b = edited.compile(), plain.compile()
    for name in ("body_pos", "body_ipos", "body_inertia", "body_mass", "geom_size", "geom_pos", "site_pos"):
        assert_allclose(getattr(a, name), getattr(b, name), rtol=1e-12, atol=1e-12, err_msg=name)


@pytest.mark.parametrize("kind", MODELS)
def test_robot_elements_are_named(kind):
    model = world.robot_spec(Vehicle(model=kind)).compile()
    for obj, count in [
        (mujoco.mjtObj.mjOBJ_BODY, model.nbody),
        (mujoco.mjtObj.mjOBJ_JOINT, model.njnt),
        (mujoco.mjtObj.mjOBJ_GEOM, model.ngeom),
        (mujoco.mjtObj.mjOBJ_SITE, model.nsite),
        (mujoco.mjtObj.mjOBJ_ACTUATOR, model.nu),
    ]:
        first = 1 if obj == mujoco.mjtObj.mjOBJ_BODY else 0  # the world body has no name to give
        assert all(mujoco.mj_id2name(model, obj, i) for i in range(first, count)), obj.name


@pytest.mark.filterwarnings("ignore::UserWarning")  # dm_control's import looks for a display
@pytest.mark.parametrize("kind", MODELS)
def test_exported_world_loads_in_mujoco_and_dm_control(kind, tmp_path):
    from dm_control import mjcf

    params = [Vehicle(model=kind)] * 3
    model = world.build_world(params, PAPER_POSES).compile()
    path = world.export_xml(world.build_world(params, PAPER_POSES), tmp_path / "world.xml")
    reloaded = mujoco.MjModel.from_xml_path(str(path))
    physics = mjcf.Physics.from_mjcf_model(mjcf.from_path(str(path), escape_separators=True))
    for loaded in (reloaded, physics.model):
        assert (loaded.nq, loaded.nv, loaded.nu, loaded.nbody, loaded.ngeom) == (
            model.nq,
            model.nv,
            model.nu,
            model.nbody,
            model.ngeom,
        )
    assert_allclose(reloaded.key(world.HOME_KEY).qpos, model.key(world.HOME_KEY).qpos, atol=1e-5)


@pytest.mark.filterwarnings("ignore::UserWarning")  # dm_control's import looks for a display
@pytest.mark.parametrize("kind", MODELS)
def test_robot_file_attaches_in_dm_control_without_its_free_joint(kind):
    from dm_control import mjcf

    arena = mjcf.from_path(str(world.SCENE_XML))
    robot = mjcf.from_path(str(robots.ROBOT_XML[kind]))
    robot.find("joint", "root").remove()
    arena.attach(robot).add("freejoint")
    physics = mjcf.Physics.from_mjcf_model(arena)
    reference = world.robot_spec(Vehicle(model=kind)).compile()
    assert (physics.model.nq, physics.model.nu) == (reference.nq, reference.nu)


# --- simulation sanity (Menagerie-style) --------------------------------------------------------


@pytest.mark.parametrize(
    ("kind", "num_robots"), [("tricycle", 1), ("ackermann", 1), ("tricycle", 3), ("ackermann", 3)]
)
def test_quasi_random_controls_for_one_second(kind, num_robots):
    # One robot with the paper's saturation b* = π/8 and one rear-driven, to cover both variants.
    params = [
        Vehicle(model=kind),
        Vehicle(model=kind, steer_limit=math.pi / 8),
        Vehicle(model=kind, drive="front" if kind == "ackermann" else "rear"),
    ][:num_robots]
    model, data, index = compile_world(params, PAPER_POSES[:num_robots])
    for ctrl in halton_controls(model, round(1.0 / model.opt.timestep)):
        data.ctrl[:] = ctrl
        mujoco.mj_step(model, data)
        assert not unexpected_contacts(model, data, index)
    assert_no_warnings(data)
    assert np.all(np.isfinite(data.qpos))


@pytest.mark.parametrize("kind", MODELS)
def test_cars_meet_chassis_to_chassis_only(kind):
    # Head-on at 2 m/s each: the envelopes must touch, a wheel never touches a chassis.
    params = [Vehicle(model=kind)] * 2
    model, data, index = compile_world(params, [[0.0, 0.0, 0.0, 0.0], [12.0, 0.5, math.pi, 0.0]])
    v = np.full(2, 2.0 / 3.0)  # front wheel speed l3·v = 2 m/s
    met = 0
    for step in range(round(5.0 / model.opt.timestep)):
        if step % 10 == 0:
            world.apply_inputs(model, data, index, v, np.zeros(2))
        mujoco.mj_step(model, data)
        assert not unexpected_contacts(model, data, index)
        met += chassis_contacts(data, index)
    assert met > 0, "the cars never touched"
    assert_no_warnings(data)


# --- rolling and steering accuracy ----------------------------------------------------------------


@pytest.mark.parametrize(
    ("kind", "drive"),
    [("tricycle", "front"), ("tricycle", "rear"), ("ackermann", "front"), ("ackermann", "rear")],
)
def test_straight_rolling_speed_is_omega_r(kind, drive):
    params = [Vehicle(model=kind, drive=drive)]
    model, data, index = compile_world(params, [[0.0, 0.0, 0.3, 0.0]])
    omega = 10.0  # driven wheel rate [rad/s]; at β = 0 every wheel turns at l3·v/r
    v = omega * params[0].wheel_radius / params[0].l3
    world.apply_inputs(model, data, index, [v], [0.0])
    assert_allclose(data.ctrl[index.wheel_actuator], omega)
    settle, measure = 3.0, 2.0
    while data.time < settle:
        mujoco.mj_step(model, data)
    start = world.measured_pose(model, data, index)[0]
    while data.time < settle + measure:
        mujoco.mj_step(model, data)
    end = world.measured_pose(model, data, index)[0]
    speed = np.hypot(*(end[:2] - start[:2])) / measure
    expected = omega * params[0].wheel_radius
    assert speed == pytest.approx(expected, rel=0.02)
    assert wrap(end[2] - 0.3) == pytest.approx(0.0, abs=1e-3)  # no drift of the heading
    assert_no_warnings(data)


@pytest.mark.parametrize("kind", MODELS)
def test_held_steering_gives_the_kinematic_circle(kind):
    beta = 0.3
    params = [Vehicle(model=kind)]
    model, data, index = compile_world(params, [[0.0, 0.0, 0.0, beta]])
    v = 2.0 / params[0].l3  # front wheel centre at 2 m/s
    path = []
    while data.time < 25.0:
        world.apply_inputs(model, data, index, [v], [beta])
        for _ in range(10):  # 50 Hz control
            mujoco.mj_step(model, data)
        if data.time > 5.0:  # after the start-up transient
            path.append(world.measured_pose(model, data, index)[0, :2])
    _, radius = fit_circle(np.array(path))
    assert radius == pytest.approx(params[0].l3 / math.tan(beta), rel=0.03)
    assert_no_warnings(data)


# --- robot_spec edits, placement and read-out -----------------------------------------------------


def chassis_frame(data, index, i, points):
    """World points (M, 3) in the chassis frame of robot i."""
    rot = data.xmat[index.chassis_body[i]].reshape(3, 3)
    return (np.asarray(points) - data.xpos[index.chassis_body[i]]) @ rot


@pytest.mark.parametrize("kind", MODELS)
def test_robot_spec_moves_bodies_and_sites(kind):
    p = Vehicle(model=kind, l1=1.2, l3=2.5, e=0.8, wheel_radius=0.3)
    poses = np.array([[1.0, -2.0, 0.7, 0.25]])
    model, data, index = compile_world([p], poses)
    chassis = index.chassis_body[0]
    assert data.xpos[chassis, 2] == pytest.approx(p.wheel_radius)  # the wheels touch the floor
    wheel_bodies = model.geom_bodyid[index.wheel_geom[0]]
    centres = chassis_frame(data, index, 0, data.xpos[wheel_bodies])
    expected = np.column_stack([index.wheel_xy[0], np.zeros(len(wheel_bodies))])
    assert_allclose(centres, expected, atol=1e-12)
    assert_allclose(index.wheel_xy[0, -2:], [[0.0, p.l1], [0.0, -p.l1]])
    assert_allclose(model.geom_size[index.wheel_geom[0], 0], p.wheel_radius)
    assert_allclose(world.measured_alpha(model, data, index), formula_alpha(poses, p.l3, p.e), atol=1e-12)
    if kind == "tricycle":
        site = chassis_frame(data, index, 0, data.site_xpos[index.alpha_site])
        beta = poses[0, 3]
        assert_allclose(site[0], [p.l3 + p.e * math.cos(beta), p.e * math.sin(beta), 0.0], atol=1e-12)
    # The servos' limits follow the parameters too.
    speed_range = np.tile([-p.max_wheel_speed, p.max_wheel_speed], (len(world.WHEELS[kind]), 1))
    assert_allclose(model.actuator_ctrlrange[index.wheel_actuator[0]], speed_range)


@pytest.mark.parametrize("kind", MODELS)
def test_measured_pose_returns_the_placed_pose(kind):
    poses = np.array([[-30.0, 0.0, math.pi / 10, 0.2], [0.0, 30.0, 3.5, -0.3], [30.0, -5.0, -2.9, 0.0]])
    params = [
        Vehicle(model=kind),
        Vehicle(model=kind, steer_limit=0.4),
        Vehicle(model=kind),
    ]
    model, data, index = compile_world(params, poses)
    pose = world.measured_pose(model, data, index)
    assert_allclose(pose[:, [0, 1, 3]], poses[:, [0, 1, 3]], atol=1e-6)
    assert_allclose(wrap(pose[:, 2] - poses[:, 2]), 0.0, atol=1e-6)
    assert_allclose(world.measured_alpha(model, data, index), formula_alpha(poses, 3.0, 0.5), atol=1e-6)
    # The steering servos start at β, so that the first step does not steer back to 0.
    knuckles = poses[:, 3:] if kind == "tricycle" else carmodel.ackermann_angles(poses[:, 3], 1.5, 3.0)
    assert_allclose(data.ctrl[index.steer_actuator], knuckles, atol=1e-12)


def test_measured_alpha_is_current_after_a_step():
    model, data, index = compile_world([Vehicle()], [[0.0, 0.0, 0.0, 0.2]])
    world.apply_inputs(model, data, index, [3.0], [0.2])
    for _ in range(200):
        mujoco.mj_step(model, data)
    pose = world.measured_pose(model, data, index)
    # The site is where the knuckle is now, not where it was at the start of the last step.
    assert_allclose(world.measured_alpha(model, data, index), formula_alpha(pose, 3.0, 0.5), atol=1e-9)


def test_drive_selects_the_motors():
    for kind, drive, driven in [
        ("tricycle", "front", [True, False, False]),
        ("tricycle", "rear", [False, True, True]),
        ("ackermann", "rear", [False, False, True, True]),
        ("ackermann", "front", [True, True, False, False]),
    ]:
        model = world.robot_spec(Vehicle(model=kind, drive=drive)).compile()
        kv = model.actuator_gainprm[: len(driven), 0]
        assert_allclose(kv, np.where(driven, 500.0, 0.0))
        assert_allclose(model.actuator_biasprm[: len(driven), 2], -kv)
    assert Vehicle().drive_axle == "front"
    assert Vehicle(model="ackermann").drive_axle == "rear"


@pytest.mark.parametrize("kind", MODELS)
def test_steer_limit_sets_joint_and_servo_ranges(kind):
    b = math.pi / 8
    p = Vehicle(model=kind, steer_limit=b)
    model = world.robot_spec(p).compile()
    names = world.STEER_JOINTS[kind]
    ranges = np.array([model.joint(n).range for n in names])
    assert np.all([model.joint(n).limited for n in names])
    assert_allclose(np.array([model.actuator(n).ctrlrange for n in names]), ranges)
    if kind == "tricycle":
        assert_allclose(ranges, [[-b, b]])
    else:
        inner, outer = np.moveaxis(carmodel.ackermann_angles(b, p.l1, p.l3), -1, 0)
        assert_allclose(ranges, [[-outer, inner], [-inner, outer]])
    # Without steer_limit the robot keeps its mechanical stop, the file's range.
    default = world.robot_spec(Vehicle(model=kind)).compile()
    stop = MECHANICAL_STEER_LIMIT[kind]
    assert np.all([default.joint(n).limited for n in names])
    mechanical = np.array([default.joint(n).range for n in names])
    if kind == "tricycle":
        assert_allclose(mechanical, [[-stop, stop]])
    else:
        inner, outer = np.moveaxis(carmodel.ackermann_angles(stop, p.l1, p.l3), -1, 0)
        assert_allclose(mechanical, [[-outer, inner], [-inner, outer]])
    assert_allclose(np.array([default.actuator(n).ctrlrange for n in names]), mechanical)
    file_model = mujoco.MjModel.from_xml_path(str(robots.ROBOT_XML[kind]))
    assert_allclose(np.array([file_model.joint(n).range for n in names]), mechanical, atol=1e-15)
    with pytest.raises(ValueError, match=r"poses\[0\]\[3\]"):
        world.build_world([p], [[0.0, 0.0, 0.0, 0.5]])


# --- apply_inputs ---------------------------------------------------------------------------------


def test_apply_inputs_gives_the_paper_wheel_rates():
    beta = np.array([0.3, -0.2])
    params = [Vehicle(), Vehicle(drive="rear", l1=1.2, l3=2.5, wheel_radius=0.3)]
    model, data, index = compile_world(params, [[0.0, 0.0, 0.0, beta[0]], [20.0, 0.0, 0.0, beta[1]]])
    v = np.array([0.5, -0.4])
    applied = world.apply_inputs(model, data, index, v, beta)
    assert_allclose(applied, np.column_stack([v, beta]))
    l1, l3, r = index.l1, index.l3, index.wheel_radius
    c, s = np.cos(beta), np.sin(beta)
    expected = np.column_stack([l3 * v / r, (l3 * c - l1 * s) * v / r, (l3 * c + l1 * s) * v / r])
    assert_allclose(data.ctrl[index.wheel_actuator], expected, rtol=1e-12)
    assert_allclose(data.ctrl[index.steer_actuator[:, 0]], beta)


def test_apply_inputs_limits_speed_steering_and_rate():
    p = Vehicle(drive="rear", steer_limit=0.3, max_speed=10.0 * 0.35, max_steer_rate=0.5)  # 10 rad/s
    model, data, index = compile_world([p], [[0.0, 0.0, 0.0, 0.3]])
    rates = world.wheel_rates(index, [0.3], [[0.3]])
    applied = world.apply_inputs(model, data, index, [100.0], [1.0], dt=0.1)
    # The faster (outer, right) rear wheel is at the limit; the ratios of the wheels are kept.
    assert np.max(np.abs(data.ctrl[index.wheel_actuator[0, 1:]])) == pytest.approx(10.0)
    assert_allclose(data.ctrl[index.wheel_actuator[0]], rates[0] * applied[0, 0])
    assert applied[0, 1] == pytest.approx(0.3)  # clipped to b*
    applied = world.apply_inputs(model, data, index, [0.0], [-0.3], dt=0.1)
    assert applied[0, 1] == pytest.approx(0.3 - 0.5 * 0.1)  # slewed by max_steer_rate·dt
    with pytest.raises(ValueError, match="dt"):
        world.apply_inputs(model, data, index, [0.0], [0.0])
    with pytest.raises(ValueError, match="expected shapes"):
        world.apply_inputs(model, data, index, [0.0, 1.0], [0.0], dt=0.1)


def test_apply_inputs_ackermann_matches_the_numpy_relations():
    """The compiled mapping against carmodel.ackermann_angles / ackermann_beta and wheel_rates."""
    rng = np.random.default_rng(5)
    params = [Vehicle(model="ackermann", max_steer_rate=0.8, max_speed=15.0 * 0.35) for _ in range(3)]
    poses = [[30.0 * i, 0.0, 0.0, b] for i, b in enumerate(rng.uniform(-0.4, 0.4, 3))]
    model, data, index = compile_world(params, poses)
    data.qpos[index.steer_qpos] += rng.uniform(-0.02, 0.02, index.steer_qpos.shape)  # off Ackermann a bit
    previous = carmodel.ackermann_beta(
        *np.moveaxis(data.ctrl[index.steer_actuator], -1, 0), index.l1, index.l3
    )
    beta_cmd, v = rng.uniform(-0.6, 0.6, 3), rng.uniform(-8.0, 8.0, 3)
    applied = world.apply_inputs(model, data, index, v, beta_cmd, dt=0.05)
    target = previous + np.clip(beta_cmd - previous, -0.04, 0.04)
    assert_allclose(applied[:, 1], target, atol=1e-12)
    assert_allclose(
        data.ctrl[index.steer_actuator], carmodel.ackermann_angles(target, index.l1, index.l3), atol=1e-12
    )
    knuckles = data.qpos[index.steer_qpos]
    rates = world.wheel_rates(index, world.steering_angle(index, knuckles), knuckles)
    peak = np.abs(rates * index.driven).max(axis=1) * np.abs(v)
    limit = params[0].max_wheel_speed  # 15 rad/s
    v_expected = np.where(peak > limit, v * limit / peak, v)
    assert_allclose(applied[:, 0], v_expected, rtol=1e-12)
    assert_allclose(data.ctrl[index.wheel_actuator], rates * v_expected[:, None], rtol=1e-12, atol=1e-12)


# --- drive feedforward ----------------------------------------------------------------------------


def axle_inertia(model, body, axis):
    """A body's inertia [kg·m²] about ``axis`` (its frame) from its principal inertia and iquat."""
    rot = np.empty(9)
    mujoco.mju_quat2Mat(rot, model.body_iquat[body])
    along = rot.reshape(3, 3).T @ axis
    return float(model.body_inertia[body] @ along**2)


@pytest.mark.parametrize(
    ("kind", "drive"), [("tricycle", "front"), ("tricycle", "rear"), ("ackermann", "rear")]
)
def test_rolling_mass_drive_lead_and_traction_limit(kind, drive):
    """M = Σ body masses + Σ_w (I_axle + armature)/r², from the bodies themselves (the index reads
    it off MuJoCo's inertia matrix); lead = M·r/Σkv and the traction limit Σ τ_max/(M·r)."""
    p = Vehicle(model=kind, drive=drive)
    model, _, index = compile_world([p, p], [[0.0, 0.0, 0.4, 0.0], [20.0, 5.0, -2.0, 0.0]])
    r = p.wheel_radius
    wheels = model.jnt_bodyid[model.dof_jntid[index.wheel_dof[0]]]
    spin = sum(axle_inertia(model, b, np.array([0.0, 1.0, 0.0])) for b in wheels)
    mass = (
        model.body_subtreemass[index.chassis_body[0]]
        + (spin + model.dof_armature[index.wheel_dof[0]].sum()) / r**2
    )
    assert_allclose(index.rolling_mass, mass, rtol=1e-9)
    if kind == "tricycle":
        assert mass == pytest.approx(
            442.0 + 3 * 1.57 / r**2, rel=2e-3
        )  # models/README.md: 1.57 kg m² a wheel
    driven = int(index.driven[0].sum())
    assert driven == (1 if drive == "front" and kind == "tricycle" else 2)
    assert_allclose(index.drive_lead, mass * r / (500.0 * driven), rtol=1e-12)
    assert_allclose(index.drive_accel, 400.0 * driven / (mass * r), rtol=1e-12)


def test_apply_inputs_drive_feedforward_is_the_closed_form():
    """With ``accel`` each driven wheel's target leads by lead·clip(its share of the speed change,
    ±traction limit); undriven wheels and the steering are as without it."""
    beta = np.array([0.3, -0.2])
    params = [Vehicle(), Vehicle(drive="rear")]
    model, data, index = compile_world(params, [[0.0, 0.0, 0.0, beta[0]], [20.0, 0.0, 0.0, beta[1]]])
    v, accel = np.array([0.5, -0.4]), np.array([1.2, -5.0])
    world.apply_inputs(model, data, index, v, beta)
    plain = data.ctrl.copy()
    world.apply_inputs(model, data, index, v, beta, accel=accel)
    rates = plain[index.wheel_actuator] / v[:, None]  # rolling rate per unit v [rad/s]
    share = rates * index.wheel_radius[:, None] / index.l3[:, None] * accel[:, None]  # each wheel's [m/s²]
    bound = index.drive_accel[:, None]
    lead = np.where(index.driven, index.drive_lead[:, None] * np.clip(share, -bound, bound), 0.0)
    assert_allclose(data.ctrl[index.wheel_actuator], plain[index.wheel_actuator] + lead, rtol=1e-12)
    clipped = np.abs(share) > bound
    assert (clipped & index.driven).any() and (~clipped & index.driven).any()  # both branches
    assert_allclose(data.ctrl[index.steer_actuator], plain[index.steer_actuator])
    with pytest.raises(ValueError, match="accel"):
        world.apply_inputs(model, data, index, v, beta, accel=[0.0])


def test_drive_feedforward_removes_the_speed_lag_of_a_ramp():
    """A 1.5 m/s² ramp of the front-wheel speed: the velocity servo alone lags it by M·r·a/kv of
    wheel rate (0.5 rad/s, 0.18 m/s); leading by the ramp's acceleration the car keeps up."""
    p = Vehicle()
    lags = []
    for lead in (False, True):
        model, data, index = compile_world([p], [[0.0, 0.0, 0.0, 0.0]])
        dt, accel = 0.02, 1.5
        every = round(dt / model.opt.timestep)
        for k in range(round(3.0 / dt)):
            v = np.array([accel * (k + 1) * dt / p.l3])
            world.apply_inputs(model, data, index, v, [0.0], accel=[accel] if lead else None)
            for _ in range(every):
                mujoco.mj_step(model, data)
        speed = data.qvel[index.free_dof[0]]  # rolling straight along x
        lags.append(p.l3 * v[0] - speed)
        assert_no_warnings(data)
    assert lags[0] == pytest.approx(0.336 * accel * p.wheel_radius, rel=0.15)
    assert abs(lags[1]) < 0.1 * lags[0]


def test_reference_accel_kernel_matches_speed_change():
    """kernels.reference_accel (the physics loop's) against trajectory.speed_change (numpy)."""
    sc = scenario.load("paper_marching_saturated")
    dt = 0.02
    _, md = sc.trajectory.sample(np.arange(400) * dt)
    expected = trajectory.speed_change(md, dt)
    got = [kernels.reference_accel(md[k], md[k - 1] if k else np.full(2, np.nan), dt) for k in range(400)]
    assert_allclose(got, expected, rtol=1e-12, atol=1e-15)
    assert expected[0] == 0.0 and np.abs(expected).max() > 0.01


# --- Ackermann geometry ---------------------------------------------------------------------------


def test_ackermann_wheel_axes_meet_on_the_rear_axle_line():
    l1, l3 = 1.5, 3.0
    for beta in np.linspace(-1.2, 1.2, 25):
        if abs(beta) < 1e-9:
            continue
        left, right = np.moveaxis(carmodel.ackermann_angles(beta, l1, l3), -1, 0)
        # Each wheel axle: through the wheel centre, perpendicular to the wheel's heading.
        points = np.array([[l3, l1], [l3, -l1]])
        dirs = np.array([[-math.sin(left), math.cos(left)], [-math.sin(right), math.cos(right)]])
        t = np.linalg.solve(np.column_stack([dirs[0], -dirs[1]]), points[1] - points[0])
        meet = points[0] + t[0] * dirs[0]
        assert meet[0] == pytest.approx(0.0, abs=1e-9)  # on the rear-axle line x = 0
        assert meet[1] == pytest.approx(l3 / math.tan(beta), rel=1e-9)  # the virtual wheel's centre
        assert 1 / math.tan(left) == pytest.approx(1 / math.tan(beta) - l1 / l3, rel=1e-9)
        assert 1 / math.tan(right) == pytest.approx(1 / math.tan(beta) + l1 / l3, rel=1e-9)


def test_ackermann_inverse_round_trip():
    beta = np.linspace(-1.4, 1.4, 57)
    for l1, l3 in [(1.5, 3.0), (0.8, 2.6)]:
        left, right = np.moveaxis(carmodel.ackermann_angles(beta, l1, l3), -1, 0)
        assert_allclose(carmodel.ackermann_beta(left, right, l1, l3), beta, atol=1e-12)
    assert_allclose(carmodel.ackermann_angles(0.0, 1.5, 3.0), [0.0, 0.0])


# --- Vehicle --------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        ({"model": "bicycle"}, "model"),
        ({"l1": 0.1}, "l1"),
        ({"l3": 0.0}, "l3"),
        ({"e": 0.0}, "e"),
        ({"wheel_radius": -0.3}, "wheel_radius"),
        ({"wheel_radius": math.nan}, "wheel_radius"),
        ({"steer_limit": 2.0}, "steer_limit"),
        ({"max_speed": 0.0}, "max_speed"),
        ({"max_wheel_torque": -1.0}, "max_wheel_torque"),
        ({"max_steer_rate": 0.0}, "max_steer_rate"),
        ({"drive": "all"}, "drive"),
        ({"l3": "3"}, "l3"),
    ],
)
def test_vehicle_errors_name_the_field(kwargs, field):
    with pytest.raises(ValueError, match=rf"^Vehicle\.{field}: "):
        world.robot_spec(Vehicle(**kwargs))  # l1 is the world's own bound (the chassis visuals)


def test_build_world_rejects_bad_input():
    with pytest.raises(ValueError, match="poses"):
        world.build_world([Vehicle()], np.zeros((2, 4)))
    with pytest.raises(ValueError, match=r"params\[1\]\.model"):
        world.build_world([Vehicle(), Vehicle(model="ackermann")], np.zeros((2, 4)))
    model = world.build_world([Vehicle()], np.zeros((1, 4))).compile()
    with pytest.raises(ValueError, match="car1/"):
        world.WorldIndex.from_model(model, [Vehicle()] * 2)
