"""Helpers that several modules share: argument validators and headless matplotlib figures.

The validators raise :class:`ValueError` whose message starts with the offending key, as every
user-facing check of the package does. The figure helpers build on
:class:`matplotlib.figure.Figure` with an explicit Agg canvas -- never pyplot's global state -- so
figures are drawn headless and from several threads at once, and write PNGs atomically through
:func:`carform_mj.io.atomic_path`. matplotlib is imported only when a figure is made, so that the
validators stay cheap to import (the rendering package uses them without plotting anything).
"""

from __future__ import annotations

import math
import os
from collections.abc import Sequence
from fractions import Fraction
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from carform_mj import io

if TYPE_CHECKING:
    from matplotlib.axes import Axes
    from matplotlib.figure import Figure

__all__ = ["check_name", "check_positive", "new_figure", "save_figure"]

# Characters that a file name may not hold on any of the platforms the outputs are copied to.
_BAD_NAME_CHARS = '/\\:*?"<>|\0'


def check_positive(value: Any, name: str) -> float:
    """``value`` as a float, checked to be a finite number > 0.

    Args:
        value: an int, float, numpy number or :class:`fractions.Fraction` (not a bool).
        name: the key the value was given as; it starts the error message.

    Returns:
        ``float(value)``.

    Raises:
        ValueError: ``"NAME: ..."`` if ``value`` is not a number, not finite, or not > 0.
    """
    if isinstance(value, bool) or not isinstance(value, int | float | np.number | Fraction):
        raise ValueError(f"{name}: expected a number > 0, got {value!r}")
    value = float(value)
    if not (math.isfinite(value) and value > 0):
        raise ValueError(f"{name}: must be a finite number > 0, got {value!r}")
    return value


def check_name(name: str) -> str:
    """``name`` checked to be a plain file name: it names output files (``NAME.mp4``, ``NAME_error.png``).

    Args:
        name: a non-empty string without path separators, ``: * ? " < > |`` or NUL, not starting
            with ``.`` (no hidden files, no ``..``).

    Returns:
        ``name`` unchanged.

    Raises:
        ValueError: ``"name: ..."`` if ``name`` is not such a string.
    """
    if not isinstance(name, str) or not name or any(c in name for c in _BAD_NAME_CHARS) or name[0] == ".":
        raise ValueError(f"name: {name!r} must be a plain file name (it names the output files)")
    return name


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
