"""The rollout contract: what every backend records and writes to ``rollout.npz``.

Other tools (figures, metrics, the renderer, sweeps) read only this, never a backend's internals.
Arrays (T = recorded instants, N = robots), SI units:

===============  ==========  ================================================================
``t``            (T,)        time [s]
``pose``         (T, N, 4)   x [m], y [m], θ [rad], β [rad] -- rear-axle midpoint, heading and the
                             *physical* steering angle (``sat`` of the anti-windup state)
``alpha``        (T, N, 2)   control point α, eq. (6) [m]
``control``      (T, N, 2)   applied inputs (v [1/s], u [rad/s]) after actuator limits
``ref``          (T, 2)      m(t) [m]; NaN in formation and open-loop mode
``alpha_ref``    (T, N, 2)   each robot's desired α [m]: m(t) + d_i in marching mode; in formation
                             mode the shape anchored at the current α-centroid; NaN in open-loop
                             mode (no desired α: the metrics then report no error)
``steer_state``  (T, N)      anti-windup steering state β_i of eq. (19) [rad] (equals pose β when
                             no saturation is active); in open-loop mode the steering angle of the
                             ideal model, the target followed at ``max_steer_rate``
``steer_limit``  (N,)        b* [rad]; +inf for an unlimited robot
===============  ==========  ================================================================

Backends may add diagnostics under other names (``extras``); readers ignore what they do not know.
Every backend's rollout gets ``chassis_distance`` and ``chassis_pair`` from :func:`make_rollout`
(:func:`chassis_distance`, which the metrics then read from the rollout).
A written file also holds ``run_id``, a string naming the run it belongs to (the same id is in the
run's ``metrics.json``; :func:`run_id`), which readers compare before they use the pair. The id is
a hash of the arrays and the run's provenance (scenario table, backend, error: what
``metrics.json`` records), so a reader that has both recomputes it (:meth:`Rollout.check_id`,
``Rollout.load(path, provenance=...)``): arrays changed after the run wrote them are refused.

:meth:`Rollout.load` trusts nothing: a truncated, empty or damaged file, a member of the wrong type
or shape, is a ``ValueError`` naming the file and what is wrong (:func:`carform_mj.io.read_npz`).
"""

from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from carform_mj import carmodel, io, kernels

if TYPE_CHECKING:
    from carform_mj.scenario import Scenario

CORE_FIELDS = ("t", "pose", "alpha", "control", "ref", "alpha_ref", "steer_state", "steer_limit")
RUN_ID = "run_id"
"""Name of the string member of ``rollout.npz`` (and key of ``metrics.json``) that ties a run's files."""


