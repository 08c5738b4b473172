"""Scene, contact and controller configuration: dataclasses are the schema, ``envs/scene.toml``
holds the values (explained in docs/physics.md)."""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass, fields, replace
from functools import cache
from pathlib import Path

__all__ = [
    "RobotConfig",
    "HoleConfig",
    "ContactConfig",
    "ControllerConfig",
    "SafetyConfig",
    "SensorConfig",
    "PoseErrorConfig",
    "SceneConfig",
    "TaskConfig",
    "ProtocolConfig",
    "ENVS_DIR",
    "SCENE_FILE",
    "TASK_FILE",
    "CHAMFER_ANGLE_RANGE",
    "INSERTION_Z_MODES",
    "load_scene_config",
    "override_scene",
    "scene_record",
    "scene_differences",
    "load_task_config",
    "load_protocol_config",
]

#: Folder of the shipped data files (scene, task, shapes). It is package data, inside the installed package;
#: in a source checkout the top-level ``envs/`` is a link to it, the place to read and edit them.
ENVS_DIR = Path(__file__).resolve().parent / "envs"
SCENE_FILE = ENVS_DIR / "scene.toml"
TASK_FILE = ENVS_DIR / "task.toml"


def _positive(owner: str, **values: float) -> None:
    for key, val in values.items():
        if not (isinstance(val, (int, float)) and math.isfinite(val) and val > 0):
            raise ValueError(f"{owner}.{key} must be a positive finite number, got {val!r}")


#: The joint friction models of ``[robot].joint_friction_model``.
JOINT_FRICTION_MODELS = ("coulomb", "sigmoid")


