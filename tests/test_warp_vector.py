"""The device vector environment (``vector_env(..., backend="warp")``,
:class:`carform_mj.envs.warp_vector.WarpVectorEnv`) against the CPU one on warp's CPU device: the same
episode starts, the same observations and rewards within float32, autoreset, resets from the start
pools past a refill, crashes, divergence, the action and output types. Needs the extras ``gym`` and
``warp``."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("shimmy")
gymnasium = pytest.importorskip("gymnasium")
wp = pytest.importorskip("warp")
pytest.importorskip("mujoco_warp")

from carform_mj import envs  # noqa: E402
from carform_mj.envs import warp_vector  # noqa: E402

pytestmark = [pytest.mark.slow, pytest.mark.xdist_group("warp")]  # compiled once, on one xdist worker

SHORT = {"time_limit": 0.1}  # 5 control steps an episode: 12 steps cross two resets and a refill
B = 3


@pytest.fixture(autouse=True)
def _cpu_device():
    """Every test on warp's CPU device, GPU or not."""
    with wp.ScopedDevice("cpu"):
        yield


def flat(obs: dict, layout: dict) -> np.ndarray:
    """The CPU environment's observation dict as the device one's flat ``(B, D)`` rows."""
    return np.concatenate([np.asarray(obs[key]).reshape(obs[key].shape[0], -1) for key in layout], axis=1)


def scale_of(obs: np.ndarray, layout: dict) -> np.ndarray:
    """``(D,)`` each column's key's largest magnitude (at least 1): the tolerance's scale."""
    out = np.ones(obs.shape[1])
    for cols, _ in layout.values():
        out[cols] = max(1.0, float(np.abs(obs[:, cols]).max()))
    return out


# Tolerances, relative to each key's scale (scale_of), by observation name. Positions, angles and α
# agree within ~5e-5 over 40 steps (float32, and MuJoCo Warp's solver for C MuJoCo's); the chassis
# velocities within ~2e-2: the wheels' contacts chatter (the slip tyre's wheels carry the load,
# MuJoCo's friction constraint the rest), and the chatter moves the velocities step by step. The
# wheels' spin rates are not compared sample by sample at all: in the C environment alone, rounding
# the start state to float32 moves a front wheel's rate by 0.24 rad/s after one step and by 1 rad/s
# after four (docs/notes/2026-12-24-warp-vector-env.md), so only their mean magnitude over the run is
# compared (WHEEL_RTOL).
RTOL = {"body_velocity": 5e-2, "speed": 5e-2}
DEFAULT_RTOL = 1e-3
WHEEL_RTOL = 0.1


def lockstep(task: str, steps: int, actions, *, seed: int = 11, **options) -> dict:
    """Step the device and the CPU vector environment with the same actions (``actions(t, obs)`` of
    the CPU environment's observation); assert the same flags, and the observations (but those of a
    crash's last step), rewards and formation errors within the tolerances above. Returns counts of
    what happened."""
    cpu = envs.vector_env(task, B, nthread=1, **options)
    dev = envs.vector_env(task, B, backend="warp", array="numpy", **options)
    layout = dev.observation_layout
    tol = np.concatenate([np.full(int(np.prod(shape)), RTOL.get(key.split("/")[1], DEFAULT_RTOL))
                          for key, (_, shape) in layout.items()])  # fmt: skip
    wheels = np.concatenate([np.full(int(np.prod(shape)), key.endswith("/wheel_speeds"))
                             for key, (_, shape) in layout.items()])  # fmt: skip
    obs_c, _ = cpu.reset(seed=seed)
    obs_d, _ = dev.reset(seed=seed)
    expected = flat(obs_c, layout)
    assert obs_d.dtype == np.float32 and obs_d.shape == expected.shape
    np.testing.assert_allclose(obs_d, expected, rtol=0, atol=1e-5 * scale_of(expected, layout).max())
    seen = {"resets": 0, "terminated": 0, "collided": 0}
    spin = np.zeros((2, wheels.sum()))
    for t in range(steps):
        action = actions(t, obs_c)
        obs_c, r_c, te_c, tr_c, info_c = cpu.step(action)
        obs_d, r_d, te_d, tr_d, info_d = dev.step(action)
        np.testing.assert_array_equal(te_d, te_c, err_msg=f"terminated, step {t}")
        np.testing.assert_array_equal(tr_d, tr_c, err_msg=f"truncated, step {t}")
        np.testing.assert_array_equal(info_d["collided"], info_c["collided"], err_msg=f"collided, step {t}")
        expected = flat(obs_c, layout)
        error = np.abs(obs_d - expected) / scale_of(expected, layout)
        # the state a crash ends an episode in is the contact model's detail (its impulse), not compared
        bad = (error > tol) & ~wheels & ~np.asarray(te_c)[:, None]
        if bad.any():
            key = next(k for k, (cols, _) in layout.items() if bad[:, cols].any())
            worst = error[:, layout[key][0]].max()
            raise AssertionError(f"step {t}: {key} differs by {worst:.2e} of its scale")
        spin += np.abs([expected[:, wheels], obs_d[:, wheels]]).sum(axis=1)
        np.testing.assert_allclose(r_d, r_c, rtol=0, atol=1e-3, err_msg=f"reward, step {t}")
        np.testing.assert_allclose(info_d["formation_error"], info_c["formation_error"], rtol=0, atol=1e-3)
        seen["resets"] += int(np.sum(~(te_c | tr_c) & (np.asarray(r_c) == 0)))
        seen["terminated"] += int(np.sum(te_c))
        seen["collided"] += int(np.sum(info_c["collided"]))
    np.testing.assert_allclose(spin[1], spin[0], rtol=WHEEL_RTOL, atol=1e-3 * spin[0].max())
    cpu.close()
    dev.close()
    return seen


