"""The default physics car keeps its wheels on the ground: every wheel carries load in at least 99 % of
the recorded samples, in Sim 2's saturated start and while the steering swings stop to stop. The
contact tyre (MuJoCo's friction constraint) hops in both, as its sliding contacts do on the minimal
model of ``examples/sliding_contact.py``."""

from __future__ import annotations

import math

import numpy as np
import pytest

from carform_mj import scenario
from carform_mj.backends import physics

LOADED = 0.99  # the share of samples every wheel must carry load in


def loaded_share(sc: scenario.Scenario) -> np.ndarray:
    """Per robot and wheel, the share of recorded samples with a positive normal force, (N, W)."""
    normal = physics.simulate(sc).extras["wheel_normal_force"]
    return (normal > 0.0).mean(axis=0)


def sim2_start(tyre: str | None) -> scenario.Scenario:
    """Sim 2's first 20 s, saturated throughout, with ``tyre`` (None: the default)."""
    sc = scenario.load("paper_marching_saturated").replace(duration=20.0)
    return sc if tyre is None else sc.replace(physics={**sc.table.get("physics", {}), "tyre": tyre})


def steering_swing(tyre: str | None) -> scenario.Scenario:
    """One tricycle open loop: up to 5 m/s in 2 s, then the steering target switched between ±π/8
    every 100 ms (the front wheel swings almost stop to stop) for 4 s."""
    rows = [{"t": 0.0, "speed": 2.5, "steer": 0.0}, {"t": 1.0, "speed": 5.0, "steer": 0.0}]
    rows += [{"t": 2.0 + 0.1 * k, "speed": 5.0, "steer": (-1) ** k * math.pi / 8} for k in range(40)]
    table = {
        "name": "steering_swing",
        "duration": 6.0,
        "control": {"mode": "open_loop", "inputs": rows},
        "robots": [{"pose": [0.0, 0.0, 0.0, 0.0]}],
    }
    if tyre is not None:
        table["physics"] = {"tyre": tyre}
    return scenario.from_table(table)


def test_the_default_tyre_is_the_slip_tyre() -> None:
    assert scenario.load("paper_marching_saturated").physics.tyre == "slip"


@pytest.mark.parametrize("case", [sim2_start, steering_swing], ids=["sim2_start", "steering_swing"])
def test_every_wheel_of_the_default_car_stays_loaded(case) -> None:
    share = loaded_share(case(None))
    assert share.min() >= LOADED, f"a wheel carries no load in {1 - share.min():.1%} of the samples"


@pytest.mark.parametrize("case", [sim2_start, steering_swing], ids=["sim2_start", "steering_swing"])
def test_the_contact_tyre_front_wheel_hops(case) -> None:
    share = loaded_share(case("contact"))
    assert share[:, 0].min() < 0.9  # some front wheel is unloaded in over a tenth of the samples
