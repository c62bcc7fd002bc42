"""Tests for ``carform compare --ladder``: the rungs in ``compare.json``, their folders, the check
that refuses an incomplete or mixed ladder folder, the summary table and the bad-input errors."""

from __future__ import annotations

import contextlib
import io
import json
import math
import shutil
from pathlib import Path

import numpy as np
import pytest

from carform_mj import cli, plots, runner, scenario
from carform_mj.rollout import Rollout

SATURATED = "paper_marching_saturated"
FOLDERS = [*runner.LADDER, runner.FLOOR]


@pytest.fixture(scope="module")
def ladder(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, str]:
    """A 3 s ladder of Sim 2 (3 robots, saturated from the start), without figures (they cost 20 s;
    :func:`test_ladder_writes_its_overlay` draws them); the folder and what the command printed."""
    out = tmp_path_factory.mktemp("ladder") / "cmp"
    printed = io.StringIO()
    argv = ["compare", SATURATED, "--ladder", "--duration", "3", "--out", str(out), "--no-plots"]
    with contextlib.redirect_stdout(printed), contextlib.redirect_stderr(io.StringIO()):
        assert cli.main(argv) == 0
    return out, printed.getvalue()


def test_ladder_compare_json_has_every_rung_and_the_floor(ladder: tuple[Path, str]) -> None:
    out, _ = ladder
    summary = json.loads((out / "compare.json").read_text())
    for key in ("alpha_deviation_rms", "alpha_deviation_max", "convergence_time", "robots", "physics",
                "kinematic_max_speed", "final_error_max", "last_saturated_time", "run_ids"):  # fmt: skip
        assert key in summary, key  # a plain comparison's keys stay
    rungs = summary["ladder"]
    assert [e["rung"] for e in rungs] == list(runner.LADDER)
    backends = ["kinematic", "kinematic", "actuated", "physics", "physics", "physics", "actuated"]
    assert [e["backend"] for e in rungs] == backends
    assert set(summary["run_ids"]) == set(FOLDERS)
    for e in [*rungs, summary["floor"]]:
        sub = json.loads((out / e["rung"] / "metrics.json").read_text())
        assert sub["run_id"] == e["run_id"] == summary["run_ids"][e["rung"]]
        assert sub["completed"] is True
        assert e["converged"] is sub["outcome"]["converged"]
        assert e["convergence_time"] == sub["convergence_time"]
        assert e["last_saturated_time"] == sub["last_saturated_time"] is not None  # Sim 2 starts saturated
        assert len(e["robots"]) == 3
        for value in (e["alpha_deviation_rms"], e["alpha_deviation_max"]):
            assert math.isfinite(value) and value >= 0.0
        assert e["alpha_deviation_max"] >= e["alpha_deviation_rms"]
    by_name = {e["rung"]: e for e in rungs}
    contact = by_name["physics"]
    assert contact["alpha_deviation_rms"] == contact["alpha_deviation_max"] == 0.0  # the reference itself
    assert all(r["alpha_deviation_max"] == 0.0 for r in contact["robots"])
    assert (
        by_name["ideal"]["alpha_deviation_rms"] > 0.0 and by_name["physics_slip"]["alpha_deviation_rms"] > 0.0
    )
    # the plain keys compare the same pair as the speed-bound rung
    assert summary["alpha_deviation_rms"] == by_name["kinematic"]["alpha_deviation_rms"]
    floor = summary["floor"]
    assert floor["perturbation"] == {"robot": 1, "pose": "y", "delta": 1e-5}
    assert floor["alpha_deviation_max"] >= 1e-5 * (1 - 1e-9)  # at least the start's offset
    tables = {f: json.loads((out / f / "metrics.json").read_text())["scenario_table"] for f in FOLDERS}
    rungs_with_tyres = ("physics", "physics_slip", "actuated_slip", runner.FLOOR)
    tyres = {f: tables[f].get("physics", {}).get("tyre") for f in rungs_with_tyres}
    assert tyres == {"physics": "contact", "physics_slip": "slip", "actuated_slip": "slip",
                     runner.FLOOR: "contact"}  # fmt: skip
    # the dynamic body follows its physics rung closer than the rolling body does
    models = ("actuated_slip", "actuated")
    alpha = {f: Rollout.load(out / f / "rollout.npz").alpha for f in ("physics_slip", *models)}
    gap = {f: np.abs(alpha[f] - alpha["physics_slip"]).max() for f in models}
    assert gap["actuated_slip"] < 0.5 * gap["actuated"], gap
    contacts = {
        f: tables[f]["physics"].get("car_contacts", True) for f in FOLDERS if f not in ("ideal", "kinematic")
    }
    assert contacts == {**dict.fromkeys(contacts, True), "physics_through": False}
    assert "car_contacts" not in tables["physics"]["physics"]  # the reference's table as before the key
    through = json.loads((out / "physics_through" / "metrics.json").read_text())["physics"]
    assert through["car_contact_fraction"] == 0.0  # and the reference's cars may crash
    assert all("max_speed" not in r for r in tables["ideal"]["robots"])  # Sim 2 sets none: no bound
    assert [r["max_speed"] for r in tables["kinematic"]["robots"]] == pytest.approx([14.0] * 3)
    moved = Rollout.load(out / runner.FLOOR / "rollout.npz").pose[0]
    start = Rollout.load(out / "physics" / "rollout.npz").pose[0]
    assert moved[0, 1] - start[0, 1] == pytest.approx(1e-5, rel=1e-6)
    assert (moved[1:] == start[1:]).all()


