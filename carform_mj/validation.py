"""Small helpers that validate TOML tables and arguments and name the offending key in every error.

Every scenario section is parsed by the module that owns the concept (``graph``, ``trajectory``,
``scenario``) with these helpers, so that an error always reads
``"<where>.<key>: <what is wrong>; <how to fix it>"`` and is raised as a ``ValueError``. The
argument validators of the plotting and rendering functions (:func:`check_positive`,
:func:`check_file_stem`) start their messages with the argument's name in the same way.
"""

from __future__ import annotations

import difflib
import json
import math
import re
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from fractions import Fraction
from pathlib import Path
from typing import Any

import numpy as np


@dataclass(frozen=True)
class Key:
    """One scenario key as docs/scenario-reference.md states it, kept beside the validator that reads it.

    Each table's validator draws its accepted keys from a mapping ``{key: Key}`` next to it (e.g.
    :data:`carform_mj.vehicle.KEY_DOCS`); ``docs/make_reference.py`` renders them, and
    ``tests/test_reference_docs.py`` checks the bounds and defaults against the validator.

    Attributes:
        type: the TOML type as the reference shows it (``float``, ``int``, ``string``, ``[x, y]``).
        unit: SI unit (``m``, ``rad/s``; ``""`` for none).
        meaning: one line.
        default: what holds when the key is absent, as shown; ``None``: the table dataclass's
            field of that name (``required`` when ``required``).
        required: the key must be given.
        low, high: the accepted range (of ``|value|`` with ``magnitude``); ``None``: unbounded.
        open_low, open_high: the bound itself is refused (``>`` / ``<`` rather than ``≥`` / ``≤``).
        magnitude: the bounds apply to ``|value|`` (each entry of an array).
        nonzero: 0 is refused.
        choices: the accepted strings.
        note: the rest of the range, in words (``a multiple of sim.dt``).
    """

    type: str
    unit: str
    meaning: str
    default: str | None = None
    required: bool = False
    low: float | None = None
    high: float | None = None
    open_low: bool = False
    open_high: bool = False
    magnitude: bool = False
    nonzero: bool = False
    choices: tuple[str, ...] = ()
    note: str = ""


def key_error(where: str, key: str, message: str) -> ValueError:
    """Build the ``ValueError`` for a bad value of ``where.key``."""
    name = f"{where}.{key}" if where else key
    return ValueError(f"{name}: {message}")


def check_keys(table: Mapping[str, Any], allowed: Iterable[str], where: str) -> None:
    """Reject keys of ``table`` that are not in ``allowed``, suggesting the closest known key.

    Args:
        table: the parsed TOML table.
        allowed: the keys this table may hold.
        where: dotted path of the table in the file (``"vehicle"``, ``"robots[2]"``), for messages.

    Raises:
        ValueError: naming the first unknown key and listing the accepted ones.
    """
    if not isinstance(table, Mapping):
        raise ValueError(f"{where or 'scenario'}: expected a table, got {type(table).__name__}")
    allowed = list(allowed)
    for key in table:
        if not isinstance(key, str):
            raise ValueError(f"{where or 'scenario'}: keys must be strings, got {key!r}")
        if key not in allowed:
            close = difflib.get_close_matches(key, allowed, n=1)
            hint = f"did you mean '{close[0]}'? " if close else ""
            # A key that is not a bare TOML key (empty, spaces, newlines) is shown quoted, as TOML
            # writes it, so that the message stays one readable line.
            shown = key if re.fullmatch(r"[A-Za-z0-9_-]+", key) else json.dumps(key, ensure_ascii=False)
            raise key_error(where, shown, f"unknown key; {hint}accepted keys: {', '.join(sorted(allowed))}")


def get_float(
    table: Mapping[str, Any],
    key: str,
    where: str,
    default: float | None = None,
    *,
    required: bool = False,
    positive: bool = False,
    nonnegative: bool = False,
    nonzero: bool = False,
    maximum: float | None = None,
    unit: str = "",
) -> float | None:
    """Read a finite real number (TOML int or float) from ``table[key]``.

    Returns ``default`` when the key is absent and not ``required``.
    """
    if key not in table:
        if required:
            raise key_error(where, key, f"missing; give a number{f' in {unit}' if unit else ''}")
        return default
    value = table[key]
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise key_error(where, key, f"expected a number, got {type(value).__name__} {value!r}")
    try:
        value = float(value)
    except OverflowError:  # a Python int beyond float range (a TOML int is only 64-bit)
        raise key_error(where, key, f"must be finite, got an integer of {value.bit_length()} bits") from None
    if not math.isfinite(value):
        raise key_error(where, key, f"must be finite, got {value!r}")
    if positive and value <= 0:
        raise key_error(where, key, f"must be > 0, got {value!r}")
    if nonnegative and value < 0:
        raise key_error(where, key, f"must be >= 0, got {value!r}")
    if nonzero and value == 0:
        raise key_error(where, key, "must be non-zero")
    if maximum is not None and value > maximum:
        raise key_error(where, key, f"must be <= {maximum!r}, got {value!r}")
    return value


