"""``WarpVectorEnv``: B environments of one task as the B worlds of one MuJoCo Warp model.

The device twin of :class:`carform_mj.envs.vector.CarformVectorEnv` (a
``gymnasium.vector.VectorEnv``, autoreset ``NEXT_STEP``): a control step is a fixed sequence of
device launches, and nothing is read back between steps.

One step, every environment at once:

1. the actions (``(B, A)``, copied into the environment's device buffer) pass the input layer
   (:mod:`.warp_inputs`: the bounds, the anti-windup state (19) and the servo targets, or the raw
   actuator targets within their ranges); an environment with a non-finite action does not apply
   it, and its episode ends as ``diverged``;
2. the control period's substeps: the slip tyre's kernel (:mod:`carform_mj.mjwarp.tyre`),
   ``mujoco_warp.step``, then one kernel that marks a car–car chassis contact (``collided``) and
   one that stops a world whose state is not finite, that left the bounded world
   (:data:`carform_mj.scenario.WORLD_LIMIT`), or whose overflow flags say it dropped contacts or
   constraint rows (``diverged``; the world is parked at its episode's start, so that it cannot
   fill the contact buffer the worlds share). The contacts that a step computes are those of the
   state it starts from, so after the last substep ``mujoco_warp.kinematics`` and ``collision``
   give those of the state reached: every state of the period is checked once, as in the CPU
   environment;
3. the environments whose episode had ended are reset from their start pool (below) instead, their
   step's stepping discarded;
4. the observations, rewards and flags (:mod:`.warp_readout`), into the environment's device arrays.

**Resets on the device.** Each environment has a ring of :data:`POOL` episode starts on the device,
drawn on the host by the CPU environment's own draw and placement
(:func:`carform_mj.envs.vector.place_episode`, the initial-state noise of environment i's
``RandomState``) with their ``mj_forward`` loads. A reset is a copy from the ring. Every
:data:`REFILL` steps the host reads how many starts each environment used (its only read-back) and
draws their replacements. Environment i therefore starts its episodes where the CPU vector
environment of the same seed starts them.

**Outputs** are the environment's own device arrays, overwritten by the next step (copy what you
keep): ``array="warp"`` returns them as ``warp.array``; ``"torch"`` and ``"jax"`` hand them off
without a copy (DLPack, ``warp.to_torch``, ``warp.to_jax``); ``"numpy"`` copies them to the host.
The observation is one flat ``(B, D)`` float32 array in the single environment's key order;
:attr:`WarpVectorEnv.observation_layout` gives each key's columns and shape.

On a CUDA device the step's launches are captured once as a CUDA graph and replayed.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import gymnasium
import mujoco
import numpy as np
import warp as wp
from gymnasium.vector import AutoresetMode
from shimmy.utils.dm_env import dm_spec2gym_space

from carform_mj import mjwarp
from carform_mj.envs.actions import check_action
from carform_mj.envs.actuation import InputLayer
from carform_mj.envs.vector import place_episode, seeded
from carform_mj.envs.warp_inputs import DeviceInputs, clip_raw
from carform_mj.envs.warp_readout import DeviceReadout
from carform_mj.mjwarp import control, loop, worlds
from carform_mj.mjwarp.loop import RUNNING_, world_fault
from carform_mj.scenario import WORLD_LIMIT

POOL = 4
"""Episode starts held on the device per environment."""
REFILL = 2 * POOL
"""Steps between two refills of the start pools: an episode lasts at least one step and its reset
takes another, so no environment uses more than :data:`POOL` starts in that many steps."""

ARRAY_TYPES = ("warp", "torch", "jax", "numpy")
"""What :class:`WarpVectorEnv` returns its outputs as."""


@wp.kernel
def prepare(
    done: wp.array(dtype=int),
    actions: wp.array2d(dtype=float),
    steps: wp.array(dtype=int),
    accel_tab: wp.array(dtype=float),
    active: wp.array(dtype=int),
    restart: wp.array(dtype=int),
    diverged: wp.array(dtype=int),
    ref_accel: wp.array(dtype=float),
):
    """Environment b's step: reset instead (its episode ended), or step, unless an action is not
    finite (then ``diverged``); the reference's speed change at its step. ``dim=B``."""
    b = wp.tid()
    restart[b] = done[b]
    diverged[b] = 0
    active[b] = 1 - done[b]
    if done[b] == 0:
        for j in range(actions.shape[1]):
            if not wp.isfinite(actions[b, j]):
                diverged[b] = 1
                active[b] = 0
    ref_accel[b] = accel_tab[wp.min(steps[b], accel_tab.shape[0] - 1)]


