"""Newton scene: the Franka Panda from example-robot-data's URDF with the peg rigidly held at the
TCP, and the hole fixed in the world, built from a :class:`~sidiff.shapes.ShapeSpec`.

Frames: world = robot base B (``panda_link0`` at the origin, z up). The hole frame H sits at
``HoleConfig.position`` with B's axes. The peg is a shape of the ``panda_hand_tcp`` body; its
tip-face centre lies ``length - peg_grip_offset`` beyond the TCP along the approach axis.
"""

from __future__ import annotations

import ctypes
import os
import sys
import tempfile
from dataclasses import dataclass

import numpy as np

from sidiff.config import SceneConfig
from sidiff.kinematics import panda_urdf_path
from sidiff.shapes import ShapeSpec, convex_hull_triangles, hole_wall_pieces, offset_polygon, peg_polygon

__all__ = ["SceneInfo", "build_model", "hull_mesh", "quiet_warp", "tip_offset"]

#: set to 1 to keep Warp's informational lines (its banner and one "Module ... load" line per kernel module)
WARP_VERBOSE_ENV = "SIDIFF_WARP_VERBOSE"


#: the line Warp's native library writes to stderr at its initialisation on a machine with no CUDA driver
_NO_DRIVER_LINE = "Could not find or load the NVIDIA CUDA driver"


def _cuda_driver_loadable() -> bool:
    """Whether the NVIDIA driver library that Warp looks for can be loaded on this machine."""
    for name in ("libcuda.so", "libcuda.so.1", "nvcuda.dll"):
        try:
            ctypes.CDLL(name)
            return True
        except OSError:
            continue
    return False


def _warp_started(wp) -> bool:
    """Whether Warp's runtime is already initialised (True too where this Warp keeps it elsewhere: then it
    initialises itself, with its warning)."""
    try:
        from warp._src import context  # noqa: PLC0415
    except ImportError:
        context = getattr(wp, "context", None)
    return getattr(context, "runtime", None) is not None or context is None


def _init_warp_without_driver_warning(wp) -> None:
    """``wp.init()`` on a machine with no CUDA driver, without the one line Warp's native code prints there
    unconditionally ("Warp CUDA warning: Could not find or load the NVIDIA CUDA driver ..."), which every
    process (every collection worker, every test worker) would otherwise repeat. Everything else written to
    stderr during the initialisation is written again afterwards, in order."""
    sys.stderr.flush()
    saved = os.dup(2)
    with tempfile.TemporaryFile() as tmp:
        os.dup2(tmp.fileno(), 2)
        try:
            wp.init()
        finally:
            sys.stderr.flush()
            os.dup2(saved, 2)
            os.close(saved)
        tmp.seek(0)
        text = tmp.read().decode("utf-8", errors="replace")
    kept = "".join(line for line in text.splitlines(keepends=True) if _NO_DRIVER_LINE not in line)
    if kept:
        sys.stderr.write(kept)
        sys.stderr.flush()


def quiet_warp():
    """Import Warp and, unless ``SIDIFF_WARP_VERBOSE=1`` or the caller already changed Warp's log level,
    lower it to warnings: every env build would otherwise print Warp's banner and a dozen
    "Module ... load on device ... took ... ms" lines. Warnings and errors still print. On a machine with no
    CUDA driver (CPU only), Warp is initialised here without its "Could not find or load the NVIDIA CUDA
    driver" line (with ``SIDIFF_WARP_VERBOSE=1`` the line stays). Returns ``warp``."""
    import warp as wp  # noqa: PLC0415

    verbose = os.environ.get(WARP_VERBOSE_ENV, "") in ("1", "true", "yes")
    if not verbose and wp.config.log_level == wp.LOG_INFO:
        wp.config.log_level = wp.LOG_WARNING
    if not verbose and not _warp_started(wp) and not _cuda_driver_loadable():
        _init_warp_without_driver_warning(wp)
    return wp


@dataclass(frozen=True)
class SceneInfo:
    """Indices into the built Newton model (of world 0)."""

    tcp_body: int
    peg_shape: int
    hole_shapes: tuple[int, ...]
    arm_joint_labels: tuple[str, ...]
    finger_joint_labels: tuple[str, ...]


def tip_offset(spec: ShapeSpec, cfg: SceneConfig) -> float:
    """Distance from the TCP to the peg's tip face along the approach axis [m]."""
    return spec.length - cfg.hole.peg_grip_offset


def hull_mesh(vertices: np.ndarray):
    """A ``newton.Mesh`` of the convex hull of ``vertices`` (k, 3)."""
    quiet_warp()
    import newton  # noqa: PLC0415

    tris = convex_hull_triangles(vertices)
    return newton.Mesh(vertices.astype(np.float32), tris.flatten().astype(np.int32), compute_inertia=True)


def _peg_vertices_tcp(spec: ShapeSpec, cfg: SceneConfig) -> np.ndarray:
    """Hull vertices of a prism peg, or of a box or prism peg with a tip chamfer, in the TCP frame T
    (x_T = x_E, y_T = -y_E, z_T = -z_E): (2 k, 3), or (3 k, 3) with the inset tip ring, k polygon corners."""
    poly = peg_polygon(spec)
    d = tip_offset(spec, cfg)
    w = spec.tip_chamfer
    rings = [(0.0, poly), (spec.length, poly)] if w <= 0 else [(0.0, offset_polygon(poly, -w)), (w, poly),
                                                              (spec.length, poly)]
    pts = [(x, -y, d - z_p) for z_p, ring in rings for x, y in ring]  # z_p: height above the tip face
    return np.asarray(pts)


