"""The actuated backend: its compiled dynamics against the numpy references, batching, the law it
shares with physics, and the identified constants the shipped models come with."""

import json
import math

import mujoco
import numpy as np
import pytest
from numpy.testing import assert_allclose, assert_array_equal

from carform_mj import carmodel, cli, identify, kernels, metrics, mujoco_car, runner, scenario, world
from carform_mj.backends import actuated, kinematic, physics
from carform_mj.vehicle import Vehicle


@pytest.fixture(scope="module")
def sim2() -> scenario.Scenario:
    """Sim 2 on the rolling body (the contact tyre's model; the dynamic body is test_dynamics')."""
    return scenario.load("paper_marching_saturated").replace(physics={"tyre": "contact"})


ROBOTS = [
    Vehicle(model="tricycle"),
    Vehicle(model="tricycle", drive="rear", max_steer_rate=1.5, l3=2.5, wheel_radius=0.3),
    Vehicle(model="ackermann"),
    Vehicle(model="ackermann", drive="front", l1=1.2),
]


def _random_state(rng: np.random.Generator, n: int, limit: float) -> np.ndarray:
    x = np.empty((n, kernels.ACT_STATE))
    x[:, :2] = rng.uniform(-20, 20, (n, 2))
    x[:, kernels.X_THETA] = rng.uniform(-math.pi, math.pi, n)
    x[:, kernels.X_BETA] = rng.uniform(-limit, limit, n)
    x[:, kernels.X_BETA_RATE] = rng.normal(0.0, 2.0, n)
    x[:, kernels.X_V] = rng.normal(0.0, 2.0, n)
    return x


@pytest.mark.parametrize("vehicle", ROBOTS, ids=lambda v: f"{v.model}-{v.drive_axle}")
def test_compiled_dynamics_and_targets_match_the_numpy_references(vehicle):
    n = 3
    model, index = mujoco_car.vehicle_world((vehicle,) * n)
    act = mujoco_car.Actuators.from_model(model, index)
    a = mujoco_car.act_table([act], ["saturation_aware"])  # with the drive feedforward
    assert (a[kernels.A_LEAD] > 0).all() and not mujoco_car.act_table([act])[kernels.A_LEAD].any()
    rng = np.random.default_rng(7)
    for _ in range(20):
        x = _random_state(rng, n, act.steer_limit[0])
        steer_cmd = rng.uniform(-1, 1, n) * act.steer_limit
        wheel_cmd = rng.normal(0.0, 20.0, act.wheel_kv.shape)  # large errors: the torque limits act
        rate = np.empty((n, kernels.ACT_STATE))
        bundle = kernels.Actuation(a, act.wheel_kv[None], act.wheel_force[None], act.wheel_xy[None],
                                   act.wheel_steer, act.ackermann)  # fmt: skip
        kernels.actuated_rates(x, 0, kernels.Commands(steer_cmd[None], wheel_cmd[None]), bundle, rate)
        assert_allclose(rate, mujoco_car.actuated_rates(act, x, steer_cmd, wheel_cmd), rtol=1e-12, atol=1e-12)

        v = rng.normal(0.0, 6.0, n)  # up to ~3x the wheel-speed limit: v is scaled down
        target = rng.uniform(-1.5, 1.5, n) * act.steer_limit
        previous = rng.uniform(-1, 1, n) * act.steer_limit
        vu = np.stack([v, np.zeros(n)], axis=-1)[None].copy()
        tgt, cmd, wheel = target[None].copy(), previous[None].copy(), np.zeros((1, *act.wheel_kv.shape))
        ref_accel = rng.normal(0.0, 4.0)  # the reference's speed change [m/s²]: the lead, clipped at times
        kernels.actuated_targets(0, x[None], vu, tgt, kernels.Commands(cmd, wheel), bundle, 0.02, ref_accel)
        goal, wheel_ref, v_ref = mujoco_car.servo_commands(act, x, v, target, previous, 0.02, ref_accel)
        assert_allclose(cmd[0], goal, rtol=1e-13, atol=1e-15)
        assert_allclose(tgt[0], goal, rtol=1e-13, atol=1e-15)
        assert_allclose(wheel[0], wheel_ref, rtol=1e-12, atol=1e-12)
        assert_allclose(vu[0, :, 0], v_ref, rtol=1e-13, atol=1e-15)
        plain = mujoco_car.servo_commands(act, x, v, target, previous, 0.02)[1]
        assert np.abs(wheel[0] - plain).max() > 1e-3  # the lead acts
        # The lead and the wheel targets are the physics backend's (world.apply_inputs on MuJoCo's
        # steering joints at the same β, with the same speed change for every robot).
        data = mujoco.MjData(model)
        steer = mujoco_car.knuckle_angles(act, x[:, kernels.X_BETA])
        for i in range(n):
            for w, col in enumerate(act.wheel_steer):
                if col >= 0:
                    data.qpos[index.steer_qpos[i, col]] = steer[i, w]
        world.apply_inputs(model, data, index, v, target, dt=0.02, accel=np.full(n, ref_accel))
        assert_allclose(data.ctrl[index.wheel_actuator], wheel[0], rtol=1e-12, atol=1e-12)
        # The slip tyre's drive closes on the car's measured speed (kernels.drive_speed), the same
        # in the actuated kernel, its numpy reference and the physics backend's servo targets.
        measured = v * rng.uniform(0.5, 1.5, n)
        vu[0, :, 0], tgt[0], cmd[0] = v, target, previous
        kernels.actuated_targets(0, x[None], vu, tgt, kernels.Commands(cmd, wheel), bundle, 0.02, ref_accel,
                                 measured, kernels.DRIVE_SLIP_GAIN)  # fmt: skip
        slipping = mujoco_car.servo_commands(act, x, v, target, previous, 0.02, ref_accel, measured,
                                            kernels.DRIVE_SLIP_GAIN)  # fmt: skip
        assert_allclose(wheel[0], slipping[1], rtol=1e-12, atol=1e-12)
        assert_allclose(vu[0, :, 0], slipping[2], rtol=1e-13, atol=1e-15)  # the applied v is the law's
        assert np.abs(wheel[0] - wheel_ref).max() > 1e-3  # the drive acts
        world.apply_inputs(model, data, index, v, target, dt=0.02, accel=np.full(n, ref_accel),
                           measured=measured, slip_gain=kernels.DRIVE_SLIP_GAIN)  # fmt: skip
        assert_allclose(data.ctrl[index.wheel_actuator], wheel[0], rtol=1e-12, atol=1e-12)
    # The wheel rates per unit v are those the physics backend commands (world.wheel_rates).
    beta = rng.uniform(-1, 1, n) * act.steer_limit
    knuckles = carmodel.ackermann_angles(beta, act.l1, act.l3) if act.ackermann else beta[:, None]
    assert_allclose(mujoco_car.rolling_rates(act, beta), world.wheel_rates(index, beta, knuckles), rtol=1e-13)


