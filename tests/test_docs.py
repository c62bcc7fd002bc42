"""The README and the guides as a reader meets them: their Python examples run as written, their
commands parse (and the cheap ones run), and every relative link points at a file of the repository.

**Marks in the pages.** A fenced block may be preceded, on the line just above its fence, by an HTML
comment that tells these tests how to treat it (it is invisible in the rendered page):

* ``<!-- doc-test: slow -->``: the block runs only in the slow tests (``pytest.mark.slow``, deselected
  by ``-m "not slow"``): for examples that take more than a few seconds;
* ``<!-- doc-test: file NAME -->``: the block is the whole of the file NAME. The commands of the
  pages run in a folder that holds every such file (so ``carform check ./my_march.toml`` finds the
  tutorial's file), and ``tests/test_tutorial.py`` checks and runs the tutorial's files;
* ``<!-- doc-test: no-run REASON -->``: the block is compiled but never run (an interactive viewer).

Every other ``python`` block of ``docs/*.md`` (the guides; not ``docs/notes/``) runs in a fresh
namespace in an empty folder, in the fast tests. Every ``carform ...`` line of a ``bash`` block in
the guides parses with the CLI's own parser; the ``carform list`` and ``carform check`` lines run.
"""

from __future__ import annotations

import json
import re
import shlex
from dataclasses import dataclass
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
GUIDES = sorted((ROOT / "docs").glob("*.md"))
PAGES = [README, ROOT / "models" / "README.md", *sorted((ROOT / "docs").rglob("*.md"))]
LINK = re.compile(r"\[[^\]]*\]\(([^)\s]+)\)")
FENCE = re.compile(
    r"(?:<!-- doc-test: (?P<mark>[a-z-]+)(?: (?P<arg>[^\n]*?))? -->\n)?```(?P<lang>[a-z]*)\n(?P<code>.*?)```",
    flags=re.DOTALL,
)
MARKS = ("slow", "file", "no-run")

# Blocks of pages that others own, marked here until their pages carry the mark: (page, block) ->
# mark. Their failures stay visible; only their cost moves to the slow tests.
UNMARKED: dict[tuple[str, int], str] = {}


@dataclass(frozen=True)
class Block:
    """One fenced block: its page, its number among the page's blocks of its language (from 1),
    its code, and the mark above it (``None`` or one of :data:`MARKS`) with the mark's argument."""

    page: Path
    number: int
    language: str
    code: str
    mark: str | None
    arg: str | None

    @property
    def name(self) -> str:
        return f"{self.page.relative_to(ROOT)}:{self.language}{self.number}"


def fenced(path: Path, language: str | None = None) -> list[Block]:
    """The fenced blocks of ``path`` (of ``language`` only, if given), in order."""
    out: list[Block] = []
    counts: dict[str, int] = {}
    for m in FENCE.finditer(path.read_text(encoding="utf-8")):
        lang = m["lang"]
        counts[lang] = counts.get(lang, 0) + 1
        if language is None or lang == language:
            mark = m["mark"] or UNMARKED.get((str(path.relative_to(ROOT)), counts[lang]))
            out.append(Block(path, counts[lang], lang, m["code"], mark, m["arg"]))
    return out


def blocks(path: Path, language: str) -> list[str]:
    """The code of the fenced blocks of ``language`` in ``path``."""
    return [b.code for b in fenced(path, language)]


def file_blocks() -> dict[str, str]:
    """Every ``<!-- doc-test: file NAME -->`` block of the guides: NAME -> its text."""
    files = {}
    for page in GUIDES:
        for b in fenced(page):
            if b.mark == "file":
                assert b.arg and "/" not in b.arg and b.arg not in files, f"{b.name}: file {b.arg!r}"
                files[b.arg] = b.code
    return files


def write_files(folder: Path) -> None:
    for name, text in file_blocks().items():
        (folder / name).write_text(text, encoding="utf-8")


# -- the README -------------------------------------------------------------------------------------


