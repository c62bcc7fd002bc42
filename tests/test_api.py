"""The Python front door (``carform_mj.load``, ``simulate``, ... ; docs/api.md): its example runs, its
names are documented, it returns the backends' results bit for bit and refuses bad input clearly."""

import inspect
import json
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import carform_mj
from carform_mj import backends, rollout, runner, scenario
from carform_mj.resources import SCENARIOS_DIR

API_DOC = Path(__file__).resolve().parent.parent / "docs" / "api.md"
SHORT = "paper_marching"  # three robots; every run here is cut to a few seconds


def _python_blocks(path: Path) -> list[str]:
    return re.findall(r"^```python\n(.*?)^```", path.read_text(encoding="utf-8"), flags=re.M | re.S)


def _same(a: carform_mj.Rollout, b: carform_mj.Rollout) -> bool:
    """Bitwise equal: the same arrays, under the same names, of the same dtype and bytes."""
    x, y = a.arrays(), b.arrays()
    return list(x) == list(y) and all(
        x[k].dtype == y[k].dtype and x[k].shape == y[k].shape and x[k].tobytes() == y[k].tobytes() for k in x
    )


def test_the_docs_example_runs(tmp_path, monkeypatch, capsys):
    blocks = _python_blocks(API_DOC)
    assert blocks, "docs/api.md has no ```python block"
    monkeypatch.chdir(tmp_path)  # the example writes renders/api_example/ under the current folder
    for code in blocks:
        exec(compile(code, str(API_DOC), "exec"), {"__name__": "__docs__"})
    assert (tmp_path / "renders" / "api_example" / "metrics.json").is_file()
    assert capsys.readouterr().out.count("\n") >= 4


def test_every_public_name_exists_and_has_a_docstring():
    assert carform_mj.__all__ == sorted(carform_mj.__all__)
    for name in carform_mj.__all__:
        obj = getattr(carform_mj, name)
        assert (inspect.getdoc(obj) or "").strip(), f"carform_mj.{name} has no docstring"
        if inspect.isfunction(obj):
            assert "Raises:" in inspect.getdoc(obj), f"carform_mj.{name}'s docstring says nothing it raises"
            hints = inspect.get_annotations(obj)
            assert "return" in hints and set(inspect.signature(obj).parameters) <= set(hints), name
    assert set(carform_mj.__all__) <= set(dir(carform_mj))
    assert carform_mj.Rollout is rollout.Rollout and carform_mj.Scenario is scenario.Scenario
    with pytest.raises(AttributeError, match="no attribute 'simulatee'"):
        carform_mj.simulatee  # noqa: B018


def test_every_public_name_is_in_the_api_reference():
    text = API_DOC.read_text(encoding="utf-8")
    assert [n for n in carform_mj.__all__ if f"`{n}" not in text] == []


