"""Three hundred robots in a random shape (jittered 15 x 20 grid), 4-nearest-neighbour graph,
marching along a circle (issue 6: many robots, both backends).

Run: ``python scenarios/group_random_300.py [--backend physics] [carform run options]`` or
``carform run group_random_300``. The table comes from :func:`carform_mj.marching_groups.marching_group`.
"""

import sys

import numpy as np

from carform_mj import graph
from carform_mj.cli import run_script
from carform_mj.marching_groups import marching_group


def scenario() -> dict:
    shape = graph.grid(15, 20, 10.0) + np.random.default_rng(2).uniform(-2.5, 2.5, (300, 2))
    return marching_group(
        "group_random_300",
        shape,
        graph.knn(shape, 4),
        duration=60.0,
        description="300 robots in a random shape (jittered grid), 4-NN graph, marching along a circle",
    )


if __name__ == "__main__":
    sys.exit(run_script(__file__))
