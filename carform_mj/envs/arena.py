"""``CarformArena``: the project's scene (``models/arena.xml``) as a composer arena.

The floor, sky, lights, cameras and physics options are those of the scene file; the floor is
resized to the scenario, and optional markers show the marching reference: fixed small sites
along m(t) and a mocap body ``reference`` that the marching task moves to m(t) every control step.
Sites never collide and a mocap body without geoms has no dynamics, so the markers change nothing
in the simulation (tested).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from dm_control import composer, mjcf
from numpy.typing import ArrayLike

from carform_mj import world

MIN_HALF_SIZE = 40.0  # [m] smallest floor half-width
MARKER_RGBA = (0.95, 0.8, 0.1, 0.8)
REFERENCE_RGBA = (0.95, 0.2, 0.1, 0.9)


class CarformArena(composer.Arena):
    """The scene with a square floor of half-width ``half_size`` [m] centred at ``center``.

    Args (of the constructor, through ``_build``):
        half_size: floor half-width [m] (the scene file's is 80 m).
        center: floor centre (x, y) [m].
        markers: ``(K, 2)`` points [m] to mark with small sites (``marker_000`` ...), e.g. m(t)
            sampled along the trajectory; ``None`` for none.
        reference: whether to add the mocap body ``reference`` (a sphere site) to show m(t).
        name: the arena's model name.
    """

    def _build(
        self,
        *,
        half_size: float = 80.0,
        center: ArrayLike = (0.0, 0.0),
        markers: ArrayLike | None = None,
        reference: bool = False,
        name: str = "carform",
    ) -> None:
        super()._build(name=name, xml_path=str(world.SCENE_XML))
        root = self._mjcf_root
        cx, cy = (float(c) for c in np.asarray(center, dtype=np.float64))
        half = float(half_size)
        floor = root.find("geom", "floor")
        floor.size = [half, half, 0.05]
        floor.pos = [cx, cy, 0.0]
        root.statistic.center = [cx, cy, 0.0]
        root.statistic.extent = half
        # The orthographic top camera shows the floor's height (fovy is the visible height in m).
        top = root.find("camera", "top")
        top.pos = [cx, cy, 100.0]
        top.fovy = min(2 * half, 180.0)
        self._markers = []
        if markers is not None:
            for k, (x, y) in enumerate(np.asarray(markers, dtype=np.float64).reshape(-1, 2)):
                self._markers.append(
                    root.worldbody.add(
                        "site",
                        name=f"marker_{k:03d}",
                        type="sphere",
                        size=[0.25],
                        pos=[x, y, 0.05],
                        rgba=list(MARKER_RGBA),
                        group=2,
                    )
                )
        self._reference = None
        self._mocap: tuple[Any, int] = (None, -1)  # (MjData, the reference's mocap row in it)
        if reference:
            body = root.worldbody.add("body", name="reference", mocap=True, pos=[cx, cy, 0.05])
            body.add("site", name="reference", type="sphere", size=[0.6], rgba=list(REFERENCE_RGBA), group=2)
            self._reference = body
        self._half_size = half

    @property
    def half_size(self) -> float:
        return self._half_size

    @property
    def markers(self) -> list:
        return self._markers

    @property
    def reference_body(self) -> mjcf.Element | None:
        """The mocap body showing m(t), or ``None``."""
        return self._reference

    def set_reference(self, physics: mjcf.Physics, m: ArrayLike) -> None:
        """Move the reference marker to ``m`` (x, y) [m]; a no-op without one."""
        if self._reference is None:
            return
        data = physics.data.ptr
        if self._mocap[0] is not data:  # resolved once per MjData: bind() costs more than the write
            body = physics.model.ptr.body(self._reference.full_identifier)
            self._mocap = (data, int(body.mocapid[0]))
        row = data.mocap_pos[self._mocap[1]]
        row[0], row[1], row[2] = m[0], m[1], 0.05


def half_size_for(points: ArrayLike, center: ArrayLike, margin: float = 20.0) -> float:
    """Floor half-width [m] that holds ``points`` ``(..., 2)`` around ``center`` with ``margin``."""
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 2) - np.asarray(center, dtype=np.float64)
    reach = float(np.abs(pts).max()) if pts.size else 0.0
    return max(MIN_HALF_SIZE, 5.0 * math.ceil((reach + margin) / 5.0))
