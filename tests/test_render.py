"""Tests of carform_mj.render: videos, stills and GIFs of a rollout, headless.

Rendering tests need an OpenGL backend (EGL or OSMesa, see docs/rendering.md); without one they
are skipped with the reason. Argument checks and the GL-selection error run everywhere.
"""

from __future__ import annotations

import math
import stat
import sys
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from carform_mj import render, runner, scenario, world
from carform_mj.render import gl as render_gl
from carform_mj.rollout import Rollout, make_rollout

SIZE = (160, 120)


@pytest.fixture(scope="module")
def sc():
    return scenario.load("paper_marching_saturated").replace(duration=2.0)


@pytest.fixture(scope="module")
def rollout(sc):
    return runner.simulate(sc, "physics")


def _frames(sc, ro, **kw):
    kw.setdefault("size", SIZE)
    return list(render.frames(sc, ro, **kw))


def _leftovers(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.iterdir() if p.name.startswith("."))


# --------------------------------------------------------------------------- pure helpers


def test_default_speed_and_frame_times():
    assert render.default_speed(250.0) == 10.0  # the paper's run: a 25 s video
    assert render.default_speed(2.0) == 1.0
    assert render.default_speed(60.0) == 2.0
    assert render.default_speed(100.0) == 5.0
    assert render.default_speed(3000.0) == 100.0
    for duration in (1.0, 31.0, 250.0, 1e4):
        assert duration / render.default_speed(duration) <= render.MAX_VIDEO_SECONDS
    t = render.frame_times(0.0, 250.0, 30, 10.0)
    assert len(t) == 751 and t[-1] == pytest.approx(250.0)
    assert np.allclose(np.diff(t), 10.0 / 30)
    assert len(render.frame_times(0.0, 2.0, 10, 1.0)) == 21
    assert len(render.frame_times(0.0, 2.05, 10, 1.0)) == 21  # the end between frames: not padded


def test_parse_size():
    assert render.parse_size("640x480") == (640, 480)
    assert render.parse_size((320, 240)) == (320, 240)
    for bad in ("641x480", "640x481", "640", "axb", "8x8", (640.0, 480), "20000x480"):
        with pytest.raises(ValueError, match="size"):
            render.parse_size(bad)


@pytest.mark.parametrize(
    ("kwargs", "word"),
    [
        ({"size": (161, 120)}, "size"),
        ({"size": "160x121"}, "size"),
        ({"camera": "nowhere"}, "camera"),
        ({"speed": 0}, "speed"),
        ({"speed": -2.0}, "speed"),
        ({"speed": math.inf}, "speed"),
        ({"fps": 0}, "fps"),
        ({"quality": "ultra"}, "quality"),
        ({"camera": "chase", "chase_robot": 4}, "chase_robot"),
        ({"camera": "chase", "chase_robot": 0}, "chase_robot"),
        ({"name": "a/b"}, "name"),
    ],
)
def test_bad_arguments_name_themselves(sc, rollout, tmp_path, kwargs, word):
    # Checked before any GL work: these run on machines without a backend too.
    with pytest.raises(ValueError, match=word):
        render.render_rollout(sc, rollout, tmp_path, **kwargs)
    assert list(tmp_path.iterdir()) == []


def test_unknown_camera_lists_the_cameras(sc, rollout, tmp_path):
    with pytest.raises(ValueError, match=r"camera: 'nowhere'.*top, chase, oblique"):
        render.render_rollout(sc, rollout, tmp_path, camera="nowhere")


def test_rollout_of_another_scenario_is_refused(sc, rollout, tmp_path):
    other = scenario.load("formation_wedge")
    with pytest.raises(ValueError, match="rollout: has 3 robots"):
        render.render_rollout(other, rollout, tmp_path)


def test_no_gl_backend_names_the_packages(monkeypatch):
    monkeypatch.setattr(render_gl, "_gl_backend", None)
    monkeypatch.delenv("MUJOCO_GL", raising=False)
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    monkeypatch.setattr(render_gl, "_pyopengl_platform", lambda: None)
    monkeypatch.setattr(render_gl, "_probe", lambda name: f"lib{name} not found")
    with pytest.raises(render.RenderError, match="no OpenGL backend") as info:
        render.ensure_gl()
    message = str(info.value)
    assert "libegl1" in message and "libegl-mesa0" in message and "libosmesa6" in message
    assert "egl: libegl not found" in message and "osmesa: libosmesa not found" in message


def test_view_without_display_is_a_clear_error(monkeypatch, sc):
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    monkeypatch.setattr(sys, "platform", "linux")
    with pytest.raises(render.RenderError, match="no display"):
        render.view(sc)


# --------------------------------------------------------------------------- rendering


