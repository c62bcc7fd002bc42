"""The world a rollout is shown in, and the rollout posed in it at any simulated instant.

Rendering never steps physics. :class:`RolloutScene` builds the scenario's MuJoCo world
(:func:`build_render_world`: the N cars, plus N translucent ghost cars for a second rollout) and,
for any instant ``t``, sets the cars' ``qpos`` from the recorded pose -- x, y, θ, the steering
joints from β, the wheel spin integrated from the distance each wheel centre travelled -- then runs
``mj_kinematics`` and ``mj_camlight``. Between recorded samples the state is interpolated linearly
(angles unwrapped first, :class:`Track`). The offscreen renderer (:mod:`.video`) and the
interactive viewer (:mod:`.viewer`) both draw such a scene.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from carform_mj.rollout import Rollout

if TYPE_CHECKING:  # mujoco is imported only once a GL backend is chosen (gl.ensure_gl)
    import mujoco

    from carform_mj.scenario import Scenario
    from carform_mj.world import WorldIndex

__all__ = [
    "GHOST_OPACITY",
    "QUALITIES",
    "SHADOW_HALF_WIDTH",
    "Quality",
    "RolloutScene",
    "Track",
    "assemble_render_world",
    "build_render_world",
]

FLOOR = "floor"  # the arena's floor geom (models/arena.xml), drawn infinite in the render world
SHADOW_HALF_WIDTH = 18.0  # [m] half-width of the shadow-casting box, centred on the group each frame
GHOST_OPACITY = 0.3  # alpha of every material of a ghost car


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


def build_render_world(scenario: Scenario, *, ghosts: bool = False, size: tuple[int, int] = (640, 480),
                       quality: str = "draft") -> mujoco.MjSpec:  # fmt: skip
    """The scenario's world for rendering: its N cars, plus N translucent ghost cars if ``ghosts``.

    Ghost car ``N + i`` has robot ``i``'s colour at :data:`GHOST_OPACITY` (tyres and metal too): the
    cars share one material per colour, role and opacity (:func:`carform_mj.world.build_world`), so
    a world of a thousand cars, ghosts included, stays within the renderer's material limit. The
    offscreen buffer is enlarged to ``size`` if the scene's is smaller, multisampling is set from
    the ``quality`` preset, and the floor is drawn infinite (its size sets nothing else: a plane
    is infinite for contacts), so that the floor is behind the cars wherever the camera frames them.

    Args:
        scenario: gives the cars (geometry, start poses).
        ghosts: add the second, translucent set of N cars (bodies ``car{N}`` .. ``car{2N-1}``).
        size: ``(width, height)`` [px] the offscreen buffer must hold at least.
        quality: a key of :data:`QUALITIES`.

    Returns:
        The uncompiled :class:`mujoco.MjSpec`.
    """
    return assemble_render_world(scenario, ghosts=ghosts, size=size, quality=quality)[0]


def assemble_render_world(scenario: Scenario, *, ghosts: bool = False, size: tuple[int, int] = (640, 480),
                          quality: str = "draft") -> tuple[mujoco.MjSpec, mujoco.MjModel]:  # fmt: skip
    """:func:`build_render_world` and its compiled model, compiled once
    (:func:`carform_mj.world.assemble`; the visual settings are written into both)."""
    import mujoco

    from carform_mj import world

    params = world.vehicles(scenario)
    n = len(params)
    copies = 2 if ghosts else 1
    colours = np.tile(np.arange(n) % len(world.PALETTE), copies)
    opacity = np.repeat([1.0, GHOST_OPACITY][:copies], n)
    spec, model = world.assemble(params * copies, np.concatenate([scenario.poses] * copies), colours=colours,
                                 opacity=opacity)  # fmt: skip
    for vis in (spec.visual, model.vis):
        glob = vis.global_
        glob.offwidth = max(glob.offwidth, size[0])
        glob.offheight = max(glob.offheight, size[1])
        vis.quality.offsamples = QUALITIES[quality].msaa
        # A directional light's shadow map spans ±shadowclip·extent around the light's axis; over
        # the whole 160 m field its 4096² texels (3 cm) give shadow acne on the floor under
        # llvmpipe. The renderer moves the light's axis onto the group each frame, so a
        # ±SHADOW_HALF_WIDTH box suffices.
        vis.map.shadowclip = SHADOW_HALF_WIDTH / spec.stat.extent
    # The arena's floor is a 160 m square (a plane, infinite for contacts: its size only sets what
    # is drawn); a group of hundreds of cars, or one that marches away, is framed beyond it, over
    # black. Drawn infinite here, in the render world only (it is never stepped), the floor fills
    # every frame; the physics worlds keep models/arena.xml as it is.
    floor = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, FLOOR)
    if floor >= 0 and model.geom_type[floor] == mujoco.mjtGeom.mjGEOM_PLANE:
        model.geom_size[floor, :2] = 0.0
        spec.geom(FLOOR).size[:2] = 0.0
    return spec, model


@dataclass
class Track:
    """One rollout prepared for rendering: every array is indexed by the rollout's samples.

    Headings and turning angles are unwrapped (a turn through ±π interpolates through it), and the
    steering knuckles and wheel roll angles that MuJoCo's joints need are derived from the pose.
    """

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
    def of(cls, rollout: Rollout, index: WorldIndex, n: int) -> Track:
        """The track of ``rollout`` for the cars ``0..n-1`` of the world that ``index`` describes.

        Args:
            rollout: the recorded run (``T`` samples of ``N = n`` robots).
            index: the world's :class:`~carform_mj.world.WorldIndex` (car geometry, wheels).
            n: the number of robots of the rollout (the world may hold 2n cars, with ghosts).
        """
        from carform_mj import carmodel

        pose = np.array(rollout.pose, dtype=np.float64)
        pose[..., 2:] = np.unwrap(pose[..., 2:], axis=0)
        l1, l3, radius = index.l1[:n], index.l3[:n], index.wheel_radius[:n]
        beta = pose[..., 3]
        if index.model == "tricycle":
            knuckles = beta[..., None]
        else:
            knuckles = carmodel.ackermann_angles(beta, l1, l3)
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


class RolloutScene:
    """A rollout (and optionally a ghost rollout) of one scenario, posed in its world on demand.

    Holds the compiled world (2N cars with a ghost), its ``MjData``, the world index and the
    resampled rollouts. :meth:`pose` sets every car at a simulated instant and returns the
    interpolated state that the cameras and overlays follow. Nothing here draws: see
    :class:`~carform_mj.render.video.RolloutRenderer` and :func:`~carform_mj.render.viewer.view`.

    Args:
        scenario: builds the world (the cars' geometry).
        rollout: the recorded run to show.
        ghost: a second rollout of the same scenario, posed on the second set of cars.
        size: ``(width, height)`` [px] the offscreen buffer must hold (:func:`build_render_world`).
        quality: ``"draft"`` or ``"high"`` (:data:`QUALITIES`).

    Raises:
        ValueError: naming a bad ``quality``, ``rollout`` or ``ghost``.
    """

    def __init__(
        self,
        scenario: Scenario,
        rollout: Rollout,
        *,
        ghost: Rollout | None = None,
        size: tuple[int, int] = (640, 480),
        quality: str = "draft",
    ) -> None:
        if quality not in QUALITIES:
            raise ValueError(f"quality: {quality!r} is not a preset; use one of {', '.join(QUALITIES)}")
        _check_rollout(rollout, scenario, "rollout")
        if ghost is not None:
            _check_rollout(ghost, scenario, "ghost")

        import mujoco

        from carform_mj import world

        self._mj = mujoco
        self.scenario, self.rollout, self.ghost = scenario, rollout, ghost
        self.quality = QUALITIES[quality]
        self.model = assemble_render_world(scenario, ghosts=ghost is not None, size=size, quality=quality)[1]
        self.data = mujoco.MjData(self.model)
        world.reset_home(self.model, self.data)
        copies = 2 if ghost is not None else 1
        self.index = world.WorldIndex.from_model(self.model, world.vehicles(scenario) * copies)
        self.n = scenario.num_robots
        self._qpos = self._addresses(self.model, copies)
        self.track = Track.of(rollout, self.index, self.n)
        self.ghost_track = None if ghost is None else Track.of(ghost, self.index, self.n)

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

    @property
    def t_start(self) -> float:
        """The first recorded instant [s]."""
        return float(self.track.t[0])

    @property
    def t_end(self) -> float:
        """The last recorded instant [s]."""
        return float(self.track.t[-1])

    def _pose_cars(self, track: Track, t: float, first: int) -> tuple[np.ndarray, Callable]:
        i, w = Track.weights_of(track.t, t)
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
