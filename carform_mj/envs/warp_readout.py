"""The learning environments' observations and reward as Warp kernels, into one flat array.

The Warp port of :func:`carform_mj.kernels.env_observe` and of the observation assembly of
:meth:`carform_mj.envs.readout.Readout.observation`, for B environments of one task stepped as the B
worlds of one MuJoCo Warp model, in float32 (MuJoCo Warp's ``float``). Two launches per control
step:

1. :func:`observe`, one thread per environment and robot: robot i's pose ``(x, y, θ)``, β, α (the
   ``alpha`` site ``height`` above the free joint, :func:`carform_mj.kernels.alphas_from_qpos_at`),
   measured v (:func:`carform_mj.kernels.measure_speed`), wheel rates, body velocity, its
   neighbours' relative α, the K nearest robots within the sensing radius (nearest first, ties by
   the lower index), the reference and the error e_i = α_i − α_ref,i with its reward
   exp(−|e_i|²/σ²), all written straight into robot i's columns of the observation row;
2. :func:`reward`, one thread per environment: the mean reward and the mean |e_i| (the vector
   environment's ``info["formation_error"]``).

The observation of an environment is one flat float32 row: the single environment's observation
keys (:attr:`Readout.keys <carform_mj.envs.readout.Readout.keys>`) in order, each key's values
flattened in C order; :func:`observation_layout` gives each key's columns and shape, and
:func:`unflatten` the dict of a host copy.

Numpy and numba references: :class:`carform_mj.envs.readout.Readout` (``compute`` and
``observation``), :func:`carform_mj.kernels.env_observe`, :func:`carform_mj.world.pose_from_qpos`;
tests/test_warp_readout.py compares the kernels with them on the same float32 states. Every
argument of :meth:`DeviceReadout.launch` is a device array (the control step of an environment is
its ``steps`` entry), so the read-out can be captured in a CUDA graph with the physics steps.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import numpy as np
import warp as wp

from carform_mj import kernels
from carform_mj.mjwarp.control import float_array, hypot, int_array, measure_speed, pose_from_qpos

if TYPE_CHECKING:
    from carform_mj.envs.readout import Readout

FIELDS = (
    "pose",
    "steering_angle",
    "alpha",
    "wheel_speeds",
    "body_velocity",
    "speed",
    "neighbour_alpha",
    "neighbour_mask",
    "neighbour_offset",
    "sensed_alpha",
    "sensed_heading",
    "sensed_mask",
    "reference_velocity",
    "reference_position",
    "is_leader",
    "steer_state",
)
"""The per-robot observation names the kernel writes, in the order of the columns of
:func:`field_columns` (the names after ``car{i}/`` in :attr:`Readout.keys`)."""

_F_POSE = wp.constant(FIELDS.index("pose"))
_F_STEERING_ANGLE = wp.constant(FIELDS.index("steering_angle"))
_F_ALPHA = wp.constant(FIELDS.index("alpha"))
_F_WHEEL_SPEEDS = wp.constant(FIELDS.index("wheel_speeds"))
_F_BODY_VELOCITY = wp.constant(FIELDS.index("body_velocity"))
_F_SPEED = wp.constant(FIELDS.index("speed"))
_F_NEIGHBOUR_ALPHA = wp.constant(FIELDS.index("neighbour_alpha"))
_F_NEIGHBOUR_MASK = wp.constant(FIELDS.index("neighbour_mask"))
_F_NEIGHBOUR_OFFSET = wp.constant(FIELDS.index("neighbour_offset"))
_F_SENSED_ALPHA = wp.constant(FIELDS.index("sensed_alpha"))
_F_SENSED_HEADING = wp.constant(FIELDS.index("sensed_heading"))
_F_SENSED_MASK = wp.constant(FIELDS.index("sensed_mask"))
_F_REFERENCE_VELOCITY = wp.constant(FIELDS.index("reference_velocity"))
_F_REFERENCE_POSITION = wp.constant(FIELDS.index("reference_position"))
_F_IS_LEADER = wp.constant(FIELDS.index("is_leader"))
_F_STEER_STATE = wp.constant(FIELDS.index("steer_state"))


def _field_shapes(readout: Readout) -> dict[str, tuple[int, ...]]:
    """Each field's per-environment shape (:meth:`Readout.observation` with ``env`` given)."""
    d, k, w = readout.slots.shape[1], readout.sensed, readout.wheel_dof.shape[1]
    return {
        "pose": (3,),
        "steering_angle": (1,),
        "alpha": (2,),
        "wheel_speeds": (w,),
        "body_velocity": (3,),
        "speed": (1,),
        "neighbour_alpha": (d, 2),
        "neighbour_mask": (d,),
        "neighbour_offset": (d, 2),
        "sensed_alpha": (k, 2),
        "sensed_heading": (k,),
        "sensed_mask": (k,),
        "reference_velocity": (2,),
        "reference_position": (2,),
        "is_leader": (1,),
        "steer_state": (1,),
    }


