"""Collision avoidance, beyond the paper: the crossing scenarios with and without it.

Runs ``head_on_swap``, ``swap_square`` and ``march_crossing`` with four laws -- ``plain`` (the
paper's, no ``[avoidance]``), ``field`` (the scenario as shipped: the repulsive field), ``cbf``
(the control-barrier-function filter alone) and ``field+cbf`` -- on both backends, with videos
(unless ``--no-video``)::

    python scenarios/avoidance_showcase.py [--no-video] [--backend B] [--only NAME] [--law L]

Writes every run to ``renders/NAME_LAW/<backend>/`` (``renders/NAME/<backend>/`` for the field),
and a summary to ``renders/avoidance/``: ``summary.json`` (minimum chassis and α distances,
car–car contacts, convergence times) and ``NAME_distance.png`` (the closest pair of chassis over
time, every law and backend). See ``docs/avoidance.md``.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from carform_mj import io, plots, render, runner, scenario

SCENARIOS = ("head_on_swap", "swap_square", "march_crossing")
BACKENDS = ("kinematic", "physics")
LAWS = ("plain", "field", "cbf", "field+cbf")
CBF_RATE = 1.0  # [1/s] γ of the filter


def variant(sc: scenario.Scenario, law: str) -> scenario.Scenario:
    """The scenario with one of :data:`LAWS` (its own [avoidance] table is the field)."""
    field = sc.table["avoidance"]
    if law == "field":
        return sc
    if law == "plain":
        return sc.without_avoidance()
    if law == "cbf":
        avoidance = {"radius": field["radius"], "safety": field["safety"], "filter": "cbf",
                     "cbf_rate": CBF_RATE}  # fmt: skip
    else:  # field+cbf
        avoidance = {**field, "filter": "cbf", "cbf_rate": CBF_RATE}
    return sc.replace(avoidance=avoidance, name=f"{sc.name}_{law.replace('+', '_')}")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--video", action=argparse.BooleanOptionalAction, default=True)
    parser.add_argument("--backend", choices=BACKENDS, action="append", help="default: both")
    parser.add_argument("--only", choices=SCENARIOS, action="append", help="default: all three")
    parser.add_argument("--law", choices=LAWS, action="append", help="default: all four")
    args = parser.parse_args(argv)
    out = Path.cwd() / "renders" / "avoidance"
    summary = {}
    for name in args.only or SCENARIOS:
        avoiding = scenario.load(name)
        curves = {}
        for label in args.law or LAWS:
            sc = variant(avoiding, label)
            for backend in args.backend or BACKENDS:
                run_dir = runner.default_out_dir(sc) / backend
                result = runner.run(sc, backend=backend, out_dir=run_dir)
                if args.video:
                    render.render_rollout(sc, result.rollout, run_dir)
                m = result.metrics
                contacts = result.rollout.extras.get("car_contacts")
                summary[f"{name}/{label}/{backend}"] = {
                    "min_chassis_distance": m["min_distance"]["chassis"]["distance"],
                    "min_alpha_distance": m["min_distance"]["alpha"]["distance"],
                    "chassis_overlap_fraction": m["min_distance"]["chassis"]["contact_fraction"],
                    "car_contact_samples": None if contacts is None else int((contacts > 0).sum()),
                    "convergence_time": m["convergence_time"],
                    "final_error_max": m["final_error_max"],
                }
                curves[f"{label}, {backend}"] = result.rollout
                print(f"{name:15s} {label:9s} {backend:9s} min chassis "
                      f"{m['min_distance']['chassis']['distance']:6.2f} m, min α "
                      f"{m['min_distance']['alpha']['distance']:6.2f} m, converged at "
                      f"{m['convergence_time']} s, final error {m['final_error_max']:.3f} m",
                      flush=True)  # fmt: skip
        plots.write_distance_figure(curves, out / f"{name}_distance.png", name=name,
                                    safety=avoiding.avoidance.safety)  # fmt: skip
    io.write_json(out / "summary.json", summary)
    print(f"summary: {out / 'summary.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
