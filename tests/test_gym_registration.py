"""gymnasium ids ``carform/Formation-v0`` and ``carform/Marching-v0`` (``carform_mj.gym_registration``).

Both ``gymnasium.make`` forms (the module prefix in fresh interpreters), ``check_env``, ``make_vec``,
the horizon in ``env.spec.max_episode_steps``, the ``envs.load`` kwargs reaching the task, and that
``import carform_mj`` imports neither gymnasium nor dm_control. Fast (~30 s on 2 shared cores):
episodes of a few control steps through ``time_limit``.
"""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap
import warnings

import numpy as np
import pytest

# Importing carform_mj registers the ids (now, or once gymnasium is imported).
import carform_mj  # noqa: F401
from carform_mj.gym_registration import ENV_IDS, register_envs

gymnasium = pytest.importorskip("gymnasium")
pytest.importorskip("shimmy")

# The observation specs are unbounded and (v, u) are physical units: gymnasium's checkers say so.
pytestmark = pytest.mark.filterwarnings("ignore:.*Box (action|observation) space:UserWarning")

IDS = tuple(ENV_IDS)
SHORT = {"time_limit": 0.1}  # 5 control steps of 20 ms
QUIET = {"position_noise": 0.0, "heading_noise": 0.0, "steer_noise": 0.0}


