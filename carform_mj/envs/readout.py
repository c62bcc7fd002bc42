"""The observations and the reward of B environments of one task, in one compiled call.

:class:`Readout` holds what does not change between steps (the robots' addresses and geometry, the
neighbour slots, the reference offsets, m(t) and ṁ(t) tabulated at every control instant of an
episode) and runs :func:`carform_mj.kernels.env_observe` over environments × robots. The single
environment (:mod:`carform_mj.envs.tasks`, B = 1) and the vector environment
(:mod:`carform_mj.envs.vector`, B = ``num_envs``) both read their state through it, which is why
environment b of a vector environment equals a single environment bit for bit.

Each :meth:`Readout.compute` writes into fresh arrays, so the observations of two steps never
share memory, and the observation dicts are views of them.
"""

from __future__ import annotations

import functools
from collections.abc import Sequence

import numpy as np

from carform_mj import kernels, world

# Per-robot observation names and the kernel output each one reads (name -> (array, columns)).
ROBOT_KEYS = ("pose", "steering_angle", "alpha", "wheel_speeds", "body_velocity", "speed")
GRAPH_KEYS = ("neighbour_alpha", "neighbour_mask", "neighbour_offset")
SENSED_KEYS = ("sensed_alpha", "sensed_heading", "sensed_mask")
REFERENCE_KEYS = ("reference_velocity", "reference_position", "is_leader")


