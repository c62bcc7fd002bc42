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
import hashlib
import io as _stdio
import json
import math
import os
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from carform_mj import backends, estimates, force_switch, io, metrics, runner, validation
from carform_mj import scenario as scn
from carform_mj.rollout import Rollout, RolloutError
from carform_mj.sweep import spec as sweep_spec
from carform_mj.sweep.executors import InlineExecutor, dask_executor, process_executor, stop_workers
from carform_mj.sweep.figures import FIGURE_KINDS, write_figures
from carform_mj.sweep.plan import RolloutItem, plan_chunks
from carform_mj.sweep.spec import Recipe, SweepSpec, load_spec
from carform_mj.version import __version__

VALIDATE_SECONDS = 2e-3  # [s] validating one rollout's scenario (measured 1.6 ms, Sim 2)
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


def run_chunk(
    recipe: Recipe, items: Sequence[RolloutItem], *, nthread: int | None = None
) -> list[dict[str, Any]]:
    """Simulate one chunk ``[(index, point, repeat, seed, params), ...]`` and return its rows.

    Module-level (importable by spawned processes and Dask workers). A chunk runs as one batch
    (the backend's ``simulate_batch`` on ``nthread`` threads, ``None``: the backend's default), each
    result equal to its single rollout bit for bit; a rollout stopped early (a MuJoCo warning)
    becomes a row with ``completed = false`` and its ``error`` instead of failing the sweep.

    Raises:
        ValueError: for a rollout the backend cannot run (its ``check``), naming the rollout and
            its axis values.
    """
    backend = backends.get(recipe.backend)
    scenarios = [recipe.scenario(index, seed, params) for index, _, _, seed, params in items]
    for (index, _, _, _, params), sc in zip(items, scenarios, strict=True):
        try:
            backend.check(sc)
        except ValueError as err:
            raise ValueError(f"rollout {index} ({recipe.describe(params)}): {err}") from None
    t0 = time.perf_counter()
    outcomes = backend.simulate_batch(scenarios, nthread=nthread)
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


TABLE = "results"
"""The merged table's stem: ``results.csv`` and ``results.parquet``."""


def sweep_outputs(name: str) -> frozenset[str]:
    """Every entry a sweep named ``name`` may write into its folder: ``sweep.json``, ``parts/``,
    the table, its figures and the folder's manifest (:data:`carform_mj.io.MANIFEST`)."""
    return frozenset(
        {MANIFEST, PARTS, f"{TABLE}.csv", f"{TABLE}.parquet", io.MANIFEST}
        | {f"{name}_{kind}.png" for kind in FIGURE_KINDS}
    )


def _sweep_record(folder: Path) -> dict[str, Any] | None:
    """``folder``'s ``sweep.json`` if it is one a sweep wrote (a JSON object with the sweep's
    ``name``, the 64 hex digits of its ``spec_hash`` and its ``spec`` table), else ``None``."""
    path = folder / MANIFEST
    try:
        if path.is_symlink() or not path.is_file() or path.stat().st_size > 64 << 20:
            return None
        record = json.loads(path.read_bytes().decode("utf-8"))
    except (OSError, ValueError, RecursionError):
        return None
    if not isinstance(record, dict):
        return None
    name, digest = record.get("name"), record.get("spec_hash")
    if not (isinstance(name, str) and isinstance(digest, str) and isinstance(record.get("spec"), dict)):
        return None
    if len(digest) != 64 or any(c not in "0123456789abcdef" for c in digest):
        return None
    return record


def legacy_outputs(folder: Path) -> frozenset[str] | None:
    """The outputs in ``folder`` of a sweep written before manifests (:data:`carform_mj.io.Legacy`):
    a folder whose ``sweep.json`` is a sweep's (its ``name``, ``spec_hash`` and ``spec``) holds
    that file, ``parts/``, the table and the figures of that name (:func:`sweep_outputs`); nothing
    else is taken for an output."""
    record = _sweep_record(folder)
    if record is None:
        return None
    return sweep_outputs(record["name"]) - {io.MANIFEST}


