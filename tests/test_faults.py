"""Reliability under faults (docs/outputs.md): real signals, damaged files, a full disk, killed sweeps.

One section per item of the guarantees: (1) SIGTERM/SIGHUP stop like SIGINT, stale temporary files
go, sweep workers die with their parent; (2) an output folder changes as a unit, with one
``run_id``, older outputs removed, ``--out`` checked first, durable writes, a full disk named;
(3) kinematic divergence stops the run, strict JSON, the RK4 bound up front; (4) degenerate inputs
refused or warned, a scenario script's ``sys.exit`` an error; (5) work that is too big refused with
an estimate, and progress for long phases; (6) sweep part files validated and named by content;
(7) every rollout reader turns a damaged file into exit 2; (8) MuJoCo's log stays quiet, a warning
is one line. Hypothesis fuzzes the rollout reader and the part reader.

The full disk is a real one where the platform allows: a 512 kB tmpfs mounted in a private mount
namespace (``unshare -m``, as root). Everywhere a size-limited file (``RLIMIT_FSIZE``, so that the
write fails with EFBIG) stands in for it as well.
"""

from __future__ import annotations

import json
import math
import os
import resource
import shutil
import signal
import subprocess
import sys
import time
import warnings
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from cli_errors import cli_error, one_error  # tests/: the CLI's refusals
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from carform_mj import (
    backends,
    cli,
    estimates,
    force_switch,
    io,
    metrics,
    runner,
    scenario,
    scenario_files,
    sweep,
)
from carform_mj.backends import kinematic, physics
from carform_mj.rollout import RUN_ID, DivergenceError, Rollout

REPO = Path(__file__).resolve().parent.parent
PYTHON = sys.executable


def env() -> dict[str, str]:
    out = dict(os.environ)
    out.pop("PYTHONPATH", None)
    out.pop(force_switch.FORCE_ENV, None)
    return out


def carform(*argv: str, **kw: Any) -> subprocess.CompletedProcess[str]:
    """``carform ARGV`` in a fresh process (what a user runs), its output captured."""
    return subprocess.run(
        [PYTHON, "-m", "carform_mj", *argv], capture_output=True, text=True, timeout=300, env=env(), **kw
    )


def start(*argv: str, **kw: Any) -> subprocess.Popen[str]:
    return subprocess.Popen(
        [PYTHON, "-m", "carform_mj", *argv],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=env(),
        **kw,
    )


def leftovers(folder: Path) -> list[str]:
    """Temporary files and staging folders left in ``folder``."""
    return sorted(
        p.name for p in folder.iterdir() if p.name.endswith(".tmp") or p.name.startswith(io.STAGE_PREFIX)
    )


def wait_for(predicate: Any, timeout: float = 120.0) -> bool:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if predicate():
            return True
        time.sleep(0.02)
    return False


def strict_json(path: Path) -> Any:
    """``path`` parsed as strict JSON: a NaN or Infinity token fails."""

    def refuse(token: str) -> None:
        raise AssertionError(f"{path} holds the non-JSON token {token}")

    return json.loads(path.read_text(encoding="utf-8"), parse_constant=refuse)


def alive(pid: int) -> bool:
    """Whether ``pid`` runs (a zombie, waiting for its parent to reap it, does not count)."""
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (FileNotFoundError, IndexError):
        return False
    return state not in ("Z", "X")


def descendants(pid: int) -> list[int]:
    out = subprocess.run(["ps", "-e", "-o", "pid=,ppid="], capture_output=True, text=True).stdout
    parent = {int(a): int(b) for a, b in (line.split() for line in out.splitlines())}
    found, frontier = set(), {pid}
    while frontier:
        frontier = {c for c, p in parent.items() if p in frontier} - found
        found |= frontier
    return sorted(found)


@pytest.fixture(scope="module")
def old_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A complete 1 s kinematic run with figures: the older run that later runs land on."""
    out = tmp_path_factory.mktemp("old") / "run"
    assert cli.main(["run", "paper_marching", "--duration", "1", "--out", str(out), "--quiet"]) == 0
    return out


def copy_of(folder: Path, dest: Path) -> dict[str, bytes]:
    shutil.copytree(folder, dest)
    return {p.name: p.read_bytes() for p in sorted(dest.iterdir())}


# == 1. signals ======================================================================================


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGHUP, signal.SIGINT], ids=lambda s: s.name)
def test_a_signal_while_encoding_stops_cleanly_and_keeps_the_complete_run(sig, old_run, tmp_path):
    """A real signal while the video is encoding: exit 128 + signal, the new rollout and metrics
    (complete) are kept, the older run's figures are gone, no temporary file or staging folder stays."""
    out = tmp_path / "run"
    copy_of(old_run, out)
    proc = start(
        "run", "paper_marching", "--duration", "20", "--video", "--no-plots", "--out", str(out), "--quiet"
    )
    assert wait_for(lambda: any(out.glob(f"{io.STAGE_PREFIX}*/.paper_marching.mp4.*.tmp"))), (
        proc.communicate()
    )
    time.sleep(0.2)
    proc.send_signal(sig)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 128 + sig, err
    assert f"interrupted ({sig.name})" in err and "Traceback" not in err
    assert leftovers(out) == []
    assert sorted(p.name for p in out.iterdir()) == [io.MANIFEST, "metrics.json", "rollout.npz"]
    rollout = Rollout.load(out / "rollout.npz")
    assert rollout.t[-1] == pytest.approx(20.0)
    assert strict_json(out / "metrics.json")[RUN_ID] == rollout.run_id


