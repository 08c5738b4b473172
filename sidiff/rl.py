"""PPO for the FORGE-style baseline (:mod:`sidiff.forge`), from TorchRL's parts: a ``Collector`` over the
(CUDA or CPU) env with its partial resets, ``GAE``, ``ClipPPOLoss``; a clearance curriculum; resumable runs.

A run lives in one folder: ``last/`` (the checkpoint, ``trainer.pt`` with the optimiser, iteration and RNG
states), ``train_log.jsonl`` (one record per iteration) and ``training_curve.png``. Calling
:func:`train_forge` again on the same folder resumes at the saved iteration (the worlds start fresh trials:
the episodes in flight when a job stopped are not kept); ``max_minutes`` ends a job cleanly after the
iteration that passes it, so a long run splits into jobs of a few minutes.
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

import torch
from tensordict.nn import TensorDictModule
from tqdm import tqdm

from sidiff.config import SceneConfig, scene_differences, scene_record
from sidiff.data import write_text_atomic
from sidiff.forge import FORGE_OBS, ForgeConfig, ForgeNet, ValueNet, load_forge, make_forge_env, save_forge

__all__ = ["PPOConfig", "train_forge", "build_actor_critic", "success_labels"]


@dataclass(frozen=True)
class PPOConfig:
    """PPO and the curriculum. ``curriculum`` holds the clearances [m] of the stages, ``stage_fractions`` the
    share of ``iterations`` each stage gets (FORGE's 1 -> 0.4 -> 0.1 mm on the cuboid by default).
    ``curriculum_iterations`` lays the stages over that many iterations instead of ``iterations`` (an
    extended run, ``train_forge(..., extend=True)``, keeps its first run's stages and spends the added
    iterations in the last stage)."""

    num_envs: int = 4096
    horizon: int = 16                 # actions per world per batch
    iterations: int = 300
    curriculum: tuple[float, ...] = (1.0e-3, 4.0e-4, 1.0e-4)
    stage_fractions: tuple[float, ...] = (0.3, 0.3, 0.4)
    epochs: int = 4                   # passes over each batch
    minibatches: int = 4
    lr: float = 3.0e-4
    gamma: float = 0.99
    lmbda: float = 0.95
    clip: float = 0.2
    entropy: float = 1.0e-3
    critic_coeff: float = 0.5
    success_coeff: float = 0.1        # weight of the success-prediction (BCE) loss
    max_grad_norm: float = 1.0
    save_every: int = 10
    seed: int = 0
    shape: str = "cuboid"
    curriculum_iterations: int | None = None

    def __post_init__(self) -> None:
        for name in ("num_envs", "horizon", "iterations", "epochs", "minibatches", "save_every"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ValueError(f"PPOConfig.{name} must be a positive int, got {v!r}")
        for name in ("lr", "gamma", "lmbda", "clip"):
            v = getattr(self, name)
            if not isinstance(v, (int, float)) or not math.isfinite(v) or v <= 0:
                raise ValueError(f"PPOConfig.{name} must be a positive finite number, got {v!r}")
        if not (self.gamma <= 1 and self.lmbda <= 1):
            raise ValueError(f"PPOConfig.gamma and lmbda must be <= 1, got {self.gamma!r}, {self.lmbda!r}")
        if not self.curriculum or any(not math.isfinite(c) or c <= 0 for c in self.curriculum):
            raise ValueError(f"PPOConfig.curriculum must be positive clearances [m], got {self.curriculum!r}")
        if len(self.stage_fractions) != len(self.curriculum) or any(f <= 0 for f in self.stage_fractions) \
                or abs(sum(self.stage_fractions) - 1.0) > 1e-6:
            raise ValueError(f"PPOConfig.stage_fractions must be one positive share per curriculum stage summing to "
                             f"1, got {self.stage_fractions!r}")
        ci = self.curriculum_iterations
        if ci is not None and (isinstance(ci, bool) or not isinstance(ci, int) or not 1 <= ci <= self.iterations):
            raise ValueError(f"PPOConfig.curriculum_iterations must be None or an int in [1, iterations = "
                             f"{self.iterations}], got {ci!r}")
        if (self.num_envs * self.horizon) % self.minibatches:
            raise ValueError(f"PPOConfig: num_envs * horizon = {self.num_envs * self.horizon} is not divisible by "
                             f"minibatches = {self.minibatches}")

    def stage(self, iteration: int) -> int:
        """The curriculum stage of ``iteration`` (0-based)."""
        edge, span = 0.0, self.curriculum_iterations or self.iterations
        for i, f in enumerate(self.stage_fractions):
            edge += f * span
            if iteration < round(edge):
                return i
        return len(self.curriculum) - 1

    def to_dict(self) -> dict[str, Any]:
        return {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(self).items()}


def build_actor_critic(cfg: ForgeConfig, device: torch.device | str):
    """``(net, value, actor, critic)``: the networks and their TorchRL modules (a TanhNormal
    ``ProbabilisticActor`` over ``forge_obs``, a ``ValueOperator``)."""
    from torchrl.data import Bounded  # noqa: PLC0415
    from torchrl.modules import ProbabilisticActor, TanhNormal, ValueOperator  # noqa: PLC0415

    net, value = ForgeNet(cfg).to(device), ValueNet(cfg).to(device)
    module = TensorDictModule(net, in_keys=[FORGE_OBS], out_keys=["loc", "scale", "success_logit"])
    actor = ProbabilisticActor(module, in_keys=["loc", "scale"], distribution_class=TanhNormal,
                               distribution_kwargs={"low": -1.0, "high": 1.0}, return_log_prob=True,
                               spec=Bounded(-1.0, 1.0, (6,), device=device))
    critic = ValueOperator(value, in_keys=[FORGE_OBS])
    return net, value, actor, critic


def success_labels(done: torch.Tensor, success: torch.Tensor) -> torch.Tensor:
    """Per step of a batch (n, T) the outcome of its trial (1 success, 0 failure) when the trial ends within the
    batch, else nan: the success head's target."""
    n, t = done.shape
    out = torch.full((n, t), float("nan"), device=done.device)
    lab = torch.full((n,), float("nan"), device=done.device)
    for i in range(t - 1, -1, -1):
        lab = torch.where(done[:, i], success[:, i].float(), lab)
        out[:, i] = lab
    return out


def _read_log(path: Path, upto: int) -> list[dict]:
    if not path.is_file():
        return []
    rows = [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
    return [r for r in rows if r["iteration"] < upto]


def _extended(last: Path, saved: PPOConfig, given: PPOConfig) -> PPOConfig:
    """The run's PPO config extended to ``given.iterations`` (its stages kept), or a clear error."""
    others = [k for k in given.__dataclass_fields__ if k not in ("iterations", "curriculum_iterations")
              and getattr(given, k) != getattr(saved, k) and getattr(given, k) != getattr(PPOConfig(), k)]
    if others:
        raise ValueError(f"{last}: extend changes only the iterations; also given: "
                         + ", ".join(f"{k} {getattr(given, k)!r} (run: {getattr(saved, k)!r})" for k in others))
    if given.iterations == saved.iterations:
        return saved  # an extended run resumed with the same command
    if given.iterations < saved.iterations:
        raise ValueError(f"{last}: cannot extend a run of {saved.iterations} iterations to {given.iterations}: "
                         "give more iterations than the run has")
    return replace(saved, iterations=given.iterations,
                   curriculum_iterations=saved.curriculum_iterations or saved.iterations)


def train_forge(out: str | Path, cfg: ForgeConfig | None = None, ppo: PPOConfig | None = None, *,
                device: str | torch.device = "cpu", resume: bool = True, max_minutes: float | None = None,
                progress: bool = True, env_factory: Callable[..., Any] | None = None,
                extend: bool = False, scene_cfg: SceneConfig | None = None) -> Path:
    """Train (or resume) the FORGE-style agent into ``out``; returns ``out / "last"``. On resume the saved
    interface and PPO configs are used (a different one given raises). ``extend`` lets a resumed run go on
    to the larger ``ppo.iterations`` given (every other PPO field as the run's): the curriculum keeps the
    first run's stage boundaries (``PPOConfig.curriculum_iterations``) and the added iterations train in
    the last stage, at the final clearance; the learning rate is constant, so nothing else restarts.

    ``env_factory(cfg, shape=, clearance=, num_envs=, device=, seed=)`` builds a stage's env (default
    :func:`sidiff.forge.make_forge_env`): any batched TorchRL env with ``forge_obs`` (num_envs, 26), a 6-D
    action in [-1, 1], ``reward``, ``done``, ``success`` and ``force_violation`` keys. ``scene_cfg`` (default
    the shipped ``envs/scene.toml``) is passed to it as ``scene_cfg=`` when given; the checkpoint records the
    scene, and a resume on another scene is refused with the fields that differ."""
    from torchrl.collectors import Collector  # noqa: PLC0415
    from torchrl.objectives import ClipPPOLoss  # noqa: PLC0415
    from torchrl.objectives.value import GAE  # noqa: PLC0415

    out = Path(out)
    last = out / "last"
    device = torch.device(device)
    cfg, ppo = cfg or ForgeConfig(), ppo or PPOConfig()
    scene = scene_record(scene_cfg)  # as config.json stores it
    state = None
    if resume and (last / "trainer.pt").is_file():
        net0, val0, saved_cfg, meta = load_forge(last, device)
        saved_scene = meta["train"].get("scene")  # runs from before the scene was recorded: not checked
        if saved_scene is not None and saved_scene != scene:
            diff = scene_differences(saved_scene, scene)
            raise ValueError(f"{last}: the run trained on another scene (it differs in "
                             f"{', '.join(diff) or 'its keys'}): resume with the scene it started on (--scene / "
                             "--set), or start over with another --out")
        saved_ppo = PPOConfig(**{k: tuple(v) if isinstance(v, list) else v for k, v in meta["train"]["ppo"].items()})
        checks = [("ForgeConfig", cfg, saved_cfg, ForgeConfig())]
        if extend:
            ppo = _extended(last, saved_ppo, ppo)
        else:  # an unset curriculum_iterations is the run's own (an extended run has one)
            own = saved_ppo.curriculum_iterations
            given = ppo if ppo.curriculum_iterations is not None else replace(ppo, curriculum_iterations=own)
            checks.append(("PPOConfig", given, saved_ppo, replace(PPOConfig(), curriculum_iterations=own)))
            ppo = saved_ppo
        for name, given, saved, default in checks:
            if given != saved and given != default:
                changed = [k for k in given.__dataclass_fields__ if getattr(given, k) != getattr(saved, k)]
                diff = [f"{k} {getattr(given, k)!r} (run: {getattr(saved, k)!r})" for k in changed]
                hint = " (more iterations: pass extend=True, recipes/train_rl.py --extend)" \
                    if name == "PPOConfig" and changed == ["iterations"] else ""
                raise ValueError(f"{last}: resuming with another {name} than the run's: {', '.join(diff)}{hint} "
                                 "(start over with another --out or --no-resume)")
        cfg = saved_cfg
        state = torch.load(last / "trainer.pt", map_location="cpu", weights_only=False)
    torch.manual_seed(ppo.seed)
    net, value, actor, critic = build_actor_critic(cfg, device)
    if state is not None:
        net.load_state_dict(net0.state_dict())
        value.load_state_dict(val0.state_dict())
    loss_fn = ClipPPOLoss(actor, critic, clip_epsilon=ppo.clip, entropy_coeff=ppo.entropy,
                          critic_coeff=ppo.critic_coeff, normalize_advantage=True, loss_critic_type="smooth_l1")
    gae = GAE(gamma=ppo.gamma, lmbda=ppo.lmbda, value_network=critic, average_gae=False)
    optim = torch.optim.Adam(list(net.parameters()) + list(value.parameters()), lr=ppo.lr)
    from sidiff.checkpoint import code_revision  # noqa: PLC0415

    it, rev0 = 0, code_revision()
    if state is not None:
        rev0 = meta["train"].get("code_revision_at_start", "unknown")
        optim.load_state_dict(state["optimizer"])
        it = int(state["iteration"])
        torch.set_rng_state(state["rng"])
        if device.type == "cuda" and state.get("cuda_rng") is not None:
            torch.cuda.set_rng_state(state["cuda_rng"], device)
    log_path = out / "train_log.jsonl"
    out.mkdir(parents=True, exist_ok=True)
    rows = _read_log(log_path, it)
    write_text_atomic(log_path, "".join(json.dumps(r) + "\n" for r in rows))
    frames = int(rows[-1]["frames"]) if rows else 0
    t0 = time.monotonic()
    bar = tqdm(total=ppo.iterations, initial=it, desc="ppo", unit="it", disable=not progress)
    collector = stream = None
    stage = -1
    bce = torch.nn.BCEWithLogitsLoss()
    fpb = ppo.num_envs * ppo.horizon
    mb_size = fpb // ppo.minibatches

    def save() -> None:
        st = {"optimizer": optim.state_dict(), "iteration": it, "rng": torch.get_rng_state(),
              "cuda_rng": torch.cuda.get_rng_state(device) if device.type == "cuda" else None}
        save_forge(last, net, value, cfg, train={"ppo": ppo.to_dict(), "iteration": it, "frames": frames,
                                                "stage": stage, "device": str(device),
                                                "code_revision_at_start": rev0, "scene": scene}, state=st)
        from sidiff.figures import plot_training_curve  # noqa: PLC0415

        plot_training_curve(_read_log(log_path, it), out / "training_curve.png", ppo.curriculum)

    try:
        while it < ppo.iterations:
            if ppo.stage(it) != stage:
                stage = ppo.stage(it)
                if collector is not None:
                    collector.shutdown()
                env = (env_factory or make_forge_env)(cfg, shape=ppo.shape, clearance=ppo.curriculum[stage],
                                                      num_envs=ppo.num_envs, device=device, seed=ppo.seed + 7919 * it,
                                                      **({"scene_cfg": scene_cfg} if scene_cfg is not None else {}))
                collector = Collector(env, actor, frames_per_batch=fpb, total_frames=-1,
                                      auto_register_policy_transforms=False)
                stream = iter(collector)
            batch = next(stream)  # (num_envs, horizon)
            nxt = batch["next"]
            done = nxt["done"].reshape(ppo.num_envs, -1)
            succ = nxt["success"].reshape(ppo.num_envs, -1) & done
            labels = success_labels(done, nxt["success"].reshape(ppo.num_envs, -1))
            with torch.no_grad():
                gae(batch)
            flat = batch.reshape(-1)
            flat.set("success_label", labels.reshape(-1))
            stats = {"loss_objective": 0.0, "loss_critic": 0.0, "loss_entropy": 0.0, "loss_success": 0.0}
            for _ in range(ppo.epochs):
                perm = torch.randperm(fpb, device=flat.device)
                for k in range(ppo.minibatches):
                    mb = flat[perm[k * mb_size:(k + 1) * mb_size]]
                    lv = loss_fn(mb)
                    loss = lv["loss_objective"] + lv["loss_critic"] + lv["loss_entropy"]
                    lab = mb["success_label"]
                    known = ~torch.isnan(lab)
                    ls = torch.zeros((), device=loss.device)
                    if bool(known.any()):
                        logit = net(mb[FORGE_OBS][known])[2].reshape(-1)
                        ls = bce(logit, lab[known])
                    loss = loss + ppo.success_coeff * ls
                    if not bool(torch.isfinite(loss)):
                        raise FloatingPointError(f"non-finite PPO loss at iteration {it}: the last good "
                                                 f"checkpoint is {last}")
                    optim.zero_grad()
                    loss.backward()
                    torch.nn.utils.clip_grad_norm_(list(net.parameters()) + list(value.parameters()),
                                                   ppo.max_grad_norm)
                    optim.step()
                    for key in ("loss_objective", "loss_critic", "loss_entropy"):
                        stats[key] += float(lv[key].detach()) / (ppo.epochs * ppo.minibatches)
                    stats["loss_success"] += float(ls.detach()) / (ppo.epochs * ppo.minibatches)
            collector.update_policy_weights_()
            frames += fpb
            n_done = int(done.sum())
            row = {"iteration": it, "stage": stage, "clearance": ppo.curriculum[stage], "frames": frames,
                   "reward": float(nxt["reward"].mean()), "episodes": n_done,
                   "success_rate": float(succ.sum()) / n_done if n_done else None,
                   "force_violation": float(nxt["force_violation"].float().mean()),
                   "wall_s": round(time.monotonic() - t0, 2), **stats}
            with log_path.open("a") as fh:
                fh.write(json.dumps(row) + "\n")
            it += 1
            bar.update(1)
            sr = row["success_rate"]
            bar.set_postfix(stage=stage, success="-" if sr is None else f"{sr:.2f}", reward=f"{row['reward']:.3f}")
            if it % ppo.save_every == 0 or it == ppo.iterations:
                save()
            if max_minutes is not None and time.monotonic() - t0 > 60 * max_minutes:
                save()
                break
    finally:
        bar.close()
        if collector is not None:
            collector.shutdown()
    return last
