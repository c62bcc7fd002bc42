"""The environments' read-out as Warp kernels (:mod:`carform_mj.envs.warp_readout`) against the numba
read-out (:class:`carform_mj.envs.readout.Readout`, ``compute`` and ``observation``) on the same float32
states of real tasks: marching and formation, sensing, the inputs and raw action modes, the tricycle
and the Ackermann car, padded neighbour slots, ties among the sensed robots; on Warp's CPU device."""

from __future__ import annotations

import functools

import numpy as np
import pytest
from numpy.testing import assert_allclose, assert_array_equal

from carform_mj import envs, mjwarp, scenario
from carform_mj.envs import defaults

wp = pytest.importorskip("warp")
if not mjwarp.available():  # pragma: no cover - depends on the installed extra
    pytest.skip("needs MuJoCo Warp (warp-lang and mujoco-warp)", allow_module_level=True)

from carform_mj.envs import warp_readout as warp_readout  # noqa: E402  (imports warp: only where it is installed)

pytestmark = [pytest.mark.slow, pytest.mark.xdist_group("warp")]  # compiled once, on one xdist worker

B = 5
INACTIVE = 2  # this environment's rows must keep the sentinel
TIES = 3  # formation: this environment's robots sit on a grid, at exactly equal distances
SENTINEL = 12345.0

# Tolerances. The kernels run in float32 on float32 states, the numba read-out in float64 on the same
# states, so the difference is the kernels' own rounding: a few ulps (6e-8 relative) of each
# quantity's scale. That scale is the value itself (at least 1) for what is read or copied (pose,
# β, wheel rates, m(t), ṁ(t), the headings), the positions' (max |α| of the environment: up to 100 m
# in marching, where m(t) has gone round its ellipse) for α and the differences of positions
# (relative α, the errors, |e|), the velocities' (max |qvel|) for the body velocity and the measured
# speed (sums of products of qvel). Measured over 30 seeds of these states: ≤ 3.9e-7 of those
# scales (a sensed heading, θ_j − θ_i near ±π), ≤ 2.2e-7 for everything else; RTOL = 5e-6 leaves a
# factor 13 for another CPU's libm and is still far below what a wrong term, sign, row or robot
# changes (a good part of the scale). The rewards exp(−|e|²/σ²) are absolute: measured ≤ 4.6e-7,
# allowed 1e-5. The masks and the leader flag are equal: which robots are sensed is decided alike.
RTOL = 5e-6
REWARD_ATOL = 1e-5
POSITION = ("alpha", "neighbour_alpha", "sensed_alpha")  # positions and their differences
VELOCITY = ("body_velocity", "speed")
EXACT = ("neighbour_mask", "sensed_mask", "is_leader")


@pytest.fixture(scope="module", autouse=True)
def cpu():
    """Every test on warp's CPU device, where a run is repeatable bit for bit, GPU or not."""
    with wp.ScopedDevice("cpu"):
        yield


def _ackermann(sc: scenario.Scenario) -> scenario.Scenario:
    return sc.replace(vehicle={**sc.table["vehicle"], "model": "ackermann"})


CASES = {
    # the default marching task: 3 cars, inputs mode (steer_state), 2 sensed slots within 12 m
    "marching": ("marching", lambda: None, {}),
    # the default formation task: 6 cars on a ring, inputs mode, 5 sensed slots, the α-centroid
    "formation": ("formation", lambda: None, {}),
    # fewer sensed slots than candidates, among equals (the ties' environment): which ones are kept
    "formation_3_sensed": ("formation", lambda: None, {"sensed_robots": 3, "sensing_radius": 11.0,
                                                       "action_mode": "raw"}),
    # Ackermann cars (two knuckles, four wheels), raw mode (no steer_state), 10 cars: padded slots
    "formation_wedge_ackermann": ("formation", lambda: _ackermann(scenario.load("formation_wedge")),
                                  {"action_mode": "raw"}),
    "marching_ackermann": ("marching", lambda: _ackermann(defaults.marching_near_slots()), {}),
}  # fmt: skip


