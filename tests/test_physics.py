"""Physics validation on the CPU: the numbers here are the acceptance criteria."""

import mujoco
import numpy as np
import pytest
import torch

from sidiff.shapes import hole_polygon, load_shape
from sidiff.sim import PegInHoleSim, SimulationBlowUp

F64 = torch.float64
STEPS = 2000  # 2 s at 1 kHz


def _run(sim, f_ff, steps=STEPS):
    depth0 = sim.depth().clone()
    hist = []
    for _ in range(steps):
        sig = sim.control_step(f_ff)
        hist.append((sig.f_ext_raw.clone(), sig.f_in.clone(), sig.command.clone()))
    return depth0, hist


@pytest.fixture(scope="module")
def cuboid_run():
    """World 0 aligned, desired pose 20 mm down plus a 3 N push (the joint friction holds a spring
    error of a few mm); 1: 3 mm off, F_ff = 0; 2: 3 mm off, pressed with 7 N; 3: 5 cm above the hole
    in free space."""
    sim = PegInHoleSim("cuboid", clearance=1e-4, num_envs=4)
    off = torch.tensor([[0.0, 0.0], [0.003, 0.0], [0.0, -0.003], [0.0, 0.0]], dtype=F64)
    sim.reset(off)
    sim.reset(off, mask=torch.tensor([False, False, False, True]), lift=0.05)
    sim.shift_desired_along_z(torch.tensor([-0.02, 0.0, 0.0, 0.0], dtype=F64))
    f = torch.zeros(4, 6, dtype=F64)
    f[0, 2] = -3.0
    f[2, 2] = -7.0
    depth0, hist = _run(sim, f)
    return sim, depth0, hist


def test_aligned_peg_goes_in(cuboid_run):
    sim, depth0, _ = cuboid_run
    assert float(sim.depth()[0]) >= 0.015


def test_misaligned_peg_rests_on_surface(cuboid_run):
    sim, depth0, _ = cuboid_run
    assert abs(float(sim.depth()[1] - depth0[1])) < 1e-3


def test_pressing_force_settles_and_internal_wrench_matches(cuboid_run):
    _, _, hist = cuboid_run
    f_ext = torch.stack([h[0][2] for h in hist[-500:]])
    f_in = torch.stack([h[1][2] for h in hist[-500:]])
    cmd = torch.stack([h[2][2] for h in hist[-500:]])
    assert abs(float(f_ext[:, 2].mean()) - 7.0) < 0.7
    assert float((f_ext[:, 2] - 7.0).abs().max()) < 0.7
    # paper footnote to Eq. 4: tau_in equals F_ff + K e + D e_dot
    assert float((f_in - cmd).norm(dim=1).max()) <= 0.1 * float(cmd.norm(dim=1).min())


def test_free_space_external_wrench_is_small(cuboid_run):
    _, _, hist = cuboid_run
    f_ext = torch.stack([h[0][3] for h in hist])
    assert float(f_ext[:, :3].norm(dim=1).max()) < 0.2


def test_wider_peg_never_enters():
    spec = load_shape("cuboid", clearance=1e-4)
    from dataclasses import replace

    wide = replace(spec, peg_inflation=2e-4)  # peg 0.1 mm wider than the hole
    sim = PegInHoleSim(wide, num_envs=1)
    sim.reset()
    sim.shift_desired_along_z(-0.02)
    d0 = float(sim.depth()[0])
    _run(sim, torch.zeros(1, 6, dtype=F64))
    assert float(sim.depth()[0]) - d0 <= spec.chamfer_depth + 2e-4


def test_hexagonal_prism_inserts_and_rests():
    sim = PegInHoleSim("hexagonal_prism", clearance=1e-4, num_envs=2)
    sim.reset(torch.tensor([[0.0, 0.0], [0.0, 0.003]], dtype=F64))
    sim.shift_desired_along_z(torch.tensor([-0.02, 0.0], dtype=F64))
    f = torch.zeros(2, 6, dtype=F64)
    f[0, 2] = -3.0  # a small push, as for the cuboid: the joint friction holds a few mm of spring error
    d0, _ = _run(sim, f)
    d = sim.depth()
    assert float(d[0]) >= 0.015
    assert abs(float(d[1] - d0[1])) < 1e-3


