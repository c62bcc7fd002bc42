"""The distance figure: the smallest chassis-to-chassis distance over time, one line per rollout."""

from __future__ import annotations

import os
from collections.abc import Mapping
from pathlib import Path

from carform_mj.figures import new_figure, save_figure
from carform_mj.plots.style import FIGSIZE, check_nonempty, plain
from carform_mj.rollout import Rollout
from carform_mj.validation import check_file_stem

__all__ = ["write_distance_figure"]


def write_distance_figure(
    rollouts: Mapping[str, Rollout],
    path: str | os.PathLike[str],
    *,
    name: str,
    safety: float | None = None,
    dpi: int = 120,
) -> Path:
    """Smallest chassis-to-chassis distance over time of one or more rollouts (one line each).

    Args:
        rollouts: label -> rollout with the ``chassis_distance`` extra (every backend records it).
        path: the PNG file to write.
        name: the title.
        safety: the avoidance safety distance on α [m], drawn for reference.
        dpi: resolution of the PNG file.

    Returns:
        ``path``.

    Raises:
        ValueError: on a ``name`` that is not a plain file name, an empty rollout, or one without
            the ``chassis_distance`` extra.
    """
    title = plain(check_file_stem(name))
    fig, (ax,) = new_figure(1, size=FIGSIZE, sharex=True)
    for k, (label, r) in enumerate(rollouts.items()):
        check_nonempty(r, label)
        if "chassis_distance" not in r.extras:
            raise ValueError(f"rollouts[{label!r}]: has no chassis_distance extra")
        ax.plot(r.t, r.extras["chassis_distance"], lw=1.4, color=f"C{k}", label=plain(label))
    if safety is not None:
        ax.axhline(safety, color="k", ls=":", lw=1.0, label=f"avoidance safety distance (on α) {safety:g} m")
    ax.axhline(0.0, color="0.3", lw=0.8)
    ax.set_xlabel("t [s]")
    ax.set_ylabel("min chassis distance [m]")
    ax.set_title(f"{title}: closest pair of chassis (0 = touching)")
    ax.set_ylim(bottom=-0.5)
    ax.legend(loc="best", fontsize="small")
    return save_figure(fig, path, dpi)