@wp.kernel
def car_contacts(
    nacon: wp.array(dtype=int),
    geom: wp.array(dtype=wp.vec2i),
    worldid: wp.array(dtype=int),
    chassis_robot: wp.array(dtype=int),
    active: wp.array(dtype=int),
    collided: wp.array(dtype=int),
):
    """``collided[w] = 1`` for a contact between the chassis of two different cars in an active
    world (:meth:`carform_mj.envs.tasks._CarformTask.car_contact`). ``dim=naconmax``."""
    c = wp.tid()
    if c >= nacon[0]:
        return
    w = worldid[c]
    if active[w] == 0:
        return
    a = chassis_robot[geom[c][0]]
    r = chassis_robot[geom[c][1]]
    if a >= 0 and r >= 0 and a != r:
        collided[w] = 1


@wp.kernel
def check(
    qpos: wp.array2d(dtype=float),
    qvel: wp.array2d(dtype=float),
    overflow: wp.array(dtype=int),
    free_qpos: wp.array(dtype=int),
    fatal: int,
    limit: float,
    start_qpos: wp.array2d(dtype=float),
    active: wp.array(dtype=int),
    diverged: wp.array(dtype=int),
):
    """Stop an active world (``diverged``, ``active = 0``) whose state is not finite, with a car
    beyond ``limit`` [m] in x or y, or with an overflow bit of ``fatal``; park a stopped world at
    its episode's start, at rest. ``dim=B``."""
    w = wp.tid()
    if active[w] != 0:
        if world_fault(qpos, qvel, overflow, free_qpos, fatal, limit, w) == RUNNING_:
            return
        active[w] = 0
        diverged[w] = 1
    if diverged[w] != 0:
        for j in range(qpos.shape[1]):
            qpos[w, j] = start_qpos[w, j]
        for j in range(qvel.shape[1]):
            qvel[w, j] = 0.0


