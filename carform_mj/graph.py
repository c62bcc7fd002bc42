"""Formation graph of Definition 1: who senses whom, and the desired relative positions.

Conventions:

* **Robots.** The Python API indexes robots ``0 .. n-1`` (arrays, arguments such as ``leader``).
  Error messages number robots from 1 like the paper and the scenario files: "robot 3" is index 2
  and "edge (2, 3)" is the 0-based row ``(j, i) = (1, 2)``. List positions in key paths of scenario
  errors (``formation.offsets[2]``) are 0-based, as in Python.
* **Edges.** A row ``(j, i)`` of :attr:`FormationGraph.edges` means robot i senses robot j
  (j ∈ N_i), so information flows ``j -> i``. An undirected graph stores every sensing pair in
  both directions. Rows are sorted by ``(i, j)``, receiving robot first, so the edges of robot i
  are the contiguous block ``indptr[i]:indptr[i + 1]`` (a CSR view by receiving robot).
* **Offsets.** ``c_ji`` (row-aligned with ``edges``) is the desired ``α_i − α_j`` in metres, in
  world axes: the formation is a translation-only shape that does not turn with the direction of
  travel.
* **Laplacian.** ``L = D − A`` with row i describing what robot i senses: ``L_ii = |N_i|``,
  ``L_ij = −1`` for ``j ∈ N_i``. In the linear region the formation error obeys ``ė = −k L e`` and
  the marching error ``ė = −k (L + E_leader) e``.
* **Well-defined graph (Definition 1).** Every constructor checks (1) the underlying undirected
  graph is connected, (2) no conflict: ``c_ij = −c_ji`` wherever both are given, and (3) closed
  formation, eq. (11): the offsets sum to zero around every cycle of the underlying undirected
  graph, a step ``a -> b`` adding the desired ``α_b − α_a``. Cycles are taken undirected even for
  a directed graph, because that is exactly what makes one shape satisfy every offset at once (the
  existence of the equilibrium). Offsets agree, and a cycle closes, within
  ``TOLERANCE · max(1 m, largest offset component)``; the same bound limits how far
  :meth:`FormationGraph.shape` may miss an offset.
* **Directed graphs.** Connectivity in the sense of Definition 1 (weak connectivity) does not make
  a directed graph converge. Formation control needs a rooted spanning tree, some robot whose
  information reaches every robot along sensing edges (:meth:`FormationGraph.check_formation`);
  marching needs the leader itself to be such a root (:meth:`FormationGraph.check_marching`).
  These are checked on request because which one applies depends on the control mode.

Every invalid input raises ``ValueError`` whose message names the offending robots, edge or cycle.

The inputs of a graph -- the builders ``complete``, ``path``, ``ring``, ``star``, ``knn``,
``random_connected``, the shapes ``polygon``, ``line``, ``wedge``, ``grid`` and the parsing of a
``[formation]`` table -- live in :mod:`carform_mj.topology`; this module re-exports the builders and
shapes, so ``graph.ring(n)`` and ``from carform_mj.graph import polygon`` work as before.

Graph searches run in ``scipy.sparse.csgraph`` and kNN queries in ``scipy.spatial``, both imported
on first use: importing them costs about 0.2 s, more than the rest of this module.
"""

from __future__ import annotations

import functools
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import ArrayLike

from carform_mj import validation
from carform_mj.topology import (
    GRAPH_NAMES,
    as_points,
    check_count,
    check_index,
    complete,
    config_edges,
    config_offsets,
    grid,
    knn,
    line,
    numeric_array,
    path,
    polygon,
    random_connected,
    ring,
    star,
    wedge,
)

if TYPE_CHECKING:
    from scipy.sparse import csr_matrix

__all__ = [
    "CONFIG_DOCS",
    "CONFIG_KEYS",
    "GRAPH_NAMES",
    "TOLERANCE",
    "FormationGraph",
    "complete",
    "grid",
    "knn",
    "line",
    "path",
    "polygon",
    "random_connected",
    "ring",
    "star",
    "wedge",
]

#: Relative tolerance for conflicting offsets and for closing cycles (see the module docstring).
TOLERANCE = 1e-9

