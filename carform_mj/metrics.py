"""Scalar summaries of a rollout, written to ``metrics.json`` (documented in ``docs/outputs.md``).

Definitions (per robot i, error ``ε_i(t) = |α_i(t) − α_ref,i(t)|`` in m):

* ``final_error``: ε_i at the last sample; ``rms_error``: RMS of ε_i over the whole run;
* ``convergence_time``: the earliest recorded t after which ε_i stays ≤ ``tol`` until the end
  (``None`` if ε_i ends above ``tol``); the group's value is the maximum over robots;
* ``saturated_fraction``: fraction of samples with ``|β_state| > b*``; ``last_saturated_time``:
  the last such sample (``None`` if never);
* ``min_distance``: the smallest distance between two robots' rear-axle midpoints and between
  their control points α over all samples, with when and which robots (1-based).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from carform_mj.rollout import Rollout

_DISTANCE_CHUNK = 4_000_000  # pair-distance entries computed per chunk, bounding memory for large N


def convergence_time(t: np.ndarray, err: np.ndarray, tol: float) -> np.ndarray:
    """Per-column earliest time after which ``err`` stays ≤ ``tol`` (NaN if it ends above).

    Args:
        t: ``(T,)`` [s]; err: ``(T, N)`` [m]; tol: [m].

    Returns:
        ``(N,)`` [s].
    """
    above = err > tol
    out = np.full(err.shape[1], np.nan)
    for i in range(err.shape[1]):
        idx = np.flatnonzero(above[:, i])
        if idx.size == 0:
            out[i] = t[0]
        elif idx[-1] < len(t) - 1:
            out[i] = t[idx[-1] + 1]
    return out


def min_pair_distance(points: np.ndarray) -> tuple[float, float, int, int]:
    """Smallest distance between any two of N points over time.

    Args:
        points: ``(T, N, 2)`` [m].

    Returns:
        ``(distance [m], time index, robot a, robot b)`` with 0-based robots; ``(inf, -1, -1, -1)``
        for a single robot.
    """
    n_t, n = points.shape[:2]
    if n < 2:
        return float("inf"), -1, -1, -1
    ia, ib = np.triu_indices(n, k=1)
    best = (float("inf"), -1, -1, -1)
    step = max(1, _DISTANCE_CHUNK // ia.size)
    for start in range(0, n_t, step):
        chunk = points[start : start + step]
        d = np.hypot(*np.moveaxis(chunk[:, ia] - chunk[:, ib], -1, 0))
        flat = int(np.argmin(d))
        ti, pair = divmod(flat, ia.size)
        if d.flat[flat] < best[0]:
            best = (float(d.flat[flat]), start + ti, int(ia[pair]), int(ib[pair]))
    return best


def _opt(x: float) -> float | None:
    return None if not np.isfinite(x) else float(x)


def compute(rollout: Rollout, *, tol: float) -> dict[str, Any]:
    """All metrics of ``rollout`` as a JSON-ready dict (``None`` for undefined values)."""
    t = rollout.t
    err = np.linalg.norm(rollout.error, axis=-1)
    conv = convergence_time(t, err, tol)
    sat = rollout.saturated
    per_robot = []
    for i in range(rollout.num_robots):
        sat_idx = np.flatnonzero(sat[:, i])
        per_robot.append(
            {
                "robot": i + 1,
                "final_error": float(err[-1, i]),
                "rms_error": float(np.sqrt(np.mean(err[:, i] ** 2))),
                "max_error": float(err[:, i].max()),
                "convergence_time": _opt(conv[i]),
                "saturated_fraction": float(sat[:, i].mean()),
                "last_saturated_time": float(t[sat_idx[-1]]) if sat_idx.size else None,
            }
        )
    any_sat = np.flatnonzero(sat.any(axis=1))
    distances = {}
    for label, pts in (("axle", rollout.pose[..., :2]), ("alpha", rollout.alpha)):
        d, ti, a, b = min_pair_distance(pts)
        distances[label] = {
            "distance": _opt(d),
            "time": float(t[ti]) if ti >= 0 else None,
            "robots": [a + 1, b + 1] if a >= 0 else None,
        }
    return {
        "tol": tol,
        "final_error_max": float(err[-1].max()),
        "rms_error_max": max(r["rms_error"] for r in per_robot),
        "convergence_time": None if np.isnan(conv).any() else float(conv.max()),
        "saturated_fraction": float(sat.mean()),
        "last_saturated_time": float(t[any_sat[-1]]) if any_sat.size else None,
        "min_distance": distances,
        "robots": per_robot,
    }