def _split_key(key: str, n: int) -> tuple[int, str]:
    """``car{i}/{name}`` as ``(i, name)``, the way :attr:`Readout._plan` reads it."""
    robot, _, name = key.partition("/")
    if not robot.startswith("car") or not robot[3:].isdigit() or int(robot[3:]) >= n or name not in FIELDS:
        raise ValueError(f"observation key {key!r}: expected car<i>/<name>, i < {n}, name one of {FIELDS}")
    return int(robot[3:]), name


def observation_layout(readout: Readout) -> dict[str, tuple[slice, tuple[int, ...]]]:
    """Where each observation key lies in a row of the flat observation array.

    Args:
        readout: the task's read-out (its :attr:`~carform_mj.envs.readout.Readout.keys`, the single
            environment's observation names in its spec's order).

    Returns:
        ``key -> (columns, shape)`` in key order: the key's column slice in a row ``(D,)`` and its
        per-environment shape (that of ``readout.observation(state, env)[key]``); the keys' columns
        are consecutive, so D is the last slice's stop.

    Raises:
        ValueError: for a key that is not ``car<i>/<name>`` with a name of :data:`FIELDS`.
    """
    shapes = _field_shapes(readout)
    layout: dict[str, tuple[slice, tuple[int, ...]]] = {}
    start = 0
    for key in readout.keys:
        _, name = _split_key(key, readout.n)
        shape = shapes[name]
        size = math.prod(shape)
        layout[key] = (slice(start, start + size), shape)
        start += size
    return layout


def field_columns(readout: Readout) -> np.ndarray:
    """``(N, len(FIELDS))`` int32: robot i's first column of each field in an observation row, −1 where
    the task does not observe it (the table :func:`observe` writes by)."""
    columns = np.full((readout.n, len(FIELDS)), -1, dtype=np.int32)
    for key, (cols, _) in observation_layout(readout).items():
        i, name = _split_key(key, readout.n)
        columns[i, FIELDS.index(name)] = cols.start
    return columns


def unflatten(obs: np.ndarray, layout: dict[str, tuple[slice, tuple[int, ...]]]) -> dict[str, np.ndarray]:
    """The observation dict of flat rows: ``obs`` ``(B, D)`` (a host copy of :attr:`DeviceReadout.obs`)
    as ``key -> (B, *shape)`` views, in :func:`observation_layout`'s order."""
    return {key: obs[:, cols].reshape(obs.shape[0], *shape) for key, (cols, shape) in layout.items()}