# Offsets and shape coordinates above this are surely unit mistakes; the bound also keeps sums of
# offsets along a spanning tree far from float overflow.
_MAX_COORDINATE = 1e12  # [m]

CONFIG_DOCS = {
    "graph": validation.Key("string", "", "the sensing pairs: every pair, a ring 1-2-…-N-1, a path 1-2-…-N, "
                            "or a star around `center`", default='`"complete"` (unless `edges` is given)',
                            choices=GRAPH_NAMES),
    "edges": validation.Key("[[j, i], ...]", "", "instead of `graph`: the sensing pairs, 1-based (robot i "
                            "senses robot j), each pair once", default="none"),
    "directed": validation.Key("bool", "", "`true`: each pair [j, i] is one-way (only i senses j)",
                               default="`false`"),
    "center": validation.Key("int", "", 'the hub of graph = `"star"` (1-based)', default="`1`", low=1,
                             note="≤ N"),
    "offsets": validation.Key("[[j, i, cx, cy], ...]", "m", "desired α_i − α_j = (cx, cy) for every edge "
                              "(the reverse of an undirected edge is derived)",
                              default="exactly one of offsets / shape",
                              note=f"|cx|, |cy| ≤ {2 * validation.MAX_POSITION:g} m"),
    "shape": validation.Key("[[x, y], ...]", "m", "instead of `offsets`: the desired α of every robot, up "
                            "to translation (one row per robot); the offsets are derived for every edge",
                            default="exactly one of offsets / shape",
                            note=f"|x|, |y| ≤ {validation.MAX_POSITION:g} m"),
}  # fmt: skip
"""What each key of a ``[formation]`` table means (:class:`carform_mj.validation.Key`)."""
CONFIG_KEYS = tuple(CONFIG_DOCS)
"""Keys of a ``[formation]`` table (:meth:`FormationGraph.from_config`)."""


