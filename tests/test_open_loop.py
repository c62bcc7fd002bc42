"""Open-loop driving (``[control] mode = "open_loop"``): the input table's parsing and errors, the
compiled kernels against their numpy references, the ideal circle in closed form, physics turning
on l3/tan β, batches equal to single runs, and what the outputs say (no convergence claimed)."""

from __future__ import annotations

import copy
import math
import re
from typing import Any

import numpy as np
import pytest

from carform_mj import carmodel, estimates, kernels, metrics, openloop, runner, scenario
from carform_mj.backends import kinematic
from carform_mj.rollout import CORE_FIELDS

L3 = 3.0


def table(*rows: dict[str, Any], n: int = 2, duration: float = 2.0, **top: Any) -> dict[str, Any]:
    """An open-loop scenario of ``n`` tricycles side by side (10 m apart) with the given rows."""
    robots = [{"pose": [0.0, 10.0 * i, 0.0, 0.0]} for i in range(n)]
    out = {"name": "ol", "duration": duration, "vehicle": {"l3": L3}, "robots": robots,
           "control": {"mode": "open_loop", "inputs": [dict(r) for r in rows]}}  # fmt: skip
    out.update(top)
    return out


def raises(tab: dict[str, Any], key: str, *parts: str) -> None:
    with pytest.raises(ValueError, match="^" + re.escape(key)) as info:
        scenario.from_table(tab)
    for part in parts:
        assert part in str(info.value), str(info.value)


# -- parsing ------------------------------------------------------------------------------------------


def test_shared_rows_and_a_robots_own_rows_resolve_per_robot() -> None:
    rows = [
        {"t": 0.0, "speed": 1.0, "steer": 0.0},
        {"t": 0.5, "speed": 4.0, "steer": 0.3, "robot": 2},  # each robot's rows increase in t
        {"t": 1.0, "speed": 2.0, "steer": 0.1},
        {"t": 1.0, "speed": 3.0, "steer": -0.2, "robot": 2},  # its own row wins at equal t
        {"t": 1.5, "speed": 5.0, "steer": 0.0},  # a later shared row applies to robot 2 again
    ]
    sc = scenario.from_table(table(*rows))
    assert sc.control.open_loop and sc.graph is None and sc.trajectory is None
    t, speed, steer = sc.control.schedule(2)
    np.testing.assert_array_equal(t, [0.0, 0.5, 1.0, 1.5])
    np.testing.assert_array_equal(speed, [[1, 1], [1, 4], [2, 3], [5, 5]])
    np.testing.assert_array_equal(steer, [[0, 0], [0, 0.3], [0.1, -0.2], [0, 0]])
    # Rows start on the first step at or after their t, also for a t that is not on the grid.
    starts, v, _ = openloop.tables([(sc.control.inputs, sc.vehicles)], 0.3)
    np.testing.assert_array_equal(starts, [[0, 2, 4, 5]])
    np.testing.assert_allclose(v[0], speed / L3)
    assert estimates.rk4_bound(sc) is None
    with pytest.raises(ValueError, match=r"^control\.mode: 'ol' is open_loop and runs no law"):
        sc.controller()


def _rows(t: dict[str, Any]) -> list[dict[str, Any]]:
    return t["control"]["inputs"]


BAD = [
    (lambda t: t["control"].pop("inputs"), "control.inputs: missing", "[[control.inputs]]"),
    (lambda t: _rows(t)[0].update(t=0.5), "control.inputs: robots 1, 2 have no row at t = 0", "start with"),
    (lambda t: _rows(t)[0].update(robot=1), "control.inputs: robot 2 has no row at t = 0", ""),
    (
        lambda t: _rows(t).append(dict(_rows(t)[0])),
        "control.inputs[3].t: 0 s does not come after 1 s",
        "increasing",
    ),
    (lambda t: _rows(t)[1].update(robot=3), "control.inputs[2].robot: must be <= 2", ""),
    (lambda t: _rows(t)[1].update(steer=math.nan), "control.inputs[2].steer: must be finite", ""),
    (lambda t: _rows(t)[1].update(steer=1.6), "control.inputs[2].steer: must be within ±π/2", ""),
    (
        lambda t: t["vehicle"].update(steer_limit=0.3),
        "control.inputs[2].steer: |0.5| rad exceeds robot 1's",
        "0.3",
    ),
    (lambda t: _rows(t)[1].pop("speed"), "control.inputs[2].speed: missing", "m/s"),
    (lambda t: _rows(t)[1].update(v=1.0), "control.inputs[2].v: unknown key", "speed"),
    (lambda t: t["control"].update(k=1.0), "control.k: not used in open_loop mode", "remove it"),
    (lambda t: t["control"].update(leader=1), "control.leader: not used in open_loop mode", ""),
    (lambda t: t.update(trajectory={"type": "line"}), "trajectory: not used in open_loop mode", "remove it"),
    (lambda t: t.update(network={"loss": 0.1}), "network: not used in open_loop mode", ""),
    # A [formation] table is optional, and only drawn, but validated all the same.
    (
        lambda t: t.update(formation={"graph": "path", "offsets": [[1, 2, 0.0, 10.0]], "x": 1}),
        "formation.x",
        "",
    ),
]


