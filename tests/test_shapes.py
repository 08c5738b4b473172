import math

import numpy as np
import pytest

from sidiff.config import load_scene_config
from sidiff.shapes import ShapeSpecError, available_shapes, hole_polygon, hole_wall_pieces, load_shape

SHAPES = ["cuboid", "hexagonal_prism", "pentagonal_prism", "triangular_prism", "cylinder", "usb_a"]


def test_all_six_shapes_ship():
    assert set(SHAPES) <= set(available_shapes())


@pytest.mark.parametrize("name", SHAPES)
def test_spec_loads_and_pieces_are_convex_around_the_hole(name):
    spec = load_shape(name)
    pieces = hole_wall_pieces(spec)
    assert len(pieces) == len(hole_polygon(spec))
    for piece in pieces:
        assert piece.shape == (10, 3)
        assert piece[:, 2].min() == pytest.approx(-spec.hole_depth)
        assert piece[:, 2].max() == pytest.approx(0.0)


def test_prism_dimensions():
    assert load_shape("hexagonal_prism").apothem == pytest.approx(0.0095)
    assert load_shape("pentagonal_prism").apothem == pytest.approx(0.0095)
    tri = load_shape("triangular_prism")
    assert 2 * tri.apothem * math.tan(math.pi / 3) == pytest.approx(0.034)


def test_usb_clearance_per_width():
    spec = load_shape("usb_a")
    poly = hole_polygon(spec)
    assert np.ptp(poly[:, 0]) == pytest.approx(0.0125)
    assert np.ptp(poly[:, 1]) == pytest.approx(0.00512)


@pytest.mark.parametrize("name", SHAPES)
def test_every_shipped_hole_takes_the_calibrated_entrance(name):
    """The entrance chamfer is a scene parameter calibrated once on the cuboid (docs/results.md); Table I's
    rows must all run with it, USB-A included (its own 0.3 mm held both teachers near 32 %)."""
    hole = load_scene_config().hole
    spec = load_shape(name)
    assert spec.chamfer == pytest.approx(hole.chamfer)
    assert spec.chamfer_angle == pytest.approx(hole.chamfer_angle)


def test_unknown_shape_names_the_value():
    with pytest.raises(ShapeSpecError, match="'dodecahedron'"):
        load_shape("dodecahedron")


@pytest.mark.parametrize("bad", [0.0, -1e-4, float("nan"), 0.05])
def test_bad_clearance(bad):
    with pytest.raises(ShapeSpecError, match="clearance"):
        load_shape("cuboid", clearance=bad)


def test_chamfer_larger_than_hole():
    with pytest.raises(ShapeSpecError, match="chamfer 0.02"):
        load_shape("usb_a", chamfer=0.02)


def test_new_shape_is_a_file(tmp_path):
    (tmp_path / "octagon.toml").write_text(
        'name = "octagon"\nkind = "prism"\nsides = 8\nflat_to_flat = 0.02\nlength = 0.05\n'
        'clearance = 2e-4\ninsertion_depth = 0.02\nchamfer = 5e-4\n')
    spec = load_shape("octagon", directory=tmp_path)
    assert len(hole_wall_pieces(spec)) == 8
    (tmp_path / "broken.toml").write_text('name = "broken"\nkind = "prism"\nsides = 8\nlength = 0.05\n'
                                          'clearance = 2e-4\ninsertion_depth = 0.02\nchamfer = 5e-4\n')
    with pytest.raises(ShapeSpecError, match="flat_to_flat"):
        load_shape("broken", directory=tmp_path)


def test_chamfer_angle_sets_the_lead_in_depth(tmp_path):
    (tmp_path / "steep.toml").write_text(
        'name = "steep"\nkind = "box"\nsize = [0.035, 0.025]\nlength = 0.06\nclearance = 1e-4\n'
        'insertion_depth = 0.02\nchamfer = 2e-3\nchamfer_angle = 26.565051177\n')
    spec = load_shape("steep", directory=tmp_path)
    assert spec.chamfer_depth == pytest.approx(4e-3)
    for piece in hole_wall_pieces(spec):
        # the chamfer's lower edge (vertices 4, 5) lies chamfer_depth below the top, on the bore
        assert piece[4:6, 2] == pytest.approx([-4e-3, -4e-3])
    assert load_shape("cuboid", chamfer=1e-3, default_chamfer_angle=45.0).chamfer_depth == pytest.approx(1e-3)


