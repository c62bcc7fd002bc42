"""``carform`` command line: run, compare, render, view, export, check and list scenarios; sweeps.

The commands that load a scenario take ``--set KEY=VALUE`` (any key a sweep axis takes,
``control.k=2``, ``robots[2].pose[1]=-3``; VALUE read as TOML) and ``--seed N``; the changed
scenario is validated as a whole. ``carform sweep SPEC`` runs a parameter sweep
(:mod:`carform_mj.sweep`; also ``python -m carform_mj.sweep SPEC``).

Exit status: 0 success; 2 bad input (a scenario key, a path, an option, a damaged file, work
refused before it starts), reported in one line naming what is wrong and how to fix it, without a
traceback; 3 a simulation that stopped early (a MuJoCo warning, a kinematic divergence), whose
recorded part is written all the same; 4 a video that could not be made (no GL, encoder failure)
after the simulation outputs were written; 128 + the signal when interrupted (130 SIGINT, 143
SIGTERM, 129 SIGHUP: all three stop the same clean way). An output folder changes as a unit
(docs/outputs.md): it holds the previous run or the new one, never a mix, and no temporary files.
Warnings (doubtful inputs, MuJoCo's, Python's) are one ``carform: warning:`` line each.

Why one module: every command is a few dozen lines of glue over the library (the work is in
``runner``, ``sweep``, ``render``, ...), and what makes the commands behave alike is shared here:
one parser with the common options (``--set``, ``--seed``, ``--force``, the video options), one
loader of the scenario a command names, and one dispatcher (:func:`main`) that turns every error
into its one-line message and the exit status above; ``docs/cli.md`` is generated from that one
parser. A command that grows logic of its own moves it into the library, not into a second CLI file.
"""

from __future__ import annotations

import argparse
import contextlib
import datetime
import json
import sys
import tomllib
import warnings
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

from carform_mj import force_switch, processes, validation
from carform_mj.version import __version__

if TYPE_CHECKING:  # the CLI imports the heavy modules only for the command it runs
    from carform_mj.scenario import Scenario


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> None:  # argparse exits 2 too; keep its one-line format
        self.print_usage(sys.stderr)
        self.exit(2, f"carform: error: {message}\n")


class _CommandParser(_Parser):
    """A subcommand's parser: an argument it does not know is its own error, under its own usage.

    argparse hands a subparser's leftover arguments up to the root parser, which reports them
    under the top-level usage (``carform [-h] [--version] {run,...}``): no word of the options
    the subcommand does take.
    """

    def parse_known_args(
        self, args: Any = None, namespace: Any = None
    ) -> tuple[argparse.Namespace, list[str]]:
        namespace, extras = super().parse_known_args(args, namespace)
        if extras:
            self.error(f"unrecognized arguments: {' '.join(extras)}")
        return namespace, extras


def _nonnegative_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
    if value < 0:
        raise argparse.ArgumentTypeError(f"must be >= 0, got {value}")
    return value


def _path(text: str) -> Path:
    """A path argument; an empty one is an error (``Path("")`` would be the current folder)."""
    if not text.strip():
        raise argparse.ArgumentTypeError(
            "an empty path names the current folder; give a folder (e.g. renders/NAME) or a file name"
        )
    return Path(text)


def _positive_int(text: str) -> int:
    value = _nonnegative_int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1, got {value}")
    return value


def parse_setting(text: str) -> tuple[str, Any]:
    """``KEY=VALUE`` of ``--set``: VALUE read as a TOML value, else kept as the bare string (an
    ``argparse`` type, also for the scripts under ``scenarios/``)."""
    key, sep, raw = text.partition("=")
    if not sep or not key.strip():
        raise argparse.ArgumentTypeError(f"expected KEY=VALUE, e.g. control.k=2, got {text!r}")
    key = key.strip()
    try:
        value = _toml_value(raw.strip())
    except RecursionError:  # tomllib's, on lists nested thousands deep: one line instead
        raise argparse.ArgumentTypeError(
            f"{key}: the value nests lists or tables too deeply to read (a scenario value nests a few "
            f"levels, more than {validation.MAX_DEPTH} are refused); remove the extra levels"
        ) from None
    try:
        validation.check_nesting(value, key)
    except ValueError as err:
        raise argparse.ArgumentTypeError(str(err)) from None
    return key, value


def _toml_value(text: str) -> Any:
    """``0.5`` → 0.5, ``"paper"`` / ``paper`` → 'paper', ``[1, 2]`` → [1, 2], ``true`` → True."""
    try:
        parsed = tomllib.loads(f"value = {text}")
    except tomllib.TOMLDecodeError:
        return text
    value = parsed.get("value")
    # Only one whole value counts ("1\nx = 2" is two); no scenario key takes a date or a time.
    if list(parsed) != ["value"] or isinstance(value, datetime.date | datetime.time):
        return text
    return value