def test_an_interrupted_simulation_leaves_the_older_run_untouched(old_run, tmp_path):
    out = tmp_path / "run"
    before = copy_of(old_run, out)
    proc = start(
        "run", "paper_marching", "--duration", "250", "--backend", "physics", "--out", str(out), "--quiet"
    )
    # The staging folder appears once the up-front checks passed, just before the simulation starts.
    assert wait_for(lambda: any(out.glob(f"{io.STAGE_PREFIX}*"))), proc.communicate()
    time.sleep(1.0)
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 143, err
    assert {p.name: p.read_bytes() for p in sorted(out.iterdir())} == before  # bitwise the older run
    assert leftovers(out) == []


def test_a_run_removes_stale_temporary_files_of_dead_runs_only(tmp_path, capsys):
    out = tmp_path / "run"
    argv = ["run", "paper_marching", "--duration", "1", "--out", str(out), "--quiet", "--no-plots"]
    assert cli.main(argv) == 0  # a run folder: temporary files are looked for only in one of ours
    dead = 2**22 + 12345  # above the default pid_max: no such process
    stale = [out / f".rollout.npz.{dead}-abc123.tmp", out / f".metrics.json.{dead}-k2j3h4l5.tmp"]
    for path in stale:
        path.write_bytes(b"half a file")
    pidless = out / ".metrics.json.k2j3h4l5.tmp"  # the form of 0.2, and of a user's ".notes.backup.tmp"
    pidless.write_bytes(b"not known to be ours")
    staging = out / f"{io.STAGE_PREFIX}{dead}-xyz"
    staging.mkdir()
    (staging / "rollout.npz").write_bytes(b"never committed")
    live = out / ".paper_marching.mp4.1-qwerty.tmp"  # pid 1 runs: another run writing here
    live.write_bytes(b"in use")
    user = out / ".notes.tmp.txt"
    user.write_bytes(b"not ours")
    assert (
        cli.main(["run", "paper_marching", "--duration", "1", "--out", str(out), "--quiet", "--no-plots"])
        == 0
    )
    assert not any(p.exists() for p in [*stale, staging])
    assert live.exists() and user.exists() and pidless.exists()
    assert sorted(p.name for p in out.iterdir()) == sorted(
        [live.name, user.name, pidless.name, io.MANIFEST, "metrics.json", "rollout.npz"]
    )


SWEEP = """name = "killme"
base = "paper_marching_saturated"
backend = "physics"
duration = 20.0
axes = [{ key = "control.k", range = [1.0, 5.0], samples = 40 }]
"""


def _workers_started(pid: int) -> list[int]:
    kids = descendants(pid)
    spawned = [k for k in kids if "spawn_main" in Path(f"/proc/{k}/cmdline").read_text(errors="replace")]
    return kids if len(spawned) >= 2 else []


@pytest.mark.parametrize("sig", [signal.SIGKILL, signal.SIGTERM, signal.SIGINT], ids=lambda s: s.name)
def test_a_killed_sweep_leaves_no_process_behind(sig, tmp_path):
    """The parent of a 2-worker sweep is killed for real; within 10 s no worker and no resource
    tracker is left, and the pipes they held close (a caller waiting on the output returns)."""
    spec = tmp_path / "spec.toml"
    spec.write_text(SWEEP)
    proc = start(
        "sweep",
        str(spec),
        "--workers",
        "2",
        "--chunk-size",
        "1",
        "--out",
        str(tmp_path / "out"),
        "--quiet",
        "--no-plots",
    )
    assert wait_for(lambda: bool(_workers_started(proc.pid)), timeout=120), proc.communicate()
    kids = descendants(proc.pid)  # the two workers and the resource tracker
    time.sleep(1.0)
    proc.send_signal(sig)
    t0 = time.monotonic()
    _, err = proc.communicate(timeout=10)  # returns once every holder of the pipes is gone
    assert time.monotonic() - t0 < 10
    assert wait_for(lambda: not any(alive(k) for k in kids), timeout=10 - (time.monotonic() - t0) + 0.5), [
        k for k in kids if alive(k)
    ]
    if sig == signal.SIGKILL:
        assert proc.returncode == -9
        assert err == ""  # not even the resource tracker's leak warning
    else:
        assert proc.returncode == 128 + sig, err
        assert "finished chunks are kept" in err and "Traceback" not in err


DASK_SWEEP = """
import sys
import distributed
from carform_mj import sweep

if __name__ == "__main__":
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None,
                                  host="127.0.0.1") as cluster, distributed.Client(cluster) as client:
        print("ready", flush=True)
        sweep.run(sys.argv[1], out_dir=sys.argv[2], executor=client.get_executor(pure=False), chunk_size=1,
                  plots=False)
"""


def test_a_killed_sweep_on_a_dask_local_cluster_leaves_no_worker(tmp_path):
    pytest.importorskip("distributed")
    spec = tmp_path / "spec.toml"
    spec.write_text(SWEEP)
    script = tmp_path / "dask_sweep.py"
    script.write_text(DASK_SWEEP)
    proc = subprocess.Popen(
        [PYTHON, str(script), str(spec), str(tmp_path / "out")],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=env(),
    )
    assert proc.stdout.readline().strip() == "ready", proc.communicate()
    assert wait_for(lambda: any((tmp_path / "out" / "parts").glob("part-*")), timeout=120), proc.communicate()
    kids = descendants(proc.pid)  # the Dask workers (and whatever they started)
    assert len(kids) >= 2
    proc.send_signal(signal.SIGKILL)
    proc.communicate(timeout=10)
    assert wait_for(lambda: not any(alive(k) for k in kids), timeout=10), [k for k in kids if alive(k)]


