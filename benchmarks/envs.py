"""Speed of the learning environments: the vector environment and the single environment's step.

Usage::

    .venv/bin/python benchmarks/envs.py [--envs 64] [--steps 100] [--threads 2] [--repeats 3]

Timed in the same run, in alternating repeats (min and median reported), on the default marching
task (3 robots, 10 substeps of 2 ms per step), the same uniformly random actions for every case:

1. **vector**: ``envs.vector_env("marching", --envs, nthread=--threads)``: ``--steps`` steps;
2. **singles**: ``--envs`` single gymnasium environments (``envs.gym_env``) stepped one after the
   other in a Python loop (resetting any that ends), ``--steps`` steps each;
3. **env.step vs substeps**: one composer ``env.step`` against its bare substeps (``mj_step2`` +
   ``mj_step1`` × 10 on the same model and data, the actuation written the same way), interleaved
   on one environment (``--steps`` of each per repeat);
4. **bare batch**: ``Batch.step(nstep=10)`` of the same model and environments with 1 and with
   ``--threads`` threads and nothing else: what bounds (1) on this machine.

Reported: env-steps per second of (1) and (2) and their ratio (aim ≥ 3 at 64 environments and 2
threads), and the ratio of (3) (aim ≤ 1.5). Policy time is not included in any.
"""

from __future__ import annotations

import argparse
import statistics
import time

import mujoco
import mujoco.batch
import numpy as np
from _replay import step_case  # benchmarks/ is on sys.path when a script runs

from carform_mj import envs


def vector_case(vec, actions: np.ndarray) -> float:
    t0 = time.perf_counter()
    for a in actions:
        vec.step(a)
    return time.perf_counter() - t0


def singles_case(singles: list, actions: np.ndarray, done: list[bool]) -> float:
    t0 = time.perf_counter()
    for a in actions:
        for i, env in enumerate(singles):
            if done[i]:
                env.reset()
                done[i] = False
            else:
                _, _, terminated, truncated, _ = env.step(a[i])
                done[i] = terminated or truncated
    return time.perf_counter() - t0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--envs", type=int, default=64)
    parser.add_argument("--steps", type=int, default=100)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args(argv)
    b, steps = args.envs, args.steps
    vec = envs.vector_env("marching", b, random_state=0, nthread=args.threads)
    singles = [envs.gym_env("marching") for _ in range(b)]
    for i, env in enumerate(singles):
        env.reset(seed=i)
    vec.reset(seed=0)
    one = envs.load("marching", random_state=0)
    one.reset()
    low, high = vec.single_action_space.low, vec.single_action_space.high
    rng = np.random.default_rng(0)
    actions = rng.uniform(low, high, size=(args.repeats, steps, b, low.size))
    vector_case(vec, actions[0, :5])  # compile and warm up every path
    done = [False] * b
    singles_case(singles, actions[0, :2], done)
    step_case(one, actions[0, :5, 0])
    t_vec, t_one, t_full, t_bare = [], [], [], []
    bare_batch = {1: [], args.threads: []}
    batches = {}
    for threads in bare_batch:
        batches[threads] = mujoco.batch.Batch(vec.model, b, nthread=threads, persistent=True)
        batches[threads].state[:] = vec.batch.state
        batches[threads].step(nstep=10)
    for r in range(args.repeats):
        for threads, batch in batches.items():
            t0 = time.perf_counter()
            for _ in range(steps):
                batch.step(nstep=10)
            bare_batch[threads].append(time.perf_counter() - t0)
        t_vec.append(vector_case(vec, actions[r]))
        t_one.append(singles_case(singles, actions[r], done))
        full, bare = step_case(one, actions[r, :, 0])
        t_full.append(full)
        t_bare.append(bare)
    rate_vec = [b * steps / t for t in t_vec]
    rate_one = [b * steps / t for t in t_one]
    ratio = [v / s for v, s in zip(rate_vec, rate_one, strict=True)]
    overhead = [f / s for f, s in zip(t_full, t_bare, strict=True)]

    def mm(values: list[float], fmt: str) -> str:
        return f"min {min(values):{fmt}}, median {statistics.median(values):{fmt}}"

    print(f"marching, {b} environments, {steps} steps, {args.threads} threads, {args.repeats} repeats")
    print(f"vector env        env-steps/s: {mm(rate_vec, '.0f')}")
    print(f"{b} single envs   env-steps/s: {mm(rate_one, '.0f')}")
    print(f"vector / singles  ratio:       {mm(ratio, '.2f')}   (aim >= 3)")
    for threads, times in bare_batch.items():
        rates = [b * steps / t for t in times]
        print(f"bare Batch.step, {threads} thread(s), env-steps/s: {mm(rates, '.0f')}")
    print(f"env.step [us]:                 {mm([1e6 * t / steps for t in t_full], '.0f')}")
    print(f"bare substeps [us]:            {mm([1e6 * t / steps for t in t_bare], '.0f')}")
    print(f"env.step / substeps:           {mm(overhead, '.2f')}   (aim <= 1.5)")
    vec.close()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
