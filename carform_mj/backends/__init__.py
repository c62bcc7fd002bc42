"""The backends: one scenario, rolled out on the ideal kinematics, the actuated model or in MuJoCo physics.

Every backend module offers the same two functions:

* ``simulate(scenario, *, progress=None) -> Rollout``: one rollout; a run stopped early raises a
  :class:`~carform_mj.rollout.RolloutError` carrying what was recorded;
* ``simulate_batch(scenarios, *, nthread=...) -> list[Rollout | RolloutError]``: many rollouts in
  one call, each bitwise equal to its single ``simulate``.

:func:`get` imports a backend by name, so that a kinematic run never imports MuJoCo.
"""

from __future__ import annotations

import contextlib
import importlib
from collections.abc import Iterator
from types import ModuleType
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from carform_mj.scenario import Scenario

BACKENDS = ("kinematic", "physics", "actuated")
"""Names accepted by :func:`get`, the CLI's ``--backend`` and the sweeps' ``backend``."""


def get(name: str) -> ModuleType:
    """The backend module ``name`` (:data:`BACKENDS`).

    Raises:
        ValueError: for an unknown name, listing the available ones.
    """
    if name not in BACKENDS:
        raise ValueError(f"backend: {name!r} is not available; use one of {BACKENDS}")
    return importlib.import_module(f"carform_mj.backends.{name}")


def batch_key(scenario: Scenario, backend: str) -> tuple[Any, ...]:
    """Scenarios with equal keys can share one ``simulate_batch`` call of ``backend``.

    Both backends batch one graph topology, mode, leader, feedforward and steering feedback on one
    time grid, with a network channel for every entry or for none (on one exchange period);
    open-loop scenarios (no law, no graph) batch with each other, whatever their input tables.
    Physics also needs one robot count and vehicle model (one world layout) and one
    ``physics.timestep`` / ``control_dt`` / ``tyre``; the kinematic backend one ``sim.dt``; the
    actuated backend one robot count and model, ``sim.dt``, ``physics.control_dt`` and ``tyre`` (its body).
    """
    c = scenario.control
    graph = None if scenario.control.open_loop else scenario.graph  # open loop: no law reads a graph
    edges = () if graph is None else tuple(map(tuple, graph.edges.tolist()))
    network = ("ideal",) if scenario.network.ideal else ("channel", scenario.network.period)
    law = (scenario.num_robots, edges, c.mode, c.leader, c.feedforward, c.steer_feedback, scenario.duration)
    if backend == "kinematic":
        return (*law, scenario.sim.dt, scenario.sim.record_dt, network)
    if backend == "actuated":  # one robot count and model (one actuator layout), on one time grid
        models = tuple(v.model for v in scenario.vehicles)
        timing = (scenario.sim.dt, scenario.sim.record_dt, scenario.physics.control_dt)
        return (*law, models, *timing, network, scenario.physics.tyre)  # the tyre: the body's state
    if backend == "physics":
        models = tuple(v.model for v in scenario.vehicles)
        phys = scenario.physics
        return (*law, models, scenario.sim.record_dt, phys.timestep, phys.control_dt, network, phys.tyre)
    raise ValueError(f"backend: {backend!r} is not available; use one of {BACKENDS}")


@contextlib.contextmanager
def numba_threads(nthread: int | None) -> Iterator[None]:
    """Run the ``with`` body on ``nthread`` numba threads (clipped to ``[1, NUMBA_NUM_THREADS]``),
    then restore the previous count; ``None`` leaves numba's setting as it is (and imports nothing)."""
    if nthread is None:
        yield
        return
    import numba

    previous = numba.get_num_threads()
    numba.set_num_threads(max(1, min(int(nthread), numba.config.NUMBA_NUM_THREADS)))
    try:
        yield
    finally:
        numba.set_num_threads(previous)
