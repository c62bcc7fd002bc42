"""Actions are checked against the spec (issue 31, item 2; docs/envs.md "Actions").

Every entry point -- the dm-control ``env.step`` (the task's ``before_step``, and the step that
resets after ``LAST``), the gymnasium wrapper and id, PettingZoo and the vector environment --
goes through the one :func:`carform_mj.envs.actions.check_action`: exactly the spec's shape,
integers or floats, finite; anything else is a ``ValueError`` naming what was expected and what was
given, and nothing is applied. Correct actions give the results they gave before, bit for bit.
At the end, issue 31's item 3 in the environments' own step loop: a car beyond the bounded world
ends the episode as a physics error does, and an episode that stays inside is bitwise unchanged.
"""

from __future__ import annotations

import datetime
import re

import numpy as np
import pytest

from carform_mj import envs
from carform_mj.envs.actions import check_action

SHORT = {"time_limit": 0.1}  # 5 control steps


# -- the shared check ----------------------------------------------------------------------------------


def test_a_float64_array_of_the_shape_is_passed_through_without_a_copy():
    a = np.linspace(-1.0, 1.0, 6)
    assert check_action(a, (6,)) is a
    b = np.zeros((4, 6))
    assert check_action(b, (4, 6)) is b


@pytest.mark.parametrize(
    "given",
    [
        [1, 2, 3, 4, 5, 6],
        (1.5, -2, 3, 4, 5, 6),
        np.arange(6, dtype=np.int32),
        np.arange(6, dtype=np.uint8),
        np.linspace(-1, 1, 6, dtype=np.float32),
        np.linspace(-1, 1, 6, dtype=np.float16),
        np.linspace(-1, 1, 6).astype(">f8"),  # the other byte order
        np.linspace(-1, 1, 12)[::2],  # not contiguous
    ],
)
def test_integers_and_floats_are_converted_as_asarray_converts_them(given):
    out = check_action(given, (6,))
    assert out.dtype == np.float64 and out.shape == (6,)
    assert np.array_equal(out, np.asarray(given, dtype=np.float64))


@pytest.mark.parametrize(
    ("given", "needle"),
    [
        (np.zeros(5), "shape (5,)"),
        (np.zeros(7), "shape (7,)"),
        (np.zeros((2, 3)), "shape (2, 3)"),
        (np.zeros((6, 1)), "shape (6, 1)"),
        (np.zeros((1, 6)), "shape (1, 6)"),
        (0.5, "a float of shape ()"),
        (np.float64(0.5), "shape ()"),
        (np.zeros(0), "shape (0,)"),
        ([], "a list of shape (0,)"),
        ([[1.0, 2.0], [3.0]], "not an array"),  # ragged
    ],
)
def test_another_shape_is_refused_naming_both_shapes(given, needle):
    with pytest.raises(ValueError, match=r"^act: expected shape \(6,\)") as err:
        check_action(given, (6,), name="act", layout="what the entries are")
    assert needle in str(err.value)
    assert "what the entries are" in str(err.value)


@pytest.mark.parametrize(
    ("given", "needle"),
    [
        (np.zeros(6, dtype=complex), "complex128 (complex numbers)"),
        (np.zeros(6, dtype=np.complex64), "complex numbers"),
        (np.ones(6, dtype=bool), "dtype bool (booleans)"),
        ([True, False, True, False, True, False], "booleans"),
        (np.array([None] * 6), "dtype object (Python objects)"),
        ([0.0, 0.0, None, 0.0, 0.0, 0.0], "Python objects"),
        (np.array(["0.0"] * 6), "strings"),
        ("0.0 0.0 0.0 0.0 0.0 0.0", "a str of shape ()"),
        (b"\x00" * 6, "bytes"),
        ({"v": 0.0}, "a dict"),
        (np.array([datetime.date(2024, 1, 1)] * 6, dtype="datetime64[D]"), "dates"),
        (np.zeros(6, dtype="timedelta64[s]"), "time spans"),
        (None, "got None"),
    ],
)
def test_what_is_not_real_numbers_is_refused(given, needle):
    with pytest.raises(ValueError, match=r"^action: expected shape \(6,\) of finite real numbers") as err:
        check_action(given, (6,))
    assert needle in str(err.value)


@pytest.mark.parametrize(
    ("bad", "at", "needle"),
    [
        (np.nan, 0, "nan at index 0"),
        (np.inf, 3, "inf at index 3"),
        (-np.inf, 5, "-inf at index 5"),
    ],
)
def test_nan_and_inf_are_refused_naming_the_entry(bad, at, needle):
    for dtype in (np.float64, np.float32):
        a = np.zeros(6, dtype=dtype)
        a[at] = bad
        with pytest.raises(ValueError, match=r"^action: expected finite real numbers") as err:
            check_action(a, (6,))
        assert needle in str(err.value)


