"""World assembly at scale (carform_mj.world.assemble): the grouped attachment builds the model that
attaching the robots one by one builds, compiled once, with one material per colour, role and opacity.
"""

from __future__ import annotations

import math

import mujoco
import numpy as np
import pytest

from carform_mj import scenario, world
from carform_mj.vehicle import Vehicle

MODELS = ("tricycle", "ackermann")
# Arrays that describe the materials: the one part of the model that sharing them changes.
MATERIAL_FIELDS = {"geom_matid", "site_matid", "name_matadr", "name_actuatoradr", "name_keyadr", "names_map"}


def arrays(model: mujoco.MjModel) -> dict[str, np.ndarray]:
    """Every array of ``model``, and its name buffer."""
    out = {}
    for name in dir(model):
        value = getattr(model, name, None) if not name.startswith("_") else None
        if isinstance(value, np.ndarray):
            out[name] = value
    out["names"] = np.frombuffer(model.names, dtype=np.uint8)
    return out


def differing(a: mujoco.MjModel, b: mujoco.MjModel, *, skip: set[str] = frozenset()) -> list[str]:
    x, y = arrays(a), arrays(b)
    assert x.keys() == y.keys()
    return sorted(
        k
        for k in x
        if k not in skip and (x[k].shape != y[k].shape or not np.array_equal(x[k], y[k], equal_nan=True))
    )


def one_by_one(params: list[Vehicle], poses: np.ndarray, friction: float) -> mujoco.MjModel:
    """The reference assembly: each robot file attached on its own, with its own four materials,
    and the home keyframe from a first compilation (what build_world did before the groups)."""
    spec = mujoco.MjSpec.from_file(str(world.SCENE_XML))
    for i, (p, (x, y, theta, _)) in enumerate(zip(params, poses, strict=True)):
        robot = world.robot_spec(p)
        for wheel in world.WHEELS[p.model]:
            robot.geom(f"{wheel}_contact").friction[0] = friction
        chassis = robot.body("chassis")
        chassis.pos = [x, y, chassis.pos[2]]
        chassis.quat = [math.cos(theta / 2), 0.0, 0.0, math.sin(theta / 2)]
        spec.attach(robot, frame=spec.worldbody.add_frame(), prefix=f"car{i}/")
    model = spec.compile()
    index = world.WorldIndex.from_model(model, params)
    qpos, ctrl = model.qpos0.copy(), np.zeros(model.nu)
    if index.model == "tricycle":
        angles = poses[:, 3:4]
    else:
        from carform_mj import carmodel

        angles = carmodel.ackermann_angles(poses[:, 3], index.l1, index.l3)
    qpos[index.steer_qpos] = angles
    ctrl[index.steer_actuator] = angles
    spec.add_key(name=world.HOME_KEY, qpos=qpos, ctrl=ctrl)
    return spec.compile()


def random_group(kind: str, n: int, seed: int) -> tuple[list[Vehicle], np.ndarray]:
    rng = np.random.default_rng(seed)
    kinds = [Vehicle(model=kind), Vehicle(model=kind, l1=1.2, l3=2.5, steer_limit=0.4)]
    params = [kinds[i % 2] for i in range(n)]
    poses = np.column_stack(
        (rng.uniform(-50, 50, (n, 2)), rng.uniform(-math.pi, math.pi, n), rng.uniform(-0.3, 0.3, n))
    )
    return params, poses


@pytest.mark.parametrize("kind", MODELS)
@pytest.mark.parametrize("n", [1, 2, 7, 17])
def test_grouped_assembly_is_the_one_by_one_world(kind: str, n: int) -> None:
    params, poses = random_group(kind, n, seed=n)
    spec, model = world.assemble(params, poses, friction=0.8, timestep=0.001)
    reference = one_by_one(params, poses, 0.8)
    reference.opt.timestep = 0.001
    # Physics, layout, keyframe and every element's name are the same; only the materials differ.
    same_names = [mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_GEOM, g) for g in range(model.ngeom)]
    assert same_names == [
        mujoco.mj_id2name(reference, mujoco.mjtObj.mjOBJ_GEOM, g) for g in range(model.ngeom)
    ]
    diff = differing(model, reference, skip={"names"} | MATERIAL_FIELDS)
    assert all(k.startswith("mat_") for k in diff), diff
    # And the model handed back is the spec's, bit for bit: compiled once, keyframe included.
    assert differing(model, spec.compile()) == []


