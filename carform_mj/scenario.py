"""Scenarios: a TOML file (or a Python script returning the same table) describing one experiment.

The schema is ``docs/scenario-reference.md``, generated from the :class:`carform_mj.validation.Key`
mappings beside each table's validator (:data:`TOP_DOCS`, :data:`CONTROL_DOCS`, ...); how to write
one: ``docs/scenarios.md``. Each concern is a frozen dataclass validated on load; every error is a
``ValueError`` whose message starts with the offending key (``"vehicle.l3: must be > 0, got -1.0"``)
and says how to fix it. Robots are numbered from 1 in files (like the paper); the Python API is
0-based.

This module is the schema: the tables' dataclasses and keys, :func:`from_table` (the validation)
and :class:`Scenario`, the warnings about inputs that are valid but probably not meant
(:func:`input_warnings`), and :func:`load`. Finding a scenario's file by name or path and reading
its table is :mod:`carform_mj.scenario_files` (below this module: it knows no schema); what a
valid scenario will cost to run and whether RK4 is stable for it is :mod:`carform_mj.estimates`
(above it: it reads a :class:`Scenario`).
"""

from __future__ import annotations

import math
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from carform_mj import force_switch, openloop, scenario_files
from carform_mj import trajectory as traj
from carform_mj import validation as cfg
from carform_mj.control import FEEDFORWARD, FILTERS, LAWS, MODES, STEER_FEEDBACK, Avoidance, Controller
from carform_mj.graph import FormationGraph
from carform_mj.network import NetworkConfig
from carform_mj.openloop import LAW_KEYS, OPEN_LOOP, InputRow
from carform_mj.validation import MAX_DURATION, MAX_HEADING, MAX_LENGTH, MAX_POSITION, MAX_SPEED, is_multiple
from carform_mj.vehicle import KEYS as VEHICLE_KEYS
from carform_mj.vehicle import Vehicle

MAX_RECORDED = 2e8  # robot-samples in one rollout (~6 GB of float64 state)
MAX_STEPS = 1e10  # integration steps of one rollout
MAX_EDGES = 1_000_000
"""Sensing edges of a formation graph above which validation is refused unless forced (``--force``):
checking Definition 1 costs about :data:`EDGE_SECONDS` and :data:`EDGE_BYTES` per edge, and every
control step of every robot sums over its edges (a complete graph of 1000 robots has 999,000)."""
EDGE_SECONDS = 5e-6  # [s] validation time per sensing edge (measured 1.8-5.6 µs)
EDGE_BYTES = 400  # [B] peak memory per sensing edge while validating (measured ~370 B)
WORLD_LIMIT = 1e7
"""[m] the bounded world of a run: a robot whose |x| or |y| exceeds it has left every trajectory a
valid scenario can drive (starts within :data:`MAX_POSITION`), and its run stops as diverged (exit
3), as a non-finite state does, instead of ending "completed" with metrics that overflowed."""
_TABLE = "the defaults below"
TOP_DOCS = {
    "name": cfg.Key("string", "", "names the output folder renders/NAME/ and the files in it", required=True,
                    note=f"a plain file name: at most {cfg.MAX_NAME_CHARS} characters "
                    f"({cfg.MAX_NAME_BYTES} bytes of UTF-8), no path separator, no control character, no "
                    "space or dot at either end (docs/scenarios.md, \"Names\")"),
    "description": cfg.Key("string", "", "one line for humans (`carform list`)", default='`""`'),
    "duration": cfg.Key("float", "s", "simulated time", required=True, low=0.0, open_low=True,
                        high=MAX_DURATION, note="a whole multiple of `sim.record_dt`"),
    "seed": cfg.Key("int", "", "root seed of every random draw (the network's loss and noise), recorded in "
                    "metrics.json", default="`0`", low=0),
    "vehicle": cfg.Key("table", "", "the vehicle of every robot; a `[[robots]]` entry overrides any key",
                       default=_TABLE),
    "control": cfg.Key("table", "", "the law and its gains, or the open-loop input table", required=True),
    "trajectory": cfg.Key("table", "", "the marching reference m(t): required in marching mode, refused in "
                          "the others", default="none"),
    "formation": cfg.Key("table", "", "the formation graph (Definition 1): required but in open_loop mode, "
                         "where it is optional and only drawn", default="none"),
    "robots": cfg.Key("array of tables", "", "one `[[robots]]` table per robot, in order: their number is N",
                      required=True),
    "sim": cfg.Key("table", "", "the kinematic backend's step and the recording interval", default=_TABLE),
    "physics": cfg.Key("table", "", "the MuJoCo backend (docs/physics.md)", default=_TABLE),
    "metrics": cfg.Key("table", "", "the convergence tolerance of metrics.json", default=_TABLE),
    "avoidance": cfg.Key("table", "", "a repulsive field and/or a CBF filter between robots (beyond the "
                         "paper; docs/avoidance.md); refused in open_loop mode", default="none"),
    "network": cfg.Key("table", "", "imperfect sensing and communication (beyond the paper; "
                       "docs/network.md); refused in open_loop mode", default="ideal: none"),
}  # fmt: skip
"""The top-level keys of a scenario (:class:`carform_mj.validation.Key`; docs/scenario-reference.md)."""
TOP_KEYS = tuple(TOP_DOCS)
ROBOT_DOCS = {
    "pose": cfg.Key("[x, y, θ, β]", "m, m, rad, rad", "initial rear-axle midpoint, heading and steering "
                    "angle", required=True, note=f"|x|, |y| ≤ {MAX_POSITION:g} m; |θ| ≤ {MAX_HEADING:g} rad; "
                    "|β| < π/2, and |β| ≤ steer_limit where set"),
}  # fmt: skip
"""The keys of a ``[[robots]]`` entry besides the :data:`carform_mj.vehicle.KEYS` it may override."""


