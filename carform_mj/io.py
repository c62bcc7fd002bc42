"""Atomic, durable, reproducible file writing; strict reading of ``.npz`` archives; staged folders.

Every output file is written to a temporary file in the destination folder (``.NAME.PID-XXXX.tmp``,
the writer's process id in the name), flushed to disk (``fsync``), and renamed over the target only
once it is complete, then the folder itself is flushed, so an interrupted run never leaves a
half-written file and a previous good file stays in place until the new one is ready. A run
removes the temporary files and staging folders that dead processes left (:func:`remove_stale`).

:class:`StagedFolder` makes a whole output folder change as a unit: the files of a run are written
into a staging folder inside the target and moved into place together by :meth:`StagedFolder.commit`
(with SIGINT, SIGTERM and SIGHUP held back while the few renames run), which also removes the
outputs of an older run that the new one did not produce.

An output folder is the project's own, or it is not written at all: every commit writes a
manifest (:data:`MANIFEST`, ``carform-manifest.json``) listing exactly the entries it put there,
and a later commit removes only what that manifest lists. :func:`ownership` tells a folder of
this project (new, empty, with a manifest, or an older version's run recognised by its files)
from anyone else's, and :func:`check_folder` refuses a foreign one before any work starts; no
file this project did not write is ever removed or overwritten.

:func:`read_npz` reads an archive written by :func:`npz_bytes` without trusting it: any damage (a
truncated or empty file, a member that is not a plain numeric array, a header that promises more
data than the file holds) is a ``ValueError`` naming the file and what is wrong.
"""

from __future__ import annotations

import contextlib
import errno
import io
import json
import math
import os
import re
import shutil
import signal
import tempfile
import threading
import zipfile
from collections.abc import Callable, Iterable, Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

# A fixed timestamp inside .npz archives: numpy's savez stamps each member with the current time,
# which would make two identical rollouts differ byte for byte.
_ZIP_EPOCH = (1980, 1, 1, 0, 0, 0)
STAGE_PREFIX = ".carform-stage-"
"""Name prefix of a staging folder (``.carform-stage-PID-XXXX``) inside an output folder."""
# What tempfile.mkstemp/mkdtemp make of the prefixes below: the writer's pid, then random letters
# of tempfile's alphabet (lower case, digits, underscore). Nothing else is ever taken for ours.
_TMP_NAME = re.compile(r"^\.(?P<target>.+)\.(?P<pid>\d+)-[a-z0-9_]+\.tmp$")
_STAGE_NAME = re.compile(rf"^{re.escape(STAGE_PREFIX)}(?P<pid>\d+)-[a-z0-9_]+$")
OUTPUT_SUFFIXES = (".png", ".mp4", ".gif")
"""Suffixes of the figures and videos a run names after its scenario (``NAME_*.png``, ``NAME.mp4``)."""


# --------------------------------------------------------------------------- writing


def fsync_folder(folder: str | os.PathLike[str]) -> None:
    """Flush a folder's entries (a rename into it) to disk; a no-op where folders cannot be opened."""
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:  # some file systems do not sync folders; the rename itself is still atomic
        pass
    finally:
        os.close(fd)


