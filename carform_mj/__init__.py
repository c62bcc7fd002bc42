"""carform-mj: decentralized formation and marching control of car-like robots in MuJoCo.

The Python front door (docs/api.md)::

    import carform_mj

    sc = carform_mj.load("paper_marching", duration=5)       # a scenario by name, path or table
    rollout = carform_mj.simulate(sc, backend="physics")     # a Rollout: arrays in SI units
    carform_mj.save_run(rollout, "renders/x", scenario=sc, backend="physics")

:func:`load`, :func:`simulate`, :func:`simulate_batch`, :func:`compare`, :func:`save_run`,
:class:`Rollout`, :class:`RolloutError`, :class:`Scenario` and :class:`Comparison` live in
:mod:`carform_mj.api`, which is imported on first use of one of them (a module ``__getattr__``), so
that ``import carform_mj`` imports neither numpy, numba, MuJoCo nor matplotlib.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

from carform_mj import gym_registration as _gym_registration
from carform_mj.version import __version__ as __version__

if TYPE_CHECKING:  # the names as type checkers and editors see them; at run time, __getattr__ below
    from carform_mj.api import (
        Comparison,
        Rollout,
        RolloutError,
        Scenario,
        compare,
        load,
        save_run,
        simulate,
        simulate_batch,
    )

__all__ = [
    "Comparison",
    "Rollout",
    "RolloutError",
    "Scenario",
    "compare",
    "load",
    "save_run",
    "simulate",
    "simulate_batch",
]

# The gymnasium ids carform/Formation-v0 and carform/Marching-v0 (docs/envs.md): registered now if
# gymnasium is loaded, else as soon as it is; imports neither gymnasium nor dm_control.
_gym_registration.register_when_imported()


def __getattr__(name: str) -> Any:
    """A public name of :mod:`carform_mj.api`, imported on first use and kept (PEP 562)."""
    if name in __all__:
        value = getattr(importlib.import_module("carform_mj.api"), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted({*globals(), *__all__})
