"""Nothing of the user's is ever deleted or overwritten, and a changed rollout is refused (docs/outputs.md).

The fault suite of issue 31's items 1 and 4: an output folder is new, empty, or a run of this
project (its ``carform-manifest.json``, or an older version's run recognised by its files); any
other folder is refused before the simulation starts (exit 2, one line naming the folder and
``--force``); ``--force`` writes beside a user's files and never removes or overwrites one; a run
replaces only what the older run's manifest lists; ``--out ""`` is an error; temporary files and
staging folders are removed only in the exact form this project makes. ``carform render``
recomputes the run id from the arrays and refuses a rollout changed after the run. A sweep
follows the same rule (new, empty, or a sweep's folder, which it resumes; never a run's), and a
run never writes into a sweep's folder.
"""

from __future__ import annotations

import dataclasses
import json
import os
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from cli_errors import cli_error, one_error  # tests/: the CLI's refusals

from carform_mj import cli, force_switch, io, render, runner, scenario
from carform_mj.resources import SCENARIOS_DIR
from carform_mj.rollout import RUN_ID, Rollout

SHORT = ["--duration", "1"]


@pytest.fixture(autouse=True)
def _unforced(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv(force_switch.FORCE_ENV, raising=False)


@pytest.fixture
def base(tmp_path: Path) -> Path:
    """``base.toml``: the shipped paper_marching renamed ``base`` (a prefix of ``baseline_result``),
    in a folder of its own."""
    text = (SCENARIOS_DIR / "paper_marching.toml").read_text(encoding="utf-8")
    folder = tmp_path / "scenarios"
    folder.mkdir()
    path = folder / "base.toml"
    path.write_text(text.replace('name = "paper_marching"', 'name = "base"'), encoding="utf-8")
    return path


@pytest.fixture
def no_simulation(monkeypatch: pytest.MonkeyPatch) -> None:
    """Fail the test if anything is simulated: a refusal must come before."""

    def never(*args: Any, **kw: Any) -> None:
        raise AssertionError("simulated before the output folder was checked")

    monkeypatch.setattr(runner, "simulate", never)


def snapshot(folder: Path) -> dict[str, bytes | None]:
    """Every entry under ``folder`` (relative path -> bytes, ``None`` for a folder)."""
    out: dict[str, bytes | None] = {}
    for path in sorted(folder.rglob("*")):
        rel = str(path.relative_to(folder))
        out[rel] = None if path.is_dir() and not path.is_symlink() else path.read_bytes()
    return out


def run(*argv: str) -> None:
    assert cli.main(["run", *argv]) == 0


def manifest(folder: Path) -> dict[str, Any]:
    record = io.read_manifest(folder)
    assert record is not None, f"no valid manifest in {folder}"
    return record


USER_FILES = {
    "prefixes": {"baseline_result.png": b"a user's figure", "basement.mp4": b"a user's video"},
    "the bare name": {"base.png": b"a user's picture"},
    "unrelated": {"notes.txt": b"mine", "data.csv": b"1,2,3\n"},
    "an output's own name": {"base_error.png": b"a user's figure under an output's name"},
    "a hidden file": {".notes.backup.tmp": b"looks temporary, is not ours"},
    "a user's manifest": {io.MANIFEST: b'{"name": "my web app"}'},
    "a folder": {"photos/holiday.png": b"a user's photo"},
}


def _populate(folder: Path, files: dict[str, bytes]) -> None:
    for name, data in files.items():
        (folder / name).parent.mkdir(parents=True, exist_ok=True)
        (folder / name).write_bytes(data)


# == a foreign folder is refused before anything runs ================================================


@pytest.mark.parametrize("kind", sorted(USER_FILES))
@pytest.mark.parametrize("quiet", [False, True], ids=["loud", "quiet"])
def test_a_foreign_folder_is_refused_and_every_user_file_kept(
    kind, quiet, base, tmp_path, capsys, no_simulation
):
    shared = tmp_path / "shared"
    shared.mkdir()
    _populate(shared, USER_FILES[kind])
    before = snapshot(shared)
    argv = ["run", str(base), *SHORT, "--out", str(shared)] + (["--quiet"] if quiet else [])
    cli_error(capsys, argv, f"--out: {shared} is not a carform output folder", "--force", "new or empty")
    assert snapshot(shared) == before  # byte for byte, nothing added, nothing removed


@pytest.mark.parametrize("kind", ["prefixes", "the bare name", "unrelated"])
def test_compare_and_render_refuse_a_foreign_folder_too(kind, base, tmp_path, capsys, no_simulation):
    shared = tmp_path / "shared"
    shared.mkdir()
    _populate(shared, USER_FILES[kind])
    before = snapshot(shared)
    cli_error(capsys, ["compare", str(base), *SHORT, "--out", str(shared), "--quiet"], str(shared), "--force")
    assert snapshot(shared) == before


def test_render_refuses_a_foreign_out_folder(base, tmp_path, capsys):
    run(str(base), *SHORT, "--no-plots", "--quiet", "--out", str(tmp_path / "run"))
    shared = tmp_path / "shared"
    shared.mkdir()
    _populate(shared, {"base_final.png": b"a user's still", "notes.txt": b"mine"})
    before = snapshot(shared)
    argv = ["render", str(tmp_path / "run"), "--no-video", "--quiet", "--out", str(shared)]
    cli_error(capsys, argv, str(shared), "--force")
    # forced, it still never overwrites the user's base_final.png
    cli_error(capsys, [*argv, "--force"], str(shared / "base_final.png"), "not even --force")
    assert snapshot(shared) == before


def test_a_subfolder_of_a_foreign_folder_is_foreign(base, tmp_path, capsys, no_simulation):
    """A run folder's own outputs are plain files: a user's ``rollout.npz`` folder is not ours."""
    shared = tmp_path / "shared"
    (shared / "rollout.npz").mkdir(parents=True)
    (shared / "rollout.npz" / "keep.txt").write_bytes(b"mine")
    before = snapshot(shared)
    cli_error(
        capsys, ["run", str(base), *SHORT, "--out", str(shared), "--quiet"], "not a carform output folder"
    )
    cli_error(capsys, ["run", str(base), *SHORT, "--out", str(shared), "--quiet", "--force"], "rollout.npz")
    assert snapshot(shared) == before


# == --out "" and --out . ===========================================================================


@pytest.mark.parametrize(
    "argv",
    [
        ["run", "paper_marching", "--out", ""],
        ["run", "paper_marching", "--out", "   "],
        ["compare", "paper_marching", "--out", ""],
        ["render", "somewhere", "--out", ""],
        ["render", ""],
        ["sweep", "some_spec", "--out", ""],
        ["export", "paper_marching", ""],
    ],
    ids=["run", "run-blank", "compare", "render-out", "render-dir", "sweep", "export"],
)
def test_an_empty_path_is_an_error(argv, tmp_path, capsys, monkeypatch, no_simulation):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "paper_marching_error.png").write_bytes(b"a user's file in the current folder")
    with pytest.raises(SystemExit) as info:
        cli.main(argv)
    assert info.value.code == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err and "an empty path names the current folder" in err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["paper_marching_error.png"]


