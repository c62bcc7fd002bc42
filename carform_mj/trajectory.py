"""Marching reference trajectories m(t) [m] with their exact derivative m'(t) [m/s].

The marching law needs m(t) for the leader and m'(t) for every robot, with m' continuous. Each
:class:`Trajectory` returns both analytically -- ``velocity`` is the exact derivative of what
``position`` returns -- vectorized over time: ``t`` of shape ``(...)`` gives arrays of shape
``(..., 2)``.

Concrete trajectories are frozen dataclasses that validate their arguments (``ValueError`` naming
the field) and store them as plain tuples of floats. :func:`from_config` builds one from the
scenario's ``[trajectory]`` table, e.g. the paper's eq. (21)::

    [trajectory]
    type = "ellipse"            # ellipse | circle | line | lemniscate | constant | spline
    radii = [30.0, 15.0]        # m
    omega = 0.05235987755982988 # rad/s (pi / 60)

The keys of each type are its field names (``center`` defaults to ``[0, 0]``), except that
:class:`Line` stores its ``velocity`` key as ``vel``.
"""

from __future__ import annotations

import abc
import dataclasses
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from carform_mj.validation import (
    MAX_POSITION,
    MAX_SPEED,
    Key,
    check_keys,
    get_array,
    get_bool,
    get_float,
    get_str,
    key_error,
)

__all__ = [
    "Circle",
    "Constant",
    "Ellipse",
    "Lemniscate",
    "Line",
    "Ramped",
    "Spline",
    "Trajectory",
    "from_config",
]