class Readout:
    """The observation and reward read-out of ``num_envs`` environments of one task layout.

    Args:
        index: the robots' :class:`~carform_mj.world.WorldIndex` in the (composer) model.
        slots: ``(N, D)`` the robot in each neighbour slot, −1 for padding.
        offsets: ``(N, D, 2)`` the desired ``c_ji`` of each slot; mask: ``(N, D)``.
        anchor: ``(N, 2)`` marching: each robot's offset from m(t); formation: the shape.
        m_tab, md_tab: ``(K + 1, 2)`` m(t), ṁ(t) at the control instants ``k·control_dt`` (zeros
            in formation).
        marching, leader: the mode and the leader (0-based).
        sigma: σ [m] of the reward; radius: sensing radius [m]; sensed: sensed-robot slots K.
        num_envs: B.
        keys: the observation names in the order of the single environment's spec.
        steer_state: whether the observations include ``steer_state`` (inputs action mode).
        height: ``(N,)`` the α site's height above each car's free joint [m] (the wheel radius for the
            composer robots, whose free joint is on the floor).
    """

    def __init__(
        self,
        index: world.WorldIndex,
        *,
        slots: np.ndarray,
        offsets: np.ndarray,
        mask: np.ndarray,
        anchor: np.ndarray,
        m_tab: np.ndarray,
        md_tab: np.ndarray,
        marching: bool,
        leader: int,
        sigma: float,
        radius: float,
        sensed: int,
        num_envs: int,
        keys: Sequence[str],
        steer_state: bool,
        height: np.ndarray | float = 0.0,
    ) -> None:
        self.index = index
        self.n = n = index.num_robots
        self.num_envs = num_envs
        self.slots = np.ascontiguousarray(slots, dtype=np.int64)
        self.offsets = np.array(offsets, dtype=np.float64)
        self.mask = np.array(mask, dtype=np.float64)
        self.anchor = np.ascontiguousarray(anchor, dtype=np.float64)
        self.m_tab = np.ascontiguousarray(m_tab, dtype=np.float64)
        self.md_tab = np.ascontiguousarray(md_tab, dtype=np.float64)
        self.marching, self.leader = bool(marching), int(leader)
        self.sigma, self.radius, self.sensed = float(sigma), float(radius), int(sensed)
        self.keys = tuple(keys)
        self.has_steer_state = steer_state
        self.wheel_dof = np.ascontiguousarray(index.wheel_dof)
        self.height = np.ascontiguousarray(np.broadcast_to(np.asarray(height, dtype=np.float64), (n,)))
        self.ackermann = index.model == "ackermann"
        self.leader_flag = np.zeros((n, 1))
        if self.marching:
            self.leader_flag[self.leader] = 1.0
        # env_observe's bundles as plain tuples: it runs every control period, and numba's dispatcher
        # reads a named tuple's class and field names at every call (carform_mj/kernels/bundles.py).
        self._index = tuple(kernels.mj_index(index))
        self._cars = tuple(kernels.cars([index]))  # one row: every environment has the same cars
        self._readout = tuple(kernels.EnvReadout(self.slots, self.anchor, self.height, self.marching,
                                                 self.leader, self.sigma, self.radius))  # fmt: skip
        self.values: dict[str, np.ndarray] = {}
        self.compute(np.zeros(num_envs, dtype=np.bool_), None, None, np.zeros(num_envs, dtype=np.int64))

    def compute(
        self, active: np.ndarray, qpos: np.ndarray | None, qvel: np.ndarray | None, steps: np.ndarray
    ) -> dict[str, np.ndarray]:
        """Fresh output arrays for B environments, filled for the ``active`` ones from ``qpos`` (B, nq) and
        ``qvel`` (B, nv) at control steps ``steps`` (B,); the rows of inactive ones are zeros."""
        b, n = self.num_envs, self.n
        d, k, w = self.slots.shape[1], self.sensed, self.wheel_dof.shape[1]
        out = {
            "pose4": np.zeros((b, n, 4)),
            "alpha": np.zeros((b, n, 2)),
            "wheel_speeds": np.zeros((b, n, w)),
            "body_velocity": np.zeros((b, n, 3)),
            "speed": np.zeros((b, n, 1)),
            "neighbour_alpha": np.zeros((b, n, d, 2)),
            "sensed_alpha": np.zeros((b, n, k, 2)),
            "sensed_heading": np.zeros((b, n, k)),
            "sensed_mask": np.zeros((b, n, k)),
            "reference_velocity": np.zeros((b, n, 2)),
            "reference_position": np.zeros((b, n, 2)),
            "errors": np.zeros((b, n, 2)),
            "robot_rewards": np.zeros((b, n)),
            "reward": np.zeros(b),
        }
        if qpos is not None and active.any():
            steps = np.minimum(steps, self.m_tab.shape[0] - 1)
            m, md = self.m_tab[steps], self.md_tab[steps]
            # the outputs: a kernels.Observations, as a plain tuple
            kernels.env_observe(active, qpos, qvel, self._index, self._cars, self._readout, m, md,
                                (out["pose4"], out["alpha"], out["wheel_speeds"], out["body_velocity"],
                                 out["speed"][..., 0], out["neighbour_alpha"], out["sensed_alpha"],
                                 out["sensed_heading"], out["sensed_mask"], out["reference_velocity"],
                                 out["reference_position"], out["errors"], out["robot_rewards"],
                                 out["reward"]))  # fmt: skip
        self.values = out
        return out

    def observation(self, steer_state: np.ndarray | None, env: int | None = None) -> dict[str, np.ndarray]:
        """The observation dict in :attr:`keys` order: of environment ``env`` (shapes of the single
        environment), or of all B (``None``: a leading axis B). Values are views of fresh arrays."""
        v = self.values
        sel = slice(None) if env is None else env
        state = None
        if steer_state is not None:
            state = np.array(steer_state, dtype=np.float64).reshape(self.num_envs, self.n, 1)
        single = env is not None
        out = {}
        for key, source, i, cols in self._plan:
            if source == "const":
                out[key] = cols[i].copy() if single else np.repeat(cols[i][None], self.num_envs, axis=0)
            elif source == "steer_state":
                out[key] = state[sel, i]
            else:
                out[key] = v[source][sel, i, cols] if cols is not None else v[source][sel, i]
        return out

    @functools.cached_property
    def _plan(self) -> list[tuple[str, str, int, object]]:
        """For each observation name: the array it is read from, the robot, and the columns (or the
        constant table)."""
        plan = []
        const = {"neighbour_mask": self.mask, "neighbour_offset": self.offsets, "is_leader": self.leader_flag}
        for key in self.keys:
            robot, _, name = key.partition("/")
            i = int(robot[3:])
            if name == "pose":
                plan.append((key, "pose4", i, slice(0, 3)))
            elif name == "steering_angle":
                plan.append((key, "pose4", i, slice(3, 4)))
            elif name in const:
                plan.append((key, "const", i, const[name]))
            elif name == "steer_state":
                plan.append((key, "steer_state", i, None))
            else:
                plan.append((key, name, i, None))
        return plan

    def value(self, key: str, steer_state: np.ndarray | None, env: int = 0) -> np.ndarray:
        """One observation of environment ``env`` (a copy)."""
        source, i, cols = self._plan_of[key]
        if source == "const":
            return cols[i].copy()
        if source == "steer_state":
            return np.array(steer_state[env, i : i + 1], dtype=np.float64)
        arr = self.values[source][env, i]
        return np.array(arr[cols] if cols is not None else arr)

    @functools.cached_property
    def _plan_of(self) -> dict[str, tuple[str, int, object]]:
        return {key: (source, i, cols) for key, source, i, cols in self._plan}
