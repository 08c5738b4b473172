"""Multi-process paths on the CPU: the sharded balanced sampler, DDP training over two gloo ranks
launched by torchrun, and collection through torchrl's MultiSyncCollector with two workers."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from sidiff.checkpoint import load_checkpoint
from sidiff.collection import CollectConfig, collect
from sidiff.data import load_buffer, make_buffer, synthetic_two_mode
from sidiff.sampler import BalancedModeSampler

ROOT = Path(__file__).resolve().parent.parent


def _imbalanced(n0=300, n1=1500):
    td = synthetic_two_mode(n0 + n1)
    td["mode"] = torch.cat([torch.zeros(n0), torch.ones(n1)]).long()
    td["episode"] = torch.arange(n0 + n1)
    return td


def test_sharded_sampler_is_disjoint_covering_and_balanced():
    data = _imbalanced()
    shards = []
    for rank in range(2):
        rb = make_buffer(2000, sampler=BalancedModeSampler(rank=rank, world_size=2), batch_size=256, seed=rank)
        rb.extend(data)
        seen = set()
        for _ in range(200):
            batch = rb.sample()
            assert float((batch["mode"] == 0).float().mean()) == 0.5
            seen |= set(batch["episode"].tolist())
        shards.append(seen)
    assert not shards[0] & shards[1]
    assert len(shards[0] | shards[1]) == len(data)  # together the ranks cover every item


def _torchrun(args, tmp_path):
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(ROOT)}
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2",
           str(ROOT / "recipes" / "train.py"), *args]
    res = subprocess.run(cmd, cwd=tmp_path, env=env, capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, res.stdout[-3000:] + res.stderr[-3000:]
    return res


@pytest.mark.slow
def test_ddp_training_two_gloo_ranks_checkpoints_once_and_resumes(tmp_path):
    out = tmp_path / "ddp"
    args = ["--synthetic", "2048", "--out", str(out), "--epochs", "2", "--batch-size", "256", "--save-every", "1"]
    res = _torchrun(args, tmp_path)
    assert res.stdout.count("checkpoint:") == 1  # only rank 0 reports
    policy, meta = load_checkpoint(out / "last")
    assert meta["train"]["world_size"] == 2
    state = torch.load(out / "last" / "trainer.pt", weights_only=False)
    assert state["epoch"] == 2 and len(state["generators"]) == 2
    assert not torch.equal(state["generators"][0], state["generators"][1])
    log = [json.loads(line) for line in (out / "train_log.jsonl").read_text().splitlines()]
    assert [r["epoch"] for r in log] == [2] and log[0]["world_size"] == 2 and log[0]["samples_per_s"] > 0
    _torchrun([*args[:5], "3", *args[6:], "--extend"], tmp_path)  # resume, extended to epoch 3 (explicitly)
    assert torch.load(out / "last" / "trainer.pt", weights_only=False)["epoch"] == 3


@pytest.mark.slow
def test_multisync_collection_two_workers(tmp_path):
    import dataclasses

    from sidiff.config import load_task_config

    cfg = CollectConfig(search_trials=0, insertion_trials=4, num_envs=1, workers=2,
                        task=dataclasses.replace(load_task_config(), max_time=1.0, insertion_offset=2e-4))
    summary = collect(tmp_path / "demos", cfg, progress=False)
    assert summary["insertion"]["trials"] == 4
    meta = json.loads((tmp_path / "demos" / "sidiff_buffer.json").read_text())
    assert [e["id"] for e in meta["episodes"]] == [0, 1, 2, 3]
    rb = load_buffer(tmp_path / "demos")
    assert len(rb) == summary["samples"]["insertion"] > 0
