"""The device vector environment's speed against the CPU one, by the number of environments.

Usage::

    .venv/bin/python benchmarks/warp_vector_env.py [--envs 1 8 64] [--steps 20] [--repeats 3]
                                                   [--threads 2] [--device cpu|cuda]

The case: the default marching task (3 cars, the slip tyre, 10 substeps of 2 ms per step), the same
uniformly random actions for both. Per ``--envs`` B, timed alternating, ``--repeats`` times, after
an untimed warm-up of each (the device one's first step compiles its kernels, or replays them from
warp's cache, and on CUDA captures the step's graph):

1. **warp**: ``envs.vector_env("marching", B, backend="warp", array="warp")`` on ``--device``
   (default: warp's preferred device, the first GPU if there is one), ``--steps`` steps with the
   actions already on the device: what a learner on the device gets (its policy time excluded);
2. **mujoco**: ``envs.vector_env("marching", B, nthread=--threads)``, the same steps from host
   actions.

Reported per B: env-steps/s (B × steps / wall s, min and median over the repeats) and the ratio
warp / mujoco per repeat (min, median). The issue's aim on a GPU: ≥ 200 000 env-steps/s.
"""

from __future__ import annotations

import argparse
import statistics

import numpy as np
import warp as wp
from _timing import alternating, min_med

from carform_mj import envs, mjwarp


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--envs", type=int, nargs="+", default=[1, 8, 64])
    parser.add_argument("--steps", type=int, default=20)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--device", default=None)
    args = parser.parse_args(argv)
    mjwarp.quiet()
    device = wp.get_device(args.device)
    print(f"marching, {args.steps} steps, device {device.alias} ({device.name}), C: {args.threads} threads, "
          f"{args.repeats} repeats")  # fmt: skip
    for b in args.envs:
        dev = envs.vector_env("marching", b, backend="warp", device=str(device), array="warp", random_state=0)
        cpu = envs.vector_env("marching", b, nthread=args.threads, random_state=0)
        dev.reset(seed=0)
        cpu.reset(seed=0)
        low, high = cpu.single_action_space.low, cpu.single_action_space.high
        host = np.random.default_rng(0).uniform(low, high, size=(args.steps, b, low.size))
        on_device = [wp.array(a.astype(np.float32), dtype=float, device=device) for a in host]

        def run_dev(dev=dev, on_device=on_device) -> None:
            for a in on_device:
                dev.step(a)
            wp.synchronize_device(device)

        def run_cpu(cpu=cpu, host=host) -> None:
            for a in host:
                cpu.step(a)

        run_dev()  # warm-up: compile or load the kernels, capture the graph
        run_cpu()
        t = alternating({"warp": run_dev, "mujoco": run_cpu}, args.repeats)
        rate = {}
        for name in ("warp", "mujoco"):
            rates = [b * args.steps / s for s in t.wall[name]]
            rate[name] = min_med((min(rates), statistics.median(rates)), 0)
        speedup = min_med(t.ratio("mujoco", "warp"), 3)  # time of mujoco over time of warp
        print(f"B = {b:6d}  env-steps/s (min / median): warp {rate['warp']}, mujoco {rate['mujoco']};  "
              f"warp's speed over mujoco's: {speedup}")  # fmt: skip
        dev.close()
        cpu.close()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
