"""MuJoCo Warp (``mujoco-warp``): the ``warp`` backend's device side.

:mod:`.worlds` turns a batch's compiled C models into one MuJoCo Warp model whose per-world fields
carry what differs between them, :mod:`.control` holds the control period's kernels, :mod:`.network`
the exchange of a non-ideal ``[network]``, :mod:`.tyre` the slip tyre's, and :mod:`.loop` steps and
records the worlds. The device vector environment (:mod:`carform_mj.envs.warp_vector`) steps its
worlds with these parts.
Everything here runs on warp's CUDA device where there is one and on its CPU device otherwise
(slowly: a correctness path).

Nothing in this package is imported unless the ``warp`` backend runs; :func:`require` names the extra
to install where ``warp-lang`` or ``mujoco-warp`` is missing.
"""

from __future__ import annotations

import importlib.util

WARP_EXTRA = "pip install 'carform-mj[warp]'"
"""How to install what this package needs."""


def available() -> bool:
    """Whether ``warp-lang`` and ``mujoco-warp`` are importable."""
    return all(importlib.util.find_spec(name) is not None for name in ("warp", "mujoco_warp"))


def require(prefix: str = "", instead: str = "physics") -> None:
    """Raise where MuJoCo Warp is missing.

    Raises:
        ValueError: naming the backend, the install command and the backend ``instead``, after
            ``prefix``.
    """
    if not available():
        raise ValueError(f"{prefix}backend: 'warp' needs MuJoCo Warp (warp-lang and mujoco-warp); "
                         f"install them with {WARP_EXTRA}, or use backend {instead!r}")  # fmt: skip


def quiet() -> None:
    """Keep warp to warnings: it logs every module it loads at INFO, and a run reports its own progress."""
    import warp as wp

    wp.config.log_level = max(wp.config.log_level, wp.LOG_WARNING)
