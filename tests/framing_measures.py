"""The framing measures of a rendered frame (a helper module, not a test module: pytest puts tests/
on the path), shared by ``test_framing.py`` and ``test_gallery.py``; ``test_framing.py`` says what
they mean and why.
"""

from __future__ import annotations

import numpy as np

from carform_mj import render

MAX_VOID = 0.01  # at most this share of background pixels
MIN_EXTENT = 0.4  # the cars span at least this share of the frame's width or height
CAR_REACH = 2.5  # [m] about a car's half length: how far paint reaches beyond its axle and α
CAR_HEIGHT = 1.5  # [m] above the floor, its roof and markers


def void_share(frame: np.ndarray) -> float:
    """Share of pixels of the empty background (pure black: nothing drawn there)."""
    return float((frame.max(axis=-1) <= 8).mean())


def paint_box(frame: np.ndarray) -> np.ndarray:
    """``[[col0, row0], [col1, row1]]`` of the strongly coloured (painted car) pixels of a frame
    rendered without overlays or text; the floor and tyres are grey."""
    rgb = frame.astype(float)
    hi, lo = rgb.max(axis=-1), rgb.min(axis=-1)
    rows, cols = np.nonzero((hi - lo > 0.35 * hi) & (hi > 60))
    return np.array([[cols.min(), rows.min()], [cols.max() + 1, rows.max() + 1]], dtype=float)


def _points(state: dict[str, np.ndarray], robots: slice | None = None) -> np.ndarray:
    """The cars' rear axles and α ((P, 2) world x, y), of ``robots`` only if given."""
    robots = slice(None) if robots is None else robots
    return np.concatenate([state["pose"][robots, :2], state["alpha"][robots]])


def framing(rr: render.RolloutRenderer, t: float, frame: np.ndarray, robots: slice | None = None) -> dict:
    """The measures of ``frame``, rendered by ``rr`` at ``t`` (its last render), for the cars of
    ``robots`` (default all)."""
    points = _points(rr.pose(t), robots)
    pixels = rr.project(np.c_[points, np.zeros(len(points))])
    lo, hi = pixels.min(axis=0), pixels.max(axis=0)
    size = np.array(rr.size, dtype=float)
    share = (hi - lo) / size
    inside = bool((lo >= 0).all() and (hi <= size).all())
    return {"void": void_share(frame), "extent": float(share.max()), "width": share[0], "height": share[1],
            "inside": inside, "box": np.array([lo, hi])}  # fmt: skip


def reach_box(rr: render.RolloutRenderer, t: float, robots: slice | None = None) -> np.ndarray:
    """The pixel box that the cars' paint may cover at ``t`` (the last render): their axles and α
    widened by :data:`CAR_REACH` on the floor and raised to :data:`CAR_HEIGHT`, projected."""
    points = _points(rr.pose(t), robots)
    steps = (-CAR_REACH, CAR_REACH)
    corners = [np.c_[points + np.array([dx, dy]), np.full(len(points), z)]
               for dx in steps for dy in steps for z in (0.0, CAR_HEIGHT)]  # fmt: skip
    pixels = rr.project(np.concatenate(corners))
    return np.array([pixels.min(axis=0), pixels.max(axis=0)])


def check_still(rr: render.RolloutRenderer, still: np.ndarray, what: str) -> None:
    """Assert that ``still`` (rendered by ``rr`` at its last instant, with its camera) frames the
    cars: the measures of :func:`framing`, and the painted pixels of a bare frame within
    :func:`reach_box` and as large as the projected box says. Leaves ``rr`` rendered bare."""
    t = rr.t_end
    m = framing(rr, t, still)
    assert m["void"] <= MAX_VOID, f"{what}: {m['void']:.1%} of the still is background, not floor"
    assert m["inside"], f"{what}: a car is out of the frame ({m['box'].tolist()} in {rr.size})"
    assert m["extent"] >= MIN_EXTENT, f"{what}: the cars span {m['extent']:.0%} of the frame"
    overlays, text, last = rr._plan, rr._text, rr._last_t
    rr._plan, rr._text = None, None
    try:
        rr._last_t = None  # the same camera placement as the still's (jump to the instant)
        bare = rr.render(t)
    finally:
        rr._plan, rr._text, rr._last_t = overlays, text, last
    reach, paint = reach_box(rr, t), paint_box(bare)
    assert (paint[0] >= reach[0] - 1).all() and (paint[1] <= reach[1] + 1).all(), (what, paint, reach)
    assert ((paint[1] - paint[0]) / np.array(rr.size)).max() >= MIN_EXTENT - 0.05, (what, paint)
