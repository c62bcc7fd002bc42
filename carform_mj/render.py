"""Videos and stills of a rollout: the MuJoCo world re-posed from the record, with overlays.

Rendering never steps physics. For every frame the cars' ``qpos`` is set from the recorded pose
(x, y, θ, the steering joints from β, the wheel spin integrated from the distance each wheel centre
travelled), then ``mj_kinematics`` and ``mj_camlight`` place the bodies and cameras, and
:class:`mujoco.Renderer` draws the scene. A video rendered from ``rollout.npz`` is therefore the same,
frame for frame, as one rendered from the live rollout (tested). Frame ``k`` shows the simulated
instant ``t0 + k·speed/fps`` (video time = simulated time / ``speed``); between recorded samples the
state is interpolated linearly (angles unwrapped first).

Overlays are extra geoms appended to ``renderer.scene`` after ``update_scene`` (so they are lit,
depth-tested and shadowed like the cars): a fading trail of each robot's α over the last
:data:`TRAIL_SECONDS`, the desired trajectory m(t) (marching) and a marker at the current m(t), the
formation graph's edges between neighbours' α, and a translucent ghost marker at each robot's
desired α. A text box (time, playback speed, mean tracking error, which robots are saturated) is
drawn onto the pixels with Pillow's built-in font: MuJoCo's own text (``mjr_overlay``) is not
exposed by :class:`mujoco.Renderer`, and Pillow (a dependency of imageio and matplotlib) costs
well under a millisecond a frame, where a matplotlib figure per frame would cost tens.

Ideal vs physics: a ``ghost`` rollout (typically the kinematic one) is drawn as a second set of N
translucent cars, in the same colours, in the same world: :func:`build_render_world` builds the
scene with 2N cars whose second half has translucent materials. Nothing is stepped, so the
overlapping collision envelopes do not matter.

Headless OpenGL: :func:`ensure_gl` picks a backend before the first renderer is made: with no
display, EGL (Mesa's llvmpipe on a machine without a GPU), else OSMesa; see ``docs/rendering.md``
for the Debian packages. Every output is written to a temporary file and renamed when complete
(:func:`carform_mj.io.atomic_path`): a failed encoder, a full disk or an interrupt leaves the
previous file, never a partial one.
"""

from __future__ import annotations

import contextlib
import importlib
import math
import os
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass
from fractions import Fraction
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from carform_mj import io
from carform_mj.rollout import Rollout

if TYPE_CHECKING:  # mujoco is imported only once a GL backend is chosen (ensure_gl)
    import mujoco

    from carform_mj.scenario import Scenario

__all__ = [
    "CAMERAS",
    "QUALITIES",
    "RenderError",
    "RolloutRenderer",
    "build_render_world",
    "check_display",
    "default_speed",
    "ensure_gl",
    "frame_times",
    "frames",
    "load_run",
    "parse_size",
    "render_rollout",
    "view",
    "write_gif",
    "write_png",
    "write_video",
]

CAMERAS = ("top", "chase")
"""Cameras of our own; any fixed camera of ``models/arena.xml`` (``oblique``) is accepted too."""

TRAIL_SECONDS = 20.0
"""Length of the fading α trails [s of simulated time]."""

DEFAULT_FPS = 30
SHADOW_HALF_WIDTH = 18.0  # [m] half-width of the shadow-casting box, centred on the group each frame
MAX_VIDEO_SECONDS = 30.0  # default_speed keeps videos at most this long
MIN_SIZE, MAX_SIZE = 16, 7680  # [px] per side

# Debian packages for each headless backend (what docs/rendering.md and the error messages name).
GL_PACKAGES = {
    "egl": "libegl1 libegl-mesa0 libgl1-mesa-dri libopengl0",
    "osmesa": "libosmesa6",
    "glfw": "libgl1 libglx-mesa0 libgl1-mesa-dri",
}
_GL_OFF = ("disable", "disabled", "off", "false", "0")
_GL_ALIASES = {"glx": "glfw", "enable": "glfw", "enabled": "glfw", "on": "glfw", "true": "glfw", "1": "glfw"}


class RenderError(RuntimeError):
    """Rendering or encoding failed (no GL backend, encoder error, disk full); nothing was replaced."""


@dataclass(frozen=True)
class Quality:
    """A rendering preset: MuJoCo render flags, multisampling, and the H.264 encoder settings."""

    shadows: bool
    reflections: bool
    skybox: bool
    msaa: int  # model.vis.quality.offsamples
    crf: int  # x264 constant rate factor (lower: better, larger)
    preset: str  # x264 speed preset


QUALITIES = {
    # llvmpipe spends most of a frame on the 4096² shadow map and on multisampling: draft has neither.
    "draft": Quality(shadows=False, reflections=False, skybox=False, msaa=0, crf=23, preset="veryfast"),
    "high": Quality(shadows=True, reflections=True, skybox=True, msaa=4, crf=18, preset="medium"),
}