@wp.kernel
def reset_worlds(
    restart: wp.array(dtype=int),
    pool_qpos: wp.array3d(dtype=float),
    pool_qvel: wp.array3d(dtype=float),
    pool_ctrl: wp.array3d(dtype=float),
    pool_beta: wp.array3d(dtype=float),
    pool_load: wp.array4d(dtype=float),
    used: wp.array(dtype=int),
    qpos: wp.array2d(dtype=float),
    qvel: wp.array2d(dtype=float),
    ctrl: wp.array2d(dtype=float),
    qacc_warmstart: wp.array2d(dtype=float),
    qfrc_applied: wp.array2d(dtype=float),
    xfrc_applied: wp.array2d(dtype=wp.spatial_vector),
    cfrc_ext: wp.array2d(dtype=wp.spatial_vector),
    time: wp.array(dtype=float),
    overflow: wp.array(dtype=int),
    deflection: wp.array4d(dtype=float),
    start_qpos: wp.array2d(dtype=float),
    steer_state: wp.array2d(dtype=float),
    applied: wp.array3d(dtype=float),
    steps: wp.array(dtype=int),
    collided: wp.array(dtype=int),
):
    """A new episode of each restarting world b from the next start of its ring (``used[b]`` mod
    the ring's size): its state, servo targets and (with the slip tyre, ``pool_load`` not a
    placeholder) the loads ``cfrc_ext`` of its ``mj_forward``; the solver's warm start, the applied
    forces, the tyres' deflection and the overflow flags cleared; the anti-windup state at the
    start's β. ``dim=B``."""
    b = wp.tid()
    if restart[b] == 0:
        return
    slot = used[b] % pool_qpos.shape[1]
    used[b] = used[b] + 1
    for j in range(qpos.shape[1]):
        qpos[b, j] = pool_qpos[b, slot, j]
        start_qpos[b, j] = pool_qpos[b, slot, j]
    for j in range(qvel.shape[1]):
        qvel[b, j] = pool_qvel[b, slot, j]
        qacc_warmstart[b, j] = 0.0
        qfrc_applied[b, j] = 0.0
    for j in range(ctrl.shape[1]):
        ctrl[b, j] = pool_ctrl[b, slot, j]
    zero = wp.spatial_vector(0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
    for k in range(xfrc_applied.shape[1]):
        xfrc_applied[b, k] = zero
    if pool_load.shape[0] == qpos.shape[0]:
        for k in range(cfrc_ext.shape[1]):
            cfrc_ext[b, k] = wp.spatial_vector(
                pool_load[b, slot, k, 0],
                pool_load[b, slot, k, 1],
                pool_load[b, slot, k, 2],
                pool_load[b, slot, k, 3],
                pool_load[b, slot, k, 4],
                pool_load[b, slot, k, 5],
            )
    if deflection.shape[0] == qpos.shape[0]:
        for i in range(deflection.shape[1]):
            for w in range(deflection.shape[2]):
                deflection[b, i, w, 0] = 0.0
                deflection[b, i, w, 1] = 0.0
    for i in range(steer_state.shape[1]):
        steer_state[b, i] = pool_beta[b, slot, i]
        applied[b, i, 0] = 0.0
        applied[b, i, 1] = 0.0
    time[b] = 0.0
    overflow[b] = 0
    steps[b] = 0
    collided[b] = 0


@wp.kernel
def advance(
    restart: wp.array(dtype=int),
    m_tab: wp.array2d(dtype=float),
    mocap: int,
    steps: wp.array(dtype=int),
    mocap_pos: wp.array2d(dtype=wp.vec3),
):
    """One more control step of each world that stepped; the reference marker (mocap body
    ``mocap``, −1: none) at m(t) of its step. ``dim=B``."""
    b = wp.tid()
    if restart[b] == 0:
        steps[b] = steps[b] + 1
    if mocap >= 0:
        row = wp.min(steps[b], m_tab.shape[0] - 1)
        p = mocap_pos[b, mocap]
        mocap_pos[b, mocap] = wp.vec3(m_tab[row, 0], m_tab[row, 1], p[2])


@wp.kernel
def finish(
    restart: wp.array(dtype=int),
    diverged: wp.array(dtype=int),
    collided: wp.array(dtype=int),
    steps: wp.array(dtype=int),
    terminate: int,
    max_steps: int,
    reward: wp.array(dtype=float),
    done: wp.array(dtype=int),
    terminated: wp.array(dtype=wp.bool),
    truncated: wp.array(dtype=wp.bool),
    collided_out: wp.array(dtype=wp.bool),
    diverged_out: wp.array(dtype=wp.bool),
):
    """The step's flags: ``terminated`` (a crash where the task ends on one, or diverged),
    ``truncated`` (the time limit), reward 0 where the world reset or diverged. ``dim=B``."""
    b = wp.tid()
    term = diverged[b] != 0 or (terminate != 0 and collided[b] != 0)
    trunc = steps[b] >= max_steps and not term
    if restart[b] != 0:
        term = False
        trunc = False
    if restart[b] != 0 or diverged[b] != 0:
        reward[b] = 0.0
    terminated[b] = term
    truncated[b] = trunc
    collided_out[b] = collided[b] != 0
    diverged_out[b] = diverged[b] != 0
    done[b] = 0
    if term or trunc:
        done[b] = 1


class WarpVectorEnv(gymnasium.vector.VectorEnv):
    """``num_envs`` environments of one carform task as the worlds of one MuJoCo Warp model.

    Args:
        env: a single environment of the task (:func:`carform_mj.envs.load`): its task, model and
            options are the template of every environment (its own state is not used).
        num_envs: B.
        random_state: ``None`` (fresh entropy), a seed s (environment i gets ``s + i``) or one seed
            per environment: the initial-state noise, drawn as the CPU vector environment draws it.
        device: the warp device (``None``: warp's current one, the GPU where there is one).
        array: what the outputs are returned as, one of :data:`ARRAY_TYPES`.

    Attributes:
        task: the template environment's task.
        device: the warp device the worlds live on.
        observation_layout: each observation key's ``(columns, shape)`` in the flat observation.

    Raises:
        ValueError: for a ``num_envs`` below 1, an unknown ``array``, or a ``random_state`` list of
            another length.
    """

    metadata: dict[str, Any] = {"autoreset_mode": AutoresetMode.NEXT_STEP}  # noqa: RUF012 - gymnasium's

    def __init__(
        self,
        env,
        num_envs: int,
        *,
        random_state: int | Sequence[int] | None = None,
        device: str | None = None,
        array: str = "warp",
    ) -> None:
        import mujoco_warp as mjw

        if isinstance(num_envs, bool) or not isinstance(num_envs, int) or num_envs < 1:
            raise ValueError(f"num_envs: must be an integer >= 1, got {num_envs!r}")
        if array not in ARRAY_TYPES:
            raise ValueError(f"array: {array!r} is not known; use one of {ARRAY_TYPES}")
        mjwarp.quiet()
        self._array = array
        self._template = env
        env.reset()  # compiles the model composer steps
        task = self.task = env.task
        self.num_envs = b = num_envs
        self.device = dev = wp.get_device(device)
        model = self.model = env.physics.model.ptr
        ix = task.index
        n = ix.num_robots
        phys = task.scenario.physics
        self._n_sub = round(task.control_timestep / task.physics_timestep)
        self._inputs = task.action_mode == "inputs"
        self._action_shape = (b, *task.action_shape)
        self._action_layout = f"a row per environment ({b}), each {task.action_layout}"
        self._scratch = mujoco.MjData(model)
        start = mujoco.MjData(model)
        start.qpos[:] = env.physics.data.qpos
        mujoco.mj_forward(model, start)
        nconmax, njmax = worlds.buffer_sizes(model, n, start)
        with wp.ScopedDevice(dev):
            self._m = worlds.put_models([model])  # deterministic; check() reads the overflow flags
            self._d = d = mjw.make_data(model, nworld=b, nconmax=nconmax, njmax=njmax)
            for name in ("qpos", "qvel", "ctrl", "mocap_pos", "mocap_quat"):
                value = getattr(start, name)
                if value.size:
                    getattr(d, name).assign(np.tile(value, (b, *([1] * value.ndim))).astype(np.float32))
            f, i = (lambda a: control.float_array(a, dev)), (lambda a: control.int_array(a, dev))
            host_readout = task.make_readout(b)
            self._readout = DeviceReadout(host_readout, device=dev)
            layer = InputLayer(
                ix,
                ks=task.scenario.control.ks,
                control_dt=task.control_timestep,
                v_max=task.input_bounds[0],
                u_max=task.input_bounds[1],
                num_envs=b,
                drive_lead=task.scenario.control.law == "saturation_aware",
                drive_slip=phys.tyre == "slip",
            )
            self._layer = DeviceInputs(layer, b, device=dev)
            low, high = task.raw_bounds
            self._raw = (f(low), f(high))
            self._tyres = None
            if phys.tyre == "slip":
                from carform_mj import tyres
                from carform_mj.mjwarp.tyre import DeviceTyres

                slip = tyres.SlipTyres([model] * b, [ix] * b, [phys.tyre_stiffness] * b, [phys.friction] * b,
                                       phys.timestep)  # fmt: skip
                self._tyres = DeviceTyres(slip, device=str(dev))
            self._accel_tab = f(task.reference_accel)
            self._m_tab = f(host_readout.m_tab)
            self._chassis = i(task.chassis_robot)
            self._free_qpos = i(ix.free_qpos)
            zeros = lambda *shape: wp.zeros(shape, dtype=int)  # noqa: E731
            self._done, self._active = zeros(b), zeros(b)
            self._restart, self._diverged, self._collided = zeros(b), zeros(b), zeros(b)
            self.steps, self._used = zeros(b), zeros(b)
            self._ref_accel = wp.zeros(b, dtype=float)
            self._actions = wp.zeros(self._action_shape, dtype=float)
            self._start_qpos = f(np.tile(start.qpos, (b, 1)))
            self._pool = {
                "qpos": np.zeros((b, POOL, model.nq)),
                "qvel": np.zeros((b, POOL, model.nv)),
                "ctrl": np.zeros((b, POOL, model.nu)),
                "beta": np.zeros((b, POOL, n)),
                "load": np.zeros((b, POOL, model.nbody, 6) if self._tyres is not None else (1, 1, 1, 6)),
            }
            self._pool_dev = {k: f(v) for k, v in self._pool.items()}
            self._all = wp.ones(b, dtype=int)  # the read-out reads every world
            self._no_deflection = wp.zeros((1, 1, 1, 2), dtype=float)  # reset_worlds without the slip tyre
            flag = lambda: wp.zeros(b, dtype=wp.bool)  # noqa: E731
            self._terminated, self._truncated = flag(), flag()
            self._collided_out, self._diverged_out = flag(), flag()
        self._drawn = np.zeros(b, dtype=np.int64)
        self._since_refill = 0
        reference = task.arena.reference_body
        self._mocap = int(env.physics.bind(reference).mocapid) if reference is not None else -1
        self._terminate = int(task.terminate_on_collision)
        self._graph = None
        self._rng = seeded(random_state, b)
        self._needs_reset = True

        self.observation_layout = self._readout.layout
        d_obs = self._readout.size
        self.single_observation_space = gymnasium.spaces.Box(-np.inf, np.inf, (d_obs,), np.float32)
        self.observation_space = gymnasium.spaces.Box(-np.inf, np.inf, (b, d_obs), np.float32)
        single = dm_spec2gym_space(env.action_spec())  # the CPU environment's bounds, in float32
        self.single_action_space = gymnasium.spaces.Box(single.low.astype(np.float32),
                                                        single.high.astype(np.float32))  # fmt: skip
        self.action_space = gymnasium.vector.utils.batch_space(self.single_action_space, b)
        self.render_mode = None

    # -- seeding and the start pools -------------------------------------------------------------

    def _refill(self, used: np.ndarray) -> None:
        """Draw the starts that replace those used, so that every ring holds :data:`POOL` unused ones."""
        task, model, scratch, pool = self.task, self.model, self._scratch, self._pool
        slip = self._tyres is not None
        changed = False
        for b in np.flatnonzero(self._drawn - used < POOL):
            while self._drawn[b] - used[b] < POOL:
                poses = place_episode(task, model, scratch, self._rng[b], b)
                slot = self._drawn[b] % POOL
                pool["qpos"][b, slot] = scratch.qpos
                pool["qvel"][b, slot] = scratch.qvel
                pool["ctrl"][b, slot] = scratch.ctrl
                pool["beta"][b, slot] = poses[:, 3]
                if slip:
                    pool["load"][b, slot] = scratch.cfrc_ext
                self._drawn[b] += 1
                changed = True
        if changed:
            for key, value in pool.items():
                self._pool_dev[key].assign(value.astype(np.float32))

    # -- the device step ---------------------------------------------------------------------------

    def _launch_step(self) -> None:
        """The launches of one step (module docstring): captured once as a CUDA graph on a GPU."""
        import mujoco_warp as mjw

        m, d, b = self._m, self._d, self.num_envs
        wp.launch(prepare, dim=b, inputs=[self._done, self._actions, self.steps, self._accel_tab,
                                          self._active, self._restart, self._diverged,
                                          self._ref_accel])  # fmt: skip
        if self._inputs:
            self._layer.launch(self._active, self._actions, d.ctrl, d.qpos, d.qvel, self._ref_accel)
        else:
            raw = [self._active, self._actions, *self._raw, d.ctrl]
            wp.launch(clip_raw, dim=self._action_shape, inputs=raw)
        contacts = [d.nacon, d.contact.geom, d.contact.worldid, self._chassis, self._active, self._collided]
        checks = [d.qpos, d.qvel, d.overflow, self._free_qpos, loop.fatal_overflows(), float(WORLD_LIMIT),
                  self._start_qpos, self._active, self._diverged]  # fmt: skip
        for k in range(self._n_sub):
            if self._tyres is not None:
                self._tyres.launch(d.qpos, d.qvel, d.cfrc_ext, d.xfrc_applied)
            mjw.step(m, d)
            if k:  # the contacts of the state this substep started from (the last one's, below)
                wp.launch(car_contacts, dim=d.naconmax, inputs=contacts)
            wp.launch(check, dim=b, inputs=checks)
        mjw.kinematics(m, d)
        mjw.collision(m, d)
        wp.launch(car_contacts, dim=d.naconmax, inputs=contacts)
        self._launch_reset()
        self._launch_outputs()

    def _launch_reset(self) -> None:
        d, p = self._d, self._pool_dev
        deflection = self._tyres.deflection if self._tyres is not None else self._no_deflection
        wp.launch(reset_worlds, dim=self.num_envs,
                  inputs=[self._restart, p["qpos"], p["qvel"], p["ctrl"], p["beta"], p["load"], self._used,
                          d.qpos, d.qvel, d.ctrl, d.qacc_warmstart, d.qfrc_applied, d.xfrc_applied,
                          d.cfrc_ext, d.time, d.overflow, deflection, self._start_qpos,
                          self._layer.steer_state, self._layer.applied, self.steps,
                          self._collided])  # fmt: skip

    def _launch_outputs(self) -> None:
        d, b, r = self._d, self.num_envs, self._readout
        wp.launch(advance, dim=b, inputs=[self._restart, self._m_tab, self._mocap, self.steps, d.mocap_pos])
        r.launch(self._all, d.qpos, d.qvel, self.steps, self._layer.steer_state)
        wp.launch(finish, dim=b, inputs=[self._restart, self._diverged, self._collided, self.steps,
                                         self._terminate, int(self.task.max_steps), r.reward, self._done,
                                         self._terminated, self._truncated, self._collided_out,
                                         self._diverged_out])  # fmt: skip

    # -- gymnasium's API -----------------------------------------------------------------------------

    def reset(self, *, seed: int | Sequence[int] | None = None, options: dict | None = None):
        """Reset every environment; ``seed`` reseeds them (``s + i``, or one each)."""
        del options
        if seed is not None or self._needs_reset:
            if seed is not None:
                self._rng = seeded(seed, self.num_envs)
            self._drawn[:] = 0
            with wp.ScopedDevice(self.device):
                self._used.zero_()
            self._refill(np.zeros(self.num_envs, dtype=np.int64))
        with wp.ScopedDevice(self.device):
            self._restart.fill_(1)
            self._launch_reset()
            self._launch_outputs()
            # the first observation: every world restarted, nothing terminated
            self._done.zero_()
        self._needs_reset = False
        self._since_refill = 0
        self._refill(self._used.numpy())
        return self._output(self._readout.obs), self._info(with_diverged=False)

    def step(self, actions):
        """One control step of every environment (those whose episode ended are reset instead).

        Args:
            actions: ``(B, A)``: a numpy array (checked as the CPU environment checks it: a
                ``ValueError`` for a wrong shape or a non-finite entry), or a device array (a
                ``warp.array``, or a torch or JAX array via DLPack) of that shape, not checked on the
                host: an environment with a non-finite entry ends its episode as ``diverged``.
                Out-of-bounds values are clipped.

        Returns:
            ``(observation (B, D), reward (B,), terminated (B,), truncated (B,), info)``, the
            environment's arrays (overwritten by the next step), as ``array`` chose. ``info``:
            ``formation_error`` (B,) [m], ``collided``, ``diverged`` (B,) and ``robot_rewards`` (B, N).
        """
        if self._needs_reset:
            raise RuntimeError("reset the vector environment before stepping it")
        self._take_actions(actions)
        with wp.ScopedDevice(self.device):
            if self.device.is_cuda:
                if self._graph is None:
                    with wp.ScopedCapture(device=self.device) as capture:
                        self._launch_step()
                    self._graph = capture.graph
                wp.capture_launch(self._graph)
            else:
                self._launch_step()
        self._since_refill += 1
        if self._since_refill >= REFILL:
            self._refill(self._used.numpy())
            self._since_refill = 0
        r = self._readout
        out = self._output
        return (out(r.obs), out(r.reward), out(self._terminated), out(self._truncated), self._info())

    def _take_actions(self, actions) -> None:
        """Copy ``actions`` into the step's device buffer (``(B, A)`` float32)."""
        if isinstance(actions, wp.array):
            source = actions
        elif hasattr(actions, "__dlpack__") and not isinstance(actions, np.ndarray):
            source = wp.from_dlpack(actions)
        else:
            checked = check_action(actions, self._action_shape, name="actions", layout=self._action_layout)
            self._actions.assign(checked.astype(np.float32))
            return
        if tuple(source.shape) != self._action_shape:
            raise ValueError(f"actions: shape {tuple(source.shape)}, expected {self._action_shape} "
                             f"({self._action_layout})")  # fmt: skip
        if source.dtype != wp.float32:
            raise ValueError(f"actions: dtype {source.dtype.__name__}, expected float32 on the device")
        wp.copy(self._actions, source)

    def _output(self, a: wp.array):
        if self._array == "warp":
            return a
        if self._array == "numpy":
            return a.numpy().copy()
        if self._array == "torch":
            return wp.to_torch(a)
        return wp.to_jax(a)

    def _info(self, with_diverged: bool = True) -> dict[str, Any]:
        out, r = self._output, self._readout
        info = {
            "formation_error": out(r.formation_error),
            "collided": out(self._collided_out),
            "robot_rewards": out(r.robot_rewards),
        }
        if with_diverged:
            info["diverged"] = out(self._diverged_out)
        return info

    @property
    def steer_state(self) -> np.ndarray:
        """``(B, N)`` the anti-windup steering states [rad] (a host copy)."""
        return self._layer.steer_state.numpy().astype(np.float64)

    def close_extras(self, **kwargs: Any) -> None:
        self._template.close()
