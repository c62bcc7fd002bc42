"""Kinematic backend: fixed-step RK4 of the ideal closed loop (eq. 2 + 19), compiled with numba.

Why compiled: a numpy RK4 step over 3 robots is all call overhead, which the paper's 250 s
scenario pays at each of the 250 000 steps of 1 ms it needs for accuracy. The kernel below is the
same closed loop as :meth:`carform_mj.control.Controller.closed_loop_rate` (the numpy reference,
which the tests compare it with to 1e-12) written as scalar loops in :mod:`carform_mj.kernels`
(:func:`~carform_mj.kernels.rk4_segment`), so that a step costs the arithmetic per robot, not the
calls (docs/kinematic-backend.md has the timings). The kernels are cached
on disk by numba (``cache=True``): only the first run of an install pays the compilation. See
``docs/kinematic-backend.md``.

:func:`simulate` and :func:`simulate_batch` are this backend's side of the interface every backend
offers; :func:`integrate` is the integrator under them, on controllers and initial states.

Decentralization is kept inside the kernel: robot i's inputs are computed from its own state, the
α of the robots in its CSR neighbour block, and m(t) only if it is the leader.

Batches: the state has shape ``(B, N, 4)``; every per-robot parameter is ``(B, N)``, so B
simulations of one graph (e.g. a gain sweep) run in one call and bit-for-bit equal B single runs.

Open loop (``[control] mode = "open_loop"``): no law runs; :func:`integrate_open_loop` integrates
eq. (2) with each robot's input table (:meth:`carform_mj.scenario.ControlConfig.schedule`) in the
compiled :func:`~carform_mj.kernels.open_loop_segment`: v = speed / l3 from each row's first step on,
and β driven toward the row's steering target at ``max_steer_rate`` (in one step without one).

Divergence is detected the way the physics backend detects it: after every segment the recorded
states and inputs are checked for non-finite values, and the positions for the bounded world
(:data:`carform_mj.scenario.WORLD_LIMIT`: a state that runs away stays finite long before it
overflows, and would end "completed" with metrics that did). An entry that diverged keeps its
record up to the last sound sample (:attr:`KinematicResult.valid`), and the run stops once every
entry has; :func:`simulate` raises a :class:`~carform_mj.rollout.DivergenceError` carrying that
record, :func:`simulate_batch` returns one in the entry's place.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from carform_mj import estimates, kernels
from carform_mj.backends import law_key, network_key, numba_threads
from carform_mj.control import Controller, sat
from carform_mj.network import Channel, NetworkConfig, is_ideal
from carform_mj.openloop import tables as open_loop_tables
from carform_mj.rollout import DivergenceError, Rollout, make_rollout
from carform_mj.scenario import WORLD_LIMIT, Scenario
from carform_mj.trajectory import Trajectory

NAME = "kinematic"
MUJOCO_CARS = False  # the ideal car of eq. (2): the scenario's limits only, no MuJoCo
PACKAGES: tuple[str, ...] = ()
COST = estimates.Cost(NAME, "sim.dt", 1.5e-7, edges=True, sample_bytes=256, batch_bytes=6 * 4 * 8)
"""The RK4 step's time per robot and edge and the float64 values held per robot and recorded sample
(measured on one core, docs/outputs.md); a batch records 6 × 4 per robot and sample (state, control
and the rollout's arrays)."""
DEFAULT_DT = 1e-3  # [s]: α error within 1e-6 relative of the closed form on the paper scenario
DEFAULT_RECORD_DT = 1e-2  # [s]
SEGMENT_STEPS = 2000  # trajectory samples are tabulated per segment to bound memory for batches


@dataclass(frozen=True, eq=False)
class KinematicResult:
    """Recorded ideal closed loop: ``t`` (T,), ``state`` (B, T, N, 4) with the anti-windup steering
    state in the last column, ``control`` (B, T, N, 2) applied (v, u). ``valid`` (B,): how many
    leading samples of each entry are finite and inside the world (T unless it diverged; NaN after
    them), ``robot`` (B,): the 0-based robot whose state or input was first non-finite or outside
    (−1 if none), ``escaped`` (B,): 1 where that robot was finite but outside the world
    (:data:`~carform_mj.scenario.WORLD_LIMIT`), 2 where it became non-finite after, 0 otherwise."""

    t: np.ndarray
    state: np.ndarray
    control: np.ndarray
    valid: np.ndarray | None = None
    robot: np.ndarray | None = None
    escaped: np.ndarray | None = None

    @property
    def diverged(self) -> np.ndarray:
        """(B,) bool: the entries whose state or inputs became non-finite."""
        if self.valid is None:
            return np.zeros(self.state.shape[0], dtype=bool)
        return self.valid < len(self.t)


def integrate(
    controller: Controller | list[Controller],
    trajectory: Trajectory | list[Trajectory] | None,
    state0: np.ndarray,
    duration: float,
    *,
    dt: float = DEFAULT_DT,
    record_dt: float = DEFAULT_RECORD_DT,
    progress: Callable[[float], None] | None = None,
    parallel: bool = True,
    network: NetworkConfig | Sequence[NetworkConfig] | None = None,
    seed: int | Sequence[int] = 0,
) -> KinematicResult:
    """Integrate the ideal closed loop with fixed-step RK4.

    Args:
        controller: the law, or one per batch entry (all on the same graph topology, mode, leader,
            feedforward and steering interpretation; gains, offsets and vehicle parameters may differ).
        trajectory: m(t) for marching (one, or one per batch entry); ``None`` in formation mode.
        state0: ``(N, 4)`` or ``(B, N, 4)`` initial (x, y, θ, β) [m, m, rad, rad]; β is the initial
            anti-windup state (the physical angle is its saturation).
        duration: simulated time [s], a multiple of ``record_dt``.
        dt: RK4 step [s]; must divide ``record_dt``.
        record_dt: recording interval [s].
        progress: called with the simulated time reached after each segment.
        parallel: run batch entries on numba's thread pool (``numba.set_num_threads`` sets its
            size); the result is bitwise the same either way.
        network: imperfect communication and sensing (:mod:`carform_mj.network`), one for all or
            one per batch entry (sharing ``period``); ``None`` or ideal ones: the plain law.
        seed: the scenario seed of each entry (or one for all): the network's random stream.

    Returns:
        A :class:`KinematicResult` with ``T = duration / record_dt + 1`` samples.
    """
    controllers = list(controller) if isinstance(controller, list | tuple) else [controller]
    state = np.array(state0, dtype=np.float64, order="C")
    if state.ndim == 2:
        state = state[None]
    nb, n = state.shape[0], state.shape[1]
    if state.shape[2:] != (4,):
        raise ValueError(f"state0: expected shape (N, 4) or (B, N, 4), got {np.shape(state0)}")
    if len(controllers) == 1 and nb > 1:
        controllers = controllers * nb
    if len(controllers) != nb:
        raise ValueError(f"controller: got {len(controllers)} controllers for {nb} batch entries")
    ref = controllers[0]
    for c in controllers:
        if c.num_robots != n:
            raise ValueError(f"state0: {n} robots but the controller has {c.num_robots}")
        same = (c.mode, c.leader, c.feedforward, c.steer_feedback) == (
            ref.mode, ref.leader, ref.feedforward, ref.steer_feedback)  # fmt: skip
        if not same or not np.array_equal(c.graph.edges, ref.graph.edges):
            raise ValueError("controller: batched controllers must share graph topology, mode and leader")
    marching = ref.mode == "marching"
    trajectories = list(trajectory) if isinstance(trajectory, list | tuple) else [trajectory]
    if marching and any(tr is None for tr in trajectories):
        raise ValueError("trajectory: marching mode needs m(t)")
    if len(trajectories) not in (1, nb):
        raise ValueError(f"trajectory: got {len(trajectories)} trajectories for {nb} batch entries")

    every = round(record_dt / dt)
    if every < 1 or not math.isclose(every * dt, record_dt, rel_tol=1e-9):
        raise ValueError(f"sim.dt: the step {dt} s must divide record_dt = {record_dt} s")
    n_rec = round(duration / record_dt)
    if n_rec < 1 or not math.isclose(n_rec * record_dt, duration, rel_tol=1e-9):
        raise ValueError(f"duration: {duration} s must be a positive multiple of record_dt = {record_dt} s")
    total = n_rec * every

    laws, extensions = kernels.law_tables(controllers)  # None: the plain law, extensions compiled out
    out_state = np.empty((nb, n_rec + 1, n, 4))
    out_vu = np.empty((nb, n_rec + 1, n, 2))
    # Threads only pay for several entries; one rollout stays on the serial kernel.
    segment = kernels.rk4_segment_parallel if parallel and nb > 1 else kernels.rk4_segment

    configs = [] if network is None else (list(network) if isinstance(network, list | tuple) else [network])
    channel = None
    if configs and not is_ideal(configs):
        configs = configs * nb if len(configs) == 1 else configs
        seeds = [seed] * nb if isinstance(seed, int) else list(seed)
        channel = Channel(configs, ref.graph, seeds)
        per_exchange = round(channel.period / dt)
        if per_exchange < 1 or not math.isclose(per_exchange * dt, channel.period, rel_tol=1e-9):
            raise ValueError(f"network.period: {channel.period} s must be a multiple of sim.dt = {dt} s")
    net = None  # no channel: the law reads the neighbours' current α (see _law)
    if channel is not None:
        # The exchanges run inside the compiled segment (kernels.rk4_channel_entry), from the
        # channel's own arrays and generators: one call per segment, as without a channel.
        noise = np.zeros((nb, n, 5))  # the pose errors and the cos, sin of the heading's
        noise[..., 3] = 1.0
        net, chan = kernels.net_view(channel, noise), kernels.channel_state(channel)
        alpha_now = np.empty((nb, n, 2))
        threaded = parallel and nb > 1
        through = kernels.rk4_channel_segment_parallel if threaded else kernels.rk4_channel_segment

    table_start, table_steps = 0, -1  # the m(t), ṁ(t) tables cover steps [start, start + steps)
    m_all = md_all = np.empty((1, 0, 2))

    def advance(step: int, nsteps: int) -> None:
        nonlocal table_start, table_steps, m_all, md_all
        if step + nsteps > table_start + table_steps:
            # Half-step grid computed from the global step index, so segmenting never shifts a sample
            # time; tabulated for up to SEGMENT_STEPS steps at once, sliced for shorter segments.
            table_start, table_steps = step, min(SEGMENT_STEPS, total - step)
            t_half = (2 * step + np.arange(2 * table_steps + 1)) * (0.5 * dt)
            if marching:
                m_all = np.stack([tr.position(t_half) for tr in trajectories])
                md_all = np.stack([tr.velocity(t_half) for tr in trajectories])
            else:
                m_all = md_all = np.zeros((1, 2 * table_steps + 1, 2))
        first = 2 * (step - table_start)
        m_tab = np.ascontiguousarray(m_all[:, first : first + 2 * nsteps + 1])
        md_tab = np.ascontiguousarray(md_all[:, first : first + 2 * nsteps + 1])
        seg, traj = kernels.Segment(step, nsteps, float(dt), every), kernels.Trajectory(m_tab, md_tab)
        if channel is None:
            segment(state, seg, laws, extensions, net, traj, out_state, out_vu)
        else:
            through(state, seg, per_exchange, laws, extensions, net, chan, traj, alpha_now, out_state, out_vu)

    valid, robot, escaped = _run_segments(advance, state, out_state, out_vu, total, every, dt, progress)
    t = np.arange(n_rec + 1) * record_dt
    return KinematicResult(t=t, state=out_state, control=out_vu, valid=valid, robot=robot, escaped=escaped)


def integrate_open_loop(
    scenarios: Sequence[Scenario],
    *,
    progress: Callable[[float], None] | None = None,
    parallel: bool = True,
) -> KinematicResult:
    """Integrate the ideal open loop of B open-loop scenarios (one robot count and time grid) with
    fixed-step RK4 at ``sim.dt``: eq. (2) under each one's input table
    (:func:`carform_mj.openloop.tables`).

    The steering angle follows each target at the robot's ``max_steer_rate`` (u held over each
    step, :func:`carform_mj.carmodel.open_loop_steer_rate`), and within one step without one.

    Returns:
        A :class:`KinematicResult` (state's last column: β; ``control``: the applied (v, u)).
    """
    ref = scenarios[0]
    dt, record_dt = ref.sim.dt, ref.sim.record_dt
    every = round(record_dt / dt)
    n_rec = round(ref.duration / record_dt)
    total = n_rec * every
    state = np.ascontiguousarray(np.stack([sc.poses for sc in scenarios]), dtype=np.float64)
    nb, n = state.shape[:2]
    starts, v_tab, beta_tab = open_loop_tables([(sc.control.inputs, sc.vehicles) for sc in scenarios], dt)
    l3 = np.ascontiguousarray(np.stack([sc.vehicle_array("l3") for sc in scenarios]))
    u_max = np.ascontiguousarray(np.stack([sc.vehicle_array("max_steer_rate") for sc in scenarios]))
    out_state = np.empty((nb, n_rec + 1, n, 4))
    out_vu = np.empty((nb, n_rec + 1, n, 2))
    segment = kernels.open_loop_segment_parallel if parallel and nb > 1 else kernels.open_loop_segment
    inputs = kernels.InputTable(starts, v_tab, beta_tab, l3, u_max)

    def advance(step: int, nsteps: int) -> None:
        segment(state, kernels.Segment(step, nsteps, float(dt), every), inputs, out_state, out_vu)

    valid, robot, escaped = _run_segments(advance, state, out_state, out_vu, total, every, dt, progress)
    t = np.arange(n_rec + 1) * record_dt
    return KinematicResult(t=t, state=out_state, control=out_vu, valid=valid, robot=robot, escaped=escaped)


def _run_segments(
    advance: Callable[[int, int], None],
    state: np.ndarray,
    out_state: np.ndarray,
    out_vu: np.ndarray,
    total: int,
    every: int,
    dt: float,
    progress: Callable[[float], None] | None,
) -> tuple[np.ndarray, np.ndarray]:
    """Integrate ``total`` steps of ``dt`` in segments of at most :data:`SEGMENT_STEPS`:
    ``advance(step, nsteps)`` runs the compiled segment from global step ``step`` (recording every
    ``every`` steps into ``out_state``/``out_vu`` (B, T, ...)); after each one the recorded rows are
    checked (:func:`_check_finite`) and ``progress`` is told the time reached. Stops once every
    entry diverged; past a divergence the record is NaN. Returns ``(valid, robot, escaped)``
    (:class:`KinematicResult`)."""
    nb, n_rec = out_state.shape[0], out_state.shape[1] - 1
    valid = np.full(nb, n_rec + 1, dtype=np.int64)
    robot = np.full(nb, -1, dtype=np.int64)
    escaped = np.zeros(nb, dtype=np.int8)
    step = 0
    while True:
        nsteps = min(SEGMENT_STEPS, total - step)
        advance(step, nsteps)
        lo = -(-step // every)  # the rows this segment recorded
        hi = -(-(step + nsteps) // every) if nsteps else lo + 1
        _check_finite(out_state, out_vu, state, lo, hi, valid, robot, escaped)
        step += nsteps
        if progress is not None:
            progress(step * dt)
        if nsteps == 0:
            break
        if (valid <= n_rec).all():  # every entry diverged: nothing left worth integrating
            break
    for b in np.flatnonzero(valid <= n_rec):  # past a divergence the record is undefined
        keep = max(1, int(valid[b]))  # the initial state is kept as given (it may start outside)
        out_state[b, keep:] = np.nan
        out_vu[b, keep:] = np.nan
    return valid, robot, escaped


def _inside(state: np.ndarray) -> np.ndarray:
    """(...) bool over the last axis: |x| and |y| within the world (False where NaN)."""
    return (np.abs(state[..., :2]) <= WORLD_LIMIT).all(axis=-1)


def _check_finite(
    out_state: np.ndarray,
    out_vu: np.ndarray,
    state: np.ndarray,
    lo: int,
    hi: int,
    valid: np.ndarray,
    robot: np.ndarray,
    escaped: np.ndarray,
) -> None:
    """Mark, in ``valid``, ``robot`` (−1: not yet diverged) and ``escaped``, the entries whose rows
    ``lo:hi`` or current state are not finite, or outside the world."""
    finite = np.isfinite(out_state[:, lo:hi]).all(axis=-1) & np.isfinite(out_vu[:, lo:hi]).all(axis=-1)
    rows = finite & _inside(out_state[:, lo:hi])
    now_finite = np.isfinite(state).all(axis=-1)  # (B, N): the state after the segment, recorded next
    now = now_finite & _inside(state)
    for b in np.flatnonzero((robot < 0) & ~(rows.all(axis=(1, 2)) & now.all(axis=1))):
        bad = np.flatnonzero(~rows[b].all(axis=1))
        if bad.size:
            valid[b] = lo + bad[0]
            robot[b] = int(np.flatnonzero(~rows[b, bad[0]])[0])
            outside = finite[b, bad[0], robot[b]]
        else:
            valid[b] = hi
            robot[b] = int(np.flatnonzero(~now[b])[0])
            outside = now_finite[b, robot[b]]
        if outside:  # escaped; and then overflowed within this segment?
            later = (~finite[b, bad[0] :]).any() if bad.size else False
            escaped[b] = 2 if later or not now_finite[b].all() else 1


def check(scenario: Scenario, prefix: str = "") -> None:
    """What this backend cannot run: nothing, every valid scenario runs on the ideal kinematics (the
    step's stability is a forcible :func:`preflight` problem, not a refusal)."""


def preflight(scenario: Scenario) -> list[str]:
    """What makes a run unsafe to start: the fixed RK4 step ``sim.dt`` beyond its stability limit
    for the law's gains (:func:`carform_mj.estimates.rk4_bound`), where the run would diverge."""
    problem = estimates.rk4_bound(scenario)
    return [] if problem is None else [problem]


def batch_key(scenario: Scenario) -> tuple[Any, ...]:
    """Scenarios with equal keys can share one :func:`simulate_batch` call: one compiled law and
    network (:func:`~carform_mj.backends.law_key`, :func:`~carform_mj.backends.network_key`) on one
    time grid (``sim.dt``, ``sim.record_dt``)."""
    return (*law_key(scenario), scenario.sim.dt, scenario.sim.record_dt, network_key(scenario))


def simulate(scenario: Scenario, *, progress: Callable[[float], None] | None = None) -> Rollout:
    """Roll ``scenario`` out on the ideal kinematics and return its :class:`~carform_mj.rollout.Rollout`.

    Args:
        scenario: the scenario.
        progress: called with the simulated time reached after each segment [s].

    Raises:
        DivergenceError: the state or an input became non-finite, with the samples recorded before.
    """
    out = _simulate([scenario], progress=progress, parallel=False)[0]
    if isinstance(out, DivergenceError):
        raise out
    return out


def simulate_batch(
    scenarios: Sequence[Scenario], *, nthread: int | None = None
) -> list[Rollout | DivergenceError]:
    """Roll many scenarios out in ONE batched kernel call; each equals :func:`simulate` bit for bit.

    Args:
        scenarios: B scenarios sharing :func:`batch_key` (graph topology, mode, leader, time grid,
            network period); gains, poses, geometry, limits and trajectories may differ.
        nthread: numba threads for the batch entries (``None``: numba's current setting; the
            result does not depend on it).

    Returns:
        One entry per scenario: its rollout, or the :class:`~carform_mj.rollout.DivergenceError`
        that stopped it (with the samples recorded before); the others run on.

    Raises:
        ValueError: for scenarios that cannot share a batch.
    """
    scenarios = list(scenarios)
    if not scenarios:
        return []
    key = batch_key(scenarios[0])
    for i, sc in enumerate(scenarios):
        if batch_key(sc) != key:
            raise ValueError(f"scenarios[{i}]: a kinematic batch needs the graph topology, mode, leader, "
                             "time grid and network period of scenarios[0]")  # fmt: skip
    with numba_threads(nthread):
        return _simulate(scenarios, progress=None, parallel=True)


def _simulate(
    scenarios: list[Scenario], *, progress: Callable[[float], None] | None, parallel: bool
) -> list[Rollout | DivergenceError]:
    ref = scenarios[0]
    if ref.control.open_loop:
        result = integrate_open_loop(scenarios, progress=progress, parallel=parallel)
    else:
        trajectories = None if ref.trajectory is None else [sc.trajectory for sc in scenarios]
        controllers = [sc.controller() for sc in scenarios]
        result = integrate(controllers, trajectories, np.stack([sc.poses for sc in scenarios]), ref.duration,
                           dt=ref.sim.dt, record_dt=ref.sim.record_dt, progress=progress, parallel=parallel,
                           network=[sc.network for sc in scenarios],
                           seed=[sc.seed for sc in scenarios])  # fmt: skip
    out: list[Rollout | DivergenceError] = []
    for b, sc in enumerate(scenarios):
        keep = max(1, int(result.valid[b]))  # the first sample is the initial state: always kept
        state = result.state[b, :keep]
        pose = state.copy()
        pose[..., 3] = sat(state[..., 3], sc.vehicle_array("steer_limit"))
        rollout = make_rollout(sc, result.t[:keep], pose, state[..., 3].copy(), result.control[b, :keep])
        if result.diverged[b]:
            at = result.t[min(int(result.valid[b]), len(result.t) - 1)]
            who, escaped = int(result.robot[b]) + 1, 0 if result.escaped is None else int(result.escaped[b])
            world = f"left the world (|x| or |y| beyond {WORLD_LIMIT:g} m, docs/scenarios.md, Limits)"
            what = {
                0: f"the state or inputs of robot {who} became non-finite",
                1: f"robot {who} {world}",
                2: f"the state or inputs of robot {who} {world}, then became non-finite",
            }[escaped]
            message = (
                f"kinematic: {what} (the closed loop diverged) by t = {at:.3f} s; the record up to "
                f"t = {result.t[keep - 1]:.3f} s is kept (lower control.k, shorten sim.dt, or set "
                "vehicle limits)"
            )
            out.append(DivergenceError(message, rollout))
        else:
            out.append(rollout)
    return out