# --------------------------------------------------------------------------- OpenGL selection

_gl_backend: str | None = None

_PROBE = """
import sys
import mujoco
ctx = mujoco.GLContext(16, 16)
ctx.make_current()
model = mujoco.MjModel.from_xml_string("<mujoco/>")
mujoco.MjrContext(model, mujoco.mjtFontScale.mjFONTSCALE_100).free()
ctx.free()
print("ok")
"""


def has_display() -> bool:
    """Whether a window system is reachable (``DISPLAY`` or ``WAYLAND_DISPLAY`` set; always on macOS
    and Windows)."""
    if sys.platform != "linux":
        return True
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


def check_display() -> None:
    """Raise :class:`RenderError` if there is no display for an interactive viewer."""
    if not has_display():
        raise RenderError(
            "view: no display (DISPLAY and WAYLAND_DISPLAY are unset); the interactive viewer needs a "
            "desktop session. On a headless machine render a video instead (carform run ... or "
            "carform render DIR), or run the viewer under a virtual X server (xvfb-run)"
        )


def ensure_gl() -> str:
    """Choose and activate an OpenGL backend for :class:`mujoco.Renderer`; returns its name.

    ``MUJOCO_GL`` set by the user is respected (and only checked). Otherwise, with a display the
    candidates are glfw, EGL, OSMesa; without one EGL (on a machine without GPU Mesa's llvmpipe
    software rasterizer, surfaceless) then OSMesa. Each candidate is tried in a short subprocess
    (PyOpenGL binds one platform per process for good, so a failed EGL could not be followed by
    OSMesa in this one), the first that creates a context is activated here: ``MUJOCO_GL`` and
    ``PYOPENGL_PLATFORM`` are exported (child processes skip the probe) and, as ``mujoco`` may
    have been imported already with another choice, the context class that ``mujoco.Renderer``
    uses is rebound. The result is cached for the process.

    Raises:
        RenderError: if no backend works, naming the Debian packages that provide one.
    """
    global _gl_backend
    if _gl_backend is not None:
        return _gl_backend
    requested = os.environ.get("MUJOCO_GL", "").strip().lower()
    if requested in _GL_OFF:
        raise RenderError(f"MUJOCO_GL={requested!r} disables rendering; unset it or set it to egl or osmesa")
    requested = _GL_ALIASES.get(requested, requested)
    if requested:
        if requested not in GL_PACKAGES:
            raise RenderError(f"MUJOCO_GL={requested!r} is not a backend; use egl, osmesa or glfw")
        candidates = [requested]
    else:
        candidates = ["glfw", "egl", "osmesa"] if has_display() else ["egl", "osmesa"]
        fixed = _pyopengl_platform()
        if fixed in candidates:  # PyOpenGL already bound in this process: only that one can work
            candidates = [fixed]
    errors: list[str] = []
    chosen = None
    if len(candidates) == 1:
        chosen = candidates[0]
    else:
        for name in candidates:
            problem = _probe(name)
            if problem is None:
                chosen = name
                break
            errors.append(f"{name}: {problem}")
    if chosen is None:
        raise RenderError(_no_gl_message(errors))
    try:
        _activate(chosen)
    except Exception as err:  # ImportError, OSError, GL errors: all mean "this backend is unusable"
        errors.append(f"{chosen}: {type(err).__name__}: {err}")
        raise RenderError(_no_gl_message(errors)) from err
    _gl_backend = chosen
    return chosen


def _no_gl_message(errors: Sequence[str]) -> str:
    tried = "; ".join(e.strip().splitlines()[-1][:300] if e.strip() else "?" for e in errors)
    return (
        f"rendering: no OpenGL backend works ({tried}). On Debian/Ubuntu install EGL with Mesa's "
        f"software renderer: apt-get install {GL_PACKAGES['egl']} (or OSMesa: apt-get install "
        f"{GL_PACKAGES['osmesa']}); or set MUJOCO_GL to a backend that works on this machine"
    )


def _pyopengl_platform() -> str | None:
    """The backend PyOpenGL is already bound to in this process, if it is."""
    platform = sys.modules.get("OpenGL.platform")
    if platform is None:
        return None
    kind = type(getattr(platform, "PLATFORM", None)).__name__.lower()
    for name, tag in (("egl", "egl"), ("osmesa", "osmesa"), ("glfw", "glx")):
        if tag in kind:
            return name
    return None


def _backend_env(name: str) -> dict[str, str]:
    env = dict(os.environ, MUJOCO_GL=name)
    if name in ("egl", "osmesa"):
        env["PYOPENGL_PLATFORM"] = name
    else:
        env.pop("PYOPENGL_PLATFORM", None)
    return env


