"""Collision avoidance: the repulsive field on α, the chassis distance metric, the crossing scenarios."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from numpy.testing import assert_allclose

from carform_mj import carmodel, control, kernels, metrics, rollout, runner, scenario
from carform_mj.kernels import CompiledLaw

FIELD = control.Avoidance(radius=10.0, safety=4.0, gain=30.0, swirl=-0.3, max_rate=40.0)


# -- the field ------------------------------------------------------------------------------------


def numeric_gradient(alpha: np.ndarray, i: int, a: control.Avoidance, h: float = 1e-6) -> np.ndarray:
    """Finite-difference ∂/∂α_i of Σ_j V_ij, V = (min(0, (d² − R²)/(d² − r²)))²."""

    def total(x: np.ndarray) -> float:
        out = 0.0
        for j in range(len(x)):
            if j != i:
                d2 = float(np.sum((x[i] - x[j]) ** 2))
                out += min(0.0, (d2 - a.radius**2) / (d2 - a.safety**2)) ** 2
        return out

    grad = np.zeros(2)
    for k in range(2):
        up, down = alpha.copy(), alpha.copy()
        up[i, k] += h
        down[i, k] -= h
        grad[k] = (total(up) - total(down)) / (2 * h)
    return grad


def test_field_is_minus_gain_times_the_gradient_of_the_avoidance_function():
    a = dataclasses.replace(FIELD, swirl=0.0, max_rate=1e9)
    alpha = np.array([[0.0, 0.0], [6.0, 1.0], [-2.0, 7.5], [30.0, 30.0]])
    rate = control.avoidance_alpha_rate(alpha, a)
    for i in range(3):
        assert_allclose(rate[i], -a.gain * numeric_gradient(alpha, i, a), rtol=1e-5, atol=1e-9)
    assert np.array_equal(rate[3], [0.0, 0.0])  # nobody within R


def test_field_is_zero_outside_the_radius_and_continuous_at_it():
    for d in (10.0, 10.5, 50.0):
        rate = control.avoidance_alpha_rate(np.array([[0.0, 0.0], [d, 0.0]]), FIELD)
        assert np.array_equal(rate, np.zeros((2, 2)))
    just_inside = control.avoidance_alpha_rate(np.array([[0.0, 0.0], [10.0 - 1e-7, 0.0]]), FIELD)
    assert np.abs(just_inside).max() < 1e-6  # C¹ potential: the field vanishes at d = R


def test_field_pushes_apart_turned_by_the_swirl_and_bounded():
    pair = np.array([[0.0, 0.0], [5.0, 0.0]])
    rate = control.avoidance_alpha_rate(pair, dataclasses.replace(FIELD, swirl=0.0))
    assert rate[0, 0] < 0 < rate[1, 0] and rate[0, 1] == 0.0  # away from each other, along the line
    turned = control.avoidance_alpha_rate(np.array([[0.0, 0.0], [5.0, 0.0]]), FIELD)
    assert math.atan2(turned[1, 1], turned[1, 0]) == pytest.approx(FIELD.swirl)
    assert_allclose(np.linalg.norm(turned, axis=1), np.linalg.norm(rate, axis=1), rtol=1e-12)
    inside = control.avoidance_alpha_rate(np.array([[0.0, 0.0], [1.0, 0.0]]), FIELD)  # d < safety
    assert_allclose(np.linalg.norm(inside, axis=1), FIELD.max_rate, rtol=1e-12)
    assert inside[1, 0] > 0  # still away


def test_sensing_radius_limits_whom_a_robot_avoids():
    short = dataclasses.replace(FIELD, sensing_radius=5.0)
    alpha = np.array([[0.0, 0.0], [7.0, 0.0]])
    assert np.array_equal(control.avoidance_alpha_rate(alpha, short), np.zeros((2, 2)))
    assert np.abs(control.avoidance_alpha_rate(alpha, FIELD)).max() > 0


def test_avoidance_parameters_are_validated():
    with pytest.raises(ValueError, match="safety < radius"):
        control.Avoidance(radius=4.0, safety=5.0, gain=1.0)
    base = scenario.load("head_on_swap").table
    with pytest.raises(ValueError, match=r"^avoidance\.safety: must be below radius"):
        scenario.from_table({**base, "avoidance": {**base["avoidance"], "safety": 20.0}})
    with pytest.raises(ValueError, match=r"^avoidance\.gian"):
        scenario.from_table({**base, "avoidance": {**base["avoidance"], "gian": 1.0}})
    with pytest.raises(ValueError, match=r"^avoidance\.gain: missing"):
        scenario.from_table({**base, "avoidance": {"radius": 10.0, "safety": 4.0}})
    with pytest.raises(ValueError, match=r"^avoidance\.swirl: must be within"):
        scenario.from_table({**base, "avoidance": {**base["avoidance"], "swirl": -2.0}})
    with pytest.raises(ValueError, match=r"^avoidance\.filter"):
        scenario.from_table({**base, "avoidance": {**base["avoidance"], "filter": "qp"}})
    cbf_only = scenario.from_table({**base, "avoidance": {"radius": 10.0, "safety": 4.0, "filter": "cbf"}})
    assert cbf_only.avoidance.gain == 0.0 and cbf_only.avoidance.filter == "cbf"


@pytest.mark.parametrize("mode", ["formation", "marching"])
def test_compiled_field_equals_the_numpy_reference(mode):
    rng = np.random.default_rng(11)
    sc = scenario.load("paper_marching_saturated" if mode == "marching" else "formation_wedge")
    ctrl = dataclasses.replace(sc.controller(), avoidance=FIELD)
    law = CompiledLaw(ctrl)
    n = ctrl.num_robots
    active = 0
    for _ in range(50):
        pose = np.column_stack((rng.uniform(-8, 8, (n, 2)), rng.uniform(-np.pi, np.pi, n),
                                rng.uniform(-0.3, 0.3, n)))  # fmt: skip
        steer = pose[:, 3].copy()
        m, m_dot = rng.uniform(-5, 5, 2), rng.uniform(-1, 1, 2)
        alpha = carmodel.alpha(pose, ctrl.l3, ctrl.e)
        v, u = ctrl.command(pose, steer, m, m_dot, alpha)
        got = law.command(pose, steer, m, m_dot, alpha)
        assert_allclose(got[:, 0], v, rtol=1e-12, atol=1e-12)
        assert_allclose(got[:, 1], u, rtol=1e-12, atol=1e-12)
        active += int(np.abs(control.avoidance_alpha_rate(alpha, FIELD)).max() > 0)
    assert active > 10  # the field was exercised


def test_a_field_nobody_enters_leaves_the_rollout_bitwise_unchanged():
    # The paper's Sim 1 never brings two α within 0.8 m: the linear-region closed-form results
    # (tests/test_kinematic_backend.py) then hold with avoidance configured too.
    plain = scenario.load("paper_marching").replace(duration=20.0)
    r0 = runner.simulate(plain)
    assert metrics.compute(r0, tol=0.1)["min_distance"]["alpha"]["distance"] > 0.8
    field = plain.replace(avoidance={"radius": 0.8, "safety": 0.5, "gain": 5.0})
    r1 = runner.simulate(field)
    assert np.array_equal(r0.pose, r1.pose) and np.array_equal(r0.control, r1.control)


# -- chassis distance -----------------------------------------------------------------------------


def test_chassis_distance_closed_form():
    shape = np.array([[1.0, 2.0, 1.0], [1.0, 2.0, 1.0]])  # centre 1 m ahead, 4 m x 2 m
    # Side by side, both heading +x, 5 m apart between rear axles in y: 5 − 2·1 = 3 m gap.
    pose = np.array([[[0.0, 0.0, 0.0, 0.0], [0.0, 5.0, 0.0, 0.0]]])
    d, pair = rollout.chassis_distance(pose, shape)
    assert d[0] == pytest.approx(3.0, abs=1e-12) and pair[0].tolist() == [0, 1]
    # Nose to nose along x: fronts at x = 3 and x = 10 − 3 = 7.
    pose = np.array([[[0.0, 0.0, 0.0, 0.0], [10.0, 0.0, math.pi, 0.0]]])
    assert rollout.chassis_distance(pose, shape)[0][0] == pytest.approx(4.0, abs=1e-12)
    # Corner to corner at 45°: the second box turned 90° about its rear axle at (6, 4).
    pose = np.array([[[0.0, 0.0, 0.0, 0.0], [7.0, 6.0, math.pi / 2, 0.0]]])
    corners = carmodel.footprint_corners(pose[0], shape)
    gap = corners[1][:, None, :] - corners[0][None, :, :]
    assert rollout.chassis_distance(pose, shape)[0][0] <= np.linalg.norm(gap, axis=-1).min() + 1e-12
    # Overlapping: 0.
    pose = np.array([[[0.0, 0.0, 0.0, 0.0], [1.0, 0.5, 0.3, 0.0]]])
    assert rollout.chassis_distance(pose, shape)[0][0] == 0.0


def test_chassis_distance_matches_brute_force_on_random_groups():
    rng = np.random.default_rng(3)
    n = 6
    shape = carmodel.footprint(np.full(n, 1.5), np.full(n, 3.0), np.full(n, 0.35))
    pose = np.concatenate((rng.uniform(-15, 15, (40, n, 2)), rng.uniform(-np.pi, np.pi, (40, n, 1)),
                           np.zeros((40, n, 1))), axis=-1)  # fmt: skip
    d, pair = rollout.chassis_distance(pose, shape)
    corners = carmodel.footprint_corners(pose, shape)
    for t in range(40):
        best = np.inf
        for i in range(n):
            for j in range(i + 1, n):
                best = min(best, kernels.quad_distance(corners[t, i], corners[t, j]))
        assert d[t] == best
        assert kernels.quad_distance(corners[t, pair[t, 0]], corners[t, pair[t, 1]]) == d[t]


def test_footprint_is_the_models_collision_box():
    from carform_mj import world

    sc = scenario.load("formation_wedge")
    w = world.World.from_scenario(sc)
    g = w.index.chassis_geom
    shape = carmodel.footprint(*(sc.vehicle_array(k) for k in ("l1", "l3", "wheel_radius")))
    assert_allclose(w.model.geom_pos[g, 0], shape[:, 0], atol=1e-12)
    assert_allclose(w.model.geom_size[g, :2], shape[:, 1:], atol=1e-12)


# -- the crossing scenarios, both backends ------------------------------------------------------------


@pytest.fixture(scope="module")
def head_on() -> scenario.Scenario:
    return scenario.load("head_on_swap").replace(duration=20.0)


@pytest.mark.parametrize("backend", ["kinematic", "physics"])
def test_head_on_plain_law_collides_and_the_field_keeps_the_safety_distance(head_on, backend):
    plain = runner.simulate(head_on.without_avoidance(), backend)
    avoid = runner.simulate(head_on, backend)
    m0, m1 = metrics.compute(plain, tol=0.1), metrics.compute(avoid, tol=0.1)
    assert m0["min_distance"]["chassis"]["distance"] == 0.0
    assert m1["min_distance"]["alpha"]["distance"] > head_on.avoidance.safety
    assert m1["min_distance"]["chassis"]["distance"] > 2.0
    assert m1["convergence_time"] is not None and m1["final_error_max"] < 0.1
    if backend == "physics":
        assert plain.extras["car_contacts"].sum() > 0
        assert avoid.extras["car_contacts"].sum() == 0


# -- the CBF safety filter --------------------------------------------------------------------------

CBF = control.Avoidance(radius=12.0, safety=5.0, gain=0.0, filter="cbf", cbf_rate=1.5)


def test_qp_solver_is_the_optimum_of_the_quadratic_program():
    from scipy.optimize import minimize

    rng = np.random.default_rng(2)
    checked = 0
    for _ in range(300):
        m = int(rng.integers(1, 6))
        cons = np.column_stack((rng.normal(size=(m, 2)), rng.normal(size=m) - 0.5))
        u = rng.normal(size=2) * 3
        got = np.array(control.qp2(u[0], u[1], cons))
        ref = minimize(lambda x, u=u: np.sum((x - u) ** 2), np.zeros(2), method="SLSQP",
                       constraints=[{"type": "ineq", "fun": lambda x, c=c: c[:2] @ x - c[2]} for c in cons],
                       options={"ftol": 1e-14, "maxiter": 500})  # fmt: skip
        feasible = ref.success and (cons[:, :2] @ ref.x - cons[:, 2]).min() > -1e-9
        if not feasible:
            continue
        assert (cons[:, :2] @ got - cons[:, 2]).min() > -1e-9  # feasible
        assert np.sum((got - u) ** 2) <= np.sum((ref.x - u) ** 2) + 1e-7  # and optimal
        checked += 1
        # the compiled solver: the same candidates in the same order
        assert np.array_equal(got, np.array(kernels.qp2(u[0], u[1], cons)))
    assert checked > 200


def test_filter_leaves_safe_rates_alone_and_stops_an_approach():
    alpha = np.array([[0.0, 0.0], [8.0, 0.0]])
    away = np.array([[-1.0, 0.0], [1.0, 0.0]])
    assert np.array_equal(control.cbf_filter(alpha, away, CBF), away)
    toward = np.array([[10.0, 2.0], [-10.0, 0.0]])
    out = control.cbf_filter(alpha, toward, CBF)
    h = 64.0 - 25.0
    # robot 1's half of ḣ ≥ −γh: 2(α_1 − α_2)·x ≥ −γh/2, active, and the tangential part kept
    assert 2 * (alpha[0] - alpha[1]) @ out[0] == pytest.approx(-0.5 * CBF.cbf_rate * h)
    assert out[0, 1] == pytest.approx(2.0)


@pytest.mark.parametrize("mode", ["formation", "marching"])
def test_compiled_filter_equals_the_numpy_reference(mode):
    rng = np.random.default_rng(12)
    sc = scenario.load("paper_marching_saturated" if mode == "marching" else "formation_wedge")
    for avoidance in (CBF, dataclasses.replace(FIELD, filter="cbf", cbf_rate=0.7)):
        ctrl = dataclasses.replace(sc.controller(), avoidance=avoidance)
        law = CompiledLaw(ctrl)
        n = ctrl.num_robots
        for _ in range(30):
            pose = np.column_stack((rng.uniform(-9, 9, (n, 2)), rng.uniform(-np.pi, np.pi, n),
                                    rng.uniform(-0.3, 0.3, n)))  # fmt: skip
            m, m_dot = rng.uniform(-5, 5, 2), rng.uniform(-1, 1, 2)
            alpha = carmodel.alpha(pose, ctrl.l3, ctrl.e)
            v, u = ctrl.command(pose, pose[:, 3], m, m_dot, alpha)
            got = law.command(pose, pose[:, 3], m, m_dot, alpha)
            assert_allclose(got[:, 0], v, rtol=1e-12, atol=1e-12)
            assert_allclose(got[:, 1], u, rtol=1e-12, atol=1e-12)


def test_filter_keeps_the_safety_distance_when_inputs_do_not_saturate():
    # head_on_swap without speed or steering limits: α is then a single integrator of the filtered
    # rate, and h = d² − r² ≥ 0 is forward invariant up to the RK4 step.
    t = scenario.load("head_on_swap").table
    table = {**t, "duration": 20.0, "vehicle": {"model": "tricycle"},
             "avoidance": {"radius": 14.0, "safety": 6.0, "filter": "cbf"}}  # fmt: skip
    sc = scenario.from_table(table)
    r = runner.simulate(sc)
    d = np.linalg.norm(r.alpha[:, 0] - r.alpha[:, 1], axis=-1)
    assert d.min() > 6.0 - 1e-6
    assert metrics.compute(r, tol=0.1)["min_distance"]["chassis"]["distance"] > 0
    plain = runner.simulate(sc.without_avoidance())  # the constraint mattered: the plain law passes through
    assert np.linalg.norm(plain.alpha[:, 0] - plain.alpha[:, 1], axis=-1).min() < 1.0