@dataclass(frozen=True, eq=False)
class Rollout:
    """Recorded closed-loop trajectory of N robots (see the module docstring for shapes/units)."""

    t: np.ndarray
    pose: np.ndarray
    alpha: np.ndarray
    control: np.ndarray
    ref: np.ndarray
    alpha_ref: np.ndarray
    steer_state: np.ndarray
    steer_limit: np.ndarray
    extras: dict[str, np.ndarray] = field(default_factory=dict)
    run_id: str | None = None
    """The id of the run this rollout was written by (:func:`run_id`); ``None`` before it is saved."""

    def __post_init__(self) -> None:
        t_len, n = self.pose.shape[0], self.pose.shape[1]
        expected = {
            "t": (t_len,),
            "pose": (t_len, n, 4),
            "alpha": (t_len, n, 2),
            "control": (t_len, n, 2),
            "ref": (t_len, 2),
            "alpha_ref": (t_len, n, 2),
            "steer_state": (t_len, n),
            "steer_limit": (n,),
        }
        for name, shape in expected.items():
            got = getattr(self, name).shape
            if got != shape:
                raise ValueError(f"Rollout.{name}: expected shape {shape}, got {got}")
        clash = set(self.extras) & {*CORE_FIELDS, RUN_ID}
        if clash:
            raise ValueError(f"Rollout.extras: names {sorted(clash)} are reserved for core fields")

    @property
    def num_robots(self) -> int:
        """Number of robots N."""
        return self.pose.shape[1]

    @property
    def error(self) -> np.ndarray:
        """α tracking/formation error α − α_ref, shape (T, N, 2) [m]."""
        return self.alpha - self.alpha_ref

    @property
    def saturated(self) -> np.ndarray:
        """Whether each robot's steering is saturated, |β_state| > b*, shape (T, N) bool."""
        return np.abs(self.steer_state) > self.steer_limit

    def arrays(self) -> dict[str, np.ndarray]:
        """All arrays, core fields first, in a fixed order."""
        out = {name: getattr(self, name) for name in CORE_FIELDS}
        out.update(sorted(self.extras.items()))
        return out

    def save(self, path: str | os.PathLike[str], *, run_id: str | None = None) -> Path:
        """Write ``rollout.npz`` atomically, with ``run_id`` (default :attr:`run_id`) if there is one;
        equal rollouts give bitwise-equal files."""
        run_id = self.run_id if run_id is None else run_id
        arrays = self.arrays()
        if run_id is not None:
            arrays[RUN_ID] = np.array(str(run_id))
        return io.write_npz(path, arrays)

    def check_id(self, path: str | os.PathLike[str], **provenance: object) -> None:
        """Recompute :func:`run_id` from the arrays and ``provenance`` (``table``, ``backend`` and
        ``error``, as ``metrics.json`` records them) and compare it with :attr:`run_id`.

        A rollout without a ``run_id`` (written before run ids) passes.

        Raises:
            ValueError: starting with ``path``: the arrays (or the provenance) were changed after
                the run wrote them.
        """
        if self.run_id is None:
            return
        expected = run_id(self, **provenance)
        if expected != self.run_id:
            raise ValueError(
                f"{path}: its arrays do not match its run_id {self.run_id} (they hash to {expected} with "
                "the scenario table, backend and error of metrics.json): the file, or metrics.json, was "
                "changed after the run wrote it; run the scenario again into this folder"
            )

    @classmethod
    def load(cls, path: str | os.PathLike[str], *, provenance: Mapping[str, object] | None = None) -> Rollout:
        """Read a rollout written by :meth:`save`.

        Args:
            path: the ``rollout.npz``.
            provenance: the run's ``table``, ``backend`` and ``error`` (from its ``metrics.json``):
                if given, the ``run_id`` is recomputed from the arrays and checked
                (:meth:`check_id`).

        Raises:
            ValueError: starting with ``path``, for a file that is not a complete carform rollout
                (truncated, empty, not a zip, an array missing, of the wrong type or shape, a time
                axis that is not finite and increasing), or whose arrays do not match its
                ``run_id`` (with ``provenance``).
        """
        data = io.read_npz(path, text=(RUN_ID,))
        missing = [name for name in CORE_FIELDS if name not in data]
        if missing:
            raise ValueError(f"{path}: not a carform rollout, missing arrays {missing}; write it again")
        core = {}
        for name in CORE_FIELDS:
            value = data[name]
            if value.dtype.kind != "f":
                raise ValueError(
                    f"{path}: array {name!r} holds {value.dtype} values, not floats; write it again"
                )
            core[name] = value.astype(np.float64, copy=False)
        t = core["t"]
        if (
            t.ndim != 1
            or t.size == 0
            or not np.isfinite(t).all()
            or (t.size > 1 and not (np.diff(t) > 0).all())
        ):
            raise ValueError(
                f"{path}: array 't' must be a non-empty, finite, increasing time axis; write it again"
            )
        if core["pose"].ndim != 3:
            raise ValueError(f"{path}: array 'pose' must be (T, N, 4), got shape {core['pose'].shape}")
        run = data.pop(RUN_ID, None)
        extras = {name: value for name, value in data.items() if name not in CORE_FIELDS}
        try:
            rollout = cls(**core, extras=extras, run_id=None if run is None else str(run))
        except ValueError as err:
            raise ValueError(f"{path}: {err}; write it again") from None
        if provenance is not None:
            rollout.check_id(path, **provenance)
        return rollout


class RolloutError(RuntimeError):
    """A rollout stopped early (divergence, a MuJoCo warning); ``rollout`` holds what was recorded
    before, or ``None``."""

    def __init__(self, message: str, rollout: Rollout | None) -> None:
        super().__init__(message)
        self.rollout = rollout


class DivergenceError(RolloutError):
    """A closed loop produced a non-finite state or input, or a robot left the bounded world
    (:data:`carform_mj.scenario.WORLD_LIMIT`); ``rollout`` holds the samples recorded before (at
    least the first). Raised (or returned by ``simulate_batch``) by the kinematic and actuated
    backends; the physics backend stops with a :class:`~carform_mj.backends.physics.PhysicsError`
    (a MuJoCo warning, or a robot leaving the world)."""


