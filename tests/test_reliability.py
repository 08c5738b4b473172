"""Nothing lost, exact resumes, every bad input named: each test feeds the fault or input that showed a failure."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from tensordict import TensorDict

from sidiff.data import DatasetError, load_buffer, make_buffer, save_buffer, synthetic_two_mode
from sidiff.diffusion import DiffusionConfig
from sidiff.training import TrainConfig, train

ROOT = Path(__file__).resolve().parent.parent


# -- TorchRL contract ------------------------------------------------------------------------------
def test_partial_reset_returns_the_current_state_of_the_other_worlds():
    from sidiff.env import PegInHoleEnv

    env = PegInHoleEnv("cuboid", num_envs=2, seed=0)
    env.reset()
    act = torch.zeros(2, 6)
    act[:, 2] = -7.0
    for _ in range(3):
        td = env.step(TensorDict({"action": act}, [2]))["next"]
    out = env.reset(TensorDict({"_reset": torch.tensor([[True], [False]])}, [2]))
    assert float(out["time"][0]) == 0.0
    assert float(out["time"][1]) == pytest.approx(0.03, abs=1e-6)          # not zeros
    assert torch.equal(out["observation"][1], td["observation"][1])
    assert torch.equal(out["z_disp"][1], td["z_disp"][1])


def test_integer_offsets_are_accepted():
    from sidiff.env import PegInHoleEnv

    env = PegInHoleEnv("cuboid", num_envs=1, seed=0)
    td = env.reset(TensorDict({"offset": torch.zeros(1, 2, dtype=torch.int64)}, [1]))
    assert bool(torch.isfinite(td["observation"]).all())


# -- bad input, named ------------------------------------------------------------------------------
def test_sim_rejects_bad_decimation_and_desired_pose():
    from sidiff.sim import PegInHoleSim

    sim = PegInHoleSim("cuboid", num_envs=2)
    f = torch.zeros(2, 6, dtype=torch.float64)
    for bad in (0, -1, 2.5, True):
        with pytest.raises(ValueError, match=f"decimation must be a positive int.*got {bad!r}"):
            sim.policy_step(f, bad)
    p = sim.p_des.clone()
    p[1, 2] = float("nan")
    with pytest.raises(ValueError, match=r"p_des must be finite.*worlds \[1\]"):
        sim.set_desired_pose(p)
    with pytest.raises(ValueError, match=r"p_des \(2, 3\)"):
        sim.set_desired_pose(torch.zeros(3, 3))
    with pytest.raises(ValueError, match="num_envs must be a positive int, got True"):
        PegInHoleSim("cuboid", num_envs=True)


@pytest.mark.parametrize(("text", "match"), [
    ('size = "35x25 mm"', r"size must be a list of numbers \[m\], got '35x25 mm'"),
    ("clearance = true", r"clearance must be a number or two numbers \[m\], got True"),
    ("length = nan", "length must be a finite number, got nan"),
    ("wall_thickness = 0.004", "wall_thickness 0.004 m must exceed the largest misalignment"),
    ("length = [0.06", "not valid TOML"),
])
def test_bad_shape_files_name_the_file_key_and_value(tmp_path, text, match):
    from sidiff.shapes import SHAPES_DIR, ShapeSpecError, load_shape

    lines = [ln for ln in (SHAPES_DIR / "cuboid.toml").read_text().splitlines()
             if not ln.startswith(text.split(" ")[0] + " ")]
    (tmp_path / "cuboid.toml").write_text("\n".join(lines + [text]) + "\n")
    with pytest.raises(ShapeSpecError, match=match) as info:
        load_shape("cuboid", directory=tmp_path)
    assert "cuboid.toml" in str(info.value)


@pytest.mark.parametrize(("text", "match"), [
    ('sides = "six"', "sides must be an integer, got 'six'"),
])
def test_bad_prism_file(tmp_path, text, match):
    from sidiff.shapes import SHAPES_DIR, ShapeSpecError, load_shape

    lines = [ln for ln in (SHAPES_DIR / "hexagonal_prism.toml").read_text().splitlines() if not ln.startswith("sides")]
    (tmp_path / "hexagonal_prism.toml").write_text("\n".join(lines + [text]) + "\n")
    with pytest.raises(ShapeSpecError, match=match):
        load_shape("hexagonal_prism", directory=tmp_path)


def test_cylinder_nan_diameter_is_named(tmp_path):
    from sidiff.shapes import SHAPES_DIR, ShapeSpecError, load_shape

    lines = [ln for ln in (SHAPES_DIR / "cylinder.toml").read_text().splitlines() if not ln.startswith("diameter")]
    (tmp_path / "cylinder.toml").write_text("\n".join(lines + ["diameter = nan"]) + "\n")
    with pytest.raises(ShapeSpecError, match="diameter must be a finite number, got nan"):
        load_shape("cylinder", directory=tmp_path)


def test_env_rejects_bad_task_values():
    from sidiff.env import PegInHoleEnv

    with pytest.raises(ValueError, match="success_tolerance must be a finite number, got nan"):
        PegInHoleEnv(success_tolerance=float("nan"))
    with pytest.raises(ValueError, match=r"success_tolerance must be >= 0.0, got -0.001"):
        PegInHoleEnv(success_tolerance=-1e-3)
    with pytest.raises(ValueError, match=r"max_offset must be <= 0.02, got 0.05"):
        PegInHoleEnv(max_offset=0.05)
    with pytest.raises(ValueError, match="num_envs must be a positive int, got True"):
        PegInHoleEnv(num_envs=True)
    with pytest.raises(ValueError, match=r"clearance must be a number or two numbers \[m\], got '0.1'"):
        PegInHoleEnv(clearance="0.1")


# -- corrupted files, named ------------------------------------------------------------------------
def _flip_byte(path: Path, where: int) -> None:
    data = bytearray(path.read_bytes())
    data[where] ^= 0xFF
    path.write_bytes(bytes(data))


def test_a_flipped_byte_in_a_buffer_or_checkpoint_is_caught(tmp_path):
    from sidiff.checkpoint import CheckpointError, load_checkpoint, save_checkpoint
    from sidiff.diffusion import ForceDiffusionPolicy

    data = synthetic_two_mode(64)
    rb = make_buffer(64)
    rb.extend(data.set("episode", torch.zeros(64, dtype=torch.long)).set("time", torch.zeros(64)))
    save_buffer(rb, tmp_path / "buf")
    assert len(load_buffer(tmp_path / "buf")) == 64
    _flip_byte(tmp_path / "buf" / "storage" / "action.memmap", 100)
    with pytest.raises(DatasetError, match=r"action.memmap: checksum mismatch"):
        load_buffer(tmp_path / "buf")
    save_checkpoint(tmp_path / "ck", ForceDiffusionPolicy(DiffusionConfig(hidden_dim=16)))
    load_checkpoint(tmp_path / "ck")
    _flip_byte(tmp_path / "ck" / "model.safetensors", 2000)
    with pytest.raises(CheckpointError, match=r"model.safetensors: checksum mismatch"):
        load_checkpoint(tmp_path / "ck")


def test_damaged_or_empty_buffer_is_named(tmp_path):
    rb = make_buffer(8)
    save_buffer(rb, tmp_path / "empty")
    with pytest.raises(DatasetError, match="the buffer is empty"):
        load_buffer(tmp_path / "empty")
    side = tmp_path / "empty" / "sidiff_buffer.json"
    side.write_text(side.read_text()[:20])
    with pytest.raises(DatasetError, match=r"sidiff_buffer.json: damaged sidecar"):
        load_buffer(tmp_path / "empty")


# -- training -------------------------------------------------------------------------------------
def test_resumed_training_equals_an_uninterrupted_run_bit_for_bit(tmp_path):
    data = synthetic_two_mode(600, seed=1)
    pcfg = DiffusionConfig(hidden_dim=32, embed_dim=16, heads=2)
    cfg = TrainConfig(epochs=4, batch_size=128, save_every=2, log_every=1, seed=3)
    full = train(data, tmp_path / "full", pcfg, cfg, progress=False)
    with pytest.raises(KeyboardInterrupt):          # killed during epoch 3, after the epoch-2 checkpoint
        calls = {"n": 0}
        import sidiff.training as T

        real = T.lr_at

        def dying(step, segments):
            calls["n"] += 1
            if step == 2 * 5 + 2:                    # 5 steps per epoch: two steps into epoch 3
                raise KeyboardInterrupt
            return real(step, segments)

        T.lr_at = dying
        try:
            train(data, tmp_path / "cut", pcfg, cfg, progress=False)
        finally:
            T.lr_at = real
    resumed = train(data, tmp_path / "cut", pcfg, cfg, progress=False)
    a, b = full.state_dict(), resumed.state_dict()
    assert all(torch.equal(a[k], b[k]) for k in a)
    log = [json.loads(x)["epoch"] for x in (tmp_path / "cut" / "train_log.jsonl").read_text().splitlines()]
    assert log == [1, 2, 3, 4]                        # no epoch twice


def test_a_non_finite_loss_stops_training_and_keeps_the_last_good_checkpoint(tmp_path):
    from sidiff.checkpoint import load_checkpoint

    data = synthetic_two_mode(512)
    pcfg = DiffusionConfig(hidden_dim=32, embed_dim=16, heads=2)
    train(data, tmp_path, pcfg, TrainConfig(epochs=1, batch_size=128, lr=1e-3), progress=False)
    with pytest.raises(FloatingPointError, match="non-finite at epoch"):
        train(data, tmp_path, pcfg, TrainConfig(epochs=30, batch_size=128, lr=1e6, save_every=1), progress=False,
              extend=True)
    policy, _ = load_checkpoint(tmp_path / "last")
    assert all(bool(torch.isfinite(p).all()) for p in policy.parameters())


# -- recipes: one line, exit 2 ---------------------------------------------------------------------
@pytest.mark.parametrize(("recipe", "args", "match"), [
    ("train", ["--synthetic", "0", "--out", "OUT"], "n >= 2 samples"),
    ("train", ["--synthetic", "64", "--out", "OUT", "--save-every", "0"], "save_every must be a positive integer"),
    ("evaluate", ["--num-envs", "0", "--out", "OUT"], "expected a positive integer, got '0'"),
    ("insert", ["--seconds", "-1"], "--seconds must be > 0"),
    ("evaluate", ["--shape", "octagonx", "--trials", "1", "--out", "OUT"], "unknown shape 'octagonx'"),
    ("evaluate", ["--record", "-1", "--out", "OUT"], "--record: expected a non-negative integer, got '-1'"),
    ("collect", ["--record-worlds", "-1", "--out", "OUT"], "record_worlds must be an int >= 0, got -1"),
    ("train", ["--synthetic", "64", "--out", "OUT", "--min-lr", "-1"], "min_lr must lie in [0, lr = 0.001], got -1.0"),
    ("train", ["--synthetic", "64", "--out", "OUT", "--hidden-dim", "0"], "hidden_dim must be >= 1, got 0"),
    ("train", ["--synthetic", "64", "--out", "OUT", "--heads", "0"], "heads must be >= 1, got 0"),
])
def test_recipes_report_user_errors_in_one_line(tmp_path, recipe, args, match):
    args = [str(tmp_path / "o") if a == "OUT" else a for a in args]
    out = subprocess.run([sys.executable, str(ROOT / "recipes" / f"{recipe}.py"), *args], capture_output=True,
                         text=True, timeout=300, cwd=tmp_path)
    assert out.returncode == 2, out.stderr[-2000:]
    assert match in out.stderr and "Traceback" not in out.stderr, out.stderr[-2000:]
    assert np.isfinite(0.0)


def test_evaluation_is_seeded():
    from sidiff.evaluation import run_trials

    ckpt = ROOT / "tests" / "data" / "tiny_fc"
    offsets = torch.tensor([[0.002, 0.0], [0.0, 0.003]], dtype=torch.float64)
    runs = [run_trials(ckpt, offsets, num_envs=2, max_time=0.1, progress=False, seed=s) for s in (5, 5, 6)]
    torch.manual_seed(0)
    before = torch.rand(1)
    torch.manual_seed(0)
    run_trials(ckpt, offsets, num_envs=2, max_time=0.05, progress=False, seed=5)
    assert torch.equal(torch.rand(1), before)                  # the caller's RNG is untouched
    assert torch.equal(runs[0].time, runs[1].time) and torch.equal(runs[0].success, runs[1].success)


def test_evaluate_keys_two_checkpoints_apart(tmp_path):
    import importlib.util
    import shutil

    for name in ("a", "b"):
        shutil.copytree(ROOT / "tests" / "data" / "tiny_fc", tmp_path / name / "last")
    spec = importlib.util.spec_from_file_location("evaluate", ROOT / "recipes" / "evaluate.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    res = mod.main(["--method", str(tmp_path / "a" / "last"), "--method", str(tmp_path / "b" / "last"),
                    "--trials", "1", "--distances-mm", "2", "--max-time", "0.05", "--regions", "2",
                    "--num-envs", "2", "--out", str(tmp_path / "eval"), "--no-progress"])
    assert len(res) == 2 and len(list((tmp_path / "eval").glob("heatmap_*.png"))) == 2


def test_a_world_reset_does_not_depend_on_the_worlds_reset_with_it():
    """The start configuration of a world is solved per world: resetting it alone or with others gives the
    same bits (collection's exact resumes rely on it)."""
    from sidiff.sim import PegInHoleSim

    off = torch.tensor([[0.004, -0.001], [0.0, 0.0], [-0.002, 0.003]], dtype=torch.float64)
    a = PegInHoleSim("cuboid", num_envs=3)
    a.reset(off)
    b = PegInHoleSim("cuboid", num_envs=3)
    b.reset(torch.zeros(3, 2, dtype=torch.float64))
    b.reset(off, mask=torch.tensor([True, False, False]))
    assert np.array_equal(a.qpos()[0], b.qpos()[0])


def test_nothing_of_a_world_previous_trial_reaches_its_next_one():
    """A reset world's signals and tick-mean wrench are those measured at rest, as in a fresh sim (the
    teachers read them on the first tick of a trial)."""
    from sidiff.sim import PegInHoleSim

    off = torch.tensor([[0.003, 0.0], [0.0, 0.002]], dtype=torch.float64)
    used = PegInHoleSim("cuboid", num_envs=2)
    used.reset(off)
    f = torch.zeros(2, 6, dtype=torch.float64)
    f[:, 2] = -7.0
    for _ in range(20):
        used.policy_step(f)
    used.reset(off, mask=torch.tensor([True, False]))
    fresh = PegInHoleSim("cuboid", num_envs=2)
    fresh.reset(off)
    assert torch.equal(used.f_ext_mean[0], fresh.f_ext_mean[0])
    for name in ("f_ext", "f_in", "twist", "f_ff", "tcp_pos"):
        assert torch.equal(getattr(used.signals, name)[0], getattr(fresh.signals, name)[0]), name
    assert torch.equal(used.observation()[0], fresh.observation()[0])


def test_evaluate_labels_and_paper_tables(tmp_path):
    import importlib.util

    spec = importlib.util.spec_from_file_location("evaluate", ROOT / "recipes" / "evaluate.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    res = mod.main(["--method", f"ours={ROOT / 'tests' / 'data' / 'tiny_fc'}", "--method", "teacher-d", "--trials",
                    "1", "--distances-mm", "2", "--max-time", "0.05", "--regions", "2", "--num-envs", "2",
                    "--out", str(tmp_path)])
    assert list(res) == ["ours/cuboid", "teacher-d/cuboid"] and res["ours/cuboid"]["clearance_mm"] == pytest.approx(0.1)
    saved = json.loads((tmp_path / "results.json").read_text())
    assert "teacher_params" not in saved["ours/cuboid"]  # a learned policy draws nothing of Algorithm 1
    assert saved["teacher-d/cuboid"]["teacher_params"]["d_theta"] == [-5.5e-3, -5.5e-3]  # Teacher-D's footnote
    table = (tmp_path / "table1.md").read_text()
    assert "| cuboid | 0.1 | ours | sim | 0/2 |" in table and "| ours | paper | 24/24 |" in table
    with pytest.raises(SystemExit, match="expected LABEL=METHOD"):
        mod.split_label("=teacher-d")


