"""Six robots from seeded random poses into a regular hexagon on a ring graph (formation law 13).

A scenario written in Python: ``scenario()`` returns the same table a TOML file holds, built with
the project's shape and graph builders. Run it with ``python scenarios/formation_hexagon.py`` or
``carform run formation_hexagon``.
"""

import sys

import numpy as np

from carform_mj.cli import run_script
from carform_mj.graph import polygon

NUM_ROBOTS = 6
RADIUS = 12.0  # [m] circumradius of the hexagon of α points
SEED = 3


def scenario() -> dict:
    rng = np.random.default_rng(SEED)
    xy = rng.uniform(-35.0, 35.0, size=(NUM_ROBOTS, 2))
    heading = rng.uniform(-np.pi, np.pi, size=NUM_ROBOTS)
    return {
        "name": "formation_hexagon",
        "description": "Six robots into a hexagon on a ring graph (formation law 13)",
        "duration": 40.0,
        "seed": SEED,
        "vehicle": {"l1": 1.5, "l3": 3.0, "e": 0.5, "max_speed": 10.0},
        "control": {"mode": "formation", "k": 1.0, "ks": 8.0},
        "formation": {"graph": "ring", "shape": polygon(NUM_ROBOTS, RADIUS).tolist()},
        "robots": [
            {"pose": [float(x), float(y), float(th), 0.0]} for (x, y), th in zip(xy, heading, strict=True)
        ],
    }


if __name__ == "__main__":
    sys.exit(run_script(__file__))