def test_the_api_refuses_an_empty_out_dir(tmp_path, monkeypatch, no_simulation):
    monkeypatch.chdir(tmp_path)
    sc = scenario.load("paper_marching").replace(duration=1.0)
    with pytest.raises(ValueError, match="empty path names the current folder"):
        runner.run(sc, out_dir="")
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("quiet", [False, True], ids=["loud", "quiet"])
def test_out_dot_holding_user_files_is_cli_error(quiet, base, tmp_path, capsys, monkeypatch, no_simulation):
    here = tmp_path / "work"
    here.mkdir()
    _populate(here, {"base_trajectories.png": b"mine", "baseline.png": b"mine", "thesis.tex": b"mine"})
    monkeypatch.chdir(here)
    before = snapshot(here)
    argv = ["run", str(base), *SHORT, "--out", "."] + (["--quiet"] if quiet else [])
    cli_error(capsys, argv, "--out: . is not a carform output folder", "--force")
    assert snapshot(here) == before


def test_out_dot_in_an_empty_folder_and_then_in_the_run_it_holds(base, tmp_path, monkeypatch):
    here = tmp_path / "work"
    here.mkdir()
    monkeypatch.chdir(here)
    run(str(base), *SHORT, "--out", ".", "--quiet")
    assert manifest(here)["scenario"] == "base"
    run(str(base), *SHORT, "--out", ".", "--quiet", "--no-plots")  # its own run: replaced
    assert sorted(p.name for p in here.iterdir()) == [io.MANIFEST, "metrics.json", "rollout.npz"]


# == --force writes beside, never removes or overwrites ==============================================


@pytest.mark.parametrize("quiet", [False, True], ids=["loud", "quiet"])
def test_force_writes_beside_user_files_and_a_rerun_removes_only_its_own(quiet, base, tmp_path, capsys):
    shared = tmp_path / "shared"
    shared.mkdir()
    user = {
        "baseline_result.png": b"a user's figure",
        "basement.mp4": b"a user's video",
        "base.png": b"a user's picture",
        "base.mp4.bak": b"a user's backup",
        "notes.txt": b"mine",
    }
    _populate(shared, user)
    q = ["--quiet"] if quiet else []
    run(str(base), *SHORT, "--out", str(shared), "--force", *q)
    record = manifest(shared)
    assert not set(record["files"]) & set(user)
    assert {"rollout.npz", "metrics.json", "base_error.png"} <= set(record["files"])
    # The folder is now a run of ours: a rerun needs no --force, and removes only what it listed.
    run(str(base), *SHORT, "--out", str(shared), "--no-plots", *q)
    err = capsys.readouterr().err
    assert ("removed 5 outputs" in err) != quiet and "baseline_result" not in err
    assert sorted(p.name for p in shared.iterdir()) == sorted(
        [*user, io.MANIFEST, "metrics.json", "rollout.npz"]
    )
    assert all((shared / n).read_bytes() == data for n, data in user.items())