def test_a_split_evaluation_equals_the_whole_one():
    from sidiff.evaluation import run_trials

    offsets = torch.tensor([[0.002, 0.0], [0.0, 0.003], [-0.002, 0.0], [0.0, -0.004]], dtype=torch.float64)
    whole = run_trials("teacher-r", offsets, num_envs=2, max_time=0.1, progress=False, seed=3)
    part = run_trials("teacher-r", offsets[2:], num_envs=2, max_time=0.1, progress=False, seed=3, first_trial=2)
    assert torch.equal(whole.pose_error[2:], part.pose_error)
    assert torch.equal(whole.time[2:], part.time)
    # every trial's Algorithm 1 draws are recorded, and a part draws as the whole did
    assert set(whole.params) == {"p_s", "d_x", "d_y", "a", "b", "c", "theta", "d_theta"}
    assert all(v.shape == (4,) and bool(torch.isfinite(v).all()) for v in whole.params.values())
    assert float(whole.params["d_theta"].max()) <= -0.01 and float(whole.params["c"].min()) >= -10.0
    assert all(torch.equal(whole.params[k][2:], part.params[k]) for k in part.params)


def _sensed_wrench_by_batch(offsets, first_trial=0, **kwargs):
    """run_trials' sensed f_ext, tick by tick, keyed by each batch's first trial."""
    from sidiff.evaluation import run_trials

    seen: dict[int, list[torch.Tensor]] = {}
    run_trials("teacher-r", offsets, num_envs=2, progress=False, seed=3, first_trial=first_trial,
               on_step=lambda td, first: seen.setdefault(first, []).append(td["next", "wrench_ext"].clone()),
               **kwargs)
    return {k: torch.stack(v) for k, v in seen.items()}


