"""Formation-graph validation speed: the ``scipy.sparse.csgraph`` checks against plain-Python BFS, same run.

Usage::

    .venv/bin/python benchmarks/graph.py [--quick]

Validation is what a scenario load does to its graph: ``FormationGraph.from_shape`` (canonical
edges, Definition 1: connected, no conflict, every cycle closed) and ``has_spanning_tree``. Cases,
for N = 100, 300, 1000 and 3000 robots (``--quick``: up to 1000):

* ``path ->``: directed path, robot k+1 senses robot k, so robot 1 is the root;
* ``path <-``: the same path reversed, robot N the root;
* ``ring``: directed ring, every robot a root;
* ``4-NN``: undirected 4-nearest-neighbour graph of a jittered grid (the layout of
  ``scenarios/group_random_300.py``).

The baseline does the same validation with plain-Python breadth-first searches, the algorithms of
the graph code before csgraph: the spanning tree of Definition 1 by a BFS from robot 1, and the
rooted spanning tree by a search from each robot in turn until one reaches every robot (so
``path <-``, whose root is tried last, costs it O(N²)). That code grew each robot's reach by
numpy sweeps over all edges, one sweep per step of distance, which is slower still on long paths;
the baseline is the faster form of the same searches. Both share the canonicalisation (repeated
rows, conflicts) and the closure check, and must agree on the answer. A second table times
building the 4-NN graph (``graph.knn``, KD-tree candidates) against the dense O(N²) distance matrix
it replaced.

Every timing is the min and the median of ``--repeats`` runs (5), in milliseconds; the ratio is
baseline / new on the minima, the runs least disturbed by other load.
"""

from __future__ import annotations

import argparse
import statistics
import time
from collections import deque
from collections.abc import Callable

import numpy as np

from carform_mj import graph
from carform_mj.graph import FormationGraph

TARGET_MS = 20.0  # validation of a 1000-robot directed path


def min_and_median(fn: Callable[[], object], repeats: int) -> tuple[float, float]:
    """The shortest and the median wall time [ms] of ``repeats`` calls of ``fn``."""
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return 1e3 * min(times), 1e3 * statistics.median(times)


def bfs_reachable(n: int, out_edges: list[list[int]], root: int) -> list[bool]:
    """Plain-Python BFS: the robots that ``root``'s information reaches along sensing edges."""
    reached = [False] * n
    reached[root] = True
    queue = deque([root])
    while queue:
        u = queue.popleft()
        for v in out_edges[u]:
            if not reached[v]:
                reached[v] = True
                queue.append(v)
    return reached


def bfs_tree(n: int, edges: np.ndarray, offsets: np.ndarray) -> tuple[np.ndarray, list[int], list[int]]:
    """Plain-Python BFS spanning tree of the underlying undirected graph from robot 0, positions
    propagated along it (the pre-csgraph ``graph._spanning_tree``)."""
    adjacent: list[list[tuple[int, int, float]]] = [[] for _ in range(n)]
    for e, (j, i) in enumerate(edges.tolist()):
        adjacent[j].append((i, e, 1.0))
        adjacent[i].append((j, e, -1.0))
    positions = np.zeros((n, 2))
    parent, depth = [-1] * n, [-1] * n
    depth[0] = 0
    queue = deque([0])
    while queue:
        u = queue.popleft()
        for v, e, sign in adjacent[u]:
            if depth[v] < 0:
                depth[v], parent[v] = depth[u] + 1, u
                positions[v] = positions[u] + sign * offsets[e]
                queue.append(v)
    if min(depth) < 0:
        raise ValueError("the formation graph is not connected")
    return positions, parent, depth


def baseline_validate(n: int, pairs: np.ndarray, shape: np.ndarray, directed: bool) -> bool:
    """``from_shape(...).has_spanning_tree()`` with plain-Python BFS; returns the latter."""
    edges = graph._as_edges(pairs, n)
    offsets = shape[edges[:, 1]] - shape[edges[:, 0]]
    tol = graph._tolerance(offsets)
    edges, offsets = graph._canonical(edges, offsets, directed, tol)
    positions, parent, depth = bfs_tree(n, edges, offsets)
    graph._check_closed(edges, offsets, positions, parent, depth, tol, directed)
    if not directed:
        return True
    out_edges: list[list[int]] = [[] for _ in range(n)]
    for j, i in edges.tolist():
        out_edges[j].append(i)
    return any(all(bfs_reachable(n, out_edges, root)) for root in range(n))


