import re
import shutil
import subprocess
import sys
from collections import Counter

import pytest
import torch
from tensordict import TensorDict

from sidiff.env import PegInHoleEnv
from sidiff.teachers import InsertionTeacher
from sidiff.viz import EpisodeRecorder, RerunRecorder


def _rerun_entities(path) -> Counter:
    """Rows per entity, read back with rerun's own reader (`rerun rrd print -v`)."""
    exe = shutil.which("rerun") or str(__import__("pathlib").Path(sys.executable).with_name("rerun"))
    out = subprocess.run([exe, "rrd", "print", "-v", str(path)], capture_output=True, text=True, timeout=120,
                         env={"RERUN_ANALYTICS": "0", "PATH": ""}, check=True).stdout
    rows = Counter()
    for m in re.finditer(r"with (\d+) rows .*? - (/\S+) - data columns", out):
        rows[m.group(2)] += int(m.group(1))
    return rows


def test_recording_reloads_with_entities_and_series(tmp_path):
    env = PegInHoleEnv("cuboid", num_envs=2, schedule="single_stage")
    td = env.reset(TensorDict({"offset": torch.zeros(2, 2)}, [2]))
    pol = InsertionTeacher(2)
    rec = EpisodeRecorder(tmp_path / "ep.rrd", env.sim, worlds=[0, 1])
    ticks = 12
    for _ in range(ticks):
        td = env.step(pol(td))["next"]
        rec.log_tick(float(env.sim.time[0]), mode=td["mode"], z_disp=td["z_disp"])
    rec.log_outcome(float(env.sim.time[0]), 0, True)
    rec.close()
    rows = _rerun_entities(tmp_path / "ep.rrd")
    for w in (0, 1):
        assert rows[f"/world/env_{w}/robot/panda_link7"] == ticks
        assert rows[f"/world/env_{w}/robot/panda_link7/mesh"] == 1
        assert rows[f"/world/env_{w}/peg"] == ticks
        assert rows[f"/world/env_{w}/hole/piece_0"] == 1
        for series in ("f_ff/x", "f_ext/z", "f_in/rz", "velocity/z", "mode", "z_disp"):
            assert rows[f"/plots/env_{w}/{series}"] == ticks
    assert rows["/events/env_0"] == 1


def test_env_recorder_follows_a_collector(tmp_path):
    from torchrl.collectors import Collector
    from torchrl.envs import TransformedEnv

    env = TransformedEnv(PegInHoleEnv("cuboid", num_envs=2, schedule="single_stage", max_time=0.05),
                         RerunRecorder(tmp_path / "c.rrd", worlds=[1]))
    collector = Collector(env, policy=InsertionTeacher(2), frames_per_batch=24, total_frames=24,
                          auto_register_policy_transforms=False)
    list(collector)
    collector.shutdown()
    env.transform.close()
    rows = _rerun_entities(tmp_path / "c.rrd")
    assert rows["/world/env_1/peg"] == 12 and "/world/env_0/peg" not in rows
    assert rows["/events/env_1"] >= 2  # 5-tick trials: two outcomes marked in 12 ticks


@pytest.mark.slow
def test_recorder_transform_on_the_warp_backend(tmp_path):
    """Recording reads body poses through the backend protocol: MuJoCo Warp (on Warp's CPU device) too."""
    from torchrl.envs import TransformedEnv

    env = TransformedEnv(PegInHoleEnv("cuboid", num_envs=2, backend="warp", schedule="single_stage", max_time=0.05),
                         RerunRecorder(tmp_path / "w.rrd", worlds=[0, 1]))
    env.rollout(3, InsertionTeacher(2, tick_dt=env.base_env.tick_dt))
    env.transform.close()
    rows = _rerun_entities(tmp_path / "w.rrd")
    for w in (0, 1):
        assert rows[f"/world/env_{w}/robot/panda_link7"] == 3 and rows[f"/world/env_{w}/peg"] == 3
        assert rows[f"/plots/env_{w}/f_ext/z"] == 3


def test_recording_places_the_hole_and_peg_of_the_trials_pose_errors(tmp_path, monkeypatch):
    """The hole's logged transform is the trial's hole tilt and yaw; the peg's is the peg body, turned from E
    by the grasp tilt (a compliant grasp, the default scene)."""
    import types

    import numpy as np

    env = PegInHoleEnv("cuboid", num_envs=2, schedule="single_stage")
    err = torch.tensor([[0.01, 0.0, 0.0, 0.0, 0.005], [0.0, 0.0, 0.004, -0.003, 0.0]], dtype=torch.float64)
    td = env.reset(TensorDict({"offset": torch.zeros(2, 2), "reset_pose_error": err}, [2]))
    env.step(td.set("action", torch.zeros(2, 6)))
    rec = EpisodeRecorder(tmp_path / "pe.rrd", env.sim, worlds=[0, 1])
    logged = {}
    monkeypatch.setattr(rec, "rr", types.SimpleNamespace(Transform3D=lambda **kw: kw, Scalars=lambda v: v))
    monkeypatch.setattr(rec.rec, "log", lambda path, obj, **kw: logged.__setitem__(path, obj))
    rec.log_tick(float(env.sim.time[0]))
    r_e = env.sim.signals.rot.detach().to(torch.float64).numpy()
    for w in (0, 1):
        hole = logged[f"world/env_{w}/hole"]
        q = np.asarray(hole["quaternion"])  # x, y, z, w
        half = np.arccos(np.clip(q[3], -1, 1))
        assert 2 * half == pytest.approx(float(err[w, 2:].norm()), rel=1e-6, abs=1e-9)
        assert np.allclose(hole["translation"], env.sim.hole_pos.numpy())
        z_peg = np.asarray(logged[f"world/env_{w}/peg"]["mat3x3"])[:, 2]
        tilt = float(np.arccos(np.clip(z_peg @ r_e[w][:, 2], -1, 1)))
        tip = env.sim.signals.tcp_pos[w].double().numpy() - env.sim.tip_offset * z_peg
        assert np.allclose(logged[f"world/env_{w}/peg"]["translation"], tip, atol=1e-6)
        assert tilt == pytest.approx(float(err[w, :2].norm()), abs=2e-3)
    assert float(np.arccos(np.clip(np.asarray(logged["world/env_0/peg"]["mat3x3"])[:, 2] @ r_e[0][:, 2], -1, 1))) > 5e-3