def test_interrupts_are_keyboard_interrupts_with_their_exit_status():
    from carform_mj import processes

    with processes.interrupts():
        with pytest.raises(KeyboardInterrupt) as info:
            os.kill(os.getpid(), signal.SIGTERM)
            time.sleep(1)
    assert processes.exit_status(info.value) == 143 and processes.signal_name(info.value) == "SIGTERM"
    assert processes.exit_status(KeyboardInterrupt()) == 130
    assert signal.getsignal(signal.SIGTERM) == signal.SIG_DFL  # restored


# == 2. an output folder changes as a unit =============================================================


def test_rollout_and_metrics_share_a_deterministic_run_id(old_run, tmp_path):
    rollout = Rollout.load(old_run / "rollout.npz")
    summary = strict_json(old_run / "metrics.json")
    assert rollout.run_id is not None and len(rollout.run_id) == 16
    assert summary[RUN_ID] == rollout.run_id
    assert cli.main(["run", "paper_marching", "--duration", "1", "--out", str(tmp_path), "--quiet"]) == 0
    assert Rollout.load(tmp_path / "rollout.npz").run_id == rollout.run_id  # a rerun: the same bytes
    assert cli.main(["run", "paper_marching", "--duration", "2", "--out", str(tmp_path), "--quiet"]) == 0
    assert Rollout.load(tmp_path / "rollout.npz").run_id != rollout.run_id


def test_readers_refuse_a_folder_whose_files_disagree(old_run, tmp_path, capsys):
    mixed = tmp_path / "mixed"
    copy_of(old_run, mixed)
    assert (
        cli.main(
            [
                "run",
                "paper_marching",
                "--duration",
                "2",
                "--out",
                str(tmp_path / "new"),
                "--quiet",
                "--no-plots",
            ]
        )
        == 0
    )
    shutil.copy(tmp_path / "new" / "rollout.npz", mixed / "rollout.npz")  # the new rollout, the old metrics
    cli_error(capsys, ["render", str(mixed), "--no-video", "--quiet"], "written by different runs", "run_id")
    # a comparison folder whose compare.json names other runs
    cmp = tmp_path / "cmp"
    (cmp / "physics").parent.mkdir()
    shutil.copytree(old_run, cmp / "physics")
    shutil.copytree(old_run, cmp / "kinematic")
    (cmp / "compare.json").write_text(json.dumps({"scenario": "paper_marching", "run_ids": {"physics": "x"}}))
    cli_error(capsys, ["render", str(cmp), "--no-video", "--quiet"], "different comparisons")


def test_outputs_the_new_run_does_not_make_are_removed_with_a_message(old_run, tmp_path, capsys):
    out = tmp_path / "run"
    copy_of(old_run, out)
    with io.listing(out, ["paper_marching.mp4"], {}):  # as carform render leaves it: in the manifest
        (out / "paper_marching.mp4").write_bytes(b"an older video")
    (out / "holiday.png").write_bytes(b"not a carform output")
    (out / "notes.txt").write_text("mine")
    assert cli.main(["run", "paper_marching", "--duration", "2", "--no-plots", "--out", str(out)]) == 0
    err = capsys.readouterr().err
    assert "removed 6 outputs of an older run" in err and "paper_marching.mp4" in err
    assert sorted(p.name for p in out.iterdir()) == [
        io.MANIFEST,
        "holiday.png",
        "metrics.json",
        "notes.txt",
        "rollout.npz",
    ]


def test_out_is_checked_for_writability_before_simulating(tmp_path, capsys, monkeypatch):
    def never(*args: Any, **kw: Any) -> None:
        raise AssertionError("simulated before checking --out")

    monkeypatch.setattr(runner, "simulate", never)
    blocker = tmp_path / "file.txt"
    blocker.write_text("a file, not a folder")
    cli_error(
        capsys, ["run", "paper_marching", "--out", str(blocker / "out"), "--quiet"], str(blocker / "out")
    )
    cli_error(
        capsys, ["run", "paper_marching", "--out", str(blocker), "--quiet"], "--out:", "is not a folder"
    )


def test_atomic_writes_fsync_the_file_and_its_folder(tmp_path, monkeypatch):
    synced: list[str] = []
    real = os.fsync

    def record(fd: int) -> None:
        synced.append(os.readlink(f"/proc/self/fd/{fd}"))
        real(fd)

    monkeypatch.setattr(os, "fsync", record)
    io.write_bytes(tmp_path / "a.bin", b"data")
    assert len(synced) == 2
    assert Path(synced[0]).name.startswith(".a.bin.") and Path(synced[0]).parent == tmp_path  # the file
    assert Path(synced[1]) == tmp_path  # then the folder that holds the rename
    assert (tmp_path / "a.bin").read_bytes() == b"data" and leftovers(tmp_path) == []


