"""Run a scenario on a backend and write its outputs (``rollout.npz``, ``metrics.json``, figures).

An output folder changes as a unit (docs/outputs.md): :func:`run` checks the scenario before it
simulates (:func:`preflight`) and that ``out_dir`` is this project's to write (:func:`check_out`:
new, empty, or holding a run of this project; a folder of someone else is refused unless forced,
and even then nothing of theirs is removed or overwritten), removes the temporary files dead runs
left, writes every output into a staging folder inside ``out_dir``
(:class:`carform_mj.io.StagedFolder`; creating it checks that ``out_dir`` is writable before any
simulation) and moves them into place together at the end, with a manifest
(:data:`carform_mj.io.MANIFEST`) listing exactly what it wrote, removing the outputs the older
run's manifest lists that this one did not produce. ``rollout.npz`` and ``metrics.json`` carry the
same ``run_id``; readers refuse a pair that does not match.
"""

from __future__ import annotations

import contextlib
import importlib.metadata
import json
import platform
import zipfile
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from carform_mj import backends, estimates, force_switch, io, metrics, validation
from carform_mj.rollout import RUN_ID, Rollout, RolloutError
from carform_mj.rollout import run_id as rollout_run_id
from carform_mj.scenario import Scenario
from carform_mj.version import __version__

Extra = Callable[[Rollout, Path], list[Path]]
"""More outputs of a run (the CLI's video): called with the rollout and the staging folder to write
into; returns the paths written there. They are committed with the rest."""


def simulate(
    scenario: Scenario, backend: str = "kinematic", *, progress: Callable[[float], None] | None = None
) -> Rollout:
    """Roll the scenario out on ``backend`` (one of :data:`carform_mj.backends.BACKENDS`) and return the
    recorded :class:`Rollout`."""
    return backends.get(backend).simulate(scenario, progress=progress)


def versions(backend: str = "kinematic") -> dict[str, str]:
    """Versions of the software that produced a result of ``backend`` (written into metrics.json):
    those of its :attr:`~carform_mj.backends.Backend.PACKAGES` too (MuJoCo's where it drives the MuJoCo
    cars, MuJoCo Warp's on the warp backend), by their distribution names.

    Raises:
        ValueError: for an unknown backend (:func:`carform_mj.backends.get`).
    """
    import numba

    out = {
        "carform_mj": __version__,
        "python": platform.python_version(),
        "numpy": np.__version__,
        "numba": numba.__version__,
    }
    for package in backends.get(backend).PACKAGES:
        try:
            out[package] = importlib.metadata.version(package)
        except importlib.metadata.PackageNotFoundError:  # an optional backend's: it refuses to run
            out[package] = "not installed"
    return out


@dataclass
class RunResult:
    """What :func:`run` produced."""

    out_dir: Path
    rollout: Rollout
    metrics: dict[str, Any]
    files: list[Path] = field(default_factory=list)
    """The outputs written (not counting the folder's manifest, :data:`carform_mj.io.MANIFEST`)."""
    removed: list[Path] = field(default_factory=list)
    """Outputs of the older run (listed in its manifest) that were removed from ``out_dir``, not
    made this time."""


def default_out_dir(scenario: Scenario) -> Path:
    """``./renders/NAME/``, relative to the current working directory (in a clone's root, the
    top-level ``renders/``); never inside the installed package."""
    return Path.cwd() / "renders" / scenario.name


def summarize(
    scenario: Scenario, rollout: Rollout, backend: str, error: str | None = None, run_id: str | None = None
) -> dict[str, Any]:
    """``metrics.json`` content: :func:`metrics.compute` plus provenance (and the error, if any).

    ``completed`` says only that the simulation ran to its end; ``outcome`` whether it converged
    and, if not, why (:func:`carform_mj.metrics.outcome`, or ``"stopped early"``).
    """
    summary = metrics.compute(rollout, tol=scenario.metrics.tol)
    summary.update(
        run_id=run_id,
        scenario=scenario.name,
        scenario_table=scenario.table,
        backend=backend,
        seed=scenario.seed,
        versions=versions(backend),
        interpretation=interpretation(scenario),
        completed=error is None,
        error=error,
    )
    if error is not None:  # stopped before its end: whatever the samples say, it did not converge
        converged = None if scenario.control.open_loop else False  # open loop: still does not apply
        summary["outcome"] = {**summary["outcome"], "converged": converged, "reason": "stopped early"}
    return summary


