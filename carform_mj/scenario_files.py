"""Finding a scenario's file and reading its table: the lookup of docs/scenarios.md, "Finding a scenario".

A reference is a path (a ``Path``, or a string with a path separator or ending in ``.toml``/``.py``:
:func:`is_path`) or a name, looked up in the folders of ``$CARFORM_SCENARIO_PATH``
(:func:`search_path`) and then among the shipped scenarios (:func:`available`); :func:`resolve`
says which file, :func:`read_table` reads it (TOML, or a Python script whose ``scenario()``
returns the table). Nothing here knows the schema: :func:`carform_mj.scenario.load` validates the
table (it imports this module; this one imports neither it nor anything above the data layer), and
sweep specs resolve their base scenario with the same rules.
"""

from __future__ import annotations

import importlib.util
import os
import warnings
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from carform_mj import validation as cfg
from carform_mj.resources import SCENARIOS_DIR

SCENARIO_PATH_ENV = "CARFORM_SCENARIO_PATH"
"""Environment variable: more folders to look up scenario names in (``os.pathsep``-separated)."""


def available() -> list[str]:
    """Names of the scenarios shipped with the package (TOML files and scenario scripts)."""
    return sorted(_names_in(SCENARIOS_DIR))


def _names_in(folder: Path) -> set[str]:
    names = {p.stem for p in folder.glob("*.toml")}
    return names | {p.stem for p in folder.glob("*.py") if _defines_scenario(p)}


def _defines_scenario(path: Path) -> bool:
    return "def scenario(" in cfg.read_text(path, "scenario script")


class ScenarioShadowWarning(UserWarning):
    """A scenario name that means another file than the user may think: a file of
    ``$CARFORM_SCENARIO_PATH`` shadowing a shipped scenario, or a file of that name in the current
    folder that a bare name does not run."""


_SEPARATORS = tuple(sorted({"/", os.sep, os.altsep or "/"}))


def is_path(ref: str | os.PathLike[str]) -> bool:
    """Whether a scenario (or sweep spec) reference is a path rather than a name: a ``Path``, or a
    string holding a path separator or ending in ``.toml`` or ``.py``."""
    if isinstance(ref, os.PathLike):
        return True
    return any(sep in ref for sep in _SEPARATORS) or ref.endswith((".toml", ".py"))


def search_path() -> list[Path]:
    """The folders of ``$CARFORM_SCENARIO_PATH`` (``os.pathsep``-separated), in order, where a scenario
    *name* is looked up before the shipped scenarios. The current folder is never searched: a file
    there runs when it is given as a path (``./NAME.toml``)."""
    return [Path(p) for p in os.environ.get(SCENARIO_PATH_ENV, "").split(os.pathsep) if p]


def _scenario_in(folder: Path, name: str) -> Path | None:
    """``NAME.toml``, else a ``NAME.py`` that defines ``scenario()``, in ``folder``."""
    for candidate in (folder / f"{name}.toml", folder / f"{name}.py"):
        if candidate.is_file() and (candidate.suffix == ".toml" or _defines_scenario(candidate)):
            return candidate
    return None


def _same_folder(a: Path, b: Path) -> bool:
    try:
        return a.resolve() == b.resolve()
    except OSError:
        return False


