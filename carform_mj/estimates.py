"""What a valid scenario is expected to cost, and whether the kinematic backend's RK4 step is stable for it.

:func:`estimate` gives one run's peak memory and time from a cost model measured on one core
(docs/outputs.md; the simulation's part is the backend's :class:`Cost`, its ``COST``), and
:meth:`Estimate.refusal` the message that refuses a run beyond :data:`MAX_RUN_SECONDS` or
:data:`MAX_RUN_MEMORY_FRACTION` of the machine's memory (:func:`machine_memory`); :func:`rk4_bound`
says when the closed loop's gains and ``sim.dt`` leave RK4's stability region (the kinematic
backend's ``preflight``). :func:`carform_mj.runner.preflight` refuses such runs unless forced, a
sweep sizes its chunks' memory with the same estimate, and the out-of-memory messages name the key
it blames (:func:`carform_mj.runner.out_of_memory`). The scenario's own limits (what a file may
ask for at all) are validated on load, in :mod:`carform_mj.scenario`.
"""

from __future__ import annotations

import functools
import os
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from carform_mj.validation import format_bytes

if TYPE_CHECKING:
    from carform_mj.scenario import Scenario

MAX_RUN_SECONDS = 3600.0
"""[s] estimated simulation and metrics time of one run above which it is refused unless forced."""
MAX_RUN_MEMORY_FRACTION = 0.5
"""Estimated peak memory of one run, as a fraction of the machine's RAM (8 GB where unknown), above
which it is refused unless forced."""
# The metrics' part of :func:`estimate`'s cost model (measured on one core, docs/outputs.md): per
# robot pair and recorded sample; each backend's simulation part is its Cost.
_PAIR_SECONDS = 4e-9


def _time(seconds: float) -> str:
    if seconds >= 3600:
        return f"{seconds / 3600:.1f} h"
    if seconds >= 60:
        return f"{seconds / 60:.0f} min"
    return f"{seconds:.1f} s"


def machine_memory() -> float:
    """[B] the machine's physical memory (8 GB where the platform does not say)."""
    try:
        return float(os.sysconf("SC_PHYS_PAGES") * os.sysconf("SC_PAGE_SIZE"))
    except (ValueError, OSError, AttributeError):
        return 8e9


@dataclass(frozen=True)
class Cost:
    """A backend's part of :func:`estimate`'s cost model (its ``COST``, measured on one core,
    docs/outputs.md): the simulation's time per step and the memory per recorded sample, in a run
    and in a batch."""

    backend: str
    """The backend's name, as the estimate's messages say it."""
    step: str
    """The scenario key of the step the simulation's time counts, e.g. ``"sim.dt"``."""
    step_seconds: float
    """[s] per step and robot (and per edge of the law's graph, where :attr:`edges`)."""
    edges: bool
    """Whether each edge of the law's graph costs a robot's time per step (the kinematic RK4
    evaluates the law, which sums over the edges, in every stage)."""
    sample_bytes: int
    """[B] held per robot and recorded sample at a run's peak (state, inputs, rollout arrays, metrics)."""
    batch_bytes: int
    """[B] recorded per robot and sample while a batch runs, which sizes a sweep's chunks
    (:func:`carform_mj.sweep.plan_chunks`)."""


@dataclass(frozen=True)
class Estimate:
    """What one run of a scenario is expected to cost: peak memory [B] and time [s] (simulation and
    metrics), from the cost model of :func:`estimate`."""

    memory: float
    seconds: float
    what: str
    channel: float = 0.0
    """[B] of :attr:`memory`: the network channel's history of past α, which the longest delay sets."""
    delay: str = ""
    """The ``network`` key of that longest delay (``delay``, ``delays`` or ``own_delay``)."""

    def refusal(self) -> str | None:
        """The message refusing this run (above :data:`MAX_RUN_SECONDS` or the memory limit), or
        ``None``; it names the key that asks for the memory: the delay, where the channel's history
        of past α takes most of it, else the duration."""
        limit = MAX_RUN_MEMORY_FRACTION * machine_memory()
        if self.memory <= limit and self.seconds <= MAX_RUN_SECONDS:
            return None
        if self.memory > limit and self.channel > self.memory / 2:
            return (
                f"network.{self.delay}: the channel keeps every α sent within the delay, about "
                f"{format_bytes(self.channel)} for {self.what} (limit {format_bytes(limit)} in all); shorten "
                "the delay or raise network.period"
            )
        return (
            f"duration: {self.what} needs about {format_bytes(self.memory)} of memory and "
            f"{_time(self.seconds)} (limits {format_bytes(limit)}, {_time(MAX_RUN_SECONDS)}); shorten it, "
            "raise sim.record_dt or use fewer robots"
        )


