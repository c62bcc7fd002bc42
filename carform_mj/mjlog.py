"""MuJoCo's log as Python warnings: one line each, and no ``MUJOCO_LOG.TXT`` in the working folder.

MuJoCo's own handler prints each warning over several lines and appends it to ``MUJOCO_LOG.TXT``
in the working directory. Worlds (:func:`carform_mj.world.reset_home`), the renderer and the viewer
route it through :func:`mujoco_warnings`, so the CLI shows each distinct one once, as a
``carform: warning:`` line.
"""

from __future__ import annotations

import contextlib
import warnings
from collections.abc import Iterator

import mujoco


class MujocoWarning(UserWarning):
    """A warning MuJoCo raised outside a simulation (a render's full geom buffer, ...)."""


@contextlib.contextmanager
def mujoco_warnings() -> Iterator[None]:
    """MuJoCo's warnings as one-line Python :class:`MujocoWarning` s for the block.

    MuJoCo's own handler prints each warning over several lines and appends it to
    ``MUJOCO_LOG.TXT`` in the working directory; this one writes no file, and Python shows each
    distinct warning once (the CLI as one ``carform: warning:`` line).
    """
    previous = mujoco.get_mju_user_warning()
    mujoco.set_mju_user_warning(
        lambda message: warnings.warn(f"MuJoCo: {' '.join(message.split())}", MujocoWarning, stacklevel=2)
    )
    try:
        yield
    finally:
        mujoco.set_mju_user_warning(previous)