def resolve(ref: str | os.PathLike[str]) -> Path:
    """The file of a scenario reference: a path, or a name (docs/scenarios.md, "Finding a scenario").

    A ``Path``, or a string with a path separator or ending in ``.toml``/``.py``, is a path (relative
    to the current folder). Anything else is a name ``NAME``: ``NAME.toml``, or a ``NAME.py`` that
    defines ``scenario()``, in the first folder of ``$CARFORM_SCENARIO_PATH`` that has one
    (:func:`search_path`), else the shipped scenario. A file of the search path that shadows a
    shipped scenario draws a :class:`ScenarioShadowWarning` naming both; so does a file of that name
    in the current folder, which a name never runs.

    Raises:
        ValueError: naming the file that is missing (or not a scenario file), or every place a name
            was looked up in.
    """
    if is_path(ref):
        path = Path(ref)
        if path.suffix not in (".toml", ".py"):
            raise ValueError(f"scenario: {str(path)!r} is not a .toml or .py file; give the scenario file's "
                             "full name, or a scenario name without a folder")  # fmt: skip
        if path.is_file():
            return path
        what = "is a folder, not a scenario file" if path.is_dir() else "not found"
        raise ValueError(f"scenario: file {str(path)!r} {what}")
    name = str(ref)
    if cfg.name_problem(name) is not None:
        raise ValueError(f"scenario: {name!r} is not a scenario name; give a name (see `carform list`) or "
                         "a .toml/.py path")  # fmt: skip
    folders = search_path()
    shipped = _scenario_in(SCENARIOS_DIR, name)
    found = next((p for p in (_scenario_in(f, name) for f in folders) if p is not None), None)
    if found is not None and shipped is not None and not _same_folder(found.parent, SCENARIOS_DIR):
        warnings.warn(
            f"scenario {name!r} is {found} (${SCENARIO_PATH_ENV}), which shadows the shipped {shipped}; "
            "give a path to choose one explicitly",
            ScenarioShadowWarning,
            stacklevel=2,
        )
    path = found or shipped
    here = [p for p in (Path(f"{name}.toml"), Path(f"{name}.py")) if p.is_file()]
    if here and (path is None or not _same_folder(path.parent, Path.cwd())):
        local = f".{os.sep}{here[0]}"
        if path is None:
            raise ValueError(
                f"scenario: {name!r} is not a shipped scenario nor one in ${SCENARIO_PATH_ENV}; the file "
                f"{here[0]} in the current folder runs only when given as a path: {local}"
            )
        warnings.warn(
            f"scenario {name!r} is {path}; {here[0]} in the current folder is not used (a name never runs "
            f"a file from the current folder): give {local} to run it",
            ScenarioShadowWarning,
            stacklevel=2,
        )
    if path is not None:
        return path
    searched = f" nor in ${SCENARIO_PATH_ENV} ({', '.join(map(str, folders))})" if folders else ""
    raise ValueError(
        f"scenario: {name!r} is neither a .toml/.py path nor a shipped scenario{searched}; shipped: "
        f"{', '.join(available())}"
    )


def read_table(path: Path) -> dict[str, Any]:
    """The scenario table held by the file ``path`` (as :func:`resolve` returns it): a TOML file's
    table, or what a ``.py`` script's ``scenario() -> dict`` returns (the same table a TOML file holds).

    Raises:
        ValueError: naming the file: not UTF-8, not valid TOML, or a script that fails, exits or does
            not return a table.
    """
    if path.suffix == ".toml":
        return cfg.toml_text(cfg.read_text(path, "scenario file", f"{path.name}: not valid TOML"), path.name)
    cfg.read_text(path, "scenario script")  # not UTF-8: an error naming the file, not Python's
    return _table_from_script(path)


def _raised(err: BaseException) -> str:
    if isinstance(err, SystemExit):
        return f"it called sys.exit({err.code!r}); a scenario script must return its table, not exit"
    return f"{type(err).__name__}: {err}"


def _table_from_script(path: Path) -> dict[str, Any]:
    spec = importlib.util.spec_from_file_location(f"carform_scenario_{path.stem}", path)
    if spec is None or spec.loader is None:
        raise ValueError(f"{path.name}: cannot import")
    module = importlib.util.module_from_spec(spec)
    # The user's script is input: whatever it raises -- sys.exit() and any other BaseException
    # included, which would otherwise end the command with its status as if it had succeeded --
    # is reported in one line (the chain kept). Only an interrupt stays an interrupt.
    try:
        spec.loader.exec_module(module)
    except KeyboardInterrupt:
        raise
    except BaseException as err:
        raise ValueError(f"{path.name}: importing the script failed: {_raised(err)}") from err
    if not callable(getattr(module, "scenario", None)):
        raise ValueError(
            f"{path.name}: a scenario script must define scenario() returning the scenario table"
        )
    try:
        table = module.scenario()
    except KeyboardInterrupt:
        raise
    except BaseException as err:
        raise ValueError(f"{path.name}: scenario() failed: {_raised(err)}") from err
    if not isinstance(table, Mapping):
        raise ValueError(f"{path.name}: scenario() must return a dict, got {type(table).__name__}")
    return dict(table)
