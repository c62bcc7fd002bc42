"""Bare MuJoCo replays that the benchmarks time the project's loops against.

:class:`Instrument` wraps the physics backend's world build (timing it, keeping each world) and, when
logging, its control step (keeping every servo target); :func:`logged` runs a scenario so;
:func:`bare_replay` steps ``mj_step`` alone over those targets: the same motion, bit for bit, with
nothing else. :func:`step_case` times an environment's ``env.step`` against its bare substeps.
"""

from __future__ import annotations

import time

import mujoco
import numpy as np

from carform_mj import scenario, tyres, world
from carform_mj.backends import physics


class Instrument:
    """Wraps ``World.from_scenario`` (time and keep each world) and, when logging, the control step."""

    def __init__(self, log_ctrl: bool) -> None:
        self.log_ctrl = log_ctrl
        self.ctrl: list[np.ndarray] = []
        self.worlds: list[world.World] = []
        self.build_s = self.build_cpu = 0.0

    def __enter__(self) -> Instrument:
        self._from_scenario = world.World.__dict__["from_scenario"]  # the classmethod object
        self._step = physics.Plant.step
        real_build = world.World.from_scenario

        def from_scenario(sc: scenario.Scenario) -> world.World:
            t0, c0 = time.perf_counter(), time.process_time()
            w = real_build(sc)
            self.build_s += time.perf_counter() - t0
            self.build_cpu += time.process_time() - c0
            self.worlds.append(w)
            return w

        world.World.from_scenario = from_scenario
        if self.log_ctrl:
            real_step = self._step

            def step(plant, active, qpos, qvel, ctrl, *args):
                real_step(plant, active, qpos, qvel, ctrl, *args)
                self.ctrl.append(ctrl.copy())

            physics.Plant.step = step
        return self

    def __exit__(self, *exc: object) -> None:
        world.World.from_scenario = self._from_scenario
        physics.Plant.step = self._step


def bare_replay(model: mujoco.MjModel, ctrl: list[np.ndarray], per_control: int, total: int,
                slip: tyres.SlipTyres | None = None) -> mujoco.MjData:  # fmt: skip
    """``mj_step`` alone over the logged servo targets, from the home keyframe; with ``slip`` (a
    fresh :class:`~carform_mj.tyres.SlipTyres` of the run's world, :func:`slip_tyres`) the slip tyre's
    forces before every step, as the physics loop applies them: then the same motion, bit for bit."""
    data = mujoco.MjData(model)
    world.reset_home(model, data)
    views = (data.qpos[None], data.qvel[None], data.cfrc_ext[None], data.xfrc_applied[None])
    one = np.ones(1, dtype=np.bool_)
    for k in range(-(-total // per_control)):
        data.ctrl[:] = ctrl[k][0]
        steps = min(per_control, total - k * per_control)
        if slip is None:
            mujoco.mj_step(model, data, nstep=steps)
            continue
        for _ in range(steps):
            slip.apply(one, *views)
            mujoco.mj_step(model, data)
    if data.warning.number.any():
        raise RuntimeError("bare replay: MuJoCo warned")
    return data


def slip_tyres(w: world.World, sc: scenario.Scenario) -> tyres.SlipTyres | None:
    """The slip tyre of ``sc``'s run in world ``w``, its deflections at rest; ``None`` on the contact tyre."""
    p = sc.physics
    if p.tyre != "slip":
        return None
    return tyres.SlipTyres([w.model], [w.index], [p.tyre_stiffness], [p.friction], p.timestep)


def logged(sc: scenario.Scenario) -> tuple[world.World, list[np.ndarray], int, int]:
    with Instrument(log_ctrl=True) as log:
        physics.simulate(sc)
    per_control = round(sc.physics.control_dt / sc.physics.timestep)
    return log.worlds[0], log.ctrl, per_control, round(sc.duration / sc.physics.timestep)


def step_case(env, actions: np.ndarray) -> tuple[float, float]:
    """(env.step time, bare substeps time) over the actions, alternating step by step."""
    physics, task = env.physics, env.task
    model, data = physics.model.ptr, physics.data.ptr
    n_sub = round(task.control_timestep / task.physics_timestep)
    full = bare = 0.0
    for a in actions:
        t0 = time.perf_counter()
        ts = env.step(a)
        full += time.perf_counter() - t0
        if ts.last():
            env.reset()
        state = mujoco.mj_stateSize(model, mujoco.mjtState.mjSTATE_INTEGRATION)
        saved = np.empty(state)
        mujoco.mj_getState(model, data, saved, mujoco.mjtState.mjSTATE_INTEGRATION)
        t0 = time.perf_counter()
        for _ in range(n_sub):
            mujoco.mj_step2(model, data)
            mujoco.mj_step1(model, data)
        bare += time.perf_counter() - t0
        mujoco.mj_setState(model, data, saved, mujoco.mjtState.mjSTATE_INTEGRATION)
        mujoco.mj_forward(model, data)
    return full, bare
