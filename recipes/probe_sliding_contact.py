"""Probe (not a test): does MuJoCo's sliding friction obey Coulomb's law? (docs/results.md, finding 1)

A 35 x 25 x 60 mm box (3 kg) rests on a slab, pressed down with 7 N and pulled sideways with 8 N
through a spring-damper of the controller's gains (524 N/m, 25 N s/m; rotations held by 524 N m/rad).
Per friction and option it prints the share of 1 ms steps with a contact while the box slides, the
mean friction force over the sliding steps divided by mu times the mean normal force, and the x travel,
next to an ideal Coulomb mass-spring-damper integrated at 10 us (no contact model at all).

    python recipes/probe_sliding_contact.py
"""

from __future__ import annotations

import argparse

import mujoco
import numpy as np

from sidiff.cli import run_recipe

_XML = """<mujoco><option timestep="{dt}" cone="{cone}" impratio="{impratio}" noslip_iterations="{noslip}"
 iterations="50" ls_iterations="20" gravity="0 0 0"/>
<default><geom friction="{mu} 0 0" solref="0.005 1" solimp="0.95 0.99 0.001 0.5 2"/></default>
<worldbody><geom type="box" size="0.5 0.5 0.005" pos="0 0 -0.005"/>
<body pos="0 0 0.03"><freejoint/><inertial pos="0 0 0.02" mass="3" diaginertia="0.02 0.02 0.02"/>
<geom type="box" size="0.0175 0.0125 0.03"/></body></worldbody></mujoco>"""
_MASS, _K, _C, _PRESS = 3.0, 524.0, 25.0, 7.0


def contact_share(mu: float, *, cone: str = "elliptic", impratio: float = 1.0, noslip: int = 0,
                  dt: float = 0.001, push: float = 8.0, seconds: float = 1.5) -> tuple[float, float, float]:
    """(share of sliding steps in contact, mean friction / (mu mean normal force) while sliding, x travel [m])."""
    m = mujoco.MjModel.from_xml_string(_XML.format(dt=dt, cone=cone, impratio=impratio, noslip=noslip, mu=mu))
    d = mujoco.MjData(m)
    p0 = d.qpos[:3].copy()
    rot = np.zeros(3)
    force = np.zeros(6)

    def drive(fx: float) -> None:
        mujoco.mju_quat2Vel(rot, d.qpos[3:7], 1.0)
        f = _K * (p0 - d.qpos[:3]) - _C * d.qvel[:3] + np.array([fx, 0.0, -_PRESS])
        f[2] = -_PRESS - _C * d.qvel[2]
        d.xfrc_applied[1] = [*f, *(-_K * rot - _C * d.qvel[3:6])]

    for _ in range(int(0.3 / dt)):
        drive(0.0)
        mujoco.mj_step(m, d)
    closed, normal, friction, sliding = 0, 0.0, 0.0, 0
    for _ in range(int(seconds / dt)):
        drive(push)
        mujoco.mj_step(m, d)
        if abs(d.qvel[0]) < 1e-3:
            continue
        sliding += 1
        closed += d.ncon > 0
        tangential = np.zeros(2)
        for i in range(d.ncon):
            mujoco.mj_contactForce(m, d, i, force)  # contact frame: normal first
            normal += force[0]
            tangential += force[1:3]
        friction += float(np.linalg.norm(tangential))
    ratio = friction / (mu * normal) if mu > 0 and normal > 0 else float("nan")
    return closed / max(sliding, 1), ratio, float(d.qpos[0] - p0[0])


def coulomb_travel(mu: float, push: float = 8.0, seconds: float = 1.5, dt: float = 1.0e-5) -> float:
    """x travel [m] of the ideal model: m x'' = push - k x - c x' - mu N sign(x'), sticking when it can."""
    x = v = 0.0
    fr = mu * _PRESS
    for _ in range(int(seconds / dt)):
        f = push - _K * x - _C * v
        if abs(v) < 1e-6 and abs(f) <= fr:
            v = 0.0
            continue
        v += (f - fr * np.sign(v if v != 0.0 else f)) / _MASS * dt
        x += v * dt
    return x


def main(argv: list[str] | None = None) -> None:
    argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter).parse_args(argv)
    print(f"MuJoCo {mujoco.__version__}")
    print("| case | sliding steps in contact | friction / (mu N) | x travel [mm] | ideal Coulomb [mm] |")
    print("|---|---:|---:|---:|---:|")
    cases = [("mu 0", {"mu": 0.0}), ("mu 0.3", {"mu": 0.3}), ("mu 0.3, pyramidal", {"mu": 0.3, "cone": "pyramidal"}),
             ("mu 0.3, impratio 100", {"mu": 0.3, "impratio": 100.0}), ("mu 0.3, noslip 20", {"mu": 0.3, "noslip": 20}),
             ("mu 0.3, 0.25 ms step", {"mu": 0.3, "dt": 0.00025}), ("mu 0.6", {"mu": 0.6})]
    for name, kw in cases:
        share, ratio, travel = contact_share(**kw)
        ideal = coulomb_travel(kw["mu"])
        print(f"| {name} | {100 * share:.1f} % | {ratio:.2f} | {1e3 * travel:.2f} | {1e3 * ideal:.2f} |")


if __name__ == "__main__":
    run_recipe(main)
