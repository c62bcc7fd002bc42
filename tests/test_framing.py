"""Every video and still frames its cars: the floor behind them over the whole frame, and the group
a sizeable part of the frame, for 3 to 300 robots (shipped scenarios, every camera the renderer has).

Two measures of a frame (:func:`framing`):

* ``void``: the share of pixels that are the renderer's empty background (black, nothing drawn);
  the floor is grey and every car, overlay and the text box is drawn over it, so a frame that shows
  the floor everywhere has none. Before the fix the 300-robot still was 98 % void.
* ``extent``: the larger of the width and height shares of the box around the cars -- their rear
  axles and their α, projected with the camera of the frame (:meth:`RolloutRenderer.project`), and
  checked against the box of the cars' painted pixels. Before the fix the 300 robots spanned 9 %.

The ``top`` and ``oblique`` cameras frame the group of each instant (they follow the group's box,
smoothed in video time), so the measures hold for every frame of a video as for the final still;
before ``oblique`` followed the group, it was the arena's fixed camera, aimed at the origin from
90 m away. The ``chase`` camera follows one robot by design: it frames that robot
(:func:`test_the_chase_camera_frames_its_robot`).
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from carform_mj import render, runner, scenario

# (scenario, duration [s]): 3, 30 and 300 robots; the kinematic backend (rendering re-poses the
# recorded states, so the backend does not matter to the framing).
SHIPPED = [("paper_marching_saturated", 3.0), ("group_grid_30", 2.0), ("group_random_300", 1.0)]
GROUP_CAMERAS = ("top", "oblique")  # the cameras that frame the whole group
SIZE = (160, 120)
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


@pytest.fixture(scope="module", params=SHIPPED, ids=[name for name, _ in SHIPPED])
def run(request):
    name, duration = request.param
    sc = scenario.load(name).replace(duration=duration)
    return sc, runner.simulate(sc, "kinematic")


@pytest.mark.parametrize("camera", GROUP_CAMERAS)
def test_the_final_still_frames_the_cars(gl, run, camera: str, tmp_path: Path) -> None:
    sc, rollout = run
    (png,) = render.render_rollout(sc, rollout, tmp_path, size=SIZE, camera=camera, video=False)
    still = np.asarray(Image.open(png).convert("RGB"))
    with render.RolloutRenderer(sc, rollout, size=SIZE, camera=camera) as rr:
        assert np.array_equal(rr.render(rr.t_end), still)  # the still is this camera's jump to the end
        check_still(rr, still, f"{sc.name}, {camera}")


# (scenario, duration [s], speed, fps): whole short videos. Sim 2's cars close in on each other
# within its first second (k = 5), faster than the camera zooms in (1.2 s of video).
VIDEOS = [("paper_marching_saturated", 100.0, 10.0, 2.0), ("group_grid_30", 5.0, 1.0, 4.0),
          ("group_random_300", 4.0, 1.0, 3.0)]  # fmt: skip
SETTLE = 3 * 1.2  # [s of video] three of the cameras' zoom time constants


@pytest.mark.parametrize("camera", GROUP_CAMERAS)
@pytest.mark.parametrize(("name", "duration", "speed", "fps"), VIDEOS, ids=[v[0] for v in VIDEOS])
def test_every_frame_of_a_video_frames_the_cars(gl, name: str, duration: float, speed: float, fps: float,
                                                camera: str) -> None:  # fmt: skip
    """The floor fills every frame and every car is in it; once the zoom has settled (and in the
    first frame, which the camera frames at once) the cars span a sizeable part of it."""
    sc = scenario.load(name).replace(duration=duration)
    rollout = runner.simulate(sc, "kinematic")
    with render.RolloutRenderer(sc, rollout, size=SIZE, speed=speed, camera=camera) as rr:
        times = rr.frame_times(fps)
        for k, t in enumerate(times):
            m = framing(rr, float(t), rr.render(float(t)))
            assert m["void"] <= MAX_VOID and m["inside"], (name, camera, float(t), m)
            if k == 0 or (t - times[0]) / speed >= SETTLE:
                assert m["extent"] >= MIN_EXTENT, (name, camera, float(t), m)


@pytest.mark.parametrize("size", [SIZE, (320, 180)], ids=["4:3", "16:9"])
def test_the_chase_camera_frames_its_robot(gl, run, size: tuple[int, int]) -> None:
    """``chase`` follows one robot, not the group: the floor fills its frame (its top edge is below
    the horizon), and the robot it follows is in the middle of the frame, a tenth of its width."""
    sc, rollout = run
    robot = sc.num_robots // 2 + 1  # 1-based
    one = slice(robot - 1, robot)
    with render.RolloutRenderer(sc, rollout, size=size, camera="chase", chase_robot=robot) as rr:
        for t in (rr.t_start, rr.t_end):
            m = framing(rr, t, rr.render(t), robots=one)
            assert m["void"] <= MAX_VOID and m["inside"], (sc.name, t, m)
            box = reach_box(rr, t, robots=one)  # the car's own box: its axle and α line up in view
            width, middle = (box[1, 0] - box[0, 0]) / size[0], box[:, 0].mean() / size[0]
            assert width >= 0.1 and 0.3 <= middle <= 0.7, (sc.name, t, box)


def test_the_top_camera_shows_the_height_it_asks_for(gl, run) -> None:
    """The visible height is what the camera asked for, however this MuJoCo reads ``global/fovy``
    for an orthographic free camera (a length up to 4.0, an angle at the camera's distance since 4.1)."""
    sc, rollout = run
    with render.RolloutRenderer(sc, rollout, size=SIZE, overlays=False, text=False) as rr:
        rr.render(rr.t_end)
        cam = rr.gl_camera()
        assert cam.orthographic
        assert cam.frustum_top - cam.frustum_bottom == pytest.approx(2 * rr._top.half, rel=1e-4)


def test_the_oblique_camera_stands_where_it_aims(gl, run) -> None:
    """The rendered camera is the one :class:`ObliqueCamera` computed: perspective, its distance
    back along its view axis from the point it aims at, and the frame's top edge below the horizon."""
    sc, rollout = run
    with render.RolloutRenderer(sc, rollout, size=SIZE, camera="oblique", overlays=False, text=False) as rr:
        rr.render(rr.t_end)
        cam, follow = rr.gl_camera(), rr._oblique
        assert not cam.orthographic
        aim = np.r_[follow.center, 0.0]
        assert np.asarray(cam.pos) == pytest.approx(aim - follow.distance * follow.forward, abs=1e-3)
        assert np.asarray(cam.forward) == pytest.approx(follow.forward, abs=1e-4)
        top_edge = math.degrees(math.asin(follow.forward[2])) + 0.5 * follow.FOVY
        assert top_edge < -5.0


@pytest.mark.parametrize("camera", GROUP_CAMERAS)
@pytest.mark.parametrize("size", [(480, 270), (240, 320)], ids=["16:9", "portrait"])
def test_other_aspect_ratios_frame_the_300_cars(gl, size, camera: str) -> None:
    sc = scenario.load("group_random_300").replace(duration=0.5)
    rollout = runner.simulate(sc, "kinematic")
    with render.RolloutRenderer(sc, rollout, size=size, camera=camera) as rr:
        m = framing(rr, rr.t_end, rr.render(rr.t_end))
    assert m["void"] <= MAX_VOID and m["inside"] and m["extent"] >= MIN_EXTENT, (camera, m)