def dense_knn(points: np.ndarray, k: int) -> np.ndarray:
    """The pre-KD-tree ``graph.knn``: all n² distances, a stable sort per robot."""
    n = len(points)
    dist = np.linalg.norm(points[:, None, :] - points[None, :, :], axis=-1)
    np.fill_diagonal(dist, np.inf)
    nearest = np.argsort(dist, axis=1, kind="stable")[:, :k]
    pairs = np.stack([np.repeat(np.arange(n), k), nearest.ravel()], axis=1)
    return np.unique(np.sort(pairs, axis=1), axis=0).astype(np.int64)


def csgraph_validate(n: int, pairs: np.ndarray, shape: np.ndarray, directed: bool) -> bool:
    """What a scenario load does: build and validate the graph, then look for a rooted spanning tree."""
    return FormationGraph.from_shape(n, pairs, shape, directed=directed).has_spanning_tree()


def grid_points(n: int) -> np.ndarray:
    """n robots on a jittered grid of 10 m spacing, as close to square as n allows."""
    rows = next(r for r in range(int(np.sqrt(n)), 0, -1) if n % r == 0)
    return graph.grid(rows, n // rows, 10.0) + np.random.default_rng(2).uniform(-2.5, 2.5, (n, 2))


def cases(n: int) -> list[tuple[str, np.ndarray, np.ndarray, bool]]:
    """(label, pairs, shape, directed) of the validation cases for n robots."""
    circle = graph.polygon(n, 10.0 * n / (2 * np.pi))
    grid = grid_points(n)
    return [
        ("path ->", graph.path(n), circle, True),
        ("path <-", graph.path(n)[:, ::-1], circle, True),
        ("ring", graph.ring(n), circle, True),
        ("4-NN", graph.knn(grid, 4), grid, False),
    ]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="N up to 1000 only")
    parser.add_argument("--repeats", type=int, default=5, help="timed runs per case (default 5)")
    args = parser.parse_args()
    sizes = (100, 300, 1000) if args.quick else (100, 300, 1000, 3000)
    repeats = max(args.repeats, 1)

    csgraph_validate(3, graph.path(3), graph.polygon(3, 1.0), True)  # import scipy once, untimed
    graph.knn(grid_points(12), 4)
    print(f"graph validation (from_shape + has_spanning_tree), min / median of {repeats} runs [ms],")
    print("ratio = python BFS / csgraph on the minima")
    header = ("case", "N", "csgraph min", "median", "python BFS min", "median", "ratio")
    print("{:<8} {:>5} {:>12} {:>8} {:>15} {:>8} {:>7}".format(*header))
    for n in sizes:
        for label, pairs, shape, directed in cases(n):
            assert csgraph_validate(n, pairs, shape, directed) == baseline_validate(n, pairs, shape, directed)
            new = min_and_median(lambda: csgraph_validate(n, pairs, shape, directed), repeats)  # noqa: B023
            old = min_and_median(lambda: baseline_validate(n, pairs, shape, directed), repeats)  # noqa: B023
            print(f"{label:<8} {n:>5} {new[0]:>12.2f} {new[1]:>8.2f} {old[0]:>15.2f} {old[1]:>8.2f} "
                  f"{old[0] / new[0]:>7.1f}")  # fmt: skip
            if label == "path ->" and n == 1000:
                target_line = (
                    f"target: a 1000-robot directed path validates in < {TARGET_MS:g} ms; "
                    f"measured {new[1]:.2f} ms median ({'met' if new[1] < TARGET_MS else 'MISSED'})"
                )
    print(target_line)

    print(f"\n4-NN graph building (graph.knn), min / median of {repeats} runs [ms], ratio on the minima")
    header = ("N", "KD-tree min", "median", "dense min", "median", "ratio")
    print("{:>5} {:>12} {:>8} {:>10} {:>8} {:>7}".format(*header))
    for n in sizes:
        points = grid_points(n)
        assert np.array_equal(graph.knn(points, 4), dense_knn(points, 4))
        new = min_and_median(lambda: graph.knn(points, 4), repeats)  # noqa: B023
        old = min_and_median(lambda: dense_knn(points, 4), repeats)  # noqa: B023
        print(f"{n:>5} {new[0]:>12.2f} {new[1]:>8.2f} {old[0]:>10.2f} {old[1]:>8.2f} {old[0] / new[0]:>7.1f}")


if __name__ == "__main__":
    main()