def _probe(name: str) -> str | None:
    """None if backend ``name`` makes a GL context in a fresh interpreter, else what went wrong."""
    try:
        done = subprocess.run(
            [sys.executable, "-c", _PROBE],
            env=_backend_env(name),
            capture_output=True,
            text=True,
            timeout=120,
            check=False,
        )
    except (OSError, subprocess.TimeoutExpired) as err:
        return f"{type(err).__name__}: {err}"
    if done.returncode == 0 and done.stdout.strip().endswith("ok"):
        return None
    tail = (done.stderr or done.stdout).strip().splitlines()
    return tail[-1] if tail else f"exit status {done.returncode}"


def _activate(name: str) -> None:
    platform = os.environ.get("PYOPENGL_PLATFORM")
    if name in ("egl", "osmesa") and platform and platform.lower() != name:
        raise RenderError(
            f"PYOPENGL_PLATFORM={platform!r} conflicts with MUJOCO_GL={name!r}; unset PYOPENGL_PLATFORM"
        )
    os.environ.update(
        {k: v for k, v in _backend_env(name).items() if k in ("MUJOCO_GL", "PYOPENGL_PLATFORM")}
    )
    import mujoco

    cls = importlib.import_module(f"mujoco.{name}").GLContext
    # mujoco.Renderer looks the context class up in this module on every construction.
    for module_name in ("mujoco.rendering.classic.gl_context", "mujoco.gl_context"):
        module = sys.modules.get(module_name)
        if module is not None:
            module.GLContext = cls
    mujoco.GLContext = cls
    ctx = cls(16, 16)
    try:
        ctx.make_current()
    finally:
        ctx.free()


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


def _check_positive(value: Any, name: str) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float | np.number | Fraction):
        raise ValueError(f"{name}: expected a number > 0, got {value!r}")
    value = float(value)
    if not (math.isfinite(value) and value > 0):
        raise ValueError(f"{name}: must be a finite number > 0, got {value!r}")
    return value


def _check_name(name: str) -> str:
    if not isinstance(name, str) or not name or any(c in name for c in '/\\:*?"<>|\0') or name[0] == ".":
        raise ValueError(f"name: {name!r} must be a plain file name (it names the output files)")
    return name


def _check_rollout(rollout: Any, scenario: Scenario, what: str) -> Rollout:
    if not isinstance(rollout, Rollout):
        raise ValueError(f"{what}: expected a Rollout, got {type(rollout).__name__}")
    if rollout.num_robots != scenario.num_robots:
        raise ValueError(
            f"{what}: has {rollout.num_robots} robots, the scenario {scenario.name!r} {scenario.num_robots}"
        )
    if len(rollout.t) == 0:
        raise ValueError(f"{what}: has no samples")
    if len(rollout.t) > 1 and not np.all(np.diff(rollout.t) > 0):
        raise ValueError(f"{what}: t must be strictly increasing")
    return rollout


def _camera_names(model: mujoco.MjModel) -> list[str]:
    import mujoco

    names = [mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_CAMERA, i) for i in range(model.ncam)]
    return [n for n in names if n and n not in CAMERAS]


# --------------------------------------------------------------------------- the world


def build_render_world(scenario: Scenario, *, ghosts: bool = False, size: tuple[int, int] = (640, 480),
                       quality: str = "draft") -> mujoco.MjSpec:  # fmt: skip
    """The scenario's world for rendering: its N cars, plus N translucent ghost cars if ``ghosts``.

    Ghost car ``N + i`` has robot ``i``'s colour at 30 % opacity (tyres and metal too). The
    offscreen buffer is enlarged to ``size`` if the scene's is smaller, and multisampling is set
    from the ``quality`` preset.
    """
    from carform_mj import physics, world

    params = physics.vehicle_params(scenario)
    n = len(params)
    copies = 2 if ghosts else 1
    spec = world.build_world(params * copies, np.concatenate([scenario.poses] * copies))
    for i in range(n, n * copies):
        colour = world.PALETTE[(i - n) % len(world.PALETTE)]
        for material in ("paint", "metal", "tyre", "marker"):
            mat = spec.material(f"car{i}/{material}")
            rgba = list(mat.rgba)
            if material == "paint":
                rgba[:3] = colour
            rgba[3] = 0.3
            mat.rgba = rgba
    glob = spec.visual.global_
    glob.offwidth = max(glob.offwidth, size[0])
    glob.offheight = max(glob.offheight, size[1])
    spec.visual.quality.offsamples = QUALITIES[quality].msaa
    # A directional light's shadow map spans ±shadowclip·extent around the light's axis; over the
    # whole 160 m field its 4096² texels (3 cm) give shadow acne on the floor under llvmpipe. The
    # renderer moves the light's axis onto the group each frame, so a ±SHADOW_HALF_WIDTH box suffices.
    spec.visual.map.shadowclip = SHADOW_HALF_WIDTH / spec.stat.extent
    return spec