def _fsync_file(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike[str]) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; flush it and rename it onto ``path`` if the block succeeds.

    The temporary file is removed if the block raises (an interrupt included), so the destination
    is either the old file or the complete new one. An ``OSError`` (a full disk, a read-only folder)
    is re-raised naming ``path``.
    """
    path = Path(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.{os.getpid()}-", suffix=".tmp", dir=path.parent)
    except OSError as err:
        raise _named(err, path) from err
    os.close(fd)
    tmp_path = Path(tmp)
    try:
        os.chmod(tmp_path, 0o644)  # mkstemp creates 0600; outputs are meant to be shared
        try:
            yield tmp_path
            _fsync_file(tmp_path)
            os.replace(tmp_path, path)
        except OSError as err:
            raise _named(err, path) from err
        fsync_folder(path.parent)
    finally:
        if tmp_path.exists():
            tmp_path.unlink()


def _named(err: OSError, path: Path) -> OSError:
    """``err`` with ``path`` as its file name (a write's ENOSPC carries none), same type and errno."""
    if err.filename is not None and Path(err.filename) == path:
        return err
    code = err.errno if err.errno is not None else errno.EIO
    return type(err)(code, err.strerror or str(err), str(path))


def write_bytes(path: str | os.PathLike[str], data: bytes) -> Path:
    """Write ``data`` to ``path`` atomically."""
    with atomic_path(path) as tmp:
        tmp.write_bytes(data)
    return Path(path)


def strict(obj: Any) -> Any:
    """``obj`` with every non-finite float (NaN, ±inf) replaced by ``None``, numpy values as Python ones.

    JSON has no NaN or Infinity; ``null`` is what an undefined value is in every output file.
    """
    if isinstance(obj, float | np.floating):
        value = float(obj)
        return value if math.isfinite(value) else None
    if isinstance(obj, Mapping):
        return {key: strict(value) for key, value in obj.items()}
    if isinstance(obj, list | tuple):
        return [strict(value) for value in obj]
    if isinstance(obj, np.ndarray):
        return strict(obj.tolist())
    if isinstance(obj, np.bool_):
        return bool(obj)
    if isinstance(obj, np.integer):
        return int(obj)
    if isinstance(obj, Path):
        return str(obj)
    return obj


def json_text(obj: Any, *, indent: int | None = 2) -> str:
    """Strict JSON of ``obj`` (:func:`strict`: ``null`` for NaN/inf), keys sorted when indented."""
    return json.dumps(
        strict(obj), indent=indent, sort_keys=indent is not None, allow_nan=False, default=_json_default
    )


def write_json(path: str | os.PathLike[str], obj: Any) -> Path:
    """Write ``obj`` as indented, key-sorted, strict JSON (``null``, never ``NaN``), atomically."""
    return write_bytes(path, (json_text(obj) + "\n").encode())


def _json_default(obj: Any) -> Any:
    raise TypeError(f"cannot serialize {type(obj).__name__} to JSON")


def npz_bytes(arrays: Mapping[str, np.ndarray]) -> bytes:
    """Serialize ``arrays`` as an uncompressed ``.npz`` whose bytes depend only on the arrays.

    Members are written in the given order with a fixed timestamp, so equal inputs give
    bitwise-equal files. ``numpy.load`` reads the result.
    """
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", compression=zipfile.ZIP_STORED) as zf:
        for name, value in arrays.items():
            member = io.BytesIO()
            np.lib.format.write_array(member, np.asanyarray(value), allow_pickle=False)
            info = zipfile.ZipInfo(f"{name}.npy", date_time=_ZIP_EPOCH)
            info.external_attr = 0o644 << 16
            zf.writestr(info, member.getvalue())
    return buf.getvalue()


def write_npz(path: str | os.PathLike[str], arrays: Mapping[str, np.ndarray]) -> Path:
    """Write ``arrays`` to ``path`` as a reproducible ``.npz``, atomically."""
    return write_bytes(path, npz_bytes(arrays))


# --------------------------------------------------------------------------- strict reading

_NPZ_KINDS = "biuf"  # bool, signed and unsigned integers, floats: what a rollout holds
_MAX_MEMBERS = 4096


def read_npz(path: str | os.PathLike[str], *, text: Iterable[str] = ()) -> dict[str, np.ndarray]:
    """Every member of an ``.npz`` archive, checked before it is read.

    A member must be a ``.npy`` array of booleans, integers or floats (``text`` names the members
    that hold a string instead), whose header's shape and dtype account for exactly the bytes the
    archive stores; nothing is unpickled.

    Raises:
        ValueError: starting with the file name and saying what is wrong (a truncated, empty or
            non-zip file, a damaged member, a wrong type) and what to do; ``OSError`` cannot escape
            except as this.
    """
    path = Path(path)
    text = set(text)
    try:
        size = path.stat().st_size
        if size == 0:
            raise _npz_error(path, "is empty (0 bytes; an interrupted copy?)")
        with zipfile.ZipFile(path) as zf:
            infos = zf.infolist()
            if len(infos) > _MAX_MEMBERS:
                raise _npz_error(path, f"holds {len(infos)} members, more than a carform archive has")
            out: dict[str, np.ndarray] = {}
            for info in infos:
                name = info.filename.removesuffix(".npy")
                if not info.filename.endswith(".npy") or not name or name in out:
                    raise _npz_error(path, f"member {info.filename!r} is not a named .npy array")
                if info.file_size > max(size, 1) * 1100:  # no stored member grows past its bytes
                    raise _npz_error(path, f"member {info.filename!r} claims {info.file_size} bytes")
                with zf.open(info) as member:
                    out[name] = _read_member(path, member, info, name in text)
    except _ReadError:
        raise
    except (zipfile.BadZipFile, zipfile.LargeZipFile) as err:
        what = f"is not a complete .npz archive (truncated or not a zip file: {err})"
        raise _npz_error(path, what) from None
    except FileNotFoundError:
        raise _npz_error(path, "does not exist") from None
    except OSError as err:
        raise _npz_error(path, f"cannot be read ({err.strerror or err})") from None
    except MemoryError:
        raise _npz_error(path, "declares arrays larger than the memory") from None
    except Exception as err:  # zlib, struct, EOF, a bad member name: whatever a damaged archive raises
        raise _npz_error(path, f"is damaged ({type(err).__name__}: {err})") from None
    return out


class _ReadError(ValueError):
    """A damaged archive, as reported (distinct from a ``ValueError`` raised inside ``zipfile``)."""


def _npz_error(path: Path, what: str) -> ValueError:
    return _ReadError(f"{path}: {what}; write it again (rerun the command that made it)")


def _read_member(path: Path, member: Any, info: zipfile.ZipInfo, is_text: bool) -> np.ndarray:
    label = f"member {info.filename!r}"
    try:
        version = np.lib.format.read_magic(member)
        if version == (1, 0):
            shape, fortran, dtype = np.lib.format.read_array_header_1_0(member)
        elif version in ((2, 0), (3, 0)):
            shape, fortran, dtype = np.lib.format.read_array_header_2_0(member)
        else:
            raise ValueError(f"unknown .npy version {version}")
    except ValueError as err:
        raise _npz_error(path, f"{label} has no valid .npy header ({err})") from None
    if dtype.hasobject or dtype.fields is not None or dtype.subdtype is not None:
        raise _npz_error(path, f"{label} holds {dtype} values, not plain numbers")
    if is_text:
        if dtype.kind != "U":
            raise _npz_error(path, f"{label} should hold a string, got {dtype}")
    elif dtype.kind not in _NPZ_KINDS:
        raise _npz_error(path, f"{label} holds {dtype} values, not numbers")
    count = math.prod(shape)
    stored = info.file_size - member.tell()  # the bytes after the header
    if any(d < 0 for d in shape) or count * dtype.itemsize != stored:
        what = f"{label} declares shape {shape} of {dtype}, which does not match the {stored} bytes it stores"
        raise _npz_error(path, what)
    data = member.read(stored)  # to the member's end, where zipfile checks its CRC
    if len(data) != stored:
        raise _npz_error(path, f"{label} is truncated ({len(data)} of {stored} bytes)")
    array = np.frombuffer(data, dtype=dtype).copy()
    return array.reshape(shape[::-1]).T if fortran else array.reshape(shape)


# --------------------------------------------------------------------------- stale files, staging


def pid_alive(pid: int) -> bool:
    """Whether process ``pid`` exists (on this machine)."""
    if pid <= 0:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except (PermissionError, OverflowError):
        return pid < 2**31  # exists, owned by someone else; an absurd number does not
    return True


def remove_stale(folder: str | os.PathLike[str]) -> list[Path]:
    """Remove the temporary files (``.NAME.PID-XXXX.tmp``) and staging folders (``.carform-stage-PID-XXXX``)
    that processes no longer running left in ``folder``; return what was removed.

    Only names this project's writers make are candidates (:func:`is_transient`: a process id, then
    the random letters of :mod:`tempfile`), a temporary file only if it is a plain file and a staging
    folder only if it is a real folder (never a symbolic link). Those of a live process (another run
    writing into the same folder) are kept. A temporary file without a process id (written before
    0.3) is not recognised any more: a user's ``.notes.backup.tmp`` has the same form.
    """
    folder = Path(folder)
    removed: list[Path] = []
    if not folder.is_dir():
        return removed
    for entry in folder.iterdir():
        tmp, stage = _TMP_NAME.match(entry.name), _STAGE_NAME.match(entry.name)
        match = tmp or stage
        if match is None or entry.is_symlink():
            continue
        if (tmp and not entry.is_file()) or (stage and not entry.is_dir()):
            continue
        pid = int(match.group("pid"))
        if pid == os.getpid() or pid_alive(pid):
            continue  # in use: this process's own, or another run writing into the same folder
        with contextlib.suppress(OSError):
            if stage:
                shutil.rmtree(entry)
            else:
                entry.unlink()
            removed.append(entry)
    return removed


def is_transient(name: str) -> bool:
    """Whether ``name`` is one of this project's temporary files or staging folders (of any process)."""
    return bool(_TMP_NAME.match(name) or _STAGE_NAME.match(name))


# --------------------------------------------------------------------------- output folders: manifests

MANIFEST = "carform-manifest.json"
"""The file in an output folder that lists the entries this project wrote there (docs/outputs.md)."""
MANIFEST_FORMAT = "carform-mj output folder"
"""``format`` of a manifest: with ``version`` what tells it from a user's file of the same name."""
MANIFEST_VERSION = 1
_MANIFEST_MAX_BYTES = 1 << 20

Legacy = Callable[[Path], "frozenset[str] | None"]
"""Recognises a folder written before manifests existed: the names of the outputs it holds (only
those of the known output naming), or ``None`` when the folder does not hold such a run."""

MISSING, EMPTY, MANIFESTED, LEGACY, FOREIGN = "missing", "empty", "manifest", "legacy", "foreign"


@dataclass(frozen=True)
class Ownership:
    """Whose an output folder is (:func:`ownership`).

    Attributes:
        folder: the folder.
        state: ``"missing"`` (does not exist), ``"empty"`` (holds nothing but this project's
            temporary files and output folders), ``"manifest"`` (holds a valid :data:`MANIFEST`),
            ``"legacy"`` (a run of a version before manifests, recognised by its files) or
            ``"foreign"`` (holds entries of someone else, and no manifest).
        owned: the entries this project wrote there (the manifest's, or the legacy run's), that
            exist as what was written (a plain file or a real folder, not a symbolic link); a
            later run may replace or remove exactly these.
        foreign: every other entry, except the manifest, this project's temporary files and
            output folders of its own (a ``compare/`` inside a run folder); never removed or
            overwritten.
        record: the manifest's content (``None`` without one).
    """

    folder: Path
    state: str
    owned: frozenset[str]
    foreign: tuple[str, ...]
    record: Mapping[str, Any] | None = None

    @property
    def ours(self) -> bool:
        """Whether the folder is this project's to write (missing, empty, a manifest or a legacy run)."""
        return self.state != FOREIGN


def _plain_name(name: object) -> bool:
    """A single entry name a manifest may list: no separator, not ``.``/``..``, nothing transient."""
    return (
        isinstance(name, str)
        and name not in ("", ".", "..", MANIFEST)
        and not any(c in name for c in "/\\\0")
        and len(name.encode("utf-8", "surrogateescape")) <= 255
        and not is_transient(name)
    )


def read_manifest(folder: str | os.PathLike[str]) -> dict[str, Any] | None:
    """The manifest of ``folder``: its content if ``folder`` holds a valid :data:`MANIFEST`, else ``None``.

    Valid means: a plain file (not a symbolic link) of at most 1 MiB of strict JSON, an object with
    this project's ``format`` and ``version``, and ``files`` and ``folders`` lists of plain entry
    names (no path separator, no ``..``). Anything else, a user's own ``carform-manifest.json``
    included, is not a manifest, and the file is then the user's.
    """
    path = Path(folder) / MANIFEST
    try:
        if path.is_symlink() or not path.is_file() or path.stat().st_size > _MANIFEST_MAX_BYTES:
            return None
        record = json.loads(path.read_bytes().decode("utf-8"), parse_constant=_no_constant)
    except (OSError, ValueError, RecursionError):
        return None
    if not isinstance(record, dict) or record.get("format") != MANIFEST_FORMAT:
        return None
    if record.get("version") != MANIFEST_VERSION:
        return None
    for key in ("files", "folders"):
        names = record.get(key)
        if not isinstance(names, list) or not all(_plain_name(n) for n in names):
            return None
    return record


def _no_constant(token: str) -> Any:
    raise ValueError(f"{token} is not JSON")


def _is_file(path: Path) -> bool:
    return path.is_file() and not path.is_symlink()


def _is_folder(path: Path) -> bool:
    return path.is_dir() and not path.is_symlink()


def recognised(folder: str | os.PathLike[str], legacy: Legacy | None = None) -> bool:
    """Whether ``folder`` is a real folder holding a manifest, or a run that ``legacy`` recognises."""
    folder = Path(folder)
    if not _is_folder(folder):
        return False
    return read_manifest(folder) is not None or (legacy is not None and legacy(folder) is not None)


def ownership(folder: str | os.PathLike[str], legacy: Legacy | None = None) -> Ownership:
    """Whose ``folder`` is: this project's (missing, empty, with a manifest, an older version's run
    that ``legacy`` recognises) or someone else's (see :class:`Ownership`).

    Raises:
        ValueError: ``folder`` exists and is not a folder, or cannot be listed.
    """
    folder = Path(folder)
    if not os.path.lexists(folder):
        return Ownership(folder, MISSING, frozenset(), ())
    if not folder.is_dir():
        raise ValueError(f"{folder} exists and is not a folder")
    try:
        entries = {e.name: e for e in folder.iterdir() if not is_transient(e.name)}
    except OSError as err:
        raise ValueError(f"{folder}: cannot be listed ({err.strerror or err})") from None
    record = read_manifest(folder)
    if record is not None:
        state = MANIFESTED
        listed = [(n, _is_file) for n in record["files"]] + [(n, _is_folder) for n in record["folders"]]
    else:
        names = legacy(folder) if legacy is not None else None
        state = LEGACY if names is not None else EMPTY
        listed = [(n, lambda p: _is_file(p) or _is_folder(p)) for n in (names or ())]
    owned = frozenset(n for n, kind in listed if n in entries and kind(entries[n]))
    foreign = tuple(
        sorted(
            n
            for n, entry in entries.items()
            if n not in owned
            and not (state == MANIFESTED and n == MANIFEST)
            and not (_is_folder(entry) and recognised(entry, legacy))
        )
    )
    if state == EMPTY and foreign:
        state = FOREIGN
    return Ownership(folder, state, owned, foreign, record)


def check_folder(
    folder: str | os.PathLike[str],
    writes: Callable[[str], bool],
    *,
    legacy: Legacy | None = None,
    force: bool = False,
    option: str = "--out",
    accepts: Callable[[Mapping[str, Any]], bool] | None = None,
    command: str = "this command",
) -> Ownership:
    """Refuse, before any work starts, to write into a folder that is not this project's.

    Args:
        folder: the output folder.
        writes: whether the work may write an entry of that name into ``folder`` (the manifest
            always counts as written).
        legacy: recognises a run of a version before manifests (:data:`Legacy`).
        force: write into a foreign folder all the same, beside its entries (none is removed or
            overwritten).
        option: the option that named ``folder``, for the messages.
        accepts: whether the work may write into a folder of this manifest's record (a run never
            into a sweep's folder, a sweep only into a sweep's: their outputs are of other kinds,
            and one would remove or overwrite the other's); ``None`` accepts every manifest.
        command: what the work is (``carform sweep``), for the messages.

    Returns:
        The folder's :class:`Ownership`.

    Raises:
        ValueError: one line naming the folder: it is foreign (and not ``force``), or it holds an
            entry that is not this project's under a name the work writes (forced or not: that
            would overwrite it), or its manifest is one that ``accepts`` refuses (forced or not),
            or it is not a folder.
    """
    folder = Path(folder)
    try:
        claim = ownership(folder, legacy)
    except ValueError as err:
        raise ValueError(f"{option}: {err}; choose another {option}") from None
    if claim.record is not None and accepts is not None and not accepts(claim.record):
        by = claim.record.get("written_by")
        by = by if isinstance(by, str) and by.isprintable() and len(by) <= 80 else "another command"
        raise ValueError(
            f"{option}: {folder} holds the outputs of {by} (its {MANIFEST}), which {command} does not "
            f"write into; choose another {option} (not even --force mixes the two)"
        )
    if claim.state == FOREIGN and not force:
        shown = ", ".join(claim.foreign[:3]) + (", ..." if len(claim.foreign) > 3 else "")
        raise ValueError(
            f"{option}: {folder} is not a carform output folder (it holds {len(claim.foreign)} "
            f"{'entry' if len(claim.foreign) == 1 else 'entries'} of someone else: {shown}); choose a "
            f"new or empty {option}, or pass --force to write beside them (nothing of theirs is removed "
            "or overwritten)"
        )
    clash = [n for n in claim.foreign if n == MANIFEST or writes(n)]
    if clash:
        raise ValueError(
            f"{option}: {folder / clash[0]} was not written by carform and this run writes that name; "
            f"move it away or choose another {option} (not even --force overwrites it)"
        )
    return claim


def manifest_record(files: Iterable[str], folders: Iterable[str] = (), **record: Any) -> dict[str, Any]:
    """A manifest's content: ``record`` (what wrote the folder: command, scenario, run id) with the
    ``files`` and ``folders`` it wrote, sorted."""
    return {
        **record,
        "format": MANIFEST_FORMAT,
        "version": MANIFEST_VERSION,
        "files": sorted(set(files)),
        "folders": sorted(set(folders)),
    }


def write_manifest(folder: str | os.PathLike[str], record: Mapping[str, Any]) -> Path:
    """Write ``record`` (:func:`manifest_record`) as ``folder``'s :data:`MANIFEST`, atomically."""
    return write_json(Path(folder) / MANIFEST, record)


def _entries(folder: Path) -> list[Path]:
    return sorted(e for e in folder.iterdir() if e.name != MANIFEST and not is_transient(e.name))


def _clash(src: Path, dest: Path, legacy: Legacy | None) -> Path | None:
    """The first entry under ``dest`` that is not this project's and that merging ``src`` would replace."""
    claim = ownership(dest, legacy)
    for entry in _entries(src):
        target = dest / entry.name
        if (
            entry.is_dir()
            and _is_folder(target)
            and (entry.name in claim.owned or recognised(target, legacy))
        ):
            found = _clash(entry, target, legacy)
            if found is not None:
                return found
        elif os.path.lexists(target) and entry.name not in claim.owned:
            return target
    return None


def _merge(
    src: Path, dest: Path, record: Mapping[str, Any], legacy: Legacy | None, removed: list[Path]
) -> None:
    """Move the entries of ``src`` into ``dest``, then write its manifest (:meth:`StagedFolder.commit`)."""
    claim = ownership(dest, legacy)
    entries = _entries(src)
    files = [e.name for e in entries if not e.is_dir()]
    folders = [e.name for e in entries if e.is_dir()]
    final = manifest_record(
        files, folders, **{k: v for k, v in record.items() if k not in ("files", "folders")}
    )
    # First a manifest listing the older run's entries and the new ones: a kill between the renames
    # below leaves nothing of this project's unlisted.
    old_files = [n for n in claim.owned if _is_file(dest / n)]
    old_folders = [n for n in claim.owned if _is_folder(dest / n)]
    dest.mkdir(parents=True, exist_ok=True)
    write_manifest(
        dest, {**final, "files": sorted({*files, *old_files}), "folders": sorted({*folders, *old_folders})}
    )
    for entry in entries:
        target = dest / entry.name
        if entry.is_dir() and _is_folder(target):
            sub = read_manifest(entry) or {}
            _merge(entry, target, sub, legacy, removed)
            shutil.rmtree(entry, ignore_errors=True)
        else:
            os.replace(entry, target)
    for name in sorted(claim.owned - {*files, *folders}):
        _retire(dest / name, legacy, removed)
    write_manifest(dest, final)
    fsync_folder(dest)


def _retire(path: Path, legacy: Legacy | None, removed: list[Path]) -> None:
    """Remove an older run's ``path``: a plain file, or of an output folder exactly what it owns."""
    if _is_file(path):
        with contextlib.suppress(OSError):
            path.unlink()
            removed.append(path)
        return
    if not _is_folder(path):
        return
    try:
        claim = ownership(path, legacy)
    except ValueError:
        return
    if claim.state not in (MANIFESTED, LEGACY):
        return  # not (any more) an output folder: leave it as it is
    for name in sorted(claim.owned):
        _retire(path / name, legacy, removed)
    if claim.state == MANIFESTED:
        with contextlib.suppress(OSError):
            (path / MANIFEST).unlink()
    with contextlib.suppress(OSError):
        path.rmdir()  # only if nothing else (a user's file) is left in it


@contextlib.contextmanager
def listing(
    folder: str | os.PathLike[str],
    names: Iterable[str],
    record: Mapping[str, Any],
    *,
    legacy: Legacy | None = None,
    folders: Iterable[str] = (),
) -> Iterator[None]:
    """List ``names`` in ``folder``'s manifest around a block that writes them there in place (not
    staged: ``carform render``, a sweep), so that the run that later replaces the folder removes them.

    Before the block the manifest lists what it listed (or, in a folder without one, what
    ``legacy`` recognises), ``names`` and the sub-``folders`` the block writes (a sweep's
    ``parts/``); after it, whether the block succeeded or not, only those of ``names`` that are
    then plain files and those of ``folders`` that are then real folders. A folder without a
    manifest gets one with ``record`` (none, and a folder this made is removed again, if the block
    wrote nothing); one with a manifest keeps its own record. The caller checks first that
    ``folder`` is ours (:func:`check_folder` with ``names`` and ``folders``).
    """
    folder = Path(folder)
    claim = ownership(folder, legacy)
    base = {k: v for k, v in (claim.record or record).items() if k not in ("files", "folders")}
    owned_folders = {n for n in claim.owned if _is_folder(folder / n)}
    files = set(claim.owned) - owned_folders
    names, subfolders = set(names), set(folders)
    write_manifest(folder, manifest_record(files | names, owned_folders | subfolders, **base))

    def final() -> None:
        written = {n for n in names if _is_file(folder / n)}
        made = {n for n in subfolders if _is_folder(folder / n)}
        if claim.record is None and not (files | owned_folders | written | made):  # nothing of ours
            (folder / MANIFEST).unlink()
            if claim.state == MISSING:
                with contextlib.suppress(OSError):
                    folder.rmdir()
            return
        write_manifest(folder, manifest_record(files | written, owned_folders | made, **base))

    try:
        yield
    except BaseException:
        with contextlib.suppress(OSError):
            final()
        raise
    final()


@contextlib.contextmanager
def signals_held() -> Iterator[None]:
    """Hold SIGINT, SIGTERM and SIGHUP back for the block (delivered after it), in the main thread."""
    held = {signal.SIGINT, signal.SIGTERM, getattr(signal, "SIGHUP", signal.SIGTERM)}
    if threading.current_thread() is not threading.main_thread() or not hasattr(signal, "pthread_sigmask"):
        yield
        return
    previous = signal.pthread_sigmask(signal.SIG_BLOCK, held)
    try:
        yield
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, previous)