def _scenario_options(p: argparse.ArgumentParser, *, out: bool = False) -> None:
    """The options that change the loaded scenario before it runs (see :func:`_load`); ``out``: the
    command writes an output folder (what ``--force`` also lifts)."""
    p.add_argument("--duration", type=float, help="override the scenario duration [s]")
    p.add_argument(
        "--set", dest="settings", action="append", default=[], type=parse_setting, metavar="KEY=VALUE",
        help="set a scenario key, named as in a sweep axis (control.k=2, vehicle.steer_limit=0.5, "
        "robots[2].pose[1]=-3, network.loop_delay=0.1); VALUE is TOML (0.5, \"paper\", [1, 2], true), "
        "else a bare string; repeatable",
    )  # fmt: skip
    p.add_argument("--seed", type=_nonnegative_int, help="the scenario's seed (network loss and noise draws)")
    _force_option(p, out=out)


def _force_option(p: argparse.ArgumentParser, *, out: bool = False) -> None:
    what = "too big, an unstable step, overlapping starts"
    if out:
        what += "; an --out folder holding files carform did not write: written beside them, none removed or "
        what += "overwritten"
    p.add_argument("--force", action="store_true", help=f"run what the up-front checks refuse ({what}; "
                   "docs/outputs.md)")  # fmt: skip


def _video_options(p: argparse.ArgumentParser, *, default_on: bool) -> None:
    what = "on by default for --backend physics" if default_on else "with --video"
    g = p.add_argument_group(f"video ({what}; docs/rendering.md)")
    g.add_argument("--fps", type=float, default=30.0, help="frames per second of video (default 30)")
    g.add_argument("--speed", type=float, help="playback speed-up (default: the video lasts at most ~30 s)")
    g.add_argument("--camera", default="top",
                   help="top | oblique | chase | another fixed camera of the scene")  # fmt: skip
    g.add_argument("--chase-robot", type=int, default=1, help="robot the chase camera follows (1-based)")
    g.add_argument("--size", default="640x480", help="frame size WxH, even numbers (default 640x480)")
    g.add_argument("--quality", choices=("draft", "high"), default="draft",
                   help="draft: no shadows/MSAA (fast on a CPU); high: shadows, 4x MSAA, skybox")  # fmt: skip
    g.add_argument("--gif", action="store_true", help="write NAME.gif as well (or alone, with --no-video)")


