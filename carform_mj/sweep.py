"""Parameter sweeps: many rollouts of one base scenario, one row of metrics each (``docs/sweeps.md``).

A sweep spec (TOML) names a base scenario, the axes to vary (dotted key paths into the scenario
table, ``robots[2].pose[3]``, ``trajectory.omega``, ...), how to combine them (a full ``grid``, or
``random`` / ``lhs`` samples over ranges), optional random perturbations of the initial poses and
the backend. :func:`run` executes it on any :class:`concurrent.futures.Executor`:

* ``workers=0``: in this process (debugging, tests);
* ``workers=N``: a spawn-safe :class:`~concurrent.futures.ProcessPoolExecutor` (the default, one
  process per core);
* ``scheduler="tcp://HOST:PORT"``: a Dask cluster through ``distributed.Client(...).get_executor()``;
* ``executor=...``: any executor you already hold.

Work is sent in chunks. A chunk holds rollouts that share graph topology, mode, leader and time
grid (physics: also the robot count and vehicle model) and runs as ONE batched call with
per-entry controllers, trajectories, initial states and, in physics, models: the kinematic
:func:`carform_mj.kinematic.simulate` kernel, or :func:`carform_mj.physics.simulate_batch` on
``mujoco.batch.Batch``. The results equal single rollouts bit for bit (tested), so neither the
chunking nor the worker count changes a number.

Reproducibility: rollout ``i`` gets the seed ``SeedSequence(seed).spawn(n)[i]`` (derived from the
root seed and the index alone, :func:`rollout_seed`), which is stored in its row, written into
its scenario's ``seed`` and draws its pose perturbation; :func:`replay` rebuilds the exact
scenario of any row.

Outputs (``OUT/``, default ``renders/sweeps/NAME/``), each written atomically:

* ``sweep.json``: the spec, its hash, the resolved base scenario, provenance and a summary;
* ``parts/part-IIIIIIII.jsonl``: the rows of one finished chunk, written as soon as it completes.
  Running the same spec into the same folder again skips every rollout already in a part (the
  spec hash must match), so an interrupted sweep loses nothing computed;
* ``results.csv`` (always) and ``results.parquet`` (if ``pyarrow`` is installed): the merged table,
  one row per rollout, sorted by index;
* ``NAME_convergence_map.png`` (2-axis grids), ``NAME_convergence.png`` (1 axis) or
  ``NAME_samples.png`` (random/lhs): convergence figures.
"""

from __future__ import annotations

import argparse
import concurrent.futures as cf
import copy
import csv
import dataclasses
import functools
import hashlib
import io as _stdio
import json
import math
import multiprocessing
import os
import re
import sys
import time
import tomllib
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from carform_mj import _config as cfg
from carform_mj import io, kinematic, kinematics, metrics, runner
from carform_mj import scenario as scn
from carform_mj.control import sat
from carform_mj.resources import SWEEPS_DIR
from carform_mj.rollout import Rollout

SPEC_KEYS = ("name", "description", "base", "base_overrides", "base_remove", "duration", "axes", "mode",
             "count", "repeats", "backend", "seed", "perturb", "settle", "collision_distance")  # fmt: skip
AXIS_KEYS = ("key", "values", "range", "samples", "spacing")
PERTURB_KEYS = ("pose_sigma",)
MODES = ("grid", "random", "lhs")
SPACINGS = ("linear", "log")
DERIVED_KEYS = ("initial.heading_offset", "initial.distance_scale", "network.loop_delay")
"""Axis keys that are not table paths but documented transforms: of every robot's initial pose,
and ``network.loop_delay``, which sets both ``network.delay`` and ``network.own_delay``."""

DEFAULT_SETTLE = 10.0  # [s] a converged rollout stays within tol for at least this long at the end

PARTS = "parts"
MANIFEST = "sweep.json"
MAX_ROLLOUTS = 10_000_000
_DESIGN_KEY = 2**63  # spawn key of the random/lhs design stream (rollout streams use 0, 1, 2, ...)
_CHUNK_BYTES = 256e6  # chunks are sized to record about this much state at most
_MAX_CHUNK = 32  # rollouts per chunk at most (a batch gains little beyond)

RESULT_COLUMNS = ("converged", "convergence_time", "final_error_max", "rms_error_max", "saturated_fraction",
                  "last_saturated_time", "min_axle_distance", "min_alpha_distance", "min_chassis_distance",
                  "collision",
                  "slip_rms", "slip_angle_rms_deg", "completed", "t_end", "error", "wall_time_s")  # fmt: skip
"""Columns after ``index, point, repeat, seed`` and one column per axis key (docs/sweeps.md)."""


# --------------------------------------------------------------------------- key paths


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
                        what = f"{shown!r} is {_kind_of(node)}, not a table"
                        raise ValueError(f"{self.text!r}: {what}; it has no key {arg!r}")
                    child_schema = (*schema, arg)
                    if arg not in node:
                        allowed = _allowed_keys(schema, node)
                        if allowed is None or arg not in allowed:
                            accepted = f" (accepted keys: {', '.join(sorted(allowed))})" if allowed else ""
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
                            f"{self.text!r}: {shown!r} is {_kind_of(node)}, not a list; it has no [...]"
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


def _kind_of(value: Any) -> str:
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
        ("formation",): getattr(graph_mod, "_CONFIG_KEYS", None),
    }
    if schema == ("trajectory",):
        return _trajectory_keys(node.get("type"))
    keys = sections.get(schema)
    return tuple(keys) if keys is not None else None


def _trajectory_keys(kind: Any) -> tuple[str, ...] | None:
    from carform_mj import trajectory as traj

    types, rename = getattr(traj, "_TYPES", {}), getattr(traj, "_KEY_OF_FIELD", {})
    if not types:
        return None
    # a table still being built (no type yet) may take the keys of any curve; from_table decides
    kinds = [kind] if kind in types else list(types)
    keys = {rename.get(f.name, f.name) for k in kinds for f in dataclasses.fields(types[k]) if f.init}
    return ("type", *sorted(keys))


# --------------------------------------------------------------------------- the spec


@dataclass(frozen=True)
class Axis:
    """One ``[[axes]]`` entry: the key path and its grid values (or range for random/lhs)."""

    key: str
    path: KeyPath | None  # None for a derived key (DERIVED_KEYS)
    values: tuple[Any, ...] | None  # explicit values, or the grid samples of a range
    low: float | None = None
    high: float | None = None
    spacing: str = "linear"
    where: str = ""

    @property
    def derived(self) -> bool:
        return self.path is None

    def from_unit(self, u: np.ndarray) -> list[Any]:
        """Map uniform samples in [0, 1) to this axis (random/lhs)."""
        if self.low is None:
            assert self.values is not None
            idx = np.minimum((u * len(self.values)).astype(np.int64), len(self.values) - 1)
            return [self.values[i] for i in idx]
        if self.spacing == "log":
            lo, hi = math.log(self.low), math.log(self.high)
            return [float(math.exp(lo + x * (hi - lo))) for x in u]
        return [float(self.low + x * (self.high - self.low)) for x in u]


