"""Tests for carform_mj.scenario: shipped scenarios, the paper's values, every error message, fuzzing."""

from __future__ import annotations

import copy
import math
import re
import textwrap
import tomllib
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from carform_mj import scenario, scenario_files
from carform_mj.resources import SCENARIOS_DIR
from carform_mj.scenario import Scenario, Vehicle

PAPER_TOML = SCENARIOS_DIR / "paper_marching_saturated.toml"
PAPER = tomllib.loads(PAPER_TOML.read_text(encoding="utf-8"))
PAPER_OFFSETS = [[2, 1, 0.0, 11.0], [3, 2, 16.5, -11.0], [3, 1, 16.5, 0.0]]


def paper() -> dict[str, Any]:
    """A fresh deep copy of the paper's Sim 2 table, safe to mutate."""
    return copy.deepcopy(PAPER)


def formation_table() -> dict[str, Any]:
    """The paper's robots in formation mode (no trajectory, no leader)."""
    table = paper()
    del table["trajectory"]
    del table["control"]["leader"]
    table["control"]["mode"] = "formation"
    return table


def raises(table: dict[str, Any], *parts: str) -> str:
    """Assert ``from_table(table)`` raises a ValueError whose message starts with ``parts[0]``
    (the key path) and contains every further part (the hint); return the message."""
    with pytest.raises(ValueError, match="^" + re.escape(parts[0])) as info:
        scenario.from_table(table)
    message = str(info.value)
    for part in parts[1:]:
        assert part in message, f"{part!r} not in {message!r}"
    assert "\n" not in message
    return message


# -- shipped scenarios and the paper's values ------------------------------------------------------


def test_available_lists_the_shipped_scenarios() -> None:
    names = scenario_files.available()
    assert names == sorted(names)
    assert {"paper_marching", "paper_marching_saturated", "formation_wedge", "formation_hexagon"} <= set(
        names
    )
    # The two paper scripts only forward to their TOML files; they are not separate scenarios.
    assert len(names) == len(set(names))


@pytest.mark.parametrize("name", scenario_files.available())
def test_every_shipped_scenario_loads(name: str) -> None:
    sc = scenario.load(name)
    assert isinstance(sc, Scenario)
    assert sc.name == name
    assert sc.source is not None and sc.source.parent == SCENARIOS_DIR
    assert sc.poses.shape == (sc.num_robots, 4)
    assert np.all(np.isfinite(sc.poses))
    assert sc.duration > 0
    assert len(sc.vehicles) == sc.num_robots
    # Only an open-loop scenario may go without a formation graph (it runs no law).
    assert sc.graph.n == sc.num_robots if sc.graph is not None else sc.control.open_loop
    # Initial steering within the limit, and the limit below π/2.
    limit = sc.vehicle_array("steer_limit")
    assert np.all(np.abs(sc.poses[:, 3]) <= limit)
    assert np.all(limit < math.pi / 2) or np.all(np.isinf(limit))
    steps = sc.duration / sc.sim.record_dt
    assert steps == pytest.approx(round(steps), rel=1e-9)
    assert (sc.trajectory is None) == (sc.control.mode != "marching")
    if sc.control.open_loop:  # no law; its input table resolves for every robot from t = 0
        t, speed, steer = sc.control.schedule(sc.num_robots)
        assert t[0] == 0.0 and np.isfinite(speed).all() and np.isfinite(steer).all()
        return
    controller = sc.controller()
    assert controller is not None


def test_formation_wedge_slots_are_apart_and_optimally_assigned() -> None:
    """The V is one physical cars can hold, reached without crossing the group (its TOML says why)."""
    from scipy.optimize import linear_sum_assignment

    from carform_mj import carmodel

    sc = scenario.load("formation_wedge")
    shape = sc.graph.shape()
    # Slots farther apart than two cars reach from their α: no headings make two chassis overlap.
    v = sc.vehicles[0]
    box = carmodel.footprint(v.l1, v.l3, v.wheel_radius)
    beta = np.linspace(-np.pi / 2, np.pi / 2, 181)
    corners = carmodel.footprint_corners(np.c_[np.zeros((181, 3)), beta][:, None], box[None])[:, 0]
    tip = carmodel.alpha(np.c_[np.zeros((181, 3)), beta], v.l3, v.e)
    reach = np.linalg.norm(corners - tip[:, None], axis=-1).max()
    gaps = np.linalg.norm(shape[:, None] - shape[None], axis=-1)[np.triu_indices(sc.num_robots, 1)]
    assert gaps.min() > 2 * reach
    # Robot i's slot is row i of the optimal assignment of slots to the starting α (the squared
    # distances, the translation being free: both centred).
    start = carmodel.alpha(sc.poses, sc.vehicle_array("l3"), sc.vehicle_array("e"))
    a, c = start - start.mean(axis=0), shape - shape.mean(axis=0)
    cost = ((a[:, None] - c[None]) ** 2).sum(axis=-1)
    _, cols = linear_sum_assignment(cost)
    np.testing.assert_array_equal(cols, np.arange(sc.num_robots))


