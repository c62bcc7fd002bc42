"""Sweep execution: chunks run as batched simulations, executors, part files, the results table.

:func:`run` validates and plans a sweep (:mod:`carform_mj.sweep.plan`), submits its chunks to a
:class:`concurrent.futures.Executor` (in-process, a spawn-context process pool or a Dask cluster),
writes each finished chunk's rows as a part file the moment it completes (so a rerun resumes),
and merges them into ``results.csv`` / ``results.parquet``. :func:`run_chunk` is module-level:
spawned processes and Dask workers import it as ``carform_mj.sweep.execute.run_chunk``.
"""

from __future__ import annotations

import concurrent.futures as cf
import csv
import io as _stdio
import json
import multiprocessing
import os
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from carform_mj import backends, io, metrics, runner
from carform_mj import scenario as scn
from carform_mj.backends.kinematic import simulate_batch as simulate_batch  # the sweep's name since 0.1
from carform_mj.rollout import Rollout, RolloutError
from carform_mj.sweep.figures import write_figures
from carform_mj.sweep.plan import RolloutItem, plan_chunks
from carform_mj.sweep.spec import Recipe, SweepSpec, load_spec

PARTS = "parts"
MANIFEST = "sweep.json"
RESULT_COLUMNS = ("converged", "convergence_time", "final_error_max", "rms_error_max", "saturated_fraction",
                  "last_saturated_time", "min_axle_distance", "min_alpha_distance", "min_chassis_distance",
                  "collision",
                  "slip_rms", "slip_angle_rms_deg", "completed", "t_end", "error", "wall_time_s")  # fmt: skip
"""Columns after ``index, point, repeat, seed`` and one column per axis key (docs/sweeps.md)."""


# --------------------------------------------------------------------------- simulation


def result_row(recipe: Recipe, index: int, seed: int, params: Sequence[Any], sc: scn.Scenario,
               rollout: Rollout | None, *, wall_time: float, error: str | None = None,
               point: int = 0, repeat: int = 0) -> dict[str, Any]:  # fmt: skip
    """One row of the results table (column meanings in docs/sweeps.md)."""
    row: dict[str, Any] = {"index": index, "point": point, "repeat": repeat, "seed": seed}
    for axis, value in zip(recipe.axes, params, strict=True):
        row[axis.key] = value if isinstance(value, str | int | float | bool) else json.dumps(value)
    row.update(dict.fromkeys(RESULT_COLUMNS))
    threshold = recipe.collision_distance
    if threshold is None:
        threshold = 2.0 * float(sc.vehicle_array("l1").min())
    if rollout is not None and len(rollout.t) > 1:
        m = metrics.compute(rollout, tol=sc.metrics.tol)
        t_end = float(rollout.t[-1])
        conv = m["convergence_time"]
        axle, alpha = m["min_distance"]["axle"]["distance"], m["min_distance"]["alpha"]["distance"]
        row.update(
            converged=error is None and conv is not None and conv <= t_end - recipe.settle,
            convergence_time=conv,
            final_error_max=m["final_error_max"],
            rms_error_max=m["rms_error_max"],
            saturated_fraction=m["saturated_fraction"],
            last_saturated_time=m["last_saturated_time"],
            min_axle_distance=axle,
            min_alpha_distance=alpha,
            min_chassis_distance=m["min_distance"].get("chassis", {}).get("distance"),
            collision=axle is not None and axle < threshold,
            t_end=t_end,
        )
        if "physics" in m:
            # Physics knows when two chassis actually touch: that replaces the distance proxy.
            row.update(
                slip_rms=m["physics"]["slip_rms"],
                slip_angle_rms_deg=m["physics"]["slip_angle_rms_deg"],
                collision=m["physics"]["car_contact_fraction"] > 0,
            )
    else:
        row.update(converged=False, t_end=0.0)
    row.update(completed=error is None, error=error, wall_time_s=wall_time)
    return row


