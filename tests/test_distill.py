import json

import pytest
import torch

from sidiff.checkpoint import load_checkpoint
from sidiff.data import make_buffer, synthetic_two_mode
from sidiff.diffusion import DiffusionConfig, ForceDiffusionPolicy, check_sampling, make_actor
from sidiff.distill import DistillConfig, distill
from sidiff.training import TrainConfig, train


def _buffer(n: int, seed: int = 0):
    data = synthetic_two_mode(n, seed=seed)
    rb = make_buffer(n)
    rb.extend(data)
    return rb


def test_consistency_sampler_settings():
    assert ForceDiffusionPolicy.consistency_steps(1, 50) == [49]
    assert ForceDiffusionPolicy.consistency_steps(2, 50) == [49, 24]
    assert ForceDiffusionPolicy.consistency_steps(4, 50) == [49, 37, 24, 12]
    with pytest.raises(ValueError, match="needs a distilled policy"):
        check_sampling("consistency", 2, 0.0, "ddpm")
    with pytest.raises(ValueError, match="not 'ddim'"):
        check_sampling("ddim", 2, 0.0, "consistency")
    with pytest.raises(ValueError, match="eta"):
        check_sampling("consistency", 2, 0.5)
    with pytest.raises(ValueError, match="'flow'"):
        check_sampling("flow", 2, 0.0)
    with pytest.raises(ValueError, match="objective"):
        DiffusionConfig(objective="flow")
    ddpm = ForceDiffusionPolicy(DiffusionConfig(hidden_dim=32))
    with pytest.raises(ValueError, match="needs a distilled policy"):
        make_actor(ddpm, sampler="consistency")
    with pytest.raises(ValueError, match="DDPM policy"):
        distill(ForceDiffusionPolicy(DiffusionConfig(hidden_dim=32, objective="consistency")), _buffer(64), "/tmp/x",
                DistillConfig(epochs=1, batch_size=32), progress=False)
    with pytest.raises(ValueError, match="skip"):
        DistillConfig(skip=0)


def test_distillation_resumes_exactly_and_keeps_its_settings(tmp_path):
    rb = _buffer(1024)
    teacher = train(synthetic_two_mode(1024), tmp_path / "t", DiffusionConfig(hidden_dim=32),
                    TrainConfig(epochs=1, batch_size=256, seed=0), progress=False)
    cfg = DistillConfig(epochs=3, batch_size=256, save_every=1)
    whole = distill(tmp_path / "t" / "last", rb, tmp_path / "a", cfg, progress=False)
    distill(teacher, rb, tmp_path / "b", DistillConfig(**{**cfg.__dict__, "epochs": 1}), progress=False)
    with pytest.raises(ValueError, match="'lr'"):
        distill(teacher, rb, tmp_path / "b", DistillConfig(**{**cfg.__dict__, "lr": 1e-3}), progress=False)
    resumed = distill(teacher, rb, tmp_path / "b", cfg, progress=False)
    for (k, v), w in zip(whole.state_dict().items(), resumed.state_dict().values(), strict=True):
        assert torch.equal(v, w), k
    log = [json.loads(x)["epoch"] for x in (tmp_path / "b" / "distill_log.jsonl").read_text().splitlines()]
    assert log == [1, 2, 3]
    student, meta = load_checkpoint(tmp_path / "a" / "last")
    assert student.cfg.objective == "consistency" and meta["provenance"]["teacher"].endswith("last")
    assert any(not torch.equal(a, b) for a, b in zip(student.state_dict().values(), teacher.state_dict().values(),
                                                     strict=True))
    obs, mode = synthetic_two_mode(8, seed=3)["observation"], torch.zeros(8, dtype=torch.long)
    runs = [({"steps": k}, student.consistency_steps(k, student.cfg.steps)) for k in (1, 2, 4)]
    runs += [({"levels": (49, 6)}, [49, 6]), ({"levels": [49, 30, 3]}, [49, 30, 3])]
    for k, (kwargs, levels) in enumerate(runs):  # the sampler's fused FC steps are the textbook chain
        fast = student.sample(obs, mode, **kwargs, generator=torch.Generator().manual_seed(k), clip=False)
        g = torch.Generator().manual_seed(k)
        obs_n, m = student._inputs(obs, mode)
        host = student.schedule.host

        def f(a_k, lv, o=obs_n, md=m):
            return student.a0_estimate(o, md, a_k, torch.full((8,), lv, dtype=torch.long))

        with torch.no_grad():
            a0 = f(torch.randn(8, 6, generator=g), levels[0])
            for lv in levels[1:]:
                a0 = f(host["sqrt_abar"][lv] * a0 + host["sqrt_1m_abar"][lv] * torch.randn(8, 6, generator=g), lv)
        mean, std = student._act_stats(m)
        assert torch.allclose(fast, a0 * std + mean, atol=1e-4), kwargs
    actor = make_actor(student)  # its own sampler by default
    from tensordict import TensorDict

    out = actor(TensorDict({"observation": obs, "mode": mode[:, None]}, [8]))
    assert out["action"].shape == (8, 6) and bool(torch.isfinite(out["action"]).all())