def test_paper_sim2_values() -> None:
    sc = scenario.load("paper_marching_saturated")
    assert sc.num_robots == 3
    assert sc.control.mode == "marching"
    assert sc.control.leader == 2  # robot 3, 0-based
    assert sc.control.k == 5.0
    assert sc.control.ks == 8.0
    assert sc.duration == 250.0
    for v in sc.vehicles:
        assert v.steer_limit == pytest.approx(math.pi / 8, abs=1e-15)
        assert (v.model, v.l1, v.l3, v.e) == ("tricycle", 1.5, 3.0, 0.5)
    np.testing.assert_allclose(
        sc.poses,
        [[-30, 0, math.pi / 10, 0], [0, 30, -math.pi / 10, 0], [30, 0, 3 * math.pi / 10, 0]],
        atol=1e-15,
    )
    traj = sc.trajectory
    assert traj is not None
    assert tuple(traj.radii) == (30.0, 15.0)
    assert tuple(traj.center) == (0.0, 0.0)
    assert traj.omega == pytest.approx(math.pi / 60, abs=1e-17)
    # Eq. (21): m(t) = (30 cos(πt/60), 15 sin(πt/60)).
    t = np.array([0.0, 15.0, 30.0, 97.3])
    np.testing.assert_allclose(
        traj.position(t), np.c_[30 * np.cos(np.pi * t / 60), 15 * np.sin(np.pi * t / 60)], atol=1e-12
    )
    # The triangle closes: one shape satisfies c21, c32 and c31, and the leader sits at d_3 = 0.
    np.testing.assert_allclose(sc.graph.relative_to(2), [[16.5, 0.0], [16.5, -11.0], [0.0, 0.0]])
    shape = sc.graph.shape()
    for j, i, cx, cy in PAPER_OFFSETS:
        np.testing.assert_allclose(shape[i - 1] - shape[j - 1], [cx, cy], atol=1e-12)
    # Complete graph on 3: every robot senses the two others.
    for i in range(3):
        assert sorted(sc.graph.neighbours(i).tolist()) == [j for j in range(3) if j != i]
    # Defaults of the sections the file leaves out.
    assert (sc.sim.dt, sc.sim.record_dt, sc.metrics.tol, sc.seed) == (1e-3, 1e-2, 0.1, 0)


def test_paper_sim1_is_sim2_without_saturation() -> None:
    sim1, sim2 = scenario.load("paper_marching"), scenario.load("paper_marching_saturated")
    assert all(v.steer_limit is None for v in sim1.vehicles)
    assert np.all(np.isinf(sim1.vehicle_array("steer_limit")))
    np.testing.assert_array_equal(sim1.poses, sim2.poses)
    np.testing.assert_array_equal(sim1.graph.offsets, sim2.graph.offsets)
    assert sim1.control == sim2.control


def test_load_by_path_equals_load_by_name() -> None:
    by_name = scenario.load("paper_marching_saturated")
    by_path = scenario.load(PAPER_TOML)
    assert by_path.source == PAPER_TOML
    np.testing.assert_array_equal(by_name.poses, by_path.poses)
    assert by_name.vehicles == by_path.vehicles


# -- unknown keys ----------------------------------------------------------------------------------


def test_unknown_top_level_key_suggests_the_closest() -> None:
    table = paper()
    table["durration"] = 10.0
    raises(table, "durration: unknown key", "did you mean 'duration'?", "accepted keys:")


def test_unknown_vehicle_key() -> None:
    table = paper()
    table["vehicle"]["steer_limt"] = 0.3
    raises(table, "vehicle.steer_limt: unknown key", "did you mean 'steer_limit'?", "wheel_radius")


def test_unknown_key_in_a_robot_entry_names_the_robot_1_based() -> None:
    table = paper()
    table["robots"][1]["posee"] = [0, 0, 0, 0]
    raises(table, "robots[2].posee: unknown key", "did you mean 'pose'?")


