"""Composer tasks ``Formation`` and ``Marching`` built from a :class:`carform_mj.scenario.Scenario`.

Everything the CLI reads from a scenario is used as the CLI uses it: the robots
(:func:`carform_mj.world.vehicles`), their initial poses, the formation graph and offsets,
m(t), the anti-windup gain k_s, the tyre friction and the physics timestep and control period.
The law's gains k (and the law itself) are not part of the environment: an agent replaces them
(:class:`carform_mj.envs.PaperController` is the paper's law as such an agent).

Per control step (``physics.control_dt``):

* **action** (``action_mode="inputs"``, default): ``(2N,)`` = ``(v_0, u_0, v_1, u_1, ...)``, the
  paper's inputs, clipped to the action spec and passed through :class:`InputLayer` (the physics
  backend's actuator layer). ``action_mode="raw"``: one target per actuator in model order
  (wheel speeds [rad/s], steering angles [rad]), clipped to the spec, written to ``ctrl``. Before
  that, :meth:`_CarformTask.check_action` (:func:`carform_mj.envs.actions.check_action`) refuses
  with a ``ValueError`` any action that is not exactly of the spec's shape, not integers or
  floats, or not finite.
* **observations**, per robot ``car{i}/``: its own state (``CarLikeRobot``'s observables, plus
  ``steer_state`` in inputs mode), its neighbours' relative α (``α_j − α_i`` for j ∈ N_i in the
  order of ``graph.neighbours(i)``, zero-padded to the largest in-degree, with a mask and the
  desired offsets c_ji), the robots it senses within ``sensing_radius`` (relative α and heading,
  nearest first, with a mask), and in marching ṁ(t) (every robot) and m(t) (the leader; zeros and
  ``is_leader = 0`` for the others). All of them, and the reward, come from one compiled call over
  every robot per control step (:class:`carform_mj.envs.readout.Readout`), which the vector
  environment runs over all its environments at once.
* **reward** ``mean_i exp(−|e_i|²/σ²)`` ∈ [0, 1] with ``e_i = α_i − α_ref,i``
  (:func:`carform_mj.rollout.reference`: ``m(t) + d_i`` marching, the shape at the α-centroid in
  formation); σ = ``reward_scale`` [m].
* **termination**: a car-car collision (the chassis envelopes of two different cars in contact,
  checked after every physics substep) ends the episode with discount 0; the time limit ends it
  with discount 1 (a truncation); ``success`` is no collision and a mean |e_i| below
  ``success_error`` at the end. Physics divergence: see :func:`carform_mj.envs.load`; a car that
  leaves the bounded world (|x| or |y| of its free joint beyond
  :data:`carform_mj.scenario.WORLD_LIMIT`, checked once per control step: :meth:`_CarformTask.left_world`)
  ends the episode as a physics error does.

Why one module: it is one ``composer.Task`` class (``Formation`` and ``Marching`` differ in a few
lines), whose hooks and the substep loop share its state (the index, the input layer, the tyres,
the collision gate); the work per step is compiled in ``kernels``, the observations' read-out in
``readout.py`` and the actuation in ``actuation.py``.
"""

from __future__ import annotations

import collections
import math
from typing import Any

import mujoco
import numpy as np
from dm_control import composer, mjcf
from dm_control.composer.observation import observable
from dm_env import specs

from carform_mj import kernels, tyres, world
from carform_mj.envs import index as world_index
from carform_mj.envs.actions import check_action
from carform_mj.envs.actuation import InputLayer
from carform_mj.envs.arena import CarformArena, half_size_for
from carform_mj.envs.readout import GRAPH_KEYS, REFERENCE_KEYS, ROBOT_KEYS, SENSED_KEYS, Readout
from carform_mj.envs.robot import CarLikeRobot
from carform_mj.scenario import WORLD_LIMIT, Scenario
from carform_mj.trajectory import speed_change

ACTION_MODES = ("inputs", "raw")
DEFAULT_REWARD_SCALE = 10.0  # σ [m]: reward 0.99 at 1 m error, 0.37 at 10 m
DEFAULT_POSITION_NOISE = 2.0  # [m] half-width of the uniform noise on x and y
DEFAULT_HEADING_NOISE = 0.3  # [rad] half-width on θ
DEFAULT_STEER_NOISE = 0.05  # [rad] half-width on β (then clipped to ±b*)
DEFAULT_STEER_RATE_BOUND = 1.0  # [rad/s] |u| bound of the action spec where a vehicle has no max_steer_rate
RAW_STEER_BOUND = math.pi / 2  # [rad] raw steering target bound where a vehicle has no steer_limit
DEFAULT_SENSING_RADIUS = 20.0  # [m] sensing radius where the scenario has no [avoidance]
MAX_SENSED = 8  # most sensed-robot slots by default
DEFAULT_SUCCESS_ERROR = 1.0  # [m] mean |e_i| at the end of a successful episode
CONTACT_SLACK = 0.05  # [m] added to the bounding radii in the gate of the collision check (rounding)
MAX_PLACEMENT_TRIES = 100
_MARKERS = 72  # trajectory marker sites