FULL_DISK = """
import json, os, subprocess, sys
mount, out = sys.argv[1], os.path.join(sys.argv[1], "run")
subprocess.run(["mount", "-t", "tmpfs", "-o", "size=512k", "tmpfs", mount], check=True)
def carform(*argv):
    p = subprocess.run([sys.executable, "-m", "carform_mj", *argv], capture_output=True, text=True)
    return p.returncode, p.stderr
first = carform("run", "paper_marching", "--duration", "1", "--out", out, "--quiet", "--no-plots")
before = {n: open(os.path.join(out, n), "rb").read().hex() for n in sorted(os.listdir(out))}
free = os.statvfs(mount).f_bavail * os.statvfs(mount).f_frsize
with open(os.path.join(mount, "filler"), "wb") as f:  # leave 20 kB free: less than the new rollout
    f.write(b"x" * max(0, free - 20_000))
second = carform("run", "paper_marching", "--duration", "5", "--out", out, "--quiet", "--no-plots")
after = {n: open(os.path.join(out, n), "rb").read().hex() for n in sorted(os.listdir(out))}
print(json.dumps({"first": first, "second": second, "same": before == after, "names": sorted(after)}))
"""


def _full_disk_available() -> bool:
    if os.geteuid() != 0 or shutil.which("unshare") is None or shutil.which("mount") is None:
        return False
    return subprocess.run(["unshare", "-m", "true"], capture_output=True).returncode == 0


@pytest.mark.skipif(not _full_disk_available(), reason="needs root and unshare -m for a private tmpfs")
def test_a_full_disk_names_the_path_and_keeps_the_previous_run(tmp_path):
    """A real full file system: a 512 kB tmpfs in a private mount namespace, filled up."""
    script = tmp_path / "full_disk.py"
    script.write_text(FULL_DISK)
    mount = tmp_path / "mnt"
    mount.mkdir()
    proc = subprocess.run(
        ["unshare", "-m", PYTHON, str(script), str(mount)],
        capture_output=True,
        text=True,
        timeout=300,
        env=env(),
        cwd=REPO,
    )
    assert proc.returncode == 0, proc.stderr
    result = json.loads(proc.stdout)
    assert result["first"][0] == 0, result
    code, err = result["second"]
    assert code == 2, err
    line = one_error(err, "No space left on device", str(mount / "run" / "rollout.npz"))
    assert "the 501-sample rollout (5.00 s of paper_marching) was not saved" in line
    assert result["same"] and result["names"] == [io.MANIFEST, "metrics.json", "rollout.npz"]  # unchanged


def _limit_file_size() -> None:
    signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # a write past the limit fails with EFBIG instead
    resource.setrlimit(resource.RLIMIT_FSIZE, (40_000, 40_000))


def test_a_size_limited_file_names_the_path_and_keeps_the_previous_run(old_run, tmp_path):
    """The stand-in for a full disk that works without root: RLIMIT_FSIZE (EFBIG past 40 kB)."""
    out = tmp_path / "run"
    before = copy_of(old_run, out)
    proc = subprocess.run(
        [
            PYTHON,
            "-m",
            "carform_mj",
            "run",
            "paper_marching",
            "--duration",
            "10",
            "--out",
            str(out),
            "--quiet",
            "--no-plots",
        ],
        capture_output=True,
        text=True,
        env=env(),
        preexec_fn=_limit_file_size,
        timeout=300,
    )
    assert proc.returncode == 2, proc.stderr
    line = one_error(proc.stderr, "File too large", str(out / "rollout.npz"), "was not saved")
    assert "keeps what it held before" in line
    assert {p.name: p.read_bytes() for p in sorted(out.iterdir())} == before


# == 3. divergence, strict JSON, the RK4 bound =========================================================


def test_kinematic_divergence_is_refused_up_front_and_stops_the_run_when_forced(tmp_path, capsys):
    argv = [
        "run",
        "paper_marching",
        "--duration",
        "5",
        "--set",
        "control.k=1e9",
        "--out",
        str(tmp_path),
        "--quiet",
    ]
    cli_error(capsys, argv, "control.k: k·λ_max·dt", "RK4's stability limit 2.785", "below 746", "--force")
    assert not tmp_path.exists() or list(tmp_path.iterdir()) == []
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # numpy overflows on the diverging state
        assert cli.main([*argv, "--force"]) == 3
    line = one_error(capsys.readouterr().err, "kinematic: the state or inputs of robot", "became non-finite")
    assert "are in" in line
    summary = strict_json(tmp_path / "metrics.json")  # no NaN token anywhere
    assert summary["completed"] is False and "diverged" in summary["error"]
    assert summary["final_error_max"] is None or math.isfinite(summary["final_error_max"])
    rollout = Rollout.load(tmp_path / "rollout.npz")
    assert np.isfinite(rollout.pose).all() and rollout.t[-1] < 1.0


def test_a_diverging_batch_entry_stops_alone(tmp_path):
    base = scenario.load("paper_marching").replace(duration=2.0)
    bad = base.replace(control={**base.table["control"], "k": 1e9})
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        out = kinematic.simulate_batch([base, bad, base])
    assert isinstance(out[1], DivergenceError) and out[1].rollout is not None
    assert np.isfinite(out[1].rollout.pose).all() and len(out[1].rollout.t) < 201
    single = kinematic.simulate(base)
    for r in (out[0], out[2]):
        assert isinstance(r, Rollout)
        np.testing.assert_array_equal(r.pose, single.pose)  # bitwise, as without the diverging entry


