"""Scenarios: a TOML file (or a Python script returning the same table) describing one experiment.

The schema is documented in ``docs/scenarios.md``. Each concern is a frozen dataclass validated on
load; every error is a ``ValueError`` whose message starts with the offending key
(``"vehicle.l3: must be > 0, got -1.0"``) and says how to fix it. Robots are numbered from 1 in
files (like the paper); the Python API is 0-based.
"""

from __future__ import annotations

import importlib.util
import math
import os
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from carform_mj import config as cfg
from carform_mj import trajectory as traj
from carform_mj.config import is_multiple
from carform_mj.control import FEEDFORWARD, FILTERS, LAWS, MODES, STEER_FEEDBACK, Avoidance, Controller
from carform_mj.graph import FormationGraph
from carform_mj.network import NetworkConfig
from carform_mj.resources import SCENARIOS_DIR
from carform_mj.vehicle import KEYS as VEHICLE_KEYS
from carform_mj.vehicle import Vehicle

SCENARIO_PATH_ENV = "CARFORM_SCENARIO_PATH"
"""Environment variable: more folders to look up scenario names in (``os.pathsep``-separated)."""
MAX_RECORDED = 2e8  # robot-samples in one rollout (~6 GB of float64 state)
MAX_STEPS = 1e10  # integration steps of one rollout
TOP_KEYS = ("name", "description", "duration", "seed", "vehicle", "control", "trajectory", "formation",
            "robots", "sim", "physics", "metrics", "avoidance", "network")  # fmt: skip


@dataclass(frozen=True)
class ControlConfig:
    """``[control]``: which law and its gains (eq. 13/15, 19)."""

    mode: str
    k: float
    ks: float = 8.0
    leader: int = 0  # 0-based
    feedforward: str = "corrected"
    steer_feedback: str = "physical"
    law: str = "paper"
    stall_speed: float = 0.2

    KEYS = ("mode", "k", "ks", "leader", "feedforward", "steer_feedback", "law", "stall_speed")

    @classmethod
    def from_config(cls, table: Mapping[str, Any], n: int, where: str = "control") -> ControlConfig:
        cfg.check_keys(table, cls.KEYS, where)
        mode = cfg.get_str(table, "mode", where, required=True, choices=MODES)
        leader = cfg.get_int(table, "leader", where, n, minimum=1, maximum=n)
        if mode == "formation" and "leader" in table:
            raise cfg.key_error(where, "leader", "only used in marching mode; remove it")
        law = cfg.get_str(table, "law", where, "paper", choices=LAWS)
        if "stall_speed" in table and law != "saturation_aware":
            raise cfg.key_error(where, "stall_speed", 'only used by law = "saturation_aware"; remove it')
        return cls(
            mode=mode,
            k=cfg.get_float(table, "k", where, required=True, positive=True, unit="1/s"),
            ks=cfg.get_float(table, "ks", where, 8.0, nonnegative=True),
            leader=leader - 1,
            feedforward=cfg.get_str(table, "feedforward", where, "corrected", choices=FEEDFORWARD),
            steer_feedback=cfg.get_str(table, "steer_feedback", where, "physical", choices=STEER_FEEDBACK),
            law=law,
            stall_speed=cfg.get_float(table, "stall_speed", where, 0.2, nonnegative=True, maximum=1.0),
        )


@dataclass(frozen=True)
class SimConfig:
    """``[sim]``: integration step and recording interval of the kinematic backend [s]."""

    dt: float = 1e-3
    record_dt: float = 1e-2

    KEYS = ("dt", "record_dt")

    @classmethod
    def from_config(cls, table: Mapping[str, Any], where: str = "sim") -> SimConfig:
        cfg.check_keys(table, cls.KEYS, where)
        dt = cfg.get_float(table, "dt", where, cls.dt, positive=True, maximum=1.0)
        record_dt = cfg.get_float(table, "record_dt", where, cls.record_dt, positive=True)
        if not is_multiple(record_dt, dt):
            raise cfg.key_error(
                where, "record_dt", f"must be a whole multiple of sim.dt = {dt}, got {record_dt}"
            )
        return cls(dt=dt, record_dt=record_dt)