def run_chunk(recipe: Recipe, items: Sequence[RolloutItem]) -> list[dict[str, Any]]:
    """Simulate one chunk ``[(index, point, repeat, seed, params), ...]`` and return its rows.

    Module-level (importable by spawned processes and Dask workers). A chunk runs as one batch
    (the backend's ``simulate_batch`` on one thread), each result equal to its single rollout bit
    for bit; a rollout stopped early (a MuJoCo warning) becomes a row with ``completed = false``
    and its ``error`` instead of failing the sweep.
    """
    scenarios = [recipe.scenario(index, seed, params) for index, _, _, seed, params in items]
    if recipe.backend == "physics":
        from carform_mj import world  # imports mujoco: only in workers that run physics

        for (index, _, _, _, params), sc in zip(items, scenarios, strict=True):
            try:
                world.vehicles(sc)
            except ValueError as err:
                raise ValueError(f"rollout {index} ({recipe.describe(params)}): {err}") from None
    t0 = time.perf_counter()
    # Physics: one thread per chunk, as the pool (or the cluster) already spreads chunks over the
    # cores; a kinematic chunk keeps numba's setting (one thread in a pool worker, all inline).
    # The results do not depend on the thread count.
    nthread = 1 if recipe.backend == "physics" else None
    outcomes = backends.get(recipe.backend).simulate_batch(scenarios, nthread=nthread)
    share = (time.perf_counter() - t0) / len(items)
    rows = []
    for (index, point, repeat, seed, params), sc, out in zip(items, scenarios, outcomes, strict=True):
        t1 = time.perf_counter()
        error = None
        if isinstance(out, RolloutError):  # keep what it recorded
            rollout, error = out.rollout, str(out)
        else:
            rollout = out
        row = result_row(recipe, index, seed, params, sc, rollout, wall_time=0.0, error=error,
                         point=point, repeat=repeat)  # fmt: skip
        row["wall_time_s"] = share + time.perf_counter() - t1
        rows.append(row)
    return rows


# --------------------------------------------------------------------------- execution


class InlineExecutor(cf.Executor):
    """Runs each submitted call at once in this process (``workers=0``: debugging, tests)."""

    def submit(self, fn: Callable[..., Any], /, *args: Any, **kwargs: Any) -> cf.Future:
        future: cf.Future = cf.Future()
        try:
            future.set_result(fn(*args, **kwargs))
        except Exception as err:
            future.set_exception(err)
        return future


def _one_thread_per_worker() -> None:
    """Pool initializer: the pool already spreads chunks over the cores, so numba's own thread pool
    (the batched kinematic kernel) would only oversubscribe them. Results do not depend on it."""
    import numba

    numba.set_num_threads(1)


def process_executor(workers: int) -> cf.ProcessPoolExecutor:
    """A spawn-context process pool (safe with numba, MuJoCo and threads in the parent)."""
    return cf.ProcessPoolExecutor(
        max_workers=workers,
        mp_context=multiprocessing.get_context("spawn"),
        initializer=_one_thread_per_worker,
    )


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


def _slots(executor: cf.Executor) -> int:
    """How many chunks the executor runs at once (for chunk sizing and the submission window)."""
    if isinstance(executor, InlineExecutor):
        return 1
    workers = getattr(executor, "_max_workers", None)
    if workers:
        return int(workers)
    client = getattr(executor, "_client", None)
    if client is not None:
        try:
            return max(1, sum(client.nthreads().values()))
        except Exception:  # sizing only; never fail a sweep on it
            return 4
    return os.cpu_count() or 1


@dataclass
class SweepResult:
    """What :func:`run` produced: the merged rows (sorted by index) and the files written."""

    spec: SweepSpec
    out_dir: Path
    rows: list[dict[str, Any]]
    columns: list[str]
    computed: int
    skipped: int
    files: list[Path]
    wall_time: float


def default_out_dir(spec: SweepSpec) -> Path:
    """``./renders/sweeps/NAME/``, relative to the current working directory."""
    return Path.cwd() / "renders" / "sweeps" / spec.name


def columns(spec: SweepSpec) -> list[str]:
    return ["index", "point", "repeat", "seed", *(a.key for a in spec.axes), *RESULT_COLUMNS]


def read_parts(out_dir: str | os.PathLike[str]) -> dict[int, dict[str, Any]]:
    """Rows of every part file in ``OUT/parts/`` by rollout index."""
    rows: dict[int, dict[str, Any]] = {}
    for part in sorted((Path(out_dir) / PARTS).glob("part-*.jsonl")):
        for n, line in enumerate(part.read_text(encoding="utf-8").splitlines()):
            try:
                row = json.loads(line)
                rows[int(row["index"])] = row
            except (ValueError, KeyError, TypeError):
                raise ValueError(
                    f"{part}: line {n + 1} is not a result row; delete the file to recompute it"
                ) from None
    return rows


def _write_part(out_dir: Path, rows: list[dict[str, Any]]) -> Path:
    first = min(r["index"] for r in rows)
    text = "".join(json.dumps(r, allow_nan=True) + "\n" for r in sorted(rows, key=lambda r: r["index"]))
    return io.write_bytes(out_dir / PARTS / f"part-{first:08d}.jsonl", text.encode())


