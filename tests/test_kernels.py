"""The compiled core against its numpy references, on random inputs, over every law combination.

:func:`carform_mj.kernels.control_step` is the step the physics backend (single and batched) and
the envs' ``PaperController`` run; :func:`carform_mj.kernels.closed_loop_rates` is what the
kinematic backend integrates. Both are compared with :class:`carform_mj.control.Controller` for
every combination of mode × steering feedback × feedforward × limits × avoidance (none, field,
CBF filter, both) × network (ideal, a channel with received α, dropped edges, own-pose noise and
own latency).
"""

from __future__ import annotations

import dataclasses
import itertools
import zlib

import numpy as np
import pytest
from numpy.testing import assert_allclose, assert_array_equal

from carform_mj import carmodel, control, graph, kernels
from carform_mj.control import Avoidance, Controller

MODES = ("formation", "marching")
FEEDBACK = ("physical", "internal", "commanded")
FEEDFORWARD = ("corrected", "paper")
LIMITS = ("unlimited", "limited")
AVOIDANCE = ("none", "field", "cbf", "field+cbf")
NETWORK = ("ideal", "channel")
LAWS = ("paper", "saturation_aware")
COMBINATIONS = list(itertools.product(MODES, FEEDBACK, FEEDFORWARD, LIMITS, AVOIDANCE, NETWORK, LAWS))
ARGS = ("mode", "feedback", "feedforward", "limits", "avoidance", "network", "law")
ATOL = RTOL = 1e-12


def _avoidance(kind: str) -> Avoidance | None:
    if kind == "none":
        return None
    gain = 0.0 if kind == "cbf" else 6.0
    return Avoidance(radius=9.0, safety=3.0, gain=gain, swirl=0.3, max_rate=8.0,
                     filter="none" if kind == "field" else "cbf", cbf_rate=1.5)  # fmt: skip


