"""Former home of the kinematic backend, kept for one release: import :mod:`carform_mj.backends.kinematic`.

``carform_mj.kinematic.simulate`` is the integrator on controllers and initial states
(:func:`carform_mj.backends.kinematic.integrate`); the scenario-level interface is
:func:`carform_mj.backends.kinematic.simulate`.
"""

from carform_mj.backends.kinematic import DEFAULT_DT, DEFAULT_RECORD_DT, KinematicResult
from carform_mj.backends.kinematic import integrate as simulate
from carform_mj.kernels import SCRATCH, CompiledLaw

__all__ = ["DEFAULT_DT", "DEFAULT_RECORD_DT", "SCRATCH", "CompiledLaw", "KinematicResult", "simulate"]
