"""Run a scenario on a backend and write its outputs (``rollout.npz``, ``metrics.json``, figures).

An output folder changes as a unit (docs/outputs.md): :func:`run` checks the scenario before it
simulates (:func:`preflight`), removes the temporary files dead runs left, writes every output
into a staging folder inside ``out_dir`` (:class:`carform_mj.io.StagedFolder`; creating it checks
that ``out_dir`` is writable before any simulation) and moves them into place together at the end,
removing the figures and videos of an older run that this one did not produce. ``rollout.npz`` and
``metrics.json`` carry the same ``run_id``; readers refuse a pair that does not match.
"""

from __future__ import annotations

import contextlib
import json
import platform
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

import carform_mj
from carform_mj import backends, config, io, kinematics, metrics
from carform_mj import scenario as scn
from carform_mj.backends import BACKENDS as BACKENDS  # re-exported: the CLI's choices
from carform_mj.rollout import RUN_ID, Rollout, RolloutError
from carform_mj.rollout import make_rollout as make_rollout  # their home before 0.2
from carform_mj.rollout import reference as reference
from carform_mj.rollout import run_id as rollout_run_id
from carform_mj.scenario import Scenario

Extra = Callable[[Rollout, Path], list[Path]]
"""More outputs of a run (the CLI's video): called with the rollout and the staging folder to write
into; returns the paths written there. They are committed with the rest."""


def simulate(
    scenario: Scenario, backend: str = "kinematic", *, progress: Callable[[float], None] | None = None
) -> Rollout:
    """Roll the scenario out on ``backend`` (:data:`BACKENDS`) and return the recorded :class:`Rollout`."""
    return backends.get(backend).simulate(scenario, progress=progress)


def versions(backend: str = "kinematic") -> dict[str, str]:
    """Versions of the software that produced a result (written into metrics.json)."""
    import numba

    out = {
        "carform_mj": carform_mj.__version__,
        "python": platform.python_version(),
        "numpy": np.__version__,
        "numba": numba.__version__,
    }
    if backend in ("physics", "actuated"):  # the actuated backend reads its constants from the MJCF
        import mujoco

        out["mujoco"] = mujoco.__version__
    return out


@dataclass
class RunResult:
    """What :func:`run` produced."""

    out_dir: Path
    rollout: Rollout
    metrics: dict[str, Any]
    files: list[Path] = field(default_factory=list)
    removed: list[Path] = field(default_factory=list)
    """Figures and videos of an older run that were removed from ``out_dir`` (not made this time)."""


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


class SimulationError(RuntimeError):
    """A rollout stopped early (e.g. a MuJoCo warning); what it recorded was written to ``out_dir``."""

    def __init__(self, message: str, out_dir: Path) -> None:
        super().__init__(message)
        self.out_dir = out_dir


def preflight(scenario: Scenario, backend: str) -> list[str]:
    """What makes a run of ``scenario`` on ``backend`` unsafe to start, one message per problem.

    * the kinematic backend's RK4 step beyond its stability limit (:func:`carform_mj.scenario.rk4_bound`);
    * physics: robots whose chassis overlap at t = 0 (MuJoCo would push them apart at once);
    * a run estimated above :data:`carform_mj.scenario.MAX_RUN_MEMORY_FRACTION` of the machine's
      memory or :data:`carform_mj.scenario.MAX_RUN_SECONDS` (:func:`carform_mj.scenario.estimate`).

    :func:`run` and :func:`compare` refuse such a run unless forced (``--force``,
    :func:`carform_mj.config.forcing`).
    """
    problems = []
    if backend == "kinematic":
        problem = scn.rk4_bound(scenario)
        if problem is not None:
            problems.append(problem)
    if backend == "physics" and scenario.num_robots > 1:
        problem = overlapping_start(scenario)
        if problem is not None:
            problems.append(problem)
    problem = scn.estimate(scenario, backend).refusal()
    if problem is not None:
        problems.append(problem)
    return problems


def overlapping_start(scenario: Scenario) -> str | None:
    """A message naming two robots whose chassis footprints overlap at t = 0, or ``None``."""
    shape = kinematics.footprint(*(scenario.vehicle_array(k) for k in ("l1", "l3", "wheel_radius")))
    pose = scenario.poses.copy()
    pose[:, 3] = 0.0  # the chassis does not turn with the steering
    gap, pair = metrics.chassis_distance(pose[None], shape)
    if not gap[0] <= 0.0:
        return None
    a, b = (int(i) + 1 for i in pair[0])
    same = (
        " (identical poses)" if np.array_equal(scenario.poses[a - 1, :3], scenario.poses[b - 1, :3]) else ""
    )
    return (
        f"robots[{a}].pose: robots {a} and {b} start with overlapping chassis{same}, which physics "
        "pushes apart at t = 0; move them apart (kinematics.footprint gives each chassis)"
    )


