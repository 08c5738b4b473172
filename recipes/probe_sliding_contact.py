"""Probe (not a test): does a sliding contact stay closed in plain MuJoCo? (docs/teachers.md, finding 1)

A 35 x 25 x 60 mm box (3 kg) rests on a slab, pressed down with 7 N and pulled sideways with 8 N
through a spring-damper of the controller's gains (524 N/m, 25 N s/m; rotations held by 524 N m/rad).
Prints the share of 1 ms steps with at least one contact while it slides, per friction and option.

    python recipes/probe_sliding_contact.py
"""

from __future__ import annotations

import argparse

import mujoco
import numpy as np

_XML = """<mujoco><option timestep="{dt}" cone="{cone}" impratio="{impratio}" noslip_iterations="{noslip}"
 iterations="50" ls_iterations="20" gravity="0 0 0"/>
<default><geom friction="{mu} 0 0" solref="0.005 1" solimp="0.95 0.99 0.001 0.5 2"/></default>
<worldbody><geom type="box" size="0.5 0.5 0.005" pos="0 0 -0.005"/>
<body pos="0 0 0.03"><freejoint/><inertial pos="0 0 0.02" mass="3" diaginertia="0.02 0.02 0.02"/>
<geom type="box" size="0.0175 0.0125 0.03"/></body></worldbody></mujoco>"""


def contact_share(mu: float, *, cone: str = "elliptic", impratio: float = 1.0, noslip: int = 0,
                  dt: float = 0.001, push: float = 8.0, seconds: float = 1.5) -> tuple[float, float]:
    """(share of steps in contact while pushed sideways, x travel [m])."""
    m = mujoco.MjModel.from_xml_string(_XML.format(dt=dt, cone=cone, impratio=impratio, noslip=noslip, mu=mu))
    d = mujoco.MjData(m)
    p0 = d.qpos[:3].copy()
    rot = np.zeros(3)

    def drive(fx: float) -> None:
        mujoco.mju_quat2Vel(rot, d.qpos[3:7], 1.0)
        f = 524.0 * (p0 - d.qpos[:3]) - 25.0 * d.qvel[:3] + np.array([fx, 0.0, -7.0])
        f[2] = -7.0 - 25.0 * d.qvel[2]
        d.xfrc_applied[1] = [*f, *(-524.0 * rot - 25.0 * d.qvel[3:6])]

    for _ in range(int(0.3 / dt)):
        drive(0.0)
        mujoco.mj_step(m, d)
    steps = int(seconds / dt)
    closed = 0
    for _ in range(steps):
        drive(push)
        mujoco.mj_step(m, d)
        closed += d.ncon > 0
    return closed / steps, float(d.qpos[0] - p0[0])


def main(argv: list[str] | None = None) -> None:
    argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter).parse_args(argv)
    print(f"MuJoCo {mujoco.__version__}")
    print("| case | steps in contact | x travel [mm] |")
    print("|---|---:|---:|")
    cases = [("mu 0", {"mu": 0.0}), ("mu 0.3", {"mu": 0.3}), ("mu 0.3, pyramidal", {"mu": 0.3, "cone": "pyramidal"}),
             ("mu 0.3, impratio 100", {"mu": 0.3, "impratio": 100.0}), ("mu 0.3, noslip 20", {"mu": 0.3, "noslip": 20}),
             ("mu 0.3, 0.25 ms step", {"mu": 0.3, "dt": 0.00025})]
    for name, kw in cases:
        share, travel = contact_share(**kw)
        print(f"| {name} | {100 * share:.1f} % | {1e3 * travel:.2f} |")


if __name__ == "__main__":
    main()
