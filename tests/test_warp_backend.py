"""The warp backend: its control kernels against the numba control step, a short batch against the C
physics backend, what it refuses, and its stopped worlds. On warp's CPU device (no GPU needed)."""

from __future__ import annotations

import numpy as np
import pytest

from carform_mj import backends, mjwarp, scenario, sweep, world
from carform_mj.backends import physics
from carform_mj.mujoco_car import physical_controller

wp = pytest.importorskip("warp")
pytest.importorskip("mujoco_warp")
# The first run compiles MuJoCo Warp's kernels (a minute, cached afterwards): slow, and on one xdist
# worker (./dev.sh test distributes by group), so that they are compiled once.
pytestmark = [pytest.mark.slow, pytest.mark.xdist_group("warp")]

from carform_mj.backends import warp as warp_backend  # noqa: E402  (needs warp)
from carform_mj.mjwarp import control, loop, worlds  # noqa: E402

SIM2 = "paper_marching_saturated"


@pytest.fixture(autouse=True)
def _cpu_device():
    """Every test on warp's CPU device, where a run is repeatable bit for bit, GPU or not."""
    with wp.ScopedDevice("cpu"):
        yield


def _variant(name: str, *, vehicle: dict | None = None, control_: dict | None = None,
             shift: float = 0.0, **top: object) -> scenario.Scenario:  # fmt: skip
    """A scenario with some keys changed (``None``: removed) and robot 1's start moved by ``shift``
    [m] in x."""
    sc = scenario.load(name)
    table = dict(sc.table)
    if vehicle:
        table["vehicle"] = {**table["vehicle"], **vehicle}
    if control_:
        table["control"] = {k: v for k, v in {**table["control"], **control_}.items() if v is not None}
    robots = [dict(r) for r in table["robots"]]
    pose = list(robots[0]["pose"])
    pose[0] += shift
    robots[0]["pose"] = pose
    table["robots"] = robots
    table.update(top)
    table = {k: v for k, v in table.items() if v is not None}
    return scenario.from_table(table)


# Sim 2's robots start 42 m apart: a field of radius 80 m acts on every pair, and a filter of safety
# 40 m holds pairs that approach (the mutations of the field's swirl and of the filter fail the test).
FIELD = {"radius": 80.0, "safety": 20.0, "gain": 400.0, "swirl": -0.3, "max_rate": 50.0}
FILTER = {"radius": 80.0, "safety": 40.0, "gain": 0.0, "filter": "cbf", "cbf_rate": 1.0}

CASES = {
    "paper law, tricycle": {},
    "saturation-aware law": {"control_": {"law": "saturation_aware"}},
    "saturation-aware law, Ackermann": {
        "control_": {"law": "saturation_aware"},
        "vehicle": {"model": "ackermann"},
    },
    "paper feedforward, internal β": {"control_": {"feedforward": "paper", "steer_feedback": "internal"}},
    "paper law, avoidance field": {"avoidance": FIELD},
    "saturation-aware law, field and CBF filter": {
        "control_": {"law": "saturation_aware"},
        "avoidance": {**FIELD, "filter": "cbf", "cbf_rate": 2.0},
    },
    "paper law, CBF filter alone": {"avoidance": FILTER},
    "formation, commanded β": {
        "control_": {"mode": "formation", "leader": None, "steer_feedback": "commanded"},
        "trajectory": None,
    },
}


