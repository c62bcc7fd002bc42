"""What every backend shares: the contract (:class:`carform_mj.backends.Backend`) and its registry,
the numba thread guard and the one divergence error."""

import ast
import inspect
import sys
import types
from pathlib import Path

import numba
import pytest

from carform_mj import backends, estimates, runner, scenario
from carform_mj.rollout import DivergenceError, RolloutError


def test_the_thread_guard_sets_and_restores_numba_threads():
    before = numba.get_num_threads()
    with backends.numba_threads(1):
        assert numba.get_num_threads() == 1
    assert numba.get_num_threads() == before
    with backends.numba_threads(10**6):  # clipped to the pool numba started
        assert numba.get_num_threads() == numba.config.NUMBA_NUM_THREADS
    with pytest.raises(KeyError), backends.numba_threads(1):
        raise KeyError("restored on the way out too")
    assert numba.get_num_threads() == before
    with backends.numba_threads(None):  # None: numba's setting as it is
        assert numba.get_num_threads() == before


@pytest.mark.parametrize("backend", ["kinematic", "actuated"])
def test_both_closed_loops_stop_with_the_one_divergence_error(backend, monkeypatch):
    module = backends.get(backend)
    monkeypatch.setattr(module, "WORLD_LIMIT", 25.0)  # paper_marching starts at |x| = 30 m
    sc = scenario.load("paper_marching").replace(duration=0.5)
    with pytest.raises(DivergenceError) as info:
        module.simulate(sc)
    (out,) = module.simulate_batch([sc], nthread=1)
    assert isinstance(info.value, RolloutError) and info.value.rollout is not None
    assert type(out) is DivergenceError and str(out) == str(info.value)


# -- the contract ---------------------------------------------------------------------------------------


def _params(fn: object) -> list[tuple[str, object, object, object]]:
    return [(p.name, p.kind, p.default, p.annotation) for p in inspect.signature(fn).parameters.values()]


@pytest.mark.parametrize("name", backends.BACKENDS)
def test_every_registered_backend_implements_the_contract(name):
    module = backends.get(name)
    assert isinstance(module, backends.Backend)
    assert module.__name__ == f"carform_mj.backends.{name}" and module.NAME == name
    for method in ("check", "preflight", "batch_key", "simulate", "simulate_batch"):
        want = _params(getattr(backends.Backend, method))[1:]  # without self
        have = _params(getattr(module, method))
        assert have[: len(want)] == want, f"{name}.{method}{inspect.signature(getattr(module, method))}"
        for extra, kind, default, _ in have[len(want) :]:  # more options: keyword-only, with a default
            assert kind is inspect.Parameter.KEYWORD_ONLY and default is not inspect.Parameter.empty, extra
    sc = scenario.load("paper_marching")
    module.check(sc)
    module.check(sc, "scenarios[0].")
    assert module.preflight(sc) == []
    assert type(module.MUJOCO_CARS) is bool
    # provenance: its packages, MuJoCo's wherever it drives the MuJoCo cars
    assert set(module.PACKAGES) <= set(runner.versions(name))
    assert ("mujoco" in module.PACKAGES) is module.MUJOCO_CARS
    assert isinstance(module.COST, estimates.Cost) and module.COST.backend == name
    est = estimates.estimate(sc, module.COST)  # its step key resolves on a scenario
    assert est.seconds > 0 and est.memory > 0 and est.what.endswith(f", {name})")
    key = module.batch_key(sc)
    assert isinstance(key, tuple) and hash(key) == hash(module.batch_key(sc.replace(seed=sc.seed + 1)))
    assert backends.batch_key(sc, name) == key


def _overlapping(sc: scenario.Scenario) -> scenario.Scenario:
    """``sc`` with robot 3 started on robot 1's pose."""
    robots = [dict(r) for r in sc.table["robots"]]
    robots[2] = {"pose": list(robots[0]["pose"])}
    return sc.replace(robots=robots)


@pytest.mark.parametrize("name", backends.BACKENDS)
def test_each_backend_owns_its_preflight(name):
    # Where a start is unsafe depends on the backend: RK4's stability only where RK4 integrates
    # the closed loop, chassis overlapping at t = 0 only where MuJoCo's contacts push them apart.
    module = backends.get(name)
    sc = scenario.load("paper_marching")
    unstable = sc.replace(control={**sc.table["control"], "k": 5000.0})
    overlapping = _overlapping(sc)
    refused = {
        "unstable": [m.split(":")[0] for m in module.preflight(unstable)],
        "overlapping": [m.split(":")[0] for m in module.preflight(overlapping)],
        "passing through": module.preflight(overlapping.replace(physics={"car_contacts": False})),
    }
    expected = {
        "kinematic": {"unstable": ["control.k"], "overlapping": [], "passing through": []},
        "physics": {"unstable": [], "overlapping": ["robots[1].pose"], "passing through": []},
        "actuated": {"unstable": [], "overlapping": [], "passing through": []},
        "warp": {"unstable": [], "overlapping": ["robots[1].pose"], "passing through": []},
    }
    assert refused == expected[name]
    # runner.preflight is the backend's own, then the estimate's refusal (none here)
    assert runner.preflight(unstable, name) == module.preflight(unstable)
    assert runner.preflight(overlapping, name) == module.preflight(overlapping)


