"""``PaperController``: the paper's decentralized law as a policy of the environments.

It acts from the observations alone, as a learned agent would, and computes each robot's action
with :func:`carform_mj.kernels.observed_law`, which runs :func:`carform_mj.kernels.control_step`, the
very control step the physics backend runs (and the numpy reference
:meth:`carform_mj.control.Controller.command` is tested against), on the law the physics backend
builds: :func:`carform_mj.mujoco_car.physical_controller` (the mechanical steering range
where a robot has no ``steer_limit``; for ``law = "saturation_aware"`` also the wheels' speed bound
and the tyres' lateral grip). Robot i's row of the law reads only robot i's pose, steering state,
α and measured speed, the α of its neighbours, -- with avoidance -- the α of the robots it senses,
and -- the leader only -- m(t), plus ṁ(t) (``control.py``: decentralized by construction). So for
each robot i the policy rebuilds, from robot i's own observations only, a view of the group in
which those quantities are what robot i observes:

* own pose ``(x, y, θ)`` + ``steering_angle`` β, ``steer_state``, ``alpha``, ``speed``;
* neighbour j's α as ``α_i + neighbour_alpha[k]`` for the k-th slot (slot order is
  ``graph.neighbours(i)``, which the policy knows like it knows the offsets and gains);
* with avoidance, every sensed robot that is not a neighbour at ``α_i + sensed_alpha[k]`` in one
  of the remaining rows; the rows left over sit far beyond any reach;
* m(t) = ``reference_position`` (the leader's own observation), ṁ(t) = ``reference_velocity``.

The N views of every environment are one compiled call, and robot i's action is row i of view i.
Up to the rounding of ``α_i + (α_j − α_i)`` (~1e-15 relative) and the order of the avoidance sum,
this is the backend's law on the true state (tested to 1e-9). With a fed-back steering angle
(``steer_feedback`` ``"internal"`` or ``"commanded"``, the saturation-aware law's default) robot i's
own α is that of its fed-back pose and its neighbours' the observed sites, where the physics backend
exchanges every robot's fed-back α.

The saturation-aware law's blocked-drive escape (:func:`carform_mj.control.blocked_escape`) keeps a
timer per car across control periods, from the car's own measured speed and command. The policy keeps
it (:attr:`PaperController.blocked`, the physics backend's kernel :func:`carform_mj.kernels.escape_robots`
updates it), so it is stateful: it forgets the timers at an episode's first time step (``__call__``),
and :meth:`PaperController.reset` or ``action(observation, first=...)`` do it for direct calls (a
vector environment's autoreset: the environments whose previous step ended their episode).
"""

from __future__ import annotations

import dataclasses

import dm_env
import numpy as np
from numpy.typing import ArrayLike

from carform_mj import control, kernels
from carform_mj.control import Avoidance
from carform_mj.mujoco_car import physical_controller

FAR = 1.0e9  # [m] where the rows of robots a car neither senses nor talks to are put
DEFAULT_AVOIDANCE = {"safety": 5.0, "gain": 40.0, "swirl": -0.6, "max_rate": 20.0}
"""The avoidance field of ``avoidance=True`` for a scenario without ``[avoidance]``: radius = the
environment's sensing radius, safety distance 5 m (a car is 4.4 m long with its envelope), the
field's gain 40 m²/s, turned by −0.6 rad (so two cars on one line pass each other), at most 20 m/s."""


