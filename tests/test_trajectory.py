"""Tests for carform_mj.trajectory: exact derivatives, closed forms, the spline time law, config."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from carform_mj.trajectory import (
    Circle,
    Constant,
    Ellipse,
    Lemniscate,
    Line,
    Ramped,
    Spline,
    Trajectory,
    from_config,
)

PAPER = {"type": "ellipse", "center": [0.0, 0.0], "radii": [30.0, 15.0], "omega": 0.05235987755982988}
# A path with sharp (~90 degree) turns, travelled at varying speed, open and closed.
TURNS = [[0.0, 0.0], [10.0, 0.0], [15.0, 5.0], [10.0, 12.0], [0.0, 8.0]]
TURN_SPEEDS = [1.0, 2.0, 3.0, 1.0, 0.5]

EXAMPLES = {
    "ellipse": Ellipse((0, 0), (30, 15), math.pi / 60),
    "ellipse-shifted": Ellipse((3, -2), (5, 8), -0.7, phase=1.1),
    "circle": Circle((1, 2), 4.0, 0.3, phase=-0.4),
    "line": Line((1, -1), (0.5, 2.0)),
    "lemniscate": Lemniscate((2, 3), 10.0, 0.2, phase=0.3),
    "constant": Constant((4, 5)),
    "spline-constant-speed": Spline(TURNS, 2.0),
    "spline-open": Spline(TURNS, TURN_SPEEDS),
    "spline-closed": Spline(TURNS, TURN_SPEEDS, closed=True),
    "spline-two-points": Spline([[0, 0], [3, 4]], [1.0, 3.0]),
    "ramped-circle": Ramped(Circle((1, 2), 4.0, 0.3, phase=-0.4), 5.0),
    "ramped-spline": Ramped(Spline(TURNS, TURN_SPEEDS), 2.0),
}


def _horizon(traj: Trajectory) -> float:
    return getattr(traj, "duration", 60.0)


def _times(traj: Trajectory, n: int = 1999) -> np.ndarray:
    """Times from well before 0 to well past the end of a spline, offset to avoid table nodes."""
    end = _horizon(traj)
    return np.linspace(-0.3 * end, 1.3 * end, n) + 1e-3 * math.sqrt(2)


@pytest.mark.parametrize("name", EXAMPLES)
def test_velocity_is_derivative_of_position(name):
    traj = EXAMPLES[name]
    t = _times(traj)
    h = 1e-5
    numeric = (traj.position(t + h) - traj.position(t - h)) / (2 * h)
    velocity = traj.velocity(t)
    scale = max(np.abs(velocity).max(), 1.0)
    np.testing.assert_allclose(velocity, numeric, rtol=1e-6, atol=1e-6 * scale)


@pytest.mark.parametrize("name", EXAMPLES)
@pytest.mark.parametrize("shape", [(), (7,), (3, 4)])
def test_vectorized_shapes(name, shape):
    traj = EXAMPLES[name]
    t = np.linspace(-5.0, 80.0, math.prod(shape)).reshape(shape)
    position, velocity = traj.sample(t)
    assert position.shape == velocity.shape == (*shape, 2)
    np.testing.assert_array_equal(position, traj.position(t))
    np.testing.assert_array_equal(velocity, traj.velocity(t))
    # element-wise: evaluating one instant at a time gives the same numbers
    flat = t.ravel()
    np.testing.assert_allclose(position.reshape(-1, 2), [traj.position(float(x)) for x in flat], rtol=1e-12)


def test_python_scalars_and_lists():
    traj = EXAMPLES["ellipse"]
    assert traj.position(0).shape == (2,)
    assert traj.velocity([0, 1]).shape == (2, 2)


# ----------------------------------------------------------------------------- closed forms


def test_paper_ellipse():
    traj = from_config(PAPER)
    assert traj == Ellipse((0.0, 0.0), (30.0, 15.0), math.pi / 60)
    np.testing.assert_allclose(traj.position(0.0), [30.0, 0.0])
    np.testing.assert_allclose(traj.position(30.0), [0.0, 15.0], atol=1e-12)  # a quarter period
    np.testing.assert_allclose(traj.velocity(0.0), [0.0, 15.0 * math.pi / 60])
    np.testing.assert_allclose(traj.position(120.0), traj.position(0.0), atol=1e-12)  # period 120 s


def test_ellipse_starts_at_center_plus_a():
    traj = Ellipse((3, -2), (5, 8), 0.7)
    np.testing.assert_allclose(traj.position(0.0), [8.0, -2.0])


def test_circle_speed_and_radius():
    traj = EXAMPLES["circle"]
    t = _times(traj)
    position, velocity = traj.sample(t)
    np.testing.assert_allclose(np.linalg.norm(position - (1, 2), axis=-1), 4.0)
    np.testing.assert_allclose(np.linalg.norm(velocity, axis=-1), 0.3 * 4.0)
    np.testing.assert_allclose(np.sum((position - (1, 2)) * velocity, axis=-1), 0.0, atol=1e-12)


def test_line():
    traj = Line((1, -1), (0.5, 2.0))
    np.testing.assert_allclose(traj.position([0.0, 2.0, -4.0]), [[1, -1], [2, 3], [-1, -9]])
    np.testing.assert_array_equal(traj.velocity([0.0, 7.0]), [[0.5, 2.0], [0.5, 2.0]])


def test_constant():
    traj = Constant((4, 5))
    t = np.linspace(-3, 3, 5)
    np.testing.assert_array_equal(traj.position(t), np.tile([4.0, 5.0], (5, 1)))
    np.testing.assert_array_equal(traj.velocity(t), np.zeros((5, 2)))


def test_lemniscate_passes_center_twice_per_period():
    omega, phase, size = 0.2, 0.3, 10.0
    traj = Lemniscate((2, 3), size, omega, phase)
    period = 2 * math.pi / omega
    crossings = (np.array([0.0, math.pi, 2 * math.pi]) - phase) / omega
    np.testing.assert_allclose(traj.position(crossings), np.tile([2.0, 3.0], (3, 1)), atol=1e-12)
    # it crosses itself: the two passes have mirrored directions (1, 1) and (-1, 1)
    v0, v1, _ = traj.velocity(crossings)
    np.testing.assert_allclose(v0, omega * size * np.array([1.0, 1.0]))
    np.testing.assert_allclose(v1, omega * size * np.array([-1.0, 1.0]))
    # and nowhere else within one period
    t = np.linspace(crossings[0], crossings[0] + period, 100001)
    near = np.linalg.norm(traj.position(t) - (2, 3), axis=-1) < 0.1
    assert np.count_nonzero(np.diff(near.astype(int)) == 1) == 2
    assert np.abs(traj.position(t) - (2, 3)).max(axis=0) == pytest.approx([size, size / 2], rel=1e-6)


# ----------------------------------------------------------------------------- spline


@pytest.mark.parametrize("closed", [False, True])
def test_spline_passes_waypoints_at_their_times(closed):
    traj = Spline(TURNS, TURN_SPEEDS, closed=closed)
    times = traj.waypoint_times
    assert times.shape == (len(TURNS),)
    assert times[0] == 0.0 and np.all(np.diff(times) > 0)
    np.testing.assert_allclose(traj.position(times), TURNS, atol=1e-9)
    # per-waypoint speeds are reproduced exactly there
    np.testing.assert_allclose(np.linalg.norm(traj.velocity(times), axis=-1), TURN_SPEEDS, rtol=1e-9)


def test_spline_constant_speed_along_whole_path():
    traj = Spline(TURNS, 2.0)
    t = np.linspace(-2.0, traj.duration + 2.0, 200001)
    np.testing.assert_allclose(np.linalg.norm(traj.velocity(t), axis=-1), 2.0, rtol=1e-6)
    assert traj.duration == pytest.approx(traj.length / 2.0, rel=1e-12)


def test_spline_speed_is_interpolated_between_waypoints():
    traj = Spline(TURNS, TURN_SPEEDS)
    for k, (start, end) in enumerate(zip(traj.waypoint_times[:-1], traj.waypoint_times[1:], strict=True)):
        speed = np.linalg.norm(traj.velocity(np.linspace(start, end, 501)), axis=-1)
        low, high = sorted(TURN_SPEEDS[k : k + 2])
        assert low - 1e-6 <= speed.min() and speed.max() <= high + 1e-6


@pytest.mark.parametrize("name", ["spline-open", "spline-closed", "spline-constant-speed"])
def test_spline_length_matches_polyline(name):
    traj = EXAMPLES[name]
    dense = traj.position(np.linspace(0.0, traj.duration, 400001))
    assert traj.length == pytest.approx(np.linalg.norm(np.diff(dense, axis=0), axis=-1).sum(), rel=1e-8)


def test_spline_closed_through_circle_points():
    angles = np.linspace(0, 2 * np.pi, 24, endpoint=False)
    traj = Spline(10 * np.column_stack([np.cos(angles), np.sin(angles)]), 1.5, closed=True)
    assert traj.length == pytest.approx(20 * np.pi, rel=1e-4)
    t = np.linspace(0, traj.duration, 10001)
    np.testing.assert_allclose(np.linalg.norm(traj.position(t), axis=-1), 10.0, rtol=1e-4)


def test_two_point_spline_is_a_straight_segment():
    traj = Spline([[0, 0], [3, 4]], 2.0)
    assert traj.length == pytest.approx(5.0, rel=1e-12)
    np.testing.assert_allclose(traj.position(1.25), [1.5, 2.0])
    np.testing.assert_allclose(traj.velocity(1.25), [1.2, 1.6])


@pytest.mark.parametrize("name", ["spline-open", "spline-closed", "spline-constant-speed"])
def test_spline_velocity_is_continuous(name):
    traj = EXAMPLES[name]
    # Consecutive samples 2e-5 s apart: every table node and knot lies between two of them, so a
    # jump anywhere would show; the smooth change is bounded by spacing * |m''| (~1e-4 here).
    t = np.arange(-1.0, traj.duration + 1.0, 2e-5)
    assert np.abs(np.diff(traj.velocity(t), axis=0)).max() < 1e-3
    at_waypoints = traj.waypoint_times
    jump = traj.velocity(at_waypoints + 1e-9) - traj.velocity(at_waypoints - 1e-9)
    assert np.abs(jump).max() < 1e-6


def test_closed_spline_is_periodic():
    traj = EXAMPLES["spline-closed"]
    t = np.linspace(-50.0, 50.0, 1001)
    for shift in (traj.duration, -2 * traj.duration):
        np.testing.assert_allclose(traj.position(t + shift), traj.position(t), atol=1e-9)
        np.testing.assert_allclose(traj.velocity(t + shift), traj.velocity(t), atol=1e-9)


def test_open_spline_extrapolates_along_end_tangents():
    traj = EXAMPLES["spline-open"]
    for end, direction in ((0.0, -1.0), (traj.duration, 1.0)):
        edge_position, edge_velocity = traj.sample(end)
        speed = TURN_SPEEDS[0] if end == 0.0 else TURN_SPEEDS[-1]
        assert np.linalg.norm(edge_velocity) == pytest.approx(speed, rel=1e-12)
        beyond = end + direction * np.array([1e-6, 0.5, 3.0, 40.0])
        np.testing.assert_allclose(
            traj.position(beyond), edge_position + np.outer(beyond - end, edge_velocity), atol=1e-9
        )
        np.testing.assert_allclose(traj.velocity(beyond), np.tile(edge_velocity, (4, 1)), atol=1e-9)
    # the start tangent is the spline's: heading from waypoint 0 towards (roughly) waypoint 1
    assert traj.velocity(-5.0)[0] > 0.9 * TURN_SPEEDS[0]


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"waypoints": [[0, 0]], "speed": 1.0}, "waypoints: an open path needs at least 2"),
        ({"waypoints": [[0, 0], [1, 0]], "speed": 1.0, "closed": True}, "closed path needs at least 3"),
        ({"waypoints": [0, 0, 1], "speed": 1.0}, r"waypoints: expected an array of shape \(K, 2\)"),
        ({"waypoints": [[0, 0], [0, 0], [1, 1]], "speed": 1.0}, "waypoints 0 and 1 coincide"),
        ({"waypoints": [[0, 0], [1, 0], [0, 0]], "speed": 1.0}, "waypoints: the spline nearly stops"),
        ({"waypoints": [[0, 0], [1, 0]], "speed": 0.0}, "speed: every speed must be > 0"),
        ({"waypoints": [[0, 0], [1, 0]], "speed": [1.0, 2.0, 3.0]}, "speed: give one number or one per"),
        ({"waypoints": [[0, 0], [1, 0]], "speed": 1.0, "closed": "yes"}, "closed: expected true or false"),
        ({"waypoints": [[0, 0], [1, np.nan]], "speed": 1.0}, "waypoints: every entry must be finite"),
    ],
)
def test_spline_constructor_errors(kwargs, match):
    with pytest.raises(ValueError, match=match):
        Spline(**kwargs)


@pytest.mark.parametrize(
    ("make", "match"),
    [
        (lambda: Ellipse((0, 0), (30, -15), 1.0), "radii: both entries must be > 0"),
        (lambda: Ellipse((0, 0, 0), (30, 15), 1.0), r"center: expected a pair \[x, y\]"),
        (lambda: Circle((0, 0), 2.0, 0.0), "omega: must be non-zero"),
        (lambda: Circle((0, 0), "big", 1.0), "radius: expected a number"),
        (lambda: Lemniscate((0, 0), -1.0, 1.0), "size: must be > 0"),
        (lambda: Line((0, 0), (1, math.inf)), "vel: every entry must be finite"),
        (lambda: Constant(None), "point: expected a pair"),
        (lambda: Constant((True, False)), "point: expected a pair"),
        (lambda: Constant([[0, 1], [2]]), "point: expected a pair"),
    ],
)
def test_constructor_errors_name_the_field(make, match):
    with pytest.raises(ValueError, match=match):
        make()


def test_constructors_normalize_to_tuples():
    traj = Circle(np.array([1, 2]), np.float32(3), 1)
    assert traj == Circle((1.0, 2.0), 3.0, 1.0)
    assert hash(traj) == hash(Circle((1.0, 2.0), 3.0, 1.0))
    assert Spline(np.array(TURNS), np.array(TURN_SPEEDS)).speed == tuple(TURN_SPEEDS)


# ----------------------------------------------------------------------------- configuration


@pytest.mark.parametrize(
    ("table", "expected"),
    [
        (PAPER, Ellipse((0, 0), (30, 15), math.pi / 60)),
        ({"type": "ellipse", "radii": [2, 1], "omega": -1, "phase": 0.5}, Ellipse((0, 0), (2, 1), -1, 0.5)),
        ({"type": "circle", "center": [1, 2], "radius": 3, "omega": 0.5}, Circle((1, 2), 3, 0.5)),
        ({"type": "circle", "radius": 3, "omega": 0.5}, Circle((0, 0), 3, 0.5)),
        ({"type": "line", "start": [1, 2], "velocity": [0.5, 0]}, Line((1, 2), (0.5, 0))),
        ({"type": "lemniscate", "size": 20, "omega": 0.1}, Lemniscate((0, 0), 20, 0.1)),
        ({"type": "constant", "point": [3, 4]}, Constant((3, 4))),
        ({"type": "spline", "waypoints": TURNS, "speed": 2}, Spline(TURNS, 2.0)),
        (
            {"type": "spline", "waypoints": TURNS, "speed": TURN_SPEEDS, "closed": True},
            Spline(TURNS, TURN_SPEEDS, closed=True),
        ),
    ],
)
def test_from_config(table, expected):
    assert from_config(table) == expected
    assert Trajectory.from_config(table) == expected


_ELLIPSE = {"type": "ellipse", "radii": [1, 1], "omega": 1}
_SPLINE = {"type": "spline", "waypoints": TURNS, "speed": 1}


@pytest.mark.parametrize(
    ("table", "match"),
    [
        ({**_ELLIPSE, "type": "elipse"}, "type: 'elipse' is not known; did you mean 'ellipse'"),
        ({"radii": [1, 1]}, "type: missing"),
        ({"type": 3}, "type: expected a string"),
        ({**_ELLIPSE, "omgea": 2}, "omgea: unknown key; did you mean 'omega'"),
        (
            {**_ELLIPSE, "type": "circle", "radius": 1},
            "radii: unknown key; .*center, omega, phase, radius, ramp, type",
        ),
        (
            {"type": "line", "start": [0, 0], "vel": [1, 0]},
            "vel: unknown key; accepted keys: ramp, start, type, velocity",
        ),
        ({"type": "ellipse", "radii": [1, 1]}, "omega: missing; give a number in rad/s"),
        ({"type": "spline", "waypoints": TURNS}, "speed: missing"),
        ({**_ELLIPSE, "omega": "fast"}, "omega: expected a number, got str"),
        ({**_ELLIPSE, "omega": True}, "omega: expected a number, got bool"),
        ({**_ELLIPSE, "radii": [1, 2, 3]}, r"radii: expected .*shape \(2\)"),
        ({**_ELLIPSE, "radii": [[1, 2]]}, r"radii: expected .*shape \(2\)"),
        ({**_SPLINE, "waypoints": [1, 2, 3]}, r"waypoints: expected .*\(N x 2\)"),
        ({**_ELLIPSE, "omega": 0}, "omega: must be non-zero"),
        ({**_ELLIPSE, "radii": [1, -1]}, "radii: both entries must be > 0"),
        ({"type": "circle", "radius": 0, "omega": 1}, "radius: must be > 0"),
        ({**_SPLINE, "speed": -1}, "speed: every speed must be > 0"),
        ({**_SPLINE, "speed": [1, 2]}, "speed: give one number or one per waypoint"),
        ({**_SPLINE, "waypoints": [[0, 0], [1, 1], [1, 1]]}, "waypoints: waypoints 1 and 2 coincide"),
        (
            {**_SPLINE, "waypoints": [[0, 0], [1, 0], [1, 1], [0, 0]], "closed": True},
            "waypoints: waypoints 3 and 0 coincide .*closed path returns to its first waypoint",
        ),
        ({**_SPLINE, "closed": 1}, "closed: expected true or false"),
        ({**_ELLIPSE, "ramp": -1.0}, "ramp: must be >= 0"),
        ({**_ELLIPSE, "ramp": "slow"}, "ramp: expected a number, got str"),
    ],
)
def test_from_config_errors(table, match):
    with pytest.raises(ValueError, match=rf"^trajectory\.{match}"):
        from_config(table)


def test_from_config_rejects_a_non_table():
    with pytest.raises(ValueError, match=r"^trajectory: expected a table, got list"):
        from_config(["ellipse"])


def test_from_config_uses_where():
    with pytest.raises(ValueError, match=r"^scenario\.reference\.omega: "):
        from_config({"type": "circle", "radius": 1, "omega": 0}, where="scenario.reference")


# Numbers are rounded to 1e-3 so that the property explores the structure of tables rather than
# float extremes (a speed of 1e-300 m/s overflows the traversal time, as it should).
_NUMBERS = st.one_of(st.integers(-20, 20), st.floats(-50, 50).map(lambda x: round(x, 3)))
_POINTS = st.lists(_NUMBERS, min_size=2, max_size=2)
_JUNK = st.one_of(
    st.none(),
    st.booleans(),
    st.text(max_size=4),
    st.lists(_NUMBERS, max_size=4),
    st.lists(st.lists(_NUMBERS, max_size=3), max_size=4),
    st.lists(st.lists(st.lists(_NUMBERS, max_size=2), max_size=2), max_size=2),
    st.dictionaries(st.text(max_size=3), _NUMBERS, max_size=2),
)
_VALUE_OF_KEY = {
    "center": _POINTS,
    "radii": _POINTS,
    "start": _POINTS,
    "velocity": _POINTS,
    "point": _POINTS,
    "radius": _NUMBERS,
    "size": _NUMBERS,
    "omega": _NUMBERS,
    "phase": _NUMBERS,
    "waypoints": st.lists(_POINTS, min_size=2, max_size=6),
    "speed": st.one_of(_NUMBERS, st.lists(_NUMBERS, min_size=2, max_size=6)),
    "closed": st.booleans(),
}
_TYPE_NAMES = ["ellipse", "circle", "line", "lemniscate", "constant", "spline"]


@st.composite
def _tables(draw):
    """Tables of a random type with a random subset of keys, each well-typed or (sometimes) junk."""
    kind = draw(st.sampled_from([*_TYPE_NAMES, "Ellipse", "bogus"]) | _JUNK)
    keys = draw(st.sets(st.sampled_from([*_VALUE_OF_KEY, "extra"]), max_size=6))
    table = {"type": kind} if draw(st.booleans()) or not keys else {}
    for key in keys:
        table[key] = draw(_VALUE_OF_KEY.get(key, _JUNK) | _JUNK)
    return table


@st.composite
def _valid_shaped_tables(draw):
    """Tables with exactly the keys a type needs and well-typed, mostly valid values."""
    kind = draw(st.sampled_from(_TYPE_NAMES))
    needed = {
        "ellipse": ["radii", "omega"],
        "circle": ["radius", "omega"],
        "line": ["start", "velocity"],
        "lemniscate": ["size", "omega"],
        "constant": ["point"],
        "spline": ["waypoints", "speed", "closed"],
    }[kind]
    positive = st.floats(0.01, 50).map(lambda x: round(x, 3))
    in_range = {"radii": st.lists(positive, min_size=2, max_size=2), "radius": positive, "size": positive}
    in_range["speed"] = positive | st.lists(positive, min_size=2, max_size=6)
    return {"type": kind, **{key: draw(in_range.get(key, _VALUE_OF_KEY[key])) for key in needed}}


@settings(max_examples=200, deadline=None)
@given(st.one_of(_tables(), _valid_shaped_tables(), _JUNK))
def test_from_config_never_fails_unexpectedly(table):
    try:
        traj = from_config(table)
    except ValueError:
        return
    assert isinstance(traj, Trajectory)
    t = np.array([-3.0, 0.0, 1.7, 250.0])
    position, velocity = traj.sample(t)
    assert position.shape == velocity.shape == (4, 2)
    assert np.all(np.isfinite(position)) and np.all(np.isfinite(velocity))


def test_ramp_starts_from_rest_and_then_runs_half_a_ramp_behind():
    inner = Circle((1, 2), 4.0, 0.5, phase=0.3)
    ramp = 3.0
    traj = Ramped(inner, ramp)
    t0, md0 = traj.sample(0.0)
    np.testing.assert_array_equal(t0, inner.position(0.0))
    np.testing.assert_array_equal(md0, [0.0, 0.0])
    np.testing.assert_array_equal(traj.position(-2.0), inner.position(0.0))  # stands before t = 0
    after = np.linspace(ramp, 40.0, 101)
    np.testing.assert_allclose(traj.position(after), inner.position(after - ramp / 2), atol=1e-12)
    np.testing.assert_allclose(traj.velocity(after), inner.velocity(after - ramp / 2), atol=1e-12)


def test_ramp_speed_closed_form_on_a_circle():
    # |ṁ| = v·τ'(t), τ' = 3s² − 2s³: its largest change is 1.5·v/ramp, at s = 1/2.
    v, ramp = 2.0, 4.0
    traj = Ramped(Circle((0, 0), 20.0, v / 20.0), ramp)
    t = np.linspace(0.0, ramp, 401)
    s = t / ramp
    np.testing.assert_allclose(np.linalg.norm(traj.velocity(t), axis=-1), v * s * s * (3 - 2 * s), atol=1e-12)
    tau, rate = traj.clock(ramp / 2)  # half way up, at half the speed
    assert rate == 0.5
    np.testing.assert_allclose(traj.velocity(ramp / 2), Circle((0, 0), 20.0, 0.1).velocity(tau) / 2)
    change = np.diff(np.linalg.norm(traj.velocity(t), axis=-1)) / np.diff(t)
    assert change.max() == pytest.approx(1.5 * v / ramp, rel=1e-4)


def test_from_config_ramp():
    assert isinstance(from_config({**PAPER, "ramp": 0.0}), Ellipse)  # 0 (the default): no wrapper
    traj = from_config({**PAPER, "ramp": 6.0})
    assert traj == Ramped(Ellipse((0, 0), (30, 15), math.pi / 60), 6.0)
    assert traj.omega == math.pi / 60  # the scenario's aliasing check reads the inner curve's omega
    assert Ramped(Line((0, 0), (1, 0)), 1.0).omega is None
