"""Publication-style PNG figures of a rollout, after the paper's section 4.

:func:`write_figures` draws one rollout the way the paper does (Figs. 2-5 without saturation,
Figs. 7-10 with it):

===========================  ===========================================================
``NAME_trajectories.png``    α paths, reference m(t), start markers, final formation and
                             car footprints (Fig. 2 / 7)
``NAME_error.png``           per-robot error norm |α_i − α_i*| vs t, linear and log panels
                             (Fig. 3 / 8)
``NAME_controls.png``        v and u per robot vs t (Fig. 4 / 9)
``NAME_steering.png``        physical β, anti-windup state, ±b* and saturated spans
                             (Fig. 5 / 10)
===========================  ===========================================================

:func:`write_comparison_figures` overlays two rollouts of one scenario (typically the kinematic
and the physics backend) in ``NAME_compare_{paths,error,controls,steering}.png``,
:func:`write_ladder_figure` the α paths of the rungs of ``carform compare --ladder``, and
:func:`write_distance_figure` draws the closest chassis-to-chassis distance of one or more rollouts
over time.

The modules, one per family of figures: :mod:`~carform_mj.plots.paper` (the paper's figures of one
rollout, and the time-series figures the comparison reuses), :mod:`~carform_mj.plots.comparison`,
:mod:`~carform_mj.plots.distance`, and :mod:`~carform_mj.plots.style` (robot colours and labels,
argument checks and line helpers that they all share). Every public name is re-exported here, so
``from carform_mj import plots; plots.write_figures(...)`` is all a caller needs.

Only the :class:`~carform_mj.rollout.Rollout` contract is read. Figures are built on
:class:`matplotlib.figure.Figure` with an explicit Agg canvas -- never pyplot's global state -- so
plotting works headless and from several threads at once (:func:`carform_mj.figures.new_figure`).
Every file is written atomically (:func:`carform_mj.figures.save_figure`): an interrupted call
leaves either the previous file or the complete new one, never a partial or temporary file.

Robots are labelled R1..Rn (1-based, as in the paper) and keep the same colour in every figure.
Large groups (hundreds of robots, long runs) are drawn with one collection per figure element and
time series are thinned to a bounded number of vertices, so rendering time stays bounded.
"""

from __future__ import annotations

from carform_mj.plots.comparison import (
    COMPARISON_KINDS,
    LADDER_LINESTYLES,
    write_comparison_figures,
    write_ladder_figure,
)
from carform_mj.plots.distance import write_distance_figure
from carform_mj.plots.paper import FIGURE_KINDS, write_figures
from carform_mj.plots.style import FIGSIZE, LEGEND_MAX_ROBOTS, MODES, robot_colors, robot_labels

__all__ = [
    "COMPARISON_KINDS",
    "FIGSIZE",
    "FIGURE_KINDS",
    "LADDER_LINESTYLES",
    "LEGEND_MAX_ROBOTS",
    "MODES",
    "robot_colors",
    "robot_labels",
    "write_comparison_figures",
    "write_distance_figure",
    "write_figures",
    "write_ladder_figure",
]
