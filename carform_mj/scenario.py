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
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from carform_mj import config as cfg
from carform_mj import openloop
from carform_mj import trajectory as traj
from carform_mj.config import is_multiple
from carform_mj.control import FEEDFORWARD, FILTERS, LAWS, MODES, STEER_FEEDBACK, Avoidance, Controller
from carform_mj.graph import FormationGraph
from carform_mj.network import NetworkConfig
from carform_mj.openloop import LAW_KEYS, OPEN_LOOP, InputRow
from carform_mj.resources import SCENARIOS_DIR
from carform_mj.vehicle import KEYS as VEHICLE_KEYS
from carform_mj.vehicle import Vehicle

SCENARIO_PATH_ENV = "CARFORM_SCENARIO_PATH"
"""Environment variable: more folders to look up scenario names in (``os.pathsep``-separated)."""
MAX_RECORDED = 2e8  # robot-samples in one rollout (~6 GB of float64 state)
MAX_STEPS = 1e10  # integration steps of one rollout
MAX_EDGES = 1_000_000
"""Sensing edges of a formation graph above which validation is refused unless forced (``--force``):
checking Definition 1 costs about :data:`EDGE_SECONDS` and :data:`EDGE_BYTES` per edge, and every
control step of every robot sums over its edges (a complete graph of 1000 robots has 999,000)."""
EDGE_SECONDS = 5e-6  # [s] validation time per sensing edge (measured 1.8-5.6 µs)
EDGE_BYTES = 400  # [B] peak memory per sensing edge while validating (measured ~370 B)
MAX_RUN_SECONDS = 3600.0
"""[s] estimated simulation and metrics time of one run above which it is refused unless forced."""
MAX_RUN_MEMORY_FRACTION = 0.5
"""Estimated peak memory of one run, as a fraction of the machine's RAM (8 GB where unknown), above
which it is refused unless forced."""
# Cost model of :func:`estimate` (measured on one core, docs/outputs.md): the kinematic RK4 per
# step and robot-or-edge, a MuJoCo step per robot, metrics per robot pair and sample, and the
# float64 values held per robot and recorded sample (state, inputs, rollout arrays, metrics).
_KINEMATIC_SECONDS = 1.5e-7
_PHYSICS_SECONDS = 2.5e-5
_PAIR_SECONDS = 4e-9
_SAMPLE_BYTES = {"kinematic": 256, "physics": 640}
TOP_KEYS = ("name", "description", "duration", "seed", "vehicle", "control", "trajectory", "formation",
            "robots", "sim", "physics", "metrics", "avoidance", "network")  # fmt: skip


CONTROL_MODES = (*MODES, OPEN_LOOP)
"""The accepted ``[control] mode`` values: the laws' modes and ``"open_loop"``
(:mod:`carform_mj.openloop`)."""


