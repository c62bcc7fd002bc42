"""The slip tyre (``[physics] tyre = "slip"``): the kernel against its numpy reference, the tyre's
closed forms, its scenario keys, the physics loop with it, and the paper's tricycle cornering
against commonroad-vehicle-models' single-track model ``vehicle_dynamics_st``."""

from __future__ import annotations

import math
import types

import mujoco
import numpy as np
import pytest
import slip_worlds  # tests/: the slip-tyre worlds shared with test_dynamics
from numpy.testing import assert_allclose, assert_array_equal

from carform_mj import carmodel, kernels, scenario, tyres, world
from carform_mj.backends import physics
from carform_mj.vehicle import Vehicle

G = 9.81
VEHICLE1 = slip_worlds.VEHICLE1


def slip_world(model: str = "tricycle", n: int = 1, friction: float = VEHICLE1[1]) -> world.World:
    """``n`` cars of ``model`` 20 m apart across, with the slip tyre."""
    poses = np.zeros((n, 4))
    poses[:, 1] = 20.0 * np.arange(n)
    return slip_worlds.slip_world([Vehicle(model=model)] * n, poses, friction)


@pytest.mark.parametrize("model", ["tricycle", "ackermann"])
def test_compiled_tyre_forces_equal_the_numpy_reference(model: str) -> None:
    w = slip_world(model, 2)
    ix, m = w.index, w.model
    rng = np.random.default_rng(7)
    nsim = 3
    qpos = np.tile(w.data.qpos, (nsim, 1)) + rng.normal(0.0, 0.05, (nsim, m.nq))
    qvel = rng.normal(0.0, 3.0, (nsim, m.nv))
    cfrc = rng.normal(1000.0, 800.0, (nsim, m.nbody, 6))  # some loads negative: wheels off the floor
    deflection = rng.normal(0.0, 0.01, (nsim, *ix.wheel_geom.shape, 2))
    deflection[0, 0, 0] = [0.3, -0.2]  # beyond the sliding limit
    slow = qvel[1]
    slow[ix.free_dof] = 0.0  # a standing chassis: the deflection integrates the slip velocity
    stiffness, friction = np.array([20.89, 12.0, 30.0]), np.array([1.0489, 0.7, 1.2])
    xfrc = np.zeros((nsim, m.nbody, 6))
    slip = tyres.SlipTyres([m] * nsim, [ix] * nsim, stiffness, friction, 0.002)
    slip.deflection[:] = deflection
    active = np.array([True, True, False])
    slip.apply(active, qpos, qvel, cfrc, xfrc)
    body = slip.wheel_body
    for b in range(2):
        ref, u = tyres.tyre_forces_reference(ix, body, qpos[b], qvel[b], cfrc[b], deflection[b], stiffness[b],
                                             friction[b], 0.002)  # fmt: skip
        assert_allclose(xfrc[b][body], ref, rtol=1e-10, atol=1e-9)
        assert_allclose(slip.deflection[b], u, rtol=1e-12, atol=1e-15)
        assert np.any(ref[..., :2] != 0.0)
    assert_array_equal(slip.deflection[2], deflection[2])  # an inactive simulation is left alone
    assert not xfrc[2].any()
    others = np.setdiff1d(np.arange(m.nbody), body.ravel())
    assert not xfrc[:, others].any()  # only the wheel bodies get forces
    limit = tyres.RELAXATION_LENGTH / (2 * stiffness[0] * kernels.TYRE_MIN_LAMBDA)
    assert np.linalg.norm(slip.deflection[0, 0, 0]) == pytest.approx(limit)


