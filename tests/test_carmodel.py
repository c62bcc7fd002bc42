"""Closed-form checks of the car-like kinematics (eq. 2, 3, 6, 8-10)."""

import numpy as np
import pytest
from numpy.testing import assert_allclose

from carform_mj import carmodel

RNG = np.random.default_rng(0)


def random_poses(n: int, beta_max: float = 1.2) -> np.ndarray:
    return np.column_stack(
        (
            RNG.uniform(-50, 50, n),
            RNG.uniform(-50, 50, n),
            RNG.uniform(-np.pi, np.pi, n),
            RNG.uniform(-beta_max, beta_max, n),
        )
    )


def test_inverse_is_inverse_and_det_is_e_l3():
    pose = random_poses(200)
    l3 = RNG.uniform(0.5, 4, 200)
    e = RNG.choice([-1, 1], 200) * RNG.uniform(0.1, 2, 200)
    a = carmodel.decoupling_matrix(pose[:, 2], pose[:, 3], l3, e)
    a_inv = carmodel.decoupling_inverse(pose[:, 2], pose[:, 3], l3, e)
    assert a.shape == (200, 2, 2)
    assert_allclose(a @ a_inv, np.broadcast_to(np.eye(2), (200, 2, 2)), atol=1e-12)
    assert_allclose(np.linalg.det(a), e * l3, rtol=1e-12)


def test_inputs_for_alpha_rate_inverts_alpha_rate():
    pose = random_poses(100)
    v, u = RNG.normal(size=100), RNG.normal(size=100)
    ad = carmodel.alpha_rate(pose, v, u, 3.0, 0.5)
    v2, u2 = carmodel.inputs_for_alpha_rate(pose, ad, 3.0, 0.5)
    assert_allclose(v2, v, atol=1e-12)
    assert_allclose(u2, u, atol=1e-12)


@pytest.mark.parametrize(("l3", "e"), [(3.0, 0.0), (0.0, 0.5)])
def test_singular_decoupling_is_a_clear_error(l3, e):
    with pytest.raises(ValueError, match=r"det A = e·l3 = 0"):
        carmodel.decoupling_inverse(0.1, 0.2, l3, e)
    with pytest.raises(ValueError, match=r"e != 0"):
        carmodel.inputs_for_alpha_rate(np.zeros(4), np.zeros(2), l3, e)


def test_alpha_rate_is_the_time_derivative_of_alpha():
    # d/dt α(ξ(t)) along ξ̇ = pose_rate(ξ, v, u) must equal A(θ, β)·(v, u) (eq. 7-9).
    pose = random_poses(50)
    v, u = RNG.normal(size=50), RNG.normal(size=50)
    rate = carmodel.pose_rate(pose, v, u, 3.0)
    h = 1e-6
    fd = (carmodel.alpha(pose + h * rate, 3.0, 0.5) - carmodel.alpha(pose - h * rate, 3.0, 0.5)) / (2 * h)
    assert_allclose(carmodel.alpha_rate(pose, v, u, 3.0, 0.5), fd, rtol=1e-7, atol=1e-7)


def test_alpha_formula():
    pose = np.array([1.0, 2.0, np.pi / 2, np.pi / 2])
    # heading +y, wheel turned to -x: α = (1, 2) + l3 (0, 1) + e (-1, 0)
    assert_allclose(carmodel.alpha(pose, 3.0, 0.5), [0.5, 5.0], atol=1e-12)


def test_straight_line_motion():
    # β = 0: the rear axle moves along θ at l3·v and the heading does not change.
    pose = np.array([1.0, -2.0, 0.7, 0.0])
    rate = carmodel.pose_rate(pose, 2.0, 0.0, 3.0)
    assert_allclose(rate, [6.0 * np.cos(0.7), 6.0 * np.sin(0.7), 0.0, 0.0], atol=1e-12)