@dataclass(frozen=True, eq=False)
class Recipe:
    """What a worker needs to build any rollout's scenario: the resolved base table and transforms."""

    base_table: dict[str, Any]
    axes: tuple[Axis, ...]
    pose_sigma: np.ndarray | None  # (N, 3) standard deviations of x [m], y [m], θ [rad], or None
    backend: str
    settle: float
    collision_distance: float | None  # None: 2·min(l1) of each rollout

    def table(self, seed: int, params: Sequence[Any]) -> dict[str, Any]:
        """The scenario table of one rollout (see docs/sweeps.md for the order of the steps)."""
        table = copy.deepcopy(self.base_table)
        table["seed"] = int(seed)
        derived = {}
        for axis, value in zip(self.axes, params, strict=True):
            if axis.derived:
                derived[axis.key] = value
            else:
                assert axis.path is not None
                axis.path.set(table, value)
        if "initial.heading_offset" in derived:
            for robot in table["robots"]:
                robot["pose"] = [float(x) for x in robot["pose"]]
                robot["pose"][2] += float(derived["initial.heading_offset"])
        if "initial.distance_scale" in derived:
            _scale_initial_error(table, float(derived["initial.distance_scale"]))
        if "network.loop_delay" in derived:  # the whole loop delayed: delayed consensus ẋ = −kL x(t−τ)
            value = float(derived["network.loop_delay"])
            table["network"] = {**table.get("network", {}), "delay": value, "own_delay": value}
        if self.pose_sigma is not None:
            rng = np.random.default_rng(seed)
            noise = rng.standard_normal((len(table["robots"]), 3)) * self.pose_sigma
            for robot, d in zip(table["robots"], noise, strict=True):
                pose = [float(x) for x in robot["pose"]]
                robot["pose"] = [pose[0] + float(d[0]), pose[1] + float(d[1]), pose[2] + float(d[2]), pose[3]]
        return table

    def scenario(self, index: int, seed: int, params: Sequence[Any]) -> scn.Scenario:
        """The validated scenario of rollout ``index``; a ValueError names the rollout and its values."""
        try:
            return scn.from_table(self.table(seed, params))
        except ValueError as err:
            raise ValueError(f"rollout {index} ({self.describe(params)}): {err}") from None

    def describe(self, params: Sequence[Any]) -> str:
        return ", ".join(f"{a.key} = {_short(v)}" for a, v in zip(self.axes, params, strict=True)) or "base"


def _short(value: Any) -> str:
    return f"{value:.6g}" if isinstance(value, float) else repr(value)


def _scale_initial_error(table: dict[str, Any], s: float) -> None:
    """Translate every robot (heading kept) so that its initial α error becomes ``s`` times larger."""
    try:
        sc = scn.from_table(table)
    except ValueError as err:
        raise ValueError(f"initial.distance_scale needs a valid scenario first: {err}") from None
    pose = sc.poses.copy()
    pose[:, 3] = sat(pose[:, 3], sc.vehicle_array("steer_limit"))
    alpha = kinematics.alpha(pose[None], sc.vehicle_array("l3"), sc.vehicle_array("e"))
    _, ref = runner.reference(sc, np.zeros(1), alpha)
    shift = (s - 1.0) * (alpha[0] - ref[0])
    for robot, d in zip(table["robots"], shift, strict=True):
        p = [float(x) for x in robot["pose"]]
        robot["pose"] = [p[0] + float(d[0]), p[1] + float(d[1]), p[2], p[3]]


@dataclass(frozen=True, eq=False)
class SweepSpec:
    """A validated sweep spec. Build it with :func:`load_spec` (file or table)."""

    name: str
    description: str
    base: str
    recipe: Recipe
    mode: str
    count: int | None
    repeats: int
    seed: int
    table: dict[str, Any]
    hash: str
    source: Path | None = None

    @property
    def axes(self) -> tuple[Axis, ...]:
        return self.recipe.axes

    @property
    def backend(self) -> str:
        return self.recipe.backend

    @property
    def num_points(self) -> int:
        if self.mode == "grid":
            return math.prod(len(a.values or ()) for a in self.axes)
        assert self.count is not None
        return self.count

    def __len__(self) -> int:
        return self.num_points * self.repeats

    @functools.cached_property
    def _design(self) -> list[list[Any]] | None:
        """Per-point axis values of a random/lhs sweep (one joint draw from the design stream)."""
        if self.mode == "grid":
            return None
        n, d = self.num_points, len(self.axes)
        rng = np.random.default_rng(np.random.SeedSequence(self.seed, spawn_key=(_DESIGN_KEY,)))
        if self.mode == "random":
            u = rng.random((n, d))
        else:  # Latin hypercube: one sample in each of n equal strata per axis, strata shuffled
            u = np.empty((n, d))
            for j in range(d):
                u[:, j] = (rng.permutation(n) + rng.random(n)) / n
        cols = [axis.from_unit(u[:, j]) for j, axis in enumerate(self.axes)]
        return [list(row) for row in zip(*cols, strict=True)] if d else [[] for _ in range(n)]

    def point_of(self, index: int) -> tuple[int, int]:
        """``(design point, repeat)`` of rollout ``index``."""
        self._check_index(index)
        return divmod(index, self.repeats)

    def params(self, index: int) -> list[Any]:
        """The axis values of rollout ``index`` (grid: the first axis varies slowest)."""
        point, _ = self.point_of(index)
        if self.mode != "grid":
            assert self._design is not None
            return list(self._design[point])
        out = []
        for axis in reversed(self.axes):
            point, k = divmod(point, len(axis.values or ()))
            out.append(axis.values[k])
        return out[::-1]

    def seed_of(self, index: int) -> int:
        """Seed of rollout ``index`` (:func:`rollout_seed` of the root seed)."""
        self._check_index(index)
        return rollout_seed(self.seed, index)

    def scenario(self, index: int) -> scn.Scenario:
        """The exact scenario of rollout ``index`` (what :func:`replay` returns)."""
        return self.recipe.scenario(index, self.seed_of(index), self.params(index))

    def operating_point(self) -> list[Any]:
        """The base scenario's value on every axis (``None`` where it has none)."""
        out = []
        for axis in self.axes:
            if axis.key == "initial.heading_offset":
                out.append(0.0)
            elif axis.key == "initial.distance_scale":
                out.append(1.0)
            elif axis.key == "network.loop_delay":
                out.append(self.recipe.base_table.get("network", {}).get("own_delay", 0.0))
            else:
                assert axis.path is not None
                out.append(axis.path.get(self.recipe.base_table))
        return out

    def _check_index(self, index: int) -> None:
        if isinstance(index, bool) or not isinstance(index, int | np.integer) or not 0 <= index < len(self):
            raise ValueError(f"index: {index!r} is not a rollout of this sweep (0 .. {len(self) - 1})")


def rollout_seed(root: int, index: int) -> int:
    """Seed of rollout ``index``: the first 63 bits of ``SeedSequence(root).spawn(n)[index]``'s state.

    Deterministic in ``(root, index)`` alone, so any rollout can be replayed without the others.
    """
    child = np.random.SeedSequence(root, spawn_key=(int(index),))
    return int(child.generate_state(1, dtype=np.uint64)[0] >> np.uint64(1))


def load_spec(spec: str | os.PathLike[str] | Mapping[str, Any]) -> SweepSpec:
    """Read and validate a sweep spec: a TOML path, a name in ``scenarios/sweeps/``, or a parsed table.

    Raises:
        ValueError: naming the spec key (``axes[2].range``, ``base_overrides.vehicle.l3``, ...).
    """
    if isinstance(spec, Mapping):
        return from_table(spec)
    path = Path(spec)
    if path.suffix != ".toml" and not path.is_file():
        candidate = SWEEPS_DIR / f"{spec}.toml"
        if candidate.is_file():
            path = candidate
    if not path.is_file():
        shipped = ", ".join(sorted(p.stem for p in SWEEPS_DIR.glob("*.toml")))
        raise ValueError(f"spec: {str(spec)!r} is not a sweep spec file (shipped sweeps: {shipped})")
    try:
        table = tomllib.loads(path.read_text(encoding="utf-8"))
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as err:
        raise ValueError(f"{path.name}: not valid TOML: {err}") from None
    return from_table(table, source=path)