def test_a_trial_does_not_depend_on_the_batches_before_it_or_on_the_cut_off():
    """The sensor noise restarts at each batch from the seed and the batch's first trial: a batch's signals
    equal those of the same trials run alone (a split run) and of a run with a longer cut-off."""
    offsets = torch.tensor([[0.002, 0.0], [0.0, 0.003], [-0.002, 0.0], [0.0, -0.004]], dtype=torch.float64)
    whole = _sensed_wrench_by_batch(offsets, max_time=0.05)
    part = _sensed_wrench_by_batch(offsets[2:], first_trial=2, max_time=0.05)
    assert torch.equal(whole[2], part[2])
    longer = _sensed_wrench_by_batch(offsets, max_time=0.08)
    ticks = whole[2].shape[0]
    assert longer[0].shape[0] > whole[0].shape[0]
    assert torch.equal(longer[2][:ticks], whole[2])


def _sensed_wrench_by_trial(offsets, num_envs, **kwargs):
    """run_trials' sensed f_ext (ticks, trials, 6), each trial's column from the world that ran it."""
    from sidiff.evaluation import run_trials

    seen: dict[int, list[torch.Tensor]] = {}

    def keep(td, first):
        f = td["next", "wrench_ext"]
        for i in range(f.shape[0]):
            seen.setdefault(first + i, []).append(f[i].clone())

    res = run_trials("teacher-r", offsets, num_envs=num_envs, progress=False, seed=3, on_step=keep, **kwargs)
    return torch.stack([torch.stack(seen[k]) for k in range(offsets.shape[0])], dim=1), res


