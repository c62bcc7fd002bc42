"""The saturation-aware law (docs/laws.md): what it keeps of the paper's law, what it adds, and the
outcome and feasibility reports it is measured with."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from numpy.testing import assert_allclose
from scipy.linalg import expm

from carform_mj import (
    carmodel,
    control,
    feasibility,
    graph,
    kernels,
    marching_groups,
    metrics,
    scenario,
    sweep,
    vehicle,
    world,
)
from carform_mj.backends import kinematic, physics
from carform_mj.control import Controller
from carform_mj.rollout import Rollout

SIGMA = (0.05, 0.05, 0.01)  # [m, m, rad] the perturbation of the robust counts


def perturbed(sc: scenario.Scenario, n: int, seed: int = 0, **changes) -> list[scenario.Scenario]:
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        poses = sc.poses.copy()
        poses[:, :3] += rng.normal(0.0, SIGMA, (sc.num_robots, 3))
        robots = [{**r, "pose": p.tolist()} for r, p in zip(sc.table["robots"], poses, strict=True)]
        out.append(sc.replace(robots=robots, **changes))
    return out


def with_law(sc: scenario.Scenario, law: str) -> scenario.Scenario:
    return sc.replace(control={**sc.table["control"], "law": law})


# -- the linear region: the paper's law exactly ---------------------------------------------------


def test_in_the_linear_region_the_command_is_the_paper_laws():
    """Small errors, steering inside its range, α̇ within every bound: the same (v, u) to 1e-12."""
    rng = np.random.default_rng(4)
    g = graph.FormationGraph.from_shape(4, graph.ring(4), graph.polygon(4, 8.0))
    common = dict(graph=g, mode="marching", k=1.5, ks=8.0, leader=2, l3=np.full(4, 3.0), e=np.full(4, 0.5),
                  steer_limit=np.full(4, 0.6), v_max=np.full(4, 4.0), u_max=np.full(4, 3.0))  # fmt: skip
    paper = Controller(**common)
    aware = Controller(**common, law="saturation_aware", lateral_accel=np.full(4, 3.4))
    compiled = {law: kernels.CompiledLaw(c) for law, c in (("paper", paper), ("aware", aware))}
    checked = 0
    for _ in range(200):
        pose = np.column_stack((rng.uniform(-20, 20, (4, 2)), rng.uniform(-np.pi, np.pi, 4),
                                rng.uniform(-0.2, 0.2, 4)))  # fmt: skip
        alpha = carmodel.alpha(pose, 3.0, 0.5)
        m = alpha[2] + rng.normal(0, 0.05, 2)
        # The neighbours' α near their slots: the consensus errors are a few cm.
        shape = g.shape()
        alpha = alpha[2] + (shape - shape[2]) + rng.normal(0, 0.05, (4, 2))
        m_dot = rng.uniform(-0.5, 0.5, 2)
        steer = pose[:, 3].copy()
        v_p, u_p = paper.command(pose, steer, m, m_dot, alpha)
        v_a, u_a = aware.command(pose, steer, m, m_dot, alpha)
        rate = paper.alpha_rate(alpha, m, m_dot)
        bound = control.speed_bound(aware.l3, np.sin(pose[:, 3]), aware.v_max, aware.lateral_accel)
        inside = (np.hypot(*rate.T) < bound - np.hypot(*m_dot)).all() and (np.abs(u_p) < 3.0).all()
        if not inside:
            continue
        checked += 1
        assert_allclose(v_a, v_p, rtol=1e-12, atol=1e-12)
        assert_allclose(u_a, u_p, rtol=1e-12, atol=1e-12)
        got = [compiled[law].command(pose, steer, m, m_dot, alpha) for law in ("paper", "aware")]
        assert_allclose(got[1], got[0], rtol=1e-12, atol=1e-12)
    assert checked > 50


def test_without_a_field_only_the_grip_bounds_the_alpha_rate():
    """Item 1 without avoidance: the paper's α̇ is scaled down to the grip bound
    ``l3·sqrt(a_lat / (l3·|sin β|))`` only. Over the speed bound alone nothing is scaled: with the
    steering inside its range the command is the paper's, whose v the speed limit clips."""
    rng = np.random.default_rng(7)
    g = graph.FormationGraph.from_shape(3, graph.complete(3), graph.polygon(3, 8.0))
    common = dict(graph=g, mode="marching", k=2.0, ks=8.0, leader=0, l3=np.full(3, 3.0), e=np.full(3, 0.5),
                  steer_limit=np.full(3, 0.6), v_max=np.full(3, 2.0), u_max=np.full(3, np.inf))  # fmt: skip
    paper = Controller(**common)
    ideal = Controller(**common, law="saturation_aware")  # no lateral bound: the kinematic backend's
    gripped = Controller(**common, law="saturation_aware", lateral_accel=np.full(3, 2.0))
    scaled = 0
    for _ in range(100):
        pose = np.column_stack((rng.uniform(-30, 30, (3, 2)), rng.uniform(-np.pi, np.pi, 3),
                                rng.uniform(-0.5, 0.5, 3)))  # fmt: skip
        alpha = carmodel.alpha(pose, 3.0, 0.5)
        m, m_dot = rng.uniform(-30, 30, 2), rng.uniform(-3, 3, 2)
        rate = paper.alpha_rate(alpha, m, m_dot)
        assert (np.hypot(*rate.T) > 3.0 * 2.0).any()  # errors of metres: α̇ over l3·v_max
        assert_allclose(ideal.aware_alpha_rate(alpha, pose, m, m_dot), rate, rtol=0, atol=1e-12)
        steer = pose[:, 3].copy()  # inside the ±0.6 range: no hold
        for got, want in zip(ideal.command(pose, steer, m, m_dot, alpha),
                             paper.command(pose, steer, m, m_dot, alpha), strict=True):  # fmt: skip
            assert_allclose(got, want, rtol=0, atol=1e-12)
        grip = 3.0 * np.sqrt(2.0 / (3.0 * np.abs(np.sin(pose[:, 3]))))
        norm = np.hypot(*rate.T)
        want = rate * np.minimum(1.0, grip / norm)[:, None]
        assert_allclose(gripped.aware_alpha_rate(alpha, pose, m, m_dot), want, rtol=1e-12, atol=1e-12)
        scaled += int((norm > grip).sum())
    assert scaled > 30


