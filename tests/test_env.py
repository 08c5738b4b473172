import math

import numpy as np
import pytest
import torch
from tensordict import TensorDict
from torchrl.collectors import Collector
from torchrl.envs.utils import check_env_specs

from sidiff.env import INSERTION, SEARCH, PegInHoleEnv
from sidiff.placement import evaluation_grid, region_offset, sample_offsets


@pytest.mark.parametrize("shape", ["cuboid", "triangular_prism", "usb_a"])
def test_check_env_specs(shape):
    check_env_specs(PegInHoleEnv(shape, num_envs=2, seed=0))


def test_rollout_shapes_and_dtypes():
    env = PegInHoleEnv("cuboid", num_envs=2, seed=0)
    td = env.rollout(5)
    assert td.batch_size == (2, 5)
    assert td["observation"].shape == (2, 5, 36) and td["observation"].dtype == torch.float32
    assert td["mode"].dtype == torch.int64 and td["mode"].shape == (2, 5, 1)
    assert td["next", "reward"].shape == (2, 5, 1)
    for key in ("done", "terminated", "truncated", "success"):
        assert td["next", key].dtype == torch.bool
    assert td["next", "wrench_res"].shape == (2, 5, 6)
    assert torch.allclose(td["next", "wrench_res"], td["next", "wrench_in"] + td["next", "wrench_ext"])


def test_partial_reset_touches_only_masked_worlds():
    env = PegInHoleEnv("cuboid", num_envs=2, seed=0)
    env.reset(TensorDict({"offset": torch.tensor([[0.004, 0.0], [0.0, 0.004]])}, [2]))
    act = torch.zeros(2, 6)
    act[:, 2] = -7.0
    for _ in range(3):
        env.step(TensorDict({"action": act}, [2]))
    q_before = env.sim.qpos()
    t_before = env.sim.time.clone()
    out = env.reset(TensorDict({"_reset": torch.tensor([[True], [False]]),
                                "offset": torch.tensor([[0.002, 0.0], [0.0, 0.004]])}, [2]))
    q_after = env.sim.qpos()
    assert np.array_equal(q_before[1], q_after[1])
    assert not np.array_equal(q_before[0], q_after[0])
    assert float(env.sim.time[0]) == 0.0 and float(env.sim.time[1]) == float(t_before[1])
    assert not bool(out["done"].any())


def test_stage_switch_at_3mm_moves_the_desired_pose_into_the_hole():
    env = PegInHoleEnv("cuboid", num_envs=1, seed=0)
    env.reset(TensorDict({"offset": torch.zeros(1, 2)}, [1]))
    start_z = float(env._start_z[0])
    assert float(env.sim.p_des[0, 2]) == pytest.approx(start_z)
    act = torch.tensor([[0.0, 0.0, -8.0, 0.0, 0.0, 0.0]])
    modes, z = [], []
    for _ in range(60):
        td = env.step(TensorDict({"action": act}, [1]))["next"]
        modes.append(int(td["mode"]))
        z.append(float(td["z_disp"]))
        if modes[-1] == INSERTION:
            break
    assert modes[-1] == INSERTION and all(m == SEARCH for m in modes[:-1])
    assert z[-1] >= 3e-3 and all(v < 3e-3 for v in z[:-1])
    # the insertion stage starts from the pose where it begins (task.insertion_base "current"): 17 mm below
    # the TCP at the switch, about 2 cm below the start in all
    p, _ = env.sim.tcp_pose()
    assert float(env.sim.p_des[0, 2]) == pytest.approx(float(p[0, 2]) - 0.017, abs=1e-9)
    assert float(env.sim.p_des[0, 2]) <= start_z - 0.020 + 1e-9


def test_truncation_at_6s():
    env = PegInHoleEnv("cuboid", num_envs=1, seed=0, decimation=50)
    env.reset(TensorDict({"offset": torch.tensor([[0.004, 0.004]])}, [1]))
    ticks = 0
    while ticks < 200:
        td = env.step(TensorDict({"action": torch.zeros(1, 6)}, [1]))["next"]
        ticks += 1
        if bool(td["done"]):
            break
    assert bool(td["truncated"]) and not bool(td["terminated"]) and not bool(td["success"])
    assert float(td["time"]) == pytest.approx(6.0, abs=1e-4)
    assert ticks == 120