def test_json_outputs_are_strict():
    text = io.json_text(
        {"a": math.nan, "b": [math.inf, -math.inf, 1.5], "c": np.float64("nan"), "d": np.int64(3)}
    )
    assert json.loads(text) == {"a": None, "b": [None, None, 1.5], "c": None, "d": 3}
    assert "NaN" not in text and "Infinity" not in text


def test_the_rk4_bound_accepts_every_shipped_scenario():
    for name in scenario_files.available():
        assert estimates.rk4_bound(scenario.load(name)) is None, name


# == 4. degenerate and dangerous inputs ================================================================


@pytest.mark.parametrize(
    ("setting", "needles"),
    [
        ("vehicle.e=1e-300", ("vehicle.e: 1e-300 m is below 1 mm",)),
        ("vehicle.l3=1e-12", ("vehicle.l3: 1e-12 m is below 1 mm",)),
        ("vehicle.l1=0.0005", ("vehicle.l1: 0.0005 m is below 1 mm",)),
        ("vehicle.steer_limit=1e-12", ("vehicle.steer_limit: 1e-12 rad is below the minimum 0.01 rad",)),
        ("vehicle.e=0.0", ("vehicle.e: must be non-zero",)),
    ],
)
def test_degenerate_values_are_refused(capsys, setting, needles):
    cli_error(capsys, ["check", "paper_marching", "--set", setting], *needles)


@pytest.mark.parametrize(
    ("settings", "needle"),
    [
        (
            ["vehicle.e=-3.0"],
            "vehicle.e: -3 m puts α behind the front wheel (at e = -l3 it sits on the rear axle",
        ),
        (["trajectory.omega=1e6"], "trajectory.omega: 1e+06 rad/s turns m(t) by 1e+03 rad per sim.dt"),
        (
            ["vehicle.max_speed=1.0"],
            "robot 1 reaches at most 1 m/s (max_speed); the formation cannot keep up",
        ),
        (["vehicle.steer_limit=0.05", "trajectory.radii=[8.0, 4.0]"], "tighter than robot 1 can"),
    ],
)
def test_doubtful_values_get_a_one_line_warning(capsys, settings, needle):
    assert cli.main(["check", "paper_marching", *(a for s in settings for a in ("--set", s))]) == 0
    err = capsys.readouterr().err
    lines = [line for line in err.splitlines() if needle in line]
    assert len(lines) == 1 and lines[0].startswith("carform: warning: "), err
    assert "Traceback" not in err


def test_overlapping_and_identical_starts_name_the_robots(tmp_path, capsys):
    base = scenario.load("paper_marching").table
    robots = [dict(r) for r in base["robots"]]
    robots[2] = {"pose": list(robots[0]["pose"])}
    sc = scenario.from_table({**base, "robots": robots, "duration": 1.0})
    message = physics.overlapping_start(sc)
    assert (
        message is not None and "robots 1 and 3 start with overlapping chassis (identical poses)" in message
    )
    with pytest.raises(ValueError, match=r"robots\[1\]\.pose: robots 1 and 3 .*--force"):
        runner.run(sc, backend="physics", out_dir=tmp_path, plots=False)
    assert physics.overlapping_start(scenario.load("paper_marching")) is None
    # a kinematic run has no chassis to collide, nor has a physics run whose cars pass through
    # each other: not refused
    assert runner.preflight(sc, "kinematic") == []
    assert runner.preflight(sc.replace(physics={"car_contacts": False}), "physics") == []


def test_every_shipped_scenario_passes_the_preflight():
    for name in scenario_files.available():
        sc = scenario.load(name)
        for backend in ("kinematic", "physics"):
            assert runner.preflight(sc, backend) == [], (name, backend)


@pytest.mark.parametrize(
    ("body", "needle"),
    [
        ("import sys\ndef scenario():\n    sys.exit(0)\n", "scenario() failed: it called sys.exit(0)"),
        (
            "import sys\nsys.exit(3)\ndef scenario():\n    return {}\n",
            "importing the script failed: it called sys.exit(3)",
        ),
        (
            "class Boom(BaseException):\n    pass\ndef scenario():\n    raise Boom('x')\n",
            "scenario() failed: Boom: x",
        ),
    ],
    ids=["exit-in-scenario", "exit-on-import", "base-exception"],
)
def test_a_scenario_script_that_exits_is_an_error(tmp_path, body, needle):
    script = tmp_path / "exits.py"
    script.write_text(body)
    proc = carform("run", str(script), "--quiet", "--out", str(tmp_path / "out"))
    assert proc.returncode == 2, proc.stderr
    one_error(proc.stderr, "exits.py: ", needle)
    assert not (tmp_path / "out").exists()


# == 5. work that is too big ===========================================================================


def _circle(n: int, graph: str = "complete") -> dict[str, Any]:
    ang = np.linspace(0, 2 * np.pi, n, endpoint=False)
    r = 4.0 * n
    return {
        "name": f"big{n}",
        "duration": 1.0,
        "control": {"mode": "formation", "k": 1.0},
        "formation": {"graph": graph, "shape": [[r / 2 * math.cos(a), r / 2 * math.sin(a)] for a in ang]},
        "robots": [{"pose": [r * math.cos(a), r * math.sin(a), 0.0, 0.0]} for a in ang],
    }


