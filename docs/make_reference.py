"""Regenerate the two generated references: docs/cli.md from ``carform``'s parsers, and
docs/scenario-reference.md from the scenario validator's key metadata.

    .venv/bin/python docs/make_reference.py            # rewrites both
    .venv/bin/python docs/make_reference.py cli        # docs/cli.md only
    .venv/bin/python docs/make_reference.py scenario   # docs/scenario-reference.md only
    .venv/bin/python docs/make_reference.py --check    # exit 1 where a file is not what this writes

The CLI reference reads the argparse parsers of ``carform_mj/cli.py`` (usage, arguments, help,
defaults) and the exit statuses of its docstring. The scenario reference reads, for every table,
the ``{key: Key}`` mapping beside its validator (``carform_mj.validation.Key``: type, unit, range,
meaning; the validator's accepted keys are drawn from it), the defaults of the table's dataclass,
and the trajectory classes' docstrings (the curves' formulas). ``tests/test_reference_docs.py``
fails when a file differs from what this writes, and checks the ranges against the validator.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import inspect
import math
import os
import re
import sys
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import Any

DOCS = Path(__file__).resolve().parent
CLI_MD = DOCS / "cli.md"
SCENARIO_MD = DOCS / "scenario-reference.md"
COMMAND = "python docs/make_reference.py"
WIDTH = 100  # the usage lines' width: fixed, so that the file does not depend on the terminal


# ----------------------------------------------------------------------------- shared


def cell(text: Any) -> str:
    """A Markdown table cell: one line, ``|`` escaped."""
    return " ".join(str(text).split()).replace("|", "\\|")


def table(header: tuple[str, ...], rows: list[tuple[str, ...]]) -> list[str]:
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    return lines + ["| " + " | ".join(cell(c) for c in row) + " |" for row in rows]


def number(value: float) -> str:
    """``0.001``, ``100000``, ``1e6``, ``π/2``."""
    for text, special in (("π/2", math.pi / 2), ("π/3", math.pi / 3), ("π", math.pi)):
        if value == special:
            return text
    return re.sub(r"e\+?(-?)0*(\d)", r"e\1\2", f"{value:g}")


# ----------------------------------------------------------------------------- CLI


@contextlib.contextmanager
def _columns(width: int) -> Iterator[None]:
    """argparse wraps usage to ``$COLUMNS``: fix it for the block."""
    previous = os.environ.get("COLUMNS")
    os.environ["COLUMNS"] = str(width)
    try:
        yield
    finally:
        if previous is None:
            os.environ.pop("COLUMNS", None)
        else:
            os.environ["COLUMNS"] = previous


def _invocation(action: argparse.Action) -> str:
    if action.metavar is not None:
        metavar = action.metavar
    elif action.choices is not None:
        metavar = "{" + ",".join(map(str, action.choices)) + "}"
    else:
        metavar = action.dest if not action.option_strings else action.dest.upper()
    if not action.option_strings:
        return str(metavar)
    names = ", ".join(action.option_strings)
    return names if action.nargs == 0 else f"{names} {metavar}"


def _default(action: argparse.Action) -> str:
    value = action.default
    if action.nargs == 0 or value in (None, argparse.SUPPRESS) or value == []:
        return ""
    return f"`{value}`"


def _help(action: argparse.Action, prog: str) -> str:
    text = action.help or ""
    return text % {**vars(action), "prog": prog} if "%" in text else text


def _actions_table(parser: argparse.ArgumentParser) -> list[str]:
    out: list[str] = []
    for group in parser._action_groups:
        actions = [a for a in group._group_actions
                   if not isinstance(a, argparse._HelpAction | argparse._SubParsersAction)]  # fmt: skip
        if not actions:
            continue
        title = group.title or ""
        out += ["", f"**{cell(title)}**", ""]
        rows = [(f"`{_invocation(a)}`", _default(a), _help(a, parser.prog)) for a in actions]
        out += table(("argument", "default", "meaning"), rows)
    return out


def _exit_statuses() -> str:
    """The exit statuses as ``carform_mj/cli.py``'s docstring states them (one sentence)."""
    from carform_mj import cli

    doc = " ".join((cli.__doc__ or "").split())
    found = re.search(r"Exit status: (.+?\.)(?= [A-Z]|$)", doc)
    if found is None:
        raise RuntimeError("carform_mj/cli.py's docstring no longer states 'Exit status: ...'")
    return found.group(1).replace("``", "`")


