"""``PaperController``: the paper's decentralized law as a policy of the environments.

It acts from the observations alone, as a learned agent would, and computes each robot's action
with :class:`carform_mj.kernels.CompiledLaw`, i.e. :func:`carform_mj.kernels.control_step`, the
very control step the physics backend runs (and the numpy reference
:meth:`carform_mj.control.Controller.command` is tested against). Robot i's row of the law
reads only robot i's pose, steering state and α, the α of its neighbours
and -- the leader only -- m(t), plus ṁ(t) (``control.py``: decentralized by construction). So for
each robot i the policy rebuilds, from robot i's own observations only, a state in which those
quantities are what robot i observes:

* own pose ``(x, y, θ)`` + ``steering_angle`` β, ``steer_state``, ``alpha``;
* neighbour j's α as ``α_i + neighbour_alpha[k]`` for the k-th slot (slot order is
  ``graph.neighbours(i)``, which the policy knows like it knows the offsets and gains);
* m(t) = ``reference_position`` (the leader's own observation), ṁ(t) = ``reference_velocity``;

every other robot's row is filled with robot i's own values (finite, and unread by row i). The N
rebuilt states are one batch of the compiled law, and robot i's action is row i of batch entry i.
Up to the rounding of ``α_i + (α_j − α_i)`` (~1e-15 relative) this is ``command`` on the true
state (tested).

With ``steer_feedback = "internal"`` the law's own α is that of the fed-back pose (eq. 6 with the
anti-windup state), as in the physics backend, but the neighbours' α are the measured ones (the
observation), where the physics backend uses every robot's internal α.
"""

from __future__ import annotations

import dm_env
import numpy as np

from carform_mj import control, kinematics
from carform_mj.kernels import CompiledLaw


class PaperController:
    """The scenario's decentralized law as a policy: ``policy(time_step) -> action``.

    Args:
        env: an environment of :func:`carform_mj.envs.load` in the ``inputs`` action mode.
        controller: the law; ``None`` for ``env.task.scenario.controller()`` (the CLI's, with the
            scenario's gains, limits, feedforward and steering feedback).
        clip: clip the action to the action spec (what the environment applies); ``False``
            returns ``command``'s output unchanged.

    Works with ``dm_control.viewer.launch(env, policy=PaperController(env))``.
    """

    def __init__(self, env, controller: control.Controller | None = None, *, clip: bool = True) -> None:
        task = env.task
        if getattr(task, "action_mode", None) != "inputs":
            raise ValueError("PaperController: the environment must use action_mode='inputs' (v, u)")
        self.controller = task.scenario.controller() if controller is None else controller
        n = task.num_robots
        if self.controller.num_robots != n:
            raise ValueError(f"controller: has {self.controller.num_robots} robots, the environment {n}")
        if self.controller.avoidance is not None:
            # The observations hold the graph neighbours' α only; the field and the CBF filter need
            # every robot a car senses, which the rebuilt local states below do not have.
            raise ValueError(
                "controller: has [avoidance], which needs the α of every sensed robot; the "
                "observations carry the graph neighbours' only. Pass "
                "controller=dataclasses.replace(scenario.controller(), avoidance=None)"
            )
        self._n = n
        self._law = CompiledLaw(self.controller, batch=n)  # entry b: robot b's view of the group
        self._slots = task.neighbours
        self._marching = self.controller.mode == "marching"
        spec = env.action_spec()
        self._low, self._high = spec.minimum.copy(), spec.maximum.copy()
        self.clip = clip

    def __call__(self, time_step: dm_env.TimeStep) -> np.ndarray:
        return self.action(time_step.observation)

    def action(self, observation) -> np.ndarray:
        """The action ``(2N,)`` = ``(v_0, u_0, v_1, u_1, ...)`` for an observation dict."""
        v, u = self.inputs(observation)
        action = np.stack([v, u], axis=1).ravel()
        if self.clip:
            action = np.minimum(np.maximum(action, self._low), self._high)
        return action

    def inputs(self, observation) -> tuple[np.ndarray, np.ndarray]:
        """``(v, u)``, each ``(N,)``, of the law for every robot, unclipped by the action spec."""
        n = self._n
        pose, steer, alpha, m, m_dot = self._own(observation)
        # Batch entry b is robot b's local view: every row holds robot b's own values, and the
        # rows of its neighbours their α as robot b observes them.
        b_pose = np.broadcast_to(pose[:, None, :], (n, n, 4)).copy()
        b_steer = np.broadcast_to(steer[:, None], (n, n)).copy()
        own_alpha = alpha
        if self.controller.steer_feedback != "physical":
            own_alpha = kinematics.alpha(self.controller.feedback_pose(pose, steer), self.controller.l3,
                                         self.controller.e)  # fmt: skip
        b_alpha = np.broadcast_to(own_alpha[:, None, :], (n, n, 2)).copy()
        for b in range(n):
            nbr = self._slots[b]
            rel = np.asarray(observation[f"car{b}/neighbour_alpha"], dtype=np.float64)[: len(nbr)]
            b_alpha[b, nbr] = alpha[b] + rel
        vu = self._law.command(b_pose, b_steer, m, m_dot, b_alpha)
        diag = np.arange(n)
        return vu[diag, diag, 0], vu[diag, diag, 1]

    def _own(self, observation):
        n = self._n

        def get(key: str, size: int) -> np.ndarray:
            return np.stack([np.asarray(observation[f"car{i}/{key}"], dtype=np.float64).reshape(size)
                             for i in range(n)])  # fmt: skip

        pose = np.concatenate([get("pose", 3), get("steering_angle", 1)], axis=1)
        steer = get("steer_state", 1)[:, 0]
        alpha = get("alpha", 2)
        if self._marching:
            m, m_dot = get("reference_position", 2), get("reference_velocity", 2)
        else:
            m = m_dot = np.zeros((n, 2))
        return pose, steer, alpha, m, m_dot
