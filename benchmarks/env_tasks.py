"""The success table of the default tasks (docs/envs.md): the paper's controller against a uniformly
random policy, 20 seeds per task, on the vector environment.

    python benchmarks/env_tasks.py [--seeds 20] [--json out.json]

An episode succeeds if it ends (the time limit) without a car–car collision and with the mean
formation error |e_i| below the task's ``success_error`` (1 m). Seeds 0 … seeds−1: environment i of
``vector_env(task, seeds)`` reset with ``seed=0`` is the single environment with seed i. Also the
paper's exact Sim 2 (``paper_sim2``) under the paper's law, 1 episode (it has no noise).
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np

from carform_mj import envs


def episodes(task: str, seeds: int, policy: str, **options) -> dict:
    """One episode per seed of ``policy`` (``"paper"`` or ``"random"``) in ``task``: the table's row."""
    vec = envs.vector_env(task, seeds, nthread=2, **options)
    obs, _ = vec.reset(seed=0)
    controller = envs.PaperController(vec) if policy == "paper" else None
    rng = np.random.default_rng(12345)
    low, high = vec.single_action_space.low, vec.single_action_space.high
    returns, done = np.zeros(seeds), np.zeros(seeds, dtype=bool)
    error, collided, length = np.zeros(seeds), np.zeros(seeds, dtype=bool), np.zeros(seeds, dtype=int)
    while not done.all():
        action = controller.action(obs) if controller else rng.uniform(low, high, (seeds, low.size))
        obs, reward, terminated, truncated, info = vec.step(action)
        returns += np.where(done, 0.0, reward)
        length += ~done
        end = (terminated | truncated) & ~done
        error[end], collided[end] = info["formation_error"][end], info["collided"][end]
        done |= end
    vec.close()
    success = ~collided & (error < vec.task.success_error)
    return {
        "task": task,
        "policy": policy,
        "seeds": seeds,
        "success_rate": float(success.mean()),
        "mean_return": float(returns.mean()),
        "collisions": int(collided.sum()),
        "final_error_median": float(np.median(error)),
        "steps": int(vec.task.max_steps),
        "mean_length": float(length.mean()),
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=20)
    parser.add_argument("--json", help="also write the rows here")
    args = parser.parse_args(argv)
    rows = []
    start = time.perf_counter()
    for task in envs.TASKS:
        for policy in ("paper", "random"):
            rows.append(episodes(task, args.seeds, policy))
    rows.append(episodes("paper_sim2", 1, "paper"))
    print("| task | policy | seeds | success | mean return | collisions | median final error | steps |")
    print("|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(
            f"| {r['task']} | {r['policy']} | {r['seeds']} | {r['success_rate']:.0%} "
            f"| {r['mean_return']:.1f} "
            f"| {r['collisions']} | {r['final_error_median']:.2f} m | {r['mean_length']:.0f} / {r['steps']} |"
        )
    print(f"({time.perf_counter() - start:.0f} s)")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(rows, f, indent=1)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
