"""Every video and still frames its cars: the floor behind them over the whole frame, and the group
a sizeable part of the frame, for 3 to 300 robots (shipped scenarios, the default ``top`` camera).

Two measures of a frame (:func:`framing`):

* ``void``: the share of pixels that are the renderer's empty background (black, nothing drawn);
  the floor is grey and every car, overlay and the text box is drawn over it, so a frame that shows
  the floor everywhere has none. Before the fix the 300-robot still was 98 % void.
* ``extent``: the larger of the width and height shares of the box around the cars -- their rear
  axles and their α, projected with the camera of the frame (:meth:`RolloutRenderer.project`), and
  checked against the box of the cars' painted pixels. Before the fix the 300 robots spanned 9 %.

The ``top`` camera frames the group of each instant (it follows the group's box, smoothed in
video time), so the measures hold for every frame of a video as for the final still.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from carform_mj import render, runner, scenario

# (scenario, duration [s]): 3, 30 and 300 robots; the kinematic backend (rendering re-poses the
# recorded states, so the backend does not matter to the framing).
SHIPPED = [("paper_marching_saturated", 3.0), ("group_grid_30", 2.0), ("group_random_300", 1.0)]
SIZE = (160, 120)
MAX_VOID = 0.01  # at most this share of background pixels
MIN_EXTENT = 0.4  # the cars span at least this share of the frame's width or height


def _void_share(frame: np.ndarray) -> float:
    """Share of pixels of the empty background (pure black: nothing drawn there)."""
    return float((frame.max(axis=-1) <= 8).mean())


def _paint_box(frame: np.ndarray) -> np.ndarray:
    """``[[col0, row0], [col1, row1]]`` of the strongly coloured (painted car) pixels of a frame
    rendered without overlays or text; the floor and tyres are grey."""
    rgb = frame.astype(float)
    hi, lo = rgb.max(axis=-1), rgb.min(axis=-1)
    rows, cols = np.nonzero((hi - lo > 0.35 * hi) & (hi > 60))
    return np.array([[cols.min(), rows.min()], [cols.max() + 1, rows.max() + 1]], dtype=float)


def framing(rr: render.RolloutRenderer, t: float, frame: np.ndarray) -> dict[str, float]:
    """The measures of ``frame``, rendered by ``rr`` at ``t`` (its last render)."""
    state = rr.pose(t)
    points = np.concatenate([state["pose"][:, :2], state["alpha"]])
    pixels = rr.project(np.c_[points, np.zeros(len(points))])
    lo, hi = pixels.min(axis=0), pixels.max(axis=0)
    size = np.array(rr.size, dtype=float)
    share = (hi - lo) / size
    inside = bool((lo >= 0).all() and (hi <= size).all())
    return {"void": _void_share(frame), "extent": float(share.max()), "width": share[0], "height": share[1],
            "inside": inside, "box": np.array([lo, hi])}  # fmt: skip


@pytest.fixture(scope="module", params=SHIPPED, ids=[name for name, _ in SHIPPED])
def run(request):
    name, duration = request.param
    sc = scenario.load(name).replace(duration=duration)
    return sc, runner.simulate(sc, "kinematic")


def test_the_final_still_frames_the_cars(gl, run, tmp_path: Path) -> None:
    sc, rollout = run
    (png,) = render.render_rollout(sc, rollout, tmp_path, size=SIZE, video=False)
    still = np.asarray(Image.open(png).convert("RGB"))
    with render.RolloutRenderer(sc, rollout, size=SIZE, overlays=False, text=False) as rr:
        bare = rr.render(rr.t_end)
        m = framing(rr, rr.t_end, still)
        # The projection is the picture's: the painted pixels lie in the projected box (± a car).
        car = 2.5 * rr.size[1] / (2 * rr._top.half)  # [px] 2.5 m, about a car's half length
        paint = _paint_box(bare)
        assert (paint[0] >= m["box"][0] - car).all() and (paint[1] <= m["box"][1] + car).all(), (paint, m)
        assert ((paint[1] - paint[0]) / np.array(SIZE)).max() >= MIN_EXTENT - 0.05, paint
    assert m["void"] <= MAX_VOID, f"{sc.name}: {m['void']:.1%} of the still is background, not floor"
    assert m["inside"], f"{sc.name}: a car is out of the frame"
    assert m["extent"] >= MIN_EXTENT, f"{sc.name}: the cars span {m['extent']:.0%} of the frame"


# (scenario, duration [s], speed, fps): whole short videos. Sim 2's cars close in on each other
# within its first second (k = 5), faster than the camera zooms in (1.2 s of video).
VIDEOS = [("paper_marching_saturated", 100.0, 10.0, 2.0), ("group_grid_30", 5.0, 1.0, 4.0),
          ("group_random_300", 4.0, 1.0, 3.0)]  # fmt: skip
SETTLE = 3 * 1.2  # [s of video] three of the top camera's zoom time constants


@pytest.mark.parametrize(("name", "duration", "speed", "fps"), VIDEOS, ids=[v[0] for v in VIDEOS])
def test_every_frame_of_a_video_frames_the_cars(gl, name: str, duration: float, speed: float,
                                                fps: float) -> None:  # fmt: skip
    """The floor fills every frame and every car is in it; once the zoom has settled (and in the
    first frame, which the camera frames at once) the cars span a sizeable part of it."""
    sc = scenario.load(name).replace(duration=duration)
    rollout = runner.simulate(sc, "kinematic")
    with render.RolloutRenderer(sc, rollout, size=SIZE, speed=speed) as rr:
        times = rr.frame_times(fps)
        for k, t in enumerate(times):
            m = framing(rr, float(t), rr.render(float(t)))
            assert m["void"] <= MAX_VOID and m["inside"], (name, float(t), m)
            if k == 0 or (t - times[0]) / speed >= SETTLE:
                assert m["extent"] >= MIN_EXTENT, (name, float(t), m)


def test_the_top_camera_shows_the_height_it_asks_for(gl, run) -> None:
    """The visible height is what the camera asked for, however this MuJoCo reads ``global/fovy``
    for an orthographic free camera (a length up to 4.0, an angle at the camera's distance since 4.1)."""
    sc, rollout = run
    with render.RolloutRenderer(sc, rollout, size=SIZE, overlays=False, text=False) as rr:
        rr.render(rr.t_end)
        cam = rr.gl_camera()
        assert cam.orthographic
        assert cam.frustum_top - cam.frustum_bottom == pytest.approx(2 * rr._top.half, rel=1e-4)


@pytest.mark.parametrize("size", [(480, 270), (240, 320)], ids=["16:9", "portrait"])
def test_other_aspect_ratios_frame_the_300_cars(gl, size) -> None:
    sc = scenario.load("group_random_300").replace(duration=0.5)
    rollout = runner.simulate(sc, "kinematic")
    with render.RolloutRenderer(sc, rollout, size=size) as rr:
        m = framing(rr, rr.t_end, rr.render(rr.t_end))
    assert m["void"] <= MAX_VOID and m["inside"] and m["extent"] >= MIN_EXTENT, m