def interpretation(scenario: Scenario) -> dict[str, Any]:
    """``metrics.json``'s ``interpretation``: the law's variant (``law``, ``feedforward``,
    ``steer_feedback``), each ``None`` in open-loop mode, which runs no law (``mode`` says so)."""
    c = scenario.control
    if c.open_loop:
        return {"mode": c.mode, "law": None, "feedforward": None, "steer_feedback": None}
    return {"law": c.law, "feedforward": c.feedforward, "steer_feedback": c.steer_feedback}


def write_outputs(
    scenario: Scenario,
    rollout: Rollout,
    out_dir: Path,
    backend: str,
    *,
    plots: bool,
    error: str | None = None,
    phase: Callable[[str], None] | None = None,
) -> tuple[dict[str, Any], list[Path]]:
    """Write ``rollout.npz``, ``metrics.json`` and the figures into ``out_dir``; the rollout first, so
    that a later failure (plotting) never loses the simulation. Both files get the same ``run_id``
    (:func:`carform_mj.rollout.run_id` of the rollout, the scenario table, the backend and the error).

    ``phase`` is told each long step before it starts (``"metrics"``, ``"figures"``).
    """
    rid = rollout_run_id(rollout, table=scenario.table, backend=backend, error=error)
    files = [rollout.save(out_dir / "rollout.npz", run_id=rid)]
    if phase is not None:
        phase("metrics")
    summary = summarize(scenario, rollout, backend, error, run_id=rid)
    files.append(io.write_json(out_dir / "metrics.json", summary))
    if plots and len(rollout.t) > 1 and phase is not None:
        phase("figures")
    if plots and len(rollout.t) > 1:
        from carform_mj import plots as plots_mod

        files += plots_mod.write_figures(
            rollout,
            out_dir,
            name=scenario.name,
            mode=scenario.control.mode,
            leader=_leader(scenario),
            wheelbase=scenario.vehicle_array("l3"),
            half_track=scenario.vehicle_array("l1"),
        )
        if scenario.num_robots > 1:
            safety = None if scenario.avoidance is None else scenario.avoidance.safety
            files.append(plots_mod.write_distance_figure(
                {backend: rollout}, out_dir / f"{scenario.name}_distance.png", name=scenario.name,
                safety=safety))  # fmt: skip
    return summary, files


def _leader(scenario: Scenario) -> int | None:
    return scenario.control.leader if scenario.control.mode == "marching" else None


class OutOfMemory(MemoryError):
    """A ``MemoryError`` whose message says what is known to take the memory (:func:`out_of_memory`);
    the command line prints it as it is."""


MEMORY_CAUSE_FRACTION = 0.1
"""A run estimated (:func:`carform_mj.estimates.estimate`) to need at least this fraction of the
machine's memory is taken to have run out of memory for what the estimate says takes it (the
network channel's history, the recorded samples), and the message names that key; below it, the
estimate cannot explain the failure, and the message names none."""


def out_of_memory(scenario: Scenario, backend: str, err: MemoryError) -> OutOfMemory:
    """``err`` (raised while running ``scenario`` on ``backend``) as an :class:`OutOfMemory` whose
    message names the key that asks for the memory where the estimate shows one (``network.delay``
    for the channel's history, ``duration`` for the recorded samples), else none: the run is then
    estimated small, and the machine had less memory free than that."""
    if isinstance(err, OutOfMemory):
        return err
    est = estimates.estimate(scenario, backends.get(backend).COST)
    total = estimates.machine_memory()
    detail = f"out of memory ({err})" if str(err) else "out of memory"
    size = validation.format_bytes
    if est.memory >= MEMORY_CAUSE_FRACTION * total and est.channel > est.memory / 2:
        return OutOfMemory(
            f"network.{est.delay}: {detail}: the channel keeps every α sent within the delay, about "
            f"{size(est.channel)} for {est.what}, on a machine of {size(total)}; shorten the delay or "
            "raise network.period"
        )
    if est.memory >= MEMORY_CAUSE_FRACTION * total:
        return OutOfMemory(
            f"duration: {detail}: {est.what} needs about {size(est.memory)} of memory, on a machine of "
            f"{size(total)}; shorten it, raise sim.record_dt or use fewer robots"
        )
    return OutOfMemory(
        f"{detail} while running {scenario.name} on {backend}, estimated at only {size(est.memory)} of "
        f"the {size(total)} this machine has: free some memory and run again"
    )


