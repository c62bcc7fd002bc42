"""The backends: one scenario, rolled out on the ideal kinematics, the actuated model or in MuJoCo physics.

A backend is one module, ``carform_mj.backends.NAME``, that implements :class:`Backend`:

* ``NAME``: its name (the CLI's ``--backend``, the sweeps' ``backend``);
* ``MUJOCO_CARS``: whether it drives the MuJoCo cars (stepped in MuJoCo, or modelled from their
  compiled MJCF), whose own limits then bind;
* ``PACKAGES``: the distributions whose versions a result of it records (MuJoCo's, MuJoCo Warp's);
* ``COST``: its part of the cost model (:class:`carform_mj.estimates.Cost`: time per step, memory
  per recorded sample) that estimates a run and sizes a sweep's chunks;
* ``check(scenario, prefix="")``: what it cannot run, as a ``ValueError`` that starts with
  ``prefix`` and the key;
* ``preflight(scenario) -> list[str]``: what it can run but makes a run unsafe to start (the
  kinematic RK4 step beyond its stability limit, chassis overlapping at t = 0 in physics), one
  message each, refused unless forced;
* ``batch_key(scenario)``: scenarios with equal keys can share one ``simulate_batch`` call;
* ``simulate(scenario, *, progress=None) -> Rollout``: one rollout; a run stopped early raises a
  :class:`~carform_mj.rollout.RolloutError` carrying what was recorded;
* ``simulate_batch(scenarios, *, nthread=None) -> list[Rollout | RolloutError]``: many rollouts in
  one call, each bitwise equal to its single ``simulate``.

:data:`BACKENDS` is the registry: a new backend is its module and its name there, nothing else here
names a backend. What differs between backends is a member above, never a branch on a name
elsewhere (:func:`carform_mj.runner.preflight`, :func:`carform_mj.runner.versions`, the sweeps,
the estimates, the feasibility and input warnings read the members; ``tests/test_backends.py``
checks every registered backend and that no module outside the backends and the command line
branches on a name). :func:`get` imports a backend by name, so that a kinematic run never imports
MuJoCo. :func:`law_key` and :func:`network_key` are the parts of every batch key, and
:func:`numba_threads` the thread guard of the compiled backends' ``simulate_batch``.
"""

from __future__ import annotations

import contextlib
import importlib
from collections.abc import Callable, Iterator, Sequence
from typing import TYPE_CHECKING, Any, Protocol, cast, runtime_checkable

if TYPE_CHECKING:
    from carform_mj.estimates import Cost
    from carform_mj.rollout import Rollout, RolloutError
    from carform_mj.scenario import Scenario

BACKENDS = ("kinematic", "physics", "actuated", "warp")
"""Names accepted by :func:`get`, the CLI's ``--backend`` and the sweeps' ``backend``: the registry,
each the module ``carform_mj.backends.NAME``."""


@runtime_checkable
class Backend(Protocol):
    """What every backend module offers (module-level names; :func:`get` returns the module)."""

    NAME: str
    """The backend's name in :data:`BACKENDS`."""
    MUJOCO_CARS: bool
    """Whether it drives the MuJoCo cars (stepped in MuJoCo, or modelled from their compiled MJCF):
    then their own limits bind where the scenario sets none (mechanical steering stop, wheel speed,
    motors and tyres: :func:`carform_mj.feasibility.feasibility`,
    :func:`carform_mj.scenario.input_warnings`) and the law runs every ``physics.control_dt``."""
    PACKAGES: tuple[str, ...]
    """The distributions (beyond Python, numpy and numba) whose versions are part of a result's
    provenance (:func:`carform_mj.runner.versions`): ``"mujoco"`` where the backend drives the MuJoCo
    cars, and the engine that steps them."""
    COST: Cost
    """Its part of the cost model of :func:`carform_mj.estimates.estimate` (time per step, memory
    per recorded sample)."""

    def check(self, scenario: Scenario, prefix: str = "") -> None:
        """Raise what this backend cannot run at all, as a ``ValueError`` whose message starts with
        ``prefix`` (``"scenarios[i]."`` in a batch) and the key."""

    def preflight(self, scenario: Scenario) -> list[str]:
        """What makes a run of ``scenario`` on this backend unsafe to start, one message each
        (naming the key and the fix), though the backend can run it (:meth:`check`): refused unless
        forced (:func:`carform_mj.runner.preflight`, which adds the run's estimated cost)."""

    def batch_key(self, scenario: Scenario) -> tuple[Any, ...]:
        """Scenarios with equal keys can share one :meth:`simulate_batch` call (hashable)."""

    def simulate(self, scenario: Scenario, *, progress: Callable[[float], None] | None = None) -> Rollout:
        """One rollout; ``progress`` is called with the simulated time reached [s].

        Raises:
            RolloutError: the run stopped early, carrying what it recorded.
            ValueError: for a scenario this backend cannot run (:meth:`check`).
        """

    def simulate_batch(
        self, scenarios: Sequence[Scenario], *, nthread: int | None = None
    ) -> Sequence[Rollout | RolloutError]:
        """A list with one entry per scenario: its rollout, bitwise equal to its :meth:`simulate`
        at any ``nthread``, or the :class:`~carform_mj.rollout.RolloutError` that stopped it (the
        others run on). ``None``: the backend's default thread count.

        Raises:
            ValueError: for scenarios that cannot share a batch (:meth:`batch_key`), or that this
                backend cannot run.
        """


def get(name: str) -> Backend:
    """The backend module ``name`` (:data:`BACKENDS`).

    Raises:
        ValueError: for an unknown name, listing the available ones.
    """
    if name not in BACKENDS:
        raise ValueError(f"backend: {name!r} is not available; use one of {BACKENDS}")
    return cast(Backend, importlib.import_module(f"carform_mj.backends.{name}"))


def batch_key(scenario: Scenario, backend: str) -> tuple[Any, ...]:
    """Scenarios with equal keys can share one ``simulate_batch`` call of ``backend``: its module's
    ``batch_key`` (:class:`Backend`).

    Raises:
        ValueError: for an unknown backend, as :func:`get`.
    """
    return get(backend).batch_key(scenario)


def law_key(scenario: Scenario) -> tuple[Any, ...]:
    """The part of every backend's batch key that one compiled law needs: the robot count, graph
    topology, mode, leader, feedforward, steering feedback and duration. Open-loop scenarios (no
    law reads a graph) share theirs, whatever their input tables."""
    c = scenario.control
    graph = None if c.open_loop else scenario.graph
    edges = () if graph is None else tuple(map(tuple, graph.edges.tolist()))
    return (scenario.num_robots, edges, c.mode, c.leader, c.feedforward, c.steer_feedback, scenario.duration)


def network_key(scenario: Scenario) -> tuple[Any, ...]:
    """The part of every backend's batch key for the network: ideal, or a channel on one exchange
    period (a batch has a channel for every entry or for none)."""
    return ("ideal",) if scenario.network.ideal else ("channel", scenario.network.period)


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