@pytest.mark.slow
def test_on_random_formations_the_new_law_converges_more_often():
    """docs/laws.md, "Not a global result": over the first 80 draws of ``marching_groups.random_marching``
    (kinematic, 120 s) the saturation-aware law converges in more than the paper's law (74 and 67
    when written). Not a superset: 2 converge only with the paper's law, which no test asserts."""
    scenarios = [scenario.from_table(marching_groups.random_marching(seed)) for seed in range(80)]
    converged = {}
    for law in ("paper", "saturation_aware"):
        runs = [kinematic.simulate(with_law(sc, law)) for sc in scenarios]
        converged[law] = np.array([metrics.compute(r, tol=0.1)["outcome"]["converged"] for r in runs])
    only_paper = np.flatnonzero(converged["paper"] & ~converged["saturation_aware"]).tolist()
    assert converged["saturation_aware"].sum() > converged["paper"].sum(), only_paper


def test_in_the_linear_region_the_error_decays_as_expm():
    """From near the formation, aligned with ṁ: e(t) = expm(−k(L+E)t)·e(0), as for the paper's law."""
    base = scenario.load("paper_marching_saturated")
    sc = base.replace(duration=8.0, vehicle={**base.table["vehicle"], "max_speed": 14.0,
                                               "max_lateral_accel": 3.4})  # fmt: skip
    d = sc.graph.relative_to(sc.control.leader)
    t0_vel = sc.trajectory.velocity(np.zeros(1))[0]
    heading = math.atan2(t0_vel[1], t0_vel[0])
    m0 = sc.trajectory.position(np.zeros(1))[0]
    rng = np.random.default_rng(0)
    alpha0 = m0 + d + rng.normal(0, 0.3, d.shape)  # 30 cm off its slot
    ahead = 3.0 + 0.5
    poses = np.column_stack((alpha0 - ahead * np.array([math.cos(heading), math.sin(heading)]),
                             np.full(3, heading), np.zeros(3)))  # fmt: skip
    robots = [{**r, "pose": p.tolist()} for r, p in zip(sc.table["robots"], poses, strict=True)]
    results = {}
    for law in ("paper", "saturation_aware"):
        results[law] = kinematic.simulate(with_law(sc.replace(robots=robots), law))
    assert_allclose(results["saturation_aware"].pose, results["paper"].pose, rtol=0, atol=1e-12)
    r = results["saturation_aware"]
    assert not r.saturated.any()
    lead = sc.control.leader
    m_mat = sc.graph.laplacian() + np.diag(np.eye(3)[lead])
    for k in (100, 300, 800):
        expected = expm(-sc.control.k * m_mat * r.t[k]) @ r.error[0]
        assert_allclose(r.error[k], expected, atol=2e-3)


