"""The avoidance field and CBF filter on the spatial grid (kernels.grid_build, grid_candidates) are
the all-pairs scan bit for bit: the same robots within reach, summed (or stacked as constraint rows)
in the same increasing order."""

from __future__ import annotations

import dataclasses
import math

import numba
import numpy as np
import pytest
from numpy.testing import assert_allclose

from carform_mj import carmodel, control, graph, kernels
from carform_mj.control import Controller
from carform_mj.kernels import (
    P_CBF_RATE,
    P_GAIN,
    P_MAX_RATE,
    P_RADIUS,
    P_REACH,
    P_SAFETY,
    P_SWIRL,
    S_TX,
    S_TY,
)

FIELD = control.Avoidance(radius=8.0, safety=3.0, gain=20.0, swirl=0.4, max_rate=6.0)


@numba.njit
def field_all_pairs(scratch, i, p, b):
    """The field as it was: every robot j in turn."""
    big, small, reach = p[P_RADIUS, b, i] ** 2, p[P_SAFETY, b, i] ** 2, p[P_REACH, b, i] ** 2
    px = 0.0
    py = 0.0
    for j in range(scratch.shape[0]):
        dx = scratch[i, S_TX] - scratch[j, S_TX]
        dy = scratch[i, S_TY] - scratch[j, S_TY]
        d2 = dx * dx + dy * dy
        if j != i and d2 < reach:
            den = max(d2 - small, 1e-3 * (big - small))
            coef = 4.0 * (big - d2) * (big - small) / den**3
            px += coef * dx
            py += coef * dy
    cs, sn, gain = math.cos(p[P_SWIRL, b, i]), math.sin(p[P_SWIRL, b, i]), p[P_GAIN, b, i]
    rx = gain * (cs * px - sn * py)
    ry = gain * (sn * px + cs * py)
    norm = math.hypot(rx, ry)
    if norm > p[P_MAX_RATE, b, i]:
        scale = p[P_MAX_RATE, b, i] / norm
        rx *= scale
        ry *= scale
    return rx, ry


@numba.njit
def filter_all_pairs(scratch, rows, i, p, b, ax, ay):
    """The CBF filter as it was, its constraint rows in ``rows``."""
    small, reach = p[P_SAFETY, b, i] ** 2, p[P_REACH, b, i] ** 2
    m = 0
    for j in range(scratch.shape[0]):
        dx = scratch[i, S_TX] - scratch[j, S_TX]
        dy = scratch[i, S_TY] - scratch[j, S_TY]
        d2 = dx * dx + dy * dy
        if j != i and d2 < reach:
            rows[m, 0] = 2.0 * dx
            rows[m, 1] = 2.0 * dy
            rows[m, 2] = -0.5 * p[P_CBF_RATE, b, i] * (d2 - small)
            m += 1
    if m == 0:
        return ax, ay
    return kernels.qp2(ax, ay, rows[:m])


@numba.njit
def both_ways(scratch, p, b, desired, field, cbf, out):
    """Every robot's field and filtered rate, in the law's order, on the grid and on all pairs."""
    rows = np.empty((scratch.shape[0], 3))
    for i in range(scratch.shape[0]):
        ax, ay, rx, ry = desired[i, 0], desired[i, 1], desired[i, 0], desired[i, 1]
        if field:
            gx, gy = kernels.avoidance_field(scratch, i, p, b)
            fx, fy = field_all_pairs(scratch, i, p, b)
            ax, ay, rx, ry = ax + gx, ay + gy, rx + fx, ry + fy
        if cbf:
            ax, ay = kernels.cbf_filter(scratch, i, p, b, ax, ay)
            rx, ry = filter_all_pairs(scratch, rows, i, p, b, rx, ry)
        out[i, 0], out[i, 1], out[i, 2], out[i, 3] = ax, ay, rx, ry


def controller(g: graph.FormationGraph, avoidance: control.Avoidance) -> Controller:
    n = g.n
    limits = {"steer_limit": np.full(n, 0.5), "v_max": np.full(n, 3.0), "u_max": np.full(n, 1.0)}
    geometry = {"l3": np.full(n, 3.0), "e": np.full(n, 0.5)}
    return Controller(
        graph=g, mode="formation", k=1.0, ks=8.0, leader=0, avoidance=avoidance, **geometry, **limits
    )


