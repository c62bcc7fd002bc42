"""Imperfect communication and sensing (:mod:`carform_mj.network`, ``[network]``)."""

from __future__ import annotations

import numpy as np
import pytest

from carform_mj import graph, metrics, network, runner, scenario
from carform_mj.backends import kinematic, physics
from carform_mj.scenario import NetworkConfig


@pytest.fixture(scope="module")
def square() -> scenario.Scenario:
    """delay_square without its network (the plain law), 10 s."""
    sc = scenario.load("delay_square").replace(duration=10.0)
    return scenario.from_table({k: v for k, v in sc.table.items() if k != "network"})


def with_network(sc: scenario.Scenario, **net) -> scenario.Scenario:
    return sc.replace(network={"period": 0.02, **net})


# -- configuration ----------------------------------------------------------------------------------


def test_zero_valued_network_is_ideal_and_the_plain_law_exactly(square):
    zero = with_network(square, delay=0.0, own_delay=0.0, loss=0.0, alpha_noise=0.0,
                        pose_noise=[0.0, 0.0, 0.0])  # fmt: skip
    assert zero.network.ideal
    a, b = runner.simulate(square), runner.simulate(zero)
    assert np.array_equal(a.pose, b.pose) and np.array_equal(a.control, b.control)


def test_zero_valued_network_is_the_plain_law_in_physics(square):
    short = square.replace(duration=1.0)
    zero = with_network(short, delay=0.0, loss=0.0)
    assert np.array_equal(physics.simulate(short).pose, physics.simulate(zero).pose)


@pytest.mark.parametrize(
    ("net", "needle"),
    [
        ({"delay": 0.03}, "network.delay: 0.03 s must be a whole multiple of network.period"),
        ({"loss": 1.0}, "network.loss: must be a probability below 1"),
        ({"delays": [[1, 1, 0.02]]}, "network.delays: [1, 1] is not an edge"),
        ({"pose_noise": [0.1, -0.1, 0.0]}, "network.pose_noise: σ must be >= 0"),
        ({"schedule": [{"t": 1.0, "edges": [[1, 2]]}]}, "network.schedule[1].t: the first entry starts at 0"),
        ({"schedule": [{"t": 0.0, "edges": [[1, 7]]}]}, "is not an edge of the formation graph"),
        ({"period": 0.015, "loss": 0.1}, "must be a whole multiple of"),
        ({"latency": 0.1}, "network.latency"),
    ],
)
def test_bad_network_keys_name_the_field(square, net, needle):
    with pytest.raises(ValueError) as info:
        square.replace(network={**({"period": 0.02} if "period" not in net else {}), **net})
    assert needle in str(info.value)


# -- the channel ------------------------------------------------------------------------------------


def ring(n: int = 4) -> graph.FormationGraph:
    return graph.FormationGraph.from_config({"graph": "ring", "shape": graph.polygon(n, 5.0).tolist()}, n)


def test_delay_delivers_what_was_sent_that_long_ago():
    g = ring()
    cfg = NetworkConfig(period=0.1, delay=(0.3,) * g.num_edges)
    ch = network.Channel([cfg], g, [0])
    sent = []
    for k in range(8):
        alpha = np.full((1, g.n, 2), float(k)) + np.arange(g.n)[None, :, None]
        sent.append(alpha[0])
        ch.exchange(0.1 * k, alpha)
        expected = sent[max(k - 3, 0)][g.edges[:, 0]]
        assert np.array_equal(ch.recv[0], expected), k
    assert ch.on.all()


def test_loss_holds_the_last_value_at_the_configured_rate():
    g = ring()
    ch = network.Channel([NetworkConfig(period=0.1, delay=(0.0,) * g.num_edges, loss=0.25)], g, [5])
    updates = 0
    previous = None
    for k in range(2000):
        ch.exchange(0.1 * k, np.full((1, g.n, 2), float(k)))
        if previous is not None:
            fresh = ch.recv[0, :, 0] == k
            held = ch.recv[0, :, 0] == previous[:, 0]
            assert np.all(fresh | held)
            updates += int(fresh.sum())
        previous = ch.recv[0].copy()
    assert updates / (1999 * g.num_edges) == pytest.approx(0.75, abs=0.02)


