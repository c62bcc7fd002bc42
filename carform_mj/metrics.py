"""Scalar summaries of a rollout, written to ``metrics.json`` (documented in ``docs/outputs.md``).

Definitions (per robot i, error ``ε_i(t) = |α_i(t) − α_ref,i(t)|`` in m):

* ``final_error``: ε_i at the last sample; ``rms_error``: RMS of ε_i over the whole run;
* ``convergence_time``: the earliest recorded t after which ε_i stays ≤ ``tol`` until the end
  (``None`` if ε_i ends above ``tol``); the group's value is the maximum over robots;
* ``saturated_fraction``: fraction of samples with ``|β_state| > b*``; ``last_saturated_time``:
  the last such sample (``None`` if never);
* ``min_distance``: the smallest distance between two robots' rear-axle midpoints, between
  their control points α and between their chassis footprints (``chassis``, from the rollout's
  ``chassis_distance`` extra; 0 while two overlap) over all samples, with when and which robots
  (1-based).
* an open-loop run (``[control] mode = "open_loop"``) has no desired α (``alpha_ref`` is NaN,
  :func:`has_reference`): its errors and convergence times are ``None`` and ``outcome.converged``
  is ``None`` with the reason :data:`NO_REFERENCE`, never a convergence claim;
* ``physics`` (physics backend only): per-wheel slip statistics, contact normal forces, and the
  fraction of time each actuator sat at its torque limit.

:func:`compare` summarizes two rollouts of one scenario (``compare.json``).
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numpy as np

from carform_mj import kernels

if TYPE_CHECKING:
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

    Compiled (:func:`carform_mj.kernels.min_pair_distance`; :func:`min_pair_distance_numpy` is its
    reference): every pair at every sample, the exact distance taken only for a pair whose squared
    distance can beat the best so far (its cost: docs/notes/2026-12-15-performance.md).

    Args:
        points: ``(T, N, 2)`` [m].

    Returns:
        ``(distance [m], time index, robot a, robot b)`` with 0-based robots; ``(inf, -1, -1, -1)``
        for a single robot.
    """
    points = np.ascontiguousarray(points, dtype=np.float64)
    if points.shape[1] < 2:
        return float("inf"), -1, -1, -1
    d, ti, a, b = kernels.min_pair_distance(points)
    return float(d), int(ti), int(a), int(b)


def min_pair_distance_numpy(points: np.ndarray) -> tuple[float, float, int, int]:
    """The numpy reference of :func:`min_pair_distance` (every pair at every sample, in chunks)."""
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


SETTLE = 10.0
"""[s] a converged run's error stays within tol for at least this long before the end (at most half
the run); the sweeps' ``settle`` default."""
STALL_SPEED = 0.05
"""[m/s] a car whose rear axle moves slower than this on average over the final window stands."""
REASONS = ("jammed", "stall", "saturated to the end", "error above tol")
"""Why a robot did not converge, in order of precedence (:func:`outcome`)."""
NO_REFERENCE = "open loop: no desired α to converge to"
"""``outcome.reason`` of a rollout without a reference (an open-loop run), whose ``converged`` is
``None``: convergence does not apply."""


def has_reference(rollout: Rollout) -> bool:
    """Whether ``rollout`` has a desired α; an open-loop run's ``alpha_ref`` is NaN throughout."""
    return bool(np.isfinite(rollout.alpha_ref).any())