def test_every_non_finite_entry_of_a_batch_is_counted():
    a = np.zeros((3, 4))
    a[0, 1] = a[2, 3] = np.nan
    a[1, :] = np.inf
    with pytest.raises(ValueError) as err:
        check_action(a, (3, 4), name="actions")
    assert "nan at index (0, 1)" in str(err.value) and "and 2 more" in str(err.value)


def test_huge_finite_values_are_not_mistaken_for_inf():
    a = np.full(6, np.finfo(np.float64).max)
    a[::2] *= -1
    assert check_action(a, (6,)) is a


# -- dm-control -------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def dm():
    env = envs.load("marching", random_state=0, **SHORT)
    env.reset()
    return env


BAD = [
    np.zeros(5),
    np.zeros(7),
    np.zeros((2, 3)),
    np.zeros((6, 1)),
    0.0,
    np.zeros(0),
    np.zeros(6, dtype=complex),
    np.zeros(6, dtype=bool),
    np.array([None] * 6),
    np.array(["0"] * 6),
    None,
    np.full(6, np.nan),
    np.array([0.0, 0.0, 0.0, np.inf, 0.0, 0.0]),
]


@pytest.mark.parametrize("action", BAD, ids=lambda a: repr(a)[:30])
def test_env_step_refuses_a_wrong_action_and_applies_nothing(dm, action):
    time, state, ctrl = dm.physics.time(), dm.task.steer_state, dm.physics.data.ctrl.copy()
    with pytest.raises(ValueError, match=r"^action: expected"):
        dm.step(action)
    assert dm.physics.time() == time
    assert np.array_equal(dm.task.steer_state, state) and np.array_equal(dm.physics.data.ctrl, ctrl)


def test_the_message_says_what_an_inputs_action_is(dm):
    with pytest.raises(ValueError) as err:
        dm.step(np.zeros(5))
    assert str(err.value) == (
        "action: expected shape (6,) of finite real numbers (int or float; 2 per robot for 3 robots: "
        "v_0 [1/s], u_0 [rad/s], v_1, u_1, ...), got an array of shape (5,), dtype float64"
    )


def test_the_step_that_resets_after_last_checks_its_action_too():
    env = envs.load("marching", random_state=0, time_limit=0.04)  # 2 steps
    env.reset()
    while not env.step(np.zeros(6)).last():
        pass
    for action in (np.zeros(5), None, np.full(6, np.nan)):
        with pytest.raises(ValueError, match=r"^action: expected"):
            env.step(action)
    assert env.step(np.zeros(6)).first()


def test_raw_actions_are_checked_against_the_actuators():
    env = envs.load("marching", random_state=0, action_mode="raw", **SHORT)
    env.reset()
    nu = env.action_spec().shape[0]
    assert env.task.action_shape == (nu,)
    with pytest.raises(ValueError, match=rf"expected shape \({nu},\).*one target per actuator"):
        env.step(np.zeros(6))
    with pytest.raises(ValueError, match="finite"):
        env.step(np.full(nu, np.nan))
    env.step(np.zeros(nu, dtype=np.int64))


def trace(action_of, steps: int = 4, **options) -> list:
    """Observations and rewards of ``steps`` steps of a fresh env (seed 3) under ``action_of(t)``."""
    env = envs.load("marching", random_state=3, **options)
    ts = env.reset()
    out = [ts.observation]
    for t in range(steps):
        ts = env.step(action_of(t))
        out.append((ts.observation, ts.reward, ts.discount))
    return out


def same(a, b) -> bool:
    if isinstance(a, dict):
        return a.keys() == b.keys() and all(np.array_equal(a[k], b[k]) for k in a)
    if isinstance(a, tuple):
        return all(same(x, y) for x, y in zip(a, b, strict=True))
    return np.array_equal(a, b)


def test_integer_actions_equal_the_same_floats_bitwise():
    ints = [np.array([1, 0, 2, -1, 3, 1]) * (t + 1) for t in range(4)]
    reference = trace(lambda t: ints[t].astype(np.float64))
    for convert in (lambda a: a, lambda a: a.astype(np.int32), lambda a: a.tolist(), tuple):
        got = trace(lambda t, convert=convert: convert(ints[t]))
        assert all(same(x, y) for x, y in zip(got, reference, strict=True))