@dataclass(frozen=True)
class PhysicsConfig:
    """``[physics]``: the MuJoCo backend's timestep, control period and tyre friction.

    Attributes:
        timestep: MuJoCo step [s] (2 ms: models/README.md says why it is stable).
        control_dt: period of the controller [s], a multiple of ``timestep``; the law runs on the
            measured state and its command is held until the next period (docs/physics.md).
        friction: tyre–floor sliding friction coefficient.
    """

    timestep: float = 0.002
    control_dt: float = 0.02
    friction: float = 1.0

    KEYS = ("timestep", "control_dt", "friction")

    @classmethod
    def from_config(cls, table: Mapping[str, Any], where: str = "physics") -> PhysicsConfig:
        cfg.check_keys(table, cls.KEYS, where)
        timestep = cfg.get_float(table, "timestep", where, cls.timestep, positive=True, maximum=0.01)
        control_dt = cfg.get_float(table, "control_dt", where, cls.control_dt, positive=True, maximum=1.0)
        if not is_multiple(control_dt, timestep):
            raise cfg.key_error(
                where, "control_dt", f"{control_dt} must be a whole multiple of physics.timestep = {timestep}"
            )
        return cls(
            timestep=timestep,
            control_dt=control_dt,
            friction=cfg.get_float(table, "friction", where, cls.friction, positive=True),
        )


@dataclass(frozen=True)
class MetricsConfig:
    """``[metrics]``: ``tol`` [m] is the α error below which a robot counts as converged."""

    tol: float = 0.1

    KEYS = ("tol",)

    @classmethod
    def from_config(cls, table: Mapping[str, Any], where: str = "metrics") -> MetricsConfig:
        cfg.check_keys(table, cls.KEYS, where)
        return cls(tol=cfg.get_float(table, "tol", where, cls.tol, positive=True))


AVOIDANCE_KEYS = ("radius", "safety", "gain", "sensing_radius", "swirl", "max_rate", "filter", "cbf_rate")


def avoidance_from_config(table: Mapping[str, Any], where: str = "avoidance") -> Avoidance:
    """``[avoidance]``: the repulsive field and the CBF filter of :class:`carform_mj.control.Avoidance`."""
    cfg.check_keys(table, AVOIDANCE_KEYS, where)
    radius = cfg.get_float(table, "radius", where, required=True, positive=True, unit="m")
    safety = cfg.get_float(table, "safety", where, required=True, positive=True, unit="m")
    if safety >= radius:
        raise cfg.key_error(where, "safety", f"must be below radius = {radius}, got {safety}")
    method = cfg.get_str(table, "filter", where, "none", choices=FILTERS)
    if method == "cbf":  # the filter alone, or the field and the filter
        gain = cfg.get_float(table, "gain", where, 0.0, nonnegative=True, unit="m²/s")
    else:
        gain = cfg.get_float(table, "gain", where, required=True, positive=True, unit="m²/s")
    swirl = cfg.get_float(table, "swirl", where, 0.0, unit="rad")
    if abs(swirl) > math.pi / 2:
        raise cfg.key_error(where, "swirl", f"must be within ±π/2 (a turn of the repulsion), got {swirl}")
    return Avoidance(
        radius=radius,
        safety=safety,
        gain=gain,
        filter=method,
        cbf_rate=cfg.get_float(table, "cbf_rate", where, 1.0, positive=True, unit="1/s"),
        sensing_radius=cfg.get_float(table, "sensing_radius", where, math.inf, positive=True),
        swirl=swirl,
        max_rate=cfg.get_float(table, "max_rate", where, 20.0, positive=True),
    )


@dataclass(frozen=True, eq=False)
class Scenario:
    """A validated scenario. ``poses`` is ``(N, 4)`` initial (x, y, θ, β) [m, m, rad, rad]."""

    name: str
    description: str
    duration: float
    seed: int
    vehicles: tuple[Vehicle, ...]
    poses: np.ndarray
    control: ControlConfig
    trajectory: traj.Trajectory | None
    graph: FormationGraph
    sim: SimConfig
    physics: PhysicsConfig
    metrics: MetricsConfig
    table: Mapping[str, Any]
    source: Path | None = None
    avoidance: Avoidance | None = None
    network: NetworkConfig = field(default_factory=NetworkConfig)

    @property
    def num_robots(self) -> int:
        return len(self.vehicles)

    def vehicle_array(self, key: str, none: float = np.inf) -> np.ndarray:
        """``(N,)`` float array of a vehicle key across robots, ``none`` where it is unset."""
        vals = [getattr(v, key) for v in self.vehicles]
        return np.array([none if x is None else x for x in vals], dtype=np.float64)

    def controller(self) -> Controller:
        """The decentralized law of this scenario (limits included)."""
        l3 = self.vehicle_array("l3")
        return Controller(
            graph=self.graph,
            mode=self.control.mode,
            k=self.control.k,
            ks=self.control.ks,
            leader=self.control.leader,
            l3=l3,
            e=self.vehicle_array("e"),
            steer_limit=self.vehicle_array("steer_limit"),
            v_max=self.vehicle_array("max_speed") / l3,
            u_max=self.vehicle_array("max_steer_rate"),
            feedforward=self.control.feedforward,
            steer_feedback=self.control.steer_feedback,
            avoidance=self.avoidance,
            law=self.control.law,
            lateral_accel=self.vehicle_array("max_lateral_accel"),
            stall_speed=self.control.stall_speed,
        )

    def without_avoidance(self, suffix: str = "_plain") -> Scenario:
        """The same scenario without its ``[avoidance]`` table (the paper's law), named
        ``NAME + suffix`` so that its outputs land beside the avoiding run's."""
        table = {k: v for k, v in self.table.items() if k != "avoidance"}
        return from_table({**table, "name": f"{self.name}{suffix}"}, source=self.source)

    def replace(self, **changes: Any) -> Scenario:
        """A copy with some fields changed (e.g. ``duration``), re-validated."""
        table = dict(self.table)
        table.update(changes)
        return from_table(table, source=self.source)


