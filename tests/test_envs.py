"""dm_control composer environments (``carform_mj.envs``): dm_env contract, suite-style checks,
the read-out and the actuator layer against the physics backend, the sensed-robot observations,
the PaperController (laws, avoidance) against the backend's law, the default tasks against a random
policy, gymnasium and PettingZoo.

Fast (~45 s on 2 shared cores): short episodes through ``time_limit``; the longest runs are one
25 s marching episode under the PaperController and 3 × 10 s of each default task on the vector
environment.
"""

from __future__ import annotations

import math
import os
import subprocess
import sys
import textwrap
from typing import ClassVar

import dm_env
import mujoco
import numpy as np
import pytest
from absl.testing import absltest
from dm_control import mjcf
from dm_control.rl import control as rl_control
from dm_env import test_utils

from carform_mj import carmodel, control, envs, kernels, scenario, world
from carform_mj import rollout as rollout_mod
from carform_mj.backends import physics
from carform_mj.control import Avoidance
from carform_mj.envs import index as world_index
from carform_mj.envs.tasks import DEFAULT_STEER_RATE_BOUND
from carform_mj.mujoco_car import physical_controller
from carform_mj.vehicle import Vehicle

QUIET = {"position_noise": 0.0, "heading_noise": 0.0, "steer_noise": 0.0}


def near_slot_scenario(k: float = 1.0, duration: float = 30.0, **vehicle) -> scenario.Scenario:
    """The paper's Sim 2 (vehicle, b* = π/8, graph, ellipse) with the robots started 4-5 m off
    their slots, heading along ṁ(0), and the gain ``k``."""
    base = scenario.load("paper_marching_saturated")
    m0, md0 = base.trajectory.sample(0.0)
    d = base.graph.relative_to(base.control.leader)
    theta = math.atan2(md0[1], md0[0])
    robots = []
    for i, off in enumerate([(-4.0, 3.0), (3.0, -4.0), (4.0, 2.0)]):
        xy = m0 + d[i] + np.array(off) - 3.5 * np.array([math.cos(theta), math.sin(theta)])
        robots.append({"pose": [float(xy[0]), float(xy[1]), theta, 0.0]})
    return base.replace(
        name="near_slots",
        robots=robots,
        duration=duration,
        control={**base.table["control"], "k": k},
        vehicle={**base.table["vehicle"], **vehicle},
    )


def run_episode(env, policy, max_steps: int = 100_000):
    time_step = env.reset()
    steps = [time_step]
    while not time_step.last() and len(steps) <= max_steps:
        time_step = env.step(policy(time_step))
        steps.append(time_step)
    return steps


def random_policy(env, seed: int):
    spec = env.action_spec()
    rng = np.random.RandomState(seed)
    return lambda time_step: rng.uniform(spec.minimum, spec.maximum)


# -- dm_env contract --------------------------------------------------------------------------------


class _Contract(test_utils.EnvironmentTestMixin):
    TASK = ""
    OPTIONS: ClassVar[dict] = {}

    def make_object_under_test(self):
        return envs.load(self.TASK, random_state=0, time_limit=0.2, **self.OPTIONS)

    def make_action_sequence(self):
        # 0.2 s = 10 control steps: 25 actions cross the end of an episode twice.
        policy = random_policy(self.environment, 1)
        for _ in range(25):
            yield policy(None)


class FormationContractTest(_Contract, absltest.TestCase):
    TASK = "formation"


class MarchingContractTest(_Contract, absltest.TestCase):
    TASK = "marching"


class MarchingRawContractTest(_Contract, absltest.TestCase):
    TASK = "marching"
    OPTIONS: ClassVar[dict] = {"action_mode": "raw"}


# -- load ---------------------------------------------------------------------------------------------


def test_tasks_and_load_errors() -> None:
    assert envs.TASKS == ("formation", "marching")
    with pytest.raises(ValueError, match="task_name"):
        envs.load("parade")
    with pytest.raises(ValueError, match=r"control\.mode"):
        envs.load("formation", scenario="paper_marching")
    with pytest.raises(ValueError, match="num_robots"):
        envs.load("marching", scenario="paper_marching", num_robots=4)
    with pytest.raises(TypeError, match="unknown option"):
        envs.load("marching", time_limt=1.0)
    with pytest.raises(ValueError, match="action_mode"):
        envs.load("marching", action_mode="torque")


@pytest.mark.parametrize(("task", "n"), [("formation", 4), ("marching", 5)])
def test_generated_defaults(task: str, n: int) -> None:
    env = envs.load(task, num_robots=n, random_state=0, time_limit=0.1)
    steps = run_episode(env, random_policy(env, 0))
    assert env.task.num_robots == n and steps[-1].last()
    assert env.action_spec().shape == (2 * n,)
    assert f"car{n - 1}/neighbour_alpha" in steps[-1].observation


