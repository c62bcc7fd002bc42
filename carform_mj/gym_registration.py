"""gymnasium ids of the dm-control tasks: ``carform/Formation-v0`` and ``carform/Marching-v0``.

Both forms of :func:`gymnasium.make` work (docs/envs.md):

* ``gymnasium.make("carform_mj:carform/Marching-v0", **load_kwargs)``: gymnasium imports
  ``carform_mj`` and looks the id up;
* ``import carform_mj`` and later ``gymnasium.make("carform/Marching-v0", **load_kwargs)``, whether
  gymnasium was imported before or after ``carform_mj``.

``import carform_mj`` stays light: this module imports neither gymnasium nor dm_control. If
gymnasium is already loaded, :func:`register_when_imported` registers the ids at once; otherwise it
puts a finder on ``sys.meta_path`` that registers them right after ``gymnasium`` itself has been
executed, and then removes itself. (gymnasium 1.x has no plugin entry points, so nothing else runs
at its import.) Making an env imports :mod:`carform_mj.envs.gym_make`: dm_control, shimmy, the tasks.

The keyword arguments of ``gymnasium.make`` are those of :func:`carform_mj.envs.load` (``scenario``,
``num_robots``, ``random_state``, the task and environment options such as ``time_limit``) plus
``render_mode`` and ``render_kwargs`` of :func:`carform_mj.envs.gym_env`. ``gymnasium.make_vec(id,
num_envs, **kwargs)`` makes :func:`carform_mj.envs.vector_env` of the task (its own vector entry
point: ``backend="warp"`` and the other options of ``vector_env`` pass through ``kwargs``).

**Episode length.** The horizon is ``round(time_limit / control_dt)`` control steps, ``time_limit``
defaulting to the scenario's ``duration``: 40 s / 20 ms = 2000 steps for the default marching
scenario, 40 s / 20 ms = 2000 for the default formation scenario, but another for every scenario
or ``time_limit`` passed to ``make``. A registered ``max_episode_steps`` is one number for every
kwargs (it would cut a longer scenario short), so the ids register none; instead each made env
carries its own task's horizon in a ``TimeLimit`` (``env.spec.max_episode_steps``), which
truncates at the step where the task's own time limit ends the episode anyway.
"""

from __future__ import annotations

import sys
import warnings
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from collections.abc import Sequence
    from importlib.machinery import ModuleSpec
    from types import ModuleType

__all__ = ["ENV_IDS", "register_envs", "register_when_imported"]

ENV_IDS: dict[str, str] = {"carform/Formation-v0": "formation", "carform/Marching-v0": "marching"}
"""The registered gymnasium ids and the :func:`carform_mj.envs.load` task of each."""


def register_envs() -> None:
    """Put :data:`ENV_IDS` in gymnasium's registry (imports gymnasium, not dm_control); idempotent."""
    from gymnasium.envs.registration import register, registry

    for env_id, task in ENV_IDS.items():
        if env_id not in registry:  # re-registering would warn "Overriding environment"
            # Entry points as strings: the tasks (dm_control) load only when an env is made. No
            # max_episode_steps: it would be one number for every scenario (the module docstring).
            register(id=env_id, entry_point=f"carform_mj.envs.gym_make:make_{task}",
                     vector_entry_point=f"carform_mj.envs.gym_make:make_{task}_vector",
                     max_episode_steps=None)  # fmt: skip


def register_when_imported() -> None:
    """Register the ids now if gymnasium is loaded, else right after it is imported.

    ``import carform_mj`` calls it; it imports nothing itself.
    """
    if "gymnasium" in sys.modules:
        if sys.modules["gymnasium"] is not None:  # None: its import is blocked on purpose
            _register_quietly()
    elif not any(isinstance(finder, _AfterGymnasium) for finder in sys.meta_path):
        sys.meta_path.insert(0, _AfterGymnasium())


def _register_quietly() -> None:
    # A failure here must not break `import gymnasium` or `import carform_mj`: say it and go on.
    try:
        register_envs()
    except Exception as err:
        warnings.warn(
            f"carform_mj: the gymnasium ids were not registered ({type(err).__name__}: {err}); "
            "call carform_mj.gym_registration.register_envs()",
            stacklevel=2,
        )


class _AfterGymnasium:
    """A ``sys.meta_path`` finder that registers the ids once ``gymnasium`` has been executed.

    It answers only for ``gymnasium``: it asks the finders after it for the real spec and wraps that
    spec's loader, so that the module is found and executed exactly as without it.
    """

    def find_spec(
        self, fullname: str, path: Sequence[str] | None = None, target: ModuleType | None = None
    ) -> ModuleSpec | None:
        if fullname != "gymnasium":
            return None
        for finder in sys.meta_path:
            find = getattr(finder, "find_spec", None)
            if finder is self or find is None:
                continue
            spec = find(fullname, path, target)
            if spec is not None:
                break
        else:
            return None  # not installed: the import fails as it would without this finder
        if spec.loader is not None and hasattr(spec.loader, "exec_module"):
            spec.loader = _RegisteringLoader(spec.loader, self)
        return spec


class _RegisteringLoader:
    """Runs the real loader of ``gymnasium``, then :func:`register_envs`; otherwise it is that loader."""

    def __init__(self, loader: Any, finder: _AfterGymnasium) -> None:
        self._loader = loader
        self._finder = finder

    def create_module(self, spec: ModuleSpec) -> ModuleType | None:
        return self._loader.create_module(spec)

    def exec_module(self, module: ModuleType) -> None:
        # Give the module its real loader back before it runs: importlib.resources, pkgutil and
        # inspect read __loader__ / __spec__.loader.
        module.__loader__ = self._loader
        module.__spec__.loader = self._loader
        self._loader.exec_module(module)
        if self._finder in sys.meta_path:
            sys.meta_path.remove(self._finder)
        _register_quietly()

    def __getattr__(self, name: str) -> Any:
        return getattr(self._loader, name)
