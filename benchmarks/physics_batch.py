"""Batched physics speed: many controlled rollouts on ``mujoco.batch.Batch`` against the alternatives.

Usage::

    .venv/bin/python benchmarks/physics_batch.py [--rollouts 256] [--duration 4] [--threads 2]

The case: ``--rollouts`` copies of the paper's Sim 2 (3 robots, saturated marching), each with its
own gain k (spread over 4 … 6) so that every simulation moves differently, for ``--duration``
simulated seconds. All run on one compiled world (same initial poses). Timed, in the same run:

1. **loop**: the single-rollout physics loop (:func:`carform_mj.backends.physics.simulate`'s, one ``MjData``
   and ``mj_step``) over the rollouts one after the other, worlds built beforehand (untimed);
2. **batched**: :func:`carform_mj.backends.physics.simulate_batch`'s loop on a persistent ``Batch`` with
   ``--threads`` threads: one compiled controller call for all simulations per control period,
   one copy per recorded field, the contact gate, warning checks and the diagnostics at the end;
3. **bare**: the same ``Batch`` stepping the same simulations with nothing else, writing the
   servo targets the batched run applied (logged in an untimed run) once per control period.

``speed-up = loop / batched`` (aim ≥ 2.5 on 2 threads) and ``efficiency = bare / batched``, the
share of a bare ``Batch.step``'s throughput the controlled batch keeps (aim ≥ 0.85). The replay
reproduces the batched run bit for bit (``same``: final poses equal), so bare and batched do the
same motion with the same contacts. Every batched rollout is also checked bitwise against its
loop rollout. Timings are the best of ``--repeats``.
"""

from __future__ import annotations

import argparse
import time

import mujoco
import mujoco.batch
import numpy as np

from carform_mj import scenario, world
from carform_mj.backends import physics


def cases(n: int, duration: float) -> list[scenario.Scenario]:
    base = scenario.load("paper_marching_saturated").replace(duration=duration)
    control = base.table.get("control", {})
    return [base.replace(control={**control, "k": 4.0 + 2.0 * i / max(n - 1, 1)}) for i in range(n)]


def run_loop(worlds: list[world.World], scenarios: list[scenario.Scenario]) -> list:
    with physics.QuietWarnings():
        return [physics.run_loop(physics.SingleSim(w), [sc], None, normal_forces=True)[0]
                for w, sc in zip(worlds, scenarios, strict=True)]  # fmt: skip


def run_batched(model: mujoco.MjModel, scenarios: list[scenario.Scenario], threads: int) -> list:
    sim = physics.BatchSim([model] * len(scenarios), threads)  # built outside the timing below
    t0 = time.perf_counter()
    with physics.QuietWarnings():
        out = physics.run_loop(sim, scenarios, None, normal_forces=False)
    return out, time.perf_counter() - t0


def logged_ctrl(model: mujoco.MjModel, scenarios: list[scenario.Scenario], threads: int) -> list[np.ndarray]:
    """The servo targets of every control period of the batched run, (B, nu) each."""
    log: list[np.ndarray] = []
    real = physics.Plant.step

    def step(plant, active, qpos, qvel, ctrl, *args):
        real(plant, active, qpos, qvel, ctrl, *args)
        log.append(ctrl.copy())

    physics.Plant.step = step
    try:
        run_batched(model, scenarios, threads)
    finally:
        physics.Plant.step = real
    return log


def bare(model: mujoco.MjModel, nsim: int, ctrl: list[np.ndarray], per_control: int, total: int,
         threads: int) -> tuple[float, np.ndarray]:  # fmt: skip
    b = mujoco.batch.Batch(model, nsim, nthread=threads, persistent=True)
    b.reset(keyframe=np.full(nsim, model.key(world.HOME_KEY).id))
    target = b.bind("ctrl")
    t0 = time.perf_counter()
    for k in range(-(-total // per_control)):
        target[:] = ctrl[k]
        b.step(nstep=min(per_control, total - k * per_control))
    wall = time.perf_counter() - t0
    if b.warning[:, :, 1].any():
        raise RuntimeError("bare replay: MuJoCo warned")
    return wall, b.bind("qpos").copy()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rollouts", type=int, default=256)
    parser.add_argument("--duration", type=float, default=4.0, help="simulated seconds per rollout")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--repeats", type=int, default=2, help="timed rounds, best of")
    args = parser.parse_args()
    scenarios = cases(args.rollouts, args.duration)
    ref = scenarios[0]
    worlds = [world.World.from_scenario(sc) for sc in scenarios]
    model = worlds[0].model
    index = worlds[0].index
    per_control = round(ref.physics.control_dt / ref.physics.timestep)
    total = round(ref.duration / ref.physics.timestep)
    run_loop(worlds[:1], scenarios[:1])  # loads numba's cache
    ctrl = logged_ctrl(model, scenarios, args.threads)

    t_loop = t_batch = t_bare = np.inf
    for _ in range(args.repeats):
        fresh = [world.World.from_scenario(sc) for sc in scenarios]
        t0 = time.perf_counter()
        looped = run_loop(fresh, scenarios)
        t_loop = min(t_loop, time.perf_counter() - t0)
        batched, wall = run_batched(model, scenarios, args.threads)
        t_batch = min(t_batch, wall)
        wall, qpos = bare(model, len(scenarios), ctrl, per_control, total, args.threads)
        t_bare = min(t_bare, wall)
    final = world.pose_from_qpos(index, qpos)
    same = all(np.array_equal(final[b], r.pose[-1]) for b, r in enumerate(batched))
    equal = all(np.array_equal(a.pose, b.pose) and np.array_equal(a.control, b.control)
                for a, b in zip(looped, batched, strict=True))  # fmt: skip
    steps = len(scenarios) * total
    print(f"mujoco {mujoco.__version__}; {len(scenarios)} rollouts of paper Sim 2 (3 robots), "
          f"{args.duration:g} s each ({total} steps of {ref.physics.timestep * 1e3:g} ms); "
          f"batch threads {args.threads}")  # fmt: skip
    fmt = "{:<9} {:>8} {:>12}"
    print(fmt.format("loop", f"{t_loop:.2f} s", f"{t_loop / steps * 1e6:.1f} µs/sim-step"))
    print(fmt.format("batched", f"{t_batch:.2f} s", f"{t_batch / steps * 1e6:.1f} µs/sim-step"))
    print(fmt.format("bare", f"{t_bare:.2f} s", f"{t_bare / steps * 1e6:.1f} µs/sim-step"))
    print(f"speed-up loop/batched {t_loop / t_batch:.2f} (aim >= 2.5); efficiency bare/batched "
          f"{t_bare / t_batch:.2f} (aim >= 0.85); replay same: {'yes' if same else 'NO'}; "
          f"batched == loop bitwise: {'yes' if equal else 'NO'}")  # fmt: skip


if __name__ == "__main__":
    main()