def test_scenario_seeds_the_task() -> None:
    sc = scenario.load("paper_marching_saturated")
    env = envs.load("marching", scenario="paper_marching_saturated", time_limit=0.1)
    task = env.task
    assert task.control_timestep == sc.physics.control_dt
    assert env.physics.timestep() == sc.physics.timestep
    assert task.num_robots == sc.num_robots and task.leader == sc.control.leader
    assert task.max_steps == 5
    v_max, u_max = task.input_bounds
    np.testing.assert_allclose(v_max, world.effective_max_speed(sc) / 3.0)
    np.testing.assert_array_equal(u_max, DEFAULT_STEER_RATE_BOUND)  # the scenario sets no max_steer_rate
    limit = env.physics.model.jnt_range[env.physics.model.name2id("car0/steer", "joint")]
    np.testing.assert_allclose(limit, [-math.pi / 8, math.pi / 8])


# -- suite-style checks --------------------------------------------------------------------------------


@pytest.mark.parametrize("task", envs.TASKS)
def test_components_have_names(task: str) -> None:
    env = envs.load(task, time_limit=0.1)
    model = env.physics.model
    for kind, size in [("body", "nbody"), ("joint", "njnt"), ("geom", "ngeom"), ("site", "nsite"),
                       ("camera", "ncam"), ("light", "nlight"), ("texture", "ntex"), ("material", "nmat"),
                       ("actuator", "nu"), ("sensor", "nsensor")]:  # fmt: skip
        for k in range(getattr(model, size)):
            assert model.id2name(k, kind), f"unnamed {kind} {k}"
    assert model.ncam >= 2


@pytest.mark.parametrize("task", envs.TASKS)
def test_observations_conform_and_are_finite(task: str) -> None:
    env = envs.load(task, random_state=3, time_limit=0.5)
    spec = env.observation_spec()
    for time_step in run_episode(env, random_policy(env, 3)):
        assert set(time_step.observation) == set(spec)
        for name, value in time_step.observation.items():
            assert value.shape == spec[name].shape and value.dtype == spec[name].dtype == np.float64, name
            assert np.all(np.isfinite(value)), name
        if not time_step.first():
            assert isinstance(time_step.reward, float) and 0.0 <= time_step.reward <= 1.0
            assert isinstance(time_step.discount, float) and time_step.discount in (0.0, 1.0)
    assert not env.physics.data.warning.number.any()


def test_observations_do_not_share_memory() -> None:
    env = envs.load("marching", time_limit=0.2)
    first = env.reset()
    second = env.step(np.zeros(env.action_spec().shape))
    for name, value in first.observation.items():
        assert not np.may_share_memory(value, second.observation[name]), name


@pytest.mark.parametrize("task", envs.TASKS)
def test_same_seed_same_episodes(task: str) -> None:
    runs = []
    for _ in range(2):
        env = envs.load(task, random_state=7, time_limit=0.2)
        policy = random_policy(env, 7)
        runs.append(run_episode(env, policy) + run_episode(env, policy))
    assert len(runs[0]) == len(runs[1])
    for a, b in zip(*runs, strict=True):
        assert a.step_type == b.step_type and a.reward == b.reward and a.discount == b.discount
        for name in a.observation:
            np.testing.assert_array_equal(a.observation[name], b.observation[name], err_msg=name)


def test_different_seeds_different_initial_states() -> None:
    first = {}
    for seed in (1, 2):
        env = envs.load("marching", random_state=seed, time_limit=0.1)
        first[seed] = (env.reset().observation, env.task.initial_poses)
        again = env.reset().observation  # and the next episode of one seed differs too
        assert not np.array_equal(again["car0/pose"], first[seed][0]["car0/pose"])
    assert not np.array_equal(first[1][0]["car1/pose"], first[2][0]["car1/pose"])
    noise = first[1][1] - envs.defaults.marching_near_slots().poses
    assert np.all(np.abs(noise[:, :2]) <= 2.0) and np.all(np.abs(noise[:, 2]) <= 0.3)
    assert np.all(np.abs(first[1][1][:, 3]) <= math.pi / 8)


# -- the state read-out, actuator layer and termination --------------------------------------------------


def test_observations_are_the_backend_read_out() -> None:
    env = envs.load("formation", scenario="formation_wedge", random_state=0, time_limit=0.4)
    time_step = run_episode(env, random_policy(env, 0))[-1]
    task, ph = env.task, env.physics
    obs = time_step.observation
    index = world_index.world_index(ph, task.robots)
    pose = world.measured_pose(ph.model.ptr, ph.data.ptr, index)
    alpha = world.measured_alpha(ph.model.ptr, ph.data.ptr, index)  # refreshes the kinematics
    for i, nbr in enumerate(task.neighbours):
        p = f"car{i}/"
        np.testing.assert_array_equal(obs[p + "pose"], pose[i, :3])
        np.testing.assert_array_equal(obs[p + "steering_angle"], pose[i, 3:])
        np.testing.assert_allclose(obs[p + "alpha"], alpha[i], atol=1e-12)
        np.testing.assert_array_equal(obs[p + "steer_state"], task.steer_state[i : i + 1])
        # Path graph: the ends have one neighbour and a zero pad slot.
        degree = len(nbr)
        np.testing.assert_allclose(obs[p + "neighbour_alpha"][:degree], alpha[nbr] - alpha[i], atol=1e-12)
        np.testing.assert_array_equal(obs[p + "neighbour_alpha"][degree:], 0.0)
        np.testing.assert_array_equal(obs[p + "neighbour_mask"], [1.0] * degree + [0.0] * (2 - degree))
        shape = task.scenario.graph.shape()
        np.testing.assert_allclose(obs[p + "neighbour_offset"][:degree], shape[i] - shape[nbr], atol=1e-9)
        wheels = ph.data.qvel[index.wheel_dof[i]]
        np.testing.assert_array_equal(obs[p + "wheel_speeds"], wheels)
    # The reward's error is the rollout contract's (rollout.reference) at this instant.
    _, ref = rollout_reference(task, alpha)
    np.testing.assert_allclose(task.errors(ph), alpha - ref, atol=1e-12)


