"""The physics loop's compiled pieces against their numpy references, and its recording contract."""

from __future__ import annotations

import numpy as np
import pytest
from numpy.testing import assert_allclose

from carform_mj import kernels, scenario, world
from carform_mj.backends import physics


def quat_to_mat(quat: np.ndarray) -> np.ndarray:
    """Rotation matrices ``(M, 3, 3)`` of quaternions ``(M, 4)`` (w, x, y, z), normalized first."""
    w, x, y, z = (quat / np.linalg.norm(quat, axis=-1, keepdims=True)).T
    return np.stack([
        1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
        2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
        2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
    ], axis=-1).reshape(-1, 3, 3)  # fmt: skip


def wheel_slips_numpy(ix: world.WorldIndex, qpos: np.ndarray, qvel: np.ndarray, min_speed: float):
    """The reference of kernels.wheel_slips, vectorized over (T, N, W)."""
    rows, (n, w) = len(qpos), ix.wheel_geom.shape
    pose = world.pose_from_qpos(ix, qpos)
    knuckles = qpos[:, ix.steer_qpos]
    quat = qpos[:, ix.free_qpos[:, None] + np.arange(3, 7)].reshape(-1, 4)
    v_origin = qvel[:, ix.free_dof[:, None] + np.arange(3)]
    omega_local = qvel[:, ix.free_dof[:, None] + np.arange(3, 6)]
    rot = quat_to_mat(quat).reshape(rows, n, 3, 3)
    omega = np.einsum("tnij,tnj->tni", rot, omega_local)
    offset = np.concatenate((ix.wheel_xy, np.zeros((n, w, 1))), axis=-1)
    arm = np.einsum("tnij,nwj->tnwi", rot, offset)
    v_wheel = v_origin[:, :, None] + np.cross(omega[:, :, None], arm)
    delta = np.where(ix.wheel_steer >= 0, knuckles[..., np.maximum(ix.wheel_steer, 0)], 0.0)
    heading = pose[..., 2:3] + delta
    v_long = v_wheel[..., 0] * np.cos(heading) + v_wheel[..., 1] * np.sin(heading)
    v_lat = -v_wheel[..., 0] * np.sin(heading) + v_wheel[..., 1] * np.cos(heading)
    rim = qvel[:, ix.wheel_dof] * ix.wheel_radius[:, None]
    slip = (rim - v_long) / np.maximum(np.maximum(np.abs(v_long), np.abs(rim)), min_speed)
    return slip, np.arctan2(v_lat, np.maximum(np.abs(v_long), min_speed))


@pytest.mark.parametrize("model", ["tricycle", "ackermann"])
def test_compiled_wheel_slips_equal_the_numpy_reference(model: str) -> None:
    sc = scenario.load("paper_marching_saturated")
    sc = sc.replace(vehicle={**sc.table.get("vehicle", {}), "model": model})
    w = world.World.from_scenario(sc)
    ix, rng = w.index, np.random.default_rng(5)
    qpos = np.tile(w.model.qpos0, (64, 1)) + rng.normal(0.0, 0.3, (64, w.model.nq))
    qvel = rng.normal(0.0, 3.0, (64, w.model.nv))
    qvel[:8] *= 1e-3  # slow samples: the 0.1 m/s floor of both ratios
    slip, angle = np.empty((64, *ix.wheel_geom.shape)), np.empty((64, *ix.wheel_geom.shape))
    pose = world.pose_from_qpos(ix, qpos)
    kernels.wheel_slips(
        qpos, qvel, kernels.mj_index(ix), ix.wheel_xy, ix.wheel_radius, pose, 0.1, slip, angle
    )
    ref_slip, ref_angle = wheel_slips_numpy(ix, qpos, qvel, 0.1)
    assert_allclose(slip, ref_slip, rtol=0, atol=1e-12)
    assert_allclose(angle, ref_angle, rtol=0, atol=1e-12)


def test_rollout_slips_are_the_reference_of_its_own_record() -> None:
    sc = scenario.load("paper_marching_saturated").replace(duration=2.0)
    w = world.World.from_scenario(sc)
    qpos, qvel = [], []
    real = physics.Recorder.sample

    def sample(self, qp, qv, force):
        qpos.append(qp[0].copy())
        qvel.append(qv[0].copy())
        real(self, qp, qv, force)

    physics.Recorder.sample = sample
    try:
        with physics.QuietWarnings():
            rollout = physics.run_loop(physics.SingleSim(w), [sc], None, normal_forces=True)[0]
    finally:
        physics.Recorder.sample = real
    slip, angle = wheel_slips_numpy(w.index, np.array(qpos), np.array(qvel), 0.1)
    assert_allclose(rollout.extras["wheel_slip"], slip, rtol=0, atol=1e-12)
    assert_allclose(rollout.extras["wheel_slip_angle"], angle, rtol=0, atol=1e-12)


@pytest.mark.parametrize("persistent", [True, False])
def test_both_batch_kinds_record_the_single_loops_contacts(persistent: bool) -> None:
    # Robots 1 and 3 of Sim 2 touch at 5.73 s; every wheel's normal force is read at every sample. The
    # contact tyre: run_loop's steppers step whole chunks without tyre forces (the slip tyre's loop
    # has its own test in test_tyres.py).
    sc = scenario.load("paper_marching_saturated").replace(duration=6.0, physics={"tyre": "contact"})
    single = physics.simulate(sc)
    model = world.assemble_scenario(sc)[1]
    with physics.QuietWarnings():
        (batched,) = physics.run_loop(physics.BatchSim([model], 1, persistent=persistent), [sc], None,
                                      normal_forces=True)  # fmt: skip
    assert single.extras["car_contacts"].sum() > 0
    for key in ("car_contacts", "wheel_normal_force", "actuator_saturated", "wheel_slip"):
        assert np.array_equal(batched.extras[key], single.extras[key]), key
    assert np.array_equal(batched.pose, single.pose)
