"""Scenario tables for large groups: any desired shape marching, translation only, along a circle.

Used by the shipped many-robot scenarios (``scenarios/group_*.py``) and the benchmarks. Every robot
starts heading along the circle's tangent with its α within ``jitter`` of its place in the shape,
so that large groups start collision-free and the law's tracking, not a pile-up, is what is
measured.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import ArrayLike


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
            0: at full speed from t = 0). The cars start at rest, and in physics a reference
            already at speed leaves every car ~1 m behind its slot in the first second; that
            common-mode error decays only at the slowest rate of k(L+E), e-folds of 44–604 s for
            the shipped groups. 3 s keeps the speed change at ≤ 1.5·speed/ramp = 1 m/s², under the
            MuJoCo tricycle's 2.38 m/s² traction limit.
        leader: 0-based robot that knows m(t).
        jitter: half-width of the uniform initial α offset from the slot [m]; headings vary ±0.1 rad.
        seed: seeds the initial offsets.
        k: gain; vehicle: the ``[vehicle]`` table (default: b* = π/6, 6 m/s).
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