@dataclass
class _Track:
    """One rollout resampled for rendering: every array is indexed by the rollout's samples."""

    t: np.ndarray  # (T,)
    pose: np.ndarray  # (T, N, 4), θ and β unwrapped
    alpha: np.ndarray  # (T, N, 2)
    alpha_ref: np.ndarray  # (T, N, 2)
    ref: np.ndarray  # (T, 2)
    steer_state: np.ndarray  # (T, N)
    steer_limit: np.ndarray  # (N,)
    knuckles: np.ndarray  # (T, N, S)
    wheel_angle: np.ndarray  # (T, N, W) rolling angle [rad]

    @classmethod
    def of(cls, rollout: Rollout, index: Any, n: int) -> _Track:
        from carform_mj import kinematics

        pose = np.array(rollout.pose, dtype=np.float64)
        pose[..., 2:] = np.unwrap(pose[..., 2:], axis=0)
        l1, l3, radius = index.l1[:n], index.l3[:n], index.wheel_radius[:n]
        beta = pose[..., 3]
        if index.model == "tricycle":
            knuckles = beta[..., None]
        else:
            knuckles = kinematics.ackermann_angles(beta, l1, l3)
        # Each wheel's rolling angle: the distance its centre moved along its heading, over r.
        xy = index.wheel_xy[:n]  # (N, W, 2) chassis frame
        c, s = np.cos(pose[..., 2])[..., None], np.sin(pose[..., 2])[..., None]
        cx = pose[..., 0:1] + c * xy[..., 0] - s * xy[..., 1]  # (T, N, W)
        cy = pose[..., 1:2] + s * xy[..., 0] + c * xy[..., 1]
        steer = index.wheel_steer
        delta = np.where(steer >= 0, knuckles[..., np.maximum(steer, 0)], 0.0)
        heading = pose[..., 2:3] + delta
        step = np.zeros_like(cx)
        mid = 0.5 * (heading[1:] + heading[:-1])
        step[1:] = np.diff(cx, axis=0) * np.cos(mid) + np.diff(cy, axis=0) * np.sin(mid)
        wheel_angle = np.cumsum(step, axis=0) / radius[:, None]
        return cls(
            t=np.asarray(rollout.t, dtype=np.float64),
            pose=pose,
            alpha=np.asarray(rollout.alpha, dtype=np.float64),
            alpha_ref=np.asarray(rollout.alpha_ref, dtype=np.float64),
            ref=np.asarray(rollout.ref, dtype=np.float64),
            steer_state=np.asarray(rollout.steer_state, dtype=np.float64),
            steer_limit=np.asarray(rollout.steer_limit, dtype=np.float64),
            knuckles=knuckles,
            wheel_angle=wheel_angle,
        )

    def weights(self, t: float | np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Sample index i and weight w of ``(1 − w)·x[i] + w·x[i+1]`` at ``t`` (clamped to the ends)."""
        t = np.asarray(t, dtype=np.float64)
        if len(self.t) == 1:
            return np.zeros(t.shape, dtype=np.int64), np.zeros(t.shape)
        i = np.clip(np.searchsorted(self.t, t, side="right") - 1, 0, len(self.t) - 2)
        w = np.clip((t - self.t[i]) / (self.t[i + 1] - self.t[i]), 0.0, 1.0)
        return i, w

    @staticmethod
    def weights_of(times: np.ndarray, t: float) -> tuple[int, float]:
        """:meth:`weights` for one instant on the sample times ``times``."""
        if len(times) == 1:
            return 0, 0.0
        i = min(max(int(np.searchsorted(times, t, side="right")) - 1, 0), len(times) - 2)
        return i, min(max((t - times[i]) / (times[i + 1] - times[i]), 0.0), 1.0)

    def at(self, name: str, t: float | np.ndarray) -> np.ndarray:
        """Array ``name`` interpolated linearly at ``t`` (a scalar or an array of times)."""
        x = getattr(self, name)
        i, w = self.weights(t)
        if len(self.t) == 1:
            return x[i]
        w = w.reshape(w.shape + (1,) * (x.ndim - 1))
        return (1.0 - w) * x[i] + w * x[i + 1]


# --------------------------------------------------------------------------- overlays


class _Geoms:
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

    def begin(self, scene: mujoco.MjvScene) -> _Geoms:
        if scene is not self.scene or scene.ngeom != self._first:
            self.scene, self._first, self._ready = scene, scene.ngeom, 0
        self._k, self._max = scene.ngeom, scene.maxgeom
        return self

    def end(self) -> None:
        self.scene.ngeom = self._k

    def line(self, p0: np.ndarray, p1: np.ndarray, rgba: np.ndarray, width: float) -> None:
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
class _OverlayPlan:
    """What the overlays draw, fixed for a whole video.

    Every overlay geom is opaque except the few desired-α ghosts: MuJoCo depth-sorts transparent
    geoms and draws them twice, which on llvmpipe cost ~50 µs each against ~8 µs for an opaque
    line. Trails therefore fade by blending their colour into the floor's, not by alpha; the paths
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
    def make(
        cls, track: _Track, ghost: _Track | None, graph: Any, height: float, frame_h: int
    ) -> _OverlayPlan:
        from carform_mj import world

        n = track.alpha.shape[1]
        colors = np.array([world.PALETTE[i % len(world.PALETTE)] for i in range(n)])
        tol = cls.PATH_TOLERANCE

        def paths(tr: _Track) -> list[_Path]:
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


def _draw_trail(geoms: _Geoms, path: _Path, t: float, start: np.ndarray, head: np.ndarray,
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


def _draw_overlays(geoms: _Geoms, plan: _OverlayPlan, t: float, state: dict[str, np.ndarray]) -> None:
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
            i, w = _Track.weights_of(plan.ref_t, when)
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
    i, w = _Track.weights_of(plan.alpha_t, t_tail)
    for trails, fade, xy, current in (
        (plan.ghost_trails, plan.ghost_fade, plan.ghost_alpha, state.get("ghost_alpha")),
        (plan.trails, plan.fade, plan.alpha, state["alpha"]),
    ):
        if trails is None or current is None:
            continue
        j = min(i + 1, len(xy) - 1)
        tail = (1.0 - w) * xy[i] + w * xy[j]
        for r in range(n):
            start = np.array([tail[r, 0], tail[r, 1], _OverlayPlan.TRAIL_Z])
            head = np.array([current[r, 0], current[r, 1], _OverlayPlan.TRAIL_Z])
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


class _TextBox:
    """The text box drawn onto the frame pixels with Pillow's built-in font.

    Each glyph is rasterized once (per font size) and cached as a coverage mask; a frame's text is
    then a few small numpy blends, ~0.2 ms, instead of a FreeType layout per frame.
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


# --------------------------------------------------------------------------- cameras


class _TopCamera:
    """Top-down orthographic free camera following the group's bounding box, smoothed in video time.

    The centre eases towards the box's centre (time constant ``tau_center``); the visible height
    eases towards what the box needs (``tau_zoom``) but never drops below what keeps every point in
    view around the current (lagging) centre, so nothing leaves the frame.
    """

    MARGIN = 4.0  # [m] around the points
    MIN_HALF_HEIGHT = 8.0  # [m]

    def __init__(self, aspect: float, tau_center: float = 0.6, tau_zoom: float = 1.2) -> None:
        import mujoco

        self.cam = mujoco.MjvCamera()
        self.cam.type = mujoco.mjtCamera.mjCAMERA_FREE
        self.cam.orthographic = 1
        self.cam.azimuth, self.cam.elevation, self.cam.distance = 90.0, -90.0, 150.0
        self.aspect = aspect
        self.tau_center, self.tau_zoom = tau_center, tau_zoom
        self.center: np.ndarray | None = None
        self.half = 0.0

    def _half_needed(self, points: np.ndarray, center: np.ndarray) -> float:
        dx, dy = np.abs(points - center).max(axis=0) + self.MARGIN
        return max(dy, dx / self.aspect, self.MIN_HALF_HEIGHT)

    def update(self, model: mujoco.MjModel, points: np.ndarray, dt_video: float | None) -> Any:
        points = points[np.isfinite(points).all(axis=1)]
        lo, hi = points.min(axis=0), points.max(axis=0)
        target = 0.5 * (lo + hi)
        if self.center is None or dt_video is None:
            self.center = target
            self.half = self._half_needed(points, target)
        else:
            a_c = 1.0 - math.exp(-dt_video / self.tau_center)
            a_z = 1.0 - math.exp(-dt_video / self.tau_zoom)
            self.center = self.center + a_c * (target - self.center)
            self.half += a_z * (self._half_needed(points, target) - self.half)
            self.half = max(self.half, self._half_needed(points, self.center))
        self.cam.lookat[:] = (self.center[0], self.center[1], 0.0)
        # An orthographic free camera shows vis.global.fovy metres top to bottom.
        model.vis.global_.fovy = 2.0 * self.half
        return self.cam


class _ChaseCamera:
    """Perspective free camera behind one robot, looking along its (smoothed) heading."""

    def __init__(self, l3: float, tau: float = 0.4, fovy: float = 45.0) -> None:
        import mujoco

        self.cam = mujoco.MjvCamera()
        self.cam.type = mujoco.mjtCamera.mjCAMERA_FREE
        self.cam.elevation = -22.0
        self.cam.distance = 3.0 * l3 + 10.0
        self.l3, self.tau, self.fovy = l3, tau, fovy
        self.heading: float | None = None

    def update(self, model: mujoco.MjModel, pose: np.ndarray, dt_video: float | None) -> Any:
        x, y, theta = pose[0], pose[1], pose[2]  # θ unwrapped
        if self.heading is None or dt_video is None:
            self.heading = theta
        else:
            self.heading += (1.0 - math.exp(-dt_video / self.tau)) * (theta - self.heading)
        c, s = math.cos(theta), math.sin(theta)
        self.cam.lookat[:] = (x + 0.5 * self.l3 * c, y + 0.5 * self.l3 * s, 0.8)
        self.cam.azimuth = math.degrees(self.heading)
        model.vis.global_.fovy = self.fovy
        return self.cam


# --------------------------------------------------------------------------- the renderer


class RolloutRenderer:
    """Renders a rollout (and optionally a ghost rollout) of one scenario at any simulated instant.

    Holds the world (2N cars with a ghost), a :class:`mujoco.Renderer`, the resampled rollouts and
    the camera state. :meth:`render` poses the cars at ``t``, places the camera (the ``top`` and
    ``chase`` cameras are smoothed over video time, so call it with increasing ``t`` for a video;
    a first call, or a step back in time, starts the camera afresh), adds the overlays, renders
    and draws the text box. Use it as a context manager or call :meth:`close`.

    Args:
        scenario: builds the world (the cars' geometry) and gives the formation graph.
        rollout: the recorded run to show.
        size: ``(width, height)`` [px], even.
        camera: ``"top"``, ``"chase"`` or a fixed camera of the scene (``"oblique"``).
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
        self.speed = _check_positive(speed, "speed")
        if quality not in QUALITIES:
            raise ValueError(f"quality: {quality!r} is not a preset; use one of {', '.join(QUALITIES)}")
        _check_rollout(rollout, scenario, "rollout")
        if ghost is not None:
            _check_rollout(ghost, scenario, "ghost")
        n = scenario.num_robots
        if camera == "chase" and (
            isinstance(chase_robot, bool) or not isinstance(chase_robot, int | np.integer)
            or not 1 <= chase_robot <= n
        ):  # fmt: skip
            raise ValueError(f"chase_robot: must be a robot number 1..{n}, got {chase_robot!r}")
        if not isinstance(camera, str):
            raise ValueError(f"camera: expected a name, got {camera!r}")

        import mujoco

        from carform_mj import physics, world

        self._mj = mujoco
        self.scenario, self.rollout, self.ghost = scenario, rollout, ghost
        self.quality = QUALITIES[quality]
        spec = build_render_world(scenario, ghosts=ghost is not None, size=self.size, quality=quality)
        self.model = spec.compile()
        fixed = _camera_names(self.model)
        if camera not in CAMERAS and camera not in fixed:
            raise ValueError(
                f"camera: {camera!r} is not a camera; use one of {', '.join([*CAMERAS, *fixed])}"
            )
        ensure_gl()  # after the arguments are checked: a bad one is reported as such on any machine
        self.camera = camera
        self.data = mujoco.MjData(self.model)
        world.reset_home(self.model, self.data)
        copies = 2 if ghost is not None else 1
        self.index = world.WorldIndex.from_model(self.model, physics.vehicle_params(scenario) * copies)
        self.n = n
        self._qpos = self._addresses(self.model, copies)
        self.track = _Track.of(rollout, self.index, n)
        self.ghost_track = None if ghost is None else _Track.of(ghost, self.index, n)

        w, h = self.size
        radius = float(self.index.wheel_radius[0])
        self._plan = (
            _OverlayPlan.make(self.track, self.ghost_track, scenario.graph, radius, h) if overlays else None
        )
        self._budget = 20000 if overlays else 0  # overlay geoms at most (maxgeom); more are dropped
        self._text = (
            _TextBox(h, np.array(world.PALETTE), ghost_label if ghost is not None else None) if text else None
        )
        self._top = _TopCamera(w / h)
        self._chase = _ChaseCamera(float(self.index.l3[chase_robot - 1 if camera == "chase" else 0]))
        self._chase_robot = chase_robot - 1 if camera == "chase" else 0
        self._fixed_id = (
            mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_CAMERA, camera) if camera in fixed else -1
        )
        self._last_t: float | None = None
        self._geoms = _Geoms()
        # Shadow-casting directional lights, whose axis follows the group (build_render_world).
        directional = mujoco.mjtLightType.mjLIGHT_DIRECTIONAL
        self._suns = [
            i for i in range(self.model.nlight)
            if self.model.light_castshadow[i] and self.model.light_type[i] == directional
            and self.model.light_bodyid[i] == 0
        ] if self.quality.shadows else []  # fmt: skip
        self._sun_height = {i: float(self.model.light_pos[i, 2]) for i in self._suns}

        max_geom = self.model.ngeom + self.model.nsite + self._budget + 64
        self.renderer = mujoco.Renderer(self.model, h, w, max_geom=max_geom)
        flags = self.renderer.scene.flags
        q = self.quality
        flags[mujoco.mjtRndFlag.mjRND_SHADOW] = q.shadows
        flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = q.reflections
        flags[mujoco.mjtRndFlag.mjRND_SKYBOX] = q.skybox

    def _addresses(self, model: mujoco.MjModel, copies: int) -> dict[str, np.ndarray]:
        from carform_mj import world

        mj = self._mj
        wheels = world.WHEELS[self.index.model]
        roll = [[mj.mj_name2id(model, mj.mjtObj.mjOBJ_JOINT, f"car{i}/{w}_roll") for w in wheels]
                for i in range(self.n * copies)]  # fmt: skip
        return {
            "free": np.asarray(self.index.free_qpos),
            "z": model.qpos0[np.asarray(self.index.free_qpos) + 2].copy(),
            "steer": np.asarray(self.index.steer_qpos),
            "roll": model.jnt_qposadr[np.array(roll)],
        }

    # -- state -----------------------------------------------------------------------------------

    @property
    def t_start(self) -> float:
        return float(self.track.t[0])

    @property
    def t_end(self) -> float:
        return float(self.track.t[-1])

    def frame_times(self, fps: float) -> np.ndarray:
        """The instants of the frames of a video at ``fps`` (see :func:`frame_times`)."""
        return frame_times(self.t_start, self.t_end, _check_positive(fps, "fps"), self.speed)

    def _pose_cars(self, track: _Track, t: float, first: int) -> tuple[np.ndarray, Callable]:
        i, w = _Track.weights_of(track.t, t)
        j = min(i + 1, len(track.t) - 1)

        def lerp(x: np.ndarray) -> np.ndarray:
            return (1.0 - w) * x[i] + w * x[j]

        pose = lerp(track.pose)
        n = self.n
        qpos = self.data.qpos
        free = self._qpos["free"][first : first + n]
        qpos[free] = pose[:, 0]
        qpos[free + 1] = pose[:, 1]
        qpos[free + 2] = self._qpos["z"][first : first + n]
        qpos[free + 3] = np.cos(pose[:, 2] / 2)
        qpos[free + 4] = 0.0
        qpos[free + 5] = 0.0
        qpos[free + 6] = np.sin(pose[:, 2] / 2)
        qpos[self._qpos["steer"][first : first + n]] = lerp(track.knuckles)
        qpos[self._qpos["roll"][first : first + n]] = lerp(track.wheel_angle)
        return pose, lerp

    def pose(self, t: float) -> dict[str, np.ndarray]:
        """Pose every car at simulated time ``t`` (``data.qpos``, then kinematics) and return the
        interpolated state: ``pose`` (N, 4, θ unwrapped), ``alpha``, ``alpha_ref``, ``ref``,
        ``steer_state``, and ``ghost_pose``/``ghost_alpha`` with a ghost."""
        tr = self.track
        pose, lerp = self._pose_cars(tr, t, 0)
        state = {
            "pose": pose,
            "alpha": lerp(tr.alpha),
            "alpha_ref": lerp(tr.alpha_ref),
            "ref": lerp(tr.ref),
            "steer_state": lerp(tr.steer_state),
        }
        if self.ghost_track is not None:
            state["ghost_pose"], lerp = self._pose_cars(self.ghost_track, t, self.n)
            state["ghost_alpha"] = lerp(self.ghost_track.alpha)
        self._mj.mj_kinematics(self.model, self.data)
        self._mj.mj_camlight(self.model, self.data)
        return state

    def _camera(self, state: dict[str, np.ndarray], t: float) -> Any:
        dt_video = None
        if self._last_t is not None and t >= self._last_t:
            dt_video = (t - self._last_t) / self.speed
        self._last_t = t
        if self.camera == "top":
            pose = state["pose"]
            pts = [pose[:, :2], state["alpha"], state["alpha_ref"], state["ref"][None]]
            if "ghost_pose" in state:
                pts += [state["ghost_pose"][:, :2], state["ghost_alpha"]]
            cam = self._top.update(self.model, np.concatenate(pts), dt_video)
            self._aim_lights(self._top.center)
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
        model = self.model
        for i in self._suns:
            d = model.light_dir[i] / np.linalg.norm(model.light_dir[i])
            h = self._sun_height[i]
            if d[2] >= -1e-6:  # a light that does not point down: leave it
                continue
            model.light_pos[i] = (point[0] + d[0] * h / d[2], point[1] + d[1] * h / d[2], h)
        self._mj.mj_camlight(model, self.data)

    # -- frames ----------------------------------------------------------------------------------

    def render(self, t: float) -> np.ndarray:
        """The frame at simulated time ``t``: ``(height, width, 3)`` uint8 RGB."""
        state = self.pose(t)
        cam = self._camera(state, t)
        self.renderer.update_scene(self.data, cam)
        if self._plan is not None:
            geoms = self._geoms.begin(self.renderer.scene)
            _draw_overlays(geoms, self._plan, t, state)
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

    def gl_camera(self) -> Any:
        """The OpenGL camera of the last render (the average of the scene's two eyes)."""
        cams = self.renderer.scene.camera
        return self._mj.mjv_averageCamera(cams[0], cams[1])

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
    fps = _check_positive(fps, "fps")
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
    fps = _check_positive(fps, "fps")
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
    sink = _GifSink(_check_positive(fps, "fps"))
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
    name = _check_name(scenario.name if name is None else name)
    fps = _check_positive(fps, "fps")
    duration = float(rollout.t[-1] - rollout.t[0]) if isinstance(rollout, Rollout) and len(rollout.t) else 0.0
    speed = default_speed(duration) if speed is None else _check_positive(speed, "speed")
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
        ValueError: if the folder does not hold a run.
    """
    import json

    from carform_mj import scenario as scenario_mod

    run_dir = Path(run_dir)
    missing = [f for f in ("rollout.npz", "metrics.json") if not (run_dir / f).is_file()]
    if missing:
        raise ValueError(f"{run_dir}: not a carform run folder (no {' or '.join(missing)})")
    try:
        table = json.loads((run_dir / "metrics.json").read_text(encoding="utf-8"))["scenario_table"]
    except (json.JSONDecodeError, KeyError, TypeError, UnicodeDecodeError) as err:
        raise ValueError(f"{run_dir / 'metrics.json'}: no readable scenario_table ({err})") from None
    return scenario_mod.from_table(table), Rollout.load(run_dir / "rollout.npz")


# --------------------------------------------------------------------------- interactive viewer


def view(
    scenario: Scenario,
    rollout: Rollout | None = None,
    *,
    backend: str = "physics",
    speed: float = 1.0,
    ghost: Rollout | None = None,
    loop: bool = True,
) -> None:
    """Replay a rollout in MuJoCo's interactive viewer with the same overlays (``viewer.user_scn``).

    Without ``rollout`` the scenario is simulated first on ``backend`` (physics by default) and then
    replayed in real time × ``speed``, looping (``loop``) until the window is closed. The viewer
    only shows the record: its own pause and reset do not change the simulation.

    Raises:
        RenderError: without a display (:func:`check_display`).
    """
    check_display()
    speed = _check_positive(speed, "speed")
    if rollout is None:
        from carform_mj import runner

        rollout = runner.simulate(scenario, backend)
    import mujoco.viewer

    rr = _ViewerScene(scenario, rollout, ghost=ghost)
    overlay = _Geoms()
    t0, t1 = rr.t_start, rr.t_end
    with mujoco.viewer.launch_passive(rr.model, rr.data) as handle:
        handle.cam.lookat[:] = (*np.nanmean(rollout.alpha[0], axis=0), 0.0)
        handle.cam.distance = 120.0
        handle.cam.elevation = -60.0
        start = time.monotonic()
        while handle.is_running():
            t = t0 + (time.monotonic() - start) * speed
            if t > t1:
                if not loop:
                    t = t1
                else:
                    start, t = time.monotonic(), t0
            with handle.lock():
                state = rr.pose(t)
                scene = handle.user_scn
                scene.ngeom = 0
                geoms = overlay.begin(scene)
                _draw_overlays(geoms, rr.plan, t, state)
                geoms.end()
                err = np.linalg.norm(state["alpha"] - state["alpha_ref"], axis=-1).mean()
                sat = np.flatnonzero(np.abs(state["steer_state"]) > rr.track.steer_limit)
                names = " ".join(f"R{i + 1}" for i in sat) or "none"
                handle.set_texts((None, None, "t\nmean error\nsaturated", f"{t:.2f} s\n{err:.3f} m\n{names}"))
            handle.sync()
            time.sleep(1 / 60)


class _ViewerScene(RolloutRenderer):
    """A :class:`RolloutRenderer` without its own offscreen renderer (the viewer draws)."""

    def __init__(self, scenario: Scenario, rollout: Rollout, *, ghost: Rollout | None) -> None:
        import mujoco

        from carform_mj import physics, world

        _check_rollout(rollout, scenario, "rollout")
        self._mj = mujoco
        self.renderer = None
        self.speed = 1.0
        self.model = build_render_world(scenario, ghosts=ghost is not None).compile()
        self.data = mujoco.MjData(self.model)
        world.reset_home(self.model, self.data)
        copies = 2 if ghost is not None else 1
        self.index = world.WorldIndex.from_model(self.model, physics.vehicle_params(scenario) * copies)
        self.n = scenario.num_robots
        self._qpos = self._addresses(self.model, copies)
        self.track = _Track.of(rollout, self.index, self.n)
        self.ghost_track = None if ghost is None else _Track.of(ghost, self.index, self.n)
        self.plan = _OverlayPlan.make(self.track, self.ghost_track, scenario.graph,
                                      float(self.index.wheel_radius[0]), 720)  # fmt: skip
