"""The warp backend's network channel: the device exchange and the network-aware control kernels
against the numba step, and a short batch of a network scenario against the C physics backend. On
warp's CPU device (no GPU needed)."""

from __future__ import annotations

import numpy as np
import pytest

from carform_mj import network, scenario, world
from carform_mj.backends import physics
from carform_mj.mujoco_car import physical_controller

wp = pytest.importorskip("warp")
pytest.importorskip("mujoco_warp")
pytestmark = [pytest.mark.slow, pytest.mark.xdist_group("warp")]

from carform_mj.backends import warp as warp_backend  # noqa: E402  (needs warp)
from carform_mj.mjwarp import control, loop  # noqa: E402
from carform_mj.mjwarp.network import DeviceChannel  # noqa: E402

SIM2 = "paper_marching_saturated"


@pytest.fixture(autouse=True)
def _cpu_device():
    """Every test on warp's CPU device, where a run is repeatable bit for bit, GPU or not."""
    with wp.ScopedDevice("cpu"):
        yield


# Sim 2: three robots, complete graph (six edges), control_dt 0.02 s. The robots start 42 m (1–2,
# 2–3) and 60 m (1–3) apart: a sensing radius of 48 m drops the long edges at the random states near
# the start. Per-edge delays, loss, both noises, own delay and a schedule; one configuration
# exchanges every other control period.
EDGES = [[1, 2], [2, 1], [1, 3], [3, 1], [2, 3], [3, 2]]
CASES = {
    "delays, loss, noises, radius": {
        "network": {"period": 0.02, "delays": [[1, 2, 0.02], [2, 3, 0.06], [3, 1, 0.04]], "loss": 0.3,
                    "alpha_noise": 0.2, "pose_noise": [0.1, 0.2, 0.05], "sensing_radius": 48.0},
    },
    "own delay, schedule, saturation-aware law with a field": {
        "network": {"period": 0.02, "delay": 0.04, "own_delay": 0.06, "loss": 0.2,
                    "pose_noise": [0.0, 0.0, 0.1],
                    "schedule": [{"t": 0.0, "edges": EDGES[:3]}, {"t": 0.04, "edges": EDGES},
                                 {"t": 0.09, "edges": EDGES[2:]}]},
        "control_": {"law": "saturation_aware"},
        "avoidance": {"radius": 80.0, "safety": 20.0, "gain": 400.0, "swirl": -0.3, "max_rate": 50.0},
    },
    "every other period, α noise": {
        "network": {"period": 0.04, "delay": 0.08, "alpha_noise": 0.5, "loss": 0.5},
    },
}  # fmt: skip


def _variant(b: int, network_: dict, control_: dict | None = None, **top: object) -> scenario.Scenario:
    """Sim 2 with ``[network]`` ``network_``, world b's steering limit and seed its own."""
    sc = scenario.load(SIM2)
    table = dict(sc.table)
    table["vehicle"] = {**table["vehicle"], "steer_limit": 0.3 + 0.1 * b}
    table["control"] = {**table["control"], **(control_ or {})}
    table.update(top, network=network_, seed=11 + b)
    return scenario.from_table(table)