def test_sensing_radius_and_schedule_switch_edges():
    g = ring()
    edges = [tuple(e) for e in g.edges.tolist()]
    first = tuple(q % 2 == 0 for q in range(len(edges)))
    cfg = NetworkConfig(period=0.1, delay=(0.0,) * len(edges), sensing_radius=6.0,
                        schedule=((0.0, first), (0.5, (True,) * len(edges))))  # fmt: skip
    ch = network.Channel([cfg], g, [0])
    alpha = np.array([[[0.0, 0.0], [5.0, 0.0], [5.0, 5.0], [0.0, 50.0]]])  # robot 4 far away
    ch.exchange(0.0, alpha)
    far = np.array([3 in e for e in edges])
    assert np.array_equal(ch.on[0], np.array(first) & ~far)
    ch.exchange(0.5, alpha)
    assert np.array_equal(ch.on[0], ~far)


def test_own_pose_noise_has_the_configured_spread():
    g = ring()
    ch = network.Channel([NetworkConfig(period=0.1, delay=(0.0,) * g.num_edges, pose_noise=(0.2, 0.1, 0.05))],
                         g, [1])  # fmt: skip
    draws = []
    for k in range(3000):
        ch.exchange(0.1 * k, np.zeros((1, g.n, 2)))
        draws.append(ch.noise[0].copy())
    std = np.std(np.concatenate(draws), axis=0)
    np.testing.assert_allclose(std, [0.2, 0.1, 0.05], rtol=0.05)


# -- rollouts ---------------------------------------------------------------------------------------


NOISY = {"delay": 0.1, "loss": 0.2, "alpha_noise": 0.05, "pose_noise": [0.05, 0.05, 0.01],
         "sensing_radius": 40.0}  # fmt: skip


def test_imperfect_network_is_reproducible_per_seed(square):
    sc = with_network(square, **NOISY)
    a, b = runner.simulate(sc), runner.simulate(sc)
    assert np.array_equal(a.pose, b.pose) and np.array_equal(a.control, b.control)
    other = runner.simulate(sc.replace(seed=1))
    assert not np.array_equal(a.pose, other.pose)
    plain = runner.simulate(square)
    assert not np.array_equal(a.pose, plain.pose)


def test_batched_kinematic_and_physics_equal_single_rollouts(square):
    scs = [with_network(square, **NOISY).replace(seed=s) for s in (0, 1, 2)]
    for sc, b in zip(scs, kinematic.simulate_batch(scs), strict=True):
        assert np.array_equal(runner.simulate(sc).pose, b.pose)
    short = [sc.replace(duration=1.0) for sc in scs]
    for sc, b in zip(short, physics.simulate_batch(short, nthread=2), strict=True):
        assert np.array_equal(physics.simulate(sc).pose, b.pose)


def test_neighbour_delay_keeps_convergence_a_loop_delay_bounds_the_gain(square):
    """ẋ_i = −k Σ (x_i(t) − x_j(t−τ)) converges for any τ; ẋ = −k L x(t−τ) only for k·τ·λ_max < π/2."""
    lam = 4.0  # λ_max of the complete graph on four robots
    tau = 0.2
    for k, loop, converges in ((3.0, False, True), (1.5, True, True), (2.5, True, False)):
        net = {"delay": tau, "own_delay": tau if loop else 0.0}
        sc = with_network(square.replace(control={**square.table["control"], "k": k}), **net)
        m = metrics.compute(runner.simulate(sc), tol=0.1)
        assert (m["final_error_max"] < 0.1) == converges, (k, loop, k * tau * lam)
        assert (k * tau * lam < np.pi / 2) == converges or not loop


def test_jointly_connected_switching_topology_converges(square):
    """Neither edge set alone connects the four robots; alternating every second, their union does."""
    a = [[1, 2], [2, 1], [2, 3], [3, 2]]  # robot 4 alone
    b = [[3, 4], [4, 3], [1, 4], [4, 1]]  # robot 2 alone; the union of both is a ring
    schedule = [{"t": float(t), "edges": a if t % 2 == 0 else b} for t in range(20)]
    sc = with_network(square.replace(duration=20.0), schedule=schedule)
    m = metrics.compute(runner.simulate(sc), tol=0.1)
    assert m["final_error_max"] < 0.1
    only_a = with_network(square.replace(duration=20.0), schedule=[{"t": 0.0, "edges": a}])
    assert metrics.compute(runner.simulate(only_a), tol=0.1)["final_error_max"] > 0.5
