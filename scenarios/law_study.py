"""The paper's law against the saturation-aware law on every shipped scenario, over perturbed starts.

    python scenarios/law_study.py                      # physics, 5 starts per scenario and law
    python scenarios/law_study.py --only paper_marching_saturated --starts 20
    python scenarios/law_study.py --backend kinematic   # or actuated
    python scenarios/law_study.py --law saturation_aware   # rerun one law, keep the other's rows
    python scenarios/law_study.py --maps docs/media/laws_basins.png   # the robust basin sweeps
    python scenarios/law_study.py --basins renders/sweeps/basin_sim2_actuated_aware \
        renders/sweeps/basin_sim2_physics_aware      # two basin sweeps node by node
    python scenarios/law_study.py --random 80          # both laws on 80 random formations (kinematic)
    python scenarios/law_study.py --only paper_marching_saturated --starts 20 --set physics.tyre=slip
    python scenarios/law_study.py --only paper_marching_saturated --starts 40 --backend actuated \
        --against physics                              # outcomes against physics' for the same starts

``--maps`` reads ``./renders/sweeps/basin_sim2{,_physics}_{robust,aware}/results.csv`` (run them with
``carform sweep NAME``) and draws each node's converged repeats with the feasibility boundary
(:mod:`carform_mj.feasibility`).

Each scenario runs from its shipped start moved by σ = (5 cm, 5 cm, 0.01 rad) per robot (the same
starts for both laws), all starts of one law in one batched call. Writes
``./renders/laws/scenarios_BACKEND.json`` (every run's outcome; with ``--set``,
``scenarios_BACKEND_KEY=VALUE.json``) and prints the markdown table of
docs/laws.md: converged starts, median convergence time, the closest two chassis came, and why the
others did not converge. ``--against OTHER`` then compares each law's outcomes with those OTHER's
file holds for the same starts and settings (run it first; this backend's results are reused where
they have as many starts): the converged fractions, the medians, and the two-sample
Kolmogorov–Smirnov p-value of the convergence times of the runs that converged.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

from carform_mj import backends, io, marching_groups, metrics, scenario, scenario_files, sweep
from carform_mj.cli import parse_setting
from carform_mj.rollout import RolloutError

SIGMA = (0.05, 0.05, 0.01)  # [m, m, rad]
LAWS = ("paper", "saturation_aware")


def starts(sc: scenario.Scenario, n: int) -> list[scenario.Scenario]:
    """``n`` copies of ``sc`` from perturbed starts, seeded by the scenario's own seed."""
    rng = np.random.default_rng([sc.seed, 0x1A_57])
    out = []
    for _ in range(n):
        poses = sc.poses.copy()
        poses[:, :3] += rng.normal(0.0, SIGMA, (sc.num_robots, 3))
        robots = [{**r, "pose": p.tolist()} for r, p in zip(sc.table["robots"], poses, strict=True)]
        out.append(sc.replace(robots=robots))
    return out


def with_law(sc: scenario.Scenario, law: str) -> scenario.Scenario:
    return sc.replace(control={**sc.table["control"], "law": law})


def study(
    name: str,
    backend: str,
    n: int,
    laws: tuple[str, ...] = LAWS,
    row: dict | None = None,
    settings: list[tuple[str, object]] | None = None,
) -> dict:
    """Both ``laws`` on ``n`` perturbed starts of scenario ``name``, changed by ``settings`` (``--set``
    pairs; the starts stay the scenario's); into ``row`` (a previous row whose other laws are kept)
    or a new one."""
    sc = scenario.load(name)
    if settings:
        sc = scenario.from_table(sweep.apply_settings(sc.table, settings, where="--set"), source=sc.source)
    base = starts(sc, n)
    row = {**(row or {}), "scenario": name, "robots": sc.num_robots, "duration": sc.duration}
    for law in laws:
        t0 = time.perf_counter()
        outs = backends.get(backend).simulate_batch([with_law(s, law) for s in base], nthread=2)
        runs = []
        for out in outs:
            rollout, error = (out.rollout, str(out)) if isinstance(out, RolloutError) else (out, None)
            m = metrics.compute(rollout, tol=sc.metrics.tol)
            chassis = m["min_distance"].get("chassis", {}).get("distance")
            runs.append({"converged": bool(m["outcome"]["converged"]) and error is None,
                         "convergence_time": m["convergence_time"], "reason": m["outcome"]["reason"],
                         "final_error_max": m["final_error_max"], "min_chassis_distance": chassis,
                         "error": error})  # fmt: skip
        row[law] = {"runs": runs, "wall_time_s": time.perf_counter() - t0}
    return row


