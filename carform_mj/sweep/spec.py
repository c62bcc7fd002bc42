"""Sweep specs: the validated spec and its loading, the derived keys and ``--set``.

A :class:`~carform_mj.sweep.keys.KeyPath` (:mod:`carform_mj.sweep.keys`) addresses values of a
scenario table (``robots[2].pose[3]``); an :class:`~carform_mj.sweep.design.Axis`
(:mod:`carform_mj.sweep.design`) is one ``[[axes]]`` entry; here, a :class:`Recipe` is what a
worker needs to build any rollout's scenario table from the resolved base, and a
:class:`SweepSpec` the whole validated spec (:func:`load_spec`). :func:`apply_settings` sets
key-path values on a scenario table outside a sweep, with the same checks and messages
(``carform run --set KEY=VALUE``).
"""

from __future__ import annotations

import copy
import functools
import hashlib
import json
import math
import os
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from carform_mj import carmodel, force_switch, rollout, scenario_files
from carform_mj import scenario as scn
from carform_mj import validation as cfg
from carform_mj.backends import BACKENDS
from carform_mj.control import sat
from carform_mj.resources import SWEEPS_DIR
from carform_mj.sweep.design import Axis, grid_params, rollout_seed, sample_design
from carform_mj.sweep.keys import KeyPath, kind_of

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
MAX_ROLLOUTS = 10_000_000
"""Rollouts one sweep takes at most, even with ``--force``."""
MAX_UNFORCED_ROLLOUTS = 100_000
"""Rollouts one sweep run takes without ``--force``: each is validated before any work starts
(about :data:`carform_mj.sweep.execute.VALIDATE_SECONDS`), so a typo in a count should not mean
hours of silent validation; :func:`load_spec` refuses a grid range beyond it, and
:func:`carform_mj.sweep.execute.run` the rollouts left to run."""


# --------------------------------------------------------------------------- the spec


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
        apply_derived(table, derived)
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
    alpha = carmodel.alpha(pose[None], sc.vehicle_array("l3"), sc.vehicle_array("e"))
    _, ref = rollout.reference(sc, np.zeros(1), alpha)
    shift = (s - 1.0) * (alpha[0] - ref[0])
    for robot, d in zip(table["robots"], shift, strict=True):
        p = [float(x) for x in robot["pose"]]
        robot["pose"] = [p[0] + float(d[0]), p[1] + float(d[1]), p[2], p[3]]


def apply_derived(table: dict[str, Any], values: Mapping[str, Any]) -> None:
    """Apply the derived keys in ``values`` (a subset of :data:`DERIVED_KEYS`) to ``table`` in place.

    In their documented order, after every key path: ``initial.heading_offset`` [rad] is added to
    every robot's θ, ``initial.distance_scale`` then scales every robot's initial α error,
    ``network.loop_delay`` [s] sets ``network.delay`` and ``network.own_delay``.
    """
    if "initial.heading_offset" in values:
        for robot in table["robots"]:
            robot["pose"] = [float(x) for x in robot["pose"]]
            robot["pose"][2] += float(values["initial.heading_offset"])
    if "initial.distance_scale" in values:
        _scale_initial_error(table, float(values["initial.distance_scale"]))
    if "network.loop_delay" in values:  # the whole loop delayed: delayed consensus ẋ = −kL x(t−τ)
        value = float(values["network.loop_delay"])
        table["network"] = {**table.get("network", {}), "delay": value, "own_delay": value}


