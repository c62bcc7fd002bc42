"""The warp backend's speed: the whole backend against bare MuJoCo Warp and against the C physics.

Usage::

    .venv/bin/python benchmarks/warp_backend.py [--nworld 1 8 64] [--duration 1.0] [--repeats 3] [--threads 2]
                                        [--device cpu|cuda]
    .venv/bin/python benchmarks/warp_backend.py --basin [--basin-duration 2] [--basin-nodes 8] [--repeats 3]

The case: ``nworld`` copies of the paper's Sim 2 (``paper_marching_saturated``, 3 cars, the slip
tyre), each from its own start (every robot's pose moved by σ = (5 cm, 5 cm, 0.01 rad), seeded),
for ``--duration`` simulated seconds. Per nworld, timed alternating, ``--repeats`` times, after one
untimed warm-up call of each (the very first warp call, which compiles the kernels, is reported as
"first call (compile + run)"):

1. **warp**: :func:`carform_mj.backends.warp.simulate_batch`, world build to rollouts: what a user gets;
2. **bare**: ``mujoco_warp.step`` on the same per-world models for the same steps, the servo targets
   held at the ``home`` keyframe's, the slip tyre's kernel launched before each step as the backend
   does (on CUDA a recording interval's steps captured once as a graph and replayed, as the backend's
   ``loop.Chunks``): device model and data built in the call (``worlds.put_models``, ``mjw.make_data`` with
   ``worlds.buffer_sizes``), the C models before (untimed). warp / bare is what control, recording
   and bookkeeping (and the C models' compile) cost; both run MuJoCo Warp's deterministic mode
   (``worlds.put_models``);
3. **bare-nd**: the same without the deterministic mode: bare / bare-nd is what it costs (on a GPU;
   on the CPU device the threads do not race);
4. **physics**: :func:`carform_mj.backends.physics.simulate_batch` on ``--threads`` threads.

Reported per nworld: world-steps/s (nworld × steps / wall s, min and median over the repeats), the
ratios warp / bare, bare / bare-nd and warp / physics (per repeat, min / median), and the sanity line max |Δα|
between the warp and C rollouts of the last repeat. Both warp variants run on ``--device`` (default:
warp's preferred device, the first GPU if there is one).

``--basin``: the sweep ``basin_sim2_physics_aware`` (144 nodes × 4 repeats of 150 s), cut to its first
``--basin-nodes`` nodes (whole rows of the grid beyond 12) of ``--basin-duration`` s (settle half
of it), run end to end by :func:`carform_mj.sweep.run` (in this process, default chunks, no figures,
a fresh temporary folder each time) on backend ``warp`` and ``physics``, alternating; the cut
sweep's rollouts are the full sweep's first ones (same indices, seeds and starts). Printed: the
measured wall times and, labelled as such, their linear extrapolation to 576 rollouts of 150 s.
"""

from __future__ import annotations

import argparse
import copy
import tempfile
import time
import traceback
from typing import Any

import numpy as np
import warp as wp
from _timing import alternating, min_med

from carform_mj import scenario, sweep, world
from carform_mj import tyres as slip_tyres
from carform_mj.backends import physics
from carform_mj.backends import warp as warp_backend

SIM2 = "paper_marching_saturated"
BASIN = "basin_sim2_physics_aware"
SIGMA = (0.05, 0.05, 0.01)  # [m, m, rad] the start perturbation of tests/test_warp_backend.py


def perturbed(n: int, duration: float, seed: int = 11) -> list[scenario.Scenario]:
    """Sim 2 ``n`` times, every robot's start (x, y, θ) moved by :data:`SIGMA` (seeded), β kept."""
    rng = np.random.default_rng(seed)
    base = scenario.load(SIM2)
    out = []
    for _ in range(n):
        robots = [{**r, "pose": [*(np.array(r["pose"][:3]) + rng.normal(0.0, SIGMA)), r["pose"][3]]}
                  for r in base.table["robots"]]  # fmt: skip
        out.append(base.replace(duration=duration, robots=robots))
    return out


def steps_of(sc: scenario.Scenario) -> int:
    """Physics steps of one rollout, as the warp loop counts them (whole recording intervals)."""
    per_record = round(sc.sim.record_dt / sc.physics.timestep)
    return round(sc.duration / sc.sim.record_dt) * per_record