def get_int(
    table: Mapping[str, Any],
    key: str,
    where: str,
    default: int | None = None,
    *,
    required: bool = False,
    minimum: int | None = None,
    maximum: int | None = None,
) -> int | None:
    """Read an integer from ``table[key]`` (bool is rejected), within [minimum, maximum]."""
    if key not in table:
        if required:
            raise key_error(where, key, "missing; give an integer")
        return default
    value = table[key]
    if isinstance(value, bool) or not isinstance(value, int):
        raise key_error(where, key, f"expected an integer, got {type(value).__name__} {value!r}")
    if minimum is not None and value < minimum:
        raise key_error(where, key, f"must be >= {minimum}, got {value}")
    if maximum is not None and value > maximum:
        raise key_error(where, key, f"must be <= {maximum}, got {value}")
    return value


def get_str(
    table: Mapping[str, Any],
    key: str,
    where: str,
    default: str | None = None,
    *,
    required: bool = False,
    choices: Iterable[str] | None = None,
) -> str | None:
    """Read a string from ``table[key]``, optionally one of ``choices``."""
    if key not in table:
        if required:
            hint = f" (one of {', '.join(repr(c) for c in choices)})" if choices is not None else ""
            raise key_error(where, key, f"missing; give a string{hint}")
        return default
    value = table[key]
    if not isinstance(value, str):
        raise key_error(where, key, f"expected a string, got {type(value).__name__} {value!r}")
    if choices is not None:
        choices = list(choices)
        if value not in choices:
            close = difflib.get_close_matches(value, choices, n=1)
            hint = f"did you mean {close[0]!r}? " if close else ""
            raise key_error(
                where, key, f"{value!r} is not known; {hint}use one of {', '.join(map(repr, choices))}"
            )
    return value


def get_bool(table: Mapping[str, Any], key: str, where: str, default: bool) -> bool:
    """Read a TOML boolean from ``table[key]``."""
    if key not in table:
        return default
    value = table[key]
    if not isinstance(value, bool):
        raise key_error(where, key, f"expected true or false, got {value!r}")
    return value


def get_array(
    table: Mapping[str, Any],
    key: str,
    where: str,
    shape: tuple[int | None, ...],
    default: Any = None,
    *,
    required: bool = False,
    what: str = "",
) -> np.ndarray | None:
    """Read a (nested) list of finite numbers from ``table[key]`` as a float64 array.

    Args:
        shape: expected shape; ``None`` entries accept any length (e.g. ``(None, 2)`` for a list of
            points).
        what: a short description of one row for messages, e.g. ``"[x, y]"``.
    """
    if key not in table:
        if required:
            raise key_error(where, key, f"missing; give {_shape_text(shape, what)}")
        return default
    return as_array(table[key], f"{where}.{key}" if where else key, shape, what=what)


def as_array(value: Any, name: str, shape: tuple[int | None, ...], *, what: str = "") -> np.ndarray:
    """Convert ``value`` to a finite float64 array of the given shape or raise a named ``ValueError``."""
    expected = _shape_text(shape, what)
    if not _is_numeric_tree(value):
        raise ValueError(f"{name}: expected {expected} of numbers, got {safe_repr(value)}")
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError, OverflowError):
        raise ValueError(f"{name}: expected {expected} (rows of equal length, within float range)") from None
    if arr.ndim != len(shape) or any(s is not None and s != a for s, a in zip(shape, arr.shape, strict=True)):
        raise ValueError(f"{name}: expected {expected}, got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name}: every entry must be finite")
    return arr


def _is_numeric_tree(value: Any) -> bool:
    """Whether ``value`` is a number or (nested) lists of numbers; iterative, so that no nesting
    depth (nor a list that holds itself) raises a ``RecursionError``."""
    stack = [(value, 0)]
    while stack:
        node, depth = stack.pop()
        if isinstance(node, bool):
            return False
        if isinstance(node, int | float):
            continue
        if not isinstance(node, list | tuple) or depth >= MAX_DEPTH:
            return False
        stack.extend((v, depth + 1) for v in node)
    return True


def safe_repr(value: Any) -> str:
    """``repr(value)``, or a short stand-in where the value nests too deeply to be shown."""
    try:
        return repr(value)
    except RecursionError:
        return f"a {type(value).__name__} nested too deeply to show"


MAX_DEPTH = 32
"""Levels of nested tables and lists a scenario, a sweep spec or a ``--set`` value may have. A scenario
nests four (``robots`` → a robot's table → ``pose`` → a number), a sweep spec a few more; far deeper
input is a mistake or an attack, refused with a message instead of Python's ``RecursionError``."""


