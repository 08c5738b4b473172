"""Mode-conditioned force-domain DDPM (paper Sec. III-B).

The action a = F_ff (6,) [N, N m] in E is denoised from Gaussian noise in 50 DDPM steps (linear
betas 1e-4..0.02, epsilon prediction) conditioned on the 36-D observation and the mode token
(0 = search, 1 = insertion). The noise estimator follows TacDiffusion's family: the current and the
previous 18-D frames, the noisy action and the diffusion step are embedded apart (width 128) and
combined by an FC network (hidden 512) or a small transformer; the learnable mode embedding
E in R^{2x128} (Eq. 9) is a token prepended to these robot-state tokens (CLS-style).

Why not ``torchrl.modules.DiffusionActor``: it takes one input key, samples with a raw integer
timestep and has no place for a mode token or for normalisation statistics; this module keeps
TorchRL's interface (a ``TensorDictModule`` with in_keys ``observation``, ``mode`` and out_key
``action``) and owns the schedule so the conditioning path runs once per chain, not 50 times.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import torch
from torch import nn

from sidiff.layout import ACT_DIM, FRAME_DIM, NUM_MODES, OBS_DIM

__all__ = ["RowGenerators", "PerTrialSampling", "trial_sampling_seed", "SAMPLERS", "DiffusionConfig",
           "DDPMSchedule", "NoiseEstimator", "ForceDiffusionPolicy", "check_sampling", "make_actor"]


class RowGenerators:
    """One ``torch.Generator`` per batch row, as a sampler's ``generator``: row i's noise comes from
    ``generators[i]`` alone, so that a row's draws do not depend on the rows beside it (the per-trial
    sampling of :class:`PerTrialSampling`). CPU only."""

    def __init__(self, generators: list[torch.Generator]) -> None:
        self.generators = generators

    def randn(self, shape: tuple[int, ...], batch_dim: int) -> torch.Tensor:
        """Standard-normal float32 ``shape`` whose slices along ``batch_dim`` come from the rows' generators."""
        shape = tuple(shape)
        if shape[batch_dim] != len(self.generators):
            raise ValueError(f"RowGenerators: {len(self.generators)} generators for a batch of {shape[batch_dim]}")
        row = shape[:batch_dim] + shape[batch_dim + 1:]
        return torch.stack([torch.randn(row, generator=g) for g in self.generators], dim=batch_dim)


def _randn(shape: tuple[int, ...], device: torch.device, generator, batch_dim: int = 0) -> torch.Tensor:
    """``torch.randn(shape)`` from ``generator``: a ``torch.Generator``, None (torch's RNG) or
    :class:`RowGenerators` (one per row along ``batch_dim``)."""
    if isinstance(generator, RowGenerators):
        return generator.randn(shape, batch_dim).to(device)
    return torch.randn(shape, device=device, generator=generator)



@dataclass(frozen=True)
class DiffusionConfig:
    """Schema of the policy (saved in every checkpoint).

    Attributes:
        arch: ``"fc"`` or ``"transformer"`` noise estimator.
        embed_dim: token width (128). hidden_dim: FC hidden width / transformer FF width (512).
        steps: DDPM steps N (50). beta_start, beta_end: linear schedule (1e-4, 0.02).
        use_mode: prepend the learnable mode token; False is the "no mode embedding" ablation and
            the TacDiffusion single-mode baseline.
        num_modes: size of the mode dictionary D (2).
        layers, heads: transformer depth and heads.
        objective: ``"ddpm"`` (the paper's noise estimator, sampled by the DDPM or DDIM chain) or
            ``"consistency"`` (a student distilled from a DDPM policy by :mod:`sidiff.distill`: the same
            network read as a consistency function, sampled in 1-4 steps by the ``"consistency"`` sampler).
        normalization: ``"global"`` (one mean / std of the observation and of the action over all
            samples, the default) or ``"per_mode"`` (the action's mean / std fitted per mode, so that the
            search's large lateral forces and the insertion's small wiggle each fill the unit range; the
            observation keeps global statistics, since the history frame after a mode switch still holds
            the other mode's values; needs ``use_mode``).
        sample_levels: a distilled policy's own consistency-sampler levels (DDPM step indices, strictly
            decreasing from ``steps - 1``, e.g. ``(49, 6)``), used when it is sampled without ``steps`` or
            ``levels``; ``None``: evenly spaced levels of a 2-step sampler, ``(49, 24)``
            (:meth:`ForceDiffusionPolicy.consistency_steps`). Needs ``objective = "consistency"``.
        dither: the policy's own dither [N], used when it is run without one (:func:`make_actor`): the std
            of white noise added to the sampled F_ff's f_x and f_y at every tick (docs/policy.md, "Dither");
            0 (the default, and that of the checkpoints written before the field): none. An execution
            setting like ``sample_levels``, chosen by evaluation (``recipes/tune_levels.py --dither``).
    """

    arch: str = "fc"
    embed_dim: int = 128
    hidden_dim: int = 512
    steps: int = 50
    beta_start: float = 1.0e-4
    beta_end: float = 0.02
    use_mode: bool = True
    num_modes: int = NUM_MODES
    layers: int = 2
    heads: int = 4
    normalization: str = "global"
    objective: str = "ddpm"
    sample_levels: tuple[int, ...] | None = None
    dither: float = 0.0

    def __post_init__(self) -> None:
        if self.arch not in ("fc", "transformer"):
            raise ValueError(f"arch must be 'fc' or 'transformer', got {self.arch!r}")
        for key in ("embed_dim", "hidden_dim", "steps", "num_modes", "layers", "heads"):
            v = getattr(self, key)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ValueError(f"{key} must be >= 1, got {v!r}")
        if not 0.0 < self.beta_start < self.beta_end < 1.0:
            raise ValueError(f"need 0 < beta_start < beta_end < 1, got {self.beta_start}, {self.beta_end}")
        if self.embed_dim % self.heads:
            raise ValueError(f"embed_dim {self.embed_dim} must be divisible by heads {self.heads}")
        if self.normalization not in ("global", "per_mode"):
            raise ValueError(f"normalization must be 'global' or 'per_mode', got {self.normalization!r}")
        if self.objective not in ("ddpm", "consistency"):
            raise ValueError(f"objective must be 'ddpm' or 'consistency', got {self.objective!r}")
        if self.normalization == "per_mode" and not self.use_mode:
            raise ValueError("normalization='per_mode' needs use_mode=True (the mode picks the statistics)")
        if self.sample_levels is not None:
            if self.objective != "consistency":
                raise ValueError(f"sample_levels={self.sample_levels!r} needs objective 'consistency', "
                                 f"got {self.objective!r}")
            object.__setattr__(self, "sample_levels", check_levels(self.sample_levels, self.steps, "sample_levels"))
        object.__setattr__(self, "dither", check_dither(self.dither))

    def to_dict(self) -> dict:
        d = asdict(self)
        if d["sample_levels"] is None:  # absent, as in the checkpoints written before the field
            del d["sample_levels"]
        else:
            d["sample_levels"] = list(d["sample_levels"])
        if d["dither"] == 0.0:  # absent, as in the checkpoints written before the field
            del d["dither"]
        return d


