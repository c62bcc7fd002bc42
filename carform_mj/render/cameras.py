"""Cameras of a rendered rollout: a following top-down view, a chase view, and the scene's own.

``top`` and ``chase`` are MuJoCo free cameras moved every frame and smoothed over video time
(so they look the same at any playback speed); any fixed camera of ``models/arena.xml``
(``oblique``) is accepted too (:func:`fixed_cameras`).
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:  # mujoco is imported only once a GL backend is chosen (gl.ensure_gl)
    import mujoco

__all__ = ["CAMERAS", "ChaseCamera", "TopCamera", "fixed_cameras", "ortho_scale", "set_ortho_height"]

CAMERAS = ("top", "chase")
"""Cameras of our own; any fixed camera of ``models/arena.xml`` (``oblique``) is accepted too."""


def fixed_cameras(model: mujoco.MjModel) -> list[str]:
    """Names of the fixed cameras of ``model`` that can be rendered from (those not shadowed by
    :data:`CAMERAS`), in model order."""
    import mujoco

    names = [mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_CAMERA, i) for i in range(model.ncam)]
    return [n for n in names if n and n not in CAMERAS]


def ortho_scale(model: mujoco.MjModel, cam: mujoco.MjvCamera) -> float | None:
    """How this MuJoCo sizes the orthographic free camera ``cam``'s view from ``vis.global.fovy``.

    Returns ``None`` where ``fovy`` is the visible height itself [m] (MuJoCo 4.0), else the length
    ``s`` [m] with visible height ``2·s·tan(fovy/2)`` (MuJoCo ≥ 4.1: ``s`` is ``cam.distance``).
    Measured with :func:`mujoco.mjv_cameraFrustum` (``model.vis.global_.fovy`` is left as it was).
    """
    import mujoco

    zver, zhor, zclip = (np.zeros(2, dtype=np.float32) for _ in range(3))
    saved = model.vis.global_.fovy
    try:
        model.vis.global_.fovy = 60.0
        mujoco.mjv_cameraFrustum(zver, zhor, zclip, model, cam)
    finally:
        model.vis.global_.fovy = saved
    half = float(zver[0])
    if math.isclose(half, 30.0, rel_tol=1e-5):
        return None
    return half / math.tan(math.radians(30.0))


def set_ortho_height(model: mujoco.MjModel, height: float, scale: float | None) -> None:
    """Set ``model.vis.global_.fovy`` so that an orthographic free camera of :func:`ortho_scale`
    ``scale`` shows ``height`` metres top to bottom."""
    if scale is None:
        model.vis.global_.fovy = height
    else:
        model.vis.global_.fovy = 2.0 * math.degrees(math.atan(0.5 * height / scale))


class TopCamera:
    """Top-down orthographic free camera following the group's bounding box, smoothed in video time.

    The centre eases towards the box's centre (time constant ``tau_center``); the visible height
    eases towards what the box needs (``tau_zoom``) but never drops below what keeps every point in
    view around the current (lagging) centre, so nothing leaves the frame. The frame follows the
    box of the current instant, not of the whole run: a group that marches far stays as large in
    the frame as it is at rest.

    The visible height is set through ``vis.global.fovy`` as this MuJoCo reads it
    (:func:`ortho_scale`: a length up to MuJoCo 4.0, an angle at the camera's distance from 4.1).
    """

    MARGIN = 4.0  # [m] around the points
    MARGIN_SHARE = 0.05  # or this share of the points' larger span, if more (a group of hundreds)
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
        self._scale: float | None = None
        self._scale_known = False

    def _half_needed(self, points: np.ndarray, center: np.ndarray) -> float:
        margin = max(self.MARGIN, self.MARGIN_SHARE * float(np.ptp(points, axis=0).max()))
        dx, dy = np.abs(points - center).max(axis=0) + margin
        return max(dy, dx / self.aspect, self.MIN_HALF_HEIGHT)

    def update(self, model: mujoco.MjModel, points: np.ndarray, dt_video: float | None) -> mujoco.MjvCamera:
        """Follow ``points`` ((P, 2) world x, y [m]; non-finite rows ignored) after ``dt_video`` seconds
        of video (None: jump there). Sets ``model.vis.global_.fovy`` (for a visible height of
        ``2·half``) and returns the camera for ``update_scene``."""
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
        if not self._scale_known:
            self._scale, self._scale_known = ortho_scale(model, self.cam), True
        set_ortho_height(model, 2.0 * self.half, self._scale)
        return self.cam


class ChaseCamera:
    """Perspective free camera behind one robot, looking along its (smoothed) heading."""

    def __init__(self, l3: float, tau: float = 0.4, fovy: float = 45.0) -> None:
        import mujoco

        self.cam = mujoco.MjvCamera()
        self.cam.type = mujoco.mjtCamera.mjCAMERA_FREE
        self.cam.elevation = -24.0  # the frame's top edge 1.5° below the horizon: floor, no sky
        self.cam.distance = 3.0 * l3 + 10.0
        self.l3, self.tau, self.fovy = l3, tau, fovy
        self.heading: float | None = None

    def update(self, model: mujoco.MjModel, pose: np.ndarray, dt_video: float | None) -> mujoco.MjvCamera:
        """Follow the robot at ``pose`` ((4,): x, y [m], θ unwrapped, β) after ``dt_video`` seconds of
        video (None: jump there). Sets ``model.vis.global_.fovy`` and returns the camera."""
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
