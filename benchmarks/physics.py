"""Physics backend speed: world assembly against N, and controlled runs against a bare ``mj_step``
replay of the same motion.

Usage::

    .venv/bin/python benchmarks/physics.py [--quick] [--repeats R] [--skip build,single,group]

Three parts, each timed as the minimum and median of R (default 3) alternating repeats with its
baseline measured in the same repeat (``benchmarks/_timing.py``):

1. **build**: :func:`carform_mj.world.assemble_scenario` (the world of ``physics.build_spec``,
   compiled once) of a marching group of N = 3, 30, 100, 300, 1000 robots, against the assembly
   it replaces -- each robot attached on its own into the world (``MjSpec.attach`` re-indexes
   the whole parent every time: O(N²)) and compiled twice (once for the keyframe's layout), up to
   N = 300 (at 1000 it takes over 20 s). MuJoCo's compile is timed on its own: it grows faster
   than N (mj_setConst's solves per body over all dofs).
2. **single**: :func:`carform_mj.backends.physics.simulate` as ``carform run --backend physics``
   calls it (world build, the compiled control step on the measured state, servo targets,
   recording, warning checks, the diagnostics at the end), for the paper's Sim 2 (3 robots) and
   marching grids of 30 and 100 robots that never meet, against the bare loop: a fresh ``MjData``
   of the same model at its ``home`` keyframe doing nothing but ``data.ctrl[:] = logged[k]`` and
   ``mj_step(model, data, nstep=control_dt / timestep)`` per control period (on the slip tyre,
   the default, one ``mj_step`` at a time after the tyre's forces: the tyre model is physics),
   with the servo targets of an untimed logged run. The replay reproduces the run bit for bit
   (``same``), so both loops do the same motion with the same contacts. ``ratio = (full − build) / bare``.
3. **group**: the whole ``carform run group_random_300 --backend physics --duration 10`` in
   process (build, loop, rollout.npz, metrics.json, the figures; the video off), against the bare
   replay of its motion; and the same without the figures (``--no-plots``).
"""

from __future__ import annotations

import argparse
import math
import tempfile
import time
from pathlib import Path

import mujoco
import numpy as np
from _replay import Instrument, bare_replay, logged, slip_tyres  # benchmarks/ is on sys.path
from _timing import alternating, min_med

from carform_mj import carmodel, graph, marching_groups, runner, scenario, world
from carform_mj.backends import physics


def grid_march(rows: int, cols: int, duration: float, *, spacing: float = 12.0, seed: int = 0) -> dict:
    """A scenario table: rows·cols robots on a grid (4-NN graph) marching along a circle."""
    shape = graph.grid(rows, cols, spacing)
    return marching_groups.marching_group(
        f"bench_grid_{rows * cols}", shape, graph.knn(shape, 4), duration, seed=seed
    )


