"""The backends: one scenario, rolled out on the ideal kinematics or in MuJoCo physics.

Every backend module offers the same two functions:

* ``simulate(scenario, *, progress=None) -> Rollout``: one rollout; a run stopped early raises a
  :class:`~carform_mj.rollout.RolloutError` carrying what was recorded;
* ``simulate_batch(scenarios, *, nthread=...) -> list[Rollout | RolloutError]``: many rollouts in
  one call, each bitwise equal to its single ``simulate``.

:func:`get` imports a backend by name, so that a kinematic run never imports MuJoCo.
"""

from __future__ import annotations

import importlib
from types import ModuleType

BACKENDS = ("kinematic", "physics")
"""Names accepted by :func:`get`, the CLI's ``--backend`` and the sweeps' ``backend``."""


def get(name: str) -> ModuleType:
    """The backend module ``name`` (:data:`BACKENDS`).

    Raises:
        ValueError: for an unknown name, listing the available ones.
    """
    if name not in BACKENDS:
        raise ValueError(f"backend: {name!r} is not available; use one of {BACKENDS}")
    return importlib.import_module(f"carform_mj.backends.{name}")
