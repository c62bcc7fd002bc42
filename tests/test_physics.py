"""Tests of the physics backend (carform_mj.backends.physics) and of what runs on it: runner, metrics, CLI.

Every physics run here completed, and ``physics.simulate`` raises on any MuJoCo warning, so each
completed run proves that ``data.warning`` stayed zero; where a test holds a ``MjData`` itself (a
wrapped ``mj_step``, an exported model) it asserts that directly.

Measured on the paper's Sim 2 (tricycle, b* = π/8, 2 ms step, 50 Hz control), MuJoCo 4.0.1:

* the wheels chatter on the floor while the law is saturated (first ~15 s, robot 2 again at
  ~18 s): a loaded wheel's contact force alternates between 0 for several steps and up to ~14 kN
  for one or two, while the chassis height moves by less than 0.1 mm (seen on robot 1 at 1.4 s;
  ``wheel_lift_fraction`` 0.17 over the first 5 s). The
  per-step mean of the normal forces equals the weight to 0.04 %, but the record, one sample every
  5 steps, aliases that chatter: its 20 s mean is off by up to 2.6 % per car (0.0 % once calm);
* the α site agrees with eq. (6) of the measured pose to 1e-10 m when the car is calm and to
  3.9 mm at worst during the chatter (99th percentile 8e-5 m): the chassis tilts.
"""

from __future__ import annotations

import ctypes
import json
import math
import re
import zlib
from pathlib import Path

import mujoco
import numpy as np
import pytest
from numpy.testing import assert_allclose

from carform_mj import carmodel, cli, graph, metrics, runner, scenario, world
from carform_mj.backends import physics
from carform_mj.control import Controller
from carform_mj.kernels import CompiledLaw
from carform_mj.rollout import CORE_FIELDS, Rollout

SATURATED = "paper_marching_saturated"
B_STAR = math.pi / 8
STOP_OVERSHOOT = 2e-3  # [rad] the steering stop is a stiff soft constraint (models/README.md: ≤ 1.5 mrad)
TRICYCLE_MASS = 442.0  # [kg] models/README.md
G = 9.81
REAL_MJ_STEP = mujoco.mj_step


# -- helpers ---------------------------------------------------------------------------------------


def assert_no_warnings(data: mujoco.MjData) -> None:
    raised = {mujoco.mjtWarning(i).name: data.warning[i].number for i in range(len(data.warning))}
    assert not any(raised.values()), f"MuJoCo warnings: { {k: v for k, v in raised.items() if v} }"


def watch_steps(monkeypatch: pytest.MonkeyPatch, probe=None) -> None:
    """Wrap ``mujoco.mj_step`` (physics calls it through the module): after every call assert that
    MuJoCo raised no warning, then call ``probe(model, data)``."""

    def step(model, data, nstep=1):
        REAL_MJ_STEP(model, data, nstep=nstep)
        assert_no_warnings(data)
        if probe is not None:
            probe(model, data)

    monkeypatch.setattr(mujoco, "mj_step", step)


def warning_handler() -> int | None:
    """Address of MuJoCo's user warning handler (``None``: its default printer)."""
    handler = mujoco.get_mju_user_warning()
    return None if handler is None else ctypes.cast(handler, ctypes.c_void_p).value


def eq6(pose: np.ndarray, l3: float = 3.0, e: float = 0.5) -> np.ndarray:
    """α of eq. (6) from a pose (..., 4), written out here rather than taken from the package."""
    x, y, th, be = np.moveaxis(pose, -1, 0)
    return np.stack(
        [x + l3 * np.cos(th) + e * np.cos(th + be), y + l3 * np.sin(th) + e * np.sin(th + be)], -1
    )


def variant(base: scenario.Scenario, **vehicle) -> dict:
    """The table of ``base`` with some ``[vehicle]`` keys changed."""
    table = dict(base.table)
    table["vehicle"] = {**table.get("vehicle", {}), **vehicle}
    return table


def scenario_script(folder: Path, table: dict, name: str = "bad.py") -> Path:
    """A ``.py`` scenario returning ``table`` (a TOML file would need a writer the stdlib lacks)."""
    path = folder / name
    path.write_text(f"import json\n\n\ndef scenario():\n    return json.loads({json.dumps(table)!r})\n")
    return path


