"""Stored-output regression of the policy: the committed tiny checkpoint (tests/data/tiny_fc, regenerated only
by tests/data/make_tiny_checkpoint.py) with the same noise gives the same actions, and through the registry
the same checkpoint runs as a method."""

import json
from pathlib import Path

import torch

from sidiff.checkpoint import load_checkpoint

DATA = Path(__file__).resolve().parent / "data"


def _inputs():
    g = torch.Generator().manual_seed(123)
    return torch.randn(4, 36, generator=g), torch.tensor([0, 1, 0, 1])


def test_tiny_checkpoint_gives_the_stored_actions():
    stored = json.loads((DATA / "tiny_fc_actions.json").read_text())
    policy, meta = load_checkpoint(DATA / "tiny_fc")
    obs, mode = _inputs()
    act = policy.eval().sample(obs, mode, generator=torch.Generator().manual_seed(stored["seed"]))
    ref = torch.tensor(stored["actions"])
    assert act.shape == ref.shape == (4, 6)
    assert torch.allclose(act, ref, atol=1e-5, rtol=1e-5), (act - ref).abs().max()
    assert meta["policy"]["hidden_dim"] == 32


def test_registry_runs_a_checkpoint_two_stage():
    from sidiff.env import PegInHoleEnv
    from sidiff.policies import make_policy, policy_schedule

    assert policy_schedule(DATA / "tiny_fc") == "two_stage"
    env = PegInHoleEnv("cuboid", num_envs=2, seed=0, schedule=policy_schedule(DATA / "tiny_fc"))
    actor = make_policy(DATA / "tiny_fc", env)
    td = env.reset()
    with torch.no_grad():
        td = env.step(actor(td))["next"]
    assert td["observation"].shape == (2, 36) and bool(torch.isfinite(td["observation"]).all())
