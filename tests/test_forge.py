"""The FORGE-style RL baseline (sidiff.forge, sidiff.rl, recipes/train_rl.py): PPO learns, the force
threshold holds, checkpoints load, runs resume, bad input is named."""

from __future__ import annotations

import json
import math

import pytest
import torch
from tensordict import TensorDict
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

from sidiff.checkpoint import CheckpointError
from sidiff.config import load_scene_config, override_scene
from sidiff.forge import (
    FORGE_OBS,
    FORGE_OBS_DIM,
    ForgeConfig,
    ForgeNet,
    ForgeObserver,
    ForgePolicy,
    keypoint_distance,
    load_forge,
    make_forge_env,
)
from sidiff.rl import PPOConfig, success_labels, train_forge


class ReachEnv(EnvBase):
    """A tiny stand-in env with the FORGE keys: a point x in R^3 moved by 0.2 a[:3] per step, reward -|x|,
    10 steps per episode, success when |x| < 0.1."""

    batch_locked = True

    def __init__(self, num_envs: int, seed: int = 0):
        super().__init__(batch_size=torch.Size([num_envs]))
        n = num_envs
        self.observation_spec = Composite(**{FORGE_OBS: Unbounded((n, FORGE_OBS_DIM))},
                                          success=Categorical(2, (n, 1), dtype=torch.bool),
                                          force_violation=Categorical(2, (n, 1), dtype=torch.bool), shape=(n,))
        self.action_spec = Bounded(-1.0, 1.0, (n, 6))
        self.reward_spec = Unbounded((n, 1))
        self.done_spec = Composite(done=Categorical(2, (n, 1), dtype=torch.bool),
                                   terminated=Categorical(2, (n, 1), dtype=torch.bool),
                                   truncated=Categorical(2, (n, 1), dtype=torch.bool), shape=(n,))
        self.gen = torch.Generator().manual_seed(seed)
        self.x = torch.zeros(n, 3)
        self.t = torch.zeros(n, dtype=torch.long)

    def _obs(self, **extra):
        obs = torch.zeros(self.batch_size[0], FORGE_OBS_DIM)
        obs[:, :3] = self.x
        succ = (self.x.norm(dim=1) < 0.1)[:, None]
        return TensorDict({FORGE_OBS: obs, "success": succ, "force_violation": torch.zeros_like(succ), **extra},
                          self.batch_size)

    def _reset(self, td):
        n = self.batch_size[0]
        mask = td["_reset"].reshape(n) if td is not None and "_reset" in td.keys() else torch.ones(n, dtype=torch.bool)
        self.x = torch.where(mask[:, None], 2 * torch.rand(n, 3, generator=self.gen) - 1, self.x)
        self.t = torch.where(mask, 0, self.t)
        false = torch.zeros(n, 1, dtype=torch.bool)
        out = self._obs(done=false, terminated=false.clone(), truncated=false.clone())
        if td is not None and not bool(mask.all()):
            for k, v in out.items():
                if k not in td.keys():
                    td.set(k, v.clone())
        return out

    def _step(self, td):
        self.x = self.x + 0.2 * td["action"][:, :3].clamp(-1, 1)
        self.t = self.t + 1
        trunc = (self.t >= 10)[:, None]
        false = torch.zeros_like(trunc)
        return self._obs(reward=-self.x.norm(dim=1, keepdim=True), done=trunc, terminated=false, truncated=trunc)

    def _set_seed(self, seed):
        self.gen.manual_seed(0 if seed is None else int(seed))


def _reach(cfg, *, shape, clearance, num_envs, device, seed):
    return ReachEnv(num_envs, seed)


def test_ppo_improves_a_simple_reward(tmp_path):
    ppo = PPOConfig(num_envs=64, horizon=10, iterations=15, epochs=4, minibatches=4, lr=3e-3, curriculum=(1e-3,),
                    stage_fractions=(1.0,), save_every=15, entropy=0.0)
    train_forge(tmp_path / "run", ForgeConfig(hidden=(32, 32)), ppo, progress=False, env_factory=_reach)
    rows = [json.loads(line) for line in (tmp_path / "run" / "train_log.jsonl").read_text().splitlines()]
    assert [r["iteration"] for r in rows] == list(range(15))
    first = sum(r["reward"] for r in rows[:2]) / 2
    final = sum(r["reward"] for r in rows[-3:]) / 3
    assert final > first + 0.2, (first, final)  # -|x| from about -1.1 towards 0
    assert (tmp_path / "run" / "training_curve.png").stat().st_size > 0


