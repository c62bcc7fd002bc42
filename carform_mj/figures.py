"""Headless matplotlib figures, shared by the plots, the sweeps' figures and the studies.

The helpers build on :class:`matplotlib.figure.Figure` with an explicit Agg canvas -- never
pyplot's global state -- so figures are drawn headless and from several threads at once, and write
PNGs atomically through :func:`carform_mj.io.atomic_path`. matplotlib is imported only when a
figure is made, so that importing this module stays cheap.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING

from carform_mj import io

if TYPE_CHECKING:
    from matplotlib.axes import Axes
    from matplotlib.figure import Figure

__all__ = ["new_figure", "save_figure"]


def new_figure(
    nrows: int = 1,
    ncols: int = 1,
    *,
    size: tuple[float, float],
    sharex: bool = False,
    height_ratios: Sequence[float] | None = None,
) -> tuple[Figure, list[Axes]]:
    """A constrained-layout figure on its own Agg canvas with an ``nrows`` x ``ncols`` grid of axes.

    Args:
        nrows, ncols: the grid of axes.
        size: ``(width, height)`` of the figure [inch].
        sharex: whether the axes share their x axis (time series stacked in one column).
        height_ratios: relative heights of the rows, ``nrows`` numbers; None: equal rows.

    Returns:
        The figure and its axes in row-major order (a list of ``nrows * ncols``, even for one).
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=size, layout="constrained")
    FigureCanvasAgg(fig)
    gridspec_kw = {"height_ratios": list(height_ratios)} if height_ratios is not None else None
    axes = fig.subplots(nrows, ncols, sharex=sharex, squeeze=False, gridspec_kw=gridspec_kw)
    return fig, list(axes.ravel())


def save_figure(fig: Figure, path: str | os.PathLike[str], dpi: int = 120) -> Path:
    """Write ``fig`` as a PNG at ``dpi``, atomically (:func:`carform_mj.io.atomic_path`).

    Args:
        fig: the figure, e.g. from :func:`new_figure`.
        path: the PNG file; its folder is created if missing.
        dpi: resolution [dots per inch].

    Returns:
        ``path`` as a :class:`pathlib.Path`.
    """
    path = Path(path)
    with io.atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=dpi)
    return path
