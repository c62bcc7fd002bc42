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
from collections.abc import Iterable, Iterator, Mapping
from pathlib import Path
from typing import Any

import numpy as np

# A fixed timestamp inside .npz archives: numpy's savez stamps each member with the current time,
# which would make two identical rollouts differ byte for byte.
_ZIP_EPOCH = (1980, 1, 1, 0, 0, 0)
STAGE_PREFIX = ".carform-stage-"
"""Name prefix of a staging folder (``.carform-stage-PID-XXXX``) inside an output folder."""
_TMP_NAME = re.compile(r"^\.(?P<target>.+)\.(?:(?P<pid>\d+)-)?[A-Za-z0-9_]+\.tmp$")
_STAGE_NAME = re.compile(rf"^{re.escape(STAGE_PREFIX)}(?P<pid>\d+)-[A-Za-z0-9_]+$")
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
    """Remove the temporary files (``.NAME.PID-XXXX.tmp``) and staging folders (``.carform-stage-PID-*``)
    that processes no longer running left in ``folder``; return what was removed.

    A temporary file without a process id (written before 0.3) counts as stale. Those of a live
    process (another run writing into the same folder) are kept.
    """
    folder = Path(folder)
    removed: list[Path] = []
    if not folder.is_dir():
        return removed
    for entry in folder.iterdir():
        tmp, stage = _TMP_NAME.match(entry.name), _STAGE_NAME.match(entry.name)
        match = tmp or stage
        if match is None or (tmp and not entry.is_file()) or (stage and not entry.is_dir()):
            continue
        pid = match.group("pid")
        if pid is not None and (int(pid) == os.getpid() or pid_alive(int(pid))):
            continue  # in use: this process's own, or another run writing into the same folder
        with contextlib.suppress(OSError):
            if stage:
                shutil.rmtree(entry)
            else:
                entry.unlink()
            removed.append(entry)
    return removed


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

    def commit(self, stale_prefixes: Iterable[str] = (), stale_files: Iterable[str] = ()) -> list[Path]:
        """Move every staged entry into the target, remove older outputs, drop the staging folder.

        Older outputs are the target's files ending in :data:`OUTPUT_SUFFIXES` whose names start with
        one of ``stale_prefixes`` (the scenario names of the new and of the older run) that the
        new run did not write, and the files named in ``stale_files`` it did not write; they are
        removed so that no figure, video or summary of another run stays beside the new rollout.
        A staged folder (``kinematic/`` of a comparison) replaces the target's folder of that name
        as a whole. SIGINT, SIGTERM and SIGHUP wait until the moves
        are done.

        Returns:
            The final paths of the committed entries (sorted); :attr:`removed` lists what was removed.
        """
        entries = sorted(self.path.iterdir())
        names = {e.name for e in entries}
        prefixes = tuple(p for p in stale_prefixes if p)
        exact = set(stale_files)
        committed = []
        with signals_held():
            for entry in entries:
                dest = self.target / entry.name
                if entry.is_dir() and dest.is_dir():
                    old = self.path / f".replaced-{entry.name}"
                    os.replace(dest, old)
                    os.replace(entry, dest)
                else:
                    os.replace(entry, dest)
                committed.append(dest)
            for old in sorted(self.target.iterdir()):
                ours = (old.suffix in OUTPUT_SUFFIXES and old.name.startswith(prefixes)) or old.name in exact
                if ours and old.name not in names and old.is_file():
                    with contextlib.suppress(OSError):
                        old.unlink()
                        self.removed.append(old)
            fsync_folder(self.target)
            shutil.rmtree(self.path, ignore_errors=True)
        return committed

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