@pytest.mark.parametrize("name", ["base_error.png", "rollout.npz", "metrics.json", io.MANIFEST])
def test_force_never_overwrites_a_user_file_of_an_output_name(name, base, tmp_path, capsys, no_simulation):
    shared = tmp_path / "shared"
    shared.mkdir()
    (shared / name).write_bytes(b"the user's own")
    (shared / "notes.txt").write_bytes(b"mine")
    before = snapshot(shared)
    argv = ["run", str(base), *SHORT, "--out", str(shared), "--quiet", "--force"]
    cli_error(capsys, argv, f"{shared / name} was not written by carform", "not even --force")
    assert snapshot(shared) == before


def test_a_user_file_made_during_the_run_is_not_overwritten(base, tmp_path, monkeypatch):
    """The commit checks again: a name taken while the run went on stops it, nothing moved."""
    out = tmp_path / "run"
    real = runner.simulate

    def and_meanwhile(*args: Any, **kw: Any) -> Any:
        out.mkdir(exist_ok=True)
        (out / "metrics.json").write_bytes(b"the user's, made meanwhile")
        return real(*args, **kw)

    monkeypatch.setattr(runner, "simulate", and_meanwhile)
    sc = scenario.load(base).replace(duration=1.0)
    with pytest.raises(ValueError, match=r"metrics\.json was not written by carform"):
        runner.run(sc, out_dir=out, plots=False)
    assert snapshot(out) == {"metrics.json": b"the user's, made meanwhile"}


# == a previous run is replaced by its manifest =====================================================


@pytest.fixture
def previous(base: Path, tmp_path: Path) -> Path:
    out = tmp_path / "run"
    run(str(base), *SHORT, "--out", str(out), "--quiet")
    return out


USER_ADDED = {
    "notes.txt": b"mine",
    "base_trajectories_annotated.png": b"an edited copy",
    "base.png": b"a user's picture",
    "baseline_result.png": b"a user's figure",
    "basement.mp4": b"a user's video",
    "sub/base_error.png": b"a user's folder",
}


@pytest.mark.parametrize("quiet", [False, True], ids=["loud", "quiet"])
def test_a_rerun_removes_only_the_files_its_manifest_lists(quiet, previous, base, capsys):
    listed = set(manifest(previous)["files"])
    _populate(previous, USER_ADDED)
    user = {k: v for k, v in snapshot(previous).items() if k.split("/")[0] not in listed | {io.MANIFEST}}
    capsys.readouterr()
    run(str(base), "--duration", "2", "--out", str(previous), "--no-plots", *(["--quiet"] if quiet else []))
    err = capsys.readouterr().err
    if not quiet:
        assert "removed 5 outputs of an older run" in err and "notes.txt" not in err
    after = snapshot(previous)
    assert {k: v for k, v in after.items() if k in user} == user  # every user entry, byte for byte
    assert set(after) - set(user) == {io.MANIFEST, "metrics.json", "rollout.npz"}
    assert manifest(previous)["files"] == ["metrics.json", "rollout.npz"]
    assert Rollout.load(previous / "rollout.npz").t[-1] == pytest.approx(2.0)


def test_another_scenario_into_a_run_folder_replaces_it(previous, tmp_path):
    run("paper_marching", *SHORT, "--out", str(previous), "--quiet")
    names = {p.name for p in previous.iterdir()}
    assert not any(n.startswith("base_") for n in names)  # the older run's figures: listed, removed
    assert "paper_marching_error.png" in names and manifest(previous)["scenario"] == "paper_marching"


def test_a_manifest_never_reaches_outside_its_folder(previous, base, tmp_path, capsys, no_simulation):
    """A hand-edited manifest naming a path, or a listed file now a link, removes nothing of the user's."""
    victim = tmp_path / "victim.txt"
    victim.write_bytes(b"must stay")
    record = manifest(previous)
    record["files"].append("../victim.txt")
    (previous / io.MANIFEST).write_text(json.dumps(record))
    assert io.read_manifest(previous) is None  # not a manifest any more: the file is someone else's
    argv = ["run", str(base), *SHORT, "--out", str(previous), "--quiet", "--force"]
    cli_error(capsys, argv, f"{previous / io.MANIFEST} was not written by carform")
    assert victim.read_bytes() == b"must stay"


def test_a_listed_file_that_is_now_a_link_is_not_followed_or_removed(previous, base, tmp_path, capsys):
    victim = tmp_path / "victim.png"
    victim.write_bytes(b"must stay")
    (previous / "base_error.png").unlink()
    os.symlink(victim, previous / "base_error.png")
    # not ours any more, under a name a run writes: refused (the up-front check does not know
    # whether this run would plot), forced or not
    for extra in ([], ["--no-plots"], ["--force"]):
        argv = ["run", str(base), *SHORT, "--out", str(previous), "--quiet", *extra]
        cli_error(capsys, argv, f"{previous / 'base_error.png'} was not written by carform")
    assert (previous / "base_error.png").is_symlink() and victim.read_bytes() == b"must stay"
    (previous / "base_error.png").unlink()
    run(str(base), *SHORT, "--out", str(previous), "--quiet", "--no-plots")
    assert victim.read_bytes() == b"must stay"


