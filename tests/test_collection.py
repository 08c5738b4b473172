import dataclasses
import json

import pytest
import torch

import sidiff.collection as coll
from sidiff.collection import CollectConfig, collect, filter_episode
from sidiff.config import load_task_config
from sidiff.data import SCHEMA, load_buffer


def test_filter_rules():
    assert filter_episode("search", True, 2.4, 2.5)
    assert not filter_episode("search", True, 2.6, 2.5)
    assert not filter_episode("search", False, 1.0, 2.5)
    assert filter_episode("insertion", True, 5.0, 2.5)
    assert not filter_episode("insertion", False, 1.0, 2.5)
    assert filter_episode("switch", True, 5.0, 2.5) and not filter_episode("switch", False, 1.0, 2.5)
    with pytest.raises(ValueError, match="'wiggle'"):
        filter_episode("wiggle", True, 1.0, 2.5)


def _cfg(**kw):
    # near-aligned starts, so that every tiny trial succeeds within the short cut-off
    task = dataclasses.replace(load_task_config(), max_offset=2e-4, insertion_offset=2e-4, max_time=1.5)
    base = dict(search_trials=2, insertion_trials=2, num_envs=2, task=task)
    base.update(kw)
    return CollectConfig(**base)


@pytest.mark.slow
def test_tiny_collection_reloads_with_schema_and_counts(tmp_path):
    summary = collect(tmp_path / "demos", _cfg(), progress=False)
    rb = load_buffer(tmp_path / "demos")
    data = rb.storage[: len(rb)]
    for key, (shape, dtype) in SCHEMA.items():
        assert tuple(data[key].shape[1:]) == shape and data[key].dtype == dtype
    meta = json.loads((tmp_path / "demos" / "sidiff_buffer.json").read_text())
    kept = [e for e in meta["episodes"] if e["kept"]]
    assert summary["search"]["trials"] == 2 and summary["insertion"]["trials"] == 2
    # near-aligned starts: the insertion teacher always succeeds; the seeded search run keeps one
    assert summary["insertion"]["kept"] == 2 and summary["search"]["kept"] >= 1
    for e in meta["episodes"]:
        assert e["kept"] == filter_episode(e["kind"], e["success"], e["duration"], 2.5)
    steps = {k: sum(e["steps"] for e in kept if e["kind"] == k) for k in ("search", "insertion")}
    assert summary["samples"] == steps
    assert int((data["mode"] == 0).sum()) == steps["search"] and int((data["mode"] == 1).sum()) == steps["insertion"]
    assert sorted(set(data["episode"].tolist())) == [e["id"] for e in kept]


@pytest.mark.slow
def test_switch_trials_keep_only_the_insertion_stage(tmp_path):
    """Switch trials (two-stage Teacher-R + wiggle) add mode-1 ticks that start after a search, to a buffer
    whose sidecar predates the switch counter."""
    d = tmp_path / "d"
    collect(d, _cfg(search_trials=0, insertion_trials=1), progress=False)
    meta = json.loads((d / "sidiff_buffer.json").read_text())
    del meta["trials"]["switch"]  # as written before switch trials existed
    (d / "sidiff_buffer.json").write_text(json.dumps(meta))
    summary = collect(d, _cfg(search_trials=0, insertion_trials=1, switch_trials=2), progress=False)
    assert summary["switch"]["trials"] == 2 and summary["switch"]["kept"] >= 1
    meta = json.loads((d / "sidiff_buffer.json").read_text())
    assert meta["trials"] == {"search": 0, "insertion": 1, "switch": 2}
    data = load_buffer(d).storage[:]
    assert bool((data["mode"] == 1).all())
    for e in meta["episodes"]:
        rows = data["time"][data["episode"] == e["id"]]
        assert len(rows) == (e["steps"] if e["kept"] else 0)
        if e["kind"] == "switch" and e["kept"]:
            assert float(rows[0]) > 0.1  # the insertion stage starts where a search handed over
            assert summary["samples"]["insertion"] >= e["steps"]