def test_a_complete_graph_of_thousands_is_refused_at_once(tmp_path, capsys):
    path = tmp_path / "big.py"
    path.write_text(f"def scenario():\n    return {_circle(2000)!r}\n")
    t0 = time.perf_counter()
    line = cli_error(
        capsys,
        ["check", str(path)],
        "formation.graph: a complete graph of 2000 robots has 3,998,000",
        "limit 1,000,000",
        "checking it takes about 20 s and 1.6 GB",
        "--force",
    )
    assert time.perf_counter() - t0 < 10, line


def test_force_lifts_the_graph_limit(monkeypatch, tmp_path, capsys):
    monkeypatch.setattr(scenario, "MAX_EDGES", 100)
    path = tmp_path / "big.py"
    path.write_text(f"def scenario():\n    return {_circle(20)!r}\n")
    cli_error(capsys, ["check", str(path)], "380 sensing edges (limit 100)")
    assert cli.main(["check", str(path), "--force"]) == 0
    assert force_switch.FORCE_ENV not in os.environ  # restored after the command


def test_a_run_estimated_too_long_is_refused_with_the_estimate(monkeypatch, tmp_path, capsys):
    sc = scenario.load("paper_marching")
    est = estimates.estimate(sc, kinematic.COST)
    assert 0 < est.seconds < 60 and 0 < est.memory < 1e9 and est.refusal() is None
    monkeypatch.setattr(estimates, "MAX_RUN_SECONDS", est.seconds / 2)
    line = cli_error(
        capsys, ["run", "paper_marching", "--out", str(tmp_path), "--quiet"], "duration: 250 s of 3 robots"
    )
    assert "(limits" in line and "--force" in line
    assert not any(tmp_path.iterdir()) if tmp_path.exists() else True


def test_a_huge_sweep_is_refused_before_validating(tmp_path, capsys):
    spec = tmp_path / "huge.toml"
    spec.write_text(
        'name = "huge"\nbase = "paper_marching"\nmode = "random"\ncount = 9000000\n'
        'axes = [{ key = "control.k", range = [1.0, 5.0] }]\n'
    )
    t0 = time.perf_counter()
    cli_error(
        capsys,
        ["sweep", str(spec), "--out", str(tmp_path / "out"), "--workers", "2"],
        "axes: the sweep has 9,000,000 rollouts to run (limit 100,000 without --force)",
        "validating them takes",
        "h on 2 workers",
    )
    assert time.perf_counter() - t0 < 15


def test_long_phases_report_progress(tmp_path, monkeypatch):
    seen: list[tuple[int, int]] = []
    monkeypatch.setattr(sweep.spec, "MAX_UNFORCED_ROLLOUTS", 10**9)
    table = {
        "name": "v",
        "base": "paper_marching",
        "duration": 0.5,
        "settle": 0.1,
        "mode": "random",
        "count": 1500,
        "axes": [{"key": "control.k", "range": [1.0, 5.0]}],
    }
    spec = sweep.load_spec(table)
    sweep.plan_chunks(spec, range(len(spec)), 1, progress=lambda done, total: seen.append((done, total)))
    assert seen == [(0, 1500), (1000, 1500), (1500, 1500)]
    phases: list[str] = []
    runner.run(scenario.load("paper_marching").replace(duration=1.0), out_dir=tmp_path, phase=phases.append)
    assert phases == ["metrics", "figures"]


def test_compiled_min_pair_distance_equals_its_reference():
    rng = np.random.default_rng(3)
    for trial in range(60):
        t_len, n = int(rng.integers(1, 20)), int(rng.integers(2, 30))
        pts = rng.normal(size=(t_len, n, 2)) * 10 ** rng.uniform(-3, 3)
        if trial % 3 == 0:
            pts = np.round(pts, 1)  # ties: the first pair in (sample, a, b) order wins in both
        if trial % 4 == 0:
            pts[:] = pts[:1]
        assert metrics.min_pair_distance(pts) == metrics.min_pair_distance_numpy(pts)
    assert metrics.min_pair_distance(np.zeros((3, 1, 2))) == (math.inf, -1, -1, -1)


# == 6. sweep part files ===============================================================================

SMALL = {
    "name": "small",
    "base": "paper_marching_saturated",
    "duration": 1.0,
    "settle": 0.2,
    "seed": 7,
    "axes": [
        {"key": "control.k", "values": [2.0, 5.0]},
        {"key": "vehicle.steer_limit", "values": [0.3, 0.6]},
    ],
}