def _check_against_numba(case: str, mutate=None) -> None:
    """Six control periods of three worlds at random states through the device exchange and the
    network-aware kernels against Plant.measure_exchange + Plant.step (the numba step) with a
    Channel of the same seeds; ``mutate`` edits the device's draw tables before the run."""
    rng = np.random.default_rng(5)
    kw = CASES[case]
    top = {"avoidance": kw["avoidance"]} if "avoidance" in kw else {}
    scs = [_variant(b, kw["network"], kw.get("control_"), **top) for b in range(3)]
    per_sim, starts = physics.batch_models(scs)
    models = [physics.with_fields(m, f) for m, f in zip(per_sim, starts, strict=True)]
    cars = [tuple(world.vehicles(sc)) for sc in scs]
    indices = [world.WorldIndex.from_model(m, c) for m, c in zip(models, cars, strict=True)]
    controllers = [physical_controller(sc, ix) for sc, ix in zip(scs, indices, strict=True)]
    plant = physics.Plant(models, indices, controllers, slip_tyre=True)
    ix = plant.index
    nworld, n = plant.nsim, ix.num_robots
    dt, periods = 0.02, 6
    args = ([sc.network for sc in scs], scs[0].graph, [sc.seed for sc in scs], dt)
    host, per_exchange = network.batch_channel(*args)
    reference, _ = network.batch_channel(*args)  # the same seeds: the same draws
    plant.connect(reference)
    net = DeviceChannel(host, n, per_exchange, dt, periods)
    net.tabulate(0)
    if mutate is not None:
        mutate(net)
    f32 = lambda a: np.asarray(a, np.float32).astype(np.float64)  # noqa: E731 (the kernels' inputs)
    m_tab = f32(rng.normal(0.0, 30.0, (nworld, periods, 2)))
    md_tab = f32(rng.normal(0.0, 2.0, (nworld, periods, 2)))
    law = control.DeviceControl(plant, list(np.zeros((nworld, n))), dt, rows=periods, network=net)
    law.m_tab.assign(m_tab.astype(np.float32))
    law.md_tab.assign(md_tab.astype(np.float32))
    home = np.stack([m.key(world.HOME_KEY).qpos for m in models])
    active = np.ones(nworld, dtype=np.bool_)
    off = used = 0
    for k in range(periods):
        # random states near the start (so that the radius drops only some edges), new every period
        qpos = home.copy()
        for i in range(n):
            a = ix.free_qpos[i]
            qpos[:, a : a + 2] += rng.normal(0.0, 2.0, (nworld, 2))
            yaw = rng.uniform(-np.pi, np.pi, nworld)
            qpos[:, a + 3 : a + 7] = np.stack([np.cos(yaw / 2), 0 * yaw, 0 * yaw, np.sin(yaw / 2)], axis=-1)
        qpos[:, ix.steer_qpos.ravel()] = rng.uniform(-0.5, 0.5, (nworld, ix.steer_qpos.size))
        qvel = rng.normal(0.0, 2.0, (nworld, models[0].nv))
        ctrl = rng.uniform(-0.4, 0.4, (nworld, models[0].nu))
        state = rng.uniform(-0.8, 0.8, (nworld, n))
        qpos, qvel, ctrl, state = map(f32, (qpos, qvel, ctrl, state))
        law.state.assign(state.astype(np.float32))
        d_ctrl = control.float_array(ctrl)
        law.launch(control.float_array(qpos), control.float_array(qvel), d_ctrl)
        ref_ctrl, ref_state = ctrl.copy(), state.copy()
        plant.measure_exchange(active, qpos, ref_state, k // per_exchange if k % per_exchange == 0 else None,
                               k * dt)  # fmt: skip
        plant.step(active, qpos, qvel, ref_ctrl, ref_state, m_tab, md_tab, k, dt)
        got = {"ctrl": d_ctrl.numpy(), "state": law.state.numpy(), "vu": law.vu.numpy(),
               "recv": net.recv.numpy(), "noise": net.noise.numpy(), "own": net.own.numpy()}  # fmt: skip
        want = {"ctrl": ref_ctrl, "state": ref_state, "vu": plant.vu, "recv": reference.recv,
                "noise": reference.noise, "own": reference.own}  # fmt: skip
        assert np.array_equal(net.on.numpy() != 0, reference.on), (k, net.on.numpy(), reference.on)
        off += int((~reference.on).sum())
        used += int(reference.on.sum())
        for key, value in want.items():
            # float32 on float32 inputs, as tests/test_warp_backend.py: relative to each quantity's scale
            scale = np.abs(value).max() + 1.0
            assert np.allclose(got[key], value, rtol=2e-5, atol=2e-5 * scale), (k, key, got[key], value)
    if "radius" in case or "schedule" in case:
        assert off > 0 and used > 0  # some edges were off, others in use


@pytest.mark.parametrize("case", CASES)
def test_the_device_exchange_and_law_are_the_numba_step(case):
    _check_against_numba(case)


def test_a_short_network_batch_follows_the_c_physics(monkeypatch):
    # 1 s of Sim 2 through a channel with delays, loss and both noises, three worlds of their own
    # seeds, on warp and on the C physics backend: α within a millimetre, and the same draws
    # (the device's tables are the C channel's draws, exchange for exchange). A short block of
    # tabulated instants, so that the run crosses block boundaries.
    net = {"period": 0.02, "delay": 0.04, "delays": [[1, 2, 0.08]], "loss": 0.2, "alpha_noise": 0.05,
           "pose_noise": [0.02, 0.02, 0.005]}  # fmt: skip
    scs = [_variant(b, net).replace(duration=1.0) for b in range(3)]
    monkeypatch.setattr(loop, "_BLOCK", 16)
    tables = []
    tabulate = DeviceChannel.tabulate

    def spy(self, k0):
        tabulate(self, k0)
        rows = self.row_exchange.numpy()
        x = rows[rows >= 0]
        tables.append((self.lost.numpy()[x], self.jitter.numpy()[x], self.pose_noise.numpy()[x]))

    monkeypatch.setattr(DeviceChannel, "tabulate", spy)
    channels = []
    init = network.Channel.__init__

    def keep(self, *args):
        init(self, *args)
        channels.append(self)

    monkeypatch.setattr(network.Channel, "__init__", keep)
    got = warp_backend.simulate_batch(scs)
    want = physics.simulate_batch(scs)
    for g, w in zip(got, want, strict=True):
        # measured ~2e-5 m and 6e-5 /s; the channel itself moves α by 1–4 cm over this second, and
        # another seed's draws by 4–11 cm: a different draw would show
        assert g.t.shape == w.t.shape
        error = np.abs(g.alpha - w.alpha).max()
        assert error < 1e-3, error
        assert np.abs(g.control[..., 0] - w.control[..., 0]).max() < 5e-3
    # The C loop ran exchanges 0 … 50 (one per control instant, the last at t = 1 s): a fresh
    # channel of the same seeds drawing 51 times per world reaches its generators' state, and its
    # draws are the device's tables.
    c_channel = channels[1]
    fresh = network.Channel([sc.network for sc in scs], scs[0].graph, [sc.seed for sc in scs])
    lost, jitter, pose = (np.concatenate(t) for t in zip(*tables, strict=True))
    assert lost.shape[0] >= 51
    e, n = c_channel.recv.shape[1], c_channel.noise.shape[1]
    for b in range(3):
        for x in range(51):
            want_lost, want_jitter, want_pose = fresh.draw(b, e, n)
            assert np.array_equal(lost[x, b] != 0, want_lost)
            assert np.array_equal(jitter[x, b], want_jitter.astype(np.float32))
            assert np.array_equal(pose[x, b], want_pose.astype(np.float32))
        assert fresh.generators[b].bit_generator.state == c_channel.generators[b].bit_generator.state
    assert lost[:51].any() and not lost[:51].all()