CONTROL_MODES = (*MODES, OPEN_LOOP)
"""The accepted ``[control] mode`` values: the laws' modes and ``"open_loop"``
(:mod:`carform_mj.openloop`)."""


CONTROL_DOCS = {
    "mode": cfg.Key("string", "", "law (13) or (15), or no law: the robots follow `[[control.inputs]]`",
                    required=True, choices=CONTROL_MODES),
    "k": cfg.Key("float", "1/s", "formation / marching gain", required=True, low=0.0, open_low=True),
    "ks": cfg.Key("float", "1/s", "anti-windup gain of eq. (19)", low=0.0),
    "leader": cfg.Key("int", "", "marching mode only: the robot that knows m(t) (1-based)",
                      default="N (the last robot, as in the paper)", low=1, note="≤ N"),
    "feedforward": cfg.Key("string", "", "sign of ṁ in eq. (15) (docs/conventions.md)", choices=FEEDFORWARD),
    "steer_feedback": cfg.Key("string", "", "which β enters A and α: the measured wheel, the anti-windup "
                              "state, or its saturation (the servo's target); docs/conventions.md, "
                              "docs/laws.md",
                              default='`"physical"`; `"commanded"` with law = `"saturation_aware"`',
                              choices=STEER_FEEDBACK),
    "law": cfg.Key("string", "", "the paper's law (13)/(15), or the law for bounded steering, speed and real "
                   "actuators (docs/laws.md)", choices=LAWS),
    "stall_speed": cfg.Key("float", "", "`saturation_aware` law only: the creep around the lock circle, as a "
                           "share of |α̇|/l3 (docs/laws.md)", low=0.0, high=1.0),
}  # fmt: skip
"""The ``[control]`` keys of the laws' modes (:class:`carform_mj.validation.Key`); open-loop mode takes
``mode`` and :data:`carform_mj.openloop.INPUTS_DOC` instead."""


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

    KEYS = tuple(CONTROL_DOCS)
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


