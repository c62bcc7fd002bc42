"""Sweep plans: the random / Latin-hypercube designs, the grid order, rollout seeds, chunks.

Everything here is a pure function of the spec: the axis values and seed of any rollout follow
from its index alone (so any rollout can be replayed without the others), and
:func:`plan_chunks` groups the rollouts that can share one batched simulation call.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING, Any

import numpy as np

from carform_mj import backends

if TYPE_CHECKING:  # spec.py imports this module: the types only, never at run time
    from carform_mj import scenario as scn
    from carform_mj.sweep.spec import Axis, SweepSpec

RolloutItem = tuple[int, int, int, int, list[Any]]
"""One rollout of a chunk: ``(index, design point, repeat, seed, axis values)``."""

_DESIGN_KEY = 2**63  # spawn key of the random/lhs design stream (rollout streams use 0, 1, 2, ...)
_CHUNK_BYTES = 256e6  # chunks are sized to record about this much state at most
_MAX_CHUNK = 32  # rollouts per chunk at most (a batch gains little beyond)


def rollout_seed(root: int, index: int) -> int:
    """Seed of rollout ``index``: the first 63 bits of ``SeedSequence(root).spawn(n)[index]``'s state.

    Deterministic in ``(root, index)`` alone, so any rollout can be replayed without the others.
    """
    child = np.random.SeedSequence(root, spawn_key=(int(index),))
    return int(child.generate_state(1, dtype=np.uint64)[0] >> np.uint64(1))


def sample_design(axes: Sequence[Axis], mode: str, count: int, seed: int) -> list[list[Any]]:
    """Axis values of the ``count`` points of a random or Latin-hypercube design.

    One joint draw from the root seed's design stream (``SeedSequence(seed, spawn_key=(2**63,))``,
    apart from every rollout's stream): ``random`` draws uniform samples in [0, 1)^d, ``lhs``
    one sample in each of ``count`` equal strata per axis with the strata shuffled; each axis maps
    them onto its range or values (:meth:`~carform_mj.sweep.spec.Axis.from_unit`).

    Returns:
        ``count`` lists of ``len(axes)`` values, point by point.
    """
    if mode not in ("random", "lhs"):
        raise ValueError(f"mode: {mode!r} has no sampled design; a grid takes every combination")
    n, d = count, len(axes)
    rng = np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(_DESIGN_KEY,)))
    if mode == "random":
        u = rng.random((n, d))
    else:  # Latin hypercube: one sample in each of n equal strata per axis, strata shuffled
        u = np.empty((n, d))
        for j in range(d):
            u[:, j] = (rng.permutation(n) + rng.random(n)) / n
    cols = [axis.from_unit(u[:, j]) for j, axis in enumerate(axes)]
    return [list(row) for row in zip(*cols, strict=True)] if d else [[] for _ in range(n)]


def grid_params(axes: Sequence[Axis], point: int) -> list[Any]:
    """Axis values of grid point ``point``: every combination, the first axis varying slowest."""
    out = []
    for axis in reversed(axes):
        values = axis.values or ()
        point, k = divmod(point, len(values))
        out.append(values[k])
    return out[::-1]


def batch_key(sc: scn.Scenario) -> tuple[Any, ...]:
    """Rollouts with equal keys can share one batched kinematic call (:func:`backends.batch_key`)."""
    return backends.batch_key(sc, "kinematic")


def physics_batch_key(sc: scn.Scenario) -> tuple[Any, ...]:
    """Rollouts with equal keys can share one physics ``simulate_batch`` call."""
    return backends.batch_key(sc, "physics")


def plan_chunks(
    spec: SweepSpec,
    todo: Sequence[int],
    slots: int,
    chunk_size: int | None = None,
    progress: Callable[[int, int], None] | None = None,
) -> list[list[RolloutItem]]:
    """Validate every rollout in ``todo`` and split them into chunks.

    Rollouts are grouped by :func:`batch_key` (kinematic) or :func:`physics_batch_key` (one batched
    call per chunk), in index order within a group; by default a chunk holds about a quarter of a
    group's share per slot, at most 32 rollouts and about 256 MB of recorded state. ``progress``
    is called as ``progress(validated, total)`` every 1000 rollouts and at the end.
    """
    groups: dict[tuple[Any, ...], list[RolloutItem]] = {}
    sizes: dict[tuple[Any, ...], int] = {}
    for count, index in enumerate(todo):
        if progress is not None and count % 1000 == 0:
            progress(count, len(todo))
        point, repeat = spec.point_of(index)
        seed, params = spec.seed_of(index), spec.params(index)
        sc = spec.recipe.scenario(index, seed, params)  # validates: a bad value fails before any work
        kinematic_backend = spec.backend == "kinematic"
        key = batch_key(sc) if kinematic_backend else physics_batch_key(sc)
        groups.setdefault(key, []).append((index, point, repeat, seed, params))
        # Recorded float64 values per robot and sample: state, control and rollout arrays; physics
        # also keeps qpos, qvel and actuator forces until the end of the batch (~40 per robot).
        per_robot = 6 * 4 if kinematic_backend else 6 * 4 + 40
        sizes[key] = int(round(sc.duration / sc.sim.record_dt) + 1) * sc.num_robots * per_robot * 8
    if progress is not None:
        progress(len(todo), len(todo))
    chunks = []
    for key, items in groups.items():
        if chunk_size is not None:
            size = chunk_size
        else:
            size = max(
                1, min(_MAX_CHUNK, math.ceil(len(items) / (4 * slots)), int(_CHUNK_BYTES // sizes[key]))
            )
        chunks += [items[i : i + size] for i in range(0, len(items), size)]
    return chunks