def group(n: int, rng: np.random.Generator, layout: str) -> np.ndarray:
    """α of n robots: spread, in a crowd (many within reach), on a lattice (exact ties of distance and
    of cell boundaries), or with far outliers."""
    if layout == "spread":
        return rng.uniform(-60, 60, (n, 2))
    if layout == "crowd":
        return rng.normal(0.0, 6.0, (n, 2))
    if layout == "lattice":
        return (
            np.stack(np.meshgrid(np.arange(12), np.arange(-(-n // 12))), -1).reshape(-1, 2)[:n] * 4.0 - 20.0
        )
    points = rng.uniform(-30, 30, (n, 2))
    points[:3] = [[1e7, -1e7], [-5e6, 3e6], [2e5, 2e5 + 1.0]]
    return points


@pytest.mark.parametrize("layout", ["spread", "crowd", "lattice", "outliers"])
@pytest.mark.parametrize(("field", "cbf"), [(True, False), (False, True), (True, True)])
def test_grid_field_and_filter_are_the_all_pairs_scan_bitwise(layout: str, field: bool, cbf: bool) -> None:
    rng = np.random.default_rng(len(layout) + 3 * field + cbf)
    n = 150
    assert n >= kernels.GRID_MIN
    avoidance = dataclasses.replace(FIELD, filter="cbf" if cbf else "none", gain=FIELD.gain if field else 0.0)
    g = graph.FormationGraph.from_shape(n, graph.ring(n), np.zeros((n, 2)))
    ctrl = controller(g, avoidance)
    p = kernels.param_table([ctrl])
    scratch = np.full((n, kernels.SCRATCH), np.nan)  # whatever a caller's np.empty holds
    out = np.empty((n, 4))
    for trial in range(4):
        alpha = group(n, rng, layout)
        scratch[:, S_TX], scratch[:, S_TY] = alpha[:, 0], alpha[:, 1]
        both_ways(scratch, p, 0, rng.normal(0.0, 2.0, (n, 2)), field, cbf, out)
        assert np.array_equal(out[:, :2], out[:, 2:]), (layout, trial)
    near = np.hypot(*(alpha[:, None] - alpha[None]).transpose(2, 0, 1)) < FIELD.reach
    assert near.sum() > n or layout == "outliers"  # robots did meet within reach


def test_non_finite_positions_fall_back_to_all_pairs() -> None:
    n = 80
    g = graph.FormationGraph.from_shape(n, graph.ring(n), np.zeros((n, 2)))
    ctrl = controller(g, dataclasses.replace(FIELD, filter="cbf"))
    p = kernels.param_table([ctrl])
    scratch = np.zeros((n, kernels.SCRATCH))
    alpha = np.random.default_rng(1).normal(0.0, 5.0, (n, 2))
    alpha[7] = np.nan
    scratch[:, S_TX], scratch[:, S_TY] = alpha[:, 0], alpha[:, 1]
    out = np.empty((n, 4))
    both_ways(scratch, p, 0, np.ones((n, 2)), True, True, out)
    np.testing.assert_array_equal(out[:, :2], out[:, 2:])


@pytest.mark.parametrize("filter_", ["none", "cbf"])
def test_large_group_law_equals_the_numpy_reference_call_after_call(filter_: str) -> None:
    """The grid is rebuilt at every law call: successive calls on other positions, through the
    compiled control step, the RK stage and the numpy reference."""
    rng = np.random.default_rng(4)
    n = 100
    shape = graph.grid(10, 10, 8.0)
    g = graph.FormationGraph.from_shape(n, graph.knn(shape, 4), shape)
    ctrl = controller(g, dataclasses.replace(FIELD, filter=filter_))
    law = kernels.CompiledLaw(ctrl)
    p = kernels.param_table([ctrl])
    indptr = np.ascontiguousarray(g.indptr, dtype=np.int64)
    nbr = np.ascontiguousarray(g.edges[:, 0], dtype=np.int64)
    scratch, rate, vu = np.empty((n, kernels.SCRATCH)), np.empty((n, 4)), np.empty((n, 2))
    zeros = np.zeros((1, 1, 2))
    for _ in range(6):
        pose = np.column_stack((shape + rng.normal(0, 3.0, (n, 2)), rng.uniform(-np.pi, np.pi, n),
                                rng.uniform(-0.3, 0.3, n)))  # fmt: skip
        alpha = carmodel.alpha(pose, ctrl.l3, ctrl.e)
        v, u = ctrl.command(pose, pose[:, 3], np.zeros(2), np.zeros(2), alpha)
        got = law.command(pose, pose[:, 3], np.zeros(2), np.zeros(2), alpha)
        assert_allclose(got[:, 0], v, rtol=1e-12, atol=1e-12)
        assert_allclose(got[:, 1], u, rtol=1e-12, atol=1e-12)
        # formation, leader 0, the physical steering angle, the corrected feedforward
        laws = kernels.Laws(p, indptr, nbr, g.offsets[None].copy(), False, 0, kernels.FB_PHYSICAL, False)
        traj = kernels.Trajectory(zeros, zeros)
        kernels.closed_loop_rates(0, pose, laws, p, None, traj, 0, 0, scratch, rate, vu)
        assert_allclose(rate, ctrl.closed_loop_rate(pose, np.zeros(2), np.zeros(2)), rtol=1e-12, atol=1e-12)