SIM_DOCS = {
    "dt": cfg.Key("float", "s", "RK4 step of the kinematic backend", low=0.0, open_low=True, high=1.0),
    "record_dt": cfg.Key("float", "s", "recording interval (the rollout's samples)", low=0.0, open_low=True,
                         note="a whole multiple of `dt`"),
}  # fmt: skip


@dataclass(frozen=True)
class SimConfig:
    """``[sim]``: integration step and recording interval of the kinematic backend [s]."""

    dt: float = 1e-3
    record_dt: float = 1e-2

    KEYS = tuple(SIM_DOCS)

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
"""``[physics] tyre``: MuJoCo's friction contact, or the slip tyre of :mod:`carform_mj.tyres` (default)."""
DEFAULT_TYRE_STIFFNESS = 20.89
"""[1/rad] ``[physics] tyre_stiffness``, C_S: commonroad-vehicle-models' vehicle1 tyre (Ford Escort),
C_S = −p_ky1/p_dy1 = 21.92/1.0489 (its parameters_tire.yaml); models/README.md."""


PHYSICS_DOCS = {
    "timestep": cfg.Key("float", "s", "MuJoCo step", low=0.0, open_low=True, high=0.01),
    "control_dt": cfg.Key("float", "s", "control period: the law runs on the measured state and its command "
                          "is held until the next period", low=0.0, open_low=True, high=1.0,
                          note="a whole multiple of `timestep`"),
    "friction": cfg.Key("float", "", "tyre–floor friction μ (the contact tyre's sliding coefficient, the "
                        "slip tyre's friction ellipse)", low=0.0, open_low=True),
    "tyre": cfg.Key("string", "", '`"slip"`: the slip tyre (Dugoff, cornering stiffness μ·C_S·Fz, relaxation '
                    'length 0.1 m; carform_mj/tyres.py); `"contact"`: MuJoCo\'s friction contact, no lateral '
                    "give, whose sliding wheels hop (docs/physics.md)", choices=TYRES),
    "tyre_stiffness": cfg.Key("float", "1/rad", "the slip tyre's C_S (commonroad's vehicle1 tyre)", low=0.0,
                              open_low=True, note='only with tyre = `"slip"`'),
    "car_contacts": cfg.Key("bool", "", "`false`: the cars' chassis pass through each other, as the paper's "
                            "simulated cars and the other backends' do; they still rest on their wheels "
                            "(docs/physics.md)"),
}  # fmt: skip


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

    KEYS = tuple(PHYSICS_DOCS)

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


METRICS_DOCS = {
    "tol": cfg.Key("float", "m", "α error below which a robot counts as converged", low=0.0, open_low=True),
}  # fmt: skip


@dataclass(frozen=True)
class MetricsConfig:
    """``[metrics]``: ``tol`` [m] is the α error below which a robot counts as converged."""

    tol: float = 0.1

    KEYS = tuple(METRICS_DOCS)

    @classmethod
    def from_config(cls, table: Mapping[str, Any], where: str = "metrics") -> MetricsConfig:
        cfg.check_keys(table, cls.KEYS, where)
        return cls(tol=cfg.get_float(table, "tol", where, cls.tol, positive=True))


