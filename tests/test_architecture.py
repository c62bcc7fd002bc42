"""The package's shape, read from its source: imports point one way, names stay private, one compiled core.

docs/architecture.md states these rules; this module enforces them on every ``carform_mj`` module
by parsing its source (nothing is imported), so a cycle hidden in a function-level (lazy) import
or a type-only one (``if TYPE_CHECKING:``) is found as well as a top-level one. The layers are
read from the table of docs/architecture.md: every module must be in it, and no module may
import from a layer above its own.
"""

from __future__ import annotations

import ast
import re
import tomllib
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parent.parent / "carform_mj"
ROOT = PACKAGE.parent
ARCHITECTURE = ROOT / "docs" / "architecture.md"
MAX_LINES = 800
LONG_REASON = "Why one module:"  # the docstring line a longer module must have


def _module_name(path: Path) -> str:
    parts = path.relative_to(ROOT).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


MODULES = {_module_name(p): p for p in sorted(PACKAGE.rglob("*.py"))}


def _is_package(name: str) -> bool:
    return MODULES[name].name == "__init__.py"


def _imports(name: str) -> list[tuple[str, list[str], int]]:
    """``(module imported, names taken from it, line)`` for every import in module ``name``, lazy
    (function-level) and type-only (``if TYPE_CHECKING:``) ones included: a type a module names is
    a dependency all the same; relative imports resolved; only ``carform_mj`` targets."""
    tree = ast.parse(MODULES[name].read_text(encoding="utf-8"))
    here = name if _is_package(name) else name.rpartition(".")[0]
    out = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out += [(a.name, [], node.lineno) for a in node.names if a.name.split(".")[0] == "carform_mj"]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = here.split(".")[: len(here.split(".")) - node.level + 1]
                base = ".".join([*anchor, base] if base else anchor)
            if base.split(".")[0] != "carform_mj":
                continue
            names = [a.name for a in node.names]
            submodules = [f"{base}.{n}" for n in names if f"{base}.{n}" in MODULES]
            out += [(m, [], node.lineno) for m in submodules]
            rest = [n for n in names if f"{base}.{n}" not in MODULES]
            if rest or not submodules:
                out.append((base, rest, node.lineno))
    return out


def _graph() -> dict[str, set[str]]:
    return {name: {target for target, _, _ in _imports(name) if target in MODULES} for name in MODULES}


def test_the_package_has_no_import_cycle():
    graph = _graph()
    state: dict[str, int] = {}  # 1: on the current path, 2: done
    cycles: list[list[str]] = []

    def visit(node: str, path: list[str]) -> None:
        state[node] = 1
        for nxt in sorted(graph[node]):
            if state.get(nxt) == 1:
                cycles.append([*path[path.index(nxt) :], nxt])
            elif nxt not in state:
                visit(nxt, [*path, nxt])
        state[node] = 2

    for name in sorted(graph):
        if name not in state:
            visit(name, [name])
    assert not cycles, "import cycles: " + "; ".join(" -> ".join(c) for c in cycles)


def _layer_table(text: str | None = None) -> dict[str, int]:
    """``{module: layer}`` read from the table under "## Layers" of docs/architecture.md.

    A row ``| N. title | `a.py`, `pkg/`, `pkg/b.py` | owns |`` puts ``carform_mj.a``, every module of
    the package ``carform_mj.pkg`` and ``carform_mj.pkg.b`` in layer N; a file named in some row
    takes precedence over its folder's row (``sweep/__main__.py`` is an entry point, the rest of
    ``sweep/`` an application). An entry that is neither a ``.py`` file nor a folder, a file named
    twice, or a folder that holds no module fails the test; so does a file that does not exist
    (:func:`test_every_module_is_in_the_layer_table`).
    """
    text = ARCHITECTURE.read_text(encoding="utf-8") if text is None else text
    section = text.partition("\n## Layers")[2].partition("\n## ")[0]
    files: dict[str, int] = {}
    folders: dict[str, int] = {}
    for line in section.splitlines():
        row = re.match(r"\|\s*(\d+)\.[^|]*\|([^|]*)\|", line)
        if row is None:
            continue
        for entry in re.findall(r"`([^`]+)`", row[2]):
            if entry.endswith("/"):
                name = "carform_mj." + entry.strip("/").replace("/", ".")
                assert name not in folders, f"docs/architecture.md: the folder {entry} is in two rows"
                folders[name] = int(row[1])
            elif entry.endswith(".py"):
                name = _module_name(PACKAGE / entry)
                assert name not in files, f"docs/architecture.md: {entry} is in two rows"
                files[name] = int(row[1])
            else:
                raise AssertionError(
                    f"docs/architecture.md: {entry!r} in the layer table is not a .py file or a folder/"
                )
    assert files or folders, "docs/architecture.md: no layer table found under '## Layers'"
    table = dict(files)
    for folder, level in folders.items():
        inside = [m for m in MODULES if m == folder or m.startswith(folder + ".")]
        assert inside, f"docs/architecture.md: the folder {folder} of the layer table holds no module"
        table.update({m: level for m in inside if m not in files})
    return table