def check_start(scenario: Scenario, backend: str) -> None:
    """Raise the first :func:`preflight` problem as a ``ValueError`` unless forced."""
    if config.forced():
        return
    problems = preflight(scenario, backend)
    if problems:
        raise ValueError(f"{problems[0]} (or pass --force to run it anyway)")


def _old_name(folder: Path) -> str | None:
    """The scenario name of the run an output folder holds (``metrics.json`` / ``compare.json``)."""
    for name in ("metrics.json", "compare.json"):
        try:
            value = json.loads((folder / name).read_text(encoding="utf-8")).get("scenario")
        except (OSError, ValueError, AttributeError):
            continue
        if isinstance(value, str):
            return value
    return None


def _stage(out_dir: Path) -> io.StagedFolder:
    """Remove what dead runs left in ``out_dir``, then open its staging folder (the writability check)."""
    if out_dir.exists() and not out_dir.is_dir():
        raise ValueError(f"--out: {out_dir} exists and is not a folder; choose another path")
    io.remove_stale(out_dir)
    return io.StagedFolder(out_dir)


def _commit(stage: io.StagedFolder, scenario: Scenario, removed: list[Path]) -> None:
    names = {scenario.name, _old_name(stage.target) or ""}
    stage.commit(stale_prefixes=sorted(names), stale_files=("rollout.npz", "metrics.json", "compare.json"))
    removed += stage.removed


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
    out_dir = Path(out_dir) if out_dir is not None else default_out_dir(scenario)
    check_start(scenario, backend)
    removed: list[Path] = []
    with _stage(out_dir) as stage:
        try:
            rollout = simulate(scenario, backend, progress=progress)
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
            _commit(stage, scenario, removed)
            raise SimulationError(f"{err}; {what} are in {out_dir}", out_dir) from err
        what = f"the {len(rollout.t)}-sample rollout ({rollout.t[-1]:.2f} s of {scenario.name})"
        files: list[Path] = []
        try:
            summary, files = write_outputs(scenario, rollout, stage.path, backend, plots=plots, phase=phase)
            if extra is not None:
                files += extra(rollout, stage.path)
        except OSError as err:
            raise _lost(err, stage, what) from err
        except BaseException:
            # An interrupt, a failed video: keep what is complete, if the run's pair is.
            if all((stage.path / f).is_file() for f in ("rollout.npz", "metrics.json")):
                _commit(stage, scenario, removed)
            raise
        _commit(stage, scenario, removed)
    final = [stage.final(f) for f in files]
    return RunResult(out_dir=out_dir, rollout=rollout, metrics=summary, files=final, removed=removed)


def compare(
    scenario: Scenario,
    *,
    out_dir: Path | None = None,
    plots: bool = True,
    progress: Callable[[str, float], None] | None = None,
    extra: Callable[[dict[str, Rollout], Path], list[Path]] | None = None,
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
    """
    from carform_mj import world  # imports mujoco: only for a comparison

    out_dir = Path(out_dir) if out_dir is not None else default_out_dir(scenario) / "compare"
    speed = world.effective_max_speed(scenario)
    kin_scenario = scenario.replace(robots=[{**r, "max_speed": float(s)} for r, s in zip(
        scenario.table["robots"], speed, strict=True)])  # fmt: skip
    for backend, sc in (("kinematic", kin_scenario), ("physics", scenario)):
        check_start(sc, backend)
    removed: list[Path] = []
    with _stage(out_dir) as stage:
        results = {}
        for backend, sc in (("kinematic", kin_scenario), ("physics", scenario)):
            step = None if progress is None else (lambda t, b=backend: progress(b, t))
            try:
                results[backend] = run(
                    sc, backend=backend, out_dir=stage.path / backend, plots=plots, progress=step
                )
            except SimulationError as err:  # the record of the run that stopped is kept, in place
                _commit(stage, scenario, removed)
                raise SimulationError(
                    str(err).replace(str(err.out_dir), str(out_dir / backend)), out_dir / backend
                ) from err
        kin, phy = results["kinematic"].rollout, results["physics"].rollout
        summary = metrics.compare(kin, phy, tol=scenario.metrics.tol)
        summary.update(
            scenario=scenario.name,
            kinematic_max_speed=speed.tolist(),
            run_ids={b: r.metrics[RUN_ID] for b, r in results.items()},
        )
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
            if extra is not None:
                extra({"kinematic": kin, "physics": phy}, stage.path)
        except OSError as err:
            raise _lost(err, stage, f"the comparison of {scenario.name}") from err
        except BaseException:
            if (stage.path / "compare.json").is_file():
                _commit(stage, scenario, removed)
            raise
        _commit(stage, scenario, removed)
    return summary