def from_table(table: Mapping[str, Any], *, source: Path | None = None) -> SweepSpec:
    """Validate a parsed sweep spec table (see :func:`load_spec`)."""
    cfg.check_keys(table, SPEC_KEYS, "")
    name = cfg.get_str(table, "name", "", source.stem if source is not None else None)
    if name is None:
        raise ValueError("name: missing; give the sweep a name (it names the output folder)")
    if not name or any(c in name for c in '/\\:*?"<>|\0') or name.startswith("."):
        raise cfg.key_error("", "name", f"{name!r} must be a plain file name (it names the output folder)")
    description = cfg.get_str(table, "description", "", "")
    base_ref = cfg.get_str(table, "base", "", required=True)
    base_table = _base_table(base_ref, source)

    for i, key in enumerate(_list(table, "base_remove", "")):
        where = f"base_remove[{i + 1}]"
        path = KeyPath.parse(key, where)
        try:
            targets = path.targets(base_table, create=False)
        except ValueError as err:
            raise ValueError(f"{where}: {err}") from None
        for container, k in targets:
            if isinstance(container, dict) and k in container:
                del container[k]
            else:
                raise ValueError(f"{where}: {key!r} is not set in the base scenario; nothing to remove")
    overrides = table.get("base_overrides", {})
    if not isinstance(overrides, Mapping):
        raise ValueError("base_overrides: expected a table of scenario keys, e.g. [base_overrides.vehicle]")
    for key, value in _flatten(overrides):
        where = f"base_overrides.{key}"
        path = KeyPath.parse(key, where)
        try:
            path.set(base_table, value)
        except ValueError as err:
            raise ValueError(f"{where}: {err}") from None
    if "duration" in table:
        if "duration" in overrides:
            raise ValueError("duration: given twice (also in base_overrides); keep one")
        base_table["duration"] = cfg.get_float(table, "duration", "", positive=True, unit="s")
    try:
        base_sc = scn.from_table(base_table)
    except ValueError as err:
        raise ValueError(
            f"base: the base scenario {base_ref!r} with the overrides is invalid: {err}"
        ) from None

    mode = cfg.get_str(table, "mode", "", "grid", choices=MODES)
    backend = cfg.get_str(table, "backend", "", "kinematic", choices=runner.BACKENDS)
    seed = cfg.get_int(table, "seed", "", 0, minimum=0, maximum=2**63 - 1)
    repeats = cfg.get_int(table, "repeats", "", 1, minimum=1)
    if mode == "grid":
        if "count" in table:
            raise ValueError("count: only used in mode = 'random' or 'lhs'; a grid has one rollout per point")
        count = None
    else:
        count = cfg.get_int(table, "count", "", required=True, minimum=1, maximum=MAX_ROLLOUTS)
    axes = _axes(table, mode, base_table)
    settle = cfg.get_float(table, "settle", "", DEFAULT_SETTLE, nonnegative=True, unit="s")
    if settle >= base_sc.duration:
        raise cfg.key_error(
            "", "settle", f"{settle} s must be shorter than the duration {base_sc.duration} s"
        )
    collision = cfg.get_float(table, "collision_distance", "", None, nonnegative=True, unit="m")
    sigma = _pose_sigma(table.get("perturb"), base_sc.num_robots)

    recipe = Recipe(base_table=base_table, axes=axes, pose_sigma=sigma, backend=backend, settle=settle,
                    collision_distance=collision)  # fmt: skip
    content = {
        "base_table": base_table,
        "axes": [{"key": a.key, "values": a.values, "range": [a.low, a.high], "spacing": a.spacing}
                 for a in axes],
        "mode": mode, "count": count, "repeats": repeats, "backend": backend, "seed": seed,
        "pose_sigma": None if sigma is None else sigma.tolist(), "settle": settle,
        "collision_distance": collision,
    }  # fmt: skip
    digest = hashlib.sha256(json.dumps(content, sort_keys=True, default=str).encode()).hexdigest()
    spec = SweepSpec(name=name, description=description, base=base_ref, recipe=recipe, mode=mode, count=count,
                     repeats=repeats, seed=seed, table=dict(table), hash=digest, source=source)  # fmt: skip
    if len(spec) > MAX_ROLLOUTS:
        raise ValueError(
            f"axes: the sweep has {len(spec)} rollouts (limit {MAX_ROLLOUTS:.0e}); use fewer samples"
        )
    if len(spec) == 0:
        raise ValueError("axes: the sweep has no rollouts")
    return spec


def _base_table(ref: str, source: Path | None) -> dict[str, Any]:
    path = Path(ref)
    if source is not None and path.suffix in (".toml", ".py") and not path.is_absolute():
        beside = source.parent / path
        if beside.is_file():
            ref = str(beside)
    try:
        return copy.deepcopy(dict(scn.load(ref).table))
    except ValueError as err:
        raise ValueError(f"base: {err}") from None


def _list(table: Mapping[str, Any], key: str, where: str) -> list[Any]:
    value = table.get(key, [])
    if not isinstance(value, list):
        raise cfg.key_error(where, key, f"expected a list, got {_kind_of(value)}")
    return value


def _flatten(table: Mapping[str, Any], prefix: str = "") -> Iterable[tuple[str, Any]]:
    """Leaf ``(dotted path, value)`` pairs of a nested override table (tables are merged, not replaced)."""
    for key, value in table.items():
        path = f"{prefix}.{key}" if prefix else str(key)
        if isinstance(value, Mapping):
            if not value:
                raise ValueError(f"base_overrides.{path}: empty table; give the keys to override")
            yield from _flatten(value, path)
        else:
            yield path, value


def _axes(table: Mapping[str, Any], mode: str, base_table: dict[str, Any]) -> tuple[Axis, ...]:
    entries = table.get("axes")
    if not isinstance(entries, list) or not entries:
        raise ValueError(
            "axes: missing; add one [[axes]] table per parameter, e.g. key = 'control.k', values = [...]"
        )
    axes, seen = [], set()
    for n, entry in enumerate(entries):
        where = f"axes[{n + 1}]"
        if not isinstance(entry, Mapping):
            raise ValueError(f"{where}: expected a table with key and values (or range)")
        cfg.check_keys(entry, AXIS_KEYS, where)
        key = cfg.get_str(entry, "key", where, required=True)
        if key in seen:
            raise cfg.key_error(where, "key", f"{key!r} is already an axis; each key may vary along one axis")
        seen.add(key)
        path = None
        if key.startswith("initial.") or key in DERIVED_KEYS:
            if key not in DERIVED_KEYS:
                raise cfg.key_error(
                    where, "key", f"{key!r} is not known; the initial.* keys are {', '.join(DERIVED_KEYS)}"
                )
        else:
            path = KeyPath.parse(key, f"{where}.key")
            try:
                path.targets(copy.deepcopy(base_table), create=True)
            except ValueError as err:
                raise ValueError(f"{where}.key: {err}") from None
        axes.append(_axis(entry, key, path, mode, where))
    return tuple(axes)


def _axis(entry: Mapping[str, Any], key: str, path: KeyPath | None, mode: str, where: str) -> Axis:
    if ("values" in entry) == ("range" in entry):
        raise ValueError(
            f"{where}: give exactly one of 'values' (a list) or 'range' ([low, high] with samples)"
        )
    if "values" in entry:
        for k in ("samples", "spacing"):
            if k in entry:
                raise cfg.key_error(where, k, "only used with 'range'; 'values' lists every value")
        values = entry["values"]
        if not isinstance(values, list) or not values:
            raise cfg.key_error(where, "values", "expected a non-empty list of values")
        if path is None:
            for i, v in enumerate(values):
                if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
                    raise cfg.key_error(where, f"values[{i + 1}]", f"{key} takes numbers, got {v!r}")
            values = [float(v) for v in values]
        return Axis(key=key, path=path, values=tuple(values), where=where)
    rng = cfg.get_array(entry, "range", where, (2,), what="[low, high]")
    low, high = float(rng[0]), float(rng[1])
    if not low < high:
        raise cfg.key_error(where, "range", f"must be [low, high] with low < high, got [{low}, {high}]")
    spacing = cfg.get_str(entry, "spacing", where, "linear", choices=SPACINGS)
    if spacing == "log" and low <= 0:
        raise cfg.key_error(where, "range", f"log spacing needs low > 0, got {low}")
    if mode == "grid":
        samples = cfg.get_int(entry, "samples", where, required=True, minimum=1)
        if samples == 1:
            grid = [low]
        else:  # rounded to 12 significant digits: 0.62, not 0.6199999999999999
            raw = np.geomspace(low, high, samples) if spacing == "log" else np.linspace(low, high, samples)
            grid = [float(f"{x:.12g}") for x in raw]
        return Axis(key=key, path=path, values=tuple(grid), low=low, high=high, spacing=spacing, where=where)
    if "samples" in entry:
        raise cfg.key_error(
            where, "samples", f"only used in mode = 'grid'; mode = {mode!r} draws 'count' points"
        )
    return Axis(key=key, path=path, values=None, low=low, high=high, spacing=spacing, where=where)


def _pose_sigma(perturb: Any, n: int) -> np.ndarray | None:
    if perturb is None:
        return None
    cfg.check_keys(perturb, PERTURB_KEYS, "perturb")
    raw = perturb.get("pose_sigma")
    if raw is None:
        return None
    shape = (n, 3) if isinstance(raw, list) and raw and isinstance(raw[0], list) else (3,)
    sigma = cfg.get_array(
        perturb, "pose_sigma", "perturb", shape, what="[σx m, σy m, σθ rad] (per robot or for all)"
    )
    if np.any(sigma < 0):
        raise ValueError("perturb.pose_sigma: standard deviations must be >= 0")
    return np.broadcast_to(sigma, (n, 3)).copy()