def test_evaluation_trials_do_not_depend_on_num_envs():
    """A teacher's trial k is the same at any num_envs (on the CPU): Teacher-R draws from (seed, k) and each
    world's sensor noise restarts from the trial's own stream. Before, both came from one stream per batch
    (8 Teacher-R trials at 4 mm: 7 of 8 at --num-envs 4, 6 of 8 at --num-envs 8)."""
    offsets = torch.tensor([[0.002, 0.0], [0.0, 0.003], [-0.002, 0.0]], dtype=torch.float64)
    runs = {n: _sensed_wrench_by_trial(offsets, n, max_time=0.05) for n in (1, 2, 3)}
    wrench3, res3 = runs[3]
    assert wrench3.shape == (5, 3, 6)
    for n in (1, 2):
        wrench, res = runs[n]
        assert torch.equal(wrench, wrench3), n
        assert torch.equal(res.time, res3.time)
        assert all(torch.equal(res.params[k], res3.params[k]) for k in res3.params)
    # every trial draws its own: the three trials' parameters and noise differ
    assert len(set(res3.params["c"].tolist())) == 3
    noise = wrench3[:, :, 3:]  # the torques: noise on a near-zero contact torque at the start
    assert not torch.equal(noise[:, 0], noise[:, 1]) and not torch.equal(noise[:, 1], noise[:, 2])