# -- what it adds ---------------------------------------------------------------------------------


def test_sim2_in_physics_converges_from_perturbed_starts():
    """The paper's law stalls from most perturbed starts (docs/physics.md); the new law does not."""
    sc = scenario.load("paper_marching_saturated").replace(duration=120.0)
    starts = perturbed(sc, 4)
    aware = physics.simulate_batch([with_law(s, "saturation_aware") for s in starts], nthread=2)
    outcomes = [metrics.compute(r, tol=0.1)["outcome"] for r in aware]
    assert all(o["converged"] for o in outcomes), outcomes


def test_the_commanded_steering_angle_keeps_the_servo_lag_out_of_the_loop():
    """The saturation-aware law's default feedback: A and α at the servo's target. With the measured
    wheel angle the α loop closes through the steering servo's lag and leaves a steady error."""
    sc = scenario.load("paper_marching_saturated")
    assert with_law(sc, "saturation_aware").controller().steer_feedback == "commanded"
    assert sc.controller().steer_feedback == "physical"  # the paper's law keeps the measured angle
    sc = with_law(sc, "saturation_aware").replace(  # a node of basin_sim2_physics: b* = 7π/32
        duration=150.0,
        vehicle={**sc.table["vehicle"], "steer_limit": 7 * np.pi / 32},
        trajectory={**sc.table["trajectory"], "omega": 0.148},
    )
    late = {}
    for feedback in ("commanded", "physical"):
        r = physics.simulate(sc.replace(control={**sc.table["control"], "steer_feedback": feedback}))
        late[feedback] = np.linalg.norm(r.error[r.t > 80.0], axis=-1).max()
    assert late["commanded"] < 0.1 < late["physical"], late


def test_a_car_without_steer_limit_keeps_its_mechanical_range_in_physics():
    sc = scenario.load("paper_marching").replace(duration=20.0)
    r = physics.simulate(sc)
    stop = np.pi / 3
    assert_allclose(r.steer_limit, stop)
    assert np.abs(r.pose[..., 3]).max() <= stop + 2e-3  # the stop overshoots by ~1.5 mrad at most
    assert np.isinf(kinematic.simulate(sc.replace(duration=1.0)).steer_limit).all()


def steering_reversals(
    u: np.ndarray, dt: float, *, deadband: float = 0.05, window: float = 10.0
) -> np.ndarray:
    """Per robot, the most sign changes of u (beyond ±deadband [rad/s]) in any ``window`` seconds."""
    out = []
    for column in u.T:
        signs = np.sign(column) * (np.abs(column) > deadband)
        significant = np.flatnonzero(signs)
        flips = significant[1:][np.diff(signs[significant]) != 0] * dt
        out.append(max((np.sum((flips >= t) & (flips < t + window)) for t in flips), default=0))
    return np.array(out)


def test_the_paper_laws_sim2_failure_in_physics_is_a_jam():
    """From a start moved by σ, Sim 2's robots 1 and 3 meet in the saturated transient and, under
    the paper's law, stay chassis against chassis (docs/laws.md: 17 of 20 starts end so); the
    saturation-aware law gets out of the same meeting and converges. One traced start, on the contact
    tyre it was traced with (a chaotic transient: another tyre meets elsewhere)."""
    sc = scenario.load("paper_marching_saturated").replace(duration=60.0, physics={"tyre": "contact"})
    start = perturbed(sc, 2)[1]
    paper, aware = (physics.simulate(with_law(start, law)) for law in ("paper", "saturation_aware"))
    jam = metrics.compute(paper, tol=0.1)
    assert jam["outcome"]["robots"] == {"jammed": [1, 3], "saturated to the end": [2]}
    assert jam["min_distance"]["chassis"]["contact_fraction"] > 0.8
    out = metrics.compute(aware, tol=0.1)
    assert out["outcome"]["converged"] and out["min_distance"]["chassis"]["distance"] == 0.0  # they met too


