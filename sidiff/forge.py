"""A FORGE-style force-guided RL baseline (paper Table I, after FORGE, arXiv 2408.04587): what the agent sees,
what it is rewarded for, how its actions become F_ff, its networks, its checkpoints and the deployed policy.

Training with TorchRL's PPO is :mod:`sidiff.rl`; docs/forge.md says where this follows FORGE and where it
differs. Frames (docs/frames.md): B is the robot base, E the end effector at the TCP; the peg tip's pose is
the env's privileged ``tip_pose`` (relative to the hole's top-surface centre, B).

Observation ``forge_obs`` (n, 26), scaled to order 1:

| slice | what | scale |
|---|---|---|
| 0:3 | peg tip position relative to the *estimated* hole, B | / 5 mm |
| 3:6 | E's rotation relative to the estimated hole orientation (rotation vector) | / 0.05 rad |
| 6:9, 9:12 | TCP linear and angular velocity, E | / 0.05 m/s, / 0.5 rad/s |
| 12:15, 15:18 | sensed f_ext, m_ext (the sensor model's estimate plus noise), E | / 10 N, / 1 N m |
| 18:24 | the previous action, in [-1, 1] | 1 |
| 24 | the force threshold F_th the policy is asked to respect | / 10 N |
| 25 | time since the trial's start over the cut-off | 1 |

The estimate of the fixed part's 6-D pose is the hole's pose with the trial's misalignment as its position
error (the robot believes the hole is under the peg's start: the same knowledge the protocol gives every
method), plus per-trial Gaussian noise in position and orientation.

Action (n, 6) in [-1, 1] (a TanhNormal policy): ``f = F_th a_xyz / max(1, |a_xyz|)`` [N] (the commanded
force never exceeds F_th in norm), ``m = torque_scale a_rxyz`` [N m], held for ``repeat`` 100 Hz ticks.
The z stiffness is 0 (the push is the policy's f_z alone, as the real 1kHz-BT expert ran), x-y and the
rotations keep the impedance of Eq. 2 (randomised per trial in training).
"""

from __future__ import annotations

import dataclasses
import json
import math
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDictBase
from torch import nn
from torchrl.data import Bounded, Unbounded
from torchrl.envs import Transform, TransformedEnv

from sidiff import layout as L
from sidiff.diffusion import RowGenerators

__all__ = ["ForgeConfig", "ForgeObserver", "ForgeTransform", "ForgeNet", "ValueNet", "ForgePolicy", "FORGE_OBS",
           "forge_estimate_seed",
           "FORGE_OBS_DIM", "make_forge_env", "save_forge", "load_forge", "is_forge_checkpoint",
           "FORMAT_VERSION"]

FORGE_OBS = "forge_obs"
FORGE_OBS_DIM = 26
FORMAT_VERSION = 1
_RAW = "forge_action"  # the policy's action in [-1, 1], kept beside the F_ff the base env receives