def test_a_worlds_sensor_noise_is_its_own_stream():
    """Restarting one world's noise alone gives it the stream it gets when every world restarts (the in-step
    and the per-world paths agree), the samples are not views a refill overwrites, and a bad seed count is
    named."""
    from sidiff.sim.core import make_sim

    a, b = make_sim(num_envs=2), make_sim(num_envs=2)
    a.seed_noise(torch.tensor([11, 12]))
    b.seed_noise(torch.tensor([11, 99]))
    b.seed_noise(torch.tensor([0, 12]), mask=torch.tensor([False, True]))
    f = torch.zeros(2, 6, dtype=torch.float64)
    xa = torch.stack([a._noise_sample(f) for _ in range(150)])  # past two block refills
    xb = torch.stack([b._noise_sample(f) for _ in range(150)])
    assert torch.equal(xa, xb)
    assert not torch.equal(xa[:, 0], xa[:, 1])
    assert 0.9 < float(xa.std()) < 1.1
    with pytest.raises(ValueError, match="expected 2 per-world seeds"):
        a.seed_noise(torch.tensor([1, 2, 3]))


def _actions_by_trial(policy, offsets: torch.Tensor, num_envs: int, **kwargs) -> torch.Tensor:
    """The actions (trials, ticks, 6) of ``run_trials(policy, offsets, num_envs=num_envs, **kwargs)``, by trial."""
    from sidiff.evaluation import run_trials

    seen: dict[int, list[torch.Tensor]] = {}

    def keep(td, first):
        for i in range(td["action"].shape[0]):
            seen.setdefault(first + i, []).append(td["action"][i].clone())

    run_trials(policy, offsets, num_envs=num_envs, progress=False, on_step=keep, **kwargs)
    return torch.stack([torch.stack(seen[k]) for k in range(len(offsets))])


