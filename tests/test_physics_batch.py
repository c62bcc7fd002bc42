"""Batched physics (:func:`carform_mj.backends.physics.simulate_batch`): bit-for-bit the single-rollout loop.

Short rollouts of the paper's Sim 2 (3 robots) and of an Ackermann formation, varied in what a
sweep varies: gains, initial poses, steering limit (another compiled model), friction, trajectory.
"""

from __future__ import annotations

import copy

import mujoco
import numpy as np
import pytest

from carform_mj import carmodel, control, scenario, world
from carform_mj.backends import physics

DURATION = 1.5  # [s]: 750 steps, enough for the servos, contacts and the law to act


@pytest.fixture(scope="module")
def sim2() -> scenario.Scenario:
    return scenario.load("paper_marching_saturated").replace(duration=DURATION)


def variants(base: scenario.Scenario) -> list[scenario.Scenario]:
    """Four scenarios of one layout: the base, another gain and start, another b* and friction, and
    another trajectory speed."""
    t = base.table
    robots = [dict(r) for r in t["robots"]]
    robots[0] = {**robots[0], "pose": [robots[0]["pose"][0] + 0.7, robots[0]["pose"][1] - 0.4, 0.3, 0.0]}
    limited = [{**r, "steer_limit": 0.3} for r in t["robots"]]
    return [
        base,
        base.replace(control={**t.get("control", {}), "k": 3.0}, robots=robots),
        base.replace(robots=limited, physics={**t.get("physics", {}), "friction": 0.8}),
        base.replace(trajectory={**t["trajectory"], "omega": 0.05}),
    ]


def assert_same(a, b) -> None:
    """Bitwise equal rollouts: every array of the contract and every extra."""
    for name in ("t", "pose", "steer_state", "control", "alpha", "error"):
        assert np.array_equal(getattr(a, name), getattr(b, name)), name
    assert a.extras.keys() <= b.extras.keys() or b.extras.keys() <= a.extras.keys()
    for key in a.extras.keys() & b.extras.keys():
        assert np.array_equal(a.extras[key], b.extras[key]), key


@pytest.fixture(scope="module")
def singles(sim2):
    return [physics.simulate(sc) for sc in variants(sim2)]


@pytest.mark.parametrize("nthread", [1, 2])
def test_batch_equals_single_rollouts_bitwise(sim2, singles, nthread):
    batched = physics.simulate_batch(variants(sim2), nthread=nthread, normal_forces=True)
    assert len(batched) == len(singles)
    for single, b in zip(singles, batched, strict=True):
        assert not isinstance(b, physics.PhysicsError)
        assert_same(single, b)
        assert b.extras.keys() == single.extras.keys()


def test_without_normal_forces_only_that_extra_is_left_out(sim2, singles):
    batched = physics.simulate_batch(variants(sim2)[:2], nthread=2)
    for single, b in zip(singles[:2], batched, strict=True):
        assert set(single.extras) - set(b.extras) == {"wheel_normal_force"}
        assert_same(single, b)


def test_the_variants_really_differ(singles):
    # Otherwise the bitwise checks above would not show that each simulation keeps its own inputs.
    finals = [s.pose[-1] for s in singles]
    for i in range(len(finals)):
        for j in range(i + 1, len(finals)):
            assert not np.allclose(finals[i], finals[j])


def moved_starts(base: scenario.Scenario, count: int, seed: int = 0) -> list[scenario.Scenario]:
    """``count`` copies of ``base`` from other start poses (x, y, θ and β), of one world layout."""
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(count):
        robots = [dict(r) for r in base.table["robots"]]
        for r in robots:
            x, y, theta, _ = r["pose"]
            r["pose"] = [x + rng.normal(0, 0.5), y + rng.normal(0, 0.5), theta + rng.normal(0, 0.3),
                         rng.uniform(-0.3, 0.3)]  # fmt: skip
        out.append(base.replace(robots=robots))
    return out