@wp.func
def _robot(
    qpos: wp.array2d(dtype=float), b: int, j: int, free_qpos: wp.array(dtype=int),
    steer_qpos: wp.array2d(dtype=int), ackermann: int, l1: wp.array(dtype=float), l3: wp.array(dtype=float),
    e: wp.array(dtype=float), height: wp.array(dtype=float),
) -> wp.vec4:  # fmt: skip
    """Robot j of environment b: ``(θ, β, α_x, α_y)`` [rad, rad, m, m]
    (:func:`carform_mj.kernels.poses_from_qpos`, :func:`carform_mj.kernels.alpha_of_free_joint`)."""
    a = free_qpos[j]
    qw = qpos[b, a + 3]
    qx = qpos[b, a + 4]
    qy = qpos[b, a + 5]
    qz = qpos[b, a + 6]
    # The yaw of the quaternion as it is (exact for any norm), α of the normalized one (as MuJoCo).
    pose = pose_from_qpos(qpos, b, free_qpos, steer_qpos, j, ackermann, l1[j], l3[j])
    th = pose[2]
    beta = pose[3]
    norm = wp.sqrt(qw * qw + qx * qx + qy * qy + qz * qz)
    qw = qw / norm
    qx = qx / norm
    qy = qy / norm
    qz = qz / norm
    r00 = 1.0 - 2.0 * (qy * qy + qz * qz)
    r01 = 2.0 * (qx * qy - qw * qz)
    r02 = 2.0 * (qx * qz + qw * qy)
    r10 = 2.0 * (qx * qy + qw * qz)
    r11 = 1.0 - 2.0 * (qx * qx + qz * qz)
    r12 = 2.0 * (qy * qz - qw * qx)
    # The site's offset in the chassis frame: (l3 + e cos β, e sin β, height); Ackermann: (l3, 0,
    # height), then e along θ + β. The height term is how roll and pitch move α in the plane.
    vx = float(l3[j])
    vy = float(0.0)
    if ackermann == 0:
        vx = l3[j] + e[j] * wp.cos(beta)
        vy = e[j] * wp.sin(beta)
    h = height[j]
    ax = qpos[b, a] + r00 * vx + r01 * vy + r02 * h
    ay = qpos[b, a + 1] + r10 * vx + r11 * vy + r12 * h
    if ackermann != 0:
        ax += e[j] * wp.cos(th + beta)
        ay += e[j] * wp.sin(th + beta)
    return wp.vec4(th, beta, ax, ay)


@wp.func
def _put(obs: wp.array2d(dtype=float), b: int, column: int, k: int, value: float):
    """``obs[b, column + k] = value`` where the field is observed (``column`` ≥ 0)."""
    if column >= 0:
        obs[b, column + k] = value


