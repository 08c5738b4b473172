"""The layout module, the task/protocol config as data, the policy registry, the derived CLI and the tick
check of the teachers."""

import argparse
import dataclasses

import pytest
import torch
from tensordict import TensorDict

from sidiff import layout as L
from sidiff.cli import add_config_args, add_scene_args, config_from_args, scene_from_args
from sidiff.config import ProtocolConfig, TaskConfig, load_protocol_config, load_task_config


def test_layout_indices():
    assert L.OBS_DIM == 36 and L.FRAME_DIM == 18 and L.ACT_DIM == 6
    assert L.obs_index("v_z") == 14 and L.obs_index("v_z", "then") == 32
    assert L.obs_index("f_z_ext") == 2 and L.OBS_KEYS[L.obs_index("tau_z_in")] == "tau_z_in"
    assert L.obs_slice("twist") == slice(12, 18) and L.obs_slice("f_in", "then") == slice(24, 27)
    assert (L.SEARCH, L.INSERTION) == (0, 1) and L.mode_name(1) == "insertion"
    assert L.tick_seconds(1e-3, 10) == pytest.approx(0.01)
    with pytest.raises(KeyError, match="'v_q'"):
        L.obs_index("v_q")
    with pytest.raises(ValueError, match="'later'"):
        L.obs_index("v_z", "later")
    with pytest.raises(ValueError, match="decimation=0"):
        L.tick_seconds(1e-3, 0)


def test_task_file_values_and_validation(tmp_path):
    task, proto = load_task_config(), load_protocol_config()
    assert task.switch_depth == 3e-3 and task.max_time == 6.0 and task.search_hold == 0.25
    assert task.insertion_offset == 2e-3 == TaskConfig().insertion_offset  # the file and the dataclass agree
    assert proto.num_trials == 96 and proto.distances == (0.002, 0.003, 0.004, 0.005)
    with pytest.raises(ValueError, match=r"task.max_time must be > 0.0, got -1"):
        TaskConfig(max_time=-1.0)
    with pytest.raises(ValueError, match=r"task.switch_depth must be a finite number, got '3 mm'"):
        TaskConfig(switch_depth="3 mm")
    with pytest.raises(ValueError, match="protocol.trials must be a positive integer, got True"):
        ProtocolConfig(trials=True)
    bad = tmp_path / "task.toml"
    bad.write_text("[task]\nmax_time = nan\n")
    with pytest.raises(ValueError, match=r"task.toml \[task\]: task.max_time must be a finite number, got nan"):
        load_task_config(bad)
    bad.write_text("[task]\nmax_tme = 3.0\n")
    with pytest.raises(ValueError, match=r"unknown keys \['max_tme'\]"):
        load_task_config(bad)
    bad.write_text("[task\n")
    with pytest.raises(ValueError, match="task.toml: not valid TOML"):
        load_task_config(bad)


def test_env_takes_one_task_config():
    from sidiff.env import PegInHoleEnv

    task = dataclasses.replace(load_task_config(), max_time=0.05, switch_depth=2e-3)
    env = PegInHoleEnv("cuboid", num_envs=1, task=task)
    assert env.max_time == 0.05 and env.switch_depth == 2e-3 and env.task is not task
    assert env.tick_dt == pytest.approx(0.01)
    assert PegInHoleEnv("cuboid", num_envs=1, task=task, max_time=0.1).max_time == 0.1   # keyword override
    assert PegInHoleEnv("cuboid", num_envs=1, schedule="search_only").switch_hold == task.search_hold


def test_teacher_tick_must_match_the_env():
    from sidiff.env import PegInHoleEnv
    from sidiff.policies import make_policy
    from sidiff.teachers import SearchTeacher

    env = PegInHoleEnv("cuboid", num_envs=1, decimation=20)            # 20 ms ticks
    td = env.reset(TensorDict({"offset": torch.tensor([[0.003, 0.0]])}, [1]))
    wrong = SearchTeacher(1)                                            # the scene's 10 ms
    td = env.step(wrong(td))["next"]
    with pytest.raises(ValueError, match="tick of 10 ms but its observations advance by 20 ms"):
        wrong(td)
    right = make_policy("teacher-r", env)                               # built with env.tick_dt
    td = env.reset(TensorDict({"offset": torch.tensor([[0.003, 0.0]])}, [1]))
    for _ in range(3):
        td = env.step(right(td))["next"]
    assert right.search.tick_dt == pytest.approx(0.02) and right.search.iterations_per_tick == 10