def rollout_reference(task, alpha):
    m, ref = rollout_mod.reference(task.scenario, np.array([task.time]), alpha[None])
    return m[0], ref[0]


def test_index_names_the_same_elements() -> None:
    env = envs.load("formation", scenario="formation_wedge", time_limit=0.1)
    model, index = env.physics.model, world_index.world_index(env.physics, env.task.robots)
    for i in range(env.task.num_robots):
        assert model.id2name(int(index.steer_actuator[i, 0]), "actuator") == f"car{i}/steer"
        assert model.id2name(int(index.chassis_geom[i]), "geom") == f"car{i}/chassis_collision"
        assert model.id2name(int(index.alpha_site[i]), "site") == f"car{i}/alpha"
        names = [model.id2name(int(a), "actuator") for a in index.wheel_actuator[i]]
        assert names == [f"car{i}/{w}_drive" for w in ("front", "rear_left", "rear_right")]
        joint = model.dof_jntid[index.free_dof[i]]
        assert model.id2name(int(joint), "joint") == f"car{i}/"
        assert model.jnt_qposadr[joint] == index.free_qpos[i]


def test_matches_the_physics_backend() -> None:
    """Same scenario, no noise, the paper's law: the composer env reproduces physics.simulate."""
    sc = near_slot_scenario(duration=5.0, max_steer_rate=1.0)
    reference = physics.simulate(sc)
    env = envs.load("marching", scenario=sc, **QUIET)
    assert env.task.input_bounds[1].tolist() == [1.0] * 3  # the scenario's steering-rate limit
    policy = envs.PaperController(env)
    time_step = env.reset()
    alphas = [env.task.alphas(env.physics)]
    while not time_step.last():
        time_step = env.step(policy(time_step))
        alphas.append(env.task.alphas(env.physics))
    alphas = np.array(alphas)
    record = reference.alpha[:: round(sc.physics.control_dt / sc.sim.record_dt)]
    assert alphas.shape == record.shape
    # Not bitwise: dm_control's attachment frame holds the free joint, which changes the rounding.
    assert np.abs(alphas - record).max() < 1e-4


def test_collision_terminates_with_zero_discount(head_on_pair) -> None:
    for terminate in (True, False):
        env = envs.load("formation", scenario=head_on_pair, terminate_on_collision=terminate, **QUIET)
        forward = np.tile([env.task.input_bounds[0][0], 0.0], 2)
        steps = run_episode(env, lambda ts, a=forward: a)
        assert env.task.collided
        if terminate:
            assert steps[-1].last() and steps[-1].discount == 0.0 and len(steps) - 1 < env.task.max_steps
        else:
            assert len(steps) - 1 == env.task.max_steps and steps[-1].discount == 1.0


def test_without_car_contacts_the_cars_drive_through_each_other(head_on_pair) -> None:
    """``[physics] car_contacts = false`` reaches the environment's cars: driven head on, they pass
    through each other and nothing collides."""
    ghost = head_on_pair.replace(physics={"car_contacts": False})
    env = envs.load("formation", scenario=ghost, terminate_on_collision=True, **QUIET)
    forward = np.tile([env.task.input_bounds[0][0], 0.0], 2)
    steps = run_episode(env, lambda ts, a=forward: a)
    assert not env.task.collided and len(steps) - 1 == env.task.max_steps
    x0, x1 = (steps[-1].observation[f"car{i}/pose"][0] for i in (0, 1))
    assert x0 > 12.0 and x1 < 0.0  # each past the other's start


def test_driving_straight_reads_back_the_input() -> None:
    """v = 1/s straight ahead: the front wheel rolls at l3·v/r, the car moves at l3·v = 3 m/s."""
    env = envs.load("marching", scenario=straight_line_scenario(), time_limit=3.0, **QUIET)
    steps = run_episode(env, lambda ts: np.array([1.0, 0.0]))
    obs = steps[-1].observation
    forward, lateral, yaw_rate = obs["car0/body_velocity"]
    assert forward == pytest.approx(3.0, rel=0.01) and abs(lateral) < 1e-3 and abs(yaw_rate) < 1e-3
    np.testing.assert_allclose(obs["car0/wheel_speeds"], 3.0 / 0.35, rtol=0.01)
    assert obs["car0/pose"][0] > 5.0 and abs(obs["car0/pose"][1]) < 1e-2


