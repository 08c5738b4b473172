"""The FC policy's whole 50-step DDPM chain in one Triton kernel launch (batch 1, CUDA).

At batch 1 the chain is about 45 M multiply-adds spread over 400 small kernels, and a GPU spends its
time launching them, not computing (docs/benchmarks.md). Here one launch runs all 50 steps. The kernel
is persistent: ``hidden / cols`` programs (64 for the default 512-wide net with 8 columns each) each
keep their slice of the two 512 x 512 trunk weights in registers for the whole chain. Per step:

1. every program computes the first hidden layer in full, mish(P + T[k] + a W_act), since it needs only a
   (6,) and W_act (6, hidden);
2. each program computes its ``cols`` outputs of layer 2 and stores them in a scratch vector; grid barrier;
3. each program reads layer 2 in full and computes its outputs of layer 3; grid barrier;
4. every program reads layer 3 in full and applies the DDPM update (Eq. 8) to its own copy of a. The
   copies stay equal bit for bit, since each program runs the same reduction in the same order.

The grid barrier is a counter in global memory, raised with a release atomic and polled with acquire
atomics. It needs every program resident at once. The default grid of 64 programs is half of an
H100's 132 SMs; ``check_grid`` refuses a grid larger than the device's SM count. The last program to
leave resets the counter, so that a CUDA graph can replay the launch with no memset.

The arithmetic is that of :meth:`sidiff.diffusion.ForceDiffusionPolicy.sample` with ``sampler="ddpm"``,
and the draws are the same: a_N, then z (steps, 1, 6), from ``generator``. Outputs differ by float
rounding only, since the reductions run in another order (tested against the eager chain). Mish is
x tanh(softplus(x)) with torch's threshold of 20, written as x n(n + 2) / (n(n + 2) + 2) with n = e^x.

Triton is an optional dependency; the CUDA build of torch includes it. The same kernel runs on the
CPU under ``TRITON_INTERPRET=1`` with a grid of one program, which is how the tests check it without
a GPU.
"""

from __future__ import annotations

import torch

from .diffusion import ACT_DIM, ForceDiffusionPolicy

__all__ = ["fused_ddpm_triton", "check_grid", "check_fused"]

_ACT_PAD = 8  # the 6-D action padded to a power of two


try:  # optional: torch's CUDA build includes it
    import triton
    import triton.language as tl
except ImportError:  # pragma: no cover - depends on the install
    triton = None

if triton is not None:

    @triton.jit
    def _mish(x):
        n = tl.exp(tl.minimum(x, 20.0))
        q = n * (n + 2.0)
        return tl.where(x > 20.0, x, x * q / (q + 2.0))

    @triton.jit
    def _grid_barrier(bar_ptr, target):
        tl.debug_barrier()  # every thread's stores of this program come before the release
        tl.atomic_add(bar_ptr, 1, sem="release", scope="gpu")
        seen = tl.atomic_add(bar_ptr, 0, sem="acquire", scope="gpu")
        while seen < target:
            seen = tl.atomic_add(bar_ptr, 0, sem="acquire", scope="gpu")
        tl.debug_barrier()

    @triton.jit
    def ddpm_chain(prep_ptr, table_ptr, wact_ptr, w1_ptr, b1_ptr, w2_ptr, b2_ptr, w3_ptr, b3_ptr,
                   isa_ptr, c_ptr, sig_ptr, a0_ptr, z_ptr, out_ptr, h1_ptr, h2_ptr, bar_ptr,
                   STEPS: tl.constexpr, H: tl.constexpr, COLS: tl.constexpr, A: tl.constexpr,
                   AP: tl.constexpr):
        pid = tl.program_id(0)
        nprog = tl.num_programs(0)
        rows = tl.arange(0, H)
        cols = pid * COLS + tl.arange(0, COLS)
        ja = tl.arange(0, AP)
        amask = ja < A
        # weights resident for the whole chain: this program's columns of W1, W2 (in, out) and all of
        # W_act (6 -> hidden) and W3 (hidden -> 6), padded to AP
        w1 = tl.load(w1_ptr + rows[:, None] * H + cols[None, :])
        w2 = tl.load(w2_ptr + rows[:, None] * H + cols[None, :])
        b1 = tl.load(b1_ptr + cols)
        b2 = tl.load(b2_ptr + cols)
        wact = tl.load(wact_ptr + ja[:, None] * H + rows[None, :], mask=amask[:, None], other=0.0)
        w3 = tl.load(w3_ptr + rows[:, None] * A + ja[None, :], mask=amask[None, :], other=0.0)
        b3 = tl.load(b3_ptr + ja, mask=amask, other=0.0)
        prep = tl.load(prep_ptr + rows)
        a = tl.load(a0_ptr + ja, mask=amask, other=0.0)
        for i in range(STEPS):
            k = STEPS - 1 - i
            x0 = prep + tl.load(table_ptr + k * H + rows) + tl.sum(a[:, None] * wact, axis=0)
            h0 = _mish(x0)
            tl.store(h1_ptr + cols, _mish(tl.sum(h0[:, None] * w1, axis=0) + b1))
            _grid_barrier(bar_ptr, nprog * (2 * i + 1))
            h1 = tl.load(h1_ptr + rows, volatile=True)
            tl.store(h2_ptr + cols, _mish(tl.sum(h1[:, None] * w2, axis=0) + b2))
            _grid_barrier(bar_ptr, nprog * (2 * i + 2))
            h2 = tl.load(h2_ptr + rows, volatile=True)
            eps = tl.sum(h2[:, None] * w3, axis=0) + b3
            isa = tl.load(isa_ptr + k)
            c = tl.load(c_ptr + k)
            sg = tl.load(sig_ptr + k)
            zk = tl.load(z_ptr + k * A + ja, mask=amask, other=0.0)
            a = a * isa + sg * zk - c * eps
        if pid == 0:
            tl.store(out_ptr + ja, a, mask=amask)
        # the last program out resets the counter for the next launch (no other program touches it again)
        tl.debug_barrier()
        last = tl.atomic_add(bar_ptr, 1, sem="acq_rel", scope="gpu")
        if last == nprog * (2 * STEPS + 1) - 1:
            tl.atomic_xchg(bar_ptr, 0, sem="relaxed", scope="gpu")