class SimulationError(RuntimeError):
    """A rollout stopped early (e.g. a MuJoCo warning); what it recorded was written to ``out_dir``."""

    def __init__(self, message: str, out_dir: Path) -> None:
        super().__init__(message)
        self.out_dir = out_dir


def preflight(scenario: Scenario, backend: str) -> list[str]:
    """What makes a run of ``scenario`` on ``backend`` unsafe to start, one message per problem.

    * the backend's own (:meth:`carform_mj.backends.Backend.preflight`: e.g. the kinematic RK4
      step beyond its stability limit, robots whose chassis overlap at t = 0 in physics);
    * a run estimated above :data:`carform_mj.estimates.MAX_RUN_MEMORY_FRACTION` of the machine's
      memory or :data:`carform_mj.estimates.MAX_RUN_SECONDS` (:func:`carform_mj.estimates.estimate`).

    :func:`run` and :func:`compare` refuse such a run unless forced (``--force``,
    :func:`carform_mj.force_switch.forcing`).

    Raises:
        ValueError: for an unknown backend (:func:`carform_mj.backends.get`).
    """
    module = backends.get(backend)
    problems = list(module.preflight(scenario))
    problem = estimates.estimate(scenario, module.COST).refusal()
    if problem is not None:
        problems.append(problem)
    return problems


def check_start(scenario: Scenario, backend: str) -> None:
    """Raise what ``backend`` cannot run at all (its module's ``check``, forced or not), then the
    first :func:`preflight` problem unless forced, as a ``ValueError``."""
    backends.get(backend).check(scenario)
    if force_switch.forced():
        return
    problems = preflight(scenario, backend)
    if problems:
        raise ValueError(f"{problems[0]} (or pass --force to run it anyway)")


RUN_FIGURES = ("trajectories", "error", "controls", "steering", "distance", "final")
"""The figures of a run, ``NAME_KIND.png`` (:mod:`carform_mj.plots`, and the video's last still)."""
COMPARE_FIGURES = ("compare_paths", "compare_error", "compare_controls", "compare_steering", "ladder_paths")
"""The figures of a comparison, ``NAME_KIND.png``; its video is ``NAME_compare.mp4`` (and ``.gif``,
``NAME_compare_final.png``)."""


def run_outputs(name: str) -> frozenset[str]:
    """Every name a run of scenario ``name`` may write into its folder (the manifest included)."""
    return frozenset(
        {"rollout.npz", "metrics.json", io.MANIFEST, f"{name}.mp4", f"{name}.gif"}
        | {f"{name}_{kind}.png" for kind in RUN_FIGURES}
    )


def compare_outputs(name: str, folders: Iterable[str] = ()) -> frozenset[str]:
    """Every name a comparison of scenario ``name`` may write into its folder, with its run ``folders``."""
    video = f"{name}_compare"
    return frozenset(
        {"compare.json", io.MANIFEST, f"{video}.mp4", f"{video}.gif", f"{video}_final.png", *folders}
        | {f"{name}_{kind}.png" for kind in COMPARE_FIGURES}
    )


def legacy_outputs(folder: Path) -> frozenset[str] | None:
    """The outputs in ``folder`` of a run written before manifests (:data:`carform_mj.io.Legacy`).

    A run folder is one with a ``metrics.json`` naming its ``scenario`` and ``run_id`` beside a
    ``rollout.npz``; its outputs are those two and the files of :func:`run_outputs` (the exact
    names of its figures and video). A comparison folder is one with a ``compare.json`` naming its
    ``scenario`` and ``run_ids``; its outputs are that file, the names of :func:`compare_outputs`
    and the run folders of its ``run_ids``. Nothing else is taken for an output.
    """
    names: set[str] = set()
    summary = _json_object(folder / "metrics.json")
    if (
        isinstance(summary.get("scenario"), str)
        and isinstance(summary.get(RUN_ID), str)
        and (folder / "rollout.npz").is_file()
    ):
        names |= run_outputs(summary["scenario"]) - {io.MANIFEST}
    summary = _json_object(folder / "compare.json")
    ids = summary.get("run_ids")
    if isinstance(summary.get("scenario"), str) and isinstance(ids, dict):
        runs = [n for n in ids if isinstance(n, str) and n and "/" not in n and n not in (".", "..")]
        names |= compare_outputs(summary["scenario"], runs) - {io.MANIFEST}
    return frozenset(names) if names else None