def bare(scenarios: list[scenario.Scenario], device: wp.Device, deterministic: bool = True) -> Any:
    """A call that steps the scenarios' worlds with MuJoCo Warp alone (and the slip tyre's kernel),
    in its deterministic mode as the backend runs it, or (``deterministic=False``) without it.

    The C models, indices and tyre tables are built here, untimed, as the backend builds them
    (``physics.batch_models`` + ``physics.with_fields``, ``loop.run``).
    """
    import mujoco_warp as mjw

    from carform_mj.mjwarp import worlds
    from carform_mj.mjwarp.tyre import DeviceTyres

    per_sim, starts = physics.batch_models(scenarios)
    models = [physics.with_fields(m, f) for m, f in zip(per_sim, starts, strict=True)]
    cars = [tuple(world.vehicles(sc)) for sc in scenarios]
    indices = [world.WorldIndex.from_model(m, c) for m, c in zip(models, cars, strict=True)]
    ref, nworld, total = scenarios[0], len(models), steps_of(scenarios[0])
    per_record = round(ref.sim.record_dt / ref.physics.timestep)
    slip = None
    if ref.physics.tyre == "slip":
        stiffness = [sc.physics.tyre_stiffness for sc in scenarios]
        friction = [sc.physics.friction for sc in scenarios]
        slip = slip_tyres.SlipTyres(models, indices, stiffness, friction, ref.physics.timestep)

    def run() -> None:
        with wp.ScopedDevice(device):
            m = worlds.put_models(models, deterministic=deterministic)
            nconmax, njmax = worlds.buffer_sizes(models[0], indices[0].num_robots)
            d = mjw.make_data(models[0], nworld=nworld, nconmax=nconmax, njmax=njmax)
            qpos, ctrl = worlds.start_state(models)
            d.qpos.assign(qpos.astype(np.float32))
            d.ctrl.assign(ctrl.astype(np.float32))  # held: the home keyframe's servo targets
            mjw.forward(m, d)  # the first tyre step's loads, as in loop.run
            # DeviceTyres copies the deflections: a fresh one per call starts every run alike
            tyres = None if slip is None else DeviceTyres(slip, device=str(device))

            def steps(count: int) -> None:
                for _ in range(count):
                    if tyres is not None:
                        tyres.launch(d.qpos, d.qvel, d.cfrc_ext, d.xfrc_applied)
                    mjw.step(m, d)

            if device.is_cuda:  # one graph of a recording interval's steps, as loop.Chunks captures
                with wp.ScopedCapture(device=device) as capture:
                    steps(per_record)
                for _ in range(total // per_record):
                    wp.capture_launch(capture.graph)
            else:
                steps(total)
            wp.synchronize_device(device)  # launches are asynchronous on a GPU

    return run


def alpha_error(got: list, want: list) -> float:
    """max |α_warp − α_C| over every world and sample (a stopped world: the samples it recorded)."""
    errors = []
    for g, w in zip(got, want, strict=True):
        g, w = (e.rollout if isinstance(e, physics.PhysicsError) else e for e in (g, w))
        k = min(len(g.t), len(w.t))
        errors.append(float(np.abs(g.alpha[:k] - w.alpha[:k]).max()))
    return max(errors)


def batch_bench(args: argparse.Namespace, device: wp.Device) -> None:
    """Per nworld: warp backend, bare MuJoCo Warp and C physics, alternating (see the module docstring)."""
    first = None
    for nworld in args.nworld:
        scenarios = perturbed(nworld, args.duration)
        out: dict[str, list] = {}

        def warp_call(scenarios: list[scenario.Scenario] = scenarios, out: dict[str, list] = out) -> None:
            with wp.ScopedDevice(device):
                out["warp"] = warp_backend.simulate_batch(scenarios)

        def c_call(scenarios: list[scenario.Scenario] = scenarios, out: dict[str, list] = out) -> None:
            out["physics"] = physics.simulate_batch(scenarios, nthread=args.threads)

        variants = {
            "warp": warp_call,
            "bare": bare(scenarios, device),
            "bare-nd": bare(scenarios, device, deterministic=False),
            "physics": c_call,
        }
        for name, fn in variants.items():  # warm-up, untimed: kernels, numba's cache, the model compile
            t0 = time.perf_counter()
            fn()
            if first is None and name == "warp":
                first = time.perf_counter() - t0
                print(f"first call (compile + run), warp, nworld {nworld}: {first:.2f} s "
                      f"(kernel cache {wp.config.kernel_cache_dir})")  # fmt: skip
        t = alternating(variants, args.repeats)
        world_steps = nworld * steps_of(scenarios[0])
        print(f"\nnworld {nworld}: {steps_of(scenarios[0])} steps each, {world_steps} world-steps per call")
        for name in variants:
            low, med = t.stats(name)
            print(f"  {name:<8} world-steps/s {world_steps / low:>10.1f} (min time) / "
                  f"{world_steps / med:>10.1f} (median time); wall {min_med((low, med))} s")  # fmt: skip
        print(f"  warp / bare    {min_med(t.ratio('warp', 'bare'))} (wall, per repeat, min / median)")
        print(f"  bare / bare-nd {min_med(t.ratio('bare', 'bare-nd'))} (the deterministic mode's cost)")
        print(f"  warp / physics {min_med(t.ratio('warp', 'physics'))}")
        print(f"  accuracy (sanity): max |α_warp − α_C| = {alpha_error(out['warp'], out['physics']):.2e} m")


def basin_table(duration: float, nodes: int) -> tuple[dict[str, Any], int]:
    """The basin spec's table cut to its first ``nodes`` grid nodes (whole rows beyond a row) of
    ``duration`` s, and the nodes it has: the first axis varies slowest, so the cut grid's rollout
    indices (and so seeds and starts) are the full sweep's first ones."""
    table = copy.deepcopy(sweep.load_spec(BASIN).table)
    table.update(duration=duration, settle=duration / 2)  # settle must stay below the duration
    outer, inner = table["axes"][0], table["axes"][1]
    rows = -(-nodes // len(inner["values"]))
    outer["values"] = outer["values"][:rows]
    if rows == 1:
        inner["values"] = inner["values"][:nodes]
    return table, len(outer["values"]) * len(inner["values"])


def basin_bench(args: argparse.Namespace) -> None:
    """The cut basin sweep on backends warp and physics, end to end through :func:`sweep.run`; where
    the sweep layer fails on warp, says where and times ``simulate_batch`` on the sweep's chunks."""
    table, nodes = basin_table(args.basin_duration, args.basin_nodes)
    full = sweep.load_spec(BASIN)
    spec = sweep.load_spec({**table, "backend": "warp"})
    rollouts = len(spec)
    chunks = sweep.plan_chunks(spec, range(rollouts), slots=1)  # what sweep.run(workers=0) plans
    print(f"{BASIN} cut to {nodes} nodes x {spec.repeats} repeats = {rollouts} rollouts of "
          f"{args.basin_duration:g} s; sweep.run(workers=0) plans {len(chunks)} chunks of "
          f"{sorted({len(c) for c in chunks})} rollouts on warp")  # fmt: skip
    first = time.perf_counter()
    warp_backend.simulate_batch([spec.scenario(0).replace(duration=0.1)])  # compile, untimed
    physics.simulate_batch([spec.scenario(0).replace(duration=0.1)])  # numba's cache
    print(f"first calls (compile + run), warp and physics, 0.1 s each: {time.perf_counter() - first:.2f} s")
    rows: dict[str, list] = {}

    def via_sweep(backend: str) -> None:
        with tempfile.TemporaryDirectory() as tmp:  # a fresh folder: an old one would be resumed
            result = sweep.run({**table, "backend": backend}, out_dir=tmp, workers=0, plots=False)
        rows[backend] = [(r["completed"], r["converged"]) for r in result.rows]

    def direct(backend: str) -> None:
        module = warp_backend if backend == "warp" else physics
        out = [e for c in chunks for e in module.simulate_batch([spec.scenario(item[0]) for item in c])]
        rows[backend] = [(not isinstance(e, physics.PhysicsError), None) for e in out]

    try:
        via_sweep("warp")  # untimed: does the sweep layer run warp end to end?
        how = via_sweep
        print("sweep.run accepted backend 'warp' end to end")
    except Exception as err:
        frame = traceback.extract_tb(err.__traceback__)[-1]
        print(f"sweep.run failed on backend 'warp': {type(err).__name__}: {err}\n"
              f"  at {frame.filename}:{frame.lineno}; timing simulate_batch on its chunks")  # fmt: skip
        how = direct
    t = alternating({name: (lambda name=name: how(name)) for name in ("warp", "physics")}, args.repeats)
    scale = len(full) / rollouts * full.table["duration"] / args.basin_duration
    for name in ("warp", "physics"):
        low, med = t.stats(name)
        done = sum(bool(c) for c, _ in rows[name])
        converged = sum(bool(v) for _, v in rows[name])
        print(f"  {name:<8} measured wall {min_med((low, med))} s (min / median); {done} of {rollouts} "
              f"completed, {converged} converged")  # fmt: skip
        hours = (low * scale / 3600, med * scale / 3600)
        print(f"  {name:<8} EXTRAPOLATION (linear, x{scale:.0f}) to {len(full)} rollouts x "
              f"{full.table['duration']:g} s: {min_med(hours)} h")  # fmt: skip
    print(f"  warp / physics {min_med(t.ratio('warp', 'physics'))} (wall, per repeat, min / median)")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--nworld", type=int, nargs="+", default=[1, 8, 64])
    parser.add_argument("--duration", type=float, default=1.0, help="simulated seconds per rollout")
    parser.add_argument("--repeats", type=int, default=3, help="alternating repeats (min / median)")
    parser.add_argument("--threads", type=int, default=2, help="the C physics batch's threads")
    parser.add_argument("--device", choices=("cpu", "cuda"), default=None, help="default: warp's preferred")
    parser.add_argument("--basin", action="store_true", help="time the cut basin sweep instead")
    parser.add_argument("--basin-duration", type=float, default=2.0)
    parser.add_argument("--basin-nodes", type=int, default=8)
    args = parser.parse_args()
    wp.config.log_level = wp.LOG_WARNING  # warp logs each module it loads at INFO
    wp.init()
    device = wp.get_device(args.device) if args.device else wp.get_preferred_device()
    print(f"warp {wp.config.version}, device {device.alias} ({device.name})")
    with wp.ScopedDevice(device):
        if args.basin:
            basin_bench(args)
        else:
            batch_bench(args, device)


if __name__ == "__main__":
    main()
