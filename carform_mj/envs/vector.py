"""``CarformVectorEnv``: B environments of one task on one ``mujoco.batch.Batch``.

A ``gymnasium.vector.VectorEnv`` (optional extra ``gym``) whose environments are those of
:func:`carform_mj.envs.gym_env` stepped side by side:

* every environment steps on one persistent :class:`mujoco.batch.Batch` of the task's compiled
  composer model, all substeps of a control step in one ``Batch.rollout`` call that records each
  substep's ``qpos`` (with the slip tyre, ``[physics] tyre = "slip"``, one ``Batch.step`` per
  substep with the tyre forces before it, as the single environment's ``before_substep``); the
  car–car collision check after every substep is then that of the single environment: a
  compiled gate on the chassis envelopes' bounding spheres, and MuJoCo's own collision
  (``mj_fwdPosition``) of the recorded states the gate lets pass (rare);
* the input layer (:func:`carform_mj.kernels.env_actuate`) and the observations and rewards
  (:func:`carform_mj.kernels.env_observe`) are one compiled call each over environments × robots;
* gymnasium 1.x autoreset (``AutoresetMode.NEXT_STEP``): the step after an environment's episode
  ended resets it (its action is ignored) and returns its first observation with reward 0,
  ``terminated`` and ``truncated`` false;
* each environment has its own ``RandomState`` for the initial-state noise: ``reset(seed=s)`` seeds
  environment i with ``s + i`` (a list seeds each), as ``SyncVectorEnv`` and shimmy do; the draws
  and the placement are the single environment's (:meth:`_CarformTask.draw_poses`, ``place``);
* the spaces are the single environment's, batched (``gymnasium.vector.utils.batch_space``);
* an environment with a MuJoCo warning, or a car beyond the bounded world (the task's
  ``left_world``), ends its episode: ``terminated``, reward 0, ``info["diverged"]``;
* ``step`` checks the whole batch as the single environment checks its action
  (:func:`carform_mj.envs.actions.check_action`): exactly ``(B, action size)``, integers or floats,
  finite, the rows of environments being reset included; else a ``ValueError``.

Environment i therefore equals ``gym_env(task, ...)`` reset with ``seed = s + i`` and stepped with
the same actions, bit for bit (tested over 200 steps with resets).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import gymnasium
import mujoco
import mujoco.batch
import numpy as np
from gymnasium.vector import AutoresetMode
from gymnasium.vector.utils import batch_space
from shimmy.utils.dm_env import dm_spec2gym_space

from carform_mj import tyres
from carform_mj.envs.actions import check_action
from carform_mj.envs.actuation import InputLayer
from carform_mj.envs.tasks import MAX_PLACEMENT_TRIES

_VEL = mujoco.mjtStage.mjSTAGE_VEL
_NONE = mujoco.mjtStage.mjSTAGE_NONE


def seeded(seed: int | Sequence[int] | None, num_envs: int) -> list[np.random.RandomState]:
    """Each environment's ``RandomState``: fresh entropy (``None``), ``seed + i`` (an int), or one
    seed each (a sequence of ``num_envs``).

    Raises:
        ValueError: a sequence of another length.
    """
    if seed is None:
        return [np.random.RandomState() for _ in range(num_envs)]
    if isinstance(seed, int | np.integer) and not isinstance(seed, bool):
        return [np.random.RandomState(int(seed) + i) for i in range(num_envs)]
    seeds = list(seed)
    if len(seeds) != num_envs:
        raise ValueError(f"seed: give one seed per environment ({num_envs}), got {len(seeds)}")
    return [np.random.RandomState(int(s)) for s in seeds]


def place_episode(task, model: mujoco.MjModel, scratch: mujoco.MjData, rng: np.random.RandomState,
                  env: int) -> np.ndarray:  # fmt: skip
    """An episode's start in ``scratch`` (reset, placed, ``mj_forward``-ed): the single environment's
    draw of the initial poses from ``rng`` and its placement, redrawn while two cars touch.

    Returns:
        ``(N, 4)`` the poses placed.

    Raises:
        RuntimeError: no placement without touching cars in MAX_PLACEMENT_TRIES draws (environment ``env``).
    """
    mujoco.mj_resetData(model, scratch)
    for _ in range(MAX_PLACEMENT_TRIES):  # as composer's reset tries
        poses = task.draw_poses(rng)
        task.place(scratch.qpos, scratch.qvel, scratch.ctrl, poses)
        mujoco.mj_forward(model, scratch)
        if not task.car_contact(scratch):
            return poses
    raise RuntimeError(f"environment {env}: no placement without touching cars; reduce position_noise")


class CarformVectorEnv(gymnasium.vector.VectorEnv):
    """``num_envs`` environments of one carform task on one ``mujoco.batch.Batch``.

    Args:
        env: a single environment of the task (:func:`carform_mj.envs.load`): its task, model and
            options are the template of every environment (its own state is not used).
        num_envs: B.
        random_state: ``None`` (fresh entropy), a seed s (environment i gets ``s + i``) or one seed
            per environment.
        nthread: the batch's threads (0: every CPU).

    Attributes:
        task: the template environment's task (scenario, bounds, index, ...).
        steer_state: ``(B, N)`` the anti-windup states (inputs mode).
        collided: ``(B,)`` whether each environment's current episode had a car–car contact.
    """

    metadata: dict[str, Any] = {"autoreset_mode": AutoresetMode.NEXT_STEP}  # noqa: RUF012 - gymnasium's

    def __init__(
        self, env, num_envs: int, *, random_state: int | Sequence[int] | None = None, nthread: int = 0
    ) -> None:
        if isinstance(num_envs, bool) or not isinstance(num_envs, int) or num_envs < 1:
            raise ValueError(f"num_envs: must be an integer >= 1, got {num_envs!r}")
        self._template = env
        env.reset()  # compiles the model composer steps
        task = self.task = env.task
        physics = env.physics
        self.num_envs = b = num_envs
        self.single_observation_space = dm_spec2gym_space(env.observation_spec())
        self.single_action_space = dm_spec2gym_space(env.action_spec())
        self.observation_space = batch_space(self.single_observation_space, b)
        self.action_space = batch_space(self.single_action_space, b)
        self.render_mode = None
        self.model = model = physics.model.ptr
        self.batch = mujoco.batch.Batch(model, b, nthread=nthread, persistent=True)
        bt = self.batch
        self._qpos, self._qvel, self._ctrl = bt.bind("qpos"), bt.bind("qvel"), bt.bind("ctrl")
        self._mocap_pos = bt.bind("mocap_pos")
        self._index = ix = task.index
        phys = task.scenario.physics
        self._tyres: tyres.SlipTyres | None = None
        if phys.tyre == "slip":  # its forces before every substep, as the single env's before_substep
            stiffness, friction = [phys.tyre_stiffness] * b, [phys.friction] * b
            self._tyres = tyres.SlipTyres([model] * b, [ix] * b, stiffness, friction, phys.timestep)
            self._cfrc, self._xfrc = bt.bind("cfrc_ext"), bt.bind("xfrc_applied")
        self._n_sub = round(task.control_timestep / task.physics_timestep)
        self._action_shape = (b, *task.action_shape)
        self._action_layout = f"a row per environment ({b}), each {task.action_layout}"
        self._inputs = task.action_mode == "inputs"
        self._layer = InputLayer(
            ix,
            ks=task.scenario.control.ks,
            control_dt=task.control_timestep,
            v_max=task.input_bounds[0],
            u_max=task.input_bounds[1],
            num_envs=b,
            drive_lead=task.scenario.control.law == "saturation_aware",
            drive_slip=task.scenario.physics.tyre == "slip",
        )
        if not self._inputs:
            self._raw_low, self._raw_high = task.raw_bounds
        self._readout = task.make_readout(b)
        reference = task.arena.reference_body
        self._mocap = int(physics.bind(reference).mocapid) if reference is not None else -1
        self._scratch = mujoco.MjData(model)
        self._probe = mujoco.MjData(model)
        self._terminate = task.terminate_on_collision
        self.steps = np.zeros(b, dtype=np.int64)
        self.collided = np.zeros(b, dtype=bool)
        self._done = np.zeros(b, dtype=bool)
        self._all = np.ones(b, dtype=np.bool_)
        self._rng = seeded(random_state, b)
        self._needs_reset = True

    # -- seeding and resets ------------------------------------------------------------------------

    def _reset_envs(self, ids: np.ndarray) -> None:
        """New episodes of environments ``ids``: the single environment's draw and placement."""
        task, model, scratch = self.task, self.model, self._scratch
        self.batch.reset(ids=ids, stage=_NONE)
        for b in ids:
            poses = place_episode(task, model, scratch, self._rng[b], b)
            self._qpos[b] = scratch.qpos
            self._qvel[b] = scratch.qvel
            self._ctrl[b] = scratch.ctrl
            self._mocap_pos[b] = scratch.mocap_pos
            if self._mocap >= 0:
                self._mocap_pos[b, self._mocap, :2] = self._readout.m_tab[0]
            self._layer.reset(poses[:, 3], b)
        if self._tyres is None:
            self.batch.forward(ids=ids, stage=_VEL)
        else:  # the tyres start relaxed, with the loads of cfrc_ext (mj_forward's, as the single env)
            self._tyres.deflection[ids] = 0.0
            self.batch.forward(ids=ids)
        self.steps[ids] = 0
        self.collided[ids] = False
        self._done[ids] = False

    def reset(self, *, seed: int | Sequence[int] | None = None, options: dict | None = None):
        """Reset every environment; ``seed`` reseeds them (``s + i``, or one each)."""
        del options
        if seed is not None:
            self._rng = seeded(seed, self.num_envs)
        self._reset_envs(np.arange(self.num_envs))
        self._needs_reset = False
        self._readout.compute(self._all, self._qpos, self._qvel, self.steps)
        return self._observation(), self._info()

    # -- stepping ------------------------------------------------------------------------------------

    def step(self, actions):
        """One control step of every environment (those whose episode ended are reset instead).

        Args:
            actions: ``(B, A)`` integers or floats, finite, ``A`` the single action spec's size; out of
                bounds values are clipped. Anything else raises ``ValueError`` (``check_action``).
        """
        if self._needs_reset:
            raise RuntimeError("reset the vector environment before stepping it")
        actions = check_action(actions, self._action_shape, name="actions", layout=self._action_layout)
        restart = np.flatnonzero(self._done)
        if restart.size:
            self._reset_envs(restart)
        active = np.ones(self.num_envs, dtype=np.bool_)
        active[restart] = False
        if self._inputs:
            accel = self.task.reference_accel[np.minimum(self.steps, self.task.max_steps)]
            self._layer.actuate(active, actions, self._ctrl, self._qpos, accel, self._qvel)
        else:
            limited = np.minimum(np.maximum(actions, self._raw_low), self._raw_high)
            self._ctrl[active] = limited[active]
        diverged = np.zeros(self.num_envs, dtype=bool)
        ids = np.flatnonzero(active)
        if ids.size:
            warnings = self.batch.warning[:, :, 1]
            before = warnings.copy()
            if self._tyres is None:
                try:
                    record = self.batch.rollout(nstep=self._n_sub, record=("qpos",), ids=ids)["qpos"]
                except mujoco.batch.SimulationError as err:  # err.ids: simulation ids, not positions
                    diverged[np.asarray(err.ids)] = True
                    record = None
            else:
                ids, record = self._step_slip(active, ids, diverged)
            diverged |= (warnings > before).any(axis=1) & active
            if record is not None:
                self._check_contacts(ids, record)
            # a car beyond the bounded world ends its episode as a physics error (the single env's check)
            diverged |= self.task.left_world(self._qpos) & active
        stepped = np.ones(self.num_envs, dtype=bool)
        stepped[restart] = False
        self.steps[stepped] += 1
        if self._mocap >= 0:
            m = self._readout.m_tab[np.minimum(self.steps, self._readout.m_tab.shape[0] - 1)]
            self._mocap_pos[:, self._mocap, :2] = m
        values = self._readout.compute(self._all, self._qpos, self._qvel, self.steps)
        reward = values["reward"].copy()
        terminated = (self.collided & self._terminate) | diverged
        truncated = (self.steps >= self.task.max_steps) & ~terminated
        reward[restart] = 0.0
        reward[diverged] = 0.0
        terminated[restart] = truncated[restart] = False
        self._done = terminated | truncated
        return self._observation(), reward, terminated, truncated, self._info(diverged)

    def _step_slip(
        self, active: np.ndarray, ids: np.ndarray, diverged: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray | None]:
        """The substeps of a control step with the slip tyre: one ``Batch.step`` each, its forces
        before it. Returns the environments that stepped every substep and their recorded ``qpos``
        (len, substeps, nq); one that raises is marked in ``diverged`` and stepped no further."""
        stepping = active.copy()
        record = np.empty((self.num_envs, self._n_sub, self.model.nq))
        for k in range(self._n_sub):
            self._tyres.apply(stepping, self._qpos, self._qvel, self._cfrc, self._xfrc)
            try:
                self.batch.step(ids=ids, nstep=1)
            except mujoco.batch.SimulationError as err:
                failed = np.asarray(err.ids)  # simulation ids
                diverged[failed] = True
                stepping[failed] = False
                ids = np.flatnonzero(stepping)
                if not ids.size:
                    return ids, None
            record[ids, k] = self._qpos[ids]
        return ids, (record[ids] if ids.size else None)

    def _check_contacts(self, ids: np.ndarray, record: np.ndarray) -> None:
        """Mark the environments ``ids`` whose chassis touched after any substep (as the task's
        ``after_substep``), from the recorded states ``record`` (len(ids), substeps, nq): a compiled
        gate on the envelopes' bounding spheres, then MuJoCo's collision of the states it lets pass."""
        live = ~self.collided[ids]
        if not live.any():
            return
        flat = record.reshape(-1, record.shape[-1])
        gate = np.repeat(live, record.shape[1])
        near = np.zeros(flat.shape[0], dtype=np.bool_)
        self.task.chassis_near(flat, gate, near)
        probe = self._probe
        for row in np.flatnonzero(near):
            b = ids[row // record.shape[1]]
            if self.collided[b]:
                continue
            probe.qpos[:] = flat[row]
            mujoco.mj_fwdPosition(self.model, probe)
            if self.task.car_contact(probe):
                self.collided[b] = True

    # -- outputs -------------------------------------------------------------------------------------

    def _observation(self) -> dict[str, np.ndarray]:
        return self._readout.observation(self._layer.steer_state if self._inputs else None)

    def _info(self, diverged: np.ndarray | None = None) -> dict[str, np.ndarray]:
        errors = self._readout.values["errors"]
        info = {
            "formation_error": np.hypot(errors[..., 0], errors[..., 1]).mean(axis=1),
            "collided": self.collided.copy(),
            "robot_rewards": self._readout.values["robot_rewards"].copy(),
        }
        if diverged is not None:
            info["diverged"] = diverged.copy()
        return info

    @property
    def steer_state(self) -> np.ndarray:
        """``(B, N)`` the anti-windup steering states [rad]."""
        return self._layer.steer_state.copy()

    def close_extras(self, **kwargs: Any) -> None:
        self._template.close()