def check_levels(levels, n: int | None, name: str = "levels") -> tuple[int, ...]:
    """The consistency sampler's ``levels`` as a tuple, checked: DDPM step indices, strictly decreasing to
    a level >= 0, starting at ``n - 1`` for an ``n``-step schedule (the sampler starts from a_N ~ N(0, I),
    read at the top level; not checked while ``n`` is None). Raises ``ValueError`` naming the bad value."""
    try:
        out = tuple(levels)
    except TypeError:
        raise ValueError(f"{name} must be a sequence of ints, got {levels!r}") from None
    if not out or any(isinstance(k, bool) or not isinstance(k, int) for k in out):
        raise ValueError(f"{name} must be a non-empty sequence of ints, got {levels!r}")
    if n is not None and out[0] != n - 1:
        raise ValueError(f"{name} must start at the top level {n - 1} of the {n}-step schedule (the sampler "
                         f"starts from pure noise), got {list(out)}")
    if any(b >= a for a, b in zip(out, out[1:], strict=False)) or out[-1] < 0:
        raise ValueError(f"{name} must decrease strictly to a level >= 0, got {list(out)}")
    return out


def consistency_levels(cfg: DiffusionConfig, steps: int | None = None, levels=None) -> list[int]:
    """The levels a consistency sampler of a policy with config ``cfg`` runs: ``levels`` if given (as
    :func:`check_sampling` has checked them), else ``steps`` evenly spaced ones, else the policy's own
    (``cfg.sample_levels``, or 2 evenly spaced)."""
    if levels is not None:
        return list(levels)
    if steps is None and cfg.sample_levels is not None:
        return list(cfg.sample_levels)
    return ForceDiffusionPolicy.consistency_steps(steps or 2, cfg.steps)


SAMPLERS = ("ddpm", "ddim", "consistency")
DDIM_STEPS = 10  #: the ddim sampler's steps when none are given


def check_sampling(sampler: str | None, steps: int | None, eta: float, objective: str | None = None,
                   levels=None, n: int | None = None) -> str | None:
    """Raise ``ValueError`` naming a bad sampler setting (those of :meth:`ForceDiffusionPolicy.sample`);
    with ``objective`` (the policy's) also a sampler that does not fit the policy, and with ``n`` (its DDPM
    steps) consistency ``levels`` outside its schedule. Returns the sampler that runs: ``sampler``, or for
    ``None`` the policy's own (``None`` while ``objective`` is not given)."""
    if sampler is not None and sampler not in SAMPLERS:
        raise ValueError(f"sampler must be one of {SAMPLERS} (or None: the policy's own), got {sampler!r}")
    if objective == "consistency" and sampler not in (None, "consistency"):
        raise ValueError(f"a distilled consistency policy samples with sampler 'consistency', not {sampler!r}")
    if objective == "ddpm" and sampler == "consistency":
        raise ValueError("sampler 'consistency' needs a distilled policy (objective 'consistency', sidiff.distill); "
                         "this one is a DDPM")
    if sampler == "consistency" and eta != 0.0:
        raise ValueError(f"eta applies to the ddim sampler, got eta={eta!r} with 'consistency'")
    own = sampler or ("consistency" if objective == "consistency" else "ddpm" if objective else None)
    if own == "ddpm" and (steps is not None or eta != 0.0):
        raise ValueError(f"the ddpm sampler runs the full chain: steps={steps!r} and eta={eta!r} apply to 'ddim' "
                         "(steps also to 'consistency')")
    if steps is not None and (isinstance(steps, bool) or not isinstance(steps, int) or steps < 1):
        raise ValueError(f"steps must be a positive int, got {steps!r}")
    if not 0.0 <= eta <= 1.0:
        raise ValueError(f"eta must lie in [0, 1], got {eta!r}")
    if levels is not None:
        if own not in (None, "consistency"):
            raise ValueError(f"levels={levels!r} apply to the consistency sampler, got sampler {own!r}")
        if steps is not None:
            raise ValueError(f"give steps or levels, not both (steps={steps!r}, levels={levels!r})")
        check_levels(levels, n)
    return own


