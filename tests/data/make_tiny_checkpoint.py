"""Regenerate tests/data/tiny_fc (a tiny FC DDPM trained 3 epochs on the synthetic two-mode set) and the
stored actions of tests/test_regression.py. Run only when a change of the sampler's numbers is intended:

    python tests/data/make_tiny_checkpoint.py
"""

import json
from pathlib import Path

import torch

HERE = Path(__file__).resolve().parent


def reference_inputs() -> tuple[torch.Tensor, torch.Tensor]:
    """Four fixed observations (4, 36) and their modes (4,)."""
    g = torch.Generator().manual_seed(123)
    return torch.randn(4, 36, generator=g), torch.tensor([0, 1, 0, 1])


def main() -> None:
    from sidiff.checkpoint import load_checkpoint
    from sidiff.data import synthetic_two_mode
    from sidiff.diffusion import DiffusionConfig
    from sidiff.training import TrainConfig, train

    torch.manual_seed(0)
    out = HERE / "tiny_run"
    train(synthetic_two_mode(512, seed=0), out, DiffusionConfig(embed_dim=16, hidden_dim=32, heads=2),
          TrainConfig(epochs=3, batch_size=128, save_every=3), progress=False, resume=False)
    target = HERE / "tiny_fc"
    target.mkdir(exist_ok=True)
    for name in ("model.safetensors", "config.json"):
        (target / name).write_bytes((out / "last" / name).read_bytes())
    meta = json.loads((target / "config.json").read_text())
    meta["provenance"] = {"data": "synthetic_two_mode(512, seed=0)", "made_by": "tests/data/make_tiny_checkpoint.py"}
    (target / "config.json").write_text(json.dumps(meta, indent=2))
    policy, _ = load_checkpoint(target)
    obs, mode = reference_inputs()
    act = policy.eval().sample(obs, mode, generator=torch.Generator().manual_seed(7))
    (HERE / "tiny_fc_actions.json").write_text(json.dumps({"seed": 7, "actions": act.tolist()}, indent=1))
    import shutil

    shutil.rmtree(out)


if __name__ == "__main__":
    main()