def test_ladder_prints_a_table(ladder: tuple[Path, str]) -> None:
    out, printed = ladder
    for label in [*runner.LADDER.values(), "10 µm"]:
        assert label in printed, label
    row = next(line for line in printed.splitlines() if line.startswith(runner.LADDER["physics"]))
    assert row.split()[3:5] == ["0", "0"]  # its deviation from itself
    assert runner.check_compare(out)["ladder"]
    assert not list(out.glob("*.png"))


@pytest.mark.slow
def test_ladder_writes_its_overlay(tmp_path: Path) -> None:
    """With figures (~20 s): the ladder's overlay beside the plain comparison's."""
    summary = runner.compare(scenario.load(SATURATED).replace(duration=1.0), out_dir=tmp_path, ladder=True)
    assert summary["ladder"]
    assert (tmp_path / f"{SATURATED}_ladder_paths.png").read_bytes().startswith(b"\x89PNG\r\n\x1a\n")
    assert (tmp_path / f"{SATURATED}_compare_paths.png").is_file()
    assert (tmp_path / "physics_slip" / f"{SATURATED}_trajectories.png").is_file()


def test_ladder_folder_missing_a_rung_or_mixed_is_refused(ladder: tuple[Path, str], tmp_path: Path) -> None:
    out, _ = ladder
    copy = tmp_path / "copy"
    shutil.copytree(out, copy)
    shutil.rmtree(copy / "physics_slip")
    with pytest.raises(ValueError, match=r"physics_slip/ is missing.*run carform compare again"):
        runner.check_compare(copy)
    shutil.copytree(out / "physics_slip", copy / "physics_slip")
    runner.check_compare(copy)
    # a rung's run from another comparison (its metrics.json and rollout.npz agree, compare.json not)
    summary = json.loads((copy / "compare.json").read_text())
    summary["run_ids"]["actuated"] = "another"
    (copy / "compare.json").write_text(json.dumps(summary))
    with pytest.raises(ValueError, match=r"actuated/"):
        runner.check_compare(copy)
    # compare.json with its ladder but the floor's id dropped
    summary = json.loads((out / "compare.json").read_text())
    del summary["run_ids"][runner.FLOOR]
    (copy / "compare.json").write_text(json.dumps(summary))
    with pytest.raises(ValueError, match=runner.FLOOR):
        runner.check_compare(copy)
    (copy / "compare.json").unlink()
    with pytest.raises(ValueError, match=r"no compare\.json"):
        runner.check_compare(copy)


