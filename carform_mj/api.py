"""The Python front door: load a scenario, simulate it on a backend, compare two backends, save a run.

``import carform_mj`` exposes these names (docs/api.md) and imports this module on first use, so
that the package's import stays light. Each function does what the command of the same purpose
does (``carform run``, ``carform compare``), with the same checks and the same numbers:

* :func:`load`: a scenario by shipped name, path or table, with ``--duration``, ``--seed`` and
  ``--set`` as keywords;
* :func:`simulate` / :func:`simulate_batch`: one rollout, or many, on a backend (``kinematic``,
  ``actuated``, ``physics``); each equals the backend's own ``simulate`` of the loaded scenario
  bit for bit;
* :func:`compare`: the kinematic and physics runs of one scenario side by side (``compare.json``),
  optionally written to a folder;
* :func:`save_run`: a rollout's output folder (``rollout.npz``, ``metrics.json``, figures), as
  ``carform run`` writes it.
"""

from __future__ import annotations

import contextlib
import os
import tempfile
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TypeAlias

from carform_mj import backends, force_switch, io, runner
from carform_mj import scenario as scn
from carform_mj.rollout import RUN_ID, Rollout, RolloutError
from carform_mj.scenario import Scenario
from carform_mj.version import __version__

__all__ = [
    "Comparison",
    "Rollout",
    "RolloutError",
    "Scenario",
    "compare",
    "load",
    "save_run",
    "simulate",
    "simulate_batch",
]

ScenarioRef: TypeAlias = Scenario | str | os.PathLike[str] | Mapping[str, Any]
"""What every function here takes as a scenario: a loaded :class:`Scenario`, a shipped name
(``"paper_marching"``), a path to a ``.toml`` or ``.py`` file, or a scenario table (a ``dict`` as
a TOML file parses)."""

Settings: TypeAlias = Mapping[str, Any] | Iterable[tuple[str, Any]]
"""Scenario keys to set, as ``--set KEY=VALUE`` does: ``{"control.k": 2, "robots[2].pose[1]": -3}``."""


def load(
    scenario: ScenarioRef,
    *,
    duration: float | None = None,
    seed: int | None = None,
    settings: Settings | None = None,
) -> Scenario:
    """Load and validate a scenario, then change it as ``carform run``'s options do.

    Args:
        scenario: a :class:`Scenario` (returned as is when nothing changes), a shipped name or a
            name on ``$CARFORM_SCENARIO_PATH`` (``"paper_marching"``), a path to a ``.toml`` file
            or a ``.py`` script defining ``scenario()``, or a scenario table (a mapping, as TOML
            parses it).
        duration: the simulated time [s], in place of the scenario's (``--duration``).
        seed: the scenario's seed (``--seed``): network loss and noise draws.
        settings: scenario keys to set, in order, named as a sweep axis names them
            (``--set KEY=VALUE``): ``{"control.k": 2, "vehicle.steer_limit": 0.5}``.

    Returns:
        The validated, frozen :class:`Scenario`; with changes, one validation of the changed table.

    Raises:
        ValueError: a name or file that is not found, or a key that is wrong, naming the key and
            the fix (the messages of ``carform check``); ``duration`` or ``seed`` also in
            ``settings``.
        TypeError: ``scenario`` of none of the accepted types.
    """
    if isinstance(scenario, Scenario):
        sc = scenario
    elif isinstance(scenario, str | os.PathLike):
        sc = scn.load(scenario)
    elif isinstance(scenario, Mapping):
        sc = scn.from_table(scenario)
    else:
        raise TypeError(
            f"scenario: expected a Scenario, a name, a path or a table (dict), got {type(scenario).__name__}"
        )
    changes = list(settings.items() if isinstance(settings, Mapping) else settings or ())
    for key, value in (("duration", duration), ("seed", seed)):
        if value is not None:
            if any(k == key for k, _ in changes):
                raise ValueError(f"{key}: also given in settings; keep one")
            changes.append((key, value))
    if not changes:
        return sc
    from carform_mj import sweep  # the keys and their messages are the sweep axes'

    table = sweep.apply_settings(sc.table, changes, where="settings")
    return scn.from_table(table, source=sc.source)