@pytest.mark.parametrize("index", range(len(blocks(README, "python"))))
def test_the_readme_python_examples_run(index: int, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.chdir(tmp_path)  # the example writes under ./renders, as it would for a user
    exec(compile(blocks(README, "python")[index], f"README.md, python block {index + 1}", "exec"), {})


def test_the_readme_commands_exist() -> None:
    dev = (ROOT / "dev.sh").read_text(encoding="utf-8")
    for line in "".join(blocks(README, "bash")).splitlines():
        command = line.split("#")[0].split()
        assert command[:1] == ["./dev.sh"] and f"  {command[1]})" in dev, line


def test_the_readme_is_short() -> None:
    lines = README.read_text(encoding="utf-8").splitlines()
    assert len(lines) <= 100 and max(map(len, lines)) <= 120


# -- the guides' Python blocks ----------------------------------------------------------------------

PYTHON_BLOCKS = [b for page in GUIDES for b in fenced(page, "python")]


def _param(b: Block) -> object:
    marks = [pytest.mark.slow] if b.mark == "slow" else []
    if 'backend="warp"' in b.code:  # with the warp tests, whose kernels one worker compiles once
        marks.append(pytest.mark.xdist_group("warp"))
    return pytest.param(b, id=b.name, marks=marks)


def test_marks_are_known() -> None:
    for page in GUIDES:
        text = page.read_text(encoding="utf-8")
        for m in re.finditer(r"<!-- doc-test: ([a-z-]+)", text):
            assert m[1] in MARKS, f"{page.name}: unknown doc-test mark {m[1]!r} (known: {MARKS})"
        # A mark must sit on the line right above a fence, or it marks nothing.
        above_fences = sum(m["mark"] is not None for m in FENCE.finditer(text))
        assert text.count("<!-- doc-test:") == above_fences, f"{page.name}: a doc-test mark not above a fence"


@pytest.mark.parametrize("block", [_param(b) for b in PYTHON_BLOCKS])
def test_the_guides_python_blocks_run(block: Block, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    code = compile(block.code, block.name, "exec")
    if block.mark == "no-run":
        return  # compiled only: the reason is in the page
    monkeypatch.chdir(tmp_path)  # an empty folder: outputs under ./renders, as for a user
    exec(code, {"__name__": "__doc_block__"})


# -- the guides' commands ---------------------------------------------------------------------------


def command_lines(page: Path) -> list[list[str]]:
    """Every command of ``page``'s bash blocks that runs the CLI, as its ``carform`` arguments:
    ``carform ARGS``, ``python -m carform_mj ARGS`` and a scenario script ``python NAME.py ARGS``
    (which is ``carform run NAME.py ARGS --video``)."""
    out = []
    for code in blocks(page, "bash"):
        for line in code.replace("\\\n", " ").splitlines():
            words = shlex.split(line, comments=True)
            if words[:1] == ["carform"]:
                out.append(words[1:])
            elif words[:3] == ["python", "-m", "carform_mj"]:
                out.append(words[3:])
            elif words[:1] == ["python"] and len(words) > 1 and words[1].endswith(".py"):
                script = words[1]
                if script in file_blocks() or script.startswith("scenarios/"):
                    out.append(["run", script, *words[2:]])
    return out


COMMANDS = [(page, args) for page in GUIDES for args in command_lines(page)]


def _ids(commands: list[tuple[Path, list[str]]]) -> list[str]:
    return [f"{page.name}: carform {' '.join(args)}"[:100] for page, args in commands]


@pytest.mark.parametrize("page, args", COMMANDS, ids=_ids(COMMANDS))
def test_the_guides_commands_parse(page: Path, args: list[str]) -> None:
    from carform_mj import cli

    try:
        cli._parser().parse_args(args)
    except SystemExit as err:  # argparse's way of refusing
        pytest.fail(f"{page.name}: `carform {' '.join(args)}` does not parse (exit {err.code})")


CHEAP = [(p, a) for p, a in COMMANDS if a[:1] in (["list"], ["check"])]


@pytest.mark.parametrize("page, args", CHEAP, ids=_ids(CHEAP))
def test_the_guides_cheap_commands_run(
    page: Path,
    args: list[str],
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
) -> None:
    from carform_mj import cli

    write_files(tmp_path)
    monkeypatch.chdir(tmp_path)
    assert cli.main(args) == 0, f"{page.name}: carform {' '.join(args)}: {capsys.readouterr().err}"


def test_getting_started_names_the_main_subcommands() -> None:
    """The tour names the commands a new user needs; each of them parses (above)."""
    named = {args[0] for args in command_lines(ROOT / "docs" / "getting-started.md")}
    assert {"list", "run", "compare", "render", "export", "view", "sweep", "check"} <= named


# -- links ------------------------------------------------------------------------------------------


@pytest.mark.parametrize("page", PAGES, ids=lambda p: str(p.relative_to(ROOT)))
def test_relative_links_point_at_files(page: Path) -> None:
    text = re.sub(r"```.*?```", "", page.read_text(encoding="utf-8"), flags=re.DOTALL)
    missing = []
    for target in LINK.findall(text):
        if re.match(r"[a-z]+:", target) or target.startswith("#"):
            continue  # a web address, or an anchor on the same page
        if not (page.parent / target.split("#")[0]).exists():
            missing.append(target)
    assert not missing, f"{page.relative_to(ROOT)} links to missing files: {missing}"


def anchors(page: Path) -> set[str]:
    """The heading anchors GitHub gives ``page``: lower case, punctuation but ``-`` and ``_``
    dropped, spaces to ``-``."""
    text = re.sub(r"```.*?```", "", page.read_text(encoding="utf-8"), flags=re.DOTALL)
    return {
        re.sub(r"[^\w\- ]", "", h.strip().lower()).replace(" ", "-")
        for h in re.findall(r"^#+ (.*)$", text, flags=re.MULTILINE)
    }


CHECKED_ANCHORS = ["tutorial-scenario.md", "comparing.md", "envs.md", "sweeps.md", "getting-started.md"]


@pytest.mark.parametrize("name", CHECKED_ANCHORS)
def test_links_point_at_headings(name: str) -> None:
    page = ROOT / "docs" / name
    text = re.sub(r"```.*?```", "", page.read_text(encoding="utf-8"), flags=re.DOTALL)
    wrong = []
    for target in LINK.findall(text):
        if re.match(r"[a-z]+:", target) or "#" not in target:
            continue
        path, anchor = target.split("#", 1)
        if anchor not in anchors(page.parent / path if path else page):
            wrong.append(target)
    assert not wrong, f"{name} links to missing headings: {wrong}"


# -- docs/comparing.md: compare.json's keys ---------------------------------------------------------


def leaf_keys(value: object, prefix: str = "") -> set[str]:
    """The key paths of a JSON value's leaves: ``a.b`` for a member, ``a[].b`` inside a list of
    objects; a list of plain values is a leaf; ``run_ids``' members are ``run_ids.FOLDER``."""
    if isinstance(value, dict):
        if prefix == "run_ids":
            return {"run_ids.FOLDER"}
        out = set()
        for k, v in value.items():
            out |= leaf_keys(v, f"{prefix}.{k}" if prefix else k)
        return out
    if isinstance(value, list) and value and all(isinstance(v, dict) for v in value):
        return set().union(*(leaf_keys(v, f"{prefix}[]") for v in value))
    return {prefix}


def documented_keys() -> set[str]:
    """The keys of docs/comparing.md's ``compare.json`` tables (first column), ``floor``'s keys
    written as those of a ladder entry (the page says they are the same)."""
    text = (ROOT / "docs" / "comparing.md").read_text(encoding="utf-8")
    section = text[text.index("## `compare.json`") : text.index("## From Python")]
    return set(re.findall(r"^\| `([^`]+)` \|", section, flags=re.MULTILINE))


def test_every_compare_json_key_is_documented(tmp_path: Path) -> None:
    from carform_mj import runner, scenario

    sc = scenario.load("paper_marching_saturated").replace(duration=0.5)
    summary = runner.compare(sc, out_dir=tmp_path / "cmp", plots=False, ladder=True)
    assert json.loads((tmp_path / "cmp" / "compare.json").read_text()) == json.loads(json.dumps(summary))
    real = {
        k.replace("floor.", "ladder[].", 1) if k.startswith("floor.") and ".perturbation." not in k else k
        for k in leaf_keys(summary)
    }
    documented = documented_keys()
    assert real - documented == set(), "compare.json keys missing from docs/comparing.md"
    assert documented - real == set(), "docs/comparing.md documents keys compare.json does not have"
    plain = leaf_keys(runner.compare(sc, out_dir=tmp_path / "plain", plots=False))
    assert plain == {k for k in real if not k.startswith(("ladder", "floor"))}


# -- docs/sweeps.md: the shipped specs ----------------------------------------------------------------


def test_the_sweeps_page_lists_every_shipped_spec() -> None:
    from carform_mj import cli, sweep

    text = (ROOT / "docs" / "sweeps.md").read_text(encoding="utf-8")
    section = text[text.index("## The shipped specs") : text.index("## The spec\n")]
    rows = re.findall(r"^\| `([a-z0-9_]+)` \|(.*)\|$", section, flags=re.MULTILINE)
    shipped = sorted(e["name"] for e in cli._catalogue() if e["kind"] == "sweep")
    assert sorted(name for name, _ in rows) == shipped
    for name, rest in rows:
        backend, law, cars, axes, repeats, rollouts, answers = (c.strip() for c in rest.split("|"))
        spec = sweep.load_spec(name)
        sc = spec.scenario(0)
        assert backend == spec.backend, name
        assert law.split(" + ")[0] == sc.control.law, name
        assert ("avoidance" in law) == (sc.avoidance is not None), name
        if spec.backend == "kinematic":
            assert cars == "", name
        else:
            contacts = "colliding" if sc.physics.car_contacts else "passing through"
            assert cars == f"{sc.physics.tyre}, {contacts}", name
        listed = re.findall(r"`([^`]+)` \((\d+)\)", axes)
        assert listed == [(a.key, str(len(a.values))) for a in spec.axes], name
        assert int(repeats) == spec.repeats and int(rollouts) == len(spec), name
        assert answers, name


# -- docs/envs.md: the card ---------------------------------------------------------------------------


def test_the_envs_card_states_the_spaces() -> None:
    pytest.importorskip("shimmy")
    import gymnasium

    import carform_mj  # noqa: F401  (registers the ids)

    text = (ROOT / "docs" / "envs.md").read_text(encoding="utf-8")
    card = text[text.index("## The card") : text.index("### Description")]
    rows = [
        re.split(r"(?<!\\)\|", line.strip().strip("|")) for line in card.splitlines() if line.startswith("| ")
    ]
    cells = {row[0].strip(): [c.strip() for c in row[1:]] for row in rows}  # "\|" is a | inside a cell
    ids = [c.strip("`") for c in cells[""]]
    section = text[text.index("### Observation space") : text.index("### Rewards")]
    first_cells = re.findall(r"^\| (`.*?) \|", section, flags=re.MULTILINE)
    table = {name for cell in first_cells for name in re.findall(r"`(\w+)`", cell)}
    names = set()
    for column, env_id in enumerate(ids):
        env = gymnasium.make(env_id)
        try:
            (n,) = env.action_space.shape
            action = cells["Action space"][column]
            assert f"({n},)" in action and f"\\|v\\| ≤ {env.action_space.high[0]:.2f} 1/s" in action
            assert f"\\|u\\| ≤ {env.action_space.high[1]:g} rad/s" in action
            spaces = env.observation_space.spaces
            per_car = len(spaces) // len({k.split("/")[0] for k in spaces})
            observation = cells["Observation space"][column]
            assert f"`Dict` of {len(spaces)} float64 arrays, {per_car} per car" in observation
            assert f"({gymnasium.spaces.flatdim(env.observation_space)} numbers flattened)" in observation
            assert f"{env.spec.max_episode_steps} steps of 20 ms" in cells["Episode"][0]
            names |= {k.split("/")[1] for k in spaces}
        finally:
            env.close()
    assert table == names
