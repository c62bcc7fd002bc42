"""The compiled core as a package (carform_mj/kernels/): one layout table, one cache stamp.

numba compiles a kernel's callees into it and stamps its cache with its own file only, so a cached
caller would run a stale copy of a callee edited in another file. kernels/cache.py stamps every
kernel of the package with one hash of all its files; the test here proves it on a scratch copy of
the package: a caller in readout.py keeps up with a constant changed in its callee in geometry.py,
and the same copy under numba's own per-file stamp runs the stale callee (the test can tell).
"""

from __future__ import annotations

import ast
import importlib
import json
import os
import re
import shutil
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from carform_mj import kernels
from carform_mj.kernels import cache, layout

PACKAGE = Path(kernels.__file__).resolve().parent
MODULES = sorted(PACKAGE.glob("*.py"))
COMPILERS = ("njit", "jit", "vectorize", "jitclass", "cfunc", "stencil")


def _layout_constants() -> dict[str, int]:
    return {name: value for name, value in vars(layout).items() if name.isupper() and isinstance(value, int)}


def test_the_layout_table_names_every_constant_with_its_index():
    rows = re.findall(r"^``([A-Z][A-Z0-9_]*)``\s+(\d+)\s", layout.__doc__, flags=re.MULTILINE)
    listed = {}
    for name, index in rows:
        assert name not in listed, f"layout's table lists {name} twice"
        listed[name] = int(index)
    constants = _layout_constants()
    assert set(listed) == set(constants), (
        f"not in the table: {sorted(set(constants) - set(listed))}; "
        f"in the table but not defined: {sorted(set(listed) - set(constants))}"
    )
    wrong = {name: (listed[name], value) for name, value in constants.items() if listed[name] != value}
    assert not wrong, f"the table's index differs from the constant (table, value): {wrong}"


def test_every_layout_constant_lives_in_the_layout_module():
    """No topic module defines a row or column index of its own (they import them from layout)."""
    pattern = re.compile(r"^(?:[PSADX]|FB)_[A-Z0-9_]+$|^(?:NUM_[A-Z]+|SCRATCH|ACT_STATE|DYN_BASE)$")
    bad = []
    for path in MODULES:
        if path.name == "layout.py":
            continue
        for node in ast.parse(path.read_text(encoding="utf-8")).body:
            targets = node.targets if isinstance(node, ast.Assign) else []
            names = [n.id for t in targets for n in ast.walk(t) if isinstance(n, ast.Name)]
            bad += [f"{path.name}: {n}" for n in names if pattern.match(n)]
    assert not bad, f"layout constants outside kernels/layout.py: {bad}"


def test_the_package_exports_every_public_name_of_its_modules():
    """``kernels.NAME`` reaches every public function, class and constant of every topic module
    (cache.py's is ``CACHE``; its helpers are the stamp's, not the kernels')."""
    assert kernels.CACHE is cache.CACHE
    missing = []
    for path in MODULES:
        if path.name in ("__init__.py", "cache.py"):
            continue
        for node in ast.parse(path.read_text(encoding="utf-8")).body:
            if isinstance(node, ast.FunctionDef | ast.ClassDef):
                names = [node.name]
            elif isinstance(node, ast.Assign):
                names = [n.id for t in node.targets for n in ast.walk(t) if isinstance(n, ast.Name)]
            else:
                continue
            module = importlib.import_module(f"carform_mj.kernels.{path.stem}")
            missing += [
                f"{path.stem}.{n}"
                for n in names
                if not n.startswith("_") and getattr(kernels, n, None) is not getattr(module, n)
            ]
    assert not missing, f"not exported by carform_mj.kernels: {missing}"


def _decorators(path: Path) -> list[tuple[str, ast.expr]]:
    out = []
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.FunctionDef | ast.ClassDef):
            out += [
                (node.name, d) for d in node.decorator_list if any(w in ast.unparse(d) for w in COMPILERS)
            ]
    return out


