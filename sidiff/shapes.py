"""Peg and hole geometry from data: one TOML spec per shape in ``envs/shapes/``.

Frames: every polygon here lives in the *hole frame* H, whose origin is the centre of the hole's
top surface, z up (out of the hole). The peg frame P has the same axes, origin at the centre of the
peg's tip face, so a perfectly aligned peg resting on the entrance has P = H.

All lengths are metres.
"""

from __future__ import annotations

import math
import os
import tomllib
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from sidiff.config import CHAMFER_ANGLE_RANGE, ENVS_DIR, load_scene_config, load_task_config

__all__ = [
    "ShapeSpec",
    "ShapeSpecError",
    "SHAPES_DIR",
    "available_shapes",
    "load_shape",
    "peg_polygon",
    "hole_polygon",
    "hole_wall_pieces",
    "offset_polygon",
    "convex_hull_triangles",
    "resolve_spec",
    "shape_dirs",
]

#: Folder holding the shipped shape specs (one ``<name>.toml`` per peg).
SHAPES_DIR = ENVS_DIR / "shapes"

_KINDS = ("box", "prism", "cylinder")
_MAX_CLEARANCE = 5.0e-3  # a "precision" hole with more than 5 mm of play is a typo, not a task
_MIN_CHAMFER_ANGLE, _MAX_CHAMFER_ANGLE = CHAMFER_ANGLE_RANGE


class ShapeSpecError(ValueError):
    """A shape spec is unknown, malformed or geometrically impossible."""


