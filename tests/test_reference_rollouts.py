"""Rollouts bitwise equal to a stored reference: every backend, both tyres, 2 to 30 cars, avoidance on.

Each case is a shipped scenario, shortened, with its tyre set explicitly, so that a change of a
default shows here only where it changes a result. The digest covers every array of the rollout
(core fields and diagnostics: names, dtypes, shapes and bytes). ``tests/reference_rollouts.json``
holds the digests; a commit that changes one says why and rewrites the file with

    python tests/test_reference_rollouts.py --write
"""

from __future__ import annotations

import hashlib
import json
import sys
from pathlib import Path

import pytest

from carform_mj import backends, scenario
from carform_mj.rollout import Rollout

REFERENCE = Path(__file__).with_name("reference_rollouts.json")

# name: (scenario, backend, duration [s], changes to the scenario's tables)
CASES: dict[str, tuple[str, str, float, dict[str, dict]]] = {
    "sim2_kinematic": ("paper_marching_saturated", "kinematic", 20.0, {}),
    "sim2_physics_contact": ("paper_marching_saturated", "physics", 3.0, {"physics": {"tyre": "contact"}}),
    "sim2_physics_slip": ("paper_marching_saturated", "physics", 3.0, {"physics": {"tyre": "slip"}}),
    "sim2_actuated_rolling": ("paper_marching_saturated", "actuated", 10.0, {"physics": {"tyre": "contact"}}),
    "sim2_actuated_dynamic": ("paper_marching_saturated", "actuated", 5.0, {"physics": {"tyre": "slip"}}),
    "swap_physics_contact_avoidance": ("head_on_swap", "physics", 4.0, {"physics": {"tyre": "contact"}}),
    "swap_physics_slip_avoidance": ("head_on_swap", "physics", 4.0, {"physics": {"tyre": "slip"}}),
    "grid30_physics_contact": ("group_grid_30", "physics", 1.0, {"physics": {"tyre": "contact"}}),
    "grid30_physics_slip": ("group_grid_30", "physics", 1.0, {"physics": {"tyre": "slip"}}),
}


def digest(rollout: Rollout) -> str:
    """SHA-256 over every array of ``rollout``: name, dtype, shape and bytes, in a fixed order."""
    h = hashlib.sha256()
    for name, array in rollout.arrays().items():
        h.update(f"{name}:{array.dtype.str}:{array.shape};".encode())
        h.update(array.tobytes())
    return h.hexdigest()


def run(case: str) -> Rollout:
    """The rollout of ``case`` (:data:`CASES`)."""
    name, backend, duration, changes = CASES[case]
    sc = scenario.load(name)
    tables = {key: {**sc.table.get(key, {}), **value} for key, value in changes.items()}
    return backends.get(backend).simulate(sc.replace(duration=duration, **tables))


@pytest.mark.parametrize("case", sorted(CASES))
def test_rollout_equals_its_reference_bitwise(case: str) -> None:
    reference = json.loads(REFERENCE.read_text())
    assert digest(run(case)) == reference[case], f"{case}: the rollout changed (see this module's docstring)"


def test_the_reference_covers_every_case() -> None:
    assert sorted(json.loads(REFERENCE.read_text())) == sorted(CASES)


if __name__ == "__main__":
    if sys.argv[1:] != ["--write"]:
        sys.exit("usage: python tests/test_reference_rollouts.py --write")
    REFERENCE.write_text(json.dumps({case: digest(run(case)) for case in sorted(CASES)}, indent=2) + "\n")
    print(f"wrote {REFERENCE}")