def check_fused(cfg) -> None:
    """Refuse a policy config the fused Triton chains cannot run (not an FC DDPM), or a missing triton."""
    if cfg.arch != "fc" or cfg.objective != "ddpm":
        raise ValueError(f"the fused Triton chain needs an FC DDPM policy, got arch={cfg.arch!r}, "
                         f"objective={cfg.objective!r}")
    if triton is None:  # pragma: no cover - depends on the install
        raise ImportError("the fused Triton chain needs the triton package (part of torch's CUDA build; "
                          "`pip install triton` elsewhere)")


def check_grid(hidden: int, cols: int, device: torch.device) -> int:
    """The number of programs (``hidden / cols``) after checking it: ``cols`` a power of two that
    divides ``hidden`` (itself a power of two), and on CUDA no more programs than the device has SMs,
    since the grid barrier needs them all resident."""
    if hidden & (hidden - 1) or hidden < 16:
        raise ValueError(f"the fused Triton chain needs a power-of-two hidden width >= 16, got {hidden}")
    if cols < 1 or cols & (cols - 1) or hidden % cols:
        raise ValueError(f"cols must be a power of two dividing hidden={hidden}, got {cols}")
    nprog = hidden // cols
    if device.type == "cuda":
        sms = torch.cuda.get_device_properties(device).multi_processor_count
        if nprog > sms:
            raise ValueError(f"cols={cols} gives {nprog} programs, more than the {sms} SMs of {device}: the "
                             f"grid barrier would deadlock; use cols >= {hidden // sms + 1} (a power of two)")
    return nprog


def fused_ddpm_triton(policy: ForceDiffusionPolicy, *, cols: int = 8, num_warps: int = 4):
    """The FC DDPM policy's 50-step chain at batch 1 as one Triton kernel (module docstring).

    Returns ``f(obs (1, 36), mode (1,) int64 or None, generator=None, *, noise=None, validate=True) -> F_ff
    (1, 6)`` (EE frame, N and N m; docs/frames.md). ``noise`` = (a_N (1, 6), z (steps, 1, 6)) replaces the
    draws, for example static buffers of a CUDA graph. The weights are read when the function is built, so
    build it again after changing them. With ``validate=False`` (no check of the mode values, which is a
    host sync) the function can be captured in a CUDA graph.
    ``cols`` is the number of trunk outputs each program owns (grid = hidden / cols programs)."""
    cfg = policy.cfg
    check_fused(cfg)
    dev = policy.obs_mean.device
    nprog = check_grid(cfg.hidden_dim, cols, dev)
    with torch.no_grad():
        table, w_act, b_act, layers = policy._fused_fc()
        (w1, b1), (w2, b2), (w3, b3) = (tuple(t.float().contiguous() for t in lay) for lay in layers)
        sch = policy.schedule
        isa = sch.inv_sqrt_alpha.float().contiguous()
        c = (sch.coef_eps * sch.inv_sqrt_alpha).float().contiguous()
        sig = sch.sigma_step.float().contiguous()
    table, w_act = table.float().contiguous(), w_act.float().contiguous()
    net, steps, hidden = policy.net, cfg.steps, cfg.hidden_dim
    h1 = torch.empty(hidden, device=dev)
    h2 = torch.empty(hidden, device=dev)
    bar = torch.zeros(1, dtype=torch.int32, device=dev)
    out = torch.empty(1, ACT_DIM, device=dev)

    def sample(obs: torch.Tensor, mode: torch.Tensor | None = None, generator: torch.Generator | None = None,
               *, noise: tuple[torch.Tensor, torch.Tensor] | None = None, validate: bool = True) -> torch.Tensor:
        if obs.dim() != 2 or obs.shape[0] != 1:
            raise ValueError(f"the fused Triton chain runs batch 1: observation must be (1, 36), got "
                             f"{tuple(obs.shape)}")
        obs_n, m = policy._inputs(obs, mode, validate)
        if noise is None:
            a = torch.randn(1, ACT_DIM, device=dev, generator=generator)
            z = torch.randn((steps, 1, ACT_DIM), device=dev, generator=generator)
        else:  # given draws (a_N (1, 6), z (steps, 1, 6)), e.g. static buffers of a CUDA graph
            a, z = noise
            if tuple(a.shape) != (1, ACT_DIM) or tuple(z.shape) != (steps, 1, ACT_DIM):
                raise ValueError(f"noise must be a_N (1, {ACT_DIM}) and z ({steps}, 1, {ACT_DIM}), got "
                                 f"{tuple(a.shape)} and {tuple(z.shape)}")
        with torch.no_grad():
            prep = (net.prepare(net.condition(obs_n, m)) + b_act).reshape(hidden).float().contiguous()
            ddpm_chain[(nprog,)](prep, table, w_act, w1, b1, w2, b2, w3, b3, isa, c, sig, a, z, out, h1, h2, bar,
                              STEPS=steps, H=hidden, COLS=cols, A=ACT_DIM, AP=_ACT_PAD, num_warps=num_warps)
        return policy.to_action(out, m)

    return sample
