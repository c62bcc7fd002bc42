"""Offscreen videos and stills of a rollout: the renderer, and the writing of MP4, GIF and PNG.

:class:`RolloutRenderer` is a :class:`~carform_mj.render.scene.RolloutScene` with a
:class:`mujoco.Renderer`: for every frame it poses the cars at the frame's instant, places the
camera (:mod:`.cameras`), appends the overlays to ``renderer.scene`` (:mod:`.overlays`), renders
and draws the text box. Frame ``k`` shows the simulated instant ``t0 + k·speed/fps`` (video time =
simulated time / ``speed``, :func:`frame_times`). A video rendered from ``rollout.npz`` is
therefore the same, frame for frame, as one rendered from the live rollout (tested).

Every output is written to a temporary file and renamed when complete
(:func:`carform_mj.io.atomic_path`): a failed encoder, a full disk or an interrupt leaves the
previous file, never a partial one (:class:`~carform_mj.render.gl.RenderError`).
"""

from __future__ import annotations

import contextlib
import math
import os
import subprocess
import tempfile
from collections.abc import Callable, Iterable, Iterator, Sequence
from fractions import Fraction
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from carform_mj import io
from carform_mj.render.cameras import CAMERAS, ChaseCamera, ObliqueCamera, TopCamera, fixed_cameras
from carform_mj.render.gl import RenderError, ensure_gl
from carform_mj.render.overlays import OverlayGeoms, OverlayPlan, TextBox, draw_overlays
from carform_mj.render.scene import QUALITIES, Quality, RolloutScene
from carform_mj.rollout import Rollout
from carform_mj.validation import check_file_stem, check_positive

if TYPE_CHECKING:  # mujoco is imported only once a GL backend is chosen (gl.ensure_gl)
    import mujoco

    from carform_mj.scenario import Scenario

__all__ = [
    "DEFAULT_FPS",
    "MAX_SIZE",
    "MAX_VIDEO_SECONDS",
    "MIN_SIZE",
    "RolloutRenderer",
    "default_speed",
    "frame_times",
    "frames",
    "load_run",
    "parse_size",
    "render_rollout",
    "write_gif",
    "write_png",
    "write_video",
]

DEFAULT_FPS = 30
MAX_VIDEO_SECONDS = 30.0  # default_speed keeps videos at most this long
MIN_SIZE, MAX_SIZE = 16, 7680  # [px] per side


# --------------------------------------------------------------------------- arguments


def parse_size(text: str | Sequence[int]) -> tuple[int, int]:
    """``"640x480"`` (or a ``(w, h)`` pair) as ``(width, height)``, validated (even, 16..7680 px).

    Raises:
        ValueError: naming ``size``.
    """
    if isinstance(text, str):
        parts = text.lower().replace("×", "x").split("x")
        try:
            if len(parts) != 2:
                raise ValueError
            w, h = int(parts[0]), int(parts[1])
        except ValueError:
            raise ValueError(f"size: expected WIDTHxHEIGHT in pixels (e.g. 640x480), got {text!r}") from None
    else:
        try:
            w, h = text
        except (TypeError, ValueError):
            raise ValueError(f"size: expected (width, height), got {text!r}") from None
        if not all(isinstance(v, int | np.integer) and not isinstance(v, bool) for v in (w, h)):
            raise ValueError(f"size: width and height must be integers, got {text!r}")
        w, h = int(w), int(h)
    for what, v in (("width", w), ("height", h)):
        if not MIN_SIZE <= v <= MAX_SIZE:
            raise ValueError(f"size: {what} {v} px is outside {MIN_SIZE}..{MAX_SIZE}")
        if v % 2:
            raise ValueError(f"size: {what} {v} px must be even (H.264 with yuv420p halves it); use {v + 1}")
    return w, h


def default_speed(duration: float) -> float:
    """Playback speed-up for a run of ``duration`` seconds: the smallest of 1, 2, 5, 10, 20, 50, …
    that keeps the video at most :data:`MAX_VIDEO_SECONDS` long (250 s → 10×, a 25 s video)."""
    if not duration > 0:
        return 1.0
    speed = 1.0
    while duration / speed > MAX_VIDEO_SECONDS + 1e-9:
        for step in (2.0, 2.5, 2.0):  # 1 → 2 → 5 → 10 → 20 → 50 → ...
            speed *= step
            if duration / speed <= MAX_VIDEO_SECONDS + 1e-9:
                break
    return speed