def check_out(spec: SweepSpec, out_dir: str | os.PathLike[str] | None = None) -> Path:
    """Refuse, before anything runs, an output folder that is not this sweep's to write.

    The folder (default :func:`default_out_dir`) must be new, empty, or hold a sweep of this project
    (its :data:`carform_mj.io.MANIFEST`, or a ``sweep.json`` of a sweep written before manifests:
    :func:`legacy_outputs`); a folder of someone else is refused unless forced (``--force``: the
    sweep then writes beside its entries), and a run's folder always
    (:func:`carform_mj.runner.check_out` with ``sweep=True``). No entry of someone else under a
    name the sweep writes (:func:`sweep_outputs`) is ever overwritten. Whether the sweep there is
    this spec's is checked after (:func:`run`: a sweep of another spec is refused, one of this spec
    resumes).

    Returns:
        The output folder.

    Raises:
        ValueError: one line naming the folder and the way out (``--force`` or another ``--out``).
    """
    if out_dir is not None and not str(out_dir).strip():
        runner.check_out("", (), sweep=True)  # an empty path: the current folder, never meant
    out = Path(out_dir) if out_dir is not None else default_out_dir(spec)
    if out.exists() and not out.is_dir():
        raise ValueError(f"--out: {out} exists and is not a folder; choose another path")
    runner.check_out(out, sweep_outputs(spec.name), sweep=True, legacy=legacy_outputs)
    return out


def columns(spec: SweepSpec) -> list[str]:
    return ["index", "point", "repeat", "seed", *(a.key for a in spec.axes), *RESULT_COLUMNS]


_INT_COLUMNS = ("index", "point", "repeat", "seed")
_BOOL_COLUMNS = ("converged", "collision", "completed")
_TEXT_COLUMNS = ("error",)
SPEC_TAG = "sweep"
"""Key of every part-file row holding the first 16 hex digits of the spec hash (checked on reading)."""


def check_row(
    row: Any, axis_keys: Sequence[str] | None = None, spec_hash: str | None = None
) -> dict[str, Any]:
    """Validate one part-file row against the row schema (docs/sweeps.md) and return it.

    ``index``, ``point``, ``repeat``, ``seed``: integers ≥ 0; ``converged``, ``collision``,
    ``completed``: booleans (``collision`` may be null); ``error``: text or null; every other
    result column a number or null (a non-finite number, from files written before 0.3, reads as
    null); axis columns a number, a boolean or text; integers of 64 bits at most. A converged row
    completed and has a convergence time; a completed row has no error, a stopped one has.
    ``axis_keys`` (the spec's) makes the column set exact; ``spec_hash`` must match the row's
    ``sweep`` tag where it has one.

    Raises:
        ValueError: naming the column and what is wrong (the caller adds the file and line).
    """
    if not isinstance(row, dict):
        raise ValueError(f"expected a JSON object (one result row), got {type(row).__name__}")
    fixed = (*_INT_COLUMNS, *RESULT_COLUMNS)
    missing = [c for c in fixed if c not in row]
    if axis_keys is not None:
        missing += [k for k in axis_keys if k not in row]
    if missing:
        raise ValueError(f"columns {missing[:4]} are missing")
    extra = [k for k in row if k not in fixed and k != SPEC_TAG and (axis_keys is None or k not in axis_keys)]
    if axis_keys is not None and extra:
        raise ValueError(f"columns {extra[:4]} are not columns of this sweep")
    out: dict[str, Any] = {}
    for key, value in row.items():
        if key == SPEC_TAG:
            if not isinstance(value, str) or (spec_hash is not None and not spec_hash.startswith(value)):
                raise ValueError(f"was written by another sweep ({SPEC_TAG} = {str(value)[:16]!r})")
            continue
        if key in _INT_COLUMNS:
            if isinstance(value, bool) or not isinstance(value, int) or value < 0:
                raise ValueError(f"column {key!r} must be an integer >= 0, got {_short(value)}")
            if value > _MAX_INT:
                raise ValueError(f"column {key!r} must be an integer below 2**63, got {_short(value)}")
        elif key in _BOOL_COLUMNS:
            if not isinstance(value, bool) and not (value is None and key == "collision"):
                raise ValueError(f"column {key!r} must be true or false, got {_short(value)}")
        elif key in _TEXT_COLUMNS:
            if value is not None and not isinstance(value, str):
                raise ValueError(f"column {key!r} must be text or null, got {_short(value)}")
        elif key in RESULT_COLUMNS:
            if value is not None and (isinstance(value, bool) or not isinstance(value, int | float)):
                raise ValueError(f"column {key!r} must be a number or null, got {_short(value)}")
            if isinstance(value, int) and abs(value) > _MAX_INT:
                raise ValueError(
                    f"column {key!r} must be a number, got an integer beyond 64 bits: {_short(value)}"
                )
            if isinstance(value, float) and not math.isfinite(value):
                value = None
        elif not isinstance(value, str | int | float | bool):
            raise ValueError(f"column {key!r} must be a number, a boolean or text, got {_short(value)}")
        elif isinstance(value, int) and not isinstance(value, bool) and abs(value) > _MAX_INT:
            raise ValueError(
                f"column {key!r} must be a number, got an integer beyond 64 bits: {_short(value)}"
            )
        out[key] = value
    # What result_row writes together: a rollout that converged completed, at a convergence time; a
    # completed one has no error, a stopped one says why.
    if out["converged"] and (out["convergence_time"] is None or not out["completed"]):
        raise ValueError("column 'converged' is true, but 'convergence_time' is null or 'completed' false")
    if out["completed"] != (out["error"] is None):
        raise ValueError("columns 'completed' and 'error' disagree (a completed rollout has no error, a "
                         "stopped one its message)")  # fmt: skip
    return out