@dataclass(frozen=True)
class RobotConfig:
    armature: float = 0.1
    home_q: tuple[float, ...] = (0.0, -0.3, 0.0, -2.2, 0.0, 1.9, 0.785398)
    finger_opening: float = 0.0125
    finger_kp: float = 200.0
    finger_kd: float = 5.0
    #: Coulomb friction of joints 1-7 [N m] (MuJoCo ``frictionloss``); the wrist-sensor wrench excludes it.
    #: Under ``joint_friction_model = "sigmoid"`` the same numbers are the sigmoid's amplitude phi_1.
    joint_friction: tuple[float, ...] = (0.0,) * 7
    #: ``"coulomb"``: MuJoCo's friction loss (a constraint: stiction up to ``joint_friction``, then that
    #: torque at any speed). ``"sigmoid"``: the speed-dependent model Gaz et al. (RA-L 2019) identified on
    #: the Panda, tau_f(qd) = phi_1 [s(phi_2 (qd + phi_3)) - s(phi_2 phi_3)] with s the logistic function,
    #: applied as a joint torque from the step's start velocity (no stiction; about viscous below 1/phi_2).
    joint_friction_model: str = "coulomb"
    #: phi_2 of joints 1-7 [s/rad] (Gaz et al.'s identified values); used by the sigmoid model only.
    joint_friction_rate: tuple[float, ...] = (5.1181, 9.0657, 10.136, 5.5903, 8.3469, 17.133, 10.336)
    #: phi_3 of joints 1-7 [rad/s] (Gaz et al.'s identified values); used by the sigmoid model only.
    joint_friction_offset: tuple[float, ...] = (0.039533, 0.025882, -0.04607, 0.036194, 0.026226, -0.021047,
                                                0.0035526)
    #: Viscous damping of joints 1-7 [N m s/rad] (MuJoCo ``dof_damping``, through Newton's ``joint_damping``);
    #: the default is the Panda URDF's 0.003. Like the joint friction, the wrist-sensor wrench excludes it.
    joint_damping: tuple[float, ...] = (0.003,) * 7
    #: Tilt compliance of the grasp about the TCP's x and y axes [N m/rad]; 0 = the peg is rigid in the hand.
    grasp_stiffness: float = 0.0
    grasp_damping: float = 0.05      # [N m s/rad]
    grasp_armature: float = 1.0e-4   # [kg m^2]: keeps the stiff tilt spring stable at the 1 ms step
    #: Compliance of the grasp along the TCP's z axis [N/m] (the finger pads in shear); 0 = the peg does not
    #: slide in the hand. Needs a compliant tilt (``grasp_stiffness > 0``).
    grasp_slide_stiffness: float = 0.0
    grasp_slide_damping: float = 20.0  # [N s/m]
    #: Torque limits of joints 1-7 [N m] (the Panda's datasheet); the controller clips its command to them.
    effort_limit: tuple[float, ...] = (87.0, 87.0, 87.0, 87.0, 12.0, 12.0, 12.0)

    def __post_init__(self) -> None:
        _positive("robot", armature=self.armature, finger_kp=self.finger_kp, finger_kd=self.finger_kd)
        for name in ("grasp_stiffness", "grasp_damping", "grasp_armature", "grasp_slide_stiffness",
                     "grasp_slide_damping"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise ValueError(f"robot.{name} must be a non-negative finite number, got {v!r}")
        if self.grasp_slide_stiffness > 0 and self.grasp_stiffness <= 0:
            raise ValueError(f"robot.grasp_slide_stiffness = {self.grasp_slide_stiffness} needs a compliant grasp "
                             "tilt (robot.grasp_stiffness > 0)")
        _vector("robot", "effort_limit", self.effort_limit, 7)
        if len(self.home_q) != 7:
            raise ValueError(f"robot.home_q needs 7 joint angles, got {len(self.home_q)}")
        _vector("robot", "joint_friction", self.joint_friction, 7, positive=False)
        _vector("robot", "joint_damping", self.joint_damping, 7, positive=False)
        if self.joint_friction_model not in JOINT_FRICTION_MODELS:
            raise ValueError(f"robot.joint_friction_model must be one of {JOINT_FRICTION_MODELS}, "
                             f"got {self.joint_friction_model!r}")
        _vector("robot", "joint_friction_rate", self.joint_friction_rate, 7)
        _vector("robot", "joint_friction_offset", self.joint_friction_offset, 7, positive=None)


#: Allowed angle of a chamfer face from the hole axis [deg] (here and in every shape spec).
CHAMFER_ANGLE_RANGE = (10.0, 80.0)


@dataclass(frozen=True)
class HoleConfig:
    position: tuple[float, float, float] = (0.5, 0.0, 0.2)
    chamfer: float = 1.0e-3
    chamfer_angle: float = 45.0
    peg_grip_offset: float = 0.02
    #: 45-degree chamfer of the peg tip's edges [m] for box and prism specs that set no ``tip_chamfer``.
    peg_tip_chamfer: float = 0.0

    def __post_init__(self) -> None:
        _number("hole", "peg_tip_chamfer", self.peg_tip_chamfer, lo=0.0)
        if len(self.position) != 3:
            raise ValueError(f"hole.position needs 3 coordinates, got {self.position!r}")
        if not (math.isfinite(self.chamfer) and self.chamfer >= 0):
            raise ValueError(f"hole.chamfer must be >= 0, got {self.chamfer!r}")
        lo, hi = CHAMFER_ANGLE_RANGE
        if not (math.isfinite(self.chamfer_angle) and lo <= self.chamfer_angle <= hi):
            raise ValueError(f"hole.chamfer_angle must lie in [{lo}, {hi}] deg, got {self.chamfer_angle!r}")


@dataclass(frozen=True)
class ContactConfig:
    """Contact model (docs/physics.md). ``nconmax`` and ``njmax``: MuJoCo Warp's capacities per world
    (contact points, constraint rows), 0 for :func:`sidiff.sim.backend.warp_capacities`' sizing from the hole.
    ``epa_horizon``: the edge buffer of MuJoCo Warp's EPA penetration solver per convex pair, raised for the
    whole process (:func:`sidiff.sim.backend.raise_epa_horizon`); 0 sizes it from the hole
    (:func:`sidiff.sim.backend.warp_epa_horizon`: 64 for the cylinder, MuJoCo Warp's 24 for the others)."""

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
    nconmax: int = 0
    njmax: int = 0
    epa_horizon: int = 0

    def __post_init__(self) -> None:
        _positive("contact", timeconst=self.timeconst, dampratio=self.dampratio, peg_density=self.peg_density)
        for key in ("nconmax", "njmax", "epa_horizon"):
            v = getattr(self, key)
            if isinstance(v, bool) or not isinstance(v, int) or v < 0:
                raise ValueError(f"contact.{key} must be an integer >= 0 (0: sized from the hole), got {v!r}")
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

    @property
    def tick(self) -> float:
        """Length of one policy tick [s]: ``decimation`` steps of ``dt``."""
        return self.dt * self.decimation

    def __post_init__(self) -> None:
        _positive("controller", dt=self.dt, filter_cutoff=self.filter_cutoff)
        if len(self.stiffness) != 6 or len(self.damping) != 6:
            raise ValueError("controller.stiffness and controller.damping need 6 values each")
        if self.filter_cutoff >= 0.5 / self.dt:
            raise ValueError(f"controller.filter_cutoff {self.filter_cutoff} Hz is above the Nyquist rate")
        if self.decimation < 1 or self.history_steps < 1:
            raise ValueError(f"controller.decimation and history_steps must be >= 1, got "
                             f"{self.decimation}, {self.history_steps}")


def _number(owner: str, key: str, val, *, lo: float | None = None, hi: float | None = None,
            lo_open: bool = False) -> None:
    """``val`` must be a real number (not a bool, not a string) within the bounds, else a ValueError naming
    ``owner.key`` and the value."""
    if isinstance(val, bool) or not isinstance(val, (int, float)) or not math.isfinite(val):
        raise ValueError(f"{owner}.{key} must be a finite number, got {val!r}")
    if lo is not None and (val <= lo if lo_open else val < lo):
        raise ValueError(f"{owner}.{key} must be {'>' if lo_open else '>='} {lo}, got {val!r}")
    if hi is not None and val > hi:
        raise ValueError(f"{owner}.{key} must be <= {hi}, got {val!r}")


def _vector(owner: str, key: str, val, n: int, *, positive: bool | None = True) -> None:
    """``val`` must hold ``n`` finite real numbers (> 0 with ``positive``, >= 0 with ``False``, any sign with
    ``None``)."""
    ok = isinstance(val, (tuple, list)) and len(val) == n and all(
        not isinstance(v, bool) and isinstance(v, (int, float)) and math.isfinite(v)
        and (positive is None or (v > 0 if positive else v >= 0)) for v in val)
    if not ok:
        what = {True: "positive ", False: "non-negative ", None: ""}[positive]
        raise ValueError(f"{owner}.{key} needs {n} {what}finite numbers, got {val!r}")


@dataclass(frozen=True)
class SafetyConfig:
    """Blow-up detection and the Franka-like reflex (docs/physics.md, "Reflexes and blow-ups").

    Attributes:
        max_joint_velocity: an arm or finger joint faster than this [rad/s, m/s] means the numerics failed
            (a blow-up: the world is restored and flagged; a bug to find, never an outcome).
        reflex: stop a trial as a ``reflex`` outcome when a limit below is exceeded (the Franka's reflex).
        reflex_joint_velocity: joint speed limits of joints 1-7 [rad/s] (the Panda's datasheet).
        reflex_wrench: limits of |sensed external wrench| per axis of E [N, N N N, N m N m N m].
    """

    max_joint_velocity: float = 10.0
    reflex: bool = True
    reflex_joint_velocity: tuple[float, ...] = (2.175, 2.175, 2.175, 2.175, 2.61, 2.61, 2.61)
    reflex_wrench: tuple[float, ...] = (20.0, 20.0, 20.0, 25.0, 25.0, 25.0)

    def __post_init__(self) -> None:
        _positive("safety", max_joint_velocity=self.max_joint_velocity)
        if not isinstance(self.reflex, bool):
            raise ValueError(f"safety.reflex must be true or false, got {self.reflex!r}")
        _vector("safety", "reflex_joint_velocity", self.reflex_joint_velocity, 7)
        _vector("safety", "reflex_wrench", self.reflex_wrench, 6)


@dataclass(frozen=True)
class SensorConfig:
    """Model of the Franka's external-wrench estimate (``O_F_ext_hat_K``) that the observation's f_ext and
    m_ext come from (docs/physics.md, "The wrench sensor model"); the raw contact wrench stays available.

    Attributes:
        cutoff: -3 dB frequency of the second-order low-pass on the contact wrench [Hz] (0: unfiltered).
        force_noise, torque_noise: standard deviation of white noise added per 1 kHz sample [N], [N m].
    """

    cutoff: float = 0.0
    force_noise: float = 0.0
    torque_noise: float = 0.0

    def __post_init__(self) -> None:
        for key in ("cutoff", "force_noise", "torque_noise"):
            v = getattr(self, key)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v < 0:
                raise ValueError(f"sensor.{key} must be a non-negative finite number, got {v!r}")


@dataclass(frozen=True)
class PoseErrorConfig:
    """Per-trial pose errors of the peg in the grasp and of the hole on the table (docs/physics.md, "Pose
    errors"); each drawn per trial from the trial's generator. Angles [deg].

    Attributes:
        grasp_tilt: the peg's tilt in the fingers about x_TCP, y_TCP: uniform over the disk of this radius.
        hole_tilt: the hole's axis tilted from z_B about a horizontal axis: uniform over the disk of this radius.
        hole_yaw: the hole turned about its axis: uniform in [-hole_yaw, hole_yaw].
    """

    grasp_tilt: float = 0.0
    hole_tilt: float = 0.0
    hole_yaw: float = 0.0

    def __post_init__(self) -> None:
        for key in ("grasp_tilt", "hole_tilt", "hole_yaw"):
            _number("pose_error", key, getattr(self, key), lo=0.0, hi=10.0)

    @property
    def any(self) -> bool:
        """Whether any error is drawn."""
        return self.grasp_tilt > 0 or self.hole_tilt > 0 or self.hole_yaw > 0


@dataclass(frozen=True)
class SceneConfig:
    robot: RobotConfig = RobotConfig()
    hole: HoleConfig = HoleConfig()
    contact: ContactConfig = ContactConfig()
    controller: ControllerConfig = ControllerConfig()
    safety: SafetyConfig = SafetyConfig()
    sensor: SensorConfig = SensorConfig()
    pose_error: PoseErrorConfig = PoseErrorConfig()

    def __post_init__(self) -> None:
        if self.pose_error.grasp_tilt > 0 and self.robot.grasp_stiffness <= 0:
            raise ValueError(f"pose_error.grasp_tilt = {self.pose_error.grasp_tilt} deg needs a compliant grasp "
                             f"(robot.grasp_stiffness > 0, got {self.robot.grasp_stiffness}): set grasp_tilt = 0 "
                             "for a rigid grasp")
        k, arm, dt = self.robot.grasp_stiffness, self.robot.grasp_armature, self.controller.dt
        # the tilt springs are integrated explicitly: a spring on the armature alone (the peg's own inertia only
        # lowers the frequency) must stay below omega * dt = 2, where the step diverges (docs/physics.md)
        omega = math.sqrt(k / arm) if arm > 0 else math.inf
        if k > 0 and omega * dt >= 2.0:
            raise ValueError(f"robot.grasp_stiffness = {k} N m/rad on robot.grasp_armature = {arm} kg m^2 is a tilt "
                             f"spring of {omega:.0f} rad/s, which the "
                             f"controller.dt = {dt} s step cannot integrate (omega * dt >= 2): raise "
                             f"robot.grasp_armature to at least {k * dt * dt / 2:.3g} or lower the stiffness")


def _section(cls, raw: dict, name: str, path: str = "scene config"):
    known = {f.name for f in fields(cls)}
    unknown = set(raw) - known
    if unknown:
        raise ValueError(f"{path} [{name}]: unknown keys {sorted(unknown)}")
    try:
        return cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in raw.items()})
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{path} [{name}]: {exc}") from exc


