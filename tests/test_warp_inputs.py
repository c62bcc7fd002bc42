"""The environments' input layer as Warp kernels (:mod:`carform_mj.envs.warp_inputs`) against the numba
layer :meth:`carform_mj.envs.actuation.InputLayer.actuate` (:func:`carform_mj.kernels.env_actuate`),
on the InputLayers of real environments (built as the vector environment builds its own), at
random states near their reset states, several environments at once, on Warp's CPU device."""

from __future__ import annotations

import numpy as np
import pytest

from carform_mj import envs
from carform_mj.envs.actuation import InputLayer
from carform_mj.envs.defaults import default_scenario

wp = pytest.importorskip("warp")

from carform_mj.envs import warp_inputs as warp_inputs  # noqa: E402
from carform_mj.mjwarp import control  # noqa: E402  (imports warp: only where it is installed)

pytestmark = [pytest.mark.slow, pytest.mark.xdist_group("warp")]  # compiled once, on one xdist worker

NUM_ENVS = 4
INACTIVE = 2  # the environment being reset: nothing of it is written
STEPS = 3  # consecutive control steps: the anti-windup state and the previous targets carry over

# Tolerances. The kernel runs in float32 (unit roundoff 6e-8) on float32 inputs, the reference in
# float64 on the same inputs, so the difference is the kernel's own rounding over a few operations
# (the steering rate limit from the previous knuckle targets' β, the knuckles' and the no-slip
# rates' sin, cos and atan2, the drive's closure on the measured speed): a few roundoffs of each
# quantity's scale. Measured: ≤ 5.2e-7 of the scale (the Ackermann knuckles' steering targets; the
# wheel targets, ~45 rad/s, ≤ 1.7e-7). RTOL = 5e-6 of each quantity's scale leaves a factor 10 for
# another CPU's libm and is far below what a dropped term changes (the anti-windup term: up to
# dt·ks·0.2 rad = 0.03 rad of the state, 5e-2 of its scale; the drive lead: up to ~1 rad/s of a
# driven wheel's target, 2e-2).
RTOL = 5e-6


def _marching(**vehicle: object):
    """The default marching task's scenario (the saturation-aware law, the slip tyre), its vehicle
    changed by ``vehicle``."""
    sc = default_scenario("marching", None)
    return sc.replace(vehicle={**sc.table["vehicle"], **vehicle}) if vehicle else sc


def _contact(sc):
    return sc.replace(physics={"tyre": "contact"})


# name: (task, scenario or None, whether the drive leads, whether it closes on the measured speed)
CASES = {
    "paper law": ("formation", None, False, False),
    "saturation-aware law, slip tyre": ("marching", None, True, True),
    "saturation-aware law, contact tyre": ("marching", _contact(_marching()), True, False),
    "saturation-aware law, Ackermann, steering rate limit": (
        "marching",
        _marching(model="ackermann", max_steer_rate=1.0),
        True,
        True,
    ),
    "paper law, Ackermann, steering rate limit, contact tyre": (
        "marching",
        _contact(_marching(model="ackermann", max_steer_rate=2.0)).replace(
            control={**_marching().table["control"], "law": "paper"}
        ),
        False,
        False,
    ),
}


@pytest.fixture(scope="module", autouse=True)
def cpu():
    with wp.ScopedDevice("cpu"):
        yield


def layer_of(env, num_envs: int) -> InputLayer:
    """The input layer of ``num_envs`` environments of ``env``'s task, as
    :class:`carform_mj.envs.vector.CarformVectorEnv` builds it."""
    task = env.task
    return InputLayer(
        task.index,
        ks=task.scenario.control.ks,
        control_dt=task.control_timestep,
        v_max=task.input_bounds[0],
        u_max=task.input_bounds[1],
        num_envs=num_envs,
        drive_lead=task.scenario.control.law == "saturation_aware",
        drive_slip=task.scenario.physics.tyre == "slip",
    )


def f32(a: np.ndarray) -> np.ndarray:
    """``a`` rounded to float32, as float64: the kernels' inputs, for the reference too."""
    return np.asarray(a, dtype=np.float32).astype(np.float64)


