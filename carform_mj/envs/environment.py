"""``CarformEnvironment``: the composer environment of the carform tasks, with a lean step.

``composer.Environment.step`` runs, per physics substep, every entity's hooks, a context manager
that checks MuJoCo's warnings, and an update of every observable; with ~15 observables per robot
that Python work cost twice the MuJoCo steps it surrounds. The tasks of :mod:`carform_mj.envs`
need none of it between substeps: their robots and arena have no step hooks, and their
observations are read once per control step in one compiled call
(:class:`carform_mj.envs.readout.Readout`). So :meth:`CarformEnvironment.step` does, per control
step:

1. ``task.before_step`` (the check of the action, :func:`carform_mj.envs.actions.check_action`,
   then the input layer: one compiled call);
2. ``task.substeps``: per substep (with the slip tyre, first its forces), ``mj_step2`` then
   ``mj_step1`` (exactly ``Physics.step`` with ``legacy_step``, so the kinematics of the current
   state stay in ``data``), then the task's collision check (a compiled gate on the chassis'
   distances, then ``data.contact`` only when two cars are near) and a check of MuJoCo's warning
   counters: what the task's ``before_substep`` and ``after_substep`` hooks do, in one compiled
   call per substep; after the last one, that every car is within the bounded world (its free
   joint's |x| and |y| at most :data:`carform_mj.scenario.WORLD_LIMIT`, ``task.left_world``);
3. ``task.after_step`` (the read-out), the reward, discount and termination.

Resets are composer's own (``initialize_episode``; the observation comes from the same read-out),
and so are the specs. The step that resets after a ``LAST`` ignores its action, as dm_env says, but
checks it all the same. A MuJoCo warning during a substep is a ``PhysicsError`` as in composer: with
``raise_exception_on_physics_error=False`` the step is ``LAST`` with reward 0 and discount 0 (logged),
else it raises. So does a car that left the bounded world (a runaway state, finite long before it
overflows: the backends stop a run there as diverged), with a message naming the car.
"""

from __future__ import annotations

import dm_env
from absl import logging
from dm_control import composer
from dm_control.rl import control


class CarformEnvironment(composer.Environment):
    """A ``composer.Environment`` of a :mod:`carform_mj.envs` task (see the module docstring)."""

    def __init__(self, task, *args, **kwargs) -> None:
        super().__init__(task, *args, **kwargs)
        task.set_observation_keys(list(self.observation_spec()))

    def reset(self) -> dm_env.TimeStep:
        time_step = super().reset()
        return time_step._replace(observation=self._task.observation())

    def step(self, action) -> dm_env.TimeStep:
        if self._reset_next_step:  # the action is ignored, but it must still be one (tasks.check_action)
            self._task.check_action(action)
            self._reset_next_step = False
            return self.reset()
        task, physics = self._task, self._physics
        task.before_step(physics, action, self._random_state)
        invalid = task.substeps(physics, self._n_sub_steps)  # the hooks' work, fused (tasks.py)
        diverged = None if invalid is None else control.PhysicsError(invalid)
        if diverged is not None and self._raise_exception_on_physics_error:
            raise diverged
        task.after_step(physics, self._random_state)
        obs = task.observation()
        if diverged is not None:
            logging.warning(diverged)
            self._reset_next_step = True
            return dm_env.TimeStep(dm_env.StepType.LAST, 0.0, 0.0, obs)
        reward = task.get_reward(physics)
        discount = task.get_discount(physics)
        if task.should_terminate_episode(physics) or physics.time() >= self._time_limit:
            self._reset_next_step = True
            return dm_env.TimeStep(dm_env.StepType.LAST, reward, discount, obs)
        return dm_env.TimeStep(dm_env.StepType.MID, reward, discount, obs)
