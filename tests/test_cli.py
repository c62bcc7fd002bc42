"""Tests for the ``carform`` command line: outputs, determinism, errors, atomic files, entry points,
``--set`` / ``--seed``, ``list``."""

from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from carform_mj import carmodel, cli, runner, scenario, scenario_files, sweep
from carform_mj.resources import SCENARIOS_DIR, SWEEPS_DIR
from carform_mj.rollout import CORE_FIELDS, Rollout

REPO = Path(__file__).resolve().parent.parent
SATURATED = "paper_marching_saturated"
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def run_ok(*argv: str) -> None:
    assert cli.main(["run", *argv]) == 0


def assert_cli_error(capsys: pytest.CaptureFixture[str], argv: list[str], *needles: str) -> str:
    """``carform ARGV`` exits 2 with one ``carform: error:`` line containing every needle."""
    assert cli.main(argv) == 2
    out, err = capsys.readouterr()
    assert out == ""
    assert "Traceback" not in err
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert lines[0].startswith("carform: error: "), err
    for needle in needles:
        assert needle in lines[0], f"{needle!r} not in {lines[0]!r}"
    return lines[0]


def no_tmp_files(folder: Path) -> bool:
    return not [p for p in folder.iterdir() if p.name.endswith(".tmp")]


# -- one full run of the paper's Sim 2, shared by several tests ------------------------------------


@pytest.fixture(scope="module")
def sim2_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("sim2") / "out"
    run_ok(SATURATED, "--duration", "2", "--out", str(out), "--quiet")
    return out


def test_run_writes_rollout_with_documented_shapes(sim2_run: Path) -> None:
    sc = scenario.load(SATURATED)
    with np.load(sim2_run / "rollout.npz", allow_pickle=False) as data:
        arrays = {name: data[name] for name in data.files}
    assert set(CORE_FIELDS) <= set(arrays)
    t_len = 201  # 2 s at record_dt = 0.01, both ends included
    expected = {
        "t": (t_len,),
        "pose": (t_len, 3, 4),
        "alpha": (t_len, 3, 2),
        "control": (t_len, 3, 2),
        "ref": (t_len, 2),
        "alpha_ref": (t_len, 3, 2),
        "steer_state": (t_len, 3),
        "steer_limit": (3,),
    }
    for name, shape in expected.items():
        assert arrays[name].shape == shape, name
        assert arrays[name].dtype == np.float64, name
        assert np.all(np.isfinite(arrays[name])), name
    t = arrays["t"]
    np.testing.assert_allclose(t, np.arange(t_len) * 0.01, atol=1e-12)
    np.testing.assert_allclose(arrays["pose"][0], sc.poses, atol=1e-12)
    np.testing.assert_array_equal(arrays["steer_limit"], [math.pi / 8] * 3)
    # The physical steering angle never exceeds b*; the anti-windup state does (saturated start).
    beta = arrays["pose"][..., 3]
    assert np.max(np.abs(beta)) <= math.pi / 8 + 1e-12
    assert np.max(np.abs(arrays["steer_state"])) > math.pi / 8
    np.testing.assert_array_equal(beta, np.clip(arrays["steer_state"], -math.pi / 8, math.pi / 8))
    # Eq. (21) and the offsets from the leader, robot 3.
    np.testing.assert_allclose(
        arrays["ref"], np.c_[30 * np.cos(np.pi * t / 60), 15 * np.sin(np.pi * t / 60)], atol=1e-9
    )
    np.testing.assert_allclose(
        arrays["alpha_ref"] - arrays["ref"][:, None, :],
        np.broadcast_to([[16.5, 0.0], [16.5, -11.0], [0.0, 0.0]], (t_len, 3, 2)),
        atol=1e-9,
    )
    # α is the control point of eq. (6) of the recorded pose.
    np.testing.assert_allclose(
        arrays["alpha"], carmodel.alpha(arrays["pose"], np.full(3, 3.0), np.full(3, 0.5)), atol=1e-9
    )
    x, _, th, b = np.moveaxis(arrays["pose"], -1, 0)
    np.testing.assert_allclose(arrays["alpha"][..., 0], x + 3 * np.cos(th) + 0.5 * np.cos(th + b), atol=1e-9)
    # The rollout loads back through the contract class.
    rollout = Rollout.load(sim2_run / "rollout.npz")
    assert rollout.num_robots == 3


