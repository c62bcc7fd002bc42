"""MuJoCo's sliding contact, recorded on the minimal model of ``examples/sliding_contact.py``: a body
that slides under the friction constraint hops (the reason the default tyre is the slip tyre,
docs/physics.md), one that sticks does not, and a frictionless contact with applied friction
carries its load steadily while it slides."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import pytest

_PATH = Path(__file__).resolve().parents[1] / "examples" / "sliding_contact.py"
_SPEC = importlib.util.spec_from_file_location("sliding_contact", _PATH)
assert _SPEC is not None and _SPEC.loader is not None
sliding_contact = importlib.util.module_from_spec(_SPEC)
sys.modules[_SPEC.name] = sliding_contact  # dataclasses look their module up there
_SPEC.loader.exec_module(sliding_contact)


@pytest.mark.parametrize("geom", ["sphere", "box"])
@pytest.mark.parametrize("cone", ["elliptic", "pyramidal"])
def test_a_sliding_contact_lifts_the_body_and_hops(geom: str, cone: str) -> None:
    s = sliding_contact.slide(geom=geom, cone=cone, mu=1.0, push=1.5)
    # The first sliding step: the normal force already exceeds the weight, and the body accelerates
    # off the floor, though nothing but gravity and the contact acts vertically.
    assert s.first_normal > 1.05 and s.first_lift > 0.5
    assert s.unloaded > 0.5 and s.normal_std > 2.0  # no load most of the time, spikes between
    assert s.rise > 2e-3
    assert s.speed == pytest.approx(s.coulomb, rel=0.15)  # on average about Coulomb's body


@pytest.mark.parametrize("impratio", [1.0, 10.0])
def test_neither_the_cone_nor_impratio_removes_the_hop(impratio: float) -> None:
    assert sliding_contact.slide(impratio=impratio, mu=0.3, push=1.5).unloaded > 0.3


@pytest.mark.parametrize("geom", ["sphere", "box"])
def test_a_sticking_contact_carries_the_weight_steadily(geom: str) -> None:
    s = sliding_contact.slide(geom=geom, mu=1.0, push=0.9)
    assert s.unloaded == 0.0 and s.normal_std < 0.01 and s.rise < 1e-5 and abs(s.speed) < 0.05


def test_applied_friction_on_a_frictionless_contact_slides_without_hopping() -> None:
    s = sliding_contact.slide(mu=1.0, push=1.5, applied_friction=True)
    assert s.unloaded == 0.0 and s.normal_std < 0.01 and s.rise < 1e-4
    assert s.speed == pytest.approx(s.coulomb, rel=0.02)