@pytest.mark.slow
def test_resume_after_interrupt_loses_and_repeats_nothing(tmp_path, monkeypatch):
    calls = {"n": 0}
    real = coll.filter_episode

    def flaky(*a):
        calls["n"] += 1
        if calls["n"] == 3:
            raise KeyboardInterrupt
        return real(*a)

    monkeypatch.setattr(coll, "filter_episode", flaky)
    with pytest.raises(KeyboardInterrupt):
        collect(tmp_path / "d", _cfg(search_trials=0, insertion_trials=4), progress=False, save_every=1)
    meta = json.loads((tmp_path / "d" / "sidiff_buffer.json").read_text())
    assert meta["trials"]["insertion"] == 2
    monkeypatch.setattr(coll, "filter_episode", real)
    summary = collect(tmp_path / "d", _cfg(search_trials=0, insertion_trials=4), progress=False)
    meta = json.loads((tmp_path / "d" / "sidiff_buffer.json").read_text())
    ids = [e["id"] for e in meta["episodes"]]
    assert ids == [0, 1, 2, 3] and summary["insertion"]["trials"] == 4
    rb = load_buffer(tmp_path / "d")
    assert len(rb) == sum(e["steps"] for e in meta["episodes"] if e["kept"])


def _same_buffers(a, b):
    ra, rb_ = load_buffer(a), load_buffer(b)
    da, db = ra.storage[: len(ra)], rb_.storage[: len(rb_)]
    assert len(ra) == len(rb_)
    for key in SCHEMA:
        assert torch.equal(da[key], db[key]), key
    ea = json.loads((a / "sidiff_buffer.json").read_text())["episodes"]
    eb = json.loads((b / "sidiff_buffer.json").read_text())["episodes"]
    assert ea == eb


@pytest.mark.slow
def test_a_killed_and_resumed_collection_equals_the_uninterrupted_one(tmp_path, monkeypatch):
    """Teacher-R search and insertion trials, a kill after the 5th recorded trial, a resume: the same
    buffer, trial for trial, bit for bit; trials kept by id (0..N-1), not by finishing order."""
    cfg = _cfg(search_trials=5, insertion_trials=3, task=dataclasses.replace(load_task_config(), max_time=0.4))
    collect(tmp_path / "full", cfg, progress=False, save_every=2)
    meta = json.loads((tmp_path / "full" / "sidiff_buffer.json").read_text())
    assert [e["trial"] for e in meta["episodes"]] == [0, 1, 2, 3, 4, 0, 1, 2]
    real, calls = coll.filter_episode, {"n": 0}

    def dying(*a):
        calls["n"] += 1
        if calls["n"] == 6:
            raise KeyboardInterrupt  # as a kill: the trials after the last save are lost
        return real(*a)

    monkeypatch.setattr(coll, "filter_episode", dying)
    with pytest.raises(KeyboardInterrupt):
        collect(tmp_path / "cut", cfg, progress=False, save_every=2)
    monkeypatch.setattr(coll, "filter_episode", real)
    collect(tmp_path / "cut", cfg, progress=False, save_every=2)
    _same_buffers(tmp_path / "full", tmp_path / "cut")