def the_law(task: str, **options):
    """The paper's law on the CPU environment's observations (smooth inputs, as a policy gives)."""
    return envs.PaperController(envs.vector_env(task, B, **options))


def test_marching_with_the_slip_tyre_follows_the_cpu_env_across_resets() -> None:
    """The default marching task (slip tyre) under the paper's law: the episodes end and restart
    together, the later ones from the start pools after a refill (the episode starts are the CPU
    environment's, so the observations after a reset agree as closely as the first ones)."""
    law = the_law("marching", **SHORT)
    seen = lockstep("marching", 3 * warp_vector.REFILL // 2, lambda t, obs: law.action(obs), **SHORT)
    assert seen["resets"] >= 2 * B


def test_formation_in_raw_mode_follows_the_cpu_env() -> None:
    """Raw actuator targets (held steering, slow wheels) of the default formation task."""
    env = envs.load("formation", random_state=0, action_mode="raw")
    low, high = env.task.raw_bounds
    target = np.clip(np.where(np.isfinite(low) & np.isfinite(high), 0.3 * (low + high) + 0.1, 2.0), low, high)
    lockstep("formation", 8, lambda t, obs: np.tile(target, (B, 1)), action_mode="raw", **SHORT)


def test_crashes_terminate_alike(head_on_pair) -> None:
    """Two cars driven head on: the crash ends the episode in both environments, at the same step."""
    noise = {"position_noise": 1.0, "heading_noise": 0.2}
    seen = lockstep("formation", 76, lambda t, obs: np.tile([4.0, 0.0, 4.0, 0.0], (B, 1)),
                    scenario=head_on_pair, **noise)  # fmt: skip
    assert seen["terminated"] >= B


def test_a_non_finite_device_action_ends_that_episode_as_diverged() -> None:
    dev = envs.vector_env("marching", B, backend="warp", **SHORT)
    dev.reset(seed=0)
    actions = np.zeros((B, 6), dtype=np.float32)
    actions[1, 2] = np.nan
    _, reward, terminated, _, info = dev.step(wp.array(actions, dtype=float))
    assert isinstance(terminated, wp.array)
    assert terminated.numpy().tolist() == [False, True, False]
    assert info["diverged"].numpy().tolist() == [False, True, False]
    assert reward.numpy()[1] == 0.0 and reward.numpy()[0] > 0.0
    # the next step resets it: reward 0, no flags, and it runs on
    _, reward, terminated, _, info = dev.step(np.zeros((B, 6)))
    assert reward.numpy()[1] == 0.0 and not terminated.numpy().any() and not info["diverged"].numpy().any()
    with pytest.raises(ValueError, match="actions"):  # a host array is checked as the CPU env checks it
        dev.step(np.full((B, 6), np.nan))
    with pytest.raises(ValueError, match="actions: shape"):
        dev.step(wp.zeros((B, 5), dtype=float))


def test_outputs_hand_off_without_a_copy() -> None:
    """The ``warp`` outputs are the environment's device arrays: DLPack hands them to numpy (here)
    or torch and JAX without a copy; a DLPack action is read as one."""
    dev = envs.vector_env("marching", B, backend="warp", **SHORT)
    obs, _ = dev.reset(seed=0)
    view = np.from_dlpack(obs)
    assert np.shares_memory(view, obs.numpy())
    dev.step(np.from_dlpack(wp.zeros((B, 6), dtype=float)))
    assert np.array_equal(view, obs.numpy())  # the same buffer, overwritten by the step


@pytest.mark.parametrize("name", ["torch", "jax"])
def test_torch_and_jax_get_the_device_arrays(name: str) -> None:
    lib = pytest.importorskip(name)
    dev = envs.vector_env("marching", B, backend="warp", array=name, **SHORT)
    obs, _ = dev.reset(seed=0)
    assert type(obs).__module__.split(".")[0] in (name, "jaxlib")
    _, reward, terminated, _, _ = dev.step(np.zeros((B, 6)))
    assert tuple(reward.shape) == (B,) and tuple(terminated.shape) == (B,)
    del lib


def test_spaces_and_layout() -> None:
    dev = envs.vector_env("formation", B, backend="warp", **SHORT)
    single = envs.gym_env("formation", **SHORT)
    d = sum(int(np.prod(shape)) for _, shape in dev.observation_layout.values())
    assert dev.single_observation_space.shape == (d,) and dev.observation_space.shape == (B, d)
    assert list(dev.observation_layout) == list(single.observation_space.spaces) or set(
        dev.observation_layout
    ) == set(single.observation_space.spaces)
    assert np.array_equal(dev.single_action_space.low, single.action_space.low.astype(np.float32))
    assert dev.action_space.shape == (B, *single.action_space.shape)
    assert dev.metadata["autoreset_mode"] == gymnasium.vector.AutoresetMode.NEXT_STEP
    with pytest.raises(RuntimeError, match="reset"):
        envs.vector_env("formation", B, backend="warp", **SHORT).step(np.zeros((B, 12)))


def test_bad_arguments_name_the_field() -> None:
    with pytest.raises(ValueError, match="backend: 'gpu' is not known"):
        envs.vector_env("marching", 2, backend="gpu")
    with pytest.raises(ValueError, match="array: 'cupy' is not known"):
        envs.vector_env("marching", 2, backend="warp", array="cupy")
    with pytest.raises(ValueError, match="num_envs"):
        envs.vector_env("marching", 0, backend="warp")
    with pytest.raises(ValueError, match="array: only backend 'warp' takes it"):
        envs.vector_env("marching", 2, array="numpy")
    with pytest.raises(ValueError, match="nthread: only backend 'mujoco' takes it"):
        envs.vector_env("marching", 2, backend="warp", nthread=2)


def test_gymnasium_make_vec_reaches_the_device_env() -> None:
    vec = gymnasium.make_vec("carform/Marching-v0", num_envs=B, backend="warp", array="numpy", **SHORT)
    assert isinstance(vec, warp_vector.WarpVectorEnv)
    obs, _ = vec.reset(seed=0)
    assert obs.shape == (B, vec.single_observation_space.shape[0])
    vec.close()


def test_resets_draw_the_cpu_envs_starts_in_turn() -> None:
    """``reset()`` again takes each environment's next start, ``reset(seed=...)`` redraws them all:
    as the CPU environment's draws, in the same order."""
    cpu = envs.vector_env("formation", B, nthread=1, **SHORT)
    dev = envs.vector_env("formation", B, backend="warp", array="numpy", **SHORT)
    layout = dev.observation_layout
    for seed in (3, None, None, 5):
        expected = flat(cpu.reset(seed=seed)[0], layout)
        got = dev.reset(seed=seed)[0]
        np.testing.assert_allclose(got, expected, rtol=0, atol=1e-5 * scale_of(expected, layout).max())