def _parser() -> argparse.ArgumentParser:
    from carform_mj.backends import BACKENDS

    p = _Parser(prog="carform", description="Formation and marching control of car-like robots.")
    p.add_argument("--version", action="version", version=f"carform-mj {__version__}")
    sub = p.add_subparsers(
        dest="command", required=True, parser_class=_CommandParser, help="what to do (carform COMMAND -h)"
    )
    scenario_help = "a shipped scenario name (see `carform list`) or a .toml/.py path"

    run = sub.add_parser("run", help="simulate a scenario and write rollout, metrics and figures")
    run.add_argument("scenario", help=scenario_help)
    run.add_argument(
        "--backend",
        choices=BACKENDS,
        default="kinematic",
        help="kinematic: ideal model (eq. 2), RK4; physics: MuJoCo cars through actuators; actuated: the "
        "ideal model behind the cars' servos and control period; warp: the physics cars on MuJoCo Warp "
        "(a GPU, the warp extra; docs/warp.md)",
    )
    _scenario_options(run, out=True)
    run.add_argument("--no-avoidance", action="store_true",
                     help="drop the [avoidance] table (outputs in renders/NAME_plain/)")  # fmt: skip
    out_help = "; new, empty or a carform output folder (docs/outputs.md)"
    run.add_argument("--out", type=_path, help=f"output folder (default renders/NAME/{out_help})")
    run.add_argument("--no-plots", action="store_true", help="skip the PNG figures")
    run.add_argument("--quiet", action="store_true", help="no progress bar or summary")
    video_help = "write NAME.mp4 and NAME_final.png (default: on for physics, off for kinematic)"
    run.add_argument("--video", action=argparse.BooleanOptionalAction, default=None, help=video_help)
    _video_options(run, default_on=True)

    comp = sub.add_parser("compare", help="run both backends and compare (compare.json, overlay figures)")
    comp.add_argument("scenario", help=scenario_help)
    _scenario_options(comp, out=True)
    comp.add_argument("--no-avoidance", action="store_true", help="drop the scenario's [avoidance] table")
    comp.add_argument("--out", type=_path, help=f"output folder (default renders/NAME/compare/{out_help})")
    comp.add_argument(
        "--ladder",
        action="store_true",
        help="run the fidelity ladder: ideal, + speed bound, actuated, physics (cars pass through, contact "
        "tyre, slip tyre), actuated (slip tyre), each against physics with the contact tyre, beside a 10 µm "
        "noise floor (docs/fidelity.md)",
    )
    comp.add_argument("--no-plots", action="store_true", help="skip the PNG figures")
    comp.add_argument("--quiet", action="store_true", help="no progress bar or summary")
    comp.add_argument(
        "--video", action="store_true", help="one video: physics cars with ideal-kinematics ghosts"
    )
    _video_options(comp, default_on=False)

    rend = sub.add_parser(
        "render", help="(re-)render a run folder's rollout.npz as video, without simulating"
    )
    rend.add_argument("run_dir", type=_path, help="a folder written by carform run (or carform compare)")
    rend.add_argument("--out", type=_path, help=f"output folder (default: the run folder{out_help})")
    rend.add_argument(
        "--force",
        action="store_true",
        help="write into an --out folder holding files carform did not write, beside them (none removed "
        "or overwritten)",
    )
    rend.add_argument("--quiet", action="store_true", help="no progress bar")
    rend.add_argument(
        "--no-video", dest="video", action="store_false", help="only the final still (and --gif)"
    )
    _video_options(rend, default_on=True)

    view = sub.add_parser("view", help="play a scenario in MuJoCo's interactive viewer (needs a display)")
    view.add_argument("scenario", help=scenario_help)
    view.add_argument("--backend", choices=BACKENDS, default="physics")
    _scenario_options(view)
    view.add_argument("--speed", type=float, default=1.0, help="playback speed-up (default 1: real time)")

    export = sub.add_parser(
        "export", help="write the assembled MuJoCo world as MJCF (opens in MuJoCo's viewer)"
    )
    export.add_argument("scenario", help=scenario_help)
    export.add_argument("output", type=_path, help="the .xml file to write")
    _scenario_options(export)

    check = sub.add_parser("check", help="validate a scenario without running it")
    check.add_argument("scenario", help=scenario_help)
    _scenario_options(check)

    lst = sub.add_parser("list", help="list the shipped scenarios and sweep specs, one line each")
    lst.add_argument("--json", action="store_true", help="as JSON: name, kind, description, source")

    ident = sub.add_parser("identify", help="fit the actuated model's inertias to MuJoCo step responses")
    ident.add_argument("model", choices=("tricycle", "ackermann"), help="the robot file")
    ident.add_argument("--out", type=_path, help="the JSON to write (default identified_MODEL.json here; "
                       "the shipped constants are models/identified_MODEL.json)")  # fmt: skip

    _sweep_parser(sub)
    return p


def _sweep_parser(sub: Any) -> None:
    """``carform sweep SPEC [--workers N] [--scheduler tcp://HOST:PORT] [--out DIR] ...``."""
    p = sub.add_parser("sweep", help="run a parameter sweep from a sweep spec (docs/sweeps.md)")
    p.add_argument("spec", help="sweep spec TOML, or the name of a shipped one (see `carform list`)")
    p.add_argument("--workers", type=_nonnegative_int, help="local worker processes (default: all cores; "
                   "0: in this process)")  # fmt: skip
    p.add_argument("--scheduler", metavar="tcp://HOST:PORT", help="run on this Dask scheduler instead")
    p.add_argument("--out", type=_path, help="output folder (default renders/sweeps/NAME/); rerun to resume")
    p.add_argument("--chunk-size", type=_positive_int, help="rollouts per task (default: automatic)")
    p.add_argument("--no-plots", action="store_true", help="skip the PNG figures")
    p.add_argument("--quiet", action="store_true", help="no progress bar or summary")
    _force_option(p)


def _load(args: argparse.Namespace) -> Scenario:
    """The scenario of ``args``: loaded, then ``--set`` in order, ``--duration`` and ``--seed``
    (one validation of the changed table), then ``--no-avoidance``."""
    from carform_mj import scenario

    sc = scenario.load(args.scenario)
    settings = list(getattr(args, "settings", None) or [])
    for option, key in (("--duration", "duration"), ("--seed", "seed")):
        value = getattr(args, key, None)
        if value is not None:
            if any(k == key for k, _ in settings):
                raise ValueError(f"{option}: also given as --set {key}=...; keep one")
            settings.append((key, value))
    if settings:
        from carform_mj import sweep  # the keys and their messages are the sweep axes'

        table = sweep.apply_settings(sc.table, settings, where="--set")
        sc = scenario.from_table(table, source=sc.source)  # the changed scenario, checked as a whole
    if getattr(args, "no_avoidance", False):
        if sc.avoidance is None:
            raise ValueError(f"--no-avoidance: scenario {sc.name!r} has no [avoidance] table")
        sc = sc.without_avoidance()
    return sc


