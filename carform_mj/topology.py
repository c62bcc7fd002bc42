"""Inputs of a formation graph: graph builders, shapes, argument checks, ``[formation]`` table parsing.

Every function here returns plain arrays in the conventions of :mod:`carform_mj.graph` (robots
``0 .. n-1``, edge rows ``(j, i)``: robot i senses robot j, offsets and shapes in metres in world
axes); the graph validates them (Definition 1). :mod:`carform_mj.graph` re-exports the builders and
shapes, so ``graph.ring``, ``graph.polygon``, ... keep working. :func:`knn` imports
``scipy.spatial`` on first use (about 0.2 s).
"""

from __future__ import annotations

import itertools
import math
import numbers
from collections.abc import Mapping
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from carform_mj import validation

__all__ = [
    "GRAPH_NAMES",
    "as_points",
    "check_count",
    "check_finite",
    "check_index",
    "check_positive",
    "complete",
    "config_edges",
    "config_offsets",
    "grid",
    "knn",
    "line",
    "numeric_array",
    "path",
    "polygon",
    "random_connected",
    "ring",
    "star",
    "wedge",
]

# KDTree squares coordinate differences and refuses data whose squares could overflow; points
# beyond this (absurd, but accepted) take knn's dense path instead.
_KDTREE_MAX_COORDINATE = 1e150  # [m]

GRAPH_NAMES = ("complete", "ring", "path", "star")
"""Values of a ``[formation]`` table's ``graph`` key, each the builder of that name."""


# -- topology builders -------------------------------------------------------------------------------
# Each returns the undirected pairs once, as (E, 2) int64 rows (j, i), 0-based, ready for
# FormationGraph.from_offsets / from_shape.


def complete(n: int) -> np.ndarray:
    """Every pair of robots, rows ``(j, i)`` with ``j < i``: shape (n(n−1)/2, 2), int64."""
    n = check_count(n, "n")
    return np.stack(np.triu_indices(n, k=1), axis=1).astype(np.int64)


def path(n: int) -> np.ndarray:
    """Chain ``0 – 1 – … – n−1``, rows ``(k, k+1)``: shape (n−1, 2), int64."""
    n = check_count(n, "n")
    k = np.arange(n - 1, dtype=np.int64)
    return np.stack([k, k + 1], axis=1)


def ring(n: int) -> np.ndarray:
    """Cycle ``0 – 1 – … – n−1 – 0``, rows ``(k, k+1 mod n)``: shape (n, 2), int64.

    A ring needs n >= 3; for n <= 2 it degenerates to :func:`path` (a pair cannot be linked twice).
    """
    n = check_count(n, "n")
    if n < 3:
        return path(n)
    k = np.arange(n, dtype=np.int64)
    return np.stack([k, (k + 1) % n], axis=1)


def star(n: int, center: int = 0) -> np.ndarray:
    """Hub ``center`` linked to every other robot, rows ``(center, k)``: shape (n−1, 2), int64."""
    n = check_count(n, "n")
    center = check_index(center, n, "center")
    others = np.delete(np.arange(n, dtype=np.int64), center)
    return np.stack([np.full_like(others, center), others], axis=1)


def knn(points: ArrayLike, k: int) -> np.ndarray:
    """Link each robot to its ``k`` nearest by position, symmetrised.

    Nearest means by the distance ``np.linalg.norm(points[a] − points[b])``, ties broken by the
    lower index, exactly: a KD-tree only proposes the candidates.

    Args:
        points: ``(n, 2)`` robot positions [m].
        k: neighbours per robot, ``1 <= k <= n − 1``.

    Returns:
        ``(E, 2)`` int64 unique pairs ``(j, i)`` with ``j < i``, sorted. The result is not connected
        in general (two far-apart clusters stay apart).

    Raises:
        ValueError: if ``points`` is not an ``(n, 2)`` array of finite numbers or ``k`` is out of range.
    """
    pts = as_points(points, None, "points")
    n = len(pts)
    if isinstance(k, bool) or not isinstance(k, numbers.Integral) or not 1 <= k <= n - 1:
        raise ValueError(f"k: expected an integer from 1 to n − 1 = {n - 1}, got {k!r}")
    k = int(k)
    if np.max(np.abs(pts)) > _KDTREE_MAX_COORDINATE:
        rows, nearest = _knn_dense(pts, k)
    else:
        rows, nearest = _knn_tree(pts, k)
    pairs = np.stack([rows, nearest], axis=1)
    return np.unique(np.sort(pairs, axis=1), axis=0).astype(np.int64)