def _json_object(path: Path) -> dict[str, Any]:
    """``path``'s JSON object, or ``{}`` if it is missing, unreadable, too big or not an object."""
    try:
        if not path.is_file() or path.stat().st_size > 64 << 20:
            return {}
        value = json.loads(path.read_bytes().decode("utf-8"))
    except (OSError, ValueError, RecursionError):
        return {}
    return value if isinstance(value, dict) else {}


SWEEP_WRITER = "carform sweep"
"""``written_by`` of a sweep folder's manifest: a run never writes into such a folder, a sweep only
into such a folder (or a new, an empty or, forced, a foreign one)."""


def check_out(
    out_dir: Path | str,
    writes: Iterable[str],
    *,
    option: str = "--out",
    sweep: bool = False,
    legacy: io.Legacy = legacy_outputs,
) -> io.Ownership:
    """Refuse, before anything runs, an ``out_dir`` that is not this project's to write.

    ``out_dir`` may be missing, empty, hold a run of this project (its manifest, or an older
    version's run: ``legacy``, by default :func:`legacy_outputs`) or, when forced (``--force``,
    :func:`carform_mj.force_switch.forced`), the files of someone else, which the run then writes beside
    (:func:`carform_mj.io.check_folder`). No entry of someone else under a name in ``writes`` is
    ever overwritten, forced or not. ``sweep``: the check of a sweep's folder
    (:mod:`carform_mj.sweep`, its ``legacy`` recognising a sweep by its ``sweep.json``): the
    folder must hold a sweep, not a run; without it, a folder whose manifest is a sweep's
    (:data:`SWEEP_WRITER`) is refused, forced or not, as a sweep's results are not a run's to replace.

    Raises:
        ValueError: one line naming the folder and the way out (``--force`` or another ``--out``).
    """
    if not str(out_dir).strip():
        example = "renders/sweeps/NAME" if sweep else "renders/NAME"
        raise ValueError(
            f"{option}: an empty path names the current folder; give a folder, e.g. {option} {example}"
        )
    names = frozenset(writes)

    def accepts(record: Any) -> bool:
        return (record.get("written_by") == SWEEP_WRITER) == sweep

    return io.check_folder(
        Path(out_dir), names.__contains__, legacy=legacy, force=force_switch.forced(), option=option,
        accepts=accepts, command=SWEEP_WRITER if sweep else "a run",
    )  # fmt: skip


def _stage(out_dir: Path, writes: Iterable[str]) -> io.StagedFolder:
    """Check that ``out_dir`` is ours to write (:func:`check_out`), remove what dead runs left in it,
    then open its staging folder (the writability check)."""
    if out_dir.exists() and not out_dir.is_dir():
        raise ValueError(f"--out: {out_dir} exists and is not a folder; choose another path")
    check_out(out_dir, writes)
    io.remove_stale(out_dir)
    return io.StagedFolder(out_dir)


def _commit(stage: io.StagedFolder, record: dict[str, Any], removed: list[Path]) -> None:
    """Commit ``stage`` with a manifest of ``record`` and the run id(s) its summary holds."""
    if record["written_by"] == "carform compare":
        record["run_ids"] = _json_object(stage.path / "compare.json").get("run_ids")
    else:
        record[RUN_ID] = _recorded_id(stage.path / "metrics.json")
    stage.commit(record, legacy=legacy_outputs)
    removed += stage.removed


def _record(command: str, scenario: Scenario, backend: str | None = None) -> dict[str, Any]:
    """What a manifest says wrote the folder: the command, the package's version, the scenario."""
    out: dict[str, Any] = {"written_by": f"carform {command}", "carform_mj": __version__}
    out["scenario"] = scenario.name
    if backend is not None:
        out["backend"] = backend
    return out


def _lost(err: OSError, stage: io.StagedFolder, what: str) -> OSError:
    """``err`` naming the final path, and saying what was not saved and that the folder is unchanged."""
    name = err.filename
    with contextlib.suppress(ValueError, TypeError):
        name = str(stage.final(name))
    message = (
        f"{err.strerror or err}; {what} was not saved and {stage.target} keeps what it held before; "
        "free some space (or choose another --out) and run again"
    )
    return type(err)(err.errno or 0, message, name)