def _read_toml(path: str) -> dict:
    try:
        with open(path, "rb") as fh:
            return tomllib.load(fh)
    except tomllib.TOMLDecodeError as exc:
        raise ValueError(f"{path}: not valid TOML ({exc})") from exc
    except OSError as exc:
        raise ValueError(f"{path}: cannot read the config file ({exc.strerror})") from exc


@cache
def _load(path: str) -> SceneConfig:
    raw = _read_toml(path)
    parts = {"robot": RobotConfig, "hole": HoleConfig, "contact": ContactConfig,
             "controller": ControllerConfig, "safety": SafetyConfig, "sensor": SensorConfig,
             "pose_error": PoseErrorConfig}
    unknown = set(raw) - set(parts)
    if unknown:
        raise ValueError(f"{path}: unknown sections {sorted(unknown)}")
    return SceneConfig(**{k: _section(cls, raw.get(k, {}), k, path) for k, cls in parts.items()})


def load_scene_config(path: Path | None = None) -> SceneConfig:
    """Read the scene config (default: the shipped ``envs/scene.toml``)."""
    return _load(str(path or SCENE_FILE))


def scene_record(cfg: SceneConfig | None) -> dict:
    """``cfg`` (``None``: the shipped scene) as a run's files record it: ``{section: {key: value}}``, JSON
    types only (tuples as lists), so that it compares equal to the record read back."""
    import json  # noqa: PLC0415
    from dataclasses import asdict  # noqa: PLC0415

    return json.loads(json.dumps(asdict(cfg or load_scene_config())))


