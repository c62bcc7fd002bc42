"""Sweep throughput: batched kinematic chunks against a one-rollout-at-a-time loop, same run.

Usage::

    .venv/bin/python benchmarks/sweep.py [--rollouts 64] [--duration 250] [--physics-duration 25]
                                          [--workers 2] [--quick]

Rollouts are an 8 x 8 grid (b* x ω) around the paper's Sim 2, as in
``scenarios/sweeps/basin_sim2.toml``. Reported, each the best of ``--repeats`` passes, numba
compilation excluded:

* ``loop``: build the scenario, ``runner.simulate`` + ``metrics.compute``, one rollout after the
  other, in this process (what a hand-written sweep does);
* ``batched``: :func:`carform_mj.sweep.run_chunk` on chunks of 8, 32 and all rollouts, in this
  process: one batched kernel call per chunk, then the same rows;
* ``sweep.run``: the whole pipeline (validation, spawn-safe process pool with ``--workers``
  processes, part files, CSV/Parquet), once, process start-up included;
* physics: ``runner.simulate(..., "physics")`` of the paper scenario for ``--physics-duration``
  simulated seconds, scaled to the paper's 250 s (the cost is linear in the duration).

Rollouts per hour are per process unless the line says otherwise.
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path

import numpy as np
from _timing import best_of  # benchmarks/ is on sys.path when a script runs

from carform_mj import metrics, runner, scenario, sweep
from carform_mj.backends import kinematic


def spec_table(n: int, duration: float) -> dict:
    side = round(np.sqrt(n))
    if side * side != n:
        raise SystemExit(f"--rollouts: {n} is not a square (the grid is side x side)")
    return {
        "name": "bench",
        "base": "paper_marching_saturated",
        "duration": duration,
        "settle": min(10.0, duration / 2),
        "axes": [
            {"key": "vehicle.steer_limit", "range": [0.2, 1.2], "samples": side},
            {"key": "trajectory.omega", "range": [0.013, 0.6], "samples": side, "spacing": "log"},
        ],
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rollouts", type=int, default=64)
    parser.add_argument("--duration", type=float, default=250.0, help="simulated seconds per rollout")
    parser.add_argument("--physics-duration", type=float, default=25.0)
    parser.add_argument("--workers", type=int, default=os.cpu_count() or 1)
    parser.add_argument("--repeats", type=int, default=2)
    parser.add_argument("--quick", action="store_true", help="16 rollouts of 50 s, physics 5 s")
    args = parser.parse_args()
    if args.quick:
        args.rollouts, args.duration, args.physics_duration, args.repeats = 16, 50.0, 5.0, 1

    spec = sweep.load_spec(spec_table(args.rollouts, args.duration))
    n = len(spec)
    items = [(i, i, 0, spec.seed_of(i), spec.params(i)) for i in range(n)]
    scenarios = [spec.scenario(i) for i in range(n)]

    t0 = time.perf_counter()
    sweep.run_chunk(spec.recipe, items[:1])
    print(f"first call (compile or load the numba cache): {time.perf_counter() - t0:.2f} s")
    print(
        f"{n} kinematic rollouts of {args.duration:g} s (paper Sim 2, b* x ω grid), {os.cpu_count()} cores\n"
    )

    def loop() -> None:  # builds each scenario from its table too, like run_chunk does
        for i in range(n):
            sc = spec.scenario(i)
            metrics.compute(runner.simulate(sc, "kinematic"), tol=sc.metrics.tol)

    t_loop = best_of(loop, args.repeats)
    rate_loop = n / t_loop
    print(f"{'mode':<34} {'wall [s]':>9} {'rollouts/s':>11} {'rollouts/h':>11} {'vs loop':>8}")
    label = "loop (simulate + metrics), 1 proc"
    print(f"{label:<34} {t_loop:>9.2f} {rate_loop:>11.2f} {3600 * rate_loop:>11.0f} {1.0:>8.2f}")
    for size in sorted({8, 32, n}):
        if size > n:
            continue
        chunks = [items[i : i + size] for i in range(0, n, size)]

        def batched(chunks=chunks) -> None:
            for chunk in chunks:
                sweep.run_chunk(spec.recipe, chunk)

        t = best_of(batched, args.repeats)
        label = f"batched, chunks of {size}, 1 proc"
        print(f"{label:<34} {t:>9.2f} {n / t:>11.2f} {3600 * n / t:>11.0f} {t_loop / t:>8.2f}")
    t_kernel = best_of(lambda: kinematic.simulate_batch(scenarios), 1)
    print(f"{'  of which the kernel alone (all)':<34} {t_kernel:>9.2f} {n / t_kernel:>11.2f}")

    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        result = sweep.run(spec, out_dir=Path(tmp) / "out", workers=args.workers, plots=False)
        t_run = time.perf_counter() - t0
    label = f"sweep.run, {args.workers} processes (all in)"
    print(f"{label:<34} {t_run:>9.2f} {n / t_run:>11.2f} {3600 * n / t_run:>11.0f} {t_loop / t_run:>8.2f}")
    assert result.computed == n

    paper = scenario.load("paper_marching_saturated")
    runner.simulate(paper.replace(duration=1.0), "physics")  # warm up MuJoCo and the compiled law
    t_phys = best_of(lambda: runner.simulate(paper.replace(duration=args.physics_duration), "physics"), 1)
    per_250 = t_phys * paper.duration / args.physics_duration
    print(f"\nphysics, paper Sim 2, {args.physics_duration:g} s simulated: {t_phys:.2f} s wall "
          f"-> {per_250:.1f} s per 250 s rollout, {3600 / per_250:.0f} rollouts/h per process")  # fmt: skip
    t_kin = best_of(lambda: runner.simulate(paper, "kinematic"), args.repeats)
    print(f"kinematic, paper Sim 2, 250 s: {t_kin:.2f} s wall -> {3600 / t_kin:.0f} rollouts/h per process")


if __name__ == "__main__":
    main()
