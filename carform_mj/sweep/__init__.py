"""Parameter sweeps: many rollouts of one base scenario, one row of metrics each (``docs/sweeps.md``).

A sweep spec (TOML) names a base scenario, the axes to vary (dotted key paths into the scenario
table, ``robots[2].pose[3]``, ``trajectory.omega``, ...), how to combine them (a full ``grid``, or
``random`` / ``lhs`` samples over ranges), optional random perturbations of the initial poses and
the backend. :func:`run` executes it on any :class:`concurrent.futures.Executor`:

* ``workers=0``: in this process (debugging, tests);
* ``workers=N``: a spawn-safe :class:`~concurrent.futures.ProcessPoolExecutor` (the default, one
  process per core);
* ``scheduler="tcp://HOST:PORT"``: a Dask cluster through ``distributed.Client(...).get_executor()``;
* ``executor=...``: any executor you already hold.

Work is sent in chunks. A chunk holds rollouts that share graph topology, mode, leader and time
grid (physics: also the robot count and vehicle model) and runs as ONE batched call with
per-entry controllers, trajectories, initial states and, in physics, models: the backend's
``simulate_batch`` (:func:`carform_mj.backends.kinematic.simulate_batch`, the kernel over all
entries; :func:`carform_mj.backends.physics.simulate_batch`, on ``mujoco.batch.Batch``). The
results equal single rollouts bit for bit (tested), so neither the chunking nor the worker count
changes a number.

Reproducibility: rollout ``i`` gets the seed ``SeedSequence(seed).spawn(n)[i]`` (derived from the
root seed and the index alone, :func:`rollout_seed`), which is stored in its row, written into
its scenario's ``seed`` and draws its pose perturbation; :func:`replay` rebuilds the exact
scenario of any row.

Outputs (``OUT/``, default ``renders/sweeps/NAME/``), each written atomically:

* ``sweep.json``: the spec, its hash, the resolved base scenario, provenance and a summary;
* ``parts/part-IIIIIIII.jsonl``: the rows of one finished chunk, written as soon as it completes.
  Running the same spec into the same folder again skips every rollout already in a part (the
  spec hash must match), so an interrupted sweep loses nothing computed;
* ``results.csv`` (always) and ``results.parquet`` (if ``pyarrow`` is installed): the merged table,
  one row per rollout, sorted by index;
* ``NAME_convergence_map.png`` (2-axis grids), ``NAME_convergence.png`` (1 axis) or
  ``NAME_samples.png`` (random/lhs): convergence figures;
* ``carform-manifest.json``: what the sweep wrote there (:data:`carform_mj.io.MANIFEST`).

The folder must be new, empty or a sweep's (:func:`check_out`): a folder of someone else is
refused before anything runs (``--force`` writes beside its files), a run's folder always; a sweep
removes nothing but its own dead temporary files and never overwrites a file it did not write.

The package, each module importing only those before it: :mod:`~carform_mj.sweep.keys` (key
paths into a scenario table), :mod:`~carform_mj.sweep.design` (axes, grid and sampled designs,
rollout seeds), :mod:`~carform_mj.sweep.spec` (the spec and its loading),
:mod:`~carform_mj.sweep.plan` (chunk planning), :mod:`~carform_mj.sweep.figures`,
:mod:`~carform_mj.sweep.executors` (in-process, process-pool and Dask executors) and
:mod:`~carform_mj.sweep.execute` (running chunks, part files, the results table); their public
names are all here. The command line
(``carform sweep``, or ``python -m carform_mj.sweep``) is in :mod:`carform_mj.cli`.
"""

from carform_mj.sweep.design import Axis, grid_params, rollout_seed, sample_design
from carform_mj.sweep.execute import (
    MANIFEST,
    PARTS,
    RESULT_COLUMNS,
    SweepResult,
    check_out,
    columns,
    default_out_dir,
    legacy_outputs,
    read_parts,
    result_row,
    run,
    run_chunk,
    summarize,
    sweep_outputs,
    write_table,
)
from carform_mj.sweep.executors import InlineExecutor, dask_executor, process_executor
from carform_mj.sweep.figures import write_figures
from carform_mj.sweep.keys import KeyPath
from carform_mj.sweep.plan import RolloutItem, plan_chunks
from carform_mj.sweep.spec import (
    AXIS_KEYS,
    DEFAULT_SETTLE,
    DERIVED_KEYS,
    MAX_ROLLOUTS,
    MODES,
    PERTURB_KEYS,
    SPACINGS,
    SPEC_KEYS,
    Recipe,
    SweepSpec,
    apply_derived,
    apply_settings,
    check_key,
    from_table,
    load_spec,
    replay,
)

__all__ = [
    "AXIS_KEYS",
    "DEFAULT_SETTLE",
    "DERIVED_KEYS",
    "MANIFEST",
    "MAX_ROLLOUTS",
    "MODES",
    "PARTS",
    "PERTURB_KEYS",
    "RESULT_COLUMNS",
    "SPACINGS",
    "SPEC_KEYS",
    "Axis",
    "InlineExecutor",
    "KeyPath",
    "Recipe",
    "RolloutItem",
    "SweepResult",
    "SweepSpec",
    "apply_derived",
    "apply_settings",
    "check_key",
    "check_out",
    "columns",
    "dask_executor",
    "default_out_dir",
    "from_table",
    "grid_params",
    "legacy_outputs",
    "load_spec",
    "plan_chunks",
    "process_executor",
    "read_parts",
    "replay",
    "result_row",
    "rollout_seed",
    "run",
    "run_chunk",
    "sample_design",
    "summarize",
    "sweep_outputs",
    "write_figures",
    "write_table",
]