def scene_differences(saved: dict, scene: dict) -> list[str]:
    """The ``section.key`` names where the record ``scene`` differs from the record ``saved``, sorted."""
    return sorted(f"{sec}.{key}" for sec, vals in scene.items() for key, v in vals.items()
                  if saved.get(sec, {}).get(key) != v)


def _override_value(current, raw, where: str):
    """``raw`` (a TOML value) in the type of the field's ``current`` value; a mismatch names ``where``."""
    if isinstance(current, tuple):
        if not isinstance(raw, list):
            raise ValueError(f"{where}: expected a list like {list(current)}, got {raw!r}")
        if len(raw) != len(current):
            raise ValueError(f"{where}: expected {len(current)} values, got {len(raw)} ({raw!r})")
        return tuple(_override_value(c, r, f"{where}[{i}]") for i, (c, r) in enumerate(zip(current, raw, strict=True)))
    if isinstance(current, bool) or isinstance(raw, bool):
        if not (isinstance(current, bool) and isinstance(raw, bool)):
            raise ValueError(f"{where}: expected true or false, got {raw!r}")
        return raw
    if isinstance(current, float) and isinstance(raw, int):
        return float(raw)
    if not isinstance(raw, type(current)):
        raise ValueError(f"{where}: expected {type(current).__name__} like {current!r}, got {raw!r}")
    return raw