def straight_line_scenario() -> scenario.Scenario:
    """One paper tricycle marching along a line (only its inputs matter here)."""
    return scenario.from_table(
        {
            "name": "straight",
            "duration": 3.0,
            "control": {"mode": "marching", "k": 1.0},
            "trajectory": {"type": "line", "start": [0.0, 0.0], "velocity": [1.0, 0.0]},
            "formation": {"graph": "complete", "shape": [[0.0, 0.0]]},
            "robots": [{"pose": [0.0, 0.0, 0.0, 0.0]}],
        }
    )


def test_time_limit_truncates() -> None:
    env = envs.load("marching", time_limit=0.3, **QUIET)
    steps = run_episode(env, lambda ts: np.zeros(6))
    assert len(steps) - 1 == 15 and steps[-1].last() and steps[-1].discount == 1.0
    assert env.step(np.zeros(6)).first()


def test_physics_error_ends_the_episode() -> None:
    env = envs.load("marching", time_limit=1.0)
    env.reset()
    env.physics.data.qvel[:] = 1e12  # beyond mjMAXVAL: MuJoCo warns BADQVEL and resets the state
    time_step = env.step(np.zeros(6))
    assert time_step.last() and time_step.discount == 0.0 and time_step.reward == 0.0
    assert env.step(np.zeros(6)).first()
    strict = envs.load("marching", time_limit=1.0, raise_exception_on_physics_error=True)
    strict.reset()
    strict.physics.data.qvel[:] = 1e12
    with pytest.raises(rl_control.PhysicsError):
        strict.step(np.zeros(6))


def test_markers_change_nothing() -> None:
    runs = []
    for markers in (True, False):
        env = envs.load("marching", random_state=4, time_limit=1.0, markers=markers)
        runs.append([ts.observation["car2/alpha"] for ts in run_episode(env, random_policy(env, 4))])
    np.testing.assert_allclose(runs[0], runs[1], atol=1e-9)


def test_raw_actions_reach_the_actuators() -> None:
    env = envs.load("marching", action_mode="raw", time_limit=0.1)
    spec = env.action_spec()
    assert spec.shape == (env.physics.model.nu,) and np.all(np.isfinite(spec.minimum))
    assert spec.name.split("\t")[0] == "car0/front_drive"
    env.reset()
    action = np.clip(np.full(spec.shape, 100.0), spec.minimum, spec.maximum)
    env.step(np.full(spec.shape, 100.0))
    np.testing.assert_array_equal(env.physics.data.ctrl, action)
    assert "car0/steer_state" not in env.observation_spec()


def test_ackermann_cars() -> None:
    sc = scenario.load("formation_wedge")
    sc = sc.replace(vehicle={**sc.table["vehicle"], "model": "ackermann"})
    env = envs.load("formation", scenario=sc, random_state=0, time_limit=0.5)
    policy = envs.PaperController(env)
    steps = run_episode(env, policy)
    assert steps[-1].observation["car0/wheel_speeds"].shape == (4,)
    assert not env.physics.data.warning.number.any()


# -- PaperController -----------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("task", "name", "options"),
    [
        ("marching", "paper_marching_saturated", {}),
        ("formation", "formation_wedge", {}),
        ("marching", "paper_marching_saturated", {"law": "saturation_aware"}),
        ("marching", None, {}),  # the default: saturation-aware with the avoidance field
        ("formation", None, {"law": "saturation_aware", "avoidance": True}),
        ("formation", "head_on_swap", {}),  # the scenario's [avoidance]
        (
            "formation",
            "formation_wedge",
            {"avoidance": Avoidance(radius=15.0, safety=5.0, gain=0.0, filter="cbf")},
        ),
    ],
)
def test_paper_controller_is_the_core_law(task: str, name: str | None, options: dict) -> None:
    """From the observations alone, the backend's law on the true measured state (speed included) to 1e-9."""
    env = envs.load(task, scenario=name, random_state=5, time_limit=1.0, sensing_radius=20.0)
    policy = envs.PaperController(env, **options)
    raw = envs.PaperController(env, clip=False, **options)
    law = raw.controller
    assert options.get("law", law.law) == law.law
    if options.get("avoidance"):
        assert law.avoidance is not None
    expected_law = physical_controller(env.task.scenario, env.task.index)
    if not options:
        assert law.law == expected_law.law and law.avoidance == expected_law.avoidance
        np.testing.assert_array_equal(law.v_max, expected_law.v_max)
    low, high = env.action_spec().minimum, env.action_spec().maximum
    time_step, checked = env.reset(), 0
    timer, direction, along = (np.zeros(env.task.num_robots) for _ in range(3))
    while not time_step.last():
        ph, t = env.physics, env.task
        traj = t.scenario.trajectory
        m, m_dot = traj.sample(t.time) if traj is not None else (np.zeros(2), np.zeros(2))
        pose = t.poses(ph)
        speed = np.zeros(t.num_robots)
        kernels.measure_speed(ph.data.qvel, t.index.free_dof, pose, t.index.l3, speed)
        speed = speed if law.law == "saturation_aware" else None
        alpha = t.alphas(ph)
        if law.steer_feedback == "physical":
            v, u = law.command(pose, t.steer_state, m, m_dot, alpha=alpha, speed=speed)
        else:  # robot i's own α is that of its fed-back pose, its neighbours' the observed sites
            own = carmodel.alpha(law.feedback_pose(pose, t.steer_state), law.l3, law.e)
            v, u = np.empty(t.num_robots), np.empty(t.num_robots)
            for i in range(t.num_robots):
                view = alpha.copy()
                view[i] = own[i]
                vi, ui = law.command(pose, t.steer_state, m, m_dot, alpha=view, speed=speed)
                v[i], u[i] = vi[i], ui[i]
        if speed is not None:
            dt = t.control_timestep
            v, timer, direction, along = control.blocked_escape(v, speed, law.v_max, timer, direction, along,
                                                                dt)  # fmt: skip
        expected = np.stack([v, u], axis=1).ravel()
        np.testing.assert_allclose(raw.action(time_step.observation), expected, rtol=1e-9, atol=1e-9)
        np.testing.assert_allclose(policy(time_step), np.clip(expected, low, high), rtol=1e-9, atol=1e-9)
        checked += 1
        time_step = env.step(policy(time_step))
    assert checked >= 20  # formation_wedge's closest pair may collide before the time limit