@pytest.mark.parametrize(("change", "key", "hint"), BAD)
def test_bad_input_tables_name_the_key_and_the_fix(change: Any, key: str, hint: str) -> None:
    tab = table({"t": 0.0, "speed": 1.0, "steer": 0.0}, {"t": 1.0, "speed": 2.0, "steer": 0.5})
    change(tab)
    raises(tab, key, hint)


def test_inputs_outside_open_loop_and_speeds_beyond_max_speed() -> None:
    paper = copy.deepcopy(scenario.load("paper_marching").table)
    paper["control"]["inputs"] = [{"t": 0.0, "speed": 1.0, "steer": 0.0}]
    raises(paper, "control.inputs: only used in open_loop mode", 'set mode = "open_loop"')
    # A speed beyond max_speed is clipped, as the law's commands are, with a warning.
    sc = scenario.from_table(
        table({"t": 0.0, "speed": -9.0, "steer": 0.0}, vehicle={"l3": L3, "max_speed": 4.0})
    )
    assert openloop.tables([(sc.control.inputs, sc.vehicles)], 1e-3)[1][0, 0, 0] == -4.0 / L3
    (warning,) = scenario.input_warnings(sc)
    assert warning.startswith("control.inputs[1].speed: -9 m/s exceeds robot 1's max_speed = 4 m/s")

    def keys(sc: scenario.Scenario) -> list[str]:
        return [w.split(":")[0] for w in scenario.input_warnings(sc, mujoco_cars=True)]

    # In physics, also the cars' own limits: 14 m/s at the wheels, the tricycle's stop at π/3.
    sc = scenario.from_table(table({"t": 0.0, "speed": 20.0, "steer": 1.2}))
    assert keys(sc) == ["control.inputs[1].speed"]
    sc = scenario.from_table(table({"t": 0.0, "speed": 2.0, "steer": 1.2}))
    assert keys(sc) == ["control.inputs[1].steer"]
    assert scenario.input_warnings(sc, mujoco_cars=kinematic.MUJOCO_CARS) == []


# -- the kinematic backend ------------------------------------------------------------------------