@dataclass(frozen=True)
class ShapeSpec:
    """Peg and hole of one task, as data.

    Attributes:
        name: spec name (the file stem).
        kind: ``"box"`` (size = 2 widths), ``"prism"`` (regular polygon) or ``"cylinder"``.
        length: peg length along z [m].
        clearance: hole width minus peg width, per width ``(cx, cy)`` [m]; prisms and cylinders
            use ``cx`` across every pair of flats.
        chamfer: width of the hole's entrance chamfer, measured across the top surface [m].
        chamfer_angle: angle of the chamfer face from the hole axis [deg]; 45 gives width = depth,
            smaller is a steeper, deeper lead-in (depth = width / tan(angle), :attr:`chamfer_depth`).
        insertion_depth: depth counted as success in the two-stage protocol [m].
        single_stage_depth: desired-pose shift of the single-stage baseline [m].
        size: box widths ``(wx, wy)`` [m] (box only).
        sides: number of polygon sides (prism only).
        apothem: prism apothem [m] (prism only).
        diameter: cylinder diameter [m] (cylinder only).
        hole_sides: sides of the polygonal hole that approximates the cylinder's bore.
        hole_depth: height of the hole walls [m]; the hole has a floor below it.
        wall_thickness: radial thickness of the hole walls [m]; must exceed the largest
            misalignment so that a misaligned peg rests on the top surface.
        peg_inflation: grows the *peg* by this much across every width [m] while the hole keeps
            its size; 0 for every task. The physics tests set it above the clearance to build a
            peg that cannot fit.
        tip_chamfer: 45-degree chamfer of the edges of the peg's tip face, this wide and deep [m] (box and
            prism pegs; a box peg with one becomes a convex hull); 0: sharp edges.
    """

    name: str
    kind: str
    length: float
    clearance: tuple[float, float]
    chamfer: float
    insertion_depth: float
    single_stage_depth: float
    size: tuple[float, float] | None = None
    sides: int | None = None
    apothem: float | None = None
    diameter: float | None = None
    hole_sides: int = 128
    hole_depth: float = 0.030
    wall_thickness: float = 0.030
    peg_inflation: float = 0.0
    chamfer_angle: float = 45.0
    tip_chamfer: float = 0.0

    def __post_init__(self) -> None:
        if self.kind not in _KINDS:
            raise ShapeSpecError(f"shape {self.name!r}: unknown kind {self.kind!r}; expected one of {_KINDS}")
        for key in ("length", "chamfer", "chamfer_angle", "insertion_depth", "single_stage_depth", "hole_depth",
                    "wall_thickness", "peg_inflation", "apothem", "diameter", "tip_chamfer"):
            v = getattr(self, key)
            if v is not None and (isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v)):
                raise ShapeSpecError(f"shape {self.name!r}: {key} must be a finite number, got {v!r}")
        for key in ("size", "clearance"):
            vals = getattr(self, key)
            if vals is not None and any(isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v)
                                        for v in vals):
                raise ShapeSpecError(f"shape {self.name!r}: {key} must be finite numbers, got {vals!r}")
        reach = load_task_config().max_offset
        if self.wall_thickness <= reach:
            raise ShapeSpecError(f"shape {self.name!r}: wall_thickness {self.wall_thickness!r} m must exceed the "
                                 f"largest misalignment, task.max_offset = {reach} m (a misaligned peg must rest on "
                                 "the top surface)")
        for cl in self.clearance:
            if not math.isfinite(cl) or cl <= 0.0:
                raise ShapeSpecError(f"shape {self.name!r}: clearance must be positive, got {cl!r} m")
            if cl > _MAX_CLEARANCE:
                raise ShapeSpecError(
                    f"shape {self.name!r}: clearance {cl!r} m is absurd (more than {_MAX_CLEARANCE} m)"
                )
        if not (math.isfinite(self.peg_inflation) and 0.0 <= self.peg_inflation < _MAX_CLEARANCE):
            raise ShapeSpecError(f"shape {self.name!r}: peg_inflation {self.peg_inflation!r} m is invalid")
        if not self.length > 0.0:
            raise ShapeSpecError(f"shape {self.name!r}: length must be positive, got {self.length!r} m")
        if self.kind == "box":
            if self.size is None or len(self.size) != 2 or min(self.size) <= 0.0:
                raise ShapeSpecError(f"shape {self.name!r}: box needs two positive widths, got size={self.size!r}")
        elif self.kind == "prism":
            if self.sides is None or self.sides < 3:
                raise ShapeSpecError(f"shape {self.name!r}: prism needs sides >= 3, got {self.sides!r}")
            if self.apothem is None or self.apothem <= 0.0:
                raise ShapeSpecError(f"shape {self.name!r}: prism apothem must be positive, got {self.apothem!r}")
        else:
            if self.diameter is None or self.diameter <= 0.0:
                raise ShapeSpecError(f"shape {self.name!r}: cylinder diameter must be positive, got {self.diameter!r}")
            if self.hole_sides < 16:
                raise ShapeSpecError(f"shape {self.name!r}: hole_sides must be >= 16, got {self.hole_sides!r}")
        half = self.min_half_width
        if not math.isfinite(self.chamfer) or self.chamfer < 0.0:
            raise ShapeSpecError(f"shape {self.name!r}: chamfer must be >= 0, got {self.chamfer!r} m")
        if not (math.isfinite(self.chamfer_angle) and _MIN_CHAMFER_ANGLE <= self.chamfer_angle <= _MAX_CHAMFER_ANGLE):
            raise ShapeSpecError(
                f"shape {self.name!r}: chamfer_angle must lie in [{_MIN_CHAMFER_ANGLE}, {_MAX_CHAMFER_ANGLE}] deg "
                f"from the hole axis, got {self.chamfer_angle!r}"
            )
        depth = self.chamfer_depth
        if self.chamfer >= self.wall_thickness or self.chamfer >= half or depth >= self.hole_depth:
            raise ShapeSpecError(
                f"shape {self.name!r}: chamfer {self.chamfer!r} m (depth {depth:.4g} m at {self.chamfer_angle} deg) "
                f"is larger than the hole (half width {half:.4g} m, wall {self.wall_thickness} m, "
                f"depth {self.hole_depth} m)"
            )
        if not 0.0 <= self.tip_chamfer < min(half, 0.5 * self.length):
            raise ShapeSpecError(f"shape {self.name!r}: tip_chamfer {self.tip_chamfer!r} m must lie in [0, "
                                 f"{min(half, 0.5 * self.length):.4g}) (the peg's half width and half length)")
        if self.tip_chamfer > 0.0 and self.kind == "cylinder":
            raise ShapeSpecError(f"shape {self.name!r}: tip_chamfer is for box and prism pegs, not a cylinder")
        if not 0.0 < self.insertion_depth < self.hole_depth:
            raise ShapeSpecError(
                f"shape {self.name!r}: insertion_depth {self.insertion_depth!r} m must lie in (0, hole_depth="
                f"{self.hole_depth})"
            )
        if not 0.0 < self.single_stage_depth <= self.hole_depth:
            raise ShapeSpecError(f"shape {self.name!r}: single_stage_depth {self.single_stage_depth!r} m is invalid")
        if self.insertion_depth >= self.length:
            raise ShapeSpecError(f"shape {self.name!r}: insertion_depth exceeds the peg length {self.length} m")

    @property
    def chamfer_depth(self) -> float:
        """Depth of the entrance chamfer below the top surface [m]: width / tan(angle)."""
        return self.chamfer / math.tan(math.radians(self.chamfer_angle))

    @property
    def min_half_width(self) -> float:
        """Smallest distance from the peg axis to its side [m]."""
        if self.kind == "box":
            return 0.5 * min(self.size)
        if self.kind == "prism":
            return self.apothem
        return 0.5 * self.diameter

    def with_clearance(self, clearance: float | tuple[float, float]) -> ShapeSpec:
        """The same spec with another clearance [m] (scalar: the same across every width)."""
        cl = _as_pair(clearance, self.name)
        return replace(self, clearance=cl)

    def peg_half_widths(self) -> tuple[float, float]:
        """Half widths of the peg along x and y of H (prism/cylinder: apothem twice) [m]."""
        g = 0.5 * self.peg_inflation
        if self.kind == "box":
            return (0.5 * self.size[0] + g, 0.5 * self.size[1] + g)
        r = (self.apothem if self.kind == "prism" else 0.5 * self.diameter) + g
        return (r, r)