def cli_reference() -> str:
    """The text of docs/cli.md."""
    from carform_mj import cli

    with _columns(WIDTH):
        root = cli._parser()
        sub = next(a for a in root._actions if isinstance(a, argparse._SubParsersAction))
        helps = {a.dest: a.help or "" for a in sub._choices_actions}
        lines = [
            "# Command-line reference",
            "",
            f"<!-- Generated by `{COMMAND} cli` from the parsers of carform_mj/cli.py; do not edit: "
            "tests/test_reference_docs.py fails when this file differs. -->",
            "",
            f"`carform` (also `python -m carform_mj`): {root.description} Every command takes `-h` "
            "(`carform COMMAND -h`), which prints what this page says of it. The scenario's keys, which "
            "`--set KEY=VALUE` changes, are in [the scenario reference](scenario-reference.md).",
            "",
            f"**Exit status**: {_exit_statuses()}",
            "",
            "```text",
            root.format_usage().strip(),
            "```",
            "",
        ]
        commands = [(f"[`carform {name}`](#carform-{name})", helps.get(name, "")) for name in sub.choices]
        lines += table(("command", "what it does"), commands)
        lines += _actions_table(root)
        for name, parser in sub.choices.items():
            what = helps.get(name, "").rstrip(".")
            lines += ["", f"## carform {name}", "", what[:1].upper() + what[1:] + ".", "", "```text"]
            lines += [parser.format_usage().strip(), "```"]
            lines += _actions_table(parser)
    return "\n".join(lines) + "\n"


# ----------------------------------------------------------------------------- scenario keys


def _field_default(classes: list[type], name: str) -> tuple[bool, Any]:
    """``(found, default)`` of the dataclass field ``name`` in the first of ``classes`` that has it;
    ``default`` is ``dataclasses.MISSING`` for a field without one."""
    for cls in classes:
        for f in dataclasses.fields(cls):
            if f.name == name:
                if f.default_factory is not dataclasses.MISSING:
                    return True, f.default_factory()
                return True, f.default
    return False, None


def _value(value: Any) -> str:
    if value is None:
        return "none"
    if isinstance(value, bool):
        return f"`{str(value).lower()}`"
    if isinstance(value, str):
        return f'`"{value}"`'
    if isinstance(value, int | float):
        return "∞" if math.isinf(value) else f"`{number(value)}`"
    if isinstance(value, tuple | list):
        return "`[" + ", ".join(number(v) for v in value) + "]`"
    raise TypeError(f"no text for the default {value!r}")


def default_text(where: str, name: str, key: Any, classes: list[type]) -> str:
    """What holds when ``name`` is absent: ``key.default``, ``required``, else the dataclass's."""
    if key.default is not None:
        return key.default
    found, value = _field_default(classes, name)
    if key.required:
        return "required"
    if found and value is dataclasses.MISSING:  # a trajectory key: required by the types that take it
        return "required by its types" if len(classes) > 1 else "required"
    if not found:
        raise ValueError(f"{where}.{name}: its Key gives no default and no dataclass field has one")
    return _value(value)


def range_text(name: str, key: Any) -> str:
    """``0.001 ≤ l1 ≤ 100``, ``k > 0``, ``|swirl| ≤ π/2``, ``one of "a", "b"``, then ``key.note``."""
    symbol = f"|{name}|" if key.magnitude else name
    parts = []
    if key.low is not None and key.high is not None:
        lo, hi = ("<" if key.open_low else "≤"), ("<" if key.open_high else "≤")
        parts.append(f"{number(key.low)} {lo} {symbol} {hi} {number(key.high)}")
    elif key.low is not None:
        parts.append(f"{symbol} {'>' if key.open_low else '≥'} {number(key.low)}")
    elif key.high is not None:
        parts.append(f"{symbol} {'<' if key.open_high else '≤'} {number(key.high)}")
    if key.nonzero:
        parts.append(f"{name} ≠ 0")
    if key.choices:
        parts.append("one of " + ", ".join(f'`"{c}"`' for c in key.choices))
    if key.note:
        parts.append(key.note)
    return "; ".join(parts)