def _check_backend(name: object) -> None:
    """A clear ``ValueError`` for a backend name not in ``carform_mj.backends.BACKENDS``."""
    if not isinstance(name, str) or name not in backends.BACKENDS:
        raise ValueError(f"backend: {name!r} is not available; use one of {', '.join(backends.BACKENDS)}")


def _backend(name: str) -> Any:
    """The backend module ``name`` (imported now: physics and actuated import MuJoCo)."""
    _check_backend(name)
    return backends.get(name)


def _check_start(scenario: Scenario, backend: str, module: Any, force: bool) -> None:
    """``carform run``'s refusals before a run (:func:`carform_mj.runner.check_start`), naming
    ``force=True`` as the way to run a :func:`carform_mj.runner.preflight` problem anyway."""
    check = getattr(module, "check", None)
    if check is not None:
        check(scenario)
    if force or force_switch.forced():
        return
    problems = runner.preflight(scenario, backend)
    if problems:
        raise ValueError(f"{problems[0]} (or pass force=True to run it anyway)")


def simulate(
    scenario: ScenarioRef,
    backend: str = "kinematic",
    *,
    duration: float | None = None,
    seed: int | None = None,
    settings: Settings | None = None,
    force: bool = False,
    progress: Callable[[float], None] | None = None,
) -> Rollout:
    """Roll a scenario out on a backend and return what it recorded; nothing is written.

    The scenario is loaded first (:func:`load`, with ``duration``, ``seed`` and ``settings``),
    then refused as ``carform run`` refuses it (what the backend cannot run; an unstable RK4
    step, chassis overlapping at t = 0 in physics, a run estimated too big or too long), then
    simulated by ``carform_mj.backends.get(backend).simulate``: the result is that function's,
    bit for bit.

    Args:
        scenario: a :class:`Scenario`, a name, a path or a table (:data:`ScenarioRef`).
        backend: ``"kinematic"`` (RK4 of the ideal closed loop), ``"actuated"`` (the ideal car
            behind the MuJoCo cars' servos) or ``"physics"`` (MuJoCo); see
            ``carform_mj.backends.BACKENDS``.
        duration: the simulated time [s], in place of the scenario's.
        seed: the scenario's seed.
        settings: scenario keys to set (``{"control.k": 2}``), as ``--set``.
        force: run a scenario the up-front checks refuse (``--force``).
        progress: called with the simulated time reached [s], now and then.

    Returns:
        The :class:`Rollout`: ``t`` (T,) [s], ``pose`` (T, N, 4) x, y [m], θ, β [rad], ``alpha``
        (T, N, 2) [m], ``control`` (T, N, 2), ``ref`` (T, 2) [m], ``alpha_ref`` (T, N, 2) [m],
        ``steer_state`` (T, N) [rad], ``steer_limit`` (N,) [rad], and the backend's ``extras``.

    Raises:
        ValueError: an unknown backend (listing the available ones), a bad scenario or setting,
            or a scenario refused before it runs (naming the problem).
        TypeError: ``scenario`` of none of the accepted types.
        RolloutError: the run stopped early (a MuJoCo warning, a kinematic divergence); its
            ``rollout`` holds the samples recorded before.
    """
    module = _backend(backend)
    sc = load(scenario, duration=duration, seed=seed, settings=settings)
    _check_start(sc, backend, module, force)
    return module.simulate(sc, progress=progress)


