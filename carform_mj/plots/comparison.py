"""Comparison figures: two rollouts of one scenario overlaid, ``a`` solid and ``b`` dashed.

``NAME_compare_paths.png`` overlays the α paths; ``NAME_compare_{error,controls,steering}.png`` are
the paper's time-series figures of :mod:`carform_mj.plots.paper` drawn for both rollouts.
``NAME_ladder_paths.png`` (:func:`write_ladder_figure`) overlays the α paths of the rungs of
``carform compare --ladder``, one line style per rung.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from matplotlib.figure import Figure
from matplotlib.lines import Line2D

from carform_mj.figures import new_figure, save_figure
from carform_mj.plots.paper import controls_figure, error_figure, steering_figure
from carform_mj.plots.style import (
    FIGSIZE,
    LINESTYLES,
    Style,
    add_lines,
    check_leader,
    check_mode,
    check_nonempty,
    legend,
    marker_handle,
    plain,
    plane_axes,
    reference_line,
    thin,
)
from carform_mj.rollout import Rollout
from carform_mj.validation import check_file_stem

COMPARISON_KINDS = ("compare_paths", "compare_error", "compare_controls", "compare_steering")
"""File suffixes written by :func:`write_comparison_figures`, in the order returned."""

LADDER_LINESTYLES = (
    "-",
    "--",
    "-.",
    (0, (3, 1, 1, 1, 1, 1)),
    (0, (1, 1.5)),
    (0, (6, 1.5, 1, 1.5, 1, 1.5)),
    (0, (2, 2.5)),
)
"""Line styles of the ladder's rungs, in order (the first two those of a two-rollout comparison)."""

__all__ = ["COMPARISON_KINDS", "LADDER_LINESTYLES", "write_comparison_figures", "write_ladder_figure"]


def write_comparison_figures(
    a: Rollout,
    b: Rollout,
    out_dir: str | os.PathLike[str],
    *,
    name: str,
    labels: tuple[str, str] = ("kinematic", "physics"),
    mode: str,
    leader: int | None = None,
    dpi: int = 120,
) -> list[Path]:
    """Overlay two rollouts of the same scenario (``a`` solid, ``b`` dashed).

    The two rollouts must have the same robots but may be sampled on different time grids.

    Args:
        a, b: the two rollouts, e.g. the kinematic and the physics backend.
        out_dir: destination folder (created if missing).
        name: scenario name: the file prefix and part of every title.
        labels: legend names of ``a`` and ``b``.
        mode: ``"marching"``, ``"formation"`` or ``"open_loop"`` (no error figure), the control mode.
        leader: 0-based index of the marching leader.
        dpi: resolution of the PNG files.

    Returns:
        ``NAME_compare_paths.png``, ``NAME_compare_error.png`` (not in open-loop mode),
        ``NAME_compare_controls.png``,
        ``NAME_compare_steering.png`` in that order.

    Raises:
        ValueError: on an unknown ``mode``, a bad ``leader`` or ``name``, two labels not given, an
            empty rollout, or rollouts with different numbers of robots.
    """
    check_mode(mode)
    title = plain(check_file_stem(name))
    check_nonempty(a, "a")
    check_nonempty(b, "b")
    if a.num_robots != b.num_robots:
        raise ValueError(
            f"write_comparison_figures: rollouts have {a.num_robots} and {b.num_robots} robots; "
            "compare two rollouts of the same scenario"
        )
    if len(labels) != 2:
        raise ValueError(f"write_comparison_figures: labels must name the two rollouts, got {labels!r}")
    n = a.num_robots
    check_leader(leader, n)
    out_dir = Path(out_dir)
    style = Style(n, leader)
    pair = [a, b]
    labs = (plain(labels[0]), plain(labels[1]))
    builders = {
        "compare_paths": lambda: _fig_compare_paths(pair, style, name=title, mode=mode, labels=labs),
        "compare_error": lambda: error_figure(pair, style, name=title, mode=mode, labels=labs),
        "compare_controls": lambda: controls_figure(pair, style, name=title, labels=labs),
        "compare_steering": lambda: steering_figure(pair, style, name=title, labels=labs),
    }
    kinds = [k for k in COMPARISON_KINDS if not (k == "compare_error" and mode == "open_loop")]
    return [save_figure(builders[kind](), out_dir / f"{name}_{kind}.png", dpi) for kind in kinds]


