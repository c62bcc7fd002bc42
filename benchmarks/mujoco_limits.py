"""The project's three loops against MuJoCo's own limits, side by side in one run.

Usage::

    .venv/bin/python benchmarks/mujoco_limits.py [--rollouts 64] [--duration 3] [--threads 2] [--repeats 3]

Each ratio is the project's loop over MuJoCo doing the same steps with nothing else, per repeat
in alternating repeats (``benchmarks/_timing.py``), min / median reported (aims in brackets):

1. **batch** (aim ≤ 1.5): :func:`carform_mj.backends.physics.simulate_batch` of ``--rollouts``
   variants of the paper's Sim 2 (3 robots, saturated marching) that differ in their start poses
   (x, y, θ, β) and gain k, ``--duration`` simulated seconds each, on ``--threads`` threads: the
   whole call, world build included; against ``mujoco.rollout.rollout`` of the same world from
   the same start states, for the same steps, on as many ``MjData`` (threads), the servo targets
   of the batched run (logged in an untimed run) given per step. rollout records the state at
   every step; the batch every ``sim.record_dt``.
2. **env.step** (aim ≤ 1.5): one composer ``env.step`` of the marching task against its bare
   substeps (``mj_step2`` + ``mj_step1`` × 10 on the same model and data), interleaved
   (:func:`_replay.step_case`), 100 steps of each per repeat; on the default slip tyre, whose
   forces the environment computes between the substeps and the bare substeps leave out, and on
   the contact tyre (``[physics] tyre = "contact"``).
3. **300 robots** (aim ≤ 1.3): :func:`carform_mj.backends.physics.simulate` of ``group_random_300``
   for 10 s, less its world build, against the bare ``mj_step`` replay of its servo targets from
   the same keyframe (:func:`_replay.bare_replay`), and against that replay with the slip tyre's
   forces before every step (the scenario's tyre): the same motion, bit for bit.
"""

from __future__ import annotations

import argparse
import time

import mujoco
import mujoco.rollout
import numpy as np
from _replay import Instrument, bare_replay, logged, slip_tyres, step_case  # benchmarks/ is on sys.path
from _timing import Timings, alternating, min_med

from carform_mj import envs, scenario, world
from carform_mj.backends import physics


def batch_variants(n: int, duration: float) -> list[scenario.Scenario]:
    """``n`` Sim 2 scenarios from perturbed starts (seeded), gains spread over 4 … 6."""
    base = scenario.load("paper_marching_saturated").replace(duration=duration)
    rng = np.random.default_rng(0)
    out = []
    for i in range(n):
        robots = [dict(r) for r in base.table["robots"]]
        for r in robots:
            x, y, theta, _ = r["pose"]
            r["pose"] = [x + rng.normal(0, 2.0), y + rng.normal(0, 2.0), theta + rng.normal(0, 0.5),
                         rng.uniform(-0.3, 0.3)]  # fmt: skip
        k = 4.0 + 2.0 * i / max(n - 1, 1)
        out.append(base.replace(robots=robots, control={**base.table["control"], "k": k}))
    return out


def rollout_inputs(scenarios: list[scenario.Scenario], threads: int) -> tuple:
    """``(model, datas, initial_state, control, nstep)`` for ``mujoco.rollout.rollout``: the world of
    the first scenario, every scenario's start state, and the batched run's servo targets per step."""
    ref = scenarios[0]
    model = world.assemble_scenario(ref)[1]
    cars = world.vehicles(ref)
    spec = mujoco.mjtState.mjSTATE_FULLPHYSICS
    data = mujoco.MjData(model)
    home = model.key(world.HOME_KEY).id
    initial = []
    for sc in scenarios:
        start = world.start_fields(model, cars, sc.poses)
        mujoco.mj_resetData(model, data)
        data.qpos[:], data.ctrl[:] = start["key_qpos"][home], start["key_ctrl"][home]
        state = np.empty(mujoco.mj_stateSize(model, spec))
        mujoco.mj_getState(model, data, state, spec)
        initial.append(state)
    with Instrument(log_ctrl=True) as log:  # the batched run's servo targets, (B, nu) per period
        physics.simulate_batch(scenarios, nthread=threads)
    ctrl = log.ctrl
    per_control = round(ref.physics.control_dt / ref.physics.timestep)
    nstep = round(ref.duration / ref.physics.timestep)
    control = np.repeat(np.stack(ctrl, axis=1), per_control, axis=1)[:, :nstep]
    datas = [mujoco.MjData(model) for _ in range(threads)]
    return model, datas, np.stack(initial), np.ascontiguousarray(control), nstep


