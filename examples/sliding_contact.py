"""Why a sliding wheel hops under MuJoCo's friction constraint: a minimal model, no car.

A 110 kg body on three slide joints (it cannot rotate) rests on one sphere (or one box) and is pushed
sideways by a constant force of ``push·μ·m·g``. Below 1 it sticks and its contact carries m·g
steadily; above 1 it slides, and MuJoCo's contact alternates between no load and spikes of many
times m·g while the body hops. The mechanism (docs/physics.md, "Why a sliding contact hops"):
MuJoCo's soft contact solves a convex problem whose optimality condition puts the constraint-space
acceleration residual in the friction cone's dual cone, so while the friction force sits on the
cone's boundary the normal residual is μ times the tangential one: the solver pushes the body off
the floor. With ``condim = 1`` and the friction applied as an external force (the slip tyre's
way, :mod:`carform_mj.tyres`) the contact carries the load steadily.

    python examples/sliding_contact.py            # every case, one line each
    python examples/sliding_contact.py --first    # the first sliding steps of one case

:func:`slide` returns the numbers that ``tests/test_sliding_contact.py`` checks.
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass

import mujoco
import numpy as np

MASS = 110.0  # [kg] about a quarter of the tricycle (models/README.md)
GRAVITY = 9.81  # [m/s²] MuJoCo's default
DT = 0.002  # [s] the physics backend's default step
SETTLE = 500  # steps of DT at rest before the push (1 s)

XML = """<mujoco>
  <option timestep="{dt}" cone="{cone}" impratio="{impratio}"/>
  <worldbody>
    <geom type="plane" size="500 500 0.1" friction="{mu} 0.005 0.0001" condim="{condim}"/>
    <body name="body" pos="0 0 0.35">
      <joint type="slide" axis="1 0 0"/>
      <joint type="slide" axis="0 1 0"/>
      <joint type="slide" axis="0 0 1"/>
      <geom type="{geom}" size="{size}" mass="{mass}" friction="{mu} 0.005 0.0001" condim="{condim}"/>
    </body>
  </worldbody>
</mujoco>"""

SIZES = {"sphere": "0.35", "box": "0.3 0.3 0.35"}


@dataclass(frozen=True)
class Slide:
    """What the contact did over the pushed steps.

    Attributes:
        unloaded: share of steps whose contacts carry no normal force.
        normal_std: the normal force's standard deviation over m·g.
        first_normal: the normal force at the first pushed step over m·g (1 for a contact that only
            carries the weight).
        first_lift: the body's vertical acceleration at the first pushed step [m/s²] (0 at rest).
        rise: the body's vertical excursion over the pushed steps [m].
        speed: the body's final sideways speed [m/s].
        coulomb: Coulomb's sideways speed for the same push and time [m/s].
    """

    unloaded: float
    normal_std: float
    first_normal: float
    first_lift: float
    rise: float
    speed: float
    coulomb: float


def model(
    *, geom: str = "sphere", mu: float = 1.0, cone: str = "elliptic", impratio: float = 1.0, condim: int = 3
) -> mujoco.MjModel:
    """The minimal model: one body of :data:`MASS` on a ``geom`` ("sphere" or "box") on a plane."""
    xml = XML.format(
        dt=DT, cone=cone, impratio=impratio, mu=mu, geom=geom, size=SIZES[geom], mass=MASS, condim=condim
    )
    return mujoco.MjModel.from_xml_string(xml)


def normal_force(m: mujoco.MjModel, d: mujoco.MjData) -> float:
    """The sum of the normal forces of ``d``'s contacts [N]."""
    f6 = np.zeros(6)
    total = 0.0
    for i in range(d.ncon):
        mujoco.mj_contactForce(m, d, i, f6)
        total += f6[0]
    return total


def settled(m: mujoco.MjModel) -> mujoco.MjData:
    """``m``'s data after :data:`SETTLE` steps at rest."""
    d = mujoco.MjData(m)
    for _ in range(SETTLE):
        mujoco.mj_step(m, d)
    return d


