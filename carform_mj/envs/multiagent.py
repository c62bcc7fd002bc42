"""PettingZoo ``ParallelEnv`` over a carform composer environment: one agent per robot.

Needs the optional extra ``gym`` (gymnasium, pettingzoo). Agent ``car{i}`` observes exactly the
dm_env observations whose names start with ``car{i}/`` (the prefix removed), which are the
decentralized observations of robot i, and acts with its own ``(v, u)`` (a ``Box(2)`` within
the action spec's bounds; ``action_mode="raw"`` is not supported here). Each agent's reward is
its own term ``exp(−|e_i|²/σ²)`` of the task's reward (their mean is the dm_env reward). The
episode ends for every agent at once: a collision or a physics error terminates, the time limit
truncates. A missing agent's action (e.g. not given) counts as ``(0, 0)``; a given one must be
exactly ``(2,)`` integers or floats, finite (:func:`carform_mj.envs.actions.check_action`), and an
action for an agent that does not exist is an error (``ValueError``).
"""

from __future__ import annotations

import functools
from collections.abc import Mapping
from typing import ClassVar

import dm_env
import gymnasium
import numpy as np
from pettingzoo import ParallelEnv
from shimmy.utils.dm_env import dm_spec2gym_space

from carform_mj.envs.actions import check_action

_AGENT_LAYOUT = "this robot's v [1/s], u [rad/s]"


class CarformParallelEnv(ParallelEnv):
    """One PettingZoo agent per robot of a :func:`carform_mj.envs.load` environment.

    Args:
        env: the composer environment (``action_mode="inputs"``).
        render_mode: ``None`` or ``"rgb_array"`` (``physics.render`` of the ``top`` camera).
    """

    metadata: ClassVar[dict] = {
        "name": "carform_v0",
        "render_modes": ["rgb_array"],
        "is_parallelizable": True,
    }

    def __init__(self, env, render_mode: str | None = None) -> None:
        if env.task.action_mode != "inputs":
            raise ValueError("CarformParallelEnv: the environment must use action_mode='inputs'")
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode: {render_mode!r} is not supported; use None or 'rgb_array'")
        self._env = env
        self.render_mode = render_mode
        n = env.task.num_robots
        self.possible_agents = [f"car{i}" for i in range(n)]
        self.agents: list[str] = []
        spec = env.observation_spec()
        self._keys = {
            a: [k for k in spec if k.startswith(a + "/")] for a in self.possible_agents
        }  # observation names of each agent, in the spec's order
        self._obs_spaces = {
            a: gymnasium.spaces.Dict(
                {k.removeprefix(a + "/"): dm_spec2gym_space(spec[k]) for k in self._keys[a]}
            )
            for a in self.possible_agents
        }
        action = env.action_spec()
        low, high = action.minimum.reshape(n, 2), action.maximum.reshape(n, 2)
        self._act_spaces = {
            a: gymnasium.spaces.Box(low=low[i], high=high[i], dtype=np.float64)
            for i, a in enumerate(self.possible_agents)
        }

    @property
    def dm_env(self):
        """The wrapped composer environment."""
        return self._env

    @functools.cache  # noqa: B019 - one space object per agent, as PettingZoo asks
    def observation_space(self, agent: str) -> gymnasium.spaces.Dict:
        return self._obs_spaces[agent]

    @functools.cache  # noqa: B019
    def action_space(self, agent: str) -> gymnasium.spaces.Box:
        return self._act_spaces[agent]

    def _split(self, observation) -> dict:
        return {
            a: {k.removeprefix(a + "/"): np.asarray(observation[k]) for k in self._keys[a]}
            for a in self.possible_agents
        }

    def reset(self, seed: int | None = None, options: dict | None = None):
        del options
        if seed is not None:
            self._env._random_state = np.random.RandomState(seed)  # composer keeps its RandomState there
            for a in self.possible_agents:
                self._act_spaces[a].seed(seed)
        time_step = self._env.reset()
        self.agents = list(self.possible_agents)
        return self._split(time_step.observation), {a: {} for a in self.agents}

    def step(self, actions: dict):
        if not isinstance(actions, Mapping):
            kind = type(actions).__name__
            raise ValueError(f"actions: expected a dict of agent name -> (v [1/s], u [rad/s]), got a {kind}")
        unknown = [a for a in actions if a not in self._act_spaces]
        if unknown:
            raise ValueError(
                f"actions: no agent {', '.join(map(repr, unknown))}; the agents are {self.possible_agents}"
            )
        n = len(self.possible_agents)
        action = np.zeros((n, 2))
        for i, a in enumerate(self.possible_agents):
            if a in actions:
                action[i] = check_action(actions[a], (2,), name=f"actions[{a!r}]", layout=_AGENT_LAYOUT)
        time_step = self._env.step(action.ravel())
        obs = self._split(time_step.observation)
        if time_step.step_type == dm_env.StepType.FIRST:  # the dm env reset itself
            rewards = np.zeros(n)
        else:
            rewards = self._env.task.robot_rewards if time_step.reward else np.zeros(n)
        last = time_step.last()
        terminated = last and time_step.discount == 0.0
        truncated = last and not terminated
        agents = self.agents
        out = (
            {a: obs[a] for a in agents},
            {a: float(rewards[int(a[3:])]) for a in agents},
            dict.fromkeys(agents, bool(terminated)),
            dict.fromkeys(agents, bool(truncated)),
            {a: {"collided": self._env.task.collided} for a in agents},
        )
        if last:
            self.agents = []
        return out

    def render(self):
        if self.render_mode == "rgb_array":
            return self._env.physics.render(height=480, width=640, camera_id="top")
        return None

    def close(self) -> None:
        self._env.close()