def estimate(scenario: Scenario, cost: Cost) -> Estimate:
    """The expected peak memory and time of one run of ``scenario`` on the backend whose cost model
    is ``cost`` (its ``COST``).

    Simulation: steps of ``cost.step`` × robots (and edges, where ``cost.edges``: the kinematic RK4)
    × ``cost.step_seconds``; metrics: recorded samples × robot pairs (the smallest pair distances);
    memory: recorded samples × robots × ``cost.sample_bytes``.
    """
    n, samples = scenario.num_robots, round(scenario.duration / scenario.sim.record_dt) + 1
    edges = 0
    if cost.edges and not scenario.control.open_loop and scenario.graph is not None:
        edges = scenario.graph.num_edges
    step = functools.reduce(getattr, cost.step.split("."), scenario)
    sim = scenario.duration / step * (n + edges) * cost.step_seconds
    seconds = sim + 2 * samples * n * (n - 1) / 2 * _PAIR_SECONDS
    net = scenario.network
    lags = {
        "delay" if len(set(net.delay)) <= 1 else "delays": max(net.delay, default=0.0),
        "own_delay": net.own_delay,
    }
    delay = max(lags, key=lags.__getitem__)
    # the channel's history: one (x, y) per robot and exchange within the longest delay
    channel = 0.0 if net.ideal else (lags[delay] / net.period + 1) * n * 16.0
    memory = samples * n * cost.sample_bytes + channel
    what = f"{scenario.duration:g} s of {n} robots ({samples:,} samples, {cost.backend})"
    return Estimate(memory=memory, seconds=seconds, what=what, channel=channel, delay=delay)


RK4_LIMIT = 2.785
"""|h·λ| at which RK4 stops being stable on the negative real axis (the closed loop's α modes)."""


def _rk4_gain(z: np.ndarray) -> np.ndarray:
    """|R(z)| of RK4, R(z) = 1 + z + z²/2 + z³/6 + z⁴/24: a mode ż = λz grows per step by this."""
    return np.abs(1 + z + z**2 / 2 + z**3 / 6 + z**4 / 24)


def rk4_bound(scenario: Scenario) -> str | None:
    """Whether the kinematic backend's fixed RK4 step is stable for the scenario's gains.

    Linearized, the α errors obey ``ė = −k M e`` with M the graph Laplacian L (formation) or
    L + E_leader (marching), and the anti-windup state decays at ``ks``; RK4 with step ``sim.dt``
    is stable if ``|R(−k·λ·dt)| ≤ 1`` for every eigenvalue λ of M (and for ``ks``): for real λ,
    ``k·λ_max·dt ≤`` :data:`RK4_LIMIT`.

    Returns:
        A message naming the bound and how to meet it, or ``None`` when the step is stable.
    """
    graph, c, dt = scenario.graph, scenario.control, scenario.sim.dt
    if c.open_loop or graph is None:  # no law, no α modes: RK4 of eq. (2) at held inputs
        return None
    marching = c.mode == "marching"
    degree = np.diff(graph.indptr).astype(np.float64)
    if marching:
        degree[c.leader] += 1.0
    # Gershgorin: every eigenvalue lies in a disc centred at d_i of radius d_i (L), so k·dt·max d_i ≤ 1
    # puts every −k·λ·dt in the disc |z + 1| ≤ 1, inside RK4's region: stable without an eigensolve.
    steer = float(_rk4_gain(np.array(-c.ks * dt))) > 1 + 1e-12
    if c.k * dt * degree.max(initial=0.0) <= 1.0 and not steer:
        return None
    if steer:
        return (
            f"control.ks: ks·dt = {c.ks:g}·{dt:g} = {c.ks * dt:.3g} exceeds RK4's stability limit "
            f"{RK4_LIMIT} (sim.dt = {dt:g} s); lower control.ks below {RK4_LIMIT / dt:.3g} or sim.dt below "
            f"{RK4_LIMIT / max(c.ks, 1e-300):.3g} s"
        )
    lam = _spectrum(graph.leader_matrix(c.leader) if marching else graph.laplacian(), graph.directed)
    if lam.size == 0 or float(_rk4_gain(-c.k * dt * lam).max()) <= 1 + 1e-12:
        return None
    top = float(np.abs(lam).max())
    of = "L + E_leader" if marching else "L"
    return (
        f"control.k: k·λ_max·dt = {c.k:g}·{top:.4g}·{dt:g} = {c.k * top * dt:.3g} exceeds RK4's stability "
        f"limit {RK4_LIMIT} (λ_max of {of} of the formation graph, sim.dt = {dt:g} s): the kinematic run "
        f"would diverge; lower control.k below {RK4_LIMIT / (top * dt):.3g} or sim.dt below "
        f"{RK4_LIMIT / (c.k * top):.3g} s"
    )


def _spectrum(matrix: np.ndarray, directed: bool) -> np.ndarray:
    """The eigenvalues of ``matrix`` that decide RK4's stability: all of them up to 600 robots, else
    the few of largest magnitude (ARPACK)."""
    if matrix.shape[0] <= 600:
        return np.linalg.eigvals(matrix) if directed else np.linalg.eigvalsh(matrix)
    from scipy.sparse import csr_matrix
    from scipy.sparse.linalg import eigs, eigsh

    sparse = csr_matrix(matrix)
    if directed:
        return eigs(sparse, k=4, which="LM", return_eigenvectors=False)
    return eigsh(sparse, k=2, which="LA", return_eigenvectors=False)