@pytest.mark.parametrize("model", ["tricycle", "ackermann"])
def test_start_fields_and_set_const_are_the_compile_at_those_poses(model):
    base = scenario.load("formation_wedge")
    sc = base.replace(robots=[{**r, "model": model} for r in base.table["robots"]])
    cars, p = world.vehicles(sc), sc.physics
    compiled = world.assemble_scenario(sc)[1]
    for other in moved_starts(sc, 3, seed=1):
        expected = world.assemble_scenario(other)[1]
        got = copy.copy(compiled)
        for name, value in world.start_fields(compiled, cars, other.poses).items():
            getattr(got, name)[:] = value
        mujoco.mj_setConst(got, mujoco.MjData(got))
        differ = [name for name in dir(got) if not name.startswith("_")
                  and isinstance(getattr(got, name), np.ndarray)
                  and getattr(got, name).tobytes() != getattr(expected, name).tobytes()]  # fmt: skip
        assert differ == [], (model, p.tyre)


def test_start_fields_refuse_what_assemble_refuses(sim2):
    cars, model = world.vehicles(sim2), world.assemble_scenario(sim2)[1]
    poses = sim2.poses.copy()
    poses[1, 3] = 2.0
    expected = r"poses\[1\]\[3\]: \|β\| = 2 rad exceeds the steering range 0.392699 rad"
    with pytest.raises(ValueError, match=expected):
        world.start_fields(model, cars, poses)


def test_a_batch_of_start_poses_compiles_one_world(sim2, monkeypatch):
    scenarios = [*moved_starts(sim2, 3), sim2.replace(control={**sim2.table["control"], "k": 3.0})]
    singles = [physics.simulate(sc) for sc in scenarios]
    compiles = []
    real = world.assemble_scenario
    monkeypatch.setattr(world, "assemble_scenario", lambda sc: compiles.append(sc) or real(sc))
    batched = physics.simulate_batch(scenarios, nthread=2, normal_forces=True)
    assert len(compiles) == 1
    for single, b in zip(singles, batched, strict=True):
        assert_same(single, b)


def test_car_contacts_match_the_single_loop_through_a_crash(sim2):
    # Robots 1 and 3 of Sim 2 touch at 5.73 s: the gated contact read-out must count the same, on
    # each simulation's own model (its start poses set its constraint weights).
    sc = sim2.replace(duration=6.5)
    scenarios = [sc, *moved_starts(sc, 1, seed=3)]
    singles = [physics.simulate(s) for s in scenarios]
    assert singles[0].extras["car_contacts"].sum() > 0
    for single, b in zip(singles, physics.simulate_batch(scenarios, nthread=1), strict=True):
        assert np.array_equal(b.extras["car_contacts"], single.extras["car_contacts"])
        assert_same(single, b)


def test_ackermann_batch_equals_single():
    base = scenario.load("formation_wedge")
    t = base.table
    robots = [{**r, "model": "ackermann"} for r in t["robots"]]
    a = base.replace(duration=1.0, robots=robots)
    b = a.replace(control={**t.get("control", {}), "k": 2.0})
    singles = [physics.simulate(sc) for sc in (a, b)]
    for single, batched in zip(singles, physics.simulate_batch([a, b], nthread=2), strict=True):
        assert_same(single, batched)


def test_a_warning_stops_only_its_simulation(sim2, singles, monkeypatch):
    real = physics.BatchSim.step

    def step(self, active, nstep):
        # From t = 0.5 s on, simulation 1 gets a NaN wheel speed before each step: MuJoCo's BADQVEL.
        if self.batch.bind("time")[1] >= 0.5 - 1e-9 and active[1]:
            self.qvel[1, self.models[1].joint("car1/front_roll").dofadr[0]] = np.nan
        return real(self, active, nstep)

    monkeypatch.setattr(physics.BatchSim, "step", step)
    out = physics.simulate_batch(variants(sim2)[:3], nthread=2)
    assert isinstance(out[1], physics.PhysicsError)
    assert "BADQVEL" in str(out[1]) and "robot 2" in str(out[1])
    partial = out[1].rollout
    assert partial.t[-1] == pytest.approx(0.5)
    assert np.array_equal(partial.pose, singles[1].pose[: len(partial.t)])
    for i in (0, 2):
        assert_same(singles[i], out[i])