@wp.kernel
def observe(
    active: wp.array(dtype=int),
    qpos: wp.array2d(dtype=float),
    qvel: wp.array2d(dtype=float),
    steps: wp.array(dtype=int),
    steer_state: wp.array2d(dtype=float),
    free_qpos: wp.array(dtype=int),
    free_dof: wp.array(dtype=int),
    steer_qpos: wp.array2d(dtype=int),
    wheel_dof: wp.array2d(dtype=int),
    ackermann: int,
    l1: wp.array(dtype=float),
    l3: wp.array(dtype=float),
    e: wp.array(dtype=float),
    height: wp.array(dtype=float),
    slots: wp.array2d(dtype=int),
    mask: wp.array2d(dtype=float),
    offsets: wp.array3d(dtype=float),
    anchor: wp.array2d(dtype=float),
    leader_flag: wp.array(dtype=float),
    m_tab: wp.array2d(dtype=float),
    md_tab: wp.array2d(dtype=float),
    marching: int,
    leader: int,
    sigma: float,
    radius: float,
    nslots: int,
    nsensed: int,
    nwheels: int,
    columns: wp.array2d(dtype=int),
    obs: wp.array2d(dtype=float),
    errors: wp.array3d(dtype=float),
    robot_rewards: wp.array2d(dtype=float),
):
    """Robot i of environment b, where ``active[b]`` ``(B,)`` is nonzero: its observations into its
    columns (``columns[i]``, :func:`field_columns`) of ``obs[b]`` ``(B, D)``, its error ``errors[b, i]``
    ``(B, N, 2)`` [m] and reward ``robot_rewards[b, i]`` ``(B, N)``, from ``qpos`` ``(B, nq)``, ``qvel``
    ``(B, nv)``, the anti-windup state ``steer_state`` ``(B, N)`` [rad] and m(t), ṁ(t) at row
    ``min(steps[b], T − 1)`` of ``m_tab``, ``md_tab`` ``(T, 2)``. The rows of inactive environments
    are left as they are. Launch ``dim=(B, N)``.

    Threads do not wait for each other, so each one computes the α of the robots it reads itself
    (:func:`_robot`: the same float32 operations on the same inputs, the value robot j's own thread
    writes)."""
    b, i = wp.tid()
    if active[b] == 0:
        return
    n = free_qpos.shape[0]
    own = _robot(qpos, b, i, free_qpos, steer_qpos, ackermann, l1, l3, e, height)
    th = own[0]
    beta = own[1]
    ax = own[2]
    ay = own[3]
    a = free_qpos[i]
    d = free_dof[i]
    ct = wp.cos(th)
    st = wp.sin(th)
    vx = qvel[b, d]
    vy = qvel[b, d + 1]
    yaw_rate = qvel[b, d + 5]
    speed = measure_speed(qvel, b, d, th, beta, l3[i])

    col = columns[i, _F_POSE]
    _put(obs, b, col, 0, qpos[b, a])
    _put(obs, b, col, 1, qpos[b, a + 1])
    _put(obs, b, col, 2, th)
    _put(obs, b, columns[i, _F_STEERING_ANGLE], 0, beta)
    col = columns[i, _F_ALPHA]
    _put(obs, b, col, 0, ax)
    _put(obs, b, col, 1, ay)
    col = columns[i, _F_WHEEL_SPEEDS]
    for w in range(nwheels):
        _put(obs, b, col, w, qvel[b, wheel_dof[i, w]])
    col = columns[i, _F_BODY_VELOCITY]  # the world-frame velocity in the chassis frame, the yaw rate
    _put(obs, b, col, 0, ct * vx + st * vy)
    _put(obs, b, col, 1, -st * vx + ct * vy)
    _put(obs, b, col, 2, yaw_rate)
    _put(obs, b, columns[i, _F_SPEED], 0, speed)
    _put(obs, b, columns[i, _F_STEER_STATE], 0, steer_state[b, i])
    _put(obs, b, columns[i, _F_IS_LEADER], 0, leader_flag[i])

    # The graph neighbours' α_j − α_i (0 in padded slots), with the slots' constant mask and c_ji:
    # rewritten every step, as the buffer is shared between steps and environments are reset.
    col_alpha = columns[i, _F_NEIGHBOUR_ALPHA]
    col_mask = columns[i, _F_NEIGHBOUR_MASK]
    col_offset = columns[i, _F_NEIGHBOUR_OFFSET]
    for k in range(nslots):
        j = slots[i, k]
        nx = float(0.0)
        ny = float(0.0)
        if j >= 0:
            other = _robot(qpos, b, j, free_qpos, steer_qpos, ackermann, l1, l3, e, height)
            nx = other[2] - ax
            ny = other[3] - ay
        _put(obs, b, col_alpha, 2 * k, nx)
        _put(obs, b, col_alpha, 2 * k + 1, ny)
        _put(obs, b, col_mask, k, mask[i, k])
        _put(obs, b, col_offset, 2 * k, offsets[i, k, 0])
        _put(obs, b, col_offset, 2 * k + 1, offsets[i, k, 1])

    # The sensed robots: K passes of a selection over j, as env_observe's. Its "taken" set is, after
    # each pass, every candidate up to the one just chosen in the order (d², j), so a pass takes the
    # least (d², j) after the last one chosen: the nearest robot not yet taken, the lower index of
    # equals. Padding (none left): 0, 0, 0.
    big = radius * radius
    col_alpha = columns[i, _F_SENSED_ALPHA]
    col_heading = columns[i, _F_SENSED_HEADING]
    col_mask = columns[i, _F_SENSED_MASK]
    last = int(-1)
    last_d2 = float(-1.0)
    for k in range(nsensed):
        best = int(-1)
        best_d2 = float(0.0)
        best_x = float(0.0)
        best_y = float(0.0)
        best_th = float(0.0)
        for j in range(n):
            if j != i:
                other = _robot(qpos, b, j, free_qpos, steer_qpos, ackermann, l1, l3, e, height)
                dx = other[2] - ax
                dy = other[3] - ay
                d2 = dx * dx + dy * dy
                later = d2 > last_d2 or (d2 == last_d2 and j > last)
                if d2 < big and later and (best < 0 or d2 < best_d2):
                    best = j
                    best_d2 = d2
                    best_x = dx
                    best_y = dy
                    best_th = other[0]
        heading = float(0.0)
        seen = float(0.0)
        if best >= 0:
            last = best
            last_d2 = best_d2
            turn = best_th - th
            heading = wp.atan2(wp.sin(turn), wp.cos(turn))
            seen = 1.0
        _put(obs, b, col_alpha, 2 * k, best_x)
        _put(obs, b, col_alpha, 2 * k + 1, best_y)
        _put(obs, b, col_heading, k, heading)
        _put(obs, b, col_mask, k, seen)

    # The reference: marching m(t) + anchor_i (ṁ to every robot, m to the leader), formation the
    # α-centroid + the shape's anchor_i.
    rx = float(0.0)
    ry = float(0.0)
    ref_vx = float(0.0)
    ref_vy = float(0.0)
    ref_px = float(0.0)
    ref_py = float(0.0)
    if marching != 0:
        row = wp.min(steps[b], m_tab.shape[0] - 1)
        rx = m_tab[row, 0] + anchor[i, 0]
        ry = m_tab[row, 1] + anchor[i, 1]
        ref_vx = md_tab[row, 0]
        ref_vy = md_tab[row, 1]
        if i == leader:
            ref_px = m_tab[row, 0]
            ref_py = m_tab[row, 1]
    else:
        cx = float(0.0)
        cy = float(0.0)
        for j in range(n):
            other = _robot(qpos, b, j, free_qpos, steer_qpos, ackermann, l1, l3, e, height)
            cx += other[2]
            cy += other[3]
        rx = cx / float(n) + anchor[i, 0]
        ry = cy / float(n) + anchor[i, 1]
    col = columns[i, _F_REFERENCE_VELOCITY]
    _put(obs, b, col, 0, ref_vx)
    _put(obs, b, col, 1, ref_vy)
    col = columns[i, _F_REFERENCE_POSITION]
    _put(obs, b, col, 0, ref_px)
    _put(obs, b, col, 1, ref_py)
    ex = ax - rx
    ey = ay - ry
    errors[b, i, 0] = ex
    errors[b, i, 1] = ey
    robot_rewards[b, i] = wp.exp(-(ex * ex + ey * ey) / (sigma * sigma))