def simulate_batch(
    scenarios: Sequence[ScenarioRef],
    backend: str = "kinematic",
    *,
    nthread: int | None = None,
    force: bool = False,
) -> list[Rollout | RolloutError]:
    """Roll many scenarios out on a backend in as few batched calls as they allow.

    The scenarios are loaded (:func:`load`) and checked as :func:`simulate` checks them, grouped
    by :func:`carform_mj.backends.batch_key` (scenarios of one group share a robot count, graph
    topology, mode and time grid, as the backend's batch needs) and each group is run by the
    backend's ``simulate_batch``. Every entry equals :func:`simulate` of its scenario bit for bit.

    Args:
        scenarios: B scenarios, each a :class:`Scenario`, a name, a path or a table.
        backend: ``"kinematic"``, ``"actuated"`` or ``"physics"``.
        nthread: threads per batch (``None``: the backend's default; the results do not depend on it).
        force: run scenarios the up-front checks refuse.

    Returns:
        B entries in the order of ``scenarios``: a :class:`Rollout`, or the :class:`RolloutError`
        of a run that stopped early (its ``rollout`` the samples recorded before).

    Raises:
        ValueError: an unknown backend, a bad scenario, or one refused before it runs (naming it).
        TypeError: a scenario of none of the accepted types.
    """
    module = _backend(backend)
    loaded = [load(s) for s in scenarios]
    for sc in loaded:
        _check_start(sc, backend, module, force)
    groups: dict[tuple[Any, ...], list[int]] = {}
    for i, sc in enumerate(loaded):
        groups.setdefault(backends.batch_key(sc, backend), []).append(i)
    options = {} if nthread is None else {"nthread": nthread}
    results: dict[int, Rollout | RolloutError] = {}
    for members in groups.values():
        batch = module.simulate_batch([loaded[i] for i in members], **options)
        results.update(zip(members, batch, strict=True))
    return [results[i] for i in range(len(loaded))]


@dataclass(frozen=True)
class Comparison:
    """What :func:`compare` produced.

    Attributes:
        summary: the content of ``compare.json`` (docs/physics.md): the α deviation of physics from
            kinematic (``alpha_deviation_rms``, ``alpha_deviation_max`` [m], per robot under
            ``robots``), both runs' ``convergence_time`` [s], ``kinematic_max_speed`` (N,) [m/s],
            the ``run_ids``, and with ``ladder=True`` the ``ladder`` rungs and the noise ``floor``.
        rollouts: each run's :class:`Rollout` by folder name: ``"kinematic"`` and ``"physics"``
            (with the ladder, every rung and ``"physics_floor"``).
        out_dir: the folder written, or ``None`` when nothing was kept.
    """

    summary: dict[str, Any]
    rollouts: dict[str, Rollout]
    out_dir: Path | None


def compare(
    scenario: ScenarioRef,
    *,
    out_dir: str | os.PathLike[str] | None = None,
    ladder: bool = False,
    plots: bool = True,
    duration: float | None = None,
    seed: int | None = None,
    settings: Settings | None = None,
    force: bool = False,
    progress: Callable[[str, float], None] | None = None,
) -> Comparison:
    """Run a scenario on the kinematic and the physics backend from one start and compare them.

    What ``carform compare`` computes (:func:`carform_mj.runner.compare`): the kinematic run gets
    the physics cars' speed bound where a robot has no ``max_speed``, so that the comparison
    isolates what actuators and contacts add; ``compare.json`` holds the α deviation
    (:func:`carform_mj.metrics.compare`).

    Args:
        scenario: a :class:`Scenario`, a name, a path or a table.
        out_dir: the folder to write as ``carform compare --out`` does (``compare.json``, the
            overlay figures, ``kinematic/`` and ``physics/`` run folders); ``None``: the runs go
            to a temporary folder, removed before this returns, and only the result is kept.
        ladder: run the fidelity ladder instead (``--ladder``): ideal, speed-bounded, actuated
            and three physics rungs, the actuated slip rung and the noise floor.
        plots: write the figures (with ``out_dir`` only).
        duration: the simulated time [s], in place of the scenario's.
        seed: the scenario's seed.
        settings: scenario keys to set, as ``--set``.
        force: run what the up-front checks refuse, and write into a folder of someone else
            beside their files (``--force``).
        progress: called with a run's folder name and the simulated time it reached [s].

    Returns:
        The :class:`Comparison`: ``compare.json``'s content, the runs' rollouts and the folder.

    Raises:
        ValueError: a bad scenario or setting, a run refused before it starts, or an ``out_dir``
            that is not this project's to write.
        OSError: a full disk or an unwritable ``out_dir``, naming the path.
        carform_mj.runner.SimulationError: a run stopped early (its record is in ``out_dir``).
    """
    sc = load(scenario, duration=duration, seed=seed, settings=settings)
    rollouts: dict[str, Rollout] = {}

    def keep(runs: dict[str, Rollout], _folder: Path) -> list[Path]:
        rollouts.update(runs)
        return []

    with contextlib.ExitStack() as stack:
        if force:
            stack.enter_context(force_switch.forcing())
        if out_dir is None:
            folder = Path(stack.enter_context(tempfile.TemporaryDirectory(prefix="carform-compare-")))
            target, plots = folder / "compare", False
        else:
            target = Path(out_dir)
        summary = runner.compare(
            sc, out_dir=target, plots=plots, progress=progress, extra=keep, ladder=ladder
        )
    return Comparison(summary=summary, rollouts=rollouts, out_dir=None if out_dir is None else target)


