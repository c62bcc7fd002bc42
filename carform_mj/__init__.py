"""carform-mj: decentralized formation and marching control of car-like robots in MuJoCo."""

from carform_mj import gym_registration as _gym_registration

__version__ = "0.1.0"

# The gymnasium ids carform/Formation-v0 and carform/Marching-v0 (docs/envs.md): registered now if
# gymnasium is loaded, else as soon as it is; imports neither gymnasium nor dm_control.
_gym_registration.register_when_imported()