def test_the_commanded_force_never_exceeds_the_threshold():
    cfg = ForgeConfig()
    obs = ForgeObserver(cfg, 256, "cpu", 6.0, train=True, seed=1)
    obs.reset(torch.zeros(256, 6), torch.ones(256, dtype=torch.bool))
    lo, hi = cfg.force_threshold
    assert bool(((obs.force_threshold >= lo) & (obs.force_threshold <= hi)).all())
    assert float(obs.force_threshold.std()) > 1.0  # drawn per trial
    a = 10 * torch.randn(256, 6)
    w = obs.to_wrench(a)
    assert bool((w[:, :3].norm(dim=1) <= obs.force_threshold + 1e-5).all())
    assert bool((w[:, 3:].abs() <= cfg.torque_scale + 1e-6).all())
    small = obs.to_wrench(0.1 * torch.ones(256, 6) / math.sqrt(3))
    assert torch.allclose(small[:, :3].norm(dim=1), 0.1 * obs.force_threshold, rtol=1e-5)


def test_the_deployed_policy_pushes_with_the_threshold_it_is_given():
    """A policy saturated downwards, its peg resting on the surface 4 mm off the hole: the sensed contact force
    settles at the F_th each world is given (5 N and 12 N), whatever the push the raw action asks for."""
    from sidiff.env import PegInHoleEnv

    cfg = ForgeConfig()
    net = ForgeNet(cfg)
    with torch.no_grad():
        net.loc.weight.zero_()
        net.loc.bias.copy_(torch.tensor([0.0, 0.0, -20.0, 0.0, 0.0, 0.0]))
    env = PegInHoleEnv("cuboid", num_envs=2, schedule="single_stage")
    pol = ForgePolicy(net, cfg, env)
    td = env.reset(TensorDict({"offset": torch.tensor([[4e-3, 0.0], [0.0, 4e-3]], dtype=torch.float64),
                               "reset_pose_error": torch.zeros(2, 5, dtype=torch.float64)}, [2]))
    td = pol(td)
    pol.observer.force_threshold = torch.tensor([5.0, 12.0])
    for _ in range(60):
        stepped = env.step(pol(td))
        td = stepped["next"]
    assert torch.allclose(stepped["action"][:, 2], torch.tensor([-5.0, -12.0]), atol=1e-4)
    assert float(env.sim.stiffness[:, 2].abs().max()) == 0.0  # the push is the feed-forward force alone
    assert torch.allclose(td["wrench_ext"][:, 2].float(), torch.tensor([5.0, 12.0]), rtol=0.1), td["wrench_ext"]
    assert float(td["z_disp"].abs().max()) < 1e-3  # resting on the surface, not in the hole


def test_tip_pose_and_keypoints():
    from sidiff.env import PegInHoleEnv

    env = PegInHoleEnv("cuboid", num_envs=2, schedule="single_stage")
    off = torch.tensor([[3e-3, -1e-3], [0.0, 2e-3]], dtype=torch.float64)
    td = env.reset(TensorDict({"offset": off, "reset_pose_error": torch.zeros(2, 5, dtype=torch.float64)}, [2]))
    tip = td["tip_pose"]
    assert torch.allclose(tip[:, :2].double(), off, atol=1e-6)
    assert bool((tip[:, 2] > 0).all()) and float(tip[:, 2].max()) < 1e-3  # just above the surface
    assert float(tip[:, 3:].abs().max()) < 1e-6
    depth = env.success_depth
    at_target = torch.tensor([[0.0, 0.0, -depth, 0.0, 0.0, 0.0]])
    assert float(keypoint_distance(at_target, depth, 0.01)) < 1e-7
    d1 = keypoint_distance(torch.tensor([[1e-3, 0.0, -depth, 0.0, 0.0, 0.0]]), depth, 0.01)
    d2 = keypoint_distance(torch.tensor([[1e-3, 0.0, -depth, 0.0, 0.0, 0.05]]), depth, 0.01)
    assert abs(float(d1) - 1e-3) < 1e-7 and float(d2) > float(d1)  # a yaw error moves the corners


