"""The actuated backend's dynamic body (``[physics] tyre = "slip"``): its compiled step against the
numpy reference, its constants and loads against MuJoCo's, steady cornering against the MuJoCo car
with the same slip tyre, and the closed loop against slip-tyre physics."""

from __future__ import annotations

import math

import numpy as np
import pytest
import slip_worlds  # tests/: the slip-tyre worlds shared with test_tyres
from numpy.testing import assert_allclose, assert_array_equal

from carform_mj import dynamics, kernels, metrics, mujoco_car, scenario, world
from carform_mj.backends import actuated, physics
from carform_mj.vehicle import GRAVITY, Vehicle

VEHICLE1 = slip_worlds.VEHICLE1
ROBOTS = [
    Vehicle(model="tricycle"),
    Vehicle(model="tricycle", drive="rear", l3=2.5, wheel_radius=0.3),
    Vehicle(model="ackermann"),
    Vehicle(model="ackermann", drive="front", l1=1.2),
]


def _tables(vehicles: tuple[Vehicle, ...], c_s: float = VEHICLE1[0], mu: float = VEHICLE1[1]):
    act, body = mujoco_car.Actuators.of_vehicles(vehicles), dynamics.Body.of_vehicles(vehicles)
    tables = {
        "a": mujoco_car.act_table([act]),
        "dyn": dynamics.dyn_table([body], [c_s], [mu]),
        "spin": np.stack([body.spin_inertia[None], body.spin_damping[None]]),
        "load_map": body.load_map[None],
    }
    return act, body, tables


def _with(sc: scenario.Scenario, table: str, **keys) -> scenario.Scenario:
    """``sc`` with ``keys`` set in its ``[table]``."""
    return sc.replace(**{table: {**sc.table.get(table, {}), **keys}})


def _step(act, body, t, x, h, steer_cmd, wheel_cmd):
    """One compiled step of batch entry 0's tables on ``x`` (N, S), in place."""
    n, size = x.shape
    work = [np.empty((n, size)) for _ in range(5)]
    force, contact = np.empty((n, act.wheel_xy.shape[1], 3)), np.empty((n, 3))
    pairs = np.array([(i, j) for i in range(n) for j in range(i + 1, n)], dtype=np.int64).reshape(-1, 2)
    cmd = kernels.Commands(steer_cmd[None], wheel_cmd[None])
    dyn = kernels.DynamicBody(t["dyn"], t["spin"], t["load_map"], dynamics.RELAXATION_LENGTH)
    act_bundle = mujoco_car.actuation([act])
    kernels.dynamic_step(
        0, x, h, cmd, act_bundle, dyn, pairs, len(pairs), force, contact, kernels.Stages(*work)
    )
    return x


@pytest.mark.parametrize("vehicle", ROBOTS, ids=lambda v: f"{v.model}-{v.drive_axle}")
def test_the_compiled_step_matches_the_numpy_reference(vehicle: Vehicle) -> None:
    n = 3
    act, body, t = _tables((vehicle,) * n)
    nw = act.wheel_xy.shape[1]
    rng = np.random.default_rng(3)
    for trial in range(20):
        x = dynamics.initial_state(np.zeros((n, 4)), nw)
        x[:, :2] = rng.uniform(-20, 20, (n, 2)) if trial % 2 else rng.uniform(-3, 3, (n, 2))  # touching
        x[:, kernels.X_THETA] = rng.uniform(-math.pi, math.pi, n)
        x[:, kernels.X_BETA] = rng.uniform(-1, 1, n) * act.steer_limit
        x[:, kernels.X_BETA_RATE] = rng.normal(0.0, 2.0, n)
        x[:, kernels.X_U] = rng.normal(0.0, 8.0, n)
        x[:, kernels.X_W] = rng.normal(0.0, 1.0, n)
        x[:, kernels.X_R] = rng.normal(0.0, 0.5, n)
        x[:, kernels.X_AX : kernels.X_AY + 1] = rng.normal(0.0, 6.0, (n, 2))  # some loads clip at 0
        x[:, kernels.X_SPIN : kernels.X_SPIN + nw] = rng.normal(0.0, 20.0, (n, nw))
        x[:, kernels.X_SPIN + nw :] = rng.normal(0.0, 0.02, (n, 2 * nw))  # some beyond the sliding limit
        if trial == 0:
            x[0, kernels.X_U : kernels.X_R + 1] = 0.0  # at rest: the deflection integrates the slip
        steer_cmd = rng.uniform(-1, 1, n) * act.steer_limit
        wheel_cmd = rng.normal(0.0, 30.0, (n, nw))  # large errors: the torque limits act
        ref = dynamics.step(body, act, x, steer_cmd, wheel_cmd, *VEHICLE1, 0.001)
        mine = _step(act, body, t, x.copy(), 0.001, steer_cmd, wheel_cmd)
        assert_allclose(mine, ref, rtol=1e-11, atol=1e-11)
    _, force = dynamics.tyre_step(body, act, x, *VEHICLE1, 0.001)
    assert np.abs(force).max() > 100.0  # the comparison saw real forces


