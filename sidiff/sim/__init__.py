"""The simulation: one simulator core (:mod:`sidiff.sim.core`) over a declared physics-backend protocol
(:mod:`sidiff.sim.backend`), with MuJoCo C (:mod:`sidiff.sim.mujoco_c`) and MuJoCo Warp
(:mod:`sidiff.sim.mujoco_warp`) side by side, and CUDA graphs of the policy tick (:mod:`sidiff.sim.graphs`).

    sim = make_sim("cuboid", num_envs=4)                       # MuJoCo C on the CPU
    sim = make_sim("cuboid", num_envs=4096, device="cuda")     # MuJoCo Warp on the GPU (the fused step)
"""

from sidiff.sim.backend import BACKENDS, PhysicsBackend
from sidiff.sim.core import (
    GRAPH_MODES,
    PegInHoleSim,
    PegInHoleSimWarp,
    Signals,
    SimulationBlowUp,
    make_backend,
    make_sim,
    resolve_backend,
    resolve_fused,
)

__all__ = ["BACKENDS", "GRAPH_MODES", "PegInHoleSim", "PegInHoleSimWarp", "PhysicsBackend", "Signals",
           "SimulationBlowUp", "make_backend", "make_sim", "resolve_backend", "resolve_fused"]
