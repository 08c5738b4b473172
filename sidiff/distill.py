"""Consistency distillation of a trained DDPM policy into a few-step sampler (not in the paper).

The student is the teacher's network (same architecture, weights and normalisation at the start) read as a
consistency function of the DDPM's noise levels k = 0 .. N-1:

    f(a_k, k) = (a_k - sqrt(1 - abar_k) eps_student(a_k, k)) / sqrt(abar_k)    (B, 6), normalised actions

trained so that f is the same along the teacher's deterministic (DDIM, eta = 0) trajectories: for a demo
action a_0 and level n, a_n = q(a_n | a_0); the teacher takes one DDIM step from n to m = n - ``skip``;
the loss is || f_student(a_n, n) - f_target(a_m, m) ||^2, with the target network an exponential moving
average of the student (decay ``ema``), and the teacher's own a_0 estimate as the target where m < 0.
Batches are drawn as in training (balanced over the modes). The student is saved as a checkpoint with
``objective = "consistency"`` and samples with ``sampler="consistency"`` in 1-4 steps
(:meth:`sidiff.diffusion.ForceDiffusionPolicy.sample`: f(a_N) first, then per further level a fresh
q(a_k | a_0) and f again, so the few-step chain keeps a sampled spread).

Runs are resumable as training is (``out/last`` holds the student, and ``trainer.pt`` the optimiser, the
target network, the epoch and the generators; a resumed run equals an uninterrupted one on the CPU).
"""

from __future__ import annotations

import copy
import dataclasses
import json
import math
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import torch
from tqdm import tqdm

from sidiff.checkpoint import code_revision, load_checkpoint, save_checkpoint
from sidiff.diffusion import ForceDiffusionPolicy
from sidiff.training import restart_log

__all__ = ["DistillConfig", "consistency_loss", "distill"]

_FIXED = ("batch_size", "lr", "ema", "skip", "balanced", "bbs_ratio", "seed")  # a resumed run must keep these


@dataclass(frozen=True)
class DistillConfig:
    """Consistency distillation settings. An epoch is ``ceil(len(buffer) / batch_size)`` steps.

    ``skip``: the teacher's DDIM step, in DDPM levels (pairs n -> n - skip). ``ema``: the target network's
    decay per step. ``lr``: Adam's constant rate.
    """

    epochs: int = 60
    batch_size: int = 4096
    lr: float = 1.0e-4
    ema: float = 0.99
    skip: int = 5
    balanced: bool = True
    bbs_ratio: float = 0.5
    seed: int = 0
    device: str = "cpu"
    save_every: int = 5
    log_every: int = 1

    def __post_init__(self) -> None:
        for key in ("epochs", "batch_size", "skip", "save_every", "log_every"):
            v = getattr(self, key)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ValueError(f"{key} must be a positive integer, got {v!r}")
        if not (self.lr > 0 and math.isfinite(self.lr)):
            raise ValueError(f"lr must be positive, got {self.lr!r}")
        if not 0.0 <= self.ema < 1.0:
            raise ValueError(f"ema must lie in [0, 1), got {self.ema!r}")
        if not 0.0 <= self.bbs_ratio <= 1.0:
            raise ValueError(f"bbs_ratio must lie in [0, 1], got {self.bbs_ratio!r}")


def consistency_loss(student: ForceDiffusionPolicy, target: ForceDiffusionPolicy, teacher: ForceDiffusionPolicy,
                     obs: torch.Tensor, mode: torch.Tensor | None, action: torch.Tensor, skip: int,
                     generator: torch.Generator | None = None) -> torch.Tensor:
    """The consistency-distillation loss (module docstring) over a batch: observation (B, 36), mode (B,),
    demo action (B, 6) [N, N m]. The three policies share the teacher's normalisation."""
    obs_n, mode = teacher._inputs(obs, mode)
    act_mean, act_std = teacher._act_stats(mode)
    a0 = (action.float() - act_mean) / act_std
    b, steps = a0.shape[0], teacher.cfg.steps
    sch = teacher.schedule
    n = torch.randint(0, steps, (b,), device=a0.device, generator=generator)
    a_n = sch.add_noise(a0, n, torch.randn(a0.shape, device=a0.device, generator=generator))
    with torch.no_grad():
        eps_t = teacher.net(obs_n, mode, a_n, n)
        a0_t = (a_n - sch.sqrt_1m_abar[n, None] * eps_t) / sch.sqrt_abar[n, None]
        m = n - skip
        mc = m.clamp_min(0)
        a_m = sch.sqrt_abar[mc, None] * a0_t + sch.sqrt_1m_abar[mc, None] * eps_t  # DDIM, eta = 0
        goal = torch.where((m >= 0)[:, None], target.a0_estimate(obs_n, mode, a_m, mc), a0_t)
    return torch.mean((student.a0_estimate(obs_n, mode, a_n, n) - goal) ** 2)