def override_scene(cfg: SceneConfig, assignments: list[str] | tuple[str, ...], *, source: str = "--set") -> SceneConfig:
    """``cfg`` with fields replaced by ``SECTION.KEY=VALUE`` assignments, VALUE in TOML syntax
    (``robot.armature=0.03``, ``contact.friction=0.5``, ``robot.joint_friction=[0.6, 0.9, 0.7, 1.3, 0.9, 0.3,
    0.6]``, ``safety.reflex=false``). Each value must have the field's type (an integer is taken for a float,
    a list of the field's length for a tuple). The checks of each section, and those between sections, run
    once on the result with every assignment applied, so their order does not matter (``robot.grasp_stiffness=0``
    before or after ``pose_error.grasp_tilt=0``). Errors are ``ValueError`` naming ``source`` and the
    assignments involved."""
    sections = {f.name: f for f in fields(SceneConfig)}
    pending: dict[str, dict] = {}
    texts: dict[str, list[str]] = {}
    for text in assignments:
        where = f"{source} {text!r}"
        name, sep, value = text.partition("=")
        section, dot, key = name.strip().partition(".")
        if not sep or not dot or not key:
            raise ValueError(f"{where}: expected SECTION.KEY=VALUE, e.g. robot.armature=0.03")
        if section not in sections:
            raise ValueError(f"{where}: unknown section {section!r} (one of {sorted(sections)})")
        sub = getattr(cfg, section)
        known = {f.name for f in fields(sub)}
        if key not in known:
            raise ValueError(f"{where}: unknown key {key!r} of [{section}] (one of {sorted(known)})")
        try:
            raw = tomllib.loads(f"v = {value.strip()}")["v"]
        except tomllib.TOMLDecodeError as exc:
            raise ValueError(f"{where}: the value is not valid TOML ({exc}); strings need quotes") from None
        pending.setdefault(section, {})[key] = _override_value(getattr(sub, key), raw, f"{where} ({section}.{key})")
        texts.setdefault(section, []).append(text)
    subs = {}
    for section, values in pending.items():
        try:
            subs[section] = replace(getattr(cfg, section), **values)
        except ValueError as exc:
            raise ValueError(f"{source} {', '.join(repr(t) for t in texts[section])}: {exc}") from None
    try:
        return replace(cfg, **subs) if subs else cfg
    except ValueError as exc:
        raise ValueError(f"{source} {', '.join(repr(t) for t in assignments)}: {exc}") from None


