"""Thirty robots in a 5 x 6 grid, 4-nearest-neighbour graph,
marching along a circle (issue 6: many robots, both backends).

Run: ``python scenarios/group_grid_30.py [--backend physics] [carform run options]`` or
``carform run group_grid_30``. The table comes from :func:`carform_mj.marching_groups.marching_group`.
"""

import sys

from carform_mj import graph
from carform_mj.cli import run_script
from carform_mj.marching_groups import marching_group


def scenario() -> dict:
    shape = graph.grid(5, 6, 10.0)
    return marching_group(
        "group_grid_30",
        shape,
        graph.knn(shape, 4),
        duration=60.0,
        description="Thirty robots in a 5 x 6 grid, 4-nearest-neighbour graph, marching along a circle",
    )


if __name__ == "__main__":
    sys.exit(run_script(__file__))
