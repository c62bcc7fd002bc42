"""The kinematic backend: batching, segmenting, recording and the paper's Sim 2."""

import dataclasses

import numpy as np
import pytest
from numpy.testing import assert_allclose, assert_array_equal

from carform_mj import runner, scenario
from carform_mj.backends import kinematic as kinematic_backend
from carform_mj.backends.kinematic import integrate


@pytest.fixture(scope="module")
def sim2() -> scenario.Scenario:
    return scenario.load("paper_marching_saturated")


def test_batch_equals_single_runs_bitwise(sim2):
    base = sim2.controller()
    controllers = [base, dataclasses.replace(base, k=2.0), dataclasses.replace(base, ks=3.0)]
    poses = np.stack([sim2.poses, sim2.poses + np.array([1.0, -2.0, 0.1, 0.0]), sim2.poses])
    batch = integrate(controllers, sim2.trajectory, poses, 5.0)
    for b, ctrl in enumerate(controllers):
        single = integrate(ctrl, sim2.trajectory, poses[b], 5.0)
        assert_array_equal(batch.state[b], single.state[0])
        assert_array_equal(batch.control[b], single.control[0])
    assert not np.array_equal(batch.state[0], batch.state[1])


def test_segment_length_does_not_change_the_result(sim2, monkeypatch):
    ref = integrate(sim2.controller(), sim2.trajectory, sim2.poses, 3.0)
    monkeypatch.setattr(kinematic_backend, "SEGMENT_STEPS", 7)  # not a divisor of the record interval
    seg = integrate(sim2.controller(), sim2.trajectory, sim2.poses, 3.0)
    assert_array_equal(seg.state, ref.state)
    assert_array_equal(seg.control, ref.control)


def test_recording_grid_and_first_sample(sim2):
    ctrl = sim2.controller()
    res = integrate(ctrl, sim2.trajectory, sim2.poses, 1.0, dt=5e-4, record_dt=0.05)
    assert_allclose(res.t, np.arange(21) * 0.05)
    assert res.state.shape == (1, 21, 3, 4) and res.control.shape == (1, 21, 3, 2)
    assert_array_equal(res.state[0, 0], sim2.poses)
    m, md = sim2.trajectory.sample(0.0)
    v, u = ctrl.command(sim2.poses, sim2.poses[:, 3], m, md)
    assert_allclose(res.control[0, 0], np.column_stack((v, u)), rtol=1e-12)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [({"dt": 3e-3}, "sim.dt"), ({"record_dt": 0.01, "dt": 1e-3, "duration": 0.015}, "duration")],
)
def test_bad_steps_are_named(sim2, kwargs, match):
    duration = kwargs.pop("duration", 1.0)
    with pytest.raises(ValueError, match=match):
        integrate(sim2.controller(), sim2.trajectory, sim2.poses, duration, **kwargs)


def test_marching_needs_a_trajectory(sim2):
    with pytest.raises(ValueError, match="trajectory"):
        integrate(sim2.controller(), None, sim2.poses, 1.0)


def test_paper_sim2_saturates_then_converges(sim2):
    """Sim 2 with the physical steering angle fed back (our default interpretation): the wheels
    saturate at the start, |β| never exceeds b*, and the group tracks the ellipse afterwards."""
    rollout = runner.simulate(sim2)
    limit = np.pi / 8
    assert np.abs(rollout.pose[..., 3]).max() <= limit
    sat = rollout.saturated
    assert sat[: int(5 / 0.01)].any(axis=1).mean() > 0.9  # the law asks far more than b* at first
    last = rollout.t[np.flatnonzero(sat.any(axis=1))[-1]]
    assert 25.0 < last < 40.0  # 32.3 s here; the paper reports ~93 s (docs/conventions.md)
    err = np.linalg.norm(rollout.error, axis=-1)
    assert err[rollout.t >= 200].max() < 1e-9


def test_parallel_batch_is_bitwise_the_serial_one_at_any_thread_count(sim2):
    import numba

    base = sim2.controller()
    controllers = [dataclasses.replace(base, k=k) for k in (1.0, 2.5, 5.0, 8.0)]
    poses = np.repeat(sim2.poses[None], 4, axis=0)
    serial = integrate(controllers, sim2.trajectory, poses, 2.0, parallel=False)
    threads = numba.get_num_threads()
    try:
        for n in sorted({1, threads}):
            numba.set_num_threads(n)
            par = integrate(controllers, sim2.trajectory, poses, 2.0, parallel=True)
            assert_array_equal(par.state, serial.state)
            assert_array_equal(par.control, serial.control)
    finally:
        numba.set_num_threads(threads)