@pytest.mark.parametrize("case", CASES)
def test_the_control_kernels_are_the_numba_control_step(case):
    # Three worlds of one layout, each with its own steering limit and start, at random states
    # (poses, steering, wheel spin, velocities, the previous servo targets, the anti-windup state
    # inside and beyond the limit, the escape's timers): one period of the Warp kernels against
    # physics_control_step on the same (float32-rounded) inputs.
    rng = np.random.default_rng(7)
    kw = CASES[case]
    scs = [_variant(SIM2, **{**kw, "vehicle": {**kw.get("vehicle", {}), "steer_limit": 0.3 + 0.1 * b}},
                    shift=0.5 * b) for b in range(3)]  # fmt: skip
    per_sim, starts = physics.batch_models(scs)
    models = [physics.with_fields(m, f) for m, f in zip(per_sim, starts, strict=True)]
    cars = [tuple(world.vehicles(sc)) for sc in scs]
    indices = [world.WorldIndex.from_model(m, c) for m, c in zip(models, cars, strict=True)]
    controllers = [physical_controller(sc, ix) for sc, ix in zip(scs, indices, strict=True)]
    plant = physics.Plant(models, indices, controllers, slip_tyre=True)
    ix = plant.index
    nworld, n = plant.nsim, ix.num_robots
    qpos = np.stack([m.key(world.HOME_KEY).qpos for m in models])
    for i in range(n):
        a = ix.free_qpos[i]
        qpos[:, a : a + 2] += rng.normal(0.0, 2.0, (nworld, 2))
        yaw = rng.uniform(-np.pi, np.pi, nworld)
        qpos[:, a + 3 : a + 7] = np.stack([np.cos(yaw / 2), 0 * yaw, 0 * yaw, np.sin(yaw / 2)], axis=-1)
    qpos[:, ix.steer_qpos.ravel()] = rng.uniform(-0.5, 0.5, (nworld, ix.steer_qpos.size))
    qvel = rng.normal(0.0, 2.0, (nworld, models[0].nv))
    ctrl = rng.uniform(-0.4, 0.4, (nworld, models[0].nu))
    state = rng.uniform(-0.8, 0.8, (nworld, n))
    blocked = np.stack([rng.uniform(-0.3, 0.6, (nworld, n)), rng.choice([-1.0, 1.0], (nworld, n)),
                        rng.normal(0.0, 1.0, (nworld, n))], axis=-1)  # fmt: skip
    m_tab = rng.normal(0.0, 30.0, (nworld, 4, 2))
    md_tab = rng.normal(0.0, 2.0, (nworld, 4, 2))
    md_prev = rng.normal(0.0, 2.0, (nworld, 2))
    md_prev[0] = np.nan  # the first period: no reference acceleration yet
    f32 = lambda a: np.asarray(a, np.float32).astype(np.float64)  # noqa: E731 (the kernels' inputs)
    qpos, qvel, ctrl, state, blocked, m_tab, md_tab, md_prev = map(
        f32, (qpos, qvel, ctrl, state, blocked, m_tab, md_tab, md_prev)
    )
    dt, row = 0.02, 2

    law = control.DeviceControl(plant, list(state), dt, rows=4)
    law.blocked.assign(blocked.astype(np.float32))
    law.md_prev.assign(md_prev.astype(np.float32))
    law.m_tab.assign(m_tab.astype(np.float32))
    law.md_tab.assign(md_tab.astype(np.float32))
    law.clock.assign(np.array([row, 0], dtype=np.int32))
    d_qpos, d_qvel = control.float_array(qpos), control.float_array(qvel)
    d_ctrl = control.float_array(ctrl)
    law.launch(d_qpos, d_qvel, d_ctrl)
    got = {"ctrl": d_ctrl.numpy(), "state": law.state.numpy(), "held": law.held.numpy(),
           "target": law.target.numpy(), "vu": law.vu.numpy(), "blocked": law.blocked.numpy(),
           "md_prev": law.md_prev.numpy(), "clock": law.clock.numpy()}  # fmt: skip

    plant.blocked[:] = blocked
    plant.md_prev[:] = md_prev
    active = np.ones(nworld, dtype=np.bool_)
    ref_ctrl, ref_state = ctrl.copy(), state.copy()
    plant.step(active, qpos, qvel, ref_ctrl, ref_state, m_tab, md_tab, row, dt)
    want = {"ctrl": ref_ctrl, "state": ref_state, "held": plant.held, "target": plant.target, "vu": plant.vu,
            "blocked": plant.blocked, "md_prev": plant.md_prev}  # fmt: skip
    assert got.pop("clock").tolist() == [row + 1, 0]
    for key, value in want.items():
        # float32 arithmetic on float32 inputs: ~1e-6 relative per operation; the wheel targets
        # reach ~50 rad/s and the steering rate ~1e3 rad/s (random states far from any real one)
        scale = np.abs(value).max() + 1.0
        assert np.allclose(got[key], value, rtol=2e-5, atol=2e-5 * scale), (key, got[key], value)
    if "aware" in case:  # the escape ran (timers advanced or reset) somewhere
        assert not np.array_equal(want["blocked"][..., 0], blocked[..., 0])


