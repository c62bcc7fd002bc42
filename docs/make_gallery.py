"""Regenerate the gallery: docs/gallery.md and its pictures in docs/media/gallery/.

    .venv/bin/python docs/make_gallery.py                  # every entry: about 20 min on two cores
    .venv/bin/python docs/make_gallery.py --only NAME ...  # re-make these entries, keep the others
    .venv/bin/python docs/make_gallery.py --page           # rewrite the page from the records only

Every shipped scenario (``carform list``) runs in full, as shipped, on the backend
:func:`backend_of` picks (MuJoCo physics up to :data:`PHYSICS_MAX_ROBOTS` cars, the kinematic
backend for larger groups); its wall time is measured around the simulation alone, after a short
warm-up run of the same scenario on the same backend (imports and compilation left out). Each
scenario gets a top-view GIF of the whole run (:data:`GIF_SIZE`, :data:`GIF_FPS`, sped up to
:data:`GIF_SECONDS`) and a still of its last instant from the oblique camera (:data:`STILL_SIZE`).
Every sweep spec is listed with what it sweeps; the kinematic ones and the small ones
(:func:`runs_in_full`) run in full (a minute to a few minutes each) and show their own convergence
map, shrunk; for the others one rollout (the spec's first) is timed to estimate the sweep's cost in
one process.

What each run measured goes to ``docs/media/gallery/gallery.json``, and the page is written from
it, so ``--only`` re-makes some entries and ``--page`` none. Deterministic: the same code gives the
same rollouts, so the same pictures (their bytes depend on Mesa's renderer only); the wall times
are measured anew.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import textwrap
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from carform_mj import cli, io, metrics, render, runner, scenario, sweep

DOCS = Path(__file__).resolve().parent
PAGE = DOCS / "gallery.md"
MEDIA = DOCS / "media" / "gallery"
RECORDS = MEDIA / "gallery.json"

PHYSICS_MAX_ROBOTS = 10  # larger groups run on the kinematic backend
GIF_SIZE = (320, 180)
GIF_FPS = 3.0  # frames per second of GIF, for groups of up to PHYSICS_MAX_ROBOTS cars
LARGE_GIF_FPS = 2.0  # for larger groups, whose frames are dearer (every car and its trail)
GIF_SECONDS = 8.0  # the whole run in this many seconds of GIF
STILL_SIZE = (480, 270)
STILL_CAMERA = "oblique"
STILL_COLOURS = 128  # a still's palette (as a GIF frame's): half the bytes of full colour
MAP_WIDTH = 720  # [px] a sweep's convergence map is shrunk to this width
MAX_BYTES = 3_500_000  # every picture of the gallery together
WORKERS = 2  # sweep processes
SMALL_SWEEP = 200  # rollouts: a sweep of other backends this small runs in full too


def backend_of(sc: scenario.Scenario) -> str:
    """The backend an entry runs on: physics for small groups, kinematic for large ones."""
    return "physics" if sc.num_robots <= PHYSICS_MAX_ROBOTS else "kinematic"


def _catalogue() -> tuple[list[dict[str, str]], list[dict[str, str]]]:
    entries = cli._catalogue()
    return [e for e in entries if e["kind"] == "scenario"], [e for e in entries if e["kind"] == "sweep"]


# --------------------------------------------------------------------------- pictures


def render_gif(sc: scenario.Scenario, rollout: Any, path: Path, *, size: tuple[int, int] = GIF_SIZE,
               fps: float = GIF_FPS, seconds: float = GIF_SECONDS) -> dict[str, float]:  # fmt: skip
    """Write the top-view GIF of the whole ``rollout`` to ``path``, sped up to ``seconds`` long.

    Returns:
        ``{"speed", "fps", "frames"}`` of the GIF.
    """
    duration = float(rollout.t[-1] - rollout.t[0])
    speed = max(duration / seconds, 1.0)
    with render.RolloutRenderer(sc, rollout, size=size, camera="top", speed=speed) as rr:
        times = rr.frame_times(fps)
        render.write_gif((rr.render(float(t)) for t in times), path, fps=fps)
    return {"speed": speed, "fps": fps, "frames": len(times)}


def still_renderer(sc: scenario.Scenario, rollout: Any, *,
                   size: tuple[int, int] = STILL_SIZE) -> render.RolloutRenderer:  # fmt: skip
    """The renderer of the gallery's stills (:data:`STILL_CAMERA`), for ``rollout``; close it after."""
    return render.RolloutRenderer(sc, rollout, size=size, camera=STILL_CAMERA, text=False)


