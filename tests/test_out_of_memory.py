"""A MemoryError names what is known to take the memory, and suggests nothing it does not know
(issue 31, item 7): the run's key where the estimate shows one (``network.delay`` for the channel's
history, ``duration`` for the recorded samples), a sweep's chunk size and workers where the chunks
running at once are big, else no key at all. The allocation that fails is simulated (a patched
``runner.simulate`` or ``run_chunk``), and so is the machine's memory where a case needs it.
"""

from __future__ import annotations

from typing import Any

import pytest

from carform_mj import backends, cli, estimates, force_switch, runner, sweep

NUMPY_SAYS = "Unable to allocate 74.5 GiB for an array with shape (100000001, 100) and data type float64"


@pytest.fixture(autouse=True)
def _unforced(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv(force_switch.FORCE_ENV, raising=False)


@pytest.fixture
def no_memory(monkeypatch: pytest.MonkeyPatch) -> None:
    """Every simulation and every sweep chunk fails as numpy does when an allocation fails."""

    def fail(*args: Any, **kw: Any) -> None:
        raise MemoryError(NUMPY_SAYS)

    monkeypatch.setattr(runner, "simulate", fail)
    monkeypatch.setattr(sweep.execute, "run_chunk", fail)


def memory_error(capsys: pytest.CaptureFixture[str], argv: list[str]) -> str:
    assert cli.main(argv) == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err, err
    lines = [line for line in err.splitlines() if line.startswith("carform: error: ")]
    assert len(lines) == 1, err
    assert NUMPY_SAYS in lines[0] or "out of memory in carform" in lines[0]
    return lines[0]


def run_argv(tmp_path: Any, *extra: str) -> list[str]:
    return ["run", "paper_marching", "--out", str(tmp_path / "out"), "--quiet", "--no-plots", *extra]


def test_the_channel_of_a_long_delay_is_named(no_memory, monkeypatch, tmp_path, capsys):
    monkeypatch.setattr(estimates, "machine_memory", lambda: 1e9)
    # 2,000,000 exchanges within the delay, recorded once a second: the channel takes the memory
    sets = ["network.delay=40000.0", "sim.record_dt=1.0"]
    argv = run_argv(tmp_path, "--duration", "40000", *[a for s in sets for a in ("--set", s)])
    line = memory_error(capsys, argv)
    assert line.startswith("carform: error: network.delay: out of memory (Unable to allocate")
    assert "shorten the delay or raise network.period" in line and "sim.record_dt" not in line
    assert not (tmp_path / "out").exists()


def test_the_recorded_samples_of_a_long_run_are_named(no_memory, monkeypatch, tmp_path, capsys):
    monkeypatch.setattr(estimates, "machine_memory", lambda: 1e9)
    line = memory_error(capsys, run_argv(tmp_path, "--duration", "100000", "--force"))
    assert line.startswith("carform: error: duration: out of memory (Unable to allocate")
    assert "shorten it, raise sim.record_dt or use fewer robots" in line and "network" not in line


@pytest.mark.parametrize("command", ["run", "compare"])
def test_a_run_estimated_small_names_no_key(command, no_memory, tmp_path, capsys):
    argv = run_argv(tmp_path, "--duration", "1")
    argv[0] = command
    line = memory_error(capsys, [a for a in argv if a != "--no-plots" or command == "run"])
    assert "while running paper_marching on kinematic, estimated at only" in line
    assert "free some memory" in line
    for wrong in ("duration", "sim.record_dt", "network.", "shorten"):
        assert wrong not in line


def test_any_other_memory_error_is_generic(monkeypatch, capsys):
    def fail(args: Any) -> int:
        raise MemoryError

    monkeypatch.setattr(cli, "_cmd_list", fail)
    line = memory_error(capsys, ["list"])
    assert line == (
        "carform: error: out of memory in carform list; the machine had less memory free than it "
        "needed: free some, or give the command less to do"
    )


def sweep_spec(tmp_path: Any) -> Any:
    path = tmp_path / "tiny.toml"
    path.write_text(
        'base = "paper_marching_saturated"\nduration = 1.0\nsettle = 0.1\n'
        '[[axes]]\nkey = "control.k"\nvalues = [3.0, 5.0]\n',
        encoding="utf-8",
    )
    return path


@pytest.mark.parametrize("case", ["small", "chunks", "rollout"])
def test_a_sweep_chunk_names_its_rollouts_and_what_is_known(case, no_memory, monkeypatch, tmp_path, capsys):
    path = sweep_spec(tmp_path)
    spec = sweep.load_spec(path)
    one = estimates.estimate(spec.scenario(0), backends.get(spec.backend).COST).memory
    total = {"small": 100 * one, "chunks": 15 * one, "rollout": 5 * one}[case]
    monkeypatch.setattr(estimates, "machine_memory", lambda: total)
    argv = ["sweep", str(path), "--out", str(tmp_path / "out"), "--workers", "0", "--chunk-size", "2"]
    line = memory_error(capsys, [*argv, "--quiet", "--no-plots"])
    assert line.startswith("carform: error: rollouts 0..1 (a chunk of 2): ")
    assert line.endswith("finished chunks are kept in OUT/parts/; rerun to resume")
    if case == "small":
        assert "a rollout is estimated at only" in line and "--chunk-size" not in line
        assert "duration" not in line
    elif case == "chunks":
        assert "2 rollouts of about" in line and "lower --chunk-size or --workers" in line
        assert "duration" not in line
    else:
        assert "duration: out of memory" in line and "shorten it, raise sim.record_dt" in line
