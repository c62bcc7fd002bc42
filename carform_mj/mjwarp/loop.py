"""The ``warp`` backend's loop: every world of a batch stepped, controlled and recorded on the device.

The schedule is the physics backend's (:func:`carform_mj.backends.physics.run_loop`): every
``physics.control_dt`` the control period's two kernels (:mod:`.control`) write each world's servo
targets; every timestep the slip tyre's kernel (:mod:`.tyre`) writes its forces, then
``mujoco_warp.step`` steps every world; every ``sim.record_dt`` one kernel checks each world and one
records it into a chunk of rows on the device, which is copied to the host when full. Nothing is
read back between control periods: the host only launches.

A world is stopped (its rollout ends with a :class:`~carform_mj.backends.physics.PhysicsError`) when
its state is not finite, a car leaves the bounded world, or MuJoCo Warp's overflow flags say it
dropped contacts or constraint rows or met a bad acceleration (:data:`FATAL`); it is then parked at
its start, so that a diverged world cannot fill the contact buffer that the worlds share.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import mujoco
import numpy as np
import warp as wp

from carform_mj import network
from carform_mj.backends import physics
from carform_mj.mjwarp import control, worlds
from carform_mj.scenario import WORLD_LIMIT, Scenario

_BLOCK = 1024  # control instants of m(t), ṁ(t) tabulated at once, as the physics backend
_CHUNK_BYTES = 64 << 20  # the device's recording chunk, all worlds together

# Why a world stops (WorldChecks.reason); 0: running.
RUNNING, NOT_FINITE, LEFT_WORLD, OVERFLOW = 0, 1, 2, 3
RUNNING_, NOT_FINITE_ = wp.constant(RUNNING), wp.constant(NOT_FINITE)
LEFT_WORLD_, OVERFLOW_ = wp.constant(LEFT_WORLD), wp.constant(OVERFLOW)


def fatal_overflows() -> int:
    """MuJoCo Warp's overflow bits that make a world's state untrustworthy: dropped constraint rows,
    contacts or Jacobian entries, and a bad acceleration (its solver's iteration limits are not:
    C MuJoCo does not warn about them either)."""
    from mujoco_warp._src.types import OverflowType as O

    return int(O.NEFC | O.NJMAX_NNZ | O.BROADPHASE | O.NARROWPHASE | O.CCD | O.BADQACC)


@wp.func
def world_fault(
    qpos: wp.array2d(dtype=float), qvel: wp.array2d(dtype=float), overflow: wp.array(dtype=int),
    free_qpos: wp.array(dtype=int), fatal: int, limit: float, w: int,
) -> int:  # fmt: skip
    """Why world w's state cannot go on (:data:`NOT_FINITE`, :data:`LEFT_WORLD` (a car beyond
    ``limit`` [m] in x or y), :data:`OVERFLOW` (an overflow bit of ``fatal``)), or :data:`RUNNING`."""
    why = int(RUNNING_)
    for j in range(qpos.shape[1]):
        if not wp.isfinite(qpos[w, j]):
            why = NOT_FINITE_
    for j in range(qvel.shape[1]):
        if not wp.isfinite(qvel[w, j]):
            why = NOT_FINITE_
    if why == RUNNING_:
        for i in range(free_qpos.shape[0]):
            if wp.abs(qpos[w, free_qpos[i]]) > limit or wp.abs(qpos[w, free_qpos[i] + 1]) > limit:
                why = LEFT_WORLD_
    if (overflow[w] & fatal) != 0:
        why = OVERFLOW_
    return why


@wp.kernel
def check_worlds(
    qpos: wp.array2d(dtype=float),
    qvel: wp.array2d(dtype=float),
    overflow: wp.array(dtype=int),
    free_qpos: wp.array(dtype=int),
    fatal: int,
    limit: float,
    clock: wp.array(dtype=int),
    home: wp.array2d(dtype=float),
    active: wp.array(dtype=int),
    reason: wp.array(dtype=int),
    stop_row: wp.array(dtype=int),
):
    """Stop world w (``active[w] = 0``, ``reason``, ``stop_row`` the rows recorded before) where its
    state is not finite, a car is beyond ``limit`` [m] in x or y, or an overflow bit of ``fatal`` is
    set; park a stopped world at ``home`` (its qpos) at rest. ``dim=W``."""
    w = wp.tid()
    if active[w] != 0:
        why = world_fault(qpos, qvel, overflow, free_qpos, fatal, limit, w)
        if why == RUNNING_:
            return
        active[w] = 0
        reason[w] = why
        stop_row[w] = clock[1]
    for j in range(qpos.shape[1]):
        qpos[w, j] = home[w, j]
    for j in range(qvel.shape[1]):
        qvel[w, j] = 0.0


@wp.kernel
def record(
    qpos: wp.array2d(dtype=float),
    qvel: wp.array2d(dtype=float),
    force: wp.array2d(dtype=float),
    vu: wp.array3d(dtype=float),
    held: wp.array2d(dtype=float),
    target: wp.array2d(dtype=float),
    clock: wp.array(dtype=int),
    chunk_start: wp.array(dtype=int),
    out_qpos: wp.array3d(dtype=float),
    out_qvel: wp.array3d(dtype=float),
    out_force: wp.array3d(dtype=float),
    out_control: wp.array4d(dtype=float),
    out_held: wp.array3d(dtype=float),
    out_target: wp.array3d(dtype=float),
    out_contacts: wp.array2d(dtype=int),
):
    """Row ``clock[1] - chunk_start[0]`` of the chunk: world w's state, actuator forces and
    commands (the physics backend's :class:`~carform_mj.backends.physics.Recorder` sample);
    its car–car contact count is zeroed for :func:`count_car_contacts`. ``dim=W``."""
    w = wp.tid()
    r = clock[1] - chunk_start[0]
    for j in range(qpos.shape[1]):
        out_qpos[r, w, j] = qpos[w, j]
    for j in range(qvel.shape[1]):
        out_qvel[r, w, j] = qvel[w, j]
    for j in range(force.shape[1]):
        out_force[r, w, j] = force[w, j]
    for i in range(vu.shape[1]):
        out_control[r, w, i, 0] = vu[w, i, 0]
        out_control[r, w, i, 1] = vu[w, i, 1]
        out_held[r, w, i] = held[w, i]
        out_target[r, w, i] = target[w, i]
    out_contacts[r, w] = 0


@wp.kernel
def count_car_contacts(
    nacon: wp.array(dtype=int),
    geom: wp.array(dtype=wp.vec2i),
    worldid: wp.array(dtype=int),
    chassis_robot: wp.array(dtype=int),
    clock: wp.array(dtype=int),
    chunk_start: wp.array(dtype=int),
    out_contacts: wp.array2d(dtype=int),
):
    """Add each chassis–chassis contact between two different cars (a crash) to its world's count
    in the chunk's row (:func:`carform_mj.kernels.contact_forces`'s count). ``dim=naconmax``."""
    c = wp.tid()
    if c >= nacon[0]:
        return
    a = chassis_robot[geom[c][0]]
    b = chassis_robot[geom[c][1]]
    if a >= 0 and b >= 0 and a != b:
        wp.atomic_add(out_contacts, clock[1] - chunk_start[0], worldid[c], 1)


@wp.kernel
def next_row(clock: wp.array(dtype=int)):
    """``clock[1] += 1``: the next recorded row. ``dim=1``."""
    clock[1] = clock[1] + 1


class Chunks:
    """The loop's chunks of device work, by kind: ``(controls, records, nstep)``.

    On a CUDA device each kind is captured once as a CUDA graph (``wp.ScopedCapture``) and replayed
    (``wp.capture_launch``): a chunk's dozens of MuJoCo Warp kernels then cost one launch, where
    launching them one by one from Python would bound the speed. What changes between chunks is in
    device arrays (the clock, the trajectory tables, the recording chunk's start), so the graphs
    stay valid. On the CPU there are no graphs and the work is launched directly.
    """

    def __init__(self, device: wp.context.Device, work: Callable[[bool, bool, int], None]) -> None:
        self.work = work
        self.graphs: dict[tuple[bool, bool, int], object] | None = {} if device.is_cuda else None
        self.device = device

    def __call__(self, controls: bool, records: bool, nstep: int) -> None:
        if self.graphs is None:
            self.work(controls, records, nstep)
            return
        key = (controls, records, nstep)
        if key not in self.graphs:
            with wp.ScopedCapture(device=self.device) as capture:
                self.work(controls, records, nstep)
            self.graphs[key] = capture.graph
        wp.capture_launch(self.graphs[key])


def run(models: Sequence[mujoco.MjModel], scenarios: Sequence[Scenario],
        progress: Callable[[float], None] | None = None) -> list:  # fmt: skip
    """The rollouts of ``scenarios`` (one world each, on the C ``models`` of one layout, each with its
    start fields) stepped together on warp's current device: one entry per scenario, its
    :class:`~carform_mj.rollout.Rollout` or the :class:`~carform_mj.backends.physics.PhysicsError`
    that stopped it. ``progress`` is called with the simulated time reached, every ~500 samples."""
    import mujoco_warp as mjw

    device = wp.get_device()
    ref = scenarios[0]
    sim_cfg, phys = ref.sim, ref.physics
    nworld = len(models)
    plant, controllers, slip = physics.batch_plant(models, scenarios)
    n = plant.index.num_robots

    m = worlds.put_models(models)
    nconmax, njmax = worlds.buffer_sizes(models[0], n)
    d = mjw.make_data(models[0], nworld=nworld, nconmax=nconmax, njmax=njmax)
    home_qpos, home_ctrl = worlds.start_state(models)
    d.qpos.assign(home_qpos.astype(np.float32))
    d.ctrl.assign(home_ctrl.astype(np.float32))
    mjw.forward(m, d)  # the loads (cfrc_ext) of the first tyre step, and the contacts of the first sample

    # A non-ideal [network]: the C loop's channel, whose generators the device's draws come from.
    channel, per_exchange = network.batch_channel([sc.network for sc in scenarios], controllers[0].graph,
                                                  [sc.seed for sc in scenarios], phys.control_dt)  # fmt: skip
    net = None
    if channel is not None:
        from carform_mj.mjwarp.network import DeviceChannel

        net = DeviceChannel(channel, n, per_exchange, phys.control_dt, _BLOCK, device)
    law = control.DeviceControl(plant, [sc.poses[:, 3] for sc in scenarios], phys.control_dt, device,
                                rows=_BLOCK, network=net)  # fmt: skip
    clock = law.clock
    free_qpos = law.arrays["free_qpos"]
    active = law.arrays["active"]
    held, target, vu = law.held, law.target, law.vu

    tyres = None
    if slip is not None:
        from carform_mj.mjwarp.tyre import DeviceTyres

        tyres = DeviceTyres(slip, device=str(device))

    per_record = round(sim_cfg.record_dt / phys.timestep)
    per_control = round(phys.control_dt / phys.timestep)
    n_rec = round(ref.duration / sim_cfg.record_dt)
    total = n_rec * per_record
    recorder = physics.Recorder(models[0], plant, n_rec + 1, normal_forces=False)
    # The device's chunk of recorded rows: a whole number of rows, at most _CHUNK_BYTES.
    row_bytes = 4 * nworld * (models[0].nq + models[0].nv + models[0].nu + 4 * n + 1)
    rows = int(max(1, min(n_rec + 1, _CHUNK_BYTES // row_bytes)))
    chunk = {
        "qpos": wp.zeros((rows, nworld, models[0].nq), dtype=float, device=device),
        "qvel": wp.zeros((rows, nworld, models[0].nv), dtype=float, device=device),
        "force": wp.zeros((rows, nworld, models[0].nu), dtype=float, device=device),
        "control": wp.zeros((rows, nworld, n, 2), dtype=float, device=device),
        "held": wp.zeros((rows, nworld, n), dtype=float, device=device),
        "target": wp.zeros((rows, nworld, n), dtype=float, device=device),
        "contacts": wp.zeros((rows, nworld), dtype=int, device=device),
    }
    chunk_start = wp.zeros(1, dtype=int, device=device)
    chassis_robot = control.int_array(recorder.chassis_robot, device)
    reason = wp.zeros(nworld, dtype=int, device=device)
    stop_row = wp.full(nworld, -1, dtype=int, device=device)
    home = control.float_array(home_qpos, device)

    def flush(upto: int) -> None:
        """Copy the chunk's rows ``[start, upto)`` to the recorder (float64)."""
        start = recorder.rows
        count = upto - start
        if count <= 0:
            return
        host = {k: v.numpy()[:count] for k, v in chunk.items()}
        sl = slice(start, upto)
        recorder.qpos[sl], recorder.qvel[sl], recorder.force[sl] = host["qpos"], host["qvel"], host["force"]
        recorder.control[sl], recorder.steer_state[sl] = host["control"], host["held"]
        recorder.steer_target[sl], recorder.car_contacts[sl] = host["target"], host["contacts"]
        recorder.rows = upto
        chunk_start.assign(np.array([upto], dtype=np.int32))

    checks = [d.qpos, d.qvel, d.overflow, free_qpos, fatal_overflows(), float(WORLD_LIMIT), clock, home,
              active, reason, stop_row]  # fmt: skip

    def device_chunk(controls: bool, records: bool, nstep: int) -> None:
        """One chunk's launches: the control period, the sample, then ``nstep`` steps and the checks."""
        if controls:
            law.launch(d.qpos, d.qvel, d.ctrl)
        if records:
            wp.launch(record, dim=nworld, inputs=[d.qpos, d.qvel, d.actuator_force, vu, held, target, clock,
                                                  chunk_start, *chunk.values()])  # fmt: skip
            wp.launch(count_car_contacts, dim=d.naconmax, inputs=[d.nacon, d.contact.geom, d.contact.worldid,
                                                                  chassis_robot, clock, chunk_start,
                                                                  chunk["contacts"]])  # fmt: skip
            wp.launch(next_row, dim=1, inputs=[clock])
        for _ in range(nstep):
            if tyres is not None:
                tyres.launch(d.qpos, d.qvel, d.cfrc_ext, d.xfrc_applied)
            mjw.step(m, d)
        if nstep:
            wp.launch(check_worlds, dim=nworld, inputs=checks)

    launch = Chunks(device, device_chunk)
    trajectories = [sc.trajectory for sc in scenarios]
    k0 = -_BLOCK
    step = 0
    recorded = 0
    while True:
        controls, records = step % per_control == 0, step % per_record == 0
        if controls and step // per_control >= k0 + _BLOCK:  # m(t), ṁ(t) at the next block of instants
            k0 = step // per_control
            if trajectories[0] is not None:
                t_block = np.arange(k0, k0 + _BLOCK) * phys.control_dt
                tabs = [tr.sample(t_block) for tr in trajectories]
                law.m_tab.assign(np.stack([a for a, _ in tabs]).astype(np.float32))
                law.md_tab.assign(np.stack([b for _, b in tabs]).astype(np.float32))
            if net is not None:  # the channel's draws of the block's exchanges
                net.tabulate(k0)
            clock.assign(np.array([0, recorded], dtype=np.int32))
        if records and recorded - recorder.rows == rows:
            flush(recorded)
        nxt = step
        if step < total:
            nxt = min((step // per_control + 1) * per_control, (step // per_record + 1) * per_record, total)
        launch(controls, records, nxt - step)
        if records:
            recorded += 1
            if progress is not None and recorded % 500 == 0:
                progress(step * phys.timestep)
        if step == total:
            break
        step = nxt
    flush(recorded)
    if progress is not None:
        progress(ref.duration)
    return _results(
        scenarios, recorder, sim_cfg.record_dt, reason.numpy(), stop_row.numpy(), d.overflow.numpy()
    )


def _results(scenarios: Sequence[Scenario], recorder: physics.Recorder, record_dt: float, reason: np.ndarray,
             stop_row: np.ndarray, overflow: np.ndarray) -> list:  # fmt: skip
    """Each world's rollout, or the error that stopped it (with the rows recorded before)."""
    from mujoco_warp._src.types import OverflowType

    out = []
    for b, sc in enumerate(scenarios):
        if reason[b] == RUNNING:
            out.append(recorder.rollout(sc, record_dt, b))
            continue
        recorder.rows_of[b] = stop_row[b]
        t = stop_row[b] * record_dt
        if reason[b] == NOT_FINITE:
            why = "its state became non-finite (the simulation diverged)"
        elif reason[b] == LEFT_WORLD:
            why = f"a robot left the world (|x| or |y| beyond {WORLD_LIMIT:g} m, docs/scenarios.md, Limits)"
        else:
            flags = [
                f.name
                for f in OverflowType
                if f.name and f.value and overflow[b] & f.value & fatal_overflows()
            ]
            why = (f"MuJoCo Warp raised {', '.join(flags)} (its contact or constraint buffers, or a bad "
                   "acceleration); the state was not trusted past this point")  # fmt: skip
        message = f"warp: world {b} stopped by t = {t:.3f} s: {why}"
        out.append(physics.PhysicsError(message, recorder.rollout(sc, record_dt, b)))
    return out
