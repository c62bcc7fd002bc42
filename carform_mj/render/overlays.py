"""Overlays of a rendered rollout: 3-D line geoms appended to the scene, and the text box.

The geoms (:class:`OverlayGeoms`) are appended to a :class:`mujoco.MjvScene` after
``update_scene`` -- ``renderer.scene`` offscreen, ``viewer.user_scn`` in the viewer -- so they are
lit and depth-tested like the cars: a fading trail of each robot's α over the last
:data:`TRAIL_SECONDS`, the desired trajectory m(t) (marching) and a marker at the current m(t), the
formation graph's edges between neighbours' α, and a ring at each robot's desired α
(:func:`draw_overlays`, from an :class:`OverlayPlan` fixed for a whole video).

The text box (:class:`TextBox`: time, playback speed, mean tracking error, which robots are
saturated) is drawn onto the pixels with Pillow's built-in font: MuJoCo's own text
(``mjr_overlay``) is not exposed by :class:`mujoco.Renderer`, and Pillow (a dependency of imageio
and matplotlib) costs well under a millisecond a frame, where a matplotlib figure per frame would
cost tens.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from carform_mj.render.scene import Track

if TYPE_CHECKING:  # mujoco is imported only once a GL backend is chosen (gl.ensure_gl)
    import mujoco

__all__ = ["TRAIL_SECONDS", "OverlayGeoms", "OverlayPlan", "TextBox", "draw_overlays", "simplify"]

TRAIL_SECONDS = 20.0
"""Length of the fading α trails [s of simulated time]."""


class OverlayGeoms:
    """Appends line geoms to an :class:`mujoco.MjvScene`, never past its ``maxgeom``.

    Call :meth:`begin` after each ``update_scene`` and :meth:`end` before rendering. Slots past the
    model's own geoms keep what was written there the frame before (``mjv_updateScene`` rewrites
    only the model's geoms), so a slot is initialized with ``mjv_initGeom`` once and afterwards
    only its end points and colour are set, as long as the model's geom count stays the same.
    """

    def __init__(self) -> None:
        import mujoco

        self.mj = mujoco
        self.line_type = mujoco.mjtGeom.mjGEOM_LINE
        self.scene: Any = None
        self.dropped = 0
        self._first = -1  # the slot after the model's geoms when the slots were initialized
        self._ready = 0  # slots initialized from there
        self._k = 0
        self._max = 0

    def begin(self, scene: mujoco.MjvScene) -> OverlayGeoms:
        """Start appending after the geoms already in ``scene``; returns ``self``."""
        if scene is not self.scene or scene.ngeom != self._first:
            self.scene, self._first, self._ready = scene, scene.ngeom, 0
        self._k, self._max = scene.ngeom, scene.maxgeom
        return self

    def end(self) -> None:
        """Make the geoms appended since :meth:`begin` part of the scene (``scene.ngeom``)."""
        self.scene.ngeom = self._k

    def line(self, p0: np.ndarray, p1: np.ndarray, rgba: np.ndarray, width: float) -> None:
        """Append a line from ``p0`` to ``p1`` (world points (3,) [m]), ``rgba`` (4,) float32, ``width``
        [px]; counted in ``dropped`` instead when the scene is full."""
        k = self._k
        if k >= self._max:
            self.dropped += 1
            return
        self._k = k + 1
        mj, geom = self.mj, self.scene.geoms[k]
        if k - self._first >= self._ready:
            zero = np.zeros(3)
            mj.mjv_initGeom(geom, self.line_type, zero, zero, np.eye(3).ravel(), rgba)
            geom.category = mj.mjtCatBit.mjCAT_DECOR  # mjv_initGeom leaves these as they were
            geom.objtype = mj.mjtObj.mjOBJ_UNKNOWN
            geom.objid = geom.segid = -1
            self._ready += 1
        mj.mjv_connector(geom, self.line_type, width, p0, p1)
        geom.rgba = rgba


def simplify(points: np.ndarray, tol: float) -> np.ndarray:
    """Indices of the vertices that Ramer-Douglas-Peucker keeps of the polyline ``points`` (P, 2):
    every dropped point lies within ``tol`` of the kept polyline (first and last always kept)."""
    n = len(points)
    if n <= 2:
        return np.arange(n)
    keep = np.zeros(n, dtype=bool)
    keep[[0, n - 1]] = True
    stack = [(0, n - 1)]
    while stack:
        a, b = stack.pop()
        if b - a < 2:
            continue
        p0, p1 = points[a], points[b]
        inner = points[a + 1 : b]
        seg = p1 - p0
        length2 = float(seg @ seg)
        if length2 > 0:
            u = np.clip((inner - p0) @ seg / length2, 0.0, 1.0)
            dist = np.linalg.norm(inner - (p0 + u[:, None] * seg), axis=1)
        else:
            dist = np.linalg.norm(inner - p0, axis=1)
        k = int(np.argmax(dist))
        if dist[k] > tol:
            mid = a + 1 + k
            keep[mid] = True
            stack += [(a, mid), (mid, b)]
    return np.flatnonzero(keep)


@dataclass
class _Path:
    """A recorded 2-D path simplified for drawing: kept sample times and points lifted to z."""

    t: np.ndarray  # (V,)
    points: np.ndarray  # (V, 3)

    @classmethod
    def of(cls, t: np.ndarray, xy: np.ndarray, z: float, tol: float) -> _Path:
        keep = simplify(xy, tol)
        points = np.empty((len(keep), 3))
        points[:, :2] = xy[keep]
        points[:, 2] = z
        return cls(t=t[keep], points=points)


@dataclass
class OverlayPlan:
    """What the overlays draw, fixed for a whole video.

    Every overlay geom is opaque except the few desired-α ghosts: MuJoCo depth-sorts transparent
    geoms and draws them twice, which on a software renderer (llvmpipe) costs several times an
    opaque line. Trails therefore fade by blending their colour into the floor's, not by alpha; the paths
    are simplified (Ramer-Douglas-Peucker, :data:`PATH_TOLERANCE`) so that a trail has a vertex
    where it bends, not every recorded sample.
    """

    colors: np.ndarray  # (N, 3) float
    height: float  # z of α points [m]
    trails: list[_Path]  # one per robot
    ghost_trails: list[_Path] | None
    alpha_t: np.ndarray  # (T,) and (T, N, 2): for the trails' interpolated ends
    alpha: np.ndarray
    ghost_alpha: np.ndarray | None
    ref_path: _Path | None  # m(t), simplified
    ref_t: np.ndarray  # (T,) and (T, 2): m(t) at every sample, for the interpolated ends
    ref: np.ndarray
    edges: np.ndarray  # (E, 2) undirected robot pairs
    line_width: float  # [px]
    fade: np.ndarray  # (LEVELS, N, 4) float32 rgba of trail segments by age
    ghost_fade: np.ndarray | None
    ring_rgba: np.ndarray  # (N, 4) float32

    LEVELS = 12
    RING = np.stack([0.8 * np.cos(np.linspace(0, 2 * np.pi, 13)), 0.8 * np.sin(np.linspace(0, 2 * np.pi, 13)),
                     np.zeros(13)], axis=1)  # fmt: skip
    # [s] m(t) is drawn from t − REF_WINDOW to t + REF_WINDOW (one lap of the paper's ellipse)
    REF_WINDOW = 60.0
    TRAIL_Z = 0.06
    REF_Z = 0.04
    PATH_TOLERANCE = 0.04  # [m]
    FLOOR_RGB = (0.53, 0.56, 0.59)  # what the trails fade into: about the lit floor's colour

    @classmethod
    def make(cls, track: Track, ghost: Track | None, graph: Any, height: float, frame_h: int) -> OverlayPlan:
        """The plan for ``track`` (and the ghost's ``ghost``), drawn at ``height`` [m] above the floor.

        Args:
            track, ghost: the rollouts shown (:class:`~carform_mj.render.scene.Track`).
            graph: the scenario's formation graph (its ``edges`` are drawn); None: no edges.
            height: z of the α points and markers [m].
            frame_h: frame height [px]; sets the line width.
        """
        from carform_mj import world

        n = track.alpha.shape[1]
        colors = np.array([world.PALETTE[i % len(world.PALETTE)] for i in range(n)])
        tol = cls.PATH_TOLERANCE

        def paths(tr: Track) -> list[_Path]:
            return [_Path.of(tr.t, tr.alpha[:, i], cls.TRAIL_Z, tol) for i in range(n)]

        ref_path = None
        valid = np.isfinite(track.ref).all(axis=1)
        if valid.any():
            ref_path = _Path.of(track.t[valid], track.ref[valid], cls.REF_Z, tol)
        if graph is not None and len(graph.edges):
            pairs = np.sort(np.asarray(graph.edges, dtype=np.int64), axis=1)
            edges = np.unique(pairs[pairs[:, 0] != pairs[:, 1]], axis=0)
        else:
            edges = np.zeros((0, 2), dtype=np.int64)
        age = (np.arange(cls.LEVELS) + 0.5) / cls.LEVELS  # age fraction of a level, young → old

        def fade(strength: float) -> np.ndarray:
            weight = (strength * (1.0 - age) ** 1.5)[:, None, None]  # 1: the robot's colour
            rgba = np.ones((cls.LEVELS, n, 4), dtype=np.float32)
            rgba[..., :3] = weight * colors[None] + (1.0 - weight) * np.array(cls.FLOOR_RGB)
            return rgba

        return cls(
            colors=colors,
            height=height,
            trails=paths(track),
            ghost_trails=None if ghost is None else paths(ghost),
            alpha_t=track.t,
            alpha=track.alpha,
            ghost_alpha=None if ghost is None else ghost.at("alpha", track.t),
            ref_path=ref_path,
            ref_t=track.t[valid],
            ref=track.ref[valid],
            edges=edges,
            line_width=max(1.0, round(frame_h / 240)),
            fade=fade(1.0),
            ghost_fade=None if ghost is None else fade(0.45),
            ring_rgba=np.concatenate([colors, np.ones((n, 1))], axis=1).astype(np.float32),
        )


def _draw_trail(geoms: OverlayGeoms, path: _Path, t: float, start: np.ndarray, head: np.ndarray,
                rgba: np.ndarray, width: float) -> None:  # fmt: skip
    """The part of ``path`` in (t − TRAIL_SECONDS, t], from the interpolated ``start`` to ``head``
    (both 3-D), each segment coloured by the age of its midpoint (``rgba``: (LEVELS, 4))."""
    lo = int(np.searchsorted(path.t, t - TRAIL_SECONDS, side="right"))
    hi = int(np.searchsorted(path.t, t, side="right"))
    levels = len(rgba)
    times = [t - TRAIL_SECONDS, *path.t[lo:hi], t]
    points = [start, *path.points[lo:hi], head]
    for k in range(len(points) - 1):
        age = t - 0.5 * (times[k] + times[k + 1])
        geoms.line(points[k], points[k + 1], rgba[min(int(age / TRAIL_SECONDS * levels), levels - 1)], width)


def draw_overlays(geoms: OverlayGeoms, plan: OverlayPlan, t: float, state: dict[str, np.ndarray]) -> None:
    """Trails, m(t), graph edges and desired-α ghosts at instant ``t`` (``state``: interpolated)."""
    lw = plan.line_width
    n = state["alpha"].shape[0]
    alpha = np.empty((n, 3))
    alpha[:, :2] = state["alpha"]
    alpha[:, 2] = plan.height

    # The reference path around now (a periodic m(t) is not drawn over itself), and m(t) itself.
    if plan.ref_path is not None:
        rgba = np.array([0.12, 0.12, 0.12, 1.0], dtype=np.float32)
        path, window = plan.ref_path, plan.REF_WINDOW
        t0 = max(t - window, float(plan.ref_t[0]))
        t1 = min(t + window, float(plan.ref_t[-1]))
        lo = int(np.searchsorted(path.t, t0, side="right"))
        hi = int(np.searchsorted(path.t, t1, side="left"))
        ends = []
        for when in (t0, t1):
            i, w = Track.weights_of(plan.ref_t, when)
            xy = (1.0 - w) * plan.ref[i] + w * plan.ref[min(i + 1, len(plan.ref) - 1)]
            ends.append(np.array([xy[0], xy[1], plan.REF_Z]))
        points = [ends[0], *path.points[lo:hi], ends[1]]
        for k in range(len(points) - 1):
            geoms.line(points[k], points[k + 1], rgba, lw)
        m = state["ref"]
        if np.isfinite(m).all():
            black = np.array([0.0, 0.0, 0.0, 1.0], dtype=np.float32)
            centre = np.array([m[0], m[1], plan.height])
            for d in ((0.7, 0.7, 0.0), (0.7, -0.7, 0.0)):  # an x at m(t)
                geoms.line(centre - d, centre + d, black, lw + 1)

    # Fading trails (the ghost's first, underneath).
    t_tail = max(t - TRAIL_SECONDS, float(plan.alpha_t[0]))
    i, w = Track.weights_of(plan.alpha_t, t_tail)
    for trails, fade, xy, current in (
        (plan.ghost_trails, plan.ghost_fade, plan.ghost_alpha, state.get("ghost_alpha")),
        (plan.trails, plan.fade, plan.alpha, state["alpha"]),
    ):
        if trails is None or current is None:
            continue
        j = min(i + 1, len(xy) - 1)
        tail = (1.0 - w) * xy[i] + w * xy[j]
        for r in range(n):
            start = np.array([tail[r, 0], tail[r, 1], OverlayPlan.TRAIL_Z])
            head = np.array([current[r, 0], current[r, 1], OverlayPlan.TRAIL_Z])
            _draw_trail(geoms, trails[r], t, start, head, fade[:, r], lw)

    # Formation graph edges between neighbours' α.
    edge_rgba = np.array([0.15, 0.15, 0.15, 1.0], dtype=np.float32)
    for a, b in plan.edges:
        geoms.line(alpha[a], alpha[b], edge_rgba, lw)

    # A ring in each robot's colour at its desired α (lines: opaque, cheap).
    target = state["alpha_ref"]
    if np.isfinite(target).all():
        ring = plan.RING
        for r in range(n):
            points = ring + np.array([target[r, 0], target[r, 1], plan.height])
            rgba = plan.ring_rgba[r]
            for k in range(len(ring) - 1):
                geoms.line(points[k], points[k + 1], rgba, lw + 1)


class TextBox:
    """The text box drawn onto the frame pixels with Pillow's built-in font.

    Each glyph is rasterized once (per font size) and cached as a coverage mask; a frame's text is
    then a few small numpy blends instead of a FreeType layout per frame.
    """

    def __init__(self, height: int, colors: np.ndarray, ghost_label: str | None) -> None:
        from PIL import ImageFont

        self.size = max(9, round(height / 32))
        try:
            self.font = ImageFont.load_default(size=self.size)
        except (TypeError, OSError, ImportError, AttributeError):  # Pillow without FreeType
            self.font = ImageFont.load_default()
        self.pad = max(2, self.size // 3)
        self.line_h = round(self.size * 1.25)
        self.colors = [np.round(255 * np.asarray(rgb)).astype(np.uint16) for rgb in colors]
        self.white = np.array([255, 255, 255], dtype=np.uint16)
        self.grey = np.array([175, 175, 175], dtype=np.uint16)
        self.ghost_label = ghost_label
        self._glyphs: dict[str, tuple[np.ndarray, float]] = {}
        self._masks: dict[str, tuple[np.ndarray, float]] = {}

    def _glyph(self, ch: str) -> tuple[np.ndarray, float]:
        glyph = self._glyphs.get(ch)
        if glyph is None:
            from PIL import Image, ImageDraw

            advance = float(self.font.getlength(ch))
            image = Image.new("L", (math.ceil(advance) + 2, self.line_h), 0)
            ImageDraw.Draw(image).text((0, 0), ch, font=self.font, fill=255)
            glyph = (np.asarray(image, dtype=np.float32)[..., None] / 255.0, advance)
            self._glyphs[ch] = glyph
        return glyph

    def _mask(self, text: str) -> tuple[np.ndarray, float]:
        """Coverage (0..256, uint16) of ``text`` set in the font, and its advance; cached by text."""
        cached = self._masks.get(text)
        if cached is not None:
            return cached
        glyphs = [self._glyph(ch) for ch in text]
        width = math.ceil(sum(g[1] for g in glyphs)) + 2
        mask = np.zeros((self.line_h, width, 1), dtype=np.float32)
        cursor = 0.0
        for ch, (glyph, advance) in zip(text, glyphs, strict=True):
            if ch != " ":
                c0 = round(cursor)
                view = mask[:, c0 : c0 + glyph.shape[1]]
                np.maximum(view, glyph[:, : view.shape[1]], out=view)
            cursor += advance
        if len(self._masks) > 512:  # the time and error lines change every frame
            self._masks.clear()
        cached = ((mask * 256).round().astype(np.uint16), cursor)
        self._masks[text] = cached
        return cached

    def _text(self, frame: np.ndarray, x: float, y: int, text: str, colour: np.ndarray) -> float:
        """Blend ``text`` in ``colour`` onto ``frame`` from ``(x, y)``; returns the x after it."""
        mask, advance = self._mask(text)
        x0 = round(x)
        region = frame[y : y + mask.shape[0], x0 : x0 + mask.shape[1]]
        if region.size:
            m = mask[: region.shape[0], : region.shape[1]]
            region[:] = ((region * (256 - m) + colour * m) >> 8).astype(np.uint8)
        return x + advance

    def lines(
        self, t: float, speed: float, error: float, saturated: np.ndarray
    ) -> list[list[tuple[str, Any]]]:
        """The box's lines at instant ``t``, each a list of ``(text, rgb)`` runs."""
        lines: list[list[tuple[str, Any]]] = [
            [(f"t = {t:7.2f} s  ({speed:g}x)", self.white)],
            [(f"mean error {error:8.3f} m" if math.isfinite(error) else "mean error      n/a", self.white)],
        ]
        sat: list[tuple[str, Any]] = [("saturated:", self.white)]
        if saturated.any():
            sat += [(f" R{i + 1}", self.colors[i % len(self.colors)]) for i in np.flatnonzero(saturated)]
        else:
            sat.append((" none", self.grey))
        lines.append(sat)
        if self.ghost_label:
            lines.append([(f"ghosts: {self.ghost_label}", self.grey)])
        return lines

    def draw(self, frame: np.ndarray, t: float, speed: float, error: float, saturated: np.ndarray) -> None:
        """Draw the box into the top left of ``frame`` ((H, W, 3) uint8, in place).

        Args:
            frame: the rendered pixels.
            t: simulated time [s]; ``speed``: playback speed-up.
            error: mean tracking error [m] (NaN: shown as n/a).
            saturated: (N,) bool, which robots' steering is saturated.
        """
        lines = self.lines(t, speed, error, saturated)
        pad, lh = self.pad, self.line_h
        widths = [sum(self._mask(text)[1] for text, _ in line) for line in lines]
        quantum = 4 * self.size  # round the box up so that it does not flicker with the digits
        w = min(frame.shape[1], int(math.ceil((max(widths) + 2 * pad) / quantum) * quantum))
        h = min(frame.shape[0], len(lines) * lh + 2 * pad)
        region = frame[:h, :w]
        region[:] = (region.astype(np.uint16) * 3 // 8).astype(np.uint8)
        for row, line in enumerate(lines):
            x = float(pad)
            for text, colour in line:
                x = self._text(frame, x, pad + row * lh, text, colour)