def run_python(code: str) -> subprocess.CompletedProcess:
    """``code`` in a fresh interpreter (headless GL, as tests/conftest.py chooses)."""
    environ = {**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
    command = [sys.executable, "-c", textwrap.dedent(code)]
    return subprocess.run(command, env=environ, capture_output=True, text=True, timeout=300)


def zero_action(env) -> np.ndarray:
    return np.zeros(env.action_space.shape, dtype=env.action_space.dtype)


# -- import and registration --------------------------------------------------------------------------------


_LIGHT = """
    import sys
    import carform_mj
    assert "gymnasium" not in sys.modules and "dm_control" not in sys.modules, "import carform_mj is heavy"
    import gymnasium
    assert {ids!r} <= set(gymnasium.registry), "the ids were not registered when gymnasium was imported"
    assert "dm_control" not in sys.modules, "registering imported dm_control"
    # The finder is gone and gymnasium kept its own loader.
    assert not any(type(f).__name__ == "_AfterGymnasium" for f in sys.meta_path)
    assert type(gymnasium.__loader__).__name__ == "SourceFileLoader"
    assert gymnasium.__spec__.loader is gymnasium.__loader__
    for env_id in {ids!r}:
        env = gymnasium.make(env_id, time_limit=0.1)
        env.reset(seed=0)
        env.step(env.action_space.sample())
    print("registered")
"""


def test_import_is_light_and_gymnasium_imported_later_finds_the_ids() -> None:
    done = run_python(_LIGHT.format(ids=set(IDS)))
    assert done.returncode == 0, done.stdout + done.stderr
    assert "registered" in done.stdout


_PREFIX = """
    import sys
    import gymnasium
    assert "carform_mj" not in sys.modules
    env = gymnasium.make("carform_mj:{env_id}", time_limit=0.1)
    obs, _ = env.reset(seed=0)
    assert env.observation_space.contains(obs)
    env.step(env.action_space.sample())
    print("made", env.spec.id, env.spec.max_episode_steps)
"""


@pytest.mark.parametrize("env_id", IDS)
def test_module_prefix_form_in_a_fresh_interpreter(env_id: str) -> None:
    done = run_python(_PREFIX.format(env_id=env_id))
    assert done.returncode == 0, done.stdout + done.stderr
    assert f"made {env_id} 5" in done.stdout


@pytest.mark.parametrize("env_id", IDS)
def test_made_after_import_carform_mj(env_id: str) -> None:
    env = gymnasium.make(env_id, **SHORT)
    obs, _ = env.reset(seed=0)
    assert env.observation_space.contains(obs)
    obs, reward, terminated, truncated, _ = env.step(zero_action(env))
    assert env.observation_space.contains(obs) and 0.0 <= reward <= 1.0 and not (terminated or truncated)
    assert env.spec.id == env_id and env.spec.kwargs == SHORT


def test_register_envs_is_idempotent() -> None:
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # gymnasium warns "Overriding environment" on a second register
        register_envs()
        register_envs()
    for env_id in IDS:
        assert gymnasium.spec(env_id).entry_point.startswith("carform_mj.envs.gym_make:make_")


# -- the made environments --------------------------------------------------------------------------------


@pytest.mark.filterwarnings("error")
@pytest.mark.filterwarnings("ignore:.*Box (action|observation) space:UserWarning")
@pytest.mark.parametrize("env_id", IDS)
def test_check_env(env_id: str) -> None:
    from gymnasium.utils.env_checker import check_env

    env = gymnasium.make(env_id, time_limit=0.2)
    # Any other checker warning fails (e.g. a second close() raising, which TaskTimeLimit absorbs).
    check_env(env.unwrapped, skip_render_check=True)
    env.close()
    env.close()


def test_make_vec_sync_steps() -> None:
    vec = gymnasium.make_vec("carform/Marching-v0", num_envs=2, vectorization_mode="sync", **SHORT)
    obs, _ = vec.reset(seed=0)  # sub-env i is seeded with 0 + i
    assert obs["car0/pose"].shape == (2, 3)
    assert not np.array_equal(obs["car0/pose"][0], obs["car0/pose"][1])
    assert [e.spec.max_episode_steps for e in vec.envs] == [5, 5]
    for _ in range(3):
        obs, reward, terminated, truncated, _ = vec.step(vec.action_space.sample())
        assert reward.shape == (2,) and np.all((reward >= 0.0) & (reward <= 1.0))
        assert not terminated.any() and not truncated.any()
        assert vec.observation_space.contains(obs)
    vec.close()


def test_make_vec_defaults_to_the_batched_vector_env() -> None:
    """``make_vec`` without a mode takes the ids' vector entry point: :func:`envs.vector_env` (one
    MuJoCo batch), with its options passed through; environment i equals the sync one's."""
    from carform_mj.envs.vector import CarformVectorEnv

    vec = gymnasium.make_vec("carform/Marching-v0", num_envs=2, nthread=1, **SHORT)
    sync = gymnasium.make_vec("carform/Marching-v0", num_envs=2, vectorization_mode="sync", **SHORT)
    assert isinstance(vec, CarformVectorEnv) and vec.spec.id == "carform/Marching-v0"
    obs, _ = vec.reset(seed=0)
    expected, _ = sync.reset(seed=0)
    for key, value in expected.items():
        assert np.array_equal(obs[key], value), key
    vec.close()
    sync.close()


def test_max_episode_steps_is_the_task_horizon() -> None:
    # Registered without one: it would be a single number for every scenario.
    assert all(gymnasium.spec(env_id).max_episode_steps is None for env_id in IDS)
    from carform_mj.envs import defaults

    # The default scenarios (carform_mj.envs.defaults): duration / control_dt.
    for env_id, sc, steps in (
        ("carform/Marching-v0", defaults.marching_near_slots(), 2000),
        ("carform/Formation-v0", defaults.formation_ring(6), 2000),
    ):
        assert round(sc.duration / sc.physics.control_dt) == steps
        assert gymnasium.make(env_id).spec.max_episode_steps == steps
    # A scenario longer than the default (80 s) keeps its own horizon, and so does a time_limit.
    assert gymnasium.make("carform/Formation-v0", scenario="formation_wedge").spec.max_episode_steps == 4000
    assert gymnasium.make("carform/Formation-v0", time_limit=0.1).spec.max_episode_steps == 5


@pytest.mark.parametrize(("kwargs", "steps"), [(SHORT, 5), ({**SHORT, "max_episode_steps": 3}, 3)])
def test_truncates_at_the_horizon(kwargs: dict, steps: int) -> None:
    env = gymnasium.make("carform/Marching-v0", **QUIET, **kwargs)
    env.reset(seed=0)
    for k in range(1, steps + 1):
        _, _, terminated, truncated, _ = env.step(zero_action(env))
        assert not terminated and truncated == (k == steps), k


def test_kwargs_reach_the_task() -> None:
    def first(**kwargs) -> dict:
        obs, _ = gymnasium.make("carform/Marching-v0", **SHORT, **kwargs).reset()
        return obs

    a, b, c = first(random_state=0), first(random_state=0), first(random_state=1)
    assert all(np.array_equal(a[k], b[k]) for k in a)
    assert not np.array_equal(a["car0/pose"], c["car0/pose"])
    from carform_mj.envs import defaults

    quiet = first(**QUIET)
    # θ passes through the free joint's quaternion: equal to rounding.
    np.testing.assert_allclose(quiet["car0/pose"], defaults.marching_near_slots().poses[0, :3], atol=1e-12)

    wedge = gymnasium.make("carform/Formation-v0", scenario="formation_wedge", **SHORT)
    names = wedge.observation_space.spaces
    assert "car9/pose" in names and "car10/pose" not in names  # its ten robots
    four = gymnasium.make("carform/Marching-v0", num_robots=4, **SHORT)
    assert four.action_space.shape == (8,)


def test_bad_kwargs_raise() -> None:
    with pytest.raises(ValueError, match=r"^scenario: 'paper_marching'"):
        gymnasium.make("carform/Formation-v0", scenario="paper_marching")
    with pytest.raises(TypeError, match=r"unknown option.*time_limt"):
        gymnasium.make("carform/Marching-v0", time_limt=1.0)