@functools.cache
def _env(case: str):
    task_name, make_scenario, options = CASES[case]
    sc = make_scenario()
    env = envs.load(task_name, random_state=0, **options) if sc is None else envs.load(
        task_name, scenario=sc, random_state=0, **options)  # fmt: skip
    env.reset()  # the observation keys: the spec's order
    return env


def _quaternion(yaw: np.ndarray, pitch: np.ndarray, roll: np.ndarray) -> np.ndarray:
    """``(..., 4)`` (w, x, y, z) of R_z(yaw)·R_y(pitch)·R_x(roll)."""
    cy, sy = np.cos(yaw / 2), np.sin(yaw / 2)
    cp, sp = np.cos(pitch / 2), np.sin(pitch / 2)
    cr, sr = np.cos(roll / 2), np.sin(roll / 2)
    return np.stack([cy * cp * cr + sy * sp * sr, cy * cp * sr - sy * sp * cr,
                     cy * sp * cr + sy * cp * sr, sy * cp * cr - cy * sp * sr], axis=-1)  # fmt: skip


def _states(env, readout, rng: np.random.Generator):
    """``(qpos, qvel, steps, steer_state)`` of B environments, float32: the reset state with every car
    moved by ~1 m, turned to a random heading, tilted a little (so that the α site's height counts),
    its quaternion not quite normalized, steered and moving at random; in marching each environment's
    cars follow m(t) to its step, so that the errors and rewards are those of a formation near its
    reference. The steps include 0, T − 1 and beyond T."""
    ix = env.task.index
    n, a = ix.num_robots, ix.free_qpos
    t = readout.m_tab.shape[0]
    qpos = np.tile(env.physics.data.qpos, (B, 1))
    qvel = rng.normal(0.0, 2.0, (B, env.physics.data.qvel.size))
    steps = rng.integers(1, t + 50, B)
    steps[0], steps[1], steps[-1] = 0, t - 1, t + 40
    qpos[:, a] += rng.normal(0.0, 1.0, (B, n))
    qpos[:, a + 1] += rng.normal(0.0, 1.0, (B, n))
    if readout.marching:
        shift = readout.m_tab[np.minimum(steps, t - 1)] - readout.m_tab[0]
        qpos[:, a] += shift[:, :1]
        qpos[:, a + 1] += shift[:, 1:]
    quat = _quaternion(rng.uniform(-np.pi, np.pi, (B, n)), rng.normal(0.0, 0.05, (B, n)),
                       rng.normal(0.0, 0.05, (B, n)))  # fmt: skip
    quat *= rng.uniform(0.98, 1.02, (B, n, 1))
    qpos[:, a[:, None] + np.arange(3, 7)] = quat
    qpos[:, ix.steer_qpos] = rng.uniform(-0.4, 0.4, (B, *ix.steer_qpos.shape))
    if not readout.marching:  # the ties: level cars at exactly 8 m and √128 m of each other
        grid = np.array([(0, 0), (8, 0), (-8, 0), (0, 8), (0, -8), (8, 8)], dtype=float)
        qpos[TIES, a[:6]] = grid[:, 0]
        qpos[TIES, a[:6] + 1] = grid[:, 1]
        qpos[TIES, a[:, None] + np.arange(3, 7)] = [1.0, 0.0, 0.0, 0.0]
        qpos[TIES, ix.steer_qpos] = 0.0
        if n > 6:  # the others well out of the sensing radius
            qpos[TIES, a[6:]] = 100.0 + 30.0 * np.arange(n - 6)
    steer_state = rng.normal(0.0, 0.3, (B, n))
    return (qpos.astype(np.float32), qvel.astype(np.float32), steps.astype(np.int32),
            steer_state.astype(np.float32))  # fmt: skip