AVOIDANCE_DOCS = {
    "radius": cfg.Key("float", "m", "detection radius R: the field acts between α closer than R",
                      required=True, low=0.0, open_low=True),
    "safety": cfg.Key("float", "m", "safety distance r: the potential is unbounded as the distance → r",
                      required=True, low=0.0, open_low=True, note="< radius"),
    "gain": cfg.Key("float", "m²/s", "k_a of the field", default='required; 0 with filter = `"cbf"` (the '
                    "filter alone)", low=0.0, open_low=True, note='≥ 0 with filter = `"cbf"`'),
    "sensing_radius": cfg.Key("float", "m", "a robot senses every robot within this distance (not only its "
                              "graph neighbours); field and filter act within min(radius, sensing_radius)",
                              default="none: radius", low=0.0, open_low=True),
    "swirl": cfg.Key("float", "rad", "turn of the repulsion (positive: counter-clockwise; negative: keep "
                     "right)", high=math.pi / 2, magnitude=True),
    "max_rate": cfg.Key("float", "m/s", "bound on each robot's avoidance velocity", low=0.0, open_low=True),
    "filter": cfg.Key("string", "", '`"cbf"`: also pass each robot\'s desired α̇ through the '
                      "control-barrier-function filter", choices=FILTERS),
    "cbf_rate": cfg.Key("float", "1/s", "γ of the filter's condition ḣ ≥ −γh", low=0.0, open_low=True),
}  # fmt: skip
"""The ``[avoidance]`` keys (:class:`carform_mj.validation.Key`; :class:`carform_mj.control.Avoidance`)."""
AVOIDANCE_KEYS = tuple(AVOIDANCE_DOCS)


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
        name = f"{self.name}{suffix}"
        problem = cfg.name_problem(name)
        if problem is not None:
            raise cfg.key_error("", "name", f"the run without avoidance is named NAME{suffix}, and {problem} "
                                f"(at most {cfg.MAX_NAME_CHARS} characters); shorten the name")  # fmt: skip
        return from_table({**table, "name": name}, source=self.source)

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
    cfg.check_nesting(table, "")  # before anything walks the table: no RecursionError
    cfg.check_keys(table, TOP_KEYS, "")
    name = cfg.check_name(
        cfg.get_str(table, "name", "", required=True), "", "output folder renders/NAME/ and its files"
    )
    description = cfg.get_str(table, "description", "", "")
    duration = cfg.get_float(table, "duration", "", required=True, positive=True, unit="s")
    seed = cfg.get_int(table, "seed", "", 0, minimum=0)
    base = Vehicle.from_config(table.get("vehicle", {}), "vehicle")
    _check_vehicle(base, table.get("vehicle", {}), "vehicle")

    robots = table.get("robots")
    if not isinstance(robots, list) or not robots:
        raise ValueError("robots: missing; add one [[robots]] table per robot with pose = [x, y, θ, β]")
    vehicles, poses = [], []
    for idx, entry in enumerate(robots):
        where = f"robots[{idx + 1}]"
        if not isinstance(entry, Mapping):
            raise ValueError(f"{where}: expected a table with pose = [x, y, θ, β]")
        cfg.check_keys(entry, (*ROBOT_DOCS, *VEHICLE_KEYS), where)
        pose = cfg.get_array(entry, "pose", where, (4,), required=True, what="[x, y, θ, β]")
        _check_pose(pose, where)
        overrides = {k: v for k, v in entry.items() if k != "pose"}
        vehicle = Vehicle.from_config(overrides, where, base)
        _check_vehicle(vehicle, overrides, where)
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
    if control.open_loop:
        for k, row in enumerate(control.inputs):
            if abs(row.speed) > MAX_SPEED:
                raise cfg.outside(f"control.inputs[{k + 1}]", "speed", f"{row.speed:g} m/s",
                                  f"|speed| ≤ {MAX_SPEED:g} m/s",
                                  "give the front-wheel speed in m/s")  # fmt: skip
    graph = None
    if "formation" in table:
        _check_graph_size(table["formation"], n)
        graph = FormationGraph.from_config(table["formation"], n)
        _check_formation(table["formation"], graph)

    trajectory = None
    if control.mode == "marching":
        if "trajectory" not in table:
            raise ValueError("trajectory: missing; marching mode needs a [trajectory] table with m(t)")
        trajectory = traj.from_config(table["trajectory"])
        _check_trajectory(table["trajectory"])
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
    if duration > MAX_DURATION:
        raise cfg.outside("", "duration", f"{duration:g} s", f"duration ≤ {MAX_DURATION:g} s (11.6 days)",
                          "shorten it")  # fmt: skip
    physics = PhysicsConfig.from_config(table.get("physics", {}))
    metrics = MetricsConfig.from_config(table.get("metrics", {}))
    avoidance = None if "avoidance" not in table else avoidance_from_config(table["avoidance"])
    network = NetworkConfig() if graph is None else NetworkConfig.from_config(table.get("network", {}), graph)
    _check_delays(table.get("network"), network, duration)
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


