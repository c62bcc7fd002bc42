"""Garbage is refused before anything runs (issue 31, items 3, 5, 6 and 7).

One section per class, several variants each: (3) physical plausibility limits on poses, lengths,
speeds, times and delays, and the bounded world of a running simulation (exit 3, never
``completed``); (5) names that every file system accepts; (6) explicit scenario lookup: a bare
name is a shipped scenario or one of ``$CARFORM_SCENARIO_PATH`` (a shadowing file is a one-line
warning naming both), never a file of the current folder, and a non-UTF-8 file is an error naming
it; (7) no traceback for any input: nesting thousands deep (TOML, ``--set``, a script's table),
hand-edited sweep part files, memory refusals that name the key that causes them, and a failed
sweep validation that leaves nothing behind.

Every bad input: one ``carform: error:`` line, exit 2, no traceback (docs/scenarios.md, "Limits",
"Names", "Finding a scenario").
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import time
import warnings
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from cli_errors import cli_error, one_error  # tests/: the CLI's refusals

from carform_mj import cli, estimates, force_switch, scenario, scenario_files, sweep, validation
from carform_mj.backends import actuated, kinematic, physics
from carform_mj.resources import SCENARIOS_DIR
from carform_mj.rollout import DivergenceError

PYTHON = sys.executable


def env(**extra: str) -> dict[str, str]:
    out = dict(os.environ)
    out.pop("PYTHONPATH", None)
    out.pop(force_switch.FORCE_ENV, None)
    out.pop(scenario_files.SCENARIO_PATH_ENV, None)
    out.update(extra)
    return out


def carform(*argv: str, cwd: Path | None = None, **extra: str) -> subprocess.CompletedProcess[str]:
    """``carform ARGV`` in a fresh process (what a user runs), its output captured."""
    return subprocess.run(
        [PYTHON, "-m", "carform_mj", *argv], capture_output=True, text=True, timeout=300, env=env(**extra),
        cwd=cwd,
    )  # fmt: skip


def warning_lines(stderr: str) -> list[str]:
    return [line for line in stderr.splitlines() if line.startswith("carform: warning: ")]


def check(scenario_ref: str, *settings: str) -> list[str]:
    return ["check", scenario_ref, *(a for s in settings for a in ("--set", s))]


# == 3. plausibility limits ============================================================================


@pytest.mark.parametrize(
    ("setting", "needles"),
    [
        ("robots[1].pose=[1e300, 0, 1.57, 0]", ("robots[1].pose: x = 1e+300 m", "|x| ≤ 100000 m")),
        ("robots[1].pose=[-1e7, 0, 1.57, 0]", ("robots[1].pose: x = -1e+07 m", "|x| ≤ 100000 m")),
        ("robots[2].pose[2]=100000.5", ("robots[2].pose: y = 100000 m", "|y| ≤ 100000 m")),
        ("robots[3].pose=[0, -1e12, 0, 0]", ("robots[3].pose: y = -1e+12 m",)),
        ("robots[1].pose=[inf, 0, 1.57, 0]", ("robots[1].pose: every entry must be finite",)),
        ("robots[1].pose=[nan, 0, 1.57, 0]", ("robots[1].pose: every entry must be finite",)),
        ("robots[1].pose[3]=1e5", ("robots[1].pose: θ = 100000 rad", "|θ| ≤ 1000 rad")),
        ("robots[2].pose[4]=2.0", ("robots[2].pose: β = 2 rad", "|β| < π/2")),
        ("robots[2].pose[4]=-1.5707963267948966", ("robots[2].pose: β = -1.5708 rad",)),
    ],
)
def test_implausible_poses_are_refused_naming_the_key_the_value_and_the_range(capsys, setting, needles):
    line = cli_error(capsys, check("paper_marching", setting), *needles)
    assert "outside the plausible range" in line or "finite" in line
    assert "docs/scenarios.md, Limits" in line or "finite" in line


def test_the_audits_pose_fails_at_check_in_a_fresh_process(tmp_path):
    proc = carform("check", "paper_marching", "--set", "robots[1].pose=[1e300, 0, 1.57, 0]")
    assert proc.returncode == 2, proc.stderr
    one_error(proc.stderr, "robots[1].pose: x = 1e+300 m is outside the plausible range |x| ≤ 100000 m",
              "give positions in metres")  # fmt: skip
    proc = carform("run", "paper_marching", "--set", "robots[1].pose=[1e300, 0, 1.57, 0]", "--quiet",
                   "--out", str(tmp_path / "out"))  # fmt: skip
    assert proc.returncode == 2 and not (tmp_path / "out").exists(), proc.stderr


@pytest.mark.parametrize(
    ("settings", "needles"),
    [
        (["vehicle.l3=1e4"], ("vehicle.l3: 10000 m", "0.001 m ≤ l3 ≤ 100 m", "give it in metres")),
        (["vehicle.l1=100.5"], ("vehicle.l1: 100.5 m", "l1 ≤ 100 m")),
        (["vehicle.wheel_radius=1e3"], ("vehicle.wheel_radius: 1000 m",)),
        (["robots[2].e=-500"], ("robots[2].e: -500 m", "0.001 m ≤ |e| ≤ 100 m")),
        (["robots[3].l3=1e300"], ("robots[3].l3: 1e+300 m",)),
        (["vehicle.max_speed=1e5"], ("vehicle.max_speed: 100000 m/s", "max_speed ≤ 1000 m/s")),
        (["trajectory.radii=[1e6, 3]"], ("trajectory.radii: 1e+06 m", "|radii| ≤ 100000 m")),
        (["trajectory.center=[0, -2e5]"], ("trajectory.center: 200000 m",)),
        (
            ['trajectory={type = "line", start = [0, 0], velocity = [5e3, 0]}'],
            ("trajectory.velocity: 5000 m/s",),
        ),
        (["sim.record_dt=100", "duration=2e6"], ("duration: 2e+06 s", "duration ≤ 1e+06 s", "shorten it")),
    ],
)
def test_implausible_lengths_speeds_and_times_are_refused(capsys, settings, needles):
    cli_error(capsys, check("paper_marching", *settings), *needles)


def test_open_loop_speeds_and_formations_are_bounded_too(capsys):
    cli_error(capsys, check("open_loop_step_steer", "control.inputs[2].speed=-2e3"),
              "control.inputs[2].speed: -2000 m/s", "|speed| ≤ 1000 m/s")  # fmt: skip
    table = scenario.load("paper_marching").table
    far = {"graph": "complete", "shape": [[2e5, 0.0], [0.0, 0.0], [0.0, 10.0]]}
    with pytest.raises(ValueError, match=r"^formation\.shape: a coordinate of 200000 m is outside"):
        scenario.from_table({**table, "formation": far})
    wide = {"offsets": [[1, 2, 3e5, 0.0], [2, 3, -3e5, 10.0], [1, 3, 0.0, 10.0]]}
    with pytest.raises(ValueError, match=r"^formation\.offsets: an offset of 300000 m is outside"):
        scenario.from_table({**table, "formation": wide})


@pytest.mark.parametrize(
    ("setting", "key"),
    [("network.delay=1e9", "network.delay"), ("network.loop_delay=1e9", "network.delay"),
     ("network.own_delay=40.0", "network.own_delay"), ("network.delays=[[1, 2, 1e9]]", "network.delays")],
)  # fmt: skip
def test_a_delay_longer_than_the_run_names_the_delay_not_the_duration(capsys, setting, key):
    line = cli_error(capsys, check("delay_square", setting), f"{key}: ", "≤ duration = 30 s")
    assert "record_dt" not in line and "Unable to allocate" not in line


def test_the_channels_memory_refusal_names_the_delay(monkeypatch):
    sc = scenario.load("delay_square").replace(
        duration=1e5, sim={"record_dt": 100.0}, network={"period": 0.02, "delay": 1e5}
    )
    est = estimates.estimate(sc, kinematic.COST)
    assert est.channel > est.memory / 2 and est.delay == "delay"
    monkeypatch.setattr(estimates, "machine_memory", lambda: 2 * est.channel)  # the limit is half of it
    message = est.refusal()
    assert message is not None and message.startswith("network.delay: the channel keeps every α sent")
    assert "shorten the delay or raise network.period" in message
    plain = estimates.estimate(scenario.load("delay_square"), kinematic.COST)
    assert plain.refusal() is None and 0 < plain.channel < 1e6


def test_every_shipped_scenario_and_sweep_rollout_is_within_the_limits():
    for name in scenario_files.available():
        scenario.load(name)
    for path in sorted(SCENARIOS_DIR.glob("sweeps/*.toml")):
        spec = sweep.load_spec(path)
        for index in range(0, len(spec), max(1, len(spec) // 50)):
            spec.scenario(index)  # validates


# -- the bounded world ----------------------------------------------------------------------------------


@pytest.mark.parametrize("backend", ["kinematic", "actuated", "physics"])
def test_a_robot_leaving_the_world_stops_the_run_as_diverged(monkeypatch, tmp_path, capsys, backend):
    for module in (kinematic, actuated, physics):
        monkeypatch.setattr(module, "WORLD_LIMIT", 25.0)  # paper_marching starts at |x| = 30 m
    out = tmp_path / "out"
    argv = ["run", "paper_marching", "--duration", "1", "--backend", backend, "--out", str(out), "--quiet",
            "--no-plots", "--no-video"]  # fmt: skip
    assert cli.main(argv) == 3
    one_error(capsys.readouterr().err, f"{backend}: ", "left the world (|x| or |y| beyond 25 m")
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["completed"] is False and "left the world" in metrics["error"]


def test_a_batch_entry_leaving_the_world_stops_alone(monkeypatch):
    base = scenario.load("paper_marching").replace(duration=3.0)
    robots = [{**r, "pose": [r["pose"][0] + 40.0, *r["pose"][1:]]} for r in base.table["robots"]]
    far = base.replace(robots=robots)  # starts at x = 10 .. 70 m
    monkeypatch.setattr(kinematic, "WORLD_LIMIT", 60.0)  # the base never gets there
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        out = kinematic.simulate_batch([base, far, base])
    assert isinstance(out[1], DivergenceError)
    assert "robot 3 left the world (|x| or |y| beyond 60 m" in str(out[1])
    assert len(out[1].rollout.t) == 1 and np.isfinite(out[1].rollout.pose).all()
    monkeypatch.setattr(kinematic, "WORLD_LIMIT", scenario.WORLD_LIMIT)
    single = kinematic.simulate(base)
    for r in (out[0], out[2]):
        np.testing.assert_array_equal(r.pose, single.pose)  # bitwise, as without the runaway entry


def test_the_diverging_gain_still_says_non_finite_and_the_world(tmp_path, capsys):
    argv = ["run", "paper_marching", "--duration", "2", "--set", "control.k=1e9", "--out", str(tmp_path),
            "--quiet", "--force", "--no-plots"]  # fmt: skip
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        assert cli.main(argv) == 3
    one_error(capsys.readouterr().err, "kinematic: the state or inputs of robot", "left the world",
              "then became non-finite")  # fmt: skip


# == 5. names ==========================================================================================


@pytest.mark.parametrize(
    ("name", "needle"),
    [
        ("a" * 300, "it is 300 characters long, more than 100"),
        ("a" * 101, "it is 101 characters long"),
        ("é" * 76, "it takes 152 bytes in UTF-8, more than 150"),
        ("a/b", "'/' is not allowed"),
        ("a\\b", "'\\\\' is not allowed"),
        ("x:y", "':' is not allowed"),
        ("why?", "'?' is not allowed"),
        ("<tag>", "'<' is not allowed"),
        ("pipe|d", "'|' is not allowed"),
        ("tab\there", "the control character '\\t'"),
        ("new\nline", "the control character '\\n'"),
        ("del\x7f", "the control character"),
        ("..", "'..' names a folder itself"),
        (".", "'.' names a folder itself"),
        ("", "it is empty"),
        (" lead", "starts or ends with a space or a dot"),
        ("trail ", "starts or ends with a space or a dot"),
        ("trail.", "starts or ends with a space or a dot"),
        (".hidden", "starts or ends with a space or a dot"),
        ("CON", "device name on Windows"),
        ("nul.txt", "device name on Windows"),
        ("lone\udcff", "not text (a lone surrogate)"),
    ],
)
def test_bad_names_are_refused_before_anything_runs(tmp_path, name, needle):
    table = {**scenario.load("paper_marching").table, "name": name}
    with pytest.raises(ValueError) as err:
        scenario.from_table(table)
    message = str(err.value)
    assert message.startswith("name: ") and "must be a plain file name" in message and needle in message
    assert "\n" not in message and len(message) < 400


@pytest.mark.parametrize(
    "name", ["a" * 100, "é" * 75, "paper marching v2", "x.y-z_1", "Δ-formation", "CONSOLE"]
)
def test_good_names_pass(name):
    assert scenario.from_table({**scenario.load("paper_marching").table, "name": name}).name == name


def test_a_300_character_name_fails_at_check_with_exit_2(tmp_path):
    path = tmp_path / "long.toml"
    text = (SCENARIOS_DIR / "paper_marching.toml").read_text(encoding="utf-8")
    path.write_text(text.replace('name = "paper_marching"', f'name = "{"n" * 300}"'), encoding="utf-8")
    proc = carform("check", str(path))
    assert proc.returncode == 2, proc.stderr
    one_error(proc.stderr, "name: 'nnnnnnnnnn", "(300 characters) must be a plain file name", "at most 100")
    proc = carform("check", "paper_marching", "--set", 'name="a/../../etc"')
    assert proc.returncode == 2
    one_error(proc.stderr, "name: 'a/../../etc' must be a plain file name", "'/' is not allowed")


def test_the_plain_runs_name_is_checked_too(tmp_path, capsys):
    sc = scenario.load("swap_square")
    long = sc.replace(name="s" * 100)
    with pytest.raises(
        ValueError, match=r"^name: the run without avoidance is named NAME_plain, and it is 106"
    ):
        long.without_avoidance()
    assert sc.replace(name="s" * 94).without_avoidance().name == "s" * 94 + "_plain"
    argv = ["run", "swap_square", "--set", f'name="{"s" * 100}"', "--no-avoidance", "--quiet", "--out",
            str(tmp_path / "out")]  # fmt: skip
    cli_error(capsys, argv, "name: the run without avoidance is named NAME_plain")
    assert not (tmp_path / "out").exists()


def test_sweep_names_follow_the_same_rules():
    small = {"base": "paper_marching", "duration": 1.0, "settle": 0.2,
             "axes": [{"key": "control.k", "values": [1.0]}]}  # fmt: skip
    for name, needle in (("a" * 300, "300 characters"), ("x:y", "':'"), ("..", "names a folder")):
        with pytest.raises(ValueError, match=r"^name: .*must be a plain file name") as err:
            sweep.load_spec({**small, "name": name})
        assert needle in str(err.value)
    assert sweep.load_spec({**small, "name": "fine name"}).name == "fine name"


# == 6. explicit name lookup ===========================================================================

SHORT = (
    "def scenario():\n    import tomllib, pathlib\n"
    '    return {**tomllib.loads(pathlib.Path(%r).read_text()), "duration": 5.0}\n'
)


def _local_copy(folder: Path, name: str = "paper_marching", suffix: str = ".py") -> Path:
    """A scenario file ``folder/NAME.SUFFIX``: paper_marching for 5 s (the shipped one runs 250 s)."""
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / f"{name}{suffix}"
    if suffix == ".py":
        path.write_text(SHORT % str(SCENARIOS_DIR / "paper_marching.toml"), encoding="utf-8")
    else:
        text = (SCENARIOS_DIR / "paper_marching.toml").read_text(encoding="utf-8")
        path.write_text(text.replace("duration = 250.0", "duration = 5.0"), encoding="utf-8")
    return path


@pytest.mark.parametrize("suffix", [".py", ".toml"])
def test_a_file_in_the_current_folder_never_shadows_a_shipped_name(tmp_path, suffix):
    local = _local_copy(tmp_path, suffix=suffix)
    proc = carform("check", "paper_marching", cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    assert "paper_marching: ok (3 robots, marching, 250 s)" in proc.stdout  # the shipped one
    (line,) = warning_lines(proc.stderr)
    assert f"{local.name} in the current folder is not used" in line
    assert str(SCENARIOS_DIR / "paper_marching.toml") in line and f"give ./{local.name} to run it" in line
    proc = carform("check", f"./{local.name}", cwd=tmp_path)  # as a path it runs
    assert proc.returncode == 0 and "marching, 5 s" in proc.stdout and not warning_lines(proc.stderr)
    proc = carform("check", local.name, cwd=tmp_path)  # a suffix makes it a path too
    assert proc.returncode == 0 and "marching, 5 s" in proc.stdout


def test_a_bare_name_of_a_file_in_the_cwd_is_an_error_giving_the_path(tmp_path, capsys, monkeypatch):
    _local_copy(tmp_path, "mine", ".toml")
    monkeypatch.chdir(tmp_path)
    monkeypatch.delenv(scenario_files.SCENARIO_PATH_ENV, raising=False)
    cli_error(capsys, ["check", "mine"], "scenario: 'mine' is not a shipped scenario",
              "mine.toml in the current folder runs only when given as a path: ./mine.toml")  # fmt: skip
    cli_error(capsys, ["check", "nothing_here"], "'nothing_here' is neither a .toml/.py path nor a shipped",
              "shipped: ")  # fmt: skip
    cli_error(capsys, ["check", "sub/mine"], "'sub/mine' is not a .toml or .py file")
    cli_error(capsys, ["check", "./missing.toml"], "file 'missing.toml' not found")
    (tmp_path / "dir.toml").mkdir()
    cli_error(capsys, ["check", "dir.toml"], "'dir.toml' is a folder, not a scenario file")
    cli_error(capsys, ["check", "a\\b"], "'a\\\\b' is not a scenario name")


@pytest.mark.parametrize("suffix", [".py", ".toml"])
def test_the_search_path_is_searched_first_and_shadowing_is_one_warning_naming_both(tmp_path, suffix):
    folder = tmp_path / "mine"
    local = _local_copy(folder, suffix=suffix)
    _local_copy(folder, "extra", suffix)
    path = f"{tmp_path / 'empty'}{os.pathsep}{folder}"
    proc = carform("check", "paper_marching", cwd=tmp_path, CARFORM_SCENARIO_PATH=path)
    assert proc.returncode == 0 and "marching, 5 s" in proc.stdout, proc.stderr
    (line,) = warning_lines(proc.stderr)
    assert str(local) in line and str(SCENARIOS_DIR / "paper_marching.toml") in line and "shadows" in line
    proc = carform("check", "extra", cwd=tmp_path, CARFORM_SCENARIO_PATH=path)  # not shipped: no warning
    assert proc.returncode == 0 and "marching, 5 s" in proc.stdout and not warning_lines(proc.stderr)
    proc = carform("check", "paper_marching", cwd=tmp_path)  # without the variable: the shipped one
    assert proc.returncode == 0 and "marching, 250 s" in proc.stdout and not warning_lines(proc.stderr)


def test_the_shipped_folder_in_the_search_path_is_no_shadow(monkeypatch, recwarn):
    monkeypatch.setenv(scenario_files.SCENARIO_PATH_ENV, str(SCENARIOS_DIR))
    assert scenario_files.resolve("paper_marching") == SCENARIOS_DIR / "paper_marching.toml"
    monkeypatch.chdir(SCENARIOS_DIR)  # the shipped files themselves in the current folder
    assert scenario_files.resolve("paper_marching") == SCENARIOS_DIR / "paper_marching.toml"
    assert not [w for w in recwarn if issubclass(w.category, scenario_files.ScenarioShadowWarning)]


def test_a_shadow_warning_from_the_api(tmp_path, monkeypatch):
    _local_copy(tmp_path / "sp", suffix=".toml")
    monkeypatch.setenv(scenario_files.SCENARIO_PATH_ENV, str(tmp_path / "sp"))
    with pytest.warns(scenario_files.ScenarioShadowWarning, match="shadows the shipped"):
        assert scenario.load("paper_marching").duration == 5.0


@pytest.mark.parametrize("suffix", [".py", ".toml"])
def test_a_non_utf8_file_of_a_name_is_an_error_naming_the_file(tmp_path, suffix):
    folder = tmp_path / "sp"
    folder.mkdir()
    bad = folder / f"paper_marching{suffix}"
    bad.write_bytes(
        b'name = "caf\xe9"\n' if suffix == ".toml" else b"# caf\xe9\ndef scenario():\n    return {}\n"
    )
    proc = carform("check", "paper_marching", cwd=tmp_path, CARFORM_SCENARIO_PATH=str(folder))
    assert proc.returncode == 2
    line = one_error(proc.stderr, "not UTF-8 text (byte 0xe9")
    assert bad.name in line
    proc = carform("check", str(bad), cwd=tmp_path)  # by path: the same
    assert proc.returncode == 2
    one_error(proc.stderr, bad.name, "not UTF-8 text")
    # the current folder holds it: not read at all for the name, the shipped one runs
    shutil.copy(bad, tmp_path / bad.name)
    proc = carform("check", "paper_marching", cwd=tmp_path)
    assert proc.returncode == 0 and "marching, 250 s" in proc.stdout, proc.stderr


def test_sweep_specs_follow_the_same_lookup(tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "mine.toml").write_text(
        'base = "paper_marching"\nduration = 1.0\nsettle = 0.2\n'
        'axes = [{ key = "control.k", values = [1.0] }]\n'
    )
    cli_error(capsys, ["sweep", "mine", "--workers", "0"], "spec: 'mine' is not a shipped sweep",
              "mine.toml in the current folder runs only when given as a path: ./mine.toml")  # fmt: skip
    assert sweep.load_spec("./mine.toml").name == "mine" and sweep.load_spec("mine.toml").name == "mine"
    assert sweep.load_spec("basin_sim2").name == "basin_sim2"
    (tmp_path / "basin_sim2").write_text("not a spec")  # a bare name never reads a file of the cwd
    assert sweep.load_spec("basin_sim2").source.parent.name == "sweeps"
    (tmp_path / "latin.toml").write_bytes(b'name = "caf\xe9"\n')
    cli_error(capsys, ["sweep", "latin.toml"], "latin.toml: not valid TOML: not UTF-8 text")


# == 7. no traceback for any input =====================================================================


def _deep(depth: int, leaf: str = "") -> str:
    return "[" * depth + leaf + "]" * depth


@pytest.mark.parametrize("depth", [40, 500, 10000])
def test_deeply_nested_toml_files_are_one_error(tmp_path, depth):
    path = tmp_path / "deep.toml"
    path.write_text(f'name = "deep"\nduration = 1.0\nrobots = {_deep(depth)}\n', encoding="utf-8")
    proc = carform("check", str(path))
    assert proc.returncode == 2, proc.stderr
    one_error(proc.stderr, "nested", "levels" if depth < 1000 else "too deeply to read")


@pytest.mark.parametrize(("depth", "leaf"), [(40, "1"), (300, ""), (10000, ""), (10000, "1")])
def test_deeply_nested_set_values_are_one_error(depth, leaf):
    proc = carform("check", "paper_marching", "--set", f"robots[1].pose={_deep(depth, leaf)}")
    assert proc.returncode == 2, proc.stderr
    one_error(proc.stderr, "argument --set: robots[1].pose", "nest")


def test_nesting_from_scripts_and_the_api_is_one_error(tmp_path, capsys):
    for name, body in (
        ("deep", "    x = []\n    for _ in range(10000):\n        x = [x]\n"),
        ("cycle", "    x = []\n    x.append(x)\n"),
    ):
        script = tmp_path / f"{name}.py"
        script.write_text(f'def scenario():\n{body}    return {{"name": "x", "duration": 1.0, '
                          '"robots": [{"pose": x}]}\n')  # fmt: skip
        cli_error(capsys, ["check", str(script)], "robots[1].pose: nested more than 32 levels deep")
    table = scenario.load("paper_marching").table
    deep: Any = 1.0
    for _ in range(5000):
        deep = {"k": deep}
    with pytest.raises(ValueError, match=r"^--set: control\.k(\.k)*: nested more than 32"):
        sweep.apply_settings(table, [("control.k", deep)], where="--set")
    with pytest.raises(ValueError, match=r"^base_overrides\.control\.k: nested more than 32"):
        sweep.load_spec({"name": "s", "base": "paper_marching", "base_overrides": {"control": {"k": deep}},
                         "axes": [{"key": "control.k", "values": [1.0]}]})  # fmt: skip
    spec = tmp_path / "deep_spec.toml"
    spec.write_text(f'base = "paper_marching"\naxes = {_deep(10000)}\n')
    cli_error(capsys, ["sweep", str(spec)], "deep_spec.toml: not valid TOML", "too deeply")
    assert validation._is_numeric_tree(_nested_list(10000)) is False  # no RecursionError


def _nested_list(depth: int) -> list[Any]:
    x: list[Any] = []
    for _ in range(depth):
        x = [x]
    return x


# -- sweep part files ---------------------------------------------------------------------------------

SMALL = {"name": "small", "base": "paper_marching_saturated", "duration": 1.0, "settle": 0.2, "seed": 7,
         "axes": [{"key": "control.k", "values": [2.0, 5.0]}]}  # fmt: skip


@pytest.fixture(scope="module")
def swept(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("sweep") / "out"
    sweep.run(SMALL, out_dir=out, workers=0, chunk_size=1, plots=False)
    return out


@pytest.mark.parametrize(
    ("change", "needle"),
    [
        (
            {"converged": True, "convergence_time": None},
            "'converged' is true, but 'convergence_time' is null",
        ),
        ({"converged": True, "convergence_time": 0.5, "completed": False, "error": "x"}, "'completed' false"),
        ({"completed": False}, "columns 'completed' and 'error' disagree"),
        ({"error": "boom"}, "columns 'completed' and 'error' disagree"),
        ({"point": 7}, "column 'point' is 7, but rollout 1 of this sweep has 1"),
        ({"repeat": 2}, "column 'repeat' is 2"),
        ({"seed": 5}, "column 'seed' is 5, but rollout 1 of this sweep has"),
        ({"control.k": "abc"}, "column 'control.k' is \"abc\", but rollout 1 of this sweep has 5.0"),
        ({"control.k": 9.0}, "column 'control.k' is 9.0"),
        ({"control.k": 5}, "column 'control.k' is 5, but"),
        ({"t_end": 10**30}, "column 't_end' must be a number, got an integer beyond 64 bits"),
        ({"seed": 10**30}, "column 'seed' must be an integer below 2**63"),
        ({"control.k": 10**30}, "column 'control.k' must be a number, got an integer beyond 64 bits"),
    ],
)
def test_hand_edited_part_rows_are_errors_naming_the_file(swept, tmp_path, capsys, change, needle):
    out = tmp_path / "out"
    shutil.copytree(swept, out)
    (out / "results.csv").unlink()
    part = sorted((out / "parts").iterdir())[1]  # rollout 1
    rows = [json.loads(line) for line in part.read_text().splitlines()]
    rows[0].update(change)
    part.write_text("".join(json.dumps(r) + "\n" for r in rows))
    spec = tmp_path / "small.toml"
    spec.write_text(
        'name = "small"\nbase = "paper_marching_saturated"\nduration = 1.0\nsettle = 0.2\nseed = 7\n'
        'axes = [{ key = "control.k", values = [2.0, 5.0] }]\n'
    )
    argv = ["sweep", str(spec), "--out", str(out), "--workers", "0", "--quiet"]
    line = cli_error(
        capsys, argv, f"{part}: line 1 is not a result row of this sweep", needle, "delete the file"
    )
    assert "TypeError" not in line and not (out / "results.csv").exists()


def test_the_part_rows_of_a_clean_sweep_pass_the_plan_check(swept):
    spec = sweep.load_spec(SMALL)
    rows = sweep.read_parts(swept, spec)
    assert sorted(rows) == [0, 1] and sweep.summarize([rows[0], rows[1]])["rollouts"] == 2


# -- sweep sizes and leftovers --------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("samples", "needle"),
    [
        (10**11, "axes[1].samples: 100,000,000,000 samples make the grid 1e+11 rollouts"),
        (10**8, "axes[1].samples: 100,000,000 samples make the grid 1e+08 rollouts"),
        (200_000, "axes[1].samples: 200,000 samples make more rollouts than a sweep takes (100,000; up to "
         "10,000,000 with --force)"),
    ],
)  # fmt: skip
def test_a_huge_axis_is_refused_before_its_values_are_made(tmp_path, capsys, samples, needle):
    spec = tmp_path / "big.toml"
    spec.write_text(
        'name = "big"\nbase = "paper_marching"\nduration = 1.0\nsettle = 0.2\n'
        f'axes = [{{ key = "control.k", range = [1.0, 2.0], samples = {samples} }}]\n'
    )
    t0 = time.perf_counter()
    line = cli_error(capsys, ["sweep", str(spec), "--out", str(tmp_path / "out"), "--workers", "0"], needle)
    assert time.perf_counter() - t0 < 10 and "Unable to allocate" not in line
    assert not (tmp_path / "out").exists()


def test_the_product_of_two_axes_names_the_larger_and_force_lifts_the_soft_limit():
    table = {"name": "g", "base": "paper_marching", "duration": 1.0, "settle": 0.2, "repeats": 10,
             "axes": [{"key": "control.k", "values": [1.0, 2.0]},
                      {"key": "vehicle.steer_limit", "range": [0.3, 0.6], "samples": 150_000}]}  # fmt: skip
    with pytest.raises(ValueError, match=r"^axes\[2\]\.samples: 150,000 samples make the grid 3e\+07"):
        sweep.load_spec({**table, "repeats": 100})
    with pytest.raises(ValueError, match=r"^axes\[2\]\.samples: 150,000 samples make more rollouts"):
        sweep.load_spec(table)
    with force_switch.forcing():
        assert len(sweep.load_spec(table)) == 3_000_000  # within 1e7 with --force (values made, not run)


def test_huge_repeats_are_refused_naming_them():
    grid = {"name": "r", "base": "paper_marching", "duration": 1.0, "settle": 0.2,
            "axes": [{"key": "control.k", "values": [1.0, 2.0]}]}  # fmt: skip
    with pytest.raises(ValueError, match=r"^repeats: must be <= 10000000, got 9000000000000000000$"):
        sweep.load_spec({**grid, "repeats": 9 * 10**18})  # len() of it would overflow
    with pytest.raises(ValueError, match=r"^repeats: 6,000,000 repeats make the grid 1\.2e\+07 rollouts"):
        sweep.load_spec({**grid, "repeats": 6_000_000})
    sampled = {**grid, "mode": "random", "count": 100, "axes": [{"key": "control.k", "range": [1.0, 2.0]}]}
    with pytest.raises(ValueError, match=r"^repeats: the sweep has 2e\+07 rollouts \(100 points x 200,000"):
        sweep.load_spec({**sampled, "repeats": 200_000})


def test_a_failed_sweep_validation_leaves_nothing_behind(tmp_path, capsys):
    spec = tmp_path / "fix.toml"
    body = 'name = "fix"\nbase = "paper_marching"\nduration = 1.0\nsettle = 0.2\n'
    spec.write_text(body + 'axes = [{ key = "control.k", values = [1.0, -2.0] }]\n')
    out = tmp_path / "out"
    argv = ["sweep", str(spec), "--out", str(out), "--workers", "0", "--quiet", "--no-plots"]
    cli_error(capsys, argv, "rollout 1 (control.k = -2): control.k: must be > 0")
    assert not out.exists()
    out.mkdir()  # an existing, empty folder stays empty
    cli_error(capsys, argv, "rollout 1")
    assert list(out.iterdir()) == []
    spec.write_text(body + 'axes = [{ key = "control.k", values = [1.0, 2.0] }]\n')  # corrected
    assert cli.main(argv) == 0
    assert json.loads((out / "sweep.json").read_text())["status"] == "complete"