def test_blocked_escape_kernel_equals_its_reference():
    rng = np.random.default_rng(7)
    n = 400
    v = rng.normal(0.0, 3.0, n)
    measured = v * rng.choice([-0.2, -0.04, -0.06, 0.0, 0.05, 0.5, 1.0], n) + rng.normal(0.0, 0.01, n)
    v_max = rng.uniform(1.0, 5.0, n)
    timer = rng.choice([0.0, 0.5, 0.99, 1.5, -0.01, -1.0, -2.0], n)
    direction = rng.choice([-1.0, 1.0], n)
    # one period before: as fast (pushed back at a steady speed), or slower by a braking drive's change
    along = np.where(v > 0, measured, -measured)
    previous = along - rng.choice([0.0, 0.001, 0.5], n) * v_max * 0.02 * 10
    want = control.blocked_escape(v, measured, v_max, timer, direction, previous, 0.02)
    got = np.array([kernels.blocked_escape(*args, 0.02, *control.ESCAPE)
                    for args in zip(v, measured, v_max, timer, direction, previous,
                                    strict=True)])  # fmt: skip
    for k in range(4):
        np.testing.assert_array_equal(got[:, k], want[k])
    # closed forms: a car pushing at full command without moving backs off after BLOCKED_TIME,
    # for ESCAPE_TIME at ESCAPE_SPEED·v_max against its push, and then follows the law again
    t, d, a, out = np.zeros(1), np.zeros(1), np.zeros(1), []
    for _ in range(200):
        vv, t, d, a = control.blocked_escape(np.array([3.0]), np.array([0.0]), np.array([3.0]), t, d, a, 0.02)
        out.append(vv[0])
    out = np.array(out)
    first = int(np.argmax(out < 0))
    assert abs(first - control.BLOCKED_TIME / 0.02) <= 1  # the timer sums 0.02 s steps
    assert np.all(out[first : first + 99] == -control.ESCAPE_SPEED * 3.0)
    assert out[first + 101] == 3.0 and np.sum(out < 0) <= 2 * 101  # then the law, and blocked again
    # a car that moves is never blocked, and the ideal model moves at its command
    assert control.blocked_escape(np.array([3.0]), np.array([3.0]), np.array([3.0]), np.array([0.9]),
                                  np.array([1.0]), np.array([3.0]), 0.02)[1][0] == 0.0  # fmt: skip


def test_a_car_pushed_backwards_is_blocked():
    """Two cars meet head-on and one pushes the other backwards at a steady 0.7 m/s: the pushed car
    moves against its full command without slowing as a brake would, so it counts as blocked and
    backs off after BLOCKED_TIME (before, "braking" let it push on to the end)."""
    v_max, dt = 14.0 / 3.0, 0.02
    t, d, a = np.zeros(1), np.zeros(1), np.zeros(1)
    out = []
    for _ in range(100):
        pushed = np.array([-0.7 / 3.0])  # [1/s]: 0.7 m/s backwards on the 3 m wheelbase
        v, t, d, a = control.blocked_escape(np.array([v_max]), pushed, np.array([v_max]), t, d, a, dt)
        out.append(v[0])
    first = int(np.argmax(np.array(out) < 0))
    assert 0 < first and abs(first - control.BLOCKED_TIME / dt) <= 2