def run_id(rollout: Rollout, **provenance: object) -> str:
    """The id of a run: 16 hex digits of the SHA-256 of the rollout's arrays and ``provenance``
    (scenario table, backend, error), so that a rerun of the same scenario gets the same id (its
    files stay bitwise equal) and any two runs that differ get different ones."""
    digest = hashlib.sha256(io.npz_bytes(rollout.arrays()))
    digest.update(json.dumps(io.strict(provenance), sort_keys=True, default=str).encode())
    return digest.hexdigest()[:16]


def reference(scenario: Scenario, t: np.ndarray, alpha: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """m(t) ``(T, 2)`` (NaN in formation mode) and each robot's desired α ``(T, N, 2)``.

    Marching: ``m(t) + d_i`` with ``d_i`` the desired offset of robot i from the leader.
    Formation: the shape anchored at the current α-centroid, so the error is the formation error
    up to translation (what the formation law controls). Open loop: both NaN (no reference).
    """
    graph = scenario.graph
    if scenario.control.open_loop or graph is None:
        return np.full((len(t), 2), np.nan), np.full(alpha.shape, np.nan)
    if scenario.trajectory is not None:
        m = scenario.trajectory.position(t)
        d = graph.relative_to(scenario.control.leader)
        return m, m[:, None, :] + d[None]
    centroid = alpha.mean(axis=1, keepdims=True)
    return np.full((len(t), 2), np.nan), centroid + graph.shape()[None]


def chassis_distance(pose: np.ndarray, shape: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Smallest chassis-to-chassis distance at every sample and the pair it is between.

    Args:
        pose: ``(T, N, 4)`` poses (rear-axle midpoint, heading).
        shape: ``(N, 3)`` footprints (:func:`carform_mj.carmodel.footprint`).

    Returns:
        ``(T,)`` distance [m] between the two closest footprint rectangles (0 where two overlap;
        ``inf`` for one robot) and ``(T, 2)`` their 0-based indices (−1 for one robot). Exact
        rectangle distance, with a bounding-circle test that skips pairs farther than the best so
        far, so that large groups stay cheap.
    """
    pose = np.ascontiguousarray(pose, dtype=np.float64)
    corners = np.ascontiguousarray(carmodel.footprint_corners(pose, shape))
    centre = corners.mean(axis=-2)
    radius = np.hypot(shape[:, 1], shape[:, 2])
    dist = np.full(pose.shape[0], np.inf)
    pair = np.full((pose.shape[0], 2), -1, dtype=np.int64)
    kernels.chassis_distance(corners, np.ascontiguousarray(centre), radius, dist, pair)
    return dist, pair


def make_rollout(
    scenario: Scenario,
    t: np.ndarray,
    pose: np.ndarray,
    steer_state: np.ndarray,
    control: np.ndarray,
    *,
    alpha: np.ndarray | None = None,
    extras: dict[str, np.ndarray] | None = None,
    steer_limit: np.ndarray | None = None,
) -> Rollout:
    """Assemble the rollout contract from what a backend recorded.

    Args:
        t: ``(T,)``; pose: ``(T, N, 4)`` with the physical steering angle; steer_state: ``(T, N)``
            anti-windup state; control: ``(T, N, 2)`` applied (v, u).
        alpha: ``(T, N, 2)`` measured control points; computed from ``pose`` by eq. (6) if omitted.
        extras: backend diagnostics. Both backends also get ``chassis_distance`` ``(T,)`` [m], the
            smallest chassis-to-chassis footprint distance (0 while two overlap), and
            ``chassis_pair`` ``(T, 2)``, the 0-based robots it is between
            (:func:`chassis_distance`).
        steer_limit: ``(N,)`` the b* the robots steered within [rad] (physics: a robot without
            ``steer_limit`` has its model's mechanical range); default the scenario's (``inf``
            where unset).
    """
    limit = scenario.vehicle_array("steer_limit") if steer_limit is None else np.asarray(steer_limit)
    if alpha is None:
        alpha = carmodel.alpha(pose, scenario.vehicle_array("l3"), scenario.vehicle_array("e"))
    ref, alpha_ref = reference(scenario, t, alpha)
    shape = carmodel.footprint(*(scenario.vehicle_array(k) for k in ("l1", "l3", "wheel_radius")))
    gap, pair = chassis_distance(pose, shape)
    extras = {**(extras or {}), "chassis_distance": gap, "chassis_pair": pair}
    return Rollout(
        t=t,
        pose=pose,
        alpha=alpha,
        control=control,
        ref=ref,
        alpha_ref=alpha_ref,
        steer_state=steer_state,
        steer_limit=limit,
        extras=extras,
    )
