"""Cameras of a rendered rollout: a following top-down view, a following oblique view, a chase view.

``top``, ``oblique`` and ``chase`` are MuJoCo free cameras moved every frame and smoothed over
video time (so they look the same at any playback speed): ``top`` and ``oblique`` frame the whole
group wherever it goes, ``chase`` follows one robot. They shadow the arena's fixed cameras of the
same names (``models/arena.xml``, which the dm-control environments use as they are); any other
fixed camera of the scene is accepted too (:func:`fixed_cameras`).
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:  # mujoco is imported only once a GL backend is chosen (gl.ensure_gl)
    import mujoco

__all__ = [
    "CAMERAS",
    "ChaseCamera",
    "ObliqueCamera",
    "TopCamera",
    "fixed_cameras",
    "ortho_scale",
    "set_ortho_height",
]

CAMERAS = ("top", "chase", "oblique")
"""Cameras of our own (they shadow the arena's fixed ``top`` and ``oblique``); any other fixed
camera of the scene is accepted too."""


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


class ObliqueCamera:
    """Perspective free camera looking down on the group from the south-west, following its box.

    It looks the way the arena's fixed ``oblique`` camera does (azimuth 63.4°, 31.5° below the
    horizon, ``fovy`` 45°: the frame's top edge 9° below the horizon, so the floor fills the frame),
    but aims at the group, centred in the picture (:meth:`center_needed`), and stands as far back
    as every point (with a margin) needs to be in view (:meth:`distance_needed`, exact for a
    pinhole camera). The centre
    and the distance are smoothed in video time as :class:`TopCamera`'s centre and zoom are, and
    the distance never drops below what keeps every point in view around the current (lagging)
    centre, so nothing leaves the frame.
    """

    AZIMUTH = 63.4  # [deg] looking north-north-east, as models/arena.xml's oblique camera
    ELEVATION = -31.5  # [deg]
    FOVY = 45.0  # [deg]
    MARGIN = 3.0  # [m] around each point (a car's half length beyond its rear axle and α)
    MARGIN_SHARE = 0.03  # or this share of the points' larger span, if more (a group of hundreds)
    MIN_DISTANCE = 20.0  # [m] from the centre: at least about 16 m of floor top to bottom there

    def __init__(self, aspect: float, tau_center: float = 0.6, tau_zoom: float = 1.2) -> None:
        import mujoco

        self.cam = mujoco.MjvCamera()
        self.cam.type = mujoco.mjtCamera.mjCAMERA_FREE
        self.cam.azimuth, self.cam.elevation = self.AZIMUTH, self.ELEVATION
        self.aspect = aspect
        self.tau_center, self.tau_zoom = tau_center, tau_zoom
        az, el = math.radians(self.AZIMUTH), math.radians(self.ELEVATION)
        self.forward = np.array([math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el)])
        self.right = np.array([math.sin(az), -math.cos(az), 0.0])
        self.up = np.cross(self.right, self.forward)
        self.tan_y = math.tan(math.radians(0.5 * self.FOVY))
        self.tan_x = self.tan_y * aspect
        self.center: np.ndarray | None = None
        self.distance = 0.0

    def distance_needed(self, points: np.ndarray, center: np.ndarray) -> float:
        """The distance [m] from ``center`` ((2,), on the floor) along the view axis at which every
        one of ``points`` ((P, 2), on the floor), widened by the margin, is in the frame."""
        margin = max(self.MARGIN, self.MARGIN_SHARE * float(np.ptp(points, axis=0).max()))
        rel = np.c_[points - center, np.zeros(len(points))]
        x, y, z = rel @ self.right, rel @ self.up, rel @ self.forward
        # A point at depth z + d is in view when |x| <= tan_x·(z + d) and |y| <= tan_y·(z + d).
        need = np.maximum((np.abs(x) + margin) / self.tan_x, (np.abs(y) + margin) / self.tan_y) - z
        return max(float(need.max()), self.MIN_DISTANCE)

    def center_needed(self, points: np.ndarray, iterations: int = 4) -> np.ndarray:
        """The point of the floor ((2,)) to aim at so that ``points`` ((P, 2)) lie centred in the
        frame at :meth:`distance_needed`: perspective draws the near side of a group larger, so the
        centre of its box is not the centre of its picture. From the box's centre, ``iterations``
        corrections, each moving the aim by the picture's offset at the aim's depth."""
        center = 0.5 * (points.min(axis=0) + points.max(axis=0))
        ground = np.array([math.cos(math.radians(self.AZIMUTH)), math.sin(math.radians(self.AZIMUTH))])
        lift = float(self.up[:2] @ ground)  # how far up the picture a step along `ground` goes
        for _ in range(iterations):
            d = self.distance_needed(points, center)
            rel = np.c_[points - center, np.zeros(len(points))]
            depth = rel @ self.forward + d
            u, v = (rel @ self.right) / depth, (rel @ self.up) / depth
            mid_u, mid_v = 0.5 * (u.min() + u.max()), 0.5 * (v.min() + v.max())
            center = center + d * (mid_u * self.right[:2] + mid_v / lift * ground)
        return center

    def update(self, model: mujoco.MjModel, points: np.ndarray, dt_video: float | None) -> mujoco.MjvCamera:
        """Follow ``points`` ((P, 2) world x, y [m]; non-finite rows ignored) after ``dt_video`` seconds
        of video (None: jump there). Sets ``model.vis.global_.fovy`` and returns the camera."""
        points = points[np.isfinite(points).all(axis=1)]
        target = self.center_needed(points)
        if self.center is None or dt_video is None:
            self.center = target
            self.distance = self.distance_needed(points, target)
        else:
            a_c = 1.0 - math.exp(-dt_video / self.tau_center)
            a_z = 1.0 - math.exp(-dt_video / self.tau_zoom)
            self.center = self.center + a_c * (target - self.center)
            self.distance += a_z * (self.distance_needed(points, target) - self.distance)
            self.distance = max(self.distance, self.distance_needed(points, self.center))
        self.cam.lookat[:] = (self.center[0], self.center[1], 0.0)
        self.cam.distance = self.distance
        model.vis.global_.fovy = self.FOVY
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