def _is_number(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def _as_pair(value, name: str) -> tuple[float, float]:
    if _is_number(value):
        return (float(value), float(value))
    if isinstance(value, (list, tuple)) and len(value) == 2 and all(_is_number(v) for v in value):
        return (float(value[0]), float(value[1]))
    raise ShapeSpecError(f"shape {name!r}: clearance must be a number or two numbers [m], got {value!r}")


def _get(raw: dict, key: str, path: Path, kind=float, default=None):
    """``raw[key]`` as ``kind`` (float or int; a list of floats for ``kind=list``), or a ShapeSpecError naming
    the file, the key and the value: strings and booleans are not numbers."""
    if key not in raw:
        if default is None:
            raise ShapeSpecError(f"{path}: missing key {key!r}")
        return default
    v = raw[key]
    if kind is list:
        if not isinstance(v, list) or not all(_is_number(x) for x in v):
            raise ShapeSpecError(f"{path}: {key} must be a list of numbers [m], got {v!r}")
        return tuple(float(x) for x in v)
    if kind is int:
        if isinstance(v, bool) or not isinstance(v, int):
            raise ShapeSpecError(f"{path}: {key} must be an integer, got {v!r}")
        return v
    if not _is_number(v) or not math.isfinite(v):
        raise ShapeSpecError(f"{path}: {key} must be a finite number, got {v!r}")
    return float(v)


#: Environment variable with extra shape folders (``os.pathsep``-separated), searched after the shipped one.
SHAPES_PATH_ENV = "SIDIFF_SHAPES_PATH"


def shape_dirs() -> list[Path]:
    """Folders searched for ``<name>.toml``: the shipped ``envs/shapes``, then those of ``$SIDIFF_SHAPES_PATH``."""
    extra = [Path(p) for p in os.environ.get(SHAPES_PATH_ENV, "").split(os.pathsep) if p]
    return [SHAPES_DIR, *extra]


def available_shapes(directory: Path | None = None) -> list[str]:
    """Names of the specs in ``directory`` (default: every folder of :func:`shape_dirs`)."""
    dirs = [directory] if directory is not None else shape_dirs()
    return sorted({p.stem for d in dirs for p in Path(d).glob("*.toml")})


def _find_spec(name: str, directory: Path | None) -> Path:
    """The spec file of ``name``: a path to a ``.toml`` file, or ``<dir>/<name>.toml`` in the first folder
    of :func:`shape_dirs` (or ``directory``) that has it."""
    if name.endswith(".toml") or os.sep in name:
        path = Path(name)
        if not path.is_file():
            raise ShapeSpecError(f"shape spec file {str(path)!r} does not exist")
        return path
    for d in ([directory] if directory is not None else shape_dirs()):
        path = Path(d) / f"{name}.toml"
        if path.is_file():
            return path
    where = str(directory) if directory is not None else ", ".join(str(d) for d in shape_dirs())
    raise ShapeSpecError(f"unknown shape {name!r} (searched {where}); available: "
                         f"{', '.join(available_shapes(directory))}")


def load_shape(
    name: str, *, clearance: float | tuple[float, float] | None = None, chamfer: float | None = None,
    directory: Path | None = None, default_chamfer: float | None = None, default_chamfer_angle: float | None = None,
    default_tip_chamfer: float = 0.0,
) -> ShapeSpec:
    """Load the spec ``<directory>/<name>.toml``.

    Args:
        name: shape name, e.g. ``"cuboid"``.
        clearance: override of the spec's clearance [m].
        chamfer: override of the entrance chamfer [m]; default: the spec's value, else
            ``default_chamfer``, else the calibrated default of ``envs/scene.toml``.
        directory: where to look (default: the shipped ``envs/shapes``).
        default_chamfer: chamfer [m] for specs that set none (a scene config's ``hole.chamfer``).
        default_chamfer_angle: chamfer angle [deg] for specs that set none (``hole.chamfer_angle``).
        default_tip_chamfer: peg tip chamfer [m] for box and prism specs that set no ``tip_chamfer``
            (``hole.peg_tip_chamfer``).
    """
    path = _find_spec(name, directory)
    name = path.stem
    try:
        with path.open("rb") as fh:
            raw = tomllib.load(fh)
    except tomllib.TOMLDecodeError as exc:
        raise ShapeSpecError(f"{path}: not valid TOML ({exc})") from exc
    if raw.get("name", name) != name:
        raise ShapeSpecError(f"{path}: name {raw.get('name')!r} does not match the file name {name!r}")
    kind = raw.get("kind")
    if kind not in _KINDS:
        raise ShapeSpecError(f"{path}: kind must be one of {_KINDS}, got {kind!r}")
    kw: dict = {}
    if kind == "prism":
        sides = _get(raw, "sides", path, int)
        if sides < 3:
            raise ShapeSpecError(f"{path}: sides must be >= 3, got {sides!r}")
        if "flat_to_flat" in raw:
            apothem = 0.5 * _get(raw, "flat_to_flat", path)
        elif "side" in raw:
            apothem = _get(raw, "side", path) / (2.0 * math.tan(math.pi / sides))
        else:
            raise ShapeSpecError(f"{path}: a prism needs 'flat_to_flat' or 'side'")
        kw.update(sides=sides, apothem=apothem)
    elif kind == "box":
        kw.update(size=_get(raw, "size", path, list))
    elif kind == "cylinder":
        kw.update(diameter=_get(raw, "diameter", path), hole_sides=_get(raw, "hole_sides", path, int, 128))
    if chamfer is None and "chamfer" in raw:
        chamfer = _get(raw, "chamfer", path)
    angle = _get(raw, "chamfer_angle", path) if "chamfer_angle" in raw else default_chamfer_angle
    if (chamfer is None and default_chamfer is None) or angle is None:  # the scene's calibrated defaults
        hole = load_scene_config().hole
        default_chamfer = hole.chamfer if default_chamfer is None else default_chamfer
        angle = hole.chamfer_angle if angle is None else angle
    chamfer = float(default_chamfer if chamfer is None else chamfer)
    angle = float(angle)
    known = {"name", "kind", "size", "sides", "flat_to_flat", "side", "diameter", "hole_sides", "length",
             "clearance", "chamfer", "chamfer_angle", "insertion_depth", "single_stage_depth", "hole_depth",
             "wall_thickness", "tip_chamfer"}
    unknown = set(raw) - known
    if unknown:
        raise ShapeSpecError(f"{path}: unknown keys {sorted(unknown)}")
    if clearance is None:
        if "clearance" not in raw:
            raise ShapeSpecError(f"{path}: missing key 'clearance'")
        try:
            clearance = _as_pair(raw["clearance"], name)
        except ShapeSpecError as exc:
            raise ShapeSpecError(f"{path}: {exc}") from None
    depth = _get(raw, "insertion_depth", path)
    try:
        return ShapeSpec(
            name=name,
            kind=str(kind),
            length=_get(raw, "length", path),
            clearance=_as_pair(clearance, name),
            chamfer=float(chamfer),
            chamfer_angle=angle,
            insertion_depth=depth,
            single_stage_depth=_get(raw, "single_stage_depth", path, float, depth),
            hole_depth=_get(raw, "hole_depth", path, float, 0.030),
            wall_thickness=_get(raw, "wall_thickness", path, float, 0.030),
            tip_chamfer=_get(raw, "tip_chamfer", path, float, 0.0 if kind == "cylinder" else default_tip_chamfer),
            **kw,
        )
    except ShapeSpecError as exc:
        raise ShapeSpecError(f"{path}: {exc}") from None


def _regular_polygon(sides: int, apothem: float, phase: float) -> np.ndarray:
    """CCW vertices (sides, 2) of a regular polygon with the given apothem; the first edge's normal
    points at angle ``phase``."""
    r = apothem / math.cos(math.pi / sides)
    ang = phase - math.pi / sides + 2.0 * math.pi * np.arange(sides) / sides
    return np.stack([r * np.cos(ang), r * np.sin(ang)], axis=1)


# Prisms have one flat facing -y: the triangle points along +y and the hexagon has flats on +-y.
_PRISM_PHASE = -math.pi / 2.0


def peg_polygon(spec: ShapeSpec) -> np.ndarray:
    """Cross-section of the peg in the hole frame, CCW vertices (n, 2) [m] (cylinder: the bore
    polygon's orientation with the peg's radius as apothem, used for drawing only)."""
    g = 0.5 * spec.peg_inflation
    if spec.kind == "box":
        hx, hy = 0.5 * spec.size[0] + g, 0.5 * spec.size[1] + g
        return np.array([[hx, -hy], [hx, hy], [-hx, hy], [-hx, -hy]])
    if spec.kind == "prism":
        return _regular_polygon(spec.sides, spec.apothem + g, _PRISM_PHASE)
    return _regular_polygon(spec.hole_sides, 0.5 * spec.diameter + g, 0.0)


def hole_polygon(spec: ShapeSpec) -> np.ndarray:
    """Opening of the hole below the chamfer, CCW vertices (n, 2) [m]: the peg polygon with every
    flat moved out by half the clearance (so hole width = peg width + clearance)."""
    if spec.kind == "box":
        hx = 0.5 * (spec.size[0] + spec.clearance[0])
        hy = 0.5 * (spec.size[1] + spec.clearance[1])
        return np.array([[hx, -hy], [hx, hy], [-hx, hy], [-hx, -hy]])
    if spec.kind == "prism":
        return _regular_polygon(spec.sides, spec.apothem + 0.5 * spec.clearance[0], _PRISM_PHASE)
    return _regular_polygon(spec.hole_sides, 0.5 * (spec.diameter + spec.clearance[0]), 0.0)


def offset_polygon(poly: np.ndarray, dist: float) -> np.ndarray:
    """Move every edge of a convex CCW polygon outward by ``dist`` [m]; returns the new vertices."""
    n = len(poly)
    edges = np.roll(poly, -1, axis=0) - poly
    normals = np.stack([edges[:, 1], -edges[:, 0]], axis=1)
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    n_prev = np.roll(normals, 1, axis=0)  # normal of the edge ending at vertex i
    bis = n_prev + normals
    scale = dist / (1.0 + np.sum(n_prev * normals, axis=1))
    out = poly + bis * scale[:, None]
    assert out.shape == (n, 2)
    return out


def hole_wall_pieces(spec: ShapeSpec) -> list[np.ndarray]:
    """Convex pieces of the hole walls, each an array (10, 3) of vertices in the hole frame [m].

    Piece i spans edge i of :func:`hole_polygon` (mitred at the vertices), from z = -hole_depth to
    z = 0, with the inner top edge cut by the entrance chamfer: ``spec.chamfer`` wide on the top surface,
    ``spec.chamfer_depth`` deep (at 45 degrees from the axis, width = depth).
    The convex hull of each vertex set is the piece.
    """
    inner = hole_polygon(spec)
    outer = offset_polygon(inner, spec.wall_thickness)
    top_inner = offset_polygon(inner, spec.chamfer) if spec.chamfer > 0.0 else inner
    zb, zt, zc = -spec.hole_depth, 0.0, -spec.chamfer_depth
    pieces = []
    n = len(inner)
    for i in range(n):
        j = (i + 1) % n
        v = [
            (*inner[i], zb), (*inner[j], zb), (*outer[j], zb), (*outer[i], zb),
            (*inner[i], zc), (*inner[j], zc),
            (*top_inner[i], zt), (*top_inner[j], zt), (*outer[j], zt), (*outer[i], zt),
        ]
        pieces.append(np.asarray(v, dtype=np.float64))
    return pieces


def convex_hull_triangles(vertices: np.ndarray) -> np.ndarray:
    """Triangles (t, 3) of the convex hull of ``vertices`` (k, 3), wound counter-clockwise seen from
    outside (outward normals)."""
    from scipy.spatial import ConvexHull  # noqa: PLC0415

    tris = ConvexHull(vertices).simplices.copy()
    centre = vertices.mean(axis=0)
    for t in tris:
        a, b, c = vertices[t]
        if np.dot(np.cross(b - a, c - a), a - centre) < 0:
            t[[1, 2]] = t[[2, 1]]
    return tris


def resolve_spec(shape: str | ShapeSpec, cfg=None, *, clearance: float | None = None,
                 chamfer: float | None = None) -> ShapeSpec:
    """The spec of ``shape`` (a name in ``envs/shapes``, a path to a spec file, or a :class:`ShapeSpec`) with
    the overrides; a named spec without its own chamfer (angle) takes the scene config's ``hole.chamfer``
    (``hole.chamfer_angle``). ``cfg``: a :class:`~sidiff.config.SceneConfig` (default: the shipped one)."""
    if isinstance(shape, ShapeSpec):
        return shape if clearance is None else shape.with_clearance(clearance)
    if not isinstance(shape, (str, Path)):
        raise ShapeSpecError(f"shape must be a spec name, a spec file path or a ShapeSpec, got {shape!r}")
    cfg = cfg or load_scene_config()
    return load_shape(str(shape), clearance=clearance, chamfer=chamfer, default_chamfer=cfg.hole.chamfer,
                      default_chamfer_angle=cfg.hole.chamfer_angle, default_tip_chamfer=cfg.hole.peg_tip_chamfer)