class DDPMSchedule(nn.Module):
    """Linear-beta DDPM schedule (buffers, so it moves with the model)."""

    def __init__(self, steps: int, beta_start: float, beta_end: float) -> None:
        super().__init__()
        betas = torch.linspace(beta_start, beta_end, steps, dtype=torch.float64)
        alphas = 1.0 - betas
        abar = torch.cumprod(alphas, 0)
        self.steps = steps
        for name, val in {"betas": betas, "alphas": alphas, "alpha_bar": abar,
                          "sqrt_abar": abar.sqrt(), "sqrt_1m_abar": (1 - abar).sqrt(),
                          "coef_eps": betas / (1 - abar).sqrt(), "inv_sqrt_alpha": alphas.rsqrt(),
                          "sigma": betas.sqrt()}.items():
            self.register_buffer(name, val.float(), persistent=False)
        # sigma with no noise at the last step (k = 0), for the FC sampler's per-chain noise term
        sigma_step = betas.sqrt()
        sigma_step[0] = 0.0
        self.register_buffer("sigma_step", sigma_step.float(), persistent=False)
        # Host copies for the sampling loop (no device sync per step, CUDA-graph capturable).
        self.host = {k: v.tolist() for k, v in {"inv_sqrt_alpha": alphas.rsqrt(), "coef_eps": betas / (1 - abar).sqrt(),
                                                "sigma": betas.sqrt(), "sqrt_abar": abar.sqrt(),
                                                "sqrt_1m_abar": (1 - abar).sqrt(), "alpha_bar": abar}.items()}

    def add_noise(self, a0: torch.Tensor, t: torch.Tensor, eps: torch.Tensor) -> torch.Tensor:
        """q(a_t | a_0): sqrt(abar_t) a_0 + sqrt(1 - abar_t) eps, t (B,) int in [0, steps)."""
        return self.sqrt_abar[t, None] * a0 + self.sqrt_1m_abar[t, None] * eps


def _sinusoidal(t: torch.Tensor, dim: int) -> torch.Tensor:
    half = dim // 2
    freqs = torch.exp(-math.log(10000.0) * torch.arange(half, device=t.device, dtype=torch.float32) / half)
    arg = t.float()[:, None] * freqs[None]
    return torch.cat([arg.sin(), arg.cos()], dim=1)