def group_of(n: int, duration: float = 1.0) -> dict:
    """A scenario table: n robots on the first n places of a 12 m grid, marching (4-NN graph)."""
    cols = math.isqrt(n - 1) + 1
    shape = graph.grid(-(-n // cols), cols, 12.0)[:n]
    return marching_groups.marching_group(
        f"bench_group_{n}", shape, graph.knn(shape, min(4, n - 1)), duration
    )


# -- 1. build --------------------------------------------------------------------------------------


def one_by_one(sc: scenario.Scenario, *, scan: bool = False) -> mujoco.MjModel:
    """The assembly before the groups: every robot attached on its own (each with its own four
    materials), a compile for the keyframe's layout, the keyframe, a second compile; with ``scan``
    the tyre friction set as ``build_spec`` did, by a walk over every geom of the world per robot."""
    params, poses = world.vehicles(sc), sc.poses
    spec = mujoco.MjSpec.from_file(str(world.SCENE_XML))
    spec.option.timestep = sc.physics.timestep
    for i, (p, (x, y, theta, _)) in enumerate(zip(params, poses, strict=True)):
        robot = world.robot_spec(p)
        if not scan:  # the friction on the robot before it is attached, as the groups do
            for wheel in world.WHEELS[p.model]:
                robot.geom(f"{wheel}_contact").friction[0] = sc.physics.friction
        chassis = robot.body("chassis")
        chassis.pos = [x, y, chassis.pos[2]]
        chassis.quat = [math.cos(theta / 2), 0.0, 0.0, math.sin(theta / 2)]
        spec.attach(robot, frame=spec.worldbody.add_frame(), prefix=f"car{i}/")
    if scan:
        for i in range(len(params)):
            for geom in spec.geoms:
                if geom.name.startswith(f"car{i}/") and geom.name.endswith("_contact"):
                    geom.friction[0] = sc.physics.friction
    model = spec.compile()
    index = world.WorldIndex.from_model(model, params)
    qpos, ctrl = model.qpos0.copy(), np.zeros(model.nu)
    angles = (
        poses[:, 3:4]
        if index.model == "tricycle"
        else carmodel.ackermann_angles(poses[:, 3], index.l1, index.l3)
    )
    qpos[index.steer_qpos], ctrl[index.steer_actuator] = angles, angles
    spec.add_key(name=world.HOME_KEY, qpos=qpos, ctrl=ctrl)
    return spec.compile()


def bench_build(sizes: list[int], repeats: int) -> None:
    print("\n1. world assembly (world.assemble_scenario: robots attached ~√N at a time, compiled once)")
    print("   against attaching each robot on its own and compiling twice; seconds, min / median")
    print('   ("+ geom scan": one by one with build_spec\'s old friction loop over every geom per robot)')
    fmt = "{:>5} {:>13} {:>13} {:>13} {:>11} {:>14} {:>12} {:>5}"
    head = ("N", "assemble", "of it compile", "one by one", "speed-up", "+ geom scan", "ms per robot", "nmat")
    print(fmt.format(*head))
    for n in sizes:
        sc = scenario.from_table(group_of(n))
        holder: dict[str, mujoco.MjSpec] = {}

        def grouped(sc=sc, holder=holder) -> None:
            holder["spec"], holder["model"] = world.assemble_scenario(sc)

        variants = {"grouped": grouped, "compile": lambda holder=holder: holder["spec"].compile()}
        if n <= 300:
            variants["one_by_one"] = lambda sc=sc: one_by_one(sc)
        if n <= 100:
            variants["scan"] = lambda sc=sc: one_by_one(sc, scan=True)
        t = alternating(variants, repeats)
        base = min_med(t.stats("one_by_one")) if n <= 300 else "-"
        speed = min_med(t.ratio("one_by_one", "grouped"), 1) if n <= 300 else "-"
        scanned = min_med(t.stats("scan")) if n <= 100 else "-"
        cells = (n, min_med(t.stats("grouped")), min_med(t.stats("compile")), base, speed, scanned,
                 f"{t.min('grouped') / n * 1e3:.2f}", holder["model"].nmat)  # fmt: skip
        print(fmt.format(*cells), flush=True)


# -- 2. and 3. controlled runs against the bare replay ----------------------------------------------


def bench_single(cases: list[tuple[str, scenario.Scenario]], repeats: int) -> None:
    print("\n2. one physics rollout (physics.simulate) against the bare mj_step replay of its motion")
    print("   ratio = (full - build) / bare, per repeat: min / median; wall, and process CPU time")
    fmt = "{:<12} {:>4} {:>6} {:>7} {:>6} {:>13} {:>13} {:>13} {:>13} {:>5}"
    print(
        fmt.format("case", "N", "sim s", "steps", "build", "bare s", "full s", "ratio", "cpu ratio", "same")
    )
    for label, sc in cases:
        w, ctrl, per_control, total = logged(sc)
        out: dict[str, object] = {}
        build: list[float] = []
        build_cpu: list[float] = []

        def full(sc=sc, out=out, build=build, build_cpu=build_cpu) -> None:
            with Instrument(log_ctrl=False) as timed:
                out["rollout"] = physics.simulate(sc)
            build.append(timed.build_s)
            build_cpu.append(timed.build_cpu)

        def bare(w=w, ctrl=ctrl, per_control=per_control, total=total, out=out, sc=sc) -> None:
            out["data"] = bare_replay(w.model, ctrl, per_control, total, slip_tyres(w, sc))

        t = alternating({"full": full, "bare": bare}, repeats)
        t.wall["loop"] = [f - b for f, b in zip(t.wall["full"], build, strict=True)]
        t.cpu["loop"] = [f - b for f, b in zip(t.cpu["full"], build_cpu, strict=True)]
        same = np.array_equal(world.pose_from_qpos(w.index, out["data"].qpos), out["rollout"].pose[-1])
        cells = (label, sc.num_robots, f"{sc.duration:g}", total, f"{min(build):.2f}",
                 min_med(t.stats("bare")), min_med(t.stats("full")),
                 min_med(t.ratio("loop", "bare")), min_med(t.ratio("loop", "bare", cpu=True)),
                 "yes" if same else "NO")  # fmt: skip
        print(fmt.format(*cells), flush=True)


def bench_group(duration: float, repeats: int) -> None:
    sc = scenario.load("group_random_300").replace(duration=duration)
    print(f"\n3. the whole `carform run group_random_300 --backend physics --duration {duration:g}`")
    print("   (build, loop, rollout.npz, metrics.json, figures; no video) against the bare mj_step replay of")
    print("   its motion; s, min / median")
    w, ctrl, per_control, total = logged(sc)
    with tempfile.TemporaryDirectory() as tmp:

        def run(plots: bool) -> None:
            runner.run(
                sc, backend="physics", out_dir=Path(tmp) / ("plots" if plots else "no_plots"), plots=plots
            )

        def bare() -> None:
            bare_replay(w.model, ctrl, per_control, total, slip_tyres(w, sc))

        variants = {"run": lambda: run(True), "run --no-plots": lambda: run(False), "bare": bare}
        t = alternating(variants, repeats)
    for name in variants:
        ratio = "" if name == "bare" else f"   ratio to bare {min_med(t.ratio(name, 'bare'))}"
        print(f"   {name:<16} {min_med(t.stats(name))} s{ratio}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="shorter runs, smaller sizes (noisier numbers)")
    parser.add_argument("--repeats", type=int, default=3, help="alternating repeats (default 3)")
    parser.add_argument("--skip", default="", help="comma-separated parts to leave out: build, single, group")
    args = parser.parse_args()
    skip = set(filter(None, args.skip.split(",")))
    sim2 = scenario.load("paper_marching_saturated")
    print(f"mujoco {mujoco.__version__}; timestep {sim2.physics.timestep * 1e3:g} ms, control every "
          f"{sim2.physics.control_dt * 1e3:g} ms, record every {sim2.sim.record_dt * 1e3:g} ms")  # fmt: skip
    wall = time.perf_counter()
    if "build" not in skip:
        bench_build([3, 30, 100, 300] if args.quick else [3, 30, 100, 300, 1000], args.repeats)
    if "single" not in skip:
        durations = (50.0, 5.0, 3.0) if args.quick else (sim2.duration, 20.0, 10.0)
        cases = [
            ("paper Sim 2", sim2.replace(duration=durations[0])),
            ("grid 5x6", scenario.from_table(grid_march(5, 6, durations[1]))),
            ("grid 10x10", scenario.from_table(grid_march(10, 10, durations[2]))),
        ]
        bench_single(cases, args.repeats)
    if "group" not in skip:
        bench_group(2.0 if args.quick else 10.0, args.repeats)
    print(f"\n(benchmark wall time {time.perf_counter() - wall:.0f} s)")


if __name__ == "__main__":
    main()
