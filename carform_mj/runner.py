"""Run a scenario on a backend and write its outputs (``rollout.npz``, ``metrics.json``, figures)."""

from __future__ import annotations

import platform
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

import carform_mj
from carform_mj import io, kinematic, kinematics, metrics
from carform_mj.control import sat
from carform_mj.rollout import Rollout
from carform_mj.scenario import Scenario

BACKENDS = ("kinematic", "physics")


def reference(scenario: Scenario, t: np.ndarray, alpha: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """m(t) ``(T, 2)`` (NaN in formation mode) and each robot's desired α ``(T, N, 2)``.

    Marching: ``m(t) + d_i`` with ``d_i`` the desired offset of robot i from the leader.
    Formation: the shape anchored at the current α-centroid, so the error is the formation error
    up to translation (what the formation law controls).
    """
    graph = scenario.graph
    if scenario.trajectory is not None:
        m = scenario.trajectory.position(t)
        d = graph.relative_to(scenario.control.leader)
        return m, m[:, None, :] + d[None]
    centroid = alpha.mean(axis=1, keepdims=True)
    return np.full((len(t), 2), np.nan), centroid + graph.shape()[None]


def make_rollout(
    scenario: Scenario,
    t: np.ndarray,
    pose: np.ndarray,
    steer_state: np.ndarray,
    control: np.ndarray,
    *,
    alpha: np.ndarray | None = None,
    extras: dict[str, np.ndarray] | None = None,
) -> Rollout:
    """Assemble the rollout contract from what a backend recorded.

    Args:
        t: ``(T,)``; pose: ``(T, N, 4)`` with the physical steering angle; steer_state: ``(T, N)``
            anti-windup state; control: ``(T, N, 2)`` applied (v, u).
        alpha: ``(T, N, 2)`` measured control points; computed from ``pose`` by eq. (6) if omitted.
        extras: backend diagnostics. Both backends also get ``chassis_distance`` ``(T,)`` [m], the
            smallest chassis-to-chassis footprint distance (0 while two overlap), and
            ``chassis_pair`` ``(T, 2)``, the 0-based robots it is between
            (:func:`carform_mj.metrics.chassis_distance`).
    """
    if alpha is None:
        alpha = kinematics.alpha(pose, scenario.vehicle_array("l3"), scenario.vehicle_array("e"))
    ref, alpha_ref = reference(scenario, t, alpha)
    shape = kinematics.footprint(*(scenario.vehicle_array(k) for k in ("l1", "l3", "wheel_radius")))
    gap, pair = metrics.chassis_distance(pose, shape)
    extras = {**(extras or {}), "chassis_distance": gap, "chassis_pair": pair}
    return Rollout(
        t=t,
        pose=pose,
        alpha=alpha,
        control=control,
        ref=ref,
        alpha_ref=alpha_ref,
        steer_state=steer_state,
        steer_limit=scenario.vehicle_array("steer_limit"),
        extras=extras,
    )


def simulate(
    scenario: Scenario, backend: str = "kinematic", *, progress: Callable[[float], None] | None = None
) -> Rollout:
    """Roll the scenario out on ``backend`` and return the recorded :class:`Rollout`."""
    if backend not in BACKENDS:
        raise ValueError(f"backend: {backend!r} is not available; use one of {BACKENDS}")
    if backend == "physics":
        from carform_mj import physics  # imports mujoco: only when asked for

        return physics.simulate(scenario, progress=progress)
    result = kinematic.simulate(
        scenario.controller(),
        scenario.trajectory,
        scenario.poses,
        scenario.duration,
        dt=scenario.sim.dt,
        record_dt=scenario.sim.record_dt,
        progress=progress,
        network=scenario.network,
        seed=scenario.seed,
    )
    state = result.state[0]
    pose = state.copy()
    pose[..., 3] = sat(state[..., 3], scenario.vehicle_array("steer_limit"))
    return make_rollout(scenario, result.t, pose, state[..., 3].copy(), result.control[0])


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
    """``metrics.json`` content: :func:`metrics.compute` plus provenance (and the error, if any)."""
    summary = metrics.compute(rollout, tol=scenario.metrics.tol)
    summary.update(
        scenario=scenario.name,
        scenario_table=scenario.table,
        backend=backend,
        seed=scenario.seed,
        versions=versions(backend),
        interpretation={
            "feedforward": scenario.control.feedforward,
            "steer_feedback": scenario.control.steer_feedback,
        },
        completed=error is None,
        error=error,
    )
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
    except RuntimeError as err:
        partial = getattr(err, "rollout", None)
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
    from carform_mj import physics

    out_dir = Path(out_dir) if out_dir is not None else default_out_dir(scenario) / "compare"
    speed = physics.effective_max_speed(scenario)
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