def agreement(mine: dict, other: dict) -> str:
    """One law's outcomes on two backends, ``mine`` and ``other`` (:func:`study` results of the same
    starts): converged fractions and their difference, medians, and the KS p-value of the times."""
    from scipy.stats import ks_2samp

    times = [[r["convergence_time"] for r in res["runs"] if r["converged"]] for res in (mine, other)]
    p = [len(t) / len(res["runs"]) for t, res in zip(times, (mine, other), strict=True)]
    medians = " / ".join(f"{np.median(t):.1f} s" if t else "-" for t in times)
    ks = f"{ks_2samp(*times).pvalue:.2f}" if all(len(t) > 1 for t in times) else "-"
    return f"{p[0]:.2f} / {p[1]:.2f} (Δ {abs(p[0] - p[1]):.2f}); medians {medians}; KS p = {ks}"


def node_outcomes(folder: Path) -> dict[int, list[bool]]:
    """Per grid point of the sweep in ``folder`` (its ``results.csv``), whether each repeat converged.

    Raises:
        ValueError: the folder holds no readable ``results.csv``.
    """
    import csv

    path = folder / "results.csv"
    try:
        with path.open(encoding="utf-8") as f:
            rows = list(csv.DictReader(f))
    except OSError as err:
        raise ValueError(f"{path}: {err.strerror or err} (run its carform sweep first)") from None
    done: dict[int, list[bool]] = {}
    for r in rows:
        done.setdefault(int(r["point"]), []).append(r["converged"] == "true")
    return done


def basin_agreement(first: Path, second: Path) -> str:
    """Two basin sweeps of the same grid and starts (their ``results.csv``), node by node: robust
    nodes (every repeat converged) of each, the nodes where both agree on that, and the nodes whose
    converged fractions are within one repeat of each other."""
    counts = [node_outcomes(folder) for folder in (first, second)]
    a, b = counts
    if sorted(a) != sorted(b) or any(len(a[p]) != len(b[p]) for p in a):
        raise ValueError(f"{first} and {second} are not sweeps of the same grid and repeats")
    robust = [{p for p, v in c.items() if all(v)} for c in counts]
    same = sum((p in robust[0]) == (p in robust[1]) for p in a)
    close = sum(abs(sum(a[p]) - sum(b[p])) <= 1 for p in a)
    return (
        f"robust nodes {len(robust[0])} / {len(robust[1])}; the same robust or not at {same} of {len(a)} "
        f"({same / len(a):.0%}); converged fractions within one repeat at {close}; rollouts converged "
        f"{sum(map(sum, a.values()))} / {sum(map(sum, b.values()))}"
    )


def cell(result: dict) -> str:
    runs = result["runs"]
    ok = [r for r in runs if r["converged"]]
    times = [r["convergence_time"] for r in ok]
    median = f", median {np.median(times):.1f} s" if times else ""
    why = sorted({r["reason"] or "stopped" for r in runs if not r["converged"]})
    chassis = [r["min_chassis_distance"] for r in runs if r["min_chassis_distance"] is not None]
    gap = f"; chassis ≥ {min(chassis):.2f} m" if chassis else ""
    return f"{len(ok)}/{len(runs)}{median}{gap}" + (f" ({', '.join(why)})" if why else "")


MAP_SWEEPS = {
    ("kinematic", "paper"): "basin_sim2_robust",
    ("kinematic", "saturation_aware"): "basin_sim2_aware",
    ("physics", "paper"): "basin_sim2_physics_robust",
    ("physics", "saturation_aware"): "basin_sim2_physics_aware",
}


def basin_maps(path: Path) -> Path:
    """The 2 × 2 figure of the robust basin sweeps: backends × laws, feasibility boundary drawn."""
    from carform_mj import feasibility, sweep
    from carform_mj.figures import new_figure, save_figure

    fig, axes = new_figure(2, 2, size=(11.0, 9.0))
    for ax, ((backend, law), name) in zip(axes, MAP_SWEEPS.items(), strict=True):
        spec = sweep.load_spec(name)
        b_axis, w_axis = spec.axes
        nb, nw = len(b_axis.values), len(w_axis.values)
        done = np.zeros((nb, nw))
        feasible = np.zeros((nb, nw), dtype=bool)
        for point, converged in node_outcomes(Path.cwd() / "renders" / "sweeps" / name).items():
            done[divmod(point, nw)] = sum(converged)
        for point in range(nb * nw):
            i, j = divmod(point, nw)
            feasible[i, j] = feasibility.feasibility(
                sweep.replay(spec, point * spec.repeats), mujoco_cars=backends.get(backend).MUJOCO_CARS
            ).feasible
        image = ax.imshow(done / spec.repeats, origin="lower", cmap="viridis", vmin=0, vmax=1, aspect="auto")
        ax.contour(feasible.astype(float), levels=[0.5], colors="white", linewidths=2)
        robust = int(np.sum(done == spec.repeats))
        ax.set_title(f"{backend}, {law.replace('_', '-')} law: {robust}/{nb * nw} robust "
                     f"({int(feasible.sum())} feasible)", fontsize=10)  # fmt: skip
        ax.set_xticks(range(nw), [f"{w:.3g}" for w in w_axis.values], rotation=60, fontsize=7)
        ax.set_yticks(range(nb), [f"{k + 1}π/32" for k in range(nb)], fontsize=7)
        ax.set_xlabel("ω of the ellipse [rad/s]")
        ax.set_ylabel("steering limit b*")
    fig.colorbar(image, ax=axes, shrink=0.6, label="fraction of the 4 perturbed starts that converged")
    return save_figure(fig, path)