def render_still(
    sc: scenario.Scenario, rollout: Any, path: Path, *, size: tuple[int, int] = STILL_SIZE
) -> None:
    """Write the still of the last instant of ``rollout`` (:func:`still_renderer`) to ``path``, in
    :data:`STILL_COLOURS` colours."""
    from PIL import Image

    with still_renderer(sc, rollout, size=size) as rr:
        frame = rr.render(rr.t_end)
    image = Image.fromarray(frame).quantize(colors=STILL_COLOURS, method=Image.Quantize.MEDIANCUT,
                                            dither=Image.Dither.NONE)  # fmt: skip
    with io.atomic_path(path) as tmp:
        image.save(tmp, format="PNG", optimize=True)


def shrink_map(source: Path, target: Path, width: int = MAP_WIDTH) -> None:
    """Write the figure ``source`` to ``target`` ``width`` pixels wide, in 64 colours (small)."""
    from PIL import Image

    with Image.open(source) as image:
        image = image.convert("RGB")
        height = round(image.height * width / image.width)
        small = image.resize((width, height), Image.Resampling.LANCZOS)
        small = small.quantize(colors=64, method=Image.Quantize.MEDIANCUT, dither=Image.Dither.NONE)
    with io.atomic_path(target) as tmp:
        small.save(tmp, format="PNG", optimize=True)


# --------------------------------------------------------------------------- entries


def _robots(numbers: list[int]) -> str:
    """``[1, 2, 3, 5]`` as ``"robots 1–3, 5"``."""
    runs: list[list[int]] = []
    for n in numbers:
        if runs and n == runs[-1][-1] + 1:
            runs[-1].append(n)
        else:
            runs.append([n])
    parts = [f"{r[0]}–{r[-1]}" if len(r) > 2 else ", ".join(map(str, r)) for r in runs]
    return ("robot " if len(numbers) == 1 else "robots ") + ", ".join(parts)


def _outcome(sc: scenario.Scenario, rollout: Any) -> str:
    m = metrics.compute(rollout, tol=sc.metrics.tol)
    verdict = m["outcome"]
    if verdict["converged"] is None:
        return "open loop: no reference to converge to"
    if verdict["converged"]:
        return f"converged at {m['convergence_time']:.1f} s (every α within {m['tol']:g} m)"
    why = "; ".join(f"{reason}: {_robots(r)}" for reason, r in verdict["robots"].items())
    return f"not converged ({why})"


def make_scenario(name: str, log: Callable[[str], None]) -> dict[str, Any]:
    """Run one shipped scenario in full and write its GIF and still; returns its record."""
    sc = scenario.load(name)
    backend = backend_of(sc)
    runner.simulate(sc.replace(duration=min(0.2, sc.duration)), backend)  # warm-up: imports, compilation
    log(f"{name}: {sc.num_robots} robots, {sc.duration:g} s on {backend} ...")
    t0 = time.perf_counter()
    rollout = runner.simulate(sc, backend)
    wall = time.perf_counter() - t0
    t0 = time.perf_counter()
    fps = GIF_FPS if sc.num_robots <= PHYSICS_MAX_ROBOTS else LARGE_GIF_FPS
    gif = render_gif(sc, rollout, MEDIA / f"{name}.gif", fps=fps)
    render_still(sc, rollout, MEDIA / f"{name}.png")
    log(f"{name}: simulated in {wall:.1f} s, rendered in {time.perf_counter() - t0:.1f} s")
    return {
        "kind": "scenario",
        "backend": backend,
        "robots": sc.num_robots,
        "model": sc.vehicles[0].model,
        "mode": sc.control.mode,
        "duration_s": sc.duration,
        "wall_s": round(wall, 1),
        "outcome": _outcome(sc, rollout),
        "gif": f"{name}.gif",
        "still": f"{name}.png",
        **{f"gif_{k}": v for k, v in gif.items()},
    }


