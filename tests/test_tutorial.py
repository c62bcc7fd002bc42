"""docs/tutorial-scenario.md as a reader uses it: its TOML file and its Python template, copied out
of the page as they stand, pass ``carform check`` without a warning and run on every backend; their
cars start with α on their slots; the slot spacing and the refusals the page quotes are the real ones.
"""

from __future__ import annotations

import math
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from carform_mj import carmodel, cli, scenario
from carform_mj.rollout import Rollout

ROOT = Path(__file__).resolve().parents[1]
PAGE = ROOT / "docs" / "tutorial-scenario.md"
TEXT = PAGE.read_text(encoding="utf-8")
FILES = dict(re.findall(r"<!-- doc-test: file (\S+) -->\n```[a-z]*\n(.*?)```", TEXT, flags=re.DOTALL))


def test_the_page_has_a_toml_file_and_a_python_template() -> None:
    assert sorted(FILES) == ["my_march.toml", "my_wedge.py"]


@pytest.fixture
def files(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    """The tutorial's files, written as a reader would save them, in the current folder."""
    for name, text in FILES.items():
        (tmp_path / name).write_text(text, encoding="utf-8")
    monkeypatch.chdir(tmp_path)
    return tmp_path


@pytest.mark.parametrize("name", sorted(FILES))
def test_check_passes_the_first_time(name: str, files: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert cli.main(["check", f"./{name}"]) == 0
    out = capsys.readouterr()
    assert out.err == "", out.err  # no warning either: every backend would run it
    sc = scenario.load(files / name)
    assert out.out.strip() == f"{sc.name}: ok ({sc.num_robots} robots, {sc.control.mode}, {sc.duration:g} s)"


@pytest.mark.parametrize("backend", ["kinematic", "actuated", "physics"])
@pytest.mark.parametrize("name", sorted(FILES))
def test_it_runs_on_every_backend(name: str, backend: str, files: Path) -> None:
    out = files / f"run_{backend}"
    args = ["run", f"./{name}", "--backend", backend, "--duration", "2", "--quiet", "--no-plots"]
    assert cli.main([*args, "--no-video", "--out", str(out)]) == 0
    rollout = Rollout.load(out / "rollout.npz")
    assert rollout.t[-1] == pytest.approx(2.0) and np.isfinite(rollout.alpha).all()
    # Which point follows m(t), and where the page puts each car: every α starts on its slot.
    np.testing.assert_allclose(rollout.alpha[0], rollout.alpha_ref[0], atol=1e-9)
    assert np.abs(rollout.error).max() < 0.5  # and stays near it while the reference ramps up


def test_the_template_runs_as_a_script(files: Path) -> None:
    args = ["--duration", "1", "--no-video", "--no-plots", "--quiet", "--out", str(files / "script")]
    done = subprocess.run([sys.executable, "my_wedge.py", *args], cwd=files, capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    assert (files / "script" / "rollout.npz").is_file()


@pytest.mark.parametrize("name", sorted(FILES))
def test_the_slots_are_apart_as_the_page_asks(name: str, files: Path) -> None:
    sc = scenario.load(files / name)
    shape = sc.graph.shape()
    gaps = np.linalg.norm(shape[:, None] - shape[None], axis=-1)[np.triu_indices(sc.num_robots, 1)]
    assert gaps.min() > 8.74


def test_the_spacing_is_the_chassis_reach() -> None:
    """The page's 8.74 m and 4.37 m: twice (and once) the farthest a chassis corner gets from α."""
    v = scenario.load(ROOT / "scenarios" / "paper_marching.toml").vehicles[0]  # the default car
    beta = np.linspace(-np.pi / 2, np.pi / 2, 721)
    poses = np.c_[np.zeros((beta.size, 3)), beta]
    corners = carmodel.footprint_corners(
        poses[:, None], carmodel.footprint(v.l1, v.l3, v.wheel_radius)[None]
    )[:, 0]
    reach = np.linalg.norm(corners - carmodel.alpha(poses, v.l3, v.e)[:, None], axis=-1).max()
    assert f"{2 * reach:.2f} m" == "8.74 m" and f"{reach:.2f} m" == "4.37 m"
    assert "**8.74 m**" in TEXT and "4.37 m from α" in TEXT
    box = carmodel.footprint(v.l1, v.l3, v.wheel_radius)
    assert f"{2 * box[1]:.1f} m × {2 * box[2]:.1f} m box" in TEXT
    assert box[0] + box[1] == pytest.approx(v.l3 + v.e)  # "α sits at its front edge"


def test_the_directions_the_page_states() -> None:
    """Positive omega runs counter-clockwise; a circle starts at center + (radius, 0) heading π/2,
    a lemniscate at its center heading π/4; phase, center and closed default as stated."""
    from carform_mj import trajectory

    circle = trajectory.from_config({"type": "circle", "radius": 40.0, "omega": 0.1})
    m, md = circle.sample(0.0)
    np.testing.assert_allclose(m, [40.0, 0.0], atol=1e-12)
    assert math.atan2(md[1], md[0]) == pytest.approx(math.pi / 2)
    m, md = trajectory.from_config({"type": "lemniscate", "size": 80.0, "omega": 0.04}).sample(0.0)
    np.testing.assert_allclose(m, [0.0, 0.0], atol=1e-12)
    assert math.atan2(md[1], md[0]) == pytest.approx(math.pi / 4)
    m, md = trajectory.from_config({"type": "circle", "radius": 40.0, "omega": -0.1}).sample(0.0)
    assert math.atan2(md[1], md[0]) == pytest.approx(-math.pi / 2)
    m, md = trajectory.from_config({"type": "lemniscate", "size": 80.0, "omega": -0.04}).sample(0.0)
    assert math.atan2(md[1], md[0]) == pytest.approx(-3 * math.pi / 4)
    m, md = trajectory.from_config({"type": "ellipse", "radii": [30.0, 15.0], "omega": 0.1}).sample(0.0)
    np.testing.assert_allclose(m, [30.0, 0.0], atol=1e-12)
    assert math.atan2(md[1], md[0]) == pytest.approx(math.pi / 2)
    circle = trajectory.from_config({"type": "circle", "radius": 40.0, "omega": 0.1, "phase": 1.0})
    m, md = circle.sample(0.0)
    np.testing.assert_allclose(m, [40 * math.cos(1.0), 40 * math.sin(1.0)], atol=1e-12)
    assert math.atan2(md[1], md[0]) == pytest.approx(1.0 + math.pi / 2)
    spline = trajectory.from_config({"type": "spline", "waypoints": [[0, 0], [10, 0], [20, 5]], "speed": 2.0})
    assert spline.closed is False


def _mutated(text: str, old: str, new: str) -> str:
    assert old in text, old
    return text.replace(old, new, 1)


ROBOT_2 = "pose = [28.0, -3.5, 1.5707963267948966, 0.0]"
REFUSALS = {  # what the page says it did to the file: (what, what instead)
    "shape": ("  [-12.0, -12.0],            # robot 4\n", ""),
    "beta": (ROBOT_2, ROBOT_2.replace("0.0]", "0.8]")),
    "radius": ("radius = 40.0 ", "rdius = 40.0 "),
    "overlap": (ROBOT_2, ROBOT_2.replace("28.0", "38.0")),
}


@pytest.mark.parametrize("change", sorted(REFUSALS))
def test_the_quoted_refusals_are_the_real_ones(
    change: str, files: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    section = TEXT[TEXT.index("## 5. When `carform check` refuses") : TEXT.index("## Next")]
    quoted = {
        line
        for block in re.findall(r"```\n(.*?)```", section, flags=re.DOTALL)
        for line in block.splitlines()
    }
    (files / "changed.toml").write_text(_mutated(FILES["my_march.toml"], *REFUSALS[change]), encoding="utf-8")
    status = cli.main(["check", "./changed.toml"])
    err = capsys.readouterr().err.strip()
    assert status == (0 if change == "overlap" else 2)
    assert err in quoted, err
