"""The slip tyre's cost: ``[physics] tyre = "slip"`` against the default contact tyre, per physics step.

Usage::

    .venv/bin/python benchmarks/tyres.py [--duration 20] [--rollouts 64] [--batch-duration 4] \
        [--threads 2] [--repeats 3]

The case: the paper's Sim 2 (3 robots, saturated marching). The slip tyre steps MuJoCo one step at a
time with a compiled kernel call before each (:func:`carform_mj.kernels.slip_tyre_forces`), where the
contact tyre steps a whole chunk (to the next control instant or sample) per call. Timed,
alternating, ``--repeats`` times (min / median), wall and CPU:

1. **single**: :func:`carform_mj.backends.physics.simulate` of ``--duration`` s, contact vs slip
   (world building included in both);
2. **batched**: :func:`carform_mj.backends.physics.simulate_batch` of ``--rollouts`` copies (gain k
   spread over 4 … 6) for ``--batch-duration`` s on ``--threads`` threads, contact vs slip.

Reported: µs per robot-step of each, and the ratio slip / contact measured in the same repeat (the
aim: ≤ 1.5). The cars drive differently with the two tyres (that is the point of the slip tyre), so
the two runs do not step identical states; both complete the same number of steps.
"""

from __future__ import annotations

import argparse

from _timing import alternating, min_med  # benchmarks/ is on sys.path when a script runs

from carform_mj import scenario
from carform_mj.backends import physics


def sim2(duration: float, tyre: str, k: float = 5.0) -> scenario.Scenario:
    base = scenario.load("paper_marching_saturated")
    control = {**base.table.get("control", {}), "k": k}
    return base.replace(duration=duration, control=control, physics={"tyre": tyre})


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--duration", type=float, default=20.0, help="single rollout [s]")
    parser.add_argument("--rollouts", type=int, default=64)
    parser.add_argument("--batch-duration", type=float, default=4.0, help="each batched rollout [s]")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()

    single = {tyre: sim2(args.duration, tyre) for tyre in ("contact", "slip")}
    spread = [4.0 + 2.0 * i / max(args.rollouts - 1, 1) for i in range(args.rollouts)]
    batch = {tyre: [sim2(args.batch_duration, tyre, k) for k in spread] for tyre in ("contact", "slip")}
    for sc in (*single.values(), batch["contact"][0], batch["slip"][0]):  # compile, warm the caches
        physics.simulate(sc.replace(duration=0.2))

    def batched(tyre: str) -> None:
        out = physics.simulate_batch(batch[tyre], nthread=args.threads)
        failed = [r for r in out if isinstance(r, physics.PhysicsError)]
        assert not failed, failed[0]

    variants = {
        "single contact": lambda: physics.simulate(single["contact"]),
        "single slip": lambda: physics.simulate(single["slip"]),
        "batched contact": lambda: batched("contact"),
        "batched slip": lambda: batched("slip"),
    }
    timings = alternating(variants, args.repeats)
    n = single["contact"].num_robots
    steps = {
        "single": round(args.duration / single["contact"].physics.timestep) * n,
        "batched": round(args.batch_duration / single["contact"].physics.timestep) * n * args.rollouts,
    }
    print(
        f"Sim 2, {n} robots; single {args.duration:g} s, batched {args.rollouts} × "
        f"{args.batch_duration:g} s on {args.threads} threads; min / median of {args.repeats} repeats"
    )
    print(f"{'case':<18} {'µs/robot-step':>16} {'CPU µs/robot-step':>18}")
    for name in variants:
        kind = name.split()[0]
        wall = tuple(1e6 * t / steps[kind] for t in timings.stats(name))
        cpu = tuple(1e6 * t / steps[kind] for t in timings.stats(name, cpu=True))
        print(f"{name:<18} {min_med(wall):>16} {min_med(cpu):>18}")
    for kind in ("single", "batched"):
        wall = timings.ratio(f"{kind} slip", f"{kind} contact")
        cpu = timings.ratio(f"{kind} slip", f"{kind} contact", cpu=True)
        print(f"ratio slip / contact, {kind}: wall {min_med(wall)}, CPU {min_med(cpu)}  (aim ≤ 1.5)")


if __name__ == "__main__":
    main()