def test_paper_controller_runs_the_escape_and_forgets_it_at_an_episode_start() -> None:
    """A car that pushes without moving backs off as in the physics backend (its numpy reference,
    fed the same observation with every car at rest); the timers are per environment and reset at
    ``first``."""
    env = envs.load("marching", scenario="paper_marching_saturated", random_state=1, time_limit=1.0)
    policy = envs.PaperController(env, law="saturation_aware", clip=False)
    law, dt = policy.controller, env.task.control_timestep
    obs = {key: np.array(value) for key, value in env.reset().observation.items()}
    for i in range(env.task.num_robots):
        obs[f"car{i}/speed"][:] = 0.0  # every car held where it stands
    v_law = policy.action(obs, first=True)[0::2]
    pushing = np.abs(v_law) > control.ESCAPE[0] * law.v_max
    assert pushing.any()
    timer, direction, along = policy_step(v_law, law, dt).T  # the first call was one period
    backed_off = np.zeros_like(pushing)
    for _ in range(200):  # 4 s: blocked for 1 s, then 2 s backing off, then the law again
        got = policy.action(obs)[0::2]
        want, timer, direction, along = control.blocked_escape(v_law, 0.0, law.v_max, timer, direction, along,
                                                               dt)  # fmt: skip
        np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(policy.blocked[0], np.stack([timer, direction, along], axis=1), atol=1e-12)
        backed_off |= np.sign(got) == -np.sign(v_law)
    np.testing.assert_array_equal(backed_off, pushing)
    # Batched: environment 0 starts an episode, environment 1 keeps its timers.
    batch = {key: np.stack([value, value]) for key, value in obs.items()}
    two = envs.PaperController(env, law="saturation_aware", clip=False)
    for _ in range(60):
        two.action(batch)
    held = two.blocked[1].copy()
    assert (held[pushing, 0] < 0).all()  # backing off
    two.action(batch, first=np.array([True, False]))
    np.testing.assert_allclose(two.blocked[0], policy_step(v_law, law, dt), atol=1e-12)
    assert (two.blocked[1, pushing, 0] > held[pushing, 0]).all()  # still counting up
    # The time step's first() resets a single environment's timers.
    policy.action(obs)
    assert policy(env.reset()) is not None and np.abs(policy.blocked[0, :, 0]).max() <= dt


def policy_step(v_law, law, dt):
    """The escape state after one control period of cars held at rest, from zero."""
    zero = np.zeros_like(v_law)
    _, timer, direction, along = control.blocked_escape(v_law, 0.0, law.v_max, zero, zero, zero, dt)
    return np.stack([timer, direction, along], axis=1)


def test_paper_controller_options() -> None:
    env = envs.load("formation", scenario="formation_wedge", time_limit=0.1)
    assert envs.PaperController(env).controller.avoidance is None
    default = envs.PaperController(env, avoidance=True).controller.avoidance
    assert default == Avoidance(radius=env.task.sensing_radius, **envs.policy.DEFAULT_AVOIDANCE)
    assert (
        envs.PaperController(envs.load("formation", time_limit=0.1), avoidance=False).controller.avoidance
        is None
    )
    with pytest.raises(ValueError, match="law"):
        envs.PaperController(env, law="fastest")
    with pytest.raises(ValueError, match="action_mode"):
        envs.PaperController(envs.load("marching", action_mode="raw", time_limit=0.1))