def _knn_dense(pts: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    """Each robot's ``k`` nearest others from all n² distances: rows ``(robot, neighbour)``."""
    n = len(pts)
    dist = np.linalg.norm(pts[:, None, :] - pts[None, :, :], axis=-1)
    np.fill_diagonal(dist, np.inf)
    nearest = np.argsort(dist, axis=1, kind="stable")[:, :k]
    return np.repeat(np.arange(n), k), nearest.ravel()


def _knn_tree(pts: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    """What :func:`_knn_dense` returns (up to row order), from the candidates of a KD-tree.

    The tree's distances may differ from numpy's by an ulp and it breaks ties its own way, so it
    only bounds the search: the distance to a robot's (k+1)-th nearest point, the robot itself
    counted, is at least that to its k-th nearest other robot, so every robot within it (with slack
    for the ulps) is a candidate. The candidates are then ranked by the exact distance and index.
    """
    from scipy.spatial import KDTree

    n = len(pts)
    tree = KDTree(pts)
    bound = tree.query(pts, k=[k + 1])[0][:, 0]
    # Relative slack for rounding; absolute slack for squares that underflow (distances < 1e-154 m).
    radius = bound * (1.0 + 1e-9) + 1e-100
    found = tree.query_ball_point(pts, radius, return_sorted=False)
    counts = np.fromiter(map(len, found), dtype=np.int64, count=n)
    rows = np.repeat(np.arange(n), counts)
    cols = np.fromiter(itertools.chain.from_iterable(found), dtype=np.int64, count=int(counts.sum()))
    others = rows != cols
    rows, cols = rows[others], cols[others]
    # The very expression of _knn_dense, so that equal distances are equal here too.
    dist = np.linalg.norm(pts[rows] - pts[cols], axis=-1)
    order = np.lexsort((cols, dist, rows))
    rows, cols = rows[order], cols[order]
    start = np.concatenate(([0], np.cumsum(np.bincount(rows, minlength=n))[:-1]))
    first_k = np.arange(len(rows)) - start[rows] < k
    return rows[first_k], cols[first_k]


def random_connected(n: int, extra_edges: int, rng: np.random.Generator) -> np.ndarray:
    """A random connected graph: a random spanning tree plus ``extra_edges`` other random pairs.

    The tree attaches the robots in a random order, each to a uniformly chosen robot attached
    before it; the extra pairs are drawn uniformly without replacement from the rest.

    Args:
        n: number of robots, >= 1.
        extra_edges: pairs beyond the tree, ``0 <= extra_edges <= (n−1)(n−2)/2``.
        rng: source of randomness; the result depends only on its state.

    Returns:
        ``(n − 1 + extra_edges, 2)`` int64 unique pairs ``(j, i)`` with ``j < i``, sorted.

    Raises:
        ValueError: if ``n`` or ``extra_edges`` is out of range.
        TypeError: if ``rng`` is not a ``numpy.random.Generator``.
    """
    n = check_count(n, "n")
    room = (n - 1) * (n - 2) // 2
    if (
        isinstance(extra_edges, bool)
        or not isinstance(extra_edges, numbers.Integral)
        or not 0 <= extra_edges <= room
    ):
        raise ValueError(
            f"extra_edges: expected an integer from 0 to {room} for {n} robots, got {extra_edges!r}"
        )
    if not isinstance(rng, np.random.Generator):
        raise TypeError(f"rng: expected a numpy.random.Generator, got {type(rng).__name__}")
    order = rng.permutation(n)
    attach_to = order[rng.integers(0, np.arange(1, n))]
    tree = np.sort(np.stack([attach_to, order[1:]], axis=1), axis=1)
    candidates = complete(n)
    # Pair (a, b) with a < b encoded as a * n + b to test membership in the tree.
    others = candidates[~np.isin(candidates @ [n, 1], tree @ [n, 1])]
    extra = others[rng.choice(len(others), size=int(extra_edges), replace=False)]
    return np.unique(np.concatenate([tree, extra]), axis=0).astype(np.int64)


# -- shape builders ----------------------------------------------------------------------------------
# Each returns desired α positions, (n, 2) float64 [m], up to translation, for from_shape.


def polygon(n: int, radius: float, rotation: float = 0.0) -> np.ndarray:
    """Vertices of a regular n-gon centred at the origin, counter-clockwise.

    Robot k sits at angle ``rotation + 2πk/n`` [rad] at distance ``radius`` > 0 [m].
    """
    n = check_count(n, "n")
    radius = check_positive(radius, "radius")
    rotation = check_finite(rotation, "rotation")
    angle = rotation + 2.0 * np.pi * np.arange(n) / n
    return radius * np.stack([np.cos(angle), np.sin(angle)], axis=1)


def line(n: int, spacing: float, heading: float = 0.0) -> np.ndarray:
    """Robots in a line: robot k at ``k · spacing`` along the direction at angle ``heading`` [rad].

    ``heading = π`` gives a column behind robot 0 for travel along +x, ``heading = π/2`` a line
    abreast. ``spacing`` > 0 [m].
    """
    n = check_count(n, "n")
    spacing = check_positive(spacing, "spacing")
    heading = check_finite(heading, "heading")
    direction = np.array([np.cos(heading), np.sin(heading)])
    return spacing * np.arange(n)[:, None] * direction


def wedge(n: int, spacing: float, half_angle: float) -> np.ndarray:
    """A V / chevron: robot 0 at the apex (origin), the arms trailing backwards along −x.

    Robots ``2m − 1`` and ``2m`` are at distance ``m · spacing`` from the apex on the left (+y)
    and right (−y) arm respectively, each arm at ``half_angle`` from the −x axis.

    Args:
        n: number of robots, >= 1.
        spacing: distance between consecutive robots on an arm [m], > 0.
        half_angle: angle of each arm from −x [rad], ``0 < half_angle <= π/2`` (π/2: a line abreast).

    Returns:
        ``(n, 2)`` positions [m].

    Raises:
        ValueError: if an argument is out of range.
    """
    n = check_count(n, "n")
    spacing = check_positive(spacing, "spacing")
    half_angle = check_finite(half_angle, "half_angle")
    if not 0.0 < half_angle <= np.pi / 2:
        raise ValueError(
            f"half_angle: must be in (0, π/2] rad so that the arms trail backwards, got {half_angle!r}"
        )
    k = np.arange(1, n)
    rank = (k + 1) // 2
    side = np.where(k % 2 == 1, 1.0, -1.0)  # odd robots on the left arm
    arms = np.stack([-rank * np.cos(half_angle), side * rank * np.sin(half_angle)], axis=1)
    return spacing * np.concatenate([np.zeros((1, 2)), arms])


def grid(rows: int, cols: int, spacing: float) -> np.ndarray:
    """A rows × cols grid, row-major: robot ``r · cols + c`` at ``(c · spacing, r · spacing)`` [m]."""
    rows = check_count(rows, "rows")
    cols = check_count(cols, "cols")
    spacing = check_positive(spacing, "spacing")
    r, c = np.divmod(np.arange(rows * cols), cols)
    return spacing * np.stack([c, r], axis=1).astype(np.float64)


# -- argument checks ---------------------------------------------------------------------------------
# Shared with carform_mj.graph. Each raises ValueError("NAME: ...") naming the argument.


def check_count(value: Any, name: str) -> int:
    """``value`` as an int, checked to be an integer >= 1 (not a bool): a number of robots, rows, ..."""
    if isinstance(value, bool) or not isinstance(value, numbers.Integral) or value < 1:
        raise ValueError(f"{name}: expected an integer >= 1, got {value!r}")
    return int(value)


def check_index(value: Any, n: int, name: str) -> int:
    """``value`` as an int, checked to be a 0-based robot index ``0 .. n-1`` (the message numbers from 1)."""
    if isinstance(value, bool) or not isinstance(value, numbers.Integral):
        raise ValueError(f"{name}: expected an integer robot index, got {value!r}")
    if not 0 <= value < n:
        raise ValueError(
            f"{name}: robot {value + 1} (index {value}) does not exist; "
            f"robots are 1..{n} (indices 0..{n - 1})"
        )
    return int(value)


def check_finite(value: Any, name: str) -> float:
    """``value`` as a float, checked to be a finite real number (not a bool)."""
    if isinstance(value, bool) or not isinstance(value, numbers.Real) or not math.isfinite(value):
        raise ValueError(f"{name}: expected a finite number, got {value!r}")
    return float(value)


def check_positive(value: Any, name: str) -> float:
    """``value`` as a float, checked to be finite and > 0."""
    value = check_finite(value, name)
    if value <= 0:
        raise ValueError(f"{name}: must be > 0, got {value!r}")
    return value


def numeric_array(value: Any, name: str, expected: str) -> np.ndarray:
    """``np.asarray(value)`` if it holds numbers only; an empty input counts as any shape."""
    try:
        arr = np.asarray(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name}: expected {expected} (rows of equal length)") from None
    if arr.size > 0 and arr.dtype.kind not in "iuf":
        raise ValueError(f"{name}: expected {expected} of numbers, got dtype {arr.dtype}")
    return arr


def as_points(value: Any, n: int | None, name: str) -> np.ndarray:
    """Validate positions: ``(n, 2)`` finite float64 [m] (any n >= 1 when ``n`` is None)."""
    arr = numeric_array(value, name, "an (n, 2) array of positions")
    if arr.ndim != 2 or arr.shape[1] != 2 or len(arr) == 0 or (n is not None and len(arr) != n):
        rows = "n" if n is None else str(n)
        raise ValueError(f"{name}: expected shape ({rows}, 2), one [x, y] per robot, got {arr.shape}")
    arr = arr.astype(np.float64)
    if not np.isfinite(arr).all():
        raise ValueError(f"{name}: every coordinate must be finite")
    return arr


# -- scenario parsing --------------------------------------------------------------------------------


def _config_robot(value: Any, n: int, where: str, name: str) -> int:
    """A 1-based robot number from the scenario, returned 0-based."""
    if isinstance(value, bool) or not isinstance(value, int):
        raise validation.key_error(where, name, f"robot numbers must be integers 1..{n}, got {value!r}")
    if value == 0:
        raise validation.key_error(
            where, name, "robot numbers start at 1, like the paper; got 0 (add 1 to 0-based indices)"
        )
    if not 1 <= value <= n:
        raise validation.key_error(where, name, f"robot {value} does not exist; robots are 1..{n}")
    return value - 1


def _config_row(row: Any, n: int, where: str, name: str, layout: str) -> tuple[int, int, list[Any]]:
    """Parse ``[j, i, ...]`` with 1-based, distinct robots; return 0-based j, i and the rest."""
    length = len(layout.split(","))
    if not isinstance(row, list | tuple) or len(row) != length:
        raise validation.key_error(where, name, f"expected a row {layout}, got {row!r}")
    j = _config_robot(row[0], n, where, name)
    i = _config_robot(row[1], n, where, name)
    if i == j:
        raise validation.key_error(where, name, f"robot {i + 1} cannot sense itself; remove this row")
    return j, i, list(row[2:])


def _pair_key(j: int, i: int, directed: bool) -> tuple[int, int]:
    """Identity of an edge: the ordered ``(j, i)`` when directed, the unordered pair otherwise."""
    return (j, i) if directed else (min(j, i), max(j, i))


def config_edges(table: Mapping[str, Any], n: int, where: str, directed: bool) -> np.ndarray:
    """The sensing pairs of a ``[formation]`` table, from ``graph`` or ``edges``.

    Args:
        table: the ``[formation]`` table (keys of :meth:`carform_mj.graph.FormationGraph.from_config`).
        n: number of robots.
        where: key path of the table, prefixed to every error message.
        directed: True: a pair ``[j, i]`` is one-way, so ``[i, j]`` is another edge.

    Returns:
        ``(E, 2)`` int64 rows ``(j, i)``, 0-based, in the order listed (or built).

    Raises:
        ValueError: starting with the key path of the offending value and saying how to fix it.
    """
    if "edges" not in table:
        name = validation.get_str(table, "graph", where, "complete", choices=GRAPH_NAMES)
        if "center" in table and name != "star":
            raise validation.key_error(
                where, "center", f'only applies to graph = "star", not {name!r}; remove it'
            )
        if name == "star":
            return star(n, validation.get_int(table, "center", where, 1, minimum=1, maximum=n) - 1)
        return {"complete": complete, "ring": ring, "path": path}[name](n)
    if "graph" in table:
        raise validation.key_error(
            where,
            "edges",
            f"cannot be combined with {where}.graph; give a graph name or an edge list, not both",
        )
    if "center" in table:
        raise validation.key_error(where, "center", 'only applies to graph = "star"; remove it')
    rows = table["edges"]
    if not isinstance(rows, list):
        raise validation.key_error(
            where, "edges", f"expected a list of [j, i] pairs (robots 1..{n}), got {rows!r}"
        )
    pairs: list[tuple[int, int]] = []
    row_of: dict[tuple[int, int], int] = {}
    for k, row in enumerate(rows):
        name = f"edges[{k}]"
        j, i, _ = _config_row(row, n, where, name, "[j, i]")
        edge = _pair_key(j, i, directed)
        if edge in row_of:
            raise validation.key_error(
                where, name, f"repeats {where}.edges[{row_of[edge]}]; list each edge once"
            )
        row_of[edge] = k
        pairs.append((j, i))
    return np.array(pairs, dtype=np.int64).reshape(-1, 2)


def config_offsets(
    table: Mapping[str, Any], n: int, where: str, pairs: np.ndarray, directed: bool
) -> tuple[np.ndarray, np.ndarray]:
    """Match the ``offsets`` rows of a ``[formation]`` table to the graph's edges.

    An undirected pair may get its offset in either orientation, or in both (the graph then checks
    that they agree).

    Args:
        table: the ``[formation]`` table; its ``offsets`` is a list of ``[j, i, cx, cy]`` rows.
        n: number of robots.
        where: key path of the table, prefixed to every error message.
        pairs: ``(E, 2)`` the edges of :func:`config_edges`.
        directed: whether the pairs are one-way.

    Returns:
        ``(edges, offsets)``: the rows ``(j, i)``, 0-based, ``(R, 2)`` int64, and their ``c_ji``,
        ``(R, 2)`` float64 [m], in the order of the table's rows.

    Raises:
        ValueError: starting with the key path of the offending row and saying how to fix it.
    """
    graph_edges = {_pair_key(j, i, directed) for j, i in pairs.tolist()}
    rows = table["offsets"]
    if not isinstance(rows, list):
        raise validation.key_error(where, "offsets", f"expected a list of [j, i, cx, cy] rows, got {rows!r}")
    edges: list[tuple[int, int]] = []
    offsets: list[tuple[float, float]] = []
    row_of: dict[tuple[int, int], int] = {}
    for k, row in enumerate(rows):
        name = f"offsets[{k}]"
        j, i, vec = _config_row(row, n, where, name, "[j, i, cx, cy]")
        offset = _config_vector(vec, where, name)
        if (j, i) in row_of:
            raise validation.key_error(
                where,
                name,
                f"repeats {where}.offsets[{row_of[j, i]}] for edge ({j + 1}, {i + 1}); give it once",
            )
        row_of[j, i] = k
        if _pair_key(j, i, directed) not in graph_edges:
            if directed and (i, j) in graph_edges:
                fix = (
                    f"the graph is directed and has only edge ({i + 1}, {j + 1}) (robot {j + 1} senses "
                    f"robot {i + 1}); give this offset as [{i + 1}, {j + 1}, -cx, -cy]"
                )
            else:
                edge_list = f"{where}.edges" if "edges" in table else f"{where}.edges (instead of graph)"
                fix = f"add the edge [{j + 1}, {i + 1}] to {edge_list} or give the formation as 'shape'"
            raise validation.key_error(
                where, name, f"robots {j + 1} and {i + 1} are not linked by an edge; {fix}"
            )
        edges.append((j, i))
        offsets.append(offset)

    given = {_pair_key(j, i, directed) for j, i in edges}
    missing = [(j, i) for j, i in pairs.tolist() if _pair_key(j, i, directed) not in given]
    if missing:
        listed = ", ".join(f"({j + 1}, {i + 1})" for j, i in missing)
        raise validation.key_error(
            where,
            "offsets",
            f"no offset for edge{'s' if len(missing) > 1 else ''} {listed}; add a row [j, i, cx, cy] "
            "(α_i − α_j = (cx, cy)) for each, or give the formation as 'shape'",
        )
    return np.array(edges, dtype=np.int64).reshape(-1, 2), np.array(offsets, dtype=np.float64).reshape(-1, 2)


def _config_vector(values: list[Any], where: str, name: str) -> tuple[float, float]:
    """The ``cx, cy`` of an offsets row: finite numbers [m]."""
    for value in values:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise validation.key_error(where, name, f"cx and cy must be numbers (metres), got {value!r}")
        try:
            finite = math.isfinite(float(value))
        except OverflowError:  # an int too large for a float
            finite = False
        if not finite:
            raise validation.key_error(where, name, f"cx and cy must be finite, got {value!r}")
    return float(values[0]), float(values[1])
