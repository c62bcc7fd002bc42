"""MuJoCo worlds with the slip tyre, shared by the tyre and dynamic-body tests (a helper module,
not a test module: pytest puts tests/ on the path)."""

from __future__ import annotations

from collections.abc import Sequence

import mujoco
import numpy as np

from carform_mj import tyres, world
from carform_mj.backends import physics
from carform_mj.vehicle import Vehicle

VEHICLE1 = (20.89, 1.0489)  # commonroad's vehicle1 tyre: C_S = -p_ky1/p_dy1 [1/rad], μ = p_dy1


def slip_world(vehicles: Sequence[Vehicle], poses: np.ndarray, friction: float = VEHICLE1[1]) -> world.World:
    """The world of ``vehicles`` at ``poses`` (N, 4) with the slip tyre's frictionless wheel
    contacts, at its home keyframe."""
    spec, m = world.assemble(list(vehicles), poses, friction=friction, tyre="slip")
    d = mujoco.MjData(m)
    world.reset_home(m, d)
    return world.World(spec, m, d, world.WorldIndex.from_model(m, list(vehicles)))


def slip_sim(
    w: world.World, stiffness: float = VEHICLE1[0], friction: float = VEHICLE1[1]
) -> physics.SingleSim:
    """A single-world stepper of ``w`` whose tyres are the slip tyre of C_S ``stiffness`` and μ
    ``friction``."""
    sim = physics.SingleSim(w)
    sim.use_tyres(tyres.SlipTyres([w.model], [w.index], [stiffness], [friction], w.model.opt.timestep))
    return sim