def _prepare(spec: SweepSpec, out_dir: Path) -> dict[int, dict[str, Any]]:
    """Check that ``out_dir`` is new or holds this very sweep; return the rows already computed."""
    if out_dir.exists() and not out_dir.is_dir():
        raise ValueError(f"--out: {out_dir} exists and is not a folder; choose another path")
    manifest = out_dir / MANIFEST
    if manifest.is_file():
        try:
            old = json.loads(manifest.read_text(encoding="utf-8"))
        except ValueError:
            raise ValueError(
                f"--out: {manifest} is not readable JSON; delete {out_dir} to start over"
            ) from None
        if old.get("spec_hash") != spec.hash:
            raise ValueError(
                f"--out: {out_dir} holds the results of a different sweep (spec hash "
                f"{str(old.get('spec_hash'))[:12]} there, {spec.hash[:12]} for this spec); "
                "pass another --out, or delete that folder to start over"
            )
    elif any((out_dir / PARTS).glob("part-*.jsonl")):
        raise ValueError(f"--out: {out_dir / PARTS} holds results but no {MANIFEST}; choose another --out")
    done = read_parts(out_dir)
    stray = [i for i in done if not 0 <= i < len(spec)]
    if stray:
        raise ValueError(
            f"--out: {out_dir} holds rollout {stray[0]}, beyond this sweep's {len(spec)} rollouts"
        )
    return done


def _manifest(spec: SweepSpec, status: str, summary: dict[str, Any] | None = None) -> dict[str, Any]:
    return {
        "name": spec.name,
        "description": spec.description,
        "spec_hash": spec.hash,
        "spec": spec.table,
        "spec_source": str(spec.source) if spec.source else None,
        "base": spec.base,
        "base_table": spec.recipe.base_table,
        "backend": spec.backend,
        "mode": spec.mode,
        "rollouts": len(spec),
        "axes": [
            {"key": a.key, "values": a.values, "low": a.low, "high": a.high, "spacing": a.spacing}
            for a in spec.axes
        ],
        "operating_point": spec.operating_point(),
        "tol": spec.recipe.base_table.get("metrics", {}).get("tol", scn.MetricsConfig.tol),
        "settle": spec.recipe.settle,
        "collision_distance": spec.recipe.collision_distance,
        "versions": runner.versions(spec.backend),
        "status": status,
        "summary": summary,
    }


def run(
    spec: SweepSpec | str | os.PathLike[str] | Mapping[str, Any],
    *,
    out_dir: str | os.PathLike[str] | None = None,
    workers: int | None = None,
    scheduler: str | None = None,
    executor: cf.Executor | None = None,
    chunk_size: int | None = None,
    plots: bool = True,
    progress: Callable[[int, int], None] | None = None,
) -> SweepResult:
    """Run (or resume) a sweep and write its outputs into ``out_dir``.

    Args:
        spec: a :class:`SweepSpec`, a spec file path or name, or a parsed table.
        out_dir: output folder (default ``renders/sweeps/NAME/``). Rollouts already in its part
            files are skipped; a folder of another spec is refused.
        workers: local processes; ``0`` runs in this process; default ``os.cpu_count()``.
        scheduler: ``tcp://HOST:PORT`` of a Dask scheduler instead of local processes.
        executor: any :class:`concurrent.futures.Executor` (not shut down here).
        chunk_size: rollouts per chunk (default: see :func:`plan_chunks`).
        plots: write the convergence figures.
        progress: called as ``progress(done, total)`` after each chunk (rollouts of this run).

    Raises:
        ValueError: a bad spec, out dir or rollout value, naming it. Parts of finished chunks are
            kept on any error or interrupt; running again resumes.
    """
    if not isinstance(spec, SweepSpec):
        spec = load_spec(spec)
    given = sum(x is not None for x in (workers, scheduler, executor))
    if given > 1:
        raise ValueError("--workers/--scheduler: give at most one of workers, scheduler and executor")
    if workers is not None and (isinstance(workers, bool) or not isinstance(workers, int) or workers < 0):
        raise ValueError(f"--workers: must be an integer >= 0, got {workers!r}")
    if chunk_size is not None and (not isinstance(chunk_size, int) or chunk_size < 1):
        raise ValueError(f"--chunk-size: must be an integer >= 1, got {chunk_size!r}")
    out = Path(out_dir) if out_dir is not None else default_out_dir(spec)
    t_start = time.perf_counter()
    done = _prepare(spec, out)
    io.write_json(out / MANIFEST, _manifest(spec, "running"))
    todo = [i for i in range(len(spec)) if i not in done]

    client = None
    own = executor is None
    if executor is None:
        if scheduler is not None:
            executor, client = dask_executor(scheduler)
        elif workers == 0 or not todo:
            executor = InlineExecutor()
        else:
            n = workers or os.cpu_count() or 1
            executor = process_executor(min(n, len(todo)))
    try:
        slots = _slots(executor)
        chunks = plan_chunks(spec, todo, slots, chunk_size)
        # in-process, one chunk at a time: each part is written before the next chunk starts
        window = 1 if isinstance(executor, InlineExecutor) else 2 * slots
        _execute(spec.recipe, executor, chunks, out, window, len(todo), progress)
    finally:
        try:
            if isinstance(executor, cf.ProcessPoolExecutor) and own:
                executor.shutdown(wait=True, cancel_futures=True)
            elif own:
                executor.shutdown(wait=True)
        finally:
            if client is not None:
                client.close()

    rows_by_index = read_parts(out)
    missing = [i for i in range(len(spec)) if i not in rows_by_index]
    if missing:  # cannot happen unless part files were removed while running
        raise ValueError(f"--out: rollouts {missing[:5]} are missing from {out / PARTS}; run the sweep again")
    cols = columns(spec)
    rows = [{c: rows_by_index[i].get(c) for c in cols} for i in range(len(spec))]
    files = write_table(out / "results", rows, cols)
    if plots:
        files += write_figures(spec, rows, out)
    summary = summarize(rows)
    summary["wall_time_s_this_run"] = time.perf_counter() - t_start
    files.insert(0, io.write_json(out / MANIFEST, _manifest(spec, "complete", summary)))
    return SweepResult(spec=spec, out_dir=out, rows=rows, columns=cols, computed=len(todo), skipped=len(done),
                       files=files, wall_time=time.perf_counter() - t_start)  # fmt: skip