def outcome(rollout: Rollout, err: np.ndarray, conv: np.ndarray, *, settle: float = SETTLE) -> dict[str, Any]:
    """Whether the run converged and, if not, why: per robot and for the group.

    A robot converged when its error stays within tol (``conv`` from :func:`convergence_time`) for
    the final ``settle`` seconds (at most half the run). One that did not is, in this order:

    * ``"jammed"``: its chassis was in contact with another car's for most of that window (physics:
      MuJoCo reports car–car contacts, ``car_contacts``, and the footprints of the closest pair,
      ``chassis_pair``, overlap with this robot in it). Cars that pass through each other, as the
      kinematic ones do, never jam;
    * ``"stall"``: its rear axle moved slower than :data:`STALL_SPEED` on average over that window;
    * ``"saturated to the end"``: its steering was saturated for most of that window;
    * ``"error above tol"``: otherwise (it moves, steers freely, and still misses).

    Returns:
        ``{"converged", "settle", "reason", "robots"}``: ``reason`` the first of :data:`REASONS`
        any robot has (``None`` when converged), ``robots`` maps each reason to its robots (1-based).
    """
    t = rollout.t
    t_end = float(t[-1]) if len(t) else 0.0
    window = min(settle, 0.5 * t_end)
    late = t >= t_end - window
    duration = max(float(t[late][-1] - t[late][0]), 1e-9) if late.any() else 1e-9
    moved = np.linalg.norm(np.diff(rollout.pose[late, :, :2], axis=0), axis=-1).sum(axis=0)
    saturated = rollout.saturated[late].mean(axis=0) if late.any() else np.zeros(rollout.num_robots)
    in_contact = _contact_share(rollout, late)
    robots: dict[str, list[int]] = {reason: [] for reason in REASONS}
    for i in range(rollout.num_robots):
        if np.isfinite(conv[i]) and conv[i] <= t_end - window:
            continue
        if in_contact[i] > 0.5:
            robots["jammed"].append(i + 1)
        elif moved[i] / duration < STALL_SPEED:
            robots["stall"].append(i + 1)
        elif saturated[i] > 0.5:
            robots["saturated to the end"].append(i + 1)
        else:
            robots["error above tol"].append(i + 1)
    reason = next((r for r in REASONS if robots[r]), None)
    return {"converged": reason is None, "settle": window, "reason": reason,
            "robots": {r: robots[r] for r in REASONS if robots[r]}}  # fmt: skip


def _contact_share(rollout: Rollout, late: np.ndarray) -> np.ndarray:
    """``(N,)`` the share of the ``late`` samples in which each robot's chassis touched another car:
    MuJoCo reported a car–car contact and the robot is one of the closest (overlapping) pair. Zero
    without the physics backend's ``car_contacts``."""
    ex = rollout.extras
    share = np.zeros(rollout.num_robots)
    if not late.any() or "car_contacts" not in ex or "chassis_pair" not in ex:
        return share
    touching = (np.asarray(ex["car_contacts"])[late] > 0) & (np.asarray(ex["chassis_distance"])[late] <= 0)
    pair = np.asarray(ex["chassis_pair"])[late][touching]
    np.add.at(share, pair[pair >= 0], 1.0)
    return share / late.sum()


