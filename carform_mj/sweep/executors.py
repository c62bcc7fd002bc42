"""Where a sweep's chunks run: executors and their worker processes.

``workers=0`` runs every chunk at once in this process (:class:`InlineExecutor`: debugging,
tests); ``workers=N`` a spawn-context process pool whose workers form one process group that dies
with this process (:func:`process_executor`, :func:`stop_workers`); ``scheduler=ADDRESS`` a Dask
cluster (:func:`dask_executor`). :func:`carform_mj.sweep.execute.run` takes any of them, or any
other :class:`concurrent.futures.Executor`.
"""

from __future__ import annotations

import concurrent.futures as cf
import multiprocessing
import os
from collections.abc import Callable
from typing import Any

from carform_mj import processes


class InlineExecutor(cf.Executor):
    """Runs each submitted call at once in this process (``workers=0``: debugging, tests)."""

    def submit(self, fn: Callable[..., Any], /, *args: Any, **kwargs: Any) -> cf.Future:
        future: cf.Future = cf.Future()
        try:
            future.set_result(fn(*args, **kwargs))
        except Exception as err:
            future.set_exception(err)
        return future


def start_worker(group: Any = None, parent: int = 0) -> None:
    """Pool initializer: join the sweep's worker group (:func:`carform_mj.processes.join_worker_group`:
    die with the parent, no terminal interrupts), and one numba thread, as the pool already spreads
    chunks over the cores (numba's own pool would only oversubscribe them; results do not depend on it)."""
    if group is not None:
        processes.join_worker_group(group, parent)
    import numba

    numba.set_num_threads(1)


def process_executor(workers: int) -> cf.ProcessPoolExecutor:
    """A spawn-context process pool (safe with numba, MuJoCo and threads in the parent) whose workers
    form one process group that dies with this process; :func:`stop_workers` kills them at once.
    ``executor.worker_group`` holds the group id (0 until the first worker started)."""
    context = multiprocessing.get_context("spawn")
    _quiet_resource_tracker()
    group = context.Value("q", 0)
    executor = cf.ProcessPoolExecutor(
        max_workers=workers, mp_context=context, initializer=start_worker, initargs=(group, os.getpid())
    )
    executor.worker_group = group  # type: ignore[attr-defined]
    return executor


def _quiet_resource_tracker() -> None:
    """Start multiprocessing's resource tracker (if not yet running) with its leak warning off.

    After a SIGKILL of this process the tracker still unlinks the pool's semaphores, but it would
    also print a two-line warning about them into the caller's terminal; the clean-up is the point.
    """
    from multiprocessing import resource_tracker

    previous = os.environ.get("PYTHONWARNINGS")
    quiet = "ignore::UserWarning:multiprocessing.resource_tracker"
    os.environ["PYTHONWARNINGS"] = quiet if not previous else f"{previous},{quiet}"
    try:
        resource_tracker.ensure_running()
    finally:
        if previous is None:
            os.environ.pop("PYTHONWARNINGS", None)
        else:
            os.environ["PYTHONWARNINGS"] = previous


def stop_workers(executor: cf.Executor) -> None:
    """Kill a :func:`process_executor`'s workers now (an interrupt: the chunks in flight are lost,
    the parts of finished ones are on disk) and shut the pool down without waiting."""
    group = getattr(executor, "worker_group", None)
    pids = list(getattr(executor, "_processes", None) or {})  # a worker that has not joined the group yet
    processes.kill_group(group, pids)
    # No cancel_futures: the killed pool fails every future it still holds (see _execute).
    executor.shutdown(wait=False)


def dask_executor(address: str) -> tuple[cf.Executor, Any]:
    """``(executor, client)`` for a running Dask scheduler at ``address`` (``tcp://HOST:PORT``)."""
    try:
        from distributed import Client
    except ImportError:
        raise ValueError(
            "--scheduler: needs dask.distributed; install it with pip install 'carform-mj[cluster]'"
        ) from None
    try:
        client = Client(address, timeout="20s")
    except (OSError, TimeoutError) as err:
        raise ValueError(f"--scheduler: cannot reach the Dask scheduler at {address}: {err}") from None
    return client.get_executor(pure=False), client