def _check_out(out_dir: Path) -> Path:
    if out_dir.exists() and not out_dir.is_dir():
        raise ValueError(f"--out: {out_dir} exists and is not a folder; choose another path")
    return out_dir


def _progress_bar(total: float, desc: str, quiet: bool) -> Any:
    if quiet:
        return None
    from tqdm import tqdm

    bar_format = "{desc}: {percentage:3.0f}%|{bar}| {n:.0f}/{total:.0f} s sim [{elapsed}<{remaining}]"
    return tqdm(total=total, desc=desc, leave=False, bar_format=bar_format)


def _plural(n: int, noun: str) -> str:
    return f"{n} {noun}" if n == 1 else f"{n} {noun}s"


def _converged(t: float | None, tol: float | None = None) -> str:
    within = "" if tol is None else f" (< {tol} m)"
    return f"not converged{within}" if t is None else f"converged{within} at {t:.2f} s"


def _outcome(m: dict[str, Any]) -> str:
    """The summary's verdict: converged when, or not and why (metrics.json's ``outcome``)."""
    o = m["outcome"]
    if o["converged"] is None:  # an open-loop run: no reference, convergence does not apply
        return "open loop (no reference)" + (": stopped early" if o["reason"] == "stopped early" else "")
    if o["converged"]:
        return _converged(m["convergence_time"], m["tol"])
    if o["reason"] == "stopped early":
        return f"not converged (< {m['tol']} m): stopped early"
    why = "; ".join(
        f"{reason} ({'robot' if len(ids) == 1 else 'robots'} {', '.join(map(str, ids))})"
        for reason, ids in o["robots"].items()
    )
    return f"not converged (< {m['tol']} m): {why}"


def _saturated(t: float | None) -> str:
    return "never saturated" if t is None else f"last saturated at {t:.2f} s"


def _warn(message: str) -> None:
    print(f"carform: warning: {' '.join(str(message).split())}", file=sys.stderr)


def _input_warnings(sc: Scenario, backend: str) -> None:
    from carform_mj import backends, scenario

    for message in scenario.input_warnings(sc, mujoco_cars=backends.get(backend).MUJOCO_CARS):
        _warn(message)


def _phase_printer(sc: Scenario, quiet: bool) -> Any:
    """Say which long phase a big run is in (metrics of a big group, its figures); quiet otherwise."""
    samples = round(sc.duration / sc.sim.record_dt) + 1
    big = sc.num_robots >= 200 or samples * sc.num_robots >= 5e6
    if quiet or not big:
        return None
    sizes = f"{sc.num_robots} robots x {samples:,} samples"

    def phase(name: str) -> None:
        print(f"carform: {sc.name}: writing the {name} of {sizes}...", file=sys.stderr, flush=True)

    return phase


def _cmd_run(args: argparse.Namespace) -> int:
    from carform_mj import runner

    sc = _load(args)
    out_dir = _check_out(args.out if args.out is not None else runner.default_out_dir(sc))
    runner.check_out(out_dir, runner.run_outputs(sc.name))  # a folder of someone else: before anything
    _input_warnings(sc, args.backend)
    video = args.video if args.video is not None else args.backend == "physics"
    extra = None
    if video or args.gif:
        # The video goes into the staging folder, to be committed with the rest of the run.
        def extra(rollout: Any, folder: Path) -> list[Path]:
            return _render(args, sc, rollout, folder, name=sc.name, video=video)

    runner.check_start(sc, args.backend)  # a refusal before the progress bar opens
    bar = _progress_bar(sc.duration, f"{sc.name} ({args.backend})", args.quiet)

    def progress(t: float) -> None:
        if bar is not None:
            bar.update(t - bar.n)
            if t >= sc.duration:
                bar.close()

    try:
        result = runner.run(
            sc, backend=args.backend, out_dir=out_dir, plots=not args.no_plots, progress=progress,
            extra=extra, phase=_phase_printer(sc, args.quiet),
        )  # fmt: skip
    finally:
        if bar is not None:
            bar.close()
    if not args.quiet:
        if result.removed:
            names = ", ".join(str(p.relative_to(result.out_dir)) for p in result.removed)
            print(
                f"carform: removed {_plural(len(result.removed), 'output')} of an older run from "
                f"{result.out_dir}: {names}",
                file=sys.stderr,
            )
        m = result.metrics
        final = m["final_error_max"]
        error = "final max error undefined" if final is None else f"final max error {final:.3g} m"
        verdict = _outcome(m) if sc.control.open_loop else f"{error}, {_outcome(m)}"
        print(f"{sc.name} ({args.backend}): {verdict}, {_saturated(m['last_saturated_time'])}")
        print(f"wrote {_plural(len(result.files), 'file')} to {result.out_dir}")
    return 0


