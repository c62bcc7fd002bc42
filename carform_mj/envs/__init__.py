"""dm_control composer environments of the project's cars: ``formation`` and ``marching``.

>>> from carform_mj import envs
>>> env = envs.load("marching", random_state=0)
>>> policy = envs.PaperController(env)
>>> time_step = env.reset()
>>> while not time_step.last():
...     time_step = env.step(policy(time_step))

``vector_env(task, num_envs)`` steps many environments of a task on one ``mujoco.batch.Batch``
(a gymnasium ``VectorEnv``, bit for bit the single environments). See ``docs/envs.md`` for the
default tasks, observations, actions, reward, termination, the gymnasium and PettingZoo adapters
(optional extra ``gym``) and rendering.
"""

from __future__ import annotations

import inspect
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

# dm_control picks its GL backend when first imported and defaults to GLFW, which needs a display:
# without one, choose EGL (headless) unless the user chose a backend already.
if not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
    os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np
from dm_control import composer

from carform_mj import scenario as scenario_mod
from carform_mj.envs.actuation import InputLayer
from carform_mj.envs.arena import CarformArena
from carform_mj.envs.defaults import VARIANTS, default_scenario
from carform_mj.envs.environment import CarformEnvironment
from carform_mj.envs.policy import PaperController
from carform_mj.envs.robot import CarLikeRobot, CarLikeRobotObservables
from carform_mj.envs.tasks import ACTION_MODES, Formation, Marching
from carform_mj.scenario import Scenario

__all__ = [
    "ACTION_MODES",
    "TASKS",
    "VARIANTS",
    "CarLikeRobot",
    "CarLikeRobotObservables",
    "CarformArena",
    "CarformEnvironment",
    "Formation",
    "InputLayer",
    "Marching",
    "PaperController",
    "gym_env",
    "load",
    "parallel_env",
    "vector_env",
]

_TASK_CLASSES = {"formation": Formation, "marching": Marching}
TASKS: tuple[str, ...] = tuple(_TASK_CLASSES)
"""Names accepted by :func:`load`."""


# composer.Environment arguments that load() passes through, with its own defaults. legacy_step is
# not among them: the observables read site positions that only legacy stepping keeps current.
_ENV_DEFAULTS: dict[str, Any] = {
    "raise_exception_on_physics_error": False,
    "strip_singleton_obs_buffer_dim": True,
    "recompile_mjcf_every_episode": False,
    "max_reset_attempts": 1,
    "fixed_initial_state": False,
}
_TASK_KEYS = tuple(
    name for name in inspect.signature(Formation.__init__).parameters if name not in ("self", "scenario")
)


def load(
    task_name: str,
    *,
    scenario: str | Path | Scenario | None = None,
    num_robots: int | None = None,
    random_state: int | np.random.RandomState | None = None,
    **overrides: Any,
) -> composer.Environment:
    """A ``composer.Environment`` of the task ``task_name`` (one of :data:`TASKS`), like ``suite.load``.

    Args:
        task_name: ``"formation"`` or ``"marching"``, or a variant of :data:`VARIANTS`
            (``"paper_sim2"``: the paper's Sim 2 exactly, without noise).
        scenario: a scenario name or path (``carform_mj.scenario.load``) or a :class:`Scenario`,
            whose ``control.mode`` must be the task's; ``None`` for the task's default
            (``defaults.py``: ``marching_near_slots`` / ``formation_ring_6``, or a generated
            scenario of ``num_robots`` robots).
        num_robots: robots of the default scenario; with a given scenario it must match it.
        random_state: seed or ``RandomState`` of the initial-state noise (same seed, same episodes).
        **overrides: task options (``time_limit``, ``action_mode``, ``reward_scale``,
            ``position_noise``, ``heading_noise``, ``steer_noise``, ``steer_rate_bound``, ``markers``,
            ``terminate_on_collision``, ``sensing_radius``, ``sensed_robots``, ``success_error``:
            :class:`carform_mj.envs.tasks._CarformTask`) and ``composer.Environment`` options
            (``raise_exception_on_physics_error``, default ``False``: a MuJoCo warning -- a diverging
            or invalid state -- ends the episode with reward 0 and discount 0 and the next step
            resets, logged as a warning; ``True`` raises ``dm_control.rl.control.PhysicsError``
            instead; also ``strip_singleton_obs_buffer_dim`` (default ``True``),
            ``recompile_mjcf_every_episode`` (default ``False``), ``max_reset_attempts``,
            ``fixed_initial_state``).

    Raises:
        ValueError: for an unknown task, a scenario of the other mode, or mismatched num_robots.
        TypeError: for an unknown override.
    """
    if task_name in VARIANTS:
        task_name, variant_scenario, options = VARIANTS[task_name]
        scenario = variant_scenario if scenario is None else scenario
        overrides = {**options, **overrides}
    if task_name not in _TASK_CLASSES:
        raise ValueError(
            f"task_name: {task_name!r} is not known; use one of {TASKS} or a variant {tuple(VARIANTS)}"
        )
    unknown = sorted(set(overrides) - set(_TASK_KEYS) - set(_ENV_DEFAULTS))
    if unknown:
        raise TypeError(
            f"load: unknown option(s) {', '.join(unknown)}; task options: {', '.join(_TASK_KEYS)}; "
            f"environment options: {', '.join(_ENV_DEFAULTS)}"
        )
    if scenario is None:
        sc = default_scenario(task_name, num_robots)
    else:
        sc = scenario if isinstance(scenario, Scenario) else scenario_mod.load(scenario)
        if num_robots is not None and num_robots != sc.num_robots:
            raise ValueError(f"num_robots: {num_robots} differs from the scenario's {sc.num_robots} robots")
    task = _TASK_CLASSES[task_name](sc, **{k: v for k, v in overrides.items() if k in _TASK_KEYS})
    env_kwargs = {**_ENV_DEFAULTS, **{k: v for k, v in overrides.items() if k in _ENV_DEFAULTS}}
    return CarformEnvironment(task, random_state=random_state, legacy_step=True, **env_kwargs)