@dataclass(frozen=True)
class ForgeConfig:
    """The agent's interface and reward (docs/forge.md). Forces [N], torques [N m], lengths [m], angles [rad]."""

    repeat: int = 5                                    # 100 Hz ticks per action: a 20 Hz policy
    torque_scale: float = 0.5                          # |m_ff| per axis at action 1 [N m]
    force_threshold: tuple[float, float] = (5.0, 15.0)  # training F_th ~ U[lo, hi] per trial [N]
    eval_force_threshold: float = 10.0                 # F_th of the deployed policy [N]
    hole_position_noise: float = 5.0e-4                # std of the estimate's position error per axis [m]
    hole_rotation_noise: float = 8.7e-3                # std of its orientation error per axis [rad] (0.5 deg)
    force_noise: float = 0.5                           # std of the observed f_ext per tick [N] (m_ext: / 10)
    gain_scale: tuple[float, float] = (0.8, 1.2)       # training: K x-y and rotations scaled per trial
    keypoint_half_width: float = 0.01                  # coplanar corner keypoints at (+-h, +-h) in the tip plane
    keypoint_a: tuple[float, ...] = (100.0, 500.0)     # squashing scales [1/m]: coarse, fine
    keypoint_b: tuple[float, ...] = (2.0, 4.0)
    success_bonus: float = 5.0
    force_penalty: float = 1.0                         # per unit of relu(|f_ext| - F_th) / F_th
    action_penalty: float = 0.01                       # per mean squared action
    action_rate_penalty: float = 0.05                  # per mean squared action change
    hidden: tuple[int, ...] = (256, 128, 64)
    init_log_std: float = -0.5

    def __post_init__(self) -> None:
        def bad(name, val, why):
            raise ValueError(f"ForgeConfig.{name} must be {why}, got {val!r}")

        if isinstance(self.repeat, bool) or not isinstance(self.repeat, int) or self.repeat < 1:
            bad("repeat", self.repeat, "a positive int")
        for name in ("torque_scale", "eval_force_threshold"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v <= 0:
                bad(name, v, "a positive finite number")
        for name in ("hole_position_noise", "hole_rotation_noise", "force_noise", "success_bonus", "force_penalty",
                     "action_penalty", "action_rate_penalty", "keypoint_half_width"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v < 0:
                bad(name, v, "a non-negative finite number")
        for name in ("force_threshold", "gain_scale"):
            v = tuple(getattr(self, name))
            if len(v) != 2 or not all(math.isfinite(x) and x > 0 for x in v) or v[0] > v[1]:
                bad(name, v, "a (low, high) pair of positive numbers with low <= high")
        if len(self.keypoint_a) != len(self.keypoint_b) or not self.keypoint_a:
            bad("keypoint_a", self.keypoint_a, "as long as keypoint_b and not empty")
        if not self.hidden or any(isinstance(h, bool) or not isinstance(h, int) or h < 1 for h in self.hidden):
            bad("hidden", self.hidden, "a non-empty tuple of positive ints")

    def to_dict(self) -> dict[str, Any]:
        return {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(self).items()}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> ForgeConfig:
        tuples = {f.name for f in dataclasses.fields(cls) if "tuple" in str(f.type)}
        return cls(**{k: tuple(v) if k in tuples else v for k, v in d.items()})


def _rodrigues(rotvec: torch.Tensor) -> torch.Tensor:
    """Rotation matrices (n, 3, 3) of rotation vectors (n, 3)."""
    theta = rotvec.norm(dim=1, keepdim=True)
    k = rotvec / theta.clamp_min(1e-12)
    kx, ky, kz = k.unbind(1)
    z = torch.zeros_like(kx)
    km = torch.stack([z, -kz, ky, kz, z, -kx, -ky, kx, z], dim=1).reshape(-1, 3, 3)
    s, c = theta.sin()[..., None], theta.cos()[..., None]
    eye = torch.eye(3, dtype=rotvec.dtype, device=rotvec.device).expand_as(km)
    return eye + s * km + (1 - c) * (km @ km)


class ForgeObserver:
    """Per-world state of the agent's interface: the trial's force threshold, the error of its hole-pose
    estimate and the previous action; builds ``forge_obs`` and maps actions to F_ff.

    Args:
        cfg: the interface. num_envs, device: the env's. max_time: the trial cut-off [s].
        train: draw F_th per trial from ``cfg.force_threshold`` (else ``cfg.eval_force_threshold``).
        seed: seeds the noise generator (on ``device``).
        per_world: (CPU) one noise generator per world instead of one for the batch, so that a world's draws
            do not depend on the worlds beside it; :meth:`reset` restarts a world's for a numbered trial k from
            :func:`forge_estimate_seed` of ``(seed, k)``.
    """

    def __init__(self, cfg: ForgeConfig, num_envs: int, device: torch.device | str, max_time: float, *,
                 train: bool, seed: int = 0, per_world: bool = False) -> None:
        self.cfg, self.n, self.device = cfg, num_envs, torch.device(device)
        self.max_time, self.train, self.seed = float(max_time), train, int(seed)
        self.gen = torch.Generator(device=self.device).manual_seed(int(seed))
        if per_world and self.device.type != "cpu":
            raise ValueError(f"per-world noise generators run on the CPU, got {self.device}")
        self.row_gens = ([torch.Generator().manual_seed(forge_estimate_seed(seed, -1 - i)) for i in range(num_envs)]
                         if per_world else None)
        f32 = torch.float32
        self.force_threshold = torch.full((num_envs,), cfg.eval_force_threshold, dtype=f32, device=self.device)
        self.estimate_error = torch.zeros(num_envs, 6, dtype=f32, device=self.device)
        self.prev_action = torch.zeros(num_envs, L.ACT_DIM, dtype=f32, device=self.device)

    def _rand(self, *shape: int) -> torch.Tensor:
        return torch.rand(*shape, generator=self.gen, device=self.device)

    def _randn(self, *shape: int) -> torch.Tensor:
        return torch.randn(*shape, generator=self.gen, device=self.device)

    def reset(self, tip_pose: torch.Tensor, mask: torch.Tensor, trials: torch.Tensor | None = None) -> None:
        """New trials in the worlds of ``mask`` (n,) bool: the estimate error is the start misalignment (the
        tip's x-y at the start) plus noise; a fresh F_th in training; the previous action zero.

        ``trials`` (n,) int (with ``per_world``): each world's trial number (the env's ``trial`` key); a new
        trial numbered k >= 0 restarts its world's generator from :func:`forge_estimate_seed` of ``(seed, k)``
        before drawing its estimate noise."""
        n, cfg = self.n, self.cfg
        m = mask.reshape(n).to(self.device, torch.bool)
        err = torch.zeros(n, 6, device=self.device)
        err[:, :2] = tip_pose[:, :2].to(self.device, torch.float32)
        if self.row_gens is None:
            if trials is not None:
                raise ValueError("trials need an observer with per_world noise generators")
            noise = torch.cat([cfg.hole_position_noise * self._randn(n, 3),
                               cfg.hole_rotation_noise * self._randn(n, 3)], dim=1)
        else:
            scale = torch.tensor([cfg.hole_position_noise] * 3 + [cfg.hole_rotation_noise] * 3)
            ids = [-1] * n if trials is None else trials.reshape(n).tolist()
            noise = torch.zeros(n, 6)
            for i, (new, k) in enumerate(zip(m.tolist(), ids, strict=True)):
                if new:
                    if k >= 0:
                        self.row_gens[i].manual_seed(forge_estimate_seed(self.seed, int(k)))
                    noise[i] = scale * torch.randn(6, generator=self.row_gens[i])
        err[:, :3] += noise[:, :3]
        err[:, 3:] = noise[:, 3:]
        self.estimate_error = torch.where(m[:, None], err, self.estimate_error)
        if self.train:
            lo, hi = cfg.force_threshold
            fth = lo + (hi - lo) * self._rand(n)
            self.force_threshold = torch.where(m, fth, self.force_threshold)
        self.prev_action = torch.where(m[:, None], 0.0, self.prev_action)

    def observe(self, td: TensorDictBase) -> torch.Tensor:
        """``forge_obs`` (n, 26) from an env TensorDict (``tip_pose``, ``observation``, ``wrench_ext``, ``time``)."""
        f32 = torch.float32
        tip = td["tip_pose"].to(self.device, f32)
        obs36 = td[L.OBSERVATION].to(self.device, f32)
        wrench = td[L.WRENCH_EXT].to(self.device, f32)
        if self.row_gens is None:
            noise = self.cfg.force_noise * self._randn(self.n, 6)
        else:  # each world's force noise from its own generator
            noise = self.cfg.force_noise * RowGenerators(self.row_gens).randn((self.n, 6), 0)
        noise[:, 3:] /= 10.0
        rel = tip - self.estimate_error
        parts = [rel[:, :3] / 5e-3, rel[:, 3:] / 0.05,
                 obs36[:, L.obs_index("v_x"):L.obs_index("v_x") + 3] / 0.05,
                 obs36[:, L.obs_index("w_x"):L.obs_index("w_x") + 3] / 0.5,
                 (wrench[:, :3] + noise[:, :3]) / 10.0, wrench[:, 3:] + noise[:, 3:],
                 self.prev_action, self.force_threshold[:, None] / 10.0,
                 td[L.TIME].to(self.device, f32) / self.max_time]
        return torch.cat(parts, dim=1)

    def to_wrench(self, action: torch.Tensor) -> torch.Tensor:
        """F_ff (n, 6) [N, N m] of actions (n, 6) in [-1, 1]: the force's norm is at most F_th."""
        a = action.to(self.device, torch.float32).clamp(-1.0, 1.0)
        f = a[:, :3] / a[:, :3].norm(dim=1, keepdim=True).clamp_min(1.0) * self.force_threshold[:, None]
        return torch.cat([f, self.cfg.torque_scale * a[:, 3:]], dim=1)


class ForgeTransform(Transform):
    """The training interface on a :class:`~sidiff.env.PegInHoleEnv` (single stage, z stiffness 0):
    ``forge_obs``, the FORGE-style reward, the action map (the outer ``action`` is the policy's, in [-1, 1]),
    and per-trial dynamics randomisation (the x-y and rotational stiffness, damping kept critical).

    Reward per action (``reward``): keypoint term in [-1, 0] (the mean over squashing scales of
    ``(2 + b) / (exp(a d) + b + exp(-a d))``, minus 1, d the mean distance of the peg tip's four coplanar
    corner keypoints from their places at the insertion depth), ``+ success_bonus`` on success, ``-
    force_penalty * relu(|f_ext| - F_th) / F_th`` (the tick-mean sensed force), ``- action_penalty * mean(a^2)
    - action_rate_penalty * mean((a - a_prev)^2)``. Also writes ``force_violation`` (n, 1) bool.
    """

    def __init__(self, cfg: ForgeConfig, *, seed: int = 0) -> None:
        super().__init__(in_keys=[], out_keys=[FORGE_OBS])
        self.cfg, self.seed = cfg, seed
        self.observer: ForgeObserver | None = None
        self._gen: torch.Generator | None = None

    def _base(self):
        return self.parent.base_env

    def _observer(self) -> ForgeObserver:
        if self.observer is None:
            base = self._base()
            self.observer = ForgeObserver(self.cfg, base.num_envs, base.device, base.max_time, train=True,
                                          seed=self.seed)
            self._gen = torch.Generator(device=base.sim.device).manual_seed(self.seed + 1)
        return self.observer

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        obs = self._observer()
        base = self._base()
        n = base.num_envs
        if tensordict is not None and "_reset" in tensordict.keys():
            mask = tensordict["_reset"].reshape(n).to(base.device, torch.bool)
        else:
            mask = torch.ones(n, dtype=torch.bool, device=base.device)
        obs.reset(tensordict_reset["tip_pose"], mask)
        sim = base.sim
        lo, hi = self.cfg.gain_scale
        scale = lo + (hi - lo) * torch.rand(n, 1, generator=self._gen, device=sim.device, dtype=sim.dtype)
        k0, d0 = sim.nominal_gains
        k = k0 * scale
        k[:, 2] = 0.0
        d = d0 * scale.sqrt()
        sim.set_gains(stiffness=k, damping=d, mask=mask.to(sim.device))
        tensordict_reset.set(FORGE_OBS, obs.observe(tensordict_reset))
        tensordict_reset.set("force_violation", torch.zeros(n, 1, dtype=torch.bool, device=base.device))
        return tensordict_reset

    def _inv_call(self, tensordict: TensorDictBase) -> TensorDictBase:
        raw = tensordict["action"]
        tensordict.set(_RAW, raw)
        tensordict.set("action", self._observer().to_wrench(raw))
        return tensordict

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        obs, cfg, base = self._observer(), self.cfg, self._base()
        a = tensordict[_RAW].to(obs.device, torch.float32)
        tip = next_tensordict["tip_pose"].to(obs.device, torch.float32)
        d = keypoint_distance(tip, base.success_depth, cfg.keypoint_half_width)
        kp = torch.stack([(2 + b) / (torch.exp(a_ * d) + b + torch.exp(-a_ * d))
                          for a_, b in zip(cfg.keypoint_a, cfg.keypoint_b, strict=True)]).mean(0) - 1.0
        force = next_tensordict[L.WRENCH_EXT_MEAN][:, :3].to(obs.device, torch.float32).norm(dim=1)
        excess = torch.relu(force - obs.force_threshold) / obs.force_threshold
        succ = next_tensordict["terminated"].reshape(-1).to(obs.device, torch.float32)
        reward = (kp + cfg.success_bonus * succ - cfg.force_penalty * excess
                  - cfg.action_penalty * (a * a).mean(1)
                  - cfg.action_rate_penalty * ((a - obs.prev_action) ** 2).mean(1))
        obs.prev_action = a.clone()
        next_tensordict.set("reward", reward[:, None])
        next_tensordict.set("force_violation", (excess > 0)[:, None])
        next_tensordict.set(FORGE_OBS, obs.observe(next_tensordict))
        return next_tensordict

    def transform_observation_spec(self, observation_spec):
        n = self.parent.batch_size if self.parent is not None else observation_spec.shape
        observation_spec[FORGE_OBS] = Unbounded((*n, FORGE_OBS_DIM), dtype=torch.float32,
                                                device=observation_spec.device)
        observation_spec["force_violation"] = Bounded(0, 1, (*n, 1), dtype=torch.bool,
                                                      device=observation_spec.device)
        return observation_spec


def keypoint_distance(tip_pose: torch.Tensor, depth: float, half_width: float) -> torch.Tensor:
    """Mean distance (n,) [m] of the four coplanar corner keypoints ``(+-h, +-h, 0)`` of the peg tip (rotated
    with E) from their places in the hole at ``depth`` below its top surface (centred, unrotated)."""
    h = half_width
    c = torch.tensor([[h, h, 0.0], [h, -h, 0.0], [-h, h, 0.0], [-h, -h, 0.0]], dtype=tip_pose.dtype,
                     device=tip_pose.device)
    r = _rodrigues(tip_pose[:, 3:])
    kp = tip_pose[:, None, :3] + c[None] @ r.transpose(1, 2)
    target = torch.tensor([0.0, 0.0, -depth], dtype=tip_pose.dtype, device=tip_pose.device) + c
    return (kp - target[None]).norm(dim=2).mean(1)


def _mlp(dims: list[int]) -> nn.Sequential:
    layers: list[nn.Module] = []
    for i in range(len(dims) - 1):
        layers.append(nn.Linear(dims[i], dims[i + 1]))
        if i < len(dims) - 2:
            layers.append(nn.ELU())
    return nn.Sequential(*layers)


class ForgeNet(nn.Module):
    """The actor: ``forge_obs`` (..., 26) -> ``loc`` (..., 6), ``scale`` (..., 6) (state-independent, learned)
    and ``success_logit`` (..., 1), the predicted chance that the trial ends in success."""

    def __init__(self, cfg: ForgeConfig) -> None:
        super().__init__()
        self.body = _mlp([FORGE_OBS_DIM, *cfg.hidden])
        self.act = nn.ELU()
        self.loc = nn.Linear(cfg.hidden[-1], L.ACT_DIM)
        self.success = nn.Linear(cfg.hidden[-1], 1)
        self.log_std = nn.Parameter(torch.full((L.ACT_DIM,), float(cfg.init_log_std)))
        nn.init.zeros_(self.loc.bias)
        self.loc.weight.data.mul_(0.01)

    def forward(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        h = self.act(self.body(obs))
        scale = self.log_std.clamp(-5.0, 1.0).exp().expand(*obs.shape[:-1], L.ACT_DIM)
        return self.loc(h), scale, self.success(h)


class ValueNet(nn.Module):
    """The critic: ``forge_obs`` (..., 26) -> state value (..., 1)."""

    def __init__(self, cfg: ForgeConfig) -> None:
        super().__init__()
        self.net = _mlp([FORGE_OBS_DIM, *cfg.hidden, 1])

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.net(obs)


def make_forge_env(cfg: ForgeConfig, *, shape: str = "cuboid", clearance: float | None = None,
                   num_envs: int = 1, device: str | torch.device = "cpu", seed: int = 0,
                   **env_kwargs) -> TransformedEnv:
    """The training env: a single-stage :class:`~sidiff.env.PegInHoleEnv` with the feed-forward z axis and
    ``decimation = 10 * cfg.repeat`` (one env step per action), under :class:`ForgeTransform`."""
    from sidiff.config import load_task_config  # noqa: PLC0415
    from sidiff.env import PegInHoleEnv  # noqa: PLC0415

    task = dataclasses.replace(env_kwargs.pop("task", None) or load_task_config(), insertion_z="feedforward")
    base = PegInHoleEnv(shape, clearance=clearance, num_envs=num_envs, device=device, seed=seed,
                        schedule="single_stage", task=task, decimation=10 * cfg.repeat, **env_kwargs)
    return TransformedEnv(base, ForgeTransform(cfg, seed=seed))


class ForgePolicy:
    """The deployed agent for a :class:`~sidiff.env.PegInHoleEnv` at its own tick (the evaluation protocol):
    reads the env's keys, writes ``action`` (F_ff) and ``success_prob``. It acts on a new trial's first tick
    (``time`` 0: a fresh hole-pose estimate, the z stiffness set to 0 as in training), recomputes its action
    every ``cfg.repeat`` ticks (the mean of the policy, deterministic) and holds it in between.

    ``stop_threshold``: FORGE's early termination: once the predicted success probability passes it, the agent
    stops (F_ff = 0 for the rest of the trial); ``None`` (default) never stops.

    ``per_trial`` (CPU): each world draws its noise (the hole-pose estimate's, the sensed wrench's) from its own
    generator, restarted for a new trial numbered k (the env's ``trial`` key, k >= 0) from
    :func:`forge_estimate_seed` of ``(seed, k)``, so that trial k is the same at any number of worlds;
    otherwise (and on CUDA) the noise is one stream for the batch, seeded with ``seed``.
    """

    def __init__(self, net: ForgeNet, cfg: ForgeConfig, env, *, seed: int = 0,
                 stop_threshold: float | None = None, per_trial: bool = False) -> None:
        self.net, self.cfg, self.env = net.eval(), cfg, env
        n, dev = env.num_envs, env.device
        self.per_trial = per_trial
        self.observer = ForgeObserver(cfg, n, dev, env.max_time, train=False, seed=seed, per_world=per_trial)
        self.stop_threshold = stop_threshold
        self._held = torch.zeros(n, L.ACT_DIM, device=dev)
        self._ticks = torch.zeros(n, dtype=torch.long, device=dev)
        self._stopped = torch.zeros(n, dtype=torch.bool, device=dev)
        self.ticks_per_action = max(1, round(cfg.repeat * 10 / env.decimation))

    @torch.no_grad()
    def __call__(self, td: TensorDictBase) -> TensorDictBase:
        new = (td[L.TIME].reshape(-1) < 1e-9).to(self._ticks.device)
        trials = td[L.TRIAL] if self.per_trial and L.TRIAL in td.keys() else None
        self.observer.reset(td["tip_pose"], new, trials)
        self.env.zero_z_stiffness(new.to(self.env.sim.device))
        self._ticks = torch.where(new, 0, self._ticks)
        self._stopped &= ~new
        act = self._ticks % self.ticks_per_action == 0
        loc, _, logit = self.net(self.observer.observe(td))
        a = torch.where(act[:, None], torch.tanh(loc), self._held)
        self._held = a
        self.observer.prev_action = torch.where(act[:, None], a, self.observer.prev_action)
        prob = torch.sigmoid(logit)
        if self.stop_threshold is not None:
            self._stopped |= act & (prob.reshape(-1) > self.stop_threshold)
        wrench = torch.where(self._stopped[:, None], 0.0, self.observer.to_wrench(a))
        self._ticks += 1
        td.set("action", wrench.to(td.device))
        td.set("success_prob", prob.to(td.device))
        return td


def forge_estimate_seed(seed: int, trial: int) -> int:
    """The seed of trial ``trial``'s hole-pose estimate noise under ``seed`` (:class:`ForgePolicy` with
    ``per_trial``): a 64-bit mix of the pair, apart from the trial's other seeds."""
    from sidiff.placement import mix_seed  # noqa: PLC0415

    return mix_seed(int(seed) * 2_000_003 + int(trial) + 0x3C6EF372FE94F82B)


# -- checkpoints ----------------------------------------------------------------------------------------
def is_forge_checkpoint(path: str | Path) -> bool:
    """Whether ``path`` is a checkpoint folder written by :func:`save_forge`."""
    cfg = Path(path) / "config.json"
    if not cfg.is_file() or not (Path(path) / "model.safetensors").is_file():
        return False
    try:
        return json.loads(cfg.read_text()).get("kind") == "forge"
    except (json.JSONDecodeError, AttributeError):
        return False


def save_forge(path: str | Path, actor: ForgeNet, critic: ValueNet, cfg: ForgeConfig, *,
               train: dict[str, Any] | None = None, state: dict[str, Any] | None = None) -> Path:
    """Write the checkpoint folder ``path``: ``model.safetensors`` (``actor.*``, ``critic.*``), ``config.json``
    (``kind: forge``, format version, the interface, training record, sha256) and ``trainer.pt`` (``state``)."""
    from sidiff.checkpoint import code_revision, write_checkpoint  # noqa: PLC0415

    tensors = {f"actor.{k}": v for k, v in actor.state_dict().items()}
    tensors.update({f"critic.{k}": v for k, v in critic.state_dict().items()})
    meta = {"format_version": FORMAT_VERSION, "kind": "forge", "forge": cfg.to_dict(), "train": train or {},
            "provenance": {"code_revision": code_revision()}}
    return write_checkpoint(path, tensors, meta, state)


def load_forge(path: str | Path, device: str | torch.device = "cpu") -> tuple[ForgeNet, ValueNet, ForgeConfig, dict]:
    """Load a FORGE checkpoint folder strictly (format version, kind, checksum, weights):
    ``(actor, critic, cfg, meta)``."""
    from safetensors.torch import load_file  # noqa: PLC0415

    from sidiff.checkpoint import CheckpointError, read_meta, verify_weights  # noqa: PLC0415

    path = Path(path)
    meta = read_meta(path, FORMAT_VERSION, kind="FORGE checkpoint")
    if meta.get("kind") != "forge":
        raise CheckpointError(f"{path}: not a FORGE checkpoint (kind {meta.get('kind')!r})")
    weights = verify_weights(path, meta, required=True)
    try:
        cfg = ForgeConfig.from_dict(meta["forge"])
    except (KeyError, TypeError, ValueError) as exc:
        raise CheckpointError(f"{path / 'config.json'}: bad 'forge' config ({exc})") from exc
    tensors = load_file(str(weights))
    actor, critic = ForgeNet(cfg), ValueNet(cfg)
    try:
        actor.load_state_dict({k[6:]: v for k, v in tensors.items() if k.startswith("actor.")}, strict=True)
        critic.load_state_dict({k[7:]: v for k, v in tensors.items() if k.startswith("critic.")}, strict=True)
    except RuntimeError as exc:
        raise CheckpointError(f"{path}: weights do not match the config: {exc}") from exc
    return actor.to(device), critic.to(device), cfg, meta