def from_table(table: Mapping[str, Any], *, source: Path | None = None) -> Scenario:
    """Validate a parsed scenario table (TOML or Python) into a :class:`Scenario`.

    Raises:
        ValueError: naming the first offending key and how to fix it.
    """
    cfg.check_keys(table, TOP_KEYS, "")
    name = cfg.get_str(table, "name", "", required=True)
    if not name or any(c in name for c in '/\\:*?"<>|\0') or name.startswith("."):
        raise cfg.key_error("", "name", f"{name!r} must be a plain file name (it names the output folder)")
    description = cfg.get_str(table, "description", "", "")
    duration = cfg.get_float(table, "duration", "", required=True, positive=True, unit="s")
    seed = cfg.get_int(table, "seed", "", 0, minimum=0)
    base = Vehicle.from_config(table.get("vehicle", {}), "vehicle")

    robots = table.get("robots")
    if not isinstance(robots, list) or not robots:
        raise ValueError("robots: missing; add one [[robots]] table per robot with pose = [x, y, θ, β]")
    vehicles, poses = [], []
    for idx, entry in enumerate(robots):
        where = f"robots[{idx + 1}]"
        if not isinstance(entry, Mapping):
            raise ValueError(f"{where}: expected a table with pose = [x, y, θ, β]")
        cfg.check_keys(entry, ("pose", *VEHICLE_KEYS), where)
        pose = cfg.get_array(entry, "pose", where, (4,), required=True, what="[x, y, θ, β]")
        overrides = {k: v for k, v in entry.items() if k != "pose"}
        vehicle = Vehicle.from_config(overrides, where, base)
        if vehicle.steer_limit is not None and abs(pose[3]) > vehicle.steer_limit:
            raise cfg.key_error(
                where, "pose", f"initial β = {pose[3]} exceeds steer_limit = {vehicle.steer_limit}; reduce it"
            )
        vehicles.append(vehicle)
        poses.append(pose)
    n = len(vehicles)

    if "control" not in table:
        raise ValueError("control: missing; add a [control] table with mode and k")
    control = ControlConfig.from_config(table["control"], n)
    if "formation" not in table:
        raise ValueError("formation: missing; add a [formation] table with graph and offsets (or shape)")
    graph = FormationGraph.from_config(table["formation"], n)

    trajectory = None
    if control.mode == "marching":
        if "trajectory" not in table:
            raise ValueError("trajectory: missing; marching mode needs a [trajectory] table with m(t)")
        trajectory = traj.from_config(table["trajectory"])
        try:
            graph.check_marching(control.leader)
        except ValueError as err:
            raise ValueError(f"formation: {err} (control.leader)") from None
    else:
        if "trajectory" in table:
            raise ValueError(
                "trajectory: only used in marching mode; remove it or set control.mode = 'marching'"
            )
        try:
            graph.check_formation()
        except ValueError as err:
            raise ValueError(f"formation: {err}") from None

    sim = SimConfig.from_config(table.get("sim", {}))
    samples = round(duration / sim.record_dt)
    if not math.isclose(samples * sim.record_dt, duration, rel_tol=1e-9):
        raise cfg.key_error("", "duration", f"must be a whole multiple of sim.record_dt = {sim.record_dt}")
    # Bounds that keep a typo from asking for terabytes or centuries: recorded arrays hold
    # samples x robots x 4 floats, and the step count sets the run time.
    if samples * n > MAX_RECORDED:
        size = f"records {samples * n:.3g} robot-samples (limit {MAX_RECORDED:.0e})"
        raise cfg.key_error("", "duration", f"{size}; shorten it or raise sim.record_dt")
    if duration / sim.dt > MAX_STEPS:
        raise cfg.key_error(
            "sim", "dt", f"{duration / sim.dt:.3g} steps for {duration} s (limit {MAX_STEPS:.0e}); raise it"
        )
    physics = PhysicsConfig.from_config(table.get("physics", {}))
    metrics = MetricsConfig.from_config(table.get("metrics", {}))
    avoidance = None if "avoidance" not in table else avoidance_from_config(table["avoidance"])
    network = NetworkConfig.from_config(table.get("network", {}), graph)
    if not network.ideal:
        for key, step in (("sim.dt", sim.dt), ("physics.control_dt", physics.control_dt)):
            if not is_multiple(network.period, step):
                raise cfg.key_error("network", "period", f"{network.period} s must be a whole multiple of "
                                    f"{key} = {step}")  # fmt: skip
    return Scenario(
        name=name,
        description=description,
        duration=duration,
        seed=seed,
        vehicles=tuple(vehicles),
        poses=np.array(poses),
        control=control,
        trajectory=trajectory,
        graph=graph,
        sim=sim,
        physics=physics,
        metrics=metrics,
        table=dict(table),
        source=source,
        avoidance=avoidance,
        network=network,
    )


