"""The one check of an action against its spec, shared by every entry point of the environments.

:func:`check_action` is called by the task's ``before_step`` (so by ``env.step`` of
:func:`carform_mj.envs.load`, and through it by the gymnasium wrappers and ids), by
``CarformEnvironment.step`` when that step resets (the action is then ignored, but still checked), by
the PettingZoo environment for each agent's action and by the vector environment for the batch.

An action is accepted only if it is, exactly:

* **of the spec's shape**: no broadcasting, no padding or truncation, no reshaping (``(6, 1)`` is
  not ``(6,)``, a scalar is not ``(1,)``);
* **real numbers**: a NumPy array, list, tuple, ... of integers or floats (any width; they are
  converted to float64 exactly as before). Booleans, complex numbers, strings, bytes, dates,
  objects and ``None`` are refused;
* **finite**: NaN and ±inf are refused (a NaN control would end the episode as a physics error and
  hand NaN observations back).

Finite values outside the spec's bounds are accepted and clipped to them by the environment, as
documented (docs/envs.md, "Actions"). Anything else raises a ``ValueError`` that names what was
expected and what was given.
"""

from __future__ import annotations

from typing import Any

import numpy as np

__all__ = ["check_action"]

_FLOAT64 = np.dtype(np.float64)
_REAL_KINDS = "iuf"  # signed and unsigned integers, floats (not "b" bool, "c" complex, "O", "U", ...)
_KIND_NAMES = {"b": "booleans", "c": "complex numbers", "O": "Python objects", "U": "strings", "S": "bytes",
               "M": "dates", "m": "time spans", "V": "records"}  # fmt: skip
_SHOWN = 4  # non-finite entries named in a message


def check_action(
    action: Any, shape: tuple[int, ...], *, name: str = "action", layout: str = ""
) -> np.ndarray:
    """``action`` as a float64 array of ``shape``, or a ``ValueError`` saying what is wrong.

    Args:
        action: what the caller passed (an array, a list, a tuple, a NumPy scalar, ...).
        shape: the exact shape the spec asks (``(2N,)``, ``(nu,)``, ``(B, 2N)``, ``(2,)``).
        name: what the message calls it (``"action"``, ``"actions"``, ``"actions['car1']"``).
        layout: what the entries are (units, order), appended to the expected shape in messages.

    Returns:
        The action as a float64 array of ``shape``: ``action`` itself when it already is one (no
        copy), else its conversion (integers and narrower or wider floats, as ``np.asarray(action,
        dtype=np.float64)`` converts them). Values are not clipped here.

    Raises:
        ValueError: for another shape, a dtype that is not integer or float, or a NaN or ±inf.
    """
    # The usual case, an array of the spec's shape and dtype, costs three comparisons and one
    # isfinite of the action: nothing next to an env.step.
    if type(action) is np.ndarray and action.dtype is _FLOAT64 and action.shape == shape:
        array = action
    else:
        array = _converted(action, shape, name, layout)
    if not np.isfinite(array).all():
        raise ValueError(f"{name}: expected finite real numbers{_layout(layout)}, got {_non_finite(array)}")
    return array


def _converted(action: Any, shape: tuple[int, ...], name: str, layout: str) -> np.ndarray:
    expected = f"shape {shape} of finite real numbers (int or float{'; ' + layout if layout else ''})"
    if action is None:
        raise ValueError(f"{name}: expected {expected}, got None")
    try:
        array = np.asarray(action)
    except (TypeError, ValueError, OverflowError) as err:  # ragged nesting, or unreadable by NumPy
        raise ValueError(f"{name}: expected {expected}, got a {type(action).__name__} that is not an array "
                         f"({err})") from None  # fmt: skip
    what = "an array" if isinstance(action, np.ndarray) else f"a {type(action).__name__}"
    given = f"{what} of shape {array.shape}, dtype {array.dtype}"
    if array.dtype.kind not in _REAL_KINDS:
        kind = _KIND_NAMES.get(array.dtype.kind)
        raise ValueError(f"{name}: expected {expected}, got {given}{f' ({kind})' if kind else ''}")
    if array.shape != shape:
        raise ValueError(f"{name}: expected {expected}, got {given}")
    return array.astype(np.float64, copy=False)


def _layout(layout: str) -> str:
    return f" ({layout})" if layout else ""


def _non_finite(array: np.ndarray) -> str:
    bad = np.argwhere(~np.isfinite(array))
    items = []
    for at in bad[:_SHOWN]:
        index = int(at[0]) if at.size == 1 else tuple(int(k) for k in at)
        items.append(f"{array[tuple(at)]} at index {index}")
    more = f" and {len(bad) - _SHOWN} more" if len(bad) > _SHOWN else ""
    return ", ".join(items) + more