def test_every_module_is_in_the_layer_table():
    table = _layer_table()
    missing = sorted(set(MODULES) - set(table))
    stale = sorted(set(table) - set(MODULES))
    assert not missing, f"modules missing from the layer table of docs/architecture.md: {missing}"
    assert not stale, f"the layer table of docs/architecture.md names modules that do not exist: {stale}"


def test_imports_point_down_the_layers():
    """A module imports only from its own layer or below (docs/architecture.md), type-only and lazy
    imports included."""
    table = _layer_table()
    up = []
    for name in sorted(MODULES):
        for target, _, line in _imports(name):
            if target in MODULES and target in table and name in table and table[target] > table[name]:
                up.append(f"{name}:{line} (layer {table[name]}) imports {target} (layer {table[target]})")
    assert not up, "imports from a higher layer:\n" + "\n".join(sorted(set(up)))


def test_no_module_imports_a_private_name_of_another():
    bad = []
    for name, path in MODULES.items():
        tree = ast.parse(path.read_text(encoding="utf-8"))
        aliases = {}  # local name -> carform_mj module it is bound to
        for target, names, line in _imports(name):
            if target.rpartition(".")[2].startswith("_") and not target.endswith("__init__"):
                bad.append(f"{name}:{line} imports the private module {target}")
            bad += [f"{name}:{line} imports {target}.{n}" for n in names if n.startswith("_") and n[1] != "_"]
        for node in ast.walk(tree):
            if isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("carform_mj"):
                for a in node.names:
                    if f"{node.module}.{a.name}" in MODULES:
                        aliases[a.asname or a.name] = f"{node.module}.{a.name}"
            elif isinstance(node, ast.Import):
                for a in node.names:
                    if a.name in MODULES and a.asname:
                        aliases[a.asname] = a.name
        for node in ast.walk(tree):
            if (isinstance(node, ast.Attribute) and isinstance(node.value, ast.Name)
                    and node.value.id in aliases and node.attr.startswith("_")
                    and not node.attr.startswith("__")):  # fmt: skip
                bad.append(f"{name}:{node.lineno} reads {aliases[node.value.id]}.{node.attr}")
            if _private_getattr(node, aliases):
                bad.append(f"{name}:{node.lineno} reads {aliases[node.args[0].id]}.{node.args[1].value}")
    assert not bad, "\n".join(bad)


def _private_getattr(node: ast.AST, aliases: dict[str, str]) -> bool:
    """``getattr(module, "_name", ...)`` on a carform_mj module."""
    if not (isinstance(node, ast.Call) and isinstance(node.func, ast.Name) and node.func.id == "getattr"):
        return False
    if len(node.args) < 2 or not isinstance(node.args[0], ast.Name) or node.args[0].id not in aliases:
        return False
    key = node.args[1]
    return (
        isinstance(key, ast.Constant)
        and str(key.value).startswith("_")
        and not str(key.value).startswith("__")
    )


