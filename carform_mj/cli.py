"""``carform`` command line: run, compare, render, view, export, check and list scenarios.

Exit status: 0 success; 2 bad input (a scenario key, a path, an option), reported in one line
naming what is wrong and how to fix it, without a traceback; 3 a simulation that stopped early
(a MuJoCo warning), whose recorded part is written all the same; 4 a video that could not be
made (no GL, encoder failure) after the simulation outputs were written; 130 interrupted. Files already
written are kept: every output is written atomically.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

from carform_mj import __version__

if TYPE_CHECKING:  # the CLI imports the heavy modules only for the command it runs
    from carform_mj.scenario import Scenario


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> None:  # argparse exits 2 too; keep its one-line format
        self.print_usage(sys.stderr)
        self.exit(2, f"carform: error: {message}\n")


def _nonnegative_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
    if value < 0:
        raise argparse.ArgumentTypeError(f"must be >= 0, got {value}")
    return value


def _positive_int(text: str) -> int:
    value = _nonnegative_int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1, got {value}")
    return value


def _video_options(p: argparse.ArgumentParser, *, default_on: bool) -> None:
    what = "on by default for --backend physics" if default_on else "with --video"
    g = p.add_argument_group(f"video ({what}; docs/rendering.md)")
    g.add_argument("--fps", type=float, default=30.0, help="frames per second of video (default 30)")
    g.add_argument("--speed", type=float, help="playback speed-up (default: the video lasts at most ~30 s)")
    g.add_argument("--camera", default="top", help="top | chase | a camera of the scene (e.g. oblique)")
    g.add_argument("--chase-robot", type=int, default=1, help="robot the chase camera follows (1-based)")
    g.add_argument("--size", default="640x480", help="frame size WxH, even numbers (default 640x480)")
    g.add_argument("--quality", choices=("draft", "high"), default="draft",
                   help="draft: no shadows/MSAA (fast on a CPU); high: shadows, 4x MSAA, skybox")  # fmt: skip
    g.add_argument("--gif", action="store_true", help="write NAME.gif as well (or alone, with --no-video)")


def _parser() -> argparse.ArgumentParser:
    from carform_mj.runner import BACKENDS

    p = _Parser(prog="carform", description="Formation and marching control of car-like robots.")
    p.add_argument("--version", action="version", version=f"carform-mj {__version__}")
    sub = p.add_subparsers(dest="command", required=True, parser_class=_Parser)

    run = sub.add_parser("run", help="simulate a scenario and write rollout, metrics and figures")
    run.add_argument("scenario", help="a shipped scenario name (see `carform list`) or a .toml/.py path")
    run.add_argument(
        "--backend",
        choices=BACKENDS,
        default="kinematic",
        help="kinematic: ideal model (eq. 2), RK4; physics: MuJoCo cars through actuators",
    )
    run.add_argument("--duration", type=float, help="override the scenario duration [s]")
    run.add_argument("--no-avoidance", action="store_true",
                     help="drop the [avoidance] table (outputs in renders/NAME_plain/)")  # fmt: skip
    run.add_argument("--out", type=Path, help="output folder (default renders/NAME/)")
    run.add_argument("--no-plots", action="store_true", help="skip the PNG figures")
    run.add_argument("--quiet", action="store_true", help="no progress bar or summary")
    video_help = "write NAME.mp4 and NAME_final.png (default: on for physics, off for kinematic)"
    run.add_argument("--video", action=argparse.BooleanOptionalAction, default=None, help=video_help)
    _video_options(run, default_on=True)

    comp = sub.add_parser("compare", help="run both backends and compare (compare.json, overlay figures)")
    comp.add_argument("scenario")
    comp.add_argument("--duration", type=float, help="override the scenario duration [s]")
    comp.add_argument("--no-avoidance", action="store_true", help="drop the scenario's [avoidance] table")
    comp.add_argument("--out", type=Path, help="output folder (default renders/NAME/compare/)")
    comp.add_argument("--no-plots", action="store_true", help="skip the PNG figures")
    comp.add_argument("--quiet", action="store_true", help="no progress bar or summary")
    comp.add_argument(
        "--video", action="store_true", help="one video: physics cars with ideal-kinematics ghosts"
    )
    _video_options(comp, default_on=False)

    rend = sub.add_parser(
        "render", help="(re-)render a run folder's rollout.npz as video, without simulating"
    )
    rend.add_argument("run_dir", type=Path, help="a folder written by carform run (or carform compare)")
    rend.add_argument("--out", type=Path, help="output folder (default: the run folder)")
    rend.add_argument("--quiet", action="store_true", help="no progress bar")
    rend.add_argument(
        "--no-video", dest="video", action="store_false", help="only the final still (and --gif)"
    )
    _video_options(rend, default_on=True)

    view = sub.add_parser("view", help="play a scenario in MuJoCo's interactive viewer (needs a display)")
    view.add_argument("scenario")
    view.add_argument("--backend", choices=BACKENDS, default="physics")
    view.add_argument("--duration", type=float, help="override the scenario duration [s]")
    view.add_argument("--speed", type=float, default=1.0, help="playback speed-up (default 1: real time)")

    export = sub.add_parser(
        "export", help="write the assembled MuJoCo world as MJCF (opens in MuJoCo's viewer)"
    )
    export.add_argument("scenario")
    export.add_argument("output", type=Path, help="the .xml file to write")

    check = sub.add_parser("check", help="validate a scenario without running it")
    check.add_argument("scenario")

    sub.add_parser("list", help="list the shipped scenarios")

    _sweep_parser(sub)
    return p


def _sweep_parser(sub: Any) -> None:
    """``carform sweep SPEC [--workers N] [--scheduler tcp://HOST:PORT] [--out DIR] ...``."""
    p = sub.add_parser("sweep", help="run a parameter sweep from a sweep spec (docs/sweeps.md)")
    p.add_argument("spec", help="sweep spec TOML, or the name of a shipped one (see `carform list`)")
    p.add_argument("--workers", type=_nonnegative_int, help="local worker processes (default: all cores; "
                   "0: in this process)")  # fmt: skip
    p.add_argument("--scheduler", metavar="tcp://HOST:PORT", help="run on this Dask scheduler instead")
    p.add_argument("--out", type=Path, help="output folder (default renders/sweeps/NAME/); rerun to resume")
    p.add_argument("--chunk-size", type=_positive_int, help="rollouts per task (default: automatic)")
    p.add_argument("--no-plots", action="store_true", help="skip the PNG figures")
    p.add_argument("--quiet", action="store_true", help="no progress bar or summary")


def _load(args: argparse.Namespace) -> Scenario:
    from carform_mj import scenario

    sc = scenario.load(args.scenario)
    if getattr(args, "duration", None) is not None:
        sc = sc.replace(duration=args.duration)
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


def _when(value: float | None) -> str:
    return "never" if value is None else f"{value:.2f} s"


def _cmd_run(args: argparse.Namespace) -> int:
    from carform_mj import runner

    sc = _load(args)
    out_dir = _check_out(args.out if args.out is not None else runner.default_out_dir(sc))
    bar = _progress_bar(sc.duration, f"{sc.name} ({args.backend})", args.quiet)
    try:
        result = runner.run(
            sc, backend=args.backend, out_dir=out_dir, plots=not args.no_plots,
            progress=None if bar is None else lambda t: bar.update(t - bar.n),
        )  # fmt: skip
    finally:
        if bar is not None:
            bar.close()
    video = args.video if args.video is not None else args.backend == "physics"
    files = list(result.files)
    if video or args.gif:
        files += _render(args, sc, result.rollout, out_dir, name=sc.name, video=video)
    if not args.quiet:
        m = result.metrics
        print(f"{sc.name} ({args.backend}): final max error {m['final_error_max']:.3g} m, "
              f"converged (< {m['tol']} m) at {_when(m['convergence_time'])}, "
              f"last saturated at {_when(m['last_saturated_time'])}")  # fmt: skip
        print(f"wrote {len(files)} files to {result.out_dir}")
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
    bars: dict = {}

    def progress(backend: str, t: float) -> None:
        if backend not in bars:
            for done in bars.values():  # one backend after the other: close the finished bar
                done.close()
            bars[backend] = _progress_bar(sc.duration, f"{sc.name} ({backend})", False)
        bars[backend].update(t - bars[backend].n)

    try:
        summary = runner.compare(sc, out_dir=out_dir, plots=not args.no_plots,
                                 progress=None if args.quiet else progress)  # fmt: skip
    finally:
        for bar in bars.values():
            bar.close()
    if args.video or args.gif:
        from carform_mj import render

        _, phy_rollout = render.load_run(out_dir / "physics")
        _, kin_rollout = render.load_run(out_dir / "kinematic")
        _render(
            args, sc, phy_rollout, out_dir, name=f"{sc.name}_compare", video=args.video, ghost=kin_rollout
        )
    if not args.quiet:
        kin, phy = summary["convergence_time"]
        print(f"{sc.name}: α deviation physics vs kinematic RMS {summary['alpha_deviation_rms']:.3g} m, "
              f"max {summary['alpha_deviation_max']:.3g} m; converged at {_when(kin)} (kinematic), "
              f"{_when(phy)} (physics)")  # fmt: skip
        print(f"wrote {out_dir}")
    return 0


def _cmd_render(args: argparse.Namespace) -> int:
    from carform_mj import render

    run_dir = args.run_dir
    if not run_dir.is_dir():
        raise ValueError(f"run_dir: {run_dir} is not a folder written by carform run")
    out_dir = _check_out(args.out if args.out is not None else run_dir)
    if (run_dir / "physics").is_dir() and (run_dir / "kinematic").is_dir():  # a compare folder
        sc, rollout = render.load_run(run_dir / "physics")
        _, ghost = render.load_run(run_dir / "kinematic")
        name = f"{sc.name}_compare"
    else:
        sc, rollout = render.load_run(run_dir)
        ghost, name = None, sc.name
    files = _render(args, sc, rollout, out_dir, name=name, video=args.video, ghost=ghost)
    if not args.quiet:
        print(f"wrote {', '.join(str(f) for f in files)}")
    return 0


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
    from carform_mj import physics, world

    sc = _load(args)
    if args.output.suffix != ".xml":
        raise ValueError(f"output: {args.output} should end in .xml")
    if args.output.is_dir():
        raise ValueError(f"output: {args.output} is a folder; give a file name ending in .xml")
    path = world.export_xml(physics.build_spec(sc), args.output)
    print(f"wrote {path} ({sc.num_robots} robots); open it with: python -m mujoco.viewer --mjcf={path}")
    return 0


def _cmd_check(args: argparse.Namespace) -> int:
    sc = _load(args)
    print(f"{sc.name}: ok ({sc.num_robots} robots, {sc.control.mode}, {sc.duration:g} s)")
    return 0


def _cmd_list(args: argparse.Namespace) -> int:
    from carform_mj import scenario

    for name in scenario.available():
        print(name)
    return 0


def _cmd_sweep(args: argparse.Namespace) -> int:
    """Run or resume a sweep; a ValueError (bad spec, out dir or value) goes to :func:`main`."""
    from carform_mj import sweep

    spec = sweep.load_spec(args.spec)
    bar = None
    if not args.quiet:
        from tqdm import tqdm

        bar = tqdm(desc=f"{spec.name} ({spec.backend})", unit="rollout", leave=False)

    def progress(done: int, total: int) -> None:
        if bar is not None:
            bar.total = total
            bar.update(done - bar.n)

    try:
        result = sweep.run(
            spec, out_dir=args.out, workers=args.workers, scheduler=args.scheduler,
            chunk_size=args.chunk_size, plots=not args.no_plots, progress=progress,
        )  # fmt: skip
    finally:
        if bar is not None:
            bar.close()
    if not args.quiet:
        s = sweep.summarize(result.rows)
        print(f"{spec.name}: {s['rollouts']} rollouts ({result.computed} computed, {result.skipped} already "
              f"done) in {result.wall_time:.1f} s; {s['converged']} converged, {s['collisions']} with the "
              f"collision proxy, {s['stopped_early']} stopped early")  # fmt: skip
        print(f"wrote {result.out_dir / 'results.csv'} and {len(result.files) - 1} other files")
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``carform`` console script; returns the exit status."""
    args = _parser().parse_args(argv)
    commands = {"run": _cmd_run, "compare": _cmd_compare, "render": _cmd_render, "view": _cmd_view,
                "export": _cmd_export, "check": _cmd_check, "list": _cmd_list,
                "sweep": _cmd_sweep}  # fmt: skip
    command = commands[args.command]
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
        print(f"carform: error: {err.strerror or err} ({err.filename or ''})", file=sys.stderr)
        return 2
    except MemoryError as err:  # e.g. a --duration far too long for the recorded samples
        print(f"carform: error: {err}; shorten the duration or raise sim.record_dt", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        if args.command == "sweep":
            print(
                "carform: interrupted; finished chunks are kept in OUT/parts/; rerun to resume",
                file=sys.stderr,
            )
        else:
            print("carform: interrupted; files already written are complete and kept", file=sys.stderr)
        return 130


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
