"""The named bundles the kernels' arguments travel in, in one module.

A kernel takes a few bundles, each a :class:`typing.NamedTuple` of arrays and scalars that belong
together (the formation graph and the law's tables, a car's geometry, MuJoCo's addresses, a loop's
state, work arrays), instead of dozens of positional arrays. numba compiles a named tuple into a
plain struct: ``bundle.field`` costs nothing in compiled code, and a kernel reads the fields it
needs into locals once (an attribute read inside an inner loop would take a reference per
iteration). Shapes: B batch entries (simulations, environments), N robots, W wheels per robot,
E graph edges, S steering joints per robot; dtypes are fixed (float64, int64, bool) so that one
bundle type compiles one specialization.

**Optional features stay out of the bundles.** numba compiles a branch ``if extensions is not
None`` out only where ``extensions`` is an argument typed ``None``; a ``None`` field of a bundle is
not pruned (and its branch does not type). So ``extensions`` (``None``: the paper's law without
avoidance, else the parameter table), ``net``, ``speed``, ``dyn`` and ``blocked`` remain arguments
of their own, as before.

**Plain tuples on the per-step paths.** numba's dispatcher fingerprints a named tuple's class and
field names at every call, a plain tuple's items only (what separate arguments cost); on a
3-robot physics step that difference is a few per cent. The kernels called every physics step or control
period from Python (:func:`carform_mj.kernels.slip_tyre_forces`,
:func:`~carform_mj.kernels.physics_control_step`, :func:`~carform_mj.kernels.measure_qpos`,
:func:`~carform_mj.kernels.measure_exchange`, :func:`~carform_mj.kernels.open_loop_servo_step`,
:func:`~carform_mj.kernels.env_observe`, :func:`~carform_mj.kernels.env_actuate`,
:func:`~carform_mj.kernels.observed_law`) therefore accept each bundle as a plain tuple of its
fields in order too, and rebuild it first (``cars = Cars(*cars)``, free in compiled code); their
Python callers build the bundle once per run and pass ``tuple(bundle)``. The other kernels run
once per segment or rollout and take the named tuples.

Builders of the bundles that come from the package's Python objects: :func:`mj_index` and
:func:`cars` (a :class:`carform_mj.world.WorldIndex`), :func:`carform_mj.kernels.law_tables`
(controllers), :func:`carform_mj.kernels.net_view` and :func:`~carform_mj.kernels.channel_state`
(a :class:`carform_mj.network.Channel`).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any, NamedTuple

import numpy as np

# A carform_mj.world.WorldIndex, which the kernels may not import (world is above them: see
# docs/architecture.md); mj_index and cars read its attributes only.
_WorldIndex = Any


class Laws(NamedTuple):
    """The B batch entries' laws as the kernels run them (:func:`carform_mj.kernels.law_tables`):
    one graph topology, mode, leader and steering feedback; per-entry parameters and offsets.

    Attributes:
        params: ``(NUM_PARAMS, B, N)`` float64, the parameter table (rows ``P_*`` of :mod:`.layout`,
            :func:`carform_mj.kernels.param_table`).
        indptr: ``(N + 1,)`` int64, the graph in CSR form by receiving robot: robot i's edges are
            ``indptr[i]:indptr[i + 1]``.
        sender: ``(E,)`` int64, the robot j that each edge's receiver i senses (edge j → i).
        offset: ``(B, E, 2)`` float64 [m], each edge's desired ``α_i − α_j``.
        marching: the mode: marching (eq. 15), else formation (eq. 13).
        leader: the robot (0-based) that knows m(t) in marching mode.
        feedback: the steering angle fed back, a :data:`carform_mj.kernels.FEEDBACK` code (``FB_*``).
        ff_paper: the paper-literal feedforward ``−k/2·ṁ`` (else ṁ).
    """

    params: np.ndarray
    indptr: np.ndarray
    sender: np.ndarray
    offset: np.ndarray
    marching: bool
    leader: int
    feedback: int
    ff_paper: bool


class Trajectory(NamedTuple):
    """m(t) and ṁ(t) tabulated on a kernel's time grid (the kinematic backend's half steps, the
    physics and actuated backends' control instants); the law reads its row
    ``(traj_entry, traj_step)`` (the entry 0 where a batch shares one trajectory).

    Attributes:
        m: ``(Bm, T, 2)`` float64 [m], the reference point m; ``Bm`` 1 (shared) or B.
        m_dot: ``(Bm, T, 2)`` float64 [m/s], its velocity ṁ.
    """

    m: np.ndarray
    m_dot: np.ndarray


class Segment(NamedTuple):
    """The steps one call of an integrating kernel takes, and its grids.

    Attributes:
        step0: the global index of the first step.
        nsteps: how many steps of ``h`` to take (0: only record the state at ``step0``).
        h: the step [s].
        every: a step ``g`` with ``g % every == 0`` is recorded at row ``g // every``.
        final: the actuated backend: also control and record step ``step0 + nsteps`` (the run's
            last sample).
        per_control: the actuated backend: steps per control period.
        k0: the actuated backend: the control instant of the trajectory table's first row.
    """

    step0: int
    nsteps: int
    h: float
    every: int
    final: bool = False
    per_control: int = 1
    k0: int = 0


class LoopState(NamedTuple):
    """A control loop's arrays: what the law measured, its state, its outputs
    (:func:`carform_mj.kernels.control_step` reads ``pose``, ``alpha``, ``state`` and writes
    ``state``, ``held``, ``target``, ``inputs``; the physical loops keep ``md_prev`` and ``blocked``).

    Attributes:
        pose: ``(B, N, 4)`` the measured (x, y, θ, β), physical β [m, m, rad, rad].
        alpha: ``(B, N, 2)`` the measured α [m].
        state: ``(B, N)`` the anti-windup steering states β_s of eq. (19) [rad].
        held: ``(B, N)`` the state the last command was computed from [rad].
        target: ``(B, N)`` the steering servos' targets ``sat(β_s)`` [rad].
        inputs: ``(B, N, 2)`` the applied inputs (v [1/s], u [rad/s]) (the kernels' ``vu``).
        md_prev: ``(B, 2)`` ṁ one control period before [m/s] (NaN at the start): the drive
            feedforward's reference speed change (:func:`carform_mj.kernels.reference_accel`).
        blocked: ``(B, N, 2)`` each car's blocked-drive escape state, (timer [s], direction)
            (:func:`carform_mj.kernels.blocked_escape`).
    """

    pose: np.ndarray
    alpha: np.ndarray
    state: np.ndarray
    held: np.ndarray
    target: np.ndarray
    inputs: np.ndarray
    md_prev: np.ndarray
    blocked: np.ndarray


class Sims(NamedTuple):
    """The B simulations' live MuJoCo arrays (one ``MjData`` or a ``mujoco.batch.Batch``'s).

    Attributes:
        active: ``(B,)`` bool, the simulations still running.
        qpos: ``(B, nq)`` positions.
        qvel: ``(B, nv)`` velocities.
        ctrl: ``(B, nu)`` actuator targets (written by the kernels).
    """

    active: np.ndarray
    qpos: np.ndarray
    qvel: np.ndarray
    ctrl: np.ndarray


class MjIndex(NamedTuple):
    """The robots' addresses in MuJoCo's arrays, the same in every simulation of one layout:
    :class:`carform_mj.world.WorldIndex`'s own integer arrays (read-only; MuJoCo's int32 ids or
    int64), :func:`mj_index`.

    Attributes:
        free_qpos: ``(N,)`` each free joint's qpos address (x, y, z, qw, qx, qy, qz).
        free_dof: ``(N,)`` its dof address (linear velocity in the world frame, then the angular one
            in the chassis frame).
        steer_qpos: ``(N, S)`` the steering joints' qpos (Ackermann: left, right).
        steer_actuator: ``(N, S)`` their position servos.
        wheel_dof: ``(N, W)`` the rolling joints' dofs.
        wheel_actuator: ``(N, W)`` the wheels' velocity servos.
        wheel_steer: ``(W,)`` the steering column that turns each wheel (−1: fixed).
        ackermann: the Ackermann model (two knuckles) rather than the tricycle (one).
    """

    free_qpos: np.ndarray
    free_dof: np.ndarray
    steer_qpos: np.ndarray
    steer_actuator: np.ndarray
    wheel_dof: np.ndarray
    wheel_actuator: np.ndarray
    wheel_steer: np.ndarray
    ackermann: bool


class Cars(NamedTuple):
    """The MuJoCo cars' geometry and limits, per simulation (B: the simulations, or 1 where every
    environment has the same cars), :func:`cars`.

    Attributes:
        l1: ``(B, N)`` half track [m].
        l3: ``(B, N)`` wheelbase [m].
        e: ``(B, N)`` control-point distance [m].
        wheel_radius: ``(B, N)`` [m].
        steer_limit: ``(B, N)`` the steering limit b* [rad].
        max_steer_rate: ``(B, N)`` the steering rate limit [rad/s] (``inf``: none).
        max_wheel_speed: ``(B, N)`` the wheel speed limit [rad/s].
        wheel_xy: ``(B, N, W, 2)`` the wheel centres in the chassis frame [m].
        driven: ``(B, N, W)`` bool, whether each wheel's servo drives it.
        drive_lead: ``(B, N)`` the drive feedforward's lead [s] (0: none,
            :func:`carform_mj.kernels.drive_feedforward`).
        drive_accel: ``(B, N)`` its traction limit [m/s²].
        drive_slip: ``(B, N)`` the gain with which the drive closes on the car's measured speed
            (0: none, :func:`carform_mj.kernels.drive_speed`).
    """

    l1: np.ndarray
    l3: np.ndarray
    e: np.ndarray
    wheel_radius: np.ndarray
    steer_limit: np.ndarray
    max_steer_rate: np.ndarray
    max_wheel_speed: np.ndarray
    wheel_xy: np.ndarray
    driven: np.ndarray
    drive_lead: np.ndarray
    drive_accel: np.ndarray
    drive_slip: np.ndarray


class TyreTable(NamedTuple):
    """The slip tyres of B simulations (:class:`carform_mj.tyres.SlipTyres`), beside their state
    (the carcass deflections).

    Attributes:
        wheel_body: ``(N, W)`` int32, each wheel's body (``xfrc_applied``, ``cfrc_ext`` rows).
        wheel_xyz: ``(B, N, W, 3)`` the wheel centres in the free joint's frame [m].
        radius: ``(B, N)`` the wheel radius [m].
        stiffness: ``(B,)`` the slip stiffness C_S [1/rad].
        friction: ``(B,)`` the friction μ.
        relaxation: the relaxation length L [m].
        h: the physics step [s].
    """

    wheel_body: np.ndarray
    wheel_xyz: np.ndarray
    radius: np.ndarray
    stiffness: np.ndarray
    friction: np.ndarray
    relaxation: float
    h: float


class Actuation(NamedTuple):
    """The actuated backend's cars (:mod:`carform_mj.mujoco_car`): the actuator table and the
    wheels' servos.

    Attributes:
        table: ``(NUM_ACT, B, N)`` the actuator table (rows ``A_*``,
            :func:`carform_mj.mujoco_car.act_table`).
        wheel_kv: ``(B, N, W)`` each wheel servo's gain [N·m·s/rad] (0: an undriven wheel).
        wheel_force: ``(B, N, W)`` its torque limit [N·m].
        wheel_xy: ``(B, N, W, 2)`` the wheel centres in the chassis frame [m].
        wheel_steer: ``(W,)`` int64, the steering column that turns each wheel (−1: fixed).
        ackermann: the Ackermann model (each front wheel at its own knuckle angle).
    """

    table: np.ndarray
    wheel_kv: np.ndarray
    wheel_force: np.ndarray
    wheel_xy: np.ndarray
    wheel_steer: np.ndarray
    ackermann: bool


class DynamicBody(NamedTuple):
    """The actuated backend's dynamic body on slip tyres (:mod:`carform_mj.dynamics`); the rolling
    body passes ``None`` instead (compiled out).

    Attributes:
        table: ``(NUM_DYN, B, N)`` the body and tyre table (rows ``D_*``,
            :func:`carform_mj.dynamics.dyn_table`).
        spin: ``(2, B, N, W)`` each wheel's spin inertia J_w [kg·m²] and joint damping d_w
            [N·m·s/rad].
        load_map: ``(B, N, W, 3)`` each wheel's load ``load_map · (1, a_x, a_y)`` [N]: the static
            load and its transfer per unit acceleration.
        relaxation: the tyres' relaxation length L [m].
    """

    table: np.ndarray
    spin: np.ndarray
    load_map: np.ndarray
    relaxation: float


class Commands(NamedTuple):
    """The actuated cars' servo targets, held over each control period (the zero-order hold).

    Attributes:
        steer: ``(B, N)`` the steering target [rad].
        wheel: ``(B, N, W)`` the wheel-rate targets [rad/s].
    """

    steer: np.ndarray
    wheel: np.ndarray


class Record(NamedTuple):
    """The actuated backend's recorded samples, R rows.

    Attributes:
        pose: ``(B, R, N, 4)`` the pose (x, y, θ, β) [m, m, rad, rad].
        held: ``(B, R, N)`` the anti-windup state the command was computed from [rad].
        inputs: ``(B, R, N, 2)`` the applied inputs (v [1/s], u [rad/s]).
        target: ``(B, R, N)`` the steering target [rad].
    """

    pose: np.ndarray
    held: np.ndarray
    inputs: np.ndarray
    target: np.ndarray


class Stages(NamedTuple):
    """RK4's work arrays, each shaped as the state it integrates (:func:`carform_mj.kernels.rk4_step`).

    Attributes:
        k1, k2, k3, k4: the four stages' rates.
        tmp: the state at which a stage is evaluated.
    """

    k1: np.ndarray
    k2: np.ndarray
    k3: np.ndarray
    k4: np.ndarray
    tmp: np.ndarray


class InputTable(NamedTuple):
    """The ideal open loop's inputs (:func:`carform_mj.openloop.tables`) and the cars they drive.

    Attributes:
        starts: ``(B, K)`` int64, the global step from which each row holds (increasing, padded
            with a step never reached).
        v: ``(B, K, N)`` each row's input v [1/s].
        beta: ``(B, K, N)`` each row's steering target [rad].
        l3: ``(B, N)`` the wheelbase [m].
        u_max: ``(B, N)`` the steering rate limit [rad/s] (``inf``: the target in one step).
    """

    starts: np.ndarray
    v: np.ndarray
    beta: np.ndarray
    l3: np.ndarray
    u_max: np.ndarray


class EnvReadout(NamedTuple):
    """The learning environments' observation constants (:class:`carform_mj.envs.readout.Readout`).

    Attributes:
        slots: ``(N, K)`` int64, each robot's graph neighbours in its observation slots (−1: empty).
        anchor: ``(N, 2)`` each robot's reference α offset [m]: from m(t) (marching, the offsets
            from the leader) or from the α-centroid (formation, the shape).
        height: ``(N,)`` the α site's height above the free joint [m].
        marching: the mode.
        leader: the robot (0-based) that observes m(t).
        sigma: the reward's length scale σ [m].
        radius: the sensing radius [m].
    """

    slots: np.ndarray
    anchor: np.ndarray
    height: np.ndarray
    marching: bool
    leader: int
    sigma: float
    radius: float


class Observations(NamedTuple):
    """The arrays :func:`carform_mj.kernels.env_observe` fills for B environments; K neighbour
    slots, S sensed slots.

    Attributes:
        pose: ``(B, N, 4)`` (x, y, θ, β) [m, m, rad, rad].
        alpha: ``(B, N, 2)`` α [m].
        wheels: ``(B, N, W)`` the wheels' spin rates [rad/s].
        body_velocity: ``(B, N, 3)`` forward, leftward [m/s] and yaw rate [rad/s].
        speed: ``(B, N)`` the measured v [1/s].
        neighbour_alpha: ``(B, N, K, 2)`` α_j − α_i of each neighbour slot [m].
        sensed_alpha: ``(B, N, S, 2)`` α_j − α_i of each sensed robot [m].
        sensed_heading: ``(B, N, S)`` θ_j − θ_i in (−π, π] [rad].
        sensed_mask: ``(B, N, S)`` 1 for a sensed robot, 0 for padding.
        reference_velocity: ``(B, N, 2)`` ṁ [m/s] (marching).
        reference_position: ``(B, N, 2)`` m for the leader, 0 for the others [m] (marching).
        errors: ``(B, N, 2)`` α_i − α_ref,i [m].
        robot_rewards: ``(B, N)`` exp(−|e_i|²/σ²).
        reward: ``(B,)`` their mean.
    """

    pose: np.ndarray
    alpha: np.ndarray
    wheels: np.ndarray
    body_velocity: np.ndarray
    speed: np.ndarray
    neighbour_alpha: np.ndarray
    sensed_alpha: np.ndarray
    sensed_heading: np.ndarray
    sensed_mask: np.ndarray
    reference_velocity: np.ndarray
    reference_position: np.ndarray
    errors: np.ndarray
    robot_rewards: np.ndarray
    reward: np.ndarray


class EnvInputs(NamedTuple):
    """The environments' input layer (:class:`carform_mj.envs.actuation.InputLayer`).

    Attributes:
        v_max: ``(N,)`` the bound on \\|v\\| [1/s] (``inf``: none).
        u_max: ``(N,)`` the bound on \\|u\\| [rad/s] (``inf``: none).
        ks: the anti-windup gain k_s [1/s].
        dt: the control period [s].
    """

    v_max: np.ndarray
    u_max: np.ndarray
    ks: float
    dt: float


class Observed(NamedTuple):
    """What the envs' ``PaperController`` reads of B environments' observations
    (:func:`carform_mj.kernels.observed_law`); K neighbour slots, S sensed slots.

    Attributes:
        pose: ``(B, N, 4)`` each robot's own (x, y, θ, β) [m, m, rad, rad].
        steer_state: ``(B, N)`` its anti-windup state [rad].
        alpha: ``(B, N, 2)`` its α [m].
        neighbour_alpha: ``(B, N, K, 2)`` α_j − α_i of its neighbour slots [m].
        sensed_alpha: ``(B, N, S, 2)`` α_j − α_i of the robots it senses [m].
        sensed_mask: ``(B, N, S)`` 1 for a sensed robot, 0 for padding.
        m: ``(B, N, 2)`` m(t) as the robot observes it [m].
        m_dot: ``(B, N, 2)`` ṁ(t) [m/s].
    """

    pose: np.ndarray
    steer_state: np.ndarray
    alpha: np.ndarray
    neighbour_alpha: np.ndarray
    sensed_alpha: np.ndarray
    sensed_mask: np.ndarray
    m: np.ndarray
    m_dot: np.ndarray


class NetView(NamedTuple):
    """What the law reads of a :class:`carform_mj.network.Channel` (its live arrays,
    :func:`carform_mj.kernels.net_view`).

    Attributes:
        recv: ``(B, E, 2)`` the α last received over each edge [m].
        on: ``(B, E)`` bool, whether each edge is in use now.
        use_own: whether each robot's own α is the delayed ``own`` (``own_delay`` > 0).
        own: ``(B, N, 2)`` each robot's own α as its law sees it [m].
        noise: ``(B, N, 3)`` each robot's own-pose measurement error (x, y [m], θ [rad]), drawn at
            each exchange; ``(B, N, 5)`` (the kinematic backend) also holds the cos and sin of the
            heading error.
    """

    recv: np.ndarray
    on: np.ndarray
    use_own: bool
    own: np.ndarray
    noise: np.ndarray


class ChannelState(NamedTuple):
    """The rest of a :class:`carform_mj.network.Channel` that :func:`carform_mj.kernels.channel_exchange`
    needs, beside its :class:`NetView` (built by :func:`carform_mj.kernels.channel_state`).

    Attributes:
        history: ``(B, D, N, 2)`` the α sent at the last D exchanges, slot ``k mod D`` [m].
        lag, own_lag: ``(B, E)``, ``(B,)`` the edges' and the own delay in exchanges.
        sender, receiver: ``(E,)`` each edge's robots j → i.
        loss, alpha_sigma, radius: ``(B,)`` loss probability, α noise σ [m], sensing radius [m].
        pose_sigma: ``(B, 3)`` own-pose noise σ (x, y [m], θ [rad]).
        sched_t: ``(B, S)`` the schedule's start times [s] (``inf`` past the last), and
        sched_on: ``(B, S, E)`` its edges in use; ``nsched`` ``(B,)`` entries (0: no schedule).
        period: the exchange period [s].
        rngs: one ``numpy.random.Generator`` per entry (a ``numba.typed.List``): the channel's own
            streams, which the compiled exchange advances as :meth:`~carform_mj.network.Channel.exchange`
            would.
    """

    history: np.ndarray
    lag: np.ndarray
    own_lag: np.ndarray
    sender: np.ndarray
    receiver: np.ndarray
    loss: np.ndarray
    alpha_sigma: np.ndarray
    pose_sigma: np.ndarray
    radius: np.ndarray
    sched_t: np.ndarray
    sched_on: np.ndarray
    nsched: np.ndarray
    period: float
    rngs: object


def mj_index(index: _WorldIndex) -> MjIndex:
    """The :class:`MjIndex` of a world's :class:`~carform_mj.world.WorldIndex` (its own arrays)."""
    return MjIndex(index.free_qpos, index.free_dof, index.steer_qpos, index.steer_actuator, index.wheel_dof,
                   index.wheel_actuator, index.wheel_steer, index.model == "ackermann")  # fmt: skip


def cars(indices: Sequence[_WorldIndex], *, drive_lead: np.ndarray | None = None,
         drive_slip: np.ndarray | None = None) -> Cars:  # fmt: skip
    """The :class:`Cars` of B simulations, one :class:`~carform_mj.world.WorldIndex` each, stacked;
    ``drive_lead`` ``(B, N)`` replaces the indices' leads (0 where the cars run without one);
    ``drive_slip`` ``(B, N)`` the drive's speed-loop gain (default 0: none)."""

    def stack(name: str) -> np.ndarray:
        return np.ascontiguousarray(np.stack([getattr(i, name) for i in indices]))

    lead = stack("drive_lead") if drive_lead is None else np.ascontiguousarray(drive_lead, dtype=np.float64)
    slip = np.zeros(lead.shape) if drive_slip is None else np.ascontiguousarray(drive_slip, dtype=np.float64)
    return Cars(stack("l1"), stack("l3"), stack("e"), stack("wheel_radius"), stack("steer_limit"),
                stack("max_steer_rate"), stack("max_wheel_speed"), stack("wheel_xy"), stack("driven"), lead,
                stack("drive_accel"), slip)  # fmt: skip
