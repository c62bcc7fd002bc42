"""Run a scenario on a backend and write its outputs (``rollout.npz``, ``metrics.json``, figures)."""

from __future__ import annotations

import platform
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

import carform_mj
from carform_mj import backends, io, metrics
from carform_mj.backends import BACKENDS as BACKENDS  # re-exported: the CLI's choices
from carform_mj.rollout import Rollout, RolloutError
from carform_mj.rollout import make_rollout as make_rollout  # their home before 0.2
from carform_mj.rollout import reference as reference
from carform_mj.scenario import Scenario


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
    if backend == "physics":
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


def default_out_dir(scenario: Scenario) -> Path:
    """``./renders/NAME/``, relative to the current working directory (in a clone's root, the
    top-level ``renders/``); never inside the installed package."""
    return Path.cwd() / "renders" / scenario.name


def summarize(scenario: Scenario, rollout: Rollout, backend: str, error: str | None = None) -> dict[str, Any]:
    """``metrics.json`` content: :func:`metrics.compute` plus provenance (and the error, if any).

    ``completed`` says only that the simulation ran to its end; ``outcome`` whether it converged
    and, if not, why (:func:`carform_mj.metrics.outcome`, or ``"stopped early"``).
    """
    summary = metrics.compute(rollout, tol=scenario.metrics.tol)
    summary.update(
        scenario=scenario.name,
        scenario_table=scenario.table,
        backend=backend,
        seed=scenario.seed,
        versions=versions(backend),
        interpretation={
            "law": scenario.control.law,
            "feedforward": scenario.control.feedforward,
            "steer_feedback": scenario.control.steer_feedback,
        },
        completed=error is None,
        error=error,
    )
    if error is not None:  # stopped before its end: whatever the samples say, it did not converge
        summary["outcome"] = {**summary["outcome"], "converged": False, "reason": "stopped early"}
    return summary


def write_outputs(
    scenario: Scenario,
    rollout: Rollout,
    out_dir: Path,
    backend: str,
    *,
    plots: bool,
    error: str | None = None,
) -> tuple[dict[str, Any], list[Path]]:
    """Write ``rollout.npz``, ``metrics.json`` and the figures; the rollout first, so that a later
    failure (plotting) never loses the simulation."""
    files = [rollout.save(out_dir / "rollout.npz")]
    summary = summarize(scenario, rollout, backend, error)
    files.append(io.write_json(out_dir / "metrics.json", summary))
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


def run(
    scenario: Scenario,
    *,
    backend: str = "kinematic",
    out_dir: Path | None = None,
    plots: bool = True,
    progress: Callable[[float], None] | None = None,
) -> RunResult:
    """Simulate, then write ``rollout.npz``, ``metrics.json`` and (optionally) the figures.

    Each file is written atomically. If the physics backend stops early, the samples it recorded
    are written all the same (``metrics.json`` has ``completed: false`` and the error) and a
    :class:`SimulationError` is raised.
    """
    out_dir = Path(out_dir) if out_dir is not None else default_out_dir(scenario)
    try:
        rollout = simulate(scenario, backend, progress=progress)
    except RolloutError as err:
        partial = err.rollout
        if partial is None:
            raise
        write_outputs(scenario, partial, out_dir, backend, plots=plots, error=str(err))
        raise SimulationError(
            f"{err}; the {partial.t[-1]:.2f} s recorded before are in {out_dir}", out_dir
        ) from err
    summary, files = write_outputs(scenario, rollout, out_dir, backend, plots=plots)
    return RunResult(out_dir=out_dir, rollout=rollout, metrics=summary, files=files)


def compare(
    scenario: Scenario,
    *,
    out_dir: Path | None = None,
    plots: bool = True,
    progress: Callable[[str, float], None] | None = None,
) -> dict[str, Any]:
    """Run the scenario on both backends from the same initial state and compare them.

    Writes ``kinematic/`` and ``physics/`` (each a full :func:`run` output), ``compare.json`` and
    the overlay figures ``NAME_compare_*.png`` into ``out_dir`` (default
    ``renders/NAME/compare/``). The physics cars cannot exceed their wheel-speed limit, so a robot
    without ``max_speed`` gets the physics model's effective bound in the kinematic run too, so
    that the comparison isolates what actuator and contact dynamics add (recorded in
    ``compare.json`` as ``kinematic_max_speed``).
    """
    from carform_mj import world  # imports mujoco: only for a comparison

    out_dir = Path(out_dir) if out_dir is not None else default_out_dir(scenario) / "compare"
    speed = world.effective_max_speed(scenario)
    kin_scenario = scenario.replace(robots=[{**r, "max_speed": float(s)} for r, s in zip(
        scenario.table["robots"], speed, strict=True)])  # fmt: skip
    results = {}
    for backend, sc in (("kinematic", kin_scenario), ("physics", scenario)):
        step = None if progress is None else (lambda t, b=backend: progress(b, t))
        results[backend] = run(sc, backend=backend, out_dir=out_dir / backend, plots=plots, progress=step)
    kin, phy = results["kinematic"].rollout, results["physics"].rollout
    summary = metrics.compare(kin, phy, tol=scenario.metrics.tol)
    summary.update(scenario=scenario.name, kinematic_max_speed=speed.tolist())
    io.write_json(out_dir / "compare.json", summary)
    if plots:
        from carform_mj import plots as plots_mod

        plots_mod.write_comparison_figures(kin, phy, out_dir, name=scenario.name, mode=scenario.control.mode,
                                           leader=_leader(scenario))  # fmt: skip
    return summary
