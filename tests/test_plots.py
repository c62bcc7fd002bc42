"""Tests of carform_mj.plots: every figure is written, is a valid non-blank PNG, and is atomic."""

from __future__ import annotations

import threading
from pathlib import Path

import numpy as np
import pytest
from matplotlib import image as mpimg
from matplotlib.figure import Figure

from carform_mj import plots
from carform_mj.plots import paper
from carform_mj.rollout import Rollout

L3, E = 3.0, 0.5
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def circle_rollout(
    n: int = 3,
    t_len: int = 201,
    *,
    limit: float = np.pi / 8,
    marching: bool = True,
    t_end: float = 20.0,
    phase: float = 0.0,
) -> Rollout:
    """N robots on offset circles; robot 0 steers beyond ``limit`` (saturates) for part of the run."""
    t = np.linspace(0.0, t_end, t_len)
    w = 2 * np.pi / t_end
    i = np.arange(n)
    centres = np.stack([6.0 * (i % 10), 6.0 * (i // 10)], axis=-1).astype(float)
    ang = w * t[:, None] + 2 * np.pi * i / n + phase
    x = centres[:, 0] + 10.0 * np.cos(ang)
    y = centres[:, 1] + 10.0 * np.sin(ang)
    th = ang + np.pi / 2
    state = np.tile(0.2 + 0.05 * np.sin(w * t)[:, None], (1, n))
    state[:, 0] = 0.6 * np.sin(2 * w * t)  # |state| > π/8 part of the time
    steer_limit = np.full(n, limit)
    beta = np.clip(state, -steer_limit, steer_limit)
    pose = np.stack([x, y, th, beta], axis=-1)
    alpha = np.stack(
        [x + L3 * np.cos(th) + E * np.cos(th + beta), y + L3 * np.sin(th) + E * np.sin(th + beta)], axis=-1
    )
    control = np.stack([np.full_like(x, w * 10 / L3), np.gradient(beta, t, axis=0)], axis=-1)
    if marching:
        ref = np.stack([10.0 * np.cos(w * t), 10.0 * np.sin(w * t)], axis=-1)
    else:
        ref = np.full((t_len, 2), np.nan)
    decay = 5.0 * np.exp(-t)[:, None, None]
    alpha_ref = alpha + decay * np.array([1.0, -0.5])
    alpha_ref[-1, 1] = alpha[-1, 1]  # one exactly-zero error: the log panel must cope
    return Rollout(
        t=t,
        pose=pose,
        alpha=alpha,
        control=control,
        ref=ref,
        alpha_ref=alpha_ref,
        steer_state=state,
        steer_limit=steer_limit,
    )


def assert_png(path: Path) -> None:
    assert path.is_file(), path
    assert path.read_bytes()[:8] == PNG_MAGIC
    assert path.stat().st_size > 5_000, f"{path} suspiciously small"
    img = mpimg.imread(path)
    assert img.ndim == 3 and img.shape[0] >= 250 and img.shape[1] >= 350
    assert float(img[..., :3].std()) > 0.01, f"{path} looks blank"


def test_marching_figures_and_comparison_drawn_in_threads(tmp_path: Path) -> None:
    """Paper-style figures of a saturating marching rollout and a comparison of two rollouts on
    different time grids, drawn concurrently (no pyplot state shared between threads)."""
    marching = circle_rollout()
    assert marching.saturated.any() and not marching.saturated.all()
    other = circle_rollout(t_len=77, phase=0.05, limit=np.pi / 6)
    jobs = {
        "circles": lambda: plots.write_figures(
            marching, tmp_path, name="circles", mode="marching", leader=2, dpi=50
        ),
        "cmp": lambda: plots.write_comparison_figures(
            marching,
            other,
            tmp_path / "sub",
            name="cmp",
            labels=("kinematic", "physics"),
            mode="marching",
            leader=0,
            dpi=50,
        ),
    }
    results: dict[str, list[Path]] = {}
    errors: list[BaseException] = []

    def work(key: str) -> None:
        try:
            results[key] = jobs[key]()
        except BaseException as exc:  # re-raised below, in the test's thread
            errors.append(exc)

    threads = [threading.Thread(target=work, args=(key,)) for key in jobs]
    for th in threads:
        th.start()
    for th in threads:
        th.join()
    if errors:
        raise errors[0]
    assert results["circles"] == [tmp_path / f"circles_{k}.png" for k in plots.FIGURE_KINDS]
    assert results["cmp"] == [tmp_path / "sub" / f"cmp_{k}.png" for k in plots.COMPARISON_KINDS]
    for p in results["circles"] + results["cmp"]:
        assert_png(p)
    assert sorted(tmp_path.rglob("*")) == sorted([*results["circles"], tmp_path / "sub", *results["cmp"]])


def test_comparison_rejects_different_robot_counts(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="robots"):
        plots.write_comparison_figures(
            circle_rollout(3), circle_rollout(4), tmp_path, name="x", mode="formation"
        )
    assert list(tmp_path.iterdir()) == []


def test_many_robots_formation_without_reference_or_limits(tmp_path: Path) -> None:
    r = circle_rollout(n=100, t_len=101, marching=False, limit=np.inf)
    assert np.isnan(r.ref).all() and not r.saturated.any()
    paths = plots.write_figures(r, tmp_path, name="swarm", mode="formation", dpi=50)
    assert [p.name for p in paths] == [f"swarm_{k}.png" for k in plots.FIGURE_KINDS]
    for p in paths:
        assert_png(p)
    assert sorted(tmp_path.iterdir()) == sorted(paths)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"mode": "marchng"}, "mode"),
        ({"mode": "marching", "leader": 3}, "leader"),
        ({"mode": "marching", "leader": -1}, "leader"),
        ({"mode": "marching", "name": "a/b"}, "name"),
        ({"mode": "marching", "name": ""}, "name"),
    ],
)
def test_bad_arguments(tmp_path: Path, kwargs: dict, match: str) -> None:
    kwargs = {"name": "bad", **kwargs}
    with pytest.raises(ValueError, match=match):
        plots.write_figures(circle_rollout(), tmp_path, **kwargs)
    assert list(tmp_path.iterdir()) == []


