"""Actuated backend cost per rollout, against the kinematic backend measured in the same run.

Usage::

    .venv/bin/python benchmarks/actuated.py [--quick] [--repeats R]

The aim: ``actuated`` costs at most 3x ``kinematic`` per rollout, with the dynamic body (the default
slip tyre, :mod:`carform_mj.dynamics`: 10 + 3 states per wheel and robot, the tyres at every step)
and with the rolling body (``[physics] tyre = "contact"``). All run through
their scenario-level ``simulate`` (what ``carform run`` and the sweeps call, rollout assembly
included) on the same scenarios: paper Sim 2 (250 s, 3 robots), ``group_grid_30`` (60 s, 30
robots), and a batch of 16 perturbed Sim 2 starts through ``simulate_batch`` on one thread (a
sweep chunk; the time per rollout). Compilation is excluded (a first call loads the numba cache).
Wall time: min / median of R (default 5) alternating repeats, and the ratio actuated / kinematic
taken repeat by repeat (min / median).
"""

from __future__ import annotations

import argparse
import functools

import numpy as np
from _timing import alternating, min_med  # benchmarks/ is on sys.path when a script runs

from carform_mj import scenario
from carform_mj.backends import actuated, kinematic


def perturbed(sc: scenario.Scenario, count: int, seed: int = 0) -> list[scenario.Scenario]:
    """``count`` copies of ``sc`` with start poses moved by σ = 5 cm, 5 cm, 0.01 rad."""
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(count):
        robots = [{**r, "pose": list(np.add(r["pose"], [*rng.normal(0, 0.05, 2), rng.normal(0, 0.01), 0.0]))}
                  for r in sc.table["robots"]]  # fmt: skip
        out.append(sc.replace(robots=robots))
    return out


def contact(sc: scenario.Scenario) -> scenario.Scenario:
    """``sc`` with the contact tyre: the actuated backend's rolling body."""
    return sc.replace(physics={**sc.table.get("physics", {}), "tyre": "contact"})


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="shorter runs (noisier numbers)")
    parser.add_argument("--repeats", type=int, default=5, help="alternating repeats")
    args = parser.parse_args()
    sim2 = scenario.load("paper_marching_saturated")
    grid = scenario.load("group_grid_30")
    if args.quick:
        sim2, grid = sim2.replace(duration=50.0), grid.replace(duration=20.0)
    batch = perturbed(sim2, 16)
    cases = {
        f"paper Sim 2, {sim2.duration:g} s": ([sim2], False),
        f"group_grid_30, {grid.duration:g} s": ([grid], False),
        f"Sim 2 batch of {len(batch)} (per rollout)": (batch, True),
    }
    print(f"wall time per rollout [s], min / median of {args.repeats} alternating repeats; ratios to "
          "kinematic per repeat (min / median)")  # fmt: skip
    fmt = "{:<34} {:>17} {:>17} {:>13} {:>17} {:>13}"
    print(fmt.format("case", "kinematic", "actuated", "ratio", "actuated, rolling", "ratio"))
    for label, (scs, batched) in cases.items():
        runs = {}
        for name, backend, tyred in (("kinematic", kinematic, scs), ("actuated", actuated, scs),
                                     ("actuated_rolling", actuated, [contact(s) for s in scs])):  # fmt: skip
            if batched:
                fn = functools.partial(backend.simulate_batch, tyred, nthread=1)
            else:
                fn = functools.partial(backend.simulate, tyred[0])
            (backend.simulate_batch(tyred[:2], nthread=1) if batched else backend.simulate(tyred[0].replace(
                duration=1.0)))  # fmt: skip
            runs[name] = fn
        t = alternating(runs, args.repeats)
        per = len(scs)
        cells = [f"{t.min(n) / per:.4f} / {t.median(n) / per:.4f}" for n in runs]
        ratios = [min_med(t.ratio(n, "kinematic")) for n in ("actuated", "actuated_rolling")]
        print(fmt.format(label, cells[0], cells[1], ratios[0], cells[2], ratios[1]), flush=True)


if __name__ == "__main__":
    main()
