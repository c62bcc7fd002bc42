"""One numba cache stamp over every file of :mod:`carform_mj.kernels`.

numba stamps a cached kernel with its own source file only: a cached kernel that calls a kernel of
another file keeps that callee's old machine code (numba compiles callees into their caller) after
the other file changes. So every kernel of this package is stamped with one hash of every ``.py``
file of the package instead (:class:`PackageLocator`, :func:`package_stamp`): an edit to any of
them recompiles every kernel of the package on its next call, and nothing stale ever runs.

The locator is registered the documented way, prepended to numba's list of locators
(``numba.core.caching.CacheImpl._locator_classes``, ``_CacheImpl`` in older numba); it answers only
for this package's files and keeps numba's choice of cache folder (``NUMBA_CACHE_DIR``, else
``__pycache__`` beside the files, else the user's cache folder), so only the stamp differs. numba
writes the stamp into each kernel's index (``.nbi``) and reads an index with another stamp as
empty: the kernel compiles anew and its index and data are overwritten (no files pile up).

The kernels are decorated ``@numba.njit(cache=CACHE)``. Where the locator cannot be used (numba's
internals moved, a ``NUMBA_CACHE_LOCATOR_CLASSES`` override, no writable cache folder, sources not
on disk), :data:`CACHE` is False: the kernels compile at every start, never from a stale cache.

The stamp is computed once per process, at the package's first import: a file edited while a
process runs is not that process's code, so its caches keep the stamp of the sources it imported.
"""

from __future__ import annotations

import hashlib
import os
from pathlib import Path

PACKAGE = Path(__file__).resolve().parent
"""The folder whose ``.py`` files share one stamp (this package, wherever it is imported from)."""

_stamp: str | None = None


def source_files() -> list[Path]:
    """Every ``.py`` file of the package, in a fixed order."""
    return sorted(PACKAGE.rglob("*.py"))


def package_stamp() -> str:
    """The sha256 of every file of the package (its path in the package and its bytes), computed at
    the first call of the process and kept."""
    global _stamp
    if _stamp is None:
        digest = hashlib.sha256()
        for path in source_files():
            data = path.read_bytes()
            digest.update(path.relative_to(PACKAGE).as_posix().encode() + b"\0")
            digest.update(len(data).to_bytes(8, "little") + data)
        _stamp = digest.hexdigest()
    return _stamp


def in_package(py_file: str) -> bool:
    """Whether the source file ``py_file`` is one of this package's."""
    try:
        return Path(os.path.realpath(py_file)).is_relative_to(PACKAGE)
    except (OSError, ValueError):
        return False


try:
    from numba.core import caching as _caching
    from numba.core import config as _config

    _IMPL = getattr(_caching, "CacheImpl", None) or _caching._CacheImpl
    _BASES = (_caching.UserProvidedCacheLocator, _caching.InTreeCacheLocator, _caching.UserWideCacheLocator)

    class PackageLocator(_caching._CacheLocator):
        """numba's own locator for a kernel of this package (the first of numba's file-backed
        locators that accepts it, in numba's order), with :func:`package_stamp` as its stamp."""

        def __init__(self, base: _caching._CacheLocator) -> None:
            self._base = base

        def ensure_cache_path(self) -> None:
            self._base.ensure_cache_path()

        def get_cache_path(self) -> str:
            return self._base.get_cache_path()

        def get_source_stamp(self) -> str:
            return package_stamp()

        def get_disambiguator(self) -> str:
            return self._base.get_disambiguator()

        @classmethod
        def from_function(cls, py_func, py_file):  # numba's signature: a locator, or None
            if not in_package(py_file):
                return None  # not a kernel of this package: numba's own locators take it
            for base in _BASES:
                found = base.from_function(py_func, py_file)
                if found is not None:
                    return cls(found)
            return None  # nor would numba's own (numba then raises; CACHE is False where it would)

except (ImportError, AttributeError):  # numba's caching internals moved: no cache
    _IMPL = _config = None
    PackageLocator = None


def _probe() -> bool:
    """Register :class:`PackageLocator` and say whether numba will stamp this package's kernels with
    :func:`package_stamp`: the locator comes before numba's own and numba reads the registered list,
    the sources hash, and a cache folder is writable (tried on this file)."""
    if PackageLocator is None or getattr(_config, "CACHE_LOCATOR_CLASSES", ""):
        return False  # the override replaces the registered list, whose first entry is this locator
    try:
        classes = _IMPL._locator_classes
        if PackageLocator not in classes:
            classes.insert(0, PackageLocator)
        if any(c.__module__ == _caching.__name__ for c in classes[: classes.index(PackageLocator)]):
            return False  # one of numba's own locators would answer first
        package_stamp()
        return PackageLocator.from_function(_probe, __file__) is not None
    except (OSError, AttributeError, TypeError):
        return False


CACHE = _probe()
"""The ``cache`` argument of every kernel's ``numba.njit``: True where the package stamp is in use,
else False (no cache rather than a stale one)."""