def test_every_compiled_kernel_lives_in_the_kernels_package():
    """Every numba-compiled function is in ``carform_mj/kernels/``, whose one cache stamp covers it
    (tests/test_kernel_package.py checks the stamp and the package's own rules)."""
    outside = []
    for name, path in MODULES.items():
        if name == "carform_mj.kernels" or name.startswith("carform_mj.kernels."):
            continue
        tree = ast.parse(path.read_text(encoding="utf-8"))
        for node in ast.walk(tree):
            if isinstance(node, ast.FunctionDef | ast.ClassDef):
                for deco in node.decorator_list:
                    if any(word in ast.unparse(deco) for word in ("njit", "jit", "vectorize", "jitclass")):
                        outside.append(f"{name}.{node.name}")
    assert not outside, f"compiled outside carform_mj/kernels/: {outside}"


def test_long_modules_say_why():
    long = []
    for name, path in MODULES.items():
        text = path.read_text(encoding="utf-8")
        if text.count("\n") > MAX_LINES:
            doc = ast.get_docstring(ast.parse(text)) or ""
            if LONG_REASON not in doc:
                long.append(f"{name} ({text.count(chr(10))} lines)")
    assert not long, f"over {MAX_LINES} lines without a '{LONG_REASON}' paragraph in the docstring: {long}"


def test_every_package_ships():
    """The packages list in pyproject.toml is explicit (models/ and scenarios/ are mapped into the
    package): every folder of carform_mj with an __init__.py must be on it."""
    listed = set(
        tomllib.loads((ROOT / "pyproject.toml").read_text(encoding="utf-8"))["tool"]["setuptools"]["packages"]
    )
    folders = {name for name in MODULES if _is_package(name)}
    assert folders - listed == set()
    assert {"carform_mj.models", "carform_mj.scenarios"} <= listed


@pytest.mark.parametrize("cycle", [["a", "b", "a"]])
def test_the_cycle_finder_finds_a_cycle(cycle, monkeypatch):
    """The finder above is not vacuous: a two-module cycle is reported."""
    monkeypatch.setattr(__import__(__name__), "_graph", lambda: {"a": {"b"}, "b": {"a"}})
    with pytest.raises(AssertionError, match="a -> b -> a"):
        test_the_package_has_no_import_cycle()


def test_the_layer_table_reader_reads_rows_and_folders():
    """The layer checks are not vacuous: a table's files, folders and precedence are read."""
    text = (
        "# x\n\n## Layers\n\n| layer | modules | owns |\n|---|---|---|\n"
        "| 0. data | `validation.py`, `io.py` | a |\n| 6. apps | `sweep/` | b |\n"
        "| 7. entry | `cli.py`, `sweep/__main__.py` | c |\n\n## Rules\n\n| 9. not a layer | `api.py` | d |\n"
    )
    table = _layer_table(text)
    assert table["carform_mj.validation"] == 0 and table["carform_mj.io"] == 0
    assert table["carform_mj.sweep"] == 6 and table["carform_mj.sweep.spec"] == 6
    assert table["carform_mj.sweep.__main__"] == 7 and table["carform_mj.cli"] == 7
    assert "carform_mj.api" not in table  # only the Layers section is read
    with pytest.raises(AssertionError, match="in two rows"):
        _layer_table(text.replace("`io.py`", "`validation.py`"))
    with pytest.raises(AssertionError, match=r"not a \.py file"):
        _layer_table(text.replace("`io.py`", "`io`"))


def test_the_layer_check_finds_an_upward_import(monkeypatch):
    """An import from a lower layer into a higher one, and a module the table lacks, are reported."""
    module = __import__(__name__)
    monkeypatch.setattr(module, "_layer_table", lambda: {"carform_mj.validation": 0, "carform_mj.cli": 7})
    monkeypatch.setattr(module, "MODULES", {"carform_mj.validation": None, "carform_mj.cli": None})
    monkeypatch.setattr(
        module,
        "_imports",
        lambda name: [("carform_mj.cli", [], 3)] if name == "carform_mj.validation" else [],
    )
    with pytest.raises(
        AssertionError, match=r"carform_mj.validation:3 \(layer 0\) imports carform_mj.cli \(layer 7\)"
    ):
        test_imports_point_down_the_layers()
    monkeypatch.setattr(
        module, "MODULES", {"carform_mj.validation": None, "carform_mj.cli": None, "carform_mj.new": None}
    )
    with pytest.raises(AssertionError, match=r"missing from the layer table.*carform_mj.new"):
        test_every_module_is_in_the_layer_table()
