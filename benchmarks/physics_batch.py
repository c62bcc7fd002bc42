"""Batched physics speed: many controlled rollouts on ``mujoco.batch.Batch`` against the Python loop,
against the bare ``Batch.step``, and against the cores' limit (threads × one ``mj_step``).

Usage::

    .venv/bin/python benchmarks/physics_batch.py [--rollouts 256] [--duration 4] [--threads 2] [--repeats 3]

The case: ``--rollouts`` copies of the paper's Sim 2 (3 robots, saturated marching), each with its
own gain k (spread over 4 … 6) so that every simulation moves differently, for ``--duration``
simulated seconds, on one compiled world, on the contact tyre: the slip tyre's forces are computed
between every two steps, which the bare ``Batch`` baselines below cannot do
(``benchmarks/mujoco_limits.py`` times the default tyre against ``mujoco.rollout``). Timed,
alternating, ``--repeats`` times (min / median):

1. **loop**: the single-rollout physics loop (:func:`carform_mj.backends.physics.simulate`'s, one
   ``MjData`` and ``mj_step``) over the rollouts one after the other, worlds built beforehand (and
   reset to their keyframe);
2. **batched**: :func:`carform_mj.backends.physics.simulate_batch`'s loop on ``--threads`` threads
   (a non-persistent ``Batch``: one ``MjData`` per thread): one compiled controller call for all
   simulations per control period, one copy per recorded field, the contact gate, warning checks
   and the diagnostics at the end;
3. **bare**: the same ``Batch`` stepping the same simulations with nothing else, writing the servo
   targets the batched run applied (logged in an untimed run) once per control period, in the
   batched run's chunks (a sample every 5 steps); **bare persistent**: the same on a persistent
   ``Batch`` (one ``MjData`` per simulation, what the batch used before); **bare rollout**: the
   same with ``Batch.rollout``, a whole control period (10 steps) per call, recording every step;
4. **single**: one ``MjData`` stepped by ``mj_step`` in the same chunks, ``--threads`` × fewer
   steps, and **concurrent**: ``--threads`` Python threads doing that at once (``mj_step`` releases
   the GIL): what the cores give one ``mj_step`` stream each, now.

Reported per sim-step, wall and CPU (``time.process_time``, every thread of the process): the
speed-up loop / batched (aim ≥ 3), the efficiency bare / batched (aim ≥ 0.9), and the bare
batch against the cores' limit, ``single / threads`` per step (aim ≥ 0.8) -- in wall time, which
counts the cores other work on the machine takes, and in CPU time, which does not. The replay
reproduces the batched run bit for bit (``same``), and every batched rollout is checked bitwise
against its loop rollout.
"""

from __future__ import annotations

import argparse
import threading

import mujoco
import mujoco.batch
import numpy as np
from _replay import Instrument  # benchmarks/ is on sys.path when a script runs
from _timing import alternating, min_med

from carform_mj import scenario, world
from carform_mj.backends import physics


def cases(n: int, duration: float) -> list[scenario.Scenario]:
    base = scenario.load("paper_marching_saturated").replace(duration=duration, physics={"tyre": "contact"})
    control = base.table.get("control", {})
    return [base.replace(control={**control, "k": 4.0 + 2.0 * i / max(n - 1, 1)}) for i in range(n)]


def run_loop(worlds: list[world.World], scenarios: list[scenario.Scenario]) -> list:
    with physics.QuietWarnings():
        return [physics.run_loop(physics.SingleSim(w), [sc], None, normal_forces=True)[0]
                for w, sc in zip(worlds, scenarios, strict=True)]  # fmt: skip


def run_batched(model: mujoco.MjModel, scenarios: list[scenario.Scenario], threads: int) -> list:
    sim = physics.BatchSim([model] * len(scenarios), threads, persistent=False)
    with physics.QuietWarnings():
        return physics.run_loop(sim, scenarios, None, normal_forces=False)


def logged_ctrl(model: mujoco.MjModel, scenarios: list[scenario.Scenario], threads: int) -> list[np.ndarray]:
    """The servo targets of every control period of the batched run, (B, nu) each."""
    with Instrument(log_ctrl=True) as log:
        run_batched(model, scenarios, threads)
    return log.ctrl


