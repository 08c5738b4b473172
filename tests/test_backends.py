"""Backend conformance: every check of the physics-backend protocol (sidiff.sim.backend) on both backends,
MuJoCo C and MuJoCo Warp (on Warp's CPU device here, as in CI; CUDA in tests/test_env_cuda.py), and the
two backends' trajectories against each other."""

import numpy as np
import pytest
import torch

from sidiff.sim import BACKENDS, PegInHoleSim, PhysicsBackend, make_sim

pytestmark = pytest.mark.slow

OFFSETS = torch.tensor([[0.0, 0.0], [0.003, 0.0]], dtype=torch.float64)
VIEWS7 = ("q_arm", "qd_arm", "bias_arm", "contact_arm", "tau_arm")
VIEWS2 = ("q_fingers", "qd_fingers", "bias_fingers", "tau_fingers")


@pytest.fixture(scope="module", params=[("mujoco", "cpu"), ("warp", "cpu"),
                                        pytest.param(("warp", "cuda"), marks=pytest.mark.gpu)],
                ids=["mujoco-cpu", "warp-cpu", "warp-cuda"])
def sim(request) -> PegInHoleSim:
    backend, device = request.param
    return make_sim("cuboid", backend=backend, device=device, num_envs=2)


def test_declares_the_protocol(sim):
    b = sim.backend
    assert isinstance(b, PhysicsBackend) and b.name in BACKENDS
    assert b.num_envs == 2 and b.dt == sim.dt == 1e-3
    assert b.dtype == (torch.float64 if b.name == "mujoco" else torch.float32)
    assert sim.device == b.device and sim.dtype == b.dtype
    assert b.nq == (11 if sim.cfg.robot.grasp_stiffness > 0 else 9)
    for name in VIEWS7 + VIEWS2:
        v = getattr(b, name)
        assert v.shape == (2, 7 if name in VIEWS7 else 2), name
        assert v.dtype == b.dtype and v.device == b.device, name
    assert b.q_raw.shape == (2, b.nq) and b.qd_raw.shape == (2, b.nq)
    assert b.graph_capable == (b.device.type == "cuda")


def test_reset_places_masked_worlds_in_the_one_qpos_layout(sim):
    sim.reset(OFFSETS)
    q = sim.qpos()
    assert q.shape == (2, sim.backend.nq) and q.dtype == np.float64
    assert np.allclose(q[:, 7:9], sim.cfg.robot.finger_opening)   # columns 7-8: the fingers
    assert np.allclose(q[:, 9:], 0.0)                              # 9-10: the grasp's tilt, 0 at a reset
    p, r = sim.tcp_pose()
    target = sim.start_pose(OFFSETS, 1e-4)
    assert float((p.double().cpu() - target).norm(dim=1).max()) < 1e-6
    assert torch.allclose(sim.backend.q_arm.double().cpu(), torch.from_numpy(q[:, :7]), atol=1e-6)
    before = sim.qpos()
    sim.reset(torch.tensor([[0.001, 0.0], [0.0, 0.0]], dtype=torch.float64), mask=torch.tensor([True, False]))
    after = sim.qpos()
    assert np.array_equal(before[1], after[1]) and not np.array_equal(before[0], after[0])


def test_step_moves_the_state_and_senses_contact(sim):
    sim.reset(OFFSETS)
    f = torch.zeros(2, 6, dtype=sim.dtype, device=sim.device)
    f[:, 2] = -7.0
    for _ in range(20):
        sig = sim.policy_step(f)
    assert sim.time.tolist() == pytest.approx([0.2, 0.2], abs=1e-5)
    assert float(sig.f_ext[1, 2]) > 3.0                    # world 1 presses on the surface
    assert float(sim.backend.contact_arm.abs().max()) > 0.1
    assert bool(torch.isfinite(sim.observation()).all())
    assert float(sim.depth()[0]) > 0.001                   # world 0 goes in


def test_restore_returns_a_world_to_its_start(sim):
    sim.reset(OFFSETS)
    start = sim.qpos()
    f = torch.zeros(2, 6, dtype=sim.dtype, device=sim.device)
    f[:, 2] = -7.0
    for _ in range(5):
        sim.policy_step(f)
    moved = sim.qpos()
    sim.backend.restore(torch.tensor([True, False], device=sim.device))
    now = sim.qpos()
    assert np.allclose(now[0], start[0], atol=1e-6) and np.array_equal(now[1], moved[1])
    assert float(sim.backend.qd_raw[0].abs().max()) == 0.0


def test_body_poses_for_recording(sim):
    sim.reset(OFFSETS)
    names = sim.backend.body_names()
    pos, quat = sim.backend.body_poses()
    assert pos.shape == (2, len(names), 3) and quat.shape == (2, len(names), 4)
    assert any(n.endswith("panda_link7") for n in names) and any(n.endswith("panda_hand") for n in names)
    assert np.allclose(np.linalg.norm(quat, axis=-1), 1.0, atol=1e-5)
    link0 = next(k for k, n in enumerate(names) if n.endswith("panda_link0"))
    assert np.allclose(pos[:, link0], 0.0, atol=1e-6)      # the base sits at B's origin