@pytest.mark.parametrize("name", ["cuboid", "hexagonal_prism", "triangular_prism"])
def test_built_hole_opening_matches_spec(name):
    """Measured from the compiled MuJoCo geometry: every inner wall face lies at the hole
    polygon's apothem, so the opening equals peg size + clearance to within 1 um."""
    sim = PegInHoleSim(name, num_envs=1)
    spec, m = sim.spec, sim.backend.mj_model
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    hole = np.asarray(sim.cfg.hole.position)
    poly = hole_polygon(spec)
    edges = np.roll(poly, -1, axis=0) - poly
    normals = np.stack([edges[:, 1], -edges[:, 0]], axis=1)
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    names = [mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_GEOM, g) or "" for g in range(m.ngeom)]
    walls = [g for g, name in enumerate(names) if name.startswith("hole_wall")]
    assert len(walls) == len(poly)
    measured = []
    for k, g in enumerate(walls):
        mid = m.geom_dataid[g]
        start, count = m.mesh_vertadr[mid], m.mesh_vertnum[mid]
        verts = d.geom_xpos[g] + m.mesh_vert[start:start + count] @ d.geom_xmat[g].reshape(3, 3).T - hole
        below = verts[verts[:, 2] < -spec.chamfer_depth - 1e-6]
        measured.append(float((below[:, :2] @ normals[k]).min()))
    peg = spec.peg_half_widths()
    if spec.kind == "box":
        width_x = measured[0] + measured[2]
        width_y = measured[1] + measured[3]
        assert abs(width_x - (2 * peg[0] + spec.clearance[0])) < 1e-6
        assert abs(width_y - (2 * peg[1] + spec.clearance[1])) < 1e-6
    else:
        for a in measured:
            assert abs(a - (peg[0] + 0.5 * spec.clearance[0])) < 1e-6


def test_same_seed_bit_identical():
    def run():
        sim = PegInHoleSim("cuboid", num_envs=2, seed=3)
        sim.reset(torch.tensor([[0.002, 0.0], [0.0, 0.0]], dtype=F64))
        f = torch.tensor([[1.0, -1.0, -6.0, 0.0, 0.0, 0.1]] * 2, dtype=F64)
        obs = []
        for _ in range(30):
            sim.policy_step(f)
            obs.append(sim.observation().clone())
        return torch.stack(obs)

    a, b = run(), run()
    assert a.shape == (30, 2, 36)
    assert torch.equal(a, b)


def test_blow_up_is_detected_and_isolated():
    sim = PegInHoleSim("cuboid", num_envs=2)
    sim.reset()
    f = torch.zeros(2, 6, dtype=F64)
    sim.control_step(f)
    sim.backend.datas[1].qvel[2] = float("nan")
    with pytest.warns(SimulationBlowUp, match="world 1"):
        sim.control_step(f)
    assert sim.blown_up.tolist() == [False, True]
    assert sim.blowup_events[0][0] == 1
    assert np.isfinite(sim.qpos()).all()
    obs = sim.observation()
    assert bool(torch.isfinite(obs).all())


def test_bad_actions_raise():
    sim = PegInHoleSim("cuboid", num_envs=2)
    with pytest.raises(ValueError, match=r"\(2, 6\)"):
        sim.control_step(torch.zeros(3, 6, dtype=F64))
    bad = torch.zeros(2, 6, dtype=F64)
    bad[0, 2] = float("inf")
    with pytest.raises(ValueError, match="inf at world 0, axis 2"):
        sim.policy_step(bad)


def test_joint_friction_is_felt_by_the_arm_but_not_by_the_wrist_sensor():
    import dataclasses

    from sidiff.config import RobotConfig, load_scene_config

    cfg = load_scene_config()
    fric = (0.8, 1.3, 1.0, 1.9, 1.3, 0.45, 0.85)
    cfg = dataclasses.replace(cfg, robot=dataclasses.replace(cfg.robot, joint_friction=fric))
    sim = PegInHoleSim("cuboid", num_envs=1, scene_cfg=cfg)
    assert np.allclose(sim.backend.mj_model.dof_frictionloss[:7], fric, atol=1e-6)
    sim.reset(lift=0.05)  # free space
    for _ in range(100):
        sig = sim.control_step(torch.tensor([[1.0, 0.0, 0.0, 0.0, 0.0, 0.0]], dtype=F64))
    assert np.abs(sim.backend.datas[0].qfrc_constraint[:7]).max() > 0.1  # friction acts on the joints
    assert float(sig.f_ext_raw.abs().max()) < 1e-9                 # ... and is not an external wrench
    with pytest.raises(ValueError, match="joint_friction"):
        RobotConfig(joint_friction=(1.0, -1.0, 0, 0, 0, 0, 0))
    with pytest.raises(ValueError, match="joint_friction_model.*'stribeck'"):
        RobotConfig(joint_friction_model="stribeck")
    with pytest.raises(ValueError, match="joint_friction_rate"):
        RobotConfig(joint_friction_rate=(5.0,) * 6 + (float("nan"),))
    with pytest.raises(ValueError, match="grasp_stiffness"):
        RobotConfig(grasp_stiffness=float("nan"))
    with pytest.raises(ValueError, match="grasp_damping"):
        RobotConfig(grasp_damping=-0.1)
    with pytest.raises(ValueError, match="grasp_slide_stiffness = 5000.0 needs a compliant grasp tilt"):
        RobotConfig(grasp_stiffness=0.0, grasp_slide_stiffness=5000.0)
    with pytest.raises(ValueError, match="grasp_slide_damping"):
        RobotConfig(grasp_slide_damping=float("inf"))
    from sidiff.config import PoseErrorConfig, SceneConfig

    with pytest.raises(ValueError, match=r"pose_error.grasp_tilt = 0.8 deg needs a compliant grasp.*got 0.0"):
        SceneConfig(robot=RobotConfig(grasp_stiffness=0.0), pose_error=PoseErrorConfig(grasp_tilt=0.8))
    assert SceneConfig(robot=RobotConfig(grasp_stiffness=0.0), pose_error=PoseErrorConfig(hole_yaw=0.3))
    # a tilt spring the 1 ms step cannot integrate (1,000 N m/rad on 1e-4 kg m^2: omega * dt = 3.2; the peg then
    # flew off in probe_search's crossings) is refused with the fix; the same spring on 4e-4 kg m^2 builds
    with pytest.raises(ValueError, match=r"robot.grasp_stiffness = 1000.0 N m/rad .* 3162 rad/s.* at least 0.0005"):
        SceneConfig(robot=RobotConfig(grasp_stiffness=1000.0, grasp_armature=1.0e-4))
    with pytest.raises(ValueError, match="grasp_armature = 0.0"):
        SceneConfig(robot=RobotConfig(grasp_stiffness=10.0, grasp_armature=0.0))
    assert SceneConfig(robot=RobotConfig(grasp_stiffness=1000.0, grasp_armature=4.0e-4))