class NoiseEstimator(nn.Module):
    """epsilon_hat(e_m, o, a_t, t) of Eq. 7, split into a condition part (computed once per chain)
    and a per-step part."""

    def __init__(self, cfg: DiffusionConfig) -> None:
        super().__init__()
        d = cfg.embed_dim
        self.cfg = cfg
        self.embed_cur = nn.Linear(FRAME_DIM, d)
        self.embed_prev = nn.Linear(FRAME_DIM, d)
        self.embed_act = nn.Linear(ACT_DIM, d)
        self.embed_time = nn.Sequential(nn.Linear(d, d), nn.Mish(), nn.Linear(d, d))
        self.mode_embedding = nn.Embedding(cfg.num_modes, d) if cfg.use_mode else None
        n_cond = 3 if cfg.use_mode else 2
        if cfg.arch == "fc":
            # First FC layer over the concatenated tokens [e_m, e_cur, e_prev, e_t, e_a], written as
            # one block per token so that the condition blocks are evaluated once per chain.
            self.cond_proj = nn.Linear(n_cond * d, cfg.hidden_dim)
            self.step_proj = nn.Linear(2 * d, cfg.hidden_dim, bias=False)
            self.trunk = nn.Sequential(nn.Mish(), nn.Linear(cfg.hidden_dim, cfg.hidden_dim), nn.Mish(),
                                       nn.Linear(cfg.hidden_dim, cfg.hidden_dim), nn.Mish(),
                                       nn.Linear(cfg.hidden_dim, ACT_DIM))
        else:
            layer = nn.TransformerEncoderLayer(d, cfg.heads, cfg.hidden_dim, dropout=0.0, batch_first=True,
                                               activation="gelu", norm_first=True)
            self.encoder = nn.TransformerEncoder(layer, cfg.layers, enable_nested_tensor=False)
            self.pos = nn.Parameter(torch.zeros(n_cond + 2, d))
            self.head = nn.Sequential(nn.LayerNorm(d), nn.Linear(d, ACT_DIM))
        self.register_buffer("time_table", _sinusoidal(torch.arange(cfg.steps), d), persistent=False)

    def condition(self, obs: torch.Tensor, mode: torch.Tensor | None) -> torch.Tensor:
        """Condition tokens (B, n_cond, d) from normalised obs (B, 36) and mode (B,) int64."""
        toks = [self.embed_cur(obs[:, :FRAME_DIM]), self.embed_prev(obs[:, FRAME_DIM:])]
        if self.mode_embedding is not None:
            toks.insert(0, self.mode_embedding(mode))
        return torch.stack(toks, dim=1)

    def prepare(self, cond: torch.Tensor) -> torch.Tensor:
        """Per-chain constant part: FC -> first-layer contribution (B, hidden); transformer -> tokens."""
        if self.cfg.arch == "fc":
            return self.cond_proj(cond.flatten(1))
        return cond

    def step(self, prepared: torch.Tensor, a_t: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        """eps_hat (B, 6) for noisy action a_t (B, 6) at steps t (B,) int64."""
        e_t = self.embed_time(self.time_table[t])
        e_a = self.embed_act(a_t)
        if self.cfg.arch == "fc":
            return self.trunk(prepared + self.step_proj(torch.cat([e_t, e_a], dim=1)))
        toks = torch.cat([prepared, e_t[:, None], e_a[:, None]], dim=1) + self.pos
        return self.head(self.encoder(toks)[:, -1])

    def forward(self, obs: torch.Tensor, mode: torch.Tensor | None, a_t: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        return self.step(self.prepare(self.condition(obs, mode)), a_t, t)

    def fused_step_tables(self) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """FC only, for inference: the per-step first-layer terms folded into tables. The time path
        (sinusoid -> MLP -> projection) depends on t alone, and the action embedding is linear, so
        step_proj([e_t, e_a]) = T[t] + W a + c exactly. Returns T (steps, hidden), W (hidden, 6), c."""
        d = self.cfg.embed_dim
        w_t, w_a = self.step_proj.weight[:, :d], self.step_proj.weight[:, d:]
        table = self.embed_time(self.time_table) @ w_t.T
        return table, w_a @ self.embed_act.weight, w_a @ self.embed_act.bias


def _fc_hidden(first: torch.Tensor, a_k: torch.Tensor, w_act: torch.Tensor, layers) -> torch.Tensor:
    """The folded FC trunk's last hidden layer (B, hidden) from the first layer's constant part ``first``
    (B, hidden) and a_k (B, 6); ``w_act`` and ``layers`` from ``ForceDiffusionPolicy._fused_fc``. addmm on
    (in, out)-contiguous weights: at batch 1 on the CPU about 1.7x faster than nn.Linear's transposed view
    (docs/benchmarks.md)."""
    mish = torch.nn.functional.mish
    (w1, b1), (w2, b2), _ = layers
    h = mish(torch.addmm(first, a_k, w_act), inplace=True)
    h = mish(torch.addmm(b1, h, w1), inplace=True)
    return mish(torch.addmm(b2, h, w2), inplace=True)


def _fc_ddpm_chain(sch: DDPMSchedule, prepared: torch.Tensor, a: torch.Tensor, z: torch.Tensor,
                   table: torch.Tensor, w_act: torch.Tensor, layers, *, pre_sum: bool) -> torch.Tensor:
    """The folded FC net's DDPM chain (Eq. 8) from a_N (B, 6) with the step noise z (steps, B, 6), all
    normalised; ``prepared`` (B, hidden) includes the action embedding's bias. Eight ops per step. Per
    chain: the noise term Z[k] = sigma_k z_k - c_k b3, with c_k = coef_k / sqrt(alpha_k), and with
    ``pre_sum`` (small batches) P[k] = prepared + T[k] for all k. Per step, a <- (a - coef_k eps) /
    sqrt(alpha_k) + sigma_k z_k with eps = h W3 + b3 is one add and one addmm:
    a <- addmm(Z[k] + a / sqrt(alpha_k), h, W3, alpha=-c_k). Shared by ``ForceDiffusionPolicy.sample``
    and :func:`compile_ddpm`."""
    inv_sqrt_alpha, coef = sch.host["inv_sqrt_alpha"], sch.host["coef_eps"]
    w3, b3 = layers[2]
    noise = sch.sigma_step[:, None, None] * z - (sch.coef_eps * sch.inv_sqrt_alpha)[:, None, None] * b3
    pre = prepared[None] + table[:, None] if pre_sum else None  # (steps, B, hidden)
    for k in range(len(inv_sqrt_alpha) - 1, -1, -1):
        h = _fc_hidden(pre[k] if pre is not None else prepared + table[k], a, w_act, layers)
        a = torch.addmm(torch.add(noise[k], a, alpha=inv_sqrt_alpha[k]), h, w3, alpha=-coef[k] * inv_sqrt_alpha[k])
    return a


class ForceDiffusionPolicy(nn.Module):
    """DDPM over F_ff with observation/action normalisation.

    Inputs: observation (B, 36) in the order of :mod:`sidiff.layout`, mode (B,) or (B, 1) int64.
    Output: F_ff (B, 6) [N, N m].
    """

    def __init__(self, cfg: DiffusionConfig | None = None) -> None:
        super().__init__()
        self.cfg = cfg or DiffusionConfig()
        self.net = NoiseEstimator(self.cfg)
        self.schedule = DDPMSchedule(self.cfg.steps, self.cfg.beta_start, self.cfg.beta_end)
        # observation (36,); action (6,) with global statistics, (num_modes, 6) per mode
        lead = (self.cfg.num_modes,) if self.cfg.normalization == "per_mode" else ()
        for name, shape in (("obs", (OBS_DIM,)), ("act", (*lead, ACT_DIM))):
            self.register_buffer(f"{name}_mean", torch.zeros(shape))
            self.register_buffer(f"{name}_std", torch.ones(shape))
        # the demonstrated action range per mode (num_modes, 6) [N, N m]: sampled actions are clipped to it
        # (set_normalization fits it; infinite, no clip, until then and in checkpoints written before it)
        self.register_buffer("act_lo", torch.full((self.cfg.num_modes, ACT_DIM), -math.inf))
        self.register_buffer("act_hi", torch.full((self.cfg.num_modes, ACT_DIM), math.inf))

    def set_normalization(self, obs: torch.Tensor, act: torch.Tensor, mode: torch.Tensor | None = None) -> None:
        """Fit mean/std of observations (N, 36) and actions (N, 6) from data; with per-mode action
        statistics also from the samples' modes (N,) int64 (a mode without samples gets the global ones).
        A column that is constant within a mode (std clamped to 1e-6) is then reproduced exactly. Also fits
        the action range that sampled actions are clipped to: per mode when ``mode`` is given (a mode
        without samples gets the global range), else the global range for every mode."""
        obs, act = obs.float(), act.float()
        self.obs_mean.copy_(obs.mean(0))
        self.obs_std.copy_(obs.std(0).clamp_min(1e-6))
        modes = None if mode is None else mode.reshape(-1).to(act.device)
        for m in range(self.cfg.num_modes):
            xm = act[modes == m] if modes is not None and bool((modes == m).any()) else act
            self.act_lo[m].copy_(xm.min(0).values)
            self.act_hi[m].copy_(xm.max(0).values)
        if self.cfg.normalization == "global":
            self.act_mean.copy_(act.mean(0))
            self.act_std.copy_(act.std(0).clamp_min(1e-6))
            return
        if mode is None:
            raise ValueError("normalization='per_mode' needs the samples' modes: set_normalization(obs, act, mode)")
        mode = mode.reshape(-1).to(act.device)
        for m in range(self.cfg.num_modes):
            sel = mode == m
            xm = act[sel] if int(sel.sum()) > 1 else act
            self.act_mean[m].copy_(xm.mean(0))
            self.act_std[m].copy_(xm.std(0).clamp_min(1e-6))

    def to_action(self, a: torch.Tensor, mode: torch.Tensor | None, clip: bool = True) -> torch.Tensor:
        """F_ff (B, 6) [N, N m] from a normalised sample ``a`` (B, 6): un-standardised and, with ``clip``,
        clipped to the demonstrated range of each row's mode (``act_lo``, ``act_hi``; no-op where they are
        infinite). A sampler's rare outlier then cannot command a force no demonstration did."""
        act_mean, act_std = self._act_stats(mode)
        out = a * act_std + act_mean
        if not clip:
            return out
        idx = torch.zeros(a.shape[0], dtype=torch.long, device=a.device) if mode is None else \
            mode.reshape(-1).clamp(0, self.cfg.num_modes - 1)
        return torch.minimum(torch.maximum(out, self.act_lo[idx]), self.act_hi[idx])

    def _act_stats(self, mode: torch.Tensor | None) -> tuple[torch.Tensor, torch.Tensor]:
        """The action's mean and std: (6,) global, or (B, 6) by each row's mode."""
        if self.cfg.normalization == "per_mode":
            idx = mode.clamp(0, self.cfg.num_modes - 1)
            return self.act_mean[idx], self.act_std[idx]
        return self.act_mean, self.act_std

    def _inputs(self, obs: torch.Tensor, mode: torch.Tensor | None, validate: bool = True):
        if obs.dim() != 2 or obs.shape[-1] != OBS_DIM:
            raise ValueError(f"observation must have shape (B, {OBS_DIM}), got {tuple(obs.shape)}")
        obs_n = (obs.float() - self.obs_mean) / self.obs_std
        if not self.cfg.use_mode:
            return obs_n, None
        if mode is None:
            raise ValueError("this policy is mode-conditioned: pass mode (B,) int64")
        mode = mode.reshape(-1).long()
        if mode.numel() != obs.shape[0]:
            raise ValueError(f"mode must have {obs.shape[0]} entries, got {mode.numel()}")
        bad = (mode < 0) | (mode >= self.cfg.num_modes)
        if validate and bool(bad.any()):
            bad_vals = mode[bad].unique().tolist()
            raise ValueError(f"mode must lie in [0, {self.cfg.num_modes}), got bad values {bad_vals}")
        return obs_n, mode

    def loss(self, obs: torch.Tensor, mode: torch.Tensor | None, action: torch.Tensor,
             generator: torch.Generator | None = None) -> torch.Tensor:
        """Eq. 6: E || eps_hat(e_m, o, a_t, t) - eps ||^2 over a batch."""
        obs_n, mode = self._inputs(obs, mode)
        act_mean, act_std = self._act_stats(mode)
        a0 = (action.float() - act_mean) / act_std
        b = a0.shape[0]
        t = torch.randint(0, self.cfg.steps, (b,), device=a0.device, generator=generator)
        eps = torch.randn(a0.shape, device=a0.device, generator=generator)
        eps_hat = self.net(obs_n, mode, self.schedule.add_noise(a0, t, eps), t)
        return torch.mean((eps_hat - eps) ** 2)

    def a0_estimate(self, obs_n: torch.Tensor, mode: torch.Tensor | None, a_k: torch.Tensor,
                    k: torch.Tensor) -> torch.Tensor:
        """The network's a_0 estimate (B, 6), normalised: (a_k - sqrt(1 - abar_k) eps(a_k, k)) / sqrt(abar_k)
        from normalised observations (B, 36), modes (B,), a_k (B, 6) at levels k (B,) int64. For a distilled
        policy this is its consistency function f (:mod:`sidiff.distill`)."""
        sch = self.schedule
        return (a_k - sch.sqrt_1m_abar[k, None] * self.net(obs_n, mode, a_k, k)) / sch.sqrt_abar[k, None]

    @staticmethod
    def consistency_steps(steps: int, n: int) -> list[int]:
        """The evenly spaced noise levels (DDPM step indices, decreasing from ``n - 1``) of a ``steps``-step
        consistency sampler: ``steps`` = 1 [49], 2 [49, 24], 4 [49, 37, 24, 12] for ``n`` = 50."""
        return [round((n - 1) * (1 - i / steps)) for i in range(steps)]

    def sampling_levels(self, steps: int | None = None, levels=None) -> list[int]:
        """The levels the consistency sampler runs (:func:`consistency_levels` of this policy's config),
        ``levels`` checked against its schedule."""
        check_sampling("consistency", steps, 0.0, levels=levels, n=self.cfg.steps)
        return consistency_levels(self.cfg, steps, levels)

    @torch.no_grad()
    def sample(self, obs: torch.Tensor, mode: torch.Tensor | None = None, *, sampler: str | None = None,
               steps: int | None = None, generator: torch.Generator | RowGenerators | None = None,
               validate: bool = True, eta: float = 0.0, clip: bool = True, levels=None) -> torch.Tensor:
        """Denoise a_N ~ N(0, I) to a_0 (Eq. 8) and return F_ff (B, 6), clipped to the demonstrated range
        of each row's mode unless ``clip`` is off (:meth:`to_action`).

        Args:
            sampler: ``"ddpm"`` (the full 50-step chain of the paper), ``"ddim"`` (``steps`` evenly
                spaced steps, default 10, for faster inference) or ``"consistency"`` (a distilled policy's
                ``steps``-step sampler, default 2: a_0 = f(a_N); then per level k, a_k = q(a_k | a_0) with
                fresh noise and a_0 = f(a_k)). ``None``: the policy's own (``"consistency"`` for a distilled
                policy, else ``"ddpm"``).
            levels: the consistency sampler's levels k (instead of ``steps``; :meth:`sampling_levels`):
                strictly decreasing from ``cfg.steps - 1``, e.g. ``(49, 6)``. Default: the policy's own.
            eta: the DDIM chain's noise: 0 deterministic (the probability-flow chain), 1 the DDPM
                posterior's noise on the respaced steps (with ``steps`` = 50: the DDPM chain with the
                posterior variance beta~ instead of ``"ddpm"``'s beta).
            generator: the noise's source: a ``torch.Generator``, None (torch's RNG) or
                :class:`RowGenerators` (row i's noise from its own generator).
            validate: check shapes and mode values (a host sync; off inside CUDA-graph capture).
        """
        sampler = check_sampling(sampler, steps, eta, self.cfg.objective, levels, self.cfg.steps)
        obs_n, mode = self._inputs(obs, mode, validate)
        prepared = self.net.prepare(self.net.condition(obs_n, mode))
        b = obs_n.shape[0]
        sch = self.schedule
        a = _randn((b, ACT_DIM), obs_n.device, generator)
        if self.cfg.arch == "fc":
            table, w_act, b_act, layers = self._fused_fc()
            prepared = prepared + b_act
            w3, b3 = layers[2]

            def eps_at(a_k: torch.Tensor, k: int) -> torch.Tensor:
                return torch.addmm(b3, _fc_hidden(prepared + table[k], a_k, w_act, layers), w3)
        else:
            def eps_at(a_k: torch.Tensor, k: int) -> torch.Tensor:
                return self.net.step(prepared, a_k, torch.full((b,), k, device=a_k.device, dtype=torch.long))
        if sampler == "consistency":  # a <- f(a, k) of a0_estimate(), on the fused FC steps
            sa, s1 = sch.host["sqrt_abar"], sch.host["sqrt_1m_abar"]
            for i, k in enumerate(consistency_levels(self.cfg, steps, levels)):  # checked above
                if i > 0:
                    a = sa[k] * a + s1[k] * _randn(tuple(a.shape), a.device, generator)
                a = (a - s1[k] * eps_at(a, k)) / sa[k]
        elif sampler == "ddpm" and self.cfg.arch == "fc":
            z = _randn((self.cfg.steps, b, ACT_DIM), a.device, generator, batch_dim=1)
            a = _fc_ddpm_chain(sch, prepared, a, z, table, w_act, layers, pre_sum=b <= 64)
        elif sampler == "ddpm":
            # Python floats and one noise draw per chain keep the per-step work to the network.
            inv_sqrt_alpha, coef, sigma = sch.host["inv_sqrt_alpha"], sch.host["coef_eps"], sch.host["sigma"]
            z = _randn((self.cfg.steps, b, ACT_DIM), a.device, generator, batch_dim=1)
            for k in range(self.cfg.steps - 1, -1, -1):
                eps = eps_at(a, k)
                a = torch.add(a, eps, alpha=-coef[k]).mul_(inv_sqrt_alpha[k])
                if k > 0:
                    a.add_(z[k], alpha=sigma[k])
        else:  # ddim
            ks = torch.linspace(self.cfg.steps - 1, 0, steps or DDIM_STEPS).round().long().tolist()
            abar, sa, s1 = sch.host["alpha_bar"], sch.host["sqrt_abar"], sch.host["sqrt_1m_abar"]
            for i, k in enumerate(ks):
                eps = eps_at(a, k)
                a0 = (a - s1[k] * eps) / sa[k]
                if i + 1 < len(ks):
                    kp = ks[i + 1]
                    # sigma of the respaced DDPM posterior q(a_kp | a_k, a_0), scaled by eta
                    sig = eta * math.sqrt((1 - abar[kp]) / (1 - abar[k]) * (1 - abar[k] / abar[kp]))
                    a = sa[kp] * a0 + math.sqrt(max(0.0, 1 - abar[kp] - sig * sig)) * eps
                    if sig > 0:
                        a = a + sig * _randn(tuple(a.shape), a.device, generator)
                else:
                    a = a0
        return self.to_action(a, mode, clip)

    def _fused_fc(self):
        """Inference tables of the FC net: ``fused_step_tables`` with the action weight as (6, hidden),
        and the trunk's three layers as ((in, out)-contiguous weight, bias) pairs. Cached until a
        parameter changes (its storage or version counter)."""
        params = tuple(self.net.parameters())
        key = tuple((p.data_ptr(), p._version) for p in params)
        cache = getattr(self, "_fc_cache", None)
        if cache is not None and cache[0] == key:
            return cache[1]
        with torch.no_grad():
            table, w_act, b_act = self.net.fused_step_tables()
            lins = [m for m in self.net.trunk if isinstance(m, nn.Linear)]
            layers = tuple((m.weight.detach().T.contiguous(), m.bias.detach().clone()) for m in lins)
            value = (table.detach(), w_act.detach().T.contiguous(), b_act.detach(), layers)
        self._fc_cache = (key, value)
        return value

    def forward(self, observation: torch.Tensor, mode: torch.Tensor | None = None) -> torch.Tensor:
        return self.sample(observation, mode).to(observation.dtype)


class _Sampling(nn.Module):
    """``policy.sample`` with fixed sampler settings as a ``forward`` (observation, mode) -> F_ff."""

    def __init__(self, policy: ForceDiffusionPolicy, sampler: str | None, steps: int | None, eta: float,
                 levels=None) -> None:
        super().__init__()
        self.policy, self.kwargs = policy, {"sampler": sampler, "steps": steps, "eta": eta, "levels": levels}

    def forward(self, observation: torch.Tensor, mode: torch.Tensor | None = None) -> torch.Tensor:
        return self.policy.sample(observation, mode, **self.kwargs).to(observation.dtype)


class _Compiled(nn.Module):
    """The DDPM chain of :func:`compile_ddpm` as a ``forward`` (observation, mode) -> F_ff."""

    def __init__(self, policy: ForceDiffusionPolicy) -> None:
        super().__init__()
        self.policy, self.chain = policy, compile_ddpm(policy)

    def forward(self, observation: torch.Tensor, mode: torch.Tensor | None = None) -> torch.Tensor:
        return self.chain(observation, mode).to(observation.dtype)


class _TritonRows(nn.Module):
    """The DDPM chain of :func:`sidiff.triton_rows.fused_ddpm_rows` (one Triton kernel, CUDA) as a ``forward``
    (observation, mode) -> F_ff."""

    def __init__(self, policy: ForceDiffusionPolicy, precision: str) -> None:
        super().__init__()
        from sidiff.triton_rows import fused_ddpm_rows  # noqa: PLC0415

        dtype = torch.bfloat16 if precision == "bf16" else torch.float32
        self.policy = policy
        self.chain = fused_ddpm_rows(policy, dtype=dtype, precision="tf32" if precision == "bf16" else precision)

    def forward(self, observation: torch.Tensor, mode: torch.Tensor | None = None) -> torch.Tensor:
        return self.chain(observation, mode).to(observation.dtype)


#: ``make_actor(triton=...)``'s operand precisions of the one-kernel batch chain
TRITON_PRECISIONS = ("bf16", "tf32", "ieee")


class PerTrialSampling(nn.Module):
    """A policy's sampler with every trial's noise from its own generator (CPU): in_keys ``observation``
    (``mode``), ``trial`` and ``time`` -> ``action``. A world whose ``time`` is below half a tick starts a
    trial: its generator restarts from :func:`trial_sampling_seed` of ``(seed, trial)``. A trial's actions
    then depend on its own observations alone, not on how many worlds run beside it. Worlds whose trial is
    not numbered (``trial`` -1) keep their generator running from its last restart (seeded from ``seed``
    and the world's index at the first call)."""

    def __init__(self, policy: ForceDiffusionPolicy, seed: int, tick_dt: float, sample) -> None:
        super().__init__()
        self.policy, self.seed, self.tick_dt, self._sample = policy, int(seed), float(tick_dt), sample
        self._gens: list[torch.Generator] = []

    def forward(self, observation: torch.Tensor, mode: torch.Tensor | None, trial: torch.Tensor,
                time: torch.Tensor) -> torch.Tensor:
        b = observation.shape[0]
        if len(self._gens) != b:
            self._gens = [torch.Generator().manual_seed(trial_sampling_seed(self.seed, -1 - i)) for i in range(b)]
        ids = trial.reshape(-1).tolist()
        starting = (time.reshape(-1) < 0.5 * self.tick_dt).tolist()
        for i in range(b):
            if starting[i] and ids[i] >= 0:
                self._gens[i].manual_seed(trial_sampling_seed(self.seed, int(ids[i])))
        return self._sample(observation, mode, RowGenerators(self._gens)).to(observation.dtype)


def trial_sampling_seed(seed: int, trial: int) -> int:
    """The seed of trial ``trial``'s sampling noise under ``seed`` (:class:`PerTrialSampling`): a 64-bit mix
    of the pair (:func:`sidiff.placement.mix_seed`), apart from the seeds of the trial's placement and sensor
    noise."""
    from sidiff.placement import mix_seed  # noqa: PLC0415

    return mix_seed(int(seed) * 2_000_003 + int(trial) + 0x632BE59BD9B4E019)


def check_dither(dither: float) -> float:
    """``dither`` [N] as a float: finite and >= 0, else a ValueError naming it."""
    if isinstance(dither, bool) or not isinstance(dither, (int, float)) or not math.isfinite(dither) or dither < 0:
        raise ValueError(f"dither must be a finite number of newtons >= 0, got {dither!r}")
    return float(dither)


def _dithered(f_ff: torch.Tensor, z: torch.Tensor, sigma: float) -> torch.Tensor:
    """F_ff (B, 6) with ``sigma * z`` ((B, 2) standard normal) added to f_x and f_y."""
    return torch.cat([f_ff[:, :2] + sigma * z.to(f_ff.dtype), f_ff[:, 2:]], dim=1)


class _Dither(nn.Module):
    """An actor's F_ff plus white noise of std ``sigma`` [N] on f_x and f_y (E frame), from torch's RNG."""

    def __init__(self, inner: nn.Module, sigma: float) -> None:
        super().__init__()
        self.inner, self.sigma = inner, sigma

    def forward(self, *args: torch.Tensor) -> torch.Tensor:
        out = self.inner(*args)
        return _dithered(out, torch.randn_like(out[:, :2]), self.sigma)


def make_actor(policy: ForceDiffusionPolicy, *, sampler: str | None = None, steps: int | None = None,
               eta: float = 0.0, compile: bool = False, per_trial: tuple[int, float] | None = None, levels=None,
               triton: str | None = None, dither: float | None = None):
    """Wrap the policy as a ``TensorDictModule``: in_keys (``observation``, ``mode``) -> ``action``,
    usable as the policy of a ``torchrl.collectors.Collector``. ``sampler``, ``steps``, ``eta`` and
    ``levels`` are those of :meth:`ForceDiffusionPolicy.sample` (default: the policy's own, for a DDPM the
    paper's 50-step chain). ``compile``: run that 50-step chain through :func:`compile_ddpm` (FC DDPM only;
    the same draws from torch's RNG, outputs equal to float rounding; the first tick compiles). ``per_trial``:
    ``(seed, tick_dt)``: draw each trial's noise from its own generator (:class:`PerTrialSampling`; CPU
    only; in_keys then add ``trial`` and ``time``) instead of torch's RNG. ``triton``: run that 50-step chain
    as one Triton kernel for the whole batch (:func:`sidiff.triton_rows.fused_ddpm_rows`; FC DDPM on CUDA
    only; the same draws from torch's RNG) with the trunk operands in ``"bf16"``, ``"tf32"`` or ``"ieee"``
    float32 (outputs equal to float rounding). ``dither``: the std [N] of white noise added to the sampled
    F_ff's f_x and f_y (E frame) at every call, after the clip to the demonstrated range; drawn from the
    trial's generator under ``per_trial``, else from torch's RNG (docs/policy.md, "Dither"); ``None``: the
    policy's own (``DiffusionConfig.dither``), 0: none."""
    from tensordict.nn import TensorDictModule  # noqa: PLC0415

    check_sampling(sampler, steps, eta, policy.cfg.objective, levels, policy.cfg.steps)  # now, not at a tick
    dither = policy.cfg.dither if dither is None else check_dither(dither)
    in_keys = ["observation", "mode"] if policy.cfg.use_mode else ["observation"]
    own = sampler is None or (sampler == "ddpm" and policy.cfg.objective == "ddpm")
    own_fc_chain = (own and (steps, eta, levels) == (None, 0.0, None) and policy.cfg.objective == "ddpm"
                    and policy.cfg.arch == "fc")
    for what, on in (("compile=True", compile), ("triton", triton is not None)):
        if on and not own_fc_chain:
            raise ValueError(f"{what} runs the FC DDPM's own 50-step chain; got arch={policy.cfg.arch!r}, "
                             f"objective={policy.cfg.objective!r}, sampler={sampler!r}, steps={steps!r}, eta={eta!r}")
    if triton is not None:
        if triton not in TRITON_PRECISIONS:
            raise ValueError(f"triton must be one of {TRITON_PRECISIONS}, got {triton!r}")
        if compile or per_trial is not None:
            raise ValueError("triton runs the chain on CUDA from torch's RNG: not with compile or per_trial")
        if policy.obs_mean.device.type != "cuda":
            raise ValueError(f"triton runs on CUDA, got a policy on {policy.obs_mean.device}")
        module = _TritonRows(policy, triton)
        return TensorDictModule(_Dither(module, dither) if dither > 0 else module, in_keys=in_keys,
                                out_keys=["action"])
    if per_trial is not None:
        if compile:
            chain = compile_ddpm(policy)

            def sample(obs, mode, generator):
                return chain(obs, mode, generator=generator)
        else:
            def sample(obs, mode, generator):
                return policy.sample(obs, mode, generator=generator, sampler=sampler, steps=steps, eta=eta,
                                     levels=levels)
        if dither > 0:  # after the chain's draws, from the same per-trial generators
            chain_sample = sample

            def sample(obs, mode, generator):
                out = chain_sample(obs, mode, generator)
                return _dithered(out, _randn((out.shape[0], 2), out.device, generator), dither)
        seed, tick_dt = per_trial
        module = PerTrialSampling(policy, seed, tick_dt, sample)
        if not policy.cfg.use_mode:
            module = _NoMode(module)
        return TensorDictModule(module, in_keys=in_keys + ["trial", "time"], out_keys=["action"])
    if compile:
        module = _Compiled(policy)
    else:
        plain = own and (steps, eta, levels) == (None, 0.0, None)
        module = policy if plain else _Sampling(policy, sampler, steps, eta, levels)
    if dither > 0:
        module = _Dither(module, dither)
    return TensorDictModule(module, in_keys=in_keys, out_keys=["action"])


class _NoMode(nn.Module):
    """:class:`PerTrialSampling` for a mode-free policy: in_keys without ``mode``."""

    def __init__(self, inner: PerTrialSampling) -> None:
        super().__init__()
        self.inner = inner

    def forward(self, observation: torch.Tensor, trial: torch.Tensor, time: torch.Tensor) -> torch.Tensor:
        return self.inner(observation, None, trial, time)


def compile_ddpm(policy: ForceDiffusionPolicy, *, cpp_wrapper: bool = True):
    """The FC policy's 50-step DDPM chain (``policy.sample(obs, mode, sampler="ddpm")``) compiled by
    TorchInductor into one generated function, for a controller that calls the policy at batch 1.

    The same arithmetic and the same draws from ``generator`` as :meth:`ForceDiffusionPolicy.sample`
    (outputs agree to float rounding, tested); the network is folded as in the eager fused path and the
    50 steps are unrolled in the graph. With ``cpp_wrapper`` the graph runs from C++ without a Python
    call per kernel: on the 2-core development CPU at batch 1 this is what takes the chain past 400 Hz
    (docs/benchmarks.md). The first call for each batch size, dtype and device compiles (about 20 s on
    that CPU; a C++ compiler must be installed) and later calls reuse it. The weights are read when
    the function is built: build it again after changing them.

    Returns ``f(obs (B, 36), mode (B,) int64 or None, generator=None, validate=True) -> F_ff (B, 6)`` (EE
    frame, N and N m; docs/frames.md); ``validate=False`` skips the mode check, a host sync, as
    :meth:`ForceDiffusionPolicy.sample` does."""
    if policy.cfg.arch != "fc" or policy.cfg.objective != "ddpm":
        raise ValueError(f"compile_ddpm needs an FC DDPM policy, got arch={policy.cfg.arch!r}, "
                         f"objective={policy.cfg.objective!r}")
    with torch.no_grad():
        table, w_act, b_act, layers = policy._fused_fc()
    net, sch, steps = policy.net, policy.schedule, policy.cfg.steps

    def chain(obs_n: torch.Tensor, mode: torch.Tensor | None, a: torch.Tensor, z: torch.Tensor) -> torch.Tensor:
        prepared = net.prepare(net.condition(obs_n, mode)) + b_act
        return _fc_ddpm_chain(sch, prepared, a, z, table, w_act, layers, pre_sum=False)

    compiled = torch.compile(chain, fullgraph=True, dynamic=False, options={"cpp_wrapper": cpp_wrapper})

    def sample(obs: torch.Tensor, mode: torch.Tensor | None = None,
               generator: torch.Generator | None = None, validate: bool = True) -> torch.Tensor:
        obs_n, mode = policy._inputs(obs, mode, validate)
        b = obs_n.shape[0]
        a = _randn((b, ACT_DIM), obs_n.device, generator)
        z = _randn((steps, b, ACT_DIM), obs_n.device, generator, batch_dim=1)
        with torch.no_grad():
            a = compiled(obs_n, mode, a, z)
        return policy.to_action(a, mode)

    return sample
