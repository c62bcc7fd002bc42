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
from carform_mj.scenario import REPO_DIR, Scenario

BACKENDS = ("kinematic",)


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
    state: np.ndarray,
    control: np.ndarray,
    extras: dict[str, np.ndarray] | None = None,
) -> Rollout:
    """Assemble the rollout contract from recorded ``state`` ``(T, N, 4)`` (last column the
    anti-windup steering state) and applied ``control`` ``(T, N, 2)``."""
    limit = scenario.vehicle_array("steer_limit")
    pose = state.copy()
    pose[..., 3] = sat(state[..., 3], limit)
    alpha = kinematics.alpha(pose, scenario.vehicle_array("l3"), scenario.vehicle_array("e"))
    ref, alpha_ref = reference(scenario, t, alpha)
    return Rollout(
        t=t,
        pose=pose,
        alpha=alpha,
        control=control,
        ref=ref,
        alpha_ref=alpha_ref,
        steer_state=state[..., 3].copy(),
        steer_limit=limit,
        extras=extras or {},
    )


def simulate(
    scenario: Scenario, backend: str = "kinematic", *, progress: Callable[[float], None] | None = None
) -> Rollout:
    """Roll the scenario out on ``backend`` and return the recorded :class:`Rollout`."""
    if backend not in BACKENDS:
        raise ValueError(f"backend: {backend!r} is not available; use one of {BACKENDS}")
    result = kinematic.simulate(
        scenario.controller(),
        scenario.trajectory,
        scenario.poses,
        scenario.duration,
        dt=scenario.sim.dt,
        record_dt=scenario.sim.record_dt,
        progress=progress,
    )
    return make_rollout(scenario, result.t, result.state[0], result.control[0])


def versions() -> dict[str, str]:
    """Versions of the software that produced a result (written into metrics.json)."""
    import numba

    return {
        "carform_mj": carform_mj.__version__,
        "python": platform.python_version(),
        "numpy": np.__version__,
        "numba": numba.__version__,
    }


@dataclass
class RunResult:
    """What :func:`run` produced."""

    out_dir: Path
    rollout: Rollout
    metrics: dict[str, Any]
    files: list[Path] = field(default_factory=list)


def default_out_dir(scenario: Scenario) -> Path:
    """``renders/NAME/`` at the top of the repository."""
    return REPO_DIR / "renders" / scenario.name


def run(
    scenario: Scenario,
    *,
    backend: str = "kinematic",
    out_dir: Path | None = None,
    plots: bool = True,
    progress: Callable[[float], None] | None = None,
) -> RunResult:
    """Simulate, then write ``rollout.npz``, ``metrics.json`` and (optionally) the figures.

    Each file is written atomically, the rollout first, so an error while plotting never loses
    the simulation.
    """
    out_dir = Path(out_dir) if out_dir is not None else default_out_dir(scenario)
    rollout = simulate(scenario, backend, progress=progress)
    files = [rollout.save(out_dir / "rollout.npz")]
    summary = metrics.compute(rollout, tol=scenario.metrics.tol)
    summary.update(
        scenario=scenario.name,
        scenario_table=scenario.table,
        backend=backend,
        seed=scenario.seed,
        versions=versions(),
        interpretation={
            "feedforward": scenario.control.feedforward,
            "steer_feedback": scenario.control.steer_feedback,
        },
    )
    files.append(io.write_json(out_dir / "metrics.json", summary))
    if plots:
        from carform_mj import plots as plots_mod

        leader = scenario.control.leader if scenario.control.mode == "marching" else None
        files += plots_mod.write_figures(
            rollout,
            out_dir,
            name=scenario.name,
            mode=scenario.control.mode,
            leader=leader,
            wheelbase=scenario.vehicle_array("l3"),
            half_track=scenario.vehicle_array("l1"),
        )
    return RunResult(out_dir=out_dir, rollout=rollout, metrics=summary, files=files)
