"""Behaviour-cloning trainer for the force-domain DDPM: Adam with cosine decay, balanced batches,
logs, checkpoints and resume; data-parallel over several processes when launched by ``torchrun``.

Data parallelism (``torchrun --nproc_per_node N recipes/train.py ...``): every rank loads the same
buffer, samples its ``batch_size / N`` share of each global batch from its own shard of the
balanced sampler (so every rank's batch is balanced), and ``DistributedDataParallel`` averages the
gradients (NCCL on CUDA, gloo on the CPU). Rank 0 alone writes the log and the checkpoints; the
other ranks' sampler generators are gathered into the checkpoint, so a resumed run continues every
rank's draws.

Determinism: the trainer owns its generators (the batch draws on the host, the diffusion noise on the
training device), seeded from ``TrainConfig.seed`` and the rank, and saves them with the optimiser and the
schedule; a resumed run equals an uninterrupted one bit for bit on the CPU.

The learning-rate schedule is a cosine from ``lr`` to ``min_lr`` over the run's ``epochs``. Resuming with
another ``epochs`` is refused unless ``extend=True`` (``recipes/train.py --extend``): the schedule is then
re-planned as one cosine over the new ``epochs`` and the run goes on at the current step of it (so the rate
jumps from where it was, e.g. from 0 at the end of a finished run, to that cosine's value there). A non-finite loss
stops training with a ``FloatingPointError``; the last checkpoint, written before it, stays."""

from __future__ import annotations

import json
import math
import os
import time
import warnings
from dataclasses import asdict, dataclass
from pathlib import Path

import torch
import torch.distributed as dist
from tqdm import tqdm

from sidiff.checkpoint import code_revision, load_checkpoint, save_checkpoint
from sidiff.data import write_text_atomic
from sidiff.diffusion import DiffusionConfig, ForceDiffusionPolicy

__all__ = ["TrainConfig", "train", "distributed_context", "lr_at", "restart_log"]


def lr_at(step: int, segments: list[list[float]]) -> float:
    """The learning rate at optimiser step ``step`` of a piecewise cosine schedule: ``segments`` are
    ``[start_step, end_step, lr_start, lr_end]``, in order; past the last segment, its ``lr_end``."""
    for k0, k1, a, b in segments:
        if step < k1:
            frac = (step - k0) / max(1.0, k1 - k0)
            return b + 0.5 * (a - b) * (1.0 + math.cos(math.pi * frac))
    return float(segments[-1][3])


def restart_log(path: Path, start_epoch: int) -> None:
    """Prepare a JSON-lines epoch log for a run starting at ``start_epoch``: a resumed run drops the lines of
    the epochs it redoes, a fresh run (epoch 0) starts a fresh log."""
    if not path.is_file():
        return
    if start_epoch == 0:
        path.unlink()
        return
    kept = [ln for ln in path.read_text().splitlines() if ln.strip() and json.loads(ln)["epoch"] <= start_epoch]
    write_text_atomic(path, "".join(ln + "\n" for ln in kept))


class _Loss(torch.nn.Module):
    """The policy's denoising loss as a ``forward``, so that ``DistributedDataParallel`` can wrap it."""

    def __init__(self, policy: ForceDiffusionPolicy) -> None:
        super().__init__()
        self.policy = policy

    def forward(self, obs: torch.Tensor, mode: torch.Tensor | None, act: torch.Tensor,
                generator: torch.Generator | None = None) -> torch.Tensor:
        return self.policy.loss(obs, mode, act, generator=generator)


def distributed_context(device: str) -> tuple[int, int, torch.device, bool]:
    """``(rank, world_size, device, initialised_here)`` from torchrun's environment (``WORLD_SIZE``,
    ``RANK``, ``LOCAL_RANK``); ``(0, 1, device, False)`` in a single process. Initialises the default
    process group (NCCL for CUDA, gloo for the CPU) when it is not initialised yet."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    dev = torch.device(device)
    if world <= 1:
        return 0, 1, dev, False
    rank = int(os.environ["RANK"])
    local = int(os.environ.get("LOCAL_RANK", rank))
    if dev.type == "cuda":
        dev = torch.device("cuda", local)
        torch.cuda.set_device(dev)
    here = False
    if not dist.is_initialized():
        dist.init_process_group(backend="nccl" if dev.type == "cuda" else "gloo")
        here = True
    return rank, world, dev, here


@dataclass(frozen=True)
class TrainConfig:
    """Paper defaults (Sec. IV-A): Adam 1e-3 with cosine decay, batch 4096, 2000 epochs.

    An epoch is ``ceil(len(buffer) / batch_size)`` optimiser steps. ``balanced`` selects Balanced
    Batch Sampling (False: the "no BBS" ablation, uniform sampling). ``bbs_ratio``: share of mode 0.
    ``keep_every`` (epochs, 0 = off): besides ``last/``, keep the weights of every epoch that is a multiple of
    it as ``epoch_NNNNN/`` (no optimiser state), for success against training length; it must be a multiple
    of ``save_every``.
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
    keep_every: int = 0

    def __post_init__(self) -> None:
        if self.epochs < 1 or self.batch_size < 1:
            raise ValueError(f"epochs and batch_size must be >= 1, got {self.epochs}, {self.batch_size}")
        if not (self.lr > 0 and math.isfinite(self.lr)):
            raise ValueError(f"lr must be positive, got {self.lr!r}")
        if not 0.0 <= self.min_lr <= self.lr:
            raise ValueError(f"min_lr must lie in [0, lr = {self.lr!r}], got {self.min_lr!r}")
        for key in ("save_every", "log_every"):
            v = getattr(self, key)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ValueError(f"{key} must be a positive integer (epochs), got {v!r}")
        k = self.keep_every
        if isinstance(k, bool) or not isinstance(k, int) or k < 0 or (k and k % self.save_every):
            raise ValueError(f"keep_every must be 0 (off) or a positive multiple of save_every ({self.save_every}) "
                             f"epochs, got {k!r}")
        if not 0.0 <= self.bbs_ratio <= 1.0:
            raise ValueError(f"bbs_ratio must lie in [0, 1], got {self.bbs_ratio!r}")


