"""The generated references are current and say what the code does.

docs/cli.md and docs/scenario-reference.md are written by ``python docs/make_reference.py``; these
tests regenerate them and fail when a file differs. The scenario reference is also held against the
validator itself: every key it accepts (the ``accepted keys`` its unknown-key error lists) is in the
reference and nothing else is, every documented bound is where the validator refuses, and every
default drawn from a dataclass is the one a parsed scenario gets.
"""

from __future__ import annotations

import copy
import dataclasses
import importlib.util
import math
import re
from pathlib import Path
from typing import Any

import pytest

from carform_mj import graph, network, openloop, scenario, trajectory, vehicle

ROOT = Path(__file__).resolve().parent.parent
_spec = importlib.util.spec_from_file_location("make_reference", ROOT / "docs" / "make_reference.py")
assert _spec is not None and _spec.loader is not None
make_reference = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(make_reference)

SECTIONS = {where: (docs, classes) for _, where, docs, classes, _ in make_reference.sections()}


@pytest.mark.parametrize("which", ["cli", "scenario"])
def test_the_generated_reference_is_current(which: str) -> None:
    path, render = make_reference.TARGETS[which]
    current = path.read_text(encoding="utf-8") if path.is_file() else ""
    assert current == render(), (
        f"docs/{path.name} is out of date (a parser, a scenario key or its metadata changed); rewrite it "
        f"with: python docs/make_reference.py {which}"
    )


def test_the_cli_reference_covers_every_command_and_option() -> None:
    import argparse

    from carform_mj import cli

    text = make_reference.CLI_MD.read_text(encoding="utf-8")
    root = cli._parser()
    sub = next(a for a in root._actions if isinstance(a, argparse._SubParsersAction))
    for name, parser in sub.choices.items():
        section = text.split(f"\n## carform {name}\n", 1)[1].split("\n## ", 1)[0]
        for action in parser._actions:
            for option in action.option_strings:
                if option not in ("-h", "--help"):
                    assert f"`{option}" in section or f", {option}" in section, f"carform {name} {option}"
    assert "0 success" in text and "128 + the signal" in text  # the exit statuses


# -- the scenario reference against the validator ---------------------------------------------------


def _documented(where: str) -> set[str]:
    """The keys docs/scenario-reference.md lists in the section of table ``where``."""
    text = make_reference.SCENARIO_MD.read_text(encoding="utf-8")
    for section in text.split("\n## ")[1:]:
        heading = section.splitlines()[0].strip("`")
        if heading.strip("[]") == where or (heading == "Top level" and where == ""):
            return set(re.findall(r"^\| `([^`]+)` \|", section, flags=re.MULTILINE))
    raise AssertionError(f"docs/scenario-reference.md has no section for [{where}]")


ROBOTS = [{"pose": [0.0, 0.0, 0.0, 0.0]}, {"pose": [10.0, 0.0, 0.0, 0.0]}, {"pose": [0.0, 10.0, 0.0, 0.0]}]
TRAJECTORIES = {
    "ellipse": {"type": "ellipse", "radii": [30.0, 15.0], "omega": 0.05},
    "circle": {"type": "circle", "radius": 20.0, "omega": 0.05},
    "line": {"type": "line", "start": [0.0, 0.0], "velocity": [1.0, 0.0]},
    "lemniscate": {"type": "lemniscate", "size": 20.0, "omega": 0.05},
    "constant": {"type": "constant", "point": [0.0, 0.0]},
    "spline": {"type": "spline", "waypoints": [[0.0, 0.0], [10.0, 0.0], [10.0, 10.0]], "speed": 1.0},
}
TRAJECTORY_OF = {"radius": "circle", "size": "lemniscate", "speed": "spline", "closed": "spline"}


def _base(mode: str = "marching", curve: str = "circle") -> dict[str, Any]:
    table: dict[str, Any] = {"name": "reference", "duration": 1.0, "robots": copy.deepcopy(ROBOTS)}
    if mode == "open_loop":
        table["control"] = {"mode": "open_loop", "inputs": [{"t": 0.0, "speed": 1.0, "steer": 0.0}]}
        return table
    table["control"] = {"mode": mode, "k": 1.0}
    table["formation"] = {"shape": [[0.0, 0.0], [10.0, 0.0], [0.0, 10.0]]}
    if mode == "marching":
        table["trajectory"] = copy.deepcopy(TRAJECTORIES[curve])
    return table