def test_unknown_key_without_a_close_match_lists_accepted_keys() -> None:
    table = paper()
    table["control"]["zzzz"] = 1
    msg = raises(table, "control.zzzz: unknown key", "accepted keys: feedforward, k, ks, law, leader, mode")
    assert "did you mean" not in msg


# -- wrong types -----------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("section", "key", "value", "message"),
    [
        ("vehicle", "l3", "3.0", "vehicle.l3: expected a number, got str '3.0'"),
        ("control", "k", True, "control.k: expected a number, got bool True"),
        ("control", "mode", 1, "control.mode: expected a string"),
        ("control", "leader", 3.0, "control.leader: expected an integer, got float"),
        ("control", "leader", True, "control.leader: expected an integer, got bool"),
        ("vehicle", "model", "bicycle", "vehicle.model: 'bicycle' is not known"),
        ("control", "mode", "marchin", "control.mode: 'marchin' is not known; did you mean 'marching'?"),
    ],
)
def test_wrong_types_name_the_key(section: str, key: str, value: Any, message: str) -> None:
    table = paper()
    table[section][key] = value
    raises(table, message)


def test_pose_with_three_entries() -> None:
    table = paper()
    table["robots"][0]["pose"] = [1.0, 2.0, 3.0]
    raises(table, "robots[1].pose: expected an array of shape (4) [x, y, θ, β]", "got shape (3,)")


@pytest.mark.parametrize("pose", [[1, 2, "3", 0], [1, 2, 3, True], "1, 2, 3, 0", [1, 2, 3, math.nan]])
def test_pose_must_be_four_finite_numbers(pose: Any) -> None:
    table = paper()
    table["robots"][2]["pose"] = pose
    raises(table, "robots[3].pose: ")


def test_pose_is_required() -> None:
    table = paper()
    del table["robots"][0]["pose"]
    raises(table, "robots[1].pose: missing", "[x, y, θ, β]")


def test_section_that_is_not_a_table() -> None:
    table = paper()
    table["vehicle"] = [1, 2]
    raises(table, "vehicle: expected a table, got list")
    table = paper()
    table["robots"] = [{"pose": [0, 0, 0, 0]}, 5, {"pose": [0, 0, 0, 0]}]
    raises(table, "robots[2]: expected a table")


@pytest.mark.parametrize(("key", "shown"), [("", '""'), ("a b", '"a b"'), ("x\ny", '"x\\ny"')])
def test_odd_unknown_keys_are_quoted_on_one_line(key: str, shown: str) -> None:
    table = paper()
    table["vehicle"][key] = 1
    raises(table, f"vehicle.{shown}: unknown key")


def test_non_string_key_from_a_python_table() -> None:
    table = paper()
    table["vehicle"][3] = 1.0
    raises(table, "vehicle: keys must be strings, got 3")


def test_integer_too_large_for_a_float() -> None:
    table = paper()
    table["vehicle"]["l3"] = 10**400
    raises(table, "vehicle.l3: must be finite")
    table = paper()
    table["duration"] = -(10**400)
    raises(table, "duration: must be finite")


# -- non-physical values ---------------------------------------------------------------------------


@pytest.mark.parametrize("l3", [0, 0.0, -3.0])
def test_wheelbase_must_be_positive(l3: float) -> None:
    table = paper()
    table["vehicle"]["l3"] = l3
    raises(table, "vehicle.l3: must be > 0", f"got {float(l3)!r}")


def test_control_point_offset_must_be_nonzero() -> None:
    table = paper()
    table["vehicle"]["e"] = 0.0
    raises(table, "vehicle.e: must be non-zero")
    table["vehicle"]["e"] = -0.5  # a point behind the front wheel is allowed: det A = e·l3 != 0
    assert scenario.from_table(table).vehicles[0].e == -0.5


@pytest.mark.parametrize("limit", [math.pi / 2, 2.0, 10.0])
def test_steer_limit_below_a_right_angle(limit: float) -> None:
    table = paper()
    table["vehicle"]["steer_limit"] = limit
    raises(table, "vehicle.steer_limit: must be below π/2", repr(limit))


@pytest.mark.parametrize("value", [math.inf, -math.inf, math.nan])
def test_non_finite_numbers(value: float) -> None:
    table = paper()
    table["vehicle"]["l1"] = value
    raises(table, "vehicle.l1: must be finite")


def test_gains_must_be_positive() -> None:
    table = paper()
    table["control"]["k"] = -5.0
    raises(table, "control.k: must be > 0, got -5.0")
    table = paper()
    table["control"]["ks"] = -1
    raises(table, "control.ks: must be >= 0, got -1.0")
    table["control"]["ks"] = 0  # no anti-windup bleed is allowed
    assert scenario.from_table(table).control.ks == 0.0


