"""Former home of the physics backend, kept for one release: import :mod:`carform_mj.backends.physics`
(the rollouts) and :mod:`carform_mj.world` (the world's assembly)."""

from carform_mj.backends.physics import PhysicsError, simulate, simulate_batch
from carform_mj.world import World, build_spec, effective_max_speed
from carform_mj.world import vehicles as vehicle_params

__all__ = ["PhysicsError", "World", "build_spec", "effective_max_speed", "simulate", "simulate_batch",
           "vehicle_params"]  # fmt: skip