def run(
    scenario: Scenario,
    *,
    backend: str = "kinematic",
    out_dir: Path | None = None,
    plots: bool = True,
    progress: Callable[[float], None] | None = None,
    extra: Extra | None = None,
    phase: Callable[[str], None] | None = None,
) -> RunResult:
    """Simulate, then write ``rollout.npz``, ``metrics.json``, (optionally) the figures and ``extra``.

    Before simulating: :func:`check_start`, stale temporary files removed, ``out_dir``'s
    writability checked. Every output goes to a staging folder first and all move into ``out_dir``
    together (older figures and videos this run did not make are removed, listed in
    :attr:`RunResult.removed`). If the backend stops early (a MuJoCo warning, a kinematic
    divergence), the samples it recorded are written all the same (``metrics.json`` has
    ``completed: false`` and the error) and a :class:`SimulationError` is raised. If ``extra``
    fails or the run is interrupted after ``rollout.npz`` and ``metrics.json`` were written, those
    and the finished figures are committed, then the error propagates; interrupted earlier,
    ``out_dir`` keeps what it held.

    Raises:
        ValueError: a :func:`preflight` problem (unless forced), or ``out_dir`` not a folder.
        OSError: a full disk or an unwritable ``out_dir``, naming the path and what was lost.
        SimulationError: the run stopped early (its record is in ``out_dir``).
    """
    if out_dir is not None and not str(out_dir).strip():
        check_out(out_dir, ())  # an empty path: the current folder, never meant
    out_dir = Path(out_dir) if out_dir is not None else default_out_dir(scenario)
    check_start(scenario, backend)
    removed: list[Path] = []
    record = _record("run", scenario, backend)
    with _stage(out_dir, run_outputs(scenario.name)) as stage:
        try:
            rollout = simulate(scenario, backend, progress=progress)
        except MemoryError as err:
            raise out_of_memory(scenario, backend, err) from None
        except RolloutError as err:
            partial = err.rollout
            if partial is None:
                raise
            what = f"the {partial.t[-1]:.2f} s recorded before the failure"
            try:
                write_outputs(
                    scenario, partial, stage.path, backend, plots=plots, error=str(err), phase=phase
                )
            except OSError as os_err:
                raise _lost(os_err, stage, what) from os_err
            _commit(stage, record, removed)
            raise SimulationError(f"{err}; {what} are in {out_dir}", out_dir) from err
        what = f"the {len(rollout.t)}-sample rollout ({rollout.t[-1]:.2f} s of {scenario.name})"
        files: list[Path] = []
        try:
            summary, files = write_outputs(scenario, rollout, stage.path, backend, plots=plots, phase=phase)
            if extra is not None:
                files += extra(rollout, stage.path)
        except OSError as err:
            raise _lost(err, stage, what) from err
        except BaseException as err:
            # An interrupt, a failed video: keep what is complete, if the run's pair is.
            if all((stage.path / f).is_file() for f in ("rollout.npz", "metrics.json")):
                _commit(stage, record, removed)
            if isinstance(err, MemoryError):  # the metrics or figures of a run that big
                raise out_of_memory(scenario, backend, err) from None
            raise
        _commit(stage, record, removed)
    final = [stage.final(f) for f in files]
    return RunResult(out_dir=out_dir, rollout=rollout, metrics=summary, files=final, removed=removed)


