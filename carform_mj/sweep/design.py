"""The design of a sweep: its axes, and the axis values and seed of every rollout.

An :class:`Axis` is one ``[[axes]]`` entry of a spec; a grid takes every combination of the axes'
values (:func:`grid_params`, the first axis varying slowest), a random or Latin-hypercube design
draws its points from the root seed (:func:`sample_design`). Everything here is a pure function
of the axes, the root seed and a rollout's index, so any rollout can be replayed without the
others (:func:`rollout_seed`).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:
    from carform_mj.sweep.keys import KeyPath

_DESIGN_KEY = 2**63  # spawn key of the random/lhs design stream (rollout streams use 0, 1, 2, ...)


@dataclass(frozen=True)
class Axis:
    """One ``[[axes]]`` entry: the key path and its grid values (or range for random/lhs)."""

    key: str
    path: KeyPath | None  # None for a derived key (DERIVED_KEYS)
    values: tuple[Any, ...] | None  # explicit values, or the grid samples of a range
    low: float | None = None
    high: float | None = None
    spacing: str = "linear"
    where: str = ""

    @property
    def derived(self) -> bool:
        return self.path is None

    def from_unit(self, u: np.ndarray) -> list[Any]:
        """Map uniform samples in [0, 1) to this axis (random/lhs)."""
        if self.low is None:
            assert self.values is not None
            idx = np.minimum((u * len(self.values)).astype(np.int64), len(self.values) - 1)
            return [self.values[i] for i in idx]
        if self.spacing == "log":
            lo, hi = math.log(self.low), math.log(self.high)
            return [float(math.exp(lo + x * (hi - lo))) for x in u]
        return [float(self.low + x * (self.high - self.low)) for x in u]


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
