"""OpenGL backend selection for offscreen rendering, and the package's error type.

:func:`ensure_gl` picks a backend before the first :class:`mujoco.Renderer` is made: a ``MUJOCO_GL``
set by the user is respected; otherwise, with no display, EGL (Mesa's llvmpipe on a machine without
a GPU), else OSMesa (see ``docs/rendering.md`` for the Debian packages). :func:`check_display` tells
whether the interactive viewer can open a window. ``mujoco`` is imported only once a backend is
chosen, so importing this module never binds one.
"""

from __future__ import annotations

import importlib
import os
import subprocess
import sys
from collections.abc import Sequence

__all__ = ["GL_PACKAGES", "RenderError", "check_display", "ensure_gl", "has_display"]

# Debian packages for each headless backend (what docs/rendering.md and the error messages name).
GL_PACKAGES = {
    "egl": "libegl1 libegl-mesa0 libgl1-mesa-dri libopengl0",
    "osmesa": "libosmesa6",
    "glfw": "libgl1 libglx-mesa0 libgl1-mesa-dri",
}
_GL_OFF = ("disable", "disabled", "off", "false", "0")
_GL_ALIASES = {"glx": "glfw", "enable": "glfw", "enabled": "glfw", "on": "glfw", "true": "glfw", "1": "glfw"}


class RenderError(RuntimeError):
    """Rendering or encoding failed (no GL backend, encoder error, disk full); nothing was replaced.

    Defined here, in the module every other one of the package imports, as the first failure a
    render can meet is that no backend works.
    """


_gl_backend: str | None = None  # the backend ensure_gl activated in this process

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