def key_table(where: str, docs: Mapping[str, Any], classes: list[type]) -> list[str]:
    from carform_mj.trajectory import KEY_OF_FIELD

    field = {key: name for name, key in KEY_OF_FIELD.items()} if where == "trajectory" else {}
    rows = [(f"`{name}`", key.type, default_text(where, field.get(name, name), key, classes), key.unit,
             range_text(name, key), key.meaning) for name, key in docs.items()]  # fmt: skip
    return table(("key", "type", "default", "unit", "range", "meaning"), rows)


def _docstring(obj: Any) -> str:
    """A docstring as Markdown: reST roles and double backticks as code."""
    text = inspect.cleandoc(obj.__doc__ or "")
    text = re.sub(r":\w+:`~?([^`]+)`", r"`\1`", text)
    return text.replace("``", "`")


def sections() -> list[tuple[str, str, Mapping[str, Any], list[type], str]]:
    """``(heading, table path, {key: Key}, dataclasses holding the defaults, intro)`` of every table,
    in the reference's order: the one list of the tables the validator reads."""
    from carform_mj import control, graph, network, openloop, scenario, trajectory, vehicle

    law_keys = ", ".join(f"`{k}`" for k in openloop.LAW_KEYS)
    return [
        ("Top level", "", scenario.TOP_DOCS, [],
         "The keys outside any table. `name`, `duration`, `[control]` and `[[robots]]` are always needed."),
        ("[vehicle]", "vehicle", vehicle.KEY_DOCS, [vehicle.Vehicle],
         "The vehicle of every robot; any key may be overridden in a `[[robots]]` entry."),
        ("[[robots]]", "robots", scenario.ROBOT_DOCS, [],
         "One table per robot, in order (robot 1 first; N is their number). Besides `pose`, an entry may "
         "hold any `[vehicle]` key, which overrides the default for that robot."),
        ("[control]", "control", {**scenario.CONTROL_DOCS, "inputs": openloop.INPUTS_DOC},
         [scenario.ControlConfig],
         f'With mode = `"{openloop.OPEN_LOOP}"` no law runs: the table takes `mode` and `inputs` only '
         f"(the law's keys {law_keys} are refused), and `[trajectory]`, `[avoidance]` and `[network]` are "
         "refused."),
        ("[[control.inputs]]", "control.inputs", openloop.INPUT_DOCS, [],
         "One row per input change, open_loop mode only: from `t` on, the robot (or every robot) drives at "
         "`speed` with the steering target `steer`, piecewise constant; a robot's own row wins over a "
         "shared one at the same `t`."),
        ("[formation]", "formation", graph.CONFIG_DOCS, [],
         "The formation graph of Definition 1: which robot senses which (`graph` or `edges`) and the "
         "desired relative α (exactly one of `offsets` / `shape`). Robots are numbered from 1."),
        ("[trajectory]", "trajectory", trajectory.KEY_DOCS, list(trajectory.TYPES.values()),
         "m(t), marching mode only. `type` picks the curve; each type takes the keys of its formula "
         "(below) and `ramp`. Every curve has an analytic ṁ(t)."),
        ("[sim]", "sim", scenario.SIM_DOCS, [scenario.SimConfig],
         "The kinematic backend's RK4 step, and the recording interval of every backend."),
        ("[physics]", "physics", scenario.PHYSICS_DOCS, [scenario.PhysicsConfig],
         "The MuJoCo backend's world (docs/physics.md); the other backends ignore it."),
        ("[metrics]", "metrics", scenario.METRICS_DOCS, [scenario.MetricsConfig], ""),
        ("[avoidance]", "avoidance", scenario.AVOIDANCE_DOCS, [control.Avoidance],
         "Optional, beyond the paper (docs/avoidance.md); `carform run --no-avoidance` drops it."),
        ("[network]", "network", network.NETWORK_DOCS, [network.NetworkConfig],
         "Optional, beyond the paper (docs/network.md). Random draws are seeded by the top-level `seed`; "
         "with every key at its default the table changes nothing."),
        ("[[network.schedule]]", "network.schedule", network.SCHEDULE_DOCS, [],
         "Switching topology: each row's edges are in use from its `t` until the next row's."),
    ]  # fmt: skip


