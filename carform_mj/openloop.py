"""Open-loop driving: the ``[[control.inputs]]`` table of ``[control] mode = "open_loop"``.

No law runs: every robot follows rows ``{ t, speed, steer }`` (optionally ``robot = i``, 1-based
as everywhere in files), the front-wheel speed ``l3·v`` [m/s] and the steering-angle target β
[rad], piecewise constant from each row's ``t``. :func:`input_rows` validates the rows (errors
name the row's key and the fix), :func:`schedule` resolves them per robot, :func:`tables` puts
them on a backend's step grid (RK4 steps, control periods), and :func:`warnings` names rows
beyond a robot's limits, which the backends clip. The backends drive with them
(:mod:`carform_mj.backends.kinematic`, :mod:`carform_mj.backends.physics`); the schema is in
``docs/scenarios.md``, "Open-loop driving".
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from carform_mj import validation as cfg

if TYPE_CHECKING:
    from carform_mj.vehicle import Vehicle

OPEN_LOOP = "open_loop"
"""``[control] mode`` of driving without a law: every robot follows a table of inputs
(:class:`InputRow`), in every backend (docs/scenarios.md, "Open-loop driving")."""
INPUTS_DOC = cfg.Key("array of tables", "", "open_loop mode only: the input table, rows "
                     "`{ t, speed, steer }` (`[[control.inputs]]` below)",
                     default="required in open_loop mode")  # fmt: skip
"""``[control] inputs`` (:class:`carform_mj.validation.Key`; docs/scenario-reference.md)."""
INPUT_DOCS = {
    "t": cfg.Key("float", "s", "when the row takes effect (held until the next row for the same robot)",
                 required=True, low=0.0, note="increasing, one row per time; every robot needs a row at 0"),
    "speed": cfg.Key("float", "m/s", "front-wheel speed l3·v (negative: reversing)", required=True,
                     high=cfg.MAX_SPEED, magnitude=True,
                     note="clipped to the robot's max_speed, with a warning"),
    "steer": cfg.Key("float", "rad", "steering-angle target β", required=True, high=math.pi / 2,
                     open_high=True, magnitude=True, note="≤ the robot's steer_limit where set"),
    "robot": cfg.Key("int", "", "the row applies to this robot only (1-based)", default="every robot", low=1,
                     note="≤ N"),
}  # fmt: skip
"""The keys of a ``[[control.inputs]]`` row (:class:`carform_mj.validation.Key`)."""
INPUT_KEYS = tuple(INPUT_DOCS)
LAW_KEYS = ("k", "ks", "leader", "feedforward", "steer_feedback", "law", "stall_speed")
"""``[control]`` keys of the laws, refused in open-loop mode."""


@dataclass(frozen=True)
class InputRow:
    """One ``[[control.inputs]]`` row of an open-loop scenario: from ``t`` on, the front-wheel speed
    and the steering-angle target of one robot, or of every robot.

    Attributes:
        t: when the row takes effect [s], >= 0.
        speed: front-wheel speed ``l3·v`` [m/s] (negative: reversing).
        steer: steering-angle target β [rad].
        robot: the 0-based robot it applies to; ``None`` for every robot.
    """

    t: float
    speed: float
    steer: float
    robot: int | None = None


def schedule(inputs: Sequence[InputRow], n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The open-loop inputs of ``n`` robots, piecewise constant on the union of the rows' times.

    At time t, robot i follows the latest row (largest ``row.t <= t``) among the rows for every
    robot and its own rows; at equal times its own row wins.

    Returns:
        ``t`` ``(K,)`` increasing from 0 [s], ``speed`` ``(K, N)`` front-wheel speeds [m/s] and
        ``steer`` ``(K, N)`` steering targets [rad]: robot i's inputs from ``t[k]`` until
        ``t[k + 1]`` (the last until the end).
    """
    times = sorted({row.t for row in inputs})
    slot = {t: k for k, t in enumerate(times)}
    speed = np.full((len(times), n), np.nan)
    steer = np.full((len(times), n), np.nan)
    # In time order, each row from its slot on; a robot's own row after the shared one of its t.
    for row in sorted(inputs, key=lambda r: (r.t, r.robot is not None)):
        cols = slice(None) if row.robot is None else row.robot
        speed[slot[row.t] :, cols] = row.speed
        steer[slot[row.t] :, cols] = row.steer
    return np.array(times, dtype=np.float64), speed, steer