def _render(args: argparse.Namespace, sc: Scenario, rollout: Any, out_dir: Path, *, name: str, video: bool,
            ghost: Any = None) -> list[Path]:  # fmt: skip
    """Render with the video options of ``args``; the run's other files are already on disk."""
    from carform_mj import render

    size = render.parse_size(args.size)
    bar = None if args.quiet else _frame_bar(f"{name} (video)")
    try:
        return render.render_rollout(
            sc, rollout, out_dir, name=name, fps=args.fps, speed=args.speed, size=size, camera=args.camera,
            chase_robot=args.chase_robot, quality=args.quality, gif=args.gif, video=video, ghost=ghost,
            progress=None if bar is None else lambda k, n: (setattr(bar, "total", n), bar.update(k - bar.n)),
        )  # fmt: skip
    finally:
        if bar is not None:
            bar.close()


def _frame_bar(desc: str) -> Any:
    from tqdm import tqdm

    return tqdm(desc=desc, unit="frame", leave=False)


def _cmd_compare(args: argparse.Namespace) -> int:
    from carform_mj import runner

    sc = _load(args)
    out_dir = _check_out(args.out if args.out is not None else runner.default_out_dir(sc) / "compare")
    if args.ladder:
        keys = ("physics.tyre", "physics.car_contacts", "physics")
        key = next((k for k, _ in args.settings if k in keys), None)
        if key is not None:
            raise ValueError(
                f'--ladder: runs physics with tyre = "contact" and "slip", with and without car contacts, '
                f"itself; drop --set {key}=..."
            )
    folders = [*runner.LADDER, runner.FLOOR] if args.ladder else ["kinematic", "physics"]
    runner.check_compare_out(out_dir, sc.name, folders)  # a folder of someone else: before anything
    _input_warnings(sc, "physics")
    bars: dict = {}

    def progress(backend: str, t: float) -> None:
        if backend not in bars:
            for done in bars.values():  # one backend after the other: close the finished bar
                done.close()
            bars[backend] = _progress_bar(sc.duration, f"{sc.name} ({backend})", False)
        bars[backend].update(t - bars[backend].n)

    extra = None
    if args.video or args.gif:

        def extra(rollouts: dict[str, Any], folder: Path) -> list[Path]:
            for bar in bars.values():
                bar.close()
            return _render(
                args,
                sc,
                rollouts["physics"],
                folder,
                name=f"{sc.name}_compare",
                video=args.video,
                ghost=rollouts["kinematic"],
            )

    try:
        summary = runner.compare(
            sc,
            out_dir=out_dir,
            plots=not args.no_plots,
            progress=None if args.quiet else progress,
            extra=extra,
            ladder=args.ladder,
        )
    finally:
        for bar in bars.values():
            bar.close()
    if not args.quiet:
        kin, phy = summary["convergence_time"]
        verdict = (
            "open loop"
            if sc.control.open_loop
            else f"{_converged(kin)} (kinematic), {_converged(phy)} (physics)"
        )
        print(f"{sc.name}: α deviation physics vs kinematic RMS {summary['alpha_deviation_rms']:.3g} m, "
              f"max {summary['alpha_deviation_max']:.3g} m; {verdict}")  # fmt: skip
        if args.ladder:
            print(_ladder_table(summary))
        print(f"wrote {out_dir}")
    return 0


def _ladder_table(summary: dict[str, Any]) -> str:
    """``compare.json``'s ladder and floor as a text table, one row per rung."""

    def when(t: float | None) -> str:
        return "-" if t is None else f"{t:.2f}"

    rows = [("rung", "α dev RMS [m]", "α dev max [m]", "converged", "conv. time [s]", "last sat. [s]")]
    for e in [*summary["ladder"], summary["floor"]]:
        converged = {True: "yes", False: "no", None: "n/a"}[e["converged"]]
        rows.append((e["label"], f"{e['alpha_deviation_rms']:.3g}", f"{e['alpha_deviation_max']:.3g}",
                     converged, when(e["convergence_time"]), when(e["last_saturated_time"])))  # fmt: skip
    widths = [max(len(r[k]) for r in rows) for k in range(len(rows[0]))]
    cells = [[c.ljust(w) if k == 0 else c.rjust(w) for k, (c, w) in enumerate(zip(r, widths, strict=True))]
             for r in rows]  # fmt: skip
    lines = ["  ".join(r) for r in cells]
    lines.insert(1, "-" * len(lines[0]))
    lines.insert(-1, "-" * len(lines[0]))  # the floor below the rungs: what chaos alone gives
    return "\n".join(lines)