def test_a_rendered_still_is_listed_and_replaced_with_the_run(gl, previous, base, capsys):
    assert cli.main(["render", str(previous), "--no-video", "--quiet"]) == 0
    assert "base_final.png" in manifest(previous)["files"]
    run(str(base), *SHORT, "--out", str(previous), "--no-plots")
    assert "base_final.png" in capsys.readouterr().err  # in the message of what was removed
    assert not (previous / "base_final.png").exists()


# == folders of older versions (no manifest) =========================================================


def test_a_run_folder_of_an_older_version_is_replaced_by_its_known_names(previous, base, capsys):
    (previous / io.MANIFEST).unlink()  # as a version before manifests left it
    _populate(previous, {"base_old.png": b"mine", "base.png": b"mine", "notes.txt": b"mine"})
    (previous / "base.mp4").write_bytes(b"an older video")  # the known naming: the run's video
    assert runner.legacy_outputs(previous) is not None
    run(str(base), *SHORT, "--out", str(previous), "--no-plots", "--quiet")
    names = sorted(p.name for p in previous.iterdir())
    assert names == sorted(
        ["base_old.png", "base.png", "notes.txt", io.MANIFEST, "metrics.json", "rollout.npz"]
    )


@pytest.mark.parametrize("change", ["no run_id", "no rollout", "not json", "no scenario"])
def test_a_folder_that_only_looks_like_a_run_is_foreign(change, previous, base, capsys, no_simulation):
    (previous / io.MANIFEST).unlink()
    summary = json.loads((previous / "metrics.json").read_text())
    if change == "no run_id":
        del summary[RUN_ID]
    elif change == "no scenario":
        del summary["scenario"]
    (previous / "metrics.json").write_text(json.dumps(summary) if change != "not json" else "{")
    if change == "no rollout":
        (previous / "rollout.npz").unlink()
    assert runner.legacy_outputs(previous) is None
    before = snapshot(previous)
    cli_error(capsys, ["run", str(base), *SHORT, "--out", str(previous), "--quiet"], "not a carform output")
    assert snapshot(previous) == before


def test_a_folder_holding_only_output_folders_of_ours_is_ours(base, tmp_path, monkeypatch):
    """``renders/NAME/`` that holds only ``compare/`` (a run of ours) takes the run."""
    monkeypatch.chdir(tmp_path)
    run(str(base), *SHORT, "--quiet", "--no-plots", "--out", "renders/base/compare")
    run(str(base), *SHORT, "--quiet", "--no-plots")  # the default out: renders/base/
    assert (tmp_path / "renders" / "base" / "rollout.npz").is_file()
    assert "compare" not in manifest(tmp_path / "renders" / "base")["folders"]  # not its, never removed


# == a comparison ===================================================================================


def test_a_comparison_merges_into_its_run_folders_by_their_manifests(tmp_path, capsys):
    out = tmp_path / "cmp"
    argv = [
        "compare",
        "paper_marching_saturated",
        "--duration",
        "0.2",
        "--no-plots",
        "--quiet",
        "--out",
        str(out),
    ]
    assert cli.main(argv) == 0
    assert manifest(out)["folders"] == ["kinematic", "physics"] and "compare.json" in manifest(out)["files"]
    assert manifest(out / "physics")["backend"] == "physics"
    (out / "physics" / "notes.txt").write_bytes(b"mine")
    (out / "mine.txt").write_bytes(b"mine")
    assert cli.main(argv) == 0
    assert (out / "physics" / "notes.txt").read_bytes() == b"mine" and (out / "mine.txt").is_file()
    summary = json.loads((out / "compare.json").read_text())
    assert runner.check_compare(out)["run_ids"] == summary["run_ids"]
    # a folder of someone else's called physics/, forced: still never written into
    other = tmp_path / "other"
    (other / "physics").mkdir(parents=True)
    (other / "physics" / "rollout.npz").write_bytes(b"a user's file")
    before = snapshot(other)
    cli_error(capsys, [*argv[:-1], str(other), "--force"], str(other / "physics"))
    assert snapshot(other) == before


# == staging folders and temporary files =============================================================


