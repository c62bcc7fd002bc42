"""The control laws against closed forms, and the compiled kernel against the numpy reference."""

import numpy as np
import pytest
from numpy.testing import assert_allclose, assert_array_equal
from scipy.linalg import expm

from carform_mj import carmodel, control, graph, kernels
from carform_mj.backends.kinematic import integrate
from carform_mj.control import Controller
from carform_mj.trajectory import Ellipse, Line

PAPER_OFFSETS = np.array([[0.0, 11.0], [16.5, -11.0], [16.5, 0.0]])
PAPER_POSES = np.array(
    [[-30.0, 0.0, np.pi / 10, 0.0], [0.0, 30.0, -np.pi / 10, 0.0], [30.0, 0.0, 3 * np.pi / 10, 0.0]]
)
PAPER_M = Ellipse(center=(0.0, 0.0), radii=(30.0, 15.0), omega=np.pi / 60)


def paper_graph() -> graph.FormationGraph:
    # rows (j, i) 0-based: c_21, c_32, c_31 of the paper
    return graph.FormationGraph.from_offsets(3, np.array([[1, 0], [2, 1], [2, 0]]), PAPER_OFFSETS)


def make_controller(g, mode="marching", *, limit=np.inf, v_max=np.inf, u_max=np.inf, **kw) -> Controller:
    n = g.n
    args = dict(graph=g, mode=mode, k=5.0, ks=8.0, leader=n - 1, l3=np.full(n, 3.0), e=np.full(n, 0.5),
                steer_limit=np.full(n, limit), v_max=np.full(n, v_max), u_max=np.full(n, u_max))  # fmt: skip
    args.update(kw)
    return Controller(**args)


def tracking_error(g, leader, alpha, m):
    return alpha - m[:, None, :] - g.relative_to(leader)[None]


def test_marching_linear_error_decay_matches_expm():
    """Paper Sim 1 (no saturation): e(t) = expm(−k(L+E_n)t)·e(0) to 1e-4 relative."""
    g = paper_graph()
    ctrl = make_controller(g)
    res = integrate(ctrl, PAPER_M, PAPER_POSES, 4.0)
    alpha = carmodel.alpha(res.state[0], 3.0, 0.5)
    err = tracking_error(g, 2, alpha, PAPER_M.position(res.t))
    m = ctrl.k * g.leader_matrix(2)
    assert_allclose(np.sort(np.linalg.eigvalsh(g.leader_matrix(2))), [2 - np.sqrt(3), 3, 2 + np.sqrt(3)])
    for idx in range(0, len(res.t), 20):
        expected = expm(-m * res.t[idx]) @ err[0]
        rel = np.linalg.norm(err[idx] - expected) / np.linalg.norm(expected)
        assert rel < 1e-4, (res.t[idx], rel)


def test_formation_centroid_is_invariant_for_undirected_graph():
    """Σ_i α̇_i = −k·1ᵀL(α − s) = 0 for symmetric L: the α-centroid stays put. The integrated α
    is a nonlinear function of the RK4 state, so it drifts by the O(dt⁴) integration error only."""
    rng = np.random.default_rng(1)
    n = 7
    g = graph.FormationGraph.from_shape(n, graph.ring(n), graph.polygon(n, 8.0))
    ctrl = make_controller(g, "formation", k=1.0)
    poses = np.column_stack((rng.uniform(-30, 30, (n, 2)), rng.uniform(-np.pi, np.pi, n), np.zeros(n)))
    drift = {}
    for dt in (1e-3, 5e-4):
        res = integrate(ctrl, None, poses, 5.0, dt=dt)
        alpha = carmodel.alpha(res.state[0], 3.0, 0.5)
        centroid = alpha.mean(axis=1)
        drift[dt] = np.abs(centroid - centroid[0]).max()
    assert drift[1e-3] < 1e-6
    assert drift[5e-4] < drift[1e-3] / 8  # fourth-order convergence: halving dt divides it by ~16
    # and the formation error follows the closed form ė = −k L e
    err = alpha - centroid[:, None] - g.shape()[None]
    expected = expm(-ctrl.k * g.laplacian() * res.t[-1]) @ err[0]
    assert np.linalg.norm(err[-1] - expected) < 1e-4 * np.linalg.norm(expected)


def test_paper_literal_feedforward_has_the_predicted_steady_state_error():
    """Eq. (15) as printed gives ė = −k(L+E)e − (1 + k/2)·ṁ: a constant ṁ leaves
    e_ss = −(1 + k/2)/k · (L+E)⁻¹·ṁ, whereas the corrected law tracks exactly."""
    g = paper_graph()
    m = Line(start=(0.0, 0.0), vel=(0.4, 0.1))
    poses = PAPER_POSES.copy()
    poses[:, 2] = 0.25  # aligned with the line so the cars stay in the linear region
    for ff, expect_zero in (("paper", False), ("corrected", True)):
        ctrl = make_controller(g, feedforward=ff)
        res = integrate(ctrl, m, poses, 25.0)
        alpha = carmodel.alpha(res.state[0, -1], 3.0, 0.5)
        err = tracking_error(g, 2, alpha[None], m.position(res.t[-1:]))[0]
        if expect_zero:
            assert np.abs(err).max() < 1e-9
        else:
            ss = (
                -(1 + ctrl.k / 2)
                / ctrl.k
                * np.linalg.solve(g.leader_matrix(2), np.tile(m.velocity(0.0), (3, 1)))
            )
            assert_allclose(err, ss, atol=1e-8)