def test_blow_up_is_flagged_and_restored(sim):
    sim.reset(OFFSETS)
    f = torch.zeros(2, 6, dtype=sim.dtype, device=sim.device)
    sim.control_step(f)
    if sim.backend.name == "mujoco":   # the views are refilled from each world's MjData at a step's start
        sim.backend.datas[1].qvel[3] = float("nan")
    else:                              # the views alias the solver's state
        sim.backend.qd_raw[1, 3] = float("nan")
    if sim.device.type == "cpu":
        with pytest.warns(Warning, match="world 1"):      # a CPU device reports it
            sim.control_step(f)
    else:                                                 # CUDA: flagged without a host sync
        sim.control_step(f)
    assert sim.blown_up.tolist() == [False, True]
    assert np.isfinite(sim.qpos()).all()
    assert sim.blowup_events[-1][0] == 1 if sim.device.type == "cpu" else not sim.blowup_events


def test_a_turned_hole_jams_an_aligned_push(sim):
    """The hole's yaw reaches the collision on every backend: a peg pushed straight down enters the square
    hole and jams in one turned 0.5 deg (about 0.1 deg fits the cuboid at 0.1 mm). On MuJoCo Warp the world
    body's geoms keep the world poses of the first forward pass, so the reset writes them (until
    2026-12-24 it wrote only the model's, and every turned or tilted hole there collided as if square)."""
    err = torch.zeros(2, 5, dtype=torch.float64)
    err[1, 4] = np.radians(0.5)
    sim.reset(torch.zeros(2, 2, dtype=torch.float64), pose_error=err.to(sim.dtype))
    f = torch.zeros(2, 6, dtype=sim.dtype)
    f[:, 2] = -7.0
    for _ in range(60):  # 0.6 s: Eq. 2's spring (K_z 524 N/m about the start) and the joint friction
        sim.policy_step(f)  # hold the square world's peg about 8 mm deep on both backends
    depth = sim.depth().double()
    assert float(depth[0]) > 7e-3, depth             # square: in [m]
    assert 2e-3 < float(depth[1]) < 5.5e-3, depth    # turned: stuck in the chamfer, about 4 mm
    sim.reset(OFFSETS)                             # the module's sim back to square holes


def test_trajectories_agree_across_backends():
    """The same trial on both backends: float32 vs float64 and MuJoCo Warp's 1 ms old bias torque keep
    them apart by a fraction of a millimetre, not by a contact mode."""
    sims = [make_sim("cuboid", backend=b, device="cpu", num_envs=2) for b in BACKENDS]
    f = torch.zeros(2, 6)
    f[:, 2] = -7.0
    f[1, 0] = 2.0
    depths, forces = [], []
    for s in sims:
        s.reset(OFFSETS)
        d, fz = [], []
        for _ in range(30):
            sig = s.policy_step(f.to(s.dtype))
            d.append(s.depth().double().clone())
            fz.append(sig.f_ext[:, 2].double().clone())
        depths.append(torch.stack(d))
        forces.append(torch.stack(fz))
    assert float((depths[0] - depths[1]).abs().max()) < 5e-4          # [m]
    assert float((depths[0][-1] - depths[1][-1]).abs().max()) < 2e-4
    assert float((forces[0][-5:, 1] - forces[1][-5:, 1]).abs().max()) < 1.0   # [N], world 1 on the surface


def test_warp_capacities_sized_from_the_hole():
    from sidiff.sim.backend import warp_capacities

    assert warp_capacities(5) == (None, None)  # the cuboid keeps MuJoCo Warp's defaults (48, 64)
    assert warp_capacities(129) == (532, 1660)  # the cylinder's wall segments
    assert warp_capacities(5, nconmax=100) == (100, 364)
    assert warp_capacities(129, nconmax=48, njmax=64) == (48, 64)  # [contact] values are kept


def test_epa_horizon_is_raised_for_the_process_and_never_lowered():
    """[contact] epa_horizon raises MuJoCo Warp's EPA horizon buffer (24 edges in mujoco-warp 3.17), which the
    cylinder overflowed (EPA_HORIZON) in 5 of 96 Teacher-R trials; 0 or a smaller size keeps it."""
    pytest.importorskip("mujoco_warp")
    from mujoco_warp._src import collision_convex

    from sidiff.config import ContactConfig, load_scene_config
    from sidiff.sim.backend import raise_epa_horizon, warp_epa_horizon

    assert load_scene_config().contact.epa_horizon == 0  # the shipped scene sizes it from the hole:
    assert warp_epa_horizon(129) == 64 and warp_epa_horizon(5) == 0  # the cylinder's 64, the cuboid keeps 24
    assert warp_epa_horizon(5, 40) == 40  # a [contact] value is taken as given
    before = collision_convex.MJ_MAX_EPAHORIZON
    try:
        assert raise_epa_horizon(0) == before
        assert raise_epa_horizon(before + 40) == before + 40 == collision_convex.MJ_MAX_EPAHORIZON
        assert raise_epa_horizon(8) == before + 40  # never lowered: another sim in the process may need it
    finally:
        collision_convex.MJ_MAX_EPAHORIZON = before
    for bad in (-1, 2.5, True):
        with pytest.raises(ValueError, match=rf"contact.epa_horizon .*got {bad!r}"):
            ContactConfig(epa_horizon=bad)


