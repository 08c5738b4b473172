"""The MuJoCo Warp backend, run on Warp's CPU device (slow: two worlds, 0.3 s)."""

import pytest
import torch

from sidiff.sim import PegInHoleSimWarp

pytestmark = pytest.mark.slow


def test_warp_backend_matches_the_physics_on_cpu():
    sim = PegInHoleSimWarp("cuboid", num_envs=2, device="cpu")
    sim.reset(torch.tensor([[0.0, 0.0], [0.003, 0.0]], dtype=torch.float64))
    sim.shift_desired_along_z(torch.tensor([-0.02, 0.0]))
    f = torch.zeros(2, 6)
    f[0, 2] = -5.0  # pushed in (the joint friction holds a few mm of spring error)
    f[1, 2] = -7.0
    for _ in range(300):
        sig = sim.control_step(f)
    depth = sim.depth()
    assert float(depth[0]) > 0.015          # aligned: in
    assert abs(float(depth[1])) < 1e-3       # 3 mm off: on the surface
    assert abs(float(sig.f_ext[1, 2]) - 7.0) < 0.7
    obs = sim.observation()
    assert obs.shape == (2, 36) and obs.dtype == torch.float32 and bool(torch.isfinite(obs).all())
    assert not bool(sim.blown_up.any())
    assert sim.backend.epa_horizon >= 24  # MuJoCo Warp's own for the cuboid (the cylinder's 64 if one was built)


def test_warp_backend_resets_a_blown_up_world_on_device():
    sim = PegInHoleSimWarp("cuboid", num_envs=2, device="cpu")
    sim.reset()
    f = torch.zeros(2, 6)
    sim.control_step(f)
    sim.backend.qd_raw[1, 3] = float("nan")
    sim.control_step(f)
    assert sim.blown_up.tolist() == [False, True]
    assert bool(torch.isfinite(torch.from_numpy(sim.qpos())).all())


def test_compliant_grasp_tilts_the_peg_alike_on_both_backends():
    """robot.grasp_stiffness > 0: two passive tilt dofs between TCP and peg. MuJoCo orders them before the
    fingers, Newton after; both backends must read the same physics out of their own order, and qpos() gives
    one layout on both: arm, fingers, tilt."""
    import dataclasses

    from sidiff.config import load_scene_config
    from sidiff.sim import PegInHoleSim

    cfg = load_scene_config()
    cfg = dataclasses.replace(cfg, robot=dataclasses.replace(cfg.robot, grasp_stiffness=3.0))
    off = torch.tensor([[0.0, 0.0], [0.003, 0.0]], dtype=torch.float64)
    c_sim, w_sim = PegInHoleSim("cuboid", num_envs=2, scene_cfg=cfg), PegInHoleSimWarp(
        "cuboid", num_envs=2, scene_cfg=cfg, device="cpu")
    f = torch.zeros(2, 6)
    f[:, 0] = 2.0
    for sim in (c_sim, w_sim):
        sim.reset(off)
        sim.shift_desired_along_z(-0.02)
        for _ in range(20):
            sim.policy_step(f.to(sim.p_des.dtype))
    qc, qw = c_sim.qpos(), w_sim.qpos()
    assert qc.shape == qw.shape == (2, 11)
    tilt_c, tilt_w = qc[:, 9:11], qw[:, 9:11]          # one layout on both backends: arm, fingers, tilt
    assert abs(qc[1, 10]) > 0.01                        # the peg on the rim, pushed along x, tilts about y
    assert abs(tilt_c - tilt_w).max() < 5e-3                 # of 0.02-0.03 rad (MuJoCo Warp: 1 ms old bias)
    assert abs(qc[:, 7:9] - cfg.robot.finger_opening).max() < 1e-4   # the fingers still hold
    assert abs(qw[:, 7:9] - cfg.robot.finger_opening).max() < 1e-4
    assert abs(float(c_sim.depth()[0] - w_sim.depth()[0])) < 1e-3
    assert float(c_sim.depth()[0]) > 0.004              # the aligned peg goes in


def test_device_reset_places_only_masked_worlds_to_a_micrometre():
    """The Warp sim's reset runs a fixed float32 IK on the sim's device (no host sync)."""

    sim = PegInHoleSimWarp("cuboid", num_envs=4, device="cpu")
    off = torch.tensor([[0.0, 0.0], [5e-3, -5e-3], [0.02, 0.0], [0.0, 0.014]], dtype=torch.float64)
    before = torch.from_numpy(sim.qpos())
    sim.reset(off, mask=torch.tensor([True, True, True, False]))
    p, r = sim.tcp_pose()
    err = (p - sim.start_pose(off, 1e-4).float()).norm(dim=1)
    assert float(err[:3].max()) < 1e-6                        # 20 mm off centre included
    assert float((r[:3] - torch.eye(3)).abs().max()) < 1e-6
    assert torch.equal(torch.from_numpy(sim.qpos())[3], before[3])   # the unmasked world is untouched
    with pytest.raises(ValueError, match="finite"):
        sim.reset(torch.full((4, 2), float("nan")))