def test_build_spec_is_the_scenario_world_compiled_once() -> None:
    sc = scenario.load("group_grid_30")
    model = world.assemble_scenario(sc)[1]
    assert differing(model, world.build_spec(sc).compile()) == []
    assert model.opt.timestep == sc.physics.timestep
    contact = [
        model.geom(f"car{i}/{w}_contact").id for i in range(sc.num_robots) for w in world.WHEELS["tricycle"]
    ]
    assert np.all(model.geom_friction[contact, 0] == sc.physics.friction)
    w = world.World.from_scenario(sc)
    assert differing(w.model, model) == [] and w.data.time == 0.0


@pytest.mark.parametrize("kind", MODELS)
def test_cars_share_one_material_per_colour_role_and_opacity(kind: str) -> None:
    n = 40
    params, poses = random_group(kind, n, seed=1)
    opacity = np.where(np.arange(n) < 30, 1.0, 0.3)
    colours = np.arange(n) % 10
    model = world.build_world(params, poses, colours=colours, opacity=opacity).compile()
    roles = {
        "tricycle": ("paint", "metal", "tyre", "marker"),
        "ackermann": ("paint", "glass", "metal", "tyre", "marker"),
    }
    # the arena's floor, then 10 paints and the other roles, opaque and translucent
    assert model.nmat == 1 + 2 * (10 + len(roles[kind]) - 1)
    for i in (0, 13, 35):
        deck = model.geom(f"car{i}/{'deck' if kind == 'tricycle' else 'body'}")
        paint = model.mat(int(deck.matid[0]))
        assert paint.name == world.material_name("paint", i % 10, opacity[i])
        np.testing.assert_allclose(paint.rgba, [*world.PALETTE[i % 10], opacity[i]], rtol=1e-6)
        tyre = model.mat(int(model.geom(f"car{i}/rear_left_tyre").matid[0]))
        assert tyre.name == world.material_name("tyre", 0, opacity[i]) and tyre.rgba[3] == np.float32(
            opacity[i]
        )
    # Two hundred cars still have the same few (the 1000-car video test counts them too).
    many = world.build_world(
        [Vehicle(model=kind)] * 200, np.column_stack((np.arange(200) * 10.0, np.zeros((200, 3))))
    )
    assert len(many.materials) == 1 + 10 + len(roles[kind]) - 1


def test_material_arguments_are_checked() -> None:
    params, poses = random_group("tricycle", 3, seed=0)
    with pytest.raises(ValueError, match=r"^colours: expected \(3,\) integers in \[0, 10\)"):
        world.build_world(params, poses, colours=[0, 1, 10])
    with pytest.raises(ValueError, match=r"^opacity: expected \(3,\) values in \(0, 1\]"):
        world.build_world(params, poses, opacity=[1.0, 0.0, 1.0])


def test_exported_world_loads_with_its_group_classes(tmp_path) -> None:
    params, poses = random_group("ackermann", 12, seed=3)
    spec, model = world.assemble(params, poses)
    path = world.export_xml(spec, tmp_path / "world.xml")
    text = path.read_text()
    assert "<frame" not in text and 'class="car0-3/"' in text
    loaded = mujoco.MjModel.from_xml_path(str(path))
    assert loaded.nbody == model.nbody and loaded.nmat == model.nmat
    np.testing.assert_allclose(loaded.key_qpos, model.key_qpos, atol=1e-3)  # 6 digits written