def frame_times(t_start: float, t_end: float, fps: float, speed: float) -> np.ndarray:
    """Simulated instants of the frames: ``t_start + k·speed/fps`` up to ``t_end`` (inclusive when it
    falls on a frame, to 1e-9 of a frame)."""
    step = speed / fps
    count = math.floor((t_end - t_start) / step + 1e-9) + 1
    return t_start + np.arange(max(count, 1)) * step


# --------------------------------------------------------------------------- the renderer


@contextlib.contextmanager
def renderer_errors(what: str) -> Iterator[None]:
    """Turn MuJoCo's fatal renderer errors (a scene over the renderer's limits, a lost GL context)
    into :class:`RenderError` with a one-line message: the CLI then keeps the run's files and exits 4
    rather than printing a traceback."""
    import mujoco

    try:
        yield
    except mujoco.FatalError as err:
        detail = " ".join(str(err).split()) or type(err).__name__
        raise RenderError(f"render: MuJoCo's renderer failed ({what}): {detail}") from err


class RolloutRenderer(RolloutScene):
    """Renders a rollout (and optionally a ghost rollout) of one scenario at any simulated instant.

    A :class:`~carform_mj.render.scene.RolloutScene` (the world, 2N cars with a ghost; the
    resampled rollouts; :meth:`pose`) with a :class:`mujoco.Renderer` and the camera state.
    :meth:`render` poses the cars at ``t``, places the camera (the ``top``, ``oblique`` and
    ``chase`` cameras are smoothed over video time, so call it with increasing ``t`` for a video; a
    first call, or a step back in time, starts the camera afresh), adds the overlays, renders and
    draws the text box. Use it as a context manager or call :meth:`close`.

    Args:
        scenario: builds the world (the cars' geometry) and gives the formation graph.
        rollout: the recorded run to show.
        size: ``(width, height)`` [px], even.
        camera: ``"top"``, ``"oblique"`` (both frame the group), ``"chase"`` (one robot), or any
            other fixed camera of the scene.
        chase_robot: 1-based robot the ``chase`` camera follows.
        quality: ``"draft"`` or ``"high"`` (:data:`QUALITIES`).
        ghost: a second rollout of the same scenario, drawn as translucent cars.
        ghost_label: its name in the text box.
        speed: playback speed-up (video time = simulated time / speed), for the camera smoothing
            and the text box.
        overlays, text: draw the 3-D overlays / the text box.

    Raises:
        ValueError: naming a bad argument.
        RenderError: if no OpenGL backend works.
    """

    def __init__(
        self,
        scenario: Scenario,
        rollout: Rollout,
        *,
        size: tuple[int, int] | str = (640, 480),
        camera: str = "top",
        chase_robot: int = 1,
        quality: str = "draft",
        ghost: Rollout | None = None,
        ghost_label: str = "kinematic (ideal)",
        speed: float = 1.0,
        overlays: bool = True,
        text: bool = True,
    ) -> None:
        self.size = parse_size(size)
        self.speed = check_positive(speed, "speed")
        n = scenario.num_robots
        if camera == "chase" and (
            isinstance(chase_robot, bool) or not isinstance(chase_robot, int | np.integer)
            or not 1 <= chase_robot <= n
        ):  # fmt: skip
            raise ValueError(f"chase_robot: must be a robot number 1..{n}, got {chase_robot!r}")
        if not isinstance(camera, str):
            raise ValueError(f"camera: expected a name, got {camera!r}")
        super().__init__(scenario, rollout, ghost=ghost, size=self.size, quality=quality)
        fixed = fixed_cameras(self.model)
        if camera not in CAMERAS and camera not in fixed:
            raise ValueError(
                f"camera: {camera!r} is not a camera; use one of {', '.join([*CAMERAS, *fixed])}"
            )
        ensure_gl()  # after the arguments are checked: a bad one is reported as such on any machine

        import mujoco

        from carform_mj import world

        self.camera = camera
        w, h = self.size
        radius = float(self.index.wheel_radius[0])
        self._plan = (
            OverlayPlan.make(self.track, self.ghost_track, scenario.graph, radius, h) if overlays else None
        )
        self._budget = 20000 if overlays else 0  # overlay geoms at most (maxgeom); more are dropped
        self._text = (
            TextBox(h, np.array(world.PALETTE), ghost_label if ghost is not None else None) if text else None
        )
        self._top = TopCamera(w / h)
        self._oblique = ObliqueCamera(w / h)
        self._chase = ChaseCamera(float(self.index.l3[chase_robot - 1 if camera == "chase" else 0]))
        self._chase_robot = chase_robot - 1 if camera == "chase" else 0
        self._fixed_id = (
            mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_CAMERA, camera) if camera in fixed else -1
        )
        self._last_t: float | None = None
        self._geoms = OverlayGeoms()
        # Shadow-casting directional lights, whose axis follows the group (build_render_world).
        directional = mujoco.mjtLightType.mjLIGHT_DIRECTIONAL
        self._suns = [
            i for i in range(self.model.nlight)
            if self.model.light_castshadow[i] and self.model.light_type[i] == directional
            and self.model.light_bodyid[i] == 0
        ] if self.quality.shadows else []  # fmt: skip
        self._sun_height = {i: float(self.model.light_pos[i, 2]) for i in self._suns}

        max_geom = self.model.ngeom + self.model.nsite + self._budget + 64
        with renderer_errors(f"{w}x{h} renderer of {self.model.ngeom} geoms"):
            self.renderer = mujoco.Renderer(self.model, h, w, max_geom=max_geom)
        flags = self.renderer.scene.flags
        q = self.quality
        flags[mujoco.mjtRndFlag.mjRND_SHADOW] = q.shadows
        flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = q.reflections
        flags[mujoco.mjtRndFlag.mjRND_SKYBOX] = q.skybox

    # -- frame times, camera and lights ----------------------------------------------------------

    def frame_times(self, fps: float) -> np.ndarray:
        """The instants of the frames of a video at ``fps`` (see :func:`frame_times`)."""
        return frame_times(self.t_start, self.t_end, check_positive(fps, "fps"), self.speed)

    def _camera(self, state: dict[str, np.ndarray], t: float) -> Any:
        dt_video = None
        if self._last_t is not None and t >= self._last_t:
            dt_video = (t - self._last_t) / self.speed
        self._last_t = t
        if self.camera in ("top", "oblique"):
            pose = state["pose"]
            pts = [pose[:, :2], state["alpha"], state["alpha_ref"], state["ref"][None]]
            if "ghost_pose" in state:
                pts += [state["ghost_pose"][:, :2], state["ghost_alpha"]]
            follow = self._top if self.camera == "top" else self._oblique
            cam = follow.update(self.model, np.concatenate(pts), dt_video)
            self._aim_lights(follow.center)
            return cam
        if self.camera == "chase":
            pose = state["pose"][self._chase_robot]
            self._aim_lights(pose[:2])
            return self._chase.update(self.model, pose, dt_video)
        self._aim_lights(state["pose"][:, :2].mean(axis=0))
        return self._fixed_id

    def _aim_lights(self, point: np.ndarray) -> None:
        """Move each shadow-casting sun (same direction and height) so that its axis meets the floor
        at ``point``: the shadow map then covers the cars that matter."""
        if not self._suns:
            return
        import mujoco

        model = self.model
        for i in self._suns:
            d = model.light_dir[i] / np.linalg.norm(model.light_dir[i])
            h = self._sun_height[i]
            if d[2] >= -1e-6:  # a light that does not point down: leave it
                continue
            model.light_pos[i] = (point[0] + d[0] * h / d[2], point[1] + d[1] * h / d[2], h)
        mujoco.mj_camlight(model, self.data)

    # -- frames ----------------------------------------------------------------------------------

    def render(self, t: float) -> np.ndarray:
        """The frame at simulated time ``t``: ``(height, width, 3)`` uint8 RGB."""
        from carform_mj import mjlog  # mujoco is imported by now (the GL backend is chosen)

        state = self.pose(t)
        cam = self._camera(state, t)
        # MuJoCo's warnings one line each (no MUJOCO_LOG.TXT), a fatal renderer error a RenderError.
        with mjlog.mujoco_warnings(), renderer_errors(f"frame at t = {t:g} s"):
            self.renderer.update_scene(self.data, cam)
            if self._plan is not None:
                geoms = self._geoms.begin(self.renderer.scene)
                draw_overlays(geoms, self._plan, t, state)
                geoms.end()
            frame = self.renderer.render()
        if self._text is not None:
            err = np.linalg.norm(state["alpha"] - state["alpha_ref"], axis=-1)
            error = float(err.mean()) if np.isfinite(err).all() else math.nan
            saturated = np.abs(state["steer_state"]) > self.track.steer_limit
            self._text.draw(frame, t, self.speed, error, saturated)
        return frame

    @property
    def dropped_geoms(self) -> int:
        """Overlay geoms left out so far because the scene was full (0 unless a huge group)."""
        return self._geoms.dropped

    def gl_camera(self) -> mujoco.MjvGLCamera:
        """The OpenGL camera of the last render (the average of the scene's two eyes)."""
        import mujoco

        cams = self.renderer.scene.camera
        return mujoco.mjv_averageCamera(cams[0], cams[1])

    def project(self, points: np.ndarray) -> np.ndarray:
        """Pixel coordinates ``(..., 2)`` (column, row; row 0 at the top) of world points ``(..., 3)``
        in the last rendered frame."""
        cam = self.gl_camera()
        pos, fwd, up = (np.asarray(v, dtype=np.float64) for v in (cam.pos, cam.forward, cam.up))
        right = np.cross(fwd, up)
        rel = np.asarray(points, dtype=np.float64) - pos
        x, y, z = rel @ right, rel @ up, rel @ fwd
        if not cam.orthographic:
            x, y = x * cam.frustum_near / z, y * cam.frustum_near / z
        w, h = self.size
        bottom, top = cam.frustum_bottom, cam.frustum_top
        half_w = cam.frustum_width if cam.frustum_width > 0 else 0.5 * (top - bottom) * w / h
        col = (x - (cam.frustum_center - half_w)) / (2 * half_w) * w
        row = (top - y) / (top - bottom) * h
        return np.stack([col, row], axis=-1)

    def close(self) -> None:
        renderer = getattr(self, "renderer", None)
        if renderer is not None:
            renderer.close()
            self.renderer = None

    def __enter__(self) -> RolloutRenderer:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __del__(self) -> None:
        with contextlib.suppress(Exception):
            self.close()