def assert_one_error_line(err: str, status_text: str, *needles: str) -> str:
    assert "Traceback" not in err
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert lines[0].startswith("carform: error: "), lines[0]
    for needle in needles:
        assert needle in lines[0], f"{needle!r} not in {lines[0]!r} ({status_text})"
    return lines[0]


@pytest.fixture(scope="module")
def sim2() -> scenario.Scenario:
    return scenario.load(SATURATED)


@pytest.fixture(scope="module")
def smoke(sim2):
    """20 s of Sim 2 in physics, with the per-step total of the wheels' normal forces per car."""
    per_step = []

    def probe(model, data):
        nc = data.ncon
        geoms = data.contact.geom[:nc]
        names = [model.geom(int(g)).name for g in geoms.ravel()]
        forces = np.zeros(3)
        for c in range(nc):
            for name in names[2 * c : 2 * c + 2]:
                if name.endswith("_contact") and data.contact.efc_address[c] >= 0:
                    forces[int(name[3 : name.index("/")])] += data.efc_force[data.contact.efc_address[c]]
        per_step.append(forces)

    def step(model, data, nstep=1):  # one step at a time: the probe sees every step
        for _ in range(nstep):
            REAL_MJ_STEP(model, data)
            assert_no_warnings(data)
            probe(model, data)

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(mujoco, "mj_step", step)
        rollout = physics.simulate(sim2.replace(duration=20.0))
    return rollout, np.array(per_step)


# -- the compiled law ------------------------------------------------------------------------------


def random_controller(rng, mode, feedforward, steer_feedback) -> Controller:
    n = 7
    shape = rng.uniform(-15, 15, (n, 2))
    g = graph.FormationGraph.from_shape(n, graph.random_connected(n, 5, rng), shape)

    def limits(low, high):  # one robot without limit: inf must pass through both versions
        out = rng.uniform(low, high, n)
        out[rng.integers(n)] = np.inf
        return out

    return Controller(
        graph=g, mode=mode, k=float(rng.uniform(0.5, 5)), ks=float(rng.uniform(0, 10)),
        leader=int(rng.integers(n)), l3=rng.uniform(1.5, 4, n),
        e=rng.uniform(0.2, 1, n) * rng.choice([-1, 1], n),  # either side of the wheel
        steer_limit=limits(0.2, 1.3), v_max=limits(0.5, 3), u_max=limits(0.5, 3),
        feedforward=feedforward, steer_feedback=steer_feedback,
    )  # fmt: skip


@pytest.mark.parametrize("measured_alpha", [True, False], ids=["alpha-given", "alpha-eq6"])
@pytest.mark.parametrize("steer_feedback", ["physical", "internal"])
@pytest.mark.parametrize("feedforward", ["corrected", "paper"])
@pytest.mark.parametrize("mode", ["formation", "marching"])
def test_compiled_law_equals_numpy_reference(mode, feedforward, steer_feedback, measured_alpha):
    rng = np.random.default_rng(
        [zlib.crc32(f"{mode} {feedforward} {steer_feedback}".encode()), int(measured_alpha)]
    )
    clipped = 0
    for _ in range(20):
        ctrl = random_controller(rng, mode, feedforward, steer_feedback)
        law = CompiledLaw(ctrl)
        n = ctrl.num_robots
        for _ in range(10):
            steer_state = rng.uniform(-1.6, 1.6, n)
            pose = np.column_stack(
                (rng.uniform(-30, 30, (n, 2)), rng.uniform(-np.pi, np.pi, n),
                 np.clip(steer_state, -ctrl.steer_limit, ctrl.steer_limit))
            )  # fmt: skip
            m, m_dot = rng.uniform(-20, 20, 2), rng.uniform(-3, 3, 2)
            if measured_alpha:  # a site reading: near eq. (6), not equal to it
                alpha = eq6(pose, ctrl.l3, ctrl.e) + rng.normal(0, 0.05, (n, 2))
                v, u = ctrl.command(pose, steer_state, m, m_dot, alpha)
            else:  # what physics passes without a site: eq. (6) of the fed-back pose
                v, u = ctrl.command(pose, steer_state, m, m_dot)
                alpha = carmodel.alpha(ctrl.feedback_pose(pose, steer_state), ctrl.l3, ctrl.e)
            got = law.command(pose, steer_state, m, m_dot, alpha)
            assert got.shape == (n, 2)
            assert_allclose(got[:, 0], v, rtol=1e-12, atol=1e-12)
            assert_allclose(got[:, 1], u, rtol=1e-12, atol=1e-12)
            clipped += int(np.sum(np.abs(v) == ctrl.v_max) + np.sum(np.abs(u) == ctrl.u_max))
    assert clipped > 0  # the limits were exercised