def test_consistency_levels_are_checked_and_a_checkpoint_keeps_its_own(tmp_path):
    from sidiff.checkpoint import CheckpointError, save_checkpoint
    from sidiff.diffusion import check_levels

    assert check_levels([49, 6], 50) == (49, 6)
    for bad, match in (([48, 6], "start at the top level 49"), ([49, 49], "decrease strictly"),
                       ([49, -2], "decrease strictly"), ([], "non-empty"), ([49, 6.0], "non-empty"),
                       (7, "sequence of ints")):
        with pytest.raises(ValueError, match=match):
            check_levels(bad, 50)
    with pytest.raises(ValueError, match="not both"):
        check_sampling(None, 2, 0.0, "consistency", levels=[49, 6])
    with pytest.raises(ValueError, match="apply to the consistency sampler, got sampler 'ddpm'"):
        check_sampling(None, None, 0.0, "ddpm", levels=[49, 6])
    with pytest.raises(ValueError, match="apply to the consistency sampler, got sampler 'ddim'"):
        check_sampling("ddim", None, 0.0, levels=[49, 6])
    with pytest.raises(ValueError, match="needs objective 'consistency'"):
        DiffusionConfig(sample_levels=(49, 6))
    with pytest.raises(ValueError, match="sample_levels must start at the top level 9"):
        DiffusionConfig(steps=10, objective="consistency", sample_levels=(49, 6))
    assert "sample_levels" not in DiffusionConfig().to_dict()  # the older checkpoints' config, unchanged

    cfg = DiffusionConfig(hidden_dim=32, objective="consistency", sample_levels=[49, 6])
    assert cfg.sample_levels == (49, 6) and cfg.to_dict()["sample_levels"] == [49, 6]
    torch.manual_seed(0)
    student = ForceDiffusionPolicy(cfg)
    save_checkpoint(tmp_path / "s", student)
    loaded, _ = load_checkpoint(tmp_path / "s")
    assert loaded.cfg.sample_levels == (49, 6) and loaded.sampling_levels() == [49, 6]
    assert loaded.sampling_levels(steps=2) == [49, 24] and loaded.sampling_levels(levels=[49, 3]) == [49, 3]
    obs, mode = synthetic_two_mode(8, seed=3)["observation"], torch.zeros(8, dtype=torch.long)

    def draw(**kw):
        return loaded.sample(obs, mode, generator=torch.Generator().manual_seed(1), **kw)

    assert torch.equal(draw(), draw(levels=[49, 6])) and not torch.equal(draw(), draw(steps=2))
    meta = json.loads((tmp_path / "s" / "config.json").read_text())
    meta["policy"]["sample_levels"] = [40, 6]
    (tmp_path / "s" / "config.json").write_text(json.dumps(meta))
    with pytest.raises(CheckpointError, match=r"s: bad policy config .*top level 49.*\[40, 6\]"):
        load_checkpoint(tmp_path / "s")


@pytest.mark.slow
def test_distilled_sampler_keeps_the_conditional_in_two_steps(tmp_path):
    """A 2-step consistency sampler distilled from a DDPM on the two-mode set reproduces each mode's
    conditional as the 50-step chain does, and the mode prompt still selects it."""
    data = synthetic_two_mode(8000, seed=0)
    teacher = train(data, tmp_path / "t", DiffusionConfig(hidden_dim=256),
                    TrainConfig(epochs=60, batch_size=512, lr=2e-3, save_every=1000, seed=0), progress=False)
    rb = make_buffer(8000)
    rb.extend(data)
    student = distill(teacher, rb, tmp_path / "cm", DistillConfig(epochs=20, batch_size=512, lr=2e-4),
                      progress=False)
    test = synthetic_two_mode(2000, seed=123, noise=0.0)
    obs, mode, target = test["observation"], test["mode"], test["action"]
    g = torch.Generator().manual_seed(0)
    err_ddpm = float((teacher.sample(obs, mode, generator=g) - target).abs()[:, :4].mean())
    err = {k: float((student.sample(obs, mode, steps=k, generator=g) - target).abs()[:, :4].mean()) for k in (1, 2, 4)}
    swapped = float((student.sample(obs, 1 - mode, steps=2, generator=g) - target).abs()[:, :4].mean())
    print(f"mean |error|: ddpm-50 {err_ddpm:.3f}, consistency {err}, swapped prompt {swapped:.3f}")
    assert err[2] < 0.35 and err[2] < 1.5 * err_ddpm + 0.05
    assert swapped > 4 * err[2]
