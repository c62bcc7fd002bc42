"""Large-group scenarios (issue 6): the table builder and the shipped 30/100/300-robot scenarios."""

import numpy as np
import pytest
from numpy.testing import assert_allclose

from carform_mj import carmodel, graph, marching_groups, runner, scenario


@pytest.mark.parametrize(
    ("name", "n"), [("group_grid_30", 30), ("group_wedge_100", 100), ("group_random_300", 300)]
)
def test_shipped_groups_load_and_start_apart(name: str, n: int) -> None:
    sc = scenario.load(name)
    assert sc.num_robots == n and sc.control.mode == "marching"
    axle = sc.poses[:, :2]
    d = np.linalg.norm(axle[:, None] - axle[None], axis=-1) + np.eye(n) * 1e9
    assert d.min() > 2 * sc.vehicles[0].l1  # wider than a car: nobody starts in a crash


def test_marching_group_places_alpha_near_its_slot() -> None:
    shape = graph.grid(3, 4, 10.0)
    table = marching_groups.marching_group("g", shape, graph.knn(shape, 3), 5.0, jitter=0.5, seed=3)
    sc = scenario.from_table(table)
    alpha = carmodel.alpha(sc.poses, 3.0, 0.5)
    want = shape - shape.mean(axis=0)
    assert np.abs(alpha - want).max() <= 0.5 + 1e-12
    # the leader's slot is on m(0)
    assert_allclose(sc.trajectory.position(0.0), want[0], atol=1e-12)


def test_grid_30_converges_in_the_kinematic_backend() -> None:
    rollout = runner.simulate(scenario.load("group_grid_30").replace(duration=10.0))
    err = np.linalg.norm(rollout.error, axis=-1)
    assert err[-1].max() < 0.1 < err[0].max()


def test_grid_30_runs_in_physics_without_warnings() -> None:
    rollout = runner.simulate(scenario.load("group_grid_30").replace(duration=1.0), "physics")
    assert rollout.pose.shape == (101, 30, 4)  # physics.simulate raises on any MuJoCo warning
    assert not rollout.extras["car_contacts"].any()  # started apart, nobody crashes


def _grid_30_physics(law: str, ramp: float | None, duration: float = 15.0) -> np.ndarray:
    """Max α error [m] per recorded sample of group_grid_30 in physics over ``duration`` [s]."""
    sc = scenario.load("group_grid_30")
    table = dict(sc.table["trajectory"])
    if ramp is None:
        table.pop("ramp")
    sc = sc.replace(duration=duration, trajectory=table, control={**sc.table["control"], "law": law})
    rollout = runner.simulate(sc, "physics")
    return np.linalg.norm(rollout.error, axis=-1).max(axis=-1)


@pytest.mark.slow
def test_grid_30_marches_from_rest_in_physics() -> None:
    # The shipped reference starts from rest (ramp 3 s) and the saturation-aware law's drives lead
    # its speed change: within tolerance by 25 s on the slip tyre (what is left at 15 s, ~0.1 m, is
    # the start's offset on k(L+E)'s slowest mode, decaying over tens of seconds, as in the
    # kinematic backend). A reference already at 2 m/s at t = 0 leaves every car ~1 m behind;
    # without the lead (the paper law's plain servos) the cars lag the ramp by ~0.3 m. Both are
    # common modes that decay at that slowest rate.
    assert scenario.load("group_grid_30").table["trajectory"]["ramp"] == 3.0
    assert _grid_30_physics("saturation_aware", 3.0, duration=25.0)[-1] < 0.1
    assert _grid_30_physics("saturation_aware", None)[-1] > 0.5
    assert _grid_30_physics("paper", 3.0)[-1] > 0.2


def test_random_marching_draws_formations_within_the_cars_limits():
    """The draws the two laws are compared on: connected graphs of 3–6 cars, circles that α can
    follow at full lock with a 10 % margin, slower than 0.8 of the speed limit; seeded."""
    from carform_mj import feasibility

    sizes = set()
    for seed in range(40):
        table = marching_groups.random_marching(seed)
        assert table == marching_groups.random_marching(seed)
        sc = scenario.from_table(table)
        sizes.add(sc.num_robots)
        v, tr = sc.vehicles[0], sc.trajectory
        assert tr.radius >= 1.1 * feasibility.alpha_turn_radius(v.l3, v.e, v.steer_limit)
        assert tr.radius * tr.omega <= 0.8 * v.max_speed
        assert feasibility.feasibility(sc).feasible
        assert np.all(np.abs(sc.poses[:, :2]) <= 60.0)
    assert sizes == {3, 4, 5, 6}