def states(env, layer: InputLayer, rng: np.random.Generator) -> dict[str, np.ndarray]:
    """NUM_ENVS random states near ``env``'s reset state: the cars moved and turned (quaternions left
    unnormalized), steered up to 0.5 rad (beyond the limit), moving (qvel ~ 2), the previous servo
    targets perturbed; actions up to 1.5× the input bounds, anti-windup states up to 1.5× the steering
    limit, reference speed changes beyond the drive's traction limit. As float32 values."""
    data, ix = env.physics.data, env.task.index
    b, n = NUM_ENVS, ix.num_robots
    qpos = np.tile(data.qpos, (b, 1)) + rng.normal(0.0, 0.05, (b, data.qpos.size))
    qpos[:, ix.free_qpos[:, None] + np.arange(2)] += rng.normal(0.0, 1.0, (b, n, 2))
    qpos[:, ix.steer_qpos] = rng.uniform(-0.5, 0.5, (b, *ix.steer_qpos.shape))
    qvel = rng.normal(0.0, 2.0, (b, data.qvel.size))
    ctrl = np.tile(data.ctrl, (b, 1)) + rng.uniform(-0.4, 0.4, (b, data.ctrl.size))
    bounds = np.stack([layer.v_max, layer.u_max], axis=-1).ravel()
    actions = rng.uniform(-1.5, 1.5, (STEPS, b, 2 * n)) * bounds
    steer_state = rng.uniform(-1.5, 1.5, (b, n)) * layer.steer_limit
    ref_accel = rng.normal(0.0, 3.0, (STEPS, b))
    ref_accel[:, 1] = [10.0, -10.0, 10.0][:STEPS]  # beyond the drive's traction limit (2.4 - 4.3 m/s²)
    out = {"qpos": qpos, "qvel": qvel, "ctrl": ctrl, "actions": actions, "steer_state": steer_state,
           "ref_accel": ref_accel}  # fmt: skip
    return {k: f32(v) for k, v in out.items()}


def close(got: np.ndarray, want: np.ndarray, scale: float, where: str) -> float:
    """Assert ``got`` within RTOL·``scale`` of ``want``; returns the error relative to ``scale``."""
    error = float(np.abs(got - want).max()) / scale
    assert error <= RTOL, (where, error, got, want)
    return error


@pytest.mark.parametrize("case", CASES)
def test_the_input_kernel_is_the_numba_input_layer(case: str) -> None:
    task_name, sc, lead, slip = CASES[case]
    env = envs.load(task_name, random_state=0, **({} if sc is None else {"scenario": sc}))
    env.reset()
    layer = layer_of(env, NUM_ENVS)
    assert np.any(layer.lead > 0) == lead and layer._slip == slip
    ix = env.task.index
    n = ix.num_robots
    if "Ackermann" in case:
        assert ix.model == "ackermann" and np.isfinite(ix.max_steer_rate).all()
    s = states(env, layer, np.random.default_rng(5))
    active = np.ones(NUM_ENVS, dtype=np.bool_)
    active[INACTIVE] = False

    dev = warp_inputs.DeviceInputs(layer, NUM_ENVS)
    dev.steer_state.assign(s["steer_state"].astype(np.float32))
    d_active = control.int_array(active)
    d_ctrl, d_qpos, d_qvel = (control.float_array(s[k]) for k in ("ctrl", "qpos", "qvel"))
    layer.steer_state[:] = s["steer_state"]
    ref_ctrl = s["ctrl"].copy()

    steer = ix.steer_actuator.ravel()
    wheels = ix.wheel_actuator.ravel()
    scales = {
        "steering targets": float(ix.steer_limit.max()),
        "wheel targets": float(np.abs(ref_ctrl[:, wheels]).max()),
        "steer_state": float(np.abs(s["steer_state"]).max()),
        "applied v": float(layer.v_max.max()),
    }
    errors = dict.fromkeys(scales, 0.0)
    seen = {"clipped": 0, "windup": 0, "wheel limit": 0, "rate limit": 0, "traction limit": 0}
    for step in range(STEPS):
        actions, ref_accel = s["actions"][step], s["ref_accel"][step]
        before = layer.steer_state.copy()
        previous_target = layer.applied[..., 1].copy()
        dev.launch(d_active, control.float_array(actions), d_ctrl, d_qpos, d_qvel,
                   control.float_array(ref_accel))  # fmt: skip
        layer.actuate(active, actions, ref_ctrl, s["qpos"], ref_accel, s["qvel"])
        # copies: on the CPU device .numpy() is a view
        ctrl, state, applied = (
            d_ctrl.numpy().copy(),
            dev.steer_state.numpy().copy(),
            dev.applied.numpy().copy(),
        )
        where = f"{case}, step {step}"
        # the inactive environment: untouched
        assert np.array_equal(ctrl[INACTIVE], s["ctrl"][INACTIVE].astype(np.float32)), where
        assert np.array_equal(state[INACTIVE], s["steer_state"][INACTIVE].astype(np.float32)), where
        assert np.array_equal(applied[INACTIVE], np.zeros((n, 2))), where
        on = active
        scales["wheel targets"] = max(scales["wheel targets"], float(np.abs(ref_ctrl[:, wheels]).max()))
        for key, got, want in (
            ("steering targets", ctrl[on][:, steer], ref_ctrl[on][:, steer]),
            ("wheel targets", ctrl[on][:, wheels], ref_ctrl[on][:, wheels]),
            ("steer_state", state[on], layer.steer_state[on]),
            ("applied v", applied[on][..., 0], layer.applied[on][..., 0]),
            ("steering targets", applied[on][..., 1], layer.applied[on][..., 1]),
        ):
            errors[key] = max(errors[key], close(got, want, scales[key], f"{where}: {key}"))
        # the branches the states are to reach
        v = actions[:, 0::2]
        seen["clipped"] += int((np.abs(v[on]) > layer.v_max).sum())
        seen["windup"] += int((np.abs(before[on]) > layer.steer_limit).sum())
        clipped_v = np.clip(v, -layer.v_max, layer.v_max)
        seen["wheel limit"] += int((np.abs(layer.applied[on][..., 0]) < np.abs(clipped_v[on]) - 1e-9).sum())
        if step > 0:
            moved = np.abs(layer.applied[on][..., 1] - previous_target[on])
            seen["rate limit"] += int(np.isclose(moved, ix.max_steer_rate * layer.control_dt).sum())
        seen["traction limit"] += int((np.abs(ref_accel[on]) > ix.drive_accel.min()).sum())
    # the tricycle's v_max is the wheel-speed limit's (l3·v_max = r·max_wheel_speed): only the
    # Ackermann car's outer rear wheel, faster than its centre, reaches the limit
    limited = "Ackermann" in case
    assert seen["clipped"] > 0 and seen["windup"] > 0 and seen["traction limit"] > 0, seen
    assert (seen["wheel limit"] > 0) == limited and (seen["rate limit"] > 0) == limited, seen
    print(case, {k: f"{e:.2e}" for k, e in errors.items()}, seen)