@pytest.mark.parametrize("model", ["tricycle", "ackermann"])
def test_the_turning_inertia_is_exact_in_sin_squared_beta(model):
    m, index = mujoco_car.vehicle_world((Vehicle(model=model),))
    _, roll, turn = mujoco_car.mass_matrix_inertias(m, index)
    scale = (index.l3 / index.wheel_radius) ** 2
    for beta in (0.15, 0.3, 0.5):
        expected = scale * (roll + turn * math.sin(beta) ** 2)
        assert_allclose(mujoco_car.rolling_inertia(m, index, beta), expected, rtol=1e-9)
    assert turn[0] < 0  # a turning car moves its heavy chassis less per unit v


@pytest.mark.parametrize("model", ["tricycle", "ackermann"])
def test_the_shipped_constants_re_identify_within_tolerance(model, tmp_path, capsys):
    shipped = json.loads(mujoco_car.identified_path(model).read_text(encoding="utf-8"))
    out = tmp_path / "fit.json"
    assert cli.main(["identify", model, "--out", str(out)]) == 0
    assert f"wrote {out}" in capsys.readouterr().out
    fresh = json.loads(out.read_text(encoding="utf-8"))
    for name in ("steer_inertia", "roll_inertia"):
        assert fresh[name]["value"] == pytest.approx(shipped[name]["value"], rel=0.01), name
        assert fresh[name]["mass_matrix"] == pytest.approx(shipped[name]["mass_matrix"], rel=1e-6), name
        # The model follows MuJoCo's step responses to within 1 % of each step.
        assert max(fresh[name]["residual_relative"].values()) < 0.01, fresh[name]
    assert fresh["servos"] == shipped["servos"]
    # The fit is not the mass matrix's value in disguise: a 20 % wrong inertia fits clearly worse.
    vehicle = Vehicle(model=model)
    m, index = mujoco_car.vehicle_world((vehicle,))
    exp = identify.experiments(m, index, vehicle)[0]
    response = identify.run_experiment(vehicle, exp, scenario.PhysicsConfig())
    j = fresh["steer_inertia"]["value"]
    roll = np.array([fresh["roll_inertia"]["value"]])

    def rms(js: float) -> float:
        act = mujoco_car.Actuators.from_model(m, index, inertias=(np.array([js]), roll))
        x = identify.replay(act, response, 0.002)
        return float(np.sqrt(np.mean((x[:, kernels.X_BETA] - response.beta) ** 2)))

    assert rms(1.2 * j) > 3 * rms(j)