def _controller(rng: np.random.Generator, mode: str, feedback: str, feedforward: str, limits: str,
                avoidance: str, law: str = "paper") -> Controller:  # fmt: skip
    n = int(rng.integers(3, 7))
    if rng.random() < 0.5:
        edges = graph.random_connected(n, int(rng.integers(0, (n - 1) * (n - 2) // 2 + 1)), rng)
        g = graph.FormationGraph.from_shape(n, edges, graph.polygon(n, 6.0, float(rng.uniform(0, 6))))
    else:  # directed: each robot senses the one before it (a spanning tree from robot 0)
        shape = rng.uniform(-10, 10, (n, 2))
        edges = graph.path(n)
        g = graph.FormationGraph.from_offsets(n, edges, shape[edges[:, 1]] - shape[edges[:, 0]])
    inf = np.full(n, np.inf)
    limited = limits == "limited"
    return Controller(
        graph=g, mode=mode, k=float(rng.uniform(0.3, 3.0)), ks=float(rng.uniform(0.0, 10.0)),
        leader=0 if mode == "marching" else int(rng.integers(n)), l3=rng.uniform(1.5, 4.0, n),
        e=rng.uniform(0.2, 1.0, n) * rng.choice([-1.0, 1.0], n),
        steer_limit=rng.uniform(0.2, 1.2, n) if limited else inf,
        v_max=rng.uniform(0.3, 3.0, n) if limited else inf,
        u_max=rng.uniform(0.3, 3.0, n) if limited else inf,
        feedforward=feedforward, steer_feedback=feedback, avoidance=_avoidance(avoidance), law=law,
        lateral_accel=rng.uniform(2.0, 8.0, n) if limited else inf, stall_speed=float(rng.uniform(0.1, 0.5)),
        brake_accel=rng.uniform(0.5, 3.0, n) if limited else inf,
    )  # fmt: skip


@dataclasses.dataclass
class _Channel:
    """A channel's state as the kernels read it (network.Channel's live arrays), for one entry."""

    recv: np.ndarray  # (E, 2)
    on: np.ndarray  # (E,)
    noise: np.ndarray  # (N, 3)
    use_own: bool
    own: np.ndarray  # (N, 2)

    def view(self) -> kernels.NetView:
        recv, on, own, noise = (a[None].copy() for a in (self.recv, self.on, self.own, self.noise))
        return kernels.NetView(recv, on, self.use_own, own, noise)


def _channel(rng: np.random.Generator, ctrl: Controller, alpha: np.ndarray) -> _Channel:
    e, n = ctrl.graph.num_edges, ctrl.num_robots
    return _Channel(
        recv=alpha[ctrl.graph.edges[:, 0]] + rng.normal(0, 0.5, (e, 2)),
        on=rng.random(e) < 0.7,
        noise=rng.normal(0, [0.2, 0.2, 0.05], (n, 3)),
        use_own=bool(rng.random() < 0.5),
        own=alpha + rng.normal(0, 0.3, (n, 2)),
    )


def _measured(pose: np.ndarray, true_alpha: np.ndarray, ch: _Channel | None) -> tuple[np.ndarray, np.ndarray]:
    """What each robot's law sees of itself (network.py): α ``(p + n_xy) + R(n_θ)(α − p)`` of its own
    (possibly delayed) α, and the heading ``θ + n_θ``; the plain law sees the truth."""
    if ch is None:
        return pose, true_alpha
    src = ch.own if ch.use_own else true_alpha
    c, s = np.cos(ch.noise[:, 2]), np.sin(ch.noise[:, 2])
    d = src - pose[:, :2]
    alpha = (
        pose[:, :2] + ch.noise[:, :2] + np.stack([c * d[:, 0] - s * d[:, 1], s * d[:, 0] + c * d[:, 1]], -1)
    )
    measured = pose.copy()
    measured[:, 2] += ch.noise[:, 2]
    return measured, alpha


def _reference_inputs(ctrl, pose, steer, m, m_dot, true_alpha, ch, speed=None):
    measured, alpha = _measured(pose, true_alpha, ch)
    network = {} if ch is None else {"received": ch.recv, "on": ch.on}
    return ctrl.command(measured, steer, m, m_dot, alpha, sensed=true_alpha, speed=speed, **network)


def _seed(*parts: str) -> int:
    return zlib.crc32(" ".join(parts).encode())


@pytest.mark.parametrize(ARGS, COMBINATIONS)
def test_control_step_is_the_numpy_law(mode, feedback, feedforward, limits, avoidance, network, law):
    """The production control step: inputs, anti-windup Euler step and servo target."""
    rng = np.random.default_rng(_seed(mode, feedback, feedforward, limits, avoidance, network, law))
    exercised = {"clipped": 0, "field": 0, "dropped": 0, "held": 0}
    for _ in range(4):
        ctrl = _controller(rng, mode, feedback, feedforward, limits, avoidance, law)
        n = ctrl.num_robots
        laws, av = kernels.law_tables([ctrl])  # av None: the plain law, its extensions compiled out
        for _ in range(5):
            steer = rng.uniform(-1.5, 1.5, n)
            pose = np.column_stack((rng.uniform(-8, 8, (n, 2)), rng.uniform(-np.pi, np.pi, n),
                                    control.sat(steer, ctrl.steer_limit)))  # fmt: skip
            # A site reading: near eq. (6) of the fed-back pose, not equal to it.
            true_alpha = carmodel.alpha(ctrl.feedback_pose(pose, steer), ctrl.l3, ctrl.e)
            true_alpha += rng.normal(0, 0.05, (n, 2))
            m, m_dot = rng.uniform(-10, 10, 2), rng.uniform(-3, 3, 2)
            ch = _channel(rng, ctrl, true_alpha) if network == "channel" else None
            dt = float(rng.uniform(0.005, 0.05))
            # A physical car's measured speed (the saturation-aware law corrects its steering for it).
            speed = rng.uniform(-3, 3, n) if law == "saturation_aware" and rng.random() < 0.5 else None

            v, u = _reference_inputs(ctrl, pose, steer, m, m_dot, true_alpha, ch, speed)
            state_ref = steer + dt * control.steer_state_rate(steer, u, ctrl.steer_limit, ctrl.ks)

            state, vu = steer[None].copy(), np.empty((1, n, 2))
            held, target = np.empty((1, n)), np.empty((1, n))
            net = None if ch is None else ch.view()
            loop = kernels.LoopState(pose[None].copy(), true_alpha[None].copy(), state, held, target, vu,
                                     np.empty((1, 2)), np.empty((1, n, 2)))  # fmt: skip
            traj = kernels.Trajectory(m[None, None].copy(), m_dot[None, None].copy())
            measured = None if speed is None else speed[None].copy()
            kernels.control_step(
                0, laws, av, net, traj, 0, 0, dt, loop, measured, np.empty((n, kernels.SCRATCH))
            )
            assert_allclose(vu[0, :, 0], v, rtol=RTOL, atol=ATOL)
            assert_allclose(vu[0, :, 1], u, rtol=RTOL, atol=ATOL)
            assert_array_equal(held[0], steer)
            assert_allclose(state[0], state_ref, rtol=RTOL, atol=ATOL)
            assert_allclose(target[0], control.sat(state_ref, ctrl.steer_limit), rtol=RTOL, atol=ATOL)
            exercised["clipped"] += int(np.sum(np.abs(v) == ctrl.v_max) + np.sum(np.abs(u) == ctrl.u_max))
            if ctrl.avoidance is not None:
                d = np.linalg.norm(true_alpha[:, None] - true_alpha[None], axis=-1) + np.diag(
                    np.full(n, np.inf)
                )
                exercised["field"] += int((d < ctrl.avoidance.reach).any())  # someone within reach
            if ch is not None:
                exercised["dropped"] += int(not ch.on.all())
            exercised["held"] += int(np.sum(control.steer_side(steer, ctrl.steer_limit) != 0))
    # The draws reach what each combination is about: limits that clip, robots within reach,
    # dropped edges, steering held at its limit.
    assert (exercised["clipped"] > 0) == (limits == "limited")
    if limits == "limited":
        assert exercised["held"] > 0
    if avoidance != "none":
        assert exercised["field"] > 0
    if network == "channel":
        assert exercised["dropped"] > 0


@pytest.mark.parametrize(ARGS, COMBINATIONS)
def test_closed_loop_rates_are_the_numpy_closed_loop(
    mode, feedback, feedforward, limits, avoidance, network, law
):
    """What the kinematic backend integrates: eq. (2) with the law and the anti-windup (19)."""
    rng = np.random.default_rng(_seed("rates", mode, feedback, feedforward, limits, avoidance, network, law))
    for _ in range(4):
        ctrl = _controller(rng, mode, feedback, feedforward, limits, avoidance, law)
        n = ctrl.num_robots
        laws, av = kernels.law_tables([ctrl])  # av None: the plain law, its extensions compiled out
        for _ in range(5):
            state = np.column_stack((rng.uniform(-8, 8, (n, 2)), rng.uniform(-np.pi, np.pi, n),
                                     rng.uniform(-1.5, 1.5, n)))  # fmt: skip
            m, m_dot = rng.uniform(-10, 10, 2), rng.uniform(-3, 3, 2)
            pose = state.copy()
            pose[:, 3] = control.sat(state[:, 3], ctrl.steer_limit)
            true_alpha = carmodel.alpha(ctrl.feedback_pose(pose, state[:, 3]), ctrl.l3, ctrl.e)
            ch = _channel(rng, ctrl, true_alpha) if network == "channel" else None
            if ch is None:
                expected = ctrl.closed_loop_rate(state, m, m_dot)
            else:
                v, u = _reference_inputs(ctrl, pose, state[:, 3], m, m_dot, true_alpha, ch)
                expected = carmodel.pose_rate(pose, v, u, ctrl.l3)
                expected[:, 3] = control.steer_state_rate(state[:, 3], u, ctrl.steer_limit, ctrl.ks)
            rate, vu = np.empty((n, 4)), np.empty((n, 2))
            net = None if ch is None else ch.view()
            traj = kernels.Trajectory(m[None, None], m_dot[None, None])
            scratch = np.empty((n, kernels.SCRATCH))
            kernels.closed_loop_rates(0, state, laws, av, net, traj, 0, 0, scratch, rate, vu)
            assert_allclose(rate, expected, rtol=RTOL, atol=ATOL)


def test_compiled_law_batch_rows_are_single_calls():
    """``CompiledLaw(batch=B)`` (the envs' per-robot views) equals B single calls bit for bit."""
    rng = np.random.default_rng(3)
    ctrl = _controller(rng, "marching", "physical", "corrected", "limited", "field")
    n, b = ctrl.num_robots, 4
    single, batch = kernels.CompiledLaw(ctrl), kernels.CompiledLaw(ctrl, batch=b)
    steer = rng.uniform(-1, 1, (b, n))
    pose = np.concatenate((rng.uniform(-8, 8, (b, n, 2)), rng.uniform(-3, 3, (b, n, 1)),
                           control.sat(steer, ctrl.steer_limit)[..., None]), axis=-1)  # fmt: skip
    alpha = carmodel.alpha(pose, ctrl.l3, ctrl.e)
    m, m_dot = rng.uniform(-5, 5, (b, 2)), rng.uniform(-1, 1, (b, 2))
    vu, state, target = batch.step(pose, steer, m, m_dot, alpha, 0.02)
    for k in range(b):
        one = single.step(pose[k], steer[k], m[k], m_dot[k], alpha[k], 0.02)
        for got, want in zip((vu[k], state[k], target[k]), one, strict=True):
            assert_array_equal(got, want)


def test_alpha_point_is_eq6():
    rng = np.random.default_rng(1)
    pose = np.column_stack((rng.uniform(-50, 50, (200, 2)), rng.uniform(-4, 4, (200, 2))))
    l3, e = rng.uniform(1, 5, 200), rng.uniform(-1, 1, 200)
    th, beta = pose[:, 2], pose[:, 3]
    rows = zip(pose[:, 0], pose[:, 1], th, beta, l3, e, strict=True)
    got = np.array([kernels.alpha_point(x, y, np.cos(t), np.sin(t), np.cos(b), np.sin(b), a, c)
                    for x, y, t, b, a, c in rows])  # fmt: skip
    assert_allclose(got, carmodel.alpha(pose, l3, e), rtol=1e-13, atol=1e-12)


def test_ackermann_beta_is_the_numpy_relation():
    rng = np.random.default_rng(2)
    beta, l1, l3 = rng.uniform(-0.7, 0.7, 100), rng.uniform(0.5, 2, 100), rng.uniform(1.5, 5, 100)
    left, right = np.moveaxis(carmodel.ackermann_angles(beta, l1, l3), -1, 0)
    got = np.array(
        [kernels.ackermann_beta(a, b, c, d) for a, b, c, d in zip(left, right, l1, l3, strict=True)]
    )
    assert_allclose(got, carmodel.ackermann_beta(left, right, l1, l3), rtol=1e-13, atol=1e-13)
    assert_allclose(got, beta, atol=1e-12)
