"""PegInHoleEnv on CUDA (MuJoCo Warp with CUDA graphs). Needs a GPU: skipped where torch sees none (the
CI machine); run on a lent card with ``python -m pytest -q tests/test_env_cuda.py``."""

import pytest
import torch
from tensordict import TensorDict

pytestmark = pytest.mark.gpu


def _env(graph: str, n: int = 8, **kwargs):
    from sidiff.env import PegInHoleEnv

    return PegInHoleEnv("cuboid", num_envs=n, device="cuda", seed=0, graph=graph, **kwargs)


def _rigid_grasp():
    """The scene with the peg rigid in the hand, no pose errors and no sensor noise: fewer contact modes, so
    float32 reorderings between a graph and an eager run stay at their own size instead of being amplified
    by the peg's tilt (a grasp tilt error needs the compliant grasp: refused otherwise).

    The noise is off because on CUDA it is drawn from the device's one RNG (docs/physics.md): two envs
    stepped in turn draw different samples, which alone puts 0.6-0.8 N between their observations
    (0.2 N std a sample; measured on an H200, 2026-12-24)."""
    import dataclasses

    from sidiff.config import PoseErrorConfig, load_scene_config

    cfg = load_scene_config()
    return dataclasses.replace(cfg, robot=dataclasses.replace(cfg.robot, grasp_stiffness=0.0),
                               pose_error=PoseErrorConfig(),
                               sensor=dataclasses.replace(cfg.sensor, force_noise=0.0, torque_noise=0.0))


def _no_pose_errors():
    """The shipped scene without per-trial pose errors: an aligned push-down enters (with them it jams in
    about half the trials, by design: docs/physics.md, "Pose errors")."""
    import dataclasses

    from sidiff.config import PoseErrorConfig, load_scene_config

    return dataclasses.replace(load_scene_config(), pose_error=PoseErrorConfig())


def _half_pressed(n: int):
    """Offsets (n, 2) [m] with the even worlds 3 mm off the hole, and an action (n, 6) pushing down and along x."""
    off = torch.zeros(n, 2, dtype=torch.float64)
    off[::2, 0] = 3e-3
    act = torch.zeros(n, 6, device="cuda")
    act[:, 2] = -5.0
    act[:, 0] = 1.0
    return off, act


def test_cuda_env_specs():
    from torchrl.envs.utils import check_env_specs

    env = _env("auto", 4)
    check_env_specs(env)
    assert env.sim.graph_used in ("whole", "split")


def test_graph_env_matches_eager_env_through_a_partial_reset():
    n = 8
    envs = [_env("auto", n, scene_cfg=_rigid_grasp()), _env("off", n, scene_cfg=_rigid_grasp())]
    off, act = _half_pressed(n)
    tds = [e.reset(TensorDict({"offset": off}, [n])) for e in envs]
    for t in range(30):
        if t == 15:  # reset the odd worlds only, at another offset
            mask = torch.zeros(n, 1, dtype=torch.bool)
            mask[1::2] = True
            off2 = off.clone()
            off2[1::2, 1] = -4e-3
            kept = [e.sim.qpos()[::2].copy() for e in envs]
            tds = [e.reset(TensorDict({"offset": off2, "_reset": mask}, [n], device="cuda")) for e in envs]
            for e, q in zip(envs, kept, strict=True):
                assert (e.sim.qpos()[::2] == q).all()      # the unmasked worlds are untouched
                p, _ = e.sim.tcp_pose()
                start = e.sim.start_pose(off2, 1e-4).to(p)
                assert float((p[1::2] - start[1::2]).norm(dim=1).max()) < 1e-5
        outs = [e.step(td.set("action", act))["next"] for e, td in zip(envs, tds, strict=True)]
        tds = outs
    assert envs[0].sim.graph_used in ("whole", "split")
    a, b = outs
    assert float((a["observation"] - b["observation"]).abs().max()) < 0.05   # [N, N m, m/s]: float32 reorderings
    assert float((a["z_disp"] - b["z_disp"]).abs().max()) < 1e-5
    assert torch.equal(a["mode"], b["mode"])