# -- the task and the evaluation protocol ------------------------------------------------------------

#: How the insertion stage drives the z axis (:attr:`TaskConfig.insertion_z`).
INSERTION_Z_MODES = ("impedance", "feedforward")
#: Where the insertion stage's desired pose starts (:attr:`TaskConfig.insertion_base`).
INSERTION_BASES = ("current", "search_start")


@dataclass(frozen=True)
class TaskConfig:
    """The peg-in-hole task (values in ``envs/task.toml``; lengths [m], times [s]).

    Attributes:
        switch_depth: z displacement at which the search ends: the two-stage schedule switches to the
            insertion mode there and Algorithm 1 stops there (its z_max).
        search_hold: Algorithm 1 holds its last F_ff this long after reaching ``switch_depth``; a search
            demonstration ends (and counts as a success) once the peg has stayed that long past it.
        switch_hold: how long the peg must stay past ``switch_depth`` before the two-stage switch
            (0: at once, as SI-Diff executes).
        max_time: trial cut-off; a trial without success by then is truncated.
        success_tolerance: success once z_disp >= insertion depth - tolerance (the impedance law
            approaches its desired pose asymptotically).
        max_offset: radius of the uniformly drawn x-y misalignment of a training trial.
        insertion_offset: radius of the uniformly drawn misalignment of an insertion demonstration: 2 mm, as
            far off the hole's axis as a search hands over (0.2 mm, near-aligned, until 2026-12-18;
            docs/results.md, "Insertion demonstrations from off-axis starts").
        insertion_z: how the insertion stage drives z: ``"impedance"`` (Eq. 2 towards the desired pose
            shifted into the hole, the default) or ``"feedforward"`` (z stiffness 0 from the switch on, as the
            real 1kHz-BT expert ran: the push is the policy's F_ff,z alone).
        insertion_base: the position that the switch's shift along z starts from: ``"current"`` (the TCP's
            position at the switch, the insertion start pose that the real expert takes: desired = that pose
            - (insertion depth - switch depth) along z_E, 2 cm below the search start in all; the default) or
            ``"search_start"`` (the search's desired pose, which stays x-y misaligned by the distance the
            search covered: up to 5 mm, a lateral spring force of K x 5 mm = 2.6 N that presses the peg
            against the hole's wall through the insertion; the behaviour before 2026-12-15).
    """

    switch_depth: float = 3.0e-3
    search_hold: float = 0.25
    switch_hold: float = 0.0
    max_time: float = 6.0
    success_tolerance: float = 5.0e-4
    max_offset: float = 5.0e-3
    insertion_offset: float = 2.0e-3
    insertion_z: str = "impedance"
    insertion_base: str = "current"

    def __post_init__(self) -> None:
        if self.insertion_z not in INSERTION_Z_MODES:
            raise ValueError(f"task.insertion_z must be one of {INSERTION_Z_MODES}, got {self.insertion_z!r}")
        if self.insertion_base not in INSERTION_BASES:
            raise ValueError(f"task.insertion_base must be one of {INSERTION_BASES}, got {self.insertion_base!r}")
        _number("task", "switch_depth", self.switch_depth, lo=0.0, lo_open=True, hi=0.05)
        _number("task", "search_hold", self.search_hold, lo=0.0)
        _number("task", "switch_hold", self.switch_hold, lo=0.0)
        _number("task", "max_time", self.max_time, lo=0.0, lo_open=True)
        _number("task", "success_tolerance", self.success_tolerance, lo=0.0)
        _number("task", "max_offset", self.max_offset, lo=0.0, lo_open=True, hi=0.02)
        _number("task", "insertion_offset", self.insertion_offset, lo=0.0, hi=0.02)