def test_initial_steering_beyond_the_limit() -> None:
    table = paper()
    table["robots"][1]["pose"] = [0.0, 30.0, 0.0, -0.5]
    raises(table, "robots[2].pose: initial β = -0.5 exceeds steer_limit", "reduce it")
    table["robots"][1]["pose"] = [0.0, 30.0, 0.0, -math.pi / 8]  # exactly at the limit is fine
    assert scenario.from_table(table).poses[1, 3] == -math.pi / 8


def test_initial_steering_checked_against_the_robots_own_limit() -> None:
    table = paper()
    table["robots"][0]["steer_limit"] = 0.6
    table["robots"][0]["pose"] = [-30.0, 0.0, 0.0, 0.5]
    assert scenario.from_table(table).poses[0, 3] == 0.5


@pytest.mark.parametrize("duration", [-1.0, 0.0, -250])
def test_duration_must_be_positive(duration: float) -> None:
    table = paper()
    table["duration"] = duration
    raises(table, "duration: must be > 0")


def test_duration_must_be_a_multiple_of_record_dt() -> None:
    table = paper()
    table["duration"] = 1.005
    raises(table, "duration: must be a whole multiple of sim.record_dt = 0.01")
    table["sim"] = {"record_dt": 0.005}
    assert scenario.from_table(table).duration == 1.005


def test_dt_must_divide_record_dt() -> None:
    table = paper()
    table["sim"] = {"dt": 0.003, "record_dt": 0.01}
    raises(table, "sim.record_dt: must be a whole multiple of sim.dt = 0.003")
    table["sim"] = {"dt": 0.02, "record_dt": 0.01}  # record_dt shorter than dt
    raises(table, "sim.record_dt: must be a whole multiple")
    table["sim"] = {"dt": 0.0}
    raises(table, "sim.dt: must be > 0")
    table["sim"] = {"dt": 2.0, "record_dt": 2.0}
    raises(table, "sim.dt: must be <= 1.0")
    table["sim"] = {"dt": 0.002, "record_dt": 0.01}
    sim = scenario.from_table(table).sim
    assert (sim.dt, sim.record_dt) == (0.002, 0.01)


def test_metrics_tol_must_be_positive() -> None:
    table = paper()
    table["metrics"] = {"tol": 0}
    raises(table, "metrics.tol: must be > 0")


def test_seed_must_be_a_nonnegative_integer() -> None:
    table = paper()
    table["seed"] = -1
    raises(table, "seed: must be >= 0")
    table["seed"] = 1.5
    raises(table, "seed: expected an integer")


# -- missing sections and mode mismatches ----------------------------------------------------------


@pytest.mark.parametrize(
    ("key", "message"),
    [
        ("robots", "robots: missing; add one [[robots]] table"),
        ("control", "control: missing; add a [control] table with mode and k"),
        ("formation", "formation: missing; add a [formation] table"),
        ("trajectory", "trajectory: missing; marching mode needs a [trajectory] table"),
        ("name", "name: missing"),
        ("duration", "duration: missing; give a number in s"),
    ],
)
def test_missing_required_section(key: str, message: str) -> None:
    table = paper()
    del table[key]
    raises(table, message)


def test_empty_robot_list() -> None:
    table = paper()
    table["robots"] = []
    raises(table, "robots: missing")


@pytest.mark.parametrize("key", ["mode", "k"])
def test_missing_control_key(key: str) -> None:
    table = paper()
    del table["control"][key]
    raises(table, f"control.{key}: missing")


def test_formation_mode_parses_without_trajectory_and_leader() -> None:
    sc = scenario.from_table(formation_table())
    assert sc.control.mode == "formation"
    assert sc.trajectory is None


def test_trajectory_in_formation_mode() -> None:
    table = formation_table()
    table["trajectory"] = copy.deepcopy(PAPER["trajectory"])
    raises(table, "trajectory: only used in marching mode", "control.mode = 'marching'")


def test_leader_in_formation_mode() -> None:
    table = formation_table()
    table["control"]["leader"] = 3
    raises(table, "control.leader: only used in marching mode; remove it")


@pytest.mark.parametrize(("leader", "message"), [(4, "must be <= 3, got 4"), (0, "must be >= 1, got 0")])
def test_leader_out_of_range(leader: int, message: str) -> None:
    table = paper()
    table["control"]["leader"] = leader
    raises(table, f"control.leader: {message}")


def test_leader_defaults_to_the_last_robot() -> None:
    table = paper()
    del table["control"]["leader"]
    assert scenario.from_table(table).control.leader == 2