def test_every_kernel_takes_the_package_cache_stamp():
    """``@numba.njit(cache=CACHE)``: a kernel with ``cache=True`` would take numba's own stamp."""
    bad, count = [], 0
    for path in MODULES:
        for name, deco in _decorators(path):
            count += 1
            keywords = getattr(deco, "keywords", [])
            value = [k.value for k in keywords if k.arg == "cache"]
            if not (len(value) == 1 and isinstance(value[0], ast.Name) and value[0].id == "CACHE"):
                bad.append(f"{path.stem}.{name}: {ast.unparse(deco)}")
    assert count > 50
    assert not bad, f"kernels not on cache=CACHE: {bad}"


def test_the_kernels_import_only_their_own_package_and_relatively():
    """The stamp hashes the package's files only, so what a kernel compiles (its callees and the
    module constants numba freezes into it) must come from them; relative imports keep a copy of
    the package self-contained. Type-only imports (``if TYPE_CHECKING:``) are never executed."""
    bad = []
    for path in MODULES:
        tree = ast.parse(path.read_text(encoding="utf-8"))
        type_only = {
            id(n)
            for block in ast.walk(tree)
            if isinstance(block, ast.If) and "TYPE_CHECKING" in ast.unparse(block.test)
            for n in ast.walk(block)
        }
        for node in ast.walk(tree):
            if id(node) in type_only:
                continue
            if isinstance(node, ast.Import):
                bad += [
                    f"{path.name}:{node.lineno} {a.name}" for a in node.names if a.name.startswith("carform")
                ]
            elif isinstance(node, ast.ImportFrom):
                if node.level > 1 or (node.level == 0 and (node.module or "").startswith("carform")):
                    bad.append(f"{path.name}:{node.lineno} {'.' * node.level}{node.module or ''}")
    assert not bad, f"kernel modules importing outside their package, or absolutely: {bad}"


@pytest.mark.skipif(bool(os.environ.get("NUMBA_CACHE_LOCATOR_CLASSES")), reason="numba's locators overridden")
def test_every_kernel_is_stamped_by_the_package_locator():
    assert kernels.CACHE is True
    stamp = cache.package_stamp()
    for name in ("law", "poses_from_qpos", "actuated_segment", "env_observe"):
        locator = getattr(kernels, name)._cache._impl.locator
        assert isinstance(locator, cache.PackageLocator), name
        assert locator.get_source_stamp() == stamp


def test_the_locator_answers_only_for_the_package():
    def elsewhere(x):
        return x

    assert cache.PackageLocator.from_function(elsewhere, __file__) is None
    assert not cache.in_package(__file__)
    assert cache.in_package(str(PACKAGE / "geometry.py"))


# -- the stale-cache test: a scratch copy of the package, each step in a fresh process ---------------

CALLEE_CONSTANT = "return 0.5 * (from_left + from_right)"  # geometry.ackermann_beta
RUN = textwrap.dedent(
    """
    import json, sys
    import numpy as np
    sys.path.insert(0, sys.argv[1])
    import kcopy
    qpos = np.zeros((1, 9))
    qpos[0, 3] = 1.0  # the free joint's quaternion
    qpos[0, 7], qpos[0, 8] = 0.3, 0.25  # the left and right steering joints
    out = np.zeros((1, 1, 4))
    free, steer, l1, l3 = np.array([0]), np.array([[7, 8]]), np.array([0.6]), np.array([2.0])
    kcopy.poses_from_qpos(qpos, free, steer, l1, l3, True, out)
    stats = kcopy.poses_from_qpos.stats
    print(json.dumps({"beta": out[0, 0, 3], "cache": kcopy.CACHE, "hits": sum(stats.cache_hits.values()),
                      "misses": sum(stats.cache_misses.values())}))
    """
)