def test_dugoff_is_linear_to_half_the_limit_then_saturates_on_the_ellipse() -> None:
    c_s, mu, load = 20.89, 1.05, 2000.0
    direction = np.array([0.6, -0.8])
    small = np.linspace(0.0, 1.0 / (2 * c_s), 20)[:, None] * direction  # λ ≥ 1: the linear range
    assert_allclose(tyres.dugoff_force(small, load, c_s, mu), mu * c_s * load * small, rtol=1e-14)
    large = np.geomspace(1.0 / (2 * c_s), 10.0, 200)[:, None] * direction
    force = tyres.dugoff_force(large, load, c_s, mu)
    size = np.linalg.norm(force, axis=-1)
    assert np.all(np.diff(size) > 0) and np.all(size < mu * load)  # rises towards μ·Fz, never above
    assert size[-1] == pytest.approx(mu * load, rel=3e-3)
    assert_allclose(force / size[:, None], np.tile(direction, (200, 1)), rtol=1e-12)  # along σ
    assert not tyres.dugoff_force(large, -5.0, c_s, mu).any()  # no load, no force


def test_one_stiffness_for_both_directions_is_vehicle1s_magic_formula() -> None:
    """The isotropic tyre against the source of its numbers, vehicle1's Magic Formula coefficients
    (commonroad-vehicle-models' tyre): the default C_S is −p_ky1/p_dy1, as its single-track model
    takes it; the force law's slope in slip ratio, μ·C_S·Fz, is the longitudinal slip stiffness
    K_x = p_kx1·Fz within 2 % (its ``formula_longitudinal`` takes K_x = p_kx1·Fz at any load); and
    the friction circle's μ = p_dy1 is the lower of the tyre's two peaks (μ_x = p_dx1)."""
    tire = (
        pytest.importorskip("vehiclemodels.parameters_vehicle1", reason="pip install '.[test]'")
        .parameters_vehicle1()
        .tire
    )
    assert scenario.DEFAULT_TYRE_STIFFNESS == pytest.approx(-tire.p_ky1 / tire.p_dy1, rel=1e-3)
    assert VEHICLE1 == pytest.approx((-tire.p_ky1 / tire.p_dy1, tire.p_dy1), rel=1e-3)
    for load in (500.0, 2100.0, 6000.0):
        kappa = np.array([[1e-4, 0.0]])  # a slip ratio well inside the linear range
        fx = tyres.dugoff_force(kappa, load, scenario.DEFAULT_TYRE_STIFFNESS, tire.p_dy1)[0, 0]
        assert fx / (1e-4 * load) == pytest.approx(tire.p_kx1, rel=0.02)
    assert tire.p_dy1 <= tire.p_dx1


def test_relaxed_deflection_settles_on_the_steady_slip() -> None:
    slip, speed, length, h = np.array([[0.3, -0.5]]), np.array([4.0]), 0.1, 0.002
    u = np.zeros((1, 2))
    for _ in range(500):
        u = tyres.relax(u, slip, speed, length, h)
    assert_allclose(u / length, slip / speed[:, None], rtol=1e-12)  # σ: slip velocity over speed
    assert_allclose(
        tyres.relax(u, slip, np.zeros(1), length, h), u + slip * h, rtol=1e-15
    )  # standstill: a spring


@pytest.mark.parametrize(
    ("physics_table", "needle"),
    [
        ({"tyre": "soft"}, "physics.tyre"),
        (
            {"tyre": "contact", "tyre_stiffness": 20.0},
            'physics.tyre_stiffness: is the slip tyre\'s parameter: set tyre = "slip"',
        ),
        ({"tyre": "slip", "tyre_stiffness": -1.0}, "physics.tyre_stiffness"),
    ],
)
def test_bad_tyre_keys_are_named(physics_table: dict, needle: str) -> None:
    base = scenario.load("paper_marching_saturated")
    with pytest.raises(ValueError, match=needle.replace("(", r"\(")):
        base.replace(physics=physics_table)