def check_key(key: str, where: str, table: dict[str, Any]) -> KeyPath | None:
    """Check that a sweep key addresses ``table``: its :class:`KeyPath`, or ``None`` for a derived key.

    Args:
        key: a dotted key path (``control.k``, ``robots[2].pose[3]``) or one of :data:`DERIVED_KEYS`.
        where: what the key is, the start of every message (``axes[1].key``, ``--set``).
        table: the scenario table the key will be applied to (not changed).

    Raises:
        ValueError: ``WHERE: ...`` saying which part of the key does not exist, and what does.
    """
    if key.startswith("initial.") or key in DERIVED_KEYS:
        if key not in DERIVED_KEYS:
            raise ValueError(
                f"{where}: {key!r} is not known; the initial.* keys are {', '.join(DERIVED_KEYS)}"
            )
        return None
    path = KeyPath.parse(key, where)
    try:
        path.targets(copy.deepcopy(table), create=True)
    except ValueError as err:
        raise ValueError(f"{where}: {err}") from None
    return path


def apply_settings(
    table: Mapping[str, Any], settings: Iterable[tuple[str, Any]], where: str = "--set"
) -> dict[str, Any]:
    """A copy of a scenario table with values set at sweep keys (``carform run --set KEY=VALUE``).

    Every key is one a sweep axis takes, checked by :func:`check_key` against the table as the
    settings before it left it (so ``trajectory = {...}`` may precede ``trajectory.radius``). Key
    paths are set in the order given, then the derived keys are applied as in a sweep rollout
    (:func:`apply_derived`). The result is not validated: pass it to
    :func:`carform_mj.scenario.from_table`, which checks the scenario as a whole.

    Args:
        table: a scenario table (not changed).
        settings: ``(key, value)`` pairs; a derived key takes a number.
        where: the start of every message (the option that gave the settings).

    Raises:
        ValueError: ``WHERE: ...`` naming a key that does not exist (and what does), a key given
            twice, or a derived key's value that is not a number.
    """
    out = copy.deepcopy(dict(table))
    derived: dict[str, float] = {}
    seen: set[str] = set()
    for key, value in settings:
        if key in seen:
            raise ValueError(f"{where}: {key!r} is given twice; keep one")
        seen.add(key)
        try:
            cfg.check_nesting(value, key)  # before the value is copied into the table
        except ValueError as err:
            raise ValueError(f"{where}: {err}") from None
        path = check_key(key, where, out)
        if path is None:
            if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
                raise ValueError(f"{where}: {key} takes a number, got {value!r}")
            derived[key] = float(value)
        else:
            path.set(out, value)
    apply_derived(out, derived)
    return out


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
        """Per-point axis values of a random/lhs sweep (:func:`~carform_mj.sweep.design.sample_design`)."""
        if self.mode == "grid":
            return None
        return sample_design(self.axes, self.mode, self.num_points, self.seed)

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
        return grid_params(self.axes, point)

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


def load_spec(spec: str | os.PathLike[str] | Mapping[str, Any]) -> SweepSpec:
    """Read and validate a sweep spec: a TOML path, a name in ``scenarios/sweeps/``, or a parsed table.

    Raises:
        ValueError: naming the spec key (``axes[2].range``, ``base_overrides.vehicle.l3``, ...).
    """
    if isinstance(spec, Mapping):
        return from_table(spec)
    shipped = ", ".join(sorted(p.stem for p in SWEEPS_DIR.glob("*.toml")))
    if scenario_files.is_path(spec):  # as for scenarios: a separator or a suffix makes a path, else a name
        path = Path(spec)
        if not path.is_file():
            raise ValueError(f"spec: {str(spec)!r} is not a sweep spec file (shipped sweeps: {shipped})")
    else:
        path = SWEEPS_DIR / f"{spec}.toml"
        if cfg.name_problem(str(spec)) is not None or not path.is_file():
            here = Path(f"{spec}.toml")
            hint = (
                f"; {here} in the current folder runs only when given as a path: .{os.sep}{here}"
                if here.is_file()
                else ""
            )
            raise ValueError(f"spec: {str(spec)!r} is not a shipped sweep nor a .toml path (shipped sweeps: "
                             f"{shipped}){hint}")  # fmt: skip
    return from_table(
        cfg.toml_text(cfg.read_text(path, "sweep spec", f"{path.name}: not valid TOML"), path.name),
        source=path,
    )