@wp.kernel
def _filter_each(alpha: wp.array3d(dtype=float), p: wp.array3d(dtype=float), desired: wp.array(dtype=wp.vec2),
                 cbf: wp.array4d(dtype=float), out: wp.array(dtype=wp.vec2)):  # fmt: skip
    i = wp.tid()
    out[i] = control._cbf_filter(alpha, p, 0, i, desired[i][0], desired[i][1], cbf)


def test_the_cbf_filter_is_the_numba_filter():
    # The filter's 2-D QP on random states of 4 robots, many with two or three active constraints:
    # the same candidate (projection or vertex) as kernels.cbf_filter, to float32.
    from carform_mj import kernels
    from carform_mj.kernels.layout import NUM_PARAMS, P_CBF_RATE, P_REACH, P_SAFETY, S_TX, S_TY, SCRATCH

    rng = np.random.default_rng(3)
    n, active = 4, 0
    p = np.zeros((NUM_PARAMS, 1, n))
    p[P_SAFETY], p[P_REACH], p[P_CBF_RATE] = 40.0, 80.0, 1.0
    for _ in range(100):
        alpha = np.asarray(rng.normal(0.0, 25.0, (1, n, 2)), np.float32).astype(np.float64)
        desired = np.asarray(rng.normal(0.0, 30.0, (n, 2)), np.float32).astype(np.float64)
        scratch = np.zeros((n, SCRATCH))
        scratch[:, S_TX], scratch[:, S_TY] = alpha[0, :, 0], alpha[0, :, 1]
        want = np.array([kernels.cbf_filter(scratch, i, p, 0, *desired[i]) for i in range(n)])
        out = wp.zeros(n, dtype=wp.vec2)
        wp.launch(_filter_each, dim=n, inputs=[control.float_array(alpha), control.float_array(p),
                                               wp.array(desired.astype(np.float32), dtype=wp.vec2),
                                               control.float_array(np.zeros((1, n, n, 3))), out])  # fmt: skip
        np.testing.assert_allclose(out.numpy(), want, rtol=1e-4, atol=1e-3)
        active += int((np.abs(want - desired) > 1e-3).any(axis=1).sum())
    assert active > 100  # the constraints bind in most of the 400 calls


def _perturbed(n: int, *, law: str = "paper", duration: float = 2.0) -> list[scenario.Scenario]:
    """Sim 2 (the slip tyre), ``n`` starts each moved by σ = (5 cm, 5 cm, 0.01 rad) per robot."""
    rng = np.random.default_rng(11)
    base = scenario.load(SIM2)
    out = []
    for _ in range(n):
        robots = [{"pose": [*(np.array(r["pose"][:3]) + rng.normal(0, [0.05, 0.05, 0.01])), r["pose"][3]]}
                  for r in base.table["robots"]]  # fmt: skip
        out.append(
            base.replace(duration=duration, robots=robots, control={**base.table["control"], "law": law})
        )
    return out