@dataclass(frozen=True, eq=False)
class FormationGraph:
    """A validated formation graph G = {Q, E, C} of Definition 1.

    Construct it with :meth:`from_offsets`, :meth:`from_shape` or :meth:`from_config`; calling the
    class directly does the same as :meth:`from_offsets`. The arrays are canonicalised on
    construction (reverse directions added for an undirected graph, rows sorted by receiving
    robot) and made read-only.

    Attributes:
        n: number of robots.
        edges: ``(E, 2)`` int64 rows ``(j, i)``, 0-based: robot i senses robot j (j ∈ N_i). Sorted
            by ``(i, j)``.
        offsets: ``(E, 2)`` float64 ``c_ji`` = desired ``α_i − α_j`` [m], aligned with ``edges``.
        directed: False: every sensing pair is two-way and stored in both directions with
            ``c_ij = −c_ji``.

    Raises:
        ValueError: if the input is malformed or the graph is not well-defined (see the module
            docstring).
    """

    n: int
    edges: np.ndarray
    offsets: np.ndarray
    directed: bool = False
    _shape: np.ndarray = field(init=False, repr=False)
    _indptr: np.ndarray = field(init=False, repr=False)
    # The sensing matrix of _sensing_matrix(), built on first use (most graphs never need it).
    _sensing: csr_matrix | None = field(init=False, repr=False, default=None)

    def __post_init__(self) -> None:
        n = check_count(self.n, "n")
        if not isinstance(self.directed, bool | np.bool_):
            raise ValueError(f"directed: expected True or False, got {self.directed!r}")
        directed = bool(self.directed)
        edges = _as_edges(self.edges, n)
        offsets = _as_offsets(self.offsets, len(edges))
        tol = _tolerance(offsets)
        edges, offsets = _canonical(edges, offsets, directed, tol)
        positions, parent, depth = _spanning_tree(n, edges, offsets)
        _check_closed(edges, offsets, positions, parent, depth, tol, directed)

        shape = positions - positions.mean(axis=0)
        indptr = np.concatenate(([0], np.cumsum(np.bincount(edges[:, 1], minlength=n)))).astype(np.int64)
        for arr in (edges, offsets, shape, indptr):
            arr.setflags(write=False)
        object.__setattr__(self, "n", n)
        object.__setattr__(self, "directed", directed)
        object.__setattr__(self, "edges", edges)
        object.__setattr__(self, "offsets", offsets)
        object.__setattr__(self, "_shape", shape)
        object.__setattr__(self, "_indptr", indptr)

    # -- constructors ----------------------------------------------------------------------------

    @classmethod
    def from_offsets(
        cls, n: int, edges: ArrayLike, offsets: ArrayLike, *, directed: bool = False
    ) -> FormationGraph:
        """Build a graph from sensing edges and their desired offsets.

        Args:
            n: number of robots, >= 1.
            edges: ``(E, 2)`` int rows ``(j, i)``, 0-based: robot i senses robot j. For an
                undirected graph a row stands for the two-way pair; the reverse offset is derived.
                A pair may then be given in both directions if the offsets agree (they are
                averaged so that ``c_ij = −c_ji`` exactly); the same row twice is an error.
            offsets: ``(E, 2)`` float ``c_ji`` = desired ``α_i − α_j`` [m] for each row of
                ``edges``.
            directed: True: each row is a one-way edge.

        Returns:
            The validated graph.

        Raises:
            ValueError: if the input is malformed or the graph is not well-defined.
        """
        return cls(n=n, edges=edges, offsets=offsets, directed=directed)

    @classmethod
    def from_shape(
        cls, n: int, edges: ArrayLike, shape: ArrayLike, *, directed: bool = False
    ) -> FormationGraph:
        """Build a graph whose offsets are read off a desired shape: ``c_ji = shape[i] − shape[j]``.

        Args:
            n: number of robots, >= 1.
            edges: ``(E, 2)`` int rows ``(j, i)``, 0-based: robot i senses robot j (see
                :meth:`from_offsets`).
            shape: ``(n, 2)`` desired α of every robot [m], up to a translation.
            directed: True: each row of ``edges`` is a one-way edge.

        Returns:
            A graph whose :meth:`shape` is ``shape`` minus its centroid.

        Raises:
            ValueError: if the input is malformed or the graph is not connected.
        """
        n = check_count(n, "n")
        edges = _as_edges(edges, n)
        points = as_points(shape, n, "shape")
        if np.max(np.abs(points), initial=0.0) > _MAX_COORDINATE / 2:
            # Half the offset bound, so that no difference of two coordinates exceeds it.
            raise ValueError(f"shape: coordinates must be at most {_MAX_COORDINATE / 2:g} m in magnitude")
        return cls(n=n, edges=edges, offsets=points[edges[:, 1]] - points[edges[:, 0]], directed=directed)

    @classmethod
    def from_config(cls, table: Mapping[str, Any], n: int, where: str = "formation") -> FormationGraph:
        """Parse a scenario's ``[formation]`` TOML table.

        Robot numbers in the table are 1-based, like the paper. The table's keys:

        * ``graph``: ``"complete"`` (default), ``"ring"``, ``"path"`` or ``"star"``; pairs as given
          by :func:`complete`, :func:`ring`, :func:`path`, :func:`star` (rows ``(j, i)`` with
          ``j < i``, star rows ``(center, i)``).
        * ``edges``: instead of ``graph``, a list of ``[j, i]`` pairs.
        * ``directed``: boolean, default false. True makes each pair ``[j, i]`` (listed or from
          ``graph``) a one-way edge: robot i senses robot j.
        * ``center``: hub robot of ``graph = "star"``, default 1.
        * ``offsets``: a list of ``[j, i, cx, cy]`` rows meaning ``α_i − α_j = (cx, cy)`` [m];
          every edge needs one (an undirected pair in either orientation) and none may be given
          for a pair that is not an edge.
        * ``shape``: instead of ``offsets``, one ``[x, y]`` per robot, the desired α up to
          translation.

        Args:
            table: the ``[formation]`` table (keys above).
            n: number of robots in the scenario.
            where: key path of the table, prefixed to every error message.

        Returns:
            The validated graph.

        Raises:
            ValueError: starting with the key path of the offending value and saying how to fix it.

        Examples:
            The paper's triangle (complete graph on 3 robots):

            >>> g = FormationGraph.from_config(
            ...     {"offsets": [[2, 1, 0.0, 11.0], [3, 2, 16.5, -11.0], [3, 1, 16.5, 0.0]]}, n=3
            ... )
            >>> g.relative_to(2).tolist()
            [[16.5, 0.0], [16.5, -11.0], [0.0, 0.0]]
        """
        validation.check_keys(table, CONFIG_KEYS, where)
        n = check_count(n, "n")
        directed = validation.get_bool(table, "directed", where, False)
        pairs = config_edges(table, n, where, directed)
        if ("offsets" in table) == ("shape" in table):
            problem = "both 'offsets' and 'shape' are given" if "offsets" in table else "no formation given"
            raise ValueError(
                f"{where}: {problem}; give exactly one of 'offsets' (rows [j, i, cx, cy] meaning "
                "α_i − α_j = (cx, cy)) or 'shape' (one [x, y] per robot)"
            )
        if "shape" in table:
            shape = validation.get_array(table, "shape", where, (n, 2), what="(one [x, y] per robot)")
            build = functools.partial(cls.from_shape, n, pairs, shape, directed=directed)
        else:
            edges, offsets = config_offsets(table, n, where, pairs, directed)
            build = functools.partial(cls.from_offsets, n, edges, offsets, directed=directed)
        # The graph's own checks (connected, no conflict, closed) name robots and edges 1-based, as
        # the table does; only the key path is missing.
        try:
            return build()
        except ValueError as err:
            raise ValueError(f"{where}: {err}") from None

    # -- structure -------------------------------------------------------------------------------

    @property
    def num_edges(self) -> int:
        """Number of rows of :attr:`edges` (an undirected pair counts twice, once per direction)."""
        return len(self.edges)

    @property
    def indptr(self) -> np.ndarray:
        """CSR row pointer by receiving robot, shape (n + 1,), int64.

        The edges of robot i (what it senses) are ``edges[indptr[i]:indptr[i + 1]]``.
        """
        return self._indptr

    def neighbours(self, i: int) -> np.ndarray:
        """The robots robot ``i`` senses, N_i, as 0-based indices, shape (|N_i|,), int64, ascending."""
        i = check_index(i, self.n, "i")
        return self.edges[self.indptr[i] : self.indptr[i + 1], 0]

    def _sensing_matrix(self) -> csr_matrix:
        """The information flow as a sparse ``(n, n)`` matrix: entry ``(j, i)`` for every edge ``(j, i)``.

        Row j holds the robots that sense robot j, so a search along rows follows information. Built
        once per graph and kept.
        """
        if self._sensing is None:
            from scipy.sparse import csr_matrix

            sender, receiver = self.edges[:, 0], self.edges[:, 1]
            by_sender = np.argsort(sender, kind="stable")
            indptr = np.concatenate(([0], np.cumsum(np.bincount(sender, minlength=self.n))))
            data = np.ones(self.num_edges)
            sensing = csr_matrix((data, receiver[by_sender], indptr), shape=(self.n, self.n))
            object.__setattr__(self, "_sensing", sensing)
        return self._sensing

    def reachable_from(self, root: int) -> np.ndarray:
        """Robots that ``root``'s information reaches along sensing edges (``j -> i`` over ``(j, i)``).

        Args:
            root: 0-based robot index.

        Returns:
            ``(n,)`` bool: True for every robot reached, ``root`` included.

        Raises:
            ValueError: if ``root`` is not a robot index.
        """
        from scipy.sparse import csgraph

        root = check_index(root, self.n, "root")
        order = csgraph.breadth_first_order(
            self._sensing_matrix(), root, directed=True, return_predecessors=False
        )
        reached = np.zeros(self.n, dtype=bool)
        reached[order] = True
        return reached

    def _source_groups(self) -> list[np.ndarray]:
        """The groups of robots that receive no information from outside themselves.

        These are the strongly connected components that no edge enters from another component
        (the sources of the condensation). Each is sorted, and the groups by their lowest robot.
        Every robot is reached from some source group, so a rooted spanning tree exists exactly
        when there is one source group, and its robots are the possible roots.
        """
        from scipy.sparse import csgraph

        count, labels = csgraph.connected_components(
            self._sensing_matrix(), directed=True, connection="strong"
        )
        sender, receiver = labels[self.edges[:, 0]], labels[self.edges[:, 1]]
        informed = np.zeros(count, dtype=bool)
        informed[receiver[sender != receiver]] = True
        groups = [np.flatnonzero(labels == label) for label in np.flatnonzero(~informed)]
        return sorted(groups, key=lambda group: int(group[0]))

    def has_spanning_tree(self) -> bool:
        """Whether some robot's information reaches every robot (a rooted spanning tree exists).

        Always true for an undirected graph, which is connected by construction.
        """
        return not self.directed or len(self._source_groups()) == 1

    def check_formation(self) -> None:
        """Check that formation control can converge: raise unless :meth:`has_spanning_tree`.

        Raises:
            ValueError: naming the groups of robots that receive no information from outside
                themselves; with two or more of them the groups never agree on a common position.
        """
        if not self.directed:
            return
        groups = self._source_groups()
        if len(groups) == 1:
            return
        listed = " and ".join("{" + ", ".join(str(u + 1) for u in group) + "}" for group in groups)
        j, i = int(groups[0][0]), int(groups[1][0])
        raise ValueError(
            "the directed formation graph has no rooted spanning tree, so formation control cannot "
            f"converge: the robot groups {listed} receive no information from outside their group and "
            "never agree on a common position (weak connectivity is not enough for a directed graph); "
            f"add a sensing edge so that one group's information reaches the others, e.g. "
            f"edge ({j + 1}, {i + 1}): robot {i + 1} senses robot {j + 1}"
        )

    def check_marching(self, leader: int) -> None:
        """Check that marching control can converge with robot ``leader`` knowing m(t).

        The leader's information must reach every robot along sensing edges; otherwise
        ``L + E_leader`` has a zero eigenvalue and the robots it misses never track m(t).

        Args:
            leader: 0-based robot index.

        Raises:
            ValueError: naming the robots the leader's information does not reach.
        """
        reached = self.reachable_from(leader)
        if reached.all():
            return
        missed = np.flatnonzero(~reached)
        raise ValueError(
            f"{_robots_text(missed)} never {'receive' if len(missed) > 1 else 'receives'} the leader's "
            f"(robot {leader + 1}) information along "
            "sensing edges, so marching control cannot converge (L + E_leader has a zero eigenvalue); "
            "add a sensing edge from a robot the leader reaches to one of them, or choose another leader"
        )

    # -- matrices ----------------------------------------------------------------------------------

    def laplacian(self) -> np.ndarray:
        """Graph Laplacian, shape (n, n), float64: ``L_ii = |N_i|``, ``L_ij = −1`` for j ∈ N_i.

        Row i is what robot i senses; rows sum to zero; symmetric for an undirected graph.
        """
        lap = np.zeros((self.n, self.n))
        lap[self.edges[:, 1], self.edges[:, 0]] = -1.0
        lap[np.diag_indices(self.n)] = np.diff(self.indptr)
        return lap

    def spectrum(self) -> np.ndarray:
        """Eigenvalues of :meth:`laplacian`, sorted by real part (then imaginary part).

        Returns:
            ``(n,)``: float64 for an undirected graph (L is symmetric), complex128 for a directed
            one.
        """
        lap = self.laplacian()
        if not self.directed:
            return np.linalg.eigvalsh(lap)
        eig = np.linalg.eigvals(lap).astype(np.complex128)
        return eig[np.lexsort((eig.imag, eig.real))]

    def leader_matrix(self, leader: int) -> np.ndarray:
        """``L + E_leader``, shape (n, n), float64: the marching error matrix, ``ė = −k (L + E) e``.

        Args:
            leader: 0-based index of the robot that knows m(t); ``E_leader`` is 1 at
                ``(leader, leader)``.

        Returns:
            The ``(n, n)`` matrix.
        """
        leader = check_index(leader, self.n, "leader")
        mat = self.laplacian()
        mat[leader, leader] += 1.0
        return mat

    # -- desired positions -----------------------------------------------------------------------

    def shape(self) -> np.ndarray:
        """Desired α of every robot with centroid zero, shape (n, 2) [m], read-only.

        ``shape()[i] − shape()[j] = c_ji`` for every edge (to ``TOLERANCE``).
        """
        return self._shape

    def relative_to(self, leader: int) -> np.ndarray:
        """Desired ``α_i − α_leader`` for every robot, shape (n, 2) [m] (d_i of the marching law).

        Args:
            leader: 0-based robot index; its own row is zero.

        Returns:
            The ``(n, 2)`` offsets [m].
        """
        leader = check_index(leader, self.n, "leader")
        return self._shape - self._shape[leader]