def bench_batch(args: argparse.Namespace) -> Timings:
    scenarios = batch_variants(args.rollouts, args.duration)
    model, datas, initial, control, nstep = rollout_inputs(scenarios, args.threads)
    physics.simulate_batch(scenarios[:2], nthread=args.threads)  # compiled kernels, warm caches
    variants = {
        "simulate_batch": lambda: physics.simulate_batch(scenarios, nthread=args.threads),
        "mujoco.rollout": lambda: mujoco.rollout.rollout(model, datas, initial, control, nstep=nstep),
    }
    return alternating(variants, args.repeats)


def bench_env(repeats: int, tyre: str, steps: int = 100) -> Timings:
    sc = envs.load("marching", random_state=0).task.scenario
    sc = sc.replace(physics={**sc.table.get("physics", {}), "tyre": tyre})
    env = envs.load("marching", scenario=sc, random_state=0)
    env.reset()
    spec = env.action_spec()
    actions = np.random.default_rng(0).uniform(spec.minimum, spec.maximum, (repeats + 1, steps, *spec.shape))
    step_case(env, actions[0, :5])  # compile and warm up
    t = Timings()
    for r in range(repeats):
        full, bare = step_case(env, actions[r + 1])
        t.add("env.step", full, full)
        t.add("substeps", bare, bare)
    return t


def bench_group(repeats: int, duration: float = 10.0) -> Timings:
    sc = scenario.load("group_random_300").replace(duration=duration)
    w, ctrl, per_control, total = logged(sc)
    build: list[float] = []

    def full() -> None:
        with Instrument(log_ctrl=False) as timed:
            physics.simulate(sc)
        build.append(timed.build_s)

    def bare() -> None:
        bare_replay(w.model, ctrl, per_control, total)

    def tyred() -> None:
        bare_replay(w.model, ctrl, per_control, total, slip_tyres(w, sc))

    t = alternating({"simulate": full, "bare": bare, "bare + tyre": tyred}, repeats)
    t.wall["loop"] = [f - b for f, b in zip(t.wall["simulate"], build, strict=True)]
    return t


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rollouts", type=int, default=64, help="batched Sim 2 variants (default 64)")
    parser.add_argument("--duration", type=float, default=3.0, help="simulated seconds each (default 3)")
    parser.add_argument("--threads", type=int, default=2, help="threads of the batch and of rollout")
    parser.add_argument("--repeats", type=int, default=3, help="alternating repeats (default 3)")
    args = parser.parse_args()
    wall = time.perf_counter()
    print(f"mujoco {mujoco.__version__}; {args.repeats} repeats; s, then the ratio, min / median")
    t = bench_batch(args)
    print(f"1. simulate_batch of {args.rollouts} Sim 2 starts x {args.duration:g} s, {args.threads} threads: "
          f"{min_med(t.stats('simulate_batch'))} s; mujoco.rollout {min_med(t.stats('mujoco.rollout'))} s; "
          f"ratio {min_med(t.ratio('simulate_batch', 'mujoco.rollout'))} (aim <= 1.5)",
          flush=True)  # fmt: skip
    for tyre in ("slip", "contact"):
        t = bench_env(args.repeats, tyre)
        ratio = min_med(t.ratio("env.step", "substeps"))
        print(f"2. env.step of the marching task ({tyre} tyre), 100 steps: {min_med(t.stats('env.step'), 3)} "
              f"s; its substeps {min_med(t.stats('substeps'), 3)} s; ratio {ratio} (aim <= 1.5)",
              flush=True)  # fmt: skip
    t = bench_group(args.repeats)
    tyred = min_med(t.ratio("loop", "bare + tyre"))
    print(f"3. simulate group_random_300, 10 s, less the build: {min_med(t.stats('loop'))} s; bare mj_step "
          f"{min_med(t.stats('bare'))} s, ratio {min_med(t.ratio('loop', 'bare'))} (aim <= 1.3); with the "
          f"tyre {min_med(t.stats('bare + tyre'))} s, ratio {tyred}")  # fmt: skip
    print(f"(benchmark wall time {time.perf_counter() - wall:.0f} s)")


if __name__ == "__main__":
    main()