# -- Sim 2 in physics: 20 s smoke run ---------------------------------------------------------------


def test_smoke_rollout_has_the_contract_and_the_diagnostics(smoke, sim2):
    rollout, per_step = smoke
    t_len, n = 2001, 3
    assert rollout.t.shape == (t_len,)
    assert_allclose(rollout.t, np.arange(t_len) * 0.01, atol=1e-12)
    assert rollout.pose.shape == (t_len, n, 4) and rollout.alpha.shape == (t_len, n, 2)
    assert_allclose(rollout.pose[0], sim2.poses, atol=1e-9)
    shapes = {
        "wheel_slip": (t_len, n, 3),
        "wheel_slip_angle": (t_len, n, 3),
        "wheel_normal_force": (t_len, n, 3),
        "actuator_saturated": (t_len, n, 4),
        "steer_target": (t_len, n),
        "car_contacts": (t_len,),
        "chassis_distance": (t_len,),
        "chassis_pair": (t_len, 2),
    }
    assert {k: v.shape for k, v in rollout.extras.items()} == shapes
    assert rollout.extras["actuator_saturated"].dtype == bool
    for name, arr in rollout.arrays().items():
        assert np.isfinite(arr).all(), name
    assert len(per_step) == 10_000  # every 2 ms step was watched, none warned
    # The law asks for far more than the car can do at first: wheels and steering at their limits.
    assert rollout.extras["actuator_saturated"][:100].any()
    assert world.effective_max_speed(sim2).tolist() == pytest.approx([14.0] * 3)


def test_smoke_steering_stays_at_the_stop(smoke):
    rollout, _ = smoke
    beta = rollout.pose[..., 3]
    assert np.abs(beta).max() <= B_STAR + STOP_OVERSHOOT  # measured: b* + 1.35 mrad
    assert np.abs(rollout.extras["steer_target"]).max() <= B_STAR  # the servo target is clipped
    assert (np.abs(rollout.steer_state) > B_STAR).any()  # ... while the anti-windup state winds up
    assert rollout.saturated[:500].any(axis=1).mean() > 0.9


def test_smoke_normal_forces_carry_the_weight(smoke):
    rollout, per_step = smoke
    weight = TRICYCLE_MASS * G
    # Every step: vertical momentum balance, 0.04 % here.
    assert_allclose(per_step.mean(axis=0), weight, rtol=5e-3)
    # The record aliases the contact chatter (module docstring): 2.6 % off at worst over 20 s ...
    recorded = rollout.extras["wheel_normal_force"].sum(axis=-1)
    assert_allclose(recorded.mean(axis=0), weight, rtol=0.05)
    # ... and exact once the cars run calmly (robot 2 chatters again at ~18 s): 1e-5 here.
    assert_allclose(recorded[rollout.t >= 19].mean(axis=0), weight, rtol=1e-3)
    # The recorded forces are those of the step before each sample.
    assert_allclose(recorded[1:], per_step[4::5], rtol=1e-9, atol=1e-6)


def test_smoke_alpha_site_is_eq6_of_the_measured_pose(smoke):
    rollout, _ = smoke
    dev = np.linalg.norm(rollout.alpha - eq6(rollout.pose), axis=-1)
    assert np.median(dev) < 1e-6  # measured 2.5e-10 m
    assert np.percentile(dev, 99) < 1e-3  # measured 7.7e-5 m
    assert dev.max() < 5e-3  # measured 3.9e-3 m at t = 6.12 s (robot 3), tilted during the chatter
    assert dev[rollout.t >= 19].max() < 1e-6  # calm: 1e-10 m