def _trajectory_types() -> list[str]:
    from carform_mj import trajectory

    rows = []
    for name, cls in trajectory.TYPES.items():
        fields = [f for f in dataclasses.fields(cls) if f.init]
        key = {f.name: trajectory.KEY_OF_FIELD.get(f.name, f.name) for f in fields}
        need = [key[f.name] for f in fields if f.default is dataclasses.MISSING]
        optional = [key[f.name] for f in fields if f.default is not dataclasses.MISSING]
        if "center" in need:  # from_config puts the centred curves at the origin unless told
            need.remove("center")
            optional.insert(0, "center")
        rows.append((f"[`{name}`](#{name})", ", ".join(f"`{k}`" for k in need),
                     ", ".join(f"`{k}`" for k in [*optional, "ramp"])))  # fmt: skip
    out = table(("type", "required keys", "optional keys"), rows)
    for name, cls in [*trajectory.TYPES.items(), ("ramp", trajectory.Ramped)]:
        title = "ramp: `Ramped`" if name == "ramp" else f"{name}"
        out += ["", f"### {title}", "", f"`carform_mj.trajectory.{cls.__name__}`:", "", _docstring(cls)]
    return out


def scenario_reference() -> str:
    """The text of docs/scenario-reference.md."""
    lines = [
        "# Scenario reference",
        "",
        f"<!-- Generated by `{COMMAND} scenario` from the validator's key metadata "
        "(carform_mj.validation.Key beside each table's validator) and the trajectory classes' docstrings; "
        "do not edit: "
        "tests/test_reference_docs.py fails when this file differs. -->",
        "",
        "Every key a scenario may hold, table by table: its TOML type, the default when it is absent, the "
        "unit, the accepted range and what it means. A key not listed here is refused, as is a value of "
        "another type or outside its range: `carform check` names the key and the fix (exit 2). How to "
        "write a scenario, with examples: [docs/scenarios.md](scenarios.md); changing a key from the "
        "command line: `--set KEY=VALUE` ([docs/cli.md](cli.md)).",
        "",
        "Robots are numbered from 1, angles are in radians, lengths in metres, times in seconds. "
        "A **range** states what the validator checks; a float key takes a TOML integer too.",
    ]
    for heading, where, docs, classes, intro in sections():
        lines += ["", f"## `{heading}`" if heading.startswith("[") else f"## {heading}", ""]
        if intro:
            lines += [intro, ""]
        lines += key_table(where, docs, classes)
        if where == "trajectory":
            lines += ["", "### Which type takes which key", "", *_trajectory_types()]
    return "\n".join(lines) + "\n"


# ----------------------------------------------------------------------------- command line

TARGETS = {"cli": (CLI_MD, cli_reference), "scenario": (SCENARIO_MD, scenario_reference)}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    parser.add_argument("which", nargs="*", help="cli, scenario (default: both)")
    parser.add_argument("--check", action="store_true", help="write nothing; exit 1 where a file differs")
    args = parser.parse_args(argv)
    unknown = [w for w in args.which if w not in TARGETS]
    if unknown:
        parser.error(f"unknown reference {unknown[0]!r}; choose from {', '.join(TARGETS)}")
    stale = []
    for name in args.which or list(TARGETS):
        path, render = TARGETS[name]
        text = render()
        current = path.read_text(encoding="utf-8") if path.is_file() else None
        if current == text:
            continue
        if args.check:
            stale.append(path.name)
        else:
            path.write_text(text, encoding="utf-8")
            print(f"wrote {path}", file=sys.stderr)
    if stale:
        print(f"out of date: {', '.join(stale)}; run {COMMAND}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
