"""Scene, contact and controller configuration: dataclasses are the schema, ``envs/scene.toml``
holds the values (explained in docs/physics.md)."""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass, fields
from functools import cache
from pathlib import Path

__all__ = [
    "RobotConfig",
    "HoleConfig",
    "ContactConfig",
    "ControllerConfig",
    "SafetyConfig",
    "SceneConfig",
    "SCENE_FILE",
    "CHAMFER_ANGLE_RANGE",
    "load_scene_config",
]

SCENE_FILE = Path(__file__).resolve().parent.parent / "envs" / "scene.toml"


def _positive(owner: str, **values: float) -> None:
    for key, val in values.items():
        if not (isinstance(val, (int, float)) and math.isfinite(val) and val > 0):
            raise ValueError(f"{owner}.{key} must be a positive finite number, got {val!r}")


@dataclass(frozen=True)
class RobotConfig:
    armature: float = 0.1
    home_q: tuple[float, ...] = (0.0, -0.3, 0.0, -2.2, 0.0, 1.9, 0.785398)
    finger_opening: float = 0.0125
    finger_kp: float = 200.0
    finger_kd: float = 5.0
    #: Coulomb friction of joints 1-7 [N m] (MuJoCo ``frictionloss``); the wrist-sensor wrench excludes it.
    joint_friction: tuple[float, ...] = (0.0,) * 7
    #: Tilt compliance of the grasp about the TCP's x and y axes [N m/rad]; 0 = the peg is rigid in the hand.
    grasp_stiffness: float = 0.0
    grasp_damping: float = 0.05      # [N m s/rad]
    grasp_armature: float = 1.0e-4   # [kg m^2]: keeps the stiff tilt spring stable at the 1 ms step

    def __post_init__(self) -> None:
        _positive("robot", armature=self.armature, finger_kp=self.finger_kp, finger_kd=self.finger_kd)
        for name in ("grasp_stiffness", "grasp_damping", "grasp_armature"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise ValueError(f"robot.{name} must be a non-negative finite number, got {v!r}")
        if len(self.home_q) != 7:
            raise ValueError(f"robot.home_q needs 7 joint angles, got {len(self.home_q)}")
        if len(self.joint_friction) != 7 or not all(
                isinstance(v, (int, float)) and math.isfinite(v) and v >= 0 for v in self.joint_friction):
            raise ValueError("robot.joint_friction needs 7 non-negative finite values [N m], "
                             f"got {self.joint_friction!r}")


#: Allowed angle of a chamfer face from the hole axis [deg] (here and in every shape spec).
CHAMFER_ANGLE_RANGE = (10.0, 80.0)


@dataclass(frozen=True)
class HoleConfig:
    position: tuple[float, float, float] = (0.5, 0.0, 0.2)
    chamfer: float = 1.0e-3
    chamfer_angle: float = 45.0
    peg_grip_offset: float = 0.02

    def __post_init__(self) -> None:
        if len(self.position) != 3:
            raise ValueError(f"hole.position needs 3 coordinates, got {self.position!r}")
        if not (math.isfinite(self.chamfer) and self.chamfer >= 0):
            raise ValueError(f"hole.chamfer must be >= 0, got {self.chamfer!r}")
        lo, hi = CHAMFER_ANGLE_RANGE
        if not (math.isfinite(self.chamfer_angle) and lo <= self.chamfer_angle <= hi):
            raise ValueError(f"hole.chamfer_angle must lie in [{lo}, {hi}] deg, got {self.chamfer_angle!r}")


@dataclass(frozen=True)
class ContactConfig:
    friction: float = 0.3
    torsional_friction: float = 0.0
    rolling_friction: float = 0.0
    timeconst: float = 0.005
    dampratio: float = 1.0
    solimp: tuple[float, ...] = (0.95, 0.99, 0.001, 0.5, 2.0)
    peg_density: float = 2700.0
    cone: str = "elliptic"
    iterations: int = 50
    ls_iterations: int = 20

    def __post_init__(self) -> None:
        _positive("contact", timeconst=self.timeconst, dampratio=self.dampratio, peg_density=self.peg_density)
        if not (math.isfinite(self.friction) and self.friction >= 0):
            raise ValueError(f"contact.friction must be >= 0, got {self.friction!r}")
        if self.cone not in ("elliptic", "pyramidal"):
            raise ValueError(f"contact.cone must be 'elliptic' or 'pyramidal', got {self.cone!r}")
        if len(self.solimp) != 5:
            raise ValueError(f"contact.solimp needs 5 values, got {self.solimp!r}")


@dataclass(frozen=True)
class ControllerConfig:
    dt: float = 1.0e-3
    stiffness: tuple[float, ...] = (523.91,) * 6
    damping: tuple[float, ...] = (24.98,) * 6
    nullspace_stiffness: float = 10.0
    nullspace_damping: float = 2.0
    filter_cutoff: float = 30.0
    decimation: int = 10
    history_steps: int = 7

    def __post_init__(self) -> None:
        _positive("controller", dt=self.dt, filter_cutoff=self.filter_cutoff)
        if len(self.stiffness) != 6 or len(self.damping) != 6:
            raise ValueError("controller.stiffness and controller.damping need 6 values each")
        if self.filter_cutoff >= 0.5 / self.dt:
            raise ValueError(f"controller.filter_cutoff {self.filter_cutoff} Hz is above the Nyquist rate")
        if self.decimation < 1 or self.history_steps < 1:
            raise ValueError(f"controller.decimation and history_steps must be >= 1, got "
                             f"{self.decimation}, {self.history_steps}")


@dataclass(frozen=True)
class SafetyConfig:
    max_joint_velocity: float = 10.0

    def __post_init__(self) -> None:
        _positive("safety", max_joint_velocity=self.max_joint_velocity)


@dataclass(frozen=True)
class SceneConfig:
    robot: RobotConfig = RobotConfig()
    hole: HoleConfig = HoleConfig()
    contact: ContactConfig = ContactConfig()
    controller: ControllerConfig = ControllerConfig()
    safety: SafetyConfig = SafetyConfig()


def _section(cls, raw: dict, name: str):
    known = {f.name for f in fields(cls)}
    unknown = set(raw) - known
    if unknown:
        raise ValueError(f"scene config [{name}]: unknown keys {sorted(unknown)}")
    return cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in raw.items()})


@cache
def _load(path: str) -> SceneConfig:
    with open(path, "rb") as fh:
        raw = tomllib.load(fh)
    parts = {"robot": RobotConfig, "hole": HoleConfig, "contact": ContactConfig,
             "controller": ControllerConfig, "safety": SafetyConfig}
    unknown = set(raw) - set(parts)
    if unknown:
        raise ValueError(f"{path}: unknown sections {sorted(unknown)}")
    return SceneConfig(**{k: _section(cls, raw.get(k, {}), k) for k, cls in parts.items()})


def load_scene_config(path: Path | None = None) -> SceneConfig:
    """Read the scene config (default: the shipped ``envs/scene.toml``)."""
    return _load(str(path or SCENE_FILE))