# One world layout, the default slip tyre's, for every test that steps: MuJoCo Warp compiles its
# kernels per layout (a minute cold), and the contact tyre's world adds nothing the C backend's
# tests and the warp note do not cover.
@pytest.mark.parametrize(("law", "duration"), [("paper", 2.0), ("saturation_aware", 1.0)])
def test_a_short_sim2_batch_follows_the_c_physics(law, duration):
    # After 2 s of Sim 2 (1 s for the second law) every world's α is within a few centimetres of the
    # C backend's rollout of its scenario (float32 against float64; the cars do not touch), and
    # identical scenarios give bitwise identical worlds.
    scs = _perturbed(3, law=law, duration=duration)
    scs.append(scs[0])
    got = warp_backend.simulate_batch(scs)
    want = physics.simulate_batch(scs[:3])
    for g, w in zip(got, want, strict=False):
        assert g.t.shape == w.t.shape and set(g.extras) == set(w.extras)
        error = np.abs(g.alpha - w.alpha).max()
        assert error < 0.03, error
        assert np.abs(g.control[..., 0] - w.control[..., 0]).max() < 0.05
    assert np.array_equal(got[0].alpha, got[3].alpha) and np.array_equal(got[0].pose, got[3].pose)
    assert all((r.extras["car_contacts"] == 0).all() for r in got)
    if law == "saturation_aware":  # a batch entry is its single run, bit for bit (on one device)
        single = warp_backend.simulate(scs[1])
        assert all(np.array_equal(single.extras[k], got[1].extras[k]) for k in single.extras)
        assert np.array_equal(single.alpha, got[1].alpha) and np.array_equal(single.control, got[1].control)


def test_the_worlds_step_in_mujoco_warps_deterministic_mode():
    # On a GPU the contacts' order and the atomic sums race; the deterministic mode fixes both, so
    # that a batch gives the same rollouts on every run, as the C backends do.
    from mujoco_warp import DeterminismType

    model = world.World.from_scenario(scenario.load("paper_marching_saturated")).model
    assert worlds.put_models([model]).opt.deterministic == DeterminismType.ALL
    assert worlds.put_models([model], deterministic=False).opt.deterministic == DeterminismType.NONE


def test_a_world_that_overflows_stops_alone(monkeypatch):
    # Buffers too small for one world's contacts: every world stops at its first step with a message
    # naming the overflow, carrying the sample before; nothing is silently dropped.
    monkeypatch.setattr(loop.worlds, "buffer_sizes", lambda model, n: (2, 4))
    out = warp_backend.simulate_batch(_perturbed(2, duration=0.1))
    for entry in out:
        assert isinstance(entry, physics.PhysicsError)
        assert any(
            f"MuJoCo Warp raised {flag}" in str(entry) for flag in ("NEFC", "BROADPHASE", "NARROWPHASE")
        )
        assert str(entry).startswith("warp: world ") and entry.rollout.t.shape == (1,)


def test_what_the_warp_backend_refuses(monkeypatch):
    warp_backend.check(scenario.load("head_on_swap"))  # avoidance runs
    sc = scenario.load(SIM2)
    warp_backend.check(sc)
    network = scenario.load("delay_square")
    assert not network.network.ideal
    warp_backend.check(network)  # the channel runs on the device (tests/test_warp_network.py)
    refused = {"control.mode": scenario.load("open_loop_step_steer")}
    for key, bad in refused.items():
        with pytest.raises(ValueError, match=rf"^scenarios\[2\]\.{key}: the warp backend does not run"):
            warp_backend.check(bad, "scenarios[2].")
    monkeypatch.setattr(mjwarp, "available", lambda: False)
    with pytest.raises(ValueError, match=r"needs MuJoCo Warp .*pip install 'carform-mj\[warp\]'"):
        backends.get("warp").check(sc)


def test_a_sweep_runs_on_the_warp_backend(tmp_path):
    # backend = "warp" in a spec: its chunks are warp batches, and their rows are those of the same
    # sweep on the C physics backend to within float32 over the short run.
    table = {"name": "warp_small", "base": SIM2, "duration": 0.4, "settle": 0.2, "seed": 7,
             "axes": [{"key": "vehicle.steer_limit", "values": [0.3, 0.5]}]}  # fmt: skip
    rows = {}
    for backend in ("warp", "physics"):
        result = sweep.run({**table, "backend": backend}, out_dir=tmp_path / backend, workers=0, plots=False)
        rows[backend] = result.rows
    assert len(rows["warp"]) == 2 and result.spec.backend == "physics"
    for w, c in zip(rows["warp"], rows["physics"], strict=True):
        assert w["completed"] and c["completed"] and w["error"] is None, (w, c)
        assert abs(w["final_error_max"] - c["final_error_max"]) < 1e-3, (w, c)
        assert w["slip_rms"] == pytest.approx(c["slip_rms"], rel=1e-2, abs=1e-4)