def test_policy_registry():
    from sidiff.policies import available_policies, make_policy, policy_schedule, register_policy

    assert {"teacher-d", "teacher-r", "insertion-teacher", "push-down"} <= set(available_policies())
    assert policy_schedule("teacher-r") == "two_stage" and policy_schedule("push-down") == "single_stage"
    assert policy_schedule("insertion") == "single_stage"                # alias
    with pytest.raises(ValueError, match="unknown policy 'teacher-x'"):
        policy_schedule("teacher-x")
    with pytest.raises(ValueError, match="registered already"):
        register_policy("teacher-r", "two_stage", lambda env, seed: None)
    with pytest.raises(ValueError, match="'three_stage'"):
        register_policy("mine", "three_stage", lambda env, seed: None)

    class _Env:
        num_envs, tick_dt, task, device = 3, 0.01, load_task_config(), torch.device("cpu")

    pol = make_policy("teacher-d", _Env())
    assert pol.search.num_envs == 3 and not pol.search.randomized


def test_cli_flags_are_derived_from_the_dataclasses():
    ap = argparse.ArgumentParser()
    add_config_args(ap, TaskConfig, base=load_task_config())
    add_config_args(ap, ProtocolConfig, prefix="eval-")
    args = ap.parse_args(["--max-time", "2.5", "--eval-distances", "0.001", "0.002", "--eval-trials", "2"])
    task = config_from_args(TaskConfig, args, base=load_task_config())
    proto = config_from_args(ProtocolConfig, args, prefix="eval-")
    assert task.max_time == 2.5 and task.switch_depth == load_task_config().switch_depth
    assert proto.distances == (0.001, 0.002) and proto.trials == 2 and proto.regions == 8
    from sidiff.training import TrainConfig

    ap = argparse.ArgumentParser()
    add_config_args(ap, TrainConfig)
    assert config_from_args(TrainConfig, ap.parse_args(["--no-balanced"])).balanced is False
    with pytest.raises(ValueError, match="max_time"):
        config_from_args(TaskConfig, argparse.Namespace(max_time=-3.0))


def test_scene_overrides_take_toml_values_in_the_fields_types_and_name_a_bad_one(tmp_path):
    from sidiff.config import load_scene_config, override_scene

    base = load_scene_config()
    cfg = override_scene(base, ["robot.armature=0.03", "contact.friction=1", "safety.reflex=false",
                                "robot.joint_friction=[0, 0, 0, 0, 0, 0, 0.5]", 'contact.cone="pyramidal"'])
    assert cfg.robot.armature == 0.03 and cfg.contact.friction == 1.0 and isinstance(cfg.contact.friction, float)
    assert cfg.safety.reflex is False and cfg.contact.cone == "pyramidal"
    assert cfg.robot.joint_friction == (0.0,) * 6 + (0.5,)
    assert cfg.robot.home_q == base.robot.home_q and cfg.hole == base.hole  # the rest untouched
    assert override_scene(base, []) == base
    for bad, match in (("robot.armature", "SECTION.KEY=VALUE"), ("armature=0.1", "SECTION.KEY=VALUE"),
                       ("robots.armature=0.1", "unknown section 'robots'"),
                       ("robot.armatur=0.1", "unknown key 'armatur'"),
                       ("robot.armature=abc", "not valid TOML"),
                       ("robot.armature=[0.1]", "expected float"),
                       ("robot.joint_friction=[1, 2]", "expected 7 values"),
                       ("safety.reflex=1", "expected true or false"),
                       ("robot.armature=-1", "robot.armature must be a positive"),
                       ("hole.chamfer_angle=5", "chamfer_angle must lie in")):
        with pytest.raises(ValueError, match=match) as e:
            override_scene(base, [bad])
        assert repr(bad) in str(e.value)  # names the assignment
    for order in (["robot.grasp_stiffness=0", "pose_error.grasp_tilt=0"],
                  ["pose_error.grasp_tilt=0", "robot.grasp_stiffness=0"]):  # checked once, on the result
        rigid = override_scene(base, order)
        assert rigid.robot.grasp_stiffness == 0.0 and rigid.pose_error.grasp_tilt == 0.0
    with pytest.raises(ValueError, match="needs a compliant grasp") as e:
        override_scene(base, ["robot.grasp_stiffness=0"])
    assert "'robot.grasp_stiffness=0'" in str(e.value)
    ap = argparse.ArgumentParser()
    add_scene_args(ap)
    assert scene_from_args(ap.parse_args([])) is None
    toml = tmp_path / "scene.toml"
    toml.write_text("[contact]\nfriction = 0.4\n")
    got = scene_from_args(ap.parse_args(["--scene", str(toml), "--set", "contact.friction=0.6"]))
    assert got.contact.friction == 0.6 and got.robot == type(base.robot)()  # a file's missing keys: defaults
    with pytest.raises(ValueError, match="no such file"):
        scene_from_args(ap.parse_args(["--scene", str(tmp_path / "nope.toml")]))