def replay(spec: SweepSpec | str | os.PathLike[str] | Mapping[str, Any], index: int) -> scn.Scenario:
    """The exact scenario of rollout ``index``: ``runner.simulate(replay(spec, i), spec.backend)``
    reproduces row ``i`` (bitwise on the same machine)."""
    if not isinstance(spec, SweepSpec):
        spec = load_spec(spec)
    return spec.scenario(index)


# --------------------------------------------------------------------------- simulation


def batch_key(sc: scn.Scenario) -> tuple[Any, ...]:
    """Rollouts with equal keys can share one batched kinematic call."""
    c = sc.control
    edges = tuple(map(tuple, sc.graph.edges.tolist()))
    return (sc.num_robots, edges, c.mode, c.leader, c.feedforward, c.steer_feedback, sc.duration,
            sc.sim.dt, sc.sim.record_dt, _network_key(sc))  # fmt: skip


def _network_key(sc: scn.Scenario) -> tuple[Any, ...]:
    """A channel runs for every entry of a batch or for none, on one exchange period."""
    return ("ideal",) if sc.network.ideal else ("channel", sc.network.period)


def physics_batch_key(sc: scn.Scenario) -> tuple[Any, ...]:
    """Rollouts with equal keys can share one :func:`carform_mj.physics.simulate_batch` call."""
    c = sc.control
    edges = tuple(map(tuple, sc.graph.edges.tolist()))
    models = tuple(v.model for v in sc.vehicles)
    return (sc.num_robots, models, edges, c.mode, c.leader, c.feedforward, c.steer_feedback, sc.duration,
            sc.sim.record_dt, sc.physics.timestep, sc.physics.control_dt, _network_key(sc))  # fmt: skip


def _kinematic_rollout(sc: scn.Scenario, t: np.ndarray, state: np.ndarray, control: np.ndarray) -> Rollout:
    """The rollout of one batch entry, assembled exactly as :func:`runner.simulate` does."""
    pose = state.copy()
    pose[..., 3] = sat(state[..., 3], sc.vehicle_array("steer_limit"))
    return runner.make_rollout(sc, t, pose, state[..., 3].copy(), control)


def simulate_batch(scenarios: Sequence[scn.Scenario]) -> list[Rollout]:
    """Kinematic rollouts of scenarios sharing :func:`batch_key`, in ONE batched kernel call.

    Each equals ``runner.simulate(sc, "kinematic")`` bit for bit.
    """
    if not scenarios:
        return []
    key = batch_key(scenarios[0])
    if any(batch_key(sc) != key for sc in scenarios):
        raise ValueError("scenarios: a batch needs one graph topology, mode, leader and time grid")
    ref = scenarios[0]
    trajectories = None if ref.trajectory is None else [sc.trajectory for sc in scenarios]
    result = kinematic.simulate([sc.controller() for sc in scenarios], trajectories,
                                np.stack([sc.poses for sc in scenarios]), ref.duration, dt=ref.sim.dt,
                                record_dt=ref.sim.record_dt, network=[sc.network for sc in scenarios],
                                seed=[sc.seed for sc in scenarios])  # fmt: skip
    return [
        _kinematic_rollout(sc, result.t, result.state[b], result.control[b]) for b, sc in enumerate(scenarios)
    ]


def result_row(recipe: Recipe, index: int, seed: int, params: Sequence[Any], sc: scn.Scenario,
               rollout: Rollout | None, *, wall_time: float, error: str | None = None,
               point: int = 0, repeat: int = 0) -> dict[str, Any]:  # fmt: skip
    """One row of the results table (column meanings in docs/sweeps.md)."""
    row: dict[str, Any] = {"index": index, "point": point, "repeat": repeat, "seed": seed}
    for axis, value in zip(recipe.axes, params, strict=True):
        row[axis.key] = value if isinstance(value, str | int | float | bool) else json.dumps(value)
    row.update(dict.fromkeys(RESULT_COLUMNS))
    threshold = recipe.collision_distance
    if threshold is None:
        threshold = 2.0 * float(sc.vehicle_array("l1").min())
    if rollout is not None and len(rollout.t) > 1:
        m = metrics.compute(rollout, tol=sc.metrics.tol)
        t_end = float(rollout.t[-1])
        conv = m["convergence_time"]
        axle, alpha = m["min_distance"]["axle"]["distance"], m["min_distance"]["alpha"]["distance"]
        row.update(
            converged=error is None and conv is not None and conv <= t_end - recipe.settle,
            convergence_time=conv,
            final_error_max=m["final_error_max"],
            rms_error_max=m["rms_error_max"],
            saturated_fraction=m["saturated_fraction"],
            last_saturated_time=m["last_saturated_time"],
            min_axle_distance=axle,
            min_alpha_distance=alpha,
            min_chassis_distance=m["min_distance"].get("chassis", {}).get("distance"),
            collision=axle is not None and axle < threshold,
            t_end=t_end,
        )
        if "physics" in m:
            # Physics knows when two chassis actually touch: that replaces the distance proxy.
            row.update(
                slip_rms=m["physics"]["slip_rms"],
                slip_angle_rms_deg=m["physics"]["slip_angle_rms_deg"],
                collision=m["physics"]["car_contact_fraction"] > 0,
            )
    else:
        row.update(converged=False, t_end=0.0)
    row.update(completed=error is None, error=error, wall_time_s=wall_time)
    return row


def run_chunk(recipe: Recipe, items: Sequence[tuple[int, int, int, int, list[Any]]]) -> list[dict[str, Any]]:
    """Simulate one chunk ``[(index, point, repeat, seed, params), ...]`` and return its rows.

    Module-level (importable by spawned processes and Dask workers). A chunk runs as one batch
    (kinematic: :func:`simulate_batch`; physics: :func:`carform_mj.physics.simulate_batch` on one
    thread), each result equal to its single rollout bit for bit; a physics rollout stopped by a
    MuJoCo warning becomes a row with ``completed = false`` and its ``error`` instead of failing
    the sweep.
    """
    scenarios = [recipe.scenario(index, seed, params) for index, _, _, seed, params in items]
    rows = []
    if recipe.backend == "kinematic":
        t0 = time.perf_counter()
        rollouts = simulate_batch(scenarios)
        share = (time.perf_counter() - t0) / len(items)
        for (index, point, repeat, seed, params), sc, r in zip(items, scenarios, rollouts, strict=True):
            t1 = time.perf_counter()
            row = result_row(recipe, index, seed, params, sc, r, wall_time=0.0, point=point, repeat=repeat)
            row["wall_time_s"] = share + time.perf_counter() - t1
            rows.append(row)
        return rows
    from carform_mj import physics  # imports mujoco: only in workers that run physics

    for (index, _, _, _, params), sc in zip(items, scenarios, strict=True):
        try:
            physics.vehicle_params(sc)
        except ValueError as err:
            raise ValueError(f"rollout {index} ({recipe.describe(params)}): {err}") from None
    t0 = time.perf_counter()
    # One thread per chunk: the pool (or the cluster) already spreads chunks over the cores, and
    # the results do not depend on the thread count.
    outcomes = physics.simulate_batch(scenarios, nthread=1)
    share = (time.perf_counter() - t0) / len(items)
    for (index, point, repeat, seed, params), sc, out in zip(items, scenarios, outcomes, strict=True):
        t1 = time.perf_counter()
        error = None
        if isinstance(out, physics.PhysicsError):  # keep what it recorded
            rollout, error = out.rollout, str(out)
        else:
            rollout = out
        row = result_row(recipe, index, seed, params, sc, rollout, wall_time=0.0, error=error,
                         point=point, repeat=repeat)  # fmt: skip
        row["wall_time_s"] = share + time.perf_counter() - t1
        rows.append(row)
    return rows


# --------------------------------------------------------------------------- execution