def test_the_input_layer_needs_qvel_on_the_slip_tyre() -> None:
    env = envs.load("marching", random_state=0)
    env.reset()
    dev = warp_inputs.DeviceInputs(layer_of(env, 2), 2)
    assert dev.slip and dev.steer_state.shape == (2, 3) and dev.applied.shape == (2, 3, 2)
    qpos = control.float_array(np.tile(env.physics.data.qpos, (2, 1)))
    ctrl = control.float_array(np.zeros((2, env.physics.model.nu)))
    with pytest.raises(ValueError, match=r"^qvel: the drive closes on the measured speed"):
        dev.launch(control.int_array(np.ones(2)), control.float_array(np.zeros((2, 6))), ctrl, qpos)


def test_clip_raw_is_the_vector_envs_clip() -> None:
    # The raw action mode: each active environment's actions clipped to the actuators' ranges,
    # exactly (float32 bounds and actions); the inactive environment's ctrl untouched.
    env = envs.load("marching", random_state=0, action_mode="raw")
    env.reset()
    low, high = (f32(b) for b in env.task.raw_bounds)
    rng = np.random.default_rng(2)
    actions = f32(rng.uniform(-1.5, 1.5, (NUM_ENVS, low.size)) * np.maximum(np.abs(low), np.abs(high)))
    ctrl0 = f32(rng.normal(0.0, 1.0, actions.shape))
    active = np.ones(NUM_ENVS, dtype=np.bool_)
    active[INACTIVE] = False
    d_ctrl = control.float_array(ctrl0)
    wp.launch(warp_inputs.clip_raw, dim=actions.shape,
              inputs=[control.int_array(active), control.float_array(actions), control.float_array(low),
                      control.float_array(high), d_ctrl])  # fmt: skip
    want = ctrl0.copy()
    limited = np.minimum(np.maximum(actions, low), high)  # CarformVectorEnv.step's
    want[active] = limited[active]
    assert np.array_equal(d_ctrl.numpy(), want.astype(np.float32))
    assert ((actions < low) | (actions > high))[active].any()  # some were clipped