def test_a_full_speed_reversal_is_not_a_block():
    """Commanded from +v_max to −v_max, the MuJoCo car's 2.38 m/s² motor takes 2·0.1·14 / 2.38 =
    1.18 s to pass through a tenth of the command. Moving against the command counts only within
    half that band or while the car does not slow down as a braking drive does, so the timer stays
    under BLOCKED_TIME and the law is left alone."""
    l3, v_max, accel, dt = 3.0, 14.0 / 3.0, 2.38, 0.02
    t, d, a = np.zeros(1), np.zeros(1), np.zeros(1)
    speed, longest = v_max, 0.0
    for _ in range(int(2 * v_max * l3 / accel / dt) + 50):
        v, t, d, a = control.blocked_escape(np.array([-v_max]), np.array([speed]), np.array([v_max]), t, d, a,
                                            dt)  # fmt: skip
        assert v[0] == -v_max  # never backs off
        longest = max(longest, t[0])
        speed = max(speed - accel * dt / l3, -v_max)
    assert 0.5 < longest < control.BLOCKED_TIME  # it counted, but not long enough


def test_the_escape_gets_two_jammed_cars_out_of_the_corner(monkeypatch):
    """b* = 11π/32, ω = 0.013 rad/s (the basin's corner): robots 1 and 3 meet at ~4.5 s. Without
    the escape they push into each other to the end; with it they back off and converge. One traced
    start, on the contact tyre it was traced with, and without the braking bound of the feedback
    (with it these cars no longer jam: the escape is tested on a law that needs it)."""
    sc = scenario.load("paper_marching_saturated").replace(duration=150.0, physics={"tyre": "contact"})
    sc = sc.replace(vehicle={**sc.table["vehicle"], "steer_limit": 11 * math.pi / 32},
                    trajectory={**sc.table["trajectory"], "omega": 0.01308996938995747})  # fmt: skip
    start = with_law(perturbed(sc, 1, seed=3)[0], "saturation_aware")
    physical = physics.physical_controller

    def unbraked(scenario_, index, escape=control.ESCAPE):
        return dataclasses.replace(physical(scenario_, index), brake_accel=np.inf, escape=escape)

    monkeypatch.setattr(physics, "physical_controller", unbraked)
    out = metrics.compute(physics.simulate(start), tol=0.1)
    assert out["outcome"]["converged"], out["outcome"]
    without = (*control.ESCAPE[:2], math.inf, *control.ESCAPE[3:])
    monkeypatch.setattr(physics, "physical_controller", lambda s, i: unbraked(s, i, without))
    jam = metrics.compute(physics.simulate(start), tol=0.1)
    assert jam["outcome"]["reason"] == "jammed", jam["outcome"]


def test_the_shaped_field_does_not_chatter_and_keeps_the_cars_apart():
    """swap_square in physics: the paper's law reverses u ~60 times per robot in 10 s; ≤ 5 now."""
    sc = scenario.load("swap_square").replace(duration=40.0)
    starts = perturbed(sc, 2)
    # One batch per law: a batch shares the steering feedback, and the two laws' defaults differ.
    paper = physics.simulate_batch(starts, nthread=2)
    aware = physics.simulate_batch([with_law(s, "saturation_aware") for s in starts], nthread=2)
    for r in aware:
        assert steering_reversals(r.control[..., 1], r.t[1] - r.t[0]).max() <= 5
        assert r.extras["chassis_distance"].min() > 0.0
        assert metrics.compute(r, tol=0.1)["outcome"]["converged"]
    assert min(steering_reversals(r.control[..., 1], r.t[1] - r.t[0]).max() for r in paper) > 20


# -- outcome and feasibility ----------------------------------------------------------------------


def _rollout(pose: np.ndarray, err: np.ndarray, state: np.ndarray, limit: float) -> Rollout:
    t_len, n = pose.shape[:2]
    alpha = np.zeros((t_len, n, 2))
    return Rollout(t=np.arange(t_len) * 0.1, pose=pose, alpha=alpha + err, control=np.zeros((t_len, n, 2)),
                   ref=np.zeros((t_len, 2)), alpha_ref=alpha, steer_state=state,
                   steer_limit=np.full(n, limit))  # fmt: skip