class InlineExecutor(cf.Executor):
    """Runs each submitted call at once in this process (``workers=0``: debugging, tests)."""

    def submit(self, fn: Callable[..., Any], /, *args: Any, **kwargs: Any) -> cf.Future:
        future: cf.Future = cf.Future()
        try:
            future.set_result(fn(*args, **kwargs))
        except Exception as err:
            future.set_exception(err)
        return future


def _one_thread_per_worker() -> None:
    """Pool initializer: the pool already spreads chunks over the cores, so numba's own thread pool
    (the batched kinematic kernel) would only oversubscribe them. Results do not depend on it."""
    import numba

    numba.set_num_threads(1)


def process_executor(workers: int) -> cf.ProcessPoolExecutor:
    """A spawn-context process pool (safe with numba, MuJoCo and threads in the parent)."""
    return cf.ProcessPoolExecutor(
        max_workers=workers,
        mp_context=multiprocessing.get_context("spawn"),
        initializer=_one_thread_per_worker,
    )


def dask_executor(address: str) -> tuple[cf.Executor, Any]:
    """``(executor, client)`` for a running Dask scheduler at ``address`` (``tcp://HOST:PORT``)."""
    try:
        from distributed import Client
    except ImportError:
        raise ValueError(
            "--scheduler: needs dask.distributed; install it with pip install 'carform-mj[cluster]'"
        ) from None
    try:
        client = Client(address, timeout="20s")
    except (OSError, TimeoutError) as err:
        raise ValueError(f"--scheduler: cannot reach the Dask scheduler at {address}: {err}") from None
    return client.get_executor(pure=False), client


def _slots(executor: cf.Executor) -> int:
    """How many chunks the executor runs at once (for chunk sizing and the submission window)."""
    if isinstance(executor, InlineExecutor):
        return 1
    workers = getattr(executor, "_max_workers", None)
    if workers:
        return int(workers)
    client = getattr(executor, "_client", None)
    if client is not None:
        try:
            return max(1, sum(client.nthreads().values()))
        except Exception:  # sizing only; never fail a sweep on it
            return 4
    return os.cpu_count() or 1