def _cmd_render(args: argparse.Namespace) -> int:
    from carform_mj import io, render, runner

    run_dir = args.run_dir
    if not run_dir.is_dir():
        raise ValueError(f"run_dir: {run_dir} is not a folder written by carform run")
    out_dir = _check_out(args.out if args.out is not None else run_dir)
    if (run_dir / "physics").is_dir() and (run_dir / "kinematic").is_dir():  # a compare folder
        sc, rollout = render.load_run(run_dir / "physics")
        _, ghost = render.load_run(run_dir / "kinematic")
        _check_compare(run_dir, {"physics": rollout.run_id, "kinematic": ghost.run_id})
        name = f"{sc.name}_compare"
    else:
        sc, rollout = render.load_run(run_dir)
        ghost, name = None, sc.name
    # What it writes, in place (not staged): listed in the folder's manifest, so that the run that
    # next replaces the folder removes them; a name of someone else's is never overwritten.
    names = [f"{name}_final.png"] + [
        f"{name}.{ext}" for ext, on in (("mp4", args.video), ("gif", args.gif)) if on
    ]
    runner.check_out(out_dir, names)
    record = {"written_by": "carform render", "carform_mj": __version__, "scenario": sc.name}
    with io.listing(out_dir, names, {**record, "run_id": rollout.run_id}, legacy=runner.legacy_outputs):
        files = _render(args, sc, rollout, out_dir, name=name, video=args.video, ghost=ghost)
    if not args.quiet:
        print(f"wrote {', '.join(str(f) for f in files)}")
    return 0


def _check_compare(run_dir: Path, ids: dict[str, str | None]) -> None:
    """A comparison folder's ``compare.json`` must name the runs in its ``physics/`` and ``kinematic/``."""
    path = run_dir / "compare.json"
    try:
        recorded = json.loads(path.read_bytes().decode("utf-8")).get("run_ids")
    except FileNotFoundError:
        recorded = None
    except (OSError, ValueError, AttributeError, RecursionError) as err:
        raise ValueError(f"{path}: not readable ({type(err).__name__}); run the comparison again") from None
    if recorded is None and all(v is None for v in ids.values()):
        return  # written before run ids
    if isinstance(recorded, dict) and set(recorded) > set(ids):  # a ladder: its other rungs too
        from carform_mj import runner

        runner.check_compare(run_dir)
        recorded = {k: recorded[k] for k in ids}
    if recorded != ids:
        raise ValueError(
            f"{run_dir}: compare.json and the runs in physics/ and kinematic/ come from different "
            "comparisons (an interrupted or mixed copy); run carform compare again into it"
        )


def _cmd_view(args: argparse.Namespace) -> int:
    from carform_mj import render

    sc = _load(args)
    try:
        render.check_display()
    except render.RenderError as err:  # no display is a usage error here: exit 2
        raise ValueError(str(err)) from None
    render.view(sc, backend=args.backend, speed=args.speed)
    return 0


def _cmd_export(args: argparse.Namespace) -> int:
    from carform_mj import world

    sc = _load(args)
    if args.output.suffix != ".xml":
        raise ValueError(f"output: {args.output} should end in .xml")
    if args.output.is_dir():
        raise ValueError(f"output: {args.output} is a folder; give a file name ending in .xml")
    path = world.export_xml(world.build_spec(sc), args.output)
    robots = _plural(sc.num_robots, "robot")
    print(f"wrote {path} ({robots}); open it with: python -m mujoco.viewer --mjcf={path}")
    return 0


def _cmd_check(args: argparse.Namespace) -> int:
    from carform_mj import backends, runner, scenario

    sc = _load(args)
    seen = set()
    for backend in ("kinematic", "physics"):
        for message in scenario.input_warnings(sc, mujoco_cars=backends.get(backend).MUJOCO_CARS):
            if message not in seen:
                seen.add(message)
                _warn(message if backend == "kinematic" else f"({backend}) {message}")
        for message in runner.preflight(sc, backend):
            _warn(f"a {backend} run would be refused: {message} (--force runs it anyway)")
    print(f"{sc.name}: ok ({_plural(sc.num_robots, 'robot')}, {sc.control.mode}, {sc.duration:g} s)")
    return 0