def frames(
    scenario: Scenario,
    rollout: Rollout,
    *,
    fps: float = DEFAULT_FPS,
    speed: float | None = None,
    times: Sequence[float] | np.ndarray | None = None,
    **options: Any,
) -> Iterator[np.ndarray]:
    """The frames of the video of ``rollout``, one ``(height, width, 3)`` uint8 array each.

    ``times`` (simulated instants, increasing) overrides the frame times of ``fps`` and ``speed``
    (``None``: :func:`default_speed` of the rollout's duration). ``options`` go to
    :class:`RolloutRenderer` (``size``, ``camera``, ``chase_robot``, ``quality``, ``ghost``, ...).
    """
    fps = check_positive(fps, "fps")
    speed = default_speed(float(rollout.t[-1] - rollout.t[0])) if speed is None else speed
    with RolloutRenderer(scenario, rollout, speed=speed, **options) as rr:
        for t in rr.frame_times(fps) if times is None else times:
            yield rr.render(float(t))


# --------------------------------------------------------------------------- writers


class _Encoder:
    """ffmpeg (imageio-ffmpeg's binary) encoding raw RGB frames from a pipe to H.264 in an MP4."""

    def __init__(self, path: Path, size: tuple[int, int], fps: float, crf: int, preset: str) -> None:
        import imageio_ffmpeg

        rate = Fraction(fps).limit_denominator(1001)
        cmd = [
            imageio_ffmpeg.get_ffmpeg_exe(), "-y", "-loglevel", "error", "-nostdin",
            "-f", "rawvideo", "-pix_fmt", "rgb24", "-s", f"{size[0]}x{size[1]}", "-r", str(rate), "-i", "-",
            "-an", "-c:v", "libx264", "-preset", preset, "-crf", str(crf), "-pix_fmt", "yuv420p",
            "-movflags", "+faststart", "-f", "mp4", str(path),
        ]  # fmt: skip
        self.path, self.size = path, size
        self._log = tempfile.TemporaryFile()
        self.proc = subprocess.Popen(cmd, stdin=subprocess.PIPE, stdout=subprocess.DEVNULL, stderr=self._log)
        self.frames = 0

    def write(self, frame: np.ndarray) -> None:
        if frame.shape != (self.size[1], self.size[0], 3) or frame.dtype != np.uint8:
            raise ValueError(
                f"frames: expected ({self.size[1]}, {self.size[0]}, 3) uint8 like the first frame, "
                f"got {frame.shape} {frame.dtype}"
            )
        try:
            self.proc.stdin.write(np.ascontiguousarray(frame).data)
        except (BrokenPipeError, OSError) as err:
            self.proc.wait()
            raise RenderError(self._failure(f"stopped taking frames ({err})")) from err
        self.frames += 1

    def finish(self) -> None:
        try:
            self.proc.stdin.close()
        except OSError:
            pass
        code = self.proc.wait()
        if code != 0:
            raise RenderError(self._failure(f"exited with status {code}"))
        if self.frames == 0:
            raise RenderError(f"video {self.path}: no frames to encode")

    def abort(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
        with contextlib.suppress(OSError):
            self.proc.stdin.close()
        self.proc.wait()

    def _failure(self, what: str) -> str:
        self._log.seek(0)
        log = self._log.read().decode(errors="replace").strip().splitlines()
        detail = " | ".join(log[-3:]) if log else "no message"
        return f"video encoder (ffmpeg, libx264) {what}: {detail}"

    def close_log(self) -> None:
        self._log.close()


@contextlib.contextmanager
def _video_sink(path: Path, size: tuple[int, int], fps: float, quality: Quality) -> Iterator[_Encoder]:
    with _committed(path) as tmp:
        encoder = _Encoder(tmp, size, fps, quality.crf, quality.preset)
        try:
            yield encoder
            encoder.finish()
        except BaseException:
            encoder.abort()
            raise
        finally:
            encoder.close_log()


@contextlib.contextmanager
def _committed(path: Path) -> Iterator[Path]:
    """:func:`io.atomic_path`, with OS errors (a full disk, a read-only folder) as :class:`RenderError`."""
    try:
        with io.atomic_path(path) as tmp:
            yield tmp
    except OSError as err:
        raise RenderError(f"writing {path} failed: {err.strerror or err}; the previous file is kept") from err


def write_video(
    frames: Iterable[np.ndarray], path: str | os.PathLike[str], fps: float = DEFAULT_FPS, *,
    quality: str = "draft",
) -> Path:  # fmt: skip
    """Encode ``frames`` (equal ``(H, W, 3)`` uint8 arrays, H and W even) as H.264/yuv420p MP4.

    ffmpeg runs with ``-movflags +faststart`` on a temporary file beside ``path``, renamed onto
    ``path`` only once ffmpeg exited cleanly; on any failure the temporary file is removed and an
    existing ``path`` is left as it was.

    Raises:
        ValueError: for bad ``fps`` or frames.
        RenderError: if the encoder fails or the disk is full.
    """
    fps = check_positive(fps, "fps")
    path = Path(path)
    it = iter(frames)
    first = next(it, None)
    if first is None:
        raise ValueError("frames: nothing to encode")
    size = _frame_size(first)
    with _video_sink(path, size, fps, QUALITIES[quality]) as enc:
        enc.write(first)
        for frame in it:
            enc.write(frame)
    return path


def _frame_size(frame: np.ndarray) -> tuple[int, int]:
    if frame.ndim != 3 or frame.shape[2] != 3 or frame.dtype != np.uint8:
        raise ValueError(f"frames: expected (H, W, 3) uint8 arrays, got {frame.shape} {frame.dtype}")
    h, w = frame.shape[:2]
    if h % 2 or w % 2:
        raise ValueError(f"frames: size {w}x{h} must be even for H.264 (yuv420p)")
    return w, h


class _GifSink:
    """Collects every ``stride``-th frame, quantized to one palette (of the first frame), for Pillow."""

    MAX_FPS = 12.5  # GIF frame delays are in 1/100 s; players clamp very short ones

    def __init__(self, fps: float) -> None:
        self.stride = max(1, math.ceil(fps / self.MAX_FPS - 1e-9))
        self.duration_ms = round(1000 * self.stride / fps)
        self.images: list[Any] = []
        self.palette = None
        self.count = 0

    def write(self, frame: np.ndarray) -> None:
        from PIL import Image

        k, self.count = self.count, self.count + 1
        if k % self.stride:
            return
        image = Image.fromarray(frame)
        if self.palette is None:
            self.palette = image.quantize(colors=255, method=Image.Quantize.MEDIANCUT)
            self.images.append(self.palette)
        else:
            self.images.append(image.quantize(palette=self.palette, dither=Image.Dither.NONE))

    def save(self, path: Path) -> None:
        if not self.images:
            raise ValueError("frames: nothing to write")
        first, *rest = self.images
        first.save(path, format="GIF", save_all=True, append_images=rest, duration=self.duration_ms,
                   loop=0, optimize=False)  # fmt: skip


def write_gif(frames: Iterable[np.ndarray], path: str | os.PathLike[str], fps: float = DEFAULT_FPS) -> Path:
    """Write ``frames`` as a looping GIF (Pillow), atomically; above 12.5 fps every k-th frame is
    kept so that frame delays stay exact in GIF's 1/100 s units (30 fps → 10 fps)."""
    sink = _GifSink(check_positive(fps, "fps"))
    for frame in frames:
        sink.write(frame)
    path = Path(path)
    with _committed(path) as tmp:
        sink.save(tmp)
    return path


def write_png(frame: np.ndarray, path: str | os.PathLike[str]) -> Path:
    """Write one frame as PNG, atomically."""
    from PIL import Image

    path = Path(path)
    with _committed(path) as tmp:
        Image.fromarray(frame).save(tmp, format="PNG")
    return path


def render_rollout(
    scenario: Scenario,
    rollout: Rollout,
    out_dir: str | os.PathLike[str],
    *,
    name: str | None = None,
    fps: float = DEFAULT_FPS,
    speed: float | None = None,
    size: tuple[int, int] | str = (640, 480),
    camera: str = "top",
    chase_robot: int = 1,
    quality: str = "draft",
    gif: bool = False,
    video: bool = True,
    ghost: Rollout | None = None,
    ghost_label: str = "kinematic (ideal)",
    progress: Callable[[int, int], None] | None = None,
) -> list[Path]:
    """Render ``rollout`` to ``out_dir``: ``NAME.mp4`` (``video``), ``NAME.gif`` (``gif``) and the
    still of the last instant ``NAME_final.png`` (always). Returns the paths written.

    Args:
        name: file name stem; default the scenario's name.
        fps: video frame rate; ``speed``: playback speed-up, video time = simulated time / speed
            (``None``: :func:`default_speed`, 10× for the paper's 250 s).
        size, camera, chase_robot, quality, ghost, ghost_label: see :class:`RolloutRenderer`.
        progress: called as ``progress(frames_done, frames_total)`` after every frame (e.g. to
            update a tqdm bar with ``total=frames_total``).

    Raises:
        ValueError: naming a bad argument (checked before anything is rendered).
        RenderError: no OpenGL backend, the encoder failed, or the disk is full; the files of an
            earlier render stay as they were.
    """
    name = check_file_stem(scenario.name if name is None else name)
    fps = check_positive(fps, "fps")
    duration = float(rollout.t[-1] - rollout.t[0]) if isinstance(rollout, Rollout) and len(rollout.t) else 0.0
    speed = default_speed(duration) if speed is None else check_positive(speed, "speed")
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise ValueError(f"out_dir: {out} exists and is not a folder")
    written: list[Path] = []
    options = dict(size=size, camera=camera, chase_robot=chase_robot, quality=quality, ghost=ghost)
    with RolloutRenderer(scenario, rollout, ghost_label=ghost_label, speed=speed, **options) as rr:
        last: np.ndarray | None = None
        last_t = math.nan
        if video or gif:
            times = rr.frame_times(fps)
            with contextlib.ExitStack() as stack:
                encoder = (
                    stack.enter_context(_video_sink(out / f"{name}.mp4", rr.size, fps, rr.quality))
                    if video else None
                )  # fmt: skip
                gif_sink = _GifSink(fps) if gif else None
                for k, t in enumerate(times):
                    last, last_t = rr.render(float(t)), float(t)
                    if encoder is not None:
                        encoder.write(last)
                    if gif_sink is not None:
                        gif_sink.write(last)
                    if progress is not None:
                        progress(k + 1, len(times))
                if gif_sink is not None:
                    gif_path = out / f"{name}.gif"
                    with _committed(gif_path) as tmp:
                        gif_sink.save(tmp)
            if video:
                written.append(out / f"{name}.mp4")
            if gif:
                written.append(out / f"{name}.gif")
        if last is None or not math.isclose(last_t, rr.t_end, rel_tol=0, abs_tol=1e-9):
            last = rr.render(rr.t_end)
        written.append(write_png(last, out / f"{name}_final.png"))
    return written


def load_run(run_dir: str | os.PathLike[str]) -> tuple[Scenario, Rollout]:
    """The scenario and rollout of a ``carform run`` output folder (``rollout.npz`` and the
    ``scenario_table`` of ``metrics.json``), for re-rendering it.

    Raises:
        ValueError: if the folder does not hold a run, a file is damaged (naming it and what is
            wrong), ``rollout.npz`` and ``metrics.json`` belong to different runs (their
            ``run_id`` differs), or the arrays do not hash to that ``run_id`` with the provenance
            ``metrics.json`` records (:meth:`carform_mj.rollout.Rollout.check_id`: changed after
            the run).
    """
    import json

    from carform_mj import force_switch
    from carform_mj import scenario as scenario_mod
    from carform_mj.rollout import RUN_ID

    run_dir = Path(run_dir)
    missing = [f for f in ("rollout.npz", "metrics.json") if not (run_dir / f).is_file()]
    if missing:
        raise ValueError(f"{run_dir}: not a carform run folder (no {' or '.join(missing)})")
    path = run_dir / "metrics.json"
    try:
        summary = json.loads(path.read_bytes().decode("utf-8"))
        table = summary["scenario_table"]
    except (OSError, ValueError, KeyError, TypeError, RecursionError) as err:
        raise ValueError(
            f"{path}: no readable scenario_table ({type(err).__name__}: {err}); run it again"
        ) from None
    if not isinstance(table, dict):
        raise ValueError(f"{path}: scenario_table is not a table; run it again")
    rollout = Rollout.load(run_dir / "rollout.npz")
    recorded = summary.get(RUN_ID) if isinstance(summary, dict) else None
    if recorded != rollout.run_id:
        raise ValueError(
            f"{run_dir}: rollout.npz (run_id {rollout.run_id}) and metrics.json (run_id {recorded}) were "
            "written by different runs (an interrupted or mixed copy); run the scenario again into this "
            "folder"
        )
    # The id is a hash of the arrays and the provenance metrics.json records: recompute it.
    rollout.check_id(
        run_dir / "rollout.npz", table=table, backend=summary.get("backend"), error=summary.get("error")
    )
    try:
        with force_switch.forcing():  # it ran: the up-front size limits do not apply to its record
            sc = scenario_mod.from_table(table)
    except ValueError as err:
        raise ValueError(
            f"{path}: its scenario_table is not a valid scenario ({err}); run it again"
        ) from None
    if sc.num_robots != rollout.num_robots:
        raise ValueError(
            f"{run_dir}: metrics.json describes {sc.num_robots} robots, rollout.npz holds "
            f"{rollout.num_robots}; run the scenario again into this folder"
        )
    return sc, rollout
