"""Scenario tables for groups marching along a circle.

:func:`marching_group`: large groups, any desired shape, translation only; used by the shipped
many-robot scenarios (``scenarios/group_*.py``) and the benchmarks. Every robot starts heading
along the circle's tangent with its α within ``jitter`` of its place in the shape, so that large
groups start collision-free and the law's tracking, not a pile-up, is what is measured.

:func:`random_marching`: small random formations from random starts, the draws on which the two
laws are compared (docs/laws.md, "Not a global result"; the study: docs/notes/2026-12-21-laws.md).
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from carform_mj import feasibility, topology
from carform_mj.vehicle import Vehicle


def marching_group(
    name: str,
    shape: ArrayLike,
    edges: ArrayLike,
    duration: float,
    *,
    radius: float = 20.0,
    speed: float = 2.0,
    ramp: float = 3.0,
    leader: int = 0,
    jitter: float = 0.5,
    seed: int = 0,
    k: float = 1.0,
    vehicle: dict[str, Any] | None = None,
    description: str = "",
) -> dict[str, Any]:
    """A marching scenario table (the TOML schema of docs/scenarios.md) for ``len(shape)`` robots.

    Args:
        name: scenario name.
        shape: ``(N, 2)`` desired α positions up to translation [m].
        edges: ``(E, 2)`` undirected 0-based pairs of the formation graph.
        duration: [s].
        radius, speed: the circle m(t) [m] and the speed along it [m/s]; the leader's slot starts
            on it at angle 0, moving counter-clockwise.
        ramp: [s] m(t) starts from rest and reaches ``speed`` after this long (``[trajectory] ramp``;
            0: at full speed from t = 0). The cars start at rest; the ramp's speed change is at
            most 1.5·speed/ramp [m/s²], which should stay under the cars' traction limit
            (:func:`carform_mj.world.traction_limit`) for the drives to follow it. Why a reference
            already at speed leaves a large group behind for long: docs/notes/2026-12-21-laws.md.
        leader: 0-based robot that knows m(t).
        jitter: half-width of the uniform initial α offset from the slot [m]; headings vary ±0.1 rad.
        seed: seeds the initial offsets.
        k: gain; vehicle: the ``[vehicle]`` table (default: b* = π/6, 6 m/s).
        description: the scenario's one-line description.

    Returns:
        The scenario table (:func:`carform_mj.scenario.from_table` reads it): robots at rest on
        their slots within ``jitter``, heading along the circle's tangent.
    """
    shape = np.asarray(shape, dtype=np.float64)
    shape = shape - shape.mean(axis=0)
    n = len(shape)
    rng = np.random.default_rng(seed)
    vehicle = {"steer_limit": np.pi / 6, "max_speed": 6.0} if vehicle is None else dict(vehicle)
    reach = vehicle.get("l3", 3.0) + vehicle.get("e", 0.5)  # α ahead of the rear axle at β = 0
    centre = shape[leader] - np.array([radius, 0.0])
    alpha = shape + rng.uniform(-jitter, jitter, (n, 2))
    theta = np.pi / 2 + rng.uniform(-0.1, 0.1, n)
    x, y = alpha[:, 0] - reach * np.cos(theta), alpha[:, 1] - reach * np.sin(theta)
    return {
        "name": name,
        "description": description,
        "duration": float(duration),
        "seed": seed,
        "vehicle": vehicle,
        "control": {"mode": "marching", "k": float(k), "leader": leader + 1},
        "trajectory": {
            "type": "circle",
            "center": centre.tolist(),
            "radius": radius,
            "omega": speed / radius,
            **({"ramp": float(ramp)} if ramp > 0 else {}),
        },
        "formation": {"edges": (np.asarray(edges) + 1).tolist(), "shape": shape.tolist()},
        "robots": [{"pose": [float(x[i]), float(y[i]), float(theta[i]), 0.0]} for i in range(n)],
    }


def random_marching(seed: int, duration: float = 120.0) -> dict[str, Any]:
    """A random marching scenario table: 3–6 cars, a random connected graph, a random start.

    The default car (:class:`carform_mj.vehicle.Vehicle`) with a random steering limit b* in
    [0.2, 0.7] rad and speed limit in [4, 12] m/s; the desired shape a regular polygon of
    circumradius 6–12 m; the graph connected, with a random number of extra edges
    (:func:`carform_mj.topology.random_connected`); the reference a circle within the cars' limits:
    its radius above 1.1 times the circle α runs on at full lock
    (:func:`carform_mj.feasibility.alpha_turn_radius`; every robot follows a translated copy of it)
    and its speed below 0.8 of the limit; every car's pose uniform in ±60 m and ±π, at rest; the
    gain k in [0.5, 5] 1/s; robot 1 leads. The same ``seed`` gives the same table.

    Args:
        seed: seeds every draw; the table is named ``random_{seed}``.
        duration: [s].

    Returns:
        The scenario table (:func:`carform_mj.scenario.from_table` reads it).
    """
    rng = np.random.default_rng(seed)
    n = int(rng.integers(3, 7))
    limit, speed = float(rng.uniform(0.2, 0.7)), float(rng.uniform(4.0, 12.0))
    shape = topology.polygon(n, float(rng.uniform(6.0, 12.0)), float(rng.uniform(0, 6)))
    edges = topology.random_connected(n, int(rng.integers(0, (n - 1) * (n - 2) // 2 + 1)), rng)
    car = Vehicle()
    # α's own full-lock circle, not the rear axle's l3/tan b*, which is smaller: with it 2 of the
    # first 80 circles were tighter than α can follow at all, and 3 more within 10 % of it
    turn = feasibility.alpha_turn_radius(car.l3, car.e, limit)
    radius = float(rng.uniform(1.1 * turn, 1.1 * turn + 30.0))
    omega = float(rng.uniform(0.02, 0.8 * speed / radius))
    xs, ys, ths = rng.uniform(-60, 60, n), rng.uniform(-60, 60, n), rng.uniform(-np.pi, np.pi, n)
    poses = [[float(x), float(y), float(th), 0.0] for x, y, th in zip(xs, ys, ths, strict=True)]
    return {
        "name": f"random_{seed}",
        "duration": float(duration),
        "vehicle": {"steer_limit": limit, "max_speed": speed},
        "control": {"mode": "marching", "k": float(rng.uniform(0.5, 5.0)), "leader": 1},
        "trajectory": {"type": "circle", "center": [0.0, 0.0], "radius": radius, "omega": omega},
        "formation": {"edges": [[int(j) + 1, int(i) + 1] for j, i in edges], "shape": shape.tolist()},
        "robots": [{"pose": pose} for pose in poses],
    }