def gym_env(task_name: str, *, render_mode: str | None = None, render_kwargs: dict | None = None, **kwargs):
    """A gymnasium ``Env`` of :func:`load` through shimmy's ``DmControlCompatibilityV0``.

    Needs the optional extra ``gym`` (``pip install 'carform-mj[gym]'``). Observations are a
    ``Dict`` space of the dm_env observations, actions a ``Box``; a collision is ``terminated``, the
    time limit ``truncated``. ``render_mode="rgb_array"`` renders with ``physics.render``
    (``render_kwargs``: ``width``, ``height``, ``camera_id``).
    """
    try:
        from shimmy import DmControlCompatibilityV0
    except ImportError as err:  # pragma: no cover - depends on the installed extra
        raise ImportError("gym_env needs the optional extra: pip install 'carform-mj[gym]'") from err
    return DmControlCompatibilityV0(
        load(task_name, **kwargs), render_mode=render_mode, render_kwargs=render_kwargs
    )


def parallel_env(task_name: str, *, render_mode: str | None = None, **kwargs):
    """A PettingZoo ``ParallelEnv`` of :func:`load`: one agent per robot (``car0`` ...).

    Needs the optional extra ``gym``. See :class:`carform_mj.envs.multiagent.CarformParallelEnv`.
    """
    from carform_mj.envs.multiagent import CarformParallelEnv

    return CarformParallelEnv(load(task_name, **kwargs), render_mode=render_mode)


def _on_mujoco(env, num_envs: int, random_state, options: dict[str, Any]):
    """The CPU vector environment (:class:`carform_mj.envs.vector.CarformVectorEnv`)."""
    from carform_mj.envs.vector import CarformVectorEnv

    return CarformVectorEnv(env, num_envs, random_state=random_state, **options)


def _on_warp(env, num_envs: int, random_state, options: dict[str, Any]):
    """The device vector environment (:class:`carform_mj.envs.warp_vector.WarpVectorEnv`)."""
    from carform_mj import mjwarp

    mjwarp.require("vector_env: ", instead="mujoco")
    from carform_mj.envs.warp_vector import WarpVectorEnv

    return WarpVectorEnv(env, num_envs, random_state=random_state, **options)


# Each vector backend: what makes it, and the options only it takes.
_VECTOR = {"mujoco": (_on_mujoco, ("nthread",)), "warp": (_on_warp, ("device", "array"))}


def vector_env(
    task_name: str,
    num_envs: int,
    *,
    scenario: str | Path | Scenario | None = None,
    random_state: int | Sequence[int] | None = None,
    backend: str = "mujoco",
    nthread: int | None = None,
    device: str | None = None,
    array: str | None = None,
    **overrides: Any,
):
    """A ``gymnasium.vector.VectorEnv`` of ``num_envs`` environments of a task.

    Needs the optional extra ``gym``. ``backend="mujoco"`` steps them on one MuJoCo batch
    (:class:`carform_mj.envs.vector.CarformVectorEnv`): environment i equals :func:`gym_env` of the
    same arguments reset with seed ``random_state + i`` (or ``random_state[i]``) and stepped with the
    same actions, bit for bit. ``backend="warp"`` (the extra ``warp``) steps them as the worlds of
    one MuJoCo Warp model on a GPU or warp's CPU device, with the observations, rewards and resets on
    the device (:class:`carform_mj.envs.warp_vector.WarpVectorEnv`, docs/warp.md): float32, the same
    episode starts. ``reset(seed=s)`` reseeds environment i with ``s + i``. Autoreset: gymnasium 1.x
    ``NEXT_STEP``.

    Args:
        task_name, scenario, **overrides: as :func:`load` (task and environment options).
        num_envs: B.
        random_state: ``None``, a seed s (environment i gets s + i) or one seed per environment.
        backend: one of :data:`VECTOR_BACKENDS`, ``"mujoco"`` or ``"warp"``.
        nthread: ``backend="mujoco"``: the MuJoCo batch's threads (``None`` or 0: every CPU).
        device: ``backend="warp"``: the warp device (``None``: warp's current one).
        array: ``backend="warp"``: what the outputs are, ``"warp"`` (``None``), ``"torch"``,
            ``"jax"`` (without a copy) or ``"numpy"``.

    Raises:
        ValueError: for an unknown ``backend``, an option the backend does not take, or ``"warp"``
            without its extra (naming it).
    """
    if backend not in _VECTOR:
        raise ValueError(f"backend: {backend!r} is not known; use one of {VECTOR_BACKENDS}")
    make, takes = _VECTOR[backend]
    given = {"nthread": nthread, "device": device, "array": array}
    for name, value in given.items():
        if value is not None and name not in takes:
            owner = next(b for b, (_, names) in _VECTOR.items() if name in names)
            raise ValueError(f"{name}: only backend {owner!r} takes it (backend is {backend!r})")
    options = {name: value for name, value in given.items() if value is not None}
    env = load(task_name, scenario=scenario, random_state=0, **overrides)
    return make(env, num_envs, random_state, options)


VECTOR_BACKENDS: tuple[str, ...] = tuple(_VECTOR)
"""What :func:`vector_env` steps its environments on."""
