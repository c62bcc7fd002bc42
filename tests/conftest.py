"""Test-session set-up shared by every module."""

import os

# Headless machines (CI) have no display: dm_control and mujoco.Renderer must use EGL rather than
# GLFW, which would warn and fail. carform_mj.render.ensure_gl() makes the same choice at run time.
if not os.environ.get("DISPLAY"):
    os.environ.setdefault("MUJOCO_GL", "egl")