def test_saturation_aware_law_matches_the_physics_backend() -> None:
    """The saturation-aware law from the observations (measured speed included) drives the cars as
    physics.simulate does (not bitwise: dm_control's attachment frame changes the rounding).

    With the measured steering angle as feedback: with the law's default ``"commanded"`` the backend's
    robots exchange the α of their commanded pose, while an environment observes its neighbours' sites.
    """
    sc = near_slot_scenario(duration=5.0, max_steer_rate=1.0)
    control_table = {**sc.table["control"], "law": "saturation_aware", "steer_feedback": "physical"}
    sc = sc.replace(control=control_table)
    reference = physics.simulate(sc)
    env = envs.load("marching", scenario=sc, **QUIET)
    policy = envs.PaperController(env)
    assert policy.controller.law == "saturation_aware" and np.isfinite(policy.controller.lateral_accel).all()
    time_step = env.reset()
    alphas = [env.task.alphas(env.physics)]
    while not time_step.last():
        time_step = env.step(policy(time_step))
        alphas.append(env.task.alphas(env.physics))
    record = reference.alpha[:: round(sc.physics.control_dt / sc.sim.record_dt)]
    assert np.abs(np.array(alphas) - record).max() < 1e-4


def test_paper_controller_tracks_the_marching_reference() -> None:
    """From 4-5 m off the slots, the law with k = 1 brings the α error below 0.1 m (measured, seed
    0: mean error 5.15 m at t = 0, 3.04 m at 5 s, 0.87 m at 10 s, 0.089 m at 15 s, 0.010 m at 20
    and 25 s; mean reward 0.97; docs/envs.md has other seeds)."""
    env = envs.load("marching", scenario=near_slot_scenario(k=1.0, duration=25.0), random_state=0)
    policy = envs.PaperController(env)
    time_step, errors, rewards = env.reset(), [], []
    errors.append(np.linalg.norm(env.task.errors(env.physics), axis=-1).mean())
    while not time_step.last():
        time_step = env.step(policy(time_step))
        errors.append(np.linalg.norm(env.task.errors(env.physics), axis=-1).mean())
        rewards.append(time_step.reward)
    errors = np.array(errors)
    assert not env.task.collided and time_step.discount == 1.0
    assert errors[0] > 4.0
    assert errors[-250:].max() < 0.1  # the last 5 s
    assert np.mean(rewards) > 0.9 and rewards[-1] > 0.99
    assert not env.physics.data.warning.number.any()


# -- gymnasium, PettingZoo, rendering ----------------------------------------------------------------------


@pytest.mark.filterwarnings("ignore:.*Box (action|observation) space:UserWarning")  # unbounded obs, v/u units
def test_gymnasium_check_env() -> None:
    pytest.importorskip("shimmy")
    env_checker = pytest.importorskip("gymnasium.utils.env_checker")
    env = envs.gym_env("marching", time_limit=0.5)
    env_checker.check_env(env, skip_render_check=True)
    obs, _ = env.reset(seed=0)
    assert env.observation_space.contains(obs)
    _, reward, terminated, truncated, _ = env.step(env.action_space.sample())
    assert 0.0 <= reward <= 1.0 and not terminated and not truncated


def test_pettingzoo_parallel_api() -> None:
    pytest.importorskip("shimmy")
    pytest.importorskip("pettingzoo")
    from pettingzoo.test import parallel_api_test

    env = envs.parallel_env("formation", scenario="formation_wedge", time_limit=0.5)
    parallel_api_test(env, num_cycles=50)
    obs, _ = env.reset(seed=1)
    assert set(obs) == set(env.possible_agents) and set(obs["car0"]) >= {"pose", "neighbour_alpha"}
    _, rewards, _, _, _ = env.step({a: env.action_space(a).sample() for a in env.agents})
    assert all(0.0 <= r <= 1.0 for r in rewards.values())


_RENDER = textwrap.dedent(
    """
    import sys
    try:
        from dm_control import mujoco
        xml = "<mujoco><worldbody><geom size='1'/></worldbody></mujoco>"
        mujoco.Physics.from_xml_string(xml).render(8, 8)
    except Exception as err:  # no OpenGL here
        print(f"no GL: {type(err).__name__}: {err}")
        sys.exit(77)
    import numpy as np
    from carform_mj import envs
    env = envs.load("marching", time_limit=0.1)
    env.reset()
    for camera in (-1, "top", "oblique"):
        image = env.physics.render(height=90, width=160, camera_id=camera)
        assert image.shape == (90, 160, 3) and image.std() > 0, camera
    print("rendered")
    """
)