def test_run_writes_metrics_consistent_with_the_rollout(sim2_run: Path) -> None:
    m = json.loads((sim2_run / "metrics.json").read_text(encoding="utf-8"))
    for key in (
        "convergence_time",
        "saturated_fraction",
        "last_saturated_time",
        "min_distance",
        "robots",
        "scenario",
        "backend",
        "versions",
        "seed",
        "final_error_max",
        "rms_error_max",
        "tol",
    ):
        assert key in m, key
    assert m["scenario"] == SATURATED
    assert m["backend"] == "kinematic"
    assert m["seed"] == 0
    assert m["tol"] == 0.1
    assert {"carform_mj", "python", "numpy", "numba"} <= set(m["versions"])
    assert m["scenario_table"]["duration"] == 2.0

    r = Rollout.load(sim2_run / "rollout.npz")
    err = np.linalg.norm(r.alpha - r.alpha_ref, axis=-1)
    assert [rob["robot"] for rob in m["robots"]] == [1, 2, 3]
    for i, rob in enumerate(m["robots"]):
        for key in (
            "final_error",
            "rms_error",
            "convergence_time",
            "saturated_fraction",
            "last_saturated_time",
        ):
            assert key in rob, key
        assert rob["final_error"] == pytest.approx(err[-1, i], rel=1e-12)
        assert rob["rms_error"] == pytest.approx(np.sqrt(np.mean(err[:, i] ** 2)), rel=1e-12)
        sat = np.abs(r.steer_state[:, i]) > r.steer_limit[i]
        assert rob["saturated_fraction"] == pytest.approx(sat.mean())
        assert rob["last_saturated_time"] == pytest.approx(r.t[np.flatnonzero(sat)[-1]])
        # 2 s into Sim 2 the robots are still metres away and steering against the limit.
        assert rob["final_error"] > 1.0
        assert rob["convergence_time"] is None
    assert m["convergence_time"] is None
    assert 0 < m["saturated_fraction"] <= 1
    assert m["final_error_max"] == pytest.approx(err[-1].max(), rel=1e-12)
    # Smallest axle distance over time and pairs, recomputed by brute force.
    xy = r.pose[..., :2]
    d = np.linalg.norm(xy[:, :, None] - xy[:, None, :], axis=-1)
    d[:, np.arange(3), np.arange(3)] = np.inf
    assert m["min_distance"]["axle"]["distance"] == pytest.approx(d.min(), rel=1e-12)
    ti, a, b = np.unravel_index(np.argmin(d), d.shape)
    assert sorted(m["min_distance"]["axle"]["robots"]) == sorted([int(a) + 1, int(b) + 1])
    assert m["min_distance"]["axle"]["time"] == pytest.approx(r.t[ti])


def test_run_writes_the_figures(sim2_run: Path) -> None:
    pngs = sorted(sim2_run.glob("*.png"))
    kinds = ("controls", "distance", "error", "steering", "trajectories")
    assert [p.name for p in pngs] == [f"{SATURATED}_{k}.png" for k in kinds]
    for png in pngs:
        assert png.name.startswith(SATURATED)
        data = png.read_bytes()
        assert data[:8] == PNG_MAGIC
        assert len(data) > 10_000  # an actual plot, not an empty canvas
    assert no_tmp_files(sim2_run)


def test_run_is_deterministic(sim2_run: Path, tmp_path: Path) -> None:
    run_ok(SATURATED, "--duration", "2", "--out", str(tmp_path / "again"), "--quiet", "--no-plots")
    assert (tmp_path / "again" / "rollout.npz").read_bytes() == (sim2_run / "rollout.npz").read_bytes()
    # metrics differ only where they should not differ at all: nowhere.
    assert (tmp_path / "again" / "metrics.json").read_bytes() == (sim2_run / "metrics.json").read_bytes()


def test_duration_changes_the_rollout(sim2_run: Path, tmp_path: Path) -> None:
    run_ok(SATURATED, "--duration", "1", "--out", str(tmp_path), "--quiet", "--no-plots")
    short, long = Rollout.load(tmp_path / "rollout.npz"), Rollout.load(sim2_run / "rollout.npz")
    assert short.t.shape == (101,)
    np.testing.assert_array_equal(short.pose, long.pose[:101])  # the same run, cut at t = 1


# -- options and output folders --------------------------------------------------------------------


def test_no_plots_writes_no_png(tmp_path: Path) -> None:
    run_ok("paper_marching", "--duration", "1", "--out", str(tmp_path), "--quiet", "--no-plots")
    assert sorted(p.name for p in tmp_path.iterdir()) == [
        "carform-manifest.json",
        "metrics.json",
        "rollout.npz",
    ]