@dataclass(frozen=True)
class ProtocolConfig:
    """The evaluation protocol (``envs/task.toml`` ``[protocol]``): ``regions`` sectors of 360/regions
    degrees counted counter-clockwise from +x, at each of ``distances`` [m] from the hole centre,
    ``trials`` trials spread over each sector; the task's ``max_time`` is the cut-off."""

    regions: int = 8
    distances: tuple[float, ...] = (0.002, 0.003, 0.004, 0.005)
    trials: int = 3

    def __post_init__(self) -> None:
        for key in ("regions", "trials"):
            v = getattr(self, key)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ValueError(f"protocol.{key} must be a positive integer, got {v!r}")
        if not self.distances:
            raise ValueError("protocol.distances needs at least one distance [m]")
        for d in self.distances:
            _number("protocol", "distances", d, lo=0.0, hi=0.02)

    @property
    def num_trials(self) -> int:
        """Trials of one shape and method: regions x distances x trials (96 by default)."""
        return self.regions * len(self.distances) * self.trials


@cache
def _load_task(path: str) -> tuple[TaskConfig, ProtocolConfig]:
    raw = _read_toml(path)
    unknown = set(raw) - {"task", "protocol"}
    if unknown:
        raise ValueError(f"{path}: unknown sections {sorted(unknown)}")
    return _section(TaskConfig, raw.get("task", {}), "task", path), _section(
        ProtocolConfig, raw.get("protocol", {}), "protocol", path)


def load_task_config(path: Path | None = None) -> TaskConfig:
    """Read the task config (default: the shipped ``envs/task.toml``)."""
    return _load_task(str(path or TASK_FILE))[0]


def load_protocol_config(path: Path | None = None) -> ProtocolConfig:
    """Read the evaluation protocol (default: ``[protocol]`` of the shipped ``envs/task.toml``)."""
    return _load_task(str(path or TASK_FILE))[1]
