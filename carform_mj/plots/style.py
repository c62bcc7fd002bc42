"""What every figure of :mod:`carform_mj.plots` shares: robot colours and labels, checks, line helpers.

Robots are labelled R1..Rn (1-based, as in the paper) and keep the same colour in every figure.
Time series are thinned (:func:`thin`) and drawn as one collection per figure element
(:func:`add_lines`), so that large groups and long runs render in bounded time.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
from matplotlib import colormaps
from matplotlib.axes import Axes
from matplotlib.collections import LineCollection
from matplotlib.figure import Figure
from matplotlib.lines import Line2D

from carform_mj.rollout import Rollout

MODES = ("marching", "formation", "open_loop")
"""Accepted values of ``mode``; an ``"open_loop"`` run has no error figure (no desired α)."""

FIGSIZE = (8.0, 6.0)  # [inch]
LEGEND_MAX_ROBOTS = 10  # above this, robots get no legend entries (colours still cycle)
_VERTEX_BUDGET = 400_000  # vertices per line collection before time series are thinned
_MAX_POINTS = 4000  # at most this many samples per line
_MIN_POINTS = 500  # ... and never fewer than this (unless the rollout is shorter)


def robot_colors(n: int) -> np.ndarray:
    """Colours of robots 0..n-1, the same in every figure.

    Args:
        n: number of robots.

    Returns:
        RGBA colours, shape ``(n, 4)``: ``tab10`` for up to 10 robots, ``tab20`` cycled beyond.
    """
    cmap = colormaps["tab10" if n <= 10 else "tab20"]
    k = cmap.N
    return np.asarray([cmap(i % k) for i in range(n)], dtype=float).reshape(n, 4)


def robot_labels(n: int, leader: int | None = None) -> list[str]:
    """Labels ``R1``..``Rn`` (1-based like the paper), the leader suffixed ``(leader)``.

    Args:
        n: number of robots.
        leader: 0-based index of the marching leader, or None.

    Returns:
        The ``n`` labels, in robot order.
    """
    return [f"R{i + 1} (leader)" if i == leader else f"R{i + 1}" for i in range(n)]


# --------------------------------------------------------------------------- style of one call

LINESTYLES = ("-", "--")  # rollout a, rollout b in comparison figures


class Style:
    """Per-robot colours, labels and line widths shared by all figures of one call."""

    def __init__(self, n: int, leader: int | None) -> None:
        self.n = n
        self.leader = leader
        self.colors = robot_colors(n)
        self.labels = robot_labels(n, leader)
        self.legend = n <= LEGEND_MAX_ROBOTS
        self.lw = 1.5 if n <= LEGEND_MAX_ROBOTS else (0.9 if n <= 50 else 0.5)
        self.marker_size = 40.0 if n <= LEGEND_MAX_ROBOTS else (16.0 if n <= 50 else 6.0)

    def robot_handles(self) -> list[Any]:
        """One legend entry per robot in its colour; none above ``LEGEND_MAX_ROBOTS`` robots."""
        if not self.legend:
            return []
        return [
            Line2D([], [], color=c, lw=2.0, label=lab)
            for c, lab in zip(self.colors, self.labels, strict=True)
        ]


# --------------------------------------------------------------------------- drawing helpers


def check_mode(mode: str) -> None:
    """Raise ``ValueError("mode: ...")`` unless ``mode`` is one of :data:`MODES`."""
    if mode not in MODES:
        raise ValueError(f"mode: expected one of {', '.join(MODES)}, got {mode!r}")


def check_nonempty(r: Rollout, what: str) -> None:
    """Raise ``ValueError("WHAT: ...")`` if rollout ``r`` has no samples or no robots."""
    if len(r.t) == 0 or r.num_robots == 0:
        raise ValueError(f"{what}: nothing to plot ({len(r.t)} samples of {r.num_robots} robots)")


def plain(text: object) -> str:
    """``text`` with ``$`` escaped, so user strings are never parsed as mathtext."""
    return str(text).replace("$", r"\$")


def check_leader(leader: int | None, n: int) -> None:
    """Raise ``ValueError("leader: ...")`` unless ``leader`` is None or a robot index ``0 .. n-1``."""
    if leader is None:
        return
    if isinstance(leader, bool) or not isinstance(leader, int | np.integer) or not 0 <= leader < n:
        raise ValueError(f"leader: expected a 0-based robot index in 0..{n - 1}, got {leader!r}")


def has_ref(r: Rollout, mode: str) -> bool:
    """Whether to draw the reference m(t): marching mode, and some sample of it is finite."""
    return mode == "marching" and bool(np.isfinite(r.ref).any())


def thin(t_len: int, n_lines: int) -> np.ndarray:
    """Indices of an evenly strided subsample (first and last kept) bounding vertices per figure."""
    budget = int(np.clip(_VERTEX_BUDGET // max(n_lines, 1), _MIN_POINTS, _MAX_POINTS))
    if t_len <= budget:
        return np.arange(t_len)
    step = int(np.ceil((t_len - 1) / (budget - 1)))
    idx = np.arange(0, t_len, step)
    if idx[-1] != t_len - 1:
        idx = np.append(idx, t_len - 1)
    return idx


def add_lines(ax: Axes, x: np.ndarray, y: np.ndarray, colors: np.ndarray, **kw: Any) -> LineCollection:
    """Draw column ``i`` of ``y`` against ``x`` (``(T,)`` or ``(T, N)``) in ``colors[i]``, as one artist."""
    y = np.asarray(y, dtype=float)
    x = np.broadcast_to(np.asarray(x, dtype=float).reshape(len(y), -1), y.shape)
    segs = np.stack([x.T, y.T], axis=-1)  # (N, T, 2); NaNs break a line
    lc = LineCollection(list(segs), colors=colors, **kw)
    ax.add_collection(lc, autolim=False)
    finite = np.isfinite(segs).all(axis=-1)
    if finite.any():
        pts = segs[finite]
        ax.update_datalim(np.array([pts.min(axis=0), pts.max(axis=0)]))
    return lc


def time_limits(ax: Axes, rollouts: Sequence[Rollout]) -> None:
    """Set the x range of ``ax`` to the time span of all ``rollouts`` [s]."""
    t0 = min(float(r.t[0]) for r in rollouts if len(r.t))
    t1 = max(float(r.t[-1]) for r in rollouts if len(r.t))
    if t1 > t0:
        ax.set_xlim(t0, t1)


def plane_axes(ax: Axes) -> None:
    """Finish a top view of the plane: equal scales fitted to the data, x, y [m] labels, a light grid."""
    ax.set_aspect("equal", adjustable="datalim")
    ax.autoscale_view()
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.grid(True, alpha=0.3)


def reference_line(ax: Axes, rollouts: Sequence[Rollout], mode: str) -> Line2D | None:
    """Draw m(t) of the first of ``rollouts`` that has a reference (:func:`has_ref`), dotted black;
    its legend handle, or ``None`` when none has one."""
    r = next((r for r in rollouts if has_ref(r, mode)), None)
    if r is None:
        return None
    idx = thin(len(r.t), 1)
    ax.plot(r.ref[idx, 0], r.ref[idx, 1], color="k", ls=":", lw=1.4, zorder=3)
    return Line2D([], [], color="k", ls=":", lw=1.4, label="reference $m(t)$")


def marker_handle(marker: str, face: Any, label: str) -> Line2D:
    """A legend entry showing ``marker`` filled with ``face``."""
    return Line2D(
        [],
        [],
        ls="none",
        marker=marker,
        markersize=7,
        markerfacecolor=face,
        markeredgecolor="0.2",
        label=label,
    )


def rollout_handles(labels: tuple[str, str] | None) -> list[Any]:
    """Legend entries for the line styles of the two rollouts of a comparison; none for one rollout."""
    if labels is None:
        return []
    return [
        Line2D([], [], color="0.2", ls=ls, lw=1.5, label=lab)
        for ls, lab in zip(LINESTYLES, labels, strict=True)
    ]


def legend(fig: Figure, style: Style, extra: list[Any]) -> None:
    """The figure's legend, outside the axes on the right: the robots (or their count), then ``extra``."""
    handles = style.robot_handles() + extra
    title = None if style.legend else f"{style.n} robots\n(colours cycle)"
    if handles or title:
        fig.legend(
            handles=handles, loc="outside right upper", fontsize="small", title=title, title_fontsize="small"
        )