def test_default_out_dir_is_renders_name(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.chdir(tmp_path)  # outputs go where the user is, not into the package
    assert runner.default_out_dir(scenario.load("paper_marching")) == tmp_path / "renders" / "paper_marching"
    run_ok("paper_marching", "--duration", "1", "--quiet", "--no-plots")
    out = tmp_path / "renders" / "paper_marching"
    assert sorted(p.name for p in out.iterdir()) == ["carform-manifest.json", "metrics.json", "rollout.npz"]


def test_summary_when_not_quiet(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert cli.main(["run", SATURATED, "--duration", "1", "--out", str(tmp_path), "--no-plots"]) == 0
    out, err = capsys.readouterr()
    assert f"{SATURATED} (kinematic): final max error" in out
    assert "last saturated at 1.00 s" in out
    assert f"wrote 2 files to {tmp_path}" in out
    assert "Traceback" not in err


def test_quiet_prints_nothing(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    run_ok("paper_marching", "--duration", "1", "--out", str(tmp_path), "--quiet", "--no-plots")
    assert capsys.readouterr() == ("", "")


def test_run_a_toml_file_by_path(tmp_path: Path) -> None:
    text = (SCENARIOS_DIR / "paper_marching.toml").read_text(encoding="utf-8")
    path = tmp_path / "mine.toml"
    path.write_text(text.replace('name = "paper_marching"', 'name = "mine"'), encoding="utf-8")
    run_ok(str(path), "--duration", "1", "--out", str(tmp_path / "out"), "--quiet", "--no-plots")
    m = json.loads((tmp_path / "out" / "metrics.json").read_text(encoding="utf-8"))
    assert m["scenario"] == "mine"


# -- bad input: exit 2, one line, no traceback -----------------------------------------------------


def test_unknown_scenario(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    line = assert_cli_error(capsys, ["run", "does_not_exist", "--out", str(tmp_path)], "'does_not_exist'")
    assert "shipped: " in line and SATURATED in line
    assert list(tmp_path.iterdir()) == []


def test_toml_with_a_bad_key(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    text = (SCENARIOS_DIR / "paper_marching.toml").read_text(encoding="utf-8")
    path = tmp_path / "bad.toml"
    path.write_text(text.replace("l3 = 3.0", "l33 = 3.0"), encoding="utf-8")
    assert_cli_error(
        capsys,
        ["run", str(path), "--out", str(tmp_path / "o")],
        "vehicle.l33: unknown key",
        "did you mean 'l3'?",
    )
    assert not (tmp_path / "o").exists()
    assert_cli_error(capsys, ["check", str(path)], "vehicle.l33: unknown key")


def test_invalid_toml(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    path = tmp_path / "broken.toml"
    path.write_text("name = \n", encoding="utf-8")
    assert_cli_error(capsys, ["check", str(path)], "broken.toml: not valid TOML")


def test_broken_python_scenario(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    path = tmp_path / "broken.py"
    path.write_text("def scenario(:\n", encoding="utf-8")
    assert_cli_error(capsys, ["check", str(path)], "broken.py: importing the script failed: SyntaxError")


@pytest.mark.parametrize(
    ("duration", "needle"),
    [
        ("-1", "duration: must be > 0, got -1.0"),
        ("0", "duration: must be > 0"),
        ("1.005", "duration: must be a whole multiple of sim.record_dt = 0.01"),
        ("nan", "duration: must be finite"),
        ("inf", "duration: must be finite"),
        ("1e12", "duration: records 3e+14 robot-samples (limit 2e+08); shorten it or raise sim.record_dt"),
        ("1e300", "duration: records 3e+302 robot-samples"),
    ],
)
def test_bad_duration(capsys: pytest.CaptureFixture[str], tmp_path: Path, duration: str, needle: str) -> None:
    assert_cli_error(
        capsys, ["run", SATURATED, "--duration", duration, "--quiet", "--out", str(tmp_path / "o")], needle
    )
    assert not (tmp_path / "o").exists()


def test_out_is_an_existing_file(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    target = tmp_path / "afile"
    target.write_text("keep me", encoding="utf-8")
    assert_cli_error(
        capsys,
        ["run", "paper_marching", "--duration", "1", "--out", str(target)],
        "--out: ",
        "exists and is not a folder",
    )
    assert target.read_text(encoding="utf-8") == "keep me"


def test_out_below_an_existing_file(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    target = tmp_path / "afile"
    target.write_text("keep me", encoding="utf-8")
    assert_cli_error(
        capsys,
        ["run", "paper_marching", "--duration", "1", "--quiet", "--out", str(target / "sub")],
        str(target),
    )
    assert target.read_text(encoding="utf-8") == "keep me"


@pytest.mark.parametrize(
    ("argv", "needle"),
    [
        (["run", "paper_marching", "--backend", "nope"], "argument --backend: invalid choice: 'nope'"),
        (["run", "paper_marching", "--duration", "abc"], "argument --duration: invalid float value"),
        (["run"], "the following arguments are required: scenario"),
        ([], "the following arguments are required: command"),
        (["frobnicate"], "invalid choice: 'frobnicate'"),
        (["run", "paper_marching", "--set", "control.k"], "argument --set: expected KEY=VALUE"),
        (["run", "paper_marching", "--set", "=2"], "argument --set: expected KEY=VALUE"),
        (["compare", "paper_marching", "--seed", "-1"], "argument --seed: must be >= 0, got -1"),
        (["run", "paper_marching", "--seed", "x"], "argument --seed: expected an integer, got 'x'"),
    ],
)
def test_argparse_errors(capsys: pytest.CaptureFixture[str], argv: list[str], needle: str) -> None:
    with pytest.raises(SystemExit) as info:
        cli.main(argv)
    assert info.value.code == 2
    out, err = capsys.readouterr()
    assert out == ""
    assert "Traceback" not in err
    errors = [line for line in err.splitlines() if "error" in line]
    assert len(errors) == 1, err
    assert errors[0].startswith("carform: error: ") and needle in errors[0], err


@pytest.mark.parametrize(
    ("argv", "unknown"),
    [
        (["run", "paper_marching", "--bogus"], "--bogus"),
        (["run", "paper_marching", "--duration", "1", "extra"], "extra"),
        (["compare", "paper_marching", "--bogus", "1"], "--bogus 1"),
        (["check", "paper_marching", "--frobnicate"], "--frobnicate"),
        (["list", "--bogus"], "--bogus"),
        (["sweep", "basin_sim2", "--bogus"], "--bogus"),
        (["render", "renders/x", "--bogus"], "--bogus"),
    ],
)
def test_a_bad_flag_after_a_subcommand_prints_that_subcommands_usage(
    capsys: pytest.CaptureFixture[str], argv: list[str], unknown: str
) -> None:
    with pytest.raises(SystemExit) as info:
        cli.main(argv)
    assert info.value.code == 2
    out, err = capsys.readouterr()
    assert out == "" and "Traceback" not in err
    assert err.startswith(f"usage: carform {argv[0]} [-h]"), err
    assert "{run,compare" not in err  # not the top-level usage
    errors = [line for line in err.splitlines() if "error" in line]
    assert errors == [f"carform: error: unrecognized arguments: {unknown}"]


def test_a_bad_flag_before_the_subcommand_prints_the_top_level_usage(
    capsys: pytest.CaptureFixture[str],
) -> None:
    with pytest.raises(SystemExit) as info:
        cli.main(["--bogus", "list"])
    assert info.value.code == 2
    err = capsys.readouterr().err
    assert err.startswith("usage: carform [-h] [--version]")
    assert err.strip().splitlines()[-1] == "carform: error: unrecognized arguments: --bogus"


def test_every_positional_argument_has_help() -> None:
    root = cli._parser()
    parsers = {"carform": root}
    for action in root._actions:
        if isinstance(action, argparse._SubParsersAction):
            parsers.update({f"carform {name}": p for name, p in action.choices.items()})
    assert {"carform run", "carform compare", "carform sweep", "carform list"} <= set(parsers)
    for prog, parser in parsers.items():
        for action in parser._actions:
            if not action.option_strings:  # a positional (or the subcommand)
                assert action.help and action.help.strip(), f"{prog}: {action.dest} has no help"
        parser.format_help()  # every help string formats


# -- --set KEY=VALUE and --seed N ------------------------------------------------------------------


def metrics_of(folder: Path) -> dict:
    return json.loads((folder / "metrics.json").read_text(encoding="utf-8"))


def test_set_changes_the_rollout_and_is_recorded(tmp_path: Path) -> None:
    common = ["--duration", "1", "--no-plots", "--quiet"]
    run_ok("paper_marching", *common, "--out", str(tmp_path / "base"))
    run_ok("paper_marching", *common, "--set", "control.k=2", "--out", str(tmp_path / "k2"))
    m = metrics_of(tmp_path / "k2")
    assert m["scenario_table"]["control"]["k"] == 2
    assert metrics_of(tmp_path / "base")["scenario_table"]["control"]["k"] == 5.0
    base, k2 = Rollout.load(tmp_path / "base" / "rollout.npz"), Rollout.load(tmp_path / "k2" / "rollout.npz")
    assert not np.array_equal(base.pose, k2.pose)
    # exactly the rollout of the scenario with k = 2, and nothing else changed
    sc = scenario.load("paper_marching")
    expected = runner.simulate(sc.replace(duration=1.0, control={**sc.table["control"], "k": 2}))
    for name, value in expected.arrays().items():
        np.testing.assert_array_equal(k2.arrays()[name], value, err_msg=name)
    table = dict(m["scenario_table"])
    assert {k: v for k, v in table.items() if k != "control"} == {
        k: v for k, v in metrics_of(tmp_path / "base")["scenario_table"].items() if k != "control"
    }


def test_set_reads_values_as_toml_and_takes_the_sweep_keys(tmp_path: Path) -> None:
    run_ok(
        SATURATED, "--duration", "1", "--no-plots", "--quiet", "--out", str(tmp_path),
        "--set", "control.feedforward=paper",  # a bare string
        "--set", 'description="set from the command line"',  # a TOML string
        "--set", "robots[*].max_speed=5",  # an integer, every robot
        "--set", "robots[2].pose=[1.0, 2.0, 0.5, 0.0]",  # a list
        "--set", "vehicle.steer_limit=0.5",  # a float
        "--set", "physics.friction=0.8",  # a key the scenario leaves unset
        "--set", "initial.heading_offset=0.25",  # a derived key, after the paths
        "--set", "metrics={ tol = 0.2 }",  # an inline table
    )  # fmt: skip
    table = metrics_of(tmp_path)["scenario_table"]
    base = scenario.load(SATURATED).table
    assert table["control"]["feedforward"] == "paper"
    assert table["description"] == "set from the command line"
    assert [r["max_speed"] for r in table["robots"]] == [5, 5, 5]
    assert table["robots"][1]["pose"] == [1.0, 2.0, 0.75, 0.0]
    assert table["robots"][0]["pose"][2] == pytest.approx(base["robots"][0]["pose"][2] + 0.25)
    assert table["vehicle"]["steer_limit"] == 0.5
    assert table["physics"] == {"friction": 0.8}
    assert table["metrics"] == {"tol": 0.2} and metrics_of(tmp_path)["tol"] == 0.2


@pytest.mark.parametrize(
    ("value", "parsed"),
    [
        ("0.5", 0.5),
        ("2", 2),
        ('"paper"', "paper"),
        ("paper", "paper"),
        ("[1, 2]", [1, 2]),
        ("true", True),
        ("", ""),
        ("a b", "a b"),
        ("2024-01-01", "2024-01-01"),  # no scenario key takes a date
        ("1\nname = 'x'", "1\nname = 'x'"),  # one value only
        ("x=y", "x=y"),  # the first '=' splits the key
    ],
)
def test_set_value_parsing(value: str, parsed: object) -> None:
    args = cli._parser().parse_args(["check", "paper_marching", "--set", f"control.mode={value}"])
    assert args.settings == [("control.mode", parsed)]


@pytest.mark.parametrize(
    ("command", "settings", "needles"),
    [
        ("run", ["control.gain=2"], ("--set: 'control.gain': 'gain' does not exist in control",
                                    "accepted keys: feedforward, k, ks, law, leader, mode, stall_speed, "
                                    "steer_feedback")),
        ("compare", ["control.gain=2"], ("--set: 'control.gain': 'gain' does not exist in control",)),
        ("run", ["robots[4].pose[1]=2"], ("--set: 'robots[4].pose[1]': robots[4] does not exist: robots has "
                                         "3 entries (indices are 1-based)",)),
        ("run", ["robots[2].x=3"], ("--set: 'robots[2].x': 'x' does not exist in robots[2]",
                                   "x, y, θ, β are pose[1] .. pose[4]")),
        ("run", ["robots[0].pose=1"], ("--set: 'robots[0].pose': [0] is not a list index", "1-based")),
        ("run", ["vehicle..l3=3"], ("--set: 'vehicle..l3': cannot read ''",)),
        ("run", ["vehicle.l3.x=3"], ("--set: 'vehicle.l3.x': 'vehicle.l3' is a number, not a table",)),
        ("run", ["initial.yaw=1"], ("--set: 'initial.yaw' is not known", "initial.heading_offset")),
        ("run", ["initial.distance_scale=far"], ("--set: initial.distance_scale takes a number, got 'far'",)),
        ("run", ["control.k=2", "control.k=3"], ("--set: 'control.k' is given twice; keep one",)),
        # the changed scenario is validated as a whole
        ("run", ["control.k=-1"], ("control.k: must be > 0",)),
        ("compare", ["control.mode=sideways"], ("control.mode: 'sideways' is not known",)),
        ("run", ["robots[1].pose[4]=1.0"], ("robots[1].pose: initial β = 1.0 exceeds steer_limit",)),
        ("run", ["robots[2].pose[4]=0.3", "vehicle.steer_limit=0.2"],
         ("robots[2].pose: initial β = 0.3 exceeds steer_limit = 0.2",)),
    ],
)  # fmt: skip
def test_set_bad_keys_and_values(
    capsys: pytest.CaptureFixture[str],
    tmp_path: Path,
    command: str,
    settings: list[str],
    needles: tuple[str, ...],
) -> None:
    argv = [command, SATURATED, "--duration", "1", "--quiet", "--out", str(tmp_path / "o")]
    for setting in settings:
        argv += ["--set", setting]
    line = assert_cli_error(capsys, argv, *needles)
    assert line.startswith("carform: error: " + needles[0])
    assert not (tmp_path / "o").exists()


def test_set_checks_each_key_against_the_settings_before_it(capsys: pytest.CaptureFixture[str]) -> None:
    circle = 'trajectory={type = "circle", radius = 20.0, omega = 0.05}'
    assert_cli_error(
        capsys, ["check", "paper_marching", "--set", "trajectory.radius=10"], "'radius' does not exist"
    )
    assert cli.main(["check", "paper_marching", "--set", circle, "--set", "trajectory.radius=10"]) == 0
    assert capsys.readouterr().out == "paper_marching: ok (3 robots, marching, 250 s)\n"


@pytest.mark.parametrize(
    ("argv", "needle"),
    [
        (
            ["--set", "duration=2", "--duration", "1"],
            "--duration: also given as --set duration=...; keep one",
        ),
        (["--set", "seed=2", "--seed", "1"], "--seed: also given as --set seed=...; keep one"),
    ],
)
def test_an_option_and_set_of_the_same_key(
    capsys: pytest.CaptureFixture[str], argv: list[str], needle: str
) -> None:
    assert_cli_error(capsys, ["check", "paper_marching", *argv], needle)


def test_seed_changes_a_seeded_scenario(tmp_path: Path) -> None:
    # delay_square with packet loss: which messages are lost is drawn from the scenario's seed
    common = ["delay_square", "--duration", "2", "--set", "network.loss=0.5", "--no-plots", "--quiet"]
    for name, seed in (("a", "1"), ("b", "2"), ("c", "1")):
        run_ok(*common, "--seed", seed, "--out", str(tmp_path / name))
    assert (
        metrics_of(tmp_path / "a")["seed"] == 1 and metrics_of(tmp_path / "a")["scenario_table"]["seed"] == 1
    )
    assert metrics_of(tmp_path / "b")["seed"] == 2
    a, b = Rollout.load(tmp_path / "a" / "rollout.npz"), Rollout.load(tmp_path / "b" / "rollout.npz")
    assert not np.array_equal(a.pose, b.pose)
    assert (tmp_path / "a" / "rollout.npz").read_bytes() == (tmp_path / "c" / "rollout.npz").read_bytes()
    sc = scenario.load("delay_square")
    table = {**sc.table, "duration": 2.0, "seed": 2, "network": {**sc.table["network"], "loss": 0.5}}
    np.testing.assert_array_equal(runner.simulate(scenario.from_table(table)).pose, b.pose)


def test_compare_takes_set_and_seed(tmp_path: Path) -> None:
    argv = ["compare", "paper_marching", "--duration", "0.5", "--set", "control.k=2", "--seed", "3"]
    assert cli.main([*argv, "--no-plots", "--quiet", "--out", str(tmp_path)]) == 0
    for backend in ("kinematic", "physics"):
        m = metrics_of(tmp_path / backend)
        assert m["scenario_table"]["control"]["k"] == 2 and m["seed"] == 3, backend


# -- summary wording -------------------------------------------------------------------------------


def test_summary_wording_without_saturation(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    # paper_marching has no steering limit, and 1 s is far from converged
    assert cli.main(["run", "paper_marching", "--duration", "1", "--out", str(tmp_path), "--no-plots"]) == 0
    out = capsys.readouterr().out
    assert "not converged (< 0.1 m): error above tol (robots 1, 2, 3), never saturated" in out
    assert "never s" not in out.replace("never saturated", "") and "at never" not in out


def test_one_robot_is_not_robots(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = tmp_path / "solo.toml"
    path.write_text(
        'name = "solo"\nduration = 2.0\n[control]\nmode = "marching"\nk = 1.0\n'
        '[trajectory]\ntype = "circle"\nradius = 10.0\nomega = 0.1\n'
        '[formation]\ngraph = "complete"\nshape = [[0.0, 0.0]]\n[[robots]]\npose = [0.0, 0.0, 0.0, 0.0]\n',
        encoding="utf-8",
    )
    assert cli.main(["check", str(path)]) == 0
    assert capsys.readouterr().out == "solo: ok (1 robot, marching, 2 s)\n"
    assert cli.main(["check", SATURATED, "--set", "duration=2"]) == 0
    assert capsys.readouterr().out == f"{SATURATED}: ok (3 robots, marching, 2 s)\n"


# -- nothing already produced is lost --------------------------------------------------------------


def test_plot_failure_keeps_rollout_and_metrics(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    from carform_mj import plots

    def broken(*args: object, **kwargs: object) -> list[Path]:
        raise RuntimeError("plotting exploded")

    monkeypatch.setattr(plots, "write_figures", broken)
    with pytest.raises(RuntimeError, match="plotting exploded"):
        cli.main(["run", "paper_marching", "--duration", "1", "--out", str(tmp_path), "--quiet"])
    assert sorted(p.name for p in tmp_path.iterdir()) == [
        "carform-manifest.json",
        "metrics.json",
        "rollout.npz",
    ]
    rollout = Rollout.load(tmp_path / "rollout.npz")
    assert rollout.t.shape == (101,)
    m = json.loads((tmp_path / "metrics.json").read_text(encoding="utf-8"))
    assert m["scenario"] == "paper_marching" and len(m["robots"]) == 3


def test_failed_write_keeps_the_previous_rollout(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    run_ok("paper_marching", "--duration", "1", "--out", str(tmp_path), "--quiet", "--no-plots")
    before = (tmp_path / "rollout.npz").read_bytes()
    real_write_bytes = Path.write_bytes

    def disk_full(self: Path, data: bytes) -> int:
        if self.name.startswith(".rollout.npz.") and self.name.endswith(".tmp"):
            real_write_bytes(self, data[: len(data) // 2])  # half-written, then the disk is full
            raise OSError(28, "No space left on device", str(self))
        return real_write_bytes(self, data)

    monkeypatch.setattr(Path, "write_bytes", disk_full)
    assert_cli_error(
        capsys,
        ["run", "paper_marching", "--duration", "2", "--out", str(tmp_path), "--quiet", "--no-plots"],
        "No space left on device",
    )
    assert (tmp_path / "rollout.npz").read_bytes() == before
    assert no_tmp_files(tmp_path)
    monkeypatch.undo()

    # A later successful run replaces it with the complete new file.
    run_ok("paper_marching", "--duration", "2", "--out", str(tmp_path), "--quiet", "--no-plots")
    assert Rollout.load(tmp_path / "rollout.npz").t.shape == (201,)
    assert (
        json.loads((tmp_path / "metrics.json").read_text(encoding="utf-8"))["scenario_table"]["duration"] == 2
    )
    assert no_tmp_files(tmp_path)


# -- check and list --------------------------------------------------------------------------------


def test_check(capsys: pytest.CaptureFixture[str]) -> None:
    assert cli.main(["check", SATURATED]) == 0
    assert capsys.readouterr().out == f"{SATURATED}: ok (3 robots, marching, 250 s)\n"
    wedge = scenario.load("formation_wedge")
    assert cli.main(["check", "formation_wedge"]) == 0
    assert capsys.readouterr().out == f"formation_wedge: ok (10 robots, formation, {wedge.duration:g} s)\n"


def test_check_unknown(capsys: pytest.CaptureFixture[str]) -> None:
    assert_cli_error(capsys, ["check", "nope"], "scenario: 'nope'")


def shipped_sweeps() -> list[str]:
    return sorted(p.stem for p in SWEEPS_DIR.glob("*.toml"))


def test_list(capsys: pytest.CaptureFixture[str]) -> None:
    assert cli.main(["list"]) == 0
    lines = capsys.readouterr().out.splitlines()
    scenarios, sweeps = scenario_files.available(), shipped_sweeps()
    assert lines[0] == "scenarios (carform run NAME):"
    assert lines[1 + len(scenarios)] == "sweep specs (carform sweep NAME):"
    assert len(lines) == 2 + len(scenarios) + len(sweeps)
    for line, name in zip(lines[1 : 1 + len(scenarios)], scenarios, strict=True):
        assert line.split()[0] == name
        assert line.endswith(scenario.load(name).description)
    for line, name in zip(lines[2 + len(scenarios) :], sweeps, strict=True):
        assert line.split()[0] == name
        assert line.endswith(sweep.load_spec(name).description)
    assert any(line.split()[0] == SATURATED and "Sim 2" in line for line in lines)


def test_list_json(capsys: pytest.CaptureFixture[str]) -> None:
    assert cli.main(["list", "--json"]) == 0
    entries = json.loads(capsys.readouterr().out)
    assert [(e["name"], e["kind"]) for e in entries] == [
        *((name, "scenario") for name in scenario_files.available()),
        *((name, "sweep") for name in shipped_sweeps()),
    ]
    for e in entries:
        assert set(e) == {"name", "kind", "description", "source"}
        assert e["description"] and "\n" not in e["description"]
        source = Path(e["source"])
        assert source.is_file() and source.stem == e["name"]
        if e["kind"] == "scenario":
            assert scenario.load(source).description == e["description"]
        else:
            assert source.parent == SWEEPS_DIR and sweep.load_spec(source).description == e["description"]
    assert next(e for e in entries if e["name"] == "paper_marching")["source"].endswith("paper_marching.toml")
    assert next(e for e in entries if e["name"] == "group_grid_30")["source"].endswith("group_grid_30.py")


def test_list_describes_a_sweep_spec_without_a_description(
    capsys: pytest.CaptureFixture[str], tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from carform_mj import resources

    (tmp_path / "commented.toml").write_text("\n#\n# Gain sweep around Sim 1.\n# more\nbase = 'x'\n")
    (tmp_path / "bare.toml").write_text("base = 'paper_marching'\n")
    monkeypatch.setattr(resources, "SWEEPS_DIR", tmp_path)
    assert cli.main(["list", "--json"]) == 0
    sweeps = {
        e["name"]: e["description"] for e in json.loads(capsys.readouterr().out) if e["kind"] == "sweep"
    }
    assert sweeps == {"bare": "bare", "commented": "Gain sweep around Sim 1."}


def test_version(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as info:
        cli.main(["--version"])
    assert info.value.code == 0
    assert capsys.readouterr().out.strip() == "carform-mj 0.1.0"


# -- every shipped scenario runs -------------------------------------------------------------------


@pytest.mark.parametrize("name", scenario_files.available())
def test_every_shipped_scenario_runs(name: str, tmp_path: Path) -> None:
    run_ok(name, "--duration", "1", "--no-plots", "--quiet", "--out", str(tmp_path))
    sc = scenario.load(name)
    r = Rollout.load(tmp_path / "rollout.npz")
    t_len = round(1.0 / sc.sim.record_dt) + 1
    assert r.pose.shape == (t_len, sc.num_robots, 4)
    np.testing.assert_allclose(r.pose[0, :, :3], sc.poses[:, :3], atol=1e-12)
    assert np.all(np.isfinite(r.pose)) and np.all(np.isfinite(r.control))
    # The robots move (no rollout stuck at its initial pose).
    assert np.max(np.abs(r.pose[-1, :, :2] - r.pose[0, :, :2])) > 1e-3
    assert np.all(np.isnan(r.ref)) == (sc.control.mode in ("formation", "open_loop"))
    assert not list(tmp_path.glob("*.png"))


# -- the real entry points -------------------------------------------------------------------------


def _env() -> dict[str, str]:
    env = dict(os.environ)
    env.pop("PYTHONPATH", None)
    return env


def test_script_entry_point_matches_the_cli(tmp_path: Path) -> None:
    proc = subprocess.run(
        [
            sys.executable,
            "scenarios/paper_marching.py",
            "--duration",
            "1",
            "--out",
            str(tmp_path / "script"),
            "--quiet",
            "--no-plots",
            "--size",
            "160x120",
        ],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=120,
        env=_env(),
    )
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout == "" and "Traceback" not in proc.stderr
    # a scenario script renders the video by default (the showcase path)
    assert (tmp_path / "script" / "paper_marching.mp4").is_file()
    assert (tmp_path / "script" / "paper_marching_final.png").is_file()
    script_npz = (tmp_path / "script" / "rollout.npz").read_bytes()
    assert Rollout.load(tmp_path / "script" / "rollout.npz").t.shape == (101,)
    # Another process gives the same bytes as this one.
    run_ok("paper_marching", "--duration", "1", "--out", str(tmp_path / "inproc"), "--quiet", "--no-plots")
    assert (tmp_path / "inproc" / "rollout.npz").read_bytes() == script_npz


def test_console_script_reports_bad_input_without_traceback() -> None:
    carform = Path(sys.executable).with_name("carform")
    assert carform.is_file(), carform
    proc = subprocess.run(
        [str(carform), "run", "does_not_exist"],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=120,
        env=_env(),
    )
    assert proc.returncode == 2
    assert proc.stdout == ""
    assert "Traceback" not in proc.stderr
    assert proc.stderr.startswith("carform: error: scenario: 'does_not_exist' is neither")
    assert len(proc.stderr.strip().splitlines()) == 1


def test_a_run_the_backend_cannot_do_is_refused_before_the_progress_bar(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """The actuated backend's dynamic body needs sim.dt <= 2 ms: one error line naming the key, exit
    2, and no progress bar opened (the backend's check runs with the preflight, before it)."""
    argv = ["run", "head_on_swap", "--backend", "actuated", "--set", "physics.tyre=slip",
            "--set", "sim.dt=0.005", "--set", "sim.record_dt=0.01", "--out", str(tmp_path)]  # fmt: skip
    assert_cli_error(capsys, argv, "sim.dt: 0.005 s", "lower sim.dt")
    assert not any(tmp_path.iterdir())