def test_metrics_compare_of_identical_rollouts_is_zero(smoke):
    rollout, _ = smoke
    summary = metrics.compare(rollout, rollout, tol=0.1)
    assert summary["alpha_deviation_rms"] == 0.0 and summary["alpha_deviation_max"] == 0.0
    assert summary["convergence_time"][0] == summary["convergence_time"][1]
    assert all(r["alpha_deviation_max"] == 0.0 for r in summary["robots"])
    assert set(summary["physics"]) == {"slip_rms", "slip_angle_rms_deg", "wheel_lift_fraction",
                                       "actuator_saturated_fraction", "car_contact_fraction",
                                       "first_car_contact_time"}  # fmt: skip
    core = {k: getattr(rollout, k) for k in CORE_FIELDS}
    shorter = Rollout(**{k: v if k == "steer_limit" else v[:-1] for k, v in core.items()})
    with pytest.raises(ValueError, match="time grid"):
        metrics.compare(rollout, shorter, tol=0.1)


@pytest.mark.slow
def test_full_sim2_saturates_then_converges(sim2):
    """The paper's Sim 2 from its shipped start, 250 s, in physics on the default slip tyre (~11 s):
    the steering is saturated through a long transient (until 48.2 s; the paper: about 93 s), the
    group converges (< 0.1 m, at 50.5 s), the largest α error over the last 50 s is 5.1 mm, |β|
    never exceeds b* by more than the stop's overshoot, and the normal forces average the weight."""
    rollout = physics.simulate(sim2)
    assert rollout.t[-1] == pytest.approx(250.0)
    err = np.linalg.norm(rollout.error, axis=-1)
    assert err[rollout.t >= 200].max() < 0.01
    assert np.abs(rollout.pose[..., 3]).max() <= B_STAR + STOP_OVERSHOOT
    last_saturated = rollout.t[np.flatnonzero(rollout.saturated.any(axis=1))[-1]]
    assert 30.0 < last_saturated < 100.0
    summary = metrics.compute(rollout, tol=0.1)
    assert summary["convergence_time"] is not None and summary["convergence_time"] < 100.0
    recorded = rollout.extras["wheel_normal_force"].sum(axis=-1)
    assert_allclose(recorded.mean(axis=0), TRICYCLE_MASS * G, rtol=0.02)


# -- determinism, warnings ---------------------------------------------------------------------------


def test_physics_runs_are_bitwise_deterministic(sim2, tmp_path):
    sc = sim2.replace(duration=10.0)
    for name in ("a", "b"):
        runner.run(sc, backend="physics", out_dir=tmp_path / name, plots=False)
    a, b = tmp_path / "a", tmp_path / "b"
    assert (a / "rollout.npz").read_bytes() == (b / "rollout.npz").read_bytes()
    assert (a / "metrics.json").read_bytes() == (b / "metrics.json").read_bytes()
    assert json.loads((a / "metrics.json").read_text())["completed"] is True


def inject_nan_qvel(monkeypatch, joint: str = "car1/front_roll", at: float = 1.0) -> None:
    """From t = ``at`` on, a NaN in one wheel's velocity before each step: MuJoCo's BADQVEL."""

    def step(model, data, nstep=1):
        if data.time >= at - 1e-9:
            data.qvel[model.joint(joint).dofadr[0]] = np.nan
        REAL_MJ_STEP(model, data, nstep=nstep)

    monkeypatch.setattr(mujoco, "mj_step", step)


def inject_nan_ctrl(monkeypatch, at: float = 1.0) -> None:
    """From t = ``at`` on, a NaN wheel-servo target (robot 3's first wheel) before each step:
    MuJoCo's BADCTRL, no dof attached."""

    def step(model, data, nstep=1):
        if data.time >= at - 1e-9:
            data.ctrl[model.actuator("car2/front_drive").id] = np.nan
        REAL_MJ_STEP(model, data, nstep=nstep)

    monkeypatch.setattr(mujoco, "mj_step", step)