def test_out_of_bounds_actions_are_still_clipped_to_the_spec():
    spec = envs.load("marching", random_state=3).action_spec()
    big = np.tile([1e6, -1e6], 3)
    clipped = np.clip(big, spec.minimum, spec.maximum)
    assert all(same(x, y) for x, y in zip(trace(lambda t: big), trace(lambda t: clipped), strict=True))


# -- gymnasium, PettingZoo, the vector environment -------------------------------------------------------


@pytest.mark.parametrize("how", ["gym_env", "make"])
def test_gymnasium_refuses_wrong_actions(how):
    gymnasium = pytest.importorskip("gymnasium")
    pytest.importorskip("shimmy")
    if how == "gym_env":
        env = envs.gym_env("marching", **SHORT)
    else:
        env = gymnasium.make("carform_mj:carform/Marching-v0", **SHORT)
    env.reset(seed=0)
    for action in (np.zeros(5), np.zeros((6, 1)), np.zeros(6, dtype=complex), None, np.full(6, np.inf)):
        with pytest.raises(ValueError, match=r"^action: expected"):
            env.step(action)
    env.step(env.action_space.sample())
    env.step(np.zeros(6, dtype=np.int64))
    env.close()


def test_pettingzoo_refuses_wrong_actions():
    pytest.importorskip("pettingzoo")
    env = envs.parallel_env("marching", **SHORT)
    env.reset(seed=0)
    for bad, needle in [
        (np.zeros(3), r"^actions\['car1'\]: expected shape \(2,\).*got an array of shape \(3,\)"),
        (np.zeros((2, 1)), r"shape \(2, 1\)"),
        (1.0, r"a float of shape \(\)"),
        (np.zeros(2, dtype=complex), "complex"),
        ([True, False], "booleans"),
        (None, "got None"),
        ([0.0, np.nan], r"^actions\['car1'\]: expected finite real numbers.*nan at index 1"),
    ]:
        with pytest.raises(ValueError, match=needle):
            env.step({"car0": np.zeros(2), "car1": bad})
    with pytest.raises(ValueError, match="no agent 'car7'"):
        env.step({"car0": np.zeros(2), "car7": np.zeros(2)})
    with pytest.raises(ValueError, match="expected a dict"):
        env.step(np.zeros(6))
    _, rewards, *_ = env.step({"car0": [1, 0], "car2": np.zeros(2, dtype=np.float32)})  # car1 missing: (0, 0)
    assert set(rewards) == {"car0", "car1", "car2"}
    env.close()


@pytest.fixture(scope="module")
def vec():
    pytest.importorskip("gymnasium")
    pytest.importorskip("shimmy")
    v = envs.vector_env("marching", 4, nthread=1, **SHORT)
    v.reset(seed=0)
    yield v
    v.close()


@pytest.mark.parametrize(
    ("actions", "needle"),
    [
        (np.zeros((3, 6)), r"shape \(3, 6\)"),
        (np.zeros((5, 6)), r"shape \(5, 6\)"),
        (np.zeros((1, 6)), r"shape \(1, 6\)"),
        (np.zeros(6), r"shape \(6,\)"),
        (np.zeros(24), r"shape \(24,\)"),
        (np.zeros((4, 5)), r"shape \(4, 5\)"),
        (np.zeros((4, 6, 1)), r"shape \(4, 6, 1\)"),
        (np.zeros((4, 6), dtype=bool), "booleans"),
        (np.zeros((4, 6), dtype=complex), "complex"),
        (None, "got None"),
    ],
)
def test_the_vector_env_refuses_a_wrong_batch(vec, actions, needle):
    steps = vec.steps.copy()
    expected = r"^actions: expected shape \(4, 6\) of finite real numbers \(int or float; a row per env"
    with pytest.raises(ValueError, match=expected) as err:
        vec.step(actions)
    assert re.search(needle, str(err.value))
    assert np.array_equal(vec.steps, steps)


def test_the_vector_env_refuses_a_nan_in_any_row(vec):
    actions = np.zeros((4, 6))
    actions[2, 3] = np.nan
    with pytest.raises(ValueError, match=r"^actions: expected finite.*nan at index \(2, 3\)"):
        vec.step(actions)
    vec.step(np.zeros((4, 6), dtype=np.int64))
    vec.step(np.zeros((4, 6)).tolist())


# -- the bounded world (issue 31, item 3, in the environments' own step loop) -----------------------------


def world_xy(env) -> np.ndarray:
    """``(N, 2)`` every car's free-joint x, y now (what the world check reads)."""
    ix = env.task.index
    return np.stack([env.physics.data.qpos[ix.free_qpos], env.physics.data.qpos[ix.free_qpos + 1]], axis=1)


