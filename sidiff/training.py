"""Behaviour-cloning trainer for the force-domain DDPM: Adam with cosine decay, balanced batches,
logs, checkpoints and resume."""

from __future__ import annotations

import json
import math
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import torch
from tqdm import tqdm

from sidiff.checkpoint import load_checkpoint, save_checkpoint
from sidiff.diffusion import DiffusionConfig, ForceDiffusionPolicy

__all__ = ["TrainConfig", "train"]


@dataclass(frozen=True)
class TrainConfig:
    """Paper defaults (Sec. IV-A): Adam 1e-3 with cosine decay, batch 4096, 2000 epochs.

    An epoch is ``ceil(len(buffer) / batch_size)`` optimiser steps. ``balanced`` selects Balanced
    Batch Sampling (False: the "no BBS" ablation, uniform sampling). ``bbs_ratio``: share of mode 0.
    """

    epochs: int = 2000
    batch_size: int = 4096
    lr: float = 1.0e-3
    min_lr: float = 0.0
    balanced: bool = True
    bbs_ratio: float = 0.5
    seed: int = 0
    device: str = "cpu"
    save_every: int = 50
    log_every: int = 10

    def __post_init__(self) -> None:
        if self.epochs < 1 or self.batch_size < 1:
            raise ValueError(f"epochs and batch_size must be >= 1, got {self.epochs}, {self.batch_size}")
        if not (self.lr > 0 and math.isfinite(self.lr)):
            raise ValueError(f"lr must be positive, got {self.lr!r}")


def train(data, out_dir: str | Path, policy_cfg: DiffusionConfig | None = None, cfg: TrainConfig | None = None, *,
          provenance: dict | None = None, resume: bool = True, progress: bool = True) -> ForceDiffusionPolicy:
    """Train on ``data`` (a replay buffer from :func:`sidiff.data.load_buffer`, or a TensorDict with
    observation (N, 36), action (N, 6), mode (N,)) and write
    checkpoints to ``out_dir`` (``last/`` every ``save_every`` epochs and at the end, plus
    ``train_log.jsonl``). With ``resume`` an existing ``out_dir/last`` is continued."""
    from sidiff.sampler import BalancedModeSampler  # noqa: PLC0415

    cfg = cfg or TrainConfig()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    torch.manual_seed(cfg.seed)
    dev = torch.device(cfg.device)
    from tensordict import TensorDictBase  # noqa: PLC0415

    if isinstance(data, TensorDictBase):
        from sidiff.data import make_buffer  # noqa: PLC0415

        rb = make_buffer(data.batch_size[0])
        rb.extend(data)
        storage = rb.storage
    else:
        storage = data.storage
        data = storage[: len(storage)]
    n = data.batch_size[0]
    obs, act, mode = data["observation"].float(), data["action"].float(), data["mode"].reshape(n).long()
    last = out / "last"
    start_epoch = 0
    if resume and (last / "trainer.pt").is_file():
        policy, meta = load_checkpoint(last, dev)
        state = torch.load(last / "trainer.pt", weights_only=False)
        start_epoch = int(state["epoch"])
    else:
        policy = ForceDiffusionPolicy(policy_cfg or DiffusionConfig()).to(dev)
        policy.set_normalization(obs.to(dev), act.to(dev))
        state = None
    opt = torch.optim.Adam(policy.parameters(), lr=cfg.lr)
    steps_per_epoch = max(1, math.ceil(n / cfg.batch_size))
    total = cfg.epochs * steps_per_epoch
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=total, eta_min=cfg.min_lr)
    gen = torch.Generator().manual_seed(cfg.seed)
    sampler = BalancedModeSampler(ratio=cfg.bbs_ratio)
    sampler._rng = gen
    if state is not None:
        opt.load_state_dict(state["optimizer"])
        sched.load_state_dict(state["scheduler"])
        gen.set_state(state["generator"])
    by_mode = [int((mode == m).sum()) for m in (0, 1)]
    obs, act, mode = obs.to(dev), act.to(dev), mode.to(dev)
    log = (out / "train_log.jsonl").open("a")
    train_meta = {**asdict(cfg), "num_samples": n, "mode_counts": by_mode}
    bar = tqdm(range(start_epoch, cfg.epochs), desc="training", unit="epoch", disable=not progress,
               initial=start_epoch, total=cfg.epochs)
    t0 = time.perf_counter()
    for epoch in bar:
        running = 0.0
        for _ in range(steps_per_epoch):
            if cfg.balanced:
                idx, _ = sampler.sample(storage, cfg.batch_size)
            else:
                idx = torch.randint(0, n, (cfg.batch_size,), generator=gen)
            idx = idx.to(dev)
            loss = policy.loss(obs[idx], mode[idx] if policy.cfg.use_mode else None, act[idx])
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            sched.step()
            running += float(loss.detach())
        mean_loss = running / steps_per_epoch
        if (epoch + 1) % cfg.log_every == 0 or epoch + 1 == cfg.epochs:
            log.write(json.dumps({"epoch": epoch + 1, "loss": mean_loss, "lr": sched.get_last_lr()[0],
                                  "wall_s": time.perf_counter() - t0}) + "\n")
            log.flush()
            bar.set_postfix(loss=f"{mean_loss:.4f}")
        if (epoch + 1) % cfg.save_every == 0 or epoch + 1 == cfg.epochs:
            save_checkpoint(last, policy, train=train_meta, provenance=provenance,
                            state={"epoch": epoch + 1, "optimizer": opt.state_dict(),
                                   "scheduler": sched.state_dict(), "generator": gen.get_state()})
    log.close()
    return policy