@pytest.mark.parametrize(
    ("inject", "needles"),
    [
        (inject_nan_qvel, ("BADQVEL", "t = 1.0", "robot 2", "car1/", "'front_roll'")),
        (inject_nan_ctrl, ("BADCTRL", "t = 1.0")),
    ],
    ids=["BADQVEL", "BADCTRL"],
)
def test_warning_stops_the_run_and_keeps_the_record(sim2, tmp_path, monkeypatch, inject, needles):
    monkeypatch.chdir(tmp_path)  # in case MuJoCo's own handler wrote MUJOCO_LOG.TXT
    inject(monkeypatch)
    sc = sim2.replace(duration=3.0)
    with pytest.raises(physics.PhysicsError) as info:
        physics.simulate(sc)
    partial = info.value.rollout
    assert partial is not None and partial.t[-1] == pytest.approx(1.0)  # up to the failing step
    for needle in needles:
        assert needle in str(info.value)

    out = tmp_path / "out"
    with pytest.raises(runner.SimulationError) as info:
        runner.run(sc, backend="physics", out_dir=out, plots=False)
    assert info.value.out_dir == out and str(out) in str(info.value)
    saved = Rollout.load(out / "rollout.npz")
    assert_allclose(saved.t, np.arange(101) * 0.01, atol=1e-12)
    assert np.array_equal(saved.pose, partial.pose)
    assert np.isfinite(saved.pose).all() and "wheel_slip" in saved.extras
    summary = json.loads((out / "metrics.json").read_text())
    assert summary["completed"] is False and summary["backend"] == "physics"
    for needle in needles:
        assert needle in summary["error"]


def test_cli_exits_3_on_a_warning(tmp_path, monkeypatch, capfd):
    monkeypatch.chdir(tmp_path)
    inject_nan_qvel(monkeypatch)
    handler = warning_handler()
    out = tmp_path / "out"
    argv = ["run", SATURATED, "--backend", "physics", "--duration", "2", "--out", str(out), "--quiet"]
    assert cli.main(argv) == 3
    out_text, err = capfd.readouterr()  # capfd: MuJoCo's own printer would write to fd 2 directly
    assert_one_error_line(err, "exit 3", "BADQVEL", "robot 2", str(out))
    assert "WARNING" not in out_text
    assert not (tmp_path / "MUJOCO_LOG.TXT").exists()  # nor its log file into the working directory
    assert warning_handler() == handler  # the previous handler (MuJoCo's, dm_control's) is back
    assert (out / "rollout.npz").is_file() and (out / "metrics.json").is_file()
    assert list(out.glob("*.png"))  # the figures of the recorded second are written too


# -- export, compare -----------------------------------------------------------------------------------


@pytest.mark.filterwarnings("ignore::UserWarning")  # dm_control's import looks for a display
def test_export_writes_mjcf_that_mujoco_and_dm_control_load(tmp_path, capsys):
    from dm_control import mjcf

    path = tmp_path / "out.xml"
    assert cli.main(["export", SATURATED, str(path)]) == 0
    assert "3 robots" in capsys.readouterr().out
    model = mujoco.MjModel.from_xml_path(str(path))
    bodies = [model.body(i).name for i in range(1, model.nbody)]
    assert {b.split("/")[0] for b in bodies} == {"car0", "car1", "car2"}
    assert all(b.startswith(("car0/", "car1/", "car2/")) for b in bodies)
    assert {f"car{i}/chassis" for i in range(3)} <= set(bodies)
    built = world.World.from_scenario(scenario.load(SATURATED)).model
    assert (model.nq, model.nv, model.nu, model.nbody) == (built.nq, built.nv, built.nu, built.nbody)
    data = mujoco.MjData(model)
    mujoco.mj_resetDataKeyframe(model, data, model.key("home").id)
    mujoco.mj_step(model, data, nstep=100)
    assert_no_warnings(data)
    loaded = mjcf.Physics.from_mjcf_model(mjcf.from_path(str(path), escape_separators=True))
    assert (loaded.model.nq, loaded.model.nbody) == (model.nq, model.nbody)


def test_compare_cli_writes_both_runs_and_the_comparison(tmp_path, capsys):
    out = tmp_path / "cmp"
    assert cli.main(["compare", SATURATED, "--duration", "5", "--out", str(out), "--quiet"]) == 0
    assert capsys.readouterr().out == ""
    summary = json.loads((out / "compare.json").read_text())
    for key in ("alpha_deviation_rms", "alpha_deviation_max", "convergence_time", "robots", "physics",
                "kinematic_max_speed", "final_error_max", "last_saturated_time"):  # fmt: skip
        assert key in summary, key
    assert len(summary["convergence_time"]) == 2 and len(summary["robots"]) == 3
    assert summary["alpha_deviation_max"] >= summary["alpha_deviation_rms"] > 0
    assert summary["kinematic_max_speed"] == pytest.approx([14.0] * 3)
    assert {"slip_rms", "slip_angle_rms_deg", "wheel_lift_fraction"} <= set(summary["physics"])
    for backend in ("kinematic", "physics"):
        sub = json.loads((out / backend / "metrics.json").read_text())
        assert sub["backend"] == backend and sub["completed"] is True
        assert (out / backend / "rollout.npz").is_file()
    assert ("physics" in json.loads((out / "physics" / "metrics.json").read_text())) and (
        "physics" not in json.loads((out / "kinematic" / "metrics.json").read_text()))  # fmt: skip
    pngs = sorted(p.name for p in out.glob("*.png"))
    assert pngs == sorted(f"{SATURATED}_compare_{k}.png" for k in ("paths", "error", "controls", "steering"))


