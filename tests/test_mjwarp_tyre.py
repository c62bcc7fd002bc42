"""The slip tyre's Warp kernel (:mod:`carform_mj.mjwarp.tyre`) against its numpy reference
:func:`carform_mj.tyres.tyre_forces_reference`, on MuJoCo Warp Data arrays of the paper's world with
the tricycle and the Ackermann car, several worlds at once, on Warp's CPU device."""

from __future__ import annotations

import numpy as np
import pytest
from numpy.testing import assert_allclose, assert_array_equal

from carform_mj import kernels, scenario, tyres, world

wp = pytest.importorskip("warp")
mjw = pytest.importorskip("mujoco_warp")

from carform_mj.mjwarp import tyre as warp_tyre  # noqa: E402  (imports warp: only where it is installed)

pytestmark = [pytest.mark.slow, pytest.mark.xdist_group("warp")]  # compiled once, on one xdist worker

NWORLD = 4
STIFFNESS = np.array([20.89, 12.0, 30.0, 25.0])  # C_S [1/rad], one per world
FRICTION = np.array([1.0489, 0.7, 1.2, 0.9])  # μ
SENTINEL = 12345.0  # in the rows of xfrc_applied that the kernel must not touch

# Tolerances. The kernel runs in float32 (unit roundoff 6e-8) on float32 inputs, and the reference
# runs in float64 on those same inputs (rounded to float32 first), so the difference is the
# kernel's own rounding. A wheel's force is μ·C_S·Fz/L·u: an error δu [m] in the deflection costs
# C_S/L·δu ≈ 300·δu of μ·Fz, and δu is a few roundoffs of |u| ≤ limit (≈ 0.05 m) and of the slip
# |v|·h (≈ 0.02 m at 10 m/s): ~1e-7·μ·Fz; the heading's rounding (θ ≈ π: 2e-7 rad) turns the force
# by as much. Measured: ≤ 2.1e-7 of each world's force scale μ·max Fz, and of its sliding limit for
# the deflections. RTOL = 1e-5 of those scales leaves a factor 50 for another CPU's libm (sin, cos,
# atan2, exp) and is still far below what a wrong sign, term or branch changes (a good part of
# μ·Fz). The float32 e^x − 1 of the relaxation is checked on its own
# (test_expm1_is_accurate_in_float32): a plain exp(x) − 1 reaches the forces here only at ~1e-6.
# The floors cover worlds or components whose scale is near zero (a car's wheels all unloaded):
# forces 1e-3 N, deflections 1e-9 m (two roundoffs of the sliding limit).
RTOL = 1e-5
FORCE_FLOOR = 1e-3  # [N]
DEFLECTION_FLOOR = 1e-9  # [m]


def paper_world(model: str) -> tuple[world.World, float]:
    """The world of the scenario ``paper_marching_saturated`` (3 cars, the slip tyre by default)
    with every car of ``model``, and its physics step [s]."""
    sc = scenario.load("paper_marching_saturated")
    assert sc.physics.tyre == "slip"
    if model != sc.table["vehicle"]["model"]:
        sc = sc.replace(vehicle={**sc.table["vehicle"], "model": model})
    return world.World.from_scenario(sc), sc.physics.timestep