@wp.kernel
def reward(
    active: wp.array(dtype=int),
    errors: wp.array3d(dtype=float),
    robot_rewards: wp.array2d(dtype=float),
    mean_reward: wp.array(dtype=float),
    formation_error: wp.array(dtype=float),
):
    """Environment b, where ``active[b]`` is nonzero: ``mean_reward[b]`` the mean of
    ``robot_rewards[b]`` ``(B, N)`` and ``formation_error[b]`` the mean |e_i| [m] of ``errors[b]``
    ``(B, N, 2)``. After :func:`observe`; ``dim=B``."""
    b = wp.tid()
    if active[b] == 0:
        return
    n = robot_rewards.shape[1]
    total = float(0.0)
    error = float(0.0)
    for i in range(n):
        total += robot_rewards[b, i]
        error += hypot(errors[b, i, 0], errors[b, i, 1])
    mean_reward[b] = total / float(n)
    formation_error[b] = error / float(n)


def _at_least_one_column(a: np.ndarray, fill: float) -> np.ndarray:
    """``a`` ``(N, D, ...)`` padded to D = 1 with ``fill`` where D is 0, so that no table is empty."""
    if a.shape[1] > 0:
        return a
    return np.full((a.shape[0], 1, *a.shape[2:]), fill, dtype=a.dtype)


