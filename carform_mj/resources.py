"""Where the shipped data lives: the MJCF models and the scenarios.

In the source tree they are the top-level folders ``models/`` and ``scenarios/`` (the project's
declared shape). ``pyproject.toml`` maps them onto the packages ``carform_mj.models`` and
``carform_mj.scenarios``, so that a wheel carries them inside ``carform_mj/`` and an editable
install finds them in the checkout: one copy in git, found the same way wherever the package is.
Both folders are found through :mod:`importlib.resources`; they must be real folders on disk
(MuJoCo opens the model files by path, so a zipped install is not supported).
"""

from __future__ import annotations

from importlib import resources
from pathlib import Path


def _folder(package: str) -> Path:
    try:
        path = Path(str(resources.files(package)))
    except ModuleNotFoundError:
        # A source tree on sys.path without an install (``python -m`` in an unpacked sdist or a
        # clone): the data is the top-level folder beside the package, as in git.
        path = Path(__file__).resolve().parent.parent / package.rpartition(".")[2]
    if not path.is_dir():  # a zip import: MuJoCo's XML parser needs files on disk
        raise RuntimeError(f"{package}: the shipped data must be installed as files, found {path}")
    return path


MODELS_DIR = _folder("carform_mj.models")
"""The MJCF models: robot files, scenes, the arena, their README (``models/`` in the source tree)."""

SCENARIOS_DIR = _folder("carform_mj.scenarios")
"""The shipped scenarios, TOML files and scenario scripts (``scenarios/`` in the source tree)."""

SWEEPS_DIR = SCENARIOS_DIR / "sweeps"
"""The shipped sweep specs (``scenarios/sweeps/``)."""