def slide(
    *,
    geom: str = "sphere",
    mu: float = 1.0,
    push: float = 1.5,
    cone: str = "elliptic",
    impratio: float = 1.0,
    applied_friction: bool = False,
    steps: int = 1000,
) -> Slide:
    """Settle the body for 1 s, then push it sideways with ``push·μ·m·g`` for ``steps`` steps.

    Args:
        geom: "sphere" or "box".
        mu: the sliding friction coefficient.
        push: the sideways force over μ·m·g (below 1 the body sticks).
        cone: MuJoCo's friction cone, "elliptic" or "pyramidal".
        impratio: MuJoCo's ratio of friction to normal constraint impedance.
        applied_friction: a frictionless (condim 1) contact, with Coulomb's friction applied as an
            external force against the sliding velocity (regularized below 0.1 m/s), as the slip tyre
            applies its forces.
        steps: pushed steps of :data:`DT`.

    Returns:
        The contact's statistics over the pushed steps.
    """
    m = model(geom=geom, mu=mu, cone=cone, impratio=impratio, condim=1 if applied_friction else 3)
    d = settled(m)
    weight = MASS * GRAVITY
    normal, z = np.empty(steps), np.empty(steps)
    first_normal = first_lift = 0.0
    load = weight
    for k in range(steps):
        d.xfrc_applied[1, :3] = (0.0, push * mu * weight, 0.0)
        if applied_friction:
            v = d.qvel[:2]
            d.xfrc_applied[1, :2] -= mu * load * v / max(float(np.hypot(*v)), 0.1)
        mujoco.mj_forward(m, d)
        if k == 0:
            first_normal, first_lift = float(normal_force(m, d) / weight), float(d.qacc[2])
        mujoco.mj_step(m, d)
        normal[k], z[k] = normal_force(m, d), d.qpos[2]
        load = normal[k]
    coulomb = max(push - 1.0, 0.0) * mu * GRAVITY * steps * DT
    return Slide(
        unloaded=float(np.mean(normal < 1e-6 * weight)),
        normal_std=float(normal.std() / weight),
        first_normal=first_normal,
        first_lift=first_lift,
        rise=float(z.max() - z.min()),
        speed=float(d.qvel[1]),
        coulomb=coulomb,
    )


def first_steps(*, mu: float = 1.0, push: float = 1.5, n: int = 12) -> None:
    """Print the contact's normal and friction forces over the first ``n`` pushed steps."""
    m = model(mu=mu)
    d = settled(m)
    weight = MASS * GRAVITY
    d.xfrc_applied[1, 1] = push * mu * weight
    f6 = np.zeros(6)
    for k in range(n):
        mujoco.mj_forward(m, d)
        fn = ft = 0.0
        for i in range(d.ncon):
            mujoco.mj_contactForce(m, d, i, f6)
            fn, ft = fn + f6[0], ft + float(np.hypot(f6[1], f6[2]))
        ratio = f"{ft / (mu * fn):.2f}" if fn > 0 else "  - "
        print(
            f"step {k:2d}: contacts {d.ncon}  normal {fn / weight:4.2f} m·g  friction/(μ·normal) {ratio}  "
            f"vertical acceleration {d.qacc[2]:+6.2f} m/s²  sideways speed {d.qvel[1]:.3f} m/s"
        )
        mujoco.mj_step(m, d)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--first", action="store_true", help="trace the first sliding steps of one case")
    if parser.parse_args().first:
        first_steps()
        return
    for geom in SIZES:
        for mu in (0.3, 1.0):
            for push in (0.9, 1.1, 1.5):
                s = slide(geom=geom, mu=mu, push=push)
                print(
                    f"{geom:6s} μ {mu} push {push} μ·m·g: unloaded {s.unloaded:4.0%}, "
                    f"std {s.normal_std:4.2f} m·g, first step {s.first_normal:4.2f} m·g, "
                    f"rise {1000 * s.rise:5.1f} mm, speed {s.speed:5.2f} m/s (Coulomb {s.coulomb:.2f})"
                )
    s = slide(applied_friction=True)
    print(
        f"sphere μ 1.0 push 1.5 μ·m·g, condim 1 + applied friction: unloaded {s.unloaded:.0%}, "
        f"std {s.normal_std:.2f} m·g, speed {s.speed:.2f} m/s (Coulomb {s.coulomb:.2f})"
    )


if __name__ == "__main__":
    main()