# Physical plausibility limits (docs/scenarios.md, "Limits"), checked by scenario.from_table before a
# run, never lifted by --force: far beyond every experiment this testbed is for, and well inside
# where float64 keeps the geometry exact to micrometres and the metrics' squared distances finite.
MAX_POSITION = 1e5
"""[m] the world: |x|, |y| of every initial pose, formation shape and trajectory point (100 km)."""
MAX_HEADING = 1e3
"""[rad] |θ| of an initial pose (about 160 turns; beyond, the heading loses its precision)."""
MAX_LENGTH = 100.0
"""[m] the longest ``l1``, ``l3``, ``|e|`` and ``wheel_radius`` of a vehicle (the shortest is
:data:`carform_mj.vehicle.MIN_LENGTH`)."""
MAX_SPEED = 1e3
"""[m/s] the fastest ``max_speed``, trajectory speed and open-loop input speed (3600 km/h)."""
MAX_DURATION = 1e6
"""[s] the longest ``duration`` (11.6 days simulated)."""


def check_nesting(value: Any, where: str = "", limit: int = MAX_DEPTH) -> None:
    """Refuse tables and lists nested more than ``limit`` levels deep (a structure that holds itself
    included), naming where: checked without recursion, before anything walks the value.

    Raises:
        ValueError: ``"<where>.<key>: nested more than 32 levels deep; ..."``.
    """
    stack: list[tuple[Any, int, str]] = [(value, 0, where)]
    while stack:
        node, depth, path = stack.pop()
        if isinstance(node, Mapping):
            children = [(v, _child(path, k, depth)) for k, v in node.items()]
        elif isinstance(node, list | tuple):
            children = [(v, path if depth >= 3 else f"{path}[{i + 1}]") for i, v in enumerate(node)]
        else:
            continue
        if depth >= limit and children:
            raise ValueError(
                f"{path or 'scenario'}: nested more than {limit} levels deep (tables and lists within "
                "each other); a scenario value nests a few levels at most (a list of [x, y] rows): "
                "remove the extra levels"
            )
        stack.extend((v, depth + 1, p) for v, p in children)


def _child(path: str, key: Any, depth: int) -> str:
    """The dotted path of ``path``'s entry ``key`` in messages (its first three levels: deeper ones
    would only repeat brackets)."""
    if depth >= 3:
        return path
    shown = key if isinstance(key, str) and re.fullmatch(r"[A-Za-z0-9_-]+", key) else json.dumps(str(key))
    return f"{path}.{shown}" if path else shown


def toml_text(text: str, name: str) -> dict[str, Any]:
    """Parse TOML ``text`` (the file ``name``), any failure -- bad syntax, nesting too deep for the
    parser -- as one ``ValueError`` naming the file; the table's nesting is checked too
    (:func:`check_nesting`)."""
    import tomllib

    try:
        table = tomllib.loads(text)
    except tomllib.TOMLDecodeError as err:
        raise ValueError(f"{name}: not valid TOML: {err}") from None
    except RecursionError:
        raise ValueError(
            f"{name}: not valid TOML: tables or lists nested too deeply to read (a scenario nests a "
            f"few levels, more than {MAX_DEPTH} are refused); remove the extra levels"
        ) from None
    check_nesting(table, "")
    return table


def read_text(path: Path, what: str = "file", shown: str | None = None) -> str:
    """The UTF-8 text of ``path``; a file that is not UTF-8 is a ``ValueError`` naming it (as
    ``shown``, default the path)."""
    data = path.read_bytes()
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError as err:
        raise ValueError(
            f"{shown or path}: not UTF-8 text (byte 0x{data[err.start]:02x} at offset {err.start}); a "
            f"{what} is UTF-8 text: save it as UTF-8"
        ) from None


MAX_NAME_CHARS = 100
"""The longest ``name`` of a scenario or sweep: it names the output folder, and its files append
suffixes to it (``NAME_final.png``, ``NAME_plain/``, ``NAME_compare_steering.png``, 28 bytes at
most), within the 255-byte file names of every common file system."""
MAX_NAME_BYTES = 150
"""The longest ``name`` in UTF-8 bytes (a character outside ASCII takes 2 to 4)."""
NAME_FORBIDDEN = '/\\:*?"<>|'
"""Characters a ``name`` may not hold (a path separator, or reserved on Windows), besides control
characters."""
_DEVICE_NAMES = {"CON", "PRN", "AUX", "NUL", *(f"{p}{i}" for p in ("COM", "LPT") for i in range(1, 10))}


