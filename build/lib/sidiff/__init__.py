"""sidiff: force-domain diffusion policies for search and high-precision insertion (SI-Diff).

Importing ``sidiff`` is cheap: Newton, Warp and MuJoCo load only when a simulation is built.
"""

from __future__ import annotations

from importlib import import_module
from typing import TYPE_CHECKING

__version__ = "0.1.0"

_LAZY = {
    "ShapeSpec": "sidiff.shapes",
    "ShapeSpecError": "sidiff.shapes",
    "load_shape": "sidiff.shapes",
    "available_shapes": "sidiff.shapes",
    "SceneConfig": "sidiff.config",
    "load_scene_config": "sidiff.config",
    "ArmKinematics": "sidiff.kinematics",
    "LowPassFilter": "sidiff.controller",
    "TaskConfig": "sidiff.config",
    "load_task_config": "sidiff.config",
    "PegInHoleSim": "sidiff.sim",
    "PegInHoleSimWarp": "sidiff.sim",
    "make_sim": "sidiff.sim",
    "SimulationBlowUp": "sidiff.sim",
    "OBS_KEYS": "sidiff.layout",
    "PegInHoleEnv": "sidiff.env",
    "make_policy": "sidiff.policies",
    "RerunRecorder": "sidiff.viz",
    "ForceDiffusionPolicy": "sidiff.diffusion",
    "DiffusionConfig": "sidiff.diffusion",
    "BalancedModeSampler": "sidiff.sampler",
}

__all__ = [
    "ShapeSpec", "ShapeSpecError", "load_shape", "available_shapes", "SceneConfig", "load_scene_config",
    "TaskConfig", "load_task_config", "ArmKinematics", "LowPassFilter", "PegInHoleSim", "PegInHoleSimWarp",
    "make_sim", "SimulationBlowUp", "OBS_KEYS", "PegInHoleEnv", "make_policy", "RerunRecorder",
    "ForceDiffusionPolicy", "DiffusionConfig", "BalancedModeSampler", "__version__",
]

if TYPE_CHECKING:  # pragma: no cover
    from sidiff.config import SceneConfig, TaskConfig, load_scene_config, load_task_config
    from sidiff.controller import LowPassFilter
    from sidiff.diffusion import DiffusionConfig, ForceDiffusionPolicy
    from sidiff.env import PegInHoleEnv
    from sidiff.kinematics import ArmKinematics
    from sidiff.layout import OBS_KEYS
    from sidiff.policies import make_policy
    from sidiff.sampler import BalancedModeSampler
    from sidiff.shapes import ShapeSpec, ShapeSpecError, available_shapes, load_shape
    from sidiff.sim import PegInHoleSim, PegInHoleSimWarp, SimulationBlowUp, make_sim
    from sidiff.viz import RerunRecorder


def __getattr__(name: str):
    if name in _LAZY:
        return getattr(import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'sidiff' has no attribute {name!r}")