def test_outcome_names_why_a_run_did_not_converge():
    t_len = 300  # 30 s
    pose = np.zeros((t_len, 4, 4))
    pose[:, 1, 0] = np.linspace(0, 60, t_len)  # robot 2 drives on
    pose[:, 2, 0] = np.linspace(0, 60, t_len)  # robot 3 drives on, saturated
    pose[:, 3, 0] = np.linspace(0, 60, t_len)  # robot 4 converges
    err = np.zeros((t_len, 4, 2))
    err[:, :3, 0] = 5.0
    err[: t_len // 2, 3, 0] = 5.0
    state = np.zeros((t_len, 4))
    state[:, 2] = 0.5
    r = _rollout(pose, err, state, 0.4)
    o = metrics.compute(r, tol=0.1)["outcome"]
    assert o == {"converged": False, "settle": 10.0, "reason": "stall",
                 "robots": {"stall": [1], "saturated to the end": [3], "error above tol": [2]}}  # fmt: skip
    err[:] = 0.0
    assert metrics.compute(_rollout(pose, err, state, 0.4), tol=0.1)["outcome"]["converged"]


def test_outcome_names_a_jam_before_a_stall():
    """A car held against another (physics: MuJoCo reports car-car contacts, and the pair's
    footprints overlap) is jammed, not stalled; cars whose footprints overlap without a contact
    (the kinematic ones pass through each other) are not."""
    t_len = 300  # 30 s
    pose = np.zeros((t_len, 3, 4))
    pose[:, 2, 0] = np.linspace(0, 60, t_len)  # robot 3 drives on
    err = np.full((t_len, 3, 2), 5.0)
    r = _rollout(pose, err, np.zeros((t_len, 3)), 0.4)
    gap = np.full(t_len, 3.0)
    gap[-80:] = 0.0  # robots 1 and 2 touch for the last 8 s of the 10 s window
    pair = np.tile([0, 1], (t_len, 1))
    contacts = (gap <= 0).astype(np.int64)
    extras = {"chassis_distance": gap, "chassis_pair": pair, "car_contacts": contacts}
    jam = dataclasses.replace(r, extras=extras)
    o = metrics.compute(jam, tol=0.1)["outcome"]
    assert o["reason"] == "jammed" and o["robots"] == {"jammed": [1, 2], "error above tol": [3]}
    ghost = dataclasses.replace(jam, extras={**jam.extras, "car_contacts": np.zeros(t_len, dtype=np.int64)})
    assert metrics.compute(ghost, tol=0.1)["outcome"]["robots"] == {"stall": [1, 2], "error above tol": [3]}
    brief = dataclasses.replace(jam, extras={**jam.extras, "car_contacts": np.roll(contacts, -60)})
    assert metrics.compute(brief, tol=0.1)["outcome"]["reason"] == "stall"  # 4 s of the 10: not a jam


def test_feasibility_of_the_basin_grids():
    """108 kinematic nodes of the 144 are trackable (geometry); in physics 99 by geometry and speed,
    and 90 once the motors' traction limit counts: ω = 0.419 asks 2.63 m/s² of speed change, the
    tricycle's one 400 N·m front motor gives 400 / (480.4 kg · 0.35 m) = 2.38 m/s²."""
    assert [round(feasibility.alpha_turn_radius(3.0, 0.5, k * math.pi / 32), 1) for k in (1, 2, 3)] == [
        30.6, 15.4, 10.3]  # fmt: skip
    assert world.traction_limit(vehicle.Vehicle()) == pytest.approx(400.0 / (480.449 * 0.35), rel=1e-4)
    omega = sweep.replay(sweep.load_spec("basin_sim2_physics"), 4 * 12 + 10)  # b* = 5π/32, ω = 0.419
    f = feasibility.feasibility(omega, mujoco_cars=physics.MUJOCO_CARS)
    assert f.geometry and f.speed and not f.acceleration
    assert f.reference_tangential == pytest.approx(0.5 * 30.0 * 0.41887902**2, rel=0.01)  # a/2·ω² for a = 2b
    for name, backend, count in (("basin_sim2", kinematic, 108), ("basin_sim2_physics", physics, 90)):
        spec = sweep.load_spec(name)
        runs = [sweep.replay(spec, i) for i in range(len(spec))]
        feasible = [feasibility.feasibility(sc, mujoco_cars=backend.MUJOCO_CARS) for sc in runs]
        assert sum(f.feasible for f in feasible) == count
    sim2 = feasibility.feasibility(scenario.load("paper_marching_saturated"), mujoco_cars=physics.MUJOCO_CARS)
    assert sim2.feasible and sim2.reference_radius == pytest.approx(15.0**2 / 30.0, rel=1e-3)