def input_rows(
    table: Mapping[str, Any], n: int, where: str = "control", vehicles: Sequence[Vehicle] | None = None
) -> tuple[InputRow, ...]:
    """Validate ``[[control.inputs]]`` (``table["inputs"]``) into :class:`InputRow`\\ s.

    Each row is ``{t, speed, steer}`` with an optional 1-based ``robot``. The rows for every robot,
    and each robot's own rows, are listed in increasing ``t``; every robot has a row at t = 0 (its
    own or one for all: nothing is assumed before it). ``|steer| < π/2``, and with ``vehicles``
    within each robot's ``steer_limit`` where it is set. A speed beyond a robot's ``max_speed`` is
    taken and clipped to it, as the law's commands are (:func:`tables`; a warning,
    :func:`warnings`), so that ``carform compare``'s speed bound applies to it too.

    Raises:
        ValueError: naming the row's key (``control.inputs[2].t: ...``) and the fix.
    """
    entries = table.get("inputs")
    if not isinstance(entries, list) or not entries:
        raise cfg.key_error(where, "inputs", "missing; open_loop mode needs [[control.inputs]] rows "
                            "{ t = 0.0, speed = m/s, steer = rad } (optionally robot = i)")  # fmt: skip
    rows: list[InputRow] = []
    last: dict[int | None, float] = {}
    for k, entry in enumerate(entries):
        at = f"{where}.inputs[{k + 1}]"
        if not isinstance(entry, Mapping):
            raise ValueError(f"{at}: expected a table {{ t = s, speed = m/s, steer = rad }}")
        cfg.check_keys(entry, INPUT_KEYS, at)
        t = cfg.get_float(entry, "t", at, required=True, nonnegative=True, unit="s")
        speed = cfg.get_float(entry, "speed", at, required=True, unit="m/s (front-wheel speed)")
        steer = cfg.get_float(entry, "steer", at, required=True, unit="rad")
        robot = cfg.get_int(entry, "robot", at, None, minimum=1, maximum=n)
        key = None if robot is None else robot - 1
        if key in last and t <= last[key]:
            whose = "the rows for every robot" if key is None else f"robot {robot}'s rows"
            raise cfg.key_error(at, "t", f"{t:g} s does not come after {last[key]:g} s: list {whose} in "
                                "increasing t (one row per time)")  # fmt: skip
        last[key] = t
        if not abs(steer) < math.pi / 2:
            raise cfg.key_error(
                at, "steer", f"must be within ±π/2 (a wheel turned 90° cannot roll), got {steer:g}"
            )
        for i in range(n) if key is None else (key,):
            v = None if vehicles is None else vehicles[i]
            if v is not None and v.steer_limit is not None and abs(steer) > v.steer_limit:
                raise cfg.key_error(at, "steer", f"|{steer:g}| rad exceeds robot {i + 1}'s steer_limit = "
                                    f"{v.steer_limit:g} rad; lower it or raise steer_limit")  # fmt: skip
        rows.append(InputRow(t=t, speed=speed, steer=steer, robot=key))
    # Each key's rows increase in t, so its first row is its earliest.
    first = {r.robot: r.t for r in reversed(rows)}
    missing = [] if first.get(None) == 0.0 else [i + 1 for i in range(n) if first.get(i) != 0.0]
    if missing:
        who = f"robot {missing[0]}" if len(missing) == 1 else f"robots {', '.join(map(str, missing))}"
        has = "has" if len(missing) == 1 else "have"
        raise cfg.key_error(where, "inputs", f"{who} {has} no row at t = 0 (nothing is assumed before a "
                            "robot's first row); start with a row { t = 0.0, speed = ..., steer = ... } "
                            "for every robot, or one per robot")  # fmt: skip
    return tuple(rows)