def test_a_checkpoints_trials_do_not_depend_on_num_envs():
    """A diffusion checkpoint's sampling noise is drawn per trial on the CPU (PerTrialSampling): its trial k
    gives the same actions at 1, 2 or 3 worlds, for the DDPM chain and for DDIM with noise, to the float32
    network's rounding (a GEMM rounds differently at another batch size: about 1e-6 N; another noise draw
    would differ by newtons)."""
    ckpt = Path(__file__).parent / "data" / "tiny_fc"
    offsets = torch.tensor([[0.002, 0.0], [0.0, 0.003], [-0.002, 0.0]], dtype=torch.float64)
    for sampling in (None, {"sampler": "ddim", "steps": 4, "eta": 1.0}):
        actions = {n: _actions_by_trial(ckpt, offsets, n, max_time=0.05, seed=2, sampling=sampling)
                   for n in (1, 2, 3)}
        assert actions[3].shape == (3, 5, 6)
        for n in (1, 2):
            assert torch.allclose(actions[n], actions[3], atol=1e-4, rtol=0), (sampling, n)
        assert not torch.equal(actions[3][0], actions[3][1])


def test_a_forge_checkpoints_trials_do_not_depend_on_num_envs():
    """A FORGE agent's noise (its hole-pose estimate's and sensed wrench's) is drawn per trial on the CPU
    (ForgePolicy's per_trial, which run_trials sets): its trial k gives the same actions at 1, 2 or 3 worlds,
    to the network's rounding; two trials at the same offset draw different estimates."""
    ckpt = Path(__file__).resolve().parent.parent / "checkpoints" / "forge-cuboid-gpu"
    offsets = torch.tensor([[0.004, 0.0], [0.004, 0.0], [0.0, -0.003]], dtype=torch.float64)
    actions = {n: _actions_by_trial(str(ckpt), offsets, n, max_time=0.12, seed=3) for n in (1, 2, 3)}
    assert actions[3].shape[:2] == (3, 12)
    for n in (1, 2):
        assert torch.allclose(actions[n], actions[3], atol=1e-4, rtol=0), n
    assert float((actions[3][0] - actions[3][1]).abs().max()) > 1e-3  # same offset, another estimate draw


