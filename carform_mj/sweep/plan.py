"""Sweep plans: which rollouts share one batched simulation call, in chunks of what size.

:func:`plan_chunks` validates every rollout of a spec (:mod:`carform_mj.sweep.spec`) and groups
those with equal batch keys of its backend (:func:`carform_mj.backends.batch_key`) into chunks, a
pure function of the spec; the axis values and seed of each rollout come from its index alone
(:mod:`carform_mj.sweep.design`).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING, Any

from carform_mj import backends

if TYPE_CHECKING:
    from carform_mj.sweep.spec import SweepSpec

RolloutItem = tuple[int, int, int, int, list[Any]]
"""One rollout of a chunk: ``(index, design point, repeat, seed, axis values)``."""

_CHUNK_BYTES = 256e6  # chunks are sized to record about this much state at most
_MAX_CHUNK = 32  # rollouts per chunk at most (a batch gains little beyond)


def plan_chunks(
    spec: SweepSpec,
    todo: Sequence[int],
    slots: int,
    chunk_size: int | None = None,
    progress: Callable[[int, int], None] | None = None,
) -> list[list[RolloutItem]]:
    """Validate every rollout in ``todo`` and split them into chunks.

    Rollouts are grouped by the spec's backend's batch key (:func:`carform_mj.backends.batch_key`:
    one batched call per chunk), in index order within a group; by default a chunk holds about a
    quarter of a group's share per slot, at most 32 rollouts and about 256 MB of recorded state (the
    backend's ``COST.batch_bytes`` per robot and sample). ``progress``
    is called as ``progress(validated, total)`` every 1000 rollouts and at the end.
    """
    backend = backends.get(spec.backend)
    groups: dict[tuple[Any, ...], list[RolloutItem]] = {}
    sizes: dict[tuple[Any, ...], int] = {}
    for count, index in enumerate(todo):
        if progress is not None and count % 1000 == 0:
            progress(count, len(todo))
        point, repeat = spec.point_of(index)
        seed, params = spec.seed_of(index), spec.params(index)
        sc = spec.recipe.scenario(index, seed, params)  # validates: a bad value fails before any work
        key = backend.batch_key(sc)
        groups.setdefault(key, []).append((index, point, repeat, seed, params))
        samples = int(round(sc.duration / sc.sim.record_dt) + 1)
        sizes[key] = samples * sc.num_robots * backend.COST.batch_bytes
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