def _cmd_identify(args: argparse.Namespace) -> int:
    from carform_mj import identify, io

    record = identify.identify(args.model)
    path = io.write_json(args.out or Path(f"identified_{args.model}.json"), record)
    for name in ("steer_inertia", "roll_inertia"):
        fit = record[name]
        worst = max(fit["residual_relative"].values())
        print(f"{args.model} {name}: {fit['value']:.4g} kg m^2 (mass matrix {fit['mass_matrix']:.4g}), "
              f"residual RMS at most {100 * worst:.2g} % of the step")  # fmt: skip
    print(f"wrote {path}")
    return 0


def _cmd_list(args: argparse.Namespace) -> int:
    entries = _catalogue()
    if args.json:
        print(json.dumps(entries, indent=2, ensure_ascii=False))
        return 0
    width = max(len(e["name"]) for e in entries) + 2
    for kind, title in (
        ("scenario", "scenarios (carform run NAME)"),
        ("sweep", "sweep specs (carform sweep NAME)"),
    ):
        print(f"{title}:")
        for e in entries:
            if e["kind"] == kind:
                print(f"  {e['name']:<{width}}{e['description']}")
    return 0


def _catalogue() -> list[dict[str, str]]:
    """The shipped scenarios and sweep specs: ``name`` (what the commands take), ``kind``
    (``scenario`` / ``sweep``), a one-line ``description`` and the ``source`` file."""
    from carform_mj import scenario, scenario_files
    from carform_mj.resources import SCENARIOS_DIR, SWEEPS_DIR

    entries = []
    for name in scenario_files.available():
        path = SCENARIOS_DIR / f"{name}.toml"  # a name is its TOML file before a script of that name
        if not path.is_file():
            path = SCENARIOS_DIR / f"{name}.py"
        sc = scenario.load(path)  # by path: a scenario of that name in the working folder is not shipped
        description = sc.description or (_first_comment(path) if path.suffix == ".toml" else "") or name
        entries.append({"name": name, "kind": "scenario", "description": description, "source": str(path)})
    for path in sorted(SWEEPS_DIR.glob("*.toml")):
        try:
            table = tomllib.loads(path.read_text(encoding="utf-8"))
        except (tomllib.TOMLDecodeError, UnicodeDecodeError) as err:
            raise ValueError(f"{path.name}: not valid TOML: {err}") from None
        description = table.get("description")
        if not isinstance(description, str) or not description:
            description = _first_comment(path) or path.stem
        entries.append({"name": path.stem, "kind": "sweep", "description": description, "source": str(path)})
    return entries


def _first_comment(path: Path) -> str:
    """The text of the first non-empty ``#`` comment line of a TOML file ('' if none)."""
    for line in path.read_text(encoding="utf-8").splitlines():
        text = line.strip()
        if text.startswith("#") and text.lstrip("#").strip():
            return text.lstrip("#").strip()
    return ""


def _cmd_sweep(args: argparse.Namespace) -> int:
    """Run or resume a sweep; a ValueError (bad spec, out dir or value) goes to :func:`main`."""
    from carform_mj import sweep

    spec = sweep.load_spec(args.spec)
    sweep.check_out(spec, args.out)  # a folder of someone else: before anything, the bar included
    bar = None
    if not args.quiet:
        from tqdm import tqdm

        bar = tqdm(desc=f"{spec.name} ({spec.backend})", unit="rollout", leave=False)

    def progress(done: int, total: int) -> None:
        if bar is not None:
            bar.total = total
            bar.update(done - bar.n)

    checking: dict[str, Any] = {}

    def validating(done: int, total: int) -> None:  # a big sweep validates for a while: show it
        if args.quiet or total < 5000:
            return
        if "bar" not in checking:
            from tqdm import tqdm

            checking["bar"] = tqdm(total=total, desc=f"{spec.name} (validating)", unit="rollout", leave=False)
        checking["bar"].update(done - checking["bar"].n)
        if done >= total:
            checking["bar"].close()

    try:
        result = sweep.run(
            spec, out_dir=args.out, workers=args.workers, scheduler=args.scheduler,
            chunk_size=args.chunk_size, plots=not args.no_plots, progress=progress, validating=validating,
        )  # fmt: skip
    finally:
        if bar is not None:
            bar.close()
        if "bar" in checking:
            checking["bar"].close()
    if not args.quiet:
        s = sweep.summarize(result.rows)
        rollouts = _plural(s["rollouts"], "rollout")
        print(f"{spec.name}: {rollouts} ({result.computed} computed, {result.skipped} already done) in "
              f"{result.wall_time:.1f} s; {s['converged']} converged, {s['collisions']} with the collision "
              f"proxy, {s['stopped_early']} stopped early")  # fmt: skip
        if s["points"] < s["rollouts"]:  # repeats: the robust count per design point
            print(f"{s['points_converged_all']} of {_plural(s['points'], 'point')} converged in every repeat")
        others = _plural(len(result.files) - 1, "other file")
        print(f"wrote {result.out_dir / 'results.csv'} and {others}")
    return 0