MEMBERS = ("NAME", "MUJOCO_CARS", "PACKAGES", "COST", "check", "preflight", "batch_key", "simulate",
           "simulate_batch")  # fmt: skip


def test_the_contract_is_these_members():
    protocol = {n for n in vars(backends.Backend) if not n.startswith("_")} | set(
        backends.Backend.__annotations__
    )
    assert protocol == set(MEMBERS)


@pytest.mark.parametrize("missing", MEMBERS)
def test_a_module_missing_a_member_is_not_a_backend(missing):
    fake = types.ModuleType("carform_mj.backends.fake")
    for member in MEMBERS:
        setattr(fake, member, print)
    assert isinstance(fake, backends.Backend)
    delattr(fake, missing)
    assert not isinstance(fake, backends.Backend)


def test_a_new_backend_is_its_module_and_its_name_in_the_registry(monkeypatch):
    fake = types.ModuleType("carform_mj.backends.fake")
    fake.NAME = "fake"
    fake.check = lambda scenario, prefix="": None
    fake.batch_key = lambda scenario: ("fake", scenario.num_robots)
    fake.preflight = lambda scenario: [f"control.k: {scenario.control.k:g} is too much for fake; lower it"]
    fake.MUJOCO_CARS = False
    fake.PACKAGES = ()
    fake.COST = estimates.Cost("fake", "physics.control_dt", 1.0, edges=False, sample_bytes=8, batch_bytes=8)
    fake.simulate = fake.simulate_batch = None
    monkeypatch.setitem(sys.modules, "carform_mj.backends.fake", fake)
    sc = scenario.load("paper_marching")
    with pytest.raises(ValueError, match=r"^backend: 'fake' is not available; use one of \('kinematic', "):
        backends.get("fake")
    monkeypatch.setattr(backends, "BACKENDS", (*backends.BACKENDS, "fake"))
    assert backends.get("fake") is fake
    assert backends.batch_key(sc, "fake") == ("fake", 3)
    assert "mujoco" not in runner.versions("fake")
    # its own cost model: a second per robot and control period, so 250 s of 3 robots is too long
    est = estimates.estimate(sc, fake.COST)
    assert est.seconds >= 3 * sc.duration / sc.physics.control_dt and est.what.endswith(", fake)")
    own, too_long = runner.preflight(sc, "fake")
    assert own == "control.k: 5 is too much for fake; lower it"
    assert too_long.startswith("duration: 250 s of 3 robots (25,001 samples, fake) needs about")


# Where code outside the backends may still say a backend's name: the command line's own choices
# (a physics run records a video by default; compare's and check's two runs and their folders).
NAMES_ALLOWED_IN = {"carform_mj/cli.py"}


def test_no_module_outside_the_backends_branches_on_a_backend_name():
    # A backend's properties are its contract's members (MUJOCO_CARS, COST, preflight, check):
    # `backend == "physics"` elsewhere would need an edit there for every new backend.
    def named(node: ast.AST) -> bool:
        if isinstance(node, ast.Constant):
            return node.value in backends.BACKENDS
        return isinstance(node, ast.Tuple | ast.List | ast.Set) and any(named(e) for e in node.elts)

    root = Path(backends.__file__).parents[2]
    found = []
    for path in sorted((root / "carform_mj").rglob("*.py")):
        where = path.relative_to(root).as_posix()
        if where.startswith("carform_mj/backends/") or where in NAMES_ALLOWED_IN:
            continue
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            if isinstance(node, ast.Compare) and any(named(x) for x in [node.left, *node.comparators]):
                text = ast.unparse(node)
                if "backend" in text:  # not e.g. the metrics' "physics" section
                    found.append(f"{where}:{node.lineno}: {text}")
    assert not found, found


def test_the_registry_names_no_backend_outside_its_table():
    tree = ast.parse(Path(backends.__file__).read_text(encoding="utf-8"))
    table = next(n for n in tree.body if isinstance(n, ast.Assign) and n.targets[0].id == "BACKENDS")
    named = [n for n in ast.walk(tree) if isinstance(n, ast.Constant) and n.value in backends.BACKENDS]
    assert named and all(any(n is m for m in ast.walk(table)) for n in named)