# -- other cars: Ackermann, rear drive, speed limit -------------------------------------------------------


@pytest.mark.parametrize("mode", ["marching", "formation"])
def test_ackermann_car_runs_and_its_alpha_is_eq6(sim2, mode, monkeypatch):
    table = variant(sim2, model="ackermann", max_speed=4.0)
    if mode == "formation":
        table.pop("trajectory")
        table["control"] = {k: v for k, v in table["control"].items() if k != "leader"} | {
            "mode": "formation"
        }
    table["duration"] = 5.0
    watch_steps(monkeypatch)
    rollout = physics.simulate(scenario.from_table(table))
    t_len = 501
    assert rollout.extras["wheel_slip"].shape == (t_len, 3, 4)
    assert rollout.extras["actuator_saturated"].shape == (t_len, 3, 6)  # 4 wheels, 2 knuckles
    dev = np.linalg.norm(rollout.alpha - eq6(rollout.pose), axis=-1)
    assert dev.max() < 1e-3  # measured 2.5e-7 m (marching)
    assert np.abs(rollout.pose[..., 3]).max() <= B_STAR + STOP_OVERSHOOT
    assert np.isfinite(rollout.pose).all()


@pytest.mark.parametrize("drive", ["rear", "front"])
def test_max_speed_limits_the_front_wheel(sim2, drive, monkeypatch):
    max_speed, r = 3.0, 0.35
    front = []
    driven = {}

    def probe(model, data):
        if not driven:
            for i in range(3):
                for w in ("front", "rear_left"):
                    driven[i, w] = model.actuator(f"car{i}/{w}_drive").gainprm[0] != 0
        dofs = [model.joint(f"car{i}/front_roll").dofadr[0] for i in range(3)]
        front.append(np.abs(data.qvel[dofs]) * r)

    watch_steps(monkeypatch, probe)
    sc = scenario.from_table(variant(sim2, drive=drive, max_speed=max_speed) | {"duration": 8.0})
    rollout = physics.simulate(sc)
    assert all(driven[i, "front"] == (drive == "front") for i in range(3))
    assert all(driven[i, "rear_left"] == (drive == "rear") for i in range(3))
    speed = np.array(front)
    # Measured: 2.90 m/s (rear drive), 3.02 m/s (front drive: the driven wheel spins 0.7 % past it).
    assert speed.max() <= max_speed * 1.02
    assert speed.max() >= 0.8 * max_speed  # the limit is reached: Sim 2 asks for far more
    assert np.abs(rollout.control[..., 0]).max() <= max_speed / 3.0 + 1e-12  # v ≤ max_speed / l3


# -- bad physics input -----------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("physics_table", "needles"),
    [
        ({"timestep": 0.002, "control_dt": 0.005}, ("physics.control_dt", "0.005")),
        ({"tmestep": 0.002}, ("physics.tmestep", "unknown key", "timestep")),
        ({"timestep": 0.02}, ("physics.timestep",)),
        ({"car_contacts": "no"}, ("physics.car_contacts", "true or false")),
    ],
    ids=["control_dt", "unknown-key", "timestep-too-long", "car_contacts"],
)
def test_bad_physics_table_is_named(sim2, tmp_path, capsys, physics_table, needles):
    table = dict(sim2.table) | {"physics": physics_table, "duration": 1.0}
    with pytest.raises(ValueError, match=re.escape(needles[0])):
        scenario.from_table(table)
    script = scenario_script(tmp_path, table)
    assert (
        cli.main(["run", str(script), "--backend", "physics", "--out", str(tmp_path / "o"), "--quiet"]) == 2
    )
    out, err = capsys.readouterr()
    assert out == ""
    assert_one_error_line(err, "exit 2", *needles)
    assert not (tmp_path / "o").exists()


