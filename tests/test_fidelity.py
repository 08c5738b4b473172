"""Pose errors, the wrench sensor model, the reflex and the feed-forward insertion (docs/physics.md)."""

import dataclasses
import math

import pytest
import torch
from tensordict import TensorDict

from sidiff.config import PoseErrorConfig, SafetyConfig, SensorConfig, load_scene_config, load_task_config
from sidiff.env import PegInHoleEnv
from sidiff.evaluation import run_trials
from sidiff.placement import sample_pose_errors, trial_generator
from sidiff.policies import make_policy
from sidiff.sim import PegInHoleSim, make_sim


def _scene(**parts):
    return dataclasses.replace(load_scene_config(), **parts)


@pytest.mark.parametrize("backend", ["mujoco", "warp"])
def test_grasp_tilt_is_held_by_the_preload(backend):
    sim = make_sim("cuboid", num_envs=2, backend=backend)
    err = torch.zeros(2, 5, dtype=torch.float64)
    err[1, :2] = torch.tensor([math.radians(0.8), math.radians(-0.5)])
    sim.reset(torch.zeros(2, 2, dtype=torch.float64), lift=5e-3, pose_error=err.to(sim.dtype))
    for _ in range(20):
        sim.policy_step(torch.zeros(2, 6, dtype=sim.dtype))
    tilt = torch.as_tensor(sim.qpos()[:, 9:11])
    assert torch.allclose(tilt[0], torch.zeros(2, dtype=tilt.dtype), atol=2e-4)
    assert torch.allclose(tilt[1], err[1, :2], atol=2e-4)  # held in free space: k (theta - theta_0) = 0


def test_hole_pose_agrees_on_both_backends():
    quat = PegInHoleSim._hole_quat(torch.tensor([[0.004, -0.002, 0.01]]).repeat(2, 1))
    mask = torch.tensor([False, True])
    c = make_sim("cuboid", num_envs=2, backend="mujoco").backend
    w = make_sim("cuboid", num_envs=2, backend="warp").backend
    c.set_hole_pose(quat, mask)
    w.set_hole_pose(quat, mask)
    for i in range(2):
        c._place_hole(i)
        pos_c = torch.from_numpy(c.mj_model.geom_pos[c._hole].copy())
        pos_w = w._t_geom_pos[i, w._hole].to(torch.float64)
        assert torch.allclose(pos_c, pos_w, atol=1e-6)
    assert not torch.allclose(w._t_geom_pos[0, w._hole], w._t_geom_pos[1, w._hole])
    c.set_hole_pose(torch.tensor([[1.0, 0, 0, 0]]).repeat(2, 1), torch.ones(2, dtype=torch.bool))
    assert not c._any_turned


def test_pose_errors_are_drawn_per_trial_within_their_radii():
    cfg = PoseErrorConfig(grasp_tilt=0.8, hole_tilt=0.3, hole_yaw=0.5)
    e = sample_pose_errors(500, cfg, torch.Generator().manual_seed(0))
    assert e.shape == (500, 5)
    assert float(e[:, :2].norm(dim=1).max()) <= math.radians(0.8) + 1e-12
    assert float(e[:, 2:4].norm(dim=1).max()) <= math.radians(0.3) + 1e-12
    assert float(e[:, 4].abs().max()) <= math.radians(0.5) + 1e-12
    a = sample_pose_errors(1, cfg, trial_generator(3, 7))
    assert torch.equal(a, sample_pose_errors(1, cfg, trial_generator(3, 7)))
    # the env draws the same errors for the same trial id, whichever world runs it
    scene = _scene(pose_error=cfg)
    e1 = PegInHoleEnv(num_envs=2, scene_cfg=scene, trial_seed=3, trial_offset=6).reset()["pose_error"]
    assert torch.allclose(e1[1].double(), _draw_after_offset(cfg, 3, 7), atol=1e-6)


def _draw_after_offset(cfg, seed, trial):
    from sidiff.placement import sample_offsets  # noqa: PLC0415

    g = trial_generator(seed, trial)
    sample_offsets(1, load_task_config().max_offset, g)
    return sample_pose_errors(1, cfg, g)[0]


def test_bad_pose_errors_and_sensor_values_are_named():
    sim = make_sim("cuboid", num_envs=1)
    with pytest.raises(ValueError, match="pose_error must be a real"):
        sim.reset(pose_error=torch.zeros(1, 4, dtype=torch.float64))
    with pytest.raises(ValueError, match="within 0.2 rad"):
        sim.reset(pose_error=torch.tensor([[0.0, 0.0, 0.5, 0.0, 0.0]], dtype=torch.float64))
    with pytest.raises(ValueError, match=r"sensor\.cutoff"):
        SensorConfig(cutoff=-1.0)
    with pytest.raises(ValueError, match=r"pose_error\.hole_tilt"):
        PoseErrorConfig(hole_tilt=float("nan"))
    with pytest.raises(ValueError, match=r"safety\.reflex_wrench"):
        SafetyConfig(reflex_wrench=(1.0, 2.0))


