"""The compiled network channel (kernels.channel_exchange and the segments that run it) against
carform_mj.network.Channel, its numpy reference: bit for bit, draw for draw."""

from __future__ import annotations

import numpy as np
import pytest

from carform_mj import graph, kernels, network, runner, scenario
from carform_mj.backends import kinematic, physics
from carform_mj.network import NetworkConfig


def configs(g: graph.FormationGraph) -> list[NetworkConfig]:
    e = g.num_edges
    half = tuple(q % 2 == 0 for q in range(e))
    return [
        NetworkConfig(period=0.1, delay=tuple(0.1 * (q % 3) for q in range(e)), loss=0.3, alpha_noise=0.2,
                      pose_noise=(0.1, 0.2, 0.05), sensing_radius=9.0),
        NetworkConfig(period=0.1, delay=(0.2,) * e, own_delay=0.3, loss=0.1,
                      schedule=((0.0, half), (0.35, (True,) * e), (0.8, tuple(not h for h in half)))),
        NetworkConfig(period=0.1, delay=(0.0,) * e, alpha_noise=0.05),
    ]  # fmt: skip


@pytest.mark.parametrize("seed", [0, 1])
def test_compiled_exchange_is_the_channels_bit_for_bit(seed: int) -> None:
    n = 6
    shape = graph.polygon(n, 5.0)
    g = graph.FormationGraph.from_shape(n, graph.knn(shape, 3), shape)
    cfgs = configs(g)
    reference = network.Channel(cfgs, g, [seed, seed + 1, seed + 2])
    compiled = network.Channel(cfgs, g, [seed, seed + 1, seed + 2])
    view, state = kernels.net_view(compiled), kernels.channel_state(compiled)
    rng = np.random.default_rng(seed)
    active = np.ones(3, dtype=np.bool_)
    for k in range(40):
        alpha = rng.normal(0.0, 6.0, (3, n, 2))
        if k == 17:
            active[1] = False  # a stopped simulation keeps its stream where it was
        reference.exchange(0.1 * k, alpha, active)
        for b in np.flatnonzero(active):
            kernels.channel_exchange(b, k, 0.1 * k, alpha[b], view, state)
        for name in ("recv", "on", "noise", "own", "history"):
            assert np.array_equal(getattr(compiled, name), getattr(reference, name)), (k, name)
    for a, b in zip(compiled.generators, reference.generators, strict=True):
        assert a.bit_generator.state == b.bit_generator.state


def test_rollouts_through_the_compiled_channel_are_the_exchange_loops() -> None:
    """The segments with the exchanges inside against the loop that ran Channel.exchange between
    segments (kinematic), and the physics loop's measured exchange against Channel.exchange."""
    base = scenario.load("delay_square").replace(duration=3.0)
    noisy = {"period": 0.02, "delay": 0.1, "loss": 0.2, "alpha_noise": 0.05, "pose_noise": [0.05, 0.05, 0.01],
             "sensing_radius": 12.0}  # fmt: skip
    sc = base.replace(network=noisy)
    ref = exchange_loop(sc)
    got = runner.simulate(sc)
    assert np.array_equal(got.pose[..., :3], ref.state[0, ..., :3])
    assert np.array_equal(got.steer_state, ref.state[0, ..., 3]) and np.array_equal(
        got.control, ref.control[0]
    )

    real = physics.Plant.measure_exchange

    def python_exchange(self, active, qpos, state, k, t):
        self.measure(active, qpos, state)
        if k is not None:
            self.channel.exchange(t, self.alpha, active)

    short = sc.replace(duration=1.0)
    compiled = physics.simulate(short)
    physics.Plant.measure_exchange = python_exchange
    try:
        python = physics.simulate(short)
    finally:
        physics.Plant.measure_exchange = real
    assert np.array_equal(compiled.pose, python.pose) and np.array_equal(compiled.control, python.control)


def exchange_loop(sc: scenario.Scenario) -> kinematic.KinematicResult:
    """kinematic.integrate as it was: the compiled segment stopped at every exchange."""
    ctrl, dt = sc.controller(), sc.sim.dt
    channel = network.Channel([sc.network], ctrl.graph, [sc.seed])
    per_exchange = round(channel.period / dt)
    every, total = round(sc.sim.record_dt / dt), round(sc.duration / dt)
    laws, _ = kernels.law_tables([ctrl])
    state = sc.poses[None].copy()
    n_rec = total // every
    out_state, out_vu = np.empty((1, n_rec + 1, sc.num_robots, 4)), np.empty((1, n_rec + 1, sc.num_robots, 2))
    alpha = np.empty((1, sc.num_robots, 2))
    zeros = np.zeros((1, 2 * per_exchange + 1, 2))
    step = 0
    while True:
        if step % per_exchange == 0:
            kernels.alphas_now(state, laws.params, laws.feedback, alpha)
            channel.exchange(step * dt, alpha)
        nsteps = min(total - step, per_exchange - step % per_exchange)
        seg, traj = kernels.Segment(step, nsteps, dt, every), kernels.Trajectory(zeros, zeros)
        kernels.rk4_segment(state, seg, laws, None, kernels.net_view(channel), traj, out_state, out_vu)
        step += nsteps
        if nsteps == 0:
            break
    return kinematic.KinematicResult(
        t=np.arange(n_rec + 1) * sc.sim.record_dt, state=out_state, control=out_vu
    )