def test_video_frame_count_size_and_format(gl, sc, rollout, tmp_path):
    done = []
    paths = render.render_rollout(
        sc, rollout, tmp_path, name="clip", fps=10, speed=1.0, size=SIZE,
        progress=lambda k, total: done.append((k, total)),
    )  # fmt: skip
    mp4, png = tmp_path / "clip.mp4", tmp_path / "clip_final.png"
    assert paths == [mp4, png]
    expected = len(render.frame_times(0.0, 2.0, 10, 1.0))  # 21
    assert done == [(k, expected) for k in range(1, expected + 1)]

    import imageio.v2 as imageio

    reader = imageio.get_reader(mp4, format="FFMPEG")
    try:
        meta = reader.get_meta_data()
        decoded = [frame for frame in reader]
    finally:
        reader.close()
    assert len(decoded) == expected
    assert decoded[0].shape == (SIZE[1], SIZE[0], 3)
    assert meta["codec"] == "h264" and meta["pix_fmt"].startswith("yuv420p")
    assert meta["fps"] == pytest.approx(10.0)
    data = mp4.read_bytes()
    assert data.index(b"moov") < data.index(b"mdat")  # +faststart
    assert stat.S_IMODE(mp4.stat().st_mode) == 0o644
    assert _leftovers(tmp_path) == []

    # The still is the last instant, pixel for pixel the last frame of frames().
    still = np.asarray(Image.open(png).convert("RGB"))
    last = _frames(sc, rollout, fps=10, speed=1.0)[-1]
    assert np.array_equal(still, last)
    # Lossy, but close to what was rendered.
    assert np.abs(decoded[-1].astype(int) - last.astype(int)).mean() < 8


def test_frames_are_not_blank(gl, sc, rollout):
    for camera in ("top", "chase", "oblique"):
        frame = _frames(sc, rollout, times=[1.0], camera=camera)[0]
        assert frame.shape == (SIZE[1], SIZE[0], 3) and frame.dtype == np.uint8
        assert frame.std() > 10, camera
        assert len(np.unique(frame.reshape(-1, 3), axis=0)) > 20, camera


def _deck_points(pose: np.ndarray) -> np.ndarray:
    """World points on each car's deck (0.2 m ahead of the rear axle, on its top face)."""
    x, y, th = pose[:, 0], pose[:, 1], pose[:, 2]
    return np.stack([x + 0.2 * np.cos(th), y + 0.2 * np.sin(th), np.full(len(x), 0.6)], axis=-1)


def _closest_robot(frame: np.ndarray, col: float, row: float, n: int) -> int:
    """Which robot colour (PALETTE, shaded) the pixels around (col, row) are closest to."""
    r, c = int(row), int(col)
    patch = frame[max(r - 1, 0) : r + 2, max(c - 1, 0) : c + 2].reshape(-1, 3).astype(float)
    palette = np.array(world.PALETTE[:n]) * 255
    # Hue, not brightness: normalise both (lighting scales the paint).
    unit = lambda v: v / np.maximum(np.linalg.norm(v, axis=-1, keepdims=True), 1e-9)  # noqa: E731
    score = unit(patch) @ unit(palette).T  # (pixels, robots)
    return int(np.unravel_index(np.argmax(score), score.shape)[1])


@pytest.mark.parametrize(("camera", "size"), [("top", SIZE), ("chase", (320, 240)), ("oblique", (640, 480))])
def test_robots_are_where_the_rollout_says(gl, sc, rollout, camera, size):
    with render.RolloutRenderer(sc, rollout, size=size, camera=camera, chase_robot=2,
                                overlays=False, text=False) as rr:  # fmt: skip
        for t in (0.5, 1.37, 2.0):
            frame = rr.render(t)
            pose = rr.pose(t)["pose"]
            pixels = rr.project(_deck_points(pose))
            floor = frame[2, 2].astype(float)
            for i, (col, row) in enumerate(pixels):
                if not (0 <= col < size[0] and 0 <= row < size[1]):
                    assert camera != "top", "the top camera keeps every robot in view"
                    continue
                assert _closest_robot(frame, col, row, sc.num_robots) == i, (camera, t, i)
                assert np.abs(frame[int(row), int(col)] - floor).sum() > 60


def test_top_camera_keeps_the_group_in_view(gl, sc, rollout):
    with render.RolloutRenderer(sc, rollout, size=SIZE, speed=0.2, overlays=False, text=False) as rr:
        for t in rr.frame_times(30)[::5]:  # slowed down 5x: the camera lags more in video time
            rr.render(float(t))
            state = rr.pose(float(t))
            points = np.concatenate([state["pose"][:, :2], state["alpha"]])
            pixels = rr.project(np.c_[points, np.zeros(len(points))])
            assert (pixels >= 0).all() and (pixels[:, 0] <= SIZE[0]).all() and (pixels[:, 1] <= SIZE[1]).all()


