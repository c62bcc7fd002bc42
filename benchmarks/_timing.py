"""Timing helpers shared by the benchmark scripts (run as ``python benchmarks/NAME.py``).

The machine these run on is shared: a measurement is the minimum and the median of several
repeats, and the variants of one comparison alternate within each repeat (A, B, A, B, ...) so that a
change of load hits them alike; a ratio is taken repeat by repeat against the baseline measured in
the same repeat, and its minimum and median reported.
"""

from __future__ import annotations

import statistics
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field


def best_of(fn: Callable[[], object], repeats: int) -> float:
    """The shortest wall time [s] of ``repeats`` calls of ``fn``: the least disturbed by other load."""
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return min(times)


@dataclass
class Timings:
    """Wall and CPU seconds of each variant, one entry per repeat (in the order they ran)."""

    wall: dict[str, list[float]] = field(default_factory=dict)
    cpu: dict[str, list[float]] = field(default_factory=dict)

    def add(self, name: str, wall: float, cpu: float) -> None:
        self.wall.setdefault(name, []).append(wall)
        self.cpu.setdefault(name, []).append(cpu)

    def min(self, name: str, *, cpu: bool = False) -> float:
        return min((self.cpu if cpu else self.wall)[name])

    def median(self, name: str, *, cpu: bool = False) -> float:
        return statistics.median((self.cpu if cpu else self.wall)[name])

    def stats(self, name: str, *, cpu: bool = False) -> tuple[float, float]:
        """(min, median) of ``name``'s times."""
        return self.min(name, cpu=cpu), self.median(name, cpu=cpu)

    def ratio(self, name: str, baseline: str, *, cpu: bool = False) -> tuple[float, float]:
        """(min, median) over the repeats of ``name``'s time over ``baseline``'s in the same repeat."""
        times = self.cpu if cpu else self.wall
        ratios = [a / b for a, b in zip(times[name], times[baseline], strict=True)]
        return min(ratios), statistics.median(ratios)


def alternating(variants: Mapping[str, Callable[[], object]], repeats: int,
                timings: Timings | None = None) -> Timings:  # fmt: skip
    """Run every variant once per repeat, in turn, ``repeats`` times; wall and process CPU time of
    each call (the CPU time counts every thread of this process)."""
    out = Timings() if timings is None else timings
    for _ in range(repeats):
        for name, fn in variants.items():
            w, c = time.perf_counter(), time.process_time()
            fn()
            out.add(name, time.perf_counter() - w, time.process_time() - c)
    return out


def min_med(values: tuple[float, float], digits: int = 2) -> str:
    """``"min / median"`` of a (min, median) pair."""
    return f"{values[0]:.{digits}f} / {values[1]:.{digits}f}"