def test_slip_tyre_batch_equals_single_runs_bit_for_bit() -> None:
    base = scenario.load("paper_marching_saturated").replace(duration=1.0)
    control = base.table["control"]
    runs = [base.replace(physics={"tyre": "slip", "tyre_stiffness": s}, control={**control, "k": k})
            for s, k in ((20.89, 5.0), (12.0, 4.0))]  # fmt: skip
    singles = [physics.simulate(sc) for sc in runs]
    contact_base = base.replace(physics={"tyre": "contact"})
    contact = physics.simulate(contact_base)
    assert not np.array_equal(singles[0].alpha, contact.alpha)  # the tyre acts
    for nthread, normal in ((1, False), (2, True)):
        batch = physics.simulate_batch(runs, nthread=nthread, normal_forces=normal)
        for one, many in zip(singles, batch, strict=True):
            assert_array_equal(one.alpha, many.alpha)
            assert_array_equal(one.pose, many.pose)
            assert_array_equal(one.extras["wheel_slip"], many.extras["wheel_slip"])
    mixed = [runs[0], contact_base]
    with pytest.raises(ValueError, match=r"scenarios\[1\]\.physics\.tyre: 'contact' differs"):
        physics.simulate_batch(mixed)
    # The wheels carry the weight through their frictionless contacts.
    load = singles[0].extras["wheel_normal_force"][-1].sum()
    assert load == pytest.approx(3 * 442.0 * G, rel=0.02)


# --- cornering against commonroad-vehicle-models' single-track model ---------------------------------


def mjcf_vehicle(w: world.World) -> dict[str, float]:
    """Mass, yaw inertia about the centre of mass, axle distances and CoM height of car 0, from the
    compiled model at rest (the free joint's frame is the rear-axle midpoint, heading +x)."""
    m, d, ix = w.model, w.data, w.index
    chassis = ix.chassis_body[0]
    mass = m.body_subtreemass[chassis]
    com = d.subtree_com[chassis] - d.qpos[ix.free_qpos[0] : ix.free_qpos[0] + 3]
    full = np.zeros((m.nv, m.nv))
    mujoco.mj_fullM(m, d, full)
    yaw = ix.free_dof[0] + 5
    inertia = full[yaw, yaw] - mass * (com[0] ** 2 + com[1] ** 2)  # about the origin's z, then the CoM's
    height = d.subtree_com[chassis][2]
    return {"m": mass, "I_z": inertia, "a": ix.l3[0] - com[0], "b": com[0], "h": height}


def st_params(car: dict[str, float], c_s: float, mu: float) -> types.SimpleNamespace:
    """commonroad's parameter structure for vehicle_dynamics_st: the car's body, the tyre (C_S, μ),
    and wide input limits (the test feeds the measured steering angle)."""
    ns = types.SimpleNamespace
    return ns(a=car["a"], b=car["b"], h_s=car["h"], m=car["m"], I_z=car["I_z"],
              tire=ns(p_dy1=mu, p_ky1=-c_s * mu), steering=ns(min=-1.0, max=1.0, v_min=-50.0, v_max=50.0),
              longitudinal=ns(v_switch=100.0, a_max=100.0, v_min=-100.0, v_max=100.0))  # fmt: skip


def st_steady(st, p, v: float, delta: float) -> tuple[float, float]:
    """The single-track model's steady yaw rate [rad/s] and body slip angle [rad] at CoM speed ``v``
    and steering ``delta``: its yaw and slip equations are affine in (ψ̇, β), solved exactly."""

    def rates(r: float, beta: float) -> np.ndarray:
        return np.array(st([0.0, 0.0, delta, v, 0.0, r, beta], [0.0, 0.0], p)[5:7])

    f0 = rates(0.0, 0.0)
    jac = np.column_stack((rates(1.0, 0.0) - f0, rates(0.0, 1.0) - f0))
    r, beta = np.linalg.solve(jac, -f0)
    return float(r), float(beta)