def _execute(recipe: Recipe, executor: cf.Executor, chunks: list[list[RolloutItem]], out: Path, window: int,
             total: int, progress: Callable[[int, int], None] | None) -> None:  # fmt: skip
    """Submit chunks (at most ``window`` in flight), writing each part file as its chunk completes.

    After a failed chunk no new chunk is submitted, the chunks in flight are still collected (and
    written), then the first error is raised. An interrupt cancels what has not started.
    """
    pending: dict[cf.Future, list[RolloutItem]] = {}
    queue = iter(chunks)
    finished = 0
    first_error: BaseException | None = None

    def fill() -> None:
        while first_error is None and len(pending) < max(1, window):
            chunk = next(queue, None)
            if chunk is None:
                return
            pending[executor.submit(run_chunk, recipe, chunk)] = chunk

    try:
        fill()
        while pending:
            ready, _ = cf.wait(pending, return_when=cf.FIRST_COMPLETED)
            for future in ready:
                chunk = pending.pop(future)
                try:
                    rows = future.result()
                except Exception as err:
                    first_error = first_error or err
                    continue
                _write_part(out, rows)
                finished += len(chunk)
                if progress is not None:
                    progress(finished, total)
            fill()
    except BaseException:
        for future in pending:
            future.cancel()
        raise
    if first_error is not None:
        raise first_error


# --------------------------------------------------------------------------- the results table


def summarize(rows: list[dict[str, Any]]) -> dict[str, Any]:
    """Counts over the table: rollouts, converged, collisions, errors, wall time, and per design point
    (a point's repeats share its parameters): ``points_converged_all``, the points whose every
    repeat converged (the robust count: with ``[perturb]`` each repeat starts elsewhere), and
    ``points_converged_any``."""
    conv = [r["convergence_time"] for r in rows if r["converged"]]
    per_point: dict[int, list[bool]] = {}
    for r in rows:
        per_point.setdefault(int(r["point"]), []).append(bool(r["converged"]))
    return {
        "rollouts": len(rows),
        "points": len(per_point),
        "points_converged_all": sum(all(v) for v in per_point.values()),
        "points_converged_any": sum(any(v) for v in per_point.values()),
        "converged": sum(bool(r["converged"]) for r in rows),
        "collisions": sum(bool(r["collision"]) for r in rows),
        "stopped_early": sum(not r["completed"] for r in rows),
        "convergence_time_median": float(np.median(conv)) if conv else None,
        "convergence_time_max": float(max(conv)) if conv else None,
        "wall_time_s_total": float(sum(r["wall_time_s"] or 0.0 for r in rows)),
    }


def _csv_cell(value: Any) -> Any:
    if value is None:
        return ""
    return str(value).lower() if isinstance(value, bool) else value


def write_table(stem: Path, rows: list[dict[str, Any]], cols: list[str]) -> list[Path]:
    """``STEM.csv`` (always) and ``STEM.parquet`` (if pyarrow imports), atomically."""
    buf = _stdio.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    writer.writerow(cols)
    for row in rows:
        writer.writerow([_csv_cell(row[c]) for c in cols])
    files = [io.write_bytes(stem.with_suffix(".csv"), buf.getvalue().encode())]
    try:
        import pyarrow as pa
        import pyarrow.parquet as pq
    except ImportError:
        return files
    table = pa.Table.from_pylist([{c: r[c] for c in cols} for r in rows])
    path = stem.with_suffix(".parquet")
    with io.atomic_path(path) as tmp:
        pq.write_table(table, tmp)
    files.append(path)
    return files