@dataclass(frozen=True)
class ControlConfig:
    """``[control]``: which law and its gains (eq. 13/15, 19), or the open-loop input table.

    With ``mode = "open_loop"`` no law runs: ``inputs`` holds the rows of the table
    (:meth:`schedule` resolves them per robot) and the law's fields keep their defaults, unused
    (``k`` is 0).
    """

    mode: str
    k: float
    ks: float = 8.0
    leader: int = 0  # 0-based
    feedforward: str = "corrected"
    steer_feedback: str = "physical"
    law: str = "paper"
    stall_speed: float = 0.2
    inputs: tuple[InputRow, ...] = ()

    KEYS = ("mode", "k", "ks", "leader", "feedforward", "steer_feedback", "law", "stall_speed")
    """The keys of the laws' modes; ``"open_loop"`` takes ``mode`` and ``inputs`` (the unknown-key
    message lists the keys of the table's mode)."""

    @property
    def open_loop(self) -> bool:
        """Whether the robots follow :attr:`inputs` instead of a law."""
        return self.mode == OPEN_LOOP

    def schedule(self, n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The open-loop inputs of ``n`` robots: :func:`carform_mj.openloop.schedule` of :attr:`inputs`."""
        return openloop.schedule(self.inputs, n)

    @classmethod
    def from_config(
        cls,
        table: Mapping[str, Any],
        n: int,
        where: str = "control",
        *,
        vehicles: Sequence[Vehicle] | None = None,
    ) -> ControlConfig:
        """Parse ``[control]`` for ``n`` robots; ``vehicles`` (one per robot) bound the open-loop
        steering targets by their ``steer_limit`` (:func:`carform_mj.openloop.input_rows`)."""
        open_loop = isinstance(table, Mapping) and table.get("mode") == OPEN_LOOP
        if isinstance(table, Mapping) and "inputs" in table and not open_loop:
            raise cfg.key_error(
                where, "inputs", 'only used in open_loop mode; remove it or set mode = "open_loop"'
            )
        cfg.check_keys(table, (*cls.KEYS, "inputs") if open_loop else cls.KEYS, where)
        mode = cfg.get_str(table, "mode", where, required=True, choices=CONTROL_MODES)
        if mode == OPEN_LOOP:
            for key in LAW_KEYS:
                if key in table:
                    raise cfg.key_error(where, key, "not used in open_loop mode (no law runs: the robots "
                                        "follow control.inputs); remove it")  # fmt: skip
            return cls(mode=mode, k=0.0, inputs=openloop.input_rows(table, n, where, vehicles))
        leader = cfg.get_int(table, "leader", where, n, minimum=1, maximum=n)
        if mode == "formation" and "leader" in table:
            raise cfg.key_error(where, "leader", "only used in marching mode; remove it")
        law = cfg.get_str(table, "law", where, "paper", choices=LAWS)
        # The saturation-aware law evaluates A and α at the steering angle it commands (the servo's
        # target): a steering servo lags its target, and with the measured angle the α loop closes
        # through that lag (docs/laws.md). The paper's law keeps the measured angle.
        feedback = "commanded" if law == "saturation_aware" else "physical"
        if "stall_speed" in table and law != "saturation_aware":
            raise cfg.key_error(where, "stall_speed", 'only used by law = "saturation_aware"; remove it')
        return cls(
            mode=mode,
            k=cfg.get_float(table, "k", where, required=True, positive=True, unit="1/s"),
            ks=cfg.get_float(table, "ks", where, 8.0, nonnegative=True),
            leader=leader - 1,
            feedforward=cfg.get_str(table, "feedforward", where, "corrected", choices=FEEDFORWARD),
            steer_feedback=cfg.get_str(table, "steer_feedback", where, feedback, choices=STEER_FEEDBACK),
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


TYRES = ("contact", "slip")
"""``[physics] tyre``: MuJoCo's friction contact, or the slip tyre of :mod:`carform_mj.tyres` (the default)."""
DEFAULT_TYRE_STIFFNESS = 20.89
"""[1/rad] ``[physics] tyre_stiffness``, C_S: commonroad-vehicle-models' vehicle1 tyre (Ford Escort),
C_S = −p_ky1/p_dy1 = 21.92/1.0489 (its parameters_tire.yaml); models/README.md."""


@dataclass(frozen=True)
class PhysicsConfig:
    """``[physics]``: the MuJoCo backend's timestep, control period and tyre friction.

    Attributes:
        timestep: MuJoCo step [s] (2 ms: models/README.md says why it is stable).
        control_dt: period of the controller [s], a multiple of ``timestep``; the law runs on the
            measured state and its command is held until the next period (docs/physics.md).
        friction: tyre–floor sliding friction coefficient (the slip tyre's μ).
        tyre: ``"slip"`` (:mod:`carform_mj.tyres`; the default: its wheels stay on the ground while
            they slide) or ``"contact"`` (MuJoCo's friction constraint, whose sliding wheels hop:
            docs/physics.md).
        tyre_stiffness: the slip tyre's C_S [1/rad]: its cornering stiffness is μ·C_S·Fz [N/rad].
        car_contacts: whether the cars' chassis collide with each other (the default), or pass
            through each other as the paper's simulated cars do; either way they rest on the floor.
    """

    timestep: float = 0.002
    control_dt: float = 0.02
    friction: float = 1.0
    tyre: str = "slip"
    tyre_stiffness: float = DEFAULT_TYRE_STIFFNESS
    car_contacts: bool = True

    KEYS = ("timestep", "control_dt", "friction", "tyre", "tyre_stiffness", "car_contacts")

    @classmethod
    def from_config(cls, table: Mapping[str, Any], where: str = "physics") -> PhysicsConfig:
        cfg.check_keys(table, cls.KEYS, where)
        timestep = cfg.get_float(table, "timestep", where, cls.timestep, positive=True, maximum=0.01)
        control_dt = cfg.get_float(table, "control_dt", where, cls.control_dt, positive=True, maximum=1.0)
        if not is_multiple(control_dt, timestep):
            raise cfg.key_error(
                where, "control_dt", f"{control_dt} must be a whole multiple of physics.timestep = {timestep}"
            )
        tyre = cfg.get_str(table, "tyre", where, cls.tyre, choices=TYRES)
        if tyre != "slip" and "tyre_stiffness" in table:
            message = 'is the slip tyre\'s parameter: set tyre = "slip" too, or remove it'
            raise cfg.key_error(where, "tyre_stiffness", message)
        return cls(
            timestep=timestep,
            control_dt=control_dt,
            friction=cfg.get_float(table, "friction", where, cls.friction, positive=True),
            tyre=tyre,
            tyre_stiffness=cfg.get_float(
                table, "tyre_stiffness", where, cls.tyre_stiffness, positive=True, unit="1/rad"
            ),
            car_contacts=cfg.get_bool(table, "car_contacts", where, cls.car_contacts),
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
    """A validated scenario. ``poses`` is ``(N, 4)`` initial (x, y, θ, β) [m, m, rad, rad].

    ``graph`` is ``None`` only in open-loop mode without a ``[formation]`` table (no law reads it;
    with one, it is validated and drawn, nothing else).
    """

    name: str
    description: str
    duration: float
    seed: int
    vehicles: tuple[Vehicle, ...]
    poses: np.ndarray
    control: ControlConfig
    trajectory: traj.Trajectory | None
    graph: FormationGraph | None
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
        """The decentralized law of this scenario (limits included).

        Raises:
            ValueError: in open-loop mode, which runs no law.
        """
        if self.control.open_loop or self.graph is None:
            raise ValueError(f"control.mode: {self.name!r} is open_loop and runs no law (no controller)")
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
    control = ControlConfig.from_config(table["control"], n, vehicles=vehicles)
    if control.open_loop:
        # No law: the tables the laws read are refused, except [formation], which is drawn.
        for key in ("trajectory", "avoidance", "network"):
            if key in table:
                raise ValueError(f"{key}: not used in open_loop mode (no law runs: the robots follow "
                                 "control.inputs); remove it")  # fmt: skip
    elif "formation" not in table:
        raise ValueError("formation: missing; add a [formation] table with graph and offsets (or shape)")
    graph = None
    if "formation" in table:
        _check_graph_size(table["formation"], n)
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
    elif graph is not None:  # formation mode, or a drawn graph in open loop (well-defined all the same)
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
    network = NetworkConfig() if graph is None else NetworkConfig.from_config(table.get("network", {}), graph)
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


def edge_count(formation: Mapping[str, Any], n: int) -> int:
    """Sensing edges the ``[formation]`` table asks for, counted before anything is built (both
    directions of an undirected pair)."""
    if not isinstance(formation, Mapping):
        return 0
    if isinstance(formation.get("edges"), list):
        pairs = len(formation["edges"])
    else:
        name = formation.get("graph", "complete")
        name = name if isinstance(name, str) else None  # a wrong type is reported by the graph's parser
        pairs = {"complete": n * (n - 1) // 2, "ring": n if n >= 3 else n - 1}.get(name, n - 1)
    return pairs if formation.get("directed") is True else 2 * pairs


def _check_graph_size(formation: Any, n: int) -> None:
    edges = edge_count(formation, n)
    if edges <= MAX_EDGES or cfg.forced():
        return
    what = (
        f"a {formation.get('graph', 'complete')} graph of {n} robots"
        if "edges" not in formation
        else (f"{len(formation['edges'])} listed pairs")
    )
    raise cfg.key_error(
        "formation",
        "edges" if "edges" in formation else "graph",
        f"{what} has {edges:,} sensing edges (limit {MAX_EDGES:,}): checking it takes about "
        f"{edges * EDGE_SECONDS:.0f} s and {_size(edges * EDGE_BYTES)}, and every control step sums over "
        "them; use a sparser graph (ring, path, star, or an edges list), or pass --force",
    )


def _size(nbytes: float) -> str:
    for unit, scale in (("GB", 1e9), ("MB", 1e6), ("kB", 1e3)):
        if nbytes >= scale:
            return f"{nbytes / scale:.1f} {unit}"
    return f"{nbytes:.0f} B"


def _time(seconds: float) -> str:
    if seconds >= 3600:
        return f"{seconds / 3600:.1f} h"
    if seconds >= 60:
        return f"{seconds / 60:.0f} min"
    return f"{seconds:.1f} s"


def machine_memory() -> float:
    """[B] the machine's physical memory (8 GB where the platform does not say)."""
    try:
        return float(os.sysconf("SC_PHYS_PAGES") * os.sysconf("SC_PAGE_SIZE"))
    except (ValueError, OSError, AttributeError):
        return 8e9


@dataclass(frozen=True)
class Estimate:
    """What one run of a scenario is expected to cost: peak memory [B] and time [s] (simulation and
    metrics), from the cost model of :func:`estimate`."""

    memory: float
    seconds: float
    what: str

    def refusal(self) -> str | None:
        """The message refusing this run (above :data:`MAX_RUN_SECONDS` or the memory limit), or ``None``."""
        limit = MAX_RUN_MEMORY_FRACTION * machine_memory()
        if self.memory <= limit and self.seconds <= MAX_RUN_SECONDS:
            return None
        return (
            f"duration: {self.what} needs about {_size(self.memory)} of memory and {_time(self.seconds)} "
            f"(limits {_size(limit)}, {_time(MAX_RUN_SECONDS)}); shorten it, raise sim.record_dt or use "
            "fewer robots"
        )


def estimate(scenario: Scenario, backend: str = "kinematic") -> Estimate:
    """The expected peak memory and time of one run of ``scenario`` on ``backend``.

    Simulation: RK4 steps × (robots + edges) (kinematic) or MuJoCo steps × robots (physics);
    metrics: recorded samples × robot pairs (the smallest pair distances); memory: recorded samples ×
    robots × the values held per robot and sample.
    """
    n, samples = scenario.num_robots, round(scenario.duration / scenario.sim.record_dt) + 1
    if backend == "physics":
        sim = scenario.duration / scenario.physics.timestep * n * _PHYSICS_SECONDS
    else:
        edges = 0 if scenario.control.open_loop or scenario.graph is None else scenario.graph.num_edges
        sim = scenario.duration / scenario.sim.dt * (n + edges) * _KINEMATIC_SECONDS
    seconds = sim + 2 * samples * n * (n - 1) / 2 * _PAIR_SECONDS
    memory = samples * n * _SAMPLE_BYTES.get(backend, 640)
    what = f"{scenario.duration:g} s of {n} robots ({samples:,} samples, {backend})"
    return Estimate(memory=memory, seconds=seconds, what=what)


TURN_MARGIN = 0.9
"""A trajectory draws a warning when it turns on a radius below this fraction of the smallest one a
robot can drive at its steering limit (a few percent less only costs tracking error at the bends)."""
RK4_LIMIT = 2.785
"""|h·λ| at which RK4 stops being stable on the negative real axis (the closed loop's α modes)."""


def _rk4_gain(z: np.ndarray) -> np.ndarray:
    """|R(z)| of RK4, R(z) = 1 + z + z²/2 + z³/6 + z⁴/24: a mode ż = λz grows per step by this."""
    return np.abs(1 + z + z**2 / 2 + z**3 / 6 + z**4 / 24)


def rk4_bound(scenario: Scenario) -> str | None:
    """Whether the kinematic backend's fixed RK4 step is stable for the scenario's gains.

    Linearized, the α errors obey ``ė = −k M e`` with M the graph Laplacian L (formation) or
    L + E_leader (marching), and the anti-windup state decays at ``ks``; RK4 with step ``sim.dt``
    is stable if ``|R(−k·λ·dt)| ≤ 1`` for every eigenvalue λ of M (and for ``ks``): for real λ,
    ``k·λ_max·dt ≤`` :data:`RK4_LIMIT`.

    Returns:
        A message naming the bound and how to meet it, or ``None`` when the step is stable.
    """
    graph, c, dt = scenario.graph, scenario.control, scenario.sim.dt
    if c.open_loop or graph is None:  # no law, no α modes: RK4 of eq. (2) at held inputs
        return None
    marching = c.mode == "marching"
    degree = np.diff(graph.indptr).astype(np.float64)
    if marching:
        degree[c.leader] += 1.0
    # Gershgorin: every eigenvalue lies in a disc centred at d_i of radius d_i (L), so k·dt·max d_i ≤ 1
    # puts every −k·λ·dt in the disc |z + 1| ≤ 1, inside RK4's region: stable without an eigensolve.
    steer = float(_rk4_gain(np.array(-c.ks * dt))) > 1 + 1e-12
    if c.k * dt * degree.max(initial=0.0) <= 1.0 and not steer:
        return None
    if steer:
        return (
            f"control.ks: ks·dt = {c.ks:g}·{dt:g} = {c.ks * dt:.3g} exceeds RK4's stability limit "
            f"{RK4_LIMIT} (sim.dt = {dt:g} s); lower control.ks below {RK4_LIMIT / dt:.3g} or sim.dt below "
            f"{RK4_LIMIT / max(c.ks, 1e-300):.3g} s"
        )
    lam = _spectrum(graph.leader_matrix(c.leader) if marching else graph.laplacian(), graph.directed)
    if lam.size == 0 or float(_rk4_gain(-c.k * dt * lam).max()) <= 1 + 1e-12:
        return None
    top = float(np.abs(lam).max())
    of = "L + E_leader" if marching else "L"
    return (
        f"control.k: k·λ_max·dt = {c.k:g}·{top:.4g}·{dt:g} = {c.k * top * dt:.3g} exceeds RK4's stability "
        f"limit {RK4_LIMIT} (λ_max of {of} of the formation graph, sim.dt = {dt:g} s): the kinematic run "
        f"would diverge; lower control.k below {RK4_LIMIT / (top * dt):.3g} or sim.dt below "
        f"{RK4_LIMIT / (c.k * top):.3g} s"
    )


def _spectrum(matrix: np.ndarray, directed: bool) -> np.ndarray:
    """The eigenvalues of ``matrix`` that decide RK4's stability: all of them up to 600 robots, else
    the few of largest magnitude (ARPACK)."""
    if matrix.shape[0] <= 600:
        return np.linalg.eigvals(matrix) if directed else np.linalg.eigvalsh(matrix)
    from scipy.sparse import csr_matrix
    from scipy.sparse.linalg import eigs, eigsh

    sparse = csr_matrix(matrix)
    if directed:
        return eigs(sparse, k=4, which="LM", return_eigenvectors=False)
    return eigsh(sparse, k=2, which="LA", return_eigenvectors=False)


def input_warnings(scenario: Scenario, backend: str | None = None) -> list[str]:
    """One-line warnings about inputs the scenario takes but that are probably not what was meant.

    * ``e < 0``: the control point behind the front wheel (the paper's linearization takes
      ``e > 0``; at ``e = −l3`` it sits on the rear axle, which cannot move sideways);
    * a trajectory whose speed exceeds a robot's ``max_speed``, or that turns clearly tighter than a
      robot can at its steering limit (:data:`TURN_MARGIN`; in physics also the cars' wheel-speed
      limit and mechanical stop);
    * an ``omega`` so fast that m(t) turns by more than half a radian per integration step.

    Args:
        backend: ``"physics"`` or ``"actuated"`` adds the MuJoCo cars' own limits; ``None`` or
            ``"kinematic"``: the scenario's keys only.
    """
    if scenario.control.open_loop:
        return openloop.warnings(scenario, backend)
    out = []
    robots = scenario.table.get("robots", [])
    for i, v in enumerate(scenario.vehicles):
        if v.e < 0:
            where = (
                f"robots[{i + 1}].e" if isinstance(robots[i], Mapping) and "e" in robots[i] else "vehicle.e"
            )
            at_axle = (
                " (at e = -l3 it sits on the rear axle, which cannot move sideways)"
                if v.e <= -0.5 * v.l3
                else ""
            )
            message = (
                f"{where}: {v.e:g} m puts α behind the front wheel{at_axle}; the paper's linearization "
                "takes e > 0"
            )
            if message not in out:
                out.append(message)
    tr = scenario.trajectory
    if tr is None:
        return out
    physics = backend in ("physics", "actuated")  # the cars' own limits and the law's control period
    step = scenario.physics.control_dt if physics else scenario.sim.dt
    omega = getattr(tr, "omega", None)
    if isinstance(omega, float) and abs(omega) * step > 0.5:
        key = "physics.control_dt" if physics else "sim.dt"
        out.append(
            f"trajectory.omega: {omega:g} rad/s turns m(t) by {abs(omega) * step:.3g} rad per {key} "
            f"= {step:g} s step, so the law sees it aliased; lower omega or {key}"
        )
    t = np.linspace(0.0, scenario.duration, 4097)
    _, vel = tr.sample(t)
    speed = np.hypot(vel[:, 0], vel[:, 1])
    top = float(speed.max())
    limits = [
        (v.effective_max_speed if physics and v.max_speed is None else v.max_speed, i)
        for i, v in enumerate(scenario.vehicles)
    ]
    known = [(s, i) for s, i in limits if s is not None]
    if known and math.isfinite(top):
        slowest, i = min(known)
        if top > slowest * (1 + 1e-9):
            out.append(
                f"trajectory: m(t) moves at up to {top:.3g} m/s but robot {i + 1} reaches at most "
                f"{slowest:.3g} m/s (max_speed); the formation cannot keep up"
            )
    acc = np.gradient(vel, t, axis=0)
    with np.errstate(divide="ignore", invalid="ignore"):
        curvature = np.abs(vel[:, 0] * acc[:, 1] - vel[:, 1] * acc[:, 0]) / speed**3
    # Where m(t) crawls (a ramp from rest) the differenced acceleration's error over speed³ swamps
    # the curve's true bend: read the curvature where it moves at 1 % of its top speed or more.
    kappa = float(np.nanmax(np.where(speed > max(1e-9, 1e-2 * top), curvature, 0.0)))
    for i, v in enumerate(scenario.vehicles):
        limit = v.physical_steer_limit if physics else v.steer_limit
        if limit is None or not kappa > 0:
            continue
        radius = math.hypot(v.l3 / math.sin(limit), v.e)  # α's smallest turning radius
        if 1.0 / kappa < TURN_MARGIN * radius:  # the paper's Sim 2 asks 7.5 m of 7.86 m: not flagged
            out.append(
                f"trajectory: m(t) turns on a radius down to {1 / kappa:.3g} m, tighter than robot "
                f"{i + 1} can (about {radius:.3g} m at steer_limit = {limit:g} rad)"
            )
            break
    return out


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


def _raised(err: BaseException) -> str:
    if isinstance(err, SystemExit):
        return f"it called sys.exit({err.code!r}); a scenario script must return its table, not exit"
    return f"{type(err).__name__}: {err}"


def _table_from_script(path: Path) -> dict[str, Any]:
    spec = importlib.util.spec_from_file_location(f"carform_scenario_{path.stem}", path)
    if spec is None or spec.loader is None:
        raise ValueError(f"{path.name}: cannot import")
    module = importlib.util.module_from_spec(spec)
    # The user's script is input: whatever it raises -- sys.exit() and any other BaseException
    # included, which would otherwise end the command with its status as if it had succeeded --
    # is reported in one line (the chain kept). Only an interrupt stays an interrupt.
    try:
        spec.loader.exec_module(module)
    except KeyboardInterrupt:
        raise
    except BaseException as err:
        raise ValueError(f"{path.name}: importing the script failed: {_raised(err)}") from err
    if not callable(getattr(module, "scenario", None)):
        raise ValueError(
            f"{path.name}: a scenario script must define scenario() returning the scenario table"
        )
    try:
        table = module.scenario()
    except KeyboardInterrupt:
        raise
    except BaseException as err:
        raise ValueError(f"{path.name}: scenario() failed: {_raised(err)}") from err
    if not isinstance(table, Mapping):
        raise ValueError(f"{path.name}: scenario() must return a dict, got {type(table).__name__}")
    return dict(table)