def plan_chunks(spec: SweepSpec, todo: Sequence[int], slots: int, chunk_size: int | None = None
                ) -> list[list[tuple[int, int, int, int, list[Any]]]]:  # fmt: skip
    """Validate every rollout in ``todo`` and split them into chunks.

    Rollouts are grouped by :func:`batch_key` (kinematic) or :func:`physics_batch_key` (one batched
    call per chunk), in index order within a group; by default a chunk holds about a quarter of a
    group's share per slot, at most 32 rollouts and about 256 MB of recorded state.
    """
    groups: dict[tuple[Any, ...], list[tuple[int, int, int, int, list[Any]]]] = {}
    sizes: dict[tuple[Any, ...], int] = {}
    for index in todo:
        point, repeat = spec.point_of(index)
        seed, params = spec.seed_of(index), spec.params(index)
        sc = spec.recipe.scenario(index, seed, params)  # validates: a bad value fails before any work
        kinematic_backend = spec.backend == "kinematic"
        key = batch_key(sc) if kinematic_backend else physics_batch_key(sc)
        groups.setdefault(key, []).append((index, point, repeat, seed, params))
        # Recorded float64 values per robot and sample: state, control and rollout arrays; physics
        # also keeps qpos, qvel and actuator forces until the end of the batch (~40 per robot).
        per_robot = 6 * 4 if kinematic_backend else 6 * 4 + 40
        sizes[key] = int(round(sc.duration / sc.sim.record_dt) + 1) * sc.num_robots * per_robot * 8
    chunks = []
    for key, items in groups.items():
        if chunk_size is not None:
            size = chunk_size
        else:
            size = max(
                1, min(_MAX_CHUNK, math.ceil(len(items) / (4 * slots)), int(_CHUNK_BYTES // sizes[key]))
            )
        chunks += [items[i : i + size] for i in range(0, len(items), size)]
    return chunks


@dataclass
class SweepResult:
    """What :func:`run` produced: the merged rows (sorted by index) and the files written."""

    spec: SweepSpec
    out_dir: Path
    rows: list[dict[str, Any]]
    columns: list[str]
    computed: int
    skipped: int
    files: list[Path]
    wall_time: float


def default_out_dir(spec: SweepSpec) -> Path:
    """``./renders/sweeps/NAME/``, relative to the current working directory."""
    return Path.cwd() / "renders" / "sweeps" / spec.name


def columns(spec: SweepSpec) -> list[str]:
    return ["index", "point", "repeat", "seed", *(a.key for a in spec.axes), *RESULT_COLUMNS]


def read_parts(out_dir: str | os.PathLike[str]) -> dict[int, dict[str, Any]]:
    """Rows of every part file in ``OUT/parts/`` by rollout index."""
    rows: dict[int, dict[str, Any]] = {}
    for part in sorted((Path(out_dir) / PARTS).glob("part-*.jsonl")):
        for n, line in enumerate(part.read_text(encoding="utf-8").splitlines()):
            try:
                row = json.loads(line)
                rows[int(row["index"])] = row
            except (ValueError, KeyError, TypeError):
                raise ValueError(
                    f"{part}: line {n + 1} is not a result row; delete the file to recompute it"
                ) from None
    return rows


def _write_part(out_dir: Path, rows: list[dict[str, Any]]) -> Path:
    first = min(r["index"] for r in rows)
    text = "".join(json.dumps(r, allow_nan=True) + "\n" for r in sorted(rows, key=lambda r: r["index"]))
    return io.write_bytes(out_dir / PARTS / f"part-{first:08d}.jsonl", text.encode())


def _prepare(spec: SweepSpec, out_dir: Path) -> dict[int, dict[str, Any]]:
    """Check that ``out_dir`` is new or holds this very sweep; return the rows already computed."""
    if out_dir.exists() and not out_dir.is_dir():
        raise ValueError(f"--out: {out_dir} exists and is not a folder; choose another path")
    manifest = out_dir / MANIFEST
    if manifest.is_file():
        try:
            old = json.loads(manifest.read_text(encoding="utf-8"))
        except ValueError:
            raise ValueError(
                f"--out: {manifest} is not readable JSON; delete {out_dir} to start over"
            ) from None
        if old.get("spec_hash") != spec.hash:
            raise ValueError(
                f"--out: {out_dir} holds the results of a different sweep (spec hash "
                f"{str(old.get('spec_hash'))[:12]} there, {spec.hash[:12]} for this spec); "
                "pass another --out, or delete that folder to start over"
            )
    elif any((out_dir / PARTS).glob("part-*.jsonl")):
        raise ValueError(f"--out: {out_dir / PARTS} holds results but no {MANIFEST}; choose another --out")
    done = read_parts(out_dir)
    stray = [i for i in done if not 0 <= i < len(spec)]
    if stray:
        raise ValueError(
            f"--out: {out_dir} holds rollout {stray[0]}, beyond this sweep's {len(spec)} rollouts"
        )
    return done


def _manifest(spec: SweepSpec, status: str, summary: dict[str, Any] | None = None) -> dict[str, Any]:
    return {
        "name": spec.name,
        "description": spec.description,
        "spec_hash": spec.hash,
        "spec": spec.table,
        "spec_source": str(spec.source) if spec.source else None,
        "base": spec.base,
        "base_table": spec.recipe.base_table,
        "backend": spec.backend,
        "mode": spec.mode,
        "rollouts": len(spec),
        "axes": [
            {"key": a.key, "values": a.values, "low": a.low, "high": a.high, "spacing": a.spacing}
            for a in spec.axes
        ],
        "operating_point": spec.operating_point(),
        "tol": spec.recipe.base_table.get("metrics", {}).get("tol", scn.MetricsConfig.tol),
        "settle": spec.recipe.settle,
        "collision_distance": spec.recipe.collision_distance,
        "versions": runner.versions(spec.backend),
        "status": status,
        "summary": summary,
    }


def run(
    spec: SweepSpec | str | os.PathLike[str] | Mapping[str, Any],
    *,
    out_dir: str | os.PathLike[str] | None = None,
    workers: int | None = None,
    scheduler: str | None = None,
    executor: cf.Executor | None = None,
    chunk_size: int | None = None,
    plots: bool = True,
    progress: Callable[[int, int], None] | None = None,
) -> SweepResult:
    """Run (or resume) a sweep and write its outputs into ``out_dir``.

    Args:
        spec: a :class:`SweepSpec`, a spec file path or name, or a parsed table.
        out_dir: output folder (default ``renders/sweeps/NAME/``). Rollouts already in its part
            files are skipped; a folder of another spec is refused.
        workers: local processes; ``0`` runs in this process; default ``os.cpu_count()``.
        scheduler: ``tcp://HOST:PORT`` of a Dask scheduler instead of local processes.
        executor: any :class:`concurrent.futures.Executor` (not shut down here).
        chunk_size: rollouts per chunk (default: see :func:`plan_chunks`).
        plots: write the convergence figures.
        progress: called as ``progress(done, total)`` after each chunk (rollouts of this run).

    Raises:
        ValueError: a bad spec, out dir or rollout value, naming it. Parts of finished chunks are
            kept on any error or interrupt; running again resumes.
    """
    if not isinstance(spec, SweepSpec):
        spec = load_spec(spec)
    given = sum(x is not None for x in (workers, scheduler, executor))
    if given > 1:
        raise ValueError("--workers/--scheduler: give at most one of workers, scheduler and executor")
    if workers is not None and (isinstance(workers, bool) or not isinstance(workers, int) or workers < 0):
        raise ValueError(f"--workers: must be an integer >= 0, got {workers!r}")
    if chunk_size is not None and (not isinstance(chunk_size, int) or chunk_size < 1):
        raise ValueError(f"--chunk-size: must be an integer >= 1, got {chunk_size!r}")
    out = Path(out_dir) if out_dir is not None else default_out_dir(spec)
    t_start = time.perf_counter()
    done = _prepare(spec, out)
    io.write_json(out / MANIFEST, _manifest(spec, "running"))
    todo = [i for i in range(len(spec)) if i not in done]

    client = None
    own = executor is None
    if executor is None:
        if scheduler is not None:
            executor, client = dask_executor(scheduler)
        elif workers == 0 or not todo:
            executor = InlineExecutor()
        else:
            n = workers or os.cpu_count() or 1
            executor = process_executor(min(n, len(todo)))
    try:
        slots = _slots(executor)
        chunks = plan_chunks(spec, todo, slots, chunk_size)
        # in-process, one chunk at a time: each part is written before the next chunk starts
        window = 1 if isinstance(executor, InlineExecutor) else 2 * slots
        _execute(spec.recipe, executor, chunks, out, window, len(todo), progress)
    finally:
        try:
            if isinstance(executor, cf.ProcessPoolExecutor) and own:
                executor.shutdown(wait=True, cancel_futures=True)
            elif own:
                executor.shutdown(wait=True)
        finally:
            if client is not None:
                client.close()

    rows_by_index = read_parts(out)
    missing = [i for i in range(len(spec)) if i not in rows_by_index]
    if missing:  # cannot happen unless part files were removed while running
        raise ValueError(f"--out: rollouts {missing[:5]} are missing from {out / PARTS}; run the sweep again")
    cols = columns(spec)
    rows = [{c: rows_by_index[i].get(c) for c in cols} for i in range(len(spec))]
    files = write_table(out / "results", rows, cols)
    if plots:
        files += write_figures(spec, rows, out)
    summary = summarize(rows)
    summary["wall_time_s_this_run"] = time.perf_counter() - t_start
    files.insert(0, io.write_json(out / MANIFEST, _manifest(spec, "complete", summary)))
    return SweepResult(spec=spec, out_dir=out, rows=rows, columns=cols, computed=len(todo), skipped=len(done),
                       files=files, wall_time=time.perf_counter() - t_start)  # fmt: skip


def _execute(recipe: Recipe, executor: cf.Executor, chunks: list[list[Any]], out: Path, window: int,
             total: int, progress: Callable[[int, int], None] | None) -> None:  # fmt: skip
    """Submit chunks (at most ``window`` in flight), writing each part file as its chunk completes.

    After a failed chunk no new chunk is submitted, the chunks in flight are still collected (and
    written), then the first error is raised. An interrupt cancels what has not started.
    """
    pending: dict[cf.Future, list[Any]] = {}
    queue = iter(chunks)
    finished = 0
    first_error: BaseException | None = None

    def fill() -> None:
        while first_error is None and len(pending) < max(1, window):
            chunk = next(queue, None)
            if chunk is None:
                return
            pending[executor.submit(run_chunk, recipe, chunk)] = chunk

    try:
        fill()
        while pending:
            ready, _ = cf.wait(pending, return_when=cf.FIRST_COMPLETED)
            for future in ready:
                chunk = pending.pop(future)
                try:
                    rows = future.result()
                except Exception as err:
                    first_error = first_error or err
                    continue
                _write_part(out, rows)
                finished += len(chunk)
                if progress is not None:
                    progress(finished, total)
            fill()
    except BaseException:
        for future in pending:
            future.cancel()
        raise
    if first_error is not None:
        raise first_error


def summarize(rows: list[dict[str, Any]]) -> dict[str, Any]:
    """Counts over the table: rollouts, converged, collisions, errors, wall time."""
    conv = [r["convergence_time"] for r in rows if r["converged"]]
    return {
        "rollouts": len(rows),
        "converged": sum(bool(r["converged"]) for r in rows),
        "collisions": sum(bool(r["collision"]) for r in rows),
        "stopped_early": sum(not r["completed"] for r in rows),
        "convergence_time_median": float(np.median(conv)) if conv else None,
        "convergence_time_max": float(max(conv)) if conv else None,
        "wall_time_s_total": float(sum(r["wall_time_s"] or 0.0 for r in rows)),
    }


def _csv_cell(value: Any) -> Any:
    if value is None:
        return ""
    return str(value).lower() if isinstance(value, bool) else value


def write_table(stem: Path, rows: list[dict[str, Any]], cols: list[str]) -> list[Path]:
    """``STEM.csv`` (always) and ``STEM.parquet`` (if pyarrow imports), atomically."""
    buf = _stdio.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    writer.writerow(cols)
    for row in rows:
        writer.writerow([_csv_cell(row[c]) for c in cols])
    files = [io.write_bytes(stem.with_suffix(".csv"), buf.getvalue().encode())]
    try:
        import pyarrow as pa
        import pyarrow.parquet as pq
    except ImportError:
        return files
    table = pa.Table.from_pylist([{c: r[c] for c in cols} for r in rows])
    path = stem.with_suffix(".parquet")
    with io.atomic_path(path) as tmp:
        pq.write_table(table, tmp)
    files.append(path)
    return files


# --------------------------------------------------------------------------- figures


def write_figures(spec: SweepSpec, rows: list[dict[str, Any]], out_dir: Path) -> list[Path]:
    """The convergence figures that fit the sweep (see the module docstring); atomic PNGs."""
    varying = [j for j, a in enumerate(spec.axes) if a.values is None or len(a.values) > 1]
    if spec.mode == "grid" and len(varying) == 2:
        return [_map_figure(spec, rows, varying, out_dir / f"{spec.name}_convergence_map.png")]
    if spec.mode == "grid" and len(varying) == 1:
        return [_line_figure(spec, rows, varying[0], out_dir / f"{spec.name}_convergence.png")]
    if spec.mode != "grid" and len(varying) >= 1:
        return [_scatter_figure(spec, rows, varying[:2], out_dir / f"{spec.name}_samples.png")]
    return []


def _new_figure(ncols: int, size: tuple[float, float]) -> tuple[Any, list[Any]]:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=size, layout="constrained")
    FigureCanvasAgg(fig)
    return fig, list(np.atleast_1d(fig.subplots(1, ncols, squeeze=False)[0]))


def _save(fig: Any, path: Path) -> Path:
    with io.atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=120)
    return path


def _label(axis: Axis) -> str:
    units = {"vehicle.steer_limit": "b* [rad]", "trajectory.omega": "ω [rad/s]", "control.k": "k [1/s]",
             "initial.heading_offset": "initial heading offset [rad]",
             "initial.distance_scale": "initial α-error scale [-]", "network.delay": "delay τ [s]",
             "network.loop_delay": "loop delay τ (own and neighbours') [s]"}  # fmt: skip
    return units.get(axis.key, axis.key)


