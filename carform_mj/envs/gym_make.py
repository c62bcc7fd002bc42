"""The make functions behind the gymnasium ids ``carform/Formation-v0`` and ``carform/Marching-v0``.

The ids are registered by :mod:`carform_mj.gym_registration` (light: ``import carform_mj`` does it);
``gymnasium.make`` imports this module, which needs the optional extra ``gym``, only to make an env.
Each env is :func:`carform_mj.envs.gym_env`'s shimmy ``DmControlCompatibilityV0`` in a
:class:`TaskTimeLimit` of its own task's horizon (docs/envs.md).
"""

from __future__ import annotations

from typing import Any

from carform_mj.envs import load, vector_env

try:
    from gymnasium.wrappers import TimeLimit
    from shimmy import DmControlCompatibilityV0
except ImportError as err:  # pragma: no cover - depends on the installed extra
    raise ImportError(
        "the carform gymnasium ids need the optional extra: pip install 'carform-mj[gym]'"
    ) from err

__all__ = [
    "TaskTimeLimit",
    "make_env",
    "make_formation",
    "make_formation_vector",
    "make_marching",
    "make_marching_vector",
]


class TaskTimeLimit(TimeLimit):
    """``TimeLimit`` at the task's own horizon, so that ``env.spec.max_episode_steps`` states it.

    The task ends the episode at the same step (a truncation); this wrapper only carries the number,
    which ``gymnasium.register`` cannot (it depends on the ``scenario`` and ``time_limit`` kwargs).
    ``close`` may be called again, as gymnasium requires (shimmy's raises ``ReferenceError`` then).
    """

    def __init__(self, env: DmControlCompatibilityV0, max_episode_steps: int) -> None:
        super().__init__(env, max_episode_steps)
        self._closed = False

    def close(self) -> None:
        if not self._closed:
            self._closed = True
            super().close()


def make_env(
    task_name: str, *, render_mode: str | None = None, render_kwargs: dict | None = None, **load_kwargs: Any
) -> TaskTimeLimit:
    """The gymnasium env of a task, as ``gymnasium.make`` of its id builds it.

    Args:
        task_name: ``"formation"`` or ``"marching"``.
        render_mode: ``None``, ``"rgb_array"``, ... (shimmy's ``DmControlCompatibilityV0``).
        render_kwargs: ``width``, ``height``, ``camera_id`` of ``physics.render``.
        **load_kwargs: the keyword arguments of :func:`carform_mj.envs.load` (``scenario``,
            ``num_robots``, ``random_state``, ``time_limit``, ...).

    Returns:
        ``TaskTimeLimit(DmControlCompatibilityV0(envs.load(task_name, **load_kwargs)), max_steps)``,
        ``max_steps`` the control steps of the task's time limit (``env.task.max_steps``).

    Raises:
        ValueError, TypeError: as :func:`carform_mj.envs.load`.
    """
    dm_env = load(task_name, **load_kwargs)
    env = DmControlCompatibilityV0(dm_env, render_mode=render_mode, render_kwargs=render_kwargs)
    return TaskTimeLimit(env, dm_env.task.max_steps)


def make_formation(**kwargs: Any) -> TaskTimeLimit:
    """Entry point of ``carform/Formation-v0``: :func:`make_env` of ``"formation"``."""
    return make_env("formation", **kwargs)


def make_marching(**kwargs: Any) -> TaskTimeLimit:
    """Entry point of ``carform/Marching-v0``: :func:`make_env` of ``"marching"``."""
    return make_env("marching", **kwargs)


def make_formation_vector(num_envs: int = 1, **kwargs: Any):
    """Vector entry point of ``carform/Formation-v0`` (``gymnasium.make_vec``):
    :func:`carform_mj.envs.vector_env` of ``"formation"``."""
    return vector_env("formation", num_envs, **kwargs)


def make_marching_vector(num_envs: int = 1, **kwargs: Any):
    """Vector entry point of ``carform/Marching-v0`` (``gymnasium.make_vec``):
    :func:`carform_mj.envs.vector_env` of ``"marching"``."""
    return vector_env("marching", num_envs, **kwargs)