def test_only_our_own_staging_folders_and_temporary_files_are_stale(tmp_path):
    dead = 2**22 + 4321
    ours = [tmp_path / f"{io.STAGE_PREFIX}{dead}-abc_12xy", tmp_path / f".rollout.npz.{dead}-k2j3h4l5.tmp"]
    ours[0].mkdir()
    (ours[0] / "rollout.npz").write_bytes(b"never committed")
    ours[1].write_bytes(b"half")
    theirs = {
        f"{io.STAGE_PREFIX}notes": None,  # no pid
        f"{io.STAGE_PREFIX}{dead}-UPPER": None,  # not tempfile's letters
        ".notes.backup.tmp": b"x",  # no pid
        f".notes.{dead}.tmp": b"x",  # no random part
        f".rollout.npz.{dead}-k2j3h4l5.tmp.txt": b"x",
        f"{io.STAGE_PREFIX}{dead}-file": b"a file, not a folder",
    }
    for name, data in theirs.items():
        if data is None:
            (tmp_path / name).mkdir()
            (tmp_path / name / "keep").write_bytes(b"mine")
        else:
            (tmp_path / name).write_bytes(data)
    target = tmp_path / "elsewhere"
    target.mkdir()
    (target / "keep").write_bytes(b"mine")
    os.symlink(target, tmp_path / f"{io.STAGE_PREFIX}{dead}-linked")
    before = snapshot(target)
    assert sorted(io.remove_stale(tmp_path)) == sorted(ours)
    assert all((tmp_path / name).exists() for name in theirs)
    assert (tmp_path / f"{io.STAGE_PREFIX}{dead}-linked").is_symlink() and snapshot(target) == before


# == the rollout's id is checked =====================================================================


def _rewrite(path: Path, change: Any) -> None:
    with np.load(path) as z:
        arrays = {n: np.asarray(z[n]) for n in z.files}
    change(arrays)
    path.write_bytes(io.npz_bytes(arrays))


TAMPER = {
    "a pose": lambda a: a["pose"].__setitem__((5, 0, 0), a["pose"][5, 0, 0] + 1e-9),
    "the time axis": lambda a: a.__setitem__("t", a["t"] * 2.0),
    "a control": lambda a: a["control"].__setitem__((-1, 1, 1), 0.0),
    "steer_limit": lambda a: a.__setitem__("steer_limit", np.full_like(a["steer_limit"], 0.5)),
    "an extra array": lambda a: a.__setitem__("chassis_distance", a["chassis_distance"] + 1.0),
    "an added array": lambda a: a.__setitem__("mine", np.zeros(3)),
    "float32 arrays": lambda a: a.__setitem__("alpha", a["alpha"].astype(np.float32)),
}


@pytest.fixture
def kinematic_run(tmp_path: Path) -> Path:
    out = tmp_path / "run"
    run("paper_marching", *SHORT, "--out", str(out), "--quiet", "--no-plots")
    return out


def test_a_genuine_rollout_passes_its_id_check(kinematic_run):
    summary = json.loads((kinematic_run / "metrics.json").read_text())
    provenance = {
        "table": summary["scenario_table"],
        "backend": summary["backend"],
        "error": summary["error"],
    }
    rollout = Rollout.load(kinematic_run / "rollout.npz", provenance=provenance)
    assert rollout.run_id == summary[RUN_ID]
    sc, again = render.load_run(kinematic_run)
    assert again.run_id == rollout.run_id and sc.name == "paper_marching"


@pytest.mark.parametrize("what", sorted(TAMPER))
def test_render_refuses_a_rollout_changed_after_the_run(what, kinematic_run, capsys):
    path = kinematic_run / "rollout.npz"
    _rewrite(path, TAMPER[what])
    line = cli_error(
        capsys,
        ["render", str(kinematic_run), "--no-video", "--quiet"],
        f"{path}: ",
        "do not match its run_id",
    )
    assert "\n" not in line


@pytest.mark.parametrize("key", ["scenario_table", "backend", "error"])
def test_render_refuses_a_metrics_file_whose_provenance_was_changed(key, kinematic_run, capsys):
    path = kinematic_run / "metrics.json"
    summary = json.loads(path.read_text())
    summary[key] = {"scenario_table": {**summary["scenario_table"], "duration": 5.0}, "backend": "physics",
                    "error": "made up"}[key]  # fmt: skip
    path.write_text(json.dumps(summary))
    cli_error(capsys, ["render", str(kinematic_run), "--no-video", "--quiet"], "rollout.npz: ", "run_id")


def test_render_refuses_a_changed_rollout_in_a_fresh_process(kinematic_run):
    import subprocess

    _rewrite(kinematic_run / "rollout.npz", TAMPER["a pose"])
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", force_switch.FORCE_ENV)}
    proc = subprocess.run(
        [sys.executable, "-m", "carform_mj", "render", str(kinematic_run), "--no-video", "--quiet"],
        capture_output=True,
        text=True,
        timeout=300,
        env=env,
    )
    assert proc.returncode == 2, proc.stderr
    one_error(proc.stderr, str(kinematic_run / "rollout.npz"), "do not match its run_id")


def test_check_id_and_a_rollout_without_an_id(kinematic_run, tmp_path):
    rollout = Rollout.load(kinematic_run / "rollout.npz")
    with pytest.raises(ValueError, match=r"^x\.npz: its arrays do not match its run_id"):
        rollout.check_id("x.npz", table={}, backend="kinematic", error=None)
    anonymous = tmp_path / "anonymous.npz"
    dataclasses.replace(rollout, run_id=None).save(anonymous)  # as written before run ids
    assert RUN_ID not in io.read_npz(anonymous, text=(RUN_ID,))
    Rollout.load(
        anonymous, provenance={"table": {}, "backend": "kinematic", "error": None}
    )  # nothing to check


