import json
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from sidiff.checkpoint import CheckpointError, load_checkpoint, save_checkpoint
from sidiff.data import DatasetError, file_sha256, load_buffer, make_buffer, save_buffer, synthetic_two_mode
from sidiff.diffusion import DiffusionConfig, ForceDiffusionPolicy, compile_ddpm, make_actor
from sidiff.sampler import BalancedModeSampler
from sidiff.training import TrainConfig, train

CHECKPOINTS = Path(__file__).resolve().parent.parent / "checkpoints"  # the shipped releases


def _imbalanced(n0=300, n1=1500):
    td = synthetic_two_mode(n0 + n1)
    td["mode"] = torch.cat([torch.zeros(n0), torch.ones(n1)]).long()
    return td


def test_bbs_proportions_whatever_the_counts():
    rb = make_buffer(2000, sampler=BalancedModeSampler(ratio=0.5), batch_size=512, seed=0)
    rb.extend(_imbalanced())
    shares = [float((rb.sample()["mode"] == 0).float().mean()) for _ in range(50)]
    assert all(s == 0.5 for s in shares)
    rb2 = make_buffer(2000, sampler=BalancedModeSampler(ratio=0.25), batch_size=400, seed=0)
    rb2.extend(_imbalanced())
    assert float((rb2.sample()["mode"] == 0).float().mean()) == 0.25


def test_bbs_determinism_and_state_round_trip(tmp_path):
    def draw(seed):
        rb = make_buffer(2000, sampler=BalancedModeSampler(), batch_size=64, seed=seed)
        rb.extend(_imbalanced())
        return torch.stack([rb.sample()["episode"] for _ in range(5)])

    assert torch.equal(draw(1), draw(1))
    assert not torch.equal(draw(1), draw(2))
    s = BalancedModeSampler(ratio=0.3)
    s.dumps(tmp_path)
    t = BalancedModeSampler()
    t.loads(tmp_path)
    assert t.state_dict()["ratio"] == 0.3
    t.load_state_dict(BalancedModeSampler(ratio=0.7).state_dict())
    assert t.ratio == 0.7
    with pytest.raises(ValueError, match="1.5"):
        BalancedModeSampler(ratio=1.5)