def save_run(
    rollout: Rollout,
    out_dir: str | os.PathLike[str],
    *,
    scenario: ScenarioRef,
    backend: str = "kinematic",
    plots: bool = True,
    error: str | None = None,
    force: bool = False,
) -> runner.RunResult:
    """Write a rollout's output folder as ``carform run`` does: ``rollout.npz``, ``metrics.json``
    and the figures, all moved into place together (docs/outputs.md).

    ``out_dir`` must be missing, empty or hold a run of this project; the files of an older run
    there that this one does not make are removed, nothing else is touched.

    Args:
        rollout: the recorded run (:func:`simulate`, or a :class:`RolloutError`'s ``rollout``).
        out_dir: the run's folder (created if missing).
        scenario: the scenario that produced ``rollout``, as it was simulated (its table is
            recorded in ``metrics.json`` and in the run id; its ``metrics.tol`` sets convergence).
        backend: the backend that produced it (recorded; ``physics`` and ``actuated`` also record
            MuJoCo's version).
        plots: write the figures (PNG, like the paper's).
        error: why the run stopped early, for a partial rollout (``metrics.json`` then says
            ``completed: false``).
        force: write into a folder of someone else, beside their files (``--force``).

    Returns:
        A :class:`carform_mj.runner.RunResult`: ``out_dir``, the ``rollout``, ``metrics``
        (``metrics.json``'s content), ``files`` written and ``removed`` (an older run's).

    Raises:
        ValueError: an unknown backend, a ``rollout`` whose robot count or (without ``error``)
            duration is not the scenario's, or an ``out_dir`` that is not a folder or not this
            project's to write.
        OSError: a full disk or an unwritable ``out_dir``, naming the path.
    """
    _check_backend(backend)
    sc = load(scenario)
    if rollout.num_robots != sc.num_robots:
        raise ValueError(
            f"rollout: {rollout.num_robots} robots, but scenario {sc.name!r} has {sc.num_robots}; "
            "pass the scenario that produced it"
        )
    if error is None and abs(float(rollout.t[-1]) - sc.duration) > sc.sim.record_dt:
        raise ValueError(
            f"rollout: it ends at {float(rollout.t[-1]):g} s, but scenario {sc.name!r} lasts {sc.duration:g} "
            "s; pass the scenario as it was simulated (or the error of a run that stopped early)"
        )
    if not str(out_dir).strip():
        runner.check_out(out_dir, (), option="out_dir")  # an empty path: refused, naming why
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise ValueError(f"out_dir: {out} exists and is not a folder; choose another path")
    with contextlib.ExitStack() as stack:
        if force:
            stack.enter_context(force_switch.forcing())
        runner.check_out(out, runner.run_outputs(sc.name), option="out_dir")
        io.remove_stale(out)
        stage = stack.enter_context(io.StagedFolder(out))
        summary, files = runner.write_outputs(sc, rollout, stage.path, backend, plots=plots, error=error)
        record = {"written_by": "carform_mj.save_run", "carform_mj": __version__, "scenario": sc.name}
        stage.commit({**record, "backend": backend, RUN_ID: summary[RUN_ID]}, legacy=runner.legacy_outputs)
    final = [stage.final(f) for f in files]
    return runner.RunResult(out_dir=out, rollout=rollout, metrics=summary, files=final, removed=stage.removed)
