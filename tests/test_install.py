"""The package as a user gets it: built from a clean export, installed into a fresh venv, used elsewhere.

Slow (it builds an sdist and a wheel and installs the dependencies), and CI runs it: the project
must work outside its checkout, not only in it. The sdist is built from the exported tree, the
wheel from the unpacked sdist (so the sdist builds a working wheel), and the wheel is installed
non-editable, with the gym and test extras, into a new virtual environment; everything below runs
in an empty temporary folder outside any checkout, and the sdist's own tests run against that
installed wheel.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import tarfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
# One xdist worker for the module (./dev.sh test groups by xdist_group): its fixture builds and
# installs the package once, where a module fixture is built once per worker.
pytestmark = [pytest.mark.slow, pytest.mark.xdist_group("install")]
_SKIP_IN_EXPORT = {".venv", ".git", "renders", "build", "dist", "__pycache__", ".pytest_cache", ".ruff_cache",
                   ".hypothesis", "MUJOCO_LOG.TXT"}  # fmt: skip


def _run(*argv: str | Path, cwd: Path, env: dict[str, str] | None = None, timeout: float = 900) -> str:
    proc = subprocess.run([str(a) for a in argv], cwd=cwd, env=env, capture_output=True, text=True,
                          timeout=timeout)  # fmt: skip
    assert proc.returncode == 0, (
        f"{argv} exited {proc.returncode}:\n{proc.stdout[-3000:]}\n{proc.stderr[-3000:]}"
    )
    return proc.stdout


def _export(dest: Path) -> Path:
    """The tree as git would ship it: tracked and untracked-but-not-ignored files (a clean clone)."""
    dest.mkdir()
    if (ROOT / ".git").exists():
        listing = _run("git", "ls-files", "-co", "--exclude-standard", "-z", cwd=ROOT)
        files = [f for f in listing.split("\0") if f and (ROOT / f).is_file()]
    else:  # an unpacked sdist: everything but build products
        files = [str(p.relative_to(ROOT)) for p in ROOT.rglob("*")
                 if p.is_file() and not _SKIP_IN_EXPORT & set(p.relative_to(ROOT).parts)]  # fmt: skip
    for name in files:
        (dest / name).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(ROOT / name, dest / name)
    return dest


def _venv(path: Path) -> Path:
    _run(sys.executable, "-m", "venv", path, cwd=path.parent)
    return path / "bin"


@pytest.fixture(scope="module")
def installed(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    base = tmp_path_factory.mktemp("install")
    export = _export(base / "export")
    dist = base / "dist"
    _run(sys.executable, "-m", "build", "--sdist", "--outdir", dist, export, cwd=base)
    (sdist,) = dist.glob("carform_mj-*.tar.gz")
    with tarfile.open(sdist) as tar:
        tar.extractall(base / "unpacked", filter="data")
    (source,) = (base / "unpacked").iterdir()
    _run(sys.executable, "-m", "build", "--wheel", "--outdir", dist, source, cwd=base)
    (wheel,) = dist.glob("carform_mj-*.whl")
    bin_dir = _venv(base / "venv")
    # --no-compile: byte-compiling every dependency at install is half the install; imports compile
    # what they load.
    pip = (bin_dir / "python", "-m", "pip", "install", "--quiet", "--no-compile")
    _run(*pip, f"{wheel}[gym,test]", cwd=base)
    work = base / "elsewhere"
    work.mkdir()
    where = "import carform_mj, pathlib; print(pathlib.Path(carform_mj.__file__).parent)"
    site = Path(_run(bin_dir / "python", "-c", where, cwd=work).strip())
    return {"bin": bin_dir, "work": work, "site": site, "source": source, "sdist": sdist, "base": base}


def _env(**extra: str) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV")}
    env.setdefault("MUJOCO_GL", "egl")
    return {**env, **extra}


def _package_files(site: Path) -> set[str]:
    return {str(p.relative_to(site)) for p in site.rglob("*") if "__pycache__" not in p.parts}


def test_installed_package_is_not_the_checkout(installed):
    assert ROOT not in installed["site"].parents
    assert (installed["site"] / "models" / "tricycle.xml").is_file()
    assert (installed["site"] / "scenarios" / "sweeps" / "basin_sim2.toml").is_file()
    assert (installed["site"] / "py.typed").is_file()


def test_list_shows_the_shipped_scenarios_both_ways(installed):
    work, bin_dir = installed["work"], installed["bin"]
    for argv in ([bin_dir / "carform", "list"], [bin_dir / "python", "-m", "carform_mj", "list"]):
        out = _run(*argv, cwd=work, env=_env())
        for name in ("paper_marching", "paper_marching_saturated", "formation_hexagon", "basin_sim2"):
            assert name in out, out
    listed = json.loads(_run(bin_dir / "carform", "list", "--json", cwd=work, env=_env()))
    assert {"paper_marching", "basin_sim2"} <= {entry["name"] for entry in listed}


def test_runs_write_under_the_working_folder_and_nothing_into_the_package(installed):
    work, bin_dir, site = installed["work"], installed["bin"], installed["site"]
    before = _package_files(site)
    _run(bin_dir / "carform", "run", "paper_marching", "--duration", "2", "--quiet", cwd=work, env=_env())
    assert (work / "renders" / "paper_marching" / "rollout.npz").is_file()
    assert (work / "renders" / "paper_marching" / "metrics.json").is_file()
    _run(bin_dir / "carform", "run", "paper_marching_saturated", "--backend", "physics", "--duration", "1",
         "--no-video", "--quiet", cwd=work, env=_env())  # fmt: skip
    metrics = json.loads((work / "renders" / "paper_marching_saturated" / "metrics.json").read_text())
    assert metrics["backend"] == "physics" and metrics["completed"] is True
    _run(bin_dir / "carform", "export", "paper_marching", "world.xml", cwd=work, env=_env())
    assert b"car2/" in (work / "world.xml").read_bytes()
    assert _package_files(site) == before  # nothing written into site-packages
    assert not (site.parent / "renders").exists()


def test_envs_and_gymnasium_ids_work_installed(installed):
    code = (
        "import gymnasium, numpy as np\n"
        "from carform_mj import envs\n"
        "env = envs.load('marching', random_state=0)\n"
        "ts = env.reset()\n"
        "policy = envs.PaperController(env)\n"
        "for _ in range(3): ts = env.step(policy(ts))\n"
        "assert np.isfinite(ts.reward)\n"
        "g = gymnasium.make('carform_mj:carform/Formation-v0', random_state=1)\n"
        "g.reset(seed=1)\n"
        "print('ok')\n"
    )
    assert (
        _run(installed["bin"] / "python", "-c", code, cwd=installed["work"], env=_env())
        .strip()
        .endswith("ok")
    )


def test_the_sdist_carries_the_project_and_its_tests_run(installed):
    source, bin_dir = installed["source"], installed["bin"]
    for name in ("LICENSE", "README.md", "models/tricycle.xml", "scenarios/paper_marching.toml",
                 "docs/architecture.md", "tests/conftest.py"):  # fmt: skip
        assert (source / name).is_file(), name
    # Pure-Python modules: the installed kernels are compiled and run by the runs test above, and
    # test_kernels here would spend ~40 s compiling them cold once more.
    tests = [
        "tests/test_scenario.py",
        "tests/test_models.py",
        "tests/test_carmodel.py",
        "tests/test_architecture.py",
    ]
    # The pytest script, not `python -m pytest`: the tests import the installed package, not the
    # source folder they run in.
    out = _run(bin_dir / "pytest", "-q", "-x", "-m", "not slow", "-p", "no:cacheprovider", *tests, cwd=source,
               env=_env())  # fmt: skip
    assert " passed" in out and "failed" not in out
    assert "site-packages" in _run(bin_dir / "python", "-c", "import carform_mj; print(carform_mj.__file__)",
                                   cwd=source / "tests", env=_env())  # fmt: skip