def compute(rollout: Rollout, *, tol: float, settle: float = SETTLE) -> dict[str, Any]:
    """All metrics of ``rollout`` as a JSON-ready dict (``None`` for undefined values); ``outcome``
    says whether it converged and, if not, why (:func:`outcome`).

    Args:
        rollout: any backend's rollout.
        tol: [m] the convergence tolerance on each robot's α error.
        settle: [s] how long the error must stay within ``tol`` before the end (at most half the
            run).

    Returns:
        The ``metrics.json`` summary (docs/outputs.md): per robot under ``robots``, the group's
        values beside them, ``min_distance``, ``outcome``, and ``physics`` for a physics rollout.
    """
    t = rollout.t
    reference = has_reference(rollout)
    err = np.linalg.norm(rollout.error, axis=-1)  # all NaN without a reference: reported as None
    conv = convergence_time(t, err, tol) if reference else np.full(rollout.num_robots, np.nan)
    sat = rollout.saturated
    per_robot = []
    for i in range(rollout.num_robots):
        sat_idx = np.flatnonzero(sat[:, i])
        per_robot.append(
            {
                "robot": i + 1,
                "final_error": float(err[-1, i]) if reference else None,
                "rms_error": float(np.sqrt(np.mean(err[:, i] ** 2))) if reference else None,
                "max_error": float(err[:, i].max()) if reference else None,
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
    if "chassis_distance" in rollout.extras:
        d = rollout.extras["chassis_distance"]
        ti = int(np.argmin(d)) if np.isfinite(d).any() else -1
        pair = rollout.extras["chassis_pair"]
        distances["chassis"] = {
            "distance": float(d[ti]) if ti >= 0 else None,
            "time": float(t[ti]) if ti >= 0 else None,
            "robots": [int(pair[ti, 0]) + 1, int(pair[ti, 1]) + 1] if ti >= 0 else None,
            "contact_fraction": float((d <= 0).mean()),
        }
    if reference:
        verdict = outcome(rollout, err, conv, settle=settle)
    else:
        verdict = {"converged": None, "settle": None, "reason": NO_REFERENCE, "robots": {}}
    out = {
        "tol": tol,
        "final_error_max": float(err[-1].max()) if reference else None,
        "rms_error_max": max(r["rms_error"] for r in per_robot) if reference else None,
        "convergence_time": None if np.isnan(conv).any() else float(conv.max()),
        "saturated_fraction": float(sat.mean()),
        "last_saturated_time": float(t[any_sat[-1]]) if any_sat.size else None,
        "min_distance": distances,
        "outcome": verdict,
        "robots": per_robot,
    }
    if "wheel_slip" in rollout.extras:
        out["physics"] = physics_summary(rollout)
    return out


def physics_summary(rollout: Rollout) -> dict[str, Any]:
    """Per-robot, per-wheel diagnostics of a physics rollout (wheels in the model's order).

    The normal-force entries are ``None`` for a rollout recorded without ``wheel_normal_force``
    (``physics.simulate_batch`` by default).
    """
    ex = rollout.extras
    slip, angle, normal = ex["wheel_slip"], np.degrees(ex["wheel_slip_angle"]), ex.get("wheel_normal_force")
    saturated = ex["actuator_saturated"]
    robots = []
    for i in range(rollout.num_robots):
        robots.append(
            {
                "robot": i + 1,
                "slip_rms": np.sqrt(np.mean(slip[:, i] ** 2, axis=0)).tolist(),
                "slip_max": np.abs(slip[:, i]).max(axis=0).tolist(),
                "slip_angle_rms_deg": np.sqrt(np.mean(angle[:, i] ** 2, axis=0)).tolist(),
                "slip_angle_max_deg": np.abs(angle[:, i]).max(axis=0).tolist(),
                "normal_force_mean": None if normal is None else normal[:, i].mean(axis=0).tolist(),
                "normal_force_min": None if normal is None else normal[:, i].min(axis=0).tolist(),
                "actuator_saturated_fraction": saturated[:, i].mean(axis=0).tolist(),
            }
        )
    crashes = ex["car_contacts"]
    crash_idx = np.flatnonzero(crashes)
    return {
        "car_contact_fraction": float((crashes > 0).mean()),
        "first_car_contact_time": float(rollout.t[crash_idx[0]]) if crash_idx.size else None,
        "slip_rms": float(np.sqrt(np.mean(slip**2))),
        "slip_angle_rms_deg": float(np.sqrt(np.mean(angle**2))),
        "wheel_lift_fraction": None if normal is None else float((normal <= 0).mean()),
        "actuator_saturated_fraction": float(saturated.any(axis=-1).mean()),
        "robots": robots,
    }


def compare(a: Rollout, b: Rollout, *, tol: float) -> dict[str, Any]:
    """How far rollout ``b`` (physics) strays from ``a`` (kinematic) of the same scenario.

    Both must share the time grid. ``alpha_deviation`` is ``|α_b − α_a|`` per robot (RMS, max,
    and when the max happens) [m]; errors and convergence times are those of :func:`compute`
    with ``tol`` [m].

    Returns:
        The ``compare.json`` summary, JSON-ready.

    Raises:
        ValueError: the two rollouts do not share their time grid.
    """
    if a.t.shape != b.t.shape or not np.allclose(a.t, b.t):
        raise ValueError("compare: the two rollouts must share their time grid")
    dev = np.linalg.norm(b.alpha - a.alpha, axis=-1)
    ma, mb = compute(a, tol=tol), compute(b, tol=tol)
    robots = []
    for i in range(a.num_robots):
        k = int(np.argmax(dev[:, i]))
        robots.append(
            {
                "robot": i + 1,
                "alpha_deviation_rms": float(np.sqrt(np.mean(dev[:, i] ** 2))),
                "alpha_deviation_max": float(dev[k, i]),
                "alpha_deviation_max_time": float(a.t[k]),
                "final_error": [ma["robots"][i]["final_error"], mb["robots"][i]["final_error"]],
                "convergence_time": [
                    ma["robots"][i]["convergence_time"],
                    mb["robots"][i]["convergence_time"],
                ],
            }
        )
    out = {
        "backends": ["kinematic", "physics"],
        "alpha_deviation_rms": float(np.sqrt(np.mean(dev**2))),
        "alpha_deviation_max": float(dev.max()),
        "convergence_time": [ma["convergence_time"], mb["convergence_time"]],
        "last_saturated_time": [ma["last_saturated_time"], mb["last_saturated_time"]],
        "final_error_max": [ma["final_error_max"], mb["final_error_max"]],
        "robots": robots,
    }
    if "physics" in mb:
        out["physics"] = {k: v for k, v in mb["physics"].items() if k != "robots"}
    return out
