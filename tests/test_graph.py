"""Tests for carform_mj.graph: builders, spectra, Definition 1 checks and scenario parsing."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from numpy.testing import assert_allclose, assert_array_equal

from carform_mj import graph
from carform_mj.graph import FormationGraph

# The paper's example, section 4: complete graph on 3 robots, rows [j, i, cx, cy] (1-based) with
# α_i − α_j = (cx, cy).
PAPER_TABLE = {"graph": "complete", "offsets": [[2, 1, 0.0, 11.0], [3, 2, 16.5, -11.0], [3, 1, 16.5, 0.0]]}


def paper_graph() -> FormationGraph:
    return FormationGraph.from_config(PAPER_TABLE, n=3)


def shaped(n: int, pairs: np.ndarray, *, directed: bool = False) -> FormationGraph:
    """A graph on ``pairs`` whose offsets come from a regular polygon (so cycles close)."""
    return FormationGraph.from_shape(n, pairs, graph.polygon(n, 5.0), directed=directed)


def assert_offsets_satisfied(g: FormationGraph) -> None:
    d = g.shape()
    scale = max(1.0, float(np.max(np.abs(g.offsets), initial=0.0)))
    assert_allclose(d[g.edges[:, 1]] - d[g.edges[:, 0]], g.offsets, rtol=0, atol=graph.TOLERANCE * scale)


def assert_canonical(g: FormationGraph) -> None:
    assert g.edges.dtype == np.int64 and g.offsets.dtype == np.float64
    assert g.edges.shape == g.offsets.shape == (g.num_edges, 2)
    assert not g.edges.flags.writeable and not g.offsets.flags.writeable
    order = np.lexsort((g.edges[:, 0], g.edges[:, 1]))
    assert_array_equal(order, np.arange(g.num_edges))
    assert_array_equal(np.diff(g.indptr), np.bincount(g.edges[:, 1], minlength=g.n))
    if not g.directed:
        reverse = {(j, i): k for k, (j, i) in enumerate(g.edges.tolist())}
        for k, (j, i) in enumerate(g.edges.tolist()):
            assert_array_equal(g.offsets[reverse[i, j]], -g.offsets[k])


# -- topology builders -----------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("builder", "count"),
    [
        (graph.complete, lambda n: n * (n - 1) // 2),
        (graph.ring, lambda n: n if n >= 3 else n - 1),
        (graph.path, lambda n: n - 1),
        (graph.star, lambda n: n - 1),
    ],
)
@pytest.mark.parametrize("n", [1, 2, 3, 4, 7])
def test_builder_edge_counts_and_laplacian(builder, count, n):
    pairs = builder(n)
    assert pairs.dtype == np.int64 and pairs.shape == (count(n), 2)
    assert len({frozenset(p) for p in pairs.tolist()}) == len(pairs)  # each pair once
    g = shaped(n, pairs)
    assert_canonical(g)
    assert g.num_edges == 2 * len(pairs)
    lap = g.laplacian()
    assert_allclose(lap.sum(axis=1), 0.0)
    assert_array_equal(lap, lap.T)
    assert g.spectrum().dtype == np.float64


@pytest.mark.parametrize("n", [2, 3, 5, 8])
def test_complete_spectrum(n):
    expected = np.r_[0.0, np.full(n - 1, float(n))]
    assert_allclose(shaped(n, graph.complete(n)).spectrum(), expected, atol=1e-12)


@pytest.mark.parametrize("n", [3, 4, 6, 9])
def test_ring_spectrum(n):
    expected = np.sort(2 - 2 * np.cos(2 * np.pi * np.arange(n) / n))
    assert_allclose(shaped(n, graph.ring(n)).spectrum(), expected, atol=1e-12)


@pytest.mark.parametrize("n", [1, 2, 3, 6])
def test_path_spectrum(n):
    expected = 2 - 2 * np.cos(np.pi * np.arange(n) / n)
    assert_allclose(shaped(n, graph.path(n)).spectrum(), expected, atol=1e-12)


def test_star_center_and_neighbours():
    g = shaped(5, graph.star(5, center=2))
    assert_array_equal(g.neighbours(2), [0, 1, 3, 4])
    for i in (0, 1, 3, 4):
        assert_array_equal(g.neighbours(i), [2])
    with pytest.raises(ValueError, match="robot 6"):
        graph.star(5, center=5)


def test_knn_links_nearest_and_symmetrises():
    points = np.array([[0.0, 0.0], [1.0, 0.0], [3.0, 0.0], [10.0, 0.0]])
    # Nearest: 0->1, 1->0, 2->1, 3->2.
    assert_array_equal(graph.knn(points, 1), [[0, 1], [1, 2], [2, 3]])
    assert_array_equal(graph.knn(points, 3), graph.complete(4))
    with pytest.raises(ValueError, match="k"):
        graph.knn(points, 4)


def test_random_connected_is_connected_and_deterministic():
    for seed in range(20):
        pairs = graph.random_connected(7, 4, np.random.default_rng(seed))
        assert pairs.shape == (6 + 4, 2)
        assert len({tuple(p) for p in pairs.tolist()}) == len(pairs)
        shaped(7, pairs)  # raises if not connected
        assert_array_equal(pairs, graph.random_connected(7, 4, np.random.default_rng(seed)))
    assert_array_equal(graph.random_connected(5, 6, np.random.default_rng(0)), graph.complete(5))
    with pytest.raises(ValueError, match="extra_edges"):
        graph.random_connected(5, 7, np.random.default_rng(0))


# -- shape builders --------------------------------------------------------------------------------


def test_polygon_is_regular():
    pts = graph.polygon(6, 2.0, rotation=0.3)
    assert_allclose(np.linalg.norm(pts, axis=1), 2.0)
    assert_allclose(np.linalg.norm(np.diff(pts, axis=0, append=pts[:1]), axis=1), 2.0)  # side = radius
    assert_allclose(pts[0], 2.0 * np.array([np.cos(0.3), np.sin(0.3)]))


def test_line_wedge_grid():
    assert_allclose(graph.line(3, 2.0, heading=np.pi / 2), [[0, 0], [0, 2], [0, 4]], atol=1e-12)
    h = np.pi / 6
    wedge = graph.wedge(5, 2.0, h)
    assert_allclose(wedge[0], [0.0, 0.0])
    assert_allclose(wedge[1:3], [[-2 * np.cos(h), 2 * np.sin(h)], [-2 * np.cos(h), -2 * np.sin(h)]])
    assert_allclose(wedge[3:5], 2 * wedge[1:3])
    assert_allclose(graph.grid(2, 3, 1.5)[[0, 2, 3, 5]], [[0, 0], [3, 0], [0, 1.5], [3, 1.5]])


@pytest.mark.parametrize(
    ("call", "match"),
    [
        (lambda: graph.polygon(0, 1.0), "n"),
        (lambda: graph.polygon(3, -1.0), "radius"),
        (lambda: graph.line(3, 0.0), "spacing"),
        (lambda: graph.wedge(3, 1.0, 0.0), "half_angle"),
        (lambda: graph.wedge(3, 1.0, 2.0), "half_angle"),
        (lambda: graph.grid(2, 0, 1.0), "cols"),
        (lambda: graph.grid(2, 2, float("nan")), "spacing"),
    ],
)
def test_shape_builders_validate(call, match):
    with pytest.raises(ValueError, match=match):
        call()


# -- the paper's graph -----------------------------------------------------------------------------


def test_paper_graph_closes_and_has_known_marching_spectrum():
    g = paper_graph()
    assert_canonical(g)
    assert_offsets_satisfied(g)
    # α_1 − α_3 = (16.5, 0), α_2 − α_3 = α_1 − α_3 − (α_1 − α_2) = (16.5, −11).
    assert_allclose(g.relative_to(2), [[16.5, 0.0], [16.5, -11.0], [0.0, 0.0]], atol=1e-12)
    assert_allclose(g.shape().mean(axis=0), 0.0, atol=1e-12)
    eig = np.sort(np.linalg.eigvals(g.leader_matrix(2)).real)
    assert_allclose(eig, [2 - np.sqrt(3), 3.0, 2 + np.sqrt(3)])
    assert_allclose(eig, [0.268, 3.0, 3.732], atol=5e-4)
    g.check_marching(2)
    g.check_formation()


def test_from_shape_round_trip():
    shape = np.array([[3.0, 1.0], [-2.0, 4.0], [0.5, 0.5], [7.0, -1.0]])
    g = FormationGraph.from_shape(4, graph.path(4), shape)
    assert_allclose(g.shape(), shape - shape.mean(axis=0), atol=1e-12)
    assert not g.shape().flags.writeable


def test_undirected_pair_given_both_ways_is_averaged():
    g = FormationGraph.from_offsets(2, [[0, 1], [1, 0]], [[1.0, 2.0], [-1.0, -2.0 + 1e-12]])
    assert g.num_edges == 2
    assert_array_equal(g.offsets[0], -g.offsets[1])


def test_directed_graph_keeps_one_way_edges():
    g = shaped(3, graph.path(3), directed=True)
    assert_array_equal(g.edges, [[0, 1], [1, 2]])
    assert_array_equal(g.neighbours(0), np.empty(0, dtype=np.int64))
    assert_array_equal(g.laplacian(), [[0, 0, 0], [-1, 1, 0], [0, -1, 1]])
    assert g.spectrum().dtype == np.complex128
    assert_array_equal(g.reachable_from(0), [True, True, True])
    assert_array_equal(g.reachable_from(1), [False, True, True])
    assert g.has_spanning_tree()
    g.check_marching(0)


# -- Definition 1 violations ---------------------------------------------------------------------


@pytest.mark.parametrize(
    ("n", "edges", "offsets", "directed", "match"),
    [
        (
            4,
            [[0, 1], [2, 3]],
            [[1, 0], [1, 0]],
            False,
            r"not connected.*robots 3, 4 are not connected to robot 1",
        ),
        (3, [[0, 1]], [[1, 0]], False, r"robot 3 is not connected to robot 1"),
        (
            2,
            [[0, 1], [1, 0]],
            [[1, 0], [1, 0]],
            True,
            r"conflicting offsets.*edge \(1, 2\).*edge \(2, 1\)",
        ),
        (
            2,
            [[0, 1], [1, 0]],
            [[1, 0], [-1, 0.5]],
            False,
            r"conflicting offsets.*edge \(1, 2\).*\(1, 0\).*edge \(2, 1\).*\(-1, 0.5\)",
        ),
        (
            3,
            [[0, 1], [1, 2], [2, 0]],
            [[1, 0], [0, 1], [0, 0]],
            False,
            r"do not close the cycle 2 -> 3 -> 1 -> 2.*sum to \(1, 1\)",
        ),
        (3, [[0, 0]], [[0, 0]], False, r"robot 1 cannot sense itself"),
        (3, [[0, 3]], [[0, 0]], False, r"robot 4 \(index 3\) does not exist; robots are 1\.\.3"),
        (3, [[-1, 2]], [[0, 0]], False, r"robot 0 \(index -1\) does not exist"),
        (3, [[0, 1], [0, 1]], [[1, 0], [1, 0]], False, r"edge \(1, 2\) is listed twice"),
        (3, [[0, 1]], [[1, 0], [0, 0]], False, r"offsets: expected shape \(1, 2\)"),
        (2, [[0, 1]], [[np.inf, 0]], False, r"offsets row 0"),
        (2, [[0.0, 1.0]], [[1, 0]], False, r"integer"),
        (0, [], [], False, r"n: expected an integer >= 1"),
    ],
)
def test_invalid_graphs_name_the_culprit(n, edges, offsets, directed, match):
    with pytest.raises(ValueError, match=match):
        FormationGraph.from_offsets(n, edges, offsets, directed=directed)


def test_open_cycle_in_larger_graph_reports_a_closed_robot_sequence():
    shape = graph.polygon(5, 3.0)
    edges = graph.complete(5)
    offsets = shape[edges[:, 1]] - shape[edges[:, 0]]
    offsets[7] += [0.0, 0.25]
    with pytest.raises(ValueError, match=r"cycle (\d) -> (\d -> )+\1 .*0\.25") as info:
        FormationGraph.from_offsets(5, edges, offsets)
    j, i = edges[7] + 1
    assert f"{j} -> {i}" in str(info.value) or f"{i} -> {j}" in str(info.value)


def test_directed_without_spanning_tree():
    # Robots 1 and 3 both feed robot 2 but nobody informs them: two leaderless groups.
    g = shaped(3, np.array([[0, 1], [2, 1]]), directed=True)
    assert not g.has_spanning_tree()
    with pytest.raises(ValueError, match=r"no rooted spanning tree.*\{1\} and \{3\}"):
        g.check_formation()


def test_marching_leader_must_reach_everyone():
    g = shaped(3, graph.path(3), directed=True)
    with pytest.raises(ValueError, match=r"robot 1 never receive.*leader's \(robot 2\)"):
        g.check_marching(1)
    with pytest.raises(ValueError, match=r"robot 4"):
        g.check_marching(3)


def test_index_arguments_are_validated():
    g = paper_graph()
    for call in (g.neighbours, g.leader_matrix, g.relative_to, g.reachable_from):
        with pytest.raises(ValueError, match=r"robot 4 \(index 3\) does not exist"):
            call(3)


# -- scenario parsing ------------------------------------------------------------------------------


def test_config_variants_agree_with_shape():
    shape = [[0.0, 0.0], [2.0, 0.0], [2.0, 3.0], [0.0, 3.0]]
    by_shape = FormationGraph.from_config({"graph": "ring", "shape": shape}, n=4)
    rows = [
        [j, i, shape[i - 1][0] - shape[j - 1][0], shape[i - 1][1] - shape[j - 1][1]]
        for j, i in ((1, 2), (3, 2))
    ]
    rows += [[3, 4, -2.0, 0.0], [1, 4, 0.0, 3.0]]
    by_offsets = FormationGraph.from_config({"edges": [[1, 2], [2, 3], [3, 4], [4, 1]], "offsets": rows}, n=4)
    assert_allclose(by_offsets.shape(), by_shape.shape(), atol=1e-12)
    assert_array_equal(by_offsets.edges, by_shape.edges)

    star = FormationGraph.from_config({"graph": "star", "center": 2, "shape": shape}, n=4)
    assert_array_equal(star.neighbours(1), [0, 2, 3])

    directed = FormationGraph.from_config({"graph": "path", "directed": True, "shape": shape}, n=4)
    assert directed.directed and directed.num_edges == 3
    directed.check_marching(0)


@pytest.mark.parametrize(
    ("table", "match"),
    [
        ({"graf": "ring", "shape": [[0, 0]] * 3}, r"^formation\.graf: unknown key; did you mean 'graph'"),
        (
            {"offsets": PAPER_TABLE["offsets"], "shape": [[0, 0]] * 3},
            r"^formation: both 'offsets' and 'shape' are given",
        ),
        ({"graph": "ring"}, r"^formation: no formation given"),
        (
            {"graph": "ring", "edges": [[1, 2]], "shape": [[0, 0]] * 3},
            r"^formation\.edges: cannot be combined",
        ),
        ({"graph": "hexagon", "shape": [[0, 0]] * 3}, r"^formation\.graph: 'hexagon' is not known"),
        ({"graph": "ring", "center": 2, "shape": [[0, 0]] * 3}, r"^formation\.center: only applies"),
        (
            {"offsets": PAPER_TABLE["offsets"][:2]},
            r"^formation\.offsets: no offset for edge \(1, 3\); add a row \[j, i, cx, cy\].*'shape'",
        ),
        (
            {"graph": "path", "offsets": PAPER_TABLE["offsets"]},
            r"^formation\.offsets\[2\]: robots 3 and 1 are not linked by an edge; "
            r"add the edge \[3, 1\].*'shape'",
        ),
        (
            {"edges": [[1, 2], [2, 3]], "directed": True, "offsets": [[2, 1, 0, 1], [2, 3, 0, 1]]},
            r"^formation\.offsets\[0\]: .*directed.*give this offset as \[1, 2, -cx, -cy\]",
        ),
        (
            {"edges": [[0, 1], [1, 2]], "shape": [[0, 0]] * 3},
            r"^formation\.edges\[0\]: robot numbers start at 1",
        ),
        ({"offsets": [[0, 1, 0.0, 11.0]]}, r"^formation\.offsets\[0\]: robot numbers start at 1"),
        ({"offsets": [[2, 1, 0.0]]}, r"^formation\.offsets\[0\]: expected a row \[j, i, cx, cy\]"),
        ({"edges": [[1, 2, 3]], "shape": [[0, 0]] * 3}, r"^formation\.edges\[0\]: expected a row \[j, i\]"),
        ({"edges": [[1, 4]], "shape": [[0, 0]] * 3}, r"^formation\.edges\[0\]: robot 4 does not exist"),
        ({"edges": [[2, 2]], "shape": [[0, 0]] * 3}, r"^formation\.edges\[0\]: robot 2 cannot sense itself"),
        (
            {"edges": [[1, 2], [2, 1], [2, 3]], "shape": [[0, 0]] * 3},
            r"^formation\.edges\[1\]: repeats formation\.edges\[0\]",
        ),
        ({"offsets": [[2, 1, "0", 11.0]]}, r"^formation\.offsets\[0\]: cx and cy must be numbers"),
        ({"shape": [[0, 0]] * 2}, r"^formation\.shape: expected an array of shape \(3 x 2\)"),
        (
            {"edges": [[1, 2]], "shape": [[0, 0]] * 3},
            r"^formation: the formation graph is not connected.*robot 3 is not connected to robot 1",
        ),
        (
            {"offsets": [[2, 1, 0.0, 11.0], [3, 2, 16.5, -11.0], [3, 1, 16.5, 1.0]]},
            r"^formation: the offsets do not close the cycle .*sum to",
        ),
        (
            {"offsets": [[2, 1, 0.0, 11.0], [1, 2, 0.0, 11.0], [3, 2, 16.5, -11.0], [3, 1, 16.5, 0.0]]},
            r"^formation: conflicting offsets",
        ),
        ("complete", r"^formation: expected a table"),
        ({"directed": "yes", "shape": [[0, 0]] * 3}, r"^formation\.directed: expected true or false"),
    ],
)
def test_config_errors_start_with_key_path(table, match):
    with pytest.raises(ValueError, match=match):
        FormationGraph.from_config(table, n=3)


# -- property test: valid graph or ValueError, nothing else --------------------------------------

junk = st.one_of(
    st.none(),
    st.booleans(),
    st.integers(-3, 10),
    st.floats(allow_nan=True, allow_infinity=True),
    st.text(max_size=4),
    st.lists(st.integers(-1, 9), max_size=4),
    st.dictionaries(st.text(max_size=3), st.integers(), max_size=2),
)
coordinate = st.floats(-1e3, 1e3, allow_nan=False)


@st.composite
def offsets_case(draw):
    """(n, edges, offsets, directed): connected or arbitrary edges, sometimes with a bad row;
    offsets from a shape (closing), from a shape with one row nudged, or random."""
    n = draw(st.integers(1, 8))
    robot = st.integers(0, n - 1)
    if draw(st.booleans()):
        extra = draw(st.integers(0, (n - 1) * (n - 2) // 2))
        pairs = graph.random_connected(n, extra, np.random.default_rng(draw(st.integers(0, 2**32 - 1))))
        flips = draw(st.lists(st.booleans(), min_size=len(pairs), max_size=len(pairs)))
        edges = [(i, j) if flip else (j, i) for (j, i), flip in zip(pairs.tolist(), flips, strict=True)]
    else:
        edges = draw(st.lists(st.tuples(robot, robot), unique=draw(st.booleans()), max_size=12))
    if edges and draw(st.integers(0, 4)) == 0:
        # One row that is a self-loop, a repeat, or names a robot that does not exist.
        bad = draw(st.sampled_from([(0, 0), edges[0], (0, -1), (0, n), (n + 5, 0)]))
        edges[draw(st.integers(0, len(edges) - 1))] = bad
    edges_arr = np.array(edges, dtype=np.int64).reshape(-1, 2)
    mode = draw(st.sampled_from(["shape", "nudged", "random"]))
    if mode != "random" and ((edges_arr >= 0) & (edges_arr < n)).all():
        shape = np.array(draw(st.lists(st.tuples(coordinate, coordinate), min_size=n, max_size=n)))
        offsets = shape[edges_arr[:, 1]] - shape[edges_arr[:, 0]]
        if mode == "nudged" and len(edges):
            offsets[draw(st.integers(0, len(edges) - 1))] += draw(st.tuples(coordinate, coordinate))
    else:
        rows = st.lists(st.tuples(coordinate, coordinate), min_size=len(edges), max_size=len(edges))
        offsets = np.array(draw(rows))
    return n, edges_arr, offsets.reshape(-1, 2), draw(st.booleans())


@st.composite
def config_case(draw):
    """(n, table) mixing plausible and junk values for every key."""
    n = draw(st.integers(1, 8))
    robot = st.integers(0, n + 1)
    number = st.one_of(coordinate, st.integers(-5, 5))
    shape_rows = st.lists(st.tuples(coordinate, coordinate), min_size=n, max_size=n)
    values = {
        "graph": st.one_of(st.sampled_from([*graph.GRAPH_NAMES, "grid"]), junk),
        "edges": st.one_of(st.lists(st.lists(robot, min_size=1, max_size=3), max_size=8), junk),
        "directed": st.one_of(st.booleans(), junk),
        "center": st.one_of(robot, junk),
        "offsets": st.one_of(
            st.lists(
                st.one_of(st.tuples(robot, robot, number, number).map(list), st.lists(number, max_size=5)),
                max_size=8,
            ),
            junk,
        ),
        "shape": st.one_of(shape_rows.map(lambda rows: [list(r) for r in rows]), junk),
        "extra": junk,
    }
    keys = draw(st.lists(st.sampled_from(sorted(values)), unique=True, max_size=4))
    table = {key: draw(values[key]) for key in keys}
    if draw(st.booleans()):
        # A table that should load: a builder's pairs with offsets read off a random shape.
        name = draw(st.sampled_from(graph.GRAPH_NAMES))
        shape = np.array(draw(shape_rows))
        pairs = {"complete": graph.complete, "ring": graph.ring, "path": graph.path, "star": graph.star}[
            name
        ](n)
        c = shape[pairs[:, 1]] - shape[pairs[:, 0]]
        table = {
            "graph": name,
            "offsets": [[int(j) + 1, int(i) + 1, *map(float, v)] for (j, i), v in zip(pairs, c, strict=True)],
        }
    return n, table


@settings(max_examples=200, deadline=None)
@given(offsets_case())
def test_from_offsets_returns_valid_graph_or_value_error(case):
    n, edges, offsets, directed = case
    try:
        g = FormationGraph.from_offsets(n, edges, offsets, directed=directed)
    except ValueError:
        return
    assert_canonical(g)
    assert_offsets_satisfied(g)


@settings(max_examples=200, deadline=None)
@given(config_case())
def test_from_config_returns_valid_graph_or_value_error(case):
    n, table = case
    try:
        g = FormationGraph.from_config(table, n)
    except ValueError as err:
        assert str(err).startswith("formation")
        return
    assert g.n == n
    assert_canonical(g)
    assert_offsets_satisfied(g)


# -- graph searches (scipy.sparse.csgraph) against brute force -----------------------------------


def reference_tree(n: int, edges: np.ndarray, offsets: np.ndarray):
    """The plain-Python breadth-first tree that graph._spanning_tree must reproduce bit for bit:
    robot u's edges (either way) searched in row order, the first one reaching a robot wins.
    Returns (positions, parent, depth), or None if robot 0 does not reach every robot."""
    adjacent: list[list[tuple[int, int, float]]] = [[] for _ in range(n)]
    for e, (j, i) in enumerate(edges.tolist()):
        adjacent[j].append((i, e, 1.0))
        adjacent[i].append((j, e, -1.0))
    positions = np.zeros((n, 2))
    parent, depth = [-1] * n, [-1] * n
    depth[0] = 0
    queue = [0]
    for u in queue:
        for v, e, sign in adjacent[u]:
            if depth[v] < 0:
                depth[v], parent[v] = depth[u] + 1, u
                positions[v] = positions[u] + sign * offsets[e]
                queue.append(v)
    return None if min(depth) < 0 else (positions, parent, depth)


def reference_reach(n: int, edges: np.ndarray) -> np.ndarray:
    """reach[r, v]: robot r's information reaches robot v along edges (j -> i), by boolean closure."""
    reach = np.eye(n, dtype=bool)
    reach[edges[:, 0], edges[:, 1]] = True
    while True:
        grown = reach | ((reach.astype(np.int64) @ reach.astype(np.int64)) > 0)
        if np.array_equal(grown, reach):
            return reach
        reach = grown


