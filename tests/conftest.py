"""Test-session set-up shared by every module."""

import math
import os

import pytest

# Headless machines (CI) have no display: dm_control and mujoco.Renderer must use EGL rather than
# GLFW, which would warn and fail. carform_mj.render.ensure_gl() makes the same choice at run time.
if not os.environ.get("DISPLAY"):
    os.environ.setdefault("MUJOCO_GL", "egl")


@pytest.fixture
def head_on_pair():
    """Two robots 12 m apart facing each other, a formation that wants them 20 m apart (they collide)."""
    from carform_mj import scenario

    return scenario.from_table(
        {
            "name": "head_on",
            "duration": 5.0,
            "control": {"mode": "formation", "k": 1.0},
            "formation": {"graph": "complete", "shape": [[0.0, 0.0], [20.0, 0.0]]},
            "robots": [{"pose": [0.0, 0.0, 0.0, 0.0]}, {"pose": [12.0, 0.0, math.pi, 0.0]}],
        }
    )


@pytest.fixture(scope="session")
def gl() -> str:
    """The headless OpenGL backend (:func:`carform_mj.render.ensure_gl`), or skip the test without one."""
    from carform_mj import render

    try:
        return render.ensure_gl()
    except render.RenderError as err:
        pytest.skip(f"no OpenGL backend for headless rendering: {err}")
