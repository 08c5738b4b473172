"""Choosing a diffusion checkpoint's execution settings (a distilled policy's consistency levels, any
policy's dither): the plateau rule, the scan's resume and its checks, and writing the choice into a
checkpoint."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import pytest
import torch

from sidiff.checkpoint import CheckpointError, load_checkpoint, read_meta, save_checkpoint
from sidiff.diffusion import DiffusionConfig, ForceDiffusionPolicy
from sidiff.levels import (
    choose_level,
    default_candidates,
    plateau,
    scan_dither,
    scan_levels,
    write_dither,
    write_sample_levels,
)

RECIPES = Path(__file__).resolve().parents[1] / "recipes"


def _recipe(name: str):
    spec = importlib.util.spec_from_file_location(name, RECIPES / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _student(path: Path, **kw) -> Path:
    torch.manual_seed(0)
    save_checkpoint(path, ForceDiffusionPolicy(DiffusionConfig(hidden_dim=32, objective="consistency", **kw)))
    return path


def test_plateau_rule_keeps_the_middle_of_the_run_around_the_best():
    # The recommended student's scan on seed 0 (288 trials per level; docs/results.md): 3-9 form the plateau.
    scan = {3: (272, 288), 6: (275, 288), 9: (279, 288), 12: (266, 288), 18: (263, 288), 24: (252, 288),
            36: (254, 288)}
    assert plateau(scan) == [3, 6, 9] and choose_level(scan) == 6
    assert choose_level({6: (10, 20)}) == 6
    assert plateau({3: (50, 100), 6: (50, 100), 9: (50, 100)}) == [3, 6, 9]  # a tie keeps every level
    assert choose_level({3: (90, 100), 6: (91, 100), 9: (10, 100), 12: (92, 100)}) == 12  # not across a dip
    assert choose_level({3: (95, 100), 6: (96, 100), 9: (20, 100)}) == 3  # of two middles the lower
    with pytest.raises(ValueError, match="no candidate"):
        plateau({})
    with pytest.raises(ValueError, match="level 6: 5 successes of 4 trials"):
        plateau({6: (5, 4)})
    assert default_candidates(50) == [3, 6, 9, 12, 18, 24, 36]
    assert all(1 <= k <= 8 for k in default_candidates(10))
    with pytest.raises(ValueError, match="got 2"):
        default_candidates(2)


def test_write_sample_levels_changes_the_config_only_and_records_the_scan(tmp_path):
    ckpt = _student(tmp_path / "s")
    before = read_meta(ckpt)
    weights = (ckpt / "model.safetensors").read_bytes()
    write_sample_levels(ckpt, [49, 9], {"seed": 1000, "plateau": [6, 9, 12]})
    meta = read_meta(ckpt)
    assert meta["policy"]["sample_levels"] == [49, 9] and meta["sha256"] == before["sha256"]
    assert meta["provenance"]["sample_levels_scan"] == {"seed": 1000, "plateau": [6, 9, 12], "previous": None}
    assert (ckpt / "model.safetensors").read_bytes() == weights
    assert load_checkpoint(ckpt)[0].sampling_levels() == [49, 9]
    write_sample_levels(ckpt, [49, 6])
    assert read_meta(ckpt)["provenance"]["sample_levels_scan"]["previous"] == [49, 9]
    text = (ckpt / "config.json").read_text()
    with pytest.raises(ValueError, match=r"top level 49.*\[48, 6\]"):
        write_sample_levels(ckpt, [48, 6])
    assert (ckpt / "config.json").read_text() == text  # a refused write leaves the file as it was
    torch.manual_seed(0)
    save_checkpoint(tmp_path / "ddpm", ForceDiffusionPolicy(DiffusionConfig(hidden_dim=32)))
    with pytest.raises(CheckpointError, match="objective is 'ddpm'"):
        write_sample_levels(tmp_path / "ddpm", [49, 6])


def test_scan_refuses_what_it_cannot_scan(tmp_path):
    ckpt = _student(tmp_path / "s")
    offsets = torch.tensor([[0.002, 0.0]])
    torch.manual_seed(0)
    save_checkpoint(tmp_path / "ddpm", ForceDiffusionPolicy(DiffusionConfig(hidden_dim=32)))
    with pytest.raises(ValueError, match="objective is 'ddpm'"):
        scan_levels(tmp_path / "ddpm", [6], offsets, out=tmp_path / "o", seed=0)
    with pytest.raises(ValueError, match=r"candidate levels.*decrease strictly.*\[49, 49\]"):
        scan_levels(ckpt, [49], offsets, out=tmp_path / "o", seed=0)
    with pytest.raises(ValueError, match=r"repeat: \[6, 6\]"):
        scan_levels(ckpt, [6, 6], offsets, out=tmp_path / "o", seed=0)


@pytest.mark.slow
def test_tune_levels_recipe_scans_resumes_and_writes_the_choice(tmp_path, monkeypatch, capsys):
    """Two candidates on one short trial each: the files, the table and the plot are written, a re-run reads
    the finished candidates back instead of simulating, a scan of other trials in the same folder is
    refused, and --write sets the checkpoint's levels."""
    import sidiff.evaluation as evaluation

    ckpt = _student(tmp_path / "s")
    common = ["--checkpoint", str(ckpt), "--levels", "6", "24", "--regions", "1", "--distances-mm", "2",
              "--trials", "1", "--max-time", "0.05", "--num-envs", "1", "--out", str(tmp_path / "scan"),
              "--no-progress"]
    choice = _recipe("tune_levels").main(common)
    assert choice["levels"][0] == 49 and choice["levels"][1] in (6, 24) and choice["trials"] == 1
    for name in ("level_6.json", "level_24.json", "levels.md", "levels.csv", "choice.json"):
        assert (tmp_path / "scan" / name).is_file(), name
    assert (tmp_path / "scan" / "levels.png").stat().st_size > 1000
    rec = json.loads((tmp_path / "scan" / "level_6.json").read_text())
    assert rec["levels"] == [49, 6] and rec["trials"] == 1 and len(rec["success"]) == 1
    assert "| 49, 6 |" in (tmp_path / "scan" / "levels.md").read_text()

    def no_run(*a, **k):
        raise AssertionError("a finished candidate ran again")

    monkeypatch.setattr(evaluation, "run_trials", no_run)
    again = _recipe("tune_levels").main([*common, "--write"])
    assert again["levels"] == choice["levels"]
    assert read_meta(ckpt)["policy"]["sample_levels"] == choice["levels"]
    assert "wrote sample_levels" in capsys.readouterr().out
    # a run over one candidate reports every candidate of the scan in the folder (as a parallel process would)
    one = _recipe("tune_levels").main([*common[:2], "--levels", "6", *common[5:]])
    assert one["rates"].keys() == {"6", "24"} and one["levels"] == choice["levels"]
    assert "| 49, 24 |" in (tmp_path / "scan" / "levels.md").read_text()
    assert "not scanned yet (default candidates): [3, 9, 12, 18, 36]" in capsys.readouterr().out
    with pytest.raises(ValueError, match=r"level_6.json is from another scan \(these differ: seed\)"):
        _recipe("tune_levels").main([*common, "--seed", "7"])