# -- formation graph -------------------------------------------------------------------------------


def test_disconnected_edges() -> None:
    table = paper()
    table["formation"] = {"edges": [[1, 2]], "offsets": [[1, 2, 0.0, -11.0]]}
    raises(table, "formation: the formation graph is not connected", "robot 3", "add an edge")


def test_conflicting_offsets() -> None:
    table = paper()
    table["formation"]["offsets"] = [*PAPER_OFFSETS, [1, 2, 0.0, 11.0]]  # c12 must be −c21 = (0, −11)
    raises(table, "formation: conflicting offsets", "edge (1, 2)", "c_2,1 = −c_1,2")


def test_open_cycle() -> None:
    table = paper()
    table["formation"]["offsets"] = [[2, 1, 0.0, 11.0], [3, 2, 16.5, -11.0], [3, 1, 16.5, 5.0]]
    raises(table, "formation: the offsets do not close the cycle", "eq. (11)", "(0, 5)")


def test_offset_for_a_pair_that_is_not_an_edge() -> None:
    table = paper()
    table["formation"] = {"graph": "path", "offsets": PAPER_OFFSETS}
    raises(table, "formation.offsets[2]: robots 3 and 1 are not linked by an edge")


def test_missing_offset_for_an_edge() -> None:
    table = paper()
    table["formation"]["offsets"] = PAPER_OFFSETS[:2]
    raises(table, "formation.offsets: no offset for edge (1, 3)")


def test_offsets_and_shape_are_exclusive() -> None:
    table = paper()
    table["formation"]["shape"] = [[0, 0], [0, 11], [16.5, 0]]
    raises(table, "formation: both 'offsets' and 'shape' are given")


def test_shape_instead_of_offsets_gives_the_same_graph() -> None:
    table = paper()
    # Desired α up to translation: α1 − α3 = (16.5, 0), α2 − α3 = (16.5, −11), shifted by (1, 2).
    table["formation"] = {"graph": "complete", "shape": [[17.5, 2.0], [17.5, -9.0], [1.0, 2.0]]}
    np.testing.assert_allclose(
        scenario.from_table(table).graph.relative_to(2), [[16.5, 0.0], [16.5, -11.0], [0.0, 0.0]]
    )


def test_robot_numbers_start_at_one_in_offsets() -> None:
    table = paper()
    table["formation"]["offsets"] = [[0, 1, 0.0, 11.0], *PAPER_OFFSETS[1:]]
    raises(table, "formation.offsets[0]: robot numbers start at 1")


def test_directed_graph_where_the_leader_does_not_reach_everyone() -> None:
    # 1 -> 2 -> 3: robot 3 reaches no one, so with leader 3 robots 1 and 2 never learn m(t).
    table = paper()
    table["formation"] = {
        "directed": True,
        "edges": [[1, 2], [2, 3]],
        "offsets": [[1, 2, 0.0, -11.0], [2, 3, 16.5, 11.0]],
    }
    raises(table, "formation: robots 1, 2 never receive the leader's (robot 3) information", "control.leader")
    table["control"]["leader"] = 1  # robot 1 reaches 2 and 3
    sc = scenario.from_table(table)
    assert sc.graph.directed and sc.control.leader == 0


def test_directed_graph_without_a_root_in_formation_mode() -> None:
    table = formation_table()
    table["formation"] = {
        "directed": True,
        "edges": [[1, 2], [3, 2]],  # 2 listens to 1 and 3, but neither 1 nor 3 hears anyone
        "offsets": [[1, 2, 0.0, -11.0], [3, 2, 16.5, -11.0]],
    }
    raises(table, "formation: the directed formation graph has no rooted spanning tree", "{1}", "{3}")


# -- syntax, names, paths --------------------------------------------------------------------------


def test_invalid_toml_syntax(tmp_path: Path) -> None:
    path = tmp_path / "broken.toml"
    path.write_text('name = "broken"\nduration = = 3\n', encoding="utf-8")
    with pytest.raises(ValueError, match=r"^broken\.toml: not valid TOML: .*line 2"):
        scenario.load(path)


def test_toml_that_is_not_utf8(tmp_path: Path) -> None:
    path = tmp_path / "latin1.toml"
    path.write_bytes(b'name = "caf\xe9"\n')
    with pytest.raises(ValueError, match=r"^latin1\.toml: not valid TOML"):
        scenario.load(path)