def _per_point(spec: SweepSpec, rows: list[dict[str, Any]]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per design point: fraction converged, median convergence time (NaN if none), any collision."""
    n = spec.num_points
    frac, tconv, coll = np.zeros(n), np.full(n, np.nan), np.zeros(n, dtype=bool)
    for p in range(n):
        group = rows[p * spec.repeats : (p + 1) * spec.repeats]
        frac[p] = np.mean([bool(r["converged"]) for r in group])
        times = [r["convergence_time"] for r in group if r["converged"]]
        if times:
            tconv[p] = float(np.median(times))
        coll[p] = any(bool(r["collision"]) for r in group)
    return frac, tconv, coll


def _log_scale(axis: Axis) -> bool:
    """Plot on a log scale: log-spaced ranges, and value lists of positive numbers spaced more evenly
    in log than in linear terms (e.g. ω = π/60 · 2^(j/2))."""
    if axis.spacing == "log":
        return True
    values = axis.values or ()
    if len(values) < 3 or not all(
        isinstance(v, int | float) and not isinstance(v, bool) and v > 0 for v in values
    ):
        return False
    v = np.sort(np.asarray(values, dtype=float))
    lin, log = np.diff(v), np.diff(np.log(v))
    if lin.min() <= 0:
        return False
    return bool(np.std(log) / np.mean(log) < np.std(lin) / np.mean(lin))


def _coords(axis: Axis) -> tuple[np.ndarray, np.ndarray, list[str] | None]:
    """Cell centres, cell edges and (for non-numeric values) tick labels of a grid axis, sorted."""
    values = list(axis.values or ())
    numeric = all(isinstance(v, int | float) and not isinstance(v, bool) for v in values)
    if not numeric:
        pos = np.arange(len(values), dtype=float)
        return pos, np.arange(len(values) + 1) - 0.5, [str(v) for v in values]
    v = np.asarray(values, dtype=float)
    s = np.sort(v)
    log = _log_scale(axis)
    w = np.log(s) if log else s
    if len(w) == 1:
        edges = np.array([w[0] - 0.5, w[0] + 0.5]) if not log else np.array([w[0] - 0.1, w[0] + 0.1])
    else:
        mid = (w[1:] + w[:-1]) / 2
        edges = np.concatenate(([w[0] - (mid[0] - w[0])], mid, [w[-1] + (w[-1] - mid[-1])]))
    return v, (np.exp(edges) if log else edges), None


def _map_figure(spec: SweepSpec, rows: list[dict[str, Any]], varying: list[int], path: Path) -> Path:
    from matplotlib import colormaps
    from matplotlib.colors import ListedColormap

    jx, jy = varying
    ax_x, ax_y = spec.axes[jx], spec.axes[jy]
    x, xe, xlabels = _coords(ax_x)
    y, ye, ylabels = _coords(ax_y)
    frac, tconv, coll = _per_point(spec, rows)
    shape = tuple(len(a.values or ()) for a in spec.axes)
    # the grid index has the first axis slowest: reshape to the axes, then take the (y, x) plane
    frac_g, t_g, c_g = (a.reshape(shape) for a in (frac, tconv, coll))
    other = tuple(0 if j not in varying else slice(None) for j in range(len(shape)))
    frac_g, t_g, c_g = frac_g[other], t_g[other], c_g[other]
    if jx < jy:  # arrays are (x, y) here: put y on rows
        frac_g, t_g, c_g = frac_g.T, t_g.T, c_g.T
    ox = np.argsort(x) if xlabels is None else np.arange(len(x))
    oy = np.argsort(y) if ylabels is None else np.arange(len(y))
    frac_g, t_g, c_g = frac_g[np.ix_(oy, ox)], t_g[np.ix_(oy, ox)], c_g[np.ix_(oy, ox)]
    xs, ys = np.sort(x) if xlabels is None else x, np.sort(y) if ylabels is None else y

    fig, (left, right) = _new_figure(2, (12.0, 5.2))
    if spec.repeats == 1:
        cmap = ListedColormap(["#d9534f", "#5cb85c"])
        left.pcolormesh(xe, ye, frac_g, cmap=cmap, vmin=0, vmax=1, edgecolors="white", linewidth=0.5)
        left.set_title("converged (green) / not converged (red)")
    else:
        mesh = left.pcolormesh(
            xe, ye, frac_g, cmap="RdYlGn", vmin=0, vmax=1, edgecolors="white", linewidth=0.5
        )
        fig.colorbar(mesh, ax=left, label=f"fraction converged ({spec.repeats} draws per point)")
        left.set_title("fraction converged")
    cmap_t = colormaps["viridis"].with_extremes(bad="#bbbbbb")
    mesh = right.pcolormesh(xe, ye, np.ma.masked_invalid(t_g), cmap=cmap_t, edgecolors="white", linewidth=0.5)
    fig.colorbar(mesh, ax=right, label="convergence time [s]")
    right.set_title("convergence time (grey: not converged)")
    annotate = t_g.size <= 400
    op = spec.operating_point()
    cx, cy = xs, ys  # the grid values themselves (cells need not be centred on them)
    kx = _inside(xe, 0.82, _log_scale(ax_x))
    ky = _inside(ye, 0.8, _log_scale(ax_y))
    for ax in (left, right):
        iy, ix = np.nonzero(c_g)
        if iy.size:
            ax.plot(kx[ix], ky[iy], ls="none", marker="x", color="black", ms=4.5, mew=1.0, alpha=0.75)
        if ax is right and annotate and np.isfinite(t_g).any():
            light = np.nanpercentile(t_g, 70)
            for iy, ix in zip(*np.nonzero(np.isfinite(t_g)), strict=True):
                ax.text(cx[ix], cy[iy], f"{t_g[iy, ix]:.0f}", ha="center", va="center", fontsize=6.5,
                        color="white" if t_g[iy, ix] < light else "black")  # fmt: skip
        ax.set_xlabel(_label(ax_x))
        ax.set_ylabel(_label(ax_y))
        if _log_scale(ax_x):
            ax.set_xscale("log")
        if _log_scale(ax_y):
            ax.set_yscale("log")
        _grid_ticks(ax.xaxis, x, xlabels)
        _grid_ticks(ax.yaxis, y, ylabels)
        marked = _mark_operating_point(ax, op[jx], op[jy], xe, ye, xlabels, ylabels, ax_x, ax_y)
    tol = spec.recipe.base_table.get("metrics", {}).get("tol", scn.MetricsConfig.tol)
    duration = spec.recipe.base_table["duration"]
    fig.suptitle(f"{spec.name} ({spec.backend}, {duration:g} s): converged = α error ≤ {tol:g} m over at "
                 f"least the last {spec.recipe.settle:g} s")  # fmt: skip
    fig.legend(handles=_legend_handles(spec, marked, bool(c_g.any())), loc="outside lower center", ncols=2,
               fontsize=8, frameon=False)  # fmt: skip
    return _save(fig, path)


def _inside(edges: np.ndarray, f: float, log: bool) -> np.ndarray:
    """Points a fraction ``f`` across each cell between consecutive ``edges``."""
    if log:
        le = np.log(edges)
        return np.exp(le[:-1] + f * (le[1:] - le[:-1]))
    return edges[:-1] + f * (edges[1:] - edges[:-1])


def _mark_operating_point(ax: Any, vx: Any, vy: Any, xe: np.ndarray, ye: np.ndarray, xlabels: Any,
                          ylabels: Any, ax_x: Axis, ax_y: Axis) -> bool:  # fmt: skip
    def pos(v: Any, edges: np.ndarray, labels: Any, axis: Axis) -> float | None:
        if labels is not None:
            return float(list(axis.values or ()).index(v)) if v in (axis.values or ()) else None
        if not isinstance(v, int | float) or isinstance(v, bool):
            return None
        return float(v) if edges[0] <= v <= edges[-1] else None

    px, py = pos(vx, xe, xlabels, ax_x), pos(vy, ye, ylabels, ax_y)
    if px is None or py is None:
        return False
    ax.plot(px, py, **_STAR)
    return True


_STAR = {"marker": "*", "ms": 20, "mfc": "none", "mec": "gold", "mew": 2.0, "ls": "none"}


def _legend_handles(spec: SweepSpec, star: bool, crosses: bool) -> list[Any]:
    from matplotlib.lines import Line2D

    handles = []
    if star:
        handles.append(Line2D([], [], **_STAR, label=f"base scenario ({spec.base})"))
    if crosses:
        d = spec.recipe.collision_distance
        limit = "2·l1" if d is None else f"{d:g} m"
        label = f"collision proxy: rear axles closer than {limit} at some instant"
        handles.append(Line2D([], [], ls="none", marker="x", color="black", ms=5, label=label))
    return handles


def _grid_ticks(axis: Any, values: np.ndarray, labels: list[str] | None) -> None:
    """Ticks at the grid values (up to 16 of them), labelled with 3 significant digits."""
    from matplotlib.ticker import NullLocator

    if labels is not None:
        axis.set_ticks(values, labels)
    elif len(values) <= 16:
        v = np.sort(values)
        axis.set_ticks(v, [f"{x:.3g}" for x in v], fontsize=7)
        axis.set_minor_locator(NullLocator())


def _line_figure(spec: SweepSpec, rows: list[dict[str, Any]], j: int, path: Path) -> Path:
    axis = spec.axes[j]
    x, _, labels = _coords(axis)
    frac, tconv, _ = _per_point(spec, rows)
    fin = np.array([np.median([r["final_error_max"] if r["final_error_max"] is not None else np.nan
                               for r in rows[p * spec.repeats : (p + 1) * spec.repeats]])
                    for p in range(spec.num_points)])  # fmt: skip
    order = np.argsort(x) if labels is None else np.arange(len(x))
    fig, (top, bottom) = _new_figure(2, (11.0, 4.5))
    xs = x[order]
    top.plot(xs, tconv[order], "o-", color="C0", label="convergence time")
    bad = frac[order] < 1
    if bad.any():
        ymax = np.nanmax(tconv) if np.isfinite(tconv).any() else spec.recipe.base_table["duration"]
        top.plot(xs[bad], np.full(bad.sum(), ymax), "x", color="C3", ms=9, label="not (all) converged")
    top.set_ylabel("convergence time [s]")
    bottom.semilogy(xs, np.maximum(fin[order], 1e-16), "o-", color="C1", label="final error (max robot)")
    tol = spec.recipe.base_table.get("metrics", {}).get("tol", scn.MetricsConfig.tol)
    bottom.axhline(tol, color="k", ls="--", lw=0.8, label=f"tol = {tol:g} m")
    bottom.set_ylabel("final error [m]")
    op = spec.operating_point()[j]
    for ax in (top, bottom):
        ax.set_xlabel(_label(axis))
        if _log_scale(axis):
            ax.set_xscale("log")
        if labels is not None:
            ax.set_xticks(x, labels)
        elif isinstance(op, int | float) and not isinstance(op, bool) and xs[0] <= op <= xs[-1]:
            ax.axvline(op, color="goldenrod", lw=1.5, label="base scenario")
        ax.legend(fontsize=8)
    fig.suptitle(f"{spec.name} ({spec.backend})")
    return _save(fig, path)


def _scatter_figure(spec: SweepSpec, rows: list[dict[str, Any]], varying: list[int], path: Path) -> Path:
    fig, (ax,) = _new_figure(1, (7.5, 5.5))
    jx = varying[0]
    xs = np.array([float(spec.params(r["index"])[jx]) for r in rows])
    if len(varying) > 1:
        ys = np.array([float(spec.params(r["index"])[varying[1]]) for r in rows])
    else:
        ys = np.array([np.nan if r["final_error_max"] is None else r["final_error_max"] for r in rows])
    conv = np.array([bool(r["converged"]) for r in rows])
    t = np.array([r["convergence_time"] if r["converged"] else np.nan for r in rows], dtype=float)
    if conv.any():
        sc = ax.scatter(xs[conv], ys[conv], c=t[conv], cmap="viridis", s=18)
        fig.colorbar(sc, ax=ax, label="convergence time [s]")
    if (~conv).any():
        ax.scatter(xs[~conv], ys[~conv], marker="x", color="C3", s=22, label="not converged")
    op = spec.operating_point()
    if len(varying) > 1:
        px, py = op[jx], op[varying[1]]
        inside = all(isinstance(v, int | float) and not isinstance(v, bool) for v in (px, py))
        if inside and xs.min() <= px <= xs.max() and ys.min() <= py <= ys.max():
            ax.plot(px, py, **_STAR, label=f"base scenario ({spec.base})")
    if ax.get_legend_handles_labels()[0]:
        ax.legend(fontsize=8)
    ax.set_xlabel(_label(spec.axes[jx]))
    ax.set_ylabel(_label(spec.axes[varying[1]]) if len(varying) > 1 else "final error [m]")
    for j, setter in ((jx, ax.set_xscale), (varying[1] if len(varying) > 1 else None, ax.set_yscale)):
        if j is not None and _log_scale(spec.axes[j]):
            setter("log")
    fig.suptitle(f"{spec.name} ({spec.backend}, {spec.mode}, {len(rows)} rollouts)")
    return _save(fig, path)


# --------------------------------------------------------------------------- command line


def _nonnegative_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
    if value < 0:
        raise argparse.ArgumentTypeError(f"must be >= 0, got {value}")
    return value


def _positive_int(text: str) -> int:
    value = _nonnegative_int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1, got {value}")
    return value


def add_parser(subparsers: Any) -> argparse.ArgumentParser:
    """Add ``carform sweep SPEC [--workers N] [--scheduler tcp://HOST:PORT] [--out DIR] [--quiet]``."""
    p = subparsers.add_parser("sweep", help="run a parameter sweep from a sweep spec (docs/sweeps.md)")
    p.add_argument("spec", help="sweep spec TOML, or the name of one in scenarios/sweeps/")
    p.add_argument("--workers", type=_nonnegative_int, help="local worker processes (default: all cores; "
                   "0: in this process)")  # fmt: skip
    p.add_argument("--scheduler", metavar="tcp://HOST:PORT", help="run on this Dask scheduler instead")
    p.add_argument("--out", type=Path, help="output folder (default renders/sweeps/NAME/); rerun to resume")
    p.add_argument("--chunk-size", type=_positive_int, help="rollouts per task (default: automatic)")
    p.add_argument("--no-plots", action="store_true", help="skip the PNG figures")
    p.add_argument("--quiet", action="store_true", help="no progress bar or summary")
    return p


def main(args: argparse.Namespace) -> int:
    """``carform sweep``: run or resume the sweep; ValueError (bad spec/out dir) propagates to the CLI."""
    spec = load_spec(args.spec)
    out_dir = args.out if args.out is not None else default_out_dir(spec)
    bar = None
    if not args.quiet:
        from tqdm import tqdm

        bar = tqdm(desc=f"{spec.name} ({spec.backend})", unit="rollout", leave=False)

    def progress(done: int, total: int) -> None:
        if bar is not None:
            bar.total = total
            bar.update(done - bar.n)

    try:
        result = run(spec, out_dir=out_dir, workers=args.workers, scheduler=args.scheduler,
                     chunk_size=getattr(args, "chunk_size", None), plots=not getattr(args, "no_plots", False),
                     progress=progress)  # fmt: skip
    finally:
        if bar is not None:
            bar.close()
    if not args.quiet:
        s = summarize(result.rows)
        print(f"{spec.name}: {s['rollouts']} rollouts ({result.computed} computed, {result.skipped} already "
              f"done) in {result.wall_time:.1f} s; {s['converged']} converged, {s['collisions']} with the "
              f"collision proxy, {s['stopped_early']} stopped early")  # fmt: skip
        print(f"wrote {result.out_dir / 'results.csv'} and {len(result.files) - 1} other files")
    return 0


def _standalone(argv: Sequence[str] | None = None) -> int:
    """``python -m carform_mj.sweep SPEC ...`` until the ``carform sweep`` subcommand is wired."""
    parser = argparse.ArgumentParser(prog="python -m carform_mj.sweep")
    add_parser(parser.add_subparsers(dest="command", required=True))
    args = parser.parse_args(["sweep", *(sys.argv[1:] if argv is None else argv)])
    try:
        return main(args)
    except ValueError as err:
        print(f"carform: error: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(
            "carform: interrupted; finished chunks are kept in OUT/parts/; rerun to resume", file=sys.stderr
        )
        return 130


if __name__ == "__main__":
    sys.exit(_standalone())