def _with(where: str, key: str, value: Any) -> tuple[dict[str, Any], str]:
    """A valid scenario with ``where.key = value`` set, and the key path its errors start with."""
    if where == "control.inputs":
        table = _base("open_loop")
        if key == "robot":  # a robot's own row after the shared one
            table["control"]["inputs"].append({"t": 0.5, "speed": 1.0, "steer": 0.0, "robot": value})
            return table, "control.inputs[2].robot"
        table["control"]["inputs"][0][key] = value
        return table, f"control.inputs[1].{key}"
    table = _base(curve=TRAJECTORY_OF.get(key, "circle"))
    if where == "":
        table[key] = value
        if key == "duration":  # its upper bound with samples that fit the recording limit
            table["sim"] = {"record_dt": 1.0}
        return table, key
    if where == "network.schedule":
        table["network"] = {"schedule": [{"t": value, "edges": [[1, 2]]}]}
        return table, "network.schedule[1].t"
    section = {
        "control": {"law": "saturation_aware"} if key == "stall_speed" else {},
        "formation": {"graph": "star"} if key == "center" else {},
        "avoidance": {"radius": 5.0, "safety": 1.0, "gain": 1.0},
    }.get(where, {})
    table.setdefault(where, {}).update({**section, key: value})
    return table, f"{where}.{key}"


def _error(table: dict[str, Any]) -> str | None:
    try:
        scenario.from_table(table)
    except ValueError as err:
        return str(err)
    return None


def _accepted(table: dict[str, Any], where: str) -> set[str]:
    message = _error(table)
    assert message is not None and "accepted keys: " in message, f"{where}: {message}"
    assert message.startswith(f"{where}.zz_unknown" if where else "zz_unknown"), message
    return set(message.split("accepted keys: ", 1)[1].split(", "))


def _probe_tables(where: str) -> list[dict[str, Any]]:
    """Scenarios with an unknown key ``zz_unknown`` in table ``where``, one per variant the table
    takes other keys in (control's modes, the trajectory types)."""
    if where == "control":
        tables = [_base("formation"), _base("open_loop")]
        for t in tables:
            t["control"]["zz_unknown"] = 1
        return tables
    if where == "trajectory":
        tables = [_base(curve=c) for c in TRAJECTORIES]
        for t in tables:
            t["trajectory"]["zz_unknown"] = 1
        return tables
    if where == "control.inputs":
        table = _base("open_loop")
        table["control"]["inputs"][0]["zz_unknown"] = 1
        return [table]
    if where == "robots":
        table = _base()
        table["robots"][0]["zz_unknown"] = 1
        return [table]
    if where == "network.schedule":
        table = _base()
        table["network"] = {"schedule": [{"t": 0.0, "edges": [[1, 2]], "zz_unknown": 1}]}
        return [table]
    table = _base()
    if where == "":
        table["zz_unknown"] = 1
    else:
        table.setdefault(where, {})["zz_unknown"] = 1
    return [table]


@pytest.mark.parametrize("where", list(SECTIONS))
def test_the_reference_lists_exactly_the_keys_the_validator_accepts(where: str) -> None:
    """The validator's own list (its unknown-key message) against the reference's table."""
    at = "robots[1]" if where == "robots" else "control.inputs[1]" if where == "control.inputs" else where
    at = "network.schedule[1]" if where == "network.schedule" else at
    accepted = set().union(*(_accepted(t, at) for t in _probe_tables(where)))
    documented = _documented(where) | (_documented("vehicle") if where == "robots" else set())
    assert accepted - documented == set(), f"[{where}] accepts keys the reference does not list"
    assert documented - accepted == set(), f"[{where}]: the reference lists keys the validator refuses"


def test_every_key_of_the_keys_tuples_is_in_the_reference() -> None:
    """The ``KEYS`` tuples the validators read, enumerated table by table."""
    trajectory_keys = {"type", "ramp"} | {
        trajectory.KEY_OF_FIELD.get(f.name, f.name)
        for cls in trajectory.TYPES.values()
        for f in dataclasses.fields(cls)
        if f.init
    }
    tables = {
        "": scenario.TOP_KEYS,
        "vehicle": vehicle.Vehicle.KEYS,
        "robots": tuple(scenario.ROBOT_DOCS),
        "control": (*scenario.ControlConfig.KEYS, "inputs"),
        "control.inputs": openloop.INPUT_KEYS,
        "formation": graph.CONFIG_KEYS,
        "trajectory": tuple(trajectory_keys),
        "sim": scenario.SimConfig.KEYS,
        "physics": scenario.PhysicsConfig.KEYS,
        "metrics": scenario.MetricsConfig.KEYS,
        "avoidance": scenario.AVOIDANCE_KEYS,
        "network": network.NetworkConfig.KEYS,
        "network.schedule": tuple(network.SCHEDULE_DOCS),
    }
    assert set(tables) == set(SECTIONS)
    missing = [f"{where}.{k}" if where else k for where, keys in tables.items()
               for k in keys if k not in _documented(where)]  # fmt: skip
    assert not missing, f"accepted but not in docs/scenario-reference.md: {missing}; document them"