def test_unknown_scenario_name_lists_the_shipped_ones() -> None:
    with pytest.raises(ValueError, match=r"^scenario: 'paper_marchin' is neither") as info:
        scenario.load("paper_marchin")
    for name in scenario_files.available():
        assert name in str(info.value)


def test_missing_file() -> None:
    with pytest.raises(ValueError, match=r"^scenario: file '.*nope\.toml' not found"):
        scenario.load("/nonexistent/nope.toml")


@pytest.mark.parametrize("name", ["", "a/b", "..", ".hidden", "a\\b", "x:y", 'q"', "w*", "nul\x00"])
def test_bad_name(name: str) -> None:
    table = paper()
    table["name"] = name
    raises(table, "name: ", "must be a plain file name")


def test_name_must_be_a_string() -> None:
    table = paper()
    table["name"] = 7
    raises(table, "name: expected a string, got int 7")


# -- per-robot overrides ---------------------------------------------------------------------------


def test_robot_override_changes_only_that_robot() -> None:
    table = paper()
    table["robots"][1]["l3"] = 4.5
    table["robots"][2]["steer_limit"] = 0.2
    sc = scenario.from_table(table)
    np.testing.assert_array_equal(sc.vehicle_array("l3"), [3.0, 4.5, 3.0])
    np.testing.assert_array_equal(sc.vehicle_array("steer_limit"), [math.pi / 8, math.pi / 8, 0.2])
    # Every other key keeps the [vehicle] value.
    base = Vehicle(model="tricycle", l1=1.5, l3=3.0, e=0.5, steer_limit=PAPER["vehicle"]["steer_limit"])
    assert sc.vehicles[0] == base
    assert sc.vehicles[1] == Vehicle(**{**base.__dict__, "l3": 4.5})
    assert sc.vehicles[2] == Vehicle(**{**base.__dict__, "steer_limit": 0.2})
    # The controller sees the per-robot values.
    np.testing.assert_array_equal(sc.controller().l3, [3.0, 4.5, 3.0])


def test_robot_override_is_validated_with_the_robot_path() -> None:
    table = paper()
    table["robots"][2]["l3"] = -1.0
    raises(table, "robots[3].l3: must be > 0, got -1.0")


def test_unset_limit_reads_as_inf() -> None:
    sc = scenario.load("paper_marching")
    np.testing.assert_array_equal(sc.vehicle_array("max_speed"), [np.inf] * 3)
    np.testing.assert_array_equal(sc.vehicle_array("max_speed", none=-1.0), [-1.0] * 3)


# -- replace ---------------------------------------------------------------------------------------


def test_replace_revalidates() -> None:
    sc = scenario.load("paper_marching_saturated")
    short = sc.replace(duration=2.0)
    assert short.duration == 2.0
    assert sc.duration == 250.0  # the original is unchanged
    assert short.table["duration"] == 2.0 and sc.table["duration"] == 250.0
    assert short.source == sc.source
    np.testing.assert_array_equal(short.poses, sc.poses)
    with pytest.raises(ValueError, match=r"^duration: must be > 0, got -1\.0"):
        sc.replace(duration=-1.0)
    with pytest.raises(ValueError, match=r"^duration: must be a whole multiple of sim\.record_dt"):
        sc.replace(duration=2.003)
    with pytest.raises(ValueError, match=r"^duratoin: unknown key; did you mean 'duration'\?"):
        sc.replace(duratoin=2.0)


def test_scenario_is_frozen() -> None:
    sc = scenario.load("paper_marching")
    with pytest.raises(AttributeError):
        sc.duration = 3.0  # type: ignore[misc]


# -- Python scenarios ------------------------------------------------------------------------------


def test_python_scenario(tmp_path: Path) -> None:
    path = tmp_path / "mine.py"
    path.write_text(
        textwrap.dedent(
            """
            import math

            def scenario():
                return {
                    "name": "mine",
                    "duration": 3.0,
                    "vehicle": {"l3": 2.0, "steer_limit": math.pi / 6},
                    "control": {"mode": "formation", "k": 2.0},
                    "formation": {"graph": "ring", "shape": [[0, 0], [4, 0], [4, 4], [0, 4]]},
                    "robots": [{"pose": [float(i), 0.0, 0.0, 0.0]} for i in range(4)],
                }
            """
        ),
        encoding="utf-8",
    )
    sc = scenario.load(path)
    assert (sc.name, sc.num_robots, sc.duration, sc.control.k) == ("mine", 4, 3.0, 2.0)
    assert sc.source == path
    assert sc.vehicles[3].l3 == 2.0 and sc.vehicles[3].steer_limit == pytest.approx(math.pi / 6)
    np.testing.assert_array_equal(sc.poses[:, 0], [0, 1, 2, 3])