def _within(got: np.ndarray, ref: np.ndarray, scale: np.ndarray | float, tol: float, what: str) -> float:
    """Assert ``|got − ref| ≤ tol·scale`` (``scale`` broadcast); returns the worst ``|got − ref| / scale``."""
    ratio = np.abs(got - ref) / scale
    worst = float(ratio.max(initial=0.0))
    assert worst <= tol, (
        f"{what}: off by {worst:.3g} of its scale at {np.unravel_index(ratio.argmax(), ratio.shape)}"
    )
    return worst


def _separated(alpha: np.ndarray, radius: float) -> None:
    """The sensing decisions of float32 and float64 agree only where no squared distance lies within
    rounding of the radius², nor of another one among the robots sensed: assert that of the states
    ``alpha`` (B, N, 2) (exact ties are fine). Rounding: 1e-5 of (the positions' scale)², some 100
    float32 ulps of the squared distances."""
    d2 = ((alpha[:, None, :, :] - alpha[:, :, None, :]) ** 2).sum(-1)  # (B, N, N): d2[b, i, j]
    scale = (np.abs(alpha).max(axis=(1, 2)) ** 2 + radius**2)[:, None, None]
    near_radius = np.abs(d2 - radius**2) < 1e-5 * scale
    inside = d2 < radius**2
    np.einsum("bii->bi", inside)[:] = False  # a robot does not sense itself
    gaps = np.abs(d2[..., :, None] - d2[..., None, :])
    near_tie = inside[..., :, None] & inside[..., None, :] & (gaps > 0) & (gaps < 1e-5 * scale[..., None])
    assert not near_radius.any() and not near_tie.any(), "states too close to a tie or the radius: reseed"


def _run(case: str, seed: int = 7):
    """The device read-out and the numba one of the same states: ``(readout, device, states, active,
    reference values, reference observations, device obs)``."""
    env = _env(case)
    readout = env.task.make_readout(B)
    qpos, qvel, steps, steer_state = _states(env, readout, np.random.default_rng(seed))
    active = np.ones(B, dtype=np.bool_)
    active[INACTIVE] = False
    dev = warp_readout.DeviceReadout(readout)
    for arr in (dev.obs, dev.errors, dev.robot_rewards, dev.reward, dev.formation_error):
        arr.fill_(SENTINEL)
    dev.launch(wp.array(active.astype(np.int32), dtype=int), wp.array(qpos, dtype=float),
               wp.array(qvel, dtype=float), wp.array(steps, dtype=int),
               wp.array(steer_state, dtype=float))  # fmt: skip
    values = readout.compute(active, qpos.astype(np.float64), qvel.astype(np.float64), steps.astype(np.int64))
    observation = readout.observation(steer_state.astype(np.float64) if readout.has_steer_state else None)
    return readout, dev, (qpos, qvel), active, values, observation