def _check_pose(pose: np.ndarray, where: str) -> None:
    """An initial pose within the world (:data:`MAX_POSITION`, :data:`MAX_HEADING`, |β| < π/2)."""
    for k, axis in enumerate("xy"):
        if abs(pose[k]) > MAX_POSITION:
            raise cfg.outside(where, "pose", f"{axis} = {pose[k]:g} m", f"|{axis}| ≤ {MAX_POSITION:g} m",
                              "give positions in metres, within 100 km of the origin")  # fmt: skip
    if abs(pose[2]) > MAX_HEADING:
        raise cfg.outside(where, "pose", f"θ = {pose[2]:g} rad", f"|θ| ≤ {MAX_HEADING:g} rad",
                          "give the heading in radians (θ and θ + 2π are the same heading)")  # fmt: skip
    if not abs(pose[3]) < math.pi / 2:
        raise cfg.outside(where, "pose", f"β = {pose[3]:g} rad", "|β| < π/2",
                          "a wheel turned 90° cannot roll: give the steering angle in radians")  # fmt: skip


def _check_vehicle(vehicle: Vehicle, given: Any, where: str) -> None:
    """The lengths and ``max_speed`` that ``given`` (the ``[vehicle]`` or ``[[robots]]`` table) sets,
    within :data:`MAX_LENGTH` and :data:`MAX_SPEED`."""
    if not isinstance(given, Mapping):
        return
    for key in ("l1", "l3", "e", "wheel_radius"):
        value = getattr(vehicle, key)
        if key in given and abs(value) > MAX_LENGTH:
            lower = "|e|" if key == "e" else key
            raise cfg.outside(where, key, f"{value:g} m", f"0.001 m ≤ {lower} ≤ {MAX_LENGTH:g} m",
                              "give it in metres (a car is metres long)")  # fmt: skip
    if "max_speed" in given and vehicle.max_speed is not None and vehicle.max_speed > MAX_SPEED:
        raise cfg.outside(where, "max_speed", f"{vehicle.max_speed:g} m/s", f"max_speed ≤ {MAX_SPEED:g} m/s",
                          "give it in m/s, or remove it for no limit")  # fmt: skip


def _largest(value: Any) -> float:
    return float(np.abs(np.asarray(value, dtype=np.float64)).max(initial=0.0))


def _check_formation(formation: Mapping[str, Any], graph: FormationGraph) -> None:
    """The formation's shape within the world, its offsets within its diameter."""
    if "shape" in formation:
        top = _largest(formation["shape"])
        if top > MAX_POSITION:
            raise cfg.outside("formation", "shape", f"a coordinate of {top:g} m",
                              f"|x|, |y| ≤ {MAX_POSITION:g} m",
                              "give the shape in metres, within 100 km of the origin")  # fmt: skip
    elif graph.offsets.size and _largest(graph.offsets) > 2 * MAX_POSITION:
        top = _largest(graph.offsets)
        raise cfg.outside("formation", "offsets", f"an offset of {top:g} m",
                          f"|cx|, |cy| ≤ {2 * MAX_POSITION:g} m",
                          "give the offsets in metres (the world is 200 km across)")  # fmt: skip


_TRAJECTORY_LIMITS = {"center": "m", "start": "m", "point": "m", "waypoints": "m", "radii": "m",
                      "radius": "m", "size": "m", "velocity": "m/s", "speed": "m/s"}  # fmt: skip


def _check_trajectory(table: Mapping[str, Any]) -> None:
    """m(t)'s points and lengths within the world, its speeds within :data:`MAX_SPEED` (the table
    parsed already: every one of these keys holds numbers)."""
    for key, unit in _TRAJECTORY_LIMITS.items():
        if key not in table:
            continue
        top, limit = _largest(table[key]), MAX_SPEED if unit == "m/s" else MAX_POSITION
        if top > limit:
            fix = "give speeds in m/s" if unit == "m/s" else "give it in metres, within 100 km of the origin"
            raise cfg.outside("trajectory", key, f"{top:g} {unit}", f"|{key}| ≤ {limit:g} {unit}", fix)