# == what a run may write ===========================================================================


def test_the_known_names_cover_what_a_run_writes(previous):
    from carform_mj import plots

    assert set(plots.FIGURE_KINDS) < set(runner.RUN_FIGURES)
    assert {f"compare_{k}" for k in (s.removeprefix("compare_") for s in plots.COMPARISON_KINDS)} < set(
        runner.COMPARE_FIGURES
    )
    assert {p.name for p in previous.iterdir()} <= runner.run_outputs("base")


# == the commit, without a simulation ===============================================================


def _stage_run(stage: io.StagedFolder, folder: str, files: dict[str, bytes]) -> None:
    """A sub-run folder inside ``stage`` as a run leaves it: its files and its own manifest."""
    (stage.path / folder).mkdir()
    _populate(stage.path / folder, files)
    io.write_manifest(stage.path / folder, io.manifest_record(files, written_by="carform run"))


def test_a_commit_retires_output_folders_the_new_run_does_not_make(tmp_path):
    out = tmp_path / "cmp"
    with io.StagedFolder(out) as stage:
        for rung in ("ideal", "kinematic", "physics"):
            _stage_run(stage, rung, {"rollout.npz": b"old " + rung.encode(), "metrics.json": b"{}"})
        (stage.path / "compare.json").write_bytes(b"{}")
        stage.commit({"written_by": "carform compare"})
    assert manifest(out)["folders"] == ["ideal", "kinematic", "physics"]
    (out / "ideal" / "notes.txt").write_bytes(b"mine")  # a user's file in a rung folder
    (out / "physics" / "notes.txt").write_bytes(b"mine too")
    with io.StagedFolder(out) as stage:  # a plain comparison: no ideal/ any more
        for rung in ("kinematic", "physics"):
            _stage_run(stage, rung, {"rollout.npz": b"new " + rung.encode(), "metrics.json": b"{}"})
        (stage.path / "compare.json").write_bytes(b"{}")
        stage.commit({"written_by": "carform compare"})
        removed = sorted(str(p.relative_to(out)) for p in stage.removed)
    assert removed == ["ideal/metrics.json", "ideal/rollout.npz"]
    assert snapshot(out / "ideal") == {"notes.txt": b"mine"}  # the user's file, and so its folder, stay
    assert (out / "physics" / "rollout.npz").read_bytes() == b"new physics"
    assert (out / "physics" / "notes.txt").read_bytes() == b"mine too"
    assert manifest(out)["folders"] == ["kinematic", "physics"]
    assert manifest(out / "physics")["files"] == ["metrics.json", "rollout.npz"]
    assert [p.name for p in out.iterdir() if io.is_transient(p.name)] == []  # no staging folder left


def test_the_commit_lists_both_runs_while_it_moves(tmp_path, monkeypatch):
    """A kill between the renames leaves nothing of this project's unlisted: the first manifest
    the commit writes lists the older run's entries and the new ones."""
    out = tmp_path / "run"
    with io.StagedFolder(out) as stage:
        _populate(stage.path, {"rollout.npz": b"old", "old_figure.png": b"old"})
        stage.commit()
    seen: list[list[str]] = []
    real = io.write_manifest

    def spy(folder: Any, record: Any) -> Path:
        seen.append(list(record["files"]))
        return real(folder, record)

    monkeypatch.setattr(io, "write_manifest", spy)
    with io.StagedFolder(out) as stage:
        _populate(stage.path, {"rollout.npz": b"new", "new_figure.png": b"new"})
        stage.commit()
    assert seen == [["new_figure.png", "old_figure.png", "rollout.npz"], ["new_figure.png", "rollout.npz"]]
    assert sorted(p.name for p in out.iterdir()) == [io.MANIFEST, "new_figure.png", "rollout.npz"]


# == sweeps: the same rule, and a sweep resumes ======================================================

SWEEP_ARGS = ["--workers", "0", "--quiet", "--no-plots"]


@pytest.fixture
def spec(tmp_path: Path) -> Path:
    """``base.toml``: a two-rollout sweep named ``base`` (its figure ``base_convergence.png``, its
    table ``results.csv``), in a folder of its own."""
    folder = tmp_path / "specs"
    folder.mkdir()
    path = folder / "base.toml"
    path.write_text(
        'name = "base"\nbase = "paper_marching_saturated"\nduration = 1.0\nsettle = 0.1\n'
        '[[axes]]\nkey = "control.k"\nvalues = [3.0, 5.0]\n',
        encoding="utf-8",
    )
    return path


@pytest.fixture
def no_rollout(monkeypatch: pytest.MonkeyPatch) -> None:
    """Fail the test if a sweep validates or runs a rollout: a refusal must come before."""

    def never(*args: Any, **kw: Any) -> None:
        raise AssertionError("a rollout was validated or run before the output folder was checked")

    from carform_mj import sweep

    monkeypatch.setattr(sweep.execute, "plan_chunks", never)
    monkeypatch.setattr(sweep.execute, "run_chunk", never)


