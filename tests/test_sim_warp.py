"""The MuJoCo Warp backend, run on Warp's CPU device (slow: two worlds, 0.3 s)."""

import torch

from sidiff.sim_warp import PegInHoleSimWarp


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


def test_warp_backend_resets_a_blown_up_world_on_device():
    sim = PegInHoleSimWarp("cuboid", num_envs=2, device="cpu")
    sim.reset()
    f = torch.zeros(2, 6)
    sim.control_step(f)
    sim._t_qvel[1, 3] = float("nan")
    sim.control_step(f)
    assert sim.blown_up.tolist() == [False, True]
    assert bool(torch.isfinite(torch.from_numpy(sim.qpos())).all())