def test_atomic_writes_leave_the_old_file_or_the_new_one(tmp_path):
    from sidiff.data import write_json_atomic, write_text_atomic

    f = write_text_atomic(tmp_path / "levels.md", "| a |\n")
    assert f.read_text() == "| a |\n"
    write_text_atomic(f, "| b |\n")
    assert f.read_text() == "| b |\n"
    j = write_json_atomic(tmp_path / "choice.json", {"levels": [49, 6]})
    with pytest.raises(TypeError):  # not serialisable: fails before anything is written
        write_json_atomic(j, {"levels": object()})
    assert json.loads(j.read_text()) == {"levels": [49, 6]}
    assert sorted(p.name for p in tmp_path.iterdir()) == ["choice.json", "levels.md"]  # no temporary left


def test_a_checkpoints_own_dither_is_written_read_and_used_unless_overridden(tmp_path):
    """write_dither sets the config only; make_actor and checkpoint_sampling take it as the default, an
    explicit dither (0 included) overrides it; a bad one is refused by name and the file left as it was."""
    from tensordict import TensorDict

    from sidiff.diffusion import make_actor
    from sidiff.policies import checkpoint_sampling

    torch.manual_seed(0)
    ckpt = tmp_path / "ddpm"
    save_checkpoint(ckpt, ForceDiffusionPolicy(DiffusionConfig(hidden_dim=32)))
    assert "dither" not in read_meta(ckpt)["policy"]  # 0: absent, as in the checkpoints written before it
    assert checkpoint_sampling(ckpt) == {"sampler": "ddpm", "steps": 50}
    weights = (ckpt / "model.safetensors").read_bytes()
    write_dither(ckpt, 2.0, {"seed": 1000, "plateau": [1.0, 2.0, 3.0]})
    meta = read_meta(ckpt)
    assert meta["policy"]["dither"] == 2.0 and (ckpt / "model.safetensors").read_bytes() == weights
    assert meta["provenance"]["dither_scan"] == {"seed": 1000, "plateau": [1.0, 2.0, 3.0], "previous": 0.0}
    pol = load_checkpoint(ckpt)[0].eval()
    assert pol.cfg.dither == 2.0
    assert checkpoint_sampling(ckpt) == {"sampler": "ddpm", "steps": 50, "dither": 2.0}
    assert checkpoint_sampling(ckpt, {"dither": 0.0}) == {"sampler": "ddpm", "steps": 50}
    assert checkpoint_sampling(ckpt, {"dither": 1.5})["dither"] == 1.5
    n = 256
    td = TensorDict({"observation": torch.randn(n, 36), "mode": torch.zeros(n, 1, dtype=torch.long),
                     "trial": torch.arange(n).reshape(n, 1), "time": torch.zeros(n, 1)}, [n])
    own = make_actor(pol, per_trial=(3, 0.01))(td.clone())["action"]
    explicit = make_actor(pol, per_trial=(3, 0.01), dither=2.0)(td.clone())["action"]
    off = make_actor(pol, per_trial=(3, 0.01), dither=0.0)(td.clone())["action"]
    assert torch.equal(own, explicit) and not torch.equal(own, off)
    assert 1.7 < float((own[:, :2] - off[:, :2]).std()) < 2.3 and torch.equal(own[:, 2:], off[:, 2:])
    text = (ckpt / "config.json").read_text()
    with pytest.raises(ValueError, match="dither must be a finite number of newtons >= 0, got -1.0"):
        write_dither(ckpt, -1.0)
    assert (ckpt / "config.json").read_text() == text
    with pytest.raises(ValueError, match="dither must be .* got nan"):
        DiffusionConfig(dither=float("nan"))
    write_dither(ckpt, 0.0)
    assert "dither" not in read_meta(ckpt)["policy"]
    assert read_meta(ckpt)["provenance"]["dither_scan"]["previous"] == 2.0