@contextlib.contextmanager
def _one_line_warnings() -> Iterator[None]:
    """Python's warnings (numpy's, MuJoCo's through :func:`carform_mj.mjlog.mujoco_warnings`) as one
    ``carform: warning:`` line each, without the source line Python would add."""

    def show(message: Warning | str, category: type[Warning], *rest: Any, **kw: Any) -> None:
        label = "" if category.__module__.startswith("carform_mj") else f"{category.__name__}: "
        _warn(f"{label}{message}")

    with warnings.catch_warnings():
        warnings.showwarning = show
        yield


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``carform`` console script; returns the exit status."""
    args = _parser().parse_args(argv)
    commands = {"run": _cmd_run, "compare": _cmd_compare, "render": _cmd_render, "view": _cmd_view,
                "export": _cmd_export, "check": _cmd_check, "list": _cmd_list,
                "sweep": _cmd_sweep, "identify": _cmd_identify}  # fmt: skip
    command = commands[args.command]
    with contextlib.ExitStack() as stack:
        stack.enter_context(processes.interrupts())  # SIGTERM, SIGHUP: the same clean stop as SIGINT
        stack.enter_context(_one_line_warnings())
        if getattr(args, "force", False):
            stack.enter_context(force_switch.forcing())
        return _dispatch(command, args)


def _dispatch(command: Any, args: argparse.Namespace) -> int:
    try:
        return command(args)
    except ValueError as err:
        print(f"carform: error: {err}", file=sys.stderr)
        return 2
    except RuntimeError as err:
        from carform_mj.render import RenderError

        if isinstance(err, RenderError):  # no GL, a failed encoder, a full disk: the run's files stay
            print(f"carform: error: {err}; the simulation outputs are kept, re-render them with "
                  "`carform render DIR`", file=sys.stderr)  # fmt: skip
            return 4
        if not hasattr(err, "out_dir"):  # runner.SimulationError: the recorded part is on disk
            raise
        print(f"carform: error: {err}", file=sys.stderr)
        return 3
    except OSError as err:
        where = f"{err.filename}: " if err.filename else ""
        print(f"carform: error: {where}{err.strerror or err}", file=sys.stderr)
        return 2
    except MemoryError as err:
        print(f"carform: error: {_memory_message(err, args.command)}", file=sys.stderr)
        return 2
    except KeyboardInterrupt as err:
        how = processes.signal_name(err)
        if args.command == "sweep":
            print(
                f"carform: interrupted ({how}); finished chunks are kept in OUT/parts/ and the workers "
                "stopped; rerun to resume",
                file=sys.stderr,
            )
        elif args.command in ("run", "compare"):
            print(
                f"carform: interrupted ({how}); the output folder holds the previous run or this run's "
                "complete rollout and metrics, never a mix, and no temporary files",
                file=sys.stderr,
            )
        else:
            print(
                f"carform: interrupted ({how}); files already written are complete and kept", file=sys.stderr
            )
        return processes.exit_status(err)


def _memory_message(err: MemoryError, command: str) -> str:
    """What a ``MemoryError`` says: as it is where it names its cause (``runner.OutOfMemory``: the key
    that asks for the memory, or that the run was estimated small), else that ``command`` ran out,
    without guessing a key."""
    runner = sys.modules.get("carform_mj.runner")  # not imported: the error cannot be one of its own
    if runner is not None and isinstance(err, runner.OutOfMemory):
        return str(err)
    detail = f" ({err})" if str(err) else ""
    return (
        f"out of memory{detail} in carform {command}; the machine had less memory free than it needed: "
        "free some, or give the command less to do"
    )


def run_script(script: str | Path, argv: Sequence[str] | None = None) -> int:
    """``python scenarios/NAME.py [options]``: ``carform run --video`` on the script's scenario.

    A script next to ``NAME.toml`` runs that file; a script defining ``scenario()`` runs itself.
    Options pass through (``--backend physics``, ``--no-video``, ...).
    """
    script = Path(script)
    toml = script.with_suffix(".toml")
    target = toml if toml.is_file() else script
    argv = list(sys.argv[1:] if argv is None else argv)
    # A scenario script is the showcase path: it renders the video unless told not to.
    if not any(a in ("--video", "--no-video") for a in argv):
        argv.append("--video")
    return main(["run", str(target), *argv])


if __name__ == "__main__":
    sys.exit(main())