def test_joint_damping_reaches_both_backends():
    """robot.joint_damping goes through Newton's joint_damping into MuJoCo's dof_damping on either backend."""
    import dataclasses

    import numpy as np

    from sidiff.config import load_scene_config
    from sidiff.sim import PegInHoleSim

    cfg = load_scene_config()
    damping = (1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0)
    cfg = dataclasses.replace(cfg, robot=dataclasses.replace(cfg.robot, joint_damping=damping))
    c_sim = PegInHoleSim("cuboid", num_envs=1, scene_cfg=cfg)
    w_sim = PegInHoleSimWarp("cuboid", num_envs=2, scene_cfg=cfg, device="cpu")
    assert np.allclose(c_sim.backend.mj_model.dof_damping[:7], damping)
    w = w_sim.backend._solver.mjw_model.dof_damping.numpy()
    assert np.allclose(w.reshape(-1, w.shape[-1])[:, :7], damping)  # every world


def test_grasp_slide_sags_and_presses_alike_on_both_backends():
    """robot.grasp_slide_stiffness > 0: a third passive grasp dof, the peg sliding along z_TCP in the pads.
    qpos() gives arm, fingers, slide, tilt on both backends; the peg hangs by m g / k before contact and is
    pushed up into the hand when it presses on the rim."""
    import dataclasses

    from sidiff.config import load_scene_config
    from sidiff.sim import PegInHoleSim

    cfg = load_scene_config()
    k = 5000.0
    cfg = dataclasses.replace(cfg, robot=dataclasses.replace(cfg.robot, grasp_slide_stiffness=k))
    off = torch.tensor([[0.0, 0.0], [0.003, 0.0]], dtype=torch.float64)
    c_sim, w_sim = PegInHoleSim("cuboid", num_envs=2, scene_cfg=cfg), PegInHoleSimWarp(
        "cuboid", num_envs=2, scene_cfg=cfg, device="cpu")
    mass = float(c_sim.backend.mj_model.body_mass[-3])  # peg_body, before the two fingers
    slides = []
    for sim in (c_sim, w_sim):
        sim.reset(off)
        assert sim.qpos().shape == (2, 12)
        for _ in range(40):
            sim.policy_step(torch.zeros(2, 6, dtype=sim.p_des.dtype))
        hang = sim.qpos()[:, 9].copy()
        assert abs(hang[0] - mass * 9.81 / k) < 2e-6, hang   # over the hole: 0.28 mm of sag, +z_TCP (down)
        assert hang[1] < hang[0]                                # on the rim it already rests on the surface
        sim.shift_desired_along_z(-0.02)
        for _ in range(60):
            sim.policy_step(torch.zeros(2, 6, dtype=sim.p_des.dtype))
        slides.append(sim.qpos()[:, 9])
    sc, sw = slides
    assert sc[1] < -1e-3                          # on the rim: the peg pushed more than 1 mm up into the pads
    assert abs(sc - sw).max() < 2e-4, (sc, sw)     # MuJoCo C and MuJoCo Warp agree


def test_skipping_newtons_fk_changes_no_coordinate_and_leaves_its_body_poses():
    """newton_fk=False (the default) drops Newton's forward kinematics from the solver's step: the joint
    coordinates are those of a sim that keeps it, bit for bit, Newton's body poses no longer follow them, and
    Newton's own eval_fk is back in place after every step."""
    import sys

    import numpy as np

    from sidiff.sim import PegInHoleSim

    off = torch.tensor([[0.0, 0.0], [0.002, 0.001]], dtype=torch.float64)
    f = torch.zeros(2, 6)
    f[:, 2] = -6.0
    f[1, 5] = 1.5
    runs = {}
    for fk in (True, False):
        sim = PegInHoleSimWarp("cuboid", num_envs=2, device="cpu", newton_fk=fk)
        sim.reset(off)
        sim.shift_desired_along_z(-0.01)
        backend = sim.backend
        body0 = backend._state.body_q.numpy().copy()
        for _ in range(40):
            sim.control_step(f)
        runs[fk] = (sim.qpos(), backend._state_next.body_q.numpy(), body0)
    solver_module = sys.modules[type(backend._solver).__module__]
    assert solver_module.eval_fk.__name__ == "eval_fk"  # the swap is scoped to the step
    np.testing.assert_array_equal(runs[True][0], runs[False][0])
    assert float(np.abs(runs[True][1] - runs[True][2]).max()) > 1e-4  # kept: the hand moved, its poses too
    np.testing.assert_array_equal(runs[False][1], runs[False][2])  # skipped: never written again
    with pytest.raises(ValueError, match="newton_fk"):
        PegInHoleSim("cuboid", num_envs=1, newton_fk=True)  # MuJoCo C has no Newton FK to keep
    with pytest.raises(ValueError, match="newton_fk must be True or False, got 'yes'"):
        PegInHoleSim("cuboid", num_envs=1, newton_fk="yes")