def build_model(spec: ShapeSpec, cfg: SceneConfig, *, num_worlds: int = 1, device: str = "cpu",
                separate_worlds: bool = False):
    """Build and finalize the Newton model.

    Args:
        spec: peg and hole. cfg: scene config. num_worlds: copies in separate Newton worlds (the
            MuJoCo Warp path); the MuJoCo C path uses 1 and one ``MjData`` per world.
        device: Warp device of the model.
        separate_worlds: put even a single copy in its own Newton world (MuJoCo Warp needs that).

    Returns: ``(model, info)``.
    """
    wp = quiet_warp()
    import newton  # noqa: PLC0415

    robot = newton.ModelBuilder()
    robot.add_urdf(str(panda_urdf_path()), floating=False, enable_self_collisions=False,
                   joint_ordering="dfs")
    labels = list(robot.body_label)
    tcp = next(i for i, lab in enumerate(labels) if lab.endswith("panda_hand_tcp"))
    collide = int(newton.ShapeFlags.COLLIDE_SHAPES)
    for s in range(robot.shape_count):  # the robot touches nothing but through the peg
        robot.shape_flags[s] = robot.shape_flags[s] & ~collide
    arm = tuple(lab for lab in robot.joint_label if lab.split("/")[-1].startswith("panda_joint")
                and lab.split("/")[-1][-1] in "1234567")
    fingers = tuple(lab for lab in robot.joint_label if "finger_joint" in lab)
    coulomb = cfg.robot.joint_friction_model == "coulomb"  # the sigmoid model is a torque (sim core)
    for j, lab in enumerate(robot.joint_label):
        if lab in arm:
            start, i = robot.joint_qd_start[j], int(lab[-1]) - 1
            robot.joint_armature[start] = cfg.robot.armature
            robot.joint_friction[start] = cfg.robot.joint_friction[i] if coulomb else 0.0
            robot.joint_damping[start] = cfg.robot.joint_damping[i]

    c = cfg.contact
    shape_cfg = newton.ModelBuilder.ShapeConfig(
        density=c.peg_density, mu=c.friction, mu_torsional=c.torsional_friction,
        mu_rolling=c.rolling_friction, margin=0.0, gap=0.0,
    )
    d = tip_offset(spec, cfg)
    centre = wp.transform((0.0, 0.0, d - 0.5 * spec.length), wp.quat_identity())
    holder = tcp
    rc = cfg.robot
    if rc.grasp_stiffness > 0:  # the peg tilts in the fingers about the TCP's x and y axes
        holder = robot.add_link(label="peg_body")
        tilt = [newton.ModelBuilder.JointDofConfig(axis=ax, stiffness=rc.grasp_stiffness, damping=rc.grasp_damping,
                                                   armature=rc.grasp_armature)
                for ax in (newton.Axis.X, newton.Axis.Y)]
        slide = ([newton.ModelBuilder.JointDofConfig(axis=newton.Axis.Z, stiffness=rc.grasp_slide_stiffness,
                                                     damping=rc.grasp_slide_damping)]
                 if rc.grasp_slide_stiffness > 0 else None)  # the peg slides along z_TCP in the finger pads
        j = robot.add_joint_d6(tcp, holder, linear_axes=slide, angular_axes=tilt, label="grasp",
                               collision_filter_parent=True)
        robot.joint_articulation[j] = robot.articulation_count - 1  # join the arm (its last joint is just before)
    if spec.kind == "box" and spec.tip_chamfer <= 0:
        hx, hy = spec.peg_half_widths()
        peg = robot.add_shape_box(holder, xform=centre, hx=hx, hy=hy, hz=0.5 * spec.length, cfg=shape_cfg, label="peg")
    elif spec.kind == "cylinder":
        peg = robot.add_shape_cylinder(holder, xform=centre, radius=spec.peg_half_widths()[0],
                                       half_height=0.5 * spec.length, cfg=shape_cfg, label="peg")
    else:
        peg = robot.add_shape_convex_hull(holder, mesh=hull_mesh(_peg_vertices_tcp(spec, cfg)), cfg=shape_cfg,
                                          label="peg")

    hole_cfg = newton.ModelBuilder.ShapeConfig(
        density=0.0, mu=c.friction, mu_torsional=c.torsional_friction,
        mu_rolling=c.rolling_friction, margin=0.0, gap=0.0,
    )
    hp = cfg.hole.position
    hole_x = wp.transform(tuple(hp), wp.quat_identity())
    hole_shapes = []
    pieces = hole_wall_pieces(spec)
    for k, piece in enumerate(pieces):
        hole_shapes.append(robot.add_shape_convex_hull(-1, xform=hole_x, mesh=hull_mesh(piece), cfg=hole_cfg,
                                                       label=f"hole_wall_{k}"))
    reach = float(np.abs(pieces[0][:, :2]).max()) + spec.wall_thickness
    floor_half = 0.005
    floor_x = wp.transform((hp[0], hp[1], hp[2] - spec.hole_depth - floor_half), wp.quat_identity())
    hole_shapes.append(robot.add_shape_box(-1, xform=floor_x, hx=reach, hy=reach, hz=floor_half, cfg=hole_cfg,
                                           label="hole_floor"))

    if num_worlds == 1 and not separate_worlds:
        model_builder = robot
    else:
        model_builder = newton.ModelBuilder()
        model_builder.replicate(robot, num_worlds)
    model = model_builder.finalize(device=device)
    info = SceneInfo(tcp_body=tcp, peg_shape=peg, hole_shapes=tuple(hole_shapes), arm_joint_labels=arm,
                     finger_joint_labels=fingers)
    return model, info
