"""carform-mj: decentralized formation and marching control of car-like robots in MuJoCo."""

__version__ = "0.1.0"