def make_sweep(name: str, log: Callable[[str], None]) -> dict[str, Any]:
    """Run a sweep in full for its map (:func:`runs_in_full`), or time the first rollout of another;
    returns its record."""
    spec = sweep.load_spec(name)
    record: dict[str, Any] = {"kind": "sweep", "backend": spec.backend, "rollouts": len(spec)}
    if runs_in_full(spec):
        log(f"{name}: {len(spec)} rollouts on {WORKERS} processes ...")
        with tempfile.TemporaryDirectory() as tmp:
            t0 = time.perf_counter()
            result = sweep.run(spec, out_dir=Path(tmp) / name, workers=WORKERS)
            record["wall_s"] = round(time.perf_counter() - t0, 1)
            (figure,) = [p for p in result.files if p.name.startswith(f"{name}_") and p.suffix == ".png"]
            shrink_map(figure, MEDIA / f"{name}.png")
        record["still"] = f"{name}.png"
        log(f"{name}: {record['wall_s']:.0f} s")
    else:
        sc = sweep.replay(spec, 0)
        runner.simulate(sc.replace(duration=0.2), spec.backend)  # warm-up
        t0 = time.perf_counter()
        runner.simulate(sc, spec.backend)
        one = time.perf_counter() - t0
        record["one_rollout_s"] = round(one, 1)
        record["estimate_s"] = round(one * len(spec))  # one process
        log(f"{name}: one rollout {one:.1f} s, so about {record['estimate_s'] / 60:.0f} min for {len(spec)}")
    return record


# --------------------------------------------------------------------------- the page


def _time(seconds: float) -> str:
    if seconds < 10:
        return f"{seconds:.1f} s"
    if seconds < 90:
        return f"{seconds:.0f} s"
    if seconds < 5400:
        return f"{seconds / 60:.0f} min"
    return f"{seconds / 3600:.1f} h"


def _axes(spec: sweep.SweepSpec) -> str:
    return " × ".join(f"`{a.key}` ({len(a.values)})" for a in spec.axes)


def _paragraph(*sentences: str) -> list[str]:
    return [*textwrap.wrap(" ".join(sentences), width=100, break_on_hyphens=False), ""]


MODES = {"formation": "the formation law", "marching": "marching along m(t)", "open_loop": "open-loop inputs"}


def runs_in_full(spec: sweep.SweepSpec) -> bool:
    """Whether the gallery runs a sweep for its map: a kinematic one, or one of at most
    :data:`SMALL_SWEEP` rollouts (the others' cost is estimated from one rollout)."""
    return spec.backend == "kinematic" or len(spec) <= SMALL_SWEEP


def write_page(records: dict[str, dict[str, Any]], cores: int) -> str:
    """The text of docs/gallery.md from ``records`` (every shipped entry must have one)."""
    scenarios, sweeps = _catalogue()
    missing = [e["name"] for e in scenarios + sweeps if e["name"] not in records]
    if missing:
        raise SystemExit(
            f"no record for {', '.join(missing)}: run docs/make_gallery.py --only {' '.join(missing)}"
        )
    out = ["# Gallery", ""]
    out += _paragraph(
        "Every scenario and sweep spec that ships with carform-mj (`carform list`): what it looks like,",
        "on which backend it ran here, how many robots it has and how long it took.",
        "Each scenario ran in full, as shipped: the animation is the top view of the whole run, sped",
        "up, with the cars' trails, the formation graph and, when marching, the reference m(t) drawn",
        "over it; the still is the last instant from the oblique camera.",
        f"Groups of up to {PHYSICS_MAX_ROBOTS} cars ran on the MuJoCo physics backend, larger ones on",
        "the kinematic backend; every scenario runs on every backend (`--backend`).",
        "The shipped scenarios use the paper's law, which on the physical cars does not always",
        "converge (the outcome column); the saturation-aware law (`--set control.law=saturation_aware`,",
        "[control laws](laws.md)) converges on every closed-loop one",
        "([findings](findings.md#every-shipped-scenario-in-physics)).",
        f"Wall times are the simulation's alone, not the rendering's, on a {cores}-core machine.",
    )
    out += [
        "Regenerate the page and its pictures (about 20 minutes on two cores; `--only NAME` re-makes",
        "one entry, `--page` rewrites the page alone):",
        "",
        "```bash",
        "python docs/make_gallery.py",
        "```",
        "",
        "## Scenarios",
        "",
        "| scenario | robots | backend | simulated | wall time | outcome |",
        "|---|---|---|---|---|---|",
    ]
    for e in scenarios:
        r = records[e["name"]]
        cells = [f"[`{e['name']}`](#{e['name']})", str(r["robots"]), r["backend"], f"{r['duration_s']:g} s",
                 _time(r["wall_s"]), r["outcome"]]  # fmt: skip
        out.append(f"| {' | '.join(cells)} |")
    for e in scenarios:
        name, r = e["name"], records[e["name"]]
        out += ["", f"### {name}", ""]
        out += _paragraph(
            f"{e['description']}. {r['robots']} {r['model']}s, {MODES.get(r['mode'], r['mode'])}; the",
            f"{r['backend']} backend simulated its {r['duration_s']:g} s in {_time(r['wall_s'])};",
            f"{r['outcome']}.",
        )
        out += [
            f"| whole run, top view, {r['gif_speed']:g}× | last instant, oblique view |",
            "|---|---|",
            f"| ![{name}, top view](media/gallery/{r['gif']}) "
            f"| ![{name}, last instant](media/gallery/{r['still']}) |",
            "",
            "```bash",
            f"carform run {name} --backend {r['backend']}",
            "```",
        ]
    out += ["", "## Sweep specs", ""]
    out += _paragraph(
        "`carform sweep NAME` runs one into `renders/sweeps/NAME/`; [sweeps](sweeps.md) says what each",
        f"answers and how to read its map. The kinematic ones and those of at most {SMALL_SWEEP} rollouts",
        "ran here in full and show their own convergence map (shrunk). The others were not run for",
        "this page: their cost here is their first rollout's wall time times their number of rollouts,",
        "what one process takes; two idle cores take about half of it.",
    )
    out += [
        "| spec | backend | base scenario | sweeps | rollouts | cost here |",
        "|---|---|---|---|---|---|",
    ]
    specs = {e["name"]: sweep.load_spec(e["name"]) for e in sweeps}
    for e in sweeps:
        name, r, spec = e["name"], records[e["name"]], specs[e["name"]]
        if "wall_s" in r:
            cost = f"{_time(r['wall_s'])}, [map](#{name})"
        else:
            cost = f"about {_time(r['estimate_s'])} (one rollout: {_time(r['one_rollout_s'])})"
        out.append(
            f"| `{name}` | {r['backend']} | `{spec.base}` | {_axes(spec)} | {r['rollouts']} | {cost} |"
        )
    for e in sweeps:
        name, r = e["name"], records[e["name"]]
        if "still" not in r:
            continue
        out += ["", f"### {name}", ""]
        out += _paragraph(
            f"{e['description']}. {r['rollouts']} rollouts in {_time(r['wall_s'])} on {WORKERS} processes."
        )
        out += [
            f"![{name}: convergence map](media/gallery/{r['still']})",
            "",
            "```bash",
            f"carform sweep {name}",
            "```",
        ]
    return "\n".join(out) + "\n"


