"""Videos of large groups: a thousand cars render (shared materials keep the scene within MuJoCo's
renderer limits), and a renderer failure is exit 4 with the run's files kept and a one-line message.
"""

from __future__ import annotations

from pathlib import Path

import mujoco
import numpy as np
import pytest

from carform_mj import cli, graph, marching_groups, render, runner, scenario


@pytest.fixture(scope="module")
def thousand() -> tuple[scenario.Scenario, object]:
    shape = graph.grid(25, 40, 10.0)
    sc = scenario.from_table(marching_groups.marching_group("group_1000", shape, graph.knn(shape, 4), 1.0))
    return sc, runner.simulate(sc)


def test_a_thousand_cars_render_a_few_frames(gl: str, thousand) -> None:
    sc, rollout = thousand
    with render.RolloutRenderer(sc, rollout, size=(160, 120), quality="draft") as rr:
        assert rr.model.nmat == 1 + 10 + 3  # the floor, ten paints, metal, tyre, marker
        frames = [rr.render(t) for t in (0.0, 0.5, 1.0)]
    assert all(f.shape == (120, 160, 3) and f.std() > 5 for f in frames)
    assert not np.array_equal(frames[0], frames[-1])  # the group moved


@pytest.mark.slow
def test_a_thousand_cars_with_ghosts_render(gl: str, thousand) -> None:
    """2 000 cars: past MuJoCo's 999 materials (with a skybox) unless the cars share theirs."""
    sc, rollout = thousand
    with render.RolloutRenderer(sc, rollout, ghost=rollout, size=(160, 120), quality="draft") as rr:
        assert rr.model.nmat == 1 + 2 * (10 + 3)
        frame = rr.render(0.5)
    assert frame.std() > 5


@pytest.mark.parametrize("quality", list(render.QUALITIES))
def test_the_material_count_does_not_grow_with_the_cars(gl: str, quality: str) -> None:
    """In either quality the ghosts and cars share ten paints, metal and tyre: a thousand cars have
    the materials of twenty (the thousand-car world compiles in about half a minute, so it is
    rendered once, above)."""
    shape = graph.grid(4, 5, 10.0)
    sc = scenario.from_table(marching_groups.marching_group("group_20", shape, graph.knn(shape, 4), 1.0))
    rollout = runner.simulate(sc.replace(duration=1.0))
    with render.RolloutRenderer(sc, rollout, ghost=rollout, size=(160, 120), quality=quality) as rr:
        assert rr.model.nmat == 1 + 2 * (10 + 3)
        frame = rr.render(0.5)
    assert frame.std() > 5


@pytest.mark.slow
def test_group_random_300_run_writes_its_video(gl: str, tmp_path: Path) -> None:
    argv = ["run", "group_random_300", "--backend", "physics", "--duration", "0.4", "--out", str(tmp_path)]
    assert cli.main([*argv, "--size", "160x120", "--fps", "10", "--quiet", "--no-plots"]) == 0
    assert (tmp_path / "group_random_300.mp4").stat().st_size > 0
    assert cli.main(["render", str(tmp_path), "--quality", "high", "--size", "160x120", "--quiet"]) == 0


def test_a_renderer_failure_exits_4_and_keeps_the_run(
    gl: str, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    def fail(*args: object, **kwargs: object) -> None:
        raise mujoco.FatalError("With skybox, maximum number of materials is 999, got 1201")

    monkeypatch.setattr(mujoco, "Renderer", fail)
    argv = ["run", "paper_marching_saturated", "--duration", "0.2", "--out", str(tmp_path), "--video"]
    assert cli.main([*argv, "--size", "160x120", "--quiet", "--no-plots"]) == 4
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("carform: error: render: MuJoCo's renderer failed")
    assert "maximum number of materials" in err and "Traceback" not in err
    assert (tmp_path / "rollout.npz").is_file() and (tmp_path / "metrics.json").is_file()
    assert not list(tmp_path.glob("*.mp4"))
