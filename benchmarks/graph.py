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

Both sides validate the same inputs: each case's canonical edges and offsets (reverse directions
added, rows sorted by receiving robot), read once, untimed, off a ``FormationGraph``. The csgraph
side is what the package does with them, ``FormationGraph.from_offsets(...)`` (canonicalisation,
spanning tree, closure check) + ``has_spanning_tree``. The baseline does the searches in plain
Python, the algorithms of the graph code before csgraph: the spanning tree of Definition 1 by a
BFS from robot 1 with the positions propagated along it, the closure check of every edge against
those positions (eq. (11), the same tolerance), and the rooted spanning tree by a search from each
robot in turn until one reaches every robot (so ``path <-``, whose root is tried last, costs it
O(N²)). That code grew each robot's reach by numpy sweeps over all edges, one sweep per step of
distance, which is slower still on long paths; the baseline is the faster form of the same
searches. It skips the canonicalisation, which the csgraph side still pays, so the ratio is if
anything low. Both must agree on the answer and on the shape, bit for bit. A second table times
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
from carform_mj.graph import TOLERANCE, FormationGraph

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


def bfs_tree(
    n: int, edges: list[list[int]], cx: list[float], cy: list[float]
) -> tuple[list[float], list[float]]:
    """Plain-Python BFS spanning tree of the underlying undirected graph from robot 0, positions
    propagated along it: ``s_i = s_j + c_ji`` over edge ``(j, i)``, ``s_0 = 0`` [m].

    Each robot's edges, either way, are searched in row order, the tree the package builds, so the
    positions agree with its shape to the last bit.
    """
    adjacent: list[list[tuple[int, int, float]]] = [[] for _ in range(n)]
    for e, (j, i) in enumerate(edges):
        adjacent[j].append((i, e, 1.0))
        adjacent[i].append((j, e, -1.0))
    px, py = [0.0] * n, [0.0] * n
    seen = [False] * n
    seen[0] = True
    queue = deque([0])
    while queue:
        u = queue.popleft()
        for v, e, sign in adjacent[u]:
            if not seen[v]:
                seen[v] = True
                px[v] = px[u] + sign * cx[e]
                py[v] = py[u] + sign * cy[e]
                queue.append(v)
    if not all(seen):
        raise ValueError("the formation graph is not connected")
    return px, py


def baseline_validate(
    n: int, edges: np.ndarray, offsets: np.ndarray, directed: bool
) -> tuple[bool, np.ndarray]:
    """Definition 1 and the rooted-spanning-tree check of canonical ``edges``/``offsets``, in plain
    Python: the spanning tree, the closure of every cycle (each edge against the tree positions)
    and, for a directed graph, a search from each robot in turn.

    Returns:
        ``(has_spanning_tree, shape)``: the answer and the positions with centroid zero, ``(n, 2)`` [m].
    """
    rows = edges.tolist()
    cx, cy = offsets[:, 0].tolist(), offsets[:, 1].tolist()
    tol = TOLERANCE * max(1.0, max(map(abs, cx), default=0.0), max(map(abs, cy), default=0.0))
    px, py = bfs_tree(n, rows, cx, cy)
    for (j, i), ox, oy in zip(rows, cx, cy, strict=True):
        if abs(px[j] + ox - px[i]) > tol or abs(py[j] + oy - py[i]) > tol:
            raise ValueError(f"the offsets do not close a cycle through edge ({j + 1}, {i + 1})")
    positions = np.array([px, py]).T.copy()  # C order, so that the mean sums in the same order
    shape = positions - positions.mean(axis=0)  # the package's centring, for the bitwise comparison
    if not directed:
        return True, shape
    out_edges: list[list[int]] = [[] for _ in range(n)]
    for j, i in rows:
        out_edges[j].append(i)
    return any(all(bfs_reachable(n, out_edges, root)) for root in range(n)), shape


def dense_knn(points: np.ndarray, k: int) -> np.ndarray:
    """The pre-KD-tree ``graph.knn``: all n² distances, a stable sort per robot."""
    n = len(points)
    dist = np.linalg.norm(points[:, None, :] - points[None, :, :], axis=-1)
    np.fill_diagonal(dist, np.inf)
    nearest = np.argsort(dist, axis=1, kind="stable")[:, :k]
    pairs = np.stack([np.repeat(np.arange(n), k), nearest.ravel()], axis=1)
    return np.unique(np.sort(pairs, axis=1), axis=0).astype(np.int64)


def csgraph_validate(n: int, edges: np.ndarray, offsets: np.ndarray, directed: bool) -> bool:
    """What a scenario load does: build and validate the graph, then look for a rooted spanning tree."""
    return FormationGraph.from_offsets(n, edges, offsets, directed=directed).has_spanning_tree()


def canonical(n: int, pairs: np.ndarray, shape: np.ndarray, directed: bool) -> tuple[np.ndarray, np.ndarray]:
    """The validated graph's edges and offsets, the inputs both sides time (writable copies)."""
    g = FormationGraph.from_shape(n, pairs, shape, directed=directed)
    return g.edges.copy(), g.offsets.copy()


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

    # Import scipy once, untimed.
    csgraph_validate(3, *canonical(3, graph.path(3), graph.polygon(3, 1.0), True), True)
    graph.knn(grid_points(12), 4)
    print(f"graph validation (from_offsets + has_spanning_tree), min / median of {repeats} runs [ms],")
    print("ratio = python BFS / csgraph on the minima; both on the same canonical edges and offsets")
    header = ("case", "N", "csgraph min", "median", "python BFS min", "median", "ratio")
    print("{:<8} {:>5} {:>12} {:>8} {:>15} {:>8} {:>7}".format(*header))
    for n in sizes:
        for label, pairs, shape, directed in cases(n):
            edges, offsets = canonical(n, pairs, shape, directed)
            answer, positions = baseline_validate(n, edges, offsets, directed)
            g = FormationGraph.from_offsets(n, edges, offsets, directed=directed)
            assert g.has_spanning_tree() == answer and np.array_equal(g.shape(), positions), label
            new = min_and_median(lambda: csgraph_validate(n, edges, offsets, directed), repeats)  # noqa: B023
            old = min_and_median(lambda: baseline_validate(n, edges, offsets, directed), repeats)  # noqa: B023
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