def test_failure_leaves_no_partial_file(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    previous = tmp_path / "run_error.png"
    previous.write_bytes(b"previous good file")
    real_savefig = Figure.savefig
    calls = {"n": 0}

    def flaky_savefig(self: Figure, fname: Path, *args: object, **kwargs: object) -> None:
        calls["n"] += 1
        if calls["n"] == 2:
            Path(fname).write_bytes(b"partial")  # a half-written file, then a crash
            raise RuntimeError("disk full")
        return real_savefig(self, fname, *args, **kwargs)

    monkeypatch.setattr(Figure, "savefig", flaky_savefig)
    with pytest.raises(RuntimeError, match="disk full"):
        plots.write_figures(circle_rollout(), tmp_path, name="run", mode="marching", dpi=50)
    # The figure before the failure is complete; the failing one kept its previous content; no
    # temporary file and nothing after the failure.
    assert sorted(p.name for p in tmp_path.iterdir()) == ["run_error.png", "run_trajectories.png"]
    assert previous.read_bytes() == b"previous good file"
    assert (tmp_path / "run_trajectories.png").read_bytes()[:8] == PNG_MAGIC

    # A failure on the very first figure leaves nothing at all.
    fresh = tmp_path / "fresh"
    calls["n"] = 1
    with pytest.raises(RuntimeError):
        plots.write_comparison_figures(
            circle_rollout(), circle_rollout(), fresh, name="run", mode="marching", dpi=50
        )
    assert list(fresh.iterdir()) == []


def test_vehicle_geometry_recovered_from_eq6() -> None:
    l3, e = paper._vehicle_geometry(circle_rollout())
    np.testing.assert_allclose(l3, L3, atol=1e-9)
    np.testing.assert_allclose(e, E, atol=1e-9)


def test_colors_and_labels() -> None:
    assert plots.robot_labels(3, leader=2) == ["R1", "R2", "R3 (leader)"]
    c = plots.robot_colors(300)
    assert c.shape == (300, 4)
    np.testing.assert_array_equal(c[0], c[20])  # the qualitative map cycles
    assert len({tuple(row) for row in plots.robot_colors(10)}) == 10