def compare(
    scenario: Scenario,
    *,
    out_dir: Path | None = None,
    plots: bool = True,
    progress: Callable[[str, float], None] | None = None,
    extra: Callable[[dict[str, Rollout], Path], list[Path]] | None = None,
    ladder: bool = False,
) -> dict[str, Any]:
    """Run the scenario on both backends from the same initial state and compare them.

    Writes ``kinematic/`` and ``physics/`` (each a full :func:`run` output), ``compare.json`` and
    the overlay figures ``NAME_compare_*.png`` into ``out_dir`` (default
    ``renders/NAME/compare/``), staged and moved into place together like :func:`run`'s outputs;
    ``compare.json`` records the ``run_ids`` of both runs. ``extra`` (the CLI's video) is called
    with both rollouts (``{"kinematic": ..., "physics": ...}``) and the staging folder. The physics
    cars cannot exceed their wheel-speed limit, so a robot without ``max_speed`` gets the physics
    model's effective bound in the kinematic run too, so that the comparison isolates what
    actuator and contact dynamics add (recorded in ``compare.json`` as ``kinematic_max_speed``).

    ``ladder``: run the seven rungs of :data:`LADDER` and the noise floor (:data:`FLOOR`) instead,
    each into its own folder (``ideal/``, ``kinematic/``, ``actuated/``, ``physics_through/``,
    ``physics/``, ``physics_slip/``, ``actuated_slip/``, ``physics_floor/``; ``progress`` and
    ``run_ids`` are keyed by these names), and add ``compare.json``'s ``ladder`` (one entry per
    rung, :func:`ladder_entry`) and ``floor``. Its ``physics/`` run has the contact tyre and
    crashing cars whatever the scenario's ``[physics] tyre`` and ``car_contacts``, and the plain
    keys compare ``kinematic/`` with it. ``extra`` gets every rung's rollout.
    """
    from carform_mj import world  # imports mujoco: only for a comparison

    if out_dir is not None and not str(out_dir).strip():
        check_out(out_dir, ())  # an empty path: the current folder, never meant
    out_dir = Path(out_dir) if out_dir is not None else default_out_dir(scenario) / "compare"
    speed = world.effective_max_speed(scenario)
    kin_scenario = scenario.replace(robots=[{**r, "max_speed": float(s)} for r, s in zip(
        scenario.table["robots"], speed, strict=True)])  # fmt: skip
    if ladder:
        runs = ladder_scenarios(scenario)
        try:  # what the actuated rungs cannot run, refused before any rung runs
            backends.get("actuated").check(runs["actuated"][1])
            backends.get("actuated").check(runs["actuated_slip"][1])
        except ValueError as err:
            why = str(err).split(";")[0]
            raise ValueError(
                f"--ladder: {why}, so its actuated rung cannot run {scenario.name}; compare without --ladder"
            ) from None
    else:
        runs = {"kinematic": ("kinematic", kin_scenario), "physics": ("physics", scenario)}
    for backend, sc in runs.values():
        check_start(sc, backend)
    removed: list[Path] = []
    record = _record("compare", scenario)
    check_compare_out(out_dir, scenario.name, runs)
    with _stage(out_dir, compare_outputs(scenario.name, runs)) as stage:
        results = {}
        for folder, (backend, sc) in runs.items():
            step = None if progress is None else (lambda t, b=folder: progress(b, t))
            try:
                results[folder] = run(
                    sc, backend=backend, out_dir=stage.path / folder, plots=plots, progress=step
                )
            except SimulationError as err:  # the record of the run that stopped is kept, in place
                _commit(stage, record, removed)
                raise SimulationError(
                    str(err).replace(str(err.out_dir), str(out_dir / folder)), out_dir / folder
                ) from err
        kin, phy = results["kinematic"].rollout, results["physics"].rollout
        summary = metrics.compare(kin, phy, tol=scenario.metrics.tol)
        summary.update(
            scenario=scenario.name,
            kinematic_max_speed=speed.tolist(),
            run_ids={b: r.metrics[RUN_ID] for b, r in results.items()},
        )
        if ladder:
            tol = scenario.metrics.tol
            summary["ladder"] = [
                ladder_entry(name, results[name].rollout, results[name].metrics, phy, tol=tol)
                for name in LADDER
            ]
            floor = results[FLOOR]
            summary["floor"] = {
                **ladder_entry(FLOOR, floor.rollout, floor.metrics, phy, tol=tol),
                "perturbation": {"robot": 1, "pose": "y", "delta": FLOOR_DELTA},
            }
        try:
            io.write_json(stage.path / "compare.json", summary)
            if plots:
                from carform_mj import plots as plots_mod

                plots_mod.write_comparison_figures(
                    kin,
                    phy,
                    stage.path,
                    name=scenario.name,
                    mode=scenario.control.mode,
                    leader=_leader(scenario),
                )
                if ladder:
                    plots_mod.write_ladder_figure(
                        {LADDER[name]: results[name].rollout for name in LADDER},
                        stage.path / f"{scenario.name}_ladder_paths.png",
                        name=scenario.name,
                        mode=scenario.control.mode,
                    )
            if extra is not None:
                extra({b: r.rollout for b, r in results.items()}, stage.path)
        except OSError as err:
            raise _lost(err, stage, f"the comparison of {scenario.name}") from err
        except BaseException:
            if (stage.path / "compare.json").is_file():
                _commit(stage, record, removed)
            raise
        _commit(stage, record, removed)
    return summary