def test_buffer_round_trip_and_truncation(tmp_path):
    rb = make_buffer(1000, tmp_path / "scratch")
    rb.extend(synthetic_two_mode(256))
    save_buffer(rb, tmp_path / "demos")
    back = load_buffer(tmp_path / "demos")
    assert len(back) == 256
    # damage: cut a storage file short
    files = sorted((tmp_path / "demos" / "storage").rglob("observation*.memmap"))
    assert files
    raw = files[0].read_bytes()
    files[0].write_bytes(raw[: len(raw) // 3])
    with pytest.raises(DatasetError, match="truncated"):
        load_buffer(tmp_path / "demos")
    with pytest.raises(DatasetError, match="no replay buffer"):
        load_buffer(tmp_path / "nothing")


def test_checkpoint_strict(tmp_path):
    pol = ForceDiffusionPolicy(DiffusionConfig(hidden_dim=64))
    save_checkpoint(tmp_path / "ck", pol, provenance={"seed": 0})
    back, meta = load_checkpoint(tmp_path / "ck")
    assert meta["format_version"] == 1 and "code_revision" in meta["provenance"]
    for k, v in pol.state_dict().items():
        assert torch.equal(v, back.state_dict()[k])
    cfg = json.loads((tmp_path / "ck" / "config.json").read_text())
    cfg["format_version"] = 99
    (tmp_path / "ck" / "config.json").write_text(json.dumps(cfg))
    with pytest.raises(CheckpointError, match="version 99"):
        load_checkpoint(tmp_path / "ck")
    cfg["format_version"] = 1
    cfg["policy"]["hidden_dim"] = 128
    (tmp_path / "ck" / "config.json").write_text(json.dumps(cfg))
    with pytest.raises(CheckpointError, match="do not match"):
        load_checkpoint(tmp_path / "ck")
    with pytest.raises(CheckpointError, match="not a sidiff checkpoint"):
        load_checkpoint(tmp_path)


@pytest.mark.parametrize("arch", ["fc", "transformer"])
def test_actor_is_a_tensordict_module(arch):
    from tensordict import TensorDict

    actor = make_actor(ForceDiffusionPolicy(DiffusionConfig(arch=arch, hidden_dim=64)))
    td = TensorDict({"observation": torch.randn(5, 36), "mode": torch.ones(5, 1, dtype=torch.long)}, [5])
    out = actor(td)
    assert out["action"].shape == (5, 6) and bool(torch.isfinite(out["action"]).all())


def test_bad_policy_inputs():
    pol = ForceDiffusionPolicy(DiffusionConfig(hidden_dim=32))
    with pytest.raises(ValueError, match=r"\(B, 36\)"):
        pol.sample(torch.zeros(2, 35), torch.zeros(2, dtype=torch.long))
    with pytest.raises(ValueError, match=r"\[2\]"):
        pol.sample(torch.zeros(2, 36), torch.tensor([0, 2]))
    with pytest.raises(ValueError, match="arch"):
        DiffusionConfig(arch="unet")


def test_per_mode_normalization(tmp_path):
    """Each mode's actions are scaled by their own statistics (the observation by global ones); a checkpoint
    keeps them; the DDPM output is mapped back by the row's mode; a column constant in a mode stays so."""
    td = _imbalanced(200, 600)
    td["action"][td["mode"] == 1] *= 0.05   # the insertion's small wiggle next to the search's large forces
    cfg = DiffusionConfig(hidden_dim=32, normalization="per_mode")
    pol = ForceDiffusionPolicy(cfg)
    pol.set_normalization(td["observation"], td["action"], td["mode"])
    assert pol.act_std.shape == (2, 6) and pol.obs_mean.shape == (36,)
    for m in (0, 1):
        sel = td["mode"] == m
        assert torch.allclose(pol.act_std[m], td["action"][sel].std(0), rtol=1e-4)
    assert float(pol.act_std[1].mean()) < 0.1 * float(pol.act_std[0].mean())
    save_checkpoint(tmp_path / "ck", pol)
    back, _ = load_checkpoint(tmp_path / "ck")
    assert torch.equal(back.act_std, pol.act_std) and back.cfg.normalization == "per_mode"
    for p in pol.net.parameters():
        torch.nn.init.zeros_(p)  # eps_hat = 0: a_0 is the noise scaled and shifted by the mode's statistics
    g = torch.Generator().manual_seed(0)
    out = pol.sample(td["observation"][:400], td["mode"][:400] * 0 + torch.arange(400) % 2, generator=g)
    assert float(out[1::2].std(0).mean()) < 0.2 * float(out[0::2].std(0).mean())
    td["action"][td["mode"] == 1, 2] = 8.0   # a constant push along z in mode 1
    pol.set_normalization(td["observation"], td["action"], td["mode"])
    out = pol.sample(td["observation"][:8], torch.ones(8, dtype=torch.long), generator=g)
    assert torch.allclose(out[:, 2], torch.full((8,), 8.0), atol=1e-4)
    with pytest.raises(ValueError, match="per_mode"):
        DiffusionConfig(normalization="per_mode", use_mode=False)
    with pytest.raises(ValueError, match="normalization"):
        DiffusionConfig(normalization="minmax")
    with pytest.raises(ValueError, match="modes"):
        pol.set_normalization(td["observation"], td["action"])


def _conditional_error(policy, use_mode, swap=False):
    td = synthetic_two_mode(2000, seed=123, noise=0.0)
    obs, mode, target = td["observation"], td["mode"], td["action"]
    prompt = (1 - mode) if swap else mode
    g = torch.Generator().manual_seed(0)
    pred = policy.sample(obs, prompt if use_mode else None, generator=g)
    return float((pred - target).abs()[:, :4].mean())


@pytest.mark.slow
def test_mode_prompt_is_learned_and_swaps_behaviour(tmp_path):
    data = synthetic_two_mode(8000, seed=0)
    cfg = TrainConfig(epochs=60, batch_size=512, lr=2e-3, save_every=1000, seed=0)
    small = {"hidden_dim": 256}
    with_mode = train(data, tmp_path / "mode", DiffusionConfig(**small), cfg, progress=False)
    no_mode = train(data, tmp_path / "nomode", DiffusionConfig(use_mode=False, **small), cfg, progress=False)
    err = _conditional_error(with_mode, True)
    err_swapped = _conditional_error(with_mode, True, swap=True)
    err_none = _conditional_error(no_mode, False)
    print(f"mean |error|: mode {err:.3f}, swapped prompt {err_swapped:.3f}, no mode embedding {err_none:.3f}")
    assert err < 0.35
    assert err_swapped > 4 * err   # the prompt, not the observation, selects the behaviour
    assert err_none > 4 * err      # without the token the two modes blur into one
    # swapping the prompt gives the other mode's conditional mean: its z force sign flips
    obs = synthetic_two_mode(500, seed=7)["observation"]
    fz0 = with_mode.sample(obs, torch.zeros(500, dtype=torch.long))[:, 2].mean()
    fz1 = with_mode.sample(obs, torch.ones(500, dtype=torch.long))[:, 2].mean()
    assert abs(float(fz0) - 3.0) < 0.3 and abs(float(fz1) + 3.0) < 0.3


def test_training_resumes(tmp_path):
    data = synthetic_two_mode(1024)
    cfg = TrainConfig(epochs=4, batch_size=256, save_every=2, seed=0)
    train(data, tmp_path, DiffusionConfig(hidden_dim=32), TrainConfig(**{**cfg.__dict__, "epochs": 2}),
          progress=False)
    lines = (tmp_path / "train_log.jsonl").read_text().splitlines()
    cfg_file = tmp_path / "last" / "config.json"
    meta = json.loads(cfg_file.read_text())
    assert meta["provenance"]["code_revision_at_start"] == meta["provenance"]["code_revision"]
    meta["provenance"]["code_revision_at_start"] = "abc123"   # as if started on another revision
    cfg_file.write_text(json.dumps(meta))
    with pytest.raises(ValueError, match="extend"):   # another --epochs must be explicit
        train(data, tmp_path, DiffusionConfig(hidden_dim=32), cfg, progress=False)
    train(data, tmp_path, DiffusionConfig(hidden_dim=32), cfg, progress=False, extend=True)
    lines = (tmp_path / "train_log.jsonl").read_text().splitlines()
    assert [json.loads(x)["epoch"] for x in lines] == [2, 4]
    assert json.loads(cfg_file.read_text())["provenance"]["code_revision_at_start"] == "abc123"  # kept across resumes


def test_training_keeps_snapshots_for_success_against_epochs(tmp_path):
    data = synthetic_two_mode(512)
    train(data, tmp_path, DiffusionConfig(hidden_dim=32),
          TrainConfig(epochs=4, batch_size=256, save_every=1, keep_every=2, seed=0), progress=False)
    assert sorted(p.name for p in tmp_path.glob("epoch_*")) == ["epoch_00002", "epoch_00004"]
    last, _ = load_checkpoint(tmp_path / "last")
    snap, meta = load_checkpoint(tmp_path / "epoch_00004")
    assert meta["provenance"]["epoch"] == 4 and not (tmp_path / "epoch_00004" / "trainer.pt").exists()
    for a, b in zip(last.state_dict().values(), snap.state_dict().values(), strict=True):
        assert torch.equal(a, b)   # the snapshot of the final epoch is the final model
    with pytest.raises(ValueError, match="keep_every"):
        TrainConfig(save_every=50, keep_every=75)


def test_fused_fc_sampling_equals_the_plain_network():
    pol = ForceDiffusionPolicy(DiffusionConfig(hidden_dim=64))
    obs, mode = torch.randn(4, 36), torch.tensor([0, 1, 0, 1])
    table, w, c = pol.net.fused_step_tables()
    a = torch.randn(4, 6)
    prepared = pol.net.prepare(pol.net.condition(obs, mode))
    for k in (0, 17, 49):
        plain = pol.net.step(prepared, a, torch.full((4,), k))
        fused = pol.net.trunk(prepared + c + table[k] + a @ w.T)
        assert torch.allclose(plain, fused, atol=1e-5)


@pytest.mark.parametrize("batch", [3, 100])
def test_fused_ddpm_chain_equals_the_textbook_chain(batch):
    """The folded FC sampler (8 ops per step) against Eq. 8 written out with the plain network."""
    pol = ForceDiffusionPolicy(DiffusionConfig(hidden_dim=64)).eval()
    obs, mode = torch.randn(batch, 36), torch.arange(batch) % 2
    fast = pol.sample(obs, mode, generator=torch.Generator().manual_seed(3))
    g = torch.Generator().manual_seed(3)
    sch = pol.schedule
    obs_n, m = pol._inputs(obs, mode)
    prepared = pol.net.prepare(pol.net.condition(obs_n, m))
    a = torch.randn(batch, 6, generator=g)
    z = torch.randn((sch.steps, batch, 6), generator=g)
    with torch.no_grad():
        for k in range(sch.steps - 1, -1, -1):
            eps = pol.net.step(prepared, a, torch.full((batch,), k))
            a = (a - sch.coef_eps[k] * eps) / sch.alphas[k].sqrt()
            if k > 0:
                a = a + sch.sigma[k] * z[k]
    ref = a * pol.act_std + pol.act_mean
    assert torch.allclose(fast, ref, atol=1e-4), (fast - ref).abs().max()


@pytest.mark.slow
def test_the_compiled_ddpm_chain_equals_the_eager_one():
    """compile_ddpm (TorchInductor, C++ wrapper) draws the same noise and gives the eager chain's F_ff."""
    pol = ForceDiffusionPolicy(DiffusionConfig(hidden_dim=64, embed_dim=32, steps=6)).eval()
    fast = compile_ddpm(pol)
    for batch in (1, 3):
        obs, mode = torch.randn(batch, 36), torch.arange(batch) % 2
        ref = pol.sample(obs, mode, generator=torch.Generator().manual_seed(5))
        out = fast(obs, mode, torch.Generator().manual_seed(5))
        assert out.shape == (batch, 6)
        assert torch.allclose(out, ref, atol=1e-5), (out - ref).abs().max()
    with pytest.raises(ValueError, match="arch='transformer'"):
        compile_ddpm(ForceDiffusionPolicy(DiffusionConfig(arch="transformer")))


@pytest.mark.slow
def test_compiled_actor_through_the_registry_is_built_once_and_matches_eager(tmp_path):
    """evaluate.py --compile: make_policy hands every chunk of trials the same compiled actor, whose
    actions (torch's global RNG, as the eager actor draws them) equal the eager chain's."""
    from types import SimpleNamespace

    from tensordict import TensorDict

    from sidiff.policies import make_policy

    pol = ForceDiffusionPolicy(DiffusionConfig(hidden_dim=64, embed_dim=32, steps=6)).eval()
    save_checkpoint(tmp_path / "ck", pol)
    env = SimpleNamespace(device=torch.device("cpu"), num_envs=3)
    fast = make_policy(tmp_path / "ck", env, sampling={"compile": True})
    assert make_policy(tmp_path / "ck", env, sampling={"compile": True}) is fast
    eager = make_policy(tmp_path / "ck", env)
    td = TensorDict({"observation": torch.randn(3, 36), "mode": torch.tensor([0, 1, 0])}, [3])
    torch.manual_seed(11)
    a_fast = fast(td.clone())["action"]
    torch.manual_seed(11)
    a_eager = eager(td.clone())["action"]
    assert torch.allclose(a_fast, a_eager, atol=1e-5), (a_fast - a_eager).abs().max()
    with pytest.raises(ValueError, match="compile=True"):
        make_actor(pol, sampler="ddim", compile=True)


def test_ddim_eta():
    """eta = 1 on all 50 steps draws from the DDPM chain's distribution (the shipped checkpoint, one
    observation, 4,000 draws: per-axis mean and std within 8 % of the action's std); eta is checked."""
    from sidiff.checkpoint import load_checkpoint

    pol, _ = load_checkpoint("checkpoints/sidiff-cuboid")
    obs = torch.zeros(4000, 36)
    obs[:, 2] = obs[:, 20] = 7.0   # pressing on the surface with 7 N
    mode = torch.zeros(4000, dtype=torch.long)
    g = torch.Generator().manual_seed(0)
    ddpm = pol.sample(obs, mode, generator=g)
    eta1 = pol.sample(obs, mode, sampler="ddim", steps=50, eta=1.0, generator=g)
    scale = pol.act_std
    assert float(ddpm[:, :2].std(0).min()) > 0.5   # a spread to compare
    assert torch.all((ddpm.mean(0) - eta1.mean(0)).abs() < 0.08 * scale)
    assert torch.all((ddpm.std(0) - eta1.std(0)).abs() < 0.08 * scale)
    with pytest.raises(ValueError, match="eta"):
        pol.sample(obs[:2], mode[:2], sampler="ddim", eta=1.5)


@pytest.mark.parametrize("name", ["sidiff-cuboid", "sidiff-cuboid-offaxis"])
def test_the_shipped_checkpoint_loads_and_acts(name):
    """checkpoints/sidiff-cuboid(-offaxis): strict load (format version, checksum), a mode-conditioned FC
    DDPM-50 that gives finite F_ff for both modes; its model card names its data and figures."""
    from tensordict import TensorDict

    from sidiff.policies import policy_schedule

    ckpt = CHECKPOINTS / name
    pol, meta = load_checkpoint(ckpt)
    assert meta["format_version"] == 1 and pol.cfg.use_mode and pol.cfg.steps == 50
    assert meta["train"]["mode_counts"][0] > 0 and policy_schedule(ckpt) == "two_stage"
    td = TensorDict({"observation": torch.randn(2, 36), "mode": torch.tensor([[0], [1]])}, [2])
    torch.manual_seed(0)
    act = make_actor(pol.eval())(td)["action"]
    assert act.shape == (2, 6) and bool(torch.isfinite(act).all())
    card = (ckpt / "README.md").read_text()
    assert "Teacher-R" in card and "96 trials" in card


@pytest.mark.parametrize("teacher_name", ["sidiff-cuboid", "sidiff-cuboid-offaxis"])
def test_the_shipped_distilled_checkpoint_is_its_teachers_network_with_its_own_sampler(teacher_name):
    """checkpoints/<teacher>-consistency: strict load, objective consistency, the teacher's architecture
    and normalisation (its data), runs two-stage with its own 2-step sampler, refuses the DDPM chain."""
    from tensordict import TensorDict

    from sidiff.policies import policy_schedule

    name = f"{teacher_name}-consistency"
    pol, meta = load_checkpoint(CHECKPOINTS / name)
    teacher, teacher_meta = load_checkpoint(CHECKPOINTS / teacher_name)
    assert pol.cfg.objective == "consistency" and meta["provenance"]["teacher"] == f"checkpoints/{teacher_name}"
    assert meta["provenance"]["data"] == teacher_meta["provenance"]["data"]
    assert meta["train"]["mode_counts"] == teacher_meta["train"]["mode_counts"]
    student = pol.cfg.to_dict()
    own = student.pop("sample_levels", None)  # the student's own consistency levels, where chosen
    assert {**student, "objective": "ddpm"} == teacher.cfg.to_dict()
    assert own == ([49, 6] if teacher_name == "sidiff-cuboid-offaxis" else None)
    # the off-axis pair's own dither, chosen for each on the validation seed (docs/policy.md, "Dither")
    expected = 3.0 if teacher_name == "sidiff-cuboid-offaxis" else 0.0
    assert pol.cfg.dither == teacher.cfg.dither == expected
    if expected:
        assert meta["provenance"]["dither_scan"]["seed"] == 1000 == teacher_meta["provenance"]["dither_scan"]["seed"]
    assert torch.equal(pol.act_mean, teacher.act_mean) and torch.equal(pol.obs_std, teacher.obs_std)
    assert policy_schedule(CHECKPOINTS / name) == "two_stage"
    td = TensorDict({"observation": torch.randn(2, 36), "mode": torch.tensor([[0], [1]])}, [2])
    act = make_actor(pol.eval())(td)["action"]
    assert act.shape == (2, 6) and bool(torch.isfinite(act).all())
    with pytest.raises(ValueError, match="consistency"):
        pol.sample(td["observation"], td["mode"], sampler="ddpm")
    assert "288" in (CHECKPOINTS / name / "README.md").read_text()


def test_sampled_actions_are_clipped_to_the_demonstrated_range_per_mode(tmp_path):
    from safetensors.torch import load_file, save_file

    td = synthetic_two_mode(400, seed=0)
    pol = ForceDiffusionPolicy(DiffusionConfig()).eval()
    assert torch.isinf(pol.act_lo).all() and torch.isinf(pol.act_hi).all()  # no range fitted: no clip
    pol.set_normalization(td["observation"], td["action"], td["mode"])
    for m in (0, 1):
        sel = td["action"][td["mode"] == m]
        assert torch.equal(pol.act_lo[m], sel.min(0).values) and torch.equal(pol.act_hi[m], sel.max(0).values)
    obs, mode = td["observation"][:64], td["mode"][:64]
    with torch.no_grad():  # an untrained net's chain wanders: some raw outputs leave the range
        pol.net.cond_proj.weight.mul_(50)
        raw = pol.sample(obs, mode, generator=torch.Generator().manual_seed(0), clip=False)
        out = pol.sample(obs, mode, generator=torch.Generator().manual_seed(0))
    lo, hi = pol.act_lo[mode], pol.act_hi[mode]
    outside = (raw < lo) | (raw > hi)
    assert outside.any() and (~outside).any()
    assert ((out >= lo) & (out <= hi)).all()
    assert torch.equal(out[~outside], raw[~outside])
    # a checkpoint written before the range existed loads without it and samples unclipped
    save_checkpoint(tmp_path / "ck", pol)
    w = tmp_path / "ck" / "model.safetensors"
    tensors = {k: v for k, v in load_file(str(w)).items() if k not in ("act_lo", "act_hi")}
    save_file(tensors, str(w))
    meta = json.loads((tmp_path / "ck" / "config.json").read_text())
    meta["sha256"]["model.safetensors"] = file_sha256(w)  # as that older save wrote it
    (tmp_path / "ck" / "config.json").write_text(json.dumps(meta))
    old, _ = load_checkpoint(tmp_path / "ck")
    assert torch.isinf(old.act_lo).all()
    with torch.no_grad():
        assert torch.equal(old.sample(obs, mode, generator=torch.Generator().manual_seed(0)), raw)


_HIDE_SIM = """
import importlib.abc, importlib.util, runpy, sys
HIDDEN = ("warp", "newton", "mujoco", "mujoco_warp", "pytorch_kinematics", "rerun")
class Hide(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path, target=None):
        if name.split(".")[0] in HIDDEN:
            raise ModuleNotFoundError(f"hidden: {name}", name=name)
        return None
_find = importlib.util.find_spec
importlib.util.find_spec = lambda name, package=None: None if name.split(".")[0] in HIDDEN else _find(name, package)
sys.meta_path.insert(0, Hide())
"""


def test_training_from_a_buffer_needs_no_simulator_packages(tmp_path):
    """Training reads a buffer and writes a checkpoint with Warp, Newton, MuJoCo, pytorch-kinematics and Rerun
    unimportable: a GPU machine that lacks them needs only the TorchRL / TensorDict wheels to train."""
    rb = make_buffer(1000, tmp_path / "scratch")
    rb.extend(synthetic_two_mode(512))
    save_buffer(rb, tmp_path / "demos")
    recipe = Path(__file__).resolve().parents[1] / "recipes" / "train.py"
    code = _HIDE_SIM + f"sys.argv = ['train.py', *sys.argv[1:]]\nrunpy.run_path({str(recipe)!r}, run_name='__main__')\n"
    res = subprocess.run([sys.executable, "-c", code, "--data", str(tmp_path / "demos"), "--out", str(tmp_path / "run"),
                          "--epochs", "1", "--batch-size", "128", "--no-progress"],
                         capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stdout + res.stderr
    assert (tmp_path / "run" / "last" / "model.safetensors").is_file()
    probe = subprocess.run([sys.executable, "-c", _HIDE_SIM + "import warp"],
                           capture_output=True, text=True, timeout=60)
    assert probe.returncode != 0 and "hidden: warp" in probe.stderr  # the packages really were hidden


def test_dither_adds_white_noise_to_the_lateral_forces_only():
    from tensordict import TensorDict

    from sidiff.diffusion import check_dither

    pol = ForceDiffusionPolicy(DiffusionConfig(hidden_dim=32)).eval()
    n = 512
    obs = torch.randn(n, 36)
    mode = torch.zeros(n, 1, dtype=torch.long)
    trial = torch.arange(n).reshape(n, 1)
    time = torch.zeros(n, 1)
    td = TensorDict({"observation": obs, "mode": mode, "trial": trial, "time": time}, [n])
    # per trial (CPU): the chain's draws come first from the trial's generator, the dither's after them
    plain = make_actor(pol, per_trial=(3, 0.01))(td.clone())["action"]
    dithered = make_actor(pol, per_trial=(3, 0.01), dither=2.0)(td.clone())["action"]
    assert torch.equal(plain[:, 2:], dithered[:, 2:])
    diff = dithered[:, :2] - plain[:, :2]
    assert 1.8 < float(diff.std()) < 2.2 and abs(float(diff.mean())) < 0.2
    # from torch's RNG: the same chain draws under the same seed, the noise after them
    outs = []
    for d in (0.0, 2.0):
        torch.manual_seed(5)
        outs.append(make_actor(pol, dither=d)(td.select("observation", "mode").clone())["action"])
    assert torch.equal(outs[0][:, 2:], outs[1][:, 2:])
    assert 1.8 < float((outs[1][:, :2] - outs[0][:, :2]).std()) < 2.2
    for bad in (-1.0, float("nan"), True, "2"):
        with pytest.raises(ValueError, match="dither must be a finite number of newtons >= 0"):
            check_dither(bad)