@pytest.mark.slow
def test_a_kill_in_the_middle_of_a_save_loses_nothing_saved(tmp_path):
    """The states a SIGKILL can leave inside a save (write out.partial, out -> out.old, out.partial -> out,
    remove out.old): the next run starts from the newest complete one."""
    import shutil

    cfg = _cfg(search_trials=0, insertion_trials=4)
    two = CollectConfig(**{**cfg.__dict__, "insertion_trials": 2})
    d = tmp_path / "d"
    collect(d, two, progress=False)
    # killed between the two renames: no `d`, the old save in d.old, the new one complete in d.partial
    shutil.copytree(d, tmp_path / "d.partial")
    d.rename(tmp_path / "d.old")
    summary = collect(d, cfg, progress=False)
    meta = json.loads((d / "sidiff_buffer.json").read_text())
    assert [e["trial"] for e in meta["episodes"]] == [0, 1, 2, 3] and summary["insertion"]["trials"] == 4
    assert not (tmp_path / "d.old").exists() and not (tmp_path / "d.partial").exists()
    # killed while writing d.partial (no sidecar yet): `d` is intact and wins
    (tmp_path / "d.partial" / "storage").mkdir(parents=True)
    (tmp_path / "d.partial" / "storage" / "observation.memmap").write_bytes(b"half")
    summary = collect(d, CollectConfig(**{**cfg.__dict__, "insertion_trials": 5}), progress=False)
    meta = json.loads((d / "sidiff_buffer.json").read_text())
    assert [e["trial"] for e in meta["episodes"]] == [0, 1, 2, 3, 4]


@pytest.mark.slow
def test_a_collection_runs_on_its_scene_records_it_and_refuses_another_on_resume(tmp_path, sim_scenes):
    from sidiff.config import load_scene_config, override_scene

    seen = sim_scenes
    scene = override_scene(load_scene_config(), ["contact.friction=0.25"])
    collect(tmp_path / "demos", _cfg(search_trials=1, insertion_trials=0, scene=scene), progress=False)
    assert seen and all(c.contact.friction == 0.25 for c in seen)
    meta = json.loads((tmp_path / "demos" / "sidiff_buffer.json").read_text())
    assert meta["scene"]["contact"]["friction"] == 0.25 and meta["config"]["scene"]["contact"]["friction"] == 0.25
    seen.clear()
    with pytest.raises(coll.DatasetError, match=r"another scene \(it differs in contact\.friction\)"):
        collect(tmp_path / "demos", _cfg(search_trials=2, insertion_trials=0), progress=False)  # the shipped one
    assert not seen  # refused before any env was built
    assert json.loads((tmp_path / "demos" / "sidiff_buffer.json").read_text())["trials"]["search"] == 1  # kept
    collect(tmp_path / "demos", _cfg(search_trials=2, insertion_trials=0, scene=scene), progress=False)  # resumes
    assert json.loads((tmp_path / "demos" / "sidiff_buffer.json").read_text())["trials"]["search"] == 2


def test_episodes_split_a_collectors_batches_into_whole_trajectories():
    """The split of [env, time] batches into episodes, one slice a run of frames: an episode that spans two
    batches is joined, worlds finish out of step, and every frame lands in its episode once, in order."""
    import torch
    from tensordict import TensorDict

    from sidiff.collection import _episodes

    def batch(obs, done, traj):
        done = torch.tensor(done).reshape(2, -1, 1)
        return TensorDict({"observation": torch.tensor(obs, dtype=torch.float32).reshape(2, -1, 1),
                           "next": TensorDict({"done": done}, done.shape[:2]),
                           "collector": TensorDict({"traj_ids": torch.tensor(traj)}, done.shape[:2])}, done.shape[:2])

    b1 = batch([[0, 1, 2, 3, 4], [10, 11, 12, 13, 14]], [[0, 1, 0, 0, 0], [0, 0, 0, 0, 1]],
               [[0, 0, 1, 1, 1], [5, 5, 5, 5, 5]])
    b2 = batch([[5, 6, 7, 8, 9], [15, 16, 17, 18, 19]], [[0, 1, 1, 0, 0], [1, 0, 0, 0, 0]],
               [[1, 1, 2, 3, 3], [6, 7, 7, 7, 7]])
    eps = [e["observation"].flatten().tolist() for e in _episodes([b1, b2])]
    assert eps == [[0, 1], [10, 11, 12, 13, 14], [2, 3, 4, 5, 6], [7], [15]]  # world 1's trial 7 and world 0's 3 run on