def sweep_cli(spec: Path, out: Path, *extra: str) -> int:
    return cli.main(["sweep", str(spec), "--out", str(out), *SWEEP_ARGS, *extra])


SWEEP_USER_FILES = {
    "prefixes": {
        "base_convergence_old.png": b"a user's figure",
        "results_2023.csv": b"a,b\n1,2\n",
        "sweep.json.bak": b"{}",
        "parts.txt": b"a user's list",
    },
    "unrelated": {"notes.txt": b"mine", "data.csv": b"1,2,3\n"},
    "a user's results.csv": {"results.csv": b"the user's own table\n"},
    "a user's sweep.json": {"sweep.json": b'{"name": "a tool of someone else"}'},
    "a user's parts folder": {"parts/part-00000000-mine.jsonl": b"not a row\n"},
    "a user's manifest": {io.MANIFEST: b'{"name": "my web app"}'},
    "a run of an older version": {
        "metrics.json": b'{"scenario": "base", "run_id": "0123456789abcdef"}',
        "rollout.npz": b"not read",
    },
}


@pytest.mark.parametrize("kind", sorted(SWEEP_USER_FILES))
@pytest.mark.parametrize("quiet", [False, True], ids=["loud", "quiet"])
def test_a_sweep_refuses_a_foreign_folder_before_any_rollout(kind, quiet, spec, tmp_path, capsys, no_rollout):
    shared = tmp_path / "shared"
    shared.mkdir()
    _populate(shared, SWEEP_USER_FILES[kind])
    before = snapshot(shared)
    argv = ["sweep", str(spec), "--out", str(shared), "--workers", "0"] + (["--quiet"] if quiet else [])
    line = cli_error(
        capsys, argv, f"--out: {shared} is not a carform output folder", "--force", "new or empty"
    )
    assert "--out" in line
    assert snapshot(shared) == before  # byte for byte, nothing added, nothing removed


@pytest.mark.parametrize(
    "name",
    ["results.csv", "results.parquet", "sweep.json", "base_convergence.png", "parts", io.MANIFEST],
)
def test_force_never_lets_a_sweep_overwrite_a_user_file_of_its_names(
    name, spec, tmp_path, capsys, no_rollout
):
    shared = tmp_path / "shared"
    shared.mkdir()
    if name == "parts":
        _populate(shared, {"parts/mine.txt": b"a user's folder"})
    else:
        (shared / name).write_bytes(b"the user's own")
    (shared / "notes.txt").write_bytes(b"mine")
    before = snapshot(shared)
    line = cli_error(
        capsys, ["sweep", str(spec), "--out", str(shared), *SWEEP_ARGS, "--force"], "not even --force"
    )
    assert f"{shared / name} was not written by carform" in line
    assert snapshot(shared) == before


@pytest.mark.parametrize("quiet", [False, True], ids=["loud", "quiet"])
def test_force_writes_a_sweep_beside_user_files_and_it_resumes(quiet, spec, tmp_path, capsys):
    from carform_mj import sweep

    shared = tmp_path / "shared"
    shared.mkdir()
    user = {**SWEEP_USER_FILES["prefixes"], **SWEEP_USER_FILES["unrelated"], "photos/holiday.png": b"mine"}
    _populate(shared, user)
    q = [] if quiet else ["--quiet"]  # SWEEP_ARGS is quiet; loud: without it
    argv = ["sweep", str(spec), "--out", str(shared), "--workers", "0", "--chunk-size", "1", "--force"]
    assert cli.main(argv + q) == 0
    record = manifest(shared)
    assert record["written_by"] == "carform sweep" and record["folders"] == ["parts"]
    assert set(record["files"]) == {"base_convergence.png", "results.csv", "sweep.json"} | (
        {"results.parquet"} if (shared / "results.parquet").exists() else set()
    )
    assert all((shared / n).read_bytes() == data for n, data in user.items())
    # The folder is now a sweep of ours: a rerun needs no --force, resumes, and keeps every user file.
    part = sorted((shared / "parts").iterdir())[0]
    part.unlink()
    capsys.readouterr()
    assert cli.main(["sweep", str(spec), "--out", str(shared), "--workers", "0", "--no-plots"]) == 0
    assert "base: 2 rollouts (1 computed, 1 already done)" in capsys.readouterr().out
    assert all((shared / n).read_bytes() == data for n, data in user.items())
    assert (shared / "base_convergence.png").is_file()  # the first run's figure: the sweep's, kept
    assert set(manifest(shared)["files"]) == set(record["files"])
    table = (shared / "results.csv").read_text().splitlines()
    assert (
        len(table) == 3
        and sweep.load_spec(spec).hash == json.loads((shared / "sweep.json").read_text())["spec_hash"]
    )


