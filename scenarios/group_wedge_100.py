"""A hundred robots in a V, random connected graph,
marching along a circle (issue 6: many robots, both backends).

Run: ``python scenarios/group_wedge_100.py [--backend physics] [carform run options]`` or
``carform run group_wedge_100``. The table comes from :func:`carform_mj.marching_groups.marching_group`.
"""

import sys

import numpy as np

from carform_mj import graph
from carform_mj.cli import run_script
from carform_mj.marching_groups import marching_group


def scenario() -> dict:
    shape = graph.wedge(100, 8.0, np.radians(30))
    return marching_group(
        "group_wedge_100",
        shape,
        graph.random_connected(100, 60, np.random.default_rng(1)),
        duration=60.0,
        description="A hundred robots in a V, random connected graph, marching along a circle",
    )


if __name__ == "__main__":
    sys.exit(run_script(__file__))
