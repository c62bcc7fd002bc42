"""Timing helper shared by the benchmark scripts (run as ``python benchmarks/NAME.py``)."""

import time
from collections.abc import Callable


def best_of(fn: Callable[[], object], repeats: int) -> float:
    """The shortest wall time [s] of ``repeats`` calls of ``fn``: the least disturbed by other load."""
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return min(times)
