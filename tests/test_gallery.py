"""docs/gallery.md (written by ``python docs/make_gallery.py``): it lists every shipped scenario and
sweep spec, its pictures exist and stay small, and its stills frame the cars.

A scenario or sweep spec added to ``scenarios/`` fails :func:`test_the_gallery_lists_every_shipped_entry`
until ``python docs/make_gallery.py --only NAME`` has made its entry. The committed stills come from
full runs (physics for small groups), too dear to repeat here: they are checked as pictures
(:func:`test_the_committed_stills_show_the_floor_and_the_cars`), and the gallery's still renderer
is checked with the full framing measures of ``tests/test_framing.py`` on the whole kinematic run
of every shipped scenario (:func:`test_the_gallery_stills_frame_the_cars`).
"""

from __future__ import annotations

import importlib.util
import json
import re
from pathlib import Path

import numpy as np
import pytest
from framing_measures import MAX_VOID, MIN_EXTENT, check_still, paint_box, void_share  # tests/: the measures
from PIL import Image

from carform_mj import cli, runner, scenario

ROOT = Path(__file__).resolve().parents[1]
_spec = importlib.util.spec_from_file_location("make_gallery", ROOT / "docs" / "make_gallery.py")
assert _spec is not None and _spec.loader is not None
make_gallery = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(make_gallery)

PAGE = make_gallery.PAGE
TEXT = PAGE.read_text(encoding="utf-8")
SCENARIOS = [e["name"] for e in cli._catalogue() if e["kind"] == "scenario"]
SWEEPS = [e["name"] for e in cli._catalogue() if e["kind"] == "sweep"]


def _section(title: str) -> str:
    start = TEXT.index(f"\n## {title}\n")
    end = TEXT.find("\n## ", start + 1)
    return TEXT[start : end if end >= 0 else len(TEXT)]


def test_the_gallery_lists_every_shipped_entry() -> None:
    """Every shipped scenario has a row in the summary table and a section with a GIF and a still;
    every shipped sweep spec has a row of the sweep table."""
    scenarios = _section("Scenarios")
    assert re.findall(r"^\| \[`([a-z0-9_]+)`\]\(#\1\) \|", scenarios, flags=re.MULTILINE) == SCENARIOS
    assert re.findall(r"^### ([a-z0-9_]+)$", scenarios, flags=re.MULTILINE) == SCENARIOS
    for name in SCENARIOS:
        body = scenarios[scenarios.index(f"\n### {name}\n") :].split("\n### ")[1]
        assert f"(media/gallery/{name}.gif)" in body and f"(media/gallery/{name}.png)" in body, name
        assert f"carform run {name} --backend " in body, name
    sweeps = _section("Sweep specs")
    assert re.findall(r"^\| `([a-z0-9_]+)` \|", sweeps, flags=re.MULTILINE) == SWEEPS


def test_the_page_is_what_the_script_writes() -> None:
    """The page is written from the records of the runs, not by hand; every entry has a record."""
    records = json.loads(make_gallery.RECORDS.read_text(encoding="utf-8"))
    assert sorted(records["entries"]) == sorted(SCENARIOS + SWEEPS)
    expected = make_gallery.write_page(records["entries"], records["cores"])
    assert TEXT == expected, "docs/gallery.md is not what its records give: make_gallery.py --page"


def test_the_pictures_exist_and_are_small() -> None:
    linked = re.findall(r"\]\(media/gallery/([^)]+)\)", TEXT)
    files = {p.name for p in make_gallery.MEDIA.iterdir() if p.suffix in (".gif", ".png")}
    assert set(linked) == files, "a picture is missing, or one is left that the page does not show"
    total = sum((make_gallery.MEDIA / name).stat().st_size for name in files)
    assert total <= make_gallery.MAX_BYTES, f"the gallery's pictures take {total / 1e6:.2f} MB"


@pytest.mark.parametrize("name", SCENARIOS)
def test_the_committed_stills_show_the_floor_and_the_cars(name: str) -> None:
    """The still of each full run, as a picture: the floor everywhere, and the coloured pixels (the
    cars, with their trails and the desired-α rings in their colours) spanning a sizeable part."""
    still = np.asarray(Image.open(make_gallery.MEDIA / f"{name}.png").convert("RGB"))
    assert still.shape == (make_gallery.STILL_SIZE[1], make_gallery.STILL_SIZE[0], 3)
    assert void_share(still) <= MAX_VOID, f"{name}: {void_share(still):.1%} of the still is background"
    box = paint_box(still)
    assert ((box[1] - box[0]) / np.array(make_gallery.STILL_SIZE)).max() >= MIN_EXTENT, (name, box)


# Groups of a hundred cars and more take 5 to 20 s each (their whole run, then the render): slow.
FRAMED = [
    pytest.param(n, marks=[pytest.mark.slow] if scenario.load(n).num_robots >= 100 else []) for n in SCENARIOS
]


@pytest.mark.parametrize("name", FRAMED)
def test_the_gallery_stills_frame_the_cars(gl, name: str) -> None:
    """The gallery's still renderer on each shipped scenario's whole run, on the kinematic backend
    (a second or a few) and smaller: the framing measures of ``tests/test_framing.py``."""
    sc = scenario.load(name)
    rollout = runner.simulate(sc, "kinematic")
    with make_gallery.still_renderer(sc, rollout, size=(192, 108)) as rr:
        check_still(rr, rr.render(rr.t_end), name)