class _CarformTask(composer.Task):
    """Common machinery of :class:`Formation` and :class:`Marching` (see the module docstring).

    Args:
        scenario: the scenario; its ``control.mode`` must match the task.
        time_limit: episode length [s] (a whole number of control periods, rounded); ``None``
            for ``scenario.duration``.
        action_mode: ``"inputs"`` (v, u) or ``"raw"`` (actuator targets).
        reward_scale: σ [m] of the reward.
        position_noise, heading_noise, steer_noise: half-widths of the uniform noise added to
            every robot's scenario pose (x, y [m], θ [rad], β [rad]) at each reset; zero for the
            scenario's poses exactly. Draws whose chassis overlap are redrawn.
        steer_rate_bound: |u| bound [rad/s] of the action spec for robots without
            ``max_steer_rate`` (those with one use it).
        markers: add the trajectory marker sites and the moving ``reference`` marker (marching).
        terminate_on_collision: end the episode (discount 0) when two cars' chassis touch;
            ``False`` lets them bump and go on (``collided`` still records it).
        sensing_radius: robots within this distance [m] of a robot's α are in its ``sensed_*``
            observations; ``None``: the scenario's avoidance reach, else :data:`DEFAULT_SENSING_RADIUS`.
        sensed_robots: sensed-robot slots K (nearest first); ``None``: ``min(N − 1, MAX_SENSED)``, at
            least 1.
        success_error: an episode succeeds (``success``) if it ends without a collision and with the
            mean |e_i| below this [m].
    """

    MODE = ""

    def __init__(
        self,
        scenario: Scenario,
        *,
        time_limit: float | None = None,
        action_mode: str = "inputs",
        reward_scale: float = DEFAULT_REWARD_SCALE,
        position_noise: float = DEFAULT_POSITION_NOISE,
        heading_noise: float = DEFAULT_HEADING_NOISE,
        steer_noise: float = DEFAULT_STEER_NOISE,
        steer_rate_bound: float = DEFAULT_STEER_RATE_BOUND,
        markers: bool = True,
        terminate_on_collision: bool = True,
        sensing_radius: float | None = None,
        sensed_robots: int | None = None,
        success_error: float = DEFAULT_SUCCESS_ERROR,
    ) -> None:
        if not isinstance(scenario, Scenario):
            raise TypeError(
                f"scenario: expected a carform_mj.scenario.Scenario, got {type(scenario).__name__}"
            )
        if scenario.control.open_loop:  # its inputs are the table's; an agent's actions would replace them
            raise ValueError(
                f"scenario: {scenario.name!r} is open_loop (control.inputs drive it); the tasks take a "
                f"formation or marching scenario, e.g. a {self.MODE} one"
            )
        if scenario.control.mode != self.MODE:
            raise ValueError(
                f"scenario: {scenario.name!r} has control.mode = {scenario.control.mode!r}; "
                f"use the task {scenario.control.mode!r} or a {self.MODE} scenario"
            )
        if not scenario.network.ideal:
            # The observations are exact; a channel in them would be the agent's business.
            raise ValueError(
                f"scenario: {scenario.name!r} has a [network] table, which the dm-control tasks do not "
                "model (observations are exact); remove it"
            )
        if action_mode not in ACTION_MODES:
            raise ValueError(f"action_mode: {action_mode!r} is not known; use one of {ACTION_MODES}")
        avoidance = scenario.controller().avoidance
        if sensing_radius is None:
            sensing_radius = avoidance.reach if avoidance is not None else DEFAULT_SENSING_RADIUS
        for name, value in (
            ("reward_scale", reward_scale),
            ("steer_rate_bound", steer_rate_bound),
            ("sensing_radius", sensing_radius),
            ("success_error", success_error),
        ):
            if not (isinstance(value, int | float) and math.isfinite(value) and value > 0):
                raise ValueError(f"{name}: must be a finite number > 0, got {value!r}")
        for name, value in (
            ("position_noise", position_noise),
            ("heading_noise", heading_noise),
            ("steer_noise", steer_noise),
        ):
            if not (isinstance(value, int | float) and math.isfinite(value) and value >= 0):
                raise ValueError(f"{name}: must be a finite number >= 0, got {value!r}")
        n = scenario.num_robots
        if sensed_robots is None:
            sensed_robots = max(1, min(n - 1, MAX_SENSED))
        if isinstance(sensed_robots, bool) or not isinstance(sensed_robots, int) or sensed_robots < 1:
            raise ValueError(f"sensed_robots: must be an integer >= 1, got {sensed_robots!r}")
        self._scenario = scenario
        self._graph = scenario.graph
        self._action_mode = action_mode
        # The action's shape and what its entries are, for check_action (raw: set in after_compile).
        self._action_shape: tuple[int, ...] | None = (2 * n,) if action_mode == "inputs" else None
        self._action_layout = (
            f"2 per robot for {n} robot{'s' * (n != 1)}: v_0 [1/s], u_0 [rad/s], v_1, u_1, ..."
            if action_mode == "inputs"
            else ""
        )
        self._terminate_on_collision = bool(terminate_on_collision)
        self._reward_scale = float(reward_scale)
        self._sensing_radius = float(sensing_radius)
        self._sensed_robots = int(sensed_robots)
        self._success_error = float(success_error)
        self._noise = np.array([position_noise, position_noise, heading_noise, steer_noise], dtype=np.float64)
        phys = scenario.physics
        duration = scenario.duration if time_limit is None else time_limit
        if not (isinstance(duration, int | float) and math.isfinite(duration) and duration > 0):
            raise ValueError(f"time_limit: must be a finite number of seconds > 0, got {time_limit!r}")
        self._max_steps = max(1, round(duration / phys.control_dt))

        params = world.vehicles(scenario)
        self._params = params
        # Action bounds: the speed the car can reach (the wheel-speed limit, or the scenario's
        # max_speed, whichever applies: world.effective_max_speed) and the steering rate.
        l3 = scenario.vehicle_array("l3")
        self._v_max = world.effective_max_speed(scenario) / l3
        rate = scenario.vehicle_array("max_steer_rate")
        self._u_max = np.where(np.isfinite(rate), rate, float(steer_rate_bound))

        center, half, points = self._layout()
        self._arena = CarformArena(
            half_size=half,
            center=center,
            markers=points if markers else None,
            reference=markers and scenario.trajectory is not None,
        )
        self._robots = []
        for i, p in enumerate(params):
            robot = CarLikeRobot(
                p,
                name=f"car{i}",
                rgba=(*world.PALETTE[i % len(world.PALETTE)], 1.0),
                friction=phys.friction,
                reader=self._robot_reader(i),
                tyre=phys.tyre,
                car_contacts=phys.car_contacts,
            )
            self._arena.add_free_entity(robot)
            robot.observables.enable_all()
            self._robots.append(robot)
        self.set_timesteps(control_timestep=phys.control_dt, physics_timestep=phys.timestep)

        degree = np.diff(self._graph.indptr)
        self._max_degree = int(degree.max(initial=0))
        self._neighbours = [self._graph.neighbours(i) for i in range(n)]
        offsets = np.zeros((n, self._max_degree, 2))
        mask = np.zeros((n, self._max_degree))
        slots = np.full((n, self._max_degree), -1, dtype=np.int64)
        for i in range(n):
            block = slice(self._graph.indptr[i], self._graph.indptr[i + 1])
            offsets[i, : degree[i]] = self._graph.offsets[block]
            mask[i, : degree[i]] = 1.0
            slots[i, : degree[i]] = self._neighbours[i]
        self._offsets, self._mask, self._slots = offsets, mask, slots
        self._shape = self._graph.shape()
        self._relative = self._graph.relative_to(scenario.control.leader)
        # m(t), ṁ(t) at every control instant t_k = k·control_dt of an episode, tabulated once (the
        # vector environment reads the same table, so both see the very same numbers).
        k = np.arange(self._max_steps + 1) * phys.control_dt
        if scenario.trajectory is not None:
            m_tab, md_tab = scenario.trajectory.sample(k)
            self._m_tab, self._md_tab = (
                np.asarray(m_tab, dtype=np.float64),
                np.asarray(md_tab, dtype=np.float64),
            )
        else:
            self._m_tab = self._md_tab = np.zeros((k.size, 2))
        # The speed change the reference asks at each instant, which the saturation-aware law's
        # drives lead by (InputLayer's drive_lead; the physics backend's kernels.reference_accel).
        self._ref_accel = speed_change(self._md_tab, phys.control_dt)

        self._steps = 0
        self._collided = False
        self._initial_poses = scenario.poses.copy()
        self._index: world.WorldIndex | None = None
        self._tyres: tyres.SlipTyres | None = None  # [physics] tyre = "slip": applied every substep
        self._layer: InputLayer | None = None
        self._readout: Readout | None = None
        self._stamp: tuple | None = None
        self._keys: list[str] | None = None
        self._task_observables = self._build_task_observables()

    # -- layout --------------------------------------------------------------------------------

    def _layout(self) -> tuple[np.ndarray, float, np.ndarray | None]:
        """Floor centre and half-width, and the trajectory marker points (or None)."""
        sc = self._scenario
        reach = [sc.poses[:, :2] + np.array([[-1.0, -1.0], [1.0, 1.0]])[:, None] * self._noise[:2].max()]
        points = None
        if sc.trajectory is not None:
            t = np.linspace(0.0, sc.duration, 4 * _MARKERS + 1)
            m = sc.trajectory.position(t)
            d = self._graph.relative_to(sc.control.leader)
            reach += [m, (m[:, None] + d[None]).reshape(-1, 2)]
            points = m[:: max(1, len(t) // _MARKERS)][:_MARKERS]
        else:
            shape = self._graph.shape()
            reach.append(sc.poses[:, None, :2].mean(axis=0) + shape)
        stacked = np.concatenate([np.reshape(r, (-1, 2)) for r in reach])
        center = np.round((stacked.min(axis=0) + stacked.max(axis=0)) / 2)
        return center, half_size_for(stacked, center), points

    # -- composer.Task ---------------------------------------------------------------------------

    @property
    def root_entity(self) -> CarformArena:
        return self._arena

    @property
    def arena(self) -> CarformArena:
        return self._arena

    @property
    def robots(self) -> tuple[CarLikeRobot, ...]:
        return tuple(self._robots)

    @property
    def scenario(self) -> Scenario:
        return self._scenario

    @property
    def num_robots(self) -> int:
        return len(self._robots)

    @property
    def action_mode(self) -> str:
        return self._action_mode

    @property
    def reference_accel(self) -> np.ndarray:
        """``(K + 1,)`` the reference's speed change d|ṁ|/dt at each control instant [m/s²]."""
        return self._ref_accel

    @property
    def max_steps(self) -> int:
        """Control steps per episode (the time limit)."""
        return self._max_steps

    @property
    def steps(self) -> int:
        """Control steps taken in this episode."""
        return self._steps

    @property
    def max_degree(self) -> int:
        """Neighbour slots per robot (the largest in-degree of the graph)."""
        return self._max_degree

    @property
    def neighbours(self) -> list[np.ndarray]:
        """``neighbours[i]``: the robots in robot i's slots, in order (``graph.neighbours(i)``)."""
        return list(self._neighbours)

    @property
    def neighbour_slots(self) -> np.ndarray:
        """``(N, D)`` the robot in each neighbour slot, −1 for padding."""
        return self._slots.copy()

    @property
    def sensing_radius(self) -> float:
        """Robots within this α distance [m] are sensed (``sensed_*`` observations)."""
        return self._sensing_radius

    @property
    def sensed_robots(self) -> int:
        """Sensed-robot slots K per robot."""
        return self._sensed_robots

    @property
    def terminate_on_collision(self) -> bool:
        """Whether a car–car contact ends the episode."""
        return self._terminate_on_collision

    @property
    def success_error(self) -> float:
        """The mean |e_i| [m] below which an episode that ends without a collision succeeded."""
        return self._success_error

    @property
    def index(self) -> world.WorldIndex:
        """The robots' :class:`~carform_mj.world.WorldIndex` in the compiled composer model."""
        return self._index

    @property
    def input_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """``(v_max, u_max)``, each ``(N,)``: the bounds of the inputs action spec."""
        return self._v_max.copy(), self._u_max.copy()

    @property
    def steer_state(self) -> np.ndarray:
        """The anti-windup steering states ``(N,)`` [rad] (inputs mode; zeros in raw mode)."""
        return self._layer.steer_state[0].copy() if self._layer is not None else np.zeros(self.num_robots)

    @property
    def robot_rewards(self) -> np.ndarray:
        """Each robot's reward term ``exp(−|e_i|²/σ²)`` at the current state."""
        return self._readout.values["robot_rewards"][0].copy()

    @property
    def initial_poses(self) -> np.ndarray:
        """The poses ``(N, 4)`` drawn at the last reset (the scenario's plus noise)."""
        return self._initial_poses.copy()

    @property
    def collided(self) -> bool:
        """Whether two cars' chassis touched in this episode (it then ends)."""
        return self._collided

    @property
    def success(self) -> bool:
        """No collision so far and the mean |e_i| below ``success_error`` now (judge it at the end)."""
        return not self._collided and self.formation_error() < self._success_error

    @property
    def task_observables(self) -> collections.OrderedDict:
        return self._task_observables

    def action_spec(self, physics: mjcf.Physics) -> specs.BoundedArray:
        n = self.num_robots
        if self._action_mode == "inputs":
            bounds = np.stack([self._v_max, self._u_max], axis=1).ravel()
            names = [f"car{i}/{k}" for i in range(n) for k in ("v", "u")]
            return specs.BoundedArray((2 * n,), np.float64, -bounds, bounds, name="\t".join(names))
        low, high = self._raw_bounds(physics)
        names = [physics.model.id2name(k, "actuator") for k in range(physics.model.nu)]
        return specs.BoundedArray(low.shape, np.float64, low, high, name="\t".join(names))

    @staticmethod
    def _raw_bounds(physics: mjcf.Physics) -> tuple[np.ndarray, np.ndarray]:
        """Every actuator's ctrlrange; ±RAW_STEER_BOUND for a steering servo without one."""
        model = physics.model
        low = model.actuator_ctrlrange[:, 0].copy()
        high = model.actuator_ctrlrange[:, 1].copy()
        free = model.actuator_ctrllimited == 0
        low[free], high[free] = -RAW_STEER_BOUND, RAW_STEER_BOUND
        return low, high

    @property
    def raw_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """``(low, high)`` of the raw action spec (after the model is compiled)."""
        return self._raw_low.copy(), self._raw_high.copy()

    def after_compile(self, physics: mjcf.Physics, random_state: np.random.RandomState) -> None:
        del random_state
        model = physics.model.ptr
        free = model.actuator_ctrllimited == 0
        wheel = np.zeros(model.nu, dtype=bool)
        self._index = index = world_index.world_index(physics, self._robots)
        phys = self._scenario.physics
        if phys.tyre == "slip":
            stiffness, friction = [phys.tyre_stiffness], [phys.friction]
            self._tyres = tyres.SlipTyres([model], [index], stiffness, friction, phys.timestep)
        wheel[index.wheel_actuator.ravel()] = True
        if np.any(free & wheel):
            raise ValueError("a wheel servo has no ctrlrange; the robot files always give one")
        self._chassis_of = np.full(model.ngeom, -1)
        self._chassis_of[index.chassis_geom] = np.arange(self.num_robots)
        # x and y of every free joint in qpos, robot by robot: what left_world reads.
        self._world_xy = np.stack([index.free_qpos, index.free_qpos + 1], axis=1).ravel()
        # The chassis envelopes' bounding spheres (centre in the free joint's frame, radius with the
        # margin and slack for rounding): two cars whose spheres do not overlap cannot touch.
        g = index.chassis_geom
        body = model.geom_bodyid[g]
        if np.any(np.abs(model.body_quat[body] - [1.0, 0.0, 0.0, 0.0]) > 0):
            raise ValueError("robots: a chassis body is rotated in its frame; the contact gate assumes not")
        self._sphere_offset = np.ascontiguousarray(model.body_pos[body] + model.geom_pos[g])
        self._reach = np.ascontiguousarray(model.geom_rbound[g] + model.geom_margin[g] + CONTACT_SLACK)
        self._near_out = np.zeros(1, dtype=np.bool_)
        self._gate = (index.free_qpos, self._sphere_offset, self._reach)  # kernels.env_after_substep's
        self._bounds = (self._world_xy, WORLD_LIMIT)  # ... and the bounded world's (left_world)
        self._views: tuple[Any, tuple[np.ndarray, ...]] = (None, ())  # (MjData, its (1, ...) views)
        # The α site sits at the chassis frame's height above the free joint (on the floor).
        self._alpha_height = np.ascontiguousarray(model.body_pos[index.chassis_body, 2])
        self._layer = (
            InputLayer(
                index,
                ks=self._scenario.control.ks,
                control_dt=self.control_timestep,
                v_max=self._v_max,
                u_max=self._u_max,
                drive_lead=self._scenario.control.law == "saturation_aware",
                drive_slip=self._scenario.physics.tyre == "slip",
            )
            if self._action_mode == "inputs"
            else None
        )
        if self._layer is not None:
            self._layer.reset(self._scenario.poses[:, 3])
        self._raw_low, self._raw_high = self._raw_bounds(physics)
        if self._action_mode == "raw":
            self._action_shape = self._raw_low.shape
            self._action_layout = (
                f"one target per actuator in model order for {self.num_robots} robot"
                f"{'s' * (self.num_robots != 1)}: wheel speeds [rad/s], steering angles [rad]"
            )
        self._steps = 0
        self._readout = self.make_readout(1)
        self._stamp = None

    def make_readout(self, num_envs: int) -> Readout:
        """A :class:`~carform_mj.envs.readout.Readout` of this task for ``num_envs`` environments."""
        keys = self._keys or [f"car{i}/{name}" for i in range(self.num_robots) for name in ROBOT_KEYS]
        keys += [] if self._keys else list(self._task_observables)
        return Readout(
            self._index,
            slots=self._slots,
            offsets=self._offsets,
            mask=self._mask,
            anchor=self._relative if self._scenario.trajectory is not None else self._shape,
            m_tab=self._m_tab,
            md_tab=self._md_tab,
            marching=self._scenario.trajectory is not None,
            leader=self._scenario.control.leader,
            sigma=self._reward_scale,
            radius=self._sensing_radius,
            sensed=self._sensed_robots,
            num_envs=num_envs,
            keys=keys,
            steer_state=self._action_mode == "inputs",
            height=self._alpha_height,
        )

    def draw_poses(self, random_state: np.random.RandomState) -> np.ndarray:
        """One draw of the initial poses ``(N, 4)``: the scenario's plus the uniform noise, β clipped."""
        noise = random_state.uniform(-1.0, 1.0, size=self._scenario.poses.shape) * self._noise
        poses = self._scenario.poses + noise
        limit = self._index.steer_limit
        poses[:, 3] = np.clip(poses[:, 3], -limit, limit)
        return poses

    def place(self, qpos: np.ndarray, qvel: np.ndarray, ctrl: np.ndarray, poses: np.ndarray) -> None:
        """Write ``poses`` ``(N, 4)`` into one state (``qpos``, ``qvel``, ``ctrl``), at rest
        (:meth:`CarLikeRobot.set_planar_pose` for every robot)."""
        ix = self._index
        for i, robot in enumerate(self._robots):
            robot.write_planar_pose(
                ix.free_qpos[i],
                ix.free_dof[i],
                ix.steer_qpos[i],
                ix.steer_dof[i],
                ix.wheel_dof[i],
                ix.steer_actuator[i],
                ix.wheel_actuator[i],
                qpos,
                qvel,
                ctrl,
                poses[i],
            )

    def car_contact(self, data) -> bool:
        """Whether the chassis envelopes of two different cars are in contact in ``data`` (an ``MjData``)."""
        ncon = data.ncon
        if ncon == 0:
            return False
        cars = self._chassis_of[data.contact.geom[:ncon]]  # (ncon, 2): robot of each chassis geom, else -1
        if cars.max() < 0:
            return False
        return bool(np.any((cars.min(axis=1) >= 0) & (cars[:, 0] != cars[:, 1])))

    @property
    def chassis_robot(self) -> np.ndarray:
        """``(ngeom,)`` the robot whose chassis envelope each geom is, −1 for the others (what
        :meth:`car_contact` reads)."""
        return self._chassis_of.copy()

    def chassis_near(self, qpos: np.ndarray, active: np.ndarray, out: np.ndarray) -> None:
        """``out[b]``: whether two chassis envelopes' bounding spheres overlap in ``qpos[b]`` (B, nq):
        the gate of the collision check (:func:`carform_mj.kernels.chassis_spheres_near`)."""
        kernels.chassis_spheres_near(
            qpos, active, self._index.free_qpos, self._sphere_offset, self._reach, out
        )

    def left_world(self, qpos: np.ndarray) -> np.ndarray:
        """Whether a car is beyond the bounded world in ``qpos`` (``(nq,)``, or ``(B, nq)`` for B
        environments): |x| or |y| of its free joint above :data:`carform_mj.scenario.WORLD_LIMIT`,
        as the backends stop a run. A read of the 2N positions, once per control step; a NaN is not
        beyond (MuJoCo's warnings catch it first). Returns a bool, or ``(B,)`` bools."""
        if qpos.ndim == 1:  # the single environment, every control step: a few µs
            return bool(np.abs(qpos[self._world_xy]).max() > WORLD_LIMIT)
        return (np.abs(qpos[:, self._world_xy]) > WORLD_LIMIT).any(axis=1)

    def world_exit(self, qpos: np.ndarray) -> str:
        """The message of a car that :meth:`left_world` in ``qpos`` ``(nq,)``: which car, and where."""
        xy = qpos[self._world_xy].reshape(-1, 2)
        car = int(np.flatnonzero((np.abs(xy) > WORLD_LIMIT).any(axis=1))[0])
        return (
            f"car{car} left the world (|x| or |y| beyond {WORLD_LIMIT:g} m, docs/scenarios.md, Limits) at "
            f"x = {xy[car, 0]:.6g} m, y = {xy[car, 1]:.6g} m"
        )

    def initialize_episode(self, physics: mjcf.Physics, random_state: np.random.RandomState) -> None:
        data = physics.data.ptr
        for _ in range(MAX_PLACEMENT_TRIES):
            poses = self.draw_poses(random_state)
            self.place(data.qpos, data.qvel, data.ctrl, poses)
            physics.forward()
            if not self.car_contact(data):
                break
        else:
            raise composer.EpisodeInitializationError(
                f"no placement without touching cars in {MAX_PLACEMENT_TRIES} draws; reduce position_noise"
            )
        self._initial_poses = poses
        if self._tyres is not None:
            self._tyres.deflection[:] = 0.0  # the tyres start relaxed; physics.forward() gave their loads
        if self._layer is not None:
            self._layer.reset(poses[:, 3])
        self._steps = 0
        self._collided = False
        self._arena.set_reference(physics, self._m_tab[0])
        self.refresh(physics)

    @property
    def action_shape(self) -> tuple[int, ...] | None:
        """The shape of an action (the action spec's): ``(2N,)`` inputs, ``(nu,)`` raw (``None`` until
        the model is compiled)."""
        return self._action_shape

    @property
    def action_layout(self) -> str:
        """What an action's entries are (order, units), as the messages of :meth:`check_action` say."""
        return self._action_layout

    def check_action(self, action) -> np.ndarray:
        """``action`` as the float64 array of :attr:`action_shape` that :meth:`before_step` applies.

        :func:`carform_mj.envs.actions.check_action`: exactly the spec's shape, real numbers (integers
        or floats, converted to float64), finite. Finite values outside the bounds are clipped later.

        Raises:
            ValueError: another shape, booleans, complex numbers, objects, strings, ``None``, NaN, ±inf.
        """
        return check_action(action, self._action_shape, layout=self._action_layout)

    def before_step(
        self, physics: mjcf.Physics, action: np.ndarray, random_state: np.random.RandomState
    ) -> None:
        del random_state
        action = self.check_action(action)
        if self._layer is not None:
            self._layer.step_single(physics, action, self._ref_accel[min(self._steps, self._max_steps)])
        else:
            physics.set_control(np.minimum(np.maximum(action, self._raw_low), self._raw_high))

    @property
    def slip_tyres(self) -> tyres.SlipTyres | None:
        """The slip tyres (``[physics] tyre = "slip"``), applied before every physics substep; ``None``."""
        return self._tyres

    def before_substep(
        self, physics: mjcf.Physics, action: np.ndarray, random_state: np.random.RandomState
    ) -> None:
        del action, random_state
        if self._tyres is not None:  # the slip tyre's forces for the coming physics step
            self._tyres.apply(_ONE, *self._state_views(physics))

    def after_substep(self, physics: mjcf.Physics, random_state: np.random.RandomState) -> None:
        del random_state
        if not self._collided and self._near(physics) and self.car_contact(physics.data.ptr):
            self._collided = True

    def substeps(self, physics: mjcf.Physics, count: int) -> str | None:
        """Take ``count`` physics substeps as :meth:`before_substep`, ``mj_step2`` + ``mj_step1``
        (``Physics.step`` with ``legacy_step``) and :meth:`after_substep` would, stopping after
        the first substep that raised a MuJoCo warning counter; then check that every car is
        within the bounded world (:meth:`left_world`).

        After each substep one compiled call (:func:`carform_mj.kernels.env_after_substep`) gates the
        collision check, reads the warning counters and computes the slip tyre's forces for the next
        substep (after the last one: the bounded world): bit for bit the hooks and :meth:`left_world`.

        Returns:
            What makes the state invalid, as composer's ``PhysicsError`` says it (the warnings
            raised, or the car that left the world), or ``None``.
        """
        model, data = physics.model.ptr, physics.data.ptr
        views = self._state_views(physics)
        warnings = data.warning.number
        before = warnings.copy()
        tyre = None if self._tyres is None else self._tyres.kernel_args
        self.before_substep(physics, None, None)  # the first substep's tyre forces
        for k in range(count):
            mujoco.mj_step2(model, data)
            mujoco.mj_step1(model, data)
            last = k + 1 == count
            flags = kernels.env_after_substep(*views, warnings, before, _ONE, self._gate,
                                              None if last else tyre, self._bounds if last else None,
                                              self._near_out)  # fmt: skip
            if flags & kernels.SUBSTEP_NEAR and not self._collided and self.car_contact(data):
                self._collided = True
            if flags & kernels.SUBSTEP_WARNED:
                names = ", ".join(mujoco.mjtWarning(j).name for j in np.flatnonzero(warnings > before))
                return f"Physics state is invalid. Warning(s) raised: {names}"
            if flags & kernels.SUBSTEP_LEFT:
                return f"Physics state is invalid: {self.world_exit(data.qpos)}"
        return None

    def _near(self, physics: mjcf.Physics) -> bool:
        out = self._near_out
        self.chassis_near(self._state_views(physics)[0], _ONE, out)
        return bool(out[0])

    def _state_views(self, physics: mjcf.Physics) -> tuple[np.ndarray, ...]:
        """``(qpos, qvel, cfrc_ext, xfrc_applied)`` of ``physics``' ``MjData`` as live (1, ...) views,
        made once per ``MjData``: each substep reads them, and making a view of an ``MjData`` field
        costs more than the compiled calls that read it."""
        data = physics.data.ptr
        if self._views[0] is not data:
            views = (data.qpos[None], data.qvel[None], data.cfrc_ext[None], data.xfrc_applied[None])
            self._views = (data, views)
        return self._views[1]

    def after_step(self, physics: mjcf.Physics, random_state: np.random.RandomState) -> None:
        del random_state
        self._steps += 1
        self._arena.set_reference(physics, self._m_tab[min(self._steps, self._max_steps)])
        self.refresh(physics)

    def refresh(self, physics: mjcf.Physics) -> None:
        """Read the observations and the reward of the current state (one compiled call)."""
        data = physics.data.ptr
        self._readout.compute(_ONE, data.qpos[None], data.qvel[None], np.array([self._steps]))
        self._stamp = (id(data), self._steps, data.time)

    def _values(self, physics: mjcf.Physics) -> dict[str, np.ndarray]:
        data = physics.data.ptr
        if self._stamp != (id(data), self._steps, data.time):
            self.refresh(physics)
        return self._readout.values

    def observation(self) -> dict[str, np.ndarray]:
        """The observation of the last read-out (:meth:`refresh`), as the environment returns it."""
        state = self._layer.steer_state if self._layer is not None else None
        return self._readout.observation(state, 0)

    def get_reward(self, physics: mjcf.Physics) -> float:
        return float(self._values(physics)["reward"][0])

    def should_terminate_episode(self, physics: mjcf.Physics) -> bool:
        del physics
        return (self._collided and self._terminate_on_collision) or self._steps >= self._max_steps

    def get_discount(self, physics: mjcf.Physics) -> float:
        del physics
        return 0.0 if self._collided and self._terminate_on_collision else 1.0

    # -- state read-out --------------------------------------------------------------------------

    @property
    def time(self) -> float:
        """The current control instant ``k·control_dt`` [s] (the time of m(t) in observations)."""
        return self._steps * self.control_timestep

    def alphas(self, physics: mjcf.Physics) -> np.ndarray:
        """Every robot's measured α ``(N, 2)`` (:func:`carform_mj.world.alpha_from_qpos`)."""
        return self._values(physics)["alpha"][0].copy()

    def poses(self, physics: mjcf.Physics) -> np.ndarray:
        """Every robot's measured pose ``(N, 4)`` (:func:`carform_mj.world.measured_pose`)."""
        return self._values(physics)["pose4"][0].copy()

    def errors(self, physics: mjcf.Physics) -> np.ndarray:
        """``α − α_ref`` ``(N, 2)`` [m] at the current instant, as the rollout's ``error``."""
        return self._values(physics)["errors"][0].copy()

    def formation_error(self, physics: mjcf.Physics | None = None) -> float:
        """The mean over robots of |e_i| [m] at the last read-out (or of ``physics`` now)."""
        values = self._readout.values if physics is None else self._values(physics)
        return float(np.mean(np.hypot(values["errors"][0, :, 0], values["errors"][0, :, 1])))

    def reference_alpha(self, alpha: np.ndarray) -> np.ndarray:
        """Each robot's desired α ``(N, 2)`` now: :func:`carform_mj.rollout.reference` at one instant.

        Marching ``m(t) + d_i``; formation the shape at the α-centroid. Tested equal to it.
        """
        if self._scenario.trajectory is not None:
            return self._m_tab[min(self._steps, self._max_steps)] + self._relative
        return alpha.mean(axis=0) + self._shape

    # -- observables -------------------------------------------------------------------------------

    def _build_task_observables(self) -> collections.OrderedDict:
        obs = collections.OrderedDict()
        for i in range(self.num_robots):
            p = f"car{i}/"
            if self._action_mode == "inputs":
                obs[p + "steer_state"] = observable.Generic(self._steer_state_obs(i))
            for name in (*GRAPH_KEYS, *SENSED_KEYS):
                obs[p + name] = observable.Generic(self._reader(p + name))
            if self.MODE == "marching":
                for name in REFERENCE_KEYS:
                    obs[p + name] = observable.Generic(self._reader(p + name))
        for item in obs.values():
            item.enabled = True
        return obs

    def read(self, physics: mjcf.Physics, key: str) -> np.ndarray:
        """The current value of observation ``key`` (a copy), from the compiled read-out."""
        self._values(physics)
        state = self._layer.steer_state if self._layer is not None else None
        return self._readout.value(key, state)

    def _robot_reader(self, i: int):
        # The robots' observables read every robot's state from one compiled call (readout.py).
        def read(physics: mjcf.Physics, name: str) -> np.ndarray:
            return self.read(physics, f"car{i}/{name}")

        return read

    def set_observation_keys(self, keys: list[str]) -> None:
        """The environment's observation names in its spec's order (the order of the read-out's dicts)."""
        self._keys = list(keys)
        self._readout = self.make_readout(1)
        self._stamp = None

    def _reader(self, key: str):
        def read(physics: mjcf.Physics) -> np.ndarray:
            return self.read(physics, key)

        return read

    def _steer_state_obs(self, i: int):
        def read(physics: mjcf.Physics) -> np.ndarray:
            del physics
            return self._layer.steer_state[0, i : i + 1].copy()

        return read


_ONE = np.ones(1, dtype=np.bool_)


class Formation(_CarformTask):
    """Formation control (eq. 13): bring the robots' α into the graph's shape, anywhere.

    The error is the formation error up to translation (the shape anchored at the α-centroid,
    :func:`carform_mj.rollout.reference`). Observations have no reference terms.
    """

    MODE = "formation"


class Marching(_CarformTask):
    """Marching control (eq. 15, corrected): the formation tracks m(t) with the leader at m(t).

    Extra observations per robot: ``reference_velocity`` ṁ(t) (every robot), ``reference_position``
    m(t) (the leader; zeros for the others) and ``is_leader`` (1.0 for the leader, else 0.0), at the
    control instants ``t_k = k·control_dt``.
    """

    MODE = "marching"

    @property
    def leader(self) -> int:
        """0-based index of the robot that knows m(t)."""
        return self._scenario.control.leader