def test_success_labels_follow_each_trial_to_its_end():
    done = torch.tensor([[False, True, False, False], [False, False, False, True]])
    succ = torch.tensor([[False, True, False, False], [False, False, False, False]])
    lab = success_labels(done, succ)
    assert lab[0, :2].tolist() == [1.0, 1.0] and bool(torch.isnan(lab[0, 2:]).all())
    assert lab[1].tolist() == [0.0, 0.0, 0.0, 0.0]


def test_train_saves_loads_resumes_and_evaluates(tmp_path):
    from sidiff.evaluation import run_trials
    from sidiff.policies import policy_schedule

    ppo = PPOConfig(num_envs=2, horizon=4, iterations=2, epochs=1, minibatches=2, save_every=5,
                    curriculum=(1e-3, 1e-4), stage_fractions=(0.5, 0.5))
    cfg = ForgeConfig(hidden=(16, 16))
    out = tmp_path / "rl"
    train_forge(out, cfg, ppo, progress=False, max_minutes=1e-6)  # one job: stops after iteration 0, saved
    meta = json.loads((out / "last" / "config.json").read_text())
    assert meta["kind"] == "forge" and meta["train"]["iteration"] == 1
    train_forge(out, cfg, ppo, progress=False)  # resumes at iteration 1, the second curriculum stage
    rows = [json.loads(line) for line in (out / "train_log.jsonl").read_text().splitlines()]
    assert [(r["iteration"], r["clearance"]) for r in rows] == [(0, 1e-3), (1, 1e-4)]
    actor, critic, cfg2, meta = load_forge(out / "last")
    assert cfg2 == cfg and meta["train"]["iteration"] == 2 and meta["train"]["stage"] == 1
    assert meta["train"]["scene"]["pose_error"]["hole_yaw"] == load_scene_config().pose_error.hole_yaw
    turned = override_scene(load_scene_config(), ["pose_error.hole_yaw=0.6"])
    with pytest.raises(ValueError, match=r"another scene \(it differs in pose_error.hole_yaw\)"):
        train_forge(out, cfg, ppo, progress=False, scene_cfg=turned)
    seen = []

    def spy(*a, **kw):  # the env of each stage is built on the run's scene
        seen.append(kw.get("scene_cfg"))
        return make_forge_env(*a, **kw)

    one = PPOConfig(**{**ppo.__dict__, "iterations": 1, "curriculum": (1e-4,), "stage_fractions": (1.0,)})
    train_forge(tmp_path / "turned", cfg, one, progress=False, scene_cfg=turned, env_factory=spy)
    assert seen == [turned]
    assert json.loads((tmp_path / "turned" / "last" / "config.json").read_text())["train"]["scene"]["pose_error"][
        "hole_yaw"] == 0.6
    with pytest.raises(ValueError, match=r"iterations 3 \(run: 2\) \(more iterations: pass extend=True"):
        train_forge(out, cfg, PPOConfig(**{**ppo.__dict__, "iterations": 3}), progress=False)
    with pytest.raises(ValueError, match="cannot extend a run of 2 iterations to 1"):
        train_forge(out, cfg, PPOConfig(**{**ppo.__dict__, "iterations": 1}), progress=False, extend=True)
    with pytest.raises(ValueError, match="extend changes only the iterations; also given: lr 0.01"):
        train_forge(out, cfg, PPOConfig(**{**ppo.__dict__, "iterations": 3, "lr": 0.01}), progress=False, extend=True)
    train_forge(out, cfg, PPOConfig(**{**ppo.__dict__, "iterations": 4}), progress=False, extend=True)
    rows = [json.loads(line) for line in (out / "train_log.jsonl").read_text().splitlines()]
    # the first run's stages kept (0 | 1), the added iterations at the last clearance
    assert [(r["iteration"], r["clearance"]) for r in rows] == [(0, 1e-3), (1, 1e-4), (2, 1e-4), (3, 1e-4)]
    meta = json.loads((out / "last" / "config.json").read_text())
    assert meta["train"]["iteration"] == 4 and meta["train"]["ppo"]["curriculum_iterations"] == 2
    longer = PPOConfig(**{**ppo.__dict__, "iterations": 4})
    train_forge(out, cfg, longer, progress=False)  # the same command again, with or without extend: done
    train_forge(out, cfg, longer, progress=False, extend=True)
    assert len((out / "train_log.jsonl").read_text().splitlines()) == 4
    assert policy_schedule(str(out / "last")) == "single_stage"
    res = run_trials(str(out / "last"), torch.tensor([[2e-3, 0.0], [0.0, -3e-3]], dtype=torch.float64),
                     num_envs=2, max_time=0.3, progress=False)
    assert res.success.shape == (2,) and bool((res.time <= 0.3 + 1e-9).all())
    weights = out / "last" / "model.safetensors"
    data = bytearray(weights.read_bytes())
    data[-3] ^= 0xFF
    weights.write_bytes(bytes(data))
    with pytest.raises(CheckpointError, match="model.safetensors: checksum mismatch"):
        load_forge(out / "last")