def test_constant_beta_circle_closed_form():
    # With β constant, θ(t) = θ0 + sinβ·v·t and the rear axle follows a circle of radius
    # l3/tanβ: x = x0 + R (sin θ − sin θ0), y = y0 − R (cos θ − cos θ0).
    l3, beta, v, th0 = 3.0, 0.3, 1.7, 0.4
    radius = carmodel.turning_radius(beta, l3)
    assert radius == pytest.approx(l3 / np.tan(beta))

    def closed(t):
        th = th0 + np.sin(beta) * v * t
        return np.stack(
            (
                radius * (np.sin(th) - np.sin(th0)),
                -radius * (np.cos(th) - np.cos(th0)),
                th,
                np.full_like(t, beta),
            ),
            axis=-1,
        )

    t = np.linspace(0, 20, 101)
    h = 1e-5
    fd = (closed(t + h) - closed(t - h)) / (2 * h)
    assert_allclose(carmodel.pose_rate(closed(t), v, 0.0, l3), fd, rtol=1e-8, atol=1e-8)
    assert np.isinf(carmodel.turning_radius(0.0, l3))


def test_wheel_rates_rolling_without_slip():
    # Rear wheels at lateral ±l1 roll with the axle speed ∓ yaw rate·l1 (J1 sign fixed).
    beta = RNG.uniform(-1, 1, 40)
    v = RNG.normal(size=40)
    l1, l3, r = 1.5, 3.0, 0.35
    left, right, front = np.moveaxis(carmodel.wheel_rates(beta, v, l1, l3, r), -1, 0)
    axle_speed = l3 * np.cos(beta) * v
    yaw_rate = np.sin(beta) * v
    assert_allclose(left * r, axle_speed - yaw_rate * l1, atol=1e-12)
    assert_allclose(right * r, axle_speed + yaw_rate * l1, atol=1e-12)
    assert_allclose(front * r, l3 * v, atol=1e-12)
    # Turning left (β > 0, v > 0): the left wheel is the inner, slower one.
    assert np.all(carmodel.wheel_rates(0.3, 1.0, l1, l3, r)[0] < carmodel.wheel_rates(0.3, 1.0, l1, l3, r)[1])


def test_ackermann_angles_meet_at_the_turning_centre():
    l1, l3 = 1.5, 3.0
    beta = np.array([-0.6, -0.2, 1e-3, 0.3, 0.7])
    left, right = np.moveaxis(carmodel.ackermann_angles(beta, l1, l3), -1, 0)
    centre_y = l3 / np.tan(beta)  # turning centre on the rear-axle line, signed, +y = left
    # Each wheel at (l3, ±l1) has its axis through the centre: tan(angle) = l3 / (centre_y ∓ l1).
    assert_allclose(np.tan(left), l3 / (centre_y - l1), rtol=1e-12)
    assert_allclose(np.tan(right), l3 / (centre_y + l1), rtol=1e-12)
    # Corrected relation (docs/conventions.md): cot β_o − cot β_i = track / wheelbase = 2 l1 / l3.
    inner = np.where(beta > 0, left, right)
    outer = np.where(beta > 0, right, left)
    assert_allclose(np.abs(1 / np.tan(outer) - 1 / np.tan(inner)), 2 * l1 / l3, rtol=1e-10)
    assert_allclose(carmodel.ackermann_angles(0.0, l1, l3), [0.0, 0.0])


def test_broadcasting_over_batches():
    pose = random_poses(24).reshape(4, 6, 4)
    l3 = np.linspace(1, 3, 6)
    assert carmodel.alpha(pose, l3, 0.5).shape == (4, 6, 2)
    assert carmodel.decoupling_matrix(pose[..., 2], pose[..., 3], l3, 0.5).shape == (4, 6, 2, 2)
    assert carmodel.pose_rate(pose, 1.0, 0.0, l3).shape == (4, 6, 4)
    assert carmodel.wheel_rates(pose[..., 3], 1.0, 1.5, l3, 0.3).shape == (4, 6, 3)