class Trajectory(abc.ABC):
    """A reference point m(t) in the plane [m] and its velocity m'(t) [m/s], vectorized over t [s]."""

    def position(self, t: ArrayLike) -> np.ndarray:
        """m(t) [m], shape ``t.shape + (2,)``."""
        return self.sample(t)[0]

    def velocity(self, t: ArrayLike) -> np.ndarray:
        """m'(t) [m/s], shape ``t.shape + (2,)``: the exact derivative of :meth:`position`."""
        return self.sample(t)[1]

    def sample(self, t: ArrayLike) -> tuple[np.ndarray, np.ndarray]:
        """(m(t), m'(t)) together, each of shape ``t.shape + (2,)``."""
        return self._evaluate(np.asarray(t, dtype=np.float64))

    @abc.abstractmethod
    def _evaluate(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Position and velocity at the float array ``t``."""

    @staticmethod
    def from_config(table: Mapping[str, Any], where: str = "trajectory") -> Trajectory:
        """Build a trajectory from a ``[trajectory]`` TOML table (see :func:`from_config`)."""
        return from_config(table, where)


@dataclass(frozen=True)
class Ellipse(Trajectory):
    """m = center + (a cos(omega t + phase), b sin(omega t + phase)).

    center [m], radii = (a, b) [m] > 0, omega [rad/s] != 0 (negative runs clockwise), phase [rad].
    The paper's eq. (21) is ``Ellipse((0, 0), (30, 15), pi / 60)``.
    """

    center: tuple[float, float]
    radii: tuple[float, float]
    omega: float
    phase: float = 0.0

    def __post_init__(self) -> None:
        _set(
            self,
            center=_vector(self.center, "center"),
            radii=_vector(self.radii, "radii", positive=True),
            omega=_number(self.omega, "omega", nonzero=True),
            phase=_number(self.phase, "phase"),
        )

    def _evaluate(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return _ellipse(t, self.center, self.radii, self.omega, self.phase)


@dataclass(frozen=True)
class Circle(Trajectory):
    """m = center + radius (cos(omega t + phase), sin(omega t + phase)); speed |omega| radius.

    center [m], radius [m] > 0, omega [rad/s] != 0, phase [rad].
    """

    center: tuple[float, float]
    radius: float
    omega: float
    phase: float = 0.0

    def __post_init__(self) -> None:
        _set(
            self,
            center=_vector(self.center, "center"),
            radius=_number(self.radius, "radius", positive=True),
            omega=_number(self.omega, "omega", nonzero=True),
            phase=_number(self.phase, "phase"),
        )

    def _evaluate(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return _ellipse(t, self.center, (self.radius, self.radius), self.omega, self.phase)


@dataclass(frozen=True)
class Line(Trajectory):
    """m = start + vel t: constant velocity ``vel`` [m/s] through ``start`` [m] at t = 0.

    (The field is ``vel`` because ``velocity`` is the method; its TOML key is ``velocity``.)
    """

    start: tuple[float, float]
    vel: tuple[float, float]

    def __post_init__(self) -> None:
        _set(self, start=_vector(self.start, "start"), vel=_vector(self.vel, "vel"))

    def _evaluate(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        vel = np.asarray(self.vel)
        return self.start + vel * t[..., None], np.zeros((*t.shape, 2)) + vel


@dataclass(frozen=True)
class Lemniscate(Trajectory):
    """Figure-eight (lemniscate of Gerono): m = center + size (sin s, sin s cos s), s = omega t + phase.

    center [m], size [m] > 0 (half the width; the height is size / 2), omega [rad/s] != 0, phase
    [rad]. It passes the center at s = 0 and s = pi, i.e. twice per period 2 pi / |omega|.
    """

    center: tuple[float, float]
    size: float
    omega: float
    phase: float = 0.0

    def __post_init__(self) -> None:
        _set(
            self,
            center=_vector(self.center, "center"),
            size=_number(self.size, "size", positive=True),
            omega=_number(self.omega, "omega", nonzero=True),
            phase=_number(self.phase, "phase"),
        )

    def _evaluate(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        s = self.omega * t + self.phase
        a = self.size
        # sin s cos s = sin(2s) / 2, whose derivative is cos(2s)
        position = np.stack([a * np.sin(s), 0.5 * a * np.sin(2 * s)], axis=-1) + self.center
        velocity = self.omega * a * np.stack([np.cos(s), np.cos(2 * s)], axis=-1)
        return position, velocity


@dataclass(frozen=True)
class Constant(Trajectory):
    """m = point [m], m' = 0: a fixed rendezvous point."""

    point: tuple[float, float]

    def __post_init__(self) -> None:
        _set(self, point=_vector(self.point, "point"))

    def _evaluate(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        zeros = np.zeros((*t.shape, 2))
        return zeros + self.point, zeros


@dataclass(frozen=True)
class Spline(Trajectory):
    """A C2 cubic spline path through ``waypoints`` travelled at a prescribed speed.

    Path p(u): cubic spline through the waypoints, parametrized by cumulative chord length u [m],
    with natural ends (p'' = 0) when open and periodic when ``closed``. ``speed`` [m/s] > 0 is one
    number or one value per waypoint, interpolated linearly in arc length s between waypoints.

    Time law: du/dt = v(s(u)) / |p'(u)|. Arc length s(u) is a Gauss-Legendre quadrature of |p'|;
    since v is linear in s between waypoints, the time to go from s_a to s_b is exactly
    (s_b - s_a) / logmean(v_a, v_b). These give nodes (t_k, u_k, du/dt_k) on a fine table, and u(t)
    is the cubic Hermite interpolant of them, so u is C1 and m = p(u(t)), m' = p'(u(t)) u'(t) is the
    exact derivative of the returned m. The waypoints are table nodes: the path passes waypoint k at
    ``waypoint_times[k]`` with exactly its speed.

    Outside [0, duration] an open path continues in a straight line along its end tangent at the
    end speed (so m stays C1 for all t); a closed path repeats with period ``duration``.
    ``length`` [m] is the arc length of one traversal.
    """

    waypoints: tuple[tuple[float, float], ...]
    speed: float | tuple[float, ...]
    closed: bool = False
    length: float = field(init=False)
    duration: float = field(init=False)
    _path: _CubicPath = field(init=False, repr=False, compare=False)
    _clock: _Clock = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        if not isinstance(self.closed, bool | np.bool_):
            raise _FieldError("closed", f"expected true or false, got {self.closed!r}")
        closed = bool(self.closed)
        points = _floats(self.waypoints, "waypoints", "an array of shape (K, 2) of [x, y] in m")
        if points.ndim != 2 or points.shape[1] != 2:
            raise _FieldError("waypoints", f"expected an array of shape (K, 2) of [x, y], got {points.shape}")
        fewest = 3 if closed else 2
        if len(points) < fewest:
            kind = "a closed" if closed else "an open"
            raise _FieldError(
                "waypoints", f"{kind} path needs at least {fewest} waypoints, got {len(points)}"
            )
        speed = _floats(self.speed, "speed", "a number or one number per waypoint, in m/s")
        if speed.ndim > 1 or (speed.ndim == 1 and len(speed) != len(points)):
            raise _FieldError(
                "speed", f"give one number or one per waypoint ({len(points)}), got shape {speed.shape}"
            )
        if np.any(speed <= 0):
            raise _FieldError("speed", f"every speed must be > 0 m/s, got {speed.tolist()}")
        path = _CubicPath.through(points, closed)
        clock, length = _Clock.for_path(path, np.broadcast_to(speed, len(points)), closed)
        _set(
            self,
            waypoints=tuple(map(tuple, points.tolist())),
            speed=float(speed) if speed.ndim == 0 else tuple(speed.tolist()),
            closed=closed,
            length=length,
            duration=float(clock.t[-1]),
            _path=path,
            _clock=clock,
        )

    @property
    def waypoint_times(self) -> np.ndarray:
        """Time [s] at which the path passes each waypoint during the first traversal, shape (K,)."""
        return self._clock.t[::_STEPS_PER_SEGMENT][: len(self.waypoints)]

    def _evaluate(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        inside = np.mod(t, self.duration) if self.closed else np.clip(t, 0.0, self.duration)
        u, u_rate = self._clock(inside)
        position, tangent = self._path(u)
        velocity = tangent * u_rate[..., None]
        if not self.closed:  # beyond an end (t != inside), continue straight with the end velocity
            position = position + velocity * (t - inside)[..., None]
        return position, velocity


# Clock-table intervals per spline segment (the Hermite error of |m'| falls as their cube: ~1e-7
# relative at 128 on a path with ~90 degree turns) and Gauss-Legendre points per interval.
_STEPS_PER_SEGMENT = 128
_GAUSS_NODES, _GAUSS_WEIGHTS = np.polynomial.legendre.leggauss(6)
# |dp/du| is 1 on straight stretches (u is chord length); a value this small means the spline nearly
# stops and turns back, where du/dt = v / |dp/du| is ill-conditioned.
_MIN_TANGENT = 0.01


@dataclass(frozen=True, eq=False)
class _CubicPath:
    """Piecewise cubic p(u) = sum_j coef[i, j] (u - knots[i])^j on segment i = [knots[i], knots[i+1]]."""

    knots: np.ndarray  # (S + 1,) cumulative chord length [m]
    coef: np.ndarray  # (S, 4, 2)

    @classmethod
    def through(cls, points: np.ndarray, closed: bool) -> _CubicPath:
        """C2 cubic spline through ``points`` (K, 2): natural ends if open, periodic if closed."""
        ends = np.vstack([points, points[:1]]) if closed else points
        chord = np.linalg.norm(np.diff(ends, axis=0), axis=1)
        # Relative to the path's size (at least 1 m) so that coefficients ~ 1/chord cannot overflow.
        repeated = np.flatnonzero(chord <= 1e-9 * max(chord.sum(), 1.0))
        if repeated.size:
            k = int(repeated[0])
            nxt = (k + 1) % len(points)
            hint = " (a closed path returns to its first waypoint by itself)" if nxt == 0 else ""
            raise _FieldError(
                "waypoints", f"waypoints {k} and {nxt} coincide at {points[k].tolist()}; remove one{hint}"
            )
        slope = np.diff(ends, axis=0) / chord[:, None]
        # Unknowns: p'' at each waypoint. Continuity of p' at waypoint k gives
        # chord[k-1] M[k-1] + 2 (chord[k-1] + chord[k]) M[k] + chord[k] M[k+1] = 6 (slope[k] - slope[k-1]),
        # indices cyclic when closed; an open path adds M = 0 at both ends. The system is diagonally
        # dominant, and waypoint counts are small, so a dense solve is simplest.
        n = len(points)
        rows = np.arange(n) if closed else np.arange(1, n - 1)
        matrix = np.zeros((n, n))
        rhs = np.zeros((n, 2))
        matrix[rows, (rows - 1) % n] = chord[rows - 1]
        matrix[rows, rows] = 2.0 * (chord[rows - 1] + chord[rows])
        matrix[rows, (rows + 1) % n] = chord[rows]
        rhs[rows] = 6.0 * (slope[rows] - slope[rows - 1])
        if not closed:
            matrix[0, 0] = matrix[-1, -1] = 1.0
        second = np.linalg.solve(matrix, rhs)
        if closed:
            second = np.vstack([second, second[:1]])
        m0, m1, h = second[:-1], second[1:], chord[:, None]
        first = slope - h * (2.0 * m0 + m1) / 6.0
        coef = np.stack([ends[:-1], first, m0 / 2.0, (m1 - m0) / (6.0 * h)], axis=1)
        return cls(np.concatenate([[0.0], np.cumsum(chord)]), coef)

    def __call__(self, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """p(u) and dp/du, each of shape ``u.shape + (2,)``."""
        segment = np.clip(np.searchsorted(self.knots, u, side="right") - 1, 0, len(self.coef) - 1)
        c = self.coef[segment]
        x = (u - self.knots[segment])[..., None]
        point = c[..., 0, :] + x * (c[..., 1, :] + x * (c[..., 2, :] + x * c[..., 3, :]))
        tangent = c[..., 1, :] + x * (2.0 * c[..., 2, :] + 3.0 * x * c[..., 3, :])
        return point, tangent


@dataclass(frozen=True, eq=False)
class _Clock:
    """u(t) as the cubic Hermite interpolant of nodes (t, u, du/dt)."""

    t: np.ndarray
    u: np.ndarray
    rate: np.ndarray

    @classmethod
    def for_path(cls, path: _CubicPath, speeds: np.ndarray, closed: bool) -> tuple[_Clock, float]:
        """Nodes for travelling ``path`` with speed ``speeds`` at its waypoints; also the arc length."""
        fraction = np.arange(_STEPS_PER_SEGMENT) / _STEPS_PER_SEGMENT
        knots = path.knots
        u = np.append((knots[:-1, None] + np.diff(knots)[:, None] * fraction).ravel(), knots[-1])
        half = np.diff(u) / 2.0
        gauss_u = (u[:-1] + half) + half * _GAUSS_NODES[:, None]
        gauss_norm = np.linalg.norm(path(gauss_u)[1], axis=-1)
        node_norm = np.linalg.norm(path(u)[1], axis=-1)
        weakest = min(gauss_norm.min(), node_norm.min())
        if weakest < _MIN_TANGENT:
            k = int(np.argmin(node_norm)) // _STEPS_PER_SEGMENT
            raise _FieldError(
                "waypoints",
                f"the spline nearly stops between waypoints {k} and {(k + 1) % len(speeds)} "
                f"(|dp/du| = {weakest:.2g}): the path turns back there; add waypoints to round the turn",
            )
        s = np.concatenate([[0.0], np.cumsum(half * (_GAUSS_WEIGHTS @ gauss_norm))])
        knot_speeds = np.append(speeds, speeds[0]) if closed else speeds
        v = np.interp(s, s[::_STEPS_PER_SEGMENT], knot_speeds)
        t = np.concatenate([[0.0], np.cumsum(np.diff(s) / _log_mean(v[:-1], v[1:]))])
        return cls(t, u, v / node_norm), float(s[-1])

    def __call__(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """u(t) and du/dt for ``t`` within [self.t[0], self.t[-1]]."""
        j = np.clip(np.searchsorted(self.t, t, side="right") - 1, 0, len(self.t) - 2)
        dt = self.t[j + 1] - self.t[j]
        x = (t - self.t[j]) / dt
        u0, u1 = self.u[j], self.u[j + 1]
        d0, d1 = self.rate[j] * dt, self.rate[j + 1] * dt
        u = (1 - x) ** 2 * ((1 + 2 * x) * u0 + x * d0) + x**2 * ((3 - 2 * x) * u1 + (x - 1) * d1)
        du_dx = 6 * x * (x - 1) * (u0 - u1) + (1 - x) * (1 - 3 * x) * d0 + x * (3 * x - 2) * d1
        return u, du_dx / dt


@dataclass(frozen=True)
class Ramped(Trajectory):
    """``inner`` started from rest: m(t) = inner(τ(t)), with the clock τ ramping up over ``ramp`` [s].

    τ'(t) = 3s² − 2s³ for s = t/ramp ∈ [0, 1] and 1 after, so τ(t) = t³/ramp² − t⁴/(2·ramp³) and
    then t − ramp/2: the reference starts at rest, reaches the inner curve's speed at t = ramp and
    then runs ramp/2 behind the inner clock. ṁ = inner'(τ)·τ' and m̈ are continuous (τ'' = 6s(1 − s)
    /ramp is 0 at both ends); the ramp adds at most 1.5·|inner'|/ramp to the speed change. Before
    t = 0 the reference stands at inner(0).

    Physical cars start at rest (the MuJoCo backend's cars have zero velocity at t = 0); a reference
    that already moves asks them for an infinite acceleration. ``[trajectory] ramp`` makes it one
    they can give.
    """

    inner: Trajectory
    ramp: float

    def __post_init__(self) -> None:
        _set(self, ramp=_number(self.ramp, "ramp", positive=True))

    @property
    def omega(self) -> float | None:
        """The inner curve's angular speed [rad/s] (after the ramp), or None if it has none."""
        return getattr(self.inner, "omega", None)

    def clock(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(τ(t) [s], τ'(t) [1]) for the float array ``t`` [s]."""
        s = np.clip(t / self.ramp, 0.0, 1.0)
        rising = self.ramp * (s**3 - 0.5 * s**4)
        tau = np.where(t < self.ramp, rising, t - 0.5 * self.ramp)
        return tau, s * s * (3.0 - 2.0 * s)

    def _evaluate(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        tau, rate = self.clock(t)
        position, velocity = self.inner.sample(tau)
        return position, velocity * rate[..., None]


def speed_change(md_tab: ArrayLike, dt: float) -> np.ndarray:
    """d|ṁ|/dt [m/s²] over each control period from ṁ sampled every ``dt`` [s]: ``(K, 2)`` →
    ``(K,)``, ``(|ṁ_k| − |ṁ_{k−1}|)/dt`` and 0 at k = 0. The speed change every robot's α must
    follow (each tracks a translated copy of m(t)); the saturation-aware law's drives lead by it
    (:func:`carform_mj.kernels.reference_accel`, the compiled version)."""
    speed = np.hypot(*np.moveaxis(np.asarray(md_tab, dtype=np.float64), -1, 0))
    out = np.zeros_like(speed)
    out[..., 1:] = np.diff(speed, axis=-1) / dt
    return out


def _log_mean(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(b - a) / ln(b / a), the mean speed over an interval where speed is linear in distance."""
    ratio = b / a
    # Near a = b the formula is 0/0; the arithmetic mean is then within (ratio - 1)^2 / 12 of it.
    close = np.abs(ratio - 1.0) < 1e-6
    return np.where(close, 0.5 * (a + b), (b - a) / np.log(np.where(close, 2.0, ratio)))


def _ellipse(
    t: np.ndarray, center: tuple[float, float], radii: tuple[float, float], omega: float, phase: float
) -> tuple[np.ndarray, np.ndarray]:
    s = omega * t + phase
    cos, sin = np.cos(s), np.sin(s)
    a, b = radii
    position = np.stack([a * cos, b * sin], axis=-1) + center
    return position, omega * np.stack([-a * sin, b * cos], axis=-1)


# ----------------------------------------------------------------------------- validation


class _FieldError(ValueError):
    """A bad constructor argument; :func:`from_config` re-anchors it at the TOML key."""

    def __init__(self, name: str, message: str) -> None:
        super().__init__(f"{name}: {message}")
        self.name = name
        self.message = message


def _set(obj: object, **values: Any) -> None:
    """Store normalized values on a frozen dataclass."""
    for name, value in values.items():
        object.__setattr__(obj, name, value)


def _floats(value: Any, name: str, expected: str) -> np.ndarray:
    try:
        arr = np.asarray(value)
        numeric = arr.dtype.kind in "iuf"  # not bools, strings or objects
    except ValueError:  # ragged nesting
        numeric = False
    if not numeric:
        raise _FieldError(name, f"expected {expected}, got {value!r}")
    arr = arr.astype(np.float64)
    if not np.all(np.isfinite(arr)):
        raise _FieldError(name, f"every entry must be finite, got {value!r}")
    return arr


def _number(value: Any, name: str, *, positive: bool = False, nonzero: bool = False) -> float:
    arr = _floats(value, name, "a number")
    if arr.ndim != 0:
        raise _FieldError(name, f"expected a number, got {value!r}")
    if positive and arr <= 0:
        raise _FieldError(name, f"must be > 0, got {float(arr)!r}")
    if nonzero and arr == 0:
        raise _FieldError(name, "must be non-zero (for a point that does not move use type 'constant')")
    return float(arr)


def _vector(value: Any, name: str, *, positive: bool = False) -> tuple[float, float]:
    arr = _floats(value, name, "a pair [x, y]")
    if arr.shape != (2,):
        raise _FieldError(name, f"expected a pair [x, y], got shape {arr.shape}")
    if positive and np.any(arr <= 0):
        raise _FieldError(name, f"both entries must be > 0, got {arr.tolist()}")
    return (float(arr[0]), float(arr[1]))


# ----------------------------------------------------------------------------- configuration

TYPES: dict[str, type[Trajectory]] = {
    "ellipse": Ellipse,
    "circle": Circle,
    "line": Line,
    "lemniscate": Lemniscate,
    "constant": Constant,
    "spline": Spline,
}
KEY_OF_FIELD = {"vel": "velocity"}
"""The TOML key of a trajectory's field, where the two differ."""
_WORLD = f"|x|, |y| ≤ {MAX_POSITION:g} m"
KEY_DOCS = {
    "type": Key("string", "", "the curve (formulas below)", required=True, choices=tuple(TYPES)),
    "ramp": Key("float", "s", "start from rest: m(t) = curve(τ(t)), reaching the curve's speed at t = ramp "
                "and running ramp/2 behind its clock after (`Ramped` below)", default="`0`: no ramp",
                low=0.0),
    "center": Key("[x, y]", "m", "centre of an ellipse, circle or lemniscate", default="`[0, 0]`",
                  note=_WORLD),
    "radii": Key("[a, b]", "m", "semi-axes of an ellipse, along x and y", note=f"each > 0; {_WORLD}"),
    "radius": Key("float", "m", "radius of a circle", low=0.0, open_low=True, high=MAX_POSITION),
    "omega": Key("float", "rad/s", "angular rate of the curve's parameter (positive: counter-clockwise)",
                 nonzero=True),
    "phase": Key("float", "rad", "the curve's parameter at t = 0"),
    "size": Key("float", "m", "half the width of a lemniscate (its height is size/2)", low=0.0, open_low=True,
                high=MAX_POSITION),
    "start": Key("[x, y]", "m", "a line's point at t = 0", note=_WORLD),
    "velocity": Key("[vx, vy]", "m/s", "a line's constant velocity", note=f"|vx|, |vy| ≤ {MAX_SPEED:g} m/s"),
    "point": Key("[x, y]", "m", "the fixed point of a constant reference", note=_WORLD),
    "waypoints": Key("[[x, y], ...]", "m", "the spline's waypoints, in order",
                     note=f"at least 2 (3 when closed), no two in a row equal; {_WORLD}"),
    "speed": Key("float or [float, ...]", "m/s", "speed along the spline: one value, or one per waypoint "
                 "(linear in arc length between them)", low=0.0, open_low=True, high=MAX_SPEED),
    "closed": Key("bool", "", "`true`: a periodic spline back to the first waypoint; `false`: natural ends, "
                  "straight on along the end tangent after the last waypoint"),
}  # fmt: skip
"""What each ``[trajectory]`` key means (:class:`carform_mj.validation.Key`; the TOML keys, not the field
names). Which type takes which key: its fields (:data:`TYPES`, :data:`KEY_OF_FIELD`)."""


def _pair(what: str) -> Callable[[Mapping[str, Any], str, str], Any]:
    return lambda table, key, where: get_array(table, key, where, (2,), required=True, what=what)


def _real(unit: str) -> Callable[[Mapping[str, Any], str, str], Any]:
    return lambda table, key, where: get_float(table, key, where, required=True, unit=unit)


def _read_speed(table: Mapping[str, Any], key: str, where: str) -> Any:
    if isinstance(table.get(key), list):
        return get_array(table, key, where, (None,), what="of speeds in m/s, one per waypoint")
    return get_float(table, key, where, required=True, unit="m/s (or a list, one per waypoint)")


# Strict TOML typing per key (bools and strings are not numbers); ranges are checked by the classes.
_READERS: dict[str, Callable[[Mapping[str, Any], str, str], Any]] = {
    "center": _pair("[x, y] in m"),
    "radii": _pair("[a, b] in m"),
    "start": _pair("[x, y] in m"),
    "vel": _pair("[vx, vy] in m/s"),
    "point": _pair("[x, y] in m"),
    "radius": _real("m"),
    "size": _real("m"),
    "omega": _real("rad/s"),
    "phase": _real("rad"),
    "waypoints": lambda table, key, where: get_array(
        table, key, where, (None, 2), required=True, what="of [x, y] rows in m"
    ),
    "speed": _read_speed,
    "closed": lambda table, key, where: get_bool(table, key, where, False),
}


def from_config(table: Mapping[str, Any], where: str = "trajectory") -> Trajectory:
    """Build a trajectory from the scenario's ``[trajectory]`` table.

    ``type`` picks the class; the other keys are its fields (see the module docstring), and
    ``center`` defaults to ``[0, 0]``.

    Raises:
        ValueError: ``"<where>.<key>: <problem>; <fix>"`` for an unknown type or key, a missing
            required key, a wrong type or shape, or an out-of-range value.
    """
    if not isinstance(table, Mapping):
        raise ValueError(f"{where}: expected a table, got {type(table).__name__}")
    kind = get_str(table, "type", where, required=True, choices=TYPES)
    cls = TYPES[kind]
    init_fields = [f for f in dataclasses.fields(cls) if f.init]
    check_keys(table, ["type", "ramp", *(KEY_OF_FIELD.get(f.name, f.name) for f in init_fields)], where)
    ramp = get_float(table, "ramp", where, 0.0, nonnegative=True, unit="s")
    table = {"center": [0.0, 0.0], **table}  # the centred curves default to the origin, as in eq. (21)
    kwargs = {}
    for f in init_fields:
        key = KEY_OF_FIELD.get(f.name, f.name)
        if key in table or f.default is dataclasses.MISSING:
            kwargs[f.name] = _READERS[f.name](table, key, where)
    try:
        inner = cls(**kwargs)
    except _FieldError as err:
        raise key_error(where, KEY_OF_FIELD.get(err.name, err.name), err.message) from None
    return Ramped(inner, ramp) if ramp > 0.0 else inner