# -- validation helpers ------------------------------------------------------------------------------


def _robots_text(indices: Sequence[int] | np.ndarray) -> str:
    """``"robot 3"`` or ``"robots 3, 4"`` for 0-based indices."""
    numbers_text = ", ".join(str(int(v) + 1) for v in indices)
    return f"robot{'s' if len(indices) > 1 else ''} {numbers_text}"


def _vector_text(vec: np.ndarray) -> str:
    return f"({vec[0]:.6g}, {vec[1]:.6g})"


def _as_edges(value: Any, n: int) -> np.ndarray:
    """Validate sensing edges: (E, 2) integer robot indices in range, no self-loops."""
    arr = numeric_array(value, "edges", "an (E, 2) array of robot indices")
    if arr.ndim == 1 and arr.size == 0:  # [] has no second dimension
        arr = arr.reshape(0, 2)
    if arr.ndim != 2 or arr.shape[1] != 2:
        raise ValueError(f"edges: expected shape (E, 2), got {arr.shape}")
    if arr.size > 0 and arr.dtype.kind == "f":
        raise ValueError("edges: expected integer robot indices, got floats")
    bad = np.flatnonzero(((arr < 0) | (arr >= n)).any(axis=1))
    if bad.size:
        row = int(bad[0])
        v = int(arr[row][(arr[row] < 0) | (arr[row] >= n)][0])
        raise ValueError(
            f"edges row {row}: robot {v + 1} (index {v}) does not exist; robots are 1..{n} "
            f"(indices 0..{n - 1})"
        )
    arr = arr.astype(np.int64)
    loops = np.flatnonzero(arr[:, 0] == arr[:, 1])
    if loops.size:
        row = int(loops[0])
        raise ValueError(
            f"edges row {row}: robot {arr[row, 0] + 1} cannot sense itself (self-loop); remove it"
        )
    return arr