@pytest.mark.parametrize("case", list(CASES))
def test_the_device_readout_is_the_numba_readout(case: str) -> None:
    readout, dev, (_, qvel), active, values, observation = _run(case)
    on = np.flatnonzero(active)
    _separated(values["alpha"][on], readout.radius)
    got = dev.obs.numpy().copy()  # a copy: on the CPU device .numpy() is a view
    assert got.shape == (B, dev.size)
    assert np.all(got[INACTIVE] == SENTINEL)  # an inactive environment's row is left as it is
    position = np.maximum(1.0, np.abs(values["alpha"]).max(axis=(1, 2)))  # (B,) [m]
    velocity = np.maximum(1.0, np.abs(qvel.astype(np.float64)).max(axis=1))  # (B,) [m/s, rad/s]
    for key, (cols, shape) in dev.layout.items():
        _, name = key.split("/")
        ref = observation[key].reshape(B, -1)[on]
        assert ref.shape[1] == np.prod(shape, dtype=int), key
        mine = got[on, cols]
        if name in EXACT:
            assert_array_equal(mine, ref, err_msg=key)
            continue
        if name in POSITION:
            scale = position[on, None]
        elif name in VELOCITY:
            scale = velocity[on, None]
        else:
            scale = np.maximum(1.0, np.abs(ref))
        _within(mine, ref, scale, RTOL, f"{case}: {key}")

    errors, robot_rewards = dev.errors.numpy(), dev.robot_rewards.numpy()
    _within(errors[on], values["errors"][on], position[on, None, None], RTOL, f"{case}: errors")
    _within(robot_rewards[on], values["robot_rewards"][on], 1.0, REWARD_ATOL, f"{case}: robot_rewards")
    _within(dev.reward.numpy()[on], values["reward"][on], 1.0, REWARD_ATOL, f"{case}: reward")
    formation_error = np.hypot(values["errors"][..., 0], values["errors"][..., 1]).mean(
        axis=1
    )  # the env's info
    _within(
        dev.formation_error.numpy()[on], formation_error[on], position[on], RTOL, f"{case}: formation_error"
    )
    for arr in (errors, robot_rewards, dev.reward.numpy(), dev.formation_error.numpy()):
        assert np.all(arr[INACTIVE] == SENTINEL)

    # What the states exercise: rewards far from 0 and from 1, sensed robots and padded sensed slots.
    rewards = values["robot_rewards"][on]
    assert rewards.max() > 0.5 and rewards.min() < 0.5
    sensed = values["sensed_mask"][on]
    assert sensed.any() and not sensed.all()
    if not readout.marching:  # robot 0 of the ties' environment senses robots 1, 2, 3 (4) first
        ties = values["sensed_alpha"][TIES, 0, :4]
        assert_array_equal(ties[: readout.sensed], [[8, 0], [-8, 0], [0, 8], [0, -8]][: readout.sensed])


def test_the_layout_unflattens_each_key() -> None:
    readout, dev, _, active, _, observation = _run("marching")
    layout = warp_readout.observation_layout(readout)
    assert list(layout) == list(readout.keys) and layout == dev.layout
    stops = [cols.stop for cols, _ in layout.values()]
    assert [cols.start for cols, _ in layout.values()] == [0, *stops[:-1]] and stops[-1] == dev.size
    single = readout.observation(np.zeros((B, readout.n)), env=0)
    got = warp_readout.unflatten(dev.obs.numpy().copy(), layout)
    on = np.flatnonzero(active)
    for key, (_, shape) in layout.items():
        assert shape == single[key].shape, key
        assert got[key].shape == (B, *shape), key
        assert_allclose(got[key][on], observation[key][on], rtol=1e-6, atol=1e-5, err_msg=key)
    columns = warp_readout.field_columns(readout)
    assert columns.shape == (readout.n, len(warp_readout.FIELDS))
    assert columns[1, warp_readout.FIELDS.index("pose")] == layout["car1/pose"][0].start
    readout.keys = ("car0/pose", "car0/heading")
    with pytest.raises(ValueError, match=r"observation key 'car0/heading': expected car<i>/<name>"):
        warp_readout.observation_layout(readout)


def test_launch_refuses_arrays_of_another_shape() -> None:
    env = _env("marching")
    readout = env.task.make_readout(B)
    dev = warp_readout.DeviceReadout(readout)
    nq, nv = env.physics.data.qpos.size, env.physics.data.qvel.size
    good = {"active": wp.zeros(B, dtype=int), "qpos": wp.zeros((B, nq), dtype=float),
            "qvel": wp.zeros((B, nv), dtype=float), "steps": wp.zeros(B, dtype=int),
            "steer_state": wp.zeros((B, readout.n), dtype=float)}  # fmt: skip
    bad = {"active": wp.zeros(B + 1, dtype=int), "qpos": wp.zeros((B, 7), dtype=float),
           "qvel": wp.zeros((B + 1, nv), dtype=float),
           "steer_state": wp.zeros((B, 1), dtype=float)}  # fmt: skip
    for name, arr in bad.items():
        with pytest.raises(ValueError, match=rf"^{name}: shape "):
            dev.launch(**{**good, name: arr})