def test_import_stays_light():
    """``import carform_mj`` loads only the package, its version and its gymnasium hook; a name loads
    the rest."""
    code = (
        "import sys, carform_mj; before = sorted(m for m in sys.modules if m.startswith('carform_mj')); "
        "heavy = [m for m in ('numpy', 'numba', 'mujoco', 'matplotlib') if m in sys.modules]; "
        "carform_mj.simulate; print(before, heavy, 'carform_mj.api' in sys.modules)"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "['carform_mj', 'carform_mj.gym_registration', 'carform_mj.version'] [] True"


@pytest.mark.parametrize("backend", ["kinematic", "physics"])
def test_simulate_is_the_backends_simulate_bitwise(backend, tmp_path):
    short = scenario.load(SHORT).replace(duration=2.0)
    path = tmp_path / "short.toml"
    path.write_text(
        (SCENARIOS_DIR / f"{SHORT}.toml")
        .read_text(encoding="utf-8")
        .replace("duration = 250.0", "duration = 2.0"),
        encoding="utf-8",
    )
    expected = backends.get(backend).simulate(scenario.load(path))
    assert expected.t[-1] == 2.0
    assert _same(carform_mj.simulate(path, backend=backend), expected)  # a path
    assert _same(carform_mj.simulate(str(path), backend), expected)
    assert _same(carform_mj.simulate(SHORT, backend=backend, duration=2.0), expected)  # a name, changed
    assert _same(carform_mj.simulate(short, backend=backend), expected)  # a Scenario
    assert _same(carform_mj.simulate(dict(short.table), backend=backend), expected)  # a table


def test_load_changes_the_scenario_as_the_cli_options_do():
    sc = carform_mj.load(SHORT, duration=3, seed=7, settings={"control.k": 2.0})
    assert (sc.duration, sc.seed, sc.control.k) == (3.0, 7, 2.0)
    base = scenario.load(SHORT)
    assert carform_mj.load(base) is base
    assert carform_mj.load(SHORT, settings=[("duration", 3)]).table == base.replace(duration=3).table
    with pytest.raises(ValueError, match="duration: also given in settings"):
        carform_mj.load(SHORT, duration=3, settings={"duration": 4})
    with pytest.raises(ValueError, match="settings: "):
        carform_mj.load(SHORT, settings={"control.nope": 1})
    with pytest.raises(ValueError, match="not_a_scenario"):
        carform_mj.load("not_a_scenario")
    with pytest.raises(TypeError, match="got int"):
        carform_mj.load(3)  # type: ignore[arg-type]


@pytest.mark.parametrize("bad", ["mujoco", "Physics", "", None, ["kinematic"]])
def test_a_bad_backend_is_a_clear_value_error(bad):
    message = r"backend: .* is not available; use one of kinematic, physics, actuated"
    with pytest.raises(ValueError, match=message):
        carform_mj.simulate(SHORT, backend=bad, duration=1)
    with pytest.raises(ValueError, match=message):
        carform_mj.simulate_batch([SHORT], backend=bad)


def test_save_run_refuses_a_bad_backend_before_it_writes(tmp_path):
    sc = carform_mj.load(SHORT, duration=0.5)
    with pytest.raises(ValueError, match=r"backend: 'mujoco' is not available; use one of kinematic"):
        carform_mj.save_run(carform_mj.simulate(sc), tmp_path / "out", scenario=sc, backend="mujoco")
    assert not (tmp_path / "out").exists()


def test_simulate_refuses_what_carform_run_refuses(head_on_pair):
    sc = head_on_pair.replace(control={"mode": "formation", "k": 1e4})  # RK4 beyond its stability limit
    with pytest.raises(ValueError, match=r"control.k: .* \(or pass force=True to run it anyway\)"):
        carform_mj.simulate(sc)
    with pytest.raises(ValueError, match=r"control.k: .*--force"):  # what carform run says
        runner.check_start(sc, "kinematic")


def test_simulate_batch_equals_simulate_in_order():
    scenarios = [
        carform_mj.load(SHORT, duration=1.0),
        carform_mj.load(SHORT, duration=1.0, settings={"control.k": 2.0}),
        carform_mj.load(SHORT, duration=0.5),  # another time grid: another batch
    ]
    out = carform_mj.simulate_batch(scenarios, nthread=1)
    assert [len(r.t) for r in out] == [len(carform_mj.simulate(s).t) for s in scenarios]
    assert all(_same(r, carform_mj.simulate(s)) for r, s in zip(out, scenarios, strict=True))
    assert not _same(out[0], out[1])


def test_save_run_writes_what_carform_run_writes(tmp_path):
    sc = carform_mj.load(SHORT, duration=1.0)
    expected = runner.run(sc, out_dir=tmp_path / "run", plots=False)
    result = carform_mj.save_run(
        carform_mj.simulate(sc), tmp_path / "saved", scenario=sc, backend="kinematic", plots=False
    )
    assert [p.name for p in result.files] == [p.name for p in expected.files]
    for name in ("rollout.npz", "metrics.json"):
        assert (tmp_path / "saved" / name).read_bytes() == (tmp_path / "run" / name).read_bytes()
    assert result.metrics == expected.metrics
    manifest = json.loads((tmp_path / "saved" / "carform-manifest.json").read_text(encoding="utf-8"))
    assert manifest["written_by"] == "carform_mj.save_run" and manifest["run_id"] == result.metrics["run_id"]
    # the folder is ours now: written again
    again = carform_mj.save_run(result.rollout, tmp_path / "saved", scenario=sc, plots=False)
    assert again.metrics["run_id"] == result.metrics["run_id"]
    (tmp_path / "theirs").mkdir()
    (tmp_path / "theirs" / "notes.txt").write_text("mine", encoding="utf-8")
    with pytest.raises(ValueError, match="theirs"):
        carform_mj.save_run(result.rollout, tmp_path / "theirs", scenario=sc, plots=False)
    with pytest.raises(ValueError, match="3 robots"):
        carform_mj.save_run(result.rollout, tmp_path / "x", scenario="head_on_swap", plots=False)
    with pytest.raises(ValueError, match="ends at 1 s, but scenario 'paper_marching' lasts 250 s"):
        carform_mj.save_run(result.rollout, tmp_path / "x", scenario=SHORT, plots=False)
    assert not (tmp_path / "x").exists()


def test_compare_returns_what_carform_compare_writes(tmp_path):
    sc = carform_mj.load(SHORT, duration=1.0)
    kept = carform_mj.compare(sc)
    assert kept.out_dir is None and set(kept.rollouts) == {"kinematic", "physics"}
    written = carform_mj.compare(sc, out_dir=tmp_path / "cmp", plots=False)
    on_disk = json.loads((tmp_path / "cmp" / "compare.json").read_text(encoding="utf-8"))
    assert written.out_dir == tmp_path / "cmp"
    assert on_disk == json.loads(json.dumps(written.summary)) == json.loads(json.dumps(kept.summary))
    assert _same(kept.rollouts["physics"], carform_mj.simulate(sc, backend="physics"))
    assert np.isfinite(kept.summary["alpha_deviation_rms"])
