"""Default scenarios of the environments, when ``load`` is given none.

* ``formation``: the shipped ``formation_hexagon`` (six robots into a regular hexagon on a ring
  graph) for 6 robots; for another ``num_robots`` the same recipe: a regular n-gon of 12 m sides
  on a ring graph, robots at seeded random positions (at least 10 m apart) and headings.
* ``marching``: the shipped ``paper_marching_saturated`` (the paper's Sim 2: three robots, the
  triangle, the ellipse (21), b* = π/8, k = 5, k_s = 8) for 3 robots; for another ``num_robots``
  the paper's vehicle, gains and ellipse with a wedge (V) formation of 11 m spacing on a complete
  graph, led by its apex (robot 1), robots at seeded random positions.

Both are plain scenario tables validated by :func:`carform_mj.scenario.from_table`, so the CLI can
run them too (``Scenario.table``).
"""

from __future__ import annotations

import math

import numpy as np

from carform_mj import scenario as scenario_mod
from carform_mj.graph import polygon, wedge
from carform_mj.scenario import Scenario

SHIPPED = {"formation": ("formation_hexagon", 6), "marching": ("paper_marching_saturated", 3)}
SEED = 3
SIDE = 12.0  # [m] polygon side of the generated formation
SPACING = 11.0  # [m] wedge spacing of the generated marching formation
MIN_SEPARATION = 10.0  # [m] between generated initial positions


def default_scenario(task: str, num_robots: int | None) -> Scenario:
    """The default scenario of ``task`` for ``num_robots`` robots (``None``: the shipped one's)."""
    name, shipped_n = SHIPPED[task]
    if num_robots is None or num_robots == shipped_n:
        return scenario_mod.load(name)
    if isinstance(num_robots, bool) or not isinstance(num_robots, int) or num_robots < 2:
        raise ValueError(f"num_robots: expected an integer >= 2, got {num_robots!r}")
    n = num_robots
    rng = np.random.default_rng(SEED)
    half = 35.0 * math.sqrt(n / 6)
    xy = _separated_points(rng, n, half)
    heading = rng.uniform(-math.pi, math.pi, size=n)
    robots = [{"pose": [float(x), float(y), float(th), 0.0]} for (x, y), th in zip(xy, heading, strict=True)]
    if task == "formation":
        radius = SIDE / (2 * math.sin(math.pi / n))
        return scenario_mod.from_table(
            {
                "name": f"formation_polygon_{n}",
                "description": f"{n} robots into a regular {n}-gon on a ring graph (formation law 13)",
                "duration": 40.0,
                "seed": SEED,
                "vehicle": {"l1": 1.5, "l3": 3.0, "e": 0.5, "max_speed": 10.0},
                "control": {"mode": "formation", "k": 1.0, "ks": 8.0},
                "formation": {"graph": "ring", "shape": polygon(n, radius).tolist()},
                "robots": robots,
            }
        )
    paper = scenario_mod.load(name).table
    return scenario_mod.from_table(
        {
            "name": f"marching_wedge_{n}",
            "description": f"{n} robots in a wedge marching on the paper's ellipse (21), b* = π/8",
            "duration": paper["duration"],
            "seed": SEED,
            "vehicle": dict(paper["vehicle"]),
            "control": {"mode": "marching", "k": 5.0, "ks": 8.0, "leader": 1},
            "trajectory": dict(paper["trajectory"]),
            "formation": {"graph": "complete", "shape": wedge(n, SPACING, math.pi / 4).tolist()},
            "robots": robots,
        }
    )


def _separated_points(rng: np.random.Generator, n: int, half: float) -> np.ndarray:
    """``n`` uniform points in ``[−half, half]²`` at least :data:`MIN_SEPARATION` apart."""
    points: list[np.ndarray] = []
    while len(points) < n:
        p = rng.uniform(-half, half, size=2)
        if all(np.hypot(*(p - q)) >= MIN_SEPARATION for q in points):
            points.append(p)
    return np.array(points)
