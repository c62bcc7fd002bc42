"""``carform`` command line: run, compare, export, check and list scenarios.

Exit status: 0 success; 2 bad input (a scenario key, a path, an option), reported in one line
naming what is wrong and how to fix it, without a traceback; 3 a simulation that stopped early
(a MuJoCo warning), whose recorded part is written all the same; 130 interrupted. Files already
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
    run.add_argument("--out", type=Path, help="output folder (default renders/NAME/)")
    run.add_argument("--no-plots", action="store_true", help="skip the PNG figures")
    run.add_argument("--quiet", action="store_true", help="no progress bar or summary")

    comp = sub.add_parser("compare", help="run both backends and compare (compare.json, overlay figures)")
    comp.add_argument("scenario")
    comp.add_argument("--duration", type=float, help="override the scenario duration [s]")
    comp.add_argument("--out", type=Path, help="output folder (default renders/NAME/compare/)")
    comp.add_argument("--no-plots", action="store_true", help="skip the PNG figures")
    comp.add_argument("--quiet", action="store_true", help="no progress bar or summary")

    export = sub.add_parser(
        "export", help="write the assembled MuJoCo world as MJCF (opens in MuJoCo's viewer)"
    )
    export.add_argument("scenario")
    export.add_argument("output", type=Path, help="the .xml file to write")

    check = sub.add_parser("check", help="validate a scenario without running it")
    check.add_argument("scenario")

    sub.add_parser("list", help="list the shipped scenarios")
    return p


def _load(args: argparse.Namespace) -> Scenario:
    from carform_mj import scenario

    sc = scenario.load(args.scenario)
    if getattr(args, "duration", None) is not None:
        sc = sc.replace(duration=args.duration)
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
    if not args.quiet:
        m = result.metrics
        print(f"{sc.name} ({args.backend}): final max error {m['final_error_max']:.3g} m, "
              f"converged (< {m['tol']} m) at {_when(m['convergence_time'])}, "
              f"last saturated at {_when(m['last_saturated_time'])}")  # fmt: skip
        print(f"wrote {len(result.files)} files to {result.out_dir}")
    return 0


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
    if not args.quiet:
        kin, phy = summary["convergence_time"]
        print(f"{sc.name}: α deviation physics vs kinematic RMS {summary['alpha_deviation_rms']:.3g} m, "
              f"max {summary['alpha_deviation_max']:.3g} m; converged at {_when(kin)} (kinematic), "
              f"{_when(phy)} (physics)")  # fmt: skip
        print(f"wrote {out_dir}")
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
    from carform_mj import scenario

    sc = scenario.load(args.scenario)
    print(f"{sc.name}: ok ({sc.num_robots} robots, {sc.control.mode}, {sc.duration:g} s)")
    return 0


def _cmd_list(args: argparse.Namespace) -> int:
    from carform_mj import scenario

    for name in scenario.available():
        print(name)
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``carform`` console script; returns the exit status."""
    args = _parser().parse_args(argv)
    commands = {"run": _cmd_run, "compare": _cmd_compare, "export": _cmd_export, "check": _cmd_check,
                "list": _cmd_list}  # fmt: skip
    command = commands[args.command]
    try:
        return command(args)
    except ValueError as err:
        print(f"carform: error: {err}", file=sys.stderr)
        return 2
    except RuntimeError as err:  # runner.SimulationError: the recorded part is on disk
        if not hasattr(err, "out_dir"):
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
        print("carform: interrupted; files already written are complete and kept", file=sys.stderr)
        return 130


def run_script(script: str | Path, argv: Sequence[str] | None = None) -> int:
    """``python scenarios/NAME.py [options]``: ``carform run`` on the scenario the script belongs to.

    A script next to ``NAME.toml`` runs that file; a script defining ``scenario()`` runs itself.
    """
    script = Path(script)
    toml = script.with_suffix(".toml")
    target = toml if toml.is_file() else script
    return main(["run", str(target), *(sys.argv[1:] if argv is None else argv)])


if __name__ == "__main__":
    sys.exit(main())