def tables(
    runs: Sequence[tuple[Sequence[InputRow], Sequence[Vehicle]]], step: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The open-loop input tables of B runs on a grid of ``step`` [s] (RK4 steps, control periods).

    ``runs`` holds each run's ``(inputs, vehicles)``: a scenario's ``control.inputs`` and
    ``vehicles`` (one per robot, the same count in every run).

    A row takes effect at the first step at or after its ``t`` (to 1e-9 of a step, so that a ``t``
    on the grid is not moved by rounding). Entries with fewer rows are padded with rows that start
    at a step never reached. Speeds are clipped to each robot's ``max_speed``, as the law's
    commands are (``v_max = max_speed / l3``).

    Returns:
        ``starts`` ``(B, K)`` int64 first step of each row, ``v`` ``(B, K, N)`` inputs
        v = speed / l3 [1/s], ``beta`` ``(B, K, N)`` steering targets [rad].
    """
    tables = [schedule(inputs, len(vehicles)) for inputs, vehicles in runs]
    rows = max(len(t) for t, _, _ in tables)
    nb, n = len(runs), len(runs[0][1])
    starts = np.full((nb, rows), np.iinfo(np.int64).max // 2, dtype=np.int64)
    v = np.zeros((nb, rows, n))
    beta = np.zeros((nb, rows, n))
    for b, ((t, speed, steer), (_, vehicles)) in enumerate(zip(tables, runs, strict=True)):
        k = len(t)
        starts[b, :k] = np.ceil(t / step - 1e-9).astype(np.int64)
        top = np.array([np.inf if x.max_speed is None else x.max_speed for x in vehicles], dtype=np.float64)
        v[b, :k] = np.clip(speed, -top, top) / np.array([x.l3 for x in vehicles], dtype=np.float64)
        beta[b, :k] = steer
        v[b, k:], beta[b, k:] = v[b, k - 1], beta[b, k - 1]
    return starts, v, beta


def warnings(
    inputs: Sequence[InputRow], vehicles: Sequence[Vehicle], *, mujoco_cars: bool = False
) -> list[str]:
    """:func:`carform_mj.scenario.input_warnings` of an open-loop scenario (its ``control.inputs``
    and ``vehicles``): input rows beyond a robot's limits, which the backends clip: a speed above
    its ``max_speed`` and, with ``mujoco_cars`` (a backend driving the MuJoCo cars: physics),
    above the MuJoCo car's wheel-speed limit, or a steering target beyond the mechanical stop of
    a robot without ``steer_limit`` (a target beyond ``steer_limit`` is an error, :func:`input_rows`)."""
    out = []
    for k, row in enumerate(inputs):
        at = f"control.inputs[{k + 1}]"
        robots = range(len(vehicles)) if row.robot is None else (row.robot,)
        for i in robots:
            v = vehicles[i]
            if v.max_speed is not None and abs(row.speed) > v.max_speed:
                out.append(f"{at}.speed: {row.speed:g} m/s exceeds robot {i + 1}'s max_speed = "
                           f"{v.max_speed:g} m/s; it drives at max_speed")  # fmt: skip
                break
            if not mujoco_cars:
                continue
            if abs(row.speed) > v.effective_max_speed * (1 + 1e-12):
                out.append(f"{at}.speed: {row.speed:g} m/s is beyond robot {i + 1}'s wheel-speed limit "
                           f"in physics ({v.effective_max_speed:.3g} m/s); its servos drive it at that "
                           "limit")  # fmt: skip
                break
            if abs(row.steer) > v.physical_steer_limit:
                out.append(f"{at}.steer: {row.steer:g} rad is beyond robot {i + 1}'s steering stop in "
                           f"physics ({v.physical_steer_limit:.3g} rad); its servo stops there")  # fmt: skip
                break
    return out
