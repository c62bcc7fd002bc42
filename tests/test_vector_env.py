"""The vector environment (``carform_mj.envs.vector_env``): bitwise equal to single environments,
gymnasium 1.x autoreset, per-environment seeds, batched spaces. Needs the optional extra ``gym``."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("shimmy")
gymnasium = pytest.importorskip("gymnasium")

from carform_mj import envs  # noqa: E402

SHORT = {"time_limit": 1.0}  # 50 control steps: 200 steps cross three resets


def lockstep(task: str, b: int, seed: int, steps: int, actions, **options) -> dict:
    """Step ``vector_env(task, b)`` and b single gym envs (seeds seed + i) with the same actions,
    asserting every observation, reward and flag equal bit for bit; returns counts of what happened."""
    vec = envs.vector_env(task, b, nthread=2, **options)
    obs, _ = vec.reset(seed=seed)
    singles = [envs.gym_env(task, **options) for _ in range(b)]
    single_obs = [env.reset(seed=seed + i)[0] for i, env in enumerate(singles)]
    done = [False] * b
    seen = {"resets": 0, "terminated": 0}
    for t in range(steps):
        for i in range(b):
            assert set(obs) == set(single_obs[i])
            for key, value in single_obs[i].items():
                assert np.array_equal(obs[key][i], value), (t, i, key)
        action = actions(t, obs)
        obs, reward, terminated, truncated, _ = vec.step(action)
        for i, env in enumerate(singles):
            if done[i]:  # NEXT_STEP autoreset: this step resets env i and ignores its action
                single_obs[i], _ = env.reset()
                expected = (0.0, False, False)
                seen["resets"] += 1
            else:
                single_obs[i], r, te, tr, _ = env.step(action[i])
                expected = (r, te, tr)
                seen["terminated"] += bool(te)
            assert (reward[i], bool(terminated[i]), bool(truncated[i])) == expected, (t, i)
            done[i] = bool(terminated[i] or truncated[i])
    vec.close()
    return seen


def test_env_i_equals_a_single_env_bitwise_over_200_steps() -> None:
    """The default marching task under the paper's law plus noise, three resets per environment."""
    vec_policy = envs.PaperController(envs.vector_env("marching", 3, **SHORT))
    rng = np.random.default_rng(0)

    def actions(t: int, obs: dict) -> np.ndarray:
        return vec_policy.action(obs) + rng.normal(0.0, 0.5, size=(3, 6))

    seen = lockstep("marching", 3, 40, 200, actions, **SHORT)
    assert seen["resets"] >= 9


def test_collisions_terminate_alike(head_on_pair) -> None:
    """Cars driven head on: the collision (checked after every substep) ends both alike."""
    sc = head_on_pair
    noise = {"position_noise": 1.0, "heading_noise": 0.2}

    def actions(t: int, obs: dict) -> np.ndarray:
        return np.tile([4.0, 0.0, 4.0, 0.0], (2, 1))

    seen = lockstep("formation", 2, 7, 120, actions, scenario=sc, **noise)
    assert seen["terminated"] >= 2 and seen["resets"] >= 2


def test_spaces_are_the_single_envs_batched() -> None:
    vec = envs.vector_env("formation", 4, **SHORT)
    single = envs.gym_env("formation", **SHORT)
    assert vec.single_observation_space == single.observation_space
    assert vec.single_action_space == single.action_space
    assert vec.observation_space == gymnasium.vector.utils.batch_space(single.observation_space, 4)
    assert vec.action_space == gymnasium.vector.utils.batch_space(single.action_space, 4)
    assert vec.metadata["autoreset_mode"] == gymnasium.vector.AutoresetMode.NEXT_STEP
    obs, info = vec.reset(seed=0)
    assert vec.observation_space.contains(obs)
    obs, reward, _, _, info = vec.step(vec.action_space.sample())
    assert (
        vec.observation_space.contains(obs) and reward.shape == (4,) and info["formation_error"].shape == (4,)
    )


def test_seeds_reproduce_and_differ() -> None:
    vec = envs.vector_env("marching", 3, random_state=5, **SHORT)
    first, _ = vec.reset()
    again, _ = vec.reset(seed=5)
    assert all(np.array_equal(first[k], again[k]) for k in first)
    listed, _ = vec.reset(seed=[5, 6, 7])
    assert all(np.array_equal(first[k], listed[k]) for k in first)
    assert not np.array_equal(first["car0/pose"][0], first["car0/pose"][1])
    other, _ = vec.reset(seed=6)
    np.testing.assert_array_equal(other["car0/pose"][0], first["car0/pose"][1])
    with pytest.raises(ValueError, match="seed"):
        vec.reset(seed=[1, 2])
    with pytest.raises(ValueError, match="num_envs"):
        envs.vector_env("marching", 0)


def test_autoreset_next_step() -> None:
    vec = envs.vector_env("marching", 2, random_state=0, time_limit=0.1)  # 5 steps
    vec.reset()
    zero = np.zeros((2, 6))
    for _ in range(5):
        obs, reward, terminated, truncated, _ = vec.step(zero)
    assert truncated.all() and not terminated.any()
    obs, reward, terminated, truncated, _ = vec.step(np.full((2, 6), 1.0))
    np.testing.assert_array_equal(reward, 0.0)
    assert not terminated.any() and not truncated.any()
    np.testing.assert_array_equal(vec.steps, 0)
    np.testing.assert_array_equal(obs["car0/speed"], 0.0)  # at rest: the action was ignored


def test_the_slip_tyre_env_i_equals_a_single_env_bitwise() -> None:
    """[physics] tyre = "slip": the tyre forces before every substep, the tyres relaxed at every
    reset, as in the single environment (two resets per environment)."""
    from carform_mj import scenario

    sc = scenario.load("paper_marching_saturated").replace(physics={"tyre": "slip", "tyre_stiffness": 20.89})
    options = {"scenario": sc, "time_limit": 0.4}
    rng = np.random.default_rng(1)

    def actions(t: int, obs: dict) -> np.ndarray:
        return np.tile([4.0, 0.3, 4.0, -0.3, 4.0, 0.0], (2, 1)) + rng.normal(0.0, 0.5, size=(2, 6))

    seen = lockstep("marching", 2, 3, 45, actions, **options)
    assert seen["resets"] >= 4
    vec = envs.vector_env("marching", 2, nthread=2, **options)
    vec.reset(seed=0)
    vec.step(np.tile([4.0, 0.3, 4.0, -0.3, 4.0, 0.0], (2, 1)))
    wheels = vec.model.geom_bodyid[vec.task.index.wheel_geom]
    assert np.abs(vec._xfrc[:, wheels, :2]).max() > 1.0  # tyre forces on the wheel bodies
    vec.close()