@pytest.mark.parametrize("graph", ["whole", "split", "off"])
def test_fused_step_on_cuda_matches_the_torch_step(graph):
    """The fused step (sidiff.sim.fused) replayed from each kind of capture, against the torch step eager."""
    n = 8
    envs = [_env(graph, n, scene_cfg=_rigid_grasp(), fused=True), _env("off", n, scene_cfg=_rigid_grasp(), fused=False)]
    assert envs[0].sim.fused is not None and envs[1].sim.fused is None
    off, act = _half_pressed(n)
    tds = [e.reset(TensorDict({"offset": off}, [n])) for e in envs]
    for _ in range(20):
        tds = [e.step(td.set("action", act))["next"] for e, td in zip(envs, tds, strict=True)]
    assert envs[0].sim.graph_used == graph
    a, b = tds
    assert float((a["observation"] - b["observation"]).abs().max()) < 0.05   # [N, N m, m/s]: float32 reorderings
    assert float((a["z_disp"] - b["z_disp"]).abs().max()) < 1e-5
    assert float(envs[0].sim.signals.f_ext_raw[::2, 2].min()) > 2.0            # the 3 mm worlds press on the board
    assert not bool(envs[0].sim.blown_up.any())


def test_collector_on_the_cuda_env():
    from torchrl.collectors import Collector

    env = _env("auto", 16)
    coll = Collector(env, policy=None, frames_per_batch=16 * 20, total_frames=16 * 40,
                     auto_register_policy_transforms=False)
    batches = list(coll)
    coll.shutdown()
    assert len(batches) == 2
    b = batches[-1]
    for key in ("observation", "mode", "z_disp", "wrench_ext"):
        assert b[key].device.type == "cuda"
    assert b["observation"].shape == (16, 20, 36)
    assert bool(torch.isfinite(b["next", "observation"]).all())
    assert env.sim.graph_used in ("whole", "split")


def test_teachers_follow_the_cuda_env_and_match_the_cpu_ones():
    """Teachers built on the CPU move their per-world state to the env's device on the first tick; on
    the same observations they give the actions of CPU twins."""
    from sidiff.teachers import InsertionTeacher, SearchTeacher, StagedPolicy

    n = 8
    env = _env("auto", n)
    off = torch.zeros(n, 2, dtype=torch.float64)
    off[:, 0] = 3e-3
    gpu = StagedPolicy(SearchTeacher(n, randomized=True, seed=3), InsertionTeacher(n))
    cpu = StagedPolicy(SearchTeacher(n, randomized=True, seed=3), InsertionTeacher(n))
    td = env.reset(TensorDict({"offset": off}, [n]))
    for _ in range(40):
        a_cpu = cpu(td.clone().cpu())["action"]
        td = gpu(td)
        assert td["action"].device.type == "cuda"
        assert torch.allclose(td["action"].cpu(), a_cpu, atol=1e-5)
        td = env.step(td)["next"]
    assert gpu.search.theta.device.type == "cuda" and gpu.insertion.active.device.type == "cuda"


def test_run_trials_on_cuda_holds_finished_worlds_and_keeps_the_cylinder_on_its_rim():
    """The protocol on CUDA: a batch whose worlds finish at different ticks (the finished ones get F_ff = 0
    on the action's device; a CPU mask failed here on 2026-12-21), and the cylinder resting on its rim
    3 mm off without a reflex (MuJoCo Warp's contact capacity sized from the hole)."""
    from sidiff.evaluation import run_trials

    offsets = torch.tensor([[0.0, 0.0], [0.003, 0.0]], dtype=torch.float64)
    res = run_trials("push-down", offsets, shape="cuboid", num_envs=2, device="cuda", max_time=1.0,
                     scene_cfg=_no_pose_errors())
    assert bool(res.success[0]) and not bool(res.success[1])
    res = run_trials("push-down", offsets, shape="cylinder", num_envs=2, device="cuda", max_time=0.5)
    assert not bool(res.reflex.any()), res.labels