def test_bad_configs_are_named():
    with pytest.raises(ValueError, match="ForgeConfig.repeat"):
        ForgeConfig(repeat=0)
    with pytest.raises(ValueError, match="ForgeConfig.force_threshold"):
        ForgeConfig(force_threshold=(10.0, 5.0))
    with pytest.raises(ValueError, match="ForgeConfig.hole_position_noise"):
        ForgeConfig(hole_position_noise=float("nan"))
    with pytest.raises(ValueError, match="stage_fractions"):
        PPOConfig(curriculum=(1e-3, 1e-4), stage_fractions=(0.5, 0.4))
    with pytest.raises(ValueError, match="curriculum"):
        PPOConfig(curriculum=(-1e-3,), stage_fractions=(1.0,))
    with pytest.raises(ValueError, match="minibatches"):
        PPOConfig(num_envs=3, horizon=3, minibatches=2)
    with pytest.raises(ValueError, match="PPOConfig.num_envs"):
        PPOConfig(num_envs=0)


def test_train_rl_recipe_names_bad_flags(tmp_path, capsys):
    import importlib.util
    import sys
    from pathlib import Path

    path = Path(__file__).resolve().parent.parent / "recipes" / "train_rl.py"
    spec = importlib.util.spec_from_file_location("recipe_train_rl", path)
    recipe = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = recipe
    spec.loader.exec_module(recipe)
    with pytest.raises(SystemExit) as exc:
        recipe.run_recipe(recipe.main, ["--out", str(tmp_path / "x"), "--max-minutes", "-1"])
    assert exc.value.code == 2
    assert "--max-minutes must be positive, got -1.0" in capsys.readouterr().err


@pytest.mark.parametrize(("name", "frames", "torque_scale"), [
    ("forge-cuboid-cpu", 512_000, 0.5), ("forge-cuboid-gpu", 19_660_800, 0.5),
    ("forge-cuboid-gpu-m5", 19_660_800, 5.0)])
def test_the_shipped_forge_checkpoint_loads_and_acts(name, frames, torque_scale):
    """checkpoints/forge-cuboid-{cpu,gpu,gpu-m5}: strict load (checksums), the registry runs it single-stage,
    its F_ff within the 10 N evaluation threshold, its torques within its own bound."""
    from pathlib import Path

    from sidiff.env import PegInHoleEnv
    from sidiff.policies import make_policy, policy_schedule

    ckpt = Path(__file__).resolve().parent.parent / "checkpoints" / name
    actor, critic, cfg, meta = load_forge(ckpt)
    assert meta["train"]["frames"] == frames and meta["train"]["stage"] == 2
    assert cfg.torque_scale == torque_scale
    assert policy_schedule(str(ckpt)) == "single_stage"
    env = PegInHoleEnv("cuboid", num_envs=2, schedule="single_stage")
    pol = make_policy(str(ckpt), env)
    td = env.reset(TensorDict({"offset": torch.tensor([[2e-3, 0.0], [0.0, -3e-3]], dtype=torch.float64)}, [2]))
    for _ in range(10):
        stepped = env.step(pol(td))
        assert float(stepped["action"][:, :3].norm(dim=1).max()) <= cfg.eval_force_threshold + 1e-4
        assert float(stepped["action"][:, 3:].abs().max()) <= torque_scale + 1e-4
        assert bool(((stepped["success_prob"] >= 0) & (stepped["success_prob"] <= 1)).all())
        td = stepped["next"]