def test_row_generators_draw_each_row_from_its_own_generator():
    from sidiff.diffusion import RowGenerators

    gens = lambda *seeds: RowGenerators([torch.Generator().manual_seed(k) for k in seeds])  # noqa: E731
    z = gens(1, 2, 3).randn((50, 3, 6), batch_dim=1)
    assert z.shape == (50, 3, 6)
    assert torch.equal(z[:, 1], gens(2).randn((50, 1, 6), batch_dim=1)[:, 0])
    with pytest.raises(ValueError, match="2 generators for a batch of 3"):
        gens(1, 2).randn((3, 6), batch_dim=0)


def test_reset_trial_ids_are_checked_and_number_the_trials():
    from sidiff.env import PegInHoleEnv

    with pytest.raises(ValueError, match="needs an env with trial_seed"):
        PegInHoleEnv(num_envs=2).reset(TensorDict({"reset_trial": torch.tensor([0, 1])}, [2]))
    env = PegInHoleEnv(num_envs=2, trial_seed=4)
    with pytest.raises(ValueError, match=r"must be >= 0, got \[3, -1\]"):
        env.reset(TensorDict({"reset_trial": torch.tensor([3, -1])}, [2]))
    with pytest.raises(ValueError, match="integer trial ids"):
        env.reset(TensorDict({"reset_trial": torch.tensor([0.5, 1.0])}, [2]))
    td = env.reset(TensorDict({"reset_trial": torch.tensor([[7], [2]])}, [2]))
    assert td["trial"].flatten().tolist() == [7, 2]
    # trial 7 drew its placement from its own generator, as world 0 of a collection numbering it 7 would
    other = PegInHoleEnv(num_envs=1, trial_seed=4, trial_offset=7)
    assert torch.equal(other.reset()["tip_pose"][0], td["tip_pose"][0])


def test_select_modes_and_the_schedule_of_a_mode_free_checkpoint(tmp_path):
    import shutil

    from sidiff.data import select_modes
    from sidiff.policies import policy_schedule

    data = synthetic_two_mode(64, seed=0)
    ins = select_modes(data, [1])
    assert ins.batch_size[0] == int((data["mode"] == 1).sum()) and bool((ins["mode"] == 1).all())
    with pytest.raises(DatasetError, match=r"no samples of modes \[0\]"):
        select_modes(ins, [0])
    ckpt = tmp_path / "c"
    shutil.copytree(ROOT / "tests" / "data" / "tiny_fc", ckpt)
    cfg = json.loads((ckpt / "config.json").read_text())
    cfg["policy"]["use_mode"] = False
    cfg["train"]["mode_counts"] = [0, 100]
    (ckpt / "config.json").write_text(json.dumps(cfg))
    assert policy_schedule(ckpt) == "single_stage"       # TacDiffusion: insertion-only, mode-free
    cfg["train"]["mode_counts"] = [50, 100]
    (ckpt / "config.json").write_text(json.dumps(cfg))
    assert policy_schedule(ckpt) == "two_stage"          # the no-mode-embedding ablation


def test_a_finished_trial_holds_still_until_the_batch_is_done():
    from sidiff.evaluation import run_trials

    def pressing(n):  # world 0 presses 80 N (a reflex stop within a few ticks), world 1 nothing
        def act(td):
            a = torch.zeros(n, 6, dtype=torch.float64)
            a[0, 2] = -80.0
            return td.set("action", a)
        return act

    seen = []
    res = run_trials(pressing, torch.zeros(2, 2, dtype=torch.float64), num_envs=2, max_time=0.3, progress=False,
                     on_step=lambda td, first: seen.append((td["next", "done"].reshape(-1).clone(),
                                                            td["action"].clone())))
    assert bool(res.reflex[0]) and not bool(res.reflex[1])
    done_at = next(i for i, (d, _) in enumerate(seen) if bool(d[0]))
    assert done_at + 1 < len(seen)                      # world 0 stopped early, world 1 ran to the cut-off
    for _, a in seen[:done_at + 1]:
        assert float(a[0, 2]) == -80.0                  # the policy's action until the stop
    for _, a in seen[done_at + 1:]:
        assert torch.equal(a[0], torch.zeros(6, dtype=a.dtype))   # then F_ff = 0 for the finished world