def distill(teacher: str | Path | ForceDiffusionPolicy, data, out_dir: str | Path, cfg: DistillConfig | None = None,
            *, provenance: dict | None = None, resume: bool = True, progress: bool = True) -> ForceDiffusionPolicy:
    """Distil ``teacher`` (a DDPM checkpoint folder or policy) on ``data`` (a replay buffer from
    :func:`sidiff.data.load_buffer`) into ``out_dir/last`` (a checkpoint with ``objective="consistency"``)
    and ``out_dir/distill_log.jsonl``. With ``resume`` an existing ``out_dir/last`` is continued."""
    from sidiff.sampler import BalancedModeSampler  # noqa: PLC0415

    cfg = cfg or DistillConfig()
    dev = torch.device(cfg.device)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    source = str(teacher) if not isinstance(teacher, ForceDiffusionPolicy) else "in-memory policy"
    if not isinstance(teacher, ForceDiffusionPolicy):
        teacher, _ = load_checkpoint(teacher, dev)
    teacher = teacher.to(dev).eval()
    if teacher.cfg.objective != "ddpm":
        raise ValueError(f"the teacher must be a DDPM policy, got objective {teacher.cfg.objective!r} ({source})")
    for p in teacher.parameters():
        p.requires_grad_(False)
    storage = data.storage
    n_data = len(storage)
    if n_data == 0:
        raise ValueError("the demonstration buffer is empty")
    rows = storage[:n_data]
    obs, act = rows["observation"].float().to(dev), rows["action"].float().to(dev)
    mode = rows["mode"].reshape(n_data).long().to(dev)
    last = out / "last"
    gen = torch.Generator().manual_seed(cfg.seed)
    noise_gen = torch.Generator(device=dev).manual_seed(cfg.seed * 7919 + 23)
    start_epoch, state = 0, None
    if resume and (last / "trainer.pt").is_file():
        student, _ = load_checkpoint(last, dev)
        state = torch.load(last / "trainer.pt", weights_only=False)
        start_epoch = int(state["epoch"])
        saved = state.get("distill", {})
        differ = {k: (saved.get(k), v) for k, v in asdict(cfg).items() if k in _FIXED and saved.get(k) != v}
        if differ:
            raise ValueError(f"{last} was distilled with other settings (saved, asked): {differ}; start over "
                             "(--no-resume) or pass the saved ones")
    else:
        student = ForceDiffusionPolicy(dataclasses.replace(teacher.cfg, objective="consistency")).to(dev)
        student.load_state_dict(teacher.state_dict())
    target = copy.deepcopy(student)
    for p in target.parameters():
        p.requires_grad_(False)
    opt = torch.optim.Adam(student.parameters(), lr=cfg.lr)
    if state is not None:
        target.load_state_dict(state["target"])
        opt.load_state_dict(state["optimizer"])
        gen.set_state(state["generator"])
        noise_gen.set_state(state["noise_generator"].to(noise_gen.get_state().device))
    sampler = BalancedModeSampler(ratio=cfg.bbs_ratio, generator=gen)
    steps_per_epoch = max(1, math.ceil(n_data / cfg.batch_size))
    log_path = out / "distill_log.jsonl"
    restart_log(log_path, start_epoch)
    prov = {**(provenance or {}), "teacher": source, "code_revision_at_start":
            (state or {}).get("code_revision_at_start", code_revision())}
    meta = {"distill": asdict(cfg), "num_samples": n_data,
            "mode_counts": [int((mode == m).sum()) for m in (0, 1)]}
    t0 = time.perf_counter()
    with log_path.open("a") as log:
        bar = tqdm(range(start_epoch, cfg.epochs), desc="distilling", unit="epoch", disable=not progress,
                   initial=start_epoch, total=cfg.epochs)
        for epoch in bar:
            running = torch.zeros((), device=dev)
            for _ in range(steps_per_epoch):
                if cfg.balanced:
                    idx, _ = sampler.sample(storage, cfg.batch_size)
                else:
                    idx = torch.randint(0, n_data, (cfg.batch_size,), generator=gen)
                idx = idx.to(dev)
                loss = consistency_loss(student, target, teacher, obs[idx], mode[idx] if student.cfg.use_mode else None,
                                        act[idx], cfg.skip, noise_gen)
                opt.zero_grad(set_to_none=True)
                loss.backward()
                opt.step()
                with torch.no_grad():
                    for pt, ps in zip(target.parameters(), student.parameters(), strict=True):
                        pt.lerp_(ps, 1.0 - cfg.ema)
                running += loss.detach()
            mean_loss = float(running) / steps_per_epoch
            if not math.isfinite(mean_loss):
                raise FloatingPointError(f"the distillation loss became non-finite at epoch {epoch + 1}: {last} keeps "
                                         "the last good checkpoint")
            if (epoch + 1) % cfg.log_every == 0 or epoch + 1 == cfg.epochs:
                row = {"epoch": epoch + 1, "loss": mean_loss, "wall_s": time.perf_counter() - t0}
                log.write(json.dumps(row) + "\n")
                log.flush()
                bar.set_postfix(loss=f"{mean_loss:.4f}")
            if (epoch + 1) % cfg.save_every == 0 or epoch + 1 == cfg.epochs:
                save_checkpoint(last, student, train=meta, provenance=prov,
                                state={"epoch": epoch + 1, "optimizer": opt.state_dict(), "target": target.state_dict(),
                                       "generator": gen.get_state(), "noise_generator": noise_gen.get_state().cpu(),
                                       "distill": asdict(cfg),
                                       "code_revision_at_start": prov["code_revision_at_start"]})
        bar.close()
    return student
