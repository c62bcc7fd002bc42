"""Interactive replay of a rollout in MuJoCo's passive viewer, with the same overlays as the videos.

The viewer draws a :class:`~carform_mj.render.scene.RolloutScene` (no offscreen renderer of its
own); the overlays go into ``viewer.user_scn`` and the time, error and saturation into the viewer's
text overlay. It needs a display (:func:`~carform_mj.render.gl.check_display`).
"""

from __future__ import annotations

import time
from typing import TYPE_CHECKING

import numpy as np

from carform_mj.render.gl import check_display
from carform_mj.render.overlays import OverlayGeoms, OverlayPlan, draw_overlays
from carform_mj.render.scene import RolloutScene
from carform_mj.validation import check_positive

if TYPE_CHECKING:
    from carform_mj.rollout import Rollout
    from carform_mj.scenario import Scenario

__all__ = ["view"]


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
    speed = check_positive(speed, "speed")
    if rollout is None:
        from carform_mj import runner

        rollout = runner.simulate(scenario, backend)
    import mujoco.viewer

    rr = RolloutScene(scenario, rollout, ghost=ghost)
    # The window's size is not known here: lines as wide as in a 720-pixel-high video (3 px).
    plan = OverlayPlan.make(rr.track, rr.ghost_track, scenario.graph, float(rr.index.wheel_radius[0]), 720)
    overlay = OverlayGeoms()
    t0, t1 = rr.t_start, rr.t_end
    from carform_mj import mjlog

    with mjlog.mujoco_warnings(), mujoco.viewer.launch_passive(rr.model, rr.data) as handle:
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
                draw_overlays(geoms, plan, t, state)
                geoms.end()
                err = np.linalg.norm(state["alpha"] - state["alpha_ref"], axis=-1).mean()
                sat = np.flatnonzero(np.abs(state["steer_state"]) > rr.track.steer_limit)
                names = " ".join(f"R{i + 1}" for i in sat) or "none"
                handle.set_texts((None, None, "t\nmean error\nsaturated", f"{t:.2f} s\n{err:.3f} m\n{names}"))
            handle.sync()
            time.sleep(1 / 60)
