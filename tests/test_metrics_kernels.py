"""The compiled metrics against their numpy references."""

from __future__ import annotations

import numpy as np
import pytest

from carform_mj import kernels, metrics


def min_pair_distance_numpy(points: np.ndarray) -> tuple[float, int, int, int]:
    """All pairs at once: the first minimum in (t, a < b) order."""
    ia, ib = np.triu_indices(points.shape[1], k=1)
    d = np.hypot(*np.moveaxis(points[:, ia] - points[:, ib], -1, 0))
    flat = int(np.argmin(d))
    ti, pair = divmod(flat, ia.size)
    return float(d.flat[flat]), ti, int(ia[pair]), int(ib[pair])


@pytest.mark.parametrize("seed", range(4))
def test_min_pair_distance_is_the_all_pairs_scan_bitwise(seed: int) -> None:
    rng = np.random.default_rng(seed)
    points = rng.normal(0.0, 30.0, (40, 50, 2))
    assert metrics.min_pair_distance(points) == min_pair_distance_numpy(points)
    # Ties: on a lattice many pairs share the minimum, and the first one in (t, a, b) order wins.
    lattice = rng.integers(0, 6, (30, 25, 2)).astype(np.float64)
    lattice[:, :, 0] += np.arange(25) % 3 * 100.0
    assert metrics.min_pair_distance(lattice) == min_pair_distance_numpy(lattice)
    where = np.empty(3, dtype=np.int64)
    assert kernels.min_pair_distance(lattice, where) == min_pair_distance_numpy(lattice)[0]



def test_min_pair_distance_of_one_robot_is_undefined() -> None:
    points = np.random.default_rng(1).normal(0.0, 10.0, (20, 1, 2))
    assert metrics.min_pair_distance(points) == (float("inf"), -1, -1, -1)