def random_case(seed: int) -> scenario.Scenario:
    """The random formation :func:`carform_mj.marching_groups.random_marching` of ``seed``."""
    return scenario.from_table(marching_groups.random_marching(seed))


def random_formations(count: int) -> dict:
    """Both laws on ``count`` :func:`random_case` scenarios in the kinematic backend."""
    kinematic = backends.get("kinematic")
    out = {"paper": [], "saturation_aware": []}
    for seed in range(count):
        sc = random_case(seed)
        for law in LAWS:
            m = metrics.compute(kinematic.simulate(with_law(sc, law)), tol=0.1)
            out[law].append(bool(m["outcome"]["converged"]))
    paper, aware = np.array(out["paper"]), np.array(out["saturation_aware"])
    return {"cases": count, "paper": int(paper.sum()), "saturation_aware": int(aware.sum()),
            "only_paper": np.flatnonzero(paper & ~aware).tolist(),
            "only_saturation_aware": np.flatnonzero(aware & ~paper).tolist()}  # fmt: skip


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--backend", choices=backends.BACKENDS, default="physics")
    parser.add_argument("--starts", type=int, default=5, help="perturbed starts per scenario and law")
    parser.add_argument("--only", action="append", help="scenario name (repeatable; default: all shipped)")
    parser.add_argument("--law", choices=LAWS, help="run this law only; the other's results are kept")
    parser.add_argument(
        "--set", dest="settings", action="append", default=[], type=parse_setting, metavar="KEY=VALUE",
        help="change every scenario as carform's --set does, e.g. physics.tyre=slip (repeatable); "
        "the results go to their own file",
    )  # fmt: skip
    parser.add_argument(
        "--against",
        choices=backends.BACKENDS,
        help="compare each law's outcomes with this backend's file for the same starts and settings",
    )
    parser.add_argument(
        "--basins",
        nargs=2,
        type=Path,
        metavar="SWEEP_DIR",
        help="compare two basin sweeps' results.csv node by node (e.g. actuated against physics)",
    )
    parser.add_argument(
        "--maps",
        type=Path,
        metavar="PNG",
        help="draw the robust basin maps into PNG instead (docs: docs/media/laws_basins.png)",
    )
    parser.add_argument(
        "--random", type=int, metavar="N", help="both laws on N random formations (kinematic)"
    )
    args = parser.parse_args(argv)
    if args.random:
        print(json.dumps(random_formations(args.random)))
        return 0
    if args.basins:
        try:
            print(basin_agreement(*args.basins))
        except ValueError as err:
            print(f"law_study: error: {err}", file=sys.stderr)
            return 2
        return 0
    if args.maps is not None:
        print(f"wrote {basin_maps(args.maps)}")
        return 0
    # an open-loop scenario runs no law
    names = args.only or [n for n in scenario_files.available() if not scenario.load(n).control.open_loop]
    tag = "".join(f"_{key}={value}" for key, value in args.settings).replace("/", "-")
    out = Path.cwd() / "renders" / "laws" / f"scenarios_{args.backend}{tag}.json"
    done = json.loads(out.read_text()) if out.is_file() else {}
    other = out.with_name(out.name.replace(args.backend, args.against or args.backend, 1))
    if args.against and not other.is_file():
        print(f"law_study: error: {other} is missing: run --backend {args.against} first", file=sys.stderr)
        return 2
    for name in names:
        print(f"{name} ...", file=sys.stderr, flush=True)
        previous = done.get(name, {})
        # --law reruns one law where the other's row has as many starts; otherwise both run
        same = all(len(previous.get(law, {}).get("runs", ())) == args.starts for law in LAWS)
        if args.against and same and not args.law:
            continue  # compare what is there
        laws = (args.law,) if args.law and same else LAWS
        row = previous if len(laws) == 1 else None
        try:
            done[name] = study(name, args.backend, args.starts, laws, row, args.settings)
        except ValueError as err:  # a bad --set: the key and the fix, as carform says them
            print(f"law_study: error: {err}", file=sys.stderr)
            return 2
        io.write_json(out, done)  # after every scenario: an interrupt keeps the finished ones
    print("| scenario | robots | paper's law | saturation-aware law |\n|---|---|---|---|")
    for name, row in done.items():
        print(f"| {name} | {row['robots']} | {cell(row['paper'])} | {cell(row['saturation_aware'])} |")
    print(f"wrote {out}", file=sys.stderr)
    if args.against:
        against = json.loads(other.read_text())
        head = f"converged, {args.backend} / {args.against}; medians; KS p"
        print(f"\n| scenario | law | {head} |\n|---|---|---|")
        for name, row in done.items():
            for law in LAWS:
                print(f"| {name} | {law} | {agreement(row[law], against[name][law])} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