def _touching(rng: np.random.Generator, n: int) -> np.ndarray:
    """A state of ``n`` cars piled within a few metres (their boxes overlap), moving."""
    x = dynamics.initial_state(np.zeros((n, 4)), 3)
    x[:, :2] = rng.uniform(-2.5, 2.5, (n, 2))
    x[:, kernels.X_THETA] = rng.uniform(-math.pi, math.pi, n)
    x[:, kernels.X_U : kernels.X_R + 1] = rng.normal(0.0, [3.0, 1.0, 0.5], (n, 3))
    return x


def test_chassis_contacts_match_the_numpy_reference_and_conserve_momentum() -> None:
    n = 4
    vehicles = (Vehicle(),) * n
    act, body, t = _tables(vehicles)
    dyn = t["dyn"]
    pairs = np.empty((n * (n - 1) // 2, 2), dtype=np.int64)
    rng = np.random.default_rng(11)
    touched = 0
    for _ in range(30):
        x = _touching(rng, n)
        tyre = rng.normal(0.0, 2000.0, (n, 3, 3))  # the step's tyre forces: they set a₀
        count = kernels.contact_pairs(0, x, dyn, 0.0, pairs)
        out = np.empty((n, 3))
        kernels.chassis_contacts(0, x, dyn, pairs, count, 0.001, tyre, act.wheel_xy[None], out)
        ref = dynamics.contact_forces(body, x, 0.001, tyre, act.wheel_xy)
        assert_allclose(out, ref, rtol=1e-9, atol=1e-6)
        # equal and opposite: the world-frame forces sum to zero, and so do the moments about the origin
        th = x[:, kernels.X_THETA]
        c, s = np.cos(th), np.sin(th)
        world_f = np.stack([c * out[:, 0] - s * out[:, 1], s * out[:, 0] + c * out[:, 1]], axis=-1)
        assert_allclose(world_f.sum(axis=0), 0.0, atol=1e-6 * max(1.0, np.abs(world_f).max()))
        cg = x[:, :2] + np.stack(
            [c * body.cg[:, 0] - s * body.cg[:, 1], s * body.cg[:, 0] + c * body.cg[:, 1]], -1
        )
        moment = out[:, 2] + cg[:, 0] * world_f[:, 1] - cg[:, 1] * world_f[:, 0]
        assert moment.sum() == pytest.approx(0.0, abs=1e-6 * max(1.0, np.abs(moment).max()))
        touched += np.abs(out).max() > 0
    assert touched > 10
    off = dynamics.dyn_table([body], [VEHICLE1[0]], [VEHICLE1[1]], [False])
    kernels.chassis_contacts(0, x, off, pairs, count, 0.001, tyre, act.wheel_xy[None], out)
    assert not out.any()  # car_contacts = false: the cars pass through


def test_the_contact_forces_solve_the_cone_problem() -> None:
    """The block Gauss–Seidel forces are the minimiser of each pair's problem: scipy's SLSQP on
    the same objective and cone constraints finds no lower cost and the same forces."""
    from scipy.optimize import minimize

    n = 4
    act, body, _ = _tables((Vehicle(),) * n)
    rng = np.random.default_rng(5)
    solved = 0
    for _ in range(12):
        x = _touching(rng, n)
        tyre = rng.normal(0.0, 2000.0, (n, 3, 3))
        for problem in dynamics.contact_problems(body, x, 0.001, tyre, act.wheel_xy):
            f = dynamics.solve_contact(problem).ravel()
            fn, ft = f[0::2], f[1::2]
            assert (fn >= 0).all() and (np.abs(ft) <= problem.mu * fn * (1 + 1e-12) + 1e-9).all()

            def cost(g, p=problem):
                return 0.5 * g @ p.hess @ g + g @ p.q

            def edge(g, k, sign, mu=problem.mu):
                return mu * g[2 * k] - sign * g[2 * k + 1]

            cone = [{"type": "ineq", "fun": edge, "args": (k, sign)}
                    for k in range(len(problem.points)) for sign in (1.0, -1.0)]  # fmt: skip
            options = {"ftol": 1e-16, "maxiter": 500}
            best = minimize(cost, np.zeros_like(f), jac=lambda g, p=problem: p.hess @ g + p.q,
                            constraints=cone, method="SLSQP", options=options)  # fmt: skip
            assert cost(f) <= best.fun + 1e-9 * abs(best.fun) + 1e-6
            assert_allclose(f, best.x, atol=1e-3 * max(1.0, np.abs(f).max()))
            solved += np.abs(f).max() > 0
    assert solved > 5


def _rear_end(delta: float, lateral_speed: float = 0.0) -> tuple[dynamics.Body, np.ndarray]:
    """Two cars heading along x, at rest, the second's box overlapping the first's front by δ [m],
    the second sliding sideways at ``lateral_speed`` [m/s]: the contact points are the four corners
    at the boxes' faces, mirror symmetric about the common axis."""
    body = dynamics.Body.of_vehicles((Vehicle(), Vehicle()))
    length = 2 * body.box[0, 1]
    x = dynamics.initial_state(np.array([[0.0, 0.0, 0.0, 0.0], [length - delta, 0.0, 0.0, 0.0]]), 3)
    x[1, kernels.X_W] = lateral_speed
    return body, x


def test_cars_pressed_together_push_apart_with_mujocos_soft_contact() -> None:
    """At rest, δ deep, no other force: MuJoCo's soft contact gives the reference acceleration
    K·d·δ against the Delassus term and the regulariser. By the mirror symmetry the four normal
    forces are equal, no friction acts, and no moment: F = K·d·δ / (2/M + R_n/4) along x, with
    K = 1/(d_max·τ·ζ)², R_n = (1 − d)/d · (w_i + w_j) (the constants of the MJCF and MuJoCo's
    defaults, solref (0.02, 1), solimp (0.9, 0.95, 1 mm))."""
    body, x = _rear_end(0.01)
    assert body.box_friction[0] == 0.5 and tuple(body.box_solref[0]) == (0.02, 1.0)  # MJCF, MuJoCo default
    assert tuple(body.box_solimp[0, :3]) == (0.9, 0.95, 0.001) and body.impratio[0] == 10.0
    out = dynamics.contact_forces(body, x, 0.001, np.zeros((2, 3, 3)), np.zeros((2, 3, 2)))
    d = 0.95  # δ beyond the solimp width: d_max
    stiff = 1.0 / (d * 0.02 * 1.0) ** 2
    reg = (1 - d) / d * 2 * body.invweight[0]
    expected = stiff * d * 0.01 / (2 / body.mass[0] + reg / 4)
    assert out[1, 0] == pytest.approx(expected, rel=1e-8) and out[0, 0] == pytest.approx(-expected, rel=1e-8)
    assert_allclose(out[:, 1:], 0.0, atol=1e-6 * expected)
    # a sliding contact: the friction is saturated, and the cone raises the normal force to carry it
    body, x = _rear_end(0.01, lateral_speed=5.0)
    sliding = dynamics.contact_forces(body, x, 0.001, np.zeros((2, 3, 3)), np.zeros((2, 3, 2)))
    assert sliding[1, 0] > 2 * expected
    assert sliding[1, 1] == pytest.approx(-0.5 * sliding[1, 0], rel=1e-6)  # |F_t| = μ·F_n, against the slide


def slip_world(model: str) -> world.World:
    return slip_worlds.slip_world([Vehicle(model=model)], np.zeros((1, 4)))


@pytest.mark.parametrize("model", ["tricycle", "ackermann"])
def test_the_body_and_its_static_loads_are_mujocos(model: str) -> None:
    body = dynamics.vehicle_body(Vehicle(model=model))
    assert body.mass[0] == pytest.approx(442.0 if model == "tricycle" else 466.0, abs=30.0)
    if model == "tricycle":  # the single-track body of issue 17 (tests/test_tyres.py measures it there)
        assert body.yaw_inertia[0] == pytest.approx(1100.7, rel=2e-3)
        assert body.cg[0, 0] == pytest.approx(1.452, rel=2e-3)
        assert body.cg_height[0] == pytest.approx(0.554, rel=2e-3)
    assert body.cg[0, 1] == pytest.approx(0.0, abs=1e-12)
    assert_allclose(body.spin_inertia, 1.47 + 0.1, rtol=1e-9)  # the wheel's axial inertia and armature
    # The weight on the wheels: what the slip tyre reads from MuJoCo at rest (cfrc_ext).
    w = slip_world(model)
    sim = slip_worlds.slip_sim(w)
    with physics.QuietWarnings():
        for _ in range(500):
            sim.step(np.ones(1, dtype=np.bool_), 1)
    assert not w.data.warning.number.any()
    bodies = w.model.geom_bodyid[w.index.wheel_geom[0]]
    assert_allclose(body.load_map[0, :, 0], w.data.cfrc_ext[bodies, 5], rtol=0.01)


def test_the_load_map_balances_weight_and_transfer() -> None:
    rng = np.random.default_rng(5)
    for nw in (3, 4):
        xy = rng.uniform(-1.5, 3.0, (2, nw, 2))
        cg, height, mass = rng.uniform(0.2, 1.0, (2, 2)), rng.uniform(0.3, 0.8, 2), rng.uniform(300, 600, 2)
        lm = dynamics.load_map(xy, cg, height, mass)
        for ax, ay in ((0.0, 0.0), (2.0, -3.0)):
            load = lm @ np.array([1.0, ax, ay])
            assert_allclose(load.sum(axis=1), mass * GRAVITY, rtol=1e-12)
            rel = xy - cg[:, None]
            assert_allclose((load * rel[..., 0]).sum(axis=1), -mass * height * ax, atol=1e-8)
            assert_allclose((load * rel[..., 1]).sum(axis=1), -mass * height * ay, atol=1e-8)
    # The tricycle: braking at 1 m/s² moves M·h/l3 per m/s² onto the front wheel.
    body = dynamics.vehicle_body(Vehicle(model="tricycle"))
    front = np.flatnonzero(mujoco_car.vehicle_actuators(Vehicle(model="tricycle")).wheel_steer >= 0)[0]
    assert body.load_map[0, front, 1] == pytest.approx(-body.mass[0] * body.cg_height[0] / 3.0, rel=1e-9)


def test_the_loads_carry_the_wheels_spin_momentum_as_mujocos_do() -> None:
    """Under a throttle square wave (10 m/s for 1 s, then 0) while steering, MuJoCo's wheel loads
    against the load map of its own car's measured acceleration: adding the wheels' spin momentum
    change (dynamics.transfer_acceleration) takes the RMS error of the front / rear wheels from
    33 / 17–19 N to 7.5 / 4.3–4.6 N (measured), of 203 / 108 N of load change."""
    veh = (Vehicle(),)
    w = slip_worlds.slip_world(veh, np.zeros((1, 4)))
    m, d, ix, sim = w.model, w.data, w.index, slip_worlds.slip_sim(w)
    act, body, _ = _tables(veh)
    wheel_body, h = m.geom_bodyid[ix.wheel_geom[0]], m.opt.timestep
    com, loads, spins, steer, heading = [], [], [], [], []
    with physics.QuietWarnings():
        for k in range(300):  # 6 s
            t = k * 0.02
            speed = 10.0 if t % 2.0 < 1.0 else 0.0
            world.apply_inputs(m, d, ix, np.array([speed / 3.0]), np.array([0.3 * math.sin(2 * t)]), dt=0.02)
            for _ in range(10):
                sim.step(np.ones(1, dtype=np.bool_), 1)
                com.append(d.subtree_com[ix.chassis_body[0], :2].copy())
                loads.append(d.cfrc_ext[wheel_body, 5].copy())
                spins.append(d.qvel[ix.wheel_dof[0]].copy())
                steer.append(d.qpos[ix.steer_qpos[0, 0]])
                heading.append(world.pose_from_qpos(ix, d.qpos)[0, 2])
    assert not d.warning.number.any()
    accel_world = np.gradient(np.gradient(np.array(com), h, axis=0), h, axis=0)
    c, s_ = np.cos(heading), np.sin(heading)
    accel = np.stack(
        [c * accel_world[:, 0] + s_ * accel_world[:, 1], -s_ * accel_world[:, 0] + c * accel_world[:, 1]], -1
    )
    spin_rate = np.gradient(np.array(spins), h, axis=0)
    loads, late = np.array(loads), slice(250, -2)  # after the first half second; no edge differences
    errors = []
    for with_spin in (False, True):
        rate = spin_rate * with_spin
        a = np.empty_like(accel)
        for k in range(len(accel)):
            beta = np.array([steer[k]])
            a[k] = dynamics.transfer_acceleration(body, act, accel[k : k + 1], rate[k : k + 1], beta)[0]
        pred = body.load_map[0, :, 0] + a @ body.load_map[0, :, 1:].T
        errors.append(np.sqrt(((pred - loads)[late] ** 2).mean(axis=0)))
    change = np.sqrt(((loads - body.load_map[0, :, 0])[late] ** 2).mean(axis=0))
    assert (change > 80.0).all()  # the loads do move
    assert (errors[1] < 0.4 * errors[0]).all()  # the spin momentum explains most of what is left
    assert (errors[1] < 0.06 * change).all()


def drive_dynamic(model: str, speed: float, steer: float, seconds: float, dt: float = 0.02) -> np.ndarray:
    """Open loop, as tests/test_tyres.py drives the MuJoCo car: steering target ``steer``, every wheel's
    target its no-slip rate at front-wheel speed ``speed`` every ``dt``. Rows per 1 ms step: rear-axle
    speed, yaw rate, the centre of mass's slip angle."""
    act, body, t = _tables((Vehicle(model=model),))
    x = dynamics.initial_state(np.zeros((1, 4)), act.wheel_xy.shape[1])
    rows = []
    for _ in range(round(seconds / dt)):
        wheel_cmd = mujoco_car.rolling_rates(act, x[:, kernels.X_BETA]) * speed / act.l3[:, None]
        for _ in range(round(dt / 0.001)):
            x = _step(act, body, t, x, 0.001, np.array([steer]), wheel_cmd)
            u, w, r = x[0, kernels.X_U : kernels.X_R + 1]
            rows.append((math.hypot(u, w - r * body.cg[0, 0]), r, math.atan2(w, u)))
    return np.array(rows)


def drive_mujoco(model: str, speed: float, steer: float, seconds: float) -> np.ndarray:
    """The MuJoCo car with the slip tyre under the same inputs (world.apply_inputs every 20 ms)."""
    w = slip_world(model)
    m, d, ix = w.model, w.data, w.index
    sim = slip_worlds.slip_sim(w)
    cx = dynamics.vehicle_body(Vehicle(model=model)).cg[0, 0]
    rows, active = [], np.ones(1, dtype=np.bool_)
    with physics.QuietWarnings():
        for _ in range(round(seconds / 0.02)):
            world.apply_inputs(m, d, ix, np.array([speed / ix.l3[0]]), np.array([steer]), dt=0.02)
            for _ in range(10):
                sim.step(active, 1)
                theta = math.atan2(2 * (d.qpos[3] * d.qpos[6] + d.qpos[4] * d.qpos[5]),
                                   1 - 2 * (d.qpos[5] ** 2 + d.qpos[6] ** 2))  # fmt: skip
                c, s = math.cos(theta), math.sin(theta)
                u, w_ref = d.qvel[0] * c + d.qvel[1] * s, -d.qvel[0] * s + d.qvel[1] * c
                rows.append((math.hypot(u, w_ref), d.qvel[5], math.atan2(w_ref + d.qvel[5] * cx, u)))
    assert not d.warning.number.any()
    return np.array(rows)


@pytest.mark.parametrize("model", ["tricycle", "ackermann"])
def test_steady_circles_are_the_mujoco_cars_with_the_slip_tyre(model: str) -> None:
    """Radius and body slip angle of the steady circle at β = 0.2 rad (last 2 s of 11 s).

    Measured, tricycle / Ackermann: radius 0.000 / 0.000 % apart at 2 m/s, 0.005 / 0.002 % at 5,
    0.13 / 0.04 % at 10 m/s (0.67 g); slip angle within 0.3 %. The rolling body's radius is
    l3/tan β at any speed: 1.1 % too large at 10 m/s."""
    l3 = 3.0
    base = None
    for speed in (2.0, 5.0, 10.0):
        mine = drive_dynamic(model, speed, 0.2, 11.0)[-2000:].mean(axis=0)
        ref = drive_mujoco(model, speed, 0.2, 11.0)[-1000:].mean(axis=0)
        radius, radius_ref = mine[0] / mine[1], ref[0] / ref[1]
        assert radius == pytest.approx(radius_ref, rel=2e-3), speed
        assert mine[2] == pytest.approx(ref[2], rel=1e-2), speed
        if base is None:
            base = radius
            if model == "tricycle":  # the low-speed radius: the rolling one (the 1 %)
                assert radius == pytest.approx(l3 / math.tan(0.2), rel=1e-2)
    if model == "tricycle":  # it oversteers at 0.67 g, as the MuJoCo tricycle does (docs/physics.md)
        assert radius / base - 1 < -0.005


@pytest.fixture(scope="module")
def sim2_slip() -> scenario.Scenario:
    sc = scenario.load("paper_marching_saturated")
    return _with(sc.replace(duration=8.0), "physics", tyre="slip", car_contacts=False)


def test_the_closed_loop_follows_slip_tyre_physics(sim2_slip: scenario.Scenario) -> None:
    """Sim 2 with the saturation-aware law: the dynamic body stays within 0.1 m of slip-tyre physics
    (cars passing through, as the model's do) for 8 s; the rolling body leaves it by over 1 m
    (measured over 4 perturbed starts: the dynamic body parts by 0.1 m at 8.3–8.4 s and never by
    1 m in 30 s; the rolling body parts by 1 m at 2.7–2.8 s)."""
    sc = _with(sim2_slip, "control", law="saturation_aware")
    ref = physics.simulate(sc)
    mine = actuated.simulate(sc)
    rolling = actuated.simulate(_with(sc, "physics", tyre="contact"))
    gap = np.linalg.norm(mine.alpha - ref.alpha, axis=-1).max()
    assert gap < 0.1
    assert np.linalg.norm(rolling.alpha - ref.alpha, axis=-1).max() > 1.0


def test_batches_equal_single_runs_and_keep_one_tyre(sim2_slip: scenario.Scenario) -> None:
    runs = [_with(sim2_slip.replace(duration=2.0), "physics", friction=mu) for mu in (1.0489, 0.8)]
    runs.append(_with(runs[0], "control", k=4.0))
    runs.append(_with(runs[0], "physics", tyre_stiffness=12.0))
    many = actuated.simulate_batch(runs, nthread=2)
    for sc, batch in zip(runs, many, strict=True):
        one = actuated.simulate(sc)
        assert_array_equal(one.alpha, batch.alpha)
        assert_array_equal(one.pose, batch.pose)
    assert not np.array_equal(many[0].alpha, many[1].alpha)
    assert not np.array_equal(many[0].alpha, many[3].alpha)
    with pytest.raises(ValueError, match=r"scenarios\[1\].*physics\.tyre"):
        contact = {k: v for k, v in runs[0].table["physics"].items() if k != "tyre_stiffness"}
        actuated.simulate_batch([runs[0], runs[0].replace(physics={**contact, "tyre": "contact"})])


def test_a_long_step_is_refused_with_the_key(sim2_slip: scenario.Scenario) -> None:
    with pytest.raises(ValueError, match=r"^sim\.dt: .*lower sim\.dt"):
        actuated.simulate(sim2_slip.replace(sim={"dt": 0.005, "record_dt": 0.01}))


def test_head_on_cars_jam_as_the_mujoco_cars_do_and_pass_through_without_contacts() -> None:
    """head_on_swap without its avoidance field, slip tyre, 20 s: the two cars drive into each other
    and stay pressed nose to nose, their rear axles 7.0 m apart (each box reaches 3.5 m ahead of its
    axle), `jammed`; measured, the MuJoCo cars end 6.99 m apart too, within 1 cm of the model. With
    ``car_contacts = false`` both pass through each other."""
    table = {k: v for k, v in scenario.load("head_on_swap").table.items() if k != "avoidance"}
    sc = scenario.from_table({**table, "duration": 20.0, "physics": {"tyre": "slip"}})
    gap = {}
    for backend in (actuated, physics):
        r = backend.simulate(sc)
        axles = np.linalg.norm(r.pose[:, 0, :2] - r.pose[:, 1, :2], axis=-1)
        assert axles.min() > 6.8  # the boxes overlap by at most a few centimetres
        assert metrics.compute(r, tol=sc.metrics.tol)["outcome"]["reason"] == "jammed"
        assert (r.extras["chassis_distance"][r.t > 15.0] <= 0).all()  # pressed together, no bouncing
        gap[backend] = axles[-1]
    assert gap[actuated] == pytest.approx(gap[physics], abs=0.03)
    through = _with(sc, "physics", car_contacts=False)
    r = actuated.simulate(through)
    assert np.linalg.norm(r.pose[:, 0, :2] - r.pose[:, 1, :2], axis=-1).min() < 1.0
    assert "car_contacts" not in r.extras


def _clusters(t: np.ndarray, touching: np.ndarray, gap: float = 1.0) -> list[tuple[float, float]]:
    """The (start, end) [s] of the runs of ``touching`` samples, runs less than ``gap`` apart merged."""
    out: list[tuple[float, float]] = []
    for k in np.flatnonzero(touching):
        if out and t[k] - out[-1][1] < gap:
            out[-1] = (out[-1][0], t[k])
        else:
            out.append((t[k], t[k]))
    return out


def test_the_saturation_aware_law_backs_off_from_a_jam_as_in_physics() -> None:
    """The same head-on course with the saturation-aware law: held nose to nose, each car's
    blocked-drive escape reverses it, drives in again and bounces, in the model as in MuJoCo.
    Measured: five bouts of pushing, each a train of short contacts, lasting 1.14–1.21 s in the
    model against MuJoCo's 1.05–1.12 s, with 4.47–4.50 s apart in both (MuJoCo 4.44–4.51 s); the
    first reversing command at 6.04 s (MuJoCo 5.94 s)."""
    table = {k: v for k, v in scenario.load("head_on_swap").table.items() if k != "avoidance"}
    control = {**table["control"], "law": "saturation_aware"}
    sc = scenario.from_table({**table, "duration": 30.0, "physics": {"tyre": "slip"}, "control": control})
    out = {}
    for backend in (actuated, physics):
        r = backend.simulate(sc)
        reverse = np.flatnonzero((r.control[:, :, 0] < 0).any(axis=1))
        touching = r.extras["chassis_distance"] <= 0
        out[backend] = (r.t[reverse[0]], np.array(_clusters(r.t, touching)))
        assert not touching[-100:].any()  # free again
    (t_back, bouts), (t_back_mj, bouts_mj) = out[actuated], out[physics]
    assert t_back == pytest.approx(t_back_mj, abs=0.15)
    assert len(bouts) == len(bouts_mj) == 5
    assert bouts[0, 0] == pytest.approx(bouts_mj[0, 0], abs=0.02)  # the first touch
    assert_allclose(bouts[:, 1] - bouts[:, 0], bouts_mj[:, 1] - bouts_mj[:, 0], atol=0.12)  # pushing
    assert_allclose(bouts[1:, 0] - bouts[:-1, 1], bouts_mj[1:, 0] - bouts_mj[:-1, 1], atol=0.1)  # backing off


def _glance(offset: float, seconds: float = 3.5) -> tuple[np.ndarray, np.ndarray]:
    """Two tricycles driven open loop at each other from 24 m apart (every wheel at its no-slip rate
    for a 14 m/s front wheel, steering 0, slip tyre), the second ``offset`` [m] to the side: the
    final (x, y, θ) (2, 3) of MuJoCo's cars and of the dynamic body's."""
    veh = (Vehicle(), Vehicle())
    poses = np.array([[-12.0, 0.0, 0.0, 0.0], [12.0, offset, math.pi, 0.0]])
    w = slip_worlds.slip_world(veh, poses)
    m, d, ix, sim = w.model, w.data, w.index, slip_worlds.slip_sim(w)
    act, body, t = _tables(veh)
    x = dynamics.initial_state(poses, act.wheel_xy.shape[1])
    with physics.QuietWarnings():
        for _ in range(round(seconds / 0.02)):
            world.apply_inputs(m, d, ix, np.full(2, 14.0 / 3.0), np.zeros(2), dt=0.02)
            for _ in range(10):
                sim.step(np.ones(1, dtype=np.bool_), 1)
            wheel_cmd = mujoco_car.rolling_rates(act, x[:, kernels.X_BETA]) * 14.0 / 3.0
            for _ in range(20):
                x = _step(act, body, t, x, 0.001, np.zeros(2), wheel_cmd)
    assert not d.warning.number.any()
    return world.pose_from_qpos(ix, d.qpos)[:, :3], x[:, :3]


def test_glances_lock_and_pass_as_the_mujoco_cars_do() -> None:
    """Measured (docs/actuated-backend.md, "Controlled glances"): with 0.3 m of box overlap across
    both models lock corner to corner, 1 s after contact within 0.05 m; with 0.02 m both pass each
    other, and the sliding contact deflects the cars alike, by 0.75 m (MuJoCo) and 0.87 m (the
    model) to the side: the soft contact's cone raises the normal force to carry the friction."""
    mj, mine = _glance(3.0)
    assert_allclose(mine[:, :2], mj[:, :2], atol=0.1)
    assert np.abs(mine[:, 0]).max() < 3.5  # nose to nose: neither has passed
    mj, mine = _glance(3.28, 4.5)
    assert mj[0, 0] > 5.0 and mine[0, 0] > 5.0  # both passed
    assert mj[0, 1] < -0.5 and mine[0, 1] == pytest.approx(mj[0, 1], abs=0.15)  # deflected alike
    assert mine[:, 2] == pytest.approx(mj[:, 2], abs=0.03)


def test_cars_pushing_nose_to_nose_load_their_wheels_as_mujocos_do() -> None:
    """Two tricycles driven at each other from 1 m apart (14 m/s wheel targets, slip tyre) push
    nose to nose. The contact acts at the chassis box's height (0.6 m), not at the floor, so in the
    jam it tilts each car back: measured, the front wheel carries 1877 N in MuJoCo (2099 N at
    rest) and 1871 N in the model, and the model's cars stay pressed together, as MuJoCo's do."""
    veh = (Vehicle(), Vehicle())
    reach = 3.5  # each box's front, ahead of its rear axle [m]
    poses = np.array([[-reach - 0.5, 0.0, 0.0, 0.0], [reach + 0.5, 0.0, math.pi, 0.0]])
    w = slip_worlds.slip_world(veh, poses)
    m, d, ix, sim = w.model, w.data, w.index, slip_worlds.slip_sim(w)
    act, body, t = _tables(veh)
    x = dynamics.initial_state(poses, act.wheel_xy.shape[1])
    wheel_body = m.geom_bodyid[ix.wheel_geom[0]]
    mj_loads, loads, gaps = [], [], []
    with physics.QuietWarnings():
        for k in range(200):  # 4 s
            world.apply_inputs(m, d, ix, np.full(2, 14.0 / 3.0), np.zeros(2), dt=0.02)
            wheel_cmd = mujoco_car.rolling_rates(act, x[:, kernels.X_BETA]) * 14.0 / 3.0
            for _ in range(10):
                sim.step(np.ones(1, dtype=np.bool_), 1)
                x = _step(act, body, t, x, 0.001, np.zeros(2), wheel_cmd)
                x = _step(act, body, t, x, 0.001, np.zeros(2), wheel_cmd)
                if k >= 100:
                    mj_loads.append(d.cfrc_ext[wheel_body, 5].copy())
                    loads.append(body.load_map[0] @ np.array([1.0, x[0, kernels.X_AX], x[0, kernels.X_AY]]))
                    gaps.append(x[1, kernels.X_X] - x[0, kernels.X_X] - 2 * reach)
    assert not d.warning.number.any()
    mj_loads, loads = np.mean(mj_loads, axis=0), np.mean(loads, axis=0)
    assert mj_loads[0] < 0.92 * body.load_map[0, 0, 0]  # the push tilts the MuJoCo car back
    assert_allclose(loads, mj_loads, rtol=0.01)
    assert max(gaps) < 5e-4  # pressed together throughout the last 2 s (never 0.5 mm apart)