def drive(w: world.World, speed: float, steer: float, seconds: float, steer_at: float = 0.0) -> np.ndarray:
    """Drive car 0 open loop with the slip tyre: front-wheel speed ``speed`` [m/s], steering target
    ``steer`` [rad] from ``steer_at`` [s], through world.apply_inputs every 20 ms. Rows per 2 ms step:
    t, yaw rate, rear-axle speed, CoM speed, CoM slip angle, steering angle."""
    m, d, ix = w.model, w.data, w.index
    sim = slip_worlds.slip_sim(w)
    b_cg = mjcf_vehicle(w)["b"]
    active, rows = np.ones(1, dtype=np.bool_), []
    per = round(0.02 / m.opt.timestep)
    with physics.QuietWarnings():
        for k in range(round(seconds / 0.02)):
            target = steer if k * 0.02 >= steer_at - 1e-9 else 0.0
            world.apply_inputs(m, d, ix, np.array([speed / ix.l3[0]]), np.array([target]), dt=0.02)
            for _ in range(per):
                sim.step(active, 1)
                q, v = d.qpos, d.qvel
                theta = math.atan2(2 * (q[3] * q[6] + q[4] * q[5]), 1 - 2 * (q[5] ** 2 + q[6] ** 2))
                cg = v[:2] + v[5] * b_cg * np.array([-math.sin(theta), math.cos(theta)])
                slip = (math.atan2(cg[1], cg[0]) - theta + math.pi) % (2 * math.pi) - math.pi
                rows.append(
                    (d.time, v[5], math.hypot(v[0], v[1]), math.hypot(*cg), slip, q[ix.steer_qpos[0, 0]])
                )
    assert not d.warning.number.any(), d.warning.number
    return np.array(rows)


def rise_time(t: np.ndarray, y: np.ndarray) -> float:
    """10 % → 90 % of the step from ``y[0]`` to the mean of the last 0.4 s."""
    final, start = y[-200:].mean(), y[0]
    frac = (y - start) / (final - start)
    return float(t[np.argmax(frac >= 0.9)] - t[np.argmax(frac >= 0.1)])


@pytest.fixture(scope="module")
def st():
    return pytest.importorskip(
        "vehiclemodels.vehicle_dynamics_st", reason="pip install '.[test]'"
    ).vehicle_dynamics_st


def test_mjcf_body_is_the_issues_single_track_body() -> None:
    car = mjcf_vehicle(slip_world())
    for key, value in {"m": 442.0, "I_z": 1100.7, "a": 1.548, "b": 1.452, "h": 0.554}.items():
        assert car[key] == pytest.approx(value, rel=2e-3), key


def test_steady_cornering_matches_the_single_track_model(st) -> None:
    """Open-loop circles of the tricycle with commonroad's vehicle1 tyre, lateral acceleration ≤ 0.7 g.

    Measured (β = 0.1 | 0.2 rad): the low-speed radius is l3/tan β within 0.04 %; the CoM slip angle
    falls with speed as the single-track model's within 2 % (0.1 rad, 5–12 m/s) and 16 % (0.2 rad at
    10 m/s, 0.67 g, where Dugoff's tyre leaves its linear range). docs/physics.md has the radius
    growth, which the two models do not share (second order in δ·α: the single-track model's
    small-angle front axle and the tricycle's rear load transfer are of that order).
    """
    p = None
    for steer, speeds in ((0.1, (2.0, 5.0, 8.0, 10.0, 12.0)), (0.2, (2.0, 5.0, 8.0, 10.0))):
        base = None
        for v in speeds:
            w = slip_world()
            if p is None:
                p = st_params(mjcf_vehicle(w), *VEHICLE1)
            rows = drive(w, v, steer, 11.0)[-1000:]  # the last 2 s: steady
            yaw, speed, v_cg, slip, delta = (rows[:, i].mean() for i in range(1, 6))
            assert v_cg * yaw <= 0.7 * G
            yaw_st, slip_st = st_steady(st, p, v_cg, delta)
            assert yaw == pytest.approx(yaw_st, rel=0.03)  # the yaw-rate gain: ≤ 2.3 % apart (measured)
            if base is None:
                base = (slip, slip_st)
                assert speed / yaw == pytest.approx(w.index.l3[0] / math.tan(delta), rel=0.01)
                continue
            assert slip - base[0] == pytest.approx(slip_st - base[1], rel=0.25), (steer, v)


