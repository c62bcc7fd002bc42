"""The (1,1) car-like robot's ideal model: its kinematics, eq. (2), (3), (6), (8)-(10) of the paper,
and its chassis footprint (the box the cars collide with; :func:`footprint`).

Conventions (see ``docs/conventions.md``):

* pose ``(x, y, θ, β)``: rear-axle midpoint [m], heading [rad], front-wheel steering angle [rad];
* inputs ``(v, u)``: ``v`` [1/s] scales the front-wheel speed -- the front-wheel centre moves at
  ``l3·v`` [m/s] along ``θ + β``, the rear-axle midpoint at ``l3·cos β·v``, and the yaw rate is
  ``sin β·v`` -- while ``u = β̇`` [rad/s];
* ``l1`` half rear track, ``l3`` wheelbase, ``e`` distance of the control point α ahead of the front
  wheel along its heading, ``r`` wheel radius, all [m].

Every function is vectorized: pose arrays have shape ``(..., 4)``, per-robot scalars broadcast
against ``pose[..., 0]`` (e.g. ``(N,)`` for N robots, or ``(B, N)`` for B batched simulations).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike


def _check_invertible(l3: np.ndarray, e: np.ndarray) -> None:
    if np.any(l3 == 0) or np.any(e == 0):
        raise ValueError(
            "decoupling matrix A is singular: det A = e·l3 = 0; the control point needs e != 0 "
            "(a point ahead of the front wheel) and a wheelbase l3 != 0"
        )


def alpha(pose: ArrayLike, l3: ArrayLike, e: ArrayLike) -> np.ndarray:
    """Control point α, eq. (6).

    Args:
        pose: ``(..., 4)`` rows ``(x, y, θ, β)`` [m, m, rad, rad].
        l3: wheelbase [m], broadcastable to ``pose[..., 0]``.
        e: control-point offset ahead of the front wheel [m], same broadcasting.

    Returns:
        ``(..., 2)`` α [m].
    """
    pose = np.asarray(pose, dtype=np.float64)
    x, y, th, be = np.moveaxis(pose, -1, 0)
    l3 = np.asarray(l3, dtype=np.float64)
    e = np.asarray(e, dtype=np.float64)
    return np.stack(
        (x + l3 * np.cos(th) + e * np.cos(th + be), y + l3 * np.sin(th) + e * np.sin(th + be)), axis=-1
    )


def decoupling_matrix(theta: ArrayLike, beta: ArrayLike, l3: ArrayLike, e: ArrayLike) -> np.ndarray:
    """Decoupling matrix A(θ, β, l3, e) of eq. (9): ``α̇ = A·(v, u)``.

    Args:
        theta, beta: heading and steering angle [rad], any common shape ``S``.
        l3, e: wheelbase and control-point offset [m], broadcastable to ``S``.

    Returns:
        ``S + (2, 2)``.
    """
    theta, beta, l3, e = np.broadcast_arrays(*(np.asarray(a, dtype=np.float64) for a in (theta, beta, l3, e)))
    c, s, sb = np.cos(theta + beta), np.sin(theta + beta), np.sin(beta)
    return np.stack(
        (
            np.stack((l3 * c - e * sb * s, -e * s), axis=-1),
            np.stack((l3 * s + e * sb * c, e * c), axis=-1),
        ),
        axis=-2,
    )


def decoupling_inverse(theta: ArrayLike, beta: ArrayLike, l3: ArrayLike, e: ArrayLike) -> np.ndarray:
    """Closed-form inverse of A, using det A = e·l3 (eq. 10).

    Returns:
        ``S + (2, 2)`` with ``A⁻¹ = 1/(e·l3) · [[e cos(θ+β), e sin(θ+β)],
        [−l3 sin(θ+β) − e sin β cos(θ+β), l3 cos(θ+β) − e sin β sin(θ+β)]]``.

    Raises:
        ValueError: if any ``e`` or ``l3`` is zero (A is singular there).
    """
    theta, beta, l3, e = np.broadcast_arrays(*(np.asarray(a, dtype=np.float64) for a in (theta, beta, l3, e)))
    _check_invertible(l3, e)
    c, s, sb = np.cos(theta + beta), np.sin(theta + beta), np.sin(beta)
    det = e * l3
    return np.stack(
        (
            np.stack((e * c / det, e * s / det), axis=-1),
            np.stack((-(l3 * s + e * sb * c) / det, (l3 * c - e * sb * s) / det), axis=-1),
        ),
        axis=-2,
    )


def inputs_for_alpha_rate(
    pose: ArrayLike, alpha_rate: ArrayLike, l3: ArrayLike, e: ArrayLike
) -> tuple[np.ndarray, np.ndarray]:
    """Inputs ``(v, u) = A⁻¹(θ, β)·α̇`` that make α move at ``alpha_rate``.

    Args:
        pose: ``(..., 4)``; alpha_rate: ``(..., 2)`` [m/s]; l3, e broadcast to ``pose[..., 0]``.

    Returns:
        ``v`` [1/s] and ``u`` [rad/s], each of shape ``pose.shape[:-1]``.
    """
    pose = np.asarray(pose, dtype=np.float64)
    ad = np.asarray(alpha_rate, dtype=np.float64)
    th, be = pose[..., 2], pose[..., 3]
    l3, e = np.broadcast_arrays(np.asarray(l3, dtype=np.float64), np.asarray(e, dtype=np.float64))
    _check_invertible(l3, e)
    # Written out rather than via decoupling_inverse(...) @ ad: the controller calls this every
    # control step and the element-wise form avoids building (..., 2, 2) temporaries.
    c, s, sb = np.cos(th + be), np.sin(th + be), np.sin(be)
    v = (c * ad[..., 0] + s * ad[..., 1]) / l3
    u = (-(l3 * s + e * sb * c) * ad[..., 0] + (l3 * c - e * sb * s) * ad[..., 1]) / (e * l3)
    return v, u


def alpha_rate(pose: ArrayLike, v: ArrayLike, u: ArrayLike, l3: ArrayLike, e: ArrayLike) -> np.ndarray:
    """α̇ = A(θ, β)·(v, u), eq. (8). Returns ``(..., 2)`` [m/s]."""
    pose = np.asarray(pose, dtype=np.float64)
    a = decoupling_matrix(pose[..., 2], pose[..., 3], l3, e)
    vu = np.stack(np.broadcast_arrays(np.asarray(v, np.float64), np.asarray(u, np.float64)), axis=-1)
    return np.einsum("...ij,...j->...i", a, vu)


def pose_rate(pose: ArrayLike, v: ArrayLike, u: ArrayLike, l3: ArrayLike) -> np.ndarray:
    """Time derivative of the pose, eq. (2) with β̇ = u.

    ``ẋ = l3 cos θ cos β·v``, ``ẏ = l3 sin θ cos β·v``, ``θ̇ = sin β·v``, ``β̇ = u``.

    Returns:
        ``(..., 4)`` [m/s, m/s, rad/s, rad/s].
    """
    pose = np.asarray(pose, dtype=np.float64)
    th, be, v, u, l3 = np.broadcast_arrays(
        pose[..., 2], pose[..., 3], *(np.asarray(a, dtype=np.float64) for a in (v, u, l3))
    )
    speed = l3 * np.cos(be) * v
    return np.stack((speed * np.cos(th), speed * np.sin(th), np.sin(be) * v, u), axis=-1)


def open_loop_steer_rate(beta: ArrayLike, target: ArrayLike, h: float, u_max: ArrayLike) -> np.ndarray:
    """The open loop's steering rate over one step of length ``h`` [s]: toward ``target`` at most at
    ``u_max`` [rad/s], reaching it within the step where it can, ``u = clip((target − β)/h, ±u_max)``.

    The ideal model's steering (the kinematic backend, :func:`carform_mj.kernels.open_loop_entry`):
    with ``u_max = inf`` β jumps to each new target within one step.

    Returns:
        ``(...,)`` u [rad/s].
    """
    beta, target, u_max = (np.asarray(a, dtype=np.float64) for a in (beta, target, u_max))
    return np.minimum(np.maximum((target - beta) / h, -u_max), u_max)


def wheel_rates(beta: ArrayLike, v: ArrayLike, l1: ArrayLike, l3: ArrayLike, r: ArrayLike) -> np.ndarray:
    """Wheel spin rates from eq. (3) with J2 = r·I and the J1 sign fixed (docs/conventions.md).

    The paper's J1 prints ``−l1`` in both rear rows; the rear wheels sit at lateral ±l1, so the
    left (inner for β > 0) wheel rolls at ``(l3 cos β − l1 sin β)·v / r`` and the right one at
    ``(l3 cos β + l1 sin β)·v / r``.

    Returns:
        ``(..., 3)`` rates (rear-left, rear-right, front) [rad/s]; the front wheel turns at
        ``l3·v / r``.
    """
    beta, v, l1, l3, r = np.broadcast_arrays(*(np.asarray(a, dtype=np.float64) for a in (beta, v, l1, l3, r)))
    cb, sb = np.cos(beta), np.sin(beta)
    return np.stack(((l3 * cb - l1 * sb) * v / r, (l3 * cb + l1 * sb) * v / r, l3 * v / r), axis=-1)


def turning_radius(beta: ArrayLike, l3: ArrayLike) -> np.ndarray:
    """Radius of the circle the rear-axle midpoint follows at a constant β: ``l3 / tan β`` [m].

    Signed (positive for a left turn); ``inf`` at β = 0.
    """
    beta = np.asarray(beta, dtype=np.float64)
    with np.errstate(divide="ignore"):
        return np.asarray(l3, dtype=np.float64) / np.tan(beta)


def ackermann_angles(beta: ArrayLike, l1: ArrayLike, l3: ArrayLike) -> np.ndarray:
    """Left and right front-wheel angles of a four-wheel car steering like a centre wheel at β.

    Geometric Ackermann relation with track ``2·l1`` and wheelbase ``l3`` (docs/conventions.md corrects the
    paper's ``2·l1/l3``, which doubles the track): every wheel axis passes through the turning
    centre on the rear-axle line, ``l3·cot β`` to the left of the rear-axle midpoint, so
    ``cot β_left = cot β − l1/l3`` and ``cot β_right = cot β + l1/l3``; for β > 0 the left wheel
    is the inner one. Written with ``atan2`` of sin/cos, regular at β = 0 and continuous for
    ``|β| < π/2``.

    Returns:
        ``(..., 2)`` (β_left, β_right) [rad]; both 0 at β = 0.
    """
    beta, l1, l3 = np.broadcast_arrays(*(np.asarray(a, dtype=np.float64) for a in (beta, l1, l3)))
    s, c = np.sin(beta), np.cos(beta)
    return np.stack((np.arctan2(l3 * s, l3 * c - l1 * s), np.arctan2(l3 * s, l3 * c + l1 * s)), axis=-1)


def ackermann_beta(left: ArrayLike, right: ArrayLike, l1: ArrayLike, l3: ArrayLike) -> np.ndarray:
    """Virtual centre-wheel angle β of two knuckle angles: the inverse of :func:`ackermann_angles`.

    Each knuckle gives β exactly when the steering is in Ackermann geometry; measured angles, which
    a servo holds only approximately, give two estimates that are averaged.
    """
    left, right, l1, l3 = np.broadcast_arrays(
        *(np.asarray(a, dtype=np.float64) for a in (left, right, l1, l3))
    )
    from_left = np.arctan2(l3 * np.sin(left), l3 * np.cos(left) + l1 * np.sin(left))
    from_right = np.arctan2(l3 * np.sin(right), l3 * np.cos(right) - l1 * np.sin(right))
    return (from_left + from_right) / 2


# The chassis collision envelope of the MuJoCo models (robots.robot_spec builds it from these):
# a box over the wheels, beyond the tyres by an overhang front and rear and a margin at the sides.
CHASSIS_OVERHANG = 0.15  # [m] beyond the tyres, front and rear
CHASSIS_SIDE_MARGIN = 0.05  # [m] beyond the tyres, left and right
TYRE_HALF_WIDTH = 0.1  # [m] of the models' tyres


def footprint(l1: ArrayLike, l3: ArrayLike, wheel_radius: ArrayLike) -> np.ndarray:
    """The chassis footprint in the car frame (rear-axle midpoint, x forward), shape ``(..., 3)``:
    centre x, half length, half width [m] of the rectangle the cars collide with."""
    l1, l3, r = (np.asarray(a, dtype=np.float64) for a in (l1, l3, wheel_radius))
    l1, l3, r = np.broadcast_arrays(l1, l3, r)
    return np.stack(
        [l3 / 2, l3 / 2 + r + CHASSIS_OVERHANG, l1 + TYRE_HALF_WIDTH + CHASSIS_SIDE_MARGIN], axis=-1
    )


def footprint_corners(pose: ArrayLike, shape: ArrayLike) -> np.ndarray:
    """World corners ``(..., N, 4, 2)`` of the footprints ``shape`` ``(N, 3)`` at poses ``(..., N, 4)``,
    counter-clockwise from the rear right."""
    pose, shape = np.asarray(pose, dtype=np.float64), np.asarray(shape, dtype=np.float64)
    local = np.array([[-1.0, -1.0], [1.0, -1.0], [1.0, 1.0], [-1.0, 1.0]])
    pts = np.empty((*pose.shape[:-1], 4, 2))
    cx, hl, hw = shape[..., 0, None], shape[..., 1, None], shape[..., 2, None]
    px, py = cx + local[:, 0] * hl, local[:, 1] * hw  # (N, 4) in the car frame
    c, s = np.cos(pose[..., 2:3]), np.sin(pose[..., 2:3])
    pts[..., 0] = pose[..., 0:1] + c * px - s * py
    pts[..., 1] = pose[..., 1:2] + s * px + c * py
    return pts
