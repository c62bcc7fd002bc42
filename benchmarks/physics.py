"""Physics backend speed: the full controlled run against a bare ``mj_step`` replay of the same motion.

Usage::

    .venv/bin/python benchmarks/physics.py [--quick]

Cases: the paper's Sim 2 (3 robots, 250 s; ``--quick`` 50 s) and two groups built with
:func:`carform_mj.scenario.from_table` -- 30 (5 x 6) and 100 (10 x 10) robots on a 12 m grid, a
4-nearest-neighbour graph, marching along a circle of 20 m at 2 m/s from near their places, so
that they never meet. For each case:

1. a logged run: :func:`carform_mj.backends.physics.simulate` with the compiled control step wrapped to
   copy ``data.ctrl`` after every control update (untimed; it also loads numba's cache);
2. the timed full run: ``physics.simulate`` as ``carform run --backend physics`` calls it: world
   build, control law on the measured state, servo targets, recording, warning checks, and the
   diagnostics computed at the end. The build (``World.from_scenario``) is timed inside it and
   reported on its own: it is a one-off cost that grows with N (MjSpec attach and compile);
3. the bare loop: a fresh ``MjData`` of the same compiled model (what ``carform export`` writes),
   reset to its ``home`` keyframe, doing nothing but ``data.ctrl[:] = logged[k]`` and
   ``mj_step(model, data, nstep=control_dt / timestep)`` per control period.

The replay reproduces the run bit for bit (the ``same`` column: final poses equal), so both loops
do the same motion with the same contacts, and ``ratio = (full − build) / bare`` isolates what the
backend adds to MuJoCo: controller, actuation, logging and diagnostics. ``µs/robot-step`` is
wall time per robot per 2 ms step. Timings are the best of ``--repeats`` (2; ``--quick``: 1)
alternating full/bare pairs; on a shared machine the wall times still move with other load, so
the CPU-time ratio (``time.process_time``; the loops are single-threaded) is printed beside it.
"""

from __future__ import annotations

import argparse
import time

import mujoco
import numpy as np

from carform_mj import graph, groups, scenario, world
from carform_mj.backends import physics


def grid_march(rows: int, cols: int, duration: float, *, spacing: float = 12.0, seed: int = 0) -> dict:
    """A scenario table: rows·cols robots on a grid (4-NN graph) marching along a circle."""
    shape = graph.grid(rows, cols, spacing)
    return groups.marching_group(f"bench_grid_{rows * cols}", shape, graph.knn(shape, 4), duration, seed=seed)


class _Instrument:
    """Wraps ``World.from_scenario`` (time and keep each world) and, when logging, the control step."""

    def __init__(self, log_ctrl: bool) -> None:
        self.log_ctrl = log_ctrl
        self.ctrl: list[np.ndarray] = []
        self.worlds: list[world.World] = []
        self.build_s = 0.0
        self.build_cpu = 0.0

    def __enter__(self) -> _Instrument:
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


def bare_replay(
    model: mujoco.MjModel, ctrl: list[np.ndarray], per_control: int, total: int
) -> tuple[float, float, mujoco.MjData]:
    """Time ``mj_step`` alone over the logged servo targets, from the home keyframe: (wall, CPU, data)."""
    data = mujoco.MjData(model)
    world.reset_home(model, data)
    periods = -(-total // per_control)
    t0, c0 = time.perf_counter(), time.process_time()
    for k in range(periods):
        data.ctrl[:] = ctrl[k][0]
        mujoco.mj_step(model, data, nstep=min(per_control, total - k * per_control))
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    if data.warning.number.any():
        raise RuntimeError("bare replay: MuJoCo warned")
    return wall, cpu, data


def bench(label: str, sc: scenario.Scenario, repeats: int) -> dict:
    with _Instrument(log_ctrl=True) as logged:
        physics.simulate(sc)
    model, index = logged.worlds[0].model, logged.worlds[0].index
    per_control = round(sc.physics.control_dt / sc.physics.timestep)
    total = round(sc.duration / sc.physics.timestep)
    # Full and bare alternate, best of each: other load on the machine drifts less into the ratio.
    full = build = bare = full_cpu = bare_cpu = np.inf
    same = True
    for _ in range(repeats):
        with _Instrument(log_ctrl=False) as timed:
            t0, c0 = time.perf_counter(), time.process_time()
            rollout = physics.simulate(sc)
            elapsed, cpu = time.perf_counter() - t0, time.process_time() - c0
        if elapsed < full:
            full, build = elapsed, timed.build_s
        full_cpu = min(full_cpu, cpu - timed.build_cpu)
        elapsed, cpu, data = bare_replay(model, logged.ctrl, per_control, total)
        bare, bare_cpu = min(bare, elapsed), min(bare_cpu, cpu)
        same &= np.array_equal(world.pose_from_qpos(index, data.qpos), rollout.pose[-1])
    n = sc.num_robots
    loop = full - build
    return {
        "case": label,
        "N": n,
        "steps": total,
        "build": build,
        "bare": bare,
        "full": full,
        "ratio": loop / bare,
        "ratio_cpu": full_cpu / bare_cpu,
        "us_bare": bare / (n * total) * 1e6,
        "us_full": loop / (n * total) * 1e6,
        "same": same,
        "final_error": float(np.linalg.norm(rollout.error[-1], axis=-1).max()),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="shorter runs (noisier numbers)")
    parser.add_argument("--repeats", type=int, help="timed full/bare pairs per case, best of (2; --quick 1)")
    args = parser.parse_args()
    repeats = args.repeats or (1 if args.quick else 2)
    sim2 = scenario.load("paper_marching_saturated")
    durations = (50.0, 5.0, 3.0) if args.quick else (sim2.duration, 20.0, 10.0)
    cases = [
        ("paper Sim 2", sim2.replace(duration=durations[0])),
        ("grid 5x6", scenario.from_table(grid_march(5, 6, durations[1]))),
        ("grid 10x10", scenario.from_table(grid_march(10, 10, durations[2]))),
    ]
    print(f"mujoco {mujoco.__version__}; timestep {sim2.physics.timestep * 1e3:g} ms, control every "
          f"{sim2.physics.control_dt * 1e3:g} ms, record every {sim2.sim.record_dt * 1e3:g} ms")  # fmt: skip
    print("ratio = (full - build) / bare in wall time, cpu ratio the same in process CPU time (less")
    print("sensitive to other load on the machine); µs per robot-step of the bare and the full loop")
    head = ("case", "N", "sim s", "steps", "build s", "bare s", "full s", "ratio", "µs bare", "µs full",
            "cpu ratio", "same", "final err m")  # fmt: skip
    fmt = "{:<12} {:>4} {:>6} {:>7} {:>8} {:>7} {:>7} {:>6} {:>8} {:>8} {:>10} {:>5} {:>11}"
    print(fmt.format(*head))
    wall = time.perf_counter()
    for (label, sc), duration in zip(cases, durations, strict=True):
        r = bench(label, sc, repeats)
        cells = (r["case"], r["N"], f"{duration:g}", r["steps"], f"{r['build']:.2f}", f"{r['bare']:.2f}",
                 f"{r['full']:.2f}", f"{r['ratio']:.2f}", f"{r['us_bare']:.1f}", f"{r['us_full']:.1f}",
                 f"{r['ratio_cpu']:.2f}", "yes" if r["same"] else "NO",
                 f"{r['final_error']:.3g}")  # fmt: skip
        print(fmt.format(*cells), flush=True)
    print(f"(benchmark wall time {time.perf_counter() - wall:.0f} s; target ratio <= 1.5)")


if __name__ == "__main__":
    main()