# --------------------------------------------------------------------------- main


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--only", nargs="+", metavar="NAME", help="re-make these entries only")
    parser.add_argument("--page", action="store_true", help="rewrite the page from the records only")
    args = parser.parse_args(argv)
    scenarios, sweeps = _catalogue()
    names = [e["name"] for e in scenarios + sweeps]
    if args.only:
        unknown = sorted(set(args.only) - set(names))
        if unknown:
            parser.error(f"not a shipped scenario or sweep spec: {', '.join(unknown)}")
    todo = [] if args.page else [n for n in names if not args.only or n in args.only]
    if todo:
        render.ensure_gl()  # before the first run: no GL is one line, not a traceback after minutes
    MEDIA.mkdir(parents=True, exist_ok=True)
    records = json.loads(RECORDS.read_text(encoding="utf-8")) if RECORDS.is_file() else {}
    cores = (os.cpu_count() or 1) if todo else records.get("cores", os.cpu_count() or 1)
    records = {k: v for k, v in records.get("entries", {}).items() if k in names}

    def log(text: str) -> None:
        print(text, file=sys.stderr, flush=True)

    kinds = {e["name"]: e["kind"] for e in scenarios + sweeps}
    for name in todo:
        records[name] = make_scenario(name, log) if kinds[name] == "scenario" else make_sweep(name, log)
        RECORDS.write_text(json.dumps({"cores": cores, "entries": records}, indent=1, sort_keys=True) + "\n",
                           encoding="utf-8")  # fmt: skip
    PAGE.write_text(write_page(records, cores), encoding="utf-8")
    keep = {r[k] for r in records.values() for k in ("gif", "still") if k in r} | {RECORDS.name}
    for stale in sorted(p for p in MEDIA.iterdir() if p.name not in keep):
        stale.unlink()
    total = sum(p.stat().st_size for p in MEDIA.iterdir() if p.suffix in (".gif", ".png"))
    log(f"{PAGE}: {len(names)} entries; pictures {total / 1e6:.2f} MB")
    if total > MAX_BYTES:
        log(f"the pictures take {total} bytes, more than the {MAX_BYTES} the repository allows")
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