def test_open_loop_kernel_matches_the_numpy_rk4() -> None:
    """:func:`kernels.open_loop_segment` against RK4 of :func:`carmodel.pose_rate` with the steering
    rate of :func:`carmodel.open_loop_steer_rate`: rows switching, one robot rate-limited."""
    rng = np.random.default_rng(3)
    n, h, nsteps, every = 3, 0.01, 60, 4
    x0 = np.column_stack([rng.normal(size=(n, 3)), rng.uniform(-0.3, 0.3, n)])
    starts = np.array([[0, 17, 40, 10**12]])
    v_tab = rng.uniform(-2.0, 3.0, (1, 4, n))
    beta_tab = rng.uniform(-0.5, 0.5, (1, 4, n))
    l3 = rng.uniform(1.0, 3.0, (1, n))
    u_max = np.array([[np.inf, 2.0, 0.5]])
    state = x0[None].copy()
    out_state = np.zeros((1, nsteps // every + 1, n, 4))
    out_vu = np.zeros((1, nsteps // every + 1, n, 2))
    inputs = kernels.InputTable(starts, v_tab, beta_tab, l3, u_max)
    kernels.open_loop_segment(state, kernels.Segment(0, nsteps, h, every), inputs, out_state, out_vu)
    x = x0.copy()
    for g in range(nsteps):
        r = np.searchsorted(starts[0], g, side="right") - 1
        v = v_tab[0, r]
        u = carmodel.open_loop_steer_rate(x[:, 3], beta_tab[0, r], h, u_max[0])
        if g % every == 0:
            np.testing.assert_allclose(out_state[0, g // every], x, rtol=0, atol=1e-13)
            np.testing.assert_allclose(out_vu[0, g // every], np.column_stack([v, u]), rtol=0, atol=1e-12)

        def f(y: np.ndarray, v: np.ndarray = v, u: np.ndarray = u) -> np.ndarray:
            return carmodel.pose_rate(y, v, u, l3[0])

        k1 = f(x)
        k2 = f(x + 0.5 * h * k1)
        k3 = f(x + 0.5 * h * k2)
        k4 = f(x + h * k3)
        x = x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    np.testing.assert_allclose(state[0], x, rtol=0, atol=1e-12)
    # nsteps = 0 records the state reached (the last row), as the backend's final call does.
    kernels.open_loop_segment(state, kernels.Segment(nsteps, 0, h, every), inputs, out_state, out_vu)
    np.testing.assert_array_equal(out_state[0, -1], state[0])
    # The rate-limited robot reached its last target no faster than its max_steer_rate.
    assert np.all(np.abs(np.diff(out_state[0, :, 2, 3])) <= 0.5 * h * every + 1e-12)


def test_kinematic_open_loop_drives_the_circle_of_radius_l3_over_tan_beta() -> None:
    """Constant speed and steering from β0 = β: the rear axle on the circle of radius l3/tan β, in
    closed form θ(t) = θ0 + v sin β t, x = x0 + R (sin θ − sin θ0), y = y0 − R (cos θ − cos θ0)."""
    beta, speed = 0.2, 5.0
    tab = table({"t": 0.0, "speed": speed, "steer": beta}, n=1, duration=10.0)
    tab["robots"][0]["pose"] = [1.0, -2.0, 0.4, beta]
    r = runner.simulate(scenario.from_table(tab))
    v = speed / L3
    theta = 0.4 + v * math.sin(beta) * r.t
    radius = L3 / math.tan(beta)
    x = 1.0 + radius * (np.sin(theta) - math.sin(0.4))
    y = -2.0 - radius * (np.cos(theta) - math.cos(0.4))
    np.testing.assert_allclose(r.pose[:, 0, 0], x, atol=1e-9)
    np.testing.assert_allclose(r.pose[:, 0, 1], y, atol=1e-9)
    np.testing.assert_allclose(r.pose[:, 0, 2], theta, atol=1e-12)
    np.testing.assert_allclose(r.steer_state[:, 0], beta, atol=0)
    np.testing.assert_allclose(r.control[:, 0], [[v, 0.0]] * len(r.t), atol=0)
    assert np.isnan(r.ref).all() and np.isnan(r.alpha_ref).all()


def test_a_kinematic_batch_equals_its_single_runs() -> None:
    base = table({"t": 0.0, "speed": 2.0, "steer": 0.0}, {"t": 0.5, "speed": 3.0, "steer": 0.25})
    other = table(
        {"t": 0.0, "speed": 1.0, "steer": -0.1},
        {"t": 0.3, "speed": -1.0, "steer": 0.1, "robot": 1},
        {"t": 0.7, "speed": 4.0, "steer": 0.05},
        {"t": 1.1, "speed": 2.0, "steer": 0.2},
    )
    other["vehicle"]["max_steer_rate"] = 0.5
    scs = [scenario.from_table(t) for t in (base, other)]
    batch = kinematic.simulate_batch(scs)
    for sc, r in zip(scs, batch, strict=True):
        single = kinematic.simulate(sc).arrays()
        assert single.keys() == r.arrays().keys()
        for name, a in r.arrays().items():
            np.testing.assert_array_equal(a, single[name], err_msg=name)
    # The rate limit: β of `other` reaches 0.2 rad from -0.1 no faster than 0.5 rad/s.
    assert np.abs(np.diff(batch[1].steer_state[:, 1])).max() <= 0.5 * 0.01 + 1e-12


def test_metrics_of_an_open_loop_run_claim_no_convergence() -> None:
    sc = scenario.from_table(table({"t": 0.0, "speed": 2.0, "steer": 0.1}, duration=1.0))
    m = runner.summarize(sc, runner.simulate(sc), "kinematic")
    assert m["outcome"] == {"converged": None, "settle": None, "reason": metrics.NO_REFERENCE, "robots": {}}
    assert m["convergence_time"] is m["final_error_max"] is m["rms_error_max"] is None
    assert all(r["convergence_time"] is r["final_error"] is r["rms_error"] is None for r in m["robots"])
    assert m["interpretation"]["mode"] == "open_loop" and m["interpretation"]["law"] is None
    assert m["saturated_fraction"] == 0.0 and m["min_distance"]["axle"]["distance"] == pytest.approx(10.0)
    stopped = runner.summarize(sc, runner.simulate(sc), "kinematic", error="stopped")["outcome"]
    assert stopped["converged"] is None and stopped["reason"] == "stopped early"


# -- the physics backend --------------------------------------------------------------------------


def _turning_radius(pose: np.ndarray, t: np.ndarray, after: float) -> float:
    """Path length of the rear axle over its heading change after ``after`` [s]: the mean radius."""
    late = t >= after
    xy, theta = pose[late, 0, :2], pose[late, 0, 2]
    return float(np.linalg.norm(np.diff(xy, axis=0), axis=-1).sum() / abs(theta[-1] - theta[0]))


def test_physics_open_loop_turns_on_l3_over_tan_beta() -> None:
    """A physics run of 2 s at 2 m/s and β = 0.2 rad: the car moves, no MuJoCo warning (physics
    raises on any), and its turning radius is within 0.2 % of l3/tan β once the wheels spun up."""
    from carform_mj.backends import physics

    beta = 0.2
    tab = table({"t": 0.0, "speed": 2.0, "steer": beta}, n=1, duration=2.0)
    tab["robots"][0]["pose"] = [0.0, 0.0, 0.0, beta]
    r = physics.simulate(scenario.from_table(tab))
    travelled = float(np.linalg.norm(r.pose[-1, 0, :2] - r.pose[0, 0, :2]))
    assert travelled > 2.5
    radius = _turning_radius(r.pose, r.t, after=0.5)
    assert radius == pytest.approx(L3 / math.tan(beta), rel=2e-3)  # measured 0.03 %
    assert np.allclose(r.control[:, 0, 0], 2.0 / L3) and np.all(r.steer_state == beta)


def test_physics_batch_of_open_loop_runs_equals_single_runs() -> None:
    """Two open-loop scenarios with other tables in one batch, each bitwise its single run; the
    servo targets follow the rows (a steer step at 0.5 s, robot 2 its own speed from 0.3 s)."""
    from carform_mj.backends import physics

    a = table({"t": 0.0, "speed": 2.0, "steer": 0.0}, {"t": 0.5, "speed": 2.0, "steer": 0.3}, duration=1.0)
    b = table({"t": 0.0, "speed": 1.0, "steer": 0.1}, {"t": 0.3, "speed": 3.0, "steer": -0.2, "robot": 2},
              duration=1.0)  # fmt: skip
    scs = [scenario.from_table(t) for t in (a, b)]
    batch = physics.simulate_batch(scs, nthread=1)
    for sc, r in zip(scs, batch, strict=True):
        single = physics.simulate(sc).arrays()  # records wheel_normal_force too; a batch by default not
        assert set(CORE_FIELDS) < r.arrays().keys() < single.keys()
        for name, arr in r.arrays().items():
            np.testing.assert_array_equal(arr, single[name], err_msg=name)
    ra, rb = batch
    k = round(0.5 / 0.01)
    np.testing.assert_array_equal(ra.extras["steer_target"][k - 1 : k + 2, 0], [0.0, 0.3, 0.3])
    assert ra.control[k, 0, 1] == pytest.approx(0.3 / 0.02)  # u: the target's step over one period
    assert ra.steer_state[k, 0] == 0.0 and ra.steer_state[k + 2, 0] == 0.3  # the ideal β: held target
    np.testing.assert_allclose(rb.control[40:, 1, 0], 3.0 / L3)
    np.testing.assert_allclose(rb.control[40:, 0, 0], 1.0 / L3)


def test_open_loop_servo_step_matches_apply_inputs() -> None:
    """The batched kernel equals :func:`carform_mj.world.apply_inputs` of each simulation (the
    numpy-side reference), on the Ackermann car with a steering-rate limit."""
    import mujoco

    from carform_mj import world

    tab = table({"t": 0.0, "speed": 1.0, "steer": 0.0}, vehicle={"l3": L3, "model": "ackermann",
                                                               "max_steer_rate": 1.0})  # fmt: skip
    sc = scenario.from_table(tab)
    model = world.assemble_scenario(sc)[1]
    data = mujoco.MjData(model)
    world.reset_home(model, data)
    mujoco.mj_step(model, data, nstep=5)
    ix = world.WorldIndex.from_model(model, world.vehicles(sc))
    v, beta, dt = np.array([[0.7, -1.2]]), np.array([[0.4, -0.3]]), 0.02
    ref = mujoco.MjData(model)
    mujoco.mj_copyData(ref, model, data)
    applied_ref = world.apply_inputs(model, ref, ix, v[0], beta[0], dt=dt)
    ctrl, qpos = data.ctrl[None].copy(), data.qpos[None].copy()
    vu, held, target = np.zeros((1, 2, 2)), np.zeros((1, 2)), np.array([[0.05, -0.05]])
    cars = kernels.cars([ix], drive_lead=np.zeros((1, 2)))  # open loop: no drive feedforward
    index = tuple(kernels.mj_index(ix))
    kernels.open_loop_servo_step(np.ones(1, dtype=np.bool_), qpos, ctrl, v, beta, dt, index,
                                 tuple(cars), vu, held, target)  # fmt: skip
    np.testing.assert_array_equal(ctrl[0], ref.ctrl)
    np.testing.assert_array_equal(vu[0, :, 0], applied_ref[:, 0])
    np.testing.assert_array_equal(target[0], applied_ref[:, 1])
    np.testing.assert_array_equal(held[0], [0.05, -0.05])
    np.testing.assert_allclose(vu[0, :, 1], (applied_ref[:, 1] - [0.05, -0.05]) / dt, rtol=1e-15)
