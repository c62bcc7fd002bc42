"""Warp backend: the physics backend's MuJoCo cars, every rollout of a batch a world of one MuJoCo Warp model.

The same scenario, world and law as :mod:`carform_mj.backends.physics`, stepped by MuJoCo Warp
(``mujoco-warp``, float32) on warp's CUDA device where there is one, else on its CPU device (slow:
for tests and development). The control period, the slip tyre and the recording are device kernels
(:mod:`carform_mj.mjwarp`), so a batch runs with no host round trip per control period: what differs
between its scenarios (start poses, steering limit, gains, geometry, friction, trajectory) are
per-world fields of one model and per-world parameters of the kernels. Results agree with the C
backend's in distribution, not bit for bit (float32; docs/physics.md, "MuJoCo Warp").

A non-ideal ``[network]`` runs its channel on the device, its random draws those of the C backend
(:mod:`carform_mj.mjwarp.network`). What it does not run (:func:`check`): the open loop, whose
kernels are not ported; that runs on ``physics``. It needs the ``warp`` extra
(``pip install 'carform-mj[warp]'``).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

from carform_mj import estimates
from carform_mj.backends import physics
from carform_mj.mjwarp import require
from carform_mj.rollout import Rollout
from carform_mj.scenario import Scenario

NAME = "warp"
MUJOCO_CARS = True  # MuJoCo's cars, stepped by MuJoCo Warp
PACKAGES = ("mujoco", "mujoco-warp", "warp-lang")  # compiled by MuJoCo, stepped by MuJoCo Warp
COST = estimates.Cost(NAME, "physics.timestep", 2.9e-3, edges=False, sample_bytes=640,
                      batch_bytes=(6 * 4 + 40) * 8)  # fmt: skip
"""One world's step per robot on warp's CPU device, where a step costs about the same for one world
as for a few (measured: docs/notes/2026-12-24-warp-backend.md; unmeasured on a GPU), and the physics
backend's memory per robot and sample (the same recorder)."""


def check(scenario: Scenario, prefix: str = "") -> None:
    """What this backend cannot run, as a ``ValueError`` that starts with ``prefix`` and the key.

    Raises:
        ValueError: without MuJoCo Warp installed (naming the extra); for what the physics backend
            cannot run (:func:`carform_mj.backends.physics.check`); for ``mode = "open_loop"``,
            whose kernels the Warp backend has not.
    """
    require(prefix)
    physics.check(scenario, prefix)
    unsupported = (("control.mode", scenario.control.open_loop, "the open loop"),)
    for key, refused, what in unsupported:
        if refused:
            raise ValueError(f"{prefix}{key}: the warp backend does not run {what} yet; "
                             "run this scenario on backend 'physics'")  # fmt: skip


def preflight(scenario: Scenario) -> list[str]:
    """The physics backend's: robots whose chassis overlap at t = 0."""
    return physics.preflight(scenario)


def batch_key(scenario: Scenario) -> tuple[Any, ...]:
    """The physics backend's (:func:`carform_mj.backends.physics.batch_key`): one law, one layout,
    one schedule and one tyre per batch."""
    return physics.batch_key(scenario)


def simulate(scenario: Scenario, *, progress: Callable[[float], None] | None = None) -> Rollout:
    """Roll the scenario out in one MuJoCo Warp world: the physics backend's rollout contract and
    extras (:func:`carform_mj.backends.physics.simulate`), without ``wheel_normal_force``.

    Raises:
        PhysicsError: where the world diverged, left the bounded world or overflowed MuJoCo Warp's
            buffers, with the samples recorded so far.
        ValueError: for a scenario the warp backend cannot run (:func:`check`).
    """
    out = simulate_batch([scenario], progress=progress)[0]
    if isinstance(out, physics.PhysicsError):
        raise out
    return out


def simulate_batch(
    scenarios: Sequence[Scenario],
    *,
    nthread: int | None = None,
    progress: Callable[[float], None] | None = None,
) -> list[Rollout | physics.PhysicsError]:
    """Roll many scenarios out as the worlds of one MuJoCo Warp model, on warp's current device (the
    first CUDA GPU if there is one, else the CPU; ``wp.ScopedDevice`` or ``wp.set_device`` choose
    another).

    The batch's scenarios are those of one :func:`batch_key`; each world's model is its C model
    (:func:`carform_mj.backends.physics.batch_models`: the compile of its layout, with its own start
    fields), so anything the physics backend varies within a batch varies here per world, but for a
    model field that MuJoCo Warp cannot batch (refused, naming it). Each entry is bitwise repeatable
    on one device, and agrees with its physics rollout to float32's precision over seconds and in
    distribution over a run.

    Args:
        scenarios: the B scenarios (B worlds).
        nthread: ignored (the device's parallelism is its own); for the backend contract.
        progress: called with the simulated time reached, every ~500 samples.

    Returns:
        One entry per scenario: its :class:`~carform_mj.rollout.Rollout`, or the
        :class:`~carform_mj.backends.physics.PhysicsError` that stopped its world.

    Raises:
        ValueError: for scenarios that cannot share a batch or that this backend cannot run.
    """
    del nthread
    scenarios = list(scenarios)
    for i, sc in enumerate(scenarios):
        check(sc, f"scenarios[{i}].")
    per_sim, starts = physics.batch_models(scenarios)
    first = per_sim[0]
    if any(m.nq != first.nq or m.nu != first.nu or m.ngeom != first.ngeom for m in per_sim):
        raise ValueError("scenarios: a warp batch has one world layout (robot count and vehicle model)")
    models = [physics.with_fields(m, fields) for m, fields in zip(per_sim, starts, strict=True)]

    from carform_mj import mjwarp
    from carform_mj.mjwarp import loop

    mjwarp.quiet()
    return loop.run(models, scenarios, progress)