def reference_groups(reach: np.ndarray) -> list[list[int]]:
    """Robots no outsider informs, as mutually reaching groups sorted by their lowest robot."""
    n = len(reach)
    heads = [v for v in range(n) if all(reach[v, u] for u in range(n) if reach[u, v])]
    groups: list[list[int]] = []
    for v in heads:
        if not any(reach[group[0], v] for group in groups):
            groups.append([u for u in heads if reach[u, v] and reach[v, u]])
    return groups


def random_case(rng: np.random.Generator):
    """(n, edges, offsets, directed): sparse or dense, connected or not, some pairs both ways
    (with offsets that agree to within rounding, so the choice of tree edge shows in the bits)."""
    n = int(rng.integers(1, 25))
    if rng.random() < 0.5:
        pairs = graph.random_connected(n, int(rng.integers(0, (n - 1) * (n - 2) // 2 + 1) // 3), rng)
    else:
        pairs = rng.integers(0, n, (int(rng.integers(0, 2 * n + 1)), 2))
        pairs = np.unique(np.sort(pairs[pairs[:, 0] != pairs[:, 1]], axis=1), axis=0)
    flip = rng.random(len(pairs)) < 0.5
    edges = np.where(flip[:, None], pairs[:, ::-1], pairs)
    directed = bool(rng.random() < 0.7)
    if directed and len(edges):
        twice = edges[rng.random(len(edges)) < 0.3]
        edges = np.concatenate([edges, twice[:, ::-1]])
    edges = edges[rng.permutation(len(edges))].reshape(-1, 2)
    shape = rng.normal(0.0, 10.0, (n, 2))
    offsets = shape[edges[:, 1]] - shape[edges[:, 0]] + rng.normal(0.0, 1e-12, (len(edges), 2))
    return n, edges, offsets, directed


def test_graph_searches_agree_with_brute_force():
    rng = np.random.default_rng(20240611)
    seen = {"disconnected": 0, "undirected": 0, "rooted": 0, "unrooted": 0}
    for _ in range(400):
        n, edges, offsets, directed = random_case(rng)
        tol = graph._tolerance(offsets)
        canon_edges, canon_offsets = graph._canonical(graph._as_edges(edges, n), offsets, directed, tol)
        expected = reference_tree(n, canon_edges, canon_offsets)
        if expected is None:
            seen["disconnected"] += 1
            unreached = np.flatnonzero(~reference_reach(n, np.concatenate([edges, edges[:, ::-1]]))[0])
            listed = ", ".join(str(v + 1) for v in unreached)
            with pytest.raises(
                ValueError, match=rf"not connected \(Definition 1 \(1\)\): robots? {listed} (is|are)"
            ):
                FormationGraph.from_offsets(n, edges, offsets, directed=directed)
            continue
        positions, parent, depth = graph._spanning_tree(n, canon_edges, canon_offsets)
        assert positions.tobytes() == expected[0].tobytes()
        assert (parent, depth) == (expected[1], expected[2])

        g = FormationGraph.from_offsets(n, edges, offsets, directed=directed)
        reach = reference_reach(n, g.edges)
        for root in range(n):
            assert_array_equal(g.reachable_from(root), reach[root])
            if reach[root].all():
                g.check_marching(root)
            else:
                missed = ", ".join(str(v + 1) for v in np.flatnonzero(~reach[root]))
                with pytest.raises(ValueError, match=rf"^robots? {missed} never receives? the leader's"):
                    g.check_marching(root)
        rooted = bool(reach.all(axis=1).any())
        assert g.has_spanning_tree() == rooted
        seen["undirected" if not directed else "rooted" if rooted else "unrooted"] += 1
        if rooted:
            g.check_formation()
        else:
            groups = reference_groups(reach)
            listed = " and ".join("{" + ", ".join(str(u + 1) for u in group) + "}" for group in groups)
            j, i = groups[0][0] + 1, groups[1][0] + 1
            with pytest.raises(ValueError, match=r"no rooted spanning tree") as info:
                g.check_formation()
            assert f"the robot groups {listed} receive no information" in str(info.value)
            assert str(info.value).endswith(f"e.g. edge ({j}, {i}): robot {i} senses robot {j}")
    assert min(seen.values()) >= 20, seen  # every kind of graph was exercised


def test_open_cycle_is_named_along_the_reference_tree():
    # Which cycle an open formation reports depends on the spanning tree; the tree must be the
    # plain breadth-first one, so the message is the one that tree gives.
    rng = np.random.default_rng(7)
    for _ in range(150):
        n, edges, offsets, directed = random_case(rng)
        if len(edges) == 0:
            continue
        offsets[rng.integers(len(edges))] += rng.normal(0.0, 1.0, 2)
        tol = graph._tolerance(offsets)
        try:
            canon = graph._canonical(graph._as_edges(edges, n), offsets, directed, tol)
        except ValueError:
            continue  # the nudge made a two-way pair conflict
        expected = reference_tree(n, *canon)
        if expected is None:
            continue
        try:
            graph._check_closed(*canon, *expected, tol, directed)
        except ValueError as err:
            message = str(err)
        else:
            continue  # the nudged edge is on no cycle
        with pytest.raises(ValueError) as info:
            FormationGraph.from_offsets(n, edges, offsets, directed=directed)
        assert str(info.value) == message


def test_sensing_matrix_is_built_once():
    g = shaped(4, graph.path(4), directed=True)
    assert g._sensing is None  # not built until a search needs it
    g.reachable_from(1)
    matrix = g._sensing
    g.has_spanning_tree()
    g.check_marching(0)
    assert g._sensing is matrix


def test_directed_path_both_ways_and_ring():
    for n in (1, 2, 5, 40):
        forward = shaped(n, graph.path(n), directed=True)
        backward = shaped(n, graph.path(n)[:, ::-1], directed=True)
        assert forward.has_spanning_tree() and backward.has_spanning_tree()
        forward.check_marching(0)
        backward.check_marching(n - 1)
        if n > 1:
            with pytest.raises(ValueError, match=r"leader's \(robot 1\)"):
                backward.check_marching(0)
    ring = shaped(6, graph.ring(6), directed=True)
    for leader in range(6):
        ring.check_marching(leader)


# -- kNN against brute force -------------------------------------------------------------------------


def brute_knn(points: np.ndarray, k: int) -> np.ndarray:
    """Each robot's k nearest others by (distance, index), symmetrised: unique sorted pairs j < i."""
    n = len(points)
    dist = np.linalg.norm(points[:, None, :] - points[None, :, :], axis=-1)
    pairs = set()
    for a in range(n):
        for b in sorted((b for b in range(n) if b != a), key=lambda b: (dist[a, b], b))[:k]:
            pairs.add((min(a, b), max(a, b)))
    return np.array(sorted(pairs), dtype=np.int64).reshape(-1, 2)


@pytest.mark.parametrize("layout", ["random", "lattice", "duplicates", "circle", "grid", "tiny", "huge"])
def test_knn_equals_brute_force_including_ties(layout):
    rng = np.random.default_rng(sum(map(ord, layout)))
    for _ in range(25):
        n = int(rng.integers(2, 45))
        if layout == "random":
            points = rng.normal(0.0, 5.0, (n, 2))
        elif layout == "lattice":  # integer coordinates: many equal distances
            points = rng.integers(0, 6, (n, 2)).astype(np.float64)
        elif layout == "duplicates":  # robots on the same spot (distance 0)
            points = rng.integers(0, 3, (n, 2)).astype(np.float64)
        elif layout == "circle":  # a centre robot equidistant from all others
            points = np.concatenate([np.zeros((1, 2)), graph.polygon(max(n - 1, 1), 4.0)])
            n = len(points)
        elif layout == "grid":
            points = graph.grid(int(rng.integers(1, 7)), int(rng.integers(2, 8)), 1.5)
            n = len(points)
        elif layout == "tiny":  # squared distances underflow
            points = rng.integers(0, 4, (n, 2)) * 1e-170
        else:  # beyond the KD-tree's range: the dense path
            points = rng.integers(0, 4, (n, 2)) * 3e152
        k = int(rng.integers(1, n))
        assert_array_equal(graph.knn(points, k), brute_knn(points, k))


def test_knn_matches_on_the_shipped_group_layouts():
    # The layouts of scenarios/group_*.py and the benchmarks: 4-NN on grids, jittered or not.
    jittered = graph.grid(15, 20, 10.0) + np.random.default_rng(2).uniform(-2.5, 2.5, (300, 2))
    for points in (graph.grid(5, 6, 8.0), graph.grid(10, 10, 8.0), jittered):
        for k in (3, 4):
            assert_array_equal(graph.knn(points, k), brute_knn(points, k))


def reference_canonical_error(edges: np.ndarray, offsets: np.ndarray, tol: float) -> str | None:
    """The repeated-row and conflicting-offset checks as a plain loop over the rows."""
    row_of: dict[tuple[int, int], int] = {}
    for row, (j, i) in enumerate(edges.tolist()):
        if (j, i) in row_of:
            return f"edge ({j + 1}, {i + 1}) is listed twice (edges rows {row_of[j, i]} and {row})"
        row_of[j, i] = row
    for (j, i), row in row_of.items():
        reverse = row_of.get((i, j))
        if reverse is not None and j < i and np.max(np.abs(offsets[row] + offsets[reverse])) > tol:
            return f"conflicting offsets (Definition 1 (2)): edge ({j + 1}, {i + 1}) has"
    return None


def test_repeated_and_conflicting_rows_are_reported_as_a_row_by_row_scan_would():
    rng = np.random.default_rng(3)
    seen = {"repeat": 0, "conflict": 0, "none": 0}
    for _ in range(600):
        n = int(rng.integers(2, 9))
        edges = rng.integers(0, n, (int(rng.integers(1, 3 * n)), 2))
        edges = edges[edges[:, 0] != edges[:, 1]].reshape(-1, 2)
        if rng.random() < 0.6:
            edges = np.unique(edges, axis=0)
            edges = edges[rng.permutation(len(edges))]
        shape = rng.normal(0.0, 5.0, (n, 2))
        offsets = shape[edges[:, 1]] - shape[edges[:, 0]]
        if rng.random() < 0.5:  # nudge some rows: several two-way pairs may disagree
            nudged = rng.random(len(edges)) < 0.4
            offsets[nudged] += rng.normal(0.0, 1.0, (int(nudged.sum()), 2))
        directed = bool(rng.random() < 0.5)
        expected = reference_canonical_error(edges, offsets, graph._tolerance(offsets))
        seen["none" if expected is None else "repeat" if "twice" in expected else "conflict"] += 1
        try:
            graph._canonical(edges, offsets, directed, graph._tolerance(offsets))
        except ValueError as err:
            assert expected is not None and str(err).startswith(expected)
        else:
            assert expected is None
    assert min(seen.values()) >= 50, seen