def states(w: world.World, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """``(qpos, qvel, cfrc_ext, deflection)`` of NWORLD worlds, each taking another branch of the
    kernel, as float32 values (the reference gets them as float64)."""
    m, ix = w.model, w.index
    n, nw = ix.wheel_geom.shape
    qpos = np.tile(w.data.qpos, (NWORLD, 1)) + rng.normal(0.0, 0.05, (NWORLD, m.nq))  # tilted, unnormalized
    qvel = rng.normal(0.0, 3.0, (NWORLD, m.nv))
    cfrc = rng.normal(1000.0, 800.0, (NWORLD, m.nbody, 6))  # some loads negative: wheels off the floor
    deflection = rng.normal(0.0, 0.01, (NWORLD, n, nw, 2))
    lin = ix.free_dof[:, None] + np.arange(3)
    ang = ix.free_dof[:, None] + np.arange(3, 6)
    yaw = np.arctan2(2 * (qpos[:, ix.free_qpos + 3] * qpos[:, ix.free_qpos + 6]),
                     qpos[:, ix.free_qpos + 3] ** 2 - qpos[:, ix.free_qpos + 6] ** 2)  # fmt: skip
    # World 0: random motion; a deflection beyond the sliding limit, and a wheel spun so fast that
    # one step's slip alone passes it: both clipped to the limit.
    deflection[0, 0, 0] = [0.3, -0.2]
    qvel[0, ix.wheel_dof[1, 0]] = 200.0
    # World 1: standing chassis (the free joints at rest): the relaxation's rate is 0, the small-rate
    # branch (the deflection integrates the slip velocity, a spring); the wheels still spin.
    qvel[1, lin] = 0.0
    qvel[1, ang] = 0.0
    # World 2: creeping at 10 cm/s on wheels spinning at 4-7 m/s, steered hard: the relaxation's
    # rate·h ≈ 2e-3, the series branch of its e^x − 1, and one step's slip (≤ 0.014 m) stays inside
    # the sliding limit (0.033 m at this world's C_S).
    qvel[2, lin] = 0.0
    qvel[2, ang] = 0.0
    qvel[2, lin[:, 0]] = 0.1 * np.cos(yaw[2])
    qvel[2, lin[:, 1]] = 0.1 * np.sin(yaw[2])
    qvel[2, ix.wheel_dof] = (
        rng.choice([-1.0, 1.0], (n, nw)) * rng.uniform(4.0, 7.0, (n, nw)) / ix.wheel_radius[:, None]
    )
    deflection[2] *= 0.1
    qpos[2, ix.steer_qpos] = rng.uniform(-0.4, 0.4, ix.steer_qpos.shape)
    # World 3: driving at 8 m/s, yawing, slipping and steered a little, from small deflections: every
    # tyre in Dugoff's linear range (λ ≥ 1).
    deflection[3] *= 0.01
    qvel[3, lin[:, 0]] = 8.0 * np.cos(yaw[3]) + rng.normal(0.0, 0.1, n)
    qvel[3, lin[:, 1]] = 8.0 * np.sin(yaw[3]) + rng.normal(0.0, 0.1, n)
    qvel[3, ang] = rng.normal(0.0, 0.05, (n, 3))
    qvel[3, ix.wheel_dof] = 8.0 / ix.wheel_radius[:, None] * (1.0 + rng.normal(0.0, 0.02, (n, nw)))
    qpos[3, ix.steer_qpos] = rng.uniform(-0.05, 0.05, ix.steer_qpos.shape)
    cfrc[3, w.model.geom_bodyid[ix.wheel_geom[0, 0]], 5] = 0.0  # a wheel just touching the floor
    return (
        qpos.astype(np.float32),
        qvel.astype(np.float32),
        cfrc.astype(np.float32),
        deflection.astype(np.float32),
    )


@pytest.fixture(scope="module", autouse=True)
def cpu():
    with wp.ScopedDevice("cpu"):
        yield


@wp.kernel
def _expm1_of(x: wp.array(dtype=float), out: wp.array(dtype=float)):
    i = wp.tid()
    out[i] = warp_tyre.expm1(x[i])


def test_expm1_is_accurate_in_float32() -> None:
    """Within 2e-6 of the float64 e^x − 1 of the same float32 x, over the relaxation's range
    (x = −|v_long|·h/L) and beyond: a float32 ``exp(x) − 1`` is off by up to 6e-8/|x| (9e-5 where
    the series to x³ would stop, |x| = 1e-3)."""
    x = np.concatenate((-np.geomspace(1e-9, 5.0, 4000), np.geomspace(1e-9, 5.0, 4000))).astype(np.float32)
    out = wp.zeros(x.size, dtype=float)
    wp.launch(_expm1_of, dim=x.size, inputs=[wp.array(x, dtype=float)], outputs=[out])
    assert_allclose(out.numpy(), np.expm1(x.astype(np.float64)), rtol=2e-6, atol=0.0)


@pytest.mark.parametrize("model", ["tricycle", "ackermann"])
def test_warp_tyre_step_equals_the_numpy_reference(model: str) -> None:
    w, h = paper_world(model)
    m, ix = w.model, w.index
    if model == "ackermann":
        assert ix.steer_qpos.shape[1] == 2 and (ix.wheel_steer >= 0).sum() == 2
    qpos, qvel, cfrc, deflection = states(w, np.random.default_rng(11))
    slip = tyres.SlipTyres([m] * NWORLD, [ix] * NWORLD, STIFFNESS, FRICTION, h)
    slip.deflection[:] = deflection
    dev = warp_tyre.DeviceTyres(slip, "cpu")
    assert_array_equal(dev.deflection.numpy(), deflection)

    d = mjw.put_data(m, w.data, nworld=NWORLD)  # a MuJoCo Warp Data: its arrays' shapes and dtypes
    d.qpos.assign(qpos)
    d.qvel.assign(qvel)
    d.cfrc_ext.assign(cfrc)
    d.xfrc_applied.fill_(wp.spatial_vector(*([SENTINEL] * 6)))
    body = slip.wheel_body
    others = np.setdiff1d(np.arange(m.nbody), body.ravel())
    limits = tyres.RELAXATION_LENGTH / (2 * STIFFNESS * kernels.TYRE_MIN_LAMBDA)

    before = deflection
    for step in range(2):  # the second step starts from the deflections the first one left
        dev.launch(d.qpos, d.qvel, d.cfrc_ext, d.xfrc_applied)
        # copies: on the CPU device .numpy() is a view, which the next launch overwrites
        xfrc, after = d.xfrc_applied.numpy().copy(), dev.deflection.numpy().copy()
        assert np.all(xfrc[:, others] == SENTINEL)  # only the wheel bodies' rows are written
        for b in range(NWORLD):
            ref, u = tyres.tyre_forces_reference(ix, body, qpos[b].astype(float), qvel[b].astype(float),
                                                 cfrc[b].astype(float), before[b].astype(float), STIFFNESS[b],
                                                 FRICTION[b], h)  # fmt: skip
            scale = FRICTION[b] * max(cfrc[b, body, 5].max(), 0.0)  # the largest force a wheel can have
            # |height| of the wheel centres, the moment arm: ≤ |z| of the chassis + |wheel centre|
            height = (
                np.abs(qpos[b, ix.free_qpos + 2]).max() + np.linalg.norm(slip.wheel_xyz[b], axis=-1).max()
            )
            where = f"{model}, step {step}, world {b}"
            assert_allclose(xfrc[b][body][..., :3], ref[..., :3], rtol=RTOL,
                            atol=RTOL * scale + FORCE_FLOOR, err_msg=where)  # fmt: skip
            assert_allclose(xfrc[b][body][..., 3:], ref[..., 3:], rtol=RTOL,
                            atol=(RTOL * scale + FORCE_FLOOR) * height, err_msg=where)  # fmt: skip
            assert_allclose(after[b], u, rtol=RTOL, atol=RTOL * limits[b] + DEFLECTION_FLOOR, err_msg=where)
            assert np.abs(ref[..., :2]).max() > 0.01 * scale  # the tyres act
            if step == 0 and b == 0:  # the two clipped wheels of world 0
                assert np.isclose(np.linalg.norm(u, axis=-1), limits[0], rtol=1e-12).sum() >= 2
            if step == 0 and b == 3:  # Dugoff's λ = L / (2·C_S·|u|)
                assert np.all(
                    tyres.RELAXATION_LENGTH / (2 * STIFFNESS[b] * np.linalg.norm(u, axis=-1)) >= 1.0
                )
        before = after


def test_device_tyres_refuses_arrays_of_another_world_count() -> None:
    w, h = paper_world("tricycle")
    slip = tyres.SlipTyres([w.model] * 2, [w.index] * 2, STIFFNESS[:2], FRICTION[:2], h)
    dev = warp_tyre.DeviceTyres(slip, "cpu")
    assert (dev.nworld, dev.ncar) == (2, 3)
    d = mjw.put_data(w.model, w.data, nworld=3)
    with pytest.raises(ValueError, match=r"qpos: shape \(3, 33\), expected \(2, ≥ "):
        dev.launch(d.qpos, d.qvel, d.cfrc_ext, d.xfrc_applied)