def test_batch_equals_single_runs_bitwise_at_any_thread_count(sim2):
    short = sim2.replace(duration=4.0)
    variants = [
        short,
        short.replace(control={**short.table["control"], "k": 2.0}),
        short.replace(
            robots=[{**r, "pose": [r["pose"][0] + 1.0, *r["pose"][1:]]} for r in short.table["robots"]]
        ),
    ]
    singles = [actuated.simulate(sc) for sc in variants]
    for nthread in (1, 2):
        batch = actuated.simulate_batch(variants, nthread=nthread)
        for single, entry in zip(singles, batch, strict=True):
            assert_array_equal(entry.pose, single.pose)
            assert_array_equal(entry.control, single.control)
            assert_array_equal(entry.steer_state, single.steer_state)
    assert not np.array_equal(singles[0].pose, singles[1].pose)


# Measured over the first second, RMS / max [m]: the paper's law 0.055 / 0.2 (robot 1, whose
# steering chatters at b*); the saturation-aware law, with the drive lead, 0.0027 / 0.0055.
@pytest.mark.parametrize(
    ("law", "bound"),
    [("paper", (0.1, 0.3)), pytest.param("saturation_aware", (0.01, 0.02), marks=pytest.mark.slow)],
)
def test_the_law_is_the_physics_backends_and_the_start_follows_physics(sim2, law, bound):
    """Same controller (physical_controller), same first command (no drive lead yet: the
    reference's speed change is 0 at the first period); over the first second, while the servos
    and the torque limit shape the motion, the actuated cars stay within centimetres of MuJoCo's,
    where the ideal ones are tens of metres off."""
    short = sim2.replace(duration=1.0, control={**sim2.table["control"], "law": law})
    ph, ac = physics.simulate(short), actuated.simulate(short)
    kin = kinematic.simulate(short)
    assert_allclose(ac.control[0], ph.control[0], rtol=1e-9)
    assert_allclose(ac.extras["steer_target"][0], ph.extras["steer_target"][0], atol=1e-9)
    assert_allclose(ac.steer_limit, ph.steer_limit)
    err = np.linalg.norm(ac.alpha - ph.alpha, axis=-1)
    ideal = np.linalg.norm(kin.alpha - ph.alpha, axis=-1)
    rms = float(np.sqrt(np.mean(err**2)))
    assert rms < bound[0] and err.max() < bound[1], (rms, err.max())
    assert np.sqrt(np.mean(ideal**2)) > 100 * rms


def test_the_servo_limits_shape_the_motion(sim2):
    """The steering target moves by at most max_steer_rate·control_dt per period; the wheels never
    pass their speed limit; the front wheel accelerates no faster than the torque limit allows."""
    rate = 0.5
    sc = sim2.replace(duration=3.0, vehicle={**sim2.table["vehicle"], "max_steer_rate": rate})
    r = runner.simulate(sc, "actuated")
    target = r.extras["steer_target"]
    dt = sc.physics.control_dt
    every = round(dt / sc.sim.record_dt) if dt >= sc.sim.record_dt else 1
    assert np.abs(np.diff(target[::every], axis=0)).max() <= rate * dt * every * (1 + 1e-9)
    assert np.abs(np.diff(target[::every], axis=0)).max() > 0.5 * rate * dt * every
    front = 3.0 * np.abs(r.control[..., 0])  # the commanded front-wheel speed l3·|v| [m/s]
    assert front.max() <= 40.0 * 0.35 * (1 + 1e-12)
    fx = r.pose[..., 0] + 3.0 * np.cos(r.pose[..., 2])
    fy = r.pose[..., 1] + 3.0 * np.sin(r.pose[..., 2])
    speed = np.hypot(np.diff(fx, axis=0), np.diff(fy, axis=0)) / np.diff(r.t)[:, None]
    # 400 N·m on J_roll (plus the chassis' turning relief at b* = π/8): at most ~2.6 m/s² at the rim.
    accel = np.diff(speed[:100], axis=0) / np.diff(r.t[1:101])[:, None]
    assert accel.max() < 400.0 / 59.0 * 0.35 * 1.15