def test_placement_geometry():
    grid = evaluation_grid()
    assert grid.shape == (96, 2)
    dist = grid.norm(dim=1)
    assert sorted({round(float(d), 6) for d in dist}) == [0.002, 0.003, 0.004, 0.005]
    for r in range(1, 9):
        x, y = region_offset(r, 0.003)
        assert math.atan2(y, x) % (2 * math.pi) == pytest.approx((r - 1) * math.pi / 4)
    with pytest.raises(ValueError, match="9"):
        region_offset(9, 0.003)
    with pytest.raises(ValueError, match="30"):
        region_offset(1, 0.003, angle=30.0)
    # the 3 trials of region 2 at 2 mm spread over its sector: 45 deg -15, 0, +15
    ang = [math.degrees(math.atan2(float(y), float(x))) for x, y in grid[12:15]]
    assert ang == pytest.approx([30.0, 45.0, 60.0])
    assert torch.equal(evaluation_grid(1)[0], torch.tensor([0.002, 0.0], dtype=torch.float64))
    s = sample_offsets(5000, 0.005, torch.Generator().manual_seed(0))
    assert float(s.norm(dim=1).max()) <= 0.005
    assert 0.45 < float((s.norm(dim=1) < 0.005 / math.sqrt(2)).float().mean()) < 0.55  # uniform over the disk
    env = PegInHoleEnv("cuboid", num_envs=2, seed=0)
    off = torch.tensor([[0.003, 0.0], [0.0, -0.005]])
    env.reset(TensorDict({"offset": off}, [2]))
    p, _ = env.sim.tcp_pose()
    hole = env.sim.hole_pos
    assert torch.allclose(p[:, :2] - hole[:2], off.double(), atol=1e-7)


def test_collector_with_random_policy():
    env = PegInHoleEnv("cuboid", num_envs=2, seed=0)
    collector = Collector(env, policy=None, frames_per_batch=8, total_frames=16, auto_register_policy_transforms=False)
    batches = list(collector)
    collector.shutdown()
    assert len(batches) == 2
    for key in ("observation", "mode", "z_disp", "wrench_ext", "wrench_in", "wrench_res", "action",
                ("next", "reward"), ("next", "success"), ("next", "done")):
        assert key in batches[0].keys(True)


def test_bad_arguments_and_inputs():
    with pytest.raises(ValueError, match="'three_stage'"):
        PegInHoleEnv(schedule="three_stage")
    with pytest.raises(ValueError, match="num_envs"):
        PegInHoleEnv(num_envs=0)
    with pytest.raises(ValueError, match="max_time"):
        PegInHoleEnv(max_time=-1.0)
    with pytest.raises(ValueError, match="cuda"):
        PegInHoleEnv(device="cuda", backend="mujoco")
    with pytest.raises(ValueError, match="'physx'"):
        PegInHoleEnv(backend="physx")
    with pytest.raises(ValueError, match="'bogus'"):
        PegInHoleEnv(num_envs=2, graph="bogus")
    env = PegInHoleEnv("cuboid", num_envs=2, seed=0)
    with pytest.raises(ValueError, match=r"\(2, 2\)"):
        env.reset(TensorDict({"offset": torch.zeros(2, 3)}, [2]))
    with pytest.raises(ValueError, match="beyond 20 mm"):
        env.reset(TensorDict({"offset": torch.tensor([[0.05, 0.0], [0.0, 0.0]])}, [2]))
    env.reset()
    bad = torch.zeros(2, 6)
    bad[1, 0] = float("nan")
    with pytest.raises(ValueError, match="nan at world 1, axis 0"):
        env.step(TensorDict({"action": bad}, [2]))


def test_diffusion_actor_drives_a_collector():
    from sidiff.diffusion import DiffusionConfig, ForceDiffusionPolicy, make_actor

    env = PegInHoleEnv("cuboid", num_envs=2, seed=0)
    actor = make_actor(ForceDiffusionPolicy(DiffusionConfig(hidden_dim=32)))
    collector = Collector(env, policy=actor, frames_per_batch=4, total_frames=4, auto_register_policy_transforms=False)
    batch = next(iter(collector))
    collector.shutdown()
    assert batch["action"].shape == (2, 2, 6) and bool(torch.isfinite(batch["action"]).all())


@pytest.mark.slow
def test_warp_backend_env_specs_partial_reset_and_stage_switch():
    """The MuJoCo Warp path of the env (the CUDA one), on Warp's CPU device."""
    env = PegInHoleEnv("cuboid", num_envs=2, backend="warp", seed=0)
    check_env_specs(env)
    td = env.reset(TensorDict({"offset": torch.zeros(2, 2, dtype=torch.float64)}, [2]))
    assert td["observation"].dtype == torch.float32 and td["mode"].tolist() == [[0], [0]]
    act = torch.zeros(2, 6)
    act[:, 2] = -8.0
    for _ in range(20):  # ~14 ticks to 3 mm, as on MuJoCo C
        td = env.step(TensorDict({"action": act}, [2]))["next"]
    assert td["mode"].tolist() == [[1], [1]]           # aligned: 3 mm reached, switched
    assert float(td["z_disp"].min()) > 3e-3
    before = td["z_disp"].clone()
    env.reset(TensorDict({"_reset": torch.tensor([[True], [False]])}, [2]))
    td = env.step(TensorDict({"action": act}, [2]))["next"]
    assert float(td["z_disp"][0]) < 1e-3 and float(td["z_disp"][1]) >= float(before[1])  # world 1 untouched
    assert td["mode"].tolist() == [[0], [1]]
