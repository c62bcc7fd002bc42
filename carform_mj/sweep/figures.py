"""Sweep figures: convergence maps (2-axis grids), lines (1 axis) and scatter plots (random/lhs).

Written by :func:`carform_mj.sweep.run` into the output folder, atomically, with matplotlib's
Agg canvas (no display, no pyplot state).
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from carform_mj import scenario as scn
from carform_mj.figures import new_figure, save_figure

if TYPE_CHECKING:
    from carform_mj.sweep.spec import Axis, SweepSpec

FIGURE_KINDS = ("convergence_map", "convergence", "samples")
"""The figures a sweep may write, ``NAME_KIND.png`` (one of them, by the spec's mode and axes)."""


def write_figures(spec: SweepSpec, rows: list[dict[str, Any]], out_dir: Path) -> list[Path]:
    """The convergence figures that fit the sweep (see the module docstring); atomic PNGs."""
    varying = [j for j, a in enumerate(spec.axes) if a.values is None or len(a.values) > 1]
    if spec.mode == "grid" and len(varying) == 2:
        return [_map_figure(spec, rows, varying, out_dir / f"{spec.name}_convergence_map.png")]
    if spec.mode == "grid" and len(varying) == 1:
        return [_line_figure(spec, rows, varying[0], out_dir / f"{spec.name}_convergence.png")]
    if spec.mode != "grid" and len(varying) >= 1:
        return [_scatter_figure(spec, rows, varying[:2], out_dir / f"{spec.name}_samples.png")]
    return []


def _label(axis: Axis) -> str:
    units = {"vehicle.steer_limit": "b* [rad]", "trajectory.omega": "ω [rad/s]", "control.k": "k [1/s]",
             "initial.heading_offset": "initial heading offset [rad]",
             "initial.distance_scale": "initial α-error scale [-]", "network.delay": "delay τ [s]",
             "network.loop_delay": "loop delay τ (own and neighbours') [s]"}  # fmt: skip
    return units.get(axis.key, axis.key)


def _per_point(spec: SweepSpec, rows: list[dict[str, Any]]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per design point: fraction converged, median convergence time (NaN if none), any collision."""
    n = spec.num_points
    frac, tconv, coll = np.zeros(n), np.full(n, np.nan), np.zeros(n, dtype=bool)
    for p in range(n):
        group = rows[p * spec.repeats : (p + 1) * spec.repeats]
        frac[p] = np.mean([bool(r["converged"]) for r in group])
        times = [r["convergence_time"] for r in group if r["converged"]]
        if times:
            tconv[p] = float(np.median(times))
        coll[p] = any(bool(r["collision"]) for r in group)
    return frac, tconv, coll


def _log_scale(axis: Axis) -> bool:
    """Plot on a log scale: log-spaced ranges, and value lists of positive numbers spaced more evenly
    in log than in linear terms (e.g. ω = π/60 · 2^(j/2))."""
    if axis.spacing == "log":
        return True
    values = axis.values or ()
    if len(values) < 3 or not all(
        isinstance(v, int | float) and not isinstance(v, bool) and v > 0 for v in values
    ):
        return False
    v = np.sort(np.asarray(values, dtype=float))
    lin, log = np.diff(v), np.diff(np.log(v))
    if lin.min() <= 0:
        return False
    return bool(np.std(log) / np.mean(log) < np.std(lin) / np.mean(lin))


def _coords(axis: Axis) -> tuple[np.ndarray, np.ndarray, list[str] | None]:
    """Cell centres, cell edges and (for non-numeric values) tick labels of a grid axis, sorted."""
    values = list(axis.values or ())
    numeric = all(isinstance(v, int | float) and not isinstance(v, bool) for v in values)
    if not numeric:
        pos = np.arange(len(values), dtype=float)
        return pos, np.arange(len(values) + 1) - 0.5, [str(v) for v in values]
    v = np.asarray(values, dtype=float)
    s = np.sort(v)
    log = _log_scale(axis)
    w = np.log(s) if log else s
    if len(w) == 1:
        edges = np.array([w[0] - 0.5, w[0] + 0.5]) if not log else np.array([w[0] - 0.1, w[0] + 0.1])
    else:
        mid = (w[1:] + w[:-1]) / 2
        edges = np.concatenate(([w[0] - (mid[0] - w[0])], mid, [w[-1] + (w[-1] - mid[-1])]))
    return v, (np.exp(edges) if log else edges), None


def _map_figure(spec: SweepSpec, rows: list[dict[str, Any]], varying: list[int], path: Path) -> Path:
    from matplotlib import colormaps
    from matplotlib.colors import ListedColormap

    jx, jy = varying
    ax_x, ax_y = spec.axes[jx], spec.axes[jy]
    x, xe, xlabels = _coords(ax_x)
    y, ye, ylabels = _coords(ax_y)
    frac, tconv, coll = _per_point(spec, rows)
    shape = tuple(len(a.values or ()) for a in spec.axes)
    # the grid index has the first axis slowest: reshape to the axes, then take the (y, x) plane
    frac_g, t_g, c_g = (a.reshape(shape) for a in (frac, tconv, coll))
    other = tuple(0 if j not in varying else slice(None) for j in range(len(shape)))
    frac_g, t_g, c_g = frac_g[other], t_g[other], c_g[other]
    if jx < jy:  # arrays are (x, y) here: put y on rows
        frac_g, t_g, c_g = frac_g.T, t_g.T, c_g.T
    ox = np.argsort(x) if xlabels is None else np.arange(len(x))
    oy = np.argsort(y) if ylabels is None else np.arange(len(y))
    frac_g, t_g, c_g = frac_g[np.ix_(oy, ox)], t_g[np.ix_(oy, ox)], c_g[np.ix_(oy, ox)]
    xs, ys = np.sort(x) if xlabels is None else x, np.sort(y) if ylabels is None else y

    fig, (left, right) = new_figure(1, 2, size=(12.0, 5.2))
    if spec.repeats == 1:
        cmap = ListedColormap(["#d9534f", "#5cb85c"])
        left.pcolormesh(xe, ye, frac_g, cmap=cmap, vmin=0, vmax=1, edgecolors="white", linewidth=0.5)
        left.set_title("converged (green) / not converged (red)")
    else:
        mesh = left.pcolormesh(
            xe, ye, frac_g, cmap="RdYlGn", vmin=0, vmax=1, edgecolors="white", linewidth=0.5
        )
        fig.colorbar(mesh, ax=left, label=f"fraction converged ({spec.repeats} draws per point)")
        left.set_title("fraction converged")
    cmap_t = colormaps["viridis"].with_extremes(bad="#bbbbbb")
    mesh = right.pcolormesh(xe, ye, np.ma.masked_invalid(t_g), cmap=cmap_t, edgecolors="white", linewidth=0.5)
    fig.colorbar(mesh, ax=right, label="convergence time [s]")
    right.set_title("convergence time (grey: not converged)")
    annotate = t_g.size <= 400
    op = spec.operating_point()
    cx, cy = xs, ys  # the grid values themselves (cells need not be centred on them)
    kx = _inside(xe, 0.82, _log_scale(ax_x))
    ky = _inside(ye, 0.8, _log_scale(ax_y))
    for ax in (left, right):
        iy, ix = np.nonzero(c_g)
        if iy.size:
            ax.plot(kx[ix], ky[iy], ls="none", marker="x", color="black", ms=4.5, mew=1.0, alpha=0.75)
        if ax is right and annotate and np.isfinite(t_g).any():
            light = np.nanpercentile(t_g, 70)
            for iy, ix in zip(*np.nonzero(np.isfinite(t_g)), strict=True):
                ax.text(cx[ix], cy[iy], f"{t_g[iy, ix]:.0f}", ha="center", va="center", fontsize=6.5,
                        color="white" if t_g[iy, ix] < light else "black")  # fmt: skip
        ax.set_xlabel(_label(ax_x))
        ax.set_ylabel(_label(ax_y))
        if _log_scale(ax_x):
            ax.set_xscale("log")
        if _log_scale(ax_y):
            ax.set_yscale("log")
        _grid_ticks(ax.xaxis, x, xlabels)
        _grid_ticks(ax.yaxis, y, ylabels)
        marked = _mark_operating_point(ax, op[jx], op[jy], xe, ye, xlabels, ylabels, ax_x, ax_y)
    tol = spec.recipe.base_table.get("metrics", {}).get("tol", scn.MetricsConfig.tol)
    duration = spec.recipe.base_table["duration"]
    fig.suptitle(f"{spec.name} ({spec.backend}, {duration:g} s): converged = α error ≤ {tol:g} m over at "
                 f"least the last {spec.recipe.settle:g} s")  # fmt: skip
    fig.legend(handles=_legend_handles(spec, marked, bool(c_g.any())), loc="outside lower center", ncols=2,
               fontsize=8, frameon=False)  # fmt: skip
    return save_figure(fig, path)


def _inside(edges: np.ndarray, f: float, log: bool) -> np.ndarray:
    """Points a fraction ``f`` across each cell between consecutive ``edges``."""
    if log:
        le = np.log(edges)
        return np.exp(le[:-1] + f * (le[1:] - le[:-1]))
    return edges[:-1] + f * (edges[1:] - edges[:-1])


def _mark_operating_point(ax: Any, vx: Any, vy: Any, xe: np.ndarray, ye: np.ndarray, xlabels: Any,
                          ylabels: Any, ax_x: Axis, ax_y: Axis) -> bool:  # fmt: skip
    def pos(v: Any, edges: np.ndarray, labels: Any, axis: Axis) -> float | None:
        if labels is not None:
            return float(list(axis.values or ()).index(v)) if v in (axis.values or ()) else None
        if not isinstance(v, int | float) or isinstance(v, bool):
            return None
        return float(v) if edges[0] <= v <= edges[-1] else None

    px, py = pos(vx, xe, xlabels, ax_x), pos(vy, ye, ylabels, ax_y)
    if px is None or py is None:
        return False
    ax.plot(px, py, **_STAR)
    return True


_STAR = {"marker": "*", "ms": 20, "mfc": "none", "mec": "gold", "mew": 2.0, "ls": "none"}


def _legend_handles(spec: SweepSpec, star: bool, crosses: bool) -> list[Any]:
    from matplotlib.lines import Line2D

    handles = []
    if star:
        handles.append(Line2D([], [], **_STAR, label=f"base scenario ({spec.base})"))
    if crosses:
        d = spec.recipe.collision_distance
        limit = "2·l1" if d is None else f"{d:g} m"
        label = f"collision proxy: rear axles closer than {limit} at some instant"
        handles.append(Line2D([], [], ls="none", marker="x", color="black", ms=5, label=label))
    return handles


def _grid_ticks(axis: Any, values: np.ndarray, labels: list[str] | None) -> None:
    """Ticks at the grid values (up to 16 of them), labelled with 3 significant digits."""
    from matplotlib.ticker import NullLocator

    if labels is not None:
        axis.set_ticks(values, labels)
    elif len(values) <= 16:
        v = np.sort(values)
        axis.set_ticks(v, [f"{x:.3g}" for x in v], fontsize=7)
        axis.set_minor_locator(NullLocator())


def _line_figure(spec: SweepSpec, rows: list[dict[str, Any]], j: int, path: Path) -> Path:
    axis = spec.axes[j]
    x, _, labels = _coords(axis)
    frac, tconv, _ = _per_point(spec, rows)
    fin = np.array([np.median([r["final_error_max"] if r["final_error_max"] is not None else np.nan
                               for r in rows[p * spec.repeats : (p + 1) * spec.repeats]])
                    for p in range(spec.num_points)])  # fmt: skip
    order = np.argsort(x) if labels is None else np.arange(len(x))
    fig, (top, bottom) = new_figure(1, 2, size=(11.0, 4.5))
    xs = x[order]
    top.plot(xs, tconv[order], "o-", color="C0", label="convergence time")
    bad = frac[order] < 1
    if bad.any():
        ymax = np.nanmax(tconv) if np.isfinite(tconv).any() else spec.recipe.base_table["duration"]
        top.plot(xs[bad], np.full(bad.sum(), ymax), "x", color="C3", ms=9, label="not (all) converged")
    top.set_ylabel("convergence time [s]")
    bottom.semilogy(xs, np.maximum(fin[order], 1e-16), "o-", color="C1", label="final error (max robot)")
    tol = spec.recipe.base_table.get("metrics", {}).get("tol", scn.MetricsConfig.tol)
    bottom.axhline(tol, color="k", ls="--", lw=0.8, label=f"tol = {tol:g} m")
    bottom.set_ylabel("final error [m]")
    op = spec.operating_point()[j]
    for ax in (top, bottom):
        ax.set_xlabel(_label(axis))
        if _log_scale(axis):
            ax.set_xscale("log")
        if labels is not None:
            ax.set_xticks(x, labels)
        elif isinstance(op, int | float) and not isinstance(op, bool) and xs[0] <= op <= xs[-1]:
            ax.axvline(op, color="goldenrod", lw=1.5, label="base scenario")
        ax.legend(fontsize=8)
    fig.suptitle(f"{spec.name} ({spec.backend})")
    return save_figure(fig, path)


def _scatter_figure(spec: SweepSpec, rows: list[dict[str, Any]], varying: list[int], path: Path) -> Path:
    fig, (ax,) = new_figure(1, 1, size=(7.5, 5.5))
    jx = varying[0]
    xs = np.array([float(spec.params(r["index"])[jx]) for r in rows])
    if len(varying) > 1:
        ys = np.array([float(spec.params(r["index"])[varying[1]]) for r in rows])
    else:
        ys = np.array([np.nan if r["final_error_max"] is None else r["final_error_max"] for r in rows])
    conv = np.array([bool(r["converged"]) for r in rows])
    t = np.array([r["convergence_time"] if r["converged"] else np.nan for r in rows], dtype=float)
    if conv.any():
        sc = ax.scatter(xs[conv], ys[conv], c=t[conv], cmap="viridis", s=18)
        fig.colorbar(sc, ax=ax, label="convergence time [s]")
    if (~conv).any():
        ax.scatter(xs[~conv], ys[~conv], marker="x", color="C3", s=22, label="not converged")
    op = spec.operating_point()
    if len(varying) > 1:
        px, py = op[jx], op[varying[1]]
        inside = all(isinstance(v, int | float) and not isinstance(v, bool) for v in (px, py))
        if inside and xs.min() <= px <= xs.max() and ys.min() <= py <= ys.max():
            ax.plot(px, py, **_STAR, label=f"base scenario ({spec.base})")
    if ax.get_legend_handles_labels()[0]:
        ax.legend(fontsize=8)
    ax.set_xlabel(_label(spec.axes[jx]))
    ax.set_ylabel(_label(spec.axes[varying[1]]) if len(varying) > 1 else "final error [m]")
    for j, setter in ((jx, ax.set_xscale), (varying[1] if len(varying) > 1 else None, ax.set_yscale)):
        if j is not None and _log_scale(spec.axes[j]):
            setter("log")
    fig.suptitle(f"{spec.name} ({spec.backend}, {spec.mode}, {len(rows)} rollouts)")
    return save_figure(fig, path)