def test_joint_damping_slows_the_arm_and_is_not_an_external_wrench():
    import dataclasses

    from sidiff.config import RobotConfig, load_scene_config

    base = load_scene_config()
    assert base.robot.joint_damping == (0.003,) * 7  # the Panda URDF's value, as before the knob existed
    speeds = []
    for damping in ((0.003,) * 7, (6.0,) * 7):
        cfg = dataclasses.replace(base, robot=dataclasses.replace(base.robot, joint_damping=damping,
                                                                  joint_friction=(0.0,) * 7))  # no stiction
        sim = PegInHoleSim("cuboid", num_envs=1, scene_cfg=cfg)
        assert np.allclose(sim.backend.mj_model.dof_damping[:7], damping)
        sim.reset(lift=0.05)  # free space
        for _ in range(100):
            sig = sim.control_step(torch.tensor([[6.0, 0.0, 0.0, 0.0, 0.0, 0.0]], dtype=F64))
        assert float(sig.f_ext_raw.abs().max()) < 1e-9  # damping acts on the joints, not at the wrist
        speeds.append(float(sim.backend.qd_raw[0, :7].abs().max()))
    assert speeds[1] < 0.8 * speeds[0]  # 6 N m s/rad on every joint slows the pushed arm
    with pytest.raises(ValueError, match="joint_damping"):
        RobotConfig(joint_damping=(1.0, -1.0, 0, 0, 0, 0, 0))
    with pytest.raises(ValueError, match="joint_damping"):
        RobotConfig(joint_damping=(1.0,) * 6)


def test_sigmoid_joint_friction_is_a_torque_against_the_motion_and_none_at_rest():
    import dataclasses

    from sidiff.config import load_scene_config

    base = load_scene_config()
    cfg = dataclasses.replace(base, robot=dataclasses.replace(base.robot, joint_friction_model="sigmoid"))
    sim = PegInHoleSim("cuboid", num_envs=1, scene_cfg=cfg)
    assert np.all(sim.backend.mj_model.dof_frictionloss[:7] == 0)  # no friction-loss constraint rows
    sim.reset(lift=0.05)  # free space
    push = torch.tensor([[3.0, 0.0, 0.0, 0.0, 0.0, 0.0]], dtype=F64)
    model = sim._sigmoid_friction
    for _ in range(50):
        sim.begin_step()
        sim._sigmoid_friction = None  # the motor torque alone at this state ...
        sim.control(push)
        motor = sim.backend.tau_arm.clone()
        sim._sigmoid_friction = model  # ... and with the joints' friction
        ctl = sim.control(push)
        qd = sim.backend.qd_arm.clone()
        sim.backend.end_step()
        sig = sim.finish_step(push, *ctl)
    a, k, c, zero = model
    tau_f = a * torch.sigmoid(k * (qd + c)) - zero  # Gaz et al.'s model at the step's start velocity
    assert torch.allclose(sim.backend.tau_arm, motor - tau_f, atol=1e-12)
    moving = qd.abs() > 1e-3
    assert bool(moving.any())
    assert torch.all(torch.sign(tau_f[moving]) == torch.sign(qd[moving]))  # against the motion ...
    assert float(tau_f.abs().max()) < float(a.max())                       # ... below the amplitude phi_1
    assert float((a * torch.sigmoid(k * c) - zero).abs().max()) < 1e-12    # none at rest: no stiction
    assert float(sig.f_ext_raw.abs().max()) < 1e-9  # the joints' friction is not an external wrench