def random_graph_state(seed: int, n: int = 8):
    rng = np.random.default_rng(seed)
    edges = graph.random_connected(n, 3, rng)
    g = graph.FormationGraph.from_shape(n, edges, rng.uniform(-10, 10, (n, 2)))
    poses = np.column_stack(
        (rng.uniform(-20, 20, (n, 2)), rng.uniform(-np.pi, np.pi, n), rng.uniform(-0.8, 0.8, n))
    )
    return rng, g, poses


@pytest.mark.parametrize("mode", ["formation", "marching"])
def test_decentralized_robot_ignores_non_neighbours(mode):
    rng, g, poses = random_graph_state(2)
    ctrl = make_controller(g, mode, leader=0, limit=0.5, v_max=2.0)
    m, md = np.array([1.0, 2.0]), np.array([0.3, -0.1])
    v0, u0 = ctrl.command(poses, poses[:, 3], m, md)
    checked_non_neighbour = checked_neighbour = 0
    for i in range(g.n):
        nbrs = set(g.neighbours(i).tolist())
        for j in range(g.n):
            if j == i:
                continue
            moved = poses.copy()
            moved[j] += rng.normal(size=4)
            v1, u1 = ctrl.command(moved, moved[:, 3], m, md)
            if j in nbrs:
                checked_neighbour += 1
                assert (v1[i], u1[i]) != (v0[i], u0[i])
            else:
                checked_non_neighbour += 1
                assert (v1[i], u1[i]) == (v0[i], u0[i])  # bitwise
    assert checked_non_neighbour > 0 and checked_neighbour > 0


def test_only_the_leader_reads_m():
    _, g, poses = random_graph_state(3)
    ctrl = make_controller(g, leader=4)
    v0, u0 = ctrl.command(poses, poses[:, 3], np.array([1.0, 2.0]), np.zeros(2))
    v1, u1 = ctrl.command(poses, poses[:, 3], np.array([-5.0, 7.0]), np.zeros(2))
    changed = np.flatnonzero((v0 != v1) | (u0 != u1))
    assert_array_equal(changed, [4])


@pytest.mark.parametrize("mode", ["formation", "marching"])
@pytest.mark.parametrize("feedforward", ["corrected", "paper"])
@pytest.mark.parametrize("steer_feedback", ["physical", "internal"])
def test_kernel_matches_numpy_reference(mode, feedforward, steer_feedback):
    rng, g, poses = random_graph_state(4)
    ctrl = make_controller(g, mode, leader=2, limit=0.4, v_max=3.0, u_max=1.5,
                           feedforward=feedforward, steer_feedback=steer_feedback)  # fmt: skip
    state = poses.copy()
    state[:, 3] = rng.uniform(-0.9, 0.9, g.n)  # some beyond the limit: wound-up anti-windup states
    m, md = np.array([2.0, -1.0]), np.array([0.5, 0.2])
    expected = ctrl.closed_loop_rate(state, m, md)
    rate, vu, scratch = np.empty((g.n, 4)), np.empty((g.n, 2)), np.empty((g.n, kernels.SCRATCH))
    laws, _ = kernels.law_tables([ctrl])
    traj = kernels.Trajectory(m[None, None], md[None, None])
    kernels.closed_loop_rates(0, state, laws, None, None, traj, 0, 0, scratch, rate, vu)
    assert_allclose(rate, expected, rtol=1e-12, atol=1e-12)
    pose = state.copy()
    pose[:, 3] = control.sat(state[:, 3], 0.4)
    assert_allclose(vu, np.column_stack(ctrl.command(pose, state[:, 3], m, md)), rtol=1e-12, atol=1e-12)


def test_anti_windup_keeps_physical_angle_bounded_and_state_unwinds():
    beta = np.array([-0.9, -0.3, 0.0, 0.5, 1.2])
    rate = control.steer_state_rate(beta, 0.0, 0.4, 8.0)
    assert_allclose(rate, [-8 * (-0.9 + 0.4), 0, 0, -8 * 0.1, -8 * 0.8])
    assert_array_equal(control.sat(beta, 0.4), [-0.4, -0.3, 0.0, 0.4, 0.4])
    assert_array_equal(control.sat(beta, np.inf), beta)


def test_saturated_run_respects_limits():
    g = paper_graph()
    ctrl = make_controller(g, limit=np.pi / 8, v_max=2.0, u_max=0.5)
    res = integrate(ctrl, PAPER_M, PAPER_POSES, 10.0)
    physical = control.sat(res.state[0, :, :, 3], np.pi / 8)
    assert np.abs(physical).max() <= np.pi / 8
    assert np.abs(res.control[0, :, :, 0]).max() <= 2.0
    assert np.abs(res.control[0, :, :, 1]).max() <= 0.5


def test_apply_limits_clips_each_input():
    v, u = control.apply_limits(np.array([-5.0, 0.5, 5.0]), np.array([3.0, -0.1, -3.0]), 2.0, 1.0)
    assert_array_equal(v, [-2.0, 0.5, 2.0])
    assert_array_equal(u, [1.0, -0.1, -1.0])


def test_controller_validates_its_fields():
    g = paper_graph()
    with pytest.raises(ValueError, match="leader: robot 5 does not exist"):
        make_controller(g, leader=4)
    with pytest.raises(ValueError, match="mode"):
        make_controller(g, "flocking")
    with pytest.raises(ValueError, match=r"e·l3 = 0"):
        make_controller(g, e=np.zeros(3))