def test_a_staged_method_composes_two_methods_and_names_a_bad_half(tmp_path):
    """``SEARCH+INSERTION`` (stage isolation, docs/evaluation.md): ``teacher-r+insertion-teacher`` is
    Teacher-R tick for tick through the switch (both halves share the seed and see every tick)."""
    from sidiff.env import PegInHoleEnv
    from sidiff.policies import make_policy, policy_schedule, split_staged
    from sidiff.teachers import InsertionTeacher, StagedPolicy

    assert split_staged("teacher-r+insertion-teacher") == ("teacher-r", "insertion-teacher")
    assert split_staged("teacher-r") is None and split_staged("insertion") is None
    (tmp_path / "a+b").mkdir()
    (tmp_path / "a+b" / "model.safetensors").write_bytes(b"")
    assert split_staged(tmp_path / "a+b") is None                      # a checkpoint folder is never split
    assert policy_schedule("push-down+insertion-teacher") == "two_stage"
    with pytest.raises(ValueError, match="unknown policy 'teacher-x'"):
        policy_schedule("teacher-r+teacher-x")
    with pytest.raises(ValueError, match="'teacher-r\\+'.*SEARCH\\+INSERTION"):
        policy_schedule("teacher-r+")
    with pytest.raises(ValueError, match="'a\\+b\\+c'"):
        make_policy("a+b+c", None)

    env = PegInHoleEnv("cuboid", num_envs=2)
    staged = make_policy("teacher-r+insertion-teacher", env, seed=5)
    assert isinstance(staged, StagedPolicy) and isinstance(staged.insertion, InsertionTeacher)
    plain = make_policy("teacher-r", env, seed=5)
    td = env.reset(TensorDict({"offset": torch.tensor([[0.002, 0.0], [0.0, -0.002]], dtype=torch.float64)}, [2]))
    modes = set()
    for _ in range(60):
        a = staged(td.copy())["action"]
        b = plain(td.copy())["action"]
        assert torch.equal(a, b)
        td = env.step(td.set("action", a))["next"]
        modes |= set(td["mode"].reshape(-1).tolist())
    assert modes == {0, 1}                                              # the 60 ticks cross the switch


def test_teacher_search_with_a_mode_free_checkpoints_insertion_is_the_papers_teacher_row(tmp_path):
    """The paper's Teacher-R is Algorithm 1 followed by vanilla TacDiffusion (an insertion-only, mode-free
    policy): ``teacher-r+CHECKPOINT`` runs Teacher-R's search, then the checkpoint in the insertion stage."""
    from sidiff.checkpoint import save_checkpoint
    from sidiff.diffusion import DiffusionConfig, ForceDiffusionPolicy
    from sidiff.env import PegInHoleEnv
    from sidiff.policies import make_policy, policy_schedule
    from sidiff.teachers import SearchTeacher, StagedPolicy

    ck = tmp_path / "tac"
    save_checkpoint(ck, ForceDiffusionPolicy(DiffusionConfig(hidden_dim=16, use_mode=False)))
    assert policy_schedule(ck) == "single_stage"                        # alone: TacDiffusion's one stage
    assert policy_schedule(f"teacher-r+{ck}") == "two_stage"
    env = PegInHoleEnv("cuboid", num_envs=1)
    staged = make_policy(f"teacher-r+{ck}", env, seed=5)
    assert isinstance(staged, StagedPolicy) and isinstance(staged.search.search, SearchTeacher)  # Teacher-R's
    assert not isinstance(staged.insertion, StagedPolicy)               # the checkpoint's actor, not the wiggle
    td = env.reset(TensorDict({"offset": torch.tensor([[0.0, 0.0]], dtype=torch.float64)}, [1]))
    seen = []
    for _ in range(40):
        td = env.step(td.set("action", staged(td.copy())["action"]))["next"]
        seen.append(int(td["mode"].reshape(-1)[0]))
        assert bool(torch.isfinite(td["observation"]).all())
    assert seen[0] == 0 and seen[-1] == 1                               # searched, then the checkpoint inserts