def test_shipped_python_scenario_is_seeded() -> None:
    a, b = scenario.load("formation_hexagon"), scenario.load("formation_hexagon")
    np.testing.assert_array_equal(a.poses, b.poses)
    assert a.num_robots == 6 and a.control.mode == "formation"


def test_python_script_without_scenario(tmp_path: Path) -> None:
    path = tmp_path / "plain.py"
    path.write_text("x = 1\n", encoding="utf-8")
    with pytest.raises(ValueError, match=r"^plain\.py: a scenario script must define scenario\(\)"):
        scenario.load(path)


def test_python_scenario_returning_a_list(tmp_path: Path) -> None:
    path = tmp_path / "lst.py"
    path.write_text("def scenario():\n    return [1]\n", encoding="utf-8")
    with pytest.raises(ValueError, match=r"^lst\.py: scenario\(\) must return a dict, got list"):
        scenario.load(path)


@pytest.mark.parametrize(
    ("source", "message"),
    [
        ("def scenario(:\n", r"^bad\.py: importing the script failed: SyntaxError"),
        ("raise RuntimeError('boom')\n", r"^bad\.py: importing the script failed: RuntimeError: boom"),
        ("def scenario():\n    return 1 / 0\n", r"^bad\.py: scenario\(\) failed: ZeroDivisionError"),
    ],
)
def test_python_scenario_that_raises(tmp_path: Path, source: str, message: str) -> None:
    path = tmp_path / "bad.py"
    path.write_text(source, encoding="utf-8")
    with pytest.raises(ValueError, match=message):
        scenario.load(path)


# -- property tests --------------------------------------------------------------------------------

# TOML-able values (no None), including the awkward ones: inf/nan, ints beyond float range, nesting.
_TEXT = st.text(st.characters(exclude_categories=("Cs",)), max_size=8)
_KEYS = st.one_of(
    st.sampled_from(
        [
            *scenario.TOP_KEYS,
            *Vehicle.KEYS,
            "pose",
            "mode",
            "k",
            "ks",
            "leader",
            "type",
            "radii",
            "omega",
            "center",
            "graph",
            "edges",
            "offsets",
            "shape",
            "directed",
            "dt",
            "record_dt",
            "tol",
        ]
    ),
    _TEXT,
)
_SCALARS = st.one_of(
    st.integers(),
    st.integers(min_value=-(2**63), max_value=2**63 - 1),
    st.sampled_from([0, 1, 2, 3, 4, -1, 10**400, -(10**400), 2**63, 2**1024]),
    st.floats(),
    st.sampled_from([0.0, -0.0, 1e-300, 1e300, math.pi / 2, 0.39269908169872414, 0.01, 1e-3]),
    _TEXT,
    st.booleans(),
)
_JUNK = st.recursive(
    _SCALARS,
    lambda inner: st.one_of(st.lists(inner, max_size=5), st.dictionaries(_KEYS, inner, max_size=4)),
    max_leaves=12,
)


def _paths(node: Any, prefix: tuple = ()) -> list[tuple]:
    """Every key/index path inside a nested dict/list table."""
    out = []
    items = node.items() if isinstance(node, dict) else enumerate(node) if isinstance(node, list) else []
    for key, value in items:
        out.append((*prefix, key))
        out.extend(_paths(value, (*prefix, key)))
    return out


def _containers(node: Any, prefix: tuple = ()) -> list[tuple]:
    """Paths of every dict inside the table (the root included)."""
    out = [prefix] if isinstance(node, dict) else []
    items = node.items() if isinstance(node, dict) else enumerate(node) if isinstance(node, list) else []
    for key, value in items:
        out.extend(_containers(value, (*prefix, key)))
    return out


def _get(node: Any, path: tuple) -> Any:
    for key in path:
        node = node[key]
    return node


@st.composite
def mutated_tables(draw: st.DrawFn) -> dict[str, Any]:
    """The paper's table (marching or formation mode) with 1-3 random deletions/replacements/additions."""
    table = paper() if draw(st.booleans()) else formation_table()
    for _ in range(draw(st.integers(1, 3))):
        op = draw(st.sampled_from(["delete", "set", "add"]))
        if op == "add":
            parent = _get(table, draw(st.sampled_from(_containers(table))))
            parent[draw(_KEYS)] = draw(_JUNK)
            continue
        paths = _paths(table)
        if not paths:
            break
        path = draw(st.sampled_from(paths))
        parent = _get(table, path[:-1])
        if op == "delete":
            del parent[path[-1]]
        else:
            parent[path[-1]] = draw(_JUNK)
    return table