@pytest.fixture(scope="module")
def swept(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("sweep") / "out"
    sweep.run(SMALL, out_dir=out, workers=0, chunk_size=2, plots=False)
    return out


def _sweep_copy(swept: Path, dest: Path) -> Path:
    shutil.copytree(swept, dest)
    (dest / "results.csv").unlink()
    return dest


def test_a_stub_row_is_an_error_naming_the_file_and_line(swept, tmp_path):
    out = _sweep_copy(swept, tmp_path / "out")
    part = sorted((out / "parts").iterdir())[1]
    lines = part.read_text().splitlines()
    part.write_text("\n".join([lines[0], '{"index": 3}']) + "\n")
    with pytest.raises(
        ValueError, match=rf"^{part}: line 2 is not a result row of this sweep: columns \['point'"
    ):
        sweep.run(SMALL, out_dir=out, workers=0, plots=False)
    assert not (out / "results.csv").exists()  # nothing reached the table


@pytest.mark.parametrize(
    ("change", "needle"),
    [
        ({"converged": "yes"}, "column 'converged' must be true or false"),
        ({"final_error_max": "12"}, "column 'final_error_max' must be a number or null"),
        ({"index": -1}, "column 'index' must be an integer >= 0"),
        ({"seed": 1.5}, "column 'seed' must be an integer >= 0"),
        ({"extra": 1}, "columns ['extra'] are not columns of this sweep"),
        ({"sweep": "0123456789abcdef"}, "was written by another sweep"),
    ],
)
def test_malformed_values_are_errors_before_the_table_is_written(swept, tmp_path, capsys, change, needle):
    out = _sweep_copy(swept, tmp_path / "out")
    part = sorted((out / "parts").iterdir())[0]
    rows = [json.loads(line) for line in part.read_text().splitlines()]
    rows[1].update(change)
    part.write_text("".join(json.dumps(r) + "\n" for r in rows))
    spec = tmp_path / "small.toml"
    spec.write_text(
        'name = "small"\nbase = "paper_marching_saturated"\nduration = 1.0\nsettle = 0.2\nseed = 7\n'
        'axes = [{ key = "control.k", values = [2.0, 5.0] },\n'
        '        { key = "vehicle.steer_limit", values = [0.3, 0.6] }]\n'
    )
    line = cli_error(
        capsys,
        ["sweep", str(spec), "--out", str(out), "--workers", "0", "--quiet", "--no-plots"],
        f"{part}: line 2 is not a result row of this sweep",
        needle,
        "delete the file",
    )
    assert "pyarrow" not in line
    assert not (out / "results.csv").exists()


def test_part_names_never_collide_and_a_resumed_chunk_loses_nothing(swept, tmp_path):
    assert sweep.execute.part_name([{"index": 0}, {"index": 1}]) != sweep.execute.part_name([{"index": 0}])
    out = _sweep_copy(swept, tmp_path / "out")
    part = sorted((out / "parts").iterdir())[0]  # rollouts 0 and 1
    rows = part.read_text().splitlines()
    part.write_text(rows[1] + "\n")  # row 0 deleted to recompute it; row 1 stays in the same part
    result = sweep.run(SMALL, out_dir=out, workers=0, chunk_size=1, plots=False)
    assert (result.computed, result.skipped) == (1, 3)
    assert [r["index"] for r in result.rows] == [0, 1, 2, 3]
    assert len(list((out / "parts").glob("part-00000000-*.jsonl"))) == 2  # both kept, side by side
    ref = strict_json(swept / "sweep.json")["summary"]
    assert {k: v for k, v in strict_json(out / "sweep.json")["summary"].items() if "wall" not in k} == {
        k: v for k, v in ref.items() if "wall" not in k
    }


def test_a_resumed_sweep_removes_what_a_killed_one_left(swept, tmp_path):
    out = _sweep_copy(swept, tmp_path / "out")
    stale = out / "parts" / f".part-00000099-abcdef01.jsonl.{2**22 + 1}-xyz.tmp"  # a kill mid-write
    stale.write_text('{"index": 99, "half a row')
    result = sweep.run(SMALL, out_dir=out, workers=0, plots=False)
    assert (result.computed, result.skipped) == (0, 4) and not stale.exists()
    assert leftovers(out / "parts") == [] and (out / "results.csv").is_file()


def test_part_rows_are_strict_json_with_the_spec_tag(swept):
    spec = sweep.load_spec(SMALL)
    for part in (swept / "parts").iterdir():
        for line in part.read_text().splitlines():
            row = json.loads(line, parse_constant=lambda token: pytest.fail(token))
            assert row[sweep.execute.SPEC_TAG] == spec.hash[:16]
    assert sorted(sweep.read_parts(swept, spec)) == [0, 1, 2, 3]


JSON_VALUES = st.recursive(
    st.none() | st.booleans() | st.integers() | st.floats() | st.text(max_size=8),
    lambda children: (
        st.lists(children, max_size=4) | st.dictionaries(st.text(max_size=12), children, max_size=6)
    ),
    max_leaves=20,
)


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(
    lines=st.lists(
        st.one_of(
            st.binary(max_size=60).map(lambda b: b.decode("latin-1")),
            JSON_VALUES.map(json.dumps),
            st.fixed_dictionaries({"index": st.integers(-3, 10)}, optional={"point": JSON_VALUES}).map(
                json.dumps
            ),
            st.just("[" * 5000),
        ),
        max_size=4,
    ),
    raw=st.binary(max_size=80),
)
def test_fuzzed_part_files_never_raise_a_traceback(swept, tmp_path_factory, lines, raw):
    out = tmp_path_factory.mktemp("fuzz")
    shutil.copytree(swept / "parts", out / "parts")
    part = sorted((out / "parts").iterdir())[0]
    good = part.read_bytes()
    spec = sweep.load_spec(SMALL)
    for content in (
        good + "\n".join(lines).encode("utf-8", "surrogatepass"),
        raw,
        good[: len(raw) % len(good)],
    ):
        part.write_bytes(content)
        try:
            rows = sweep.read_parts(out, spec)
        except ValueError as err:
            assert str(err).startswith(f"{part}: "), err
            assert "\n" not in str(err)
        else:
            assert all(isinstance(i, int) for i in rows)


# == 7. readers of rollouts =============================================================================


def _damage(run: Path, how: str) -> None:
    path = run / "rollout.npz"
    data = path.read_bytes()
    if how == "truncated":
        path.write_bytes(data[: len(data) // 2])
    elif how == "empty":
        path.write_bytes(b"")
    elif how == "random bytes":
        path.write_bytes(np.random.default_rng(1).bytes(4096))
    elif how == "t as strings":
        arrays = {n: np.asarray(v) for n, v in np.load(path).items()}
        arrays["t"] = arrays["t"].astype(str)
        path.write_bytes(io.npz_bytes(arrays))
    elif how == "pose of the wrong shape":
        arrays = {n: np.asarray(v) for n, v in np.load(path).items()}
        arrays["pose"] = arrays["pose"][:, :, :3]
        path.write_bytes(io.npz_bytes(arrays))
    elif how == "pickled object":
        arrays = {n: np.asarray(v) for n, v in np.load(path).items()}
        buf = __import__("io").BytesIO()
        np.savez(buf, **{**arrays, "t": np.array([object()], dtype=object)})
        path.write_bytes(buf.getvalue())


@pytest.mark.parametrize(
    ("how", "needle"),
    [
        ("truncated", "is not a complete .npz archive"),
        ("empty", "is empty (0 bytes"),
        ("random bytes", "is not a complete .npz archive"),
        ("t as strings", "member 't.npy' holds <U"),
        ("pose of the wrong shape", "Rollout.pose: expected shape"),
        ("pickled object", "member 't.npy' holds object values, not plain numbers"),
    ],
)
def test_render_turns_a_damaged_rollout_into_exit_2_naming_the_file(old_run, tmp_path, how, needle):
    run = tmp_path / "run"
    copy_of(old_run, run)
    _damage(run, how)
    proc = carform("render", str(run), "--no-video", "--quiet")
    assert proc.returncode == 2, proc.stderr
    line = one_error(proc.stderr, f"{run / 'rollout.npz'}: ", needle)
    assert "allow_pickle" not in line


@pytest.fixture(scope="module")
def npz_bytes(old_run: Path) -> bytes:
    return (old_run / "rollout.npz").read_bytes()


@settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(data=st.data())
def test_fuzzed_rollout_files_never_raise_a_traceback(npz_bytes, tmp_path_factory, data):
    kind = data.draw(st.sampled_from(["truncate", "flip", "random", "splice"]))
    blob = bytearray(npz_bytes)
    if kind == "truncate":
        blob = blob[: data.draw(st.integers(0, len(blob)))]
    elif kind == "flip":
        for _ in range(data.draw(st.integers(1, 8))):
            at = data.draw(st.integers(0, len(blob) - 1))
            blob[at] = data.draw(st.integers(0, 255))
    elif kind == "random":
        blob = bytearray(data.draw(st.binary(max_size=400)))
    else:  # a header that promises another shape or dtype
        at = data.draw(st.integers(0, len(blob) - 40))
        blob[at : at + 40] = data.draw(st.binary(min_size=40, max_size=40))
    path = tmp_path_factory.mktemp("npz") / "rollout.npz"
    path.write_bytes(bytes(blob))
    try:
        rollout = Rollout.load(path)
    except ValueError as err:
        assert str(err).startswith(f"{path}: "), err
    else:
        assert rollout.pose.ndim == 3 and np.isfinite(rollout.t).all()


# == 8. MuJoCo's log and one-line warnings ==============================================================


def test_mujoco_warnings_are_python_warnings_and_write_no_log(tmp_path, monkeypatch):
    import mujoco

    from carform_mj import mjlog

    monkeypatch.chdir(tmp_path)
    model = mujoco.MjModel.from_xml_string(
        "<mujoco><worldbody><body><freejoint/><geom size='.1'/></body></worldbody></mujoco>"
    )
    data = mujoco.MjData(model)
    data.qpos[0] = np.nan
    with pytest.warns(mjlog.MujocoWarning, match=r"^MuJoCo: Nan, Inf or huge value in QPOS") as caught:
        with mjlog.mujoco_warnings():
            mujoco.mj_step(model, data)
    assert len(caught) == 1 and "\n" not in str(caught[0].message)
    assert list(tmp_path.iterdir()) == []  # no MUJOCO_LOG.TXT


def test_a_warning_is_one_line(tmp_path):
    script = tmp_path / "warns.py"
    table = scenario.load("paper_marching").table
    script.write_text(
        "import warnings\n"
        f"def scenario():\n    warnings.warn('check this table')\n    return {dict(table, duration=0.5)!r}\n"
    )
    proc = carform(
        "run",
        str(script),
        "--out",
        str(tmp_path / "out"),
        "--quiet",
        "--no-plots",
        "--no-video",
        cwd=tmp_path,
    )
    assert proc.returncode == 0, proc.stderr
    assert proc.stderr.splitlines() == ["carform: warning: UserWarning: check this table"]
    assert not (tmp_path / "MUJOCO_LOG.TXT").exists()


@pytest.mark.parametrize("backend", ["kinematic", "physics"])
def test_a_reference_ramping_up_from_rest_draws_no_turn_warning(backend):
    # From rest the differenced curvature of m(t) is noise over speed³; the ramped 20 m circle of
    # the shipped groups bends as gently as the circle itself.
    sc = scenario.load("group_grid_30")
    assert sc.table["trajectory"]["ramp"] > 0
    cars = backends.get(backend).MUJOCO_CARS
    assert scenario.input_warnings(sc, mujoco_cars=cars) == []
    tight = sc.replace(trajectory={**sc.table["trajectory"], "radius": 4.0})
    assert any("tighter than robot 1 can" in w for w in scenario.input_warnings(tight, mujoco_cars=cars))