def test_sensor_model_filters_and_keeps_the_raw_wrench():
    raw_scene = _scene(sensor=SensorConfig())
    f_scene = _scene(sensor=SensorConfig(cutoff=10.0))
    out = {}
    for name, scene in (("raw", raw_scene), ("filtered", f_scene)):
        sim = make_sim("cuboid", num_envs=1, scene_cfg=scene)
        sim.reset(torch.tensor([[3e-3, 0.0]], dtype=torch.float64))  # on the top surface, beside the hole
        push = torch.tensor([[0.0, 0.0, -7.0, 0.0, 0.0, 0.0]], dtype=torch.float64)
        sensed, raw = [], []
        for _ in range(40):
            sig = sim.control_step(push)
            sensed.append(float(sig.f_ext[0, 2]))
            raw.append(float(sig.f_ext_raw[0, 2]))
        out[name] = (torch.tensor(sensed), torch.tensor(raw))
    s, r = out["raw"]
    assert torch.equal(s, r)  # no filter, no noise: the estimate is the contact wrench
    s, r = out["filtered"]
    assert float(r.abs().max()) > 0.5  # in contact
    assert float((s - r).abs().max()) > 0.1  # the estimate lags the contact wrench
    assert float(s.abs().max()) < float(r.abs().max())  # and does not overshoot the impact peak


def test_reflex_ends_a_trial_and_is_counted_apart():
    scene = _scene(safety=SafetyConfig(reflex_wrench=(2.0, 2.0, 2.0, 10.0, 10.0, 10.0)))
    res = run_trials("push-down", torch.tensor([[3e-3, 0.0], [0.0, 3e-3]], dtype=torch.float64), num_envs=2,
                     progress=False, scene_cfg=scene, max_time=1.0)
    assert res.outcomes == {"success": 0, "timeout": 0, "reflex": 2, "blow_up": 0}
    assert bool((res.time == 1.0).all())  # a failure counts the cut-off


def test_feedforward_insertion_zeroes_the_z_stiffness():
    task = dataclasses.replace(load_task_config(), insertion_z="feedforward")
    env = PegInHoleEnv(num_envs=2, schedule="single_stage", task=task)
    env.reset()
    assert torch.all(env.sim.stiffness[:, 2] == 0) and torch.all(env.sim.stiffness[:, :2] > 0)
    env2 = PegInHoleEnv(num_envs=1, task=task)  # two-stage: Eq. 2 in the search, K_z = 0 from the switch
    td = env2.reset(TensorDict({"offset": torch.zeros(1, 2)}, [1]))
    assert float(env2.sim.stiffness[0, 2]) > 0
    pol = make_policy("push-down", env2)
    for _ in range(40):
        td = env2.step(pol(td))["next"]
        if int(td["mode"][0]) == 1:
            break
    assert int(td["mode"][0]) == 1 and float(env2.sim.stiffness[0, 2]) == 0.0
    env2.reset()
    assert float(env2.sim.stiffness[0, 2]) > 0  # a new trial starts with [controller]'s gains
    with pytest.raises(ValueError, match="insertion_z"):
        dataclasses.replace(task, insertion_z="zero")


@pytest.mark.parametrize("base", ["current", "search_start"])
def test_the_insertion_stage_starts_from_the_pose_at_the_switch(base):
    """task.insertion_base: at the two-stage switch the desired position moves to the TCP's position there
    ("current", the insertion start pose) or stays the search's ("search_start"), then 17 mm along z_E."""
    task = dataclasses.replace(load_task_config(), insertion_base=base)
    env = PegInHoleEnv(num_envs=1, task=task)
    td = env.reset(TensorDict({"offset": torch.zeros(1, 2)}, [1]))
    start = env.sim.p_des.clone()
    pol = make_policy("push-down", env)
    for _ in range(40):
        td = env.step(pol(td))["next"]
        if int(td["mode"][0]) == 1:
            break
    assert int(td["mode"][0]) == 1
    p, _ = env.sim.tcp_pose()
    shift = -(env.sim.spec.insertion_depth - env.switch_depth) * env.sim.r_des[:, :, 2]
    expected = (p if base == "current" else start) + shift
    assert torch.allclose(env.sim.p_des, expected.to(env.sim.p_des), atol=1e-9)
    assert float(torch.linalg.vector_norm(env.sim.p_des - start - shift)) > (1e-6 if base == "current" else -1)
    with pytest.raises(ValueError, match="insertion_base"):
        dataclasses.replace(task, insertion_base="start")


def test_wilson_interval_matches_the_tabulated_values():
    from sidiff.evaluation import wilson_interval  # noqa: PLC0415

    lo, hi = wilson_interval(77, 96)
    assert (round(100 * lo, 1), round(100 * hi, 1)) == (71.1, 86.9)
    lo, hi = wilson_interval(91, 96)
    assert (round(100 * lo, 1), round(100 * hi, 1)) == (88.4, 97.8)
    assert all(math.isnan(v) for v in wilson_interval(0, 0))
