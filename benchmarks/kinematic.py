"""Kinematic backend speed: the compiled RK4 kernel against a plain numpy RK4 loop, same run.

Usage::

    .venv/bin/python benchmarks/kinematic.py [--quick] [--repeats R] [--only-extensions]

Prints, for 3, 30 and 300 robots, RK4 steps per second and robot-steps per second of the compiled
kernel and of the numpy reference loop (``Controller.closed_loop_rate`` in a Python RK4 loop),
and their ratio; then the wall time of the paper's 250 s scenario (Sim 2), whose target is
"well under a second". Timings are the best of a few repeats, compilation excluded (reported on
its own line). Last, what the extensions beyond the paper cost on the same cases and on 1000
robots (avoidance field, field + CBF filter, a network channel with and without pose noise), as
ratios to the plain law measured in the same repeat: min / median of R (default 3) alternating
repeats, in CPU time.
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import time

import numpy as np
from _timing import alternating, best_of, min_med  # benchmarks/ is on sys.path when a script runs

from carform_mj import control, graph, scenario
from carform_mj.backends import kinematic
from carform_mj.control import Controller
from carform_mj.scenario import NetworkConfig


def numpy_rk4(ctrl: Controller, trajectory, state0: np.ndarray, duration: float, dt: float) -> np.ndarray:
    """The baseline: the numpy reference closed loop in a plain Python RK4 loop."""
    x = state0.copy()
    zero = np.zeros(2)
    for s in range(round(duration / dt)):
        t = s * dt
        if trajectory is None:
            m0 = m1 = m2 = md0 = md1 = md2 = zero
        else:
            (m0, md0), (m1, md1), (m2, md2) = (trajectory.sample(t + f * dt) for f in (0.0, 0.5, 1.0))
        k1 = ctrl.closed_loop_rate(x, m0, md0)
        k2 = ctrl.closed_loop_rate(x + 0.5 * dt * k1, m1, md1)
        k3 = ctrl.closed_loop_rate(x + 0.5 * dt * k2, m1, md1)
        k4 = ctrl.closed_loop_rate(x + dt * k3, m2, md2)
        x += dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    return x


def grid_group(rows: int, cols: int, seed: int = 0) -> tuple[Controller, np.ndarray]:
    """rows·cols robots forming a grid on a 4-nearest-neighbour graph, from random poses."""
    n = rows * cols
    shape = graph.grid(rows, cols, 8.0)
    g = graph.FormationGraph.from_shape(n, graph.knn(shape, 4), shape)
    rng = np.random.default_rng(seed)
    poses = np.column_stack((shape + rng.normal(0, 4.0, (n, 2)), rng.uniform(-np.pi, np.pi, n), np.zeros(n)))
    ctrl = Controller(
        graph=g, mode="formation", k=1.0, ks=8.0, leader=0, l3=np.full(n, 3.0), e=np.full(n, 0.5),
        steer_limit=np.full(n, np.pi / 6), v_max=np.full(n, 3.0), u_max=np.full(n, 1.0),
    )  # fmt: skip
    return ctrl, poses


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="shorter runs, no 1000 robots (noisier numbers)")
    parser.add_argument("--repeats", type=int, default=3, help="alternating repeats of the extensions")
    parser.add_argument("--only-extensions", action="store_true", help="only the extensions' table")
    args = parser.parse_args()
    dt = kinematic.DEFAULT_DT
    sim2 = scenario.load("paper_marching_saturated")

    t0 = time.perf_counter()
    kinematic.integrate(sim2.controller(), sim2.trajectory, sim2.poses, 0.01)
    print(f"first call (compile or load numba cache): {time.perf_counter() - t0:.2f} s")

    cases = [("paper Sim 2", sim2.controller(), sim2.trajectory, sim2.poses)]
    for rows, cols in ((5, 6), (15, 20)):
        ctrl, poses = grid_group(rows, cols)
        cases.append((f"grid {ctrl.num_robots}", ctrl, None, poses))
    large = []
    if not args.quick:
        ctrl, poses = grid_group(25, 40)
        large.append(("grid 1000", ctrl, None, poses))
    if args.only_extensions:
        beyond_the_paper(cases + large, dt, quick=args.quick, repeats=args.repeats)
        return
    print(f"\nRK4 step dt = {dt} s; kernel vs numpy reference loop (ratio = kernel speed-up)")
    header = ("case", "N", "kernel steps/s", "robot-steps/s", "numpy steps/s", "ratio")
    print("{:<12} {:>4} {:>15} {:>14} {:>14} {:>7}".format(*header))
    numpy_sps = {}
    for label, ctrl, traj, poses in cases:
        n = ctrl.num_robots
        # Similar wall time per case: ~3e5 robot-steps (quick) or ~1.5e6 robot-steps.
        kin_dur = max(1.0, round((0.3 if args.quick else 1.5) * 1e6 * dt / n, 1))
        np_dur = 0.2 if args.quick else 1.0
        t_kin = best_of(lambda: kinematic.integrate(ctrl, traj, poses, kin_dur, dt=dt), 3)  # noqa: B023
        t_np = best_of(lambda: numpy_rk4(ctrl, traj, poses, np_dur, dt), 1)  # noqa: B023
        kin_sps, numpy_sps[label] = kin_dur / dt / t_kin, np_dur / dt / t_np
        print(f"{label:<12} {n:>4} {kin_sps:>15.3g} {kin_sps * n:>14.3g} {numpy_sps[label]:>14.3g} "
              f"{kin_sps / numpy_sps[label]:>7.1f}")  # fmt: skip

    ctrl = sim2.controller()
    t_paper = best_of(lambda: kinematic.integrate(ctrl, sim2.trajectory, sim2.poses, sim2.duration), 3)
    t_numpy = sim2.duration / dt / numpy_sps["paper Sim 2"]
    print(f"\npaper Sim 2 ({sim2.duration:g} s simulated, {sim2.duration / dt:.0f} steps): "
          f"{t_paper:.3f} s wall; the numpy reference loop would take ~{t_numpy:.1f} s "
          f"(ratio {t_numpy / t_paper:.0f}x)")  # fmt: skip
    beyond_the_paper(cases + large, dt, quick=args.quick, repeats=args.repeats)


def beyond_the_paper(cases: list, dt: float, *, quick: bool, repeats: int = 3) -> None:
    """What the extensions cost on the same cases: the avoidance field and field + CBF filter (the
    robots within reach found on a spatial grid from kernels.GRID_MIN robots on, all pairs below),
    and a network channel (delay 0.1 s, loss 0.1, exchange every 20 ms, with and without pose noise;
    the exchanges run inside the compiled segment), each against the plain law: min / median over
    ``repeats`` alternating repeats of the ratio to the plain law in the same repeat, in CPU time
    (the kernels are single-threaded here; CPU time is the steadier number on a shared machine)."""
    field = control.Avoidance(radius=8.0, safety=4.0, gain=20.0)
    print(f"\nextensions, CPU time relative to the plain law on the same case, min / median of {repeats} "
          "alternating repeats:")  # fmt: skip
    head = ("case", "N", "plain s", "field", "field+cbf", "network", "net+pose noise")
    fmt = "{:<12} {:>5} {:>8} {:>12} {:>12} {:>12} {:>15}"
    print(fmt.format(*head))
    for label, ctrl, traj, poses in cases:
        n = ctrl.num_robots
        duration = max(1.0, round((0.2 if quick else 0.6) * 1e6 * dt / n, 1))
        delays = (0.1,) * ctrl.graph.num_edges
        net = NetworkConfig(period=0.02, loss=0.1, delay=delays)
        noisy = NetworkConfig(period=0.02, loss=0.1, delay=delays, pose_noise=(0.05, 0.05, 0.01))
        variants = {
            "plain": (ctrl, None),
            "field": (dataclasses.replace(ctrl, avoidance=field), None),
            "field+cbf": (
                dataclasses.replace(ctrl, avoidance=dataclasses.replace(field, filter="cbf")),
                None,
            ),
            "network": (ctrl, net),
            "noisy": (ctrl, noisy),
        }
        runs = {}
        for name, (c, nw) in variants.items():
            kinematic.integrate(c, traj, poses, 0.02, dt=dt, network=nw)  # compile or load the cache
            runs[name] = functools.partial(kinematic.integrate, c, traj, poses, duration, dt=dt, network=nw)
        t = alternating(runs, repeats)
        cells = [min_med(t.ratio(name, "plain", cpu=True)) for name in list(variants)[1:]]
        print(fmt.format(label, n, f"{t.min('plain', cpu=True):.3f}", *cells), flush=True)


if __name__ == "__main__":
    main()
