"""``carform`` command line: run, check and list scenarios.

Bad input (a scenario key, a path, an option) is reported in one line naming what is wrong and
how to fix it, with exit status 2 and no traceback. Files already written are kept: every output
is written atomically.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path

from carform_mj import __version__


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
    run.add_argument("--backend", choices=BACKENDS, default="kinematic")
    run.add_argument("--duration", type=float, help="override the scenario duration [s]")
    run.add_argument("--out", type=Path, help="output folder (default renders/NAME/)")
    run.add_argument("--no-plots", action="store_true", help="skip the PNG figures")
    run.add_argument("--quiet", action="store_true", help="no progress bar or summary")

    check = sub.add_parser("check", help="validate a scenario without running it")
    check.add_argument("scenario")

    sub.add_parser("list", help="list the shipped scenarios")
    return p


def _cmd_run(args: argparse.Namespace) -> int:
    from carform_mj import runner, scenario

    sc = scenario.load(args.scenario)
    if args.duration is not None:
        sc = sc.replace(duration=args.duration)
    out_dir = args.out if args.out is not None else runner.default_out_dir(sc)
    if out_dir.exists() and not out_dir.is_dir():
        raise ValueError(f"--out: {out_dir} exists and is not a folder; choose another path")

    bar = None
    if not args.quiet:
        from tqdm import tqdm

        bar_format = "{desc}: {percentage:3.0f}%|{bar}| {n:.0f}/{total:.0f} s sim [{elapsed}<{remaining}]"
        bar = tqdm(total=sc.duration, desc=sc.name, leave=False, bar_format=bar_format)

    def progress(t: float) -> None:
        bar.update(t - bar.n)

    try:
        result = runner.run(
            sc, backend=args.backend, out_dir=out_dir, plots=not args.no_plots,
            progress=progress if bar is not None else None,
        )  # fmt: skip
    finally:
        if bar is not None:
            bar.close()
    if not args.quiet:
        m = result.metrics
        conv = m["convergence_time"]
        last_sat = m["last_saturated_time"]
        print(f"{sc.name} ({args.backend}): final max error {m['final_error_max']:.3g} m, "
              f"converged (< {m['tol']} m) at {'never' if conv is None else f'{conv:.2f} s'}, "
              f"last saturated at {'never' if last_sat is None else f'{last_sat:.2f} s'}")  # fmt: skip
        print(f"wrote {len(result.files)} files to {result.out_dir}")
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
    command = {"run": _cmd_run, "check": _cmd_check, "list": _cmd_list}[args.command]
    try:
        return command(args)
    except ValueError as err:
        print(f"carform: error: {err}", file=sys.stderr)
        return 2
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
