"""Kinematic backend speed: the compiled RK4 kernel against a plain numpy RK4 loop, same run.

Usage::

    .venv/bin/python benchmarks/kinematic.py [--quick]

Prints, for 3, 30 and 300 robots, RK4 steps per second and robot-steps per second of the compiled
kernel and of the numpy reference loop (``Controller.closed_loop_rate`` in a Python RK4 loop),
and their ratio; then the wall time of the paper's 250 s scenario (Sim 2), whose target is
"well under a second". Timings are the best of a few repeats, compilation excluded (reported on
its own line). Last, what the extensions beyond the paper cost on the same cases (avoidance field,
field + CBF filter, a network channel), as ratios to the plain law in the same run.
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import time

import numpy as np
from _timing import best_of  # benchmarks/ is on sys.path when a script runs

from carform_mj import control, graph, kinematic, scenario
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
    parser.add_argument("--quick", action="store_true", help="shorter runs (noisier numbers)")
    args = parser.parse_args()
    dt = kinematic.DEFAULT_DT
    sim2 = scenario.load("paper_marching_saturated")

    t0 = time.perf_counter()
    kinematic.simulate(sim2.controller(), sim2.trajectory, sim2.poses, 0.01)
    print(f"first call (compile or load numba cache): {time.perf_counter() - t0:.2f} s")

    cases = [("paper Sim 2", sim2.controller(), sim2.trajectory, sim2.poses)]
    for rows, cols in ((5, 6), (15, 20)):
        ctrl, poses = grid_group(rows, cols)
        cases.append((f"grid {ctrl.num_robots}", ctrl, None, poses))
    print(f"\nRK4 step dt = {dt} s; kernel vs numpy reference loop (ratio = kernel speed-up)")
    header = ("case", "N", "kernel steps/s", "robot-steps/s", "numpy steps/s", "ratio")
    print("{:<12} {:>4} {:>15} {:>14} {:>14} {:>7}".format(*header))
    numpy_sps = {}
    for label, ctrl, traj, poses in cases:
        n = ctrl.num_robots
        # Similar wall time per case: ~3e5 robot-steps (quick) or ~1.5e6 robot-steps.
        kin_dur = max(1.0, round((0.3 if args.quick else 1.5) * 1e6 * dt / n, 1))
        np_dur = 0.2 if args.quick else 1.0
        t_kin = best_of(lambda: kinematic.simulate(ctrl, traj, poses, kin_dur, dt=dt), 3)  # noqa: B023
        t_np = best_of(lambda: numpy_rk4(ctrl, traj, poses, np_dur, dt), 1)  # noqa: B023
        kin_sps, numpy_sps[label] = kin_dur / dt / t_kin, np_dur / dt / t_np
        print(f"{label:<12} {n:>4} {kin_sps:>15.3g} {kin_sps * n:>14.3g} {numpy_sps[label]:>14.3g} "
              f"{kin_sps / numpy_sps[label]:>7.1f}")  # fmt: skip

    ctrl = sim2.controller()
    t_paper = best_of(lambda: kinematic.simulate(ctrl, sim2.trajectory, sim2.poses, sim2.duration), 3)
    t_numpy = sim2.duration / dt / numpy_sps["paper Sim 2"]
    print(f"\npaper Sim 2 ({sim2.duration:g} s simulated, {sim2.duration / dt:.0f} steps): "
          f"{t_paper:.3f} s wall; the numpy reference loop would take ~{t_numpy:.1f} s "
          f"(ratio {t_numpy / t_paper:.0f}x)")  # fmt: skip
    beyond_the_paper(cases, dt, quick=args.quick)


def beyond_the_paper(cases: list, dt: float, *, quick: bool) -> None:
    """What the extensions cost on the same cases: the avoidance field, field + CBF filter (both
    O(N²) per robot-step: every robot checks every other), and a network channel (delay 0.1 s,
    loss 0.1, exchange every 20 ms: one kernel call per exchange), each against the plain law."""
    field = control.Avoidance(radius=8.0, safety=4.0, gain=20.0)
    variants = {
        "field": (dataclasses.replace, {"avoidance": field}, None),
        "field+cbf": (dataclasses.replace, {"avoidance": dataclasses.replace(field, filter="cbf")}, None),
        "network": (None, None, NetworkConfig(period=0.02, loss=0.1)),
    }
    print("\nextensions, wall time relative to the plain law on the same case (same run):")
    print("{:<12} {:>4} {:>8} {:>10} {:>8}".format("case", "N", "field", "field+cbf", "network"))
    for label, ctrl, traj, poses in cases:
        n = ctrl.num_robots
        duration = max(1.0, round((0.2 if quick else 0.6) * 1e6 * dt / n, 1))
        plain = best_of(lambda: kinematic.simulate(ctrl, traj, poses, duration, dt=dt), 2)  # noqa: B023
        ratios = []
        for replace, changes, net in variants.values():
            c = replace(ctrl, **changes) if replace is not None else ctrl
            if net is not None:
                net = dataclasses.replace(net, delay=(0.1,) * ctrl.graph.num_edges)
            kinematic.simulate(c, traj, poses, 0.02, dt=dt, network=net)  # compile
            run = functools.partial(kinematic.simulate, c, traj, poses, duration, dt=dt, network=net)
            ratios.append(best_of(run, 2) / plain)
        print(f"{label:<12} {n:>4} {ratios[0]:>8.2f} {ratios[1]:>10.2f} {ratios[2]:>8.2f}")


if __name__ == "__main__":
    main()