def from_table(table: Mapping[str, Any], *, source: Path | None = None) -> SweepSpec:
    """Validate a parsed sweep spec table (see :func:`load_spec`)."""
    cfg.check_nesting(table, "")  # before anything walks the table: no RecursionError
    cfg.check_keys(table, SPEC_KEYS, "")
    name = cfg.get_str(table, "name", "", source.stem if source is not None else None)
    if name is None:
        raise ValueError("name: missing; give the sweep a name (it names the output folder)")
    cfg.check_name(name, "", "output folder renders/sweeps/NAME/ and its figures")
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
    backend = cfg.get_str(table, "backend", "", "kinematic", choices=BACKENDS)
    seed = cfg.get_int(table, "seed", "", 0, minimum=0, maximum=2**63 - 1)
    repeats = cfg.get_int(table, "repeats", "", 1, minimum=1, maximum=MAX_ROLLOUTS)
    if mode == "grid":
        if "count" in table:
            raise ValueError("count: only used in mode = 'random' or 'lhs'; a grid has one rollout per point")
        count = None
    else:
        count = cfg.get_int(table, "count", "", required=True, minimum=1, maximum=MAX_ROLLOUTS)
    if mode == "grid":
        _grid_size(table.get("axes"), repeats)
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
    total = spec.num_points * spec.repeats  # not len(): beyond sys.maxsize it raises OverflowError
    if total > MAX_ROLLOUTS:
        key = "repeats" if spec.repeats > spec.num_points else "axes"
        raise ValueError(
            f"{key}: the sweep has {total:.3g} rollouts ({spec.num_points:,} points x {spec.repeats:,} "
            f"repeats; limit {MAX_ROLLOUTS:.0e}); use fewer samples or repeats"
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
        raise cfg.key_error(where, key, f"expected a list, got {kind_of(value)}")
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
        path = check_key(key, f"{where}.key", base_table)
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
        samples = _samples(entry, where)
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


def _samples(entry: Mapping[str, Any], where: str) -> int:
    """A grid range's ``samples``, refused before its values are made where they are more rollouts
    than a sweep takes (:data:`MAX_ROLLOUTS`; :data:`MAX_UNFORCED_ROLLOUTS` without ``--force``)."""
    samples = cfg.get_int(entry, "samples", where, required=True, minimum=1)
    limit = MAX_ROLLOUTS if force_switch.forced() else min(MAX_ROLLOUTS, MAX_UNFORCED_ROLLOUTS)
    if samples > limit:
        raise cfg.key_error(
            where, "samples", f"{samples:,} samples make more rollouts than a sweep takes ({limit:,}"
            f"{'' if limit == MAX_ROLLOUTS else f'; up to {MAX_ROLLOUTS:,} with --force'}); use fewer samples"
        )  # fmt: skip
    return samples


def _grid_size(entries: Any, repeats: int) -> None:
    """Refuse a grid of more than :data:`MAX_ROLLOUTS` rollouts before any axis makes its values."""
    if not isinstance(entries, list):
        return
    size, largest = repeats, (repeats, "", "repeats")
    for k, entry in enumerate(entries):
        if not isinstance(entry, Mapping):
            return
        values, samples = entry.get("values"), entry.get("samples")
        if isinstance(values, list):
            count, key = max(1, len(values)), "values"
        elif isinstance(samples, int) and not isinstance(samples, bool) and samples > 0:
            count, key = samples, "samples"
        else:
            continue
        size *= count
        largest = max(largest, (count, f"axes[{k + 1}]", key))
    if size > MAX_ROLLOUTS:
        count, where, key = largest
        raise cfg.key_error(
            where, key, f"{count:,} {key} make the grid {size:.3g} "
            f"rollouts (every combination of the axes' values, times repeats; limit {MAX_ROLLOUTS:,}); use "
            "fewer samples"
        )  # fmt: skip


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