def test_control_step_is_the_numpy_reference_law(sim2):
    """One compiled control period against Controller.command, eq. (19) and world.apply_inputs."""
    rng = np.random.default_rng(7)
    sc = sim2
    w = world.World.from_scenario(sc)
    ctrl = sc.controller()
    plant = physics.Plant([w.model], [w.index], [ctrl])
    qpos = w.data.qpos.copy()
    n = sc.num_robots
    pose0 = sc.poses + rng.normal(scale=[1.0, 1.0, 0.3, 0.1], size=(n, 4))
    pose0[:, 3] = np.clip(pose0[:, 3], -0.3, 0.3)
    for i in range(n):  # write the perturbed poses into the free joints and steering joints
        a = w.index.free_qpos[i]
        qpos[a : a + 2] = pose0[i, :2]
        qpos[a + 3 : a + 7] = [np.cos(pose0[i, 2] / 2), 0, 0, np.sin(pose0[i, 2] / 2)]
        qpos[w.index.steer_qpos[i, 0]] = pose0[i, 3]
    state = (pose0[:, 3] + rng.normal(scale=0.2, size=n))[None].copy()
    held = state[0].copy()
    m, md = rng.normal(size=2), rng.normal(size=2)
    tab = np.broadcast_to(m, (1, 4, 2)).copy(), np.broadcast_to(md, (1, 4, 2)).copy()
    ctrl_out = w.data.ctrl.copy()[None]
    plant.step(np.ones(1, bool), qpos[None], np.zeros((1, w.model.nv)), ctrl_out, state, tab[0], tab[1], 2,
               sc.physics.control_dt)  # fmt: skip

    pose = world.pose_from_qpos(w.index, qpos)
    alpha = world.alpha_from_qpos(w.index, qpos)
    np.testing.assert_allclose(alpha, carmodel.alpha(pose, ctrl.l3, ctrl.e), atol=1e-12)
    vu = np.stack(ctrl.command(pose, held, m, md, alpha=alpha), axis=-1)
    np.testing.assert_allclose(plant.held[0], held, rtol=0, atol=0)
    rate = control.steer_state_rate(held, vu[:, 1], ctrl.steer_limit, ctrl.ks)
    np.testing.assert_allclose(state[0], held + sc.physics.control_dt * rate, atol=1e-12)
    data = world.reset_home(w.model, w.data) or w.data
    data.qpos[:] = qpos
    target = np.clip(state[0], -ctrl.steer_limit, ctrl.steer_limit)
    applied = world.apply_inputs(w.model, data, w.index, vu[:, 0], target, dt=sc.physics.control_dt)
    np.testing.assert_allclose(plant.vu[0, :, 0], applied[:, 0], atol=1e-12)
    np.testing.assert_allclose(plant.vu[0, :, 1], vu[:, 1], atol=1e-12)
    np.testing.assert_allclose(plant.target[0], applied[:, 1], atol=1e-12)
    np.testing.assert_allclose(ctrl_out[0], data.ctrl, atol=1e-12)


def test_batch_rejects_scenarios_that_cannot_share_it(sim2):
    with pytest.raises(ValueError, match=r"scenarios\[1\]\.duration"):
        physics.simulate_batch([sim2, sim2.replace(duration=2.0)])
    t = sim2.table
    with pytest.raises(ValueError, match=r"scenarios\[1\].*physics.control_dt"):
        physics.simulate_batch([sim2, sim2.replace(physics={**t.get("physics", {}), "control_dt": 0.01})])
    cars = sim2.replace(vehicle={**t["vehicle"], "model": "ackermann"})
    with pytest.raises(ValueError, match=r"scenarios\[1\]: its world has another layout"):
        physics.simulate_batch([sim2, cars])
    led = sim2.replace(control={**t["control"], "leader": 1})
    with pytest.raises(ValueError, match=r"scenarios\[1\]: a batch shares the graph topology, mode, leader"):
        physics.simulate_batch([sim2, led])
    with pytest.raises(ValueError, match="at least one"):
        physics.simulate_batch([])
