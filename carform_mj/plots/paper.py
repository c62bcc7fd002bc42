"""The paper's figures of one rollout (section 4: Figs. 2-5 without saturation, Figs. 7-10 with it).

:func:`write_figures` writes all four; the time-series figures (:func:`error_figure`,
:func:`controls_figure`, :func:`steering_figure`) also draw the two rollouts of a comparison
(:mod:`carform_mj.plots.comparison`).
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.axes import Axes
from matplotlib.collections import LineCollection, PolyCollection
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from matplotlib.patches import Patch, Polygon

from carform_mj.figures import new_figure, save_figure
from carform_mj.plots.style import (
    FIGSIZE,
    LINESTYLES,
    Style,
    add_lines,
    check_leader,
    check_mode,
    check_nonempty,
    has_ref,
    legend,
    marker_handle,
    plain,
    plane_axes,
    rollout_handles,
    thin,
    time_limits,
)
from carform_mj.rollout import Rollout
from carform_mj.validation import check_file_stem

FIGURE_KINDS = ("trajectories", "error", "controls", "steering")
"""File suffixes written by :func:`write_figures`, in the order returned."""

__all__ = ["FIGURE_KINDS", "controls_figure", "error_figure", "steering_figure", "write_figures"]

_STAR_POLYGON_MAX = 20  # up to this N the final formation polygon visits every robot
_LOG_FLOOR = 1e-12  # log panels show at most this many decades below the peak


def write_figures(
    rollout: Rollout,
    out_dir: str | os.PathLike[str],
    *,
    name: str,
    mode: str,
    leader: int | None = None,
    dpi: int = 120,
    wheelbase: float | Sequence[float] | np.ndarray | None = None,
    half_track: float | Sequence[float] | np.ndarray | None = None,
) -> list[Path]:
    """Write the paper-style figures of one rollout as PNG files.

    Args:
        rollout: the recorded trajectory.
        out_dir: destination folder (created if missing).
        name: scenario name: the file prefix and part of every title.
        mode: ``"marching"``, ``"formation"`` or ``"open_loop"``, the control mode; in marching
            mode the reference m(t) is drawn where it is finite; in open-loop mode there is no
            error figure and no final formation (no desired α).
        leader: 0-based index of the marching leader, labelled "(leader)".
        dpi: resolution of the PNG files.
        wheelbase, half_track: car dimensions l3 and l1 [m] (a number, or an array of shape (N,))
            for the footprints in the trajectory figure. By default l3 (and the control-point
            offset e) are recovered from ``pose`` and ``alpha`` by least squares on eq. (6), and
            l1 = l3 / 2 (the paper's proportions).

    Returns:
        ``NAME_trajectories.png``, ``NAME_error.png`` (not in open-loop mode), ``NAME_controls.png``,
        ``NAME_steering.png`` in that order.

    Raises:
        ValueError: on an unknown ``mode``, a ``leader`` outside ``0..N-1``, a ``name`` that is not
            a plain file name (:func:`carform_mj.validation.check_file_stem`), or an empty rollout.
    """
    check_mode(mode)
    title = plain(check_file_stem(name))
    check_nonempty(rollout, "rollout")
    n = rollout.num_robots
    check_leader(leader, n)
    out_dir = Path(out_dir)
    style = Style(n, leader)
    builders = {
        "trajectories": lambda: _fig_trajectories(
            rollout, style, name=title, mode=mode, wheelbase=wheelbase, half_track=half_track
        ),
        "error": lambda: error_figure([rollout], style, name=title, mode=mode, labels=None),
        "controls": lambda: controls_figure([rollout], style, name=title, labels=None),
        "steering": lambda: steering_figure([rollout], style, name=title, labels=None),
    }
    kinds = [k for k in FIGURE_KINDS if not (k == "error" and mode == "open_loop")]
    return [save_figure(builders[kind](), out_dir / f"{name}_{kind}.png", dpi) for kind in kinds]


# --------------------------------------------------------------------------- figures


def _fig_trajectories(
    r: Rollout,
    style: Style,
    *,
    name: str,
    mode: str,
    wheelbase: Any,
    half_track: Any,
) -> Figure:
    fig, (ax,) = new_figure(1, size=FIGSIZE, sharex=True)
    idx = thin(len(r.t), r.num_robots)
    alpha = r.alpha
    add_lines(ax, alpha[idx, :, 0], alpha[idx, :, 1], style.colors, lw=style.lw, zorder=2)
    extra: list[Any] = []
    if has_ref(r, mode):
        ax.plot(r.ref[idx, 0], r.ref[idx, 1], color="k", ls="--", lw=1.2, zorder=3)
        extra.append(Line2D([], [], color="k", ls="--", lw=1.2, label="reference $m(t)$"))

    start = alpha[0]
    ax.scatter(
        start[:, 0],
        start[:, 1],
        s=style.marker_size,
        facecolors="white",
        edgecolors=style.colors,
        linewidths=1.2,
        zorder=5,
    )
    extra.append(marker_handle("o", "white", "start"))

    final, _ = _last_finite(alpha)
    ok = np.all(np.isfinite(final), axis=1) & (mode != "open_loop")  # open loop: no formation to show
    if ok.sum() >= 3:
        verts = final[ok][_polygon_order(final[ok])]
        ax.add_patch(Polygon(verts, closed=True, facecolor="0.6", alpha=0.18, edgecolor="none", zorder=1))
        ax.add_patch(Polygon(verts, closed=True, fill=False, edgecolor="0.25", lw=0.9, ls="-", zorder=4))
        extra.append(Patch(facecolor=(0.6, 0.6, 0.6, 0.18), edgecolor="0.25", label="final formation"))
    elif ok.sum() == 2:
        ax.plot(final[ok, 0], final[ok, 1], color="0.25", lw=0.9, zorder=4)
        extra.append(Line2D([], [], color="0.25", lw=0.9, label="final formation"))

    target, _ = _last_finite(r.alpha_ref)
    if np.isfinite(target).any():
        ax.scatter(
            target[:, 0],
            target[:, 1],
            s=style.marker_size * 1.2,
            marker="x",
            c="k",
            linewidths=1.0,
            zorder=6,
        )
        extra.append(marker_handle("x", "k", r"desired $\alpha_i^*$ (final)"))

    car_t = _draw_cars(ax, r, style, wheelbase=wheelbase, half_track=half_track)
    if car_t is not None:
        extra.append(Patch(facecolor=(0.5, 0.5, 0.5, 0.4), edgecolor="0.3", label=car_t))

    plane_axes(ax)
    ax.set_title(f"{name}: trajectories of the control points α ({mode})")
    legend(fig, style, extra)
    return fig


def error_figure(
    rollouts: Sequence[Rollout], style: Style, *, name: str, mode: str, labels: tuple[str, str] | None
) -> Figure:
    """Per-robot error norm |α_i − α_i*| [m] against t [s], linear (top) and log (bottom) panels (Fig. 3 / 8).

    Args:
        rollouts: one rollout, or the two of a comparison (the second drawn dashed).
        style: colours, labels and line widths of the robots.
        name: the title's prefix, already escaped (:func:`carform_mj.plots.style.plain`).
        mode: ``"marching"`` (tracking error) or ``"formation"`` (formation error).
        labels: legend names of the two rollouts of a comparison; None for one rollout.

    Returns:
        The figure, not yet saved.
    """
    fig, (ax_lin, ax_log) = new_figure(2, size=FIGSIZE, sharex=True)
    what = "tracking error" if mode == "marching" else "formation error"
    hi = 0.0
    lo = np.inf
    any_finite = False
    for k, r in enumerate(rollouts):
        with np.errstate(invalid="ignore"):
            err = np.linalg.norm(r.error, axis=-1)
        idx = thin(len(r.t), r.num_robots)
        t, e = r.t[idx], err[idx]
        add_lines(ax_lin, t, e, style.colors, lw=style.lw, ls=LINESTYLES[k])
        pos = np.where(np.isfinite(e) & (e > 0), e, np.nan)
        add_lines(ax_log, t, pos, style.colors, lw=style.lw, ls=LINESTYLES[k])
        any_finite = any_finite or bool(np.isfinite(err).any())
        full_pos = err[np.isfinite(err) & (err > 0)]
        if full_pos.size:
            hi = max(hi, float(full_pos.max()))
            lo = min(lo, float(full_pos.min()))
    for ax in (ax_lin, ax_log):
        ax.autoscale_view()
        ax.grid(True, alpha=0.3)
    ax_lin.set_ylim(bottom=0.0)
    ax_log.set_yscale("log")
    if hi > 0:
        lo = max(lo, hi * _LOG_FLOOR)
        ax_log.set_ylim(lo / 2.0, hi * 2.0)
    else:
        ax_log.set_ylim(1e-3, 1.0)
        ax_log.text(
            0.5,
            0.5,
            "error identically zero" if any_finite else "no finite error samples",
            transform=ax_log.transAxes,
            ha="center",
        )
    ax_lin.set_ylabel(r"$|\alpha_i - \alpha_i^*|$ [m]")
    ax_log.set_ylabel(r"$|\alpha_i - \alpha_i^*|$ [m] (log)")
    ax_log.set_xlabel("t [s]")
    time_limits(ax_log, rollouts)
    suffix = f", {labels[0]} vs {labels[1]}" if labels else ""
    ax_lin.set_title(f"{name}: {what} per robot{suffix} ({mode})")
    legend(fig, style, rollout_handles(labels))
    return fig


def controls_figure(
    rollouts: Sequence[Rollout], style: Style, *, name: str, labels: tuple[str, str] | None
) -> Figure:
    """Control signals v_i [1/s] (top) and u_i [rad/s] (bottom) of every robot against t [s] (Fig. 4 / 9).

    Args:
        rollouts: one rollout, or the two of a comparison (the second drawn dashed).
        style: colours, labels and line widths of the robots.
        name: the title's prefix, already escaped (:func:`carform_mj.plots.style.plain`).
        labels: legend names of the two rollouts of a comparison; None for one rollout.

    Returns:
        The figure, not yet saved.
    """
    fig, (ax_v, ax_u) = new_figure(2, size=FIGSIZE, sharex=True)
    for k, r in enumerate(rollouts):
        idx = thin(len(r.t), r.num_robots)
        t = r.t[idx]
        add_lines(ax_v, t, r.control[idx, :, 0], style.colors, lw=style.lw, ls=LINESTYLES[k])
        add_lines(ax_u, t, r.control[idx, :, 1], style.colors, lw=style.lw, ls=LINESTYLES[k])
    for ax in (ax_v, ax_u):
        ax.autoscale_view()
        ax.grid(True, alpha=0.3)
        ax.axhline(0.0, color="0.5", lw=0.6, zorder=0)
    ax_v.set_ylabel("$v_i$ [1/s]")
    ax_u.set_ylabel("$u_i$ [rad/s]")
    ax_u.set_xlabel("t [s]")
    time_limits(ax_u, rollouts)
    suffix = f", {labels[0]} vs {labels[1]}" if labels else ""
    ax_v.set_title(f"{name}: control signals $v_i$, $u_i${suffix}")
    legend(fig, style, rollout_handles(labels))
    return fig


def steering_figure(
    rollouts: Sequence[Rollout], style: Style, *, name: str, labels: tuple[str, str] | None
) -> Figure:
    """Turning angles β_i [rad] against t [s] with ±b*, saturated spans and, for one rollout, the
    anti-windup state (in a panel of its own when it winds up far beyond β) (Fig. 5 / 10).

    Args:
        rollouts: one rollout, or the two of a comparison (the second drawn dashed).
        style: colours, labels and line widths of the robots.
        name: the title's prefix, already escaped (:func:`carform_mj.plots.style.plain`).
        labels: legend names of the two rollouts of a comparison; None for one rollout.

    Returns:
        The figure, not yet saved.
    """
    compare = labels is not None
    limits = np.unique(np.concatenate([np.abs(r.steer_limit) for r in rollouts]))
    limits = limits[np.isfinite(limits)]
    # The view is sized to the physical angle and ±b*; a wound-up anti-windup state that leaves it
    # gets a full-range panel of its own below, so it does not squash the physical angles.
    view = _finite_range([r.pose[..., 3] for r in rollouts] + [limits, -limits])
    state_range = _finite_range([r.steer_state for r in rollouts]) if not compare else None
    split = bool(
        view is not None
        and state_range is not None
        and (state_range[0] < view[0] - 0.25 * _width(view) or state_range[1] > view[1] + 0.25 * _width(view))
    )
    fig, axes = new_figure(
        2 if split else 1, size=FIGSIZE, sharex=True, height_ratios=(2.0, 1.0) if split else None
    )
    ax = axes[0]
    extra: list[Any] = rollout_handles(labels)
    if not compare:
        extra.append(Line2D([], [], color="0.2", lw=style.lw, label=r"physical $\beta_i$"))
        extra.append(Line2D([], [], color="0.2", lw=0.9, ls=":", label="anti-windup state"))
    for k, r in enumerate(rollouts):
        idx = thin(len(r.t), r.num_robots)
        t = r.t[idx]
        add_lines(ax, t, r.pose[idx, :, 3], style.colors, lw=style.lw, ls=LINESTYLES[k], zorder=3)
        if not compare:
            for a in axes:
                add_lines(a, t, r.steer_state[idx], style.colors, lw=0.9, ls=":", zorder=2)
            shaded = [_shade_saturation(a, r, style, strips=a is ax) for a in axes]
            if any(shaded):
                extra.append(Patch(facecolor="0.5", alpha=0.2, label="saturated (any robot)"))
                if style.legend:
                    extra.append(Patch(facecolor="0.3", alpha=0.8, label="saturated (per-robot strips)"))
    if limits.size:
        # Dashed as in the paper; dash-dotted in comparisons, where dashes mark the second rollout.
        lim_style = {"color": "k", "ls": "-." if compare else "--", "lw": 1.0}
        for a in axes:
            for b in limits:
                a.axhline(b, zorder=4, **lim_style)
                a.axhline(-b, zorder=4, **lim_style)
        extra.append(Line2D([], [], label=r"$\pm b^*$", **lim_style))
    for a in axes:
        a.autoscale_view()
        a.grid(True, alpha=0.3)
        a.axhline(0.0, color="0.5", lw=0.6, zorder=0)
    if view is not None and (split or limits.size):
        pad = 0.12 * _width(view) if _width(view) > 0 else 0.1
        ax.set_ylim(view[0] - pad, view[1] + pad)
    ax.set_ylabel(r"$\beta_i$ [rad]")
    sec = ax.secondary_yaxis("right", functions=(np.rad2deg, np.deg2rad))
    sec.set_ylabel("[deg]")
    if split:
        axes[1].set_ylabel("anti-windup\nstate [rad]")
    axes[-1].set_xlabel("t [s]")
    time_limits(axes[-1], rollouts)
    suffix = f", {labels[0]} vs {labels[1]}" if labels else ""
    ax.set_title(f"{name}: turning angles $\\beta_i${suffix}")
    legend(fig, style, extra)
    return fig


def _finite_range(arrays: Sequence[np.ndarray]) -> tuple[float, float] | None:
    """(min, max) over the finite entries of ``arrays``; None when there are none."""
    lo, hi = np.inf, -np.inf
    for arr in arrays:
        vals = np.asarray(arr, dtype=float)
        vals = vals[np.isfinite(vals)]
        if vals.size:
            lo, hi = min(lo, float(vals.min())), max(hi, float(vals.max()))
    return (lo, hi) if lo <= hi else None


def _width(rng: tuple[float, float]) -> float:
    return rng[1] - rng[0]


# --------------------------------------------------------------------------- drawing helpers


def _runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """Half-open index ranges ``[i0, i1)`` where the 1-D boolean ``mask`` is True."""
    padded = np.concatenate([[False], mask.astype(bool), [False]])
    edges = np.flatnonzero(np.diff(padded.astype(np.int8)))
    return list(zip(edges[::2].tolist(), edges[1::2].tolist(), strict=True))


def _spans(t: np.ndarray, mask: np.ndarray) -> list[tuple[float, float]]:
    """``(start, width)`` time spans where ``mask`` holds, each sample covering up to the next one."""
    out = []
    for i0, i1 in _runs(mask):
        end = t[min(i1, len(t) - 1)]
        out.append((float(t[i0]), float(end - t[i0])))
    return out


def _shade_saturation(ax: Axes, r: Rollout, style: Style, *, strips: bool = True) -> bool:
    """Shade the time spans where any robot saturates (grey, full height).

    With ``strips`` and a robot legend, each saturating robot also gets a thin strip in its colour
    along the top of the axes, so overlapping spans of several robots stay readable.
    """
    sat = r.saturated
    if not sat.any():
        return False
    trans = ax.get_xaxis_transform()
    ax.broken_barh(
        _spans(r.t, sat.any(axis=1)),
        (0.0, 1.0),
        transform=trans,
        facecolors="0.5",
        alpha=0.2,
        edgecolor="none",
        zorder=0,
    )
    if strips and style.legend:
        h = 0.022
        for i in np.flatnonzero(sat.any(axis=0)):
            ax.broken_barh(
                _spans(r.t, sat[:, i]),
                (1.0 - (i + 1) * h, 0.8 * h),
                transform=trans,
                facecolors=style.colors[i],
                alpha=0.9,
                edgecolor="none",
                zorder=1,
            )
    return True


def _polygon_order(points: np.ndarray) -> np.ndarray:
    """Vertex order of the final-formation polygon: by angle about the centroid (a star-shaped
    polygon through every robot) for small groups, the convex hull for large ones."""
    if len(points) > _STAR_POLYGON_MAX:
        return _convex_hull(points)
    d = points - points.mean(axis=0)
    ang = np.arctan2(d[:, 1], d[:, 0])
    return np.lexsort((np.hypot(d[:, 0], d[:, 1]), ang))


def _convex_hull(points: np.ndarray) -> np.ndarray:
    """Indices of the convex hull of 2-D ``points`` (Andrew's monotone chain), counter-clockwise."""
    order = np.lexsort((points[:, 1], points[:, 0]))

    def cross(o: int, a: int, b: int) -> float:
        return float(
            (points[a, 0] - points[o, 0]) * (points[b, 1] - points[o, 1])
            - (points[a, 1] - points[o, 1]) * (points[b, 0] - points[o, 0])
        )

    lower: list[int] = []
    for i in order:
        while len(lower) >= 2 and cross(lower[-2], lower[-1], i) <= 0:
            lower.pop()
        lower.append(int(i))
    upper: list[int] = []
    for i in order[::-1]:
        while len(upper) >= 2 and cross(upper[-2], upper[-1], i) <= 0:
            upper.pop()
        upper.append(int(i))
    hull = lower[:-1] + upper[:-1]
    return np.asarray(hull if len(hull) >= 2 else order, dtype=int)


def _vehicle_geometry(r: Rollout) -> tuple[np.ndarray, np.ndarray]:
    """Estimate each robot's wheelbase l3 and control-point offset e from eq. (6).

    α − (x, y) = l3·(cos θ, sin θ) + e·(cos(θ+β), sin(θ+β)) is linear in (l3, e); it is solved by
    least squares over all finite samples. When β never varies enough to separate the two terms,
    the whole distance is attributed to l3 (e = 0). Robots with no usable samples get NaN.
    """
    th, be = r.pose[..., 2], r.pose[..., 3]
    d = r.alpha - r.pose[..., :2]
    ok = np.isfinite(d).all(axis=-1) & np.isfinite(th) & np.isfinite(be)
    w = ok.astype(float)
    th, be = np.where(ok, th, 0.0), np.where(ok, be, 0.0)
    d = np.where(ok[..., None], d, 0.0)
    h1 = np.stack([np.cos(th), np.sin(th)], axis=-1)
    h2 = np.stack([np.cos(th + be), np.sin(th + be)], axis=-1)
    cnt = w.sum(axis=0)
    c = (w * np.cos(be)).sum(axis=0)  # h1·h2 = cos β
    r1 = (w * (d * h1).sum(-1)).sum(axis=0)
    r2 = (w * (d * h2).sum(-1)).sum(axis=0)
    det = cnt * cnt - c * c
    good = det > 1e-6 * np.maximum(cnt, 1.0) ** 2
    safe_det = np.where(good, det, 1.0)
    l3 = np.where(good, (cnt * r1 - c * r2) / safe_det, r1 / np.maximum(cnt, 1.0))
    e = np.where(good, (cnt * r2 - c * r1) / safe_det, 0.0)
    none = cnt == 0
    return np.where(none, np.nan, l3), np.where(none, np.nan, e)


def _per_robot(value: Any, n: int, what: str) -> np.ndarray:
    arr = np.asarray(value, dtype=float)
    if arr.ndim == 0:
        return np.full(n, float(arr))
    if arr.shape != (n,):
        raise ValueError(f"{what}: expected a number or an array of shape ({n},), got shape {arr.shape}")
    return arr


def _draw_cars(ax: Axes, r: Rollout, style: Style, *, wheelbase: Any, half_track: Any) -> str | None:
    """Car footprints (body, steered front wheel, heading arrow) at each robot's last finite pose.

    Returns the legend label (which instant is drawn), or None when no pose is finite.
    """
    n = r.num_robots
    pose, last = _last_finite(r.pose)
    if wheelbase is not None:
        l3 = _per_robot(wheelbase, n, "wheelbase")
    else:
        l3, _ = _vehicle_geometry(r)
    pts = r.alpha.reshape(-1, 2)
    pts = pts[np.isfinite(pts).all(axis=1)]
    span = float(np.ptp(pts, axis=0).max()) if len(pts) else 0.0
    fallback = 0.03 * span if span > 0 else 1.0
    l3 = np.where(np.isfinite(l3) & (np.abs(l3) > 1e-9), np.abs(l3), fallback)
    l1 = _per_robot(half_track, n, "half_track") if half_track is not None else 0.5 * l3
    ok = np.isfinite(pose).all(axis=1)
    if not ok.any():
        return None
    times = np.unique(r.t[last[ok]])
    label = f"cars at t = {times[0]:.4g} s" if len(times) == 1 else "cars at last finite pose"
    x, y, th, be = pose[ok].T
    l3, l1, colors = l3[ok], np.abs(l1[ok]), style.colors[ok]
    # Body rectangle in the body frame (origin: rear-axle midpoint, x forward).
    bx = np.stack([-0.3 * l3, 1.3 * l3, 1.3 * l3, -0.3 * l3], axis=1)
    by = np.stack([-l1, -l1, l1, l1], axis=1)
    c, s = np.cos(th)[:, None], np.sin(th)[:, None]
    body = np.stack([x[:, None] + c * bx - s * by, y[:, None] + s * bx + c * by], axis=-1)
    face = colors.copy()
    face[:, 3] = 0.35
    ax.add_collection(
        PolyCollection(list(body), facecolors=face, edgecolors=colors, linewidths=0.8, zorder=7), autolim=True
    )
    # Front wheel at (l3, 0), turned by β; rear wheels at (0, ±l1).
    fx, fy = x + l3 * np.cos(th), y + l3 * np.sin(th)
    half = 0.25 * l3
    wheels = [
        np.array(
            [
                [fx - half * np.cos(th + be), fy - half * np.sin(th + be)],
                [fx + half * np.cos(th + be), fy + half * np.sin(th + be)],
            ]
        ).transpose(2, 0, 1)
    ]
    for side in (-1.0, 1.0):
        cx, cy = x - side * l1 * np.sin(th), y + side * l1 * np.cos(th)
        wheels.append(
            np.array(
                [
                    [cx - half * np.cos(th), cy - half * np.sin(th)],
                    [cx + half * np.cos(th), cy + half * np.sin(th)],
                ]
            ).transpose(2, 0, 1)
        )
    ax.add_collection(
        LineCollection(
            list(np.concatenate(wheels)),
            colors="k",
            linewidths=2.0 if style.legend else 1.0,
            capstyle="butt",
            zorder=8,
        ),
        autolim=False,
    )
    # Heading arrow from the body's nose.
    nx, ny = x + 1.3 * l3 * np.cos(th), y + 1.3 * l3 * np.sin(th)
    ax.quiver(
        nx,
        ny,
        l3 * np.cos(th),
        l3 * np.sin(th),
        angles="xy",
        scale_units="xy",
        scale=1.0,
        color=colors,
        width=0.004 if style.legend else 0.002,
        zorder=9,
    )
    ax.update_datalim(np.column_stack([nx + l3 * np.cos(th), ny + l3 * np.sin(th)]))
    return label


def _last_finite(arr: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Each robot's last sample whose entries are all finite.

    Args:
        arr: shape ``(T, N, k)``.

    Returns:
        ``(values, index)``: ``values`` of shape ``(N, k)``, NaN for a robot that is never finite;
        ``index`` of shape ``(N,)``, the time index of each value (0 where none).
    """
    ok = np.isfinite(arr).all(axis=-1)  # (T, N)
    t_len = arr.shape[0]
    index = np.where(ok.any(axis=0), t_len - 1 - np.argmax(ok[::-1], axis=0), 0)
    values = arr[index, np.arange(arr.shape[1])].astype(float)
    values[~ok.any(axis=0)] = np.nan
    return values, index