def test_ladder_refuses_a_tyre_setting(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    for setting in ('physics.tyre="slip"', "physics.tyre=contact", "physics.car_contacts=false"):
        argv = ["compare", SATURATED, "--ladder", "--set", setting, "--out", str(tmp_path / "x")]
        assert cli.main(argv) == 2
        out, err = capsys.readouterr()
        assert out == "" and "Traceback" not in err
        assert err.startswith("carform: error: --ladder:") and f"drop --set {setting.split('=')[0]}" in err, (
            err
        )
    assert not (tmp_path / "x").exists()


def test_ladder_refuses_what_the_actuated_rung_cannot_run(
    capsys: pytest.CaptureFixture[str], tmp_path: Path
) -> None:
    argv = ["compare", "open_loop_step_steer", "--ladder", "--out", str(tmp_path / "x"), "--quiet"]
    assert cli.main(argv) == 2
    out, err = capsys.readouterr()
    assert out == "" and err.count("\n") == 1, err
    assert err.startswith("carform: error: --ladder: control.mode: open_loop") and "without --ladder" in err
    assert not (tmp_path / "x").exists()


def test_ladder_scenarios_set_the_tyre_and_keep_the_slip_stiffness() -> None:
    sc = scenario.load(SATURATED)
    slip = sc.replace(physics={"tyre": "slip", "tyre_stiffness": 15.0})
    runs = runner.ladder_scenarios(slip)
    assert list(runs) == FOLDERS
    assert [b for b, _ in runs.values()] == [
        "kinematic",
        "kinematic",
        "actuated",
        "physics",
        "physics",
        "physics",
        "actuated",
        "physics",
    ]
    tyres = {f: s.physics.tyre for f, (_, s) in runs.items()}
    assert tyres == {**tyres, "physics": "contact", "physics_slip": "slip", runner.FLOOR: "contact"}
    assert tyres["actuated"] == "contact" and tyres["actuated_slip"] == "slip"  # rolling and dynamic body
    assert runs["physics_slip"][1].physics.tyre_stiffness == 15.0
    assert runs["actuated_slip"][1].table == runs["physics_slip"][1].table  # the model of that rung
    assert runs["physics"][1].physics.tyre_stiffness == scenario.DEFAULT_TYRE_STIFFNESS
    assert runs["ideal"][1].table == slip.table  # the scenario as written
    contacts = {f: s.physics.car_contacts for f, (_, s) in runs.items()}
    assert contacts == {**dict.fromkeys(FOLDERS, True), "physics_through": False}
    ghost = runner.ladder_scenarios(sc.replace(physics={"car_contacts": False}))
    assert ghost["physics"][1].physics.car_contacts  # the reference's cars crash, whatever the file says
    assert (
        runs[runner.FLOOR][1].poses - runs["physics"][1].poses == [[0, 1e-5, 0, 0], [0] * 4, [0] * 4]
    ).all()


def test_ladder_figure_draws_the_rungs_and_refuses_too_many(ladder: tuple[Path, str], tmp_path: Path) -> None:
    out, _ = ladder
    rollouts = {label: Rollout.load(out / f / "rollout.npz") for f, label in runner.LADDER.items()}
    path = plots.write_ladder_figure(rollouts, tmp_path / "l.png", name=SATURATED, mode="marching", leader=2)
    assert path.read_bytes().startswith(b"\x89PNG\r\n\x1a\n")
    r = rollouts[runner.LADDER["physics"]]
    with pytest.raises(ValueError, match="1 to 7 rollouts"):
        plots.write_ladder_figure(
            {str(k): r for k in range(8)}, tmp_path / "x.png", name="x", mode="marching"
        )
    assert not (tmp_path / "x.png").exists()