@pytest.mark.parametrize("angle", [0.0, 5.0, 85.0, float("nan")])
def test_bad_chamfer_angle_names_the_value(tmp_path, angle):
    (tmp_path / "bad.toml").write_text(
        'name = "bad"\nkind = "box"\nsize = [0.035, 0.025]\nlength = 0.06\nclearance = 1e-4\n'
        f'insertion_depth = 0.02\nchamfer = 2e-3\nchamfer_angle = {angle}\n')
    with pytest.raises(ShapeSpecError, match=f"chamfer_angle .*{angle}"):
        load_shape("bad", directory=tmp_path)


def test_chamfer_deeper_than_the_hole():
    with pytest.raises(ShapeSpecError, match="depth"):
        load_shape("cuboid", chamfer=9e-3, default_chamfer_angle=10.0)


def _every_shape_file():
    from sidiff.shapes import SHAPES_DIR

    return sorted(p.stem for p in SHAPES_DIR.glob("*.toml"))


@pytest.mark.parametrize("name", _every_shape_file())
def test_every_shape_file_builds_resets_and_steps_without_nan(name):
    """Every spec found in envs/shapes: an env builds, resets at a misalignment and steps with no NaN."""
    import torch
    from tensordict import TensorDict

    from sidiff.env import PegInHoleEnv

    env = PegInHoleEnv(name, num_envs=2, seed=0)
    td = env.reset(TensorDict({"offset": torch.tensor([[0.0, 0.0], [0.003, 0.001]]),
                               "reset_pose_error": torch.zeros(2, 5)}, [2]))  # starts on the surface at once
    act = torch.zeros(2, 6)
    act[:, 2] = -7.0
    for _ in range(5):
        td = env.step(td.set("action", act))["next"]
    for key in ("observation", "wrench_ext", "wrench_in", "z_disp"):
        assert bool(torch.isfinite(td[key]).all()), (name, key)
    assert float(td["wrench_ext"][1, 2]) > 1.0          # the misaligned peg presses on the surface
    assert not bool(env.sim.blown_up.any())


def test_user_shape_folder_by_path(tmp_path, monkeypatch):
    from sidiff.shapes import SHAPES_DIR, available_shapes, load_shape, resolve_spec

    text = (SHAPES_DIR / "cuboid.toml").read_text().replace('name = "cuboid"', 'name = "my_block"')
    (tmp_path / "my_block.toml").write_text(text)
    monkeypatch.setenv("SIDIFF_SHAPES_PATH", str(tmp_path))
    assert "my_block" in available_shapes() and load_shape("my_block").name == "my_block"
    assert resolve_spec(str(tmp_path / "my_block.toml")).name == "my_block"


def test_peg_tip_chamfer_makes_a_hull_whose_tip_face_is_inset(tmp_path):
    import dataclasses

    from sidiff.scene import _peg_vertices_tcp, tip_offset
    from sidiff.shapes import resolve_spec

    base = load_scene_config()
    assert resolve_spec("cuboid", base).tip_chamfer == 0.0  # the shipped scene: sharp tips
    cfg = dataclasses.replace(base, hole=dataclasses.replace(base.hole, peg_tip_chamfer=5e-4))
    spec = resolve_spec("cuboid", cfg)
    assert spec.tip_chamfer == 5e-4 and resolve_spec("cylinder", cfg).tip_chamfer == 0.0  # box and prisms only
    pts = _peg_vertices_tcp(spec, cfg)
    assert pts.shape == (12, 3)
    tip = pts[np.isclose(pts[:, 2], tip_offset(spec, cfg))]  # the tip face (z_T grows towards the tip)
    assert np.abs(tip[:, :2]).max(axis=0) == pytest.approx([0.0175 - 5e-4, 0.0125 - 5e-4])
    ring = pts[np.isclose(pts[:, 2], tip_offset(spec, cfg) - 5e-4)]  # full section 0.5 mm above the tip
    assert np.abs(ring[:, :2]).max(axis=0) == pytest.approx([0.0175, 0.0125])
    with pytest.raises(ShapeSpecError, match="tip_chamfer 0.02"):
        dataclasses.replace(spec, tip_chamfer=0.02)
    with pytest.raises(ShapeSpecError, match="not a cylinder"):
        dataclasses.replace(resolve_spec("cylinder", base), tip_chamfer=1e-4)
    (tmp_path / "soft.toml").write_text(
        'name = "soft"\nkind = "prism"\nsides = 6\nflat_to_flat = 0.02\nlength = 0.05\n'
        'clearance = 2e-4\ninsertion_depth = 0.02\ntip_chamfer = 3e-4\n')
    assert load_shape("soft", directory=tmp_path).tip_chamfer == 3e-4  # a spec sets its own
    with pytest.raises(ValueError, match="peg_tip_chamfer"):
        dataclasses.replace(base.hole, peg_tip_chamfer=-1e-3)