def test_renders_headless() -> None:
    environ = {**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
    done = subprocess.run(
        [sys.executable, "-c", _RENDER], env=environ, capture_output=True, text=True, timeout=300
    )
    if done.returncode == 77:
        pytest.skip(done.stdout.strip() or "no OpenGL rendering backend")
    assert done.returncode == 0, done.stdout + done.stderr
    assert "rendered" in done.stdout


def test_step_type_sequence_of_a_policy_episode() -> None:
    env = envs.load("formation", time_limit=0.2)
    steps = run_episode(env, envs.PaperController(env))
    assert [s.step_type for s in steps] == [dm_env.StepType.FIRST] + [dm_env.StepType.MID] * 9 + [
        dm_env.StepType.LAST
    ]


@pytest.mark.parametrize(
    "params",
    [
        Vehicle(steer_limit=math.pi / 8, e=0.123456789, l3=3.14159265, max_speed=10.0),
        Vehicle(model="ackermann", l1=1.23456789, steer_limit=0.5, wheel_radius=0.3333333),
    ],
)
def test_robot_mjcf_is_robot_spec_exactly(params: Vehicle) -> None:
    """The composer robot compiles to robot_spec's numbers bit for bit (no XML rounding)."""
    mine = mjcf.Physics.from_mjcf_model(envs.CarLikeRobot(params).mjcf_model).model.ptr
    spec = world.robot_spec(params).compile()
    obj = mujoco.mjtObj
    checked = 0
    for kind, count, fields in [
        (obj.mjOBJ_BODY, "nbody", ("body_pos", "body_ipos", "body_mass", "body_inertia")),
        (obj.mjOBJ_GEOM, "ngeom", ("geom_size", "geom_pos", "geom_friction")),
        (obj.mjOBJ_SITE, "nsite", ("site_pos", "site_size")),
        (obj.mjOBJ_JOINT, "njnt", ("jnt_range", "jnt_axis", "jnt_pos")),
        (obj.mjOBJ_ACTUATOR, "nu", ("actuator_ctrlrange", "actuator_forcerange", "actuator_gainprm",
                                    "actuator_biasprm")),
    ]:  # fmt: skip
        for k in range(getattr(spec, count)):
            name = mujoco.mj_id2name(spec, kind, k)
            if name in ("world", "root"):
                continue
            other = mujoco.mj_name2id(mine, kind, name)
            assert other >= 0, name
            for field in fields:
                np.testing.assert_array_equal(
                    getattr(mine, field)[other], getattr(spec, field)[k], err_msg=name
                )
            checked += 1
    assert checked > 20


def test_tasks_refuse_a_network_they_do_not_model() -> None:
    with pytest.raises(ValueError, match=r"\[network\] table"):
        envs.load("formation", scenario="delay_square")


def test_paper_controller_refuses_avoidance_it_cannot_observe() -> None:
    env = envs.load("formation", scenario="head_on_swap", random_state=0, time_limit=0.2, sensing_radius=10.0)
    with pytest.raises(ValueError, match="farther than the environment senses"):
        envs.PaperController(env)  # the scenario's field reaches 14 m
    envs.PaperController(env, avoidance=False)


# -- avoidance observations, default tasks, variants ------------------------------------------------------


def test_sensed_robots_are_the_nearest_within_the_radius() -> None:
    env = envs.load(
        "formation",
        scenario="formation_wedge",
        random_state=2,
        time_limit=0.2,
        sensing_radius=25.0,
        sensed_robots=4,
    )
    time_step = run_episode(env, random_policy(env, 2))[-1]
    obs, n = time_step.observation, env.task.num_robots
    alpha = np.array([obs[f"car{i}/alpha"] for i in range(n)])
    theta = np.array([obs[f"car{i}/pose"][2] for i in range(n)])
    for i in range(n):
        d = np.hypot(*(alpha - alpha[i]).T)
        inside = [j for j in np.argsort(d, kind="stable") if j != i and d[j] < 25.0][:4]
        k = len(inside)
        p = f"car{i}/"
        np.testing.assert_array_equal(obs[p + "sensed_mask"], [1.0] * k + [0.0] * (4 - k))
        np.testing.assert_allclose(obs[p + "sensed_alpha"][:k], alpha[inside] - alpha[i], atol=1e-12)
        turn = np.angle(np.exp(1j * (theta[inside] - theta[i])))
        np.testing.assert_allclose(obs[p + "sensed_heading"][:k], turn, atol=1e-12)
        np.testing.assert_array_equal(obs[p + "sensed_alpha"][k:], 0.0)
    assert any(obs[f"car{i}/sensed_mask"].sum() < 4 for i in range(n))  # some pad slots were checked


def test_the_collision_gate_never_misses_a_contact(head_on_pair) -> None:
    """Wherever MuJoCo reports two chassis in contact, the bounding-sphere gate is open."""
    env = envs.load("formation", scenario=head_on_pair, terminate_on_collision=False, **QUIET)
    forward = np.tile([env.task.input_bounds[0][0], 0.0], 2)
    env.reset()
    touching = 0
    out = np.zeros(1, dtype=np.bool_)
    for _ in range(100):
        env.step(forward)
        data = env.physics.data.ptr
        env.task.chassis_near(data.qpos[None], np.ones(1, dtype=np.bool_), out)
        if env.task.car_contact(data):
            touching += 1
            assert out[0]
    assert touching > 0 and env.task.collided


def test_fused_substeps_are_the_hooks_bit_for_bit(head_on_pair) -> None:
    """``task.substeps`` (one compiled call after each substep) is composer's loop of the task's
    ``before_substep`` and ``after_substep`` hooks exactly: the state, the tyres and the collision
    flag at every step, through a crash, on the slip tyre."""
    fused, hooks = (envs.load("formation", scenario=head_on_pair, terminate_on_collision=False, **QUIET)
                    for _ in range(2))  # fmt: skip
    forward = np.tile([fused.task.input_bounds[0][0], 0.0], 2)
    fused.reset()
    hooks.reset()
    task, physics = hooks.task, hooks.physics
    assert task.slip_tyres is not None
    n_sub = round(task.control_timestep / task.physics_timestep)
    model, data = physics.model.ptr, physics.data.ptr
    crashed = 0
    for _ in range(100):
        fused.step(forward)
        task.before_step(physics, forward, None)
        for _ in range(n_sub):
            task.before_substep(physics, forward, None)
            mujoco.mj_step2(model, data)
            mujoco.mj_step1(model, data)
            task.after_substep(physics, None)
        task.after_step(physics, None)
        got = fused.physics.data.ptr
        for name in ("qpos", "qvel", "ctrl", "xfrc_applied"):
            assert np.array_equal(getattr(got, name), getattr(data, name)), name
        assert np.array_equal(fused.task.slip_tyres.deflection, task.slip_tyres.deflection)
        assert fused.task.collided == task.collided
        crashed += task.collided
    assert crashed > 0


@pytest.mark.parametrize("task", envs.TASKS)
def test_paper_controller_beats_a_random_policy(task: str) -> None:
    """Over 10 s of the default task, 3 seeds: the paper's law (with the task's avoidance) earns more
    than a uniformly random policy and never collides (docs/envs.md has the 20-seed table)."""
    pytest.importorskip("gymnasium")
    returns = {}
    for name in ("paper", "random"):
        vec = envs.vector_env(task, 3, random_state=0, nthread=1, time_limit=10.0)
        obs, _ = vec.reset()
        policy = envs.PaperController(vec) if name == "paper" else None
        rng = np.random.default_rng(0)
        total, done = np.zeros(3), np.zeros(3, dtype=bool)
        while not done.all():
            low, high = vec.single_action_space.low, vec.single_action_space.high
            action = policy.action(obs) if policy else rng.uniform(low, high, (3, low.size))
            obs, reward, terminated, truncated, info = vec.step(action)
            total += np.where(done, 0.0, reward)
            if name == "paper":
                assert not info["collided"].any()
            done |= terminated | truncated
        returns[name] = total
    assert returns["paper"].min() > returns["random"].max()


def test_paper_sim2_variant_is_the_paper_exactly() -> None:
    env = envs.load("paper_sim2", time_limit=0.1)
    sc = scenario.load("paper_marching_saturated")
    env.reset()
    np.testing.assert_array_equal(env.task.initial_poses, sc.poses)
    assert env.task.scenario.name == sc.name and env.task.scenario.duration == 250.0
    assert "paper_sim2" not in envs.TASKS and "paper_sim2" in envs.VARIANTS


class AvoidancePolicyContractTest(test_utils.EnvironmentTestMixin, absltest.TestCase):
    """dm_env's contract, the actions from PaperController(avoidance=True) on its observations."""

    def make_object_under_test(self):
        return envs.load("formation", random_state=0, time_limit=0.2)

    def make_action_sequence(self):
        policy = envs.PaperController(self.environment, avoidance=True)
        time_step = self.environment.reset()
        for _ in range(25):
            action = policy(time_step)
            yield action
            time_step = self.environment.step(action)
            if time_step.last():
                time_step = self.environment.reset()


def test_input_layer_is_the_backend_actuator_layer() -> None:
    """kernels.env_actuate (B environments at once) against control.steer_state_rate and
    world.apply_inputs, bit for bit, on random actions and steering states."""
    env = envs.load("formation", scenario="formation_wedge", random_state=1, time_limit=0.1)
    env.reset()
    task, data = env.task, env.physics.data.ptr
    index = task.index
    v_max, u_max = task.input_bounds
    layer = envs.InputLayer(index, ks=8.0, control_dt=0.02, v_max=v_max, u_max=u_max, num_envs=3)
    rng = np.random.default_rng(3)
    n = task.num_robots
    layer.steer_state[:] = rng.uniform(-0.6, 0.6, size=(3, n))
    before = layer.steer_state.copy()
    actions = rng.uniform(-8.0, 8.0, size=(3, 2 * n))
    ctrl = np.repeat(data.ctrl[None], 3, axis=0)
    qpos = np.repeat(data.qpos[None], 3, axis=0)
    layer.actuate(np.array([True, False, True]), actions, ctrl, qpos)
    for b in (0, 2):
        vu = actions[b].reshape(n, 2)
        v, u = np.clip(vu[:, 0], -v_max, v_max), np.clip(vu[:, 1], -u_max, u_max)
        state = before[b] + 0.02 * control.steer_state_rate(before[b], u, index.steer_limit, 8.0)
        np.testing.assert_array_equal(layer.steer_state[b], state)
        data.ctrl[:] = ctrl[1]
        applied = world.apply_inputs(None, data, index, v, control.sat(state, index.steer_limit), dt=0.02)
        np.testing.assert_array_equal(ctrl[b], data.ctrl)
        np.testing.assert_array_equal(layer.applied[b], applied)
    np.testing.assert_array_equal(layer.steer_state[1], before[1])  # inactive: untouched