def _cylinder_on_the_rim(**contact) -> tuple[bool, int, PegInHoleSim]:
    """The cylinder pushed down with 7 N onto the hole's rim 3 mm off (MuJoCo C counts up to 116 contact
    points there) for 0.3 s on MuJoCo Warp: (reflexed, MuJoCo Warp's contact count, sim)."""
    from sidiff.config import load_scene_config, override_scene

    cfg = load_scene_config()
    if contact:
        cfg = override_scene(cfg, [f"contact.{k}={v}" for k, v in contact.items()])
    sim = make_sim("cylinder", backend="warp", num_envs=1, scene_cfg=cfg)
    sim.reset(torch.tensor([[0.003, 0.0]]))
    f = torch.zeros(1, 6, dtype=sim.dtype)
    f[:, 2] = -7.0
    for _ in range(30):
        sim.policy_step(f)
    return bool(sim.reflexed[0]), int(sim.backend._solver.mjw_data.nacon.numpy()[0]), sim


def test_warp_holds_every_contact_of_the_cylinder_rim():
    """At MuJoCo Warp's default capacities the rim's contacts overflow and are dropped, the peg sinks into
    the rim and the sensed wrench trips the reflex (1,146 of 1,152 Teacher-R trials on an H200); sized from
    the hole, every contact is kept and the peg rests on the rim as on MuJoCo C."""
    from sidiff.sim.backend import OVERFLOW_CONTACTS, overflow_names

    reflexed, _, sim = _cylinder_on_the_rim(nconmax=48, njmax=64)
    print("default capacities: reflexed", reflexed, "depth", float(sim.depth()[0]))
    assert reflexed
    flags = sim.backend.overflow()  # the dropped contacts are named, per world, until the world's next reset
    assert flags.shape == (1,) and flags.dtype == torch.int32 and int(flags[0]) & OVERFLOW_CONTACTS, flags
    assert "contacts" in overflow_names(int(flags[0]))
    sim.reset(torch.tensor([[0.0, 0.0]]))
    assert int(sim.backend.overflow()[0]) == 0
    assert sim.backend.overflowed_episodes() == 1  # the ended episode that overflowed, kept past the reset
    reflexed, ncon, sim = _cylinder_on_the_rim()
    print("sized: reflexed", reflexed, "depth", float(sim.depth()[0]), "ncon", ncon)
    assert (sim.backend.nconmax, sim.backend.njmax) == (532, 1660)
    assert not reflexed and 0 < ncon <= sim.backend.nconmax, (reflexed, ncon)
    assert int(sim.backend.overflow()[0]) == 0
    assert abs(float(sim.depth()[0])) < 2e-4  # resting on the rim, as on MuJoCo C (0.4 um)
    assert float(sim.signals.f_ext[0, :3].abs().max()) < 40.0


def test_run_trials_names_a_trial_that_overflowed_the_engine():
    """A trial on dropped contacts does not measure the task: run_trials counts it per trial and warns,
    naming the shape and what was dropped (the cylinder's rim at MuJoCo Warp's default capacities)."""
    from sidiff.config import load_scene_config, override_scene
    from sidiff.evaluation import run_trials

    cfg = override_scene(load_scene_config(), ["contact.nconmax=48", "contact.njmax=64"])
    with pytest.warns(RuntimeWarning, match=r"cylinder: 1 of 1 trials overflowed .*contacts"):
        res = run_trials("push-down", torch.tensor([[0.003, 0.0]]), shape="cylinder", num_envs=1, backend="warp",
                         scene_cfg=cfg, max_time=0.3, progress=False)
    assert res.overflow.shape == (1,) and int(res.overflow[0]) != 0
    # the engine's own flags behind it, named and counted (which of MuJoCo Warp's buffers was full)
    print("engine flags", res.engine_flags)
    assert res.engine_flags and int(res.engine_overflow[0]) != 0
    assert set(res.engine_flags) & {"BROADPHASE", "NARROWPHASE", "CCD", "EPA_HORIZON"}, res.engine_flags
    res = run_trials("push-down", torch.tensor([[0.003, 0.0]]), shape="cuboid", num_envs=1, max_time=0.3,
                     progress=False)  # MuJoCo C, five hole geoms: nothing dropped
    assert res.overflow.tolist() == [0] and res.engine_overflow.shape == (1,)
