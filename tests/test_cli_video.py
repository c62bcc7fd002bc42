"""The CLI's video paths: run (physics renders by default), render DIR, compare --video, view."""

from pathlib import Path

import imageio.v3 as iio
import numpy as np
import pytest

from carform_mj import cli

SATURATED = "paper_marching_saturated"
VIDEO = ["--size", "160x120", "--fps", "10", "--quiet"]


@pytest.fixture(scope="module")
def physics_run(gl: str, tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("run")
    assert (
        cli.main(["run", SATURATED, "--backend", "physics", "--duration", "2", "--out", str(out), *VIDEO])
        == 0
    )
    return out


def test_physics_run_writes_video_and_still(physics_run: Path) -> None:
    frames = np.stack(list(iio.imiter(physics_run / f"{SATURATED}.mp4")))
    # 2 s at speed 1 (default for a short run) and 10 fps: frames at 0, 0.1, ..., 2.0 s
    assert frames.shape == (21, 120, 160, 3)
    assert frames.std() > 5  # not blank
    still = iio.imread(physics_run / f"{SATURATED}_final.png")
    assert still.shape[:2] == (120, 160)
    assert (physics_run / "rollout.npz").is_file() and (physics_run / "metrics.json").is_file()


def test_kinematic_run_has_no_video_unless_asked(gl: str, tmp_path: Path) -> None:
    assert cli.main(["run", SATURATED, "--duration", "1", "--out", str(tmp_path), "--no-plots", *VIDEO]) == 0
    assert not list(tmp_path.glob("*.mp4"))
    assert (
        cli.main(
            ["run", SATURATED, "--duration", "1", "--out", str(tmp_path), "--no-plots", "--video", *VIDEO]
        )
        == 0
    )
    assert (tmp_path / f"{SATURATED}.mp4").is_file()


def test_render_dir_reproduces_the_live_still(physics_run: Path, tmp_path: Path) -> None:
    assert cli.main(["render", str(physics_run), "--out", str(tmp_path), *VIDEO]) == 0
    live = iio.imread(physics_run / f"{SATURATED}_final.png")
    again = iio.imread(tmp_path / f"{SATURATED}_final.png")
    np.testing.assert_array_equal(again, live)
    assert len(list(iio.imiter(tmp_path / f"{SATURATED}.mp4"))) == 21


def test_compare_video_has_ghosts(gl: str, tmp_path: Path) -> None:
    argv = ["compare", SATURATED, "--duration", "1", "--out", str(tmp_path), "--no-plots", "--video", *VIDEO]
    assert cli.main(argv) == 0
    assert (tmp_path / f"{SATURATED}_compare.mp4").is_file()
    assert (tmp_path / f"{SATURATED}_compare_final.png").is_file()


@pytest.mark.parametrize(
    ("argv", "needle"),
    [
        (["--size", "161x120"], "size"),
        (["--camera", "nowhere"], "camera"),
        (["--speed", "0"], "speed"),
    ],
)
def test_bad_video_options_exit_2(
    physics_run: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str], argv: list[str], needle: str
) -> None:
    assert cli.main(["render", str(physics_run), "--out", str(tmp_path), "--quiet", *argv]) == 2
    err = capsys.readouterr().err
    assert err.startswith("carform: error:") and needle in err and "Traceback" not in err


def test_render_of_a_missing_folder_exits_2(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert cli.main(["render", str(tmp_path / "nope")]) == 2
    assert "run_dir" in capsys.readouterr().err


def test_view_without_display_exits_with_a_clear_error(monkeypatch: pytest.MonkeyPatch, capsys) -> None:
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    code = cli.main(["view", SATURATED, "--duration", "1"])
    err = capsys.readouterr().err
    assert code == 2 and "display" in err.lower() and "Traceback" not in err
