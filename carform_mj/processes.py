"""Signals and worker processes: SIGTERM and SIGHUP as interrupts, workers that die with their parent.

:func:`interrupts` makes SIGTERM and SIGHUP behave like SIGINT for the block: each raises
:class:`Interrupted` (a ``KeyboardInterrupt``) in the main thread, so the same clean-up runs for
all three (temporary files removed, complete files kept, worker processes stopped) and the command
exits ``128 + signal`` (:func:`exit_status`: 130, 143, 129).

A sweep's pool workers call :func:`join_worker_group` when they start: they leave the terminal's
process group for one of their own (so a Ctrl-C reaches only the parent, which stops them, and
never prints a traceback from every worker), and on Linux they ask the kernel to kill them when
the parent dies (``PR_SET_PDEATHSIG``), so that not even a SIGKILL of the parent leaves them (and
the pipes they hold) behind. :func:`kill_group` stops the whole group at once.
"""

from __future__ import annotations

import contextlib
import ctypes
import ctypes.util
import os
import signal
import sys
import threading
from collections.abc import Iterator
from types import FrameType
from typing import Any

_PR_SET_PDEATHSIG = 1  # <linux/prctl.h>


class Interrupted(KeyboardInterrupt):
    """A SIGTERM or SIGHUP turned into an interrupt; ``signum`` is the signal."""

    def __init__(self, signum: int) -> None:
        super().__init__(signal.Signals(signum).name)
        self.signum = signum


def exit_status(err: BaseException) -> int:
    """``128 + signal`` for an interrupt: 130 for SIGINT (a plain ``KeyboardInterrupt``), 143 for SIGTERM."""
    return 128 + int(getattr(err, "signum", signal.SIGINT))


def signal_name(err: BaseException) -> str:
    """``SIGINT``, ``SIGTERM`` or ``SIGHUP``: what interrupted."""
    return signal.Signals(int(getattr(err, "signum", signal.SIGINT))).name


def _raise(signum: int, frame: FrameType | None) -> None:
    raise Interrupted(signum)


@contextlib.contextmanager
def interrupts() -> Iterator[None]:
    """SIGTERM and SIGHUP raise :class:`Interrupted` for the block (main thread only; elsewhere a no-op)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    wanted = [signal.SIGTERM] + ([signal.SIGHUP] if hasattr(signal, "SIGHUP") else [])
    previous = {s: signal.signal(s, _raise) for s in wanted}
    try:
        yield
    finally:
        for s, handler in previous.items():
            signal.signal(s, handler)


def _prctl() -> Any:
    if not sys.platform.startswith("linux"):
        return None
    try:
        return ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True).prctl
    except (OSError, AttributeError):
        return None


def join_worker_group(group: Any, parent: int) -> None:
    """Pool initializer part: die with ``parent``, ignore terminal interrupts, join the workers' group.

    Args:
        group: a shared ``multiprocessing`` integer (0 until the first worker creates the group,
            then its id), with a lock.
        parent: the process id of the process that started the pool.
    """
    prctl = _prctl()
    if prctl is not None:
        prctl(_PR_SET_PDEATHSIG, int(signal.SIGKILL), 0, 0, 0)
    if os.getppid() != parent:  # the parent died before the request above took hold
        os._exit(1)
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the parent decides; it stops the group
    if not hasattr(os, "setpgid"):
        return
    with group.get_lock():
        try:
            if group.value == 0:
                os.setpgid(0, 0)
                group.value = os.getpid()
            else:
                os.setpgid(0, group.value)
        except OSError:  # the group's first process is gone: a group of its own
            with contextlib.suppress(OSError):
                os.setpgid(0, 0)


def kill_group(group: Any, pids: Iterator[int] | list[int] = ()) -> None:
    """SIGKILL the workers' process group (and each of ``pids``, in case one never joined it)."""
    pgid = int(group.value) if group is not None else 0
    if pgid > 0 and hasattr(os, "killpg"):
        with contextlib.suppress(OSError):
            os.killpg(pgid, signal.SIGKILL)
    for pid in pids:
        with contextlib.suppress(OSError):
            os.kill(int(pid), signal.SIGKILL)
