"""One MuJoCo Warp model for a batch of C models of one layout, and its data.

The physics backend compiles each world layout once and gives every simulation its own start poses
and, where the scenarios differ (steering limit, geometry, gains, friction), its own model
(:func:`carform_mj.backends.physics.batch_models`). Here those C models become the ``nworld``
worlds of one :class:`mujoco_warp.Model`: every model array that differs between them is a batched
field (``put_model(..., batch_sizes=...)``) filled with each world's values, derived fields
(``mj_setConst``'s) included, so each world is its C model. A differing field that MuJoCo Warp cannot
batch is refused, naming it.

The contact and constraint buffers are sized from the C model (:func:`buffer_sizes`): MuJoCo Warp's
defaults (48 contacts, 64 rows per world) drop rows of the larger worlds, and a world that
overflows stops with an error (:mod:`.loop`) instead of losing contacts.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import mujoco
import numpy as np

from carform_mj import world

# The keyframe's fields are not model fields of MuJoCo Warp: each world's start state is written to
# its data instead (:func:`start_state`).
_PER_WORLD_STATE = {"key_qpos", "key_ctrl", "key_qvel", "key_act", "key_time", "key_mpos", "key_mquat",
                    "key_plastic"}  # fmt: skip


def device_fields() -> tuple[frozenset[str], frozenset[str]]:
    """``(fields, batched)``: the :class:`mujoco_warp.Model` array fields, and those of them that can
    carry one value per world."""
    from mujoco_warp._src import types, warp_util

    arrays = [f for f in dataclasses.fields(types.Model) if warp_util.is_array_spec(f.type)]
    batched = [f.name for f in arrays if getattr(f.type, "shape", ())[:1] == ("*",)]
    return frozenset(f.name for f in arrays), frozenset(batched)


def differing_fields(models: Sequence[mujoco.MjModel]) -> list[str]:
    """The names of the model arrays whose values are not the same in every model (one layout)."""
    first = models[0]
    names = [n for n in dir(first) if not n.startswith("_") and isinstance(getattr(first, n), np.ndarray)]
    distinct = list({id(m): m for m in models}.values())
    out = []
    for name in names:
        if name in _PER_WORLD_STATE:
            continue
        ref = getattr(first, name)
        if any(not np.array_equal(getattr(m, name), ref) for m in distinct[1:]):
            out.append(name)
    return out


def buffer_sizes(model: mujoco.MjModel, num_robots: int,
                 data: mujoco.MjData | None = None) -> tuple[int, int]:  # fmt: skip
    """``(nconmax, njmax)``: contacts and constraint rows per world.

    The contacts of a state with every car on its wheels (``data`` after ``mj_forward``; ``None``:
    the ``home`` keyframe's) twice over, plus 16 per robot for car–car contacts (a box–box pair has
    up to 8 contact points, and a crashed car rarely touches more than two others at once); three
    rows per contact (the elliptic cone of a condim-3 chassis contact) plus one per joint for the
    limits.
    """
    if data is None:
        data = mujoco.MjData(model)
        mujoco.mj_resetDataKeyframe(model, data, model.key(world.HOME_KEY).id)
        mujoco.mj_forward(model, data)
    nconmax = max(2 * int(data.ncon), 8) + 16 * num_robots
    return nconmax, 3 * nconmax + int(model.njnt)


def put_models(models: Sequence[mujoco.MjModel], *, deterministic: bool = True):
    """The :class:`mujoco_warp.Model` of ``models`` (C models of one layout), one world each.

    With ``deterministic`` MuJoCo Warp orders its contacts and constraint rows canonically and sums
    its atomic reductions in a fixed order (``opt.deterministic``, every ``DeterminismType``): on a
    GPU, where threads race, the same batch then gives the same rollouts bit for bit, as the C
    backends do. ``False`` trades that for speed (a benchmark's comparison).

    Raises:
        ValueError: where the models differ in a field MuJoCo Warp cannot batch, naming it.
    """
    import mujoco_warp as mjw

    first = models[0]
    nworld = len(models)
    on_device, allowed = device_fields()
    # A C field that MuJoCo Warp has no copy of (dof_M0, the statistics) is read by none of its steps.
    fields = [name for name in differing_fields(models) if name in on_device]
    for name in fields:
        if name not in allowed:
            raise ValueError(f"scenarios: the worlds differ in the model field {name!r}, which MuJoCo Warp "
                             "cannot vary per world; run these scenarios in separate batches, or on backend "
                             "'physics'")  # fmt: skip
    m = mjw.put_model(first, batch_sizes={name: nworld for name in fields})
    for name in fields:
        getattr(m, name).assign(np.stack([getattr(mi, name) for mi in models]))
    # The loop reports overflows itself, once per world (loop.WorldChecks).
    m.opt.warn_overflow = 0
    m.opt.deterministic = bool(deterministic)
    return m


def start_state(models: Sequence[mujoco.MjModel]) -> tuple[np.ndarray, np.ndarray]:
    """Each world's ``home`` keyframe: ``qpos`` ``(W, nq)`` and ``ctrl`` ``(W, nu)``."""
    key = [m.key(world.HOME_KEY) for m in models]
    return np.stack([k.qpos for k in key]), np.stack([k.ctrl for k in key])