def train(data, out_dir: str | Path, policy_cfg: DiffusionConfig | None = None, cfg: TrainConfig | None = None, *,
          provenance: dict | None = None, resume: bool = True, progress: bool = True,
          extend: bool = False) -> ForceDiffusionPolicy:
    """Train on ``data`` (a replay buffer from :func:`sidiff.data.load_buffer`, or a TensorDict with
    observation (N, 36), action (N, 6), mode (N,)) and write
    checkpoints to ``out_dir`` (``last/`` every ``save_every`` epochs and at the end, plus
    ``train_log.jsonl``). With ``resume`` an existing ``out_dir/last`` is continued; ``extend`` allows a
    resumed run to have another ``epochs`` (module docstring)."""
    from sidiff.sampler import BalancedModeSampler  # noqa: PLC0415

    cfg = cfg or TrainConfig()
    rank, world, dev, own_group = distributed_context(cfg.device)
    if cfg.batch_size % world:
        raise ValueError(f"batch_size {cfg.batch_size} is not divisible by the world size {world}")
    local_batch = cfg.batch_size // world
    lead = rank == 0
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    noise_gen = torch.Generator(device=dev).manual_seed(cfg.seed * 7919 + 17 + rank)  # diffusion noise, per rank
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
    rev0 = code_revision()  # the revision the run started on; each save also records its own
    if resume and (last / "trainer.pt").is_file():
        policy, meta = load_checkpoint(last, dev)
        state = torch.load(last / "trainer.pt", weights_only=False)
        start_epoch = int(state["epoch"])
        prov0 = meta.get("provenance", {})
        rev0 = prov0.get("code_revision_at_start", prov0.get("code_revision", "unknown"))
    else:
        with torch.random.fork_rng(devices=[]):  # the initial weights from the seed, the caller's RNG untouched
            torch.manual_seed(cfg.seed)
            policy = ForceDiffusionPolicy(policy_cfg or DiffusionConfig()).to(dev)
        policy.set_normalization(obs.to(dev), act.to(dev), mode.to(dev))
        state = None
    module: torch.nn.Module = _Loss(policy)
    if world > 1:
        from torch.nn.parallel import DistributedDataParallel  # noqa: PLC0415

        module = DistributedDataParallel(module, device_ids=[dev.index] if dev.type == "cuda" else None)
    opt = torch.optim.Adam(policy.parameters(), lr=cfg.lr)
    steps_per_epoch = max(1, math.ceil(n / cfg.batch_size))
    total = cfg.epochs * steps_per_epoch
    segments: list[list[float]] = [[0, total, cfg.lr, cfg.min_lr]]
    gen = torch.Generator().manual_seed(cfg.seed + 104729 * rank)
    sampler = BalancedModeSampler(ratio=cfg.bbs_ratio, rank=rank, world_size=world, generator=gen)
    if state is not None:
        opt.load_state_dict(state["optimizer"])
        segments = state.get("lr_segments") or [[0, int(state.get("total_steps", total)), cfg.lr, cfg.min_lr]]
        planned = int(segments[-1][1])
        if planned != total:
            if not extend:
                raise ValueError(f"{last} was planned for {planned // steps_per_epoch} epochs ({planned} steps), "
                                 f"this run asks for {cfg.epochs}: pass extend=True (recipes/train.py --extend) to "
                                 "continue its schedule to the new end, or start over (--no-resume)")
            if total <= start_epoch * steps_per_epoch:
                raise ValueError(f"cannot extend {last} (at epoch {start_epoch}) to {cfg.epochs} epochs: none left")
            segments = [[0, total, cfg.lr, cfg.min_lr]]  # re-planned: one cosine over the new epochs
        gens = state.get("generators", [state["generator"]])
        noise = state.get("noise_generators")
        if len(gens) == world:
            gen.set_state(gens[rank])
            if noise is not None and len(noise) == world:
                noise_gen.set_state(noise[rank].to(noise_gen.get_state().device))
        else:
            gen.manual_seed(cfg.seed + 104729 * rank + start_epoch)
            noise_gen.manual_seed(cfg.seed * 7919 + 17 + rank + start_epoch)
            if lead:
                warnings.warn(f"checkpoint was trained on {len(gens)} ranks, resuming on {world}: "
                              "the samplers are re-seeded", stacklevel=2)
    for group in opt.param_groups:
        group["lr"] = lr_at(start_epoch * steps_per_epoch, segments)
    step_count = start_epoch * steps_per_epoch
    by_mode = [int((mode == m).sum()) for m in (0, 1)]
    obs, act, mode = obs.to(dev), act.to(dev), mode.to(dev)
    log_path = out / "train_log.jsonl"
    if lead:
        restart_log(log_path, start_epoch)
    log = log_path.open("a") if lead else None
    train_meta = {**asdict(cfg), "num_samples": n, "mode_counts": by_mode, "world_size": world}
    bar = tqdm(range(start_epoch, cfg.epochs), desc="training", unit="epoch", disable=not (progress and lead),
               initial=start_epoch, total=cfg.epochs)
    t0 = time.perf_counter()
    for epoch in bar:
        running = torch.zeros((), device=dev)
        for _ in range(steps_per_epoch):
            if cfg.balanced:
                idx, _ = sampler.sample(storage, local_batch)
            else:
                idx = torch.randint(0, n, (local_batch,), generator=gen)
            idx = idx.to(dev)
            loss = module(obs[idx], mode[idx] if policy.cfg.use_mode else None, act[idx], noise_gen)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            step_count += 1
            for group in opt.param_groups:
                group["lr"] = lr_at(step_count, segments)
            running += loss.detach()
        if not math.isfinite(float(running)):  # one host sync per epoch
            if log is not None:
                log.close()
            raise FloatingPointError(
                f"the training loss became non-finite at epoch {epoch + 1} (lr {opt.param_groups[0]['lr']:.3g}); "
                f"nothing of this epoch was saved: {last} keeps the last good checkpoint"
                + ("" if (last / "trainer.pt").is_file() else " (none was written yet)"))
        logging = (epoch + 1) % cfg.log_every == 0 or epoch + 1 == cfg.epochs
        saving = (epoch + 1) % cfg.save_every == 0 or epoch + 1 == cfg.epochs
        if logging and world > 1:
            dist.all_reduce(running)
            running /= world
        if logging and lead:
            wall = time.perf_counter() - t0
            done_samples = (epoch + 1 - start_epoch) * steps_per_epoch * cfg.batch_size
            mean_loss = float(running) / steps_per_epoch
            log.write(json.dumps({"epoch": epoch + 1, "loss": mean_loss, "lr": opt.param_groups[0]["lr"],
                                  "wall_s": wall, "samples_per_s": done_samples / wall, "world_size": world}) + "\n")
            log.flush()
            bar.set_postfix(loss=f"{mean_loss:.4f}")
        if saving:
            gens, noise = [gen.get_state()], [noise_gen.get_state().cpu()]
            if world > 1:
                gens, noise = [None] * world, [None] * world
                dist.all_gather_object(gens, gen.get_state())
                dist.all_gather_object(noise, noise_gen.get_state().cpu())
            if lead:
                prov = {**(provenance or {}), "code_revision_at_start": rev0}
                save_checkpoint(last, policy, train=train_meta, provenance=prov,
                                state={"epoch": epoch + 1, "optimizer": opt.state_dict(), "lr_segments": segments,
                                       "total_steps": total, "generator": gens[0], "generators": gens,
                                       "noise_generators": noise})
                if cfg.keep_every and (epoch + 1) % cfg.keep_every == 0:
                    save_checkpoint(out / f"epoch_{epoch + 1:05d}", policy, train=train_meta,
                                    provenance={**prov, "epoch": epoch + 1})
            if world > 1:
                dist.barrier()
    if log is not None:
        log.close()
    if world > 1:
        _check_replicas(policy, world)
        if own_group:
            dist.destroy_process_group()
    return policy


def _check_replicas(policy: torch.nn.Module, world: int) -> None:
    """Raise if the ranks' parameters differ (DDP keeps them equal; a mismatch is a bug)."""
    flat = torch.cat([p.detach().reshape(-1).double() for p in policy.parameters()])
    stats = torch.stack([flat.sum(), flat.square().sum()])
    low, high = stats.clone(), stats.clone()
    dist.all_reduce(low, op=dist.ReduceOp.MIN)
    dist.all_reduce(high, op=dist.ReduceOp.MAX)
    if not torch.allclose(low, high, rtol=1e-6, atol=1e-9):
        raise RuntimeError(f"parameters differ across the {world} ranks after training: "
                           f"{low.tolist()} vs {high.tolist()}")

