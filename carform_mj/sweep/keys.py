"""Sweep keys: dotted paths into a scenario table (``vehicle.steer_limit``, ``robots[2].pose[3]``).

A :class:`KeyPath` reads and sets the values it addresses, and says which part of the path does
not exist, with the keys the scenario schema accepts there (:mod:`carform_mj.scenario`). The
sweep's axes (:mod:`carform_mj.sweep.design`), specs (:mod:`carform_mj.sweep.spec`) and
``carform run --set`` all address a table with it.
"""

from __future__ import annotations

import copy
import dataclasses
import re
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

from carform_mj import scenario as scn


@dataclass(frozen=True)
class KeyPath:
    """A dotted path into a scenario table: ``vehicle.steer_limit``, ``robots[2].pose[3]``.

    ``steps`` are ``("key", name)``, ``("index", i)`` (0-based; written 1-based) or ``("all", -1)``
    for ``[*]``.
    """

    text: str
    steps: tuple[tuple[str, Any], ...]

    @classmethod
    def parse(cls, text: str, where: str) -> KeyPath:
        if not isinstance(text, str) or not text:
            raise ValueError(
                f"{where}: expected a dotted key path such as 'vehicle.steer_limit', got {text!r}"
            )
        steps: list[tuple[str, Any]] = []
        for part in text.split("."):
            m = re.fullmatch(r"([A-Za-z_][A-Za-z0-9_-]*)((?:\[[^\]]*\])*)", part)
            if m is None:
                raise ValueError(
                    f"{where}: {text!r}: cannot read {part!r}; write names separated by dots, with "
                    "1-based list indices in brackets, e.g. 'robots[2].pose[3]' or 'robots[*].pose[3]'"
                )
            steps.append(("key", m.group(1)))
            for idx in re.findall(r"\[([^\]]*)\]", m.group(2)):
                if idx == "*":
                    steps.append(("all", -1))
                elif idx.isdigit() and int(idx) >= 1:
                    steps.append(("index", int(idx) - 1))
                else:
                    raise ValueError(
                        f"{where}: {text!r}: [{idx}] is not a list index; indices are 1-based like the "
                        "robot numbers of the scenario files ([1], [2], ...) or [*] for every entry"
                    )
        return cls(text, tuple(steps))

    def targets(self, table: dict[str, Any], *, create: bool) -> list[tuple[Any, Any]]:
        """``(container, key)`` pairs this path addresses in ``table`` (several for ``[*]``).

        A missing key is accepted where the scenario schema allows it (e.g. ``vehicle.max_speed``
        in a base that leaves it unset, ``physics.friction`` without a ``[physics]`` table); with
        ``create`` the missing intermediate tables are added to ``table``.

        Raises:
            ValueError: saying which part of the path does not exist (``where`` is added by callers).
        """
        nodes: list[tuple[Any, str, tuple[str, ...]]] = [(table, "", ())]
        out: list[tuple[Any, Any]] = []
        last = len(self.steps) - 1
        for n, (kind, arg) in enumerate(self.steps):
            nxt = []
            for node, shown, schema in nodes:
                if kind == "key":
                    here = shown or "the scenario table"
                    if not isinstance(node, dict):
                        what = f"{shown!r} is {kind_of(node)}, not a table"
                        raise ValueError(f"{self.text!r}: {what}; it has no key {arg!r}")
                    child_schema = (*schema, arg)
                    if arg not in node:
                        allowed = _allowed_keys(schema, node)
                        if allowed is None or arg not in allowed:
                            accepted = f" (accepted keys: {', '.join(sorted(allowed))})" if allowed else ""
                            if schema == ("robots", "[]") and arg in _POSE_NAMES:
                                accepted += "; x, y, θ, β are pose[1] .. pose[4]"
                            raise ValueError(f"{self.text!r}: {arg!r} does not exist in {here}{accepted}")
                        if n < last:
                            if not create:
                                raise ValueError(f"{self.text!r}: {here} does not set {arg!r}")
                            node[arg] = {} if self.steps[n + 1][0] == "key" else []
                    name = f"{shown}.{arg}" if shown else arg
                    if n == last:
                        out.append((node, arg))
                    else:
                        nxt.append((node[arg], name, child_schema))
                else:
                    if not isinstance(node, list):
                        raise ValueError(
                            f"{self.text!r}: {shown!r} is {kind_of(node)}, not a list; it has no [...]"
                        )
                    if kind == "index" and arg >= len(node):
                        raise ValueError(
                            f"{self.text!r}: {shown}[{arg + 1}] does not exist: {shown} has {len(node)} "
                            f"entr{'y' if len(node) == 1 else 'ies'} (indices are 1-based)"
                        )
                    if not node:
                        raise ValueError(f"{self.text!r}: {shown} is empty; [*] selects nothing")
                    indices = range(len(node)) if kind == "all" else [arg]
                    for i in indices:
                        if n == last:
                            out.append((node, i))
                        else:
                            nxt.append((node[i], f"{shown}[{i + 1}]", (*schema, "[]")))
            nodes = nxt
        return out

    def get(self, table: dict[str, Any]) -> Any:
        """The value at this path (the common value for ``[*]``; ``None`` if unset or they differ)."""
        try:
            targets = self.targets(copy.deepcopy(table), create=True)
        except ValueError:
            return None
        values = [
            c[k] if (isinstance(c, dict) and k in c) or isinstance(c, list) else None for c, k in targets
        ]
        return values[0] if all(v == values[0] for v in values) else None

    def set(self, table: dict[str, Any], value: Any) -> None:
        for container, key in self.targets(table, create=True):
            container[key] = copy.deepcopy(value)


_POSE_NAMES = ("x", "y", "theta", "θ", "beta", "β")  # what people try before pose[i]


def kind_of(value: Any) -> str:
    """A TOML value's kind as the messages name it: ``"a number"``, ``"a list"``, ``"a string"``, ..."""
    if isinstance(value, bool):
        return "a boolean"
    if isinstance(value, int | float):
        return "a number"
    if isinstance(value, str):
        return "a string"
    if isinstance(value, list):
        return "a list"
    return f"a {type(value).__name__}"


def _allowed_keys(schema: tuple[str, ...], node: Mapping[str, Any]) -> tuple[str, ...] | None:
    """Keys the scenario schema accepts in the table at ``schema`` (``None``: only existing ones)."""
    from carform_mj import graph as graph_mod

    sections = {
        (): scn.TOP_KEYS,
        ("vehicle",): scn.Vehicle.KEYS,
        ("robots", "[]"): ("pose", *scn.Vehicle.KEYS),
        ("control",): scn.ControlConfig.KEYS,
        ("sim",): scn.SimConfig.KEYS,
        ("physics",): scn.PhysicsConfig.KEYS,
        ("metrics",): scn.MetricsConfig.KEYS,
        ("avoidance",): scn.AVOIDANCE_KEYS,
        ("network",): scn.NetworkConfig.KEYS,
        ("formation",): graph_mod.CONFIG_KEYS,
    }
    if schema == ("trajectory",):
        return _trajectory_keys(node.get("type"))
    keys = sections.get(schema)
    return tuple(keys) if keys is not None else None


def _trajectory_keys(kind: Any) -> tuple[str, ...] | None:
    from carform_mj import trajectory as traj

    types, rename = traj.TYPES, traj.KEY_OF_FIELD
    # a table still being built (no type yet) may take the keys of any curve; from_table decides
    kinds = [kind] if kind in types else list(types)
    keys = {rename.get(f.name, f.name) for k in kinds for f in dataclasses.fields(types[k]) if f.init}
    return ("type", *sorted(keys))