def test_rerendering_from_the_saved_rollout_is_identical(gl, sc, rollout, tmp_path):
    loaded = Rollout.load(rollout.save(tmp_path / "rollout.npz"))
    kw = dict(fps=5, speed=1.0, ghost=None)
    live = _frames(sc, rollout, **kw)
    again = _frames(sc, loaded, **kw)
    assert len(live) == len(again) == 11
    assert all(np.array_equal(a, b) for a, b in zip(live, again, strict=True))


def test_poses_are_interpolated_between_samples(gl, sc, rollout):
    from carform_mj.world import vehicles as vehicle_params

    with render.RolloutRenderer(sc, rollout, size=SIZE) as rr:
        index = world.WorldIndex.from_model(rr.model, vehicle_params(sc))
        k = 57
        t = 0.25 * rollout.t[k] + 0.75 * rollout.t[k + 1]
        rr.pose(t)
        got = world.pose_from_qpos(index, rr.data.qpos)
        want = 0.25 * rollout.pose[k] + 0.75 * rollout.pose[k + 1]
        assert np.allclose(got[:, :2], want[:, :2], atol=1e-9)
        assert np.allclose(np.angle(np.exp(1j * (got[:, 2:] - want[:, 2:]))), 0.0, atol=1e-9)
        rr.pose(rollout.t[k])  # on a sample: that sample exactly
        assert np.allclose(world.pose_from_qpos(index, rr.data.qpos), rollout.pose[k], atol=1e-9)
        # The wheels roll: the front wheel's angle grows by the distance travelled / r.
        roll = rr._qpos["roll"][:, 0]
        rr.pose(0.0)
        a0 = rr.data.qpos[roll].copy()
        rr.pose(2.0)
        assert (rr.data.qpos[roll] - a0 > 0.5).all()


def test_heading_crossing_pi_is_unwrapped(gl, sc, rollout):
    pose = rollout.pose.copy()
    k = 40
    pose[k, :, 2], pose[k + 1, :, 2] = math.pi - 0.01, -math.pi + 0.01  # a 0.02 rad turn through ±π
    fields = {name: getattr(rollout, name) for name in ("t", "alpha", "control", "ref", "alpha_ref",
                                                        "steer_state", "steer_limit")}  # fmt: skip
    crossing = Rollout(pose=pose, **fields)
    with render.RolloutRenderer(sc, crossing, size=SIZE) as rr:
        rr.pose(0.5 * (rollout.t[k] + rollout.t[k + 1]))
        free = rr._qpos["free"]
        qw, qz = rr.data.qpos[free + 3], rr.data.qpos[free + 6]
        assert np.allclose(np.abs(2 * np.arctan2(qz, qw)), math.pi, atol=1e-9)  # θ = ±π, not 0


def test_gif_and_ghosts(gl, sc, rollout, tmp_path):
    kinematic = make_rollout(sc, rollout.t, rollout.pose + np.array([2.0, -1.0, 0.1, 0.0]),
                             rollout.steer_state, rollout.control)  # fmt: skip
    paths = render.render_rollout(sc, rollout, tmp_path, name="g", fps=25, speed=1.0, size=SIZE,
                                  gif=True, video=False, ghost=kinematic)  # fmt: skip
    assert paths == [tmp_path / "g.gif", tmp_path / "g_final.png"]
    with Image.open(tmp_path / "g.gif") as gif:
        assert gif.n_frames == math.ceil(51 / 2)  # 25 fps → every 2nd frame, 12.5 fps
        assert gif.info["duration"] == 80 and gif.size == SIZE
    with render.RolloutRenderer(sc, rollout, size=SIZE, ghost=kinematic, text=False) as rr:
        assert rr.model.nbody > 2 * sc.num_robots * 4  # 2N cars
        with_ghost = rr.render(1.0)
    plain = _frames(sc, rollout, times=[1.0], text=False)[0]
    assert not np.array_equal(with_ghost, plain)
    assert _leftovers(tmp_path) == []


def _fake_ffmpeg(tmp_path: Path, script: str) -> str:
    exe = tmp_path / "bin" / "ffmpeg"
    exe.parent.mkdir()
    exe.write_text("#!/bin/sh\n" + script)
    exe.chmod(0o755)
    return str(exe)