def test_dither_scan_runs_each_candidate_once_and_refuses_repeats(tmp_path, monkeypatch):
    """scan_dither hands each candidate to run_trials as the sampling's dither, keeps its record and reads it
    back on a re-run (run_trials stood in: what is scanned, not the simulation, is under test here)."""
    import sidiff.evaluation as evaluation

    ckpt = _student(tmp_path / "s")
    offsets = torch.tensor([[0.002, 0.0], [0.0, 0.003]])
    seen = []

    class _Res:
        def __init__(self, ok):
            self.success = torch.tensor(ok)
            self.success_rate = float(self.success.float().mean())
            self.interval = (0.0, 1.0)
            self.mean_time = 1.0
            self.outcomes = {"success": int(self.success.sum())}

    def fake(path, offs, *, sampling, **kw):
        seen.append(sampling)
        return _Res([True, sampling["dither"] > 0])

    monkeypatch.setattr(evaluation, "run_trials", fake)
    found = scan_dither(ckpt, [0, 2.0], offsets, out=tmp_path / "o", seed=1000)
    assert seen == [{"dither": 0.0}, {"dither": 2.0}]
    assert {k: v["successes"] for k, v in found.items()} == {0.0: 1, 2.0: 2}
    assert json.loads((tmp_path / "o" / "dither_2.000.json").read_text())["dither"] == 2.0
    scan_dither(ckpt, [2.0, 0.0], offsets, out=tmp_path / "o", seed=1000)
    assert len(seen) == 2  # read back, not re-run
    with pytest.raises(ValueError, match=r"repeat \(to 3 decimals\): \[1.0, 1.0\]"):
        scan_dither(ckpt, [1.0, 1.0], offsets, out=tmp_path / "o", seed=0)
    with pytest.raises(ValueError, match="dither must be a finite number of newtons >= 0, got -2"):
        scan_dither(ckpt, [-2], offsets, out=tmp_path / "o", seed=0)
    with pytest.raises(ValueError, match="dither_2.000.json is from another scan"):
        scan_dither(ckpt, [2.0], offsets, out=tmp_path / "o", seed=7)


@pytest.mark.slow
def test_tune_levels_recipe_scans_the_dither_and_writes_it(tmp_path, capsys):
    """--dither on a DDPM checkpoint, two candidates on one short trial each: the records, table and plot,
    and --write setting the checkpoint's dither; --levels with --dither is refused."""
    torch.manual_seed(0)
    ckpt = tmp_path / "ddpm"
    save_checkpoint(ckpt, ForceDiffusionPolicy(DiffusionConfig(hidden_dim=32)))
    common = ["--checkpoint", str(ckpt), "--dither", "0", "2", "--regions", "1", "--distances-mm", "2",
              "--trials", "1", "--max-time", "0.05", "--num-envs", "1", "--out", str(tmp_path / "scan"),
              "--no-progress"]
    choice = _recipe("tune_levels").main([*common, "--write"])
    assert choice["dither"] in (0.0, 2.0) and choice["rates"].keys() == {"0", "2"}
    for name in ("dither_0.000.json", "dither_2.000.json", "dither.md", "dither.csv", "choice.json"):
        assert (tmp_path / "scan" / name).is_file(), name
    assert (tmp_path / "scan" / "dither.png").stat().st_size > 1000
    assert "| 2 |" in (tmp_path / "scan" / "dither.md").read_text()
    assert read_meta(ckpt)["policy"].get("dither", 0.0) == choice["dither"]
    assert "wrote dither" in capsys.readouterr().out
    with pytest.raises(SystemExit):
        _recipe("tune_levels").main([*common, "--levels", "6"])
    assert "--levels and --dither scan two settings" in capsys.readouterr().err