class PaperController:
    """The scenario's decentralized law as a policy: ``policy(time_step) -> action``.

    Args:
        env: an environment of :func:`carform_mj.envs.load` in the ``inputs`` action mode (or the
            :func:`carform_mj.envs.vector_env` of one: then :meth:`action` takes its batched
            observations).
        controller: the law; ``None`` for the scenario's, as the physics backend builds it
            (:func:`carform_mj.mujoco_car.physical_controller`).
        law: ``None`` (the controller's), ``"paper"`` or ``"saturation_aware"`` (control.LAWS).
        avoidance: ``None`` (the controller's), ``False`` (none), ``True`` (the scenario's
            ``[avoidance]``, else :data:`DEFAULT_AVOIDANCE` with the environment's sensing radius) or
            an :class:`~carform_mj.control.Avoidance`.
        clip: clip the action to the action spec (what the environment applies); ``False``
            returns the law's output unchanged.

    Raises:
        ValueError: for a raw-action environment, a controller of another size, an unknown law, or an
            avoidance that reaches farther than the environment senses.

    Attributes:
        blocked: ``(B, N, 3)`` the saturation-aware law's blocked-drive escape state per environment
            and car (timer [s], direction, the speed along the command one period before [1/s];
            :func:`carform_mj.control.blocked_escape`), zeros at an
            episode's start; ``None`` before the first action. The paper law has none (always zeros).

    Works with ``dm_control.viewer.launch(env, policy=PaperController(env))``.
    """

    def __init__(
        self,
        env,
        controller: control.Controller | None = None,
        *,
        law: str | None = None,
        avoidance: bool | Avoidance | None = None,
        clip: bool = True,
    ) -> None:
        task = env.task
        if getattr(task, "action_mode", None) != "inputs":
            raise ValueError("PaperController: the environment must use action_mode='inputs' (v, u)")
        if task.index is None:
            env.reset()  # the model is compiled, and the robots indexed, at the first reset
        base = physical_controller(task.scenario, task.index) if controller is None else controller
        if law is not None:
            if law not in control.LAWS:
                raise ValueError(f"law: {law!r} is not known; use one of {control.LAWS}")
            if law != base.law:
                table = {**task.scenario.table["control"], "law": law}
                if law != "saturation_aware":
                    table.pop("stall_speed", None)
                base = physical_controller(task.scenario.replace(control=table), task.index)
        if avoidance is not None:
            if avoidance is True:
                scenario_avoidance = task.scenario.controller().avoidance
                avoidance = scenario_avoidance or Avoidance(radius=task.sensing_radius, **DEFAULT_AVOIDANCE)
            base = dataclasses.replace(base, avoidance=avoidance or None)
        self.controller = c = base
        n = task.num_robots
        if c.num_robots != n:
            raise ValueError(f"controller: has {c.num_robots} robots, the environment {n}")
        if c.avoidance is not None and c.avoidance.reach > task.sensing_radius:
            raise ValueError(
                f"avoidance: reaches {c.avoidance.reach} m, farther than the environment senses "
                f"({task.sensing_radius} m); load the environment with sensing_radius={c.avoidance.reach}"
            )
        self._n = n
        laws, self._extensions = kernels.law_tables([c])  # None compiles the extensions out
        self._marching = laws.marching
        # a plain tuple: observed_law runs every step, and numba's dispatcher reads a named tuple's
        # class and field names at every call (carform_mj/kernels/bundles.py)
        self._laws = tuple(laws)
        self._slots = np.ascontiguousarray(task.neighbour_slots, dtype=np.int64)
        self._speed = c.law == "saturation_aware"
        self._dt = float(task.control_timestep)
        self.blocked: np.ndarray | None = None
        spec = env.action_spec() if hasattr(env, "action_spec") else None
        if spec is None:
            bounds = np.stack(task.input_bounds, axis=1).ravel()
            self._low, self._high = -bounds, bounds
        else:
            self._low, self._high = spec.minimum.copy(), spec.maximum.copy()
        self.clip = clip

    def __call__(self, time_step: dm_env.TimeStep) -> np.ndarray:
        return self.action(time_step.observation, first=time_step.first())

    def reset(self, envs: ArrayLike | None = None) -> None:
        """Forget the escape timers: of every environment (``None``), or of the environments ``envs``
        (indices, or a ``(B,)`` boolean mask)."""
        if self.blocked is None:
            return
        if envs is None:
            self.blocked[:] = 0.0
        else:
            self.blocked[np.asarray(envs)] = 0.0

    def action(self, observation, first: bool | ArrayLike = False) -> np.ndarray:
        """The action ``(2N,)`` = ``(v_0, u_0, v_1, u_1, ...)`` for an observation dict, or ``(B, 2N)``
        for a vector environment's batched observations.

        Args:
            observation: the environment's observation dict (batched for a vector environment).
            first: this observation starts an episode (for a vector environment a ``(B,)`` mask of
                the environments that do): their escape timers are reset before the action.
        """
        first = np.asarray(first, dtype=bool)
        if first.any():
            self.reset(None if first.ndim == 0 else first)
        vu = self.inputs(observation)
        action = vu.reshape(*vu.shape[:-2], 2 * self._n)
        if self.clip:
            action = np.minimum(np.maximum(action, self._low), self._high)
        return action

    def inputs(self, observation) -> np.ndarray:
        """``(v, u)`` of the law for every robot, ``(N, 2)`` (batched: ``(B, N, 2)``), unclipped.

        One control period: with the saturation-aware law it advances the escape timers
        (:attr:`blocked`), so call it once per environment step."""
        single = np.ndim(observation["car0/pose"]) == 1
        n = self._n

        def get(key: str, *shape: int) -> np.ndarray:
            rows = [np.asarray(observation[f"car{i}/{key}"], dtype=np.float64) for i in range(n)]
            return np.ascontiguousarray(np.stack(rows, axis=-1 - len(shape)).reshape(-1, n, *shape))

        pose = np.concatenate([get("pose", 3), get("steering_angle", 1)], axis=-1)
        b = pose.shape[0]
        steer = get("steer_state", 1)[..., 0]
        alpha = get("alpha", 2)
        nbr = get("neighbour_alpha", self._slots.shape[1], 2)
        if self._extensions is not None:
            k = np.shape(observation["car0/sensed_mask"])[-1]
            sensed, mask = get("sensed_alpha", k, 2), get("sensed_mask", k)
        else:
            sensed, mask = np.zeros((b, n, 0, 2)), np.zeros((b, n, 0))
        if self._marching:
            m, m_dot = get("reference_position", 2), get("reference_velocity", 2)
        else:
            m = m_dot = np.zeros((b, n, 2))
        speed = get("speed", 1)[..., 0] if self._speed else None
        if self.blocked is None or self.blocked.shape[0] != b:
            self.blocked = np.zeros((b, n, 3))
        vu = np.empty((b, n, 2))
        observed = (pose, steer, alpha, nbr, sensed, mask, m, m_dot)  # a kernels.Observed, as a plain tuple
        kernels.observed_law(observed, self._slots, speed, self._laws, self._extensions, FAR,
                             self.blocked if self._speed else None, self._dt, vu)  # fmt: skip
        return vu[0] if single else vu