@pytest.mark.parametrize(
    ("script", "message"),
    [
        ("head -c 20000 >/dev/null\necho 'out.mp4: No space left on device' >&2\nexit 1\n", "No space left"),
        ("cat >/dev/null\necho 'Unknown encoder libx264' >&2\nexit 1\n", "exited with status 1"),
    ],
)
def test_failing_encoder_leaves_no_partial_file(gl, sc, rollout, tmp_path, monkeypatch, script, message):
    import imageio_ffmpeg

    out = tmp_path / "out"
    out.mkdir()
    (out / "clip.mp4").write_bytes(b"previous video")
    (out / "clip_final.png").write_bytes(b"previous still")
    monkeypatch.setattr(imageio_ffmpeg, "get_ffmpeg_exe", lambda: _fake_ffmpeg(tmp_path, script))
    with pytest.raises(render.RenderError, match=message) as info:
        render.render_rollout(sc, rollout, out, name="clip", fps=10, speed=1.0, size=SIZE)
    assert "video encoder (ffmpeg, libx264)" in str(info.value)
    assert (out / "clip.mp4").read_bytes() == b"previous video"
    assert (out / "clip_final.png").read_bytes() == b"previous still"
    assert sorted(p.name for p in out.iterdir()) == ["clip.mp4", "clip_final.png"]


def test_write_video_checks_frames(gl, tmp_path):
    with pytest.raises(ValueError, match="even"):
        render.write_video([np.zeros((15, 16, 3), np.uint8)], tmp_path / "a.mp4")
    with pytest.raises(ValueError, match="like the first frame"):
        render.write_video(
            [np.zeros((16, 16, 3), np.uint8), np.zeros((16, 18, 3), np.uint8)], tmp_path / "b.mp4"
        )
    assert list(tmp_path.iterdir()) == []
    path = render.write_video(
        (np.full((16, 16, 3), k * 20, np.uint8) for k in range(5)), tmp_path / "c.mp4", 5
    )
    assert path.stat().st_size > 0


def test_load_run_rebuilds_scenario_and_rollout(sc, tmp_path):
    result = runner.run(sc, out_dir=tmp_path / "run", plots=False)
    again, rollout = render.load_run(tmp_path / "run")
    assert again.name == sc.name and again.num_robots == sc.num_robots
    np.testing.assert_array_equal(again.poses, sc.poses)
    np.testing.assert_array_equal(rollout.pose, result.rollout.pose)
    with pytest.raises(ValueError, match="not a carform run folder"):
        render.load_run(tmp_path)


def test_view_replays_with_overlays_and_texts(monkeypatch, sc, rollout):
    # No window here: a stand-in for launch_passive's handle records what the replay loop draws.
    import contextlib

    import mujoco
    import mujoco.viewer

    from carform_mj.world import vehicles as vehicle_params

    class Handle:
        def __init__(self, model, data):
            self.model, self.data = model, data
            self.cam = mujoco.MjvCamera()
            self.user_scn = mujoco.MjvScene(model, maxgeom=2000)
            self.frames, self.texts, self.geoms = 0, [], []

        def __enter__(self):
            return self

        def __exit__(self, *exc):
            return False

        def is_running(self):
            return self.frames < 3

        def lock(self):
            return contextlib.nullcontext()

        def set_texts(self, texts):
            self.texts.append(texts)
            self.geoms.append(self.user_scn.ngeom)

        def sync(self):
            self.frames += 1

    handles = []

    def launch_passive(model, data):
        handles.append(Handle(model, data))
        return handles[-1]

    monkeypatch.setenv("DISPLAY", ":99")
    monkeypatch.setattr(mujoco.viewer, "launch_passive", launch_passive)
    # At 10⁶x real time every frame after the first 1/60 s pause is past the end: without loop,
    # the replay holds the last instant.
    render.view(sc, rollout, speed=1e6, loop=False)
    (handle,) = handles
    assert handle.frames == 3 and handle.model.nbody > sc.num_robots * 4
    assert all(n > 3 * 12 for n in handle.geoms)  # the desired-α rings alone are 12 lines a robot
    index = world.WorldIndex.from_model(handle.model, vehicle_params(sc))
    got, want = world.pose_from_qpos(index, handle.data.qpos), rollout.pose[-1]
    assert np.allclose(got[:, :2], want[:, :2], atol=1e-9)
    assert np.allclose(np.angle(np.exp(1j * (got[:, 2:] - want[:, 2:]))), 0.0, atol=1e-9)
    sat = np.flatnonzero(np.abs(rollout.steer_state[-1]) > rollout.steer_limit)
    names = " ".join(f"R{i + 1}" for i in sat) or "none"
    _, _, labels, values = handle.texts[-1]
    assert labels == "t\nmean error\nsaturated"
    assert values.startswith(f"{rollout.t[-1]:.2f} s\n") and values.endswith(f" m\n{names}")