def check_compare_out(
    out_dir: Path | str, name: str, folders: Iterable[str], *, option: str = "--out"
) -> None:
    """:func:`check_out` for a comparison of scenario ``name``: its folder, and each of its run
    ``folders`` that already exists there (each must be a run of this project, or empty).

    Raises:
        ValueError: as :func:`check_out`, naming the folder that is refused.
    """
    claim = check_out(out_dir, compare_outputs(name, folders), option=option)
    if claim.state == io.MISSING:
        return
    for folder in folders:
        if (Path(out_dir) / folder).is_dir():
            check_out(Path(out_dir) / folder, run_outputs(name), option=option)


LADDER = {
    "ideal": "ideal",
    "kinematic": "ideal + speed bound",
    "actuated": "actuated",
    "physics_through": "physics (cars pass through)",
    "physics": "physics (contact tyre)",
    "physics_slip": "physics (slip tyre)",
    "actuated_slip": "actuated (slip tyre)",
}
"""The rungs of ``carform compare --ladder``, in order: folder (and ``compare.json`` name) -> label.

``ideal``: the kinematic backend on the scenario as written; ``kinematic``: the same with every
robot's ``max_speed`` set to the physics cars' bound (:func:`carform_mj.world.effective_max_speed`),
as a plain comparison runs it; ``actuated``: the actuated backend; ``physics_through``: MuJoCo
with ``[physics] car_contacts = false``, the cars passing through each other as the actuated ones
do; ``physics``: MuJoCo with ``tyre = "contact"`` and crashing cars, the reference every rung is
measured against; ``physics_slip``: MuJoCo with ``tyre = "slip"``; ``actuated_slip``: the actuated
backend with ``tyre = "slip"``, its dynamic body (:mod:`carform_mj.dynamics`), the model of
``physics_slip``."""

FLOOR = "physics_floor"
"""The noise floor's folder: ``physics`` from a start with robot 1's y moved by :data:`FLOOR_DELTA`."""

FLOOR_DELTA = 1e-5
"""[m] The floor's start perturbation (robot 1's y): the saturated transient is chaotic, so a
rung's deviation means something only beside physics' own spread."""


def _with_tyre(scenario: Scenario, tyre: str, car_contacts: bool = True) -> Scenario:
    """``scenario`` with ``[physics] tyre = tyre`` and ``car_contacts``; the contact tyre drops the
    slip tyre's stiffness. The default ``car_contacts = true`` is written only over a file's own
    key, so that a rung's table (and so its ``run_id``) is the one it had before the key existed."""
    table = dict(scenario.table.get("physics", {}))
    table["tyre"] = tyre
    if not car_contacts or "car_contacts" in table:
        table["car_contacts"] = car_contacts
    if tyre != "slip":
        table.pop("tyre_stiffness", None)
    return scenario.replace(physics=table)


def ladder_scenarios(scenario: Scenario) -> dict[str, tuple[str, Scenario]]:
    """The runs of ``carform compare --ladder``: folder -> (backend, scenario), the :data:`LADDER`
    rungs in order, then :data:`FLOOR`."""
    from carform_mj import world  # imports mujoco

    speed = world.effective_max_speed(scenario)
    robots = scenario.table["robots"]
    bounded = scenario.replace(
        robots=[{**r, "max_speed": float(s)} for r, s in zip(robots, speed, strict=True)]
    )
    contact = _with_tyre(scenario, "contact")
    pose = [float(x) for x in robots[0]["pose"]]
    pose[1] += FLOOR_DELTA
    moved = contact.replace(robots=[{**robots[0], "pose": pose}, *robots[1:]])
    return {
        "ideal": ("kinematic", scenario),
        "kinematic": ("kinematic", bounded),
        "actuated": ("actuated", contact),
        "physics_through": ("physics", _with_tyre(scenario, "contact", car_contacts=False)),
        "physics": ("physics", contact),
        "physics_slip": ("physics", _with_tyre(scenario, "slip")),
        "actuated_slip": ("actuated", _with_tyre(scenario, "slip")),
        FLOOR: ("physics", moved),
    }