class StagedFolder:
    """An output folder that changes as a unit: write into :attr:`path`, then :meth:`commit` or discard.

    The staging folder lies inside ``target`` (one file system, so every move is a rename); its
    name carries this process's id, so that :func:`remove_stale` of a later run removes it if the
    run was killed. Creating it is also the check that ``target`` is writable.

    Args:
        target: the output folder (created if missing).

    Raises:
        OSError: naming ``target`` if it cannot be created or written.
    """

    def __init__(self, target: str | os.PathLike[str]) -> None:
        self.target = Path(target)
        # The folders this creates, removed again by discard() if they stay empty: a run refused
        # after this point (a bad value the backend finds) leaves no empty output folder behind.
        self._created = [p for p in (self.target, *self.target.parents) if not p.exists()]
        try:
            self.target.mkdir(parents=True, exist_ok=True)
            self.path = Path(tempfile.mkdtemp(prefix=f"{STAGE_PREFIX}{os.getpid()}-", dir=self.target))
        except OSError as err:
            raise _named(err, self.target) from err
        self.removed: list[Path] = []

    def final(self, path: str | os.PathLike[str]) -> Path:
        """Where a file written under :attr:`path` lands after :meth:`commit`."""
        return self.target / Path(path).relative_to(self.path)

    def commit(self, record: Mapping[str, Any] | None = None, *, legacy: Legacy | None = None) -> list[Path]:
        """Move every staged entry into the target, remove the older run's outputs, drop the staging folder.

        The target's :data:`MANIFEST` then lists exactly the entries committed (with ``record``:
        what wrote them). The older run's outputs are the entries its manifest lists (or, in a
        folder of a version before manifests, those ``legacy`` names); those the new run did not
        write are removed, so that no figure, video or summary of another run stays beside the new
        rollout. Nothing else in the target is touched. A staged folder (``kinematic/`` of a
        comparison) is merged the same way into the target's folder of that name, by its own
        manifest. SIGINT, SIGTERM and SIGHUP wait until the moves are done.

        Returns:
            The final paths of the committed entries (sorted); :attr:`removed` lists what was removed.

        Raises:
            ValueError: an entry of the target that is not this project's has the name of a staged
                one (made while the run went on; :func:`check_folder` refused it before); nothing
                was moved.
        """
        entries = _entries(self.path)
        clash = _clash(self.path, self.target, legacy)  # nothing moves unless every name is free or ours
        if clash is not None:
            raise ValueError(
                f"{clash} was not written by carform and this run writes that name (made while the run "
                "went on); move it away and run again"
            )
        with signals_held():
            _merge(self.path, self.target, dict(record or {}), legacy, self.removed)
            shutil.rmtree(self.path, ignore_errors=True)
        return [self.target / e.name for e in entries]

    def discard(self) -> None:
        """Remove the staging folder and everything in it; the target keeps what it held (a target
        this created, and left empty, is removed)."""
        shutil.rmtree(self.path, ignore_errors=True)
        for folder in self._created:
            try:
                folder.rmdir()
            except OSError:  # not empty (another writer), or gone: leave it
                break

    def __enter__(self) -> StagedFolder:
        return self

    def __exit__(self, *exc: object) -> None:
        if self.path.exists():
            self.discard()