def _check_delays(table: Any, network: NetworkConfig, duration: float) -> None:
    """No delay longer than the run: nothing sent would arrive before the end, and the channel would
    keep every α sent in between (memory that grows with the delay)."""
    longest = max(network.delay, default=0.0)
    base = table.get("delay") if isinstance(table, Mapping) else None
    for key, value in (("delay" if base == longest else "delays", longest), ("own_delay", network.own_delay)):
        if value > duration:
            raise cfg.outside("network", key, f"{value:g} s", f"{key} ≤ duration = {duration:g} s",
                              "nothing sent would arrive before the end of the run: shorten the "
                              "delay")  # fmt: skip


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
    if edges <= MAX_EDGES or force_switch.forced():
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
        f"{edges * EDGE_SECONDS:.0f} s and {cfg.format_bytes(edges * EDGE_BYTES)}, and every control step "
        "sums over them; use a sparser graph (ring, path, star, or an edges list), or pass --force",
    )


TURN_MARGIN = 0.9
"""A trajectory draws a warning when it turns on a radius below this fraction of the smallest one a
robot can drive at its steering limit (a few percent less only costs tracking error at the bends)."""


def input_warnings(scenario: Scenario, *, mujoco_cars: bool = False) -> list[str]:
    """One-line warnings about inputs the scenario takes but that are probably not what was meant.

    * ``e < 0``: the control point behind the front wheel (the paper's linearization takes
      ``e > 0``; at ``e = −l3`` it sits on the rear axle, which cannot move sideways);
    * a trajectory whose speed exceeds a robot's ``max_speed``, or that turns clearly tighter than a
      robot can at its steering limit (:data:`TURN_MARGIN`; with ``mujoco_cars`` also the cars' wheel-speed
      limit and mechanical stop);
    * an ``omega`` so fast that m(t) turns by more than half a radian per integration step.

    Args:
        mujoco_cars: for a backend that drives the MuJoCo cars (its ``MUJOCO_CARS``: physics and
            actuated): adds their own limits, and the law's step is ``physics.control_dt``;
            without, the scenario's keys only and the step ``sim.dt``.
    """
    if scenario.control.open_loop:
        return openloop.warnings(scenario.control.inputs, scenario.vehicles, mujoco_cars=mujoco_cars)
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
    step = scenario.physics.control_dt if mujoco_cars else scenario.sim.dt  # the law's step
    omega = getattr(tr, "omega", None)
    if isinstance(omega, float) and abs(omega) * step > 0.5:
        key = "physics.control_dt" if mujoco_cars else "sim.dt"
        out.append(
            f"trajectory.omega: {omega:g} rad/s turns m(t) by {abs(omega) * step:.3g} rad per {key} "
            f"= {step:g} s step, so the law sees it aliased; lower omega or {key}"
        )
    t = np.linspace(0.0, scenario.duration, 4097)
    _, vel = tr.sample(t)
    speed = np.hypot(vel[:, 0], vel[:, 1])
    top = float(speed.max())
    limits = [
        (v.effective_max_speed if mujoco_cars and v.max_speed is None else v.max_speed, i)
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
        limit = v.physical_steer_limit if mujoco_cars else v.steer_limit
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


def load(ref: str | os.PathLike[str]) -> Scenario:
    """Load and validate a scenario by name (``paper_marching``) or by path (TOML or ``.py``):
    :func:`carform_mj.scenario_files.resolve` says which file, and
    :func:`carform_mj.scenario_files.read_table` reads it.

    A ``.py`` scenario defines ``scenario() -> dict`` returning the same table a TOML file holds.
    """
    path = scenario_files.resolve(ref)
    return from_table(scenario_files.read_table(path), source=path)