def _copy(tmp_path: Path, name: str, *, numba_stamp: bool = False) -> Path:
    """The kernels package copied as the importable package ``kcopy`` under ``tmp_path/name``; with
    ``numba_stamp`` its cache.py is replaced by plain ``CACHE = True`` (numba's per-file stamp)."""
    root = tmp_path / name
    shutil.copytree(PACKAGE, root / "kcopy", ignore=shutil.ignore_patterns("__pycache__"))
    if numba_stamp:
        (root / "kcopy" / "cache.py").write_text("CACHE = True  # numba's own stamp: each kernel's file\n")
    return root


def _run(root: Path) -> dict:
    env = {**os.environ, "NUMBA_CACHE_DIR": str(root / "numba-cache")}
    env.pop("NUMBA_CACHE_LOCATOR_CLASSES", None)
    done = subprocess.run([sys.executable, "-c", RUN, str(root)], env=env, capture_output=True, text=True,
                          timeout=600, check=False)  # fmt: skip
    assert done.returncode == 0, done.stderr
    return json.loads(done.stdout.strip().splitlines()[-1])


def _change_callee(root: Path) -> None:
    geometry = root / "kcopy" / "geometry.py"
    text = geometry.read_text(encoding="utf-8")
    assert text.count(CALLEE_CONSTANT) == 1
    geometry.write_text(
        text.replace(CALLEE_CONSTANT, CALLEE_CONSTANT.replace("0.5", "0.25")), encoding="utf-8"
    )


def test_a_callee_changed_in_another_file_recompiles_its_cached_caller(tmp_path):
    root = _copy(tmp_path, "stamped")
    cold = _run(root)
    assert cold["cache"] is True and cold["misses"] == 1 and cold["hits"] == 0
    indexes = list((root / "numba-cache").rglob("readout.poses_from_qpos-*.nbi"))
    assert len(indexes) == 1, "the caller's cache index was written"
    warm = _run(root)
    assert warm["hits"] == 1 and warm["misses"] == 0, "nothing changed: the caller comes from the cache"
    assert warm["beta"] == cold["beta"]

    _change_callee(root)  # geometry.py only: readout.py, the caller's file, is untouched
    changed = _run(root)
    assert changed["misses"] == 1 and changed["hits"] == 0, "the package's stamp changed: recompiled"
    assert changed["beta"] == pytest.approx(0.5 * cold["beta"], rel=1e-12), "the caller runs the new callee"
    again = _run(root)
    assert again["hits"] == 1 and again["beta"] == changed["beta"]


def test_numba_s_own_stamp_would_run_the_stale_callee(tmp_path):
    """The check above is not vacuous: the same copy on numba's per-file stamp keeps the old callee."""
    root = _copy(tmp_path, "per-file", numba_stamp=True)
    cold = _run(root)
    _change_callee(root)
    stale = _run(root)
    assert stale["hits"] == 1, "numba's stamp of readout.py did not change"
    assert stale["beta"] == cold["beta"], "the cached caller still runs the old callee"


def test_without_the_locator_the_kernels_compile_uncached(tmp_path):
    """Where numba would not use the package's locator (here: numba's locator list overridden by
    NUMBA_CACHE_LOCATOR_CLASSES), ``CACHE`` is False: no cache, never a stale one."""
    root = _copy(tmp_path, "override")
    env = {**os.environ, "NUMBA_CACHE_DIR": str(root / "numba-cache"),
           "NUMBA_CACHE_LOCATOR_CLASSES": "numba.core.caching.InTreeCacheLocator"}  # fmt: skip
    script = "import sys; sys.path.insert(0, sys.argv[1]); import kcopy; "
    script += "print(kcopy.CACHE, type(kcopy.poses_from_qpos._cache).__name__)"
    done = subprocess.run([sys.executable, "-c", script, str(root)], env=env, capture_output=True, text=True,
                          timeout=600, check=False)  # fmt: skip
    assert done.returncode == 0, done.stderr
    assert done.stdout.split() == ["False", "NullCache"]