def test_a_resumed_sweep_still_resumes_with_or_without_its_manifest(spec, tmp_path, capsys):
    out = tmp_path / "sweep"
    assert sweep_cli(spec, out, "--chunk-size", "1") == 0
    assert set(manifest(out)["files"]) - {"results.parquet"} == {"results.csv", "sweep.json"}
    _populate(out, {"notes.txt": b"a user's note in the sweep's folder"})
    for drop_manifest in (False, True):  # a sweep folder of a version before manifests: its sweep.json
        if drop_manifest:
            (out / io.MANIFEST).unlink()
        sorted((out / "parts").iterdir())[-1].unlink()
        assert cli.main(["sweep", str(spec), "--out", str(out), "--workers", "0", "--no-plots"]) == 0
        assert "(1 computed, 1 already done)" in capsys.readouterr().out
        assert manifest(out)["written_by"] == "carform sweep" and manifest(out)["folders"] == ["parts"]
        assert (out / "notes.txt").read_bytes() == b"a user's note in the sweep's folder"
    # another spec into it: refused as today (a different sweep), nothing changed
    other = spec.with_name("other.toml")
    other.write_text(spec.read_text().replace("[3.0, 5.0]", "[3.0, 6.0]"), encoding="utf-8")
    before = snapshot(out)
    cli_error(
        capsys,
        ["sweep", str(other), "--out", str(out), *SWEEP_ARGS],
        "holds the results of a different sweep",
    )
    assert snapshot(out) == before


def test_a_sweep_and_a_run_never_share_a_folder(spec, base, tmp_path, capsys, no_simulation):
    """A run into a sweep's folder would remove its table; a sweep into a run's would mix them:
    both refused, forced or not."""
    sweep_dir, run_dir = tmp_path / "sweep", tmp_path / "run"
    assert sweep_cli(spec, sweep_dir) == 0
    run_dir.mkdir()
    io.write_manifest(run_dir, io.manifest_record(["rollout.npz"], written_by="carform run"))
    (run_dir / "rollout.npz").write_bytes(b"a run's")
    before = snapshot(sweep_dir), snapshot(run_dir)
    for force in ([], ["--force"]):
        for command in ("run", "compare"):
            argv = [command, str(base), *SHORT, "--out", str(sweep_dir), "--quiet", *force]
            cli_error(
                capsys, argv, f"--out: {sweep_dir} holds the outputs of carform sweep", "choose another --out"
            )
        argv = ["sweep", str(spec), "--out", str(run_dir), *SWEEP_ARGS, *force]
        cli_error(
            capsys, argv, f"--out: {run_dir} holds the outputs of carform run", "carform sweep does not"
        )
    assert (snapshot(sweep_dir), snapshot(run_dir)) == before


def test_a_user_file_made_during_the_sweep_is_not_overwritten(spec, tmp_path, monkeypatch):
    from carform_mj import sweep

    out = tmp_path / "sweep"
    real = sweep.execute.run_chunk

    def and_meanwhile(recipe: Any, items: Any) -> Any:
        (out / "results.csv").write_bytes(b"the user's, made meanwhile")
        return real(recipe, items)

    monkeypatch.setattr(sweep.execute, "run_chunk", and_meanwhile)
    with pytest.raises(ValueError, match=r"results\.csv was not written by carform"):
        sweep.run(spec, out_dir=out, workers=0, plots=False)
    assert (out / "results.csv").read_bytes() == b"the user's, made meanwhile"
    assert "results.csv" not in manifest(out)["files"] and len(list((out / "parts").iterdir())) == 2
    monkeypatch.setattr(sweep.execute, "run_chunk", real)
    (out / "results.csv").unlink()  # moved away: the sweep resumes and writes its table
    result = sweep.run(spec, out_dir=out, workers=0, plots=False)
    assert (result.computed, result.skipped) == (0, 2) and "results.csv" in manifest(out)["files"]


def test_the_sweep_api_refuses_an_empty_out_dir_and_a_foreign_folder(spec, tmp_path, monkeypatch, no_rollout):
    from carform_mj import sweep

    monkeypatch.chdir(tmp_path)
    (tmp_path / "results.csv").write_bytes(b"a user's table in the current folder")
    before = snapshot(tmp_path)
    with pytest.raises(ValueError, match="empty path names the current folder"):
        sweep.run(spec, out_dir="", workers=0)
    with pytest.raises(ValueError, match=r"^--out: \. is not a carform output folder"):
        sweep.run(spec, out_dir=".", workers=0)
    assert snapshot(tmp_path) == before


def test_a_failed_validation_in_an_empty_folder_leaves_it_empty(spec, tmp_path, capsys):
    out = tmp_path / "sweep"
    bad = spec.with_name("bad.toml")
    bad.write_text(spec.read_text().replace('key = "control.k"', 'key = "vehicle.steer_limit"').replace(
        "[3.0, 5.0]", "[0.3, 1.6]"), encoding="utf-8")  # fmt: skip
    for folder_exists in (False, True):
        if folder_exists:
            out.mkdir()
        cli_error(capsys, ["sweep", str(bad), "--out", str(out), *SWEEP_ARGS], "vehicle.steer_limit")
        assert out.exists() == folder_exists and (not folder_exists or list(out.iterdir()) == [])
