"""The fused step (two Warp kernels a physics step, sidiff.sim.fused) against the torch step, on Warp's CPU
device (slow: four worlds). Same equations in float32: seven ticks agree to round-off; blow-ups and reflexes are
flagged and recorded as the torch step does."""

import pytest
import torch

from sidiff.sim import PegInHoleSim, PegInHoleSimWarp, SimulationBlowUp, resolve_fused

pytestmark = pytest.mark.slow

OFFSETS = torch.tensor([[0.002, 0.0], [0.0, -0.003], [0.001, 0.001], [0.0, 0.0]])
POSE_ERROR = torch.tensor([[0.005, -0.004, 0.002, 0.001, 0.003]] * 4)
#: float32 round-off allowed over seven 10-step ticks: wrenches [N, N m], twists, poses [m, rad]. Later a contact
#: event amplifies the round-off into a different contact mode (the turned hole's wedging at tick 7, a square
#: hole's at tick 4: up to 7 N of raw wrench apart), so the comparison ends before it
TOL = {"f_ext": 2e-3, "f_ext_raw": 2e-2, "f_in": 2e-3, "command": 2e-3, "f_ff": 1e-6, "twist": 1e-5,
       "error": 1e-6, "tcp_pos": 1e-6, "rot": 1e-6}


def _pair(n: int = 4, scene_cfg=None):
    sims = [PegInHoleSimWarp("cuboid", num_envs=n, device="cpu", fused=f, scene_cfg=scene_cfg) for f in (False, True)]
    for sim in sims:
        sim.reset(OFFSETS[:n], pose_error=POSE_ERROR[:n])
        sim.seed_noise(3)
    return sims


def _push(n: int = 4) -> torch.Tensor:
    f = torch.tensor([[0.0, 0.0, -7.0, 0.0, 0.0, 0.0]] * n)
    f[0, 0] = 2.0
    f[1, 3] = 0.3
    return f


def test_fused_step_agrees_with_the_torch_step():
    torch_sim, fused_sim = _pair()
    assert torch_sim.fused is None and fused_sim.fused is not None
    f = _push()
    buffers = {name: getattr(fused_sim.signals, name) for name in TOL}
    touched = 0.0
    for tick in range(7):  # a peg reaches the board in the fourth tick
        a, b = torch_sim.policy_step(f), fused_sim.policy_step(f)
        touched = max(touched, float(a.f_ext_raw[:, 2].max()))
        for name, tol in TOL.items():
            diff = float((getattr(a, name) - getattr(b, name)).abs().max())
            assert diff <= tol, f"tick {tick}: {name} differs by {diff}"
        assert float((torch_sim.observation() - fused_sim.observation()).abs().max()) <= 2e-3
        assert float((torch_sim.f_ext_mean - fused_sim.f_ext_mean).abs().max()) <= 2e-3
        assert float((torch_sim.backend.tau_arm - fused_sim.backend.tau_arm).abs().max()) <= 1e-3
        assert float((torch_sim.backend.tau_fingers - fused_sim.backend.tau_fingers).abs().max()) <= 1e-4
        assert torch.allclose(torch_sim.time, fused_sim.time)
    assert touched > 3.0  # a peg pressed on the board: the contact path ran
    # the signals are the fused step's fixed buffers, written in place (a captured graph replays into them)
    assert all(getattr(fused_sim.signals, name) is buf for name, buf in buffers.items())
    # the unfiltered torch step on a fused sim writes into the same buffers
    fused_sim.control_step(f)
    assert all(getattr(fused_sim.signals, name) is buf for name, buf in buffers.items())


def test_fused_step_applies_the_sigmoid_joint_friction_as_the_torch_step():
    import dataclasses

    from sidiff.config import load_scene_config

    cfg = load_scene_config()
    cfg = dataclasses.replace(cfg, robot=dataclasses.replace(cfg.robot, joint_friction_model="sigmoid"))
    torch_sim, fused_sim = _pair(2, cfg)
    _, coulomb = _pair(2)
    assert fused_sim._sigmoid_friction is not None
    f = _push(2)
    for _ in range(2):
        a, b = torch_sim.policy_step(f), fused_sim.policy_step(f)
        coulomb.policy_step(f)
        assert float((torch_sim.backend.tau_arm - fused_sim.backend.tau_arm).abs().max()) <= 1e-3
        assert float((a.tcp_pos - b.tcp_pos).abs().max()) <= 1e-6
    # the sigmoid friction is in the commanded torque (the Coulomb model's friction is MuJoCo's, not in it)
    assert float((fused_sim.backend.tau_arm - coulomb.backend.tau_arm).abs().max()) > 0.05


def test_fused_step_restores_a_blown_up_world_and_records_it():
    torch_sim, fused_sim = _pair(2)
    f = _push(2)
    for sim in (torch_sim, fused_sim):
        sim.policy_step(f)
        sim.backend.qd_raw[1, 3] = 50.0  # beyond safety.max_joint_velocity
        with pytest.warns(SimulationBlowUp, match="world 1 blew up"):
            sim.policy_step(f)
        assert sim.blown_up.tolist() == [False, True]
        assert [(w, why) for w, _, why in sim.blowup_events] == [(1, "arm or finger joint speed above 10.0 rad/s")]
        assert bool(torch.isfinite(torch.from_numpy(sim.qpos())).all())
    fused_sim.backend.qd_raw[0, 2] = float("nan")
    with pytest.warns(SimulationBlowUp, match="world 0 blew up"):
        fused_sim.policy_step(f)
    assert fused_sim.blowup_events[-1][::2] == (0, "non-finite state")
    assert fused_sim.blown_up.tolist() == [True, True]


def test_fused_step_flags_a_reflex_as_the_torch_step_does():
    torch_sim, fused_sim = _pair(2)
    f = _push(2)
    for sim in (torch_sim, fused_sim):
        sim.reflex_wrench[1, 2] = 1.0  # world 1's |f_z| limit below the 7 N push
        for _ in range(8):
            sim.policy_step(f)
        assert sim.reflexed.tolist() == [False, True]
        assert [w for w, _, _ in sim.reflex_events] == [1]
        assert "external wrench" in sim.reflex_events[0][2]
    assert abs(torch_sim.reflex_events[0][1] - fused_sim.reflex_events[0][1]) < 1.5e-3
    fused_sim.reset()
    assert fused_sim.reflexed.tolist() == [False, False]


def test_fused_needs_the_warp_backend_and_is_the_default_on_cuda_only():
    with pytest.raises(ValueError, match="fused=True needs the MuJoCo Warp backend"):
        PegInHoleSim("cuboid", num_envs=1, fused=True)
    with pytest.raises(ValueError, match=r"fused must be True, False or None \(auto\), got 'yes'"):
        PegInHoleSimWarp("cuboid", num_envs=1, device="cpu", fused="yes")
    # the default (None): the fused step on MuJoCo Warp on CUDA only; an explicit False is the torch step
    assert resolve_fused(None, "auto", "cuda") and resolve_fused(None, "warp", "cuda:1")
    assert not resolve_fused(None, "auto", "cpu") and not resolve_fused(None, "warp", "cpu")
    assert not resolve_fused(False, "auto", "cuda") and resolve_fused(True, "warp", "cpu")
    assert PegInHoleSimWarp("cuboid", num_envs=1, device="cpu").fused is None  # Warp's CPU device: the torch step