def _fig_compare_paths(
    pair: Sequence[Rollout], style: Style, *, name: str, mode: str, labels: tuple[str, str]
) -> Figure:
    fig, (ax,) = new_figure(1, size=FIGSIZE, sharex=True)
    lines: list[Any] = []
    markers: list[Any] = []
    end_markers = ("o", "s")
    for k, r in enumerate(pair):
        idx = thin(len(r.t), r.num_robots)
        add_lines(
            ax, r.alpha[idx, :, 0], r.alpha[idx, :, 1], style.colors, lw=style.lw, ls=LINESTYLES[k], zorder=2
        )
        end = r.alpha[-1]
        ax.scatter(
            end[:, 0],
            end[:, 1],
            s=style.marker_size,
            marker=end_markers[k],
            facecolors=style.colors if k == 0 else "none",
            edgecolors=style.colors,
            linewidths=1.2,
            zorder=5,
        )
        lines.append(Line2D([], [], color="0.2", ls=LINESTYLES[k], lw=1.5, label=labels[k]))
        markers.append(marker_handle(end_markers[k], "0.2" if k == 0 else "white", f"end ({labels[k]})"))
    reference = reference_line(ax, pair, mode)
    if reference is not None:
        lines.append(reference)
    start = pair[0].alpha[0]
    ax.scatter(
        start[:, 0],
        start[:, 1],
        s=style.marker_size,
        facecolors="white",
        edgecolors=style.colors,
        marker="^",
        linewidths=1.0,
        zorder=5,
    )
    markers.insert(0, marker_handle("^", "white", "start"))
    plane_axes(ax)
    ax.set_title(f"{name}: α paths, {labels[0]} vs {labels[1]} ({mode})")
    legend(fig, style, lines + markers)
    return fig


def write_ladder_figure(
    rollouts: dict[str, Rollout],
    path: str | os.PathLike[str],
    *,
    name: str,
    mode: str,
    leader: int | None = None,
    dpi: int = 120,
) -> Path:
    """Overlay the α paths of several rollouts of one scenario: robot colours, one line style and
    end marker per rollout (:data:`LADDER_LINESTYLES`), the reference m(t) dotted black.

    Args:
        rollouts: legend label -> rollout, in the order drawn (at most seven; same robots).
        path: the PNG file to write (atomically).
        name: scenario name, part of the title.
        mode: ``"marching"``, ``"formation"`` or ``"open_loop"``.
        leader: 0-based index of the marching leader.
        dpi: resolution.

    Returns:
        ``path``.

    Raises:
        ValueError: no rollouts or more than seven, an empty one, different robot counts, a bad
            ``mode``, ``leader`` or ``name``.
    """
    check_mode(mode)
    title = plain(check_file_stem(name))
    if not 1 <= len(rollouts) <= len(LADDER_LINESTYLES):
        raise ValueError(
            f"write_ladder_figure: give 1 to {len(LADDER_LINESTYLES)} rollouts, got {len(rollouts)}"
        )
    runs = list(rollouts.values())
    for label, r in rollouts.items():
        check_nonempty(r, label)
    if len({r.num_robots for r in runs}) > 1:
        raise ValueError(
            "write_ladder_figure: the rollouts have different numbers of robots; draw one scenario's"
        )
    n = runs[0].num_robots
    check_leader(leader, n)
    style = Style(n, leader)
    fig, (ax,) = new_figure(1, size=FIGSIZE, sharex=True)
    lines: list[Any] = []
    markers = ("o", "s", "D", "X", "v", "P", "*")  # as LADDER_LINESTYLES: physics "v", its slip tyre "P"
    for k, (label, r) in enumerate(rollouts.items()):
        idx = thin(len(r.t), r.num_robots * len(runs))
        ls = LADDER_LINESTYLES[k]
        add_lines(ax, r.alpha[idx, :, 0], r.alpha[idx, :, 1], style.colors, lw=style.lw, ls=ls, zorder=2)
        end = r.alpha[-1]
        ax.scatter(end[:, 0], end[:, 1], s=style.marker_size, marker=markers[k], facecolors="none",
                   edgecolors=style.colors, linewidths=1.0, zorder=5)  # fmt: skip
        lines.append(
            Line2D([], [], color="0.2", ls=ls, lw=1.5, marker=markers[k], mfc="none", label=plain(label))
        )
    reference = reference_line(ax, runs, mode)
    if reference is not None:
        lines.append(reference)
    start = runs[0].alpha[0]
    ax.scatter(start[:, 0], start[:, 1], s=style.marker_size, facecolors="white", edgecolors=style.colors,
               marker="^", linewidths=1.0, zorder=5)  # fmt: skip
    plane_axes(ax)
    ax.set_title(f"{title}: α paths of the fidelity ladder ({mode})")
    legend(fig, style, [marker_handle("^", "white", "start"), *lines])
    return save_figure(fig, Path(path), dpi)