_MAX_INT = 2**63 - 1  # what a results.parquet integer column (int64) holds


def check_plan(row: dict[str, Any], spec: SweepSpec) -> None:
    """A checked row (:func:`check_row`) must be the rollout of ``spec`` its ``index`` says: the
    same design point, repeat, seed and axis values (a hand-edited or foreign row is refused, not
    merged). An index beyond the sweep is left to the caller.

    Raises:
        ValueError: naming the first column that differs and the value the sweep has.
    """
    index = row["index"]
    if index >= len(spec):
        return
    point, repeat = spec.point_of(index)
    expected: dict[str, Any] = {"point": point, "repeat": repeat, "seed": spec.seed_of(index)}
    for axis, value in zip(spec.axes, spec.params(index), strict=True):
        expected[axis.key] = value if isinstance(value, str | int | float | bool) else json.dumps(value)
    for key, value in expected.items():
        if json.dumps(row[key]) != json.dumps(value):
            raise ValueError(
                f"column {key!r} is {_short(row[key])}, but rollout {index} of this sweep has {_short(value)}"
            )


def _short(value: Any) -> str:
    text = json.dumps(value, default=str) if not isinstance(value, float) else repr(value)
    return text if len(text) <= 40 else text[:37] + "..."


def read_parts(out_dir: str | os.PathLike[str], spec: SweepSpec | None = None) -> dict[int, dict[str, Any]]:
    """Rows of every part file in ``OUT/parts/`` by rollout index, each checked by :func:`check_row`.

    With ``spec``, the columns must be exactly the spec's and the rows must carry its hash (where
    tagged). Two parts holding one rollout must agree on it (up to ``wall_time_s``).

    Raises:
        ValueError: naming the part file and line of the first bad row and what is wrong, and that
            deleting the file recomputes its rollouts.
    """
    rows: dict[int, dict[str, Any]] = {}
    where: dict[int, Path] = {}
    axis_keys = None if spec is None else [a.key for a in spec.axes]
    spec_hash = None if spec is None else spec.hash
    for part in sorted((Path(out_dir) / PARTS).glob("part-*.jsonl")):
        fix = "delete the file to recompute its rollouts"
        try:
            text = part.read_bytes().decode("utf-8")
        except (OSError, UnicodeDecodeError) as err:
            raise ValueError(f"{part}: cannot be read as UTF-8 text ({err}); {fix}") from None
        for n, line in enumerate(text.splitlines()):
            try:
                value = json.loads(line)
            except (ValueError, RecursionError):  # JSONDecodeError, a number too long, nesting too deep
                raise ValueError(f"{part}: line {n + 1} is not JSON; {fix}") from None
            try:
                row = check_row(value, axis_keys, spec_hash)
                if spec is not None:
                    check_plan(row, spec)
            except ValueError as err:
                raise ValueError(
                    f"{part}: line {n + 1} is not a result row of this sweep: {err}; {fix}"
                ) from None
            index = row["index"]
            if index in rows and _results(rows[index]) != _results(row):
                raise ValueError(
                    f"{part}: line {n + 1} holds rollout {index}, which {where[index]} holds with "
                    f"other results; {fix}"
                )
            rows[index], where[index] = row, part
    return rows