def test_the_ackermann_cars_radius_grows_as_the_single_tracks_at_low_lateral_acceleration(st) -> None:
    """The four-wheel car with the slip tyre understeers as commonroad's single-track model does:
    its rear-axle radius grows with speed (the tricycle's shrinks from 8 m/s on: its single front
    wheel leaves the whole roll moment to the rear axle, docs/physics.md). Measured at β = 0.1 rad,
    5 / 8 / 10 / 12 m/s: +0.019 / +0.040 / +0.055 / +0.073 % against the single-track model's
    +0.017 / +0.048 / +0.077 / +0.112 %; at 0.2 rad, 5 / 8 / 10 m/s: +0.059 / +0.140 / +0.140 %
    against +0.066 / +0.188 / +0.299 %. Within 25 % of it up to 0.22 g, 26–53 % short from 0.34 g."""
    p = None
    for steer, speeds in ((0.1, (2.0, 5.0, 8.0)), (0.2, (2.0, 5.0))):
        base = None
        for v in speeds:
            w = slip_world("ackermann")
            car = mjcf_vehicle(w)
            if p is None:
                p = st_params(car, *VEHICLE1)
            rows = drive(w, v, steer, 11.0)[-1000:]  # the last 2 s: steady
            yaw, speed, v_cg = (rows[:, i].mean() for i in range(1, 4))
            ix = w.index
            left, right = w.data.qpos[ix.steer_qpos[0]]
            delta = float(carmodel.ackermann_beta(left, right, ix.l1[0], ix.l3[0]))
            yaw_st, slip_st = st_steady(st, p, v_cg, delta)
            v_y = v_cg * math.sin(slip_st)
            radius, radius_st = (
                speed / yaw,
                math.hypot(v_cg * math.cos(slip_st), v_y - car["b"] * yaw_st) / yaw_st,
            )
            if base is None:
                base = (radius, radius_st)
                assert radius == pytest.approx(ix.l3[0] / math.tan(delta), rel=0.01)
                continue
            assert v_cg * yaw <= 0.25 * G
            growth, growth_st = radius / base[0] - 1, radius_st / base[1] - 1
            assert growth > 0 and growth == pytest.approx(growth_st, rel=0.25), (steer, v, growth, growth_st)


def exact_single_track_radius(car: dict[str, float], v_x: float, delta: float) -> float:
    """The steady rear-axle radius [m] of a single-track car with exact kinematics and this tyre:
    the front force along the wheel with the drive force that holds the speed, slips tan α, static
    loads (no load transfer), Dugoff's force on each axle (C_S, μ of vehicle1); CoM speed ``v_x``
    along the chassis [m/s], steering ``delta`` [rad]."""
    from scipy.optimize import fsolve

    m, a, b = car["m"], car["a"], car["b"]
    load_f, load_r = m * G * b / (a + b), m * G * a / (a + b)
    c_s, mu = VEHICLE1

    def equations(z: np.ndarray) -> list[float]:
        v_y, r, slip_f = z
        v_long = v_x * math.cos(delta) + (v_y + a * r) * math.sin(delta)
        v_lat = -v_x * math.sin(delta) + (v_y + a * r) * math.cos(delta)
        f_long, f_lat = tyres.dugoff_force(np.array([slip_f, -v_lat / v_long]), load_f, c_s, mu)
        f_rear = tyres.dugoff_force(np.array([0.0, -(v_y - b * r) / v_x]), load_r, c_s, mu)[1]
        f_x = f_long * math.cos(delta) - f_lat * math.sin(delta)
        f_y = f_long * math.sin(delta) + f_lat * math.cos(delta)
        return [f_x + m * r * v_y, f_y + f_rear - m * r * v_x, a * f_y - b * f_rear]

    v_y, r, _ = fsolve(equations, [0.0, v_x * math.tan(delta) / (a + b), 0.0], xtol=1e-12)
    return math.hypot(v_x, v_y - b * r) / r