def _check_from_table(table: Any) -> None:
    try:
        sc = scenario.from_table(table)
    except ValueError as err:
        message = str(err)
        assert message and "\n" not in message
        # Every message starts with a key path (or a section name) and a colon.
        assert re.match(r"^[^\s:][^:]*: ", message) or re.match(r'^\S*"(?:[^"\\]|\\.)*": ', message), message
        return
    assert isinstance(sc, Scenario)
    assert sc.poses.shape == (sc.num_robots, 4)
    assert sc.duration > 0 and math.isfinite(sc.duration)


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(mutated_tables())
def test_from_table_raises_only_value_error(table: dict[str, Any]) -> None:
    _check_from_table(table)


def test_a_formation_graph_of_the_wrong_type_is_a_value_error() -> None:
    """Found by the fuzzer above: the graph-size check ran before the parser and hashed the list."""
    table = scenario.load("paper_marching_saturated").table
    formation = {**table["formation"], "graph": []}
    with pytest.raises(ValueError, match=r"^formation\.graph: expected a string"):
        scenario.from_table({**table, "formation": formation})


@settings(max_examples=30, deadline=None)
@given(st.one_of(_JUNK, st.dictionaries(_KEYS, _JUNK, max_size=6)))
def test_from_table_on_pure_junk(table: Any) -> None:
    _check_from_table(table)


def _toml_string(text: str) -> str:
    out = []
    for ch in text:
        if ch in '"\\':
            out.append("\\" + ch)
        elif ord(ch) < 0x20 or ord(ch) == 0x7F:
            out.append(f"\\u{ord(ch):04x}")
        else:
            out.append(ch)
    return '"' + "".join(out) + '"'


def _toml_value(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        if math.isnan(value):
            return "nan"
        if math.isinf(value):
            return "inf" if value > 0 else "-inf"
        return repr(value)
    if isinstance(value, str):
        return _toml_string(value)
    if isinstance(value, list):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    if isinstance(value, dict):
        return "{" + ", ".join(f"{_toml_string(k)} = {_toml_value(v)}" for k, v in value.items()) + "}"
    raise TypeError(type(value))


def to_toml(table: dict[str, Any]) -> str:
    """A tiny TOML writer: scalars and inline values first, then [tables] and [[arrays of tables]]."""
    head, tail = [], []
    for key, value in table.items():
        if isinstance(value, dict):
            tail.append(f"[{_toml_string(key)}]")
            tail.extend(f"{_toml_string(k)} = {_toml_value(v)}" for k, v in value.items())
        elif isinstance(value, list) and value and all(isinstance(v, dict) for v in value):
            for entry in value:
                tail.append(f"[[{_toml_string(key)}]]")
                tail.extend(f"{_toml_string(k)} = {_toml_value(v)}" for k, v in entry.items())
        else:
            head.append(f"{_toml_string(key)} = {_toml_value(value)}")
    return "\n".join([*head, *tail]) + "\n"


def test_toml_writer_round_trips_the_paper_table() -> None:
    assert tomllib.loads(to_toml(PAPER)) == PAPER
    assert tomllib.loads(to_toml({"a": [{"b": 'x"\\\n\x7f'}], "c": {"d": [1, [2.5]]}})) == {
        "a": [{"b": 'x"\\\n\x7f'}],
        "c": {"d": [1, [2.5]]},
    }


@st.composite
def toml_texts(draw: st.DrawFn) -> str:
    """TOML text of a mutated table, sometimes corrupted character by character."""
    text = to_toml(draw(mutated_tables()))
    for _ in range(draw(st.integers(0, 2))):
        at = draw(st.integers(0, len(text)))
        cut = draw(st.integers(0, 3))
        text = (
            text[:at]
            + draw(st.sampled_from(["", "=", "[", "]", '"', "\n", "{", ",", "x"]))
            + text[at + cut :]
        )
    return text


@settings(
    max_examples=150,
    deadline=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture],
)
@given(toml_texts())
def test_load_raises_only_value_error(tmp_path: Path, text: str) -> None:
    path = tmp_path / "fuzz.toml"
    path.write_text(text, encoding="utf-8")
    try:
        sc = scenario.load(path)
    except ValueError as err:
        message = str(err)
        assert message and "\n" not in message
        assert re.match(r"^[^\s:][^:]*: ", message) or re.match(r'^\S*"(?:[^"\\]|\\.)*": ', message), message
        return
    assert isinstance(sc, Scenario)
    assert sc.source == path