def bare(model: mujoco.MjModel, ctrl: list[np.ndarray], per_control: int, per_record: int, total: int,
         threads: int, *, persistent: bool = False, rollout: bool = False) -> np.ndarray:  # fmt: skip
    """The batch stepping alone over the logged targets, in the loop's chunks (or one Batch.rollout
    per control period); returns the final qpos."""
    nsim = ctrl[0].shape[0]
    b = mujoco.batch.Batch(model, nsim, nthread=threads, persistent=persistent)
    b.reset(keyframe=np.full(nsim, model.key(world.HOME_KEY).id))
    target, _ = b.bind("ctrl"), b.bind("actuator_force")  # the loop binds the actuator forces too
    out = None
    if rollout:
        out = {name: np.empty((nsim, per_control, size)) for name, size in
               (("qpos", model.nq), ("qvel", model.nv), ("actuator_force", model.nu))}  # fmt: skip
    for k in range(-(-total // per_control)):
        target[:] = ctrl[k]
        steps = min(per_control, total - k * per_control)
        if rollout and steps == per_control:
            b.rollout(steps, record=tuple(out), out=out)
            continue
        done = 0
        while done < steps:
            chunk = min(per_record, steps - done)
            b.step(nstep=chunk)
            done += chunk
    if b.warning[:, :, 1].any():
        raise RuntimeError("bare replay: MuJoCo warned")
    return b.bind("qpos").copy()


def single(model: mujoco.MjModel, ctrl: np.ndarray, steps: int, per_record: int) -> None:
    """One MjData stepping ``steps`` steps in chunks of ``per_record``, at a held control."""
    data = mujoco.MjData(model)
    world.reset_home(model, data)
    data.ctrl[:] = ctrl
    for _ in range(steps // per_record):
        mujoco.mj_step(model, data, nstep=per_record)


def concurrent(model: mujoco.MjModel, ctrl: np.ndarray, steps: int, per_record: int, threads: int) -> None:
    workers = [threading.Thread(target=single, args=(model, ctrl, steps, per_record)) for _ in range(threads)]
    for w in workers:
        w.start()
    for w in workers:
        w.join()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rollouts", type=int, default=256)
    parser.add_argument("--duration", type=float, default=4.0, help="simulated seconds per rollout")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--repeats", type=int, default=3, help="alternating repeats (min / median)")
    args = parser.parse_args()
    scenarios = cases(args.rollouts, args.duration)
    ref = scenarios[0]
    worlds = [world.World.from_scenario(sc) for sc in scenarios]
    model, index = worlds[0].model, worlds[0].index
    per_control = round(ref.physics.control_dt / ref.physics.timestep)
    per_record = round(ref.sim.record_dt / ref.physics.timestep)
    total = round(ref.duration / ref.physics.timestep)
    run_loop(worlds[:1], scenarios[:1])  # loads numba's cache
    ctrl = logged_ctrl(model, scenarios, args.threads)
    nsim, threads = len(scenarios), args.threads
    # The single-stream references step as much as 1/8 of the batch, split over the threads.
    ref_steps = max(per_record, nsim * total // 8 // threads // per_record * per_record)
    held = ctrl[len(ctrl) // 2][0]
    out: dict[str, object] = {}

    def loop() -> None:
        for w in worlds:  # each world back at its home keyframe, as built (~20 µs each)
            world.reset_home(w.model, w.data)
        out["loop"] = run_loop(worlds, scenarios)

    variants = {
        "loop": loop,
        "batched": lambda: out.__setitem__("batched", run_batched(model, scenarios, threads)),
        "bare": lambda: out.__setitem__("qpos", bare(model, ctrl, per_control, per_record, total, threads)),
        "bare persistent": lambda: bare(
            model, ctrl, per_control, per_record, total, threads, persistent=True
        ),
        "bare rollout": lambda: bare(model, ctrl, per_control, per_record, total, threads, rollout=True),
        "single": lambda: single(model, held, ref_steps * threads, per_record),
        "concurrent": lambda: concurrent(model, held, ref_steps, per_record, threads),
    }
    t = alternating(variants, args.repeats)
    steps = {name: nsim * total for name in variants}
    steps["single"] = steps["concurrent"] = ref_steps * threads

    final = world.pose_from_qpos(index, out["qpos"])
    same = all(np.array_equal(final[b], r.pose[-1]) for b, r in enumerate(out["batched"]))
    equal = all(np.array_equal(a.pose, b.pose) and np.array_equal(a.control, b.control)
                for a, b in zip(out["loop"], out["batched"], strict=True))  # fmt: skip
    print(f"mujoco {mujoco.__version__}; {nsim} rollouts of paper Sim 2 (3 robots), {args.duration:g} s each "
          f"({total} steps of {ref.physics.timestep * 1e3:g} ms); batch threads {threads}; "
          f"{args.repeats} alternating repeats")  # fmt: skip
    fmt = "{:<16} {:>19} {:>19}"
    print(fmt.format("µs per sim-step", "wall min / median", "CPU min / median"))
    for name in variants:
        per = 1e6 / steps[name]
        wall, cpu = t.stats(name), t.stats(name, cpu=True)
        print(
            fmt.format(
                name, min_med((wall[0] * per, wall[1] * per), 1), min_med((cpu[0] * per, cpu[1] * per), 1)
            )
        )

    def per_step(name: str, cpu: bool) -> list[float]:
        return [x / steps[name] for x in (t.cpu if cpu else t.wall)[name]]

    def rel(a: str, b: str, cpu: bool = False, scale: float = 1.0) -> str:
        pairs = [scale * x / y for x, y in zip(per_step(a, cpu), per_step(b, cpu), strict=True)]
        return min_med((min(pairs), float(np.median(pairs))))

    print(f"speed-up loop / batched: {rel('loop', 'batched')} (aim >= 3)")
    efficiency = f"{rel('bare', 'batched')} wall, {rel('bare', 'batched', True)} CPU"
    print(f"efficiency bare / batched: {efficiency} (aim >= 0.9)")
    print(
        f"bare batch against the cores' limit, (single / {threads}) / bare per step: "
        f"{rel('single', 'bare', scale=1 / threads)} wall, {rel('single', 'bare', True)} CPU (aim >= 0.8)"
    )
    print(f"controlled batch against the cores' limit: {rel('single', 'batched', scale=1 / threads)} wall, "
          f"{rel('single', 'batched', True)} CPU")  # fmt: skip
    print(f"the machine now: concurrent / single per step {rel('concurrent', 'single')} wall "
          f"({threads} streams at once against one: 1/{threads} if the cores were free)")  # fmt: skip
    print(f"persistent / non-persistent bare: {rel('bare persistent', 'bare', True)} CPU; "
          f"rollout (10 steps a call) / step: {rel('bare rollout', 'bare', True)} CPU")  # fmt: skip
    print(f"replay same: {'yes' if same else 'NO'}; batched == loop bitwise: {'yes' if equal else 'NO'}")


if __name__ == "__main__":
    main()