def test_refusals_name_the_key(sim2):
    with pytest.raises(ValueError, match=r"^network: the actuated backend"):
        actuated.simulate(sim2.replace(network={"delay": 0.1}))
    with pytest.raises(ValueError, match=r"^control\.mode: open_loop is not available"):
        actuated.simulate(scenario.load("open_loop_step_steer"))
    with pytest.raises(ValueError, match=r"^physics\.control_dt: "):
        actuated.simulate(sim2.replace(duration=3.0, sim={"dt": 0.003, "record_dt": 0.03}))


# The saturation-aware law compiles its own specialization of the actuated loop (~10 s cold).
@pytest.mark.parametrize("law", ["paper", pytest.param("saturation_aware", marks=pytest.mark.slow)])
def test_the_compiled_loop_matches_its_numpy_reference(sim2, law, monkeypatch):
    """actuated_entry (law at control instants, hold, servo targets, RK4 of the actuators) against
    mujoco_car.reference_rollout over 2 s of Sim 2, on the 20 ms grid the two share; the drive
    lead's ṁ of the last control instant carries across the kernel's segments (blocks of 7
    periods give the same rollout bit for bit)."""
    sc = sim2.replace(duration=2.0, sim={"dt": 0.002, "record_dt": 0.02},
                      control={**sim2.table["control"], "law": law})  # fmt: skip
    act = mujoco_car.Actuators.of_vehicles(tuple(world.vehicles(sc)))
    controller = mujoco_car.physical_controller(sc, act)
    t, x = mujoco_car.reference_rollout(controller, act, sc.trajectory, sc.poses, sc.duration, h=0.002,
                                       control_dt=0.02)  # fmt: skip
    r = actuated.simulate(sc)
    assert_allclose(r.t, t)
    assert_allclose(r.pose, x[..., :4], rtol=0, atol=1e-10)  # measured: 4e-13 m (the lead: 1.4 mm)
    monkeypatch.setattr(actuated, "_BLOCK", 7)
    blocks = actuated.simulate(sc)
    assert_array_equal(blocks.pose, r.pose)
    assert_array_equal(blocks.control, r.control)


def test_a_sweep_runs_on_the_actuated_backend(tmp_path, sim2):
    """`backend = "actuated"` in a spec: one batch per chunk, each row the single rollout's."""
    spec_file = tmp_path / "tiny.toml"
    spec = 'base = "paper_marching_saturated"\nbackend = "actuated"\nduration = 2.0\nsettle = 0.1\n'
    spec_file.write_text(spec + '[[axes]]\nkey = "control.k"\nvalues = [3.0, 5.0]\n', encoding="utf-8")
    out = tmp_path / "out"
    assert (
        cli.main(["sweep", str(spec_file), "--workers", "0", "--out", str(out), "--no-plots", "--quiet"]) == 0
    )
    rows = (out / "results.csv").read_text(encoding="utf-8").splitlines()
    header = rows[0].split(",")
    last = header.index("final_error_max")
    single = actuated.simulate(scenario.load("paper_marching_saturated").replace(duration=2.0))  # the spec's
    expected = metrics.compute(single, tol=sim2.metrics.tol)["final_error_max"]
    assert len(rows) == 3
    assert float(rows[2].split(",")[last]) == pytest.approx(expected, rel=1e-12)  # k = 5, the base's


def test_the_drive_speed_closes_on_the_measured_speed_within_its_cap():
    rng = np.random.default_rng(3)
    v, measured = rng.normal(0.0, 4.0, 200), rng.normal(0.0, 4.0, 200)
    v[:20] = 0.0  # no command, no correction
    measured[20:60] = v[20:60] * rng.uniform(0.99, 1.01, 40)  # slip-sized deficits: the gain acts in full
    out = world.drive_speed(v, measured, kernels.DRIVE_SLIP_GAIN)
    compiled = [kernels.drive_speed(a, b, kernels.DRIVE_SLIP_GAIN) for a, b in zip(v, measured, strict=True)]
    assert_allclose(compiled, out, rtol=0, atol=0)
    assert (out[:20] == 0.0).all()
    assert_allclose(out[20:60], v[20:60] + kernels.DRIVE_SLIP_GAIN * (v[20:60] - measured[20:60]), rtol=1e-12)
    assert (np.abs(out - v) <= kernels.DRIVE_SLIP_CAP * np.abs(v) + 1e-15).all()
    capped = np.isclose(np.abs(out[60:] - v[60:]), kernels.DRIVE_SLIP_CAP * np.abs(v[60:]), rtol=1e-12)
    assert capped.sum() > 100  # large errors: the cap holds