def test_a_car_beyond_the_world_ends_the_episode_as_a_physics_error():
    from dm_control.rl import control as rl_control

    from carform_mj import scenario

    for strict in (False, True):
        env = envs.load("marching", random_state=0, raise_exception_on_physics_error=strict, **SHORT)
        env.reset()
        env.physics.data.qpos[env.task.index.free_qpos[1]] = 2 * scenario.WORLD_LIMIT  # car1, finite
        if strict:
            with pytest.raises(
                rl_control.PhysicsError, match=r"car1 left the world \(\|x\| or \|y\| beyond 1e\+07 m"
            ):
                env.step(np.zeros(6))
            continue
        ts = env.step(np.zeros(6))
        assert ts.last() and ts.reward == 0.0 and ts.discount == 0.0  # terminal, as a MuJoCo warning
        assert all(np.isfinite(v).all() for v in ts.observation.values())
        assert env.step(np.zeros(6)).first()  # the next step starts a new episode, inside the world
        assert (np.abs(world_xy(env)) < 1e3).all()


def test_a_car_driving_out_of_the_world_ends_the_episode_and_nothing_before_changes(monkeypatch):
    from carform_mj.envs import tasks

    def episode() -> tuple[list, list[float]]:
        env = envs.load("marching", random_state=3, time_limit=1.0)
        steps, reach = [env.reset()], [float(np.abs(world_xy(env)).max())]
        while not steps[-1].last():
            steps.append(env.step(np.tile([0.5, 0.0], 3)))  # straight on
            reach.append(float(np.abs(world_xy(env)).max()))
        return steps, reach

    reference, reach = episode()
    assert len(reference) == 51 and reach[10] > max(reach[:10])
    # a world that ends between the farthest car's position after steps 9 and 10
    monkeypatch.setattr(tasks, "WORLD_LIMIT", (reach[9] + reach[10]) / 2)
    bounded, _ = episode()
    assert len(bounded) == 11 and bounded[10].last()
    assert bounded[10].reward == 0.0 and bounded[10].discount == 0.0
    for got, want in zip(bounded[:10], reference[:10], strict=True):  # bitwise, until the exit
        assert got.step_type == want.step_type and got.reward == want.reward
        assert got.discount == want.discount and same(got.observation, want.observation)
    assert same(bounded[10].observation, reference[10].observation)  # the state it left in


def test_gymnasium_and_pettingzoo_see_a_world_exit_as_terminated():
    pytest.importorskip("gymnasium")
    pytest.importorskip("shimmy")
    pytest.importorskip("pettingzoo")
    from carform_mj import scenario

    env = envs.gym_env("marching", **SHORT)
    env.reset(seed=0)
    dm = env._env  # shimmy's DmControlCompatibilityV0 holds the dm-control environment
    dm.physics.data.qpos[dm.task.index.free_qpos[2] + 1] = -3 * scenario.WORLD_LIMIT  # car2's y
    _, reward, terminated, truncated, _ = env.step(np.zeros(6))
    assert terminated and not truncated and reward == 0.0
    env.close()
    par = envs.parallel_env("marching", **SHORT)
    par.reset(seed=0)
    dm = par._env
    dm.physics.data.qpos[dm.task.index.free_qpos[0]] = 3 * scenario.WORLD_LIMIT
    _, rewards, terminations, truncations, _ = par.step({f"car{i}": np.zeros(2) for i in range(3)})
    assert all(terminations.values()) and not any(truncations.values()) and set(rewards.values()) == {0.0}
    par.close()


def test_the_vector_env_ends_only_the_environment_whose_car_left_the_world():
    pytest.importorskip("gymnasium")
    pytest.importorskip("shimmy")
    from carform_mj import scenario

    runs = []
    for escape in (False, True):
        v = envs.vector_env("marching", 4, nthread=1, **SHORT)
        v.reset(seed=0)
        if escape:
            v._qpos[2, v.task.index.free_qpos[0]] = 5 * scenario.WORLD_LIMIT  # env 2's car0
        actions = np.tile([0.5, 0.1], (4, 3))
        runs.append([v.step(actions), v.step(actions)])
        v.close()
    (plain, _), (escaped, after) = runs
    obs, reward, terminated, truncated, info = escaped
    assert terminated.tolist() == [False, False, True, False] and not truncated.any()
    assert info["diverged"].tolist() == [False, False, True, False] and reward[2] == 0.0
    for b in (0, 1, 3):  # the neighbours, bitwise as without the runaway
        assert reward[b] == plain[1][b]
        assert all(np.array_equal(obs[k][b], plain[0][k][b]) for k in obs)
    assert not after[2][2] and after[1][2] == 0.0  # the next step resets env 2 (autoreset)