def name_problem(name: str) -> str | None:
    """What makes ``name`` unfit to name a folder and files on every common file system, or ``None``."""
    if not name:
        return "it is empty"
    if len(name) > MAX_NAME_CHARS:
        return f"it is {len(name)} characters long, more than {MAX_NAME_CHARS}"
    try:
        size = len(name.encode("utf-8"))
    except UnicodeEncodeError:
        return "it holds a character that is not text (a lone surrogate)"
    if size > MAX_NAME_BYTES:
        return f"it takes {size} bytes in UTF-8, more than {MAX_NAME_BYTES}"
    for c in name:
        if c in NAME_FORBIDDEN:
            return f"{c!r} is not allowed in a file name"
        if ord(c) < 32 or 127 <= ord(c) < 160:
            return f"the control character {c!r} is not allowed in a file name"
    if name in (".", ".."):
        return f"{name!r} names a folder itself"
    if name[0] in " ." or name[-1] in " .":
        return "it starts or ends with a space or a dot"
    if name.split(".")[0].rstrip(" ").upper() in _DEVICE_NAMES:
        return "it is a device name on Windows"
    return None


def check_name(name: str, where: str, what: str = "output folder") -> str:
    """Refuse a ``where.name`` unfit for file names (:func:`name_problem`); return it."""
    problem = name_problem(name)
    if problem is not None:
        shown = repr(name) if len(name) <= 40 else f"{name[:30]!r}... ({len(name)} characters)"
        raise key_error(
            where, "name", f"{shown} must be a plain file name (it names the {what}): {problem}; use at "
            f"most {MAX_NAME_CHARS} characters without / \\ : * ? \" < > | or control characters, and "
            "no space or dot at either end"
        )  # fmt: skip
    return name


def check_positive(value: Any, name: str) -> float:
    """``value`` as a float, checked to be a finite number > 0.

    Args:
        value: an int, float, numpy number or :class:`fractions.Fraction` (not a bool).
        name: the key the value was given as; it starts the error message.

    Returns:
        ``float(value)``.

    Raises:
        ValueError: ``"NAME: ..."`` if ``value`` is not a number, not finite, or not > 0.
    """
    if isinstance(value, bool) or not isinstance(value, int | float | np.number | Fraction):
        raise ValueError(f"{name}: expected a number > 0, got {value!r}")
    value = float(value)
    if not (math.isfinite(value) and value > 0):
        raise ValueError(f"{name}: must be a finite number > 0, got {value!r}")
    return value


# Characters that a file stem may not hold on any of the platforms the outputs are copied to
# (NAME_FORBIDDEN and NUL; the other control characters are check_name's stricter business).
_BAD_STEM_CHARS = '/\\:*?"<>|\0'


def check_file_stem(name: str) -> str:
    """``name`` checked to be a plain file name, the stem of output files (``NAME.mp4``, ``NAME.png``).

    The lenient check of a plotting or rendering function's ``name`` argument, not the portable one
    of a scenario's or sweep's ``name`` key (:func:`check_name`, which also bounds the length and
    refuses control characters, device names and a space or dot at either end).

    Args:
        name: a non-empty string without path separators, ``: * ? " < > |`` or NUL, not starting
            with ``.`` (no hidden files, no ``..``).

    Returns:
        ``name`` unchanged.

    Raises:
        ValueError: ``"name: ..."`` if ``name`` is not such a string.
    """
    if not isinstance(name, str) or not name or any(c in name for c in _BAD_STEM_CHARS) or name[0] == ".":
        raise ValueError(f"name: {name!r} must be a plain file name (it names the output files)")
    return name


def outside(where: str, key: str, shown: str, allowed: str, fix: str) -> ValueError:
    """The ``ValueError`` for a value beyond its physical plausibility limit (docs/scenarios.md,
    "Limits"): ``"<where>.<key>: <shown> is outside the plausible range <allowed> (...); <fix>"``."""
    return key_error(where, key, f"{shown} is outside the plausible range {allowed} (docs/scenarios.md, "
                     f"Limits); {fix}")  # fmt: skip


def _shape_text(shape: tuple[int | None, ...], what: str) -> str:
    dims = " x ".join("N" if s is None else str(s) for s in shape)
    base = f"an array of shape ({dims})" if shape else "a number"
    return f"{base} {what}".strip()


def is_multiple(value: float, step: float) -> bool:
    """Whether ``value`` is a whole, positive multiple of ``step`` (to 1e-9 relative)."""
    ratio = round(value / step)
    return ratio >= 1 and math.isclose(ratio * step, value, rel_tol=1e-9)


def format_bytes(nbytes: float) -> str:
    """A memory size as the refusals and out-of-memory messages write it: ``"1.6 GB"``, ``"400 B"``
    (decimal units, one decimal from kB up)."""
    for unit, scale in (("GB", 1e9), ("MB", 1e6), ("kB", 1e3)):
        if nbytes >= scale:
            return f"{nbytes / scale:.1f} {unit}"
    return f"{nbytes:.0f} B"
