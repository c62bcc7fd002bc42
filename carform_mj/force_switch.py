"""The ``--force`` switch: whether the up-front refusals of work too big or unsafe to start are lifted.

It lifts every such refusal, wherever it is made: what a run would cost
(:mod:`carform_mj.estimates`, applied by :func:`carform_mj.runner.preflight`), a formation graph
with too many sensing edges (:func:`carform_mj.scenario.from_table`), a sweep with too many
rollouts (``sweep.spec`` and ``sweep.execute``) and an output folder of someone else
(:func:`carform_mj.runner.check_out`). The switch is an environment variable, so that the processes
a sweep spawns inherit it. It is a module of its own at the bottom layer because
:mod:`carform_mj.scenario` reads it and :mod:`carform_mj.estimates` imports ``scenario``, so
``estimates`` cannot hold it without an import cycle.
"""

from __future__ import annotations

import contextlib
import os
from collections.abc import Iterator

__all__ = ["FORCE_ENV", "forced", "forcing"]

FORCE_ENV = "CARFORM_FORCE"
"""Environment variable: ``1`` lifts the up-front refusals of work that is too big or unsafe to start
(``--force``); processes a sweep spawns inherit it."""


def forced() -> bool:
    """Whether the up-front refusals are lifted (``--force``, :func:`forcing`, ``CARFORM_FORCE=1``)."""
    return os.environ.get(FORCE_ENV, "") == "1"


@contextlib.contextmanager
def forcing(enabled: bool = True) -> Iterator[None]:
    """Lift (or, with ``enabled=False``, keep) the up-front refusals for the block, for this process
    and the processes it starts."""
    previous = os.environ.get(FORCE_ENV)
    os.environ[FORCE_ENV] = "1" if enabled else "0"
    try:
        yield
    finally:
        if previous is None:
            os.environ.pop(FORCE_ENV, None)
        else:
            os.environ[FORCE_ENV] = previous