def ladder_entry(
    name: str, rollout: Rollout, run_metrics: dict[str, Any], reference: Rollout, *, tol: float
) -> dict[str, Any]:
    """One rung of ``compare.json``'s ``ladder``: ``rollout``'s α deviation from ``reference``
    (physics with the contact tyre; :func:`carform_mj.metrics.compare`: RMS and max [m] over all
    samples and robots, and per robot) and the rung's own outcome from its ``metrics.json``."""
    dev = metrics.compare(reference, rollout, tol=tol)
    return {
        "rung": name,
        "label": LADDER.get(name, "physics, start moved by 10 µm"),
        "backend": run_metrics["backend"],
        "run_id": run_metrics[RUN_ID],
        "alpha_deviation_rms": dev["alpha_deviation_rms"],
        "alpha_deviation_max": dev["alpha_deviation_max"],
        "converged": run_metrics["outcome"]["converged"],
        "reason": run_metrics["outcome"]["reason"],
        "convergence_time": run_metrics["convergence_time"],
        "last_saturated_time": run_metrics["last_saturated_time"],
        "final_error_max": run_metrics["final_error_max"],
        "robots": [
            {
                k: r[k]
                for k in ("robot", "alpha_deviation_rms", "alpha_deviation_max", "alpha_deviation_max_time")
            }
            for r in dev["robots"]
        ],
    }


def check_compare(run_dir: Path) -> dict[str, Any]:
    """Read a comparison folder's ``compare.json`` and check that every run it names is there.

    Each folder of ``run_ids`` must hold a ``metrics.json`` and a ``rollout.npz`` with that run's
    id, and a ladder's every rung and its floor must be among them, so that an interrupted copy,
    a folder with a rung removed or one mixing two comparisons is refused.

    Returns:
        ``compare.json``'s content.

    Raises:
        ValueError: naming the folder, what is wrong, and to run ``carform compare`` again.
    """
    run_dir = Path(run_dir)
    path = run_dir / "compare.json"
    again = "run carform compare again into it"
    try:
        summary = json.loads(path.read_bytes().decode("utf-8"))
    except FileNotFoundError:
        raise ValueError(
            f"{run_dir}: no compare.json (not a comparison folder, or interrupted); {again}"
        ) from None
    except (OSError, ValueError, RecursionError) as err:
        raise ValueError(f"{path}: not readable ({type(err).__name__}); {again}") from None
    ids = summary.get("run_ids") if isinstance(summary, dict) else None
    if not isinstance(ids, dict):
        raise ValueError(f"{path}: no run_ids (written before run ids, or damaged); {again}")
    wanted = {"kinematic", "physics"}
    if "ladder" in summary:
        try:
            wanted |= {e["rung"] for e in summary["ladder"]} | {summary["floor"]["rung"]}
        except (KeyError, TypeError):
            raise ValueError(f"{path}: its ladder is damaged; {again}") from None
    for folder in sorted(wanted | set(ids)):
        found = [
            _recorded_id(run_dir / folder / "metrics.json"),
            _recorded_id(run_dir / folder / "rollout.npz"),
        ]
        if not (run_dir / folder).is_dir():
            raise ValueError(f"{run_dir}: {folder}/ is missing (an interrupted or incomplete copy); {again}")
        if folder not in ids or found != [ids[folder]] * 2:
            raise ValueError(
                f"{run_dir}: compare.json and the run in {folder}/ come from different comparisons "
                f"(an interrupted, incomplete or mixed copy); {again}"
            )
    return summary


def _recorded_id(path: Path) -> str | None:
    """The ``run_id`` a ``metrics.json`` or ``rollout.npz`` holds; ``None`` if missing or unreadable."""
    try:
        if path.suffix == ".npz":
            with np.load(path, allow_pickle=False) as z:
                return str(z[RUN_ID]) if RUN_ID in z.files else None
        value = json.loads(path.read_bytes().decode("utf-8")).get(RUN_ID)
    except (OSError, ValueError, AttributeError, RecursionError, KeyError, EOFError, zipfile.BadZipFile):
        return None
    return value if isinstance(value, str) else None