def _bounded() -> list[tuple[str, str, Any]]:
    return [(where, name, key) for where, (docs, _) in SECTIONS.items() for name, key in docs.items()
            if key.type in ("float", "int", "float or [float, ...]")
            and (key.low is not None or key.high is not None or key.nonzero)]  # fmt: skip


def _step(key: Any, bound: float) -> float:
    return 1 if key.type == "int" else max(abs(bound) * 1e-6, 1e-9)


# Values just inside a bound where the validator also asks for a whole multiple of a step (the
# defaults': sim.dt 1 ms, record_dt 10 ms, timestep 2 ms, network period 20 ms); None: no such value
# (a schedule's first row is at 0).
INSIDE = {
    ("", "duration"): {"low": 1.0, "high": 1e6 - 1.0},
    ("sim", "record_dt"): {"low": 0.002},
    ("physics", "control_dt"): {"low": 0.004, "high": 0.998},
    ("network", "delay"): {"low": 0.04},
    ("network", "own_delay"): {"low": 0.04},
    ("network.schedule", "t"): {"low": None},
}


@pytest.mark.parametrize(("where", "name", "key"), _bounded(), ids=lambda x: x if isinstance(x, str) else "")
def test_every_documented_bound_is_the_validators(where: str, name: str, key: Any) -> None:
    """Just inside a bound the value is taken, at it too unless the bound is open, beyond it refused
    with an error naming the key; a value is signed unless the bounds are on its magnitude."""
    cases: list[tuple[float, bool]] = []  # (value, accepted)
    sides = (("low", key.low, key.open_low, -1), ("high", key.high, key.open_high, 1))
    for side, bound, is_open, outward in sides:
        if bound is None:
            continue
        inside = INSIDE.get((where, name), {}).get(side, bound - outward * _step(key, bound))
        beyond = bound + outward * _step(key, bound)
        cases += [(bound, not is_open), (beyond, False)] + ([] if inside is None else [(inside, True)])
        if key.magnitude:
            cases += [(-inside, True), (-bound, not is_open), (-beyond, False)]
    if key.high is not None and key.low is None and not key.magnitude:
        cases.append((-2 * abs(key.high) - 1, True))  # no lower bound: a large negative value is taken
    if key.nonzero:
        cases += [(0, False), (-1, True), (1, True)]
    for value, ok in cases:
        value = int(value) if key.type == "int" else float(value)
        table, path = _with(where, name, value)
        message = _error(table)
        refused = message is not None and message.startswith(f"{path}:")
        assert refused != ok, f"{path} = {value!r}: {'refused' if refused else 'taken'} ({message})"


def _parsed(where: str, name: str) -> Any:
    """The object a scenario without ``where.name`` parses ``where`` into."""
    table = _base(curve=TRAJECTORY_OF.get(name, "circle"))
    if where == "avoidance":
        table["avoidance"] = {"radius": 5.0, "safety": 1.0, "gain": 1.0}
    if where == "network":
        table["network"] = {}
    sc = scenario.from_table(table)
    return {"vehicle": sc.vehicles[0], "control": sc.control, "sim": sc.sim, "physics": sc.physics,
            "metrics": sc.metrics, "avoidance": sc.avoidance, "network": sc.network,
            "trajectory": sc.trajectory}[where]  # fmt: skip


def _defaults_from_fields() -> list[tuple[str, str]]:
    out = []
    for where, (docs, classes) in SECTIONS.items():
        for name, key in docs.items():
            if classes and key.default is None and not key.required:
                found, value = make_reference._field_default(classes, name)
                if found and value is not dataclasses.MISSING:
                    out.append((where, name))
    return out


@pytest.mark.parametrize(("where", "name"), _defaults_from_fields())
def test_every_default_drawn_from_a_dataclass_is_the_validators(where: str, name: str) -> None:
    _, classes = SECTIONS[where]
    _, value = make_reference._field_default(classes, name)
    got = getattr(_parsed(where, name), name)
    assert got == value or (isinstance(value, float) and math.isinf(value) and math.isinf(got)), (
        f"{where}.{name}: the reference says {value!r}, a scenario without it gets {got!r}"
    )