def test_radius_growth_without_load_transfer_is_the_exact_single_tracks() -> None:
    """Where the radius growth comes from (docs/physics.md): with its CoM lowered to 7 cm, the
    tricycle's growth is that of a single-track car with exact kinematics and the same tyre. Measured:
    −2 / −9 / −18 % at 5 / 8 / 10 m/s (β = 0.1 rad) and +7 / −1 % at 5 / 8 m/s (0.2 rad, ≤ 0.43 g);
    commonroad's small-angle single-track model grows about a third as much."""
    for steer, speeds in ((0.1, (2.0, 5.0, 8.0, 10.0)), (0.2, (2.0, 5.0, 8.0))):
        base = None
        for v in speeds:
            w = slip_world()
            car = mjcf_vehicle(w)
            chassis = w.spec.body("car0/chassis")
            chassis.ipos = [chassis.ipos[0], chassis.ipos[1], 0.006 - w.index.wheel_radius[0]]  # CoM 6 mm up
            model = w.spec.compile()
            data = mujoco.MjData(model)
            world.reset_home(model, data)
            low = world.World(w.spec, model, data, w.index)
            assert mjcf_vehicle(low)["h"] < 0.08
            rows = drive(low, v, steer, 11.0)[-1000:]
            yaw, speed, v_cg, slip, delta = (rows[:, i].mean() for i in range(1, 6))
            radius, exact = speed / yaw, exact_single_track_radius(car, v_cg * math.cos(slip), delta)
            if base is None:
                base = (radius, exact)
                continue
            growth, expected = radius / base[0] - 1, exact / base[1] - 1
            assert growth == pytest.approx(expected, rel=0.25), (steer, v, growth, expected)


def test_step_steer_yaw_rate_rises_as_the_single_track_models(st) -> None:
    """A 0.1 rad steering step at 5 and 10 m/s; the single-track model is fed the steering angle the
    MuJoCo car measured (its servo takes ~0.18 s). Measured: rise times 0.168 vs 0.190 s (5 m/s) and
    0.216 vs 0.228 s (10 m/s); steady yaw rates within 0.2 %."""
    for v in (5.0, 10.0):
        w = slip_world()
        p = st_params(mjcf_vehicle(w), *VEHICLE1)
        rows = drive(w, v, 0.1, 10.0, steer_at=7.0)
        rows = rows[rows[:, 0] >= 7.0 - 1e-9]
        t, yaw, v_cg, delta = rows[:, 0], rows[:, 1], rows[:, 3], rows[:, 5]
        x = np.array([0.0, 0.0, delta[0], v_cg[0], 0.0, yaw[0], rows[0, 4]])
        out = [x[5]]
        for k in range(len(t) - 1):  # RK4 on the measured steering, piecewise linear
            h = t[k + 1] - t[k]
            u = [(delta[k + 1] - delta[k]) / h, 0.0]

            def f(x, u=u, p=p):
                return np.array(st(list(x), u, p))

            k1 = f(x)
            k2 = f(x + h / 2 * k1)
            k3 = f(x + h / 2 * k2)
            k4 = f(x + h * k3)
            x = x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
            out.append(x[5])
        ref = np.array(out)
        assert yaw[-200:].mean() == pytest.approx(ref[-200:].mean(), rel=0.01)
        assert rise_time(t, yaw) == pytest.approx(rise_time(t, ref), rel=0.15), v


def test_dm_control_env_applies_the_slip_tyre() -> None:
    """The single dm-control environment applies the tyre forces before every physics substep
    (composer's before_substep); the vector environment's: tests/test_vector_env.py."""
    envs = pytest.importorskip("carform_mj.envs")
    base = scenario.load("paper_marching_saturated")
    sc = base.replace(physics={"tyre": "slip", "tyre_stiffness": 20.89})
    env = envs.load(
        "marching", scenario=sc, random_state=0, time_limit=0.4, raise_exception_on_physics_error=True
    )
    step = env.reset()
    action = 0.5 * env.action_spec().maximum  # drive and steer
    for _ in range(10):
        step = env.step(action)
    data = env.physics.data.ptr
    wheels = env.physics.model.ptr.geom_bodyid[env.task.index.wheel_geom]
    assert np.abs(data.xfrc_applied[wheels, :2]).max() > 1.0  # tyre forces on the wheel bodies
    assert env.physics.model.ptr.geom_condim[env.task.index.wheel_geom].max() == 1
    assert not data.warning.number.any() and np.isfinite(step.reward)