def test_record_dt_must_be_a_multiple_of_the_physics_timestep(sim2, tmp_path, capsys):
    table = dict(sim2.table) | {"sim": {"dt": 0.001, "record_dt": 0.003}, "duration": 0.3}
    sc = scenario.from_table(table)  # valid for the kinematic backend
    assert runner.simulate(sc).t.shape == (101,)
    for simulate in (physics.simulate, lambda s: runner.simulate(s, "physics")):
        with pytest.raises(ValueError, match=r"sim\.record_dt.*physics\.timestep"):
            simulate(sc)
    script = scenario_script(tmp_path, table)
    assert (
        cli.main(["run", str(script), "--backend", "physics", "--out", str(tmp_path / "o"), "--quiet"]) == 2
    )
    assert_one_error_line(capsys.readouterr().err, "exit 2", "sim.record_dt", "physics.timestep")
    assert not (tmp_path / "o").exists()


def test_mixed_vehicle_models_are_refused_by_physics(sim2, tmp_path, capsys):
    table = dict(sim2.table)
    table["robots"] = [dict(r) for r in table["robots"]]
    table["robots"][1]["model"] = "ackermann"
    sc = scenario.from_table(table | {"duration": 0.5})
    for call in (physics.simulate, world.build_spec, world.effective_max_speed):
        with pytest.raises(ValueError, match=r"vehicle\.model"):
            call(sc)
    script = scenario_script(tmp_path, table | {"duration": 0.5})
    assert (
        cli.main(["run", str(script), "--backend", "physics", "--out", str(tmp_path / "o"), "--quiet"]) == 2
    )
    assert_one_error_line(capsys.readouterr().err, "exit 2", "vehicle.model")
    assert cli.main(["export", str(script), str(tmp_path / "w.xml")]) == 2
    assert_one_error_line(capsys.readouterr().err, "exit 2", "vehicle.model")
    assert not (tmp_path / "w.xml").exists()


def test_car_contacts_are_counted_where_the_paper_law_crashes() -> None:
    """Without collision avoidance (not in the paper), Sim 2's robots 1 and 3 touch at ~5.7 s in
    physics; the chassis–chassis contacts are recorded and summarized in metrics.json."""
    from carform_mj import metrics

    sc = scenario.load("paper_marching_saturated").replace(duration=8.0)
    rollout = physics.simulate(sc)
    crashes = rollout.extras["car_contacts"]
    assert crashes.shape == rollout.t.shape and crashes.dtype.kind == "i"
    summary = metrics.compute(rollout, tol=0.1)["physics"]
    assert 5.0 < summary["first_car_contact_time"] < 7.0
    assert 0 < summary["car_contact_fraction"] < 0.2


def test_without_car_contacts_the_cars_pass_through_each_other() -> None:
    """``[physics] car_contacts = false``: Sim 2's robots 1 and 3, which crash at ~5.7 s, drive
    through each other (their footprints overlap, MuJoCo reports no contact), the wheels still carry
    the weight, and a batch holding both settings runs each as its single run does."""
    sc = scenario.load("paper_marching_saturated").replace(duration=8.0)
    ghost = sc.replace(physics={"car_contacts": False})
    assert not ghost.physics.car_contacts and sc.physics.car_contacts
    model = world.assemble_scenario(ghost)[1]
    chassis = [g for g in range(model.ngeom) if model.geom_contype[g] == 2]
    assert len(chassis) == 3 and all(model.geom_conaffinity[g] == 1 for g in chassis)
    runs = physics.simulate_batch([sc, ghost], nthread=2, normal_forces=True)
    crash, through = runs
    assert crash.extras["car_contacts"].any() and not through.extras["car_contacts"].any()
    assert through.extras["chassis_distance"].min() == 0.0  # the footprints overlap
    assert metrics.compute(through, tol=0.1)["physics"]["first_car_contact_time"] is None
    load = through.extras["wheel_normal_force"][1:].sum(axis=(1, 2))  # (T,): all wheels, every sample
    assert load.mean() == pytest.approx(3 * TRICYCLE_MASS * G, rel=0.02)  # nothing sinks or floats
    single = physics.simulate(ghost)
    np.testing.assert_array_equal(single.pose, through.pose)