def _results(row: dict[str, Any]) -> dict[str, Any]:
    return {k: v for k, v in row.items() if k != "wall_time_s"}


def part_name(rows: Sequence[dict[str, Any]]) -> str:
    """``part-IIIIIIII-HHHHHHHH.jsonl``: the first rollout index and 8 hex digits of the SHA-256 of
    every index in the chunk, so that two different chunks never share a file."""
    indices = sorted(int(r["index"]) for r in rows)
    digest = hashlib.sha256(",".join(map(str, indices)).encode()).hexdigest()[:8]
    return f"part-{indices[0]:08d}-{digest}.jsonl"


def _write_part(out_dir: Path, rows: list[dict[str, Any]], spec_hash: str) -> Path:
    lines = [
        io.json_text({**r, SPEC_TAG: spec_hash[:16]}, indent=None) + "\n"
        for r in sorted(rows, key=lambda r: r["index"])
    ]
    return io.write_bytes(out_dir / PARTS / part_name(rows), "".join(lines).encode())


def _prepare(spec: SweepSpec, out_dir: Path) -> dict[int, dict[str, Any]]:
    """Check that ``out_dir`` (ours to write: :func:`check_out`) is new or holds this very sweep;
    return the rows already computed."""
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
    done = read_parts(out_dir, spec)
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
    validating: Callable[[int, int], None] | None = None,
) -> SweepResult:
    """Run (or resume) a sweep and write its outputs into ``out_dir``.

    Args:
        spec: a :class:`SweepSpec`, a spec file path or name, or a parsed table.
        out_dir: output folder (default ``renders/sweeps/NAME/``): new, empty, or a sweep's
            (:func:`check_out`; a folder of someone else only when forced, never a run's). Rollouts
            already in its part files are skipped; a folder of another spec is refused.
        workers: local processes; ``0`` runs in this process; default ``os.cpu_count()``.
        scheduler: ``tcp://HOST:PORT`` of a Dask scheduler instead of local processes.
        executor: any :class:`concurrent.futures.Executor` (not shut down here).
        chunk_size: rollouts per chunk (default: see :func:`plan_chunks`).
        plots: write the convergence figures.
        progress: called as ``progress(done, total)`` after each chunk (rollouts of this run).
        validating: called as ``validating(done, total)`` while the rollouts are validated, before
            any runs (every 1000 rollouts).

    Nothing but this project's dead temporary files (:func:`carform_mj.io.remove_stale`) is ever
    removed from ``out_dir``, and nothing of someone else's overwritten; its
    :data:`carform_mj.io.MANIFEST` lists what the sweep wrote there.

    Raises:
        ValueError: a bad spec, out dir or rollout value, naming it; more than
            :data:`~carform_mj.sweep.spec.MAX_UNFORCED_ROLLOUTS` rollouts to run, unless forced.
            Parts of finished chunks are kept on any error or interrupt (an interrupt kills the
            pool's workers at once); running again resumes.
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
    out = check_out(spec, out_dir)
    t_start = time.perf_counter()
    done = _prepare(spec, out)
    for folder in (out, out / PARTS):  # what a killed sweep left half-written
        io.remove_stale(folder)
    _check_size(spec, len(spec) - len(done), workers)  # before anything that costs per rollout
    todo = [i for i in range(len(spec)) if i not in done]
    record = {
        "written_by": runner.SWEEP_WRITER,
        "carform_mj": __version__,
        "sweep": spec.name,
        "spec_hash": spec.hash,
    }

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
    interrupted = False
    try:
        slots = _slots(executor)
        chunks = plan_chunks(spec, todo, slots, chunk_size, progress=validating)
        # Only a spec whose every rollout is valid claims the folder: a failed validation leaves
        # nothing behind that would refuse the corrected spec. The folder's manifest lists
        # sweep.json and parts/ before they are written (io.listing), whatever happens after.
        with io.listing(out, [MANIFEST], record, legacy=legacy_outputs, folders=[PARTS]):
            io.write_json(out / MANIFEST, _manifest(spec, "running"))
            # in-process, one chunk at a time: each part is written before the next chunk starts
            window = 1 if isinstance(executor, InlineExecutor) else 2 * slots
            killed = isinstance(executor, cf.ProcessPoolExecutor) and own  # by stop_workers
            _execute(spec.recipe, executor, chunks, out, window, len(todo), progress, spec.hash, killed,
                     slots=slots)  # fmt: skip
    except BaseException as err:
        interrupted = not isinstance(err, Exception)
        raise
    finally:
        try:
            if isinstance(executor, cf.ProcessPoolExecutor) and own:
                if interrupted:  # stop now: waiting for the chunks in flight would hold the caller
                    stop_workers(executor)
                else:
                    executor.shutdown(wait=True, cancel_futures=True)
            elif own:
                executor.shutdown(wait=not interrupted)
        finally:
            if client is not None:
                client.close()

    rows_by_index = read_parts(out, spec)
    missing = [i for i in range(len(spec)) if i not in rows_by_index]
    if missing:  # cannot happen unless part files were removed while running
        raise ValueError(f"--out: rollouts {missing[:5]} are missing from {out / PARTS}; run the sweep again")
    cols = columns(spec)
    rows = [{c: rows_by_index[i].get(c) for c in cols} for i in range(len(spec))]
    # Checked again: a file of someone else made under one of these names while the sweep ran
    # is never overwritten (the parts stay; move it away and run again to write the table).
    check_out(spec, out)
    outputs = sweep_outputs(spec.name) - {PARTS, io.MANIFEST}
    with io.listing(out, outputs, record, legacy=legacy_outputs):
        files = write_table(out / TABLE, rows, cols)
        if plots:
            files += write_figures(spec, rows, out)
        summary = summarize(rows)
        summary["wall_time_s_this_run"] = time.perf_counter() - t_start
        files.insert(0, io.write_json(out / MANIFEST, _manifest(spec, "complete", summary)))
    return SweepResult(spec=spec, out_dir=out, rows=rows, columns=cols, computed=len(todo), skipped=len(done),
                       files=files, wall_time=time.perf_counter() - t_start)  # fmt: skip


def _check_size(spec: SweepSpec, count: int, workers: int | None) -> None:
    """Refuse more than :data:`~carform_mj.sweep.spec.MAX_UNFORCED_ROLLOUTS` rollouts unless forced,
    with the estimates."""
    limit = sweep_spec.MAX_UNFORCED_ROLLOUTS
    if count <= limit or force_switch.forced():
        return
    one = estimates.estimate(scn.from_table(spec.recipe.base_table), backends.get(spec.backend).COST).seconds
    slots = workers or os.cpu_count() or 1
    raise ValueError(
        f"axes: the sweep has {count:,} rollouts to run (limit {limit:,} without --force): "
        f"validating them takes about {_hours(count * VALIDATE_SECONDS)} and running them about "
        f"{_hours(count * one / slots)} on {slots} workers; use fewer samples, or pass --force"
    )


def _hours(seconds: float) -> str:
    return (
        f"{seconds / 3600:.1f} h"
        if seconds >= 3600
        else f"{seconds / 60:.0f} min"
        if seconds >= 60
        else (f"{seconds:.0f} s")
    )


def _execute(
    recipe: Recipe,
    executor: cf.Executor,
    chunks: list[list[RolloutItem]],
    out: Path,
    window: int,
    total: int,
    progress: Callable[[int, int], None] | None,
    spec_hash: str,
    killed_on_interrupt: bool = False,
    slots: int = 1,
) -> None:
    """Submit chunks (at most ``window`` in flight, ``slots`` of them running at once), writing each
    part file as its chunk completes.

    After a failed chunk no new chunk is submitted, the chunks in flight are still collected (and
    written), then the first error is raised. An interrupt cancels what has not started, unless
    ``killed_on_interrupt`` (the caller kills the pool, which fails every future it holds: Python
    3.11's process pool raises InvalidStateError in its manager thread on a cancelled one).
    """
    # One thread per chunk wherever chunks run side by side (a process pool, a Dask cluster, any
    # executor given), as the executor already spreads them over the cores and a batch's own
    # threads would only oversubscribe them; in this process (InlineExecutor, one chunk at a time)
    # the backend's default, its whole thread pool. Whatever the backend: results do not depend on
    # the thread count (bitwise), only the speed does.
    threads = {} if isinstance(executor, InlineExecutor) else {"nthread": 1}
    pending: dict[cf.Future, list[RolloutItem]] = {}
    queue = iter(chunks)
    finished = 0
    first_error: BaseException | None = None

    def fill() -> None:
        while first_error is None and len(pending) < max(1, window):
            chunk = next(queue, None)
            if chunk is None:
                return
            pending[executor.submit(run_chunk, recipe, chunk, **threads)] = chunk

    try:
        fill()
        while pending:
            ready, _ = cf.wait(pending, return_when=cf.FIRST_COMPLETED)
            for future in ready:
                chunk = pending.pop(future)
                try:
                    rows = future.result()
                except MemoryError as err:
                    first_error = first_error or _chunk_memory(recipe, chunk, err, slots)
                    continue
                except Exception as err:
                    first_error = first_error or err
                    continue
                _write_part(out, rows, spec_hash)
                finished += len(chunk)
                if progress is not None:
                    progress(finished, total)
            fill()
    except BaseException:
        if not killed_on_interrupt:
            for future in pending:
                future.cancel()
        raise
    if first_error is not None:
        raise first_error


def _chunk_memory(recipe: Recipe, chunk: list[RolloutItem], err: MemoryError, slots: int) -> MemoryError:
    """A chunk's ``MemoryError`` as a :class:`carform_mj.runner.OutOfMemory` naming its rollouts and
    what is known to take the memory: one rollout's key (:func:`carform_mj.runner.out_of_memory`)
    where a rollout alone is estimated big, the chunk size and the workers where the chunks running
    at once are; else neither."""
    indices = sorted(item[0] for item in chunk)
    where = f"rollouts {indices[0]}..{indices[-1]} (a chunk of {len(chunk)})"
    kept = "finished chunks are kept in OUT/parts/; rerun to resume"
    try:
        index, _, _, seed, params = chunk[0]
        sc = recipe.scenario(index, seed, params)
        one = estimates.estimate(sc, backends.get(recipe.backend).COST).memory
    except Exception:  # the error stands as it is
        return runner.OutOfMemory(f"{where}: out of memory ({err}); {kept}")
    total = estimates.machine_memory()
    if one >= runner.MEMORY_CAUSE_FRACTION * total:
        return runner.OutOfMemory(f"{where}: {runner.out_of_memory(sc, recipe.backend, err)}; {kept}")
    detail = f"out of memory ({err})" if str(err) else "out of memory"
    size = validation.format_bytes
    if one * len(chunk) * slots >= runner.MEMORY_CAUSE_FRACTION * total:
        return runner.OutOfMemory(
            f"{where}: {detail}: {len(chunk)} rollouts of about {size(one)} each per chunk, {slots} "
            f"chunk{'s' * (slots != 1)} at once, on a machine of {size(total)}; lower --chunk-size or "
            f"--workers; {kept}"
        )
    return runner.OutOfMemory(
        f"{where}: {detail}, although a rollout is estimated at only {size(one)} of the "
        f"{size(total)} this machine has: free some memory; {kept}"
    )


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
