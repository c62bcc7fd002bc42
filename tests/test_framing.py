"""Every video and still frames its cars: the floor behind them over the whole frame, and the group
a sizeable part of the frame, for 3 to 300 robots (shipped scenarios, every camera the renderer has).

Two measures of a frame (:func:`framing_measures.framing`, in the helper module beside this one):

* ``void``: the share of pixels that are the renderer's empty background (black, nothing drawn);
  the floor is grey and every car, overlay and the text box is drawn over it, so a frame that shows
  the floor everywhere has none. Before the fix the 300-robot still was 98 % void.
* ``extent``: the larger of the width and height shares of the box around the cars -- their rear
  axles and their α, projected with the camera of the frame (:meth:`RolloutRenderer.project`), and
  checked against the box of the cars' painted pixels. Before the fix the 300 robots spanned 9 %.

The ``top`` and ``oblique`` cameras frame the group of each instant (they follow the group's box,
smoothed in video time), so the measures hold for every frame of a video as for the final still.
Before ``oblique`` followed the group it was the arena's fixed camera at (−40, −80, 55): Sim 2's
three cars spanned 13 % of its frame and 300 cars left it. The ``chase`` camera follows one robot
by design: it frames that robot (:func:`test_the_chase_camera_frames_its_robot`). The gallery's
stills are held to the same measures (``tests/test_gallery.py``).
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from framing_measures import MAX_VOID, MIN_EXTENT, check_still, framing, reach_box  # tests/: the measures
from PIL import Image

from carform_mj import render, runner, scenario

# (scenario, duration [s]): 3, 30 and 300 robots; the kinematic backend (rendering re-poses the
# recorded states, so the backend does not matter to the framing).
SHIPPED = [("paper_marching_saturated", 3.0), ("group_grid_30", 2.0), ("group_random_300", 1.0)]
GROUP_CAMERAS = ("top", "oblique")  # the cameras that frame the whole group
SIZE = (160, 120)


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
