"""Recipe smoke runs with tiny settings."""

import importlib.util
import json
import re
import sys
import time
from pathlib import Path

import pytest

RECIPES = Path(__file__).resolve().parent.parent / "recipes"


def _load(name):
    spec = importlib.util.spec_from_file_location(f"recipe_{name}", RECIPES / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod  # dataclasses look their module up while the recipe executes
    spec.loader.exec_module(mod)
    return mod


def test_insert_recipe():
    out = _load("insert").main(["--num-envs", "1", "--seconds", "0.8"])
    assert float(out["depth"][0]) > 0.01


@pytest.mark.slow
def test_collect_then_train_recipes(tmp_path, capsys):
    summary = _load("collect").main(["--out", str(tmp_path / "demos"), "--search-trials", "0",
                                     "--insertion-trials", "2", "--num-envs", "2", "--max-time", "1.0",
                                     "--record", str(tmp_path / "demos.rrd"), "--no-progress"])
    assert "insertion trials" not in capsys.readouterr().err  # --no-progress: no bar, as train/evaluate
    assert (tmp_path / "demos_insertion.rrd").stat().st_size > 10_000
    assert summary["samples"]["insertion"] > 0
    _load("train").main(["--data", str(tmp_path / "demos"), "--out", str(tmp_path / "run"), "--epochs", "2",
                         "--batch-size", "16", "--no-bbs", "--save-every", "1"])
    cfg = json.loads((tmp_path / "run" / "last" / "config.json").read_text())
    assert cfg["train"]["mode_counts"][1] == summary["samples"]["insertion"]
    assert str(tmp_path / "demos") in cfg["provenance"]["data"]


def test_train_recipe_synthetic(tmp_path):
    _load("train").main(["--synthetic", "512", "--out", str(tmp_path / "toy"), "--epochs", "2", "--batch-size", "128"])
    assert (tmp_path / "toy" / "last" / "model.safetensors").is_file()


@pytest.mark.slow
def test_playback_recipe(tmp_path):
    out = _load("playback").main(["--policy", "insertion", "--offset-mm", "0", "0", "--seconds", "0.3",
                                  "--out", str(tmp_path / "pb.rrd")])
    assert (tmp_path / "pb.rrd").stat().st_size > 10_000 and out.endswith("pb.rrd")


@pytest.mark.slow
def test_evaluate_recipe(tmp_path):
    res = _load("evaluate").main(["--method", "insertion-teacher", "--trials", "1", "--distances-mm", "0",
                                  "--max-time", "0.5", "--num-envs", "8", "--out", str(tmp_path), "--record", "2"])
    r = res["insertion-teacher/cuboid"]
    assert r["trials"] == 8 and 0.0 <= r["success_rate"] <= 1.0
    assert (tmp_path / "table.md").read_text().count("insertion-teacher") == 1
    assert (tmp_path / "heatmap_insertion-teacher_cuboid.png").stat().st_size > 1000
    assert (tmp_path / "episodes_insertion-teacher_cuboid.rrd").stat().st_size > 10_000


@pytest.mark.slow
def test_evaluate_recipe_keeps_what_a_cut_run_finished_and_resumes(tmp_path):
    """A run killed in its second method keeps the first in results.json; --resume runs only the rest, and
    an entry run with other settings (here the seed) is run again."""
    ev = _load("evaluate")
    real, calls = ev.run_trials, []

    def cut_in_the_second(method, *a, **kw):
        calls.append(method)
        if len(calls) == 2:
            raise KeyboardInterrupt
        return real(method, *a, **kw)

    ev.run_trials = cut_in_the_second
    argv = ["--method", "push-down", "--method", "insertion-teacher", "--trials", "1", "--regions", "1",
            "--distances-mm", "0", "--max-time", "0.2", "--num-envs", "2", "--out", str(tmp_path), "--no-progress"]
    with pytest.raises(KeyboardInterrupt):
        ev.main(argv)
    kept = json.loads((tmp_path / "results.json").read_text())
    assert list(kept) == ["push-down/cuboid"] and kept["push-down/cuboid"]["trials"] == 1
    table = (tmp_path / "table.md").read_text()
    assert "push-down" in table and "| overflowed |" in table  # trials on dropped contacts, counted apart
    assert table.splitlines()[2].rstrip().endswith("| 0 |")
    assert kept["push-down/cuboid"]["engine_overflow"] == [0] and kept["push-down/cuboid"]["engine_flags"] == {}
    ev.run_trials = lambda method, *a, **kw: (calls.append(method), real(method, *a, **kw))[1]
    calls.clear()
    res = ev.main([*argv, "--resume"])
    assert calls == ["insertion-teacher"] and list(res) == ["push-down/cuboid", "insertion-teacher/cuboid"]
    assert res["push-down/cuboid"] == kept["push-down/cuboid"]
    calls.clear()
    ev.main([*argv, "--resume", "--seed", "1"])
    assert calls == ["push-down", "insertion-teacher"]
    (tmp_path / "results.json").write_text('{"push-down/cuboid": {"tri')
    with pytest.raises(SystemExit, match="results.json is not valid JSON"):
        ev.main([*argv, "--resume"])


def test_reproduce_refuses_a_bad_dither(capsys):
    with pytest.raises(SystemExit) as e:
        _load("reproduce").main(["--dither", "nan", "--stages", "report"])
    assert e.value.code == 2 and "--dither: dither must be a finite number of newtons >= 0, got nan" in \
        capsys.readouterr().err


@pytest.mark.slow
def test_reproduce_recipe_chains_and_resumes(tmp_path, capfd):
    argv = ["--preset", "quick", "--out", str(tmp_path), "--search-trials", "4", "--insertion-trials", "2",
            "--epochs", "1", "--trials", "1", "--regions", "1", "--distances-mm", "2", "--max-time", "2.0",
            "--forge", "--rl-iterations", "2", "--distill", "--distill-epochs", "1", "--tune-levels", "--dither", "3",
            "--no-progress"]
    written = _load("reproduce").main(argv)
    err = capfd.readouterr().err
    assert "%|" not in err  # --no-progress reached every stage: no tqdm bar anywhere
    table = (tmp_path / "table1.md").read_text()
    assert "| cuboid | 0.1 | ours-distilled | sim |" in table  # distilled from "ours" and evaluated
    distilled = json.loads((tmp_path / "runs" / "ours-distilled" / "last" / "config.json").read_text())
    assert distilled["policy"]["objective"] == "consistency" and distilled["train"]["distill"]["epochs"] == 1
    chosen = json.loads((tmp_path / "levels" / "choice.json").read_text())  # --tune-levels, on seed 1000
    assert chosen["seed"] == 1000 and distilled["policy"]["sample_levels"] == chosen["levels"]
    ev = json.loads((tmp_path / "eval" / "ours-distilled_cuboid_0.1" / "results.json").read_text())
    assert ev["ours-distilled/cuboid"]["sampler_run"]["levels"] == chosen["levels"]  # evaluated at its levels
    # --dither 3: "ours" trained with it as its own, the student inherits it, both evaluations run dithered
    assert distilled["policy"]["dither"] == 3.0 and ev["ours-distilled/cuboid"]["sampler_run"]["dither"] == 3.0
    ours = json.loads((tmp_path / "eval" / "ours_cuboid_0.1" / "results.json").read_text())["ours/cuboid"]
    assert ours["sampler_run"] == {"sampler": "ddpm", "steps": 50, "dither": 3.0}
    assert "| cuboid | 0.1 | forge | sim |" in table  # the FORGE baseline trained (PPO) and evaluated
    assert "| cuboid | 0.1 | forge | paper | 23/24 | 23/24 | 23/24 | 19/24 | 91.7 |" in table
    assert json.loads((tmp_path / "runs" / "forge" / "last" / "config.json").read_text())["train"]["iteration"] == 2
    assert "| cuboid | 0.1 | ours | sim | 1/1 |" in table or "| cuboid | 0.1 | ours | sim | 0/1 |" in table
    assert "| cuboid | 0.1 | teacher-r | paper | 22/24 | 22/24 | 21/24 | 20/24 | 88.5 |" in table
    assert "preset quick: 4 search + 2 insertion" in table
    assert (tmp_path / "table1.csv").read_text().startswith("shape,clearance_mm,method,source")
    assert (tmp_path / "runs" / "ours" / "last" / "model.safetensors").is_file()
    assert set(written) >= {"table1.md", "table1.csv"}
    n_cmds = len((tmp_path / "commands.jsonl").read_text().splitlines())
    _load("reproduce").main([*argv, "--stages", "evaluate", "report"])  # finished evaluations are skipped
    assert len((tmp_path / "commands.jsonl").read_text().splitlines()) == n_cmds


def test_main_job_evaluates_the_shipped_checkpoint(tmp_path):
    """The README's main job, at smoke size: the recommended shipped policy (the 2-step student) on one trial,
    table, heatmap and recording."""
    ckpt = RECIPES.parent / "checkpoints" / "sidiff-cuboid-offaxis-consistency"
    res = _load("evaluate").main(["--method", f"ours={ckpt}", "--trials", "1", "--regions", "1", "--distances-mm", "2",
                                  "--max-time", "0.3", "--num-envs", "1", "--record", "1", "--out", str(tmp_path),
                                  "--no-progress"])
    assert res["ours/cuboid"]["trials"] == 1 and res["ours/cuboid"]["source"] == str(ckpt)
    # its own sampler: two consistency steps at levels 49 and 6 (its config's sample_levels), dithered at 3 N
    assert res["ours/cuboid"]["sampler_run"] == {"sampler": "consistency", "levels": [49, 6], "dither": 3.0}
    paper_row = "| cuboid | 0.1 | ours | paper | 24/24 | 23/24 | 23/24 | 22/24 | 95.8 |"
    assert paper_row in (tmp_path / "table1.md").read_text()
    assert (tmp_path / "heatmap_ours_cuboid.png").stat().st_size > 1000
    assert (tmp_path / "episodes_ours_cuboid.rrd").stat().st_size > 10_000


def test_evaluate_recipe_sampler_flags(tmp_path, monkeypatch):
    """--sampler / --sampler-steps / --eta reach the DDPM checkpoint's actor; a bad combination exits 2."""
    import sidiff.diffusion as diffusion

    seen = []
    real = diffusion.ForceDiffusionPolicy.sample

    def spy(self, obs, mode=None, **kw):
        seen.append((kw.get("sampler"), kw.get("steps"), kw.get("eta")))
        return real(self, obs, mode, **kw)

    monkeypatch.setattr(diffusion.ForceDiffusionPolicy, "sample", spy)
    ckpt = RECIPES.parent / "checkpoints" / "sidiff-cuboid"
    res = _load("evaluate").main(["--method", f"ddim={ckpt}", "--trials", "1", "--regions", "1", "--distances-mm", "2",
                                  "--max-time", "0.05", "--num-envs", "1", "--out", str(tmp_path), "--no-progress",
                                  "--sampler", "ddim", "--sampler-steps", "4", "--eta", "1"])
    assert seen and set(seen) == {("ddim", 4, 1.0)}
    assert res["ddim/cuboid"]["sampling"] == {"sampler": "ddim", "steps": 4, "eta": 1.0}
    assert res["ddim/cuboid"]["sampler_run"] == {"sampler": "ddim", "steps": 4, "eta": 1.0}
    for bad in (["--eta", "2", "--sampler", "ddim"], ["--eta", "0.5"], ["--sampler", "ddpm", "--sampler-steps", "2"],
                ["--sampler", "consistency", "--eta", "1"]):
        with pytest.raises(SystemExit) as e:
            _load("evaluate").main(["--method", str(ckpt), "--out", str(tmp_path), *bad])
        assert e.value.code == 2


def test_evaluate_recipe_runs_on_another_scene_and_records_it(tmp_path, sim_scenes):
    """--set reaches the simulator and results.json; a bad assignment stops before any trial runs."""
    seen = sim_scenes
    common = ["--method", "push-down", "--trials", "1", "--regions", "1", "--distances-mm", "2", "--max-time", "0.05",
              "--num-envs", "1", "--out", str(tmp_path), "--no-progress"]
    res = _load("evaluate").main([*common, "--set", "robot.armature=0.05", "--set", "contact.friction=0.4"])
    assert seen and all(c.robot.armature == 0.05 and c.contact.friction == 0.4 for c in seen)
    assert res["push-down/cuboid"]["scene"] == {"file": None, "set": ["robot.armature=0.05", "contact.friction=0.4"]}
    saved = json.loads((tmp_path / "results.json").read_text())
    assert saved["push-down/cuboid"]["scene"]["set"] == ["robot.armature=0.05", "contact.friction=0.4"]
    seen.clear()
    with pytest.raises(ValueError, match="unknown key 'frict'"):
        _load("evaluate").main([*common, "--set", "contact.frict=0.4"])
    assert not seen
    assert saved["push-down/cuboid"]["backend"] == "auto"


@pytest.mark.slow
def test_evaluate_recipe_runs_mujoco_warp_on_the_cpu(tmp_path, monkeypatch):
    """--backend warp runs the protocol on MuJoCo Warp on Warp's CPU device (its fixed buffers and flags) and
    records the backend; an unknown one is refused by the parser."""
    import sidiff.evaluation as evaluation

    seen = []
    real = evaluation.run_trials

    def spy(*a, **kw):
        seen.append((kw.get("backend"), kw.get("fused")))
        return real(*a, **kw)

    ev = _load("evaluate")
    monkeypatch.setattr(ev, "run_trials", spy)
    args = ["--method", "push-down", "--trials", "1", "--regions", "1", "--distances-mm", "2", "--max-time", "0.05",
            "--num-envs", "1", "--backend", "warp", "--out", str(tmp_path), "--no-progress"]
    res = ev.main(args)
    # Warp's CPU device runs the torch step unless --fused asks for the fused one, which results.json records
    assert seen == [("warp", False)] and res["push-down/cuboid"]["backend"] == "warp"
    assert res["push-down/cuboid"]["trials"] == 1 and "fused" not in res["push-down/cuboid"]
    res = ev.main([*args, "--fused"])
    assert seen[-1] == ("warp", True) and res["push-down/cuboid"]["fused"] is True
    with pytest.raises(SystemExit):
        ev.main(["--method", "push-down", "--backend", "bullet", "--out", str(tmp_path)])


def test_evaluate_recipe_runs_a_distilled_checkpoint_with_its_own_sampler(tmp_path, monkeypatch):
    """A consistency checkpoint evaluates with no --sampler (its own) and --sampler-steps; the sampler that
    does not fit it is refused with the setting named."""
    import sidiff.diffusion as diffusion
    from sidiff.data import make_buffer, synthetic_two_mode
    from sidiff.distill import DistillConfig, distill

    rb = make_buffer(256)
    rb.extend(synthetic_two_mode(256))
    ckpt = RECIPES.parent / "checkpoints" / "sidiff-cuboid"
    distill(ckpt, rb, tmp_path / "cm", DistillConfig(epochs=1, batch_size=64), progress=False)
    seen = []
    real = diffusion.ForceDiffusionPolicy.sample

    def spy(self, obs, mode=None, **kw):
        seen.append((self.cfg.objective, kw.get("sampler"), kw.get("steps"), tuple(kw.get("levels") or ())))
        return real(self, obs, mode, **kw)

    monkeypatch.setattr(diffusion.ForceDiffusionPolicy, "sample", spy)
    common = ["--trials", "1", "--regions", "1", "--distances-mm", "2", "--max-time", "0.05", "--num-envs", "1",
              "--out", str(tmp_path / "ev"), "--no-progress"]
    res = _load("evaluate").main(["--method", f"cm={tmp_path / 'cm' / 'last'}", *common, "--sampler-steps", "4"])
    assert seen and set(seen) == {("consistency", None, 4, ())}
    assert res["cm/cuboid"]["sampling"]["steps"] == 4
    assert res["cm/cuboid"]["sampler_run"] == {"sampler": "consistency", "levels": [49, 37, 24, 12]}
    seen.clear()
    res = _load("evaluate").main(["--method", f"cm={tmp_path / 'cm' / 'last'}", *common, "--sampler-levels", "49", "6"])
    assert seen and set(seen) == {("consistency", None, None, (49, 6))}
    assert res["cm/cuboid"]["sampling"]["levels"] == [49, 6]
    assert res["cm/cuboid"]["sampler_run"] == {"sampler": "consistency", "levels": [49, 6]}
    for bad in (["--sampler-levels", "49", "6", "--sampler-steps", "2"], ["--sampler-levels", "6", "49"],
                ["--sampler-levels", "49", "6", "--sampler", "ddim"], ["--sampler-levels", "49", "-1"]):
        with pytest.raises(SystemExit) as e:
            _load("evaluate").main(["--method", f"cm={tmp_path / 'cm' / 'last'}", *common, *bad])
        assert e.value.code == 2
    with pytest.raises(ValueError, match=r"top level 49 .*\[48, 6\]"):  # the checkpoint's schedule, named
        _load("evaluate").main(["--method", f"cm={tmp_path / 'cm' / 'last'}", *common, "--sampler-levels", "48", "6"])
    with pytest.raises(ValueError, match="consistency"):
        _load("evaluate").main(["--method", f"cm={tmp_path / 'cm' / 'last'}", *common, "--sampler", "ddim"])


def test_compare_pairs_two_evaluations_trial_by_trial(tmp_path, capsys):
    def write(name, method, success, seed=0, offsets=None):
        entry = {"method": method, "shape": "cuboid", "clearance_mm": 0.1, "seed": seed, "success": success,
                 "offsets_m": offsets or [[0.002 * (i % 4 + 1), 0.0] for i in range(len(success))],
                 "pose_error_rad": [[0.0] * 5 for _ in success]}
        d = tmp_path / name
        d.mkdir()
        (d / "results.json").write_text(json.dumps({f"{method}/cuboid": entry}))
        return str(d)

    a0 = write("a0", "ours", [True] * 8 + [False] * 2)
    b0 = write("b0", "teacher-r", [True] * 6 + [False] * 4)
    a1 = write("a1", "ours", [True] * 10, seed=1)
    b1 = write("b1", "teacher-r", [True] * 5 + [False] * 5, seed=1)
    out = _load("compare").main(["--a", a0, a1, "--b", b0, b1])
    assert (out["n"], out["only_a"], out["only_b"]) == (20, 7, 0)
    assert out["diff"] == pytest.approx(0.35) and out["ci95"][0] > 0
    with pytest.raises(ValueError, match="seed"):
        _load("compare").main(["--a", a0, "--b", b1])
    moved = write("b2", "teacher-r", [True] * 10, offsets=[[0.0, 0.003]] * 10)
    with pytest.raises(ValueError, match="offsets_m"):
        _load("compare").main(["--a", a0, "--b", moved])
    with pytest.raises(ValueError, match="paired in order"):
        _load("compare").main(["--a", a0, a1, "--b", b0])
    assert out["scenes"] == []
    scan = json.loads((tmp_path / "b0" / "results.json").read_text())
    scan["teacher-r/cuboid"]["scene"] = {"file": None, "set": ["robot.armature=0.03"]}
    (tmp_path / "b3").mkdir()
    (tmp_path / "b3" / "results.json").write_text(json.dumps(scan))
    out = _load("compare").main(["--a", a0, "--b", str(tmp_path / "b3")])  # a scene A/B: the same trials
    assert out["scenes"] == [("the shipped scene", "the shipped scene with robot.armature=0.03")]
    assert capsys.readouterr().out.rstrip().endswith(
        "A on the shipped scene, B on the shipped scene with robot.armature=0.03")


def test_bench_env_runs_a_policy_in_the_loop(capsys):
    """``bench_env.py --policy`` acts with a checkpoint on every tick through the registry (resets included)
    and prints a positive rate for it."""
    tiny = Path(__file__).resolve().parent / "data" / "tiny_fc"
    _load("bench_env").main(["--num-envs", "2", "--ticks", "3", "--policy", str(tiny)])
    captured = capsys.readouterr()
    out = captured.out
    setup = re.search(r"2 worlds: build, reset and 5 warm-up ticks ([0-9.]+) s; row done ([0-9.]+) s", captured.err)
    assert setup and 0 < float(setup[1]) <= float(setup[2])  # where a slow run's time went, on stderr
    assert f"policy: {tiny}" in out
    row = next(line for line in out.splitlines() if line.startswith("| 2 |"))
    cells = [c.strip() for c in row.strip("|").split("|")]
    assert float(cells[1].replace(",", "")) > 0 and int(cells[2].replace(",", "")) > 0
    assert cells[4] == "-"  # no CUDA memory on the CPU


def test_bench_env_runs_another_scene(capsys, monkeypatch):
    """``bench_env.py --set SECTION.KEY=VALUE`` builds the env on the overridden scene and says so; a bad key
    is refused by name."""
    mod = _load("bench_env")
    seen, real = [], mod.PegInHoleEnv

    def spy(*a, **k):
        seen.append(k["scene_cfg"])
        return real(*a, **k)

    monkeypatch.setattr(mod, "PegInHoleEnv", spy)
    mod.main(["--num-envs", "2", "--ticks", "2", "--set", "contact.iterations=8"])
    out = capsys.readouterr().out
    assert "scene: the shipped scene with contact.iterations=8" in out
    assert seen[0].contact.iterations == 8 and seen[0].contact.ls_iterations == 20
    with pytest.raises(SystemExit):
        mod.main(["--num-envs", "2", "--set", "contact.iterationz=8"])
    assert "unknown key 'iterationz' of [contact]" in capsys.readouterr().err


def test_bench_env_profiles_the_env_step(capsys):
    """``bench_env.py --profile K`` reports K profiled env steps: wall time a tick and the busiest operators
    with their per-tick calls (on the CPU; on CUDA the same report splits Warp from torch kernels)."""
    mod = _load("bench_env")
    mod.main(["--num-envs", "2", "--ticks", "2", "--policy", "push-down", "--profile", "2"])
    out = capsys.readouterr().out
    line = next(x for x in out.splitlines() if "profile of 2 env steps at 2 worlds" in x)
    assert float(line.split(": ")[1].split(" ms")[0]) > 0
    ops = [x for x in out.splitlines() if x.startswith("  | aten::")]
    assert ops and all(float(x.split("|")[3]) > 0 for x in ops)  # calls a tick
    assert mod.kernel_kind("solve_cuda_kernel_forward") == "warp"
    assert mod.kernel_kind("void at::native::vectorized_elementwise_kernel<4>") == "torch"
    with pytest.raises(SystemExit):
        mod.main(["--profile", "-1"])


def test_probe_search_follows_the_search_trial_by_trial(tmp_path):
    """recipes/probe_search.py: per-trial closest approach, capture entries and speeds, grouped by outcome."""
    res = _load("probe_search").main(["--distances-mm", "5", "--regions", "2", "--trials", "1", "--max-time", "0.3",
                                      "--num-envs", "2", "--out", str(tmp_path)])
    saved = json.loads((tmp_path / "probe_search.json").read_text())
    assert saved["summary"] == res["summary"] and saved["capture_mm"] == 2.0
    assert sum(res["summary"].values()) == len(res["trials"]) == 2
    dyn = {r["axis"]: r for r in res["dynamics"]}
    assert set(dyn) == {"x", "y", "z"} and all(1.0 < r["mass_kg"] < 20.0 for r in dyn.values())
    assert all(abs(r["natural_rad_s"] - (523.91 / r["mass_kg"]) ** 0.5) < 0.01 for r in dyn.values())
    for row in res["trials"]:
        assert not row["success"] and row["stage"] == "search" and row["outcome"] == "timeout"
        assert 0.0 <= row["r_min_mm"] <= 5.5 <= row["r_max_mm"] + 0.5  # starts 5 mm off (plus pose errors)
        assert row["r_min_mm"] <= row["r_max_mm"] and row["v_at_r_min_mm_s"] >= 0.0
        assert row["capture_entries"] == 0 and row["v_in_capture_mm_s"] is None  # 0.3 s: still far out
        assert row["side_at_r_min"] in {"+x_B", "-x_B", "+y_B", "-y_B"}
        # Algorithm 1's force: 4-12 N turning at d_theta x 500 Hz = 5-25 rad/s (Teacher-R's draws)
        assert 3.0 < row["force_xy_n"] < 13.0 and 4.0 < row["force_turn_rate_rad_s"] < 26.0
    from sidiff.config import load_scene_config, override_scene

    light = _load("probe_search").cartesian_dynamics(
        "cuboid", None, override_scene(load_scene_config(), ["robot.armature=0.01"]))  # what --set passes
    assert light[0]["axis"] == "x" and light[0]["mass_kg"] < 0.6 * dyn["x"]["mass_kg"]  # the armature's share
    # the joints' Coulomb friction at the TCP: the folded elbow makes sliding along x_B (away from the base)
    # turn joints 2 and 4 fast, so x feels well over twice y's friction; none without joint friction
    assert dyn["x"]["joint_friction_n"] > 2.0 * dyn["y"]["joint_friction_n"] > 2.0
    free = _load("probe_search").cartesian_dynamics(
        "cuboid", None, override_scene(load_scene_config(), ["robot.joint_friction=[0,0,0,0,0,0,0]"]))
    assert all(r["joint_friction_n"] == 0.0 for r in free)
    assert [r["mass_kg"] for r in free] == [dyn[a]["mass_kg"] for a in "xyz"]  # friction leaves the masses


def test_probe_search_crossing_shows_the_joints_holding_the_x_sides_descent(tmp_path, capsys):
    probe = _load("probe_search")
    assert [probe.pass_side(*xy) for xy in ((1e-3, 5e-4), (-2e-3, 1e-3), (1e-4, 3e-4), (0.0, -1e-3))] == [
        "+x_B", "-x_B", "+y_B", "-y_B"]
    fric = {(r["side"], r["tangent"]): r for r in probe.descent_friction("cuboid")}
    assert len(fric) == 8
    # from rest the chamfer's descent costs about the same friction on every side ...
    static = [r["static_n"] for r in fric.values()]
    assert 3.0 < min(static) and max(static) < 1.2 * min(static)
    # ... but while the arm slides along the tangent, the y_B sides' descent shares the sliding joints 2, 4, 6
    # (x_B tangent) and costs a fraction; the x_B sides' needs joints the y_B tangent leaves at rest
    x_sides = [r["crossing_n"] for (side, _), r in fric.items() if "x" in side]
    y_sides = [r["crossing_n"] for (side, _), r in fric.items() if "y" in side]
    assert min(x_sides) > 3.0 * max(y_sides) and min(x_sides) > 3.5
    assert all({2, 4} <= set(r["sliding_joints"]) for (side, _), r in fric.items() if "y" in side)
    assert all(not {2, 4, 6} & set(r["sliding_joints"]) for (side, _), r in fric.items() if "x" in side)
    res = probe.main(["--crossing", "1.0", "--out", str(tmp_path)])
    out = capsys.readouterr().out
    assert "| side | tangent | from rest |" in out and "crossings at 15 mm/s" in out
    rows = res["crossings"]
    assert [(r["side"], r["tangent"]) for r in rows] == list(fric) and all(r["radius_mm"] == 1.0 for r in rows)
    assert all(12.0 < r["speed_mm_s"] < 25.0 for r in rows)  # the desired pose's 15 mm/s, stiff along the line
    # the y_B sides' pegs sink deeper where they pass the hole than the x_B sides' (the joints hold the latter)
    depth_x = [r["depth_mm"] for r in rows if "x" in r["side"]]
    depth_y = [r["depth_mm"] for r in rows if "y" in r["side"]]
    assert min(depth_y) > max(depth_x) > 0.5
    assert all(r["caught"] for r in rows if "y" in r["side"])
    # the peg's tilt in the compliant grasp where it passes: two angles, well under a degree
    assert all(len(r["grasp_tilt_deg"]) == 2 and max(map(abs, r["grasp_tilt_deg"])) < 1.0 for r in rows)
    assert "peg's tilt in the grasp there" in out
    assert json.loads((tmp_path / "probe_search.json").read_text())["crossings"] == rows
    with pytest.raises(ValueError, match="radii >= 0"):
        probe.main(["--crossing", "-1.0"])


def test_signatures_prints_each_entry_and_the_papers_profile(tmp_path, capsys):
    offsets = [[0.001 * (2 + i % 4), 0.0] if i % 8 < 4 else [0.0, 0.001 * (2 + i % 4)] for i in range(32)]
    success = [not (o[0] > 0.0045) for o in offsets]  # fails only at 5 mm along x_B
    entries = {"teacher-r/cuboid": {"method": "teacher-r", "shape": "cuboid", "clearance_mm": 0.1, "seed": 0,
                                    "offsets_m": offsets, "success": success,
                                    "teacher_params": {"c": [-5.5, -7.5, -9.5, -6.0] * 8}},
               "mine/cuboid": {"method": "mine", "shape": "cuboid", "clearance_mm": 0.1, "seed": 0,
                               "offsets_m": offsets, "success": [True] * 32}}
    (tmp_path / "results.json").write_text(json.dumps(entries))
    rows = _load("signatures").main([str(tmp_path)])
    out = capsys.readouterr().out
    assert [r["key"] for r in rows] == ["teacher-r/cuboid", "mine/cuboid"]
    assert rows[0]["direction"] == {"x": (12, 16), "y": (16, 16), "diagonal": (0, 0)}
    assert [f for _, f, _ in rows[0]["distance"]] == [0, 0, 0, 4] and rows[0]["trend_z"] > 0
    assert "| paper | teacher-r/cuboid | real robot | 2 / 2 / 3 / 4 (of 24) | +1.0, 0.32 |" in out
    assert out.count("| paper |") == 1  # the paper has no row for a user's method
    (tmp_path / "bad.json").write_text("{")
    with pytest.raises(ValueError, match="bad.json: not a results file"):
        _load("signatures").main([str(tmp_path / "bad.json")])
    with pytest.raises(FileNotFoundError, match="no results.json"):
        _load("signatures").main([str(tmp_path / "missing")])


class _Parsed(Exception):
    """Raised in place of running a recipe once its flags have parsed."""


def test_gpu_rows_steps_name_flags_their_recipes_accept_and_resume_by_step(tmp_path, monkeypatch, capsys):
    import argparse

    rows = _load("gpu_rows")
    data, data_d = tmp_path / "demos", tmp_path / "demos_d"
    data.mkdir()
    plan = rows.steps(tmp_path / "out", data, data_d)
    assert len({s.name for s in plan}) == len(plan) == 57
    real = argparse.ArgumentParser.parse_args

    def parse_only(self, args=None, namespace=None):
        raise _Parsed(real(self, args, namespace))

    monkeypatch.setattr(argparse.ArgumentParser, "parse_args", parse_only)
    checked = []
    for s in plan:  # every recipe step's flags parse in that recipe's own parser (no GPU time lost to a typo)
        if s.argv[0].startswith("recipes/"):
            with pytest.raises(_Parsed) as got:
                _load(Path(s.argv[0]).stem).main(list(s.argv[1:]))
            checked.append((s.name, got.value.args[0]))
    monkeypatch.setattr(argparse.ArgumentParser, "parse_args", real)
    assert len(checked) == 53
    ns = dict(checked)
    assert ns["t2-eval-ddpm-dither"].dither == 3.0 and ns["t2-eval-ddpm"].dither is None  # the checkpoint's own
    assert ns["t2-eval-student-dither"].sampler_levels == [49, 6] and ns["t2-eval-student-dither"].dither == 3.0
    assert ns["forge-train"].device == "cuda" and ns["forge-train"].num_envs == 4096
    assert ns["forge-eval-01"].method == [f"forge={ns['forge-train'].out}/last"] and ns["forge-eval-02"].resume
    assert ns["forge-eval-01"].shape == ns["blowups-01"].shape and ns["forge-eval-02"].clearance == 0.0002
    assert not rows.forge_finished(tmp_path / "no_run")
    assert ns["forge-train-yaw"].scene_set == ["pose_error.hole_yaw=1.0"] and ns["forge-train-yaw"].num_envs == 4096
    assert ns["forge-eval-yaw"].method == [f"forge-yaw={ns['forge-train-yaw'].out}/last"]
    assert ns["forge-eval-yaw"].shape == ns["forge-eval-01"].shape and ns["forge-eval-yaw"].scene_set is None
    m5 = ns["forge-train-yaw-m5"]
    yaw = ns["forge-train-yaw"]
    assert m5.torque_scale == 5.0 and m5.scene_set == yaw.scene_set and m5.out != yaw.out
    m5_0, m5_6 = ns["forge-eval-yaw-m5"], ns["forge-eval-yaw-m5-06"]
    assert m5_0.method == [f"forge-yaw-m5={m5.out}/last"] == m5_6.method and m5_0.scene_set is None
    assert m5_6.scene_set == ["pose_error.hole_yaw=0.6"] and m5_6.shape == ns["forge-eval-01"].shape
    assert ns["env-press"].policy == "push-down" and ns["env-press"].num_envs == [4096, 16384]
    assert ns["sim-protocol"].placement == "protocol" and ns["sim-protocol"].num_envs == ns["env-press"].num_envs
    assert ns["env-press-it8"].scene_set == ["contact.iterations=8"] and ns["env-press-it8"].policy == "push-down"
    it8 = ns["env-ddpm-triton-it8"]
    assert it8.scene_set == ["contact.iterations=8"] and it8.policy == ns["env-ddpm-triton"].policy
    assert it8.triton == "bf16" and it8.split
    assert ns["env-press-fused"].fused and ns["env-press-fused"].policy == "push-down"
    assert ns["env-ddpm-triton-fused"].fused and ns["env-ddpm-triton-fused"].triton == "bf16"
    assert ns["fused-eval"].fused and ns["fused-eval-base"].fused is False  # CUDA's default is the fused step
    assert ns["env-press"].fused is False and ns["sim-protocol"].fused is False and ns["env-ddpm"].fused is False
    assert ns["env-scaling"].fused is None  # the default env
    zero = ns["env-profile-zero"]  # the default env at zero actions, eager under the profiler
    assert zero.policy is None and zero.fused is None and zero.graph == "off" and zero.profile == 5
    assert ns["fused-eval"].method == ns["fused-eval-base"].method == ["teacher-r"]
    assert ns["cylinder-flags"].shape == ["cylinder"] and ns["cylinder-flags"].num_envs == 1152
    assert ns["env-ddpm-triton"].split and ns["env-ddpm-triton"].triton == "bf16"
    assert ns["train-2000"].epochs == 2000 and ns["train-2000"].device == "cuda"
    assert ns["train-2000"].data == str(data)  # --data feeds both training steps
    assert ns["distill-2000"].teacher.endswith("ours2000/last")
    assert ns["levels-2000"].checkpoint == ns["distill-2000"].out + "/last" and ns["levels-2000"].write
    kept = [m.split("=", 1)[1] for m in ns["epochs-eval"].method]  # the snapshots train-2000 keeps, in order
    assert kept[:-1] == [str(tmp_path / "out" / "runs" / "ours2000" / f"epoch_{e:05d}") for e in range(250, 2001, 250)]
    assert kept[-1] == ns["distill-2000"].out + "/last"
    assert ns["student-shapes"].shape == ["cuboid", "cylinder", "usb_a"]
    assert ns["blowups-01"].shape == ["cuboid", "cylinder", "usb_a", "hexagonal_prism", "pentagonal_prism",
                                      "triangular_prism"]
    assert ns["blowups-02"].clearance == 0.0002 and len(ns["blowups-02"].shape) == 3
    assert ns["teacher-d-01"].shape == ns["blowups-01"].shape and ns["teacher-d-02"].shape == ns["blowups-02"].shape
    assert all(ns[k].resume for k in ("blowups-01", "blowups-02", "teacher-d-01", "teacher-d-02"))
    assert ns["soak-random"].policy == "random" and ns["soak"].policy == "teacher-r"
    # Table II: the variants train as the shipped DDPM and distil as its student, Teacher-D's from --data-d
    assert ns["t2-train-no-bbs"].no_bbs and ns["t2-train-no-mode"].no_mode_embedding
    assert ns["t2-train-teacher-d-data"].data == str(data_d) and ns["t2-train-full"].data == str(data)
    assert {ns[f"t2-train-{v}"].epochs for v in ("full", "no-bbs", "no-mode", "teacher-d-data")} == {300}
    assert ns["t2-distill-no-bbs"].teacher == ns["t2-train-no-bbs"].out + "/last"
    students = [m.split("=", 1)[1] for m in ns["t2-eval-student"].method]
    assert students == [ns[f"t2-distill-{v}"].out + "/last" for v in ("full", "no-bbs", "no-mode", "teacher-d-data")]
    assert ns["t2-eval-student"].sampler_levels == [49, 6] and ns["t2-eval-ddpm"].sampler_levels is None
    collect = next(s for s in rows.steps(tmp_path / "out", None) if s.name == "collect")
    assert collect.argv[collect.argv.index("--out") + 1] == str(tmp_path / "out" / "demos_gpu")  # collect's buffer
    # the Triton chain's protocol check runs the eager chain's trials and draws
    assert ns["triton-eval"].triton == "bf16" and ns["ddpm-eval"].triton is None
    assert ns["env-ddpm-triton"].triton == "bf16" and ns["env-ddpm-triton"].policy == ns["env-ddpm"].policy
    assert (ns["triton-eval"].method, ns["triton-eval"].shape) == (ns["ddpm-eval"].method, ns["ddpm-eval"].shape)

    assert rows.main(["--out", str(tmp_path / "out"), "--dry-run"])["steps"][0] == "policy-bench"
    with pytest.raises(SystemExit):
        rows.main(["--out", str(tmp_path / "out"), "--only", "train-200"])
    assert "unknown step(s) ['train-200']" in capsys.readouterr().err

    if not rows.torch.cuda.is_available():  # a CPU-only machine is refused: its GPU tests would pass by skipping
        with pytest.raises(SystemExit):
            rows.main(["--out", str(tmp_path / "out")])
        assert "needs a CUDA device" in capsys.readouterr().err
        monkeypatch.setattr(rows.torch.cuda, "is_available", lambda: True)
    marker = tmp_path / "ran.txt"  # a run cut short goes on with the first unfinished step
    fake = [rows.Step("one", ("-c", f"open({str(marker)!r}, 'a').write('1')"), "first"),
            rows.Step("two", ("-c", "raise SystemExit(3)"), "fails")]
    monkeypatch.setattr(rows, "steps", lambda *a: fake)
    first = rows.main(["--out", str(tmp_path / "o2")])
    assert first["one"].startswith("rc 0") and first["two"].startswith("rc 3")
    again = rows.main(["--out", str(tmp_path / "o2")])
    assert again["one"].startswith("done before") and again["two"].startswith("rc 3")
    assert marker.read_text() == "1"
    fake[:] = [rows.Step("slow", ("-c", "import time; time.sleep(1.2)"), "past the budget"), fake[1]]
    cut = rows.main(["--out", str(tmp_path / "o3"), "--budget-s", "1"])
    assert cut["slow"].startswith("rc 0") and cut["two"] == "not started (budget)"
    prev = list(fake)
    fake[:] = [rows.Step("stuck", ("-c", "import time; time.sleep(30)"), "past the deadline"), fake[1]]
    t_kill = time.monotonic()
    killed = rows.main(["--out", str(tmp_path / "o4"), "--deadline-s", "1", "--pack", str(tmp_path / "o4.tgz")])
    assert time.monotonic() - t_kill < 20  # killed, not waited for
    assert killed["stuck"].startswith("killed at the deadline") and killed["two"] == "not started (deadline)"
    assert not (tmp_path / "o4" / "logs" / "stuck.done").exists() and (tmp_path / "o4.tgz").is_file()
    fake[:] = prev
    (tmp_path / "o2" / "eval_x").mkdir()  # --pack: the logs and result files in one archive
    (tmp_path / "o2" / "eval_x" / "results.json").write_text("{}")
    (tmp_path / "o2" / "eval_x" / "model.safetensors").write_text("not packed")
    rows.main(["--out", str(tmp_path / "o2"), "--pack", str(tmp_path / "rows.tgz")])
    import tarfile

    with tarfile.open(tmp_path / "rows.tgz") as tar:
        names = sorted(tar.getnames())
    assert names == ["o2/eval_x/results.json", "o2/logs/one.done", "o2/logs/one.log", "o2/logs/slow.done",
                     "o2/logs/slow.log", "o2/logs/two.log"], names
    # a resumable step gets the budget left (less a margin) as --max-minutes and stays unfinished (the next
    # steps wait) until its run says it is finished; the same command then resumes it
    state = {"finished": False}
    args_seen = tmp_path / "args.txt"
    code = f"import sys; open({str(args_seen)!r}, 'a').write(' '.join(sys.argv[1:]) + ';')"
    fake[:] = [rows.Step("train", ("-c", code),
                         "resumable", resumable=True, finished=lambda: state["finished"]),
               rows.Step("one", ("-c", f"open({str(marker)!r}, 'a').write('1')"), "needs the run")]
    marker.write_text("")
    cut = rows.main(["--out", str(tmp_path / "o4"), "--budget-s", "120"])
    assert "cut" in cut["train"] and "one" not in cut and marker.read_text() == ""
    state["finished"] = True
    again = rows.main(["--out", str(tmp_path / "o4"), "--budget-s", "120"])
    assert again["train"].startswith("rc 0") and "cut" not in again["train"] and marker.read_text() == "1"
    runs = [a.split() for a in args_seen.read_text().split(";") if a]
    # less the recipe's own start-up and last save, which its --max-minutes clock does not count
    top = (120 - rows.RESUME_MARGIN_S) / 60
    assert len(runs) == 2 and all(r[0] == "--max-minutes" and top - 0.05 <= float(r[1]) <= top for r in runs), runs
    assert rows.main(["--out", str(tmp_path / "o4")])["train"].startswith("done before")


def test_soak_recipe_counts_outcomes_and_overflowed_episodes_across_auto_resets():
    """A short soak under a TorchRL collector with a random policy: every counter is reported, the episodes
    that overflowed the engine are counted across the collector's auto-resets (none on the cuboid)."""
    summary = _load("soak_env").main(["--ticks", "40", "--num-envs", "2", "--reports", "2", "--policy", "random"])
    assert summary["ticks"] == 40 and summary["worlds"] == 2
    assert summary["non_finite_observations"] == 0 and summary["blow_ups"] == 0
    assert summary["overflowed_episodes"] == 0 and summary["rss_mb_peak"] >= summary["rss_mb_start"] > 0


def test_bench_sim_presses_every_peg_and_refuses_a_bad_warmup(capsys):
    bench = _load("bench_sim")
    bench.main(["--num-envs", "2", "--ticks", "2", "--warmup", "2", "--placement", "press"])
    out = capsys.readouterr().out
    assert "placement press" in out and "| 2 | off |" in out
    with pytest.raises(ValueError, match="--warmup must be >= 1, got 0"):
        bench.main(["--num-envs", "1", "--warmup", "0"])


def test_bench_sim_protocol_placement_is_the_envs_trial_draws():
    import torch

    from sidiff.config import load_task_config
    from sidiff.placement import sample_offsets, sample_pose_errors

    sim = _load("bench_sim")._make("cuboid", 3, "cpu", "off", "protocol")
    g = torch.Generator().manual_seed(0)
    off = sample_offsets(3, load_task_config().max_offset, g)
    err = sample_pose_errors(3, sim.cfg.pose_error, g)
    assert torch.equal(sim.pose_error, err) and float(err.abs().max()) > 0.0  # tilts and yaws, as a trial's
    assert torch.allclose(sim.tip_pose()[:, :2], off, atol=2e-4)  # each peg over its drawn misalignment
    assert torch.allclose(sim.p_des, sim.tcp_pose()[0], atol=1e-6)  # desired pose at the start: pushed by F_ff


def test_train_rl_refuses_fused_off_cuda(capsys):
    with pytest.raises(SystemExit):
        _load("train_rl").main(["--out", "unused", "--fused"])
    assert "--fused runs on MuJoCo Warp on CUDA: give --device cuda, got --device cpu" in capsys.readouterr().err


def test_evaluate_refuses_a_negative_dither(capsys):
    with pytest.raises(SystemExit):
        _load("evaluate").main(["--dither", "-1", "--out", "unused"])
    assert "--dither: dither must be a finite number of newtons >= 0, got -1.0" in capsys.readouterr().err
