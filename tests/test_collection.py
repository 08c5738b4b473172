import dataclasses
import json

import pytest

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
    with pytest.raises(ValueError, match="'wiggle'"):
        filter_episode("wiggle", True, 1.0, 2.5)


def _cfg(**kw):
    task = dataclasses.replace(load_task_config(), max_offset=2e-4, max_time=1.5)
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