def _as_offsets(value: Any, num_edges: int) -> np.ndarray:
    """Validate offsets: (E, 2) finite floats within ``_MAX_COORDINATE``."""
    arr = numeric_array(value, "offsets", "an (E, 2) array of offsets")
    if arr.size == 0 and num_edges == 0:
        return np.zeros((0, 2))
    if arr.shape != (num_edges, 2):
        raise ValueError(f"offsets: expected shape ({num_edges}, 2), one row per edge, got {arr.shape}")
    arr = arr.astype(np.float64)
    bad = np.flatnonzero(~(np.abs(arr) <= _MAX_COORDINATE).all(axis=1))
    if bad.size:
        row = int(bad[0])
        raise ValueError(
            f"offsets row {row} = {_vector_text(arr[row])}: must be finite and at most "
            f"{_MAX_COORDINATE:g} m in magnitude"
        )
    return arr


def _tolerance(offsets: np.ndarray) -> float:
    """Absolute tolerance on offsets: ``TOLERANCE`` relative to the largest component, 1 m at least."""
    return TOLERANCE * max(1.0, float(np.max(np.abs(offsets), initial=0.0)))


def _canonical(
    edges: np.ndarray, offsets: np.ndarray, directed: bool, tol: float
) -> tuple[np.ndarray, np.ndarray]:
    """Reject repeated rows and conflicting two-way offsets; add reverse directions; sort by (i, j)."""
    # Rows as keys j·span + i; a stable sort keeps the copies of a key in row order.
    span = int(edges.max(initial=0)) + 1
    key = edges[:, 0] * span + edges[:, 1]
    by_key = np.argsort(key, kind="stable")
    sorted_key = key[by_key]
    later = np.flatnonzero(sorted_key[1:] == sorted_key[:-1]) + 1  # every copy but the first
    if later.size:
        # The first row that repeats an earlier one, and that earlier row (the first of its key).
        row = int(np.min(by_key[later]))
        first = int(by_key[np.searchsorted(sorted_key, key[row])])
        j, i = (int(v) for v in edges[row])
        raise ValueError(
            f"edge ({j + 1}, {i + 1}) is listed twice (edges rows {first} and {row}); list it once"
        )
    # Two-way pairs, each seen from its row with j < i: the first such row, in row order, whose
    # offsets disagree is reported.
    rows = np.flatnonzero(edges[:, 0] < edges[:, 1])
    reverse_key = edges[rows, 1] * span + edges[rows, 0]
    at = np.minimum(np.searchsorted(sorted_key, reverse_key), max(len(key) - 1, 0))
    two_way = sorted_key[at] == reverse_key
    rows, reverses = rows[two_way], by_key[at[two_way]]
    conflict = np.flatnonzero(np.max(np.abs(offsets[rows] + offsets[reverses]), axis=1, initial=0.0) > tol)
    if conflict.size:
        row, reverse = int(rows[conflict[0]]), int(reverses[conflict[0]])
        j, i = (int(v) for v in edges[row])
        raise ValueError(
            f"conflicting offsets (Definition 1 (2)): edge ({j + 1}, {i + 1}) has "
            f"c_{j + 1},{i + 1} = {_vector_text(offsets[row])} but edge ({i + 1}, {j + 1}) has "
            f"c_{i + 1},{j + 1} = {_vector_text(offsets[reverse])}; they must satisfy "
            f"c_{i + 1},{j + 1} = −c_{j + 1},{i + 1}: fix one of them or give only one"
        )
    if not directed:
        # One offset per pair, oriented from the lower to the higher index; a pair given both ways
        # is averaged so that the stored c_ij = −c_ji holds exactly.
        forward = edges[:, 0] < edges[:, 1]
        oriented = np.where(forward[:, None], offsets, -offsets)
        low, high = np.minimum(edges[:, 0], edges[:, 1]), np.maximum(edges[:, 0], edges[:, 1])
        pair_key, group = np.unique(low * span + high, return_inverse=True)  # pairs sorted by (low, high)
        pairs = np.stack([pair_key // span, pair_key % span], axis=1)
        group = group.reshape(-1)
        pair_offsets = np.zeros((len(pairs), 2))
        np.add.at(pair_offsets, group, oriented)
        pair_offsets /= np.bincount(group, minlength=len(pairs))[:, None]
        edges = np.concatenate([pairs, pairs[:, ::-1]])
        offsets = np.concatenate([pair_offsets, -pair_offsets]) + 0.0  # + 0.0 turns −0.0 into 0.0
    order = np.argsort(edges[:, 1] * span + edges[:, 0])  # by (i, j); the rows are distinct by now
    return np.ascontiguousarray(edges[order]), np.ascontiguousarray(offsets[order])


def _spanning_tree(n: int, edges: np.ndarray, offsets: np.ndarray) -> tuple[np.ndarray, list[int], list[int]]:
    """Breadth-first spanning tree of the underlying undirected graph, rooted at robot 0.

    Each robot's edges, either way, are searched in the order of the rows of ``edges``, and a robot
    joins the tree over the first of them that reaches it; this fixes the tree, hence the positions
    to the last bit and which cycle a closure error names.

    Args:
        n: number of robots.
        edges: ``(E, 2)`` canonical rows ``(j, i)`` (sorted by ``(i, j)``).
        offsets: ``(E, 2)`` the ``c_ji`` of the rows [m].

    Returns:
        The positions propagated along the tree, ``(n, 2)`` [m] (``s_i = s_j + c_ji`` over edge
        ``(j, i)``, ``s_0 = 0``), and each robot's tree parent and depth (−1 and 0 for robot 0).

    Raises:
        ValueError: if the graph is not connected.
    """
    from scipy.sparse import csgraph, csr_matrix

    num = len(edges)
    # Every edge read both ways: from robot ``tail`` to robot ``head`` over row ``row``, stored
    # in a symmetric CSR matrix whose row u lists u's edges in row order. csgraph's search takes
    # each row's entries in stored order, which is what makes its tree the one described above.
    tail = np.concatenate([edges[:, 0], edges[:, 1]])
    head = np.concatenate([edges[:, 1], edges[:, 0]])
    row = np.concatenate([np.arange(num), np.arange(num)])
    order = np.lexsort((row, tail))
    indptr = np.concatenate(([0], np.cumsum(np.bincount(tail, minlength=n))))
    both_ways = csr_matrix((np.ones(2 * num), head[order], indptr), shape=(n, n))
    visit, pred = csgraph.breadth_first_order(both_ways, 0, directed=True, return_predecessors=True)
    if len(visit) < n:
        reached = np.zeros(n, dtype=bool)
        reached[visit] = True
        unreached = np.flatnonzero(~reached).tolist()
        raise ValueError(
            f"the formation graph is not connected (Definition 1 (1)): {_robots_text(unreached)} "
            f"{'are' if len(unreached) > 1 else 'is'} not connected to robot 1; add an edge between "
            f"one of them and a connected robot, e.g. edge (1, {unreached[0] + 1})"
        )

    # The tree edge of each robot v with parent u: the first row of u's list that reaches v, i.e.
    # the lower of row (u, v), along the edge, and row (v, u), against it. Rows are sorted by
    # (i, j), so the key i·n + j is sorted and a binary search finds a row.
    child = visit[1:].astype(np.int64)
    parent_of = pred[child].astype(np.int64)
    key = edges[:, 1] * n + edges[:, 0]
    along = np.minimum(np.searchsorted(key, child * n + parent_of), max(num - 1, 0))
    against = np.minimum(np.searchsorted(key, parent_of * n + child), max(num - 1, 0))
    along = np.where(key[along] == child * n + parent_of, along, num)  # num: no such row
    against = np.where(key[against] == parent_of * n + child, against, num)
    use_along = along < against
    tree_row = np.where(use_along, along, against).tolist()
    sign = np.where(use_along, 1.0, -1.0).tolist()

    # s_v = s_u ± c_e in plain float arithmetic, the same IEEE operations as numpy's.
    cx, cy = offsets[:, 0].tolist(), offsets[:, 1].tolist()
    px, py = [0.0] * n, [0.0] * n
    parent, depth = [-1] * n, [0] * n
    for v, u, e, sg in zip(child.tolist(), parent_of.tolist(), tree_row, sign, strict=True):
        px[v] = px[u] + sg * cx[e]
        py[v] = py[u] + sg * cy[e]
        parent[v] = u
        depth[v] = depth[u] + 1
    return np.array([px, py]).T.copy(), parent, depth


def _tree_path(parent: list[int], depth: list[int], a: int, b: int) -> list[int]:
    """Robots on the spanning-tree path from ``a`` to ``b``, both included."""
    from_a, from_b = [a], [b]
    while depth[a] > depth[b]:
        a = parent[a]
        from_a.append(a)
    while depth[b] > depth[a]:
        b = parent[b]
        from_b.append(b)
    while a != b:
        a, b = parent[a], parent[b]
        from_a.append(a)
        from_b.append(b)
    return from_a + from_b[-2::-1]  # both lists end at the common ancestor; keep it once


def _check_closed(
    edges: np.ndarray,
    offsets: np.ndarray,
    positions: np.ndarray,
    parent: list[int],
    depth: list[int],
    tol: float,
    directed: bool,
) -> None:
    """Eq. (11): every edge must agree with the tree positions, i.e. its fundamental cycle closes."""
    # Residual of edge (j, i) = c_ji + (s_j − s_i) = the sum of offsets around the cycle
    # j -> i -> (tree path) -> j, since the tree path from i to j adds s_j − s_i.
    residual = positions[edges[:, 0]] + offsets - positions[edges[:, 1]]
    bad = np.flatnonzero(np.max(np.abs(residual), axis=1, initial=0.0) > tol)
    if not directed:
        # Both directions of a pair fail together; report the one with j < i, which reads like
        # the way pairs are usually written.
        bad = bad[edges[bad, 0] < edges[bad, 1]]
    if bad.size == 0:
        return
    e = int(bad[0])
    j, i = (int(v) for v in edges[e])
    cycle = " -> ".join(str(v + 1) for v in [j, *_tree_path(parent, depth, i, j)])
    raise ValueError(
        f"the offsets do not close the cycle {cycle} (Definition 1 (3), eq. (11)): going around it "
        f"(each step a -> b adding the desired α_b − α_a) they sum to {_vector_text(residual[e])} "
        f"instead of (0, 0); fix an offset on this cycle, e.g. that of edge ({j + 1}, {i + 1}), or give "
        "the formation as a shape"
    )