class DeviceReadout:
    """The observation and reward read-out of a :class:`~carform_mj.envs.readout.Readout`'s B
    environments on a warp device.

    The read-out's constant tables (the robots' addresses, the cars' geometry, the neighbour slots
    with their mask and offsets, the reference anchors, m(t) and ṁ(t), the leader flag) are copied
    once, in float32 (addresses int32); the outputs are device arrays that every :meth:`launch`
    overwrites in the rows of the active environments.

    Args:
        readout: the task's read-out (``task.make_readout(B)``).
        device: the warp device (``None``: warp's current one).

    Attributes:
        num_envs, num_robots: B, N.
        layout: :func:`observation_layout` of ``readout``.
        size: D, the observation row's length.
        obs: ``(B, D)`` float32, the observations (:attr:`layout`).
        errors: ``(B, N, 2)`` e_i = α_i − α_ref,i [m].
        robot_rewards: ``(B, N)`` exp(−|e_i|²/σ²).
        reward: ``(B,)`` their mean.
        formation_error: ``(B,)`` the mean |e_i| [m].
    """

    def __init__(self, readout: Readout, device: wp.context.Device | str | None = None) -> None:
        self.device = wp.get_device(device)
        self.num_envs, self.num_robots = nb, n = readout.num_envs, readout.n
        self.layout = observation_layout(readout)
        self.size = sum(math.prod(shape) for _, shape in self.layout.values())
        free_qpos, free_dof, steer_qpos, _, wheel_dof, _, _, ackermann = kernels.mj_index(readout.index)
        cars = kernels.cars([readout.index])  # one row: every environment has the same cars
        f, i = (lambda a: float_array(a, self.device)), (lambda a: int_array(a, self.device))
        # Where the state arrays must reach: the free joints' 7 qpos and 6 dofs, steering and wheels.
        self._needs = (
            int(max(free_qpos.max() + 7, steer_qpos.max() + 1)),
            int(max(free_dof.max() + 6, wheel_dof.max() + 1)),
        )
        self.obs = wp.zeros((nb, self.size), dtype=float, device=self.device)
        self.errors = wp.zeros((nb, n, 2), dtype=float, device=self.device)
        self.robot_rewards = wp.zeros((nb, n), dtype=float, device=self.device)
        self.reward = wp.zeros(nb, dtype=float, device=self.device)
        self.formation_error = wp.zeros(nb, dtype=float, device=self.device)
        marching = int(readout.marching)
        self._observe = [
            None,  # active
            None,  # qpos
            None,  # qvel
            None,  # steps
            None,  # steer_state
            i(free_qpos),
            i(free_dof),
            i(steer_qpos),
            i(wheel_dof),
            int(ackermann),
            f(cars.l1[0]),
            f(cars.l3[0]),
            f(cars.e[0]),
            f(readout.height),
            i(_at_least_one_column(readout.slots, -1)),
            f(_at_least_one_column(readout.mask, 0.0)),
            f(_at_least_one_column(readout.offsets, 0.0)),
            f(readout.anchor),
            f(readout.leader_flag[:, 0]),
            f(readout.m_tab),
            f(readout.md_tab),
            marching,
            int(readout.leader),
            float(readout.sigma),
            float(readout.radius),
            int(readout.slots.shape[1]),
            int(readout.sensed),
            int(wheel_dof.shape[1]),
            i(field_columns(readout)),
            self.obs,
            self.errors,
            self.robot_rewards,
        ]
        self._reward = [None, self.errors, self.robot_rewards, self.reward, self.formation_error]

    def launch(self, active: wp.array, qpos: wp.array, qvel: wp.array, steps: wp.array,
               steer_state: wp.array) -> None:  # fmt: skip
        """The observations, errors and rewards of the active environments, from their state.

        Args:
            active: ``(B,)`` int32, nonzero for the environments to read (the others' rows are left
                as they are).
            qpos, qvel: ``(B, nq)``, ``(B, nv)`` float32, a MuJoCo Warp Data's ``qpos`` and ``qvel``.
            steps: ``(B,)`` int32, each environment's control step (m(t), ṁ(t) at row
                ``min(steps[b], T − 1)`` of the read-out's tables).
            steer_state: ``(B, N)`` float32, the anti-windup states [rad] (inputs action mode; any
                values, e.g. zeros, where the task does not observe them).

        Raises:
            ValueError: where an array has another number of environments, robots or too few
                columns for the addresses.
        """
        nb, n = self.num_envs, self.num_robots
        for name, arr, shape in (("active", active, (nb,)), ("steps", steps, (nb,)),
                                 ("steer_state", steer_state, (nb, n))):  # fmt: skip
            if tuple(arr.shape) != shape:
                raise ValueError(f"{name}: shape {tuple(arr.shape)}, expected {shape}")
        for name, arr, need in (("qpos", qpos, self._needs[0]), ("qvel", qvel, self._needs[1])):
            if arr.ndim != 2 or arr.shape[0] != nb or arr.shape[1] < need:
                raise ValueError(f"{name}: shape {tuple(arr.shape)}, expected ({nb}, ≥ {need})")
        self._observe[:5] = [active, qpos, qvel, steps, steer_state]
        self._reward[0] = active
        wp.launch(observe, dim=(nb, n), inputs=self._observe, device=self.device)
        wp.launch(reward, dim=nb, inputs=self._reward, device=self.device)
