"""Default scenarios of the environments, when ``load`` is given none, and the named variants.

The defaults are tasks the paper's controller solves (docs/envs.md has the table over 20 seeds) and
a uniformly random policy does not:

* ``formation``: :func:`formation_ring`: n robots (6 by default) from a circle of 2.5 circumradii,
  in the ring's order, into a regular n-gon of 12 m sides on a ring graph; the formation law (13)
  with k = 1 and the avoidance field; 40 s.
* ``marching`` (3 robots): :func:`marching_near_slots`: the paper's Sim 2 cars (b* = π/8), triangle and
  ellipse (21), the robots started 4-5 m off their slots; the saturation-aware law with k = 1 and the
  avoidance field; 40 s. For another ``num_robots``: the paper's vehicle, gains and ellipse with a
  wedge (V) formation of 11 m spacing on a complete graph, led by its apex (robot 1), robots at seeded
  random positions (not a solved task).

:data:`VARIANTS` keeps the paper's exact Sim 2 as ``paper_sim2``. All are plain scenario tables
validated by :func:`carform_mj.scenario.from_table`, so the CLI can run them too
(``Scenario.table``).
"""

from __future__ import annotations

import math

import numpy as np

from carform_mj import scenario as scenario_mod
from carform_mj.graph import polygon, wedge
from carform_mj.scenario import Scenario

SEED = 3
SIDE = 12.0  # [m] polygon side of the formation
START_SCALE = 2.5  # the formation's start circle, in circumradii of the polygon
SPACING = 11.0  # [m] wedge spacing of the generated marching formation
MIN_SEPARATION = 10.0  # [m] between generated initial positions
DEFAULT_ROBOTS = {"formation": 6, "marching": 3}
SLOT_OFFSETS = ((-4.0, 3.0), (3.0, -4.0), (4.0, 2.0))  # [m] marching starts: off each slot, then 3.5 m back
AVOIDANCE = {"radius": 12.0, "safety": 5.0, "gain": 40.0, "swirl": -0.6, "max_rate": 20.0}
"""The default tasks' ``[avoidance]``: the field of :mod:`carform_mj.control` within 12 m of α, unbounded
at 5 m (a car's envelope is 4.4 m long), turned by −0.6 rad so that two cars on one line pass."""

VARIANTS: dict[str, tuple[str, str, dict]] = {
    "paper_sim2": (
        "marching",
        "paper_marching_saturated",
        {"position_noise": 0.0, "heading_noise": 0.0, "steer_noise": 0.0},
    ),
}
"""Named task variants of :func:`carform_mj.envs.load`: task, scenario and options. ``paper_sim2`` is
the paper's Sim 2 exactly (its poses, k = 5, b* = π/8, the ellipse (21), 250 s, no noise): a benchmark,
not a default (the paper's law collides in it, docs/envs.md)."""


def default_scenario(task: str, num_robots: int | None) -> Scenario:
    """The default scenario of ``task`` for ``num_robots`` robots (``None``: 3 marching, 6 formation)."""
    n = DEFAULT_ROBOTS[task] if num_robots is None else num_robots
    if isinstance(n, bool) or not isinstance(n, int) or n < 2:
        raise ValueError(f"num_robots: expected an integer >= 2, got {num_robots!r}")
    if task == "formation":
        return formation_ring(n)
    if n == 3:
        return marching_near_slots()
    return _marching_wedge(n)


def formation_ring(n: int) -> Scenario:
    """``n`` robots from a circle of 2.5 circumradii into a regular n-gon of 12 m sides on a ring graph.

    Robot i starts at the angle 2πi/n of the circle, heading counter-clockwise along it, so that the
    ring's order is the circle's (the law need not untangle it); the task's noise randomizes the
    start. The paper's formation law (13), k = 1, ``max_speed`` 10 m/s, with :data:`AVOIDANCE`.
    """
    radius = SIDE / (2 * math.sin(math.pi / n))
    start = START_SCALE * radius
    robots = []
    for i in range(n):
        a = 2 * math.pi * i / n
        robots.append({"pose": [start * math.cos(a), start * math.sin(a), a + math.pi / 2, 0.0]})
    return scenario_mod.from_table(
        {
            "name": f"formation_ring_{n}",
            "description": f"{n} robots from a circle into a regular {n}-gon on a ring graph, with avoidance",
            "duration": 40.0,
            "seed": SEED,
            "vehicle": {"l1": 1.5, "l3": 3.0, "e": 0.5, "max_speed": 10.0},
            "control": {"mode": "formation", "k": 1.0, "ks": 8.0},
            "formation": {"graph": "ring", "shape": polygon(n, radius).tolist()},
            "avoidance": dict(AVOIDANCE),
            "robots": robots,
        }
    )


def marching_near_slots() -> Scenario:
    """The paper's Sim 2 set-up (vehicle, b* = π/8, triangle, complete graph, leader 3, ellipse (21)),
    the robots started 4-5 m off their slots and heading along ṁ(0), for 40 s, with the
    saturation-aware law (k = 1) and :data:`AVOIDANCE`."""
    paper = scenario_mod.load("paper_marching_saturated")
    m0, md0 = paper.trajectory.sample(0.0)
    d = paper.graph.relative_to(paper.control.leader)
    theta = math.atan2(md0[1], md0[0])
    back = 3.5 * np.array([math.cos(theta), math.sin(theta)])
    robots = []
    for i, off in enumerate(SLOT_OFFSETS):
        xy = m0 + d[i] + np.array(off) - back
        robots.append({"pose": [float(xy[0]), float(xy[1]), theta, 0.0]})
    table = {key: value for key, value in paper.table.items() if key not in ("name", "description", "robots")}
    return scenario_mod.from_table(
        {
            **table,
            "name": "marching_near_slots",
            "description": "Paper Sim 2's cars and ellipse, started near their slots; saturation-aware law",
            "duration": 40.0,
            "control": {**paper.table["control"], "k": 1.0, "law": "saturation_aware"},
            "avoidance": dict(AVOIDANCE),
            "robots": robots,
        }
    )


def _marching_wedge(n: int) -> Scenario:
    rng = np.random.default_rng(SEED)
    half = 35.0 * math.sqrt(n / 6)
    xy = _separated_points(rng, n, half)
    heading = rng.uniform(-math.pi, math.pi, size=n)
    robots = [{"pose": [float(x), float(y), float(th), 0.0]} for (x, y), th in zip(xy, heading, strict=True)]
    paper = scenario_mod.load("paper_marching_saturated").table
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
