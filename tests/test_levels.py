"""Choosing a distilled policy's consistency levels: the plateau rule, the scan's resume and its checks, and
writing the choice into a checkpoint."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import pytest
import torch

from sidiff.checkpoint import CheckpointError, load_checkpoint, read_meta, save_checkpoint
from sidiff.diffusion import DiffusionConfig, ForceDiffusionPolicy
from sidiff.levels import choose_level, default_candidates, plateau, scan_levels, write_sample_levels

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