def available() -> list[str]:
    """Names of the scenarios shipped with the package (TOML files and scenario scripts)."""
    return sorted(_names_in(SCENARIOS_DIR))


def _names_in(folder: Path) -> set[str]:
    names = {p.stem for p in folder.glob("*.toml")}
    return names | {p.stem for p in folder.glob("*.py") if _defines_scenario(p)}


def _defines_scenario(path: Path) -> bool:
    return "def scenario(" in path.read_text(encoding="utf-8")


def search_path() -> list[Path]:
    """Where a scenario *name* is looked up, in order: the current folder, the folders of
    ``$CARFORM_SCENARIO_PATH`` (``os.pathsep``-separated), then the shipped scenarios."""
    extra = [Path(p) for p in os.environ.get(SCENARIO_PATH_ENV, "").split(os.pathsep) if p]
    return [Path.cwd(), *extra, SCENARIOS_DIR]


def resolve(ref: str | Path) -> Path:
    """Find a scenario by path, or by name along :func:`search_path` (TOML before a script).

    A reference ending in ``.toml`` or ``.py`` is a path. A name ``NAME`` is ``NAME.toml``, or a
    ``NAME.py`` that defines ``scenario()``, in the first folder of :func:`search_path` that has one.

    Raises:
        ValueError: naming the file that is missing, or every folder searched for a name.
    """
    path = Path(ref)
    if path.suffix in (".toml", ".py"):
        if path.is_file():
            return path
        raise ValueError(f"scenario: file {str(path)!r} not found")
    if path.name != str(ref) or not str(ref):
        raise ValueError(f"scenario: {str(ref)!r} is not a scenario name; give a name or a .toml/.py path")
    folders = search_path()
    for folder in folders:
        for candidate in (folder / f"{ref}.toml", folder / f"{ref}.py"):
            if candidate.is_file() and (candidate.suffix == ".toml" or _defines_scenario(candidate)):
                return candidate
    searched = ", ".join(str(f) for f in folders)
    raise ValueError(
        f"scenario: {str(ref)!r} is neither a .toml/.py file nor a scenario in {searched} "
        f"(${SCENARIO_PATH_ENV} adds folders); shipped: {', '.join(available())}"
    )


def load(ref: str | Path) -> Scenario:
    """Load and validate a scenario by name (``paper_marching``) or by path (TOML or ``.py``).

    A ``.py`` scenario defines ``scenario() -> dict`` returning the same table a TOML file holds.
    """
    path = resolve(ref)
    if path.suffix == ".toml":
        try:
            table = tomllib.loads(path.read_text(encoding="utf-8"))
        except (tomllib.TOMLDecodeError, UnicodeDecodeError) as err:
            raise ValueError(f"{path.name}: not valid TOML: {err}") from None
    else:
        table = _table_from_script(path)
    return from_table(table, source=path)


def _table_from_script(path: Path) -> dict[str, Any]:
    spec = importlib.util.spec_from_file_location(f"carform_scenario_{path.stem}", path)
    if spec is None or spec.loader is None:
        raise ValueError(f"{path.name}: cannot import")
    module = importlib.util.module_from_spec(spec)
    try:
        spec.loader.exec_module(module)
    except Exception as err:  # the user's script is input: report it in one line, keep the chain
        raise ValueError(f"{path.name}: importing the script failed: {type(err).__name__}: {err}") from err
    if not callable(getattr(module, "scenario", None)):
        raise ValueError(
            f"{path.name}: a scenario script must define scenario() returning the scenario table"
        )
    try:
        table = module.scenario()
    except Exception as err:
        raise ValueError(f"{path.name}: scenario() failed: {type(err).__name__}: {err}") from err
    if not isinstance(table, Mapping):
        raise ValueError(f"{path.name}: scenario() must return a dict, got {type(table).__name__}")
    return dict(table)
