"""Sweeps: spec validation, seeds and replay, batched == single rollouts, resuming, executors, figures."""

from __future__ import annotations

import concurrent.futures as cf
import copy
import csv
import json
import re
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from numpy.testing import assert_allclose, assert_array_equal

from carform_mj import backends, carmodel, runner, scenario, sweep
from carform_mj.backends import kinematic
from carform_mj.resources import SWEEPS_DIR
from carform_mj.rollout import reference

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
BASE = "paper_marching_saturated"


def small(**extra: Any) -> dict[str, Any]:
    """A 6-rollout kinematic sweep of 2 s rollouts around the paper's Sim 2."""
    table: dict[str, Any] = {
        "name": "small",
        "base": BASE,
        "duration": 2.0,
        "settle": 0.5,
        "seed": 7,
        "axes": [
            {"key": "control.k", "values": [2.0, 5.0]},
            {"key": "vehicle.steer_limit", "range": [0.3, 0.6], "samples": 3},
        ],
    }
    table.update(extra)
    return table


def strip(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Rows without the wall time (the only column that differs between two runs)."""
    return [{k: v for k, v in r.items() if k != "wall_time_s"} for r in rows]


def spec_error(table: dict[str, Any], *parts: str) -> str:
    """``load_spec(table)`` raises a one-line ValueError starting with parts[0], containing the rest."""
    with pytest.raises(ValueError, match="^" + re.escape(parts[0])) as info:
        sweep.load_spec(table)
    message = str(info.value)
    for part in parts[1:]:
        assert part in message, f"{part!r} not in {message!r}"
    assert "\n" not in message
    return message


@pytest.fixture(scope="module")
def clean(tmp_path_factory: pytest.TempPathFactory) -> sweep.SweepResult:
    """The small sweep run in this process, once: the reference for every other execution."""
    return sweep.run(small(), out_dir=tmp_path_factory.mktemp("clean"), workers=0, plots=False)


# -- spec validation --------------------------------------------------------------------------------


def test_spec_parses_grid_values_and_order():
    spec = sweep.load_spec(small())
    assert len(spec) == 6 and spec.num_points == 6 and spec.backend == "kinematic"
    assert spec.axes[1].values == (0.3, 0.45, 0.6)  # linear samples, rounded to 12 digits
    # the first axis varies slowest
    assert [spec.params(i) for i in range(6)] == [
        [2.0, 0.3],
        [2.0, 0.45],
        [2.0, 0.6],
        [5.0, 0.3],
        [5.0, 0.45],
        [5.0, 0.6],
    ]
    assert spec.operating_point() == [5.0, pytest.approx(np.pi / 8)]
    log = sweep.load_spec(
        small(axes=[{"key": "trajectory.omega", "range": [0.01, 1.0], "samples": 3, "spacing": "log"}])
    )
    assert log.axes[0].values == (0.01, 0.1, 1.0)


@pytest.mark.parametrize(
    ("change", "parts"),
    [
        ({"axis": []}, ("axis: unknown key", "did you mean 'axes'")),
        ({"mode": "sobol"}, ("mode: 'sobol' is not known",)),
        ({"backend": "mjx"}, ("backend: 'mjx' is not known",)),
        ({"axes": []}, ("axes: missing",)),
        (
            {"axes": [{"key": "control.k", "value": [1.0]}]},
            ("axes[1].value: unknown key", "did you mean 'values'"),
        ),
        (
            {"axes": [{"key": "physics.frction", "values": [1.0]}]},
            ("axes[1].key: 'physics.frction': 'frction' does not exist in physics", "friction"),
        ),
        (
            {"axes": [{"key": "robots[4].pose[1]", "values": [1.0]}]},
            ("axes[1].key: 'robots[4].pose[1]': robots[4] does not exist: robots has 3 entries", "1-based"),
        ),
        (
            {"axes": [{"key": "robots[1].pose[5]", "values": [1.0]}]},
            (
                "axes[1].key: 'robots[1].pose[5]': robots[1].pose[5] does not exist",
                "robots[1].pose has 4 entries",
            ),
        ),
        (
            {"axes": [{"key": "robots[0].pose", "values": [1.0]}]},
            ("axes[1].key: 'robots[0].pose': [0]", "1-based"),
        ),
        (
            {"axes": [{"key": "vehicle.l3.x", "values": [1.0]}]},
            ("axes[1].key: 'vehicle.l3.x': 'vehicle.l3' is a number, not a table",),
        ),
        (
            {"axes": [{"key": "trajectory.omga", "values": [1.0]}]},
            ("axes[1].key: 'trajectory.omga': 'omga' does not exist in trajectory", "omega"),
        ),
        (
            {"axes": [{"key": "vehicle..l3", "values": [1.0]}]},
            ("axes[1].key: 'vehicle..l3': cannot read ''",),
        ),
        (
            {"axes": [{"key": "initial.yaw", "values": [1.0]}]},
            ("axes[1].key: 'initial.yaw' is not known", "initial.heading_offset"),
        ),
        (
            {"axes": [{"key": "control.k", "values": [1.0]}, {"key": "control.k", "values": [2.0]}]},
            ("axes[2].key: 'control.k' is already an axis",),
        ),
        ({"axes": [{"key": "control.k"}]}, ("axes[1]: give exactly one of 'values'",)),
        ({"axes": [{"key": "control.k", "values": []}]}, ("axes[1].values: expected a non-empty list",)),
        (
            {"axes": [{"key": "control.k", "range": [5.0, 1.0], "samples": 3}]},
            ("axes[1].range: must be [low, high] with low < high",),
        ),
        (
            {"axes": [{"key": "control.k", "range": [0.0, 1.0], "samples": 3, "spacing": "log"}]},
            ("axes[1].range: log spacing needs low > 0",),
        ),
        ({"axes": [{"key": "control.k", "range": [1.0, 2.0]}]}, ("axes[1].samples: missing",)),
        (
            {"axes": [{"key": "control.k", "values": [1.0], "samples": 2}]},
            ("axes[1].samples: only used with 'range'",),
        ),
        (
            {"axes": [{"key": "control.k", "range": [1.0, 2.0], "samples": 2}], "mode": "lhs", "count": 4},
            ("axes[1].samples: only used in mode = 'grid'",),
        ),
        ({"mode": "lhs"}, ("count: missing",)),
        ({"count": 3}, ("count: only used in mode = 'random' or 'lhs'",)),
        ({"settle": 5.0}, ("settle: 5.0 s must be shorter than the duration",)),
        ({"perturb": {"pose_sigma": [0.1, 0.1]}}, ("perturb.pose_sigma: expected an array of shape (3)",)),
        (
            {"perturb": {"pose_sigma": [0.1, -0.1, 0.0]}},
            ("perturb.pose_sigma: standard deviations must be >= 0",),
        ),
        ({"perturb": {"sigma": 1.0}}, ("perturb.sigma: unknown key",)),
        ({"base": "nope"}, ("base: scenario: 'nope' is neither",)),
        (
            {"base_overrides": {"vehicle": {"l3": -1.0}}},
            ("base: the base scenario", "vehicle.l3: must be > 0"),
        ),
        (
            {"base_overrides": {"physics": {"frction": 1.0}}},
            ("base_overrides.physics.frction: 'physics.frction': 'frction' does not exist in physics",),
        ),
        (
            {"base_remove": ["vehicle.max_speed"]},
            ("base_remove[1]: 'vehicle.max_speed' is not set in the base",),
        ),
        ({"base_overrides": {"duration": 3.0}}, ("duration: given twice",)),
    ],
)
def test_spec_errors_name_the_key_and_the_missing_part(change, parts):
    spec_error(small(**change), *parts)


def test_values_failing_the_scenario_validation_name_the_rollout(tmp_path):
    table = small(axes=[{"key": "vehicle.steer_limit", "values": [0.3, 1.6]}])
    with pytest.raises(
        ValueError, match=r"^rollout 1 \(vehicle.steer_limit = 1.6\): vehicle.steer_limit: must be below"
    ):
        sweep.run(table, out_dir=tmp_path, workers=0)
    assert not list((tmp_path / "parts").glob("*"))  # every rollout is validated before any work
    with pytest.raises(ValueError, match=r"^rollout 1 \("):
        sweep.replay(table, 1)
    with pytest.raises(ValueError, match=r"^index: 2 is not a rollout"):
        sweep.replay(table, 2)


def test_missing_schema_keys_are_created_and_wildcards_set_every_robot():
    table = small(
        axes=[
            {"key": "physics.friction", "values": [0.5]},
            {"key": "robots[*].max_speed", "values": [4.0]},
            {"key": "robots[2].pose[3]", "values": [0.25]},
        ]
    )
    sc = sweep.replay(table, 0)
    assert sc.physics.friction == 0.5
    assert [v.max_speed for v in sc.vehicles] == [4.0, 4.0, 4.0]
    assert sc.poses[1, 2] == 0.25 and sc.poses[0, 2] == pytest.approx(np.pi / 10)
    circle = small(
        base_remove=["trajectory"],
        base_overrides={"trajectory": {"type": "circle", "radius": 20.0, "omega": 0.05}},
        axes=[{"key": "trajectory.radius", "values": [10.0, 25.0]}],
    )
    assert sweep.replay(circle, 1).trajectory.position(0.0).tolist() == [25.0, 0.0]


# -- seeds, perturbations, replay ---------------------------------------------------------------------


def test_seeds_are_spawned_from_the_root_by_index_and_stored(clean):
    n = len(clean.rows)
    children = np.random.SeedSequence(7).spawn(n)
    expected = [int(c.generate_state(1, dtype=np.uint64)[0] >> np.uint64(1)) for c in children]
    assert [r["seed"] for r in clean.rows] == expected == [sweep.rollout_seed(7, i) for i in range(n)]
    assert len(set(expected)) == n
    assert sweep.replay(small(), 4).seed == expected[4]  # the scenario carries its rollout's seed


def test_pose_perturbation_is_drawn_from_each_rollouts_own_seed():
    table = small(perturb={"pose_sigma": [0.5, 0.5, 0.1]}, repeats=2)
    spec = sweep.load_spec(table)
    assert len(spec) == 12 and spec.point_of(5) == (2, 1)
    base = scenario.load(BASE).poses
    a, b = sweep.replay(spec, 3), sweep.replay(table, 3)
    assert_array_equal(a.poses, b.poses)
    rng = np.random.default_rng(spec.seed_of(3))
    assert_array_equal(a.poses[:, :3], base[:, :3] + rng.standard_normal((3, 3)) * [0.5, 0.5, 0.1])
    assert_array_equal(a.poses[:, 3], base[:, 3])
    assert not np.array_equal(sweep.replay(spec, 2).poses, a.poses)  # same point, other repeat


def test_initial_heading_offset_and_distance_scale():
    def error0(sc: scenario.Scenario) -> np.ndarray:
        alpha = carmodel.alpha(sc.poses[None], sc.vehicle_array("l3"), sc.vehicle_array("e"))
        return (alpha - reference(sc, np.zeros(1), alpha)[1])[0]

    table = small(
        axes=[
            {"key": "initial.heading_offset", "values": [0.0, 0.5]},
            {"key": "initial.distance_scale", "values": [1.0, 0.0, 2.0]},
        ]
    )
    base = scenario.load(BASE)
    same, on_slot, turned_double = (sweep.replay(table, i) for i in (0, 1, 5))
    assert_array_equal(same.poses, base.poses)
    assert_allclose(error0(on_slot), 0.0, atol=1e-12)
    turned = base.replace(
        robots=[
            {**r, "pose": [*r["pose"][:2], r["pose"][2] + 0.5, r["pose"][3]]} for r in base.table["robots"]
        ]
    )
    assert_allclose(turned_double.poses[:, 2], base.poses[:, 2] + 0.5)
    assert_allclose(error0(turned_double), 2.0 * error0(turned), rtol=1e-12, atol=1e-12)


def test_replay_reproduces_a_row_exactly(clean):
    spec = clean.spec
    for i in (0, 4):
        sc = sweep.replay(spec, i)
        rollout = runner.simulate(sc, spec.backend)
        row = sweep.result_row(
            spec.recipe, i, spec.seed_of(i), spec.params(i), sc, rollout, wall_time=0.0, point=i, repeat=0
        )
        assert strip([row]) == strip([clean.rows[i]])
        batched = kinematic.simulate_batch([sweep.replay(spec, j) for j in range(len(spec))])[i]
        for name, value in rollout.arrays().items():
            assert_array_equal(batched.arrays()[name], value, err_msg=name)


# -- batching and executors ---------------------------------------------------------------------------


def test_batched_chunk_equals_single_rollouts_bitwise():
    table = small(
        axes=[
            {"key": "control.k", "values": [1.0, 5.0]},
            {"key": "trajectory.omega", "values": [0.02, 0.1]},
            {"key": "robots[1].pose[3]", "values": [0.0, 2.0]},
        ],
        perturb={"pose_sigma": [1.0, 1.0, 0.2]},
    )
    spec = sweep.load_spec(table)
    scenarios = [spec.scenario(i) for i in range(len(spec))]
    batch = kinematic.simulate_batch(scenarios)
    for sc, b in zip(scenarios, batch, strict=True):
        single = runner.simulate(sc, "kinematic")
        for name, value in single.arrays().items():
            assert_array_equal(b.arrays()[name], value, err_msg=name)
    assert not np.array_equal(batch[0].alpha, batch[1].alpha)


def test_different_topologies_run_in_separate_batches(tmp_path):
    table = small(
        base_remove=["formation.offsets"],
        base_overrides={"formation": {"shape": [[16.5, 0.0], [16.5, -11.0], [0.0, 0.0]]}},
        axes=[
            {"key": "formation.graph", "values": ["complete", "path", "star"]},
            {"key": "control.k", "values": [2.0, 5.0]},
        ],
    )
    spec = sweep.load_spec(table)
    chunks = sweep.plan_chunks(spec, range(len(spec)), slots=1, chunk_size=10)
    assert sorted(sorted(item[0] for item in c) for c in chunks) == [[0, 1], [2, 3], [4, 5]]
    result = sweep.run(spec, out_dir=tmp_path, workers=0, chunk_size=10)
    for i, row in enumerate(result.rows):
        sc = sweep.replay(spec, i)
        ref = sweep.result_row(
            spec.recipe, i, spec.seed_of(i), spec.params(i), sc, runner.simulate(sc), wall_time=0.0, point=i
        )
        assert strip([ref]) == strip([row])
    assert [r["formation.graph"] for r in result.rows] == ["complete"] * 2 + ["path"] * 2 + ["star"] * 2
    assert (tmp_path / "small_convergence_map.png").read_bytes().startswith(PNG_MAGIC)  # a categorical axis


@pytest.mark.parametrize(
    ("backend", "key", "values", "groups"),
    [
        ("actuated", "sim.dt", [1e-3, 5e-4], 2),  # the actuated step: one batch per grid
        ("actuated", "physics.timestep", [2e-3, 1e-3], 1),  # not the actuated model's
        ("physics", "physics.timestep", [2e-3, 1e-3], 2),
        ("physics", "sim.dt", [1e-3, 5e-4], 1),
        ("kinematic", "sim.dt", [1e-3, 5e-4], 2),
    ],
)
def test_chunks_share_their_backends_batch_key(backend, key, values, groups):
    spec = sweep.load_spec(small(backend=backend, axes=[{"key": key, "values": values}], duration=1.0))
    chunks = sweep.plan_chunks(spec, range(len(spec)), slots=1, chunk_size=10)
    assert len(chunks) == groups
    for chunk in chunks:
        keys = {backends.batch_key(spec.scenario(item[0]), backend) for item in chunk}
        assert len(keys) == 1


@pytest.mark.parametrize("workers", [1, 2])
def test_process_pool_gives_the_same_rows_as_in_process(clean, tmp_path, workers):
    result = sweep.run(small(), out_dir=tmp_path, workers=workers, chunk_size=2, plots=False)
    assert result.computed == 6
    assert strip(result.rows) == strip(clean.rows)
    assert len(list((tmp_path / "parts").glob("part-*.jsonl"))) == 3


def test_dask_local_cluster_gives_the_same_rows(clean, tmp_path):
    # CI installs the `cluster` extra (dask[distributed]), so this runs there.
    distributed = pytest.importorskip("distributed")
    with (
        distributed.LocalCluster(
            n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None, host="127.0.0.1"
        ) as cluster,
        distributed.Client(cluster) as client,
    ):
        result = sweep.run(
            small(),
            out_dir=tmp_path / "executor",
            executor=client.get_executor(pure=False),
            chunk_size=2,
            plots=False,
        )
        assert strip(result.rows) == strip(clean.rows)
        by_address = sweep.run(
            small(), out_dir=tmp_path / "address", scheduler=cluster.scheduler_address, plots=False
        )
        assert strip(by_address.rows) == strip(clean.rows)


def test_tiny_physics_sweep(tmp_path):
    table = {
        "name": "phys",
        "base": BASE,
        "backend": "physics",
        "duration": 1.0,
        "settle": 0.2,
        "axes": [{"key": "physics.friction", "values": [0.6, 1.0]}],
    }
    result = sweep.run(table, out_dir=tmp_path, workers=0, chunk_size=2)
    assert result.computed == 2
    for row in result.rows:
        assert row["completed"] and row["error"] is None and row["t_end"] == 1.0
        assert row["slip_rms"] is not None and row["slip_rms"] > 0 and row["slip_angle_rms_deg"] is not None
    assert result.rows[0]["final_error_max"] != result.rows[1]["final_error_max"]
    assert (tmp_path / "phys_convergence.png").read_bytes().startswith(PNG_MAGIC)
    # Both rollouts in one batched chunk, or each alone: the same numbers (physics.simulate_batch).
    alone = sweep.run(table, out_dir=tmp_path / "alone", workers=0, chunk_size=1)
    assert strip(alone.rows) == strip(result.rows)


def test_a_physics_rollout_mujoco_cannot_build_is_named_before_any_runs(tmp_path, monkeypatch):
    # The physics backend's check refuses a track MuJoCo's chassis is not modelled for; the sweep
    # names the rollout and its values, and the chunk stops before simulating its valid rollout.
    def never(*args: Any, **kw: Any) -> None:
        raise AssertionError("a chunk with a rollout physics cannot build was simulated")

    from carform_mj.backends import physics

    monkeypatch.setattr(physics, "simulate_batch", never)
    table = {"name": "narrow", "base": BASE, "backend": "physics", "duration": 1.0, "settle": 0.2,
             "axes": [{"key": "vehicle.l1", "values": [1.0, 0.3]}]}  # fmt: skip
    with pytest.raises(
        ValueError, match=r"^rollout 1 \(vehicle\.l1 = 0\.3\): robots\[1\]: .*l1.*must be >= 0\.5"
    ):
        sweep.run(table, out_dir=tmp_path, workers=0, chunk_size=2, plots=False)


class _Elsewhere(cf.Executor):
    """An executor the sweep does not know (not its InlineExecutor), running each call at once."""

    def submit(self, fn: Any, /, *args: Any, **kwargs: Any) -> cf.Future:
        return sweep.InlineExecutor().submit(fn, *args, **kwargs)


def test_chunks_run_on_one_thread_unless_they_run_alone_in_this_process(tmp_path, monkeypatch):
    threads: list[int | None] = []
    real = sweep.execute.run_chunk

    def counting(recipe: Any, items: Any, **kw: Any) -> Any:
        threads.append(kw.get("nthread"))
        return real(recipe, items, **kw)

    monkeypatch.setattr(sweep.execute, "run_chunk", counting)
    sweep.run(small(), out_dir=tmp_path / "inline", workers=0, chunk_size=3, plots=False)
    assert threads == [None, None]  # the backend's default: one chunk at a time, all its threads
    threads.clear()
    # any other executor may run chunks side by side: one thread each
    sweep.run(small(), out_dir=tmp_path / "elsewhere", executor=_Elsewhere(), chunk_size=3, plots=False)
    assert threads == [1, 1]


# -- outputs and resuming -----------------------------------------------------------------------------


def test_outputs_table_manifest_and_figure(clean, tmp_path):
    result = sweep.run(small(), out_dir=tmp_path, workers=0)
    with (tmp_path / "results.csv").open(newline="") as f:
        table = list(csv.DictReader(f))
    assert list(table[0]) == sweep.columns(result.spec) and len(table) == 6
    assert [int(r["index"]) for r in table] == list(range(6))
    for got, row in zip(table, clean.rows, strict=True):
        assert float(got["final_error_max"]) == row["final_error_max"]  # repr round-trips exactly
        assert got["converged"] in ("true", "false")
    manifest = json.loads((tmp_path / "sweep.json").read_text())
    assert manifest["status"] == "complete" and manifest["spec_hash"] == result.spec.hash
    assert manifest["summary"]["rollouts"] == 6
    assert (tmp_path / "small_convergence_map.png").read_bytes().startswith(PNG_MAGIC)
    pq = pytest.importorskip("pyarrow.parquet")
    assert pq.read_table(tmp_path / "results.parquet").num_rows == 6


def test_rerun_with_deleted_parts_computes_only_those(clean, tmp_path):
    first = sweep.run(small(), out_dir=tmp_path, workers=0, chunk_size=1, plots=False)
    assert first.computed == 6
    again = sweep.run(small(), out_dir=tmp_path, workers=0, plots=False)
    assert (again.computed, again.skipped) == (0, 6)
    for start in (1, 4):  # parts are named after their first rollout and a hash of their indices
        (part,) = (tmp_path / "parts").glob(f"part-{start:08d}-*.jsonl")
        part.unlink()
    resumed = sweep.run(small(), out_dir=tmp_path, workers=0, plots=False)
    assert (resumed.computed, resumed.skipped) == (2, 4)
    assert strip(resumed.rows) == strip(clean.rows)


def test_interrupted_sweep_resumes_without_recomputing(clean, tmp_path, monkeypatch):
    calls: list[list[int]] = []
    real = sweep.run_chunk

    def flaky(recipe, items):
        if len(calls) == 2:
            raise KeyboardInterrupt
        calls.append([item[0] for item in items])
        return real(recipe, items)

    monkeypatch.setattr(sweep.execute, "run_chunk", flaky)
    with pytest.raises(KeyboardInterrupt):
        sweep.run(small(), out_dir=tmp_path, workers=0, chunk_size=2, plots=False)
    assert sorted(p.name[:13] for p in (tmp_path / "parts").iterdir()) == ["part-00000000", "part-00000002"]
    assert json.loads((tmp_path / "sweep.json").read_text())["status"] == "running"

    calls.clear()
    monkeypatch.setattr(
        sweep.execute,
        "run_chunk",
        lambda recipe, items: calls.append([i[0] for i in items]) or real(recipe, items),
    )
    resumed = sweep.run(small(), out_dir=tmp_path, workers=0, plots=False)
    assert sorted(i for c in calls for i in c) == [4, 5]
    assert (resumed.computed, resumed.skipped) == (2, 4)
    assert strip(resumed.rows) == strip(clean.rows)
    assert (
        (tmp_path / "results.csv").read_text().splitlines()[0].startswith("index,point,repeat,seed,control.k")
    )


def test_a_failed_chunk_keeps_the_finished_ones(tmp_path, monkeypatch):
    real = sweep.run_chunk

    def failing(recipe, items):
        if items[0][0] == 2:
            raise RuntimeError("boom")
        return real(recipe, items)

    monkeypatch.setattr(sweep.execute, "run_chunk", failing)
    with pytest.raises(RuntimeError, match="boom"):
        sweep.run(small(), out_dir=tmp_path, workers=0, chunk_size=2, plots=False)
    assert [p.name[:14] for p in sorted((tmp_path / "parts").iterdir())] == ["part-00000000-"]


def test_another_spec_in_the_same_out_dir_is_refused(clean, tmp_path):
    sweep.run(small(), out_dir=tmp_path, workers=0, plots=False)
    other = small(seed=8)
    with pytest.raises(ValueError, match=r"^--out: .* holds the results of a different sweep \(spec hash"):
        sweep.run(other, out_dir=tmp_path, workers=0)
    assert sweep.load_spec(small(description="words only")).hash == clean.spec.hash
    (tmp_path / "sweep.json").unlink()
    with pytest.raises(ValueError, match=r"holds results but no sweep\.json"):
        sweep.run(small(), out_dir=tmp_path, workers=0)


# -- random / Latin hypercube, figures ------------------------------------------------------------------


def test_lhs_has_one_sample_per_stratum_and_is_reproducible(tmp_path):
    table = small(
        mode="lhs",
        count=8,
        axes=[
            {"key": "control.k", "range": [1.0, 9.0]},
            {"key": "trajectory.omega", "range": [0.01, 1.0], "spacing": "log"},
        ],
    )
    spec = sweep.load_spec(table)
    ks = np.array([spec.params(i)[0] for i in range(8)])
    omegas = np.array([spec.params(i)[1] for i in range(8)])
    assert sorted(np.floor(ks - 1.0).astype(int)) == list(range(8))
    assert sorted(np.floor(4 * np.log10(omegas / 0.01)).astype(int)) == list(range(8))
    assert sweep.load_spec(copy.deepcopy(table)).params(5) == spec.params(5)
    random = sweep.load_spec(small(mode="random", count=5, axes=[{"key": "control.k", "range": [1.0, 9.0]}]))
    assert all(1.0 <= random.params(i)[0] <= 9.0 for i in range(5))
    result = sweep.run(spec, out_dir=tmp_path, workers=0)
    assert [r["control.k"] for r in result.rows] == ks.tolist()
    assert (tmp_path / "small_samples.png").read_bytes().startswith(PNG_MAGIC)


def test_one_axis_line_figure(tmp_path):
    sweep.run(small(axes=[{"key": "control.k", "values": [2.0, 5.0]}]), out_dir=tmp_path, workers=0)
    assert (tmp_path / "small_convergence.png").read_bytes().startswith(PNG_MAGIC)


# -- command line ---------------------------------------------------------------------------------------


def tiny_spec_file(folder: Path) -> Path:
    """A two-rollout sweep spec on disk, for the command-line tests."""
    spec_file = folder / "tiny.toml"
    spec_file.write_text(
        'base = "paper_marching_saturated"\nduration = 1.0\nsettle = 0.1\n'
        '[[axes]]\nkey = "control.k"\nvalues = [3.0, 5.0]\n',
        encoding="utf-8",
    )
    return spec_file


def test_cli_entry_points(tmp_path, capsys):
    from carform_mj import cli

    spec_file = tiny_spec_file(tmp_path)
    assert cli.main(["sweep", str(spec_file), "--workers", "0", "--out", str(tmp_path / "out")]) == 0
    out = capsys.readouterr().out
    assert "tiny: 2 rollouts (2 computed, 0 already done)" in out
    assert (tmp_path / "out" / "results.csv").is_file()
    proc = subprocess.run(
        [sys.executable, "-m", "carform_mj.sweep", str(tmp_path / "missing.toml")],
        capture_output=True,
        text=True,
        check=False,
    )
    assert proc.returncode == 2
    assert proc.stderr.startswith("carform: error: spec: ") and "Traceback" not in proc.stderr


def test_shipped_sweep_specs_are_valid():
    for path in sorted(SWEEPS_DIR.glob("*.toml")):
        spec = sweep.load_spec(path)
        assert len(spec) >= 1
        spec.scenario(len(spec) - 1)
    assert {p.stem for p in SWEEPS_DIR.glob("*.toml")} >= {"basin_sim2", "basin_sim2_poses"}
    assert Path(SWEEPS_DIR / "basin_sim2.toml").is_file()


def test_carform_sweep_is_wired(tmp_path, capsys):
    from carform_mj import cli

    spec_file = tiny_spec_file(tmp_path)
    out = tmp_path / "out"
    assert (
        cli.main(["sweep", str(spec_file), "--workers", "0", "--out", str(out), "--no-plots", "--quiet"]) == 0
    )
    assert len((out / "results.csv").read_text(encoding="utf-8").splitlines()) == 3  # header + 2 rows
    assert cli.main(["sweep", str(tmp_path / "missing.toml")]) == 2
    assert capsys.readouterr().err.startswith("carform: error:")
