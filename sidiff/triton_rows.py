"""The FC policy's whole 50-step DDPM chain for a large batch in one Triton kernel launch (CUDA).

At batch 4,096 the eager chain (even replayed from a CUDA graph) is about 400 kernels that each write a
(B, 512) activation to memory and read it back: it is bound by memory traffic and launches, not by the
tensor cores (docs/benchmarks.md). Here one launch runs all 50 steps. Each program owns ``block_rows`` rows
of the batch and carries their noisy actions a_k (block_rows, 6) in registers from a_N to a_0; per step it

1. computes the first hidden layer mish(P + T[k] + a W_act) in column chunks into a per-program scratch
   (block_rows, hidden) in global memory, which stays in L1/L2;
2. runs the two 512 x 512 trunk layers as tiled matrix products on the tensor cores (``tl.dot``), each
   reading the previous layer from scratch and writing its own, with the weights streamed from L2;
3. computes eps = h W3 + b3 and applies the DDPM update of Eq. 8 to its rows.

No program waits for another, so any batch size and grid work; rows past the batch are masked. The
operands of the two trunk products and of the output layer are ``dtype``: bfloat16 (fp32 accumulation,
the default; about the deviation of torch's bf16 autocast) or float32 (TF32 products on the tensor cores,
or exact IEEE products with ``precision="ieee"``). The first layer's small (6 -> hidden) product and the
update always run in float32.

The arithmetic and the draws are those of :meth:`sidiff.diffusion.ForceDiffusionPolicy.sample` with
``sampler="ddpm"``: a_N (B, 6), then z (steps, B, 6), from ``generator``. Outputs differ by float rounding
(and the operand dtype) only (tested against the eager chain). Mish is
:mod:`sidiff.triton_chain`'s. Triton is an optional dependency; the CUDA build of torch includes it. The same
kernel runs on the CPU under ``TRITON_INTERPRET=1``, which is how the tests check it without a GPU.
"""

from __future__ import annotations

import torch

from .diffusion import ACT_DIM, ForceDiffusionPolicy, _randn
from .triton_chain import check_fused, triton  # triton: None where it is not installed

__all__ = ["fused_ddpm_rows"]

_ACT_PAD = 16  # the 6-D action padded to tl.dot's smallest dimension

if triton is not None:
    import triton.language as tl

    from .triton_chain import _mish

    @triton.jit
    def _trunk_layer(src, dst, w_ptr, b_ptr, lr, H: tl.constexpr, BM: tl.constexpr, BN: tl.constexpr,
                     BK: tl.constexpr, PREC: tl.constexpr):
        """dst (BM, H) <- mish(src (BM, H) @ W (H, H) + b), both row-major scratch of this program."""
        for n0 in range(0, H, BN):
            cn = n0 + tl.arange(0, BN)
            acc = tl.zeros((BM, BN), dtype=tl.float32)
            for k0 in range(0, H, BK):
                ck = k0 + tl.arange(0, BK)
                h = tl.load(src + lr[:, None] * H + ck[None, :])
                w = tl.load(w_ptr + ck[:, None] * H + cn[None, :])
                acc = tl.dot(h, w, acc, input_precision=PREC)
            y = _mish(acc + tl.load(b_ptr + cn)[None, :])
            tl.store(dst + lr[:, None] * H + cn[None, :], y.to(dst.dtype.element_ty))

    @triton.jit
    def ddpm_rows(prep_ptr, table_ptr, wact_ptr, w1_ptr, b1_ptr, w2_ptr, b2_ptr, w3_ptr, b3_ptr,
                  isa_ptr, c_ptr, sig_ptr, a0_ptr, z_ptr, out_ptr, s1_ptr, s2_ptr, B,
                  STEPS: tl.constexpr, H: tl.constexpr, A: tl.constexpr, AP: tl.constexpr,
                  BM: tl.constexpr, BN: tl.constexpr, BK: tl.constexpr, PREC: tl.constexpr):
        pid = tl.program_id(0)
        lr = tl.arange(0, BM)
        r = pid * BM + lr
        rmask = r < B
        ja = tl.arange(0, AP)
        amask = rmask[:, None] & (ja < A)[None, :]
        s1 = s1_ptr + pid * BM * H
        s2 = s2_ptr + pid * BM * H
        b3 = tl.load(b3_ptr + ja)
        a = tl.load(a0_ptr + r[:, None] * A + ja[None, :], mask=amask, other=0.0)
        for i in range(STEPS):
            k = STEPS - 1 - i
            for n0 in range(0, H, BN):  # layer 0: mish(P + T[k] + a W_act) -> s1
                cn = n0 + tl.arange(0, BN)
                x = tl.load(prep_ptr + r[:, None] * H + cn[None, :], mask=rmask[:, None], other=0.0)
                x += tl.load(table_ptr + k * H + cn)[None, :]
                x = tl.dot(a, tl.load(wact_ptr + ja[:, None] * H + cn[None, :]), x, input_precision="ieee")
                tl.store(s1 + lr[:, None] * H + cn[None, :], _mish(x).to(s1_ptr.dtype.element_ty))
            tl.debug_barrier()
            _trunk_layer(s1, s2, w1_ptr, b1_ptr, lr, H, BM, BN, BK, PREC)
            tl.debug_barrier()
            _trunk_layer(s2, s1, w2_ptr, b2_ptr, lr, H, BM, BN, BK, PREC)
            tl.debug_barrier()
            eps = tl.zeros((BM, AP), dtype=tl.float32)
            for k0 in range(0, H, BK):  # eps = h W3 + b3 (W3 padded to AP columns)
                ck = k0 + tl.arange(0, BK)
                h = tl.load(s1 + lr[:, None] * H + ck[None, :])
                eps = tl.dot(h, tl.load(w3_ptr + ck[:, None] * AP + ja[None, :]), eps, input_precision=PREC)
            eps += b3[None, :]
            zk = tl.load(z_ptr + k * B * A + r[:, None] * A + ja[None, :], mask=amask, other=0.0)
            a = a * tl.load(isa_ptr + k) + tl.load(sig_ptr + k) * zk - tl.load(c_ptr + k) * eps
            tl.debug_barrier()  # every read of s1 done before the next step writes it
        tl.store(out_ptr + r[:, None] * A + ja[None, :], a, mask=amask)


def _pow2(name: str, v: int, lo: int = 16) -> None:
    if v < lo or v & (v - 1):
        raise ValueError(f"{name} must be a power of two >= {lo}, got {v}")


#: the default tiles per operand dtype, (block_n, block_k, num_warps): the fastest measured at batch 4,096
#: (bfloat16: 2.44 M actions/s from a CUDA graph on an H100, 2026-12-24; float32 with TF32: 1.25 M on an H200)
DEFAULT_TILES = {torch.bfloat16: (256, 64, 8), torch.float32: (128, 32, 8)}


def fused_ddpm_rows(policy: ForceDiffusionPolicy, *, block_rows: int = 32, block_n: int | None = None,
                    block_k: int | None = None, dtype: torch.dtype = torch.bfloat16, precision: str = "tf32",
                    num_warps: int | None = None):
    """The FC DDPM policy's 50-step chain at any batch size as one Triton kernel (module docstring).

    Returns ``f(obs (B, 36), mode (B,) int64 or None, generator=None, *, noise=None, validate=True) -> F_ff
    (B, 6)`` (EE frame, N and N m; docs/frames.md). ``noise`` = (a_N (B, 6), z (steps, B, 6)) replaces the
    draws, for example static buffers of a CUDA graph. With ``validate=False`` (no check of the mode values,
    a host sync) the function can be captured in a CUDA graph; call it once at that batch size before the
    capture (it allocates its scratch then). The weights are read when the function is built: build it
    again after changing them.

    ``block_rows`` rows a program (grid = ceil(B / block_rows)); ``block_n`` x ``block_k`` the product tiles
    (powers of two >= 16 dividing the hidden width) and ``num_warps`` the warps a program, by default those of
    :data:`DEFAULT_TILES` for ``dtype`` (docs/benchmarks.md); ``dtype`` the trunk operands (bfloat16 or
    float32); ``precision`` the float32 products (``"tf32"`` or ``"ieee"``; ignored for bfloat16)."""
    cfg = policy.cfg
    check_fused(cfg)
    hidden, steps = cfg.hidden_dim, cfg.steps
    if dtype not in DEFAULT_TILES:
        raise ValueError(f"dtype must be torch.bfloat16 or torch.float32, got {dtype}")
    dn, dk, dw = DEFAULT_TILES[dtype]  # a default tile no wider than the net
    block_n = min(dn, hidden) if block_n is None else block_n
    block_k = min(dk, hidden) if block_k is None else block_k
    num_warps = dw if num_warps is None else num_warps
    _pow2("block_rows", block_rows)
    for name, v in (("hidden width", hidden), ("block_n", block_n), ("block_k", block_k)):
        _pow2(name, v)
        if hidden % v:
            raise ValueError(f"{name} = {v} must divide the hidden width {hidden}")
    if precision not in ("tf32", "ieee"):
        raise ValueError(f"precision must be 'tf32' or 'ieee', got {precision!r}")
    dev = policy.obs_mean.device
    with torch.no_grad():
        table, w_act, b_act, layers = policy._fused_fc()
        (w1, b1), (w2, b2), (w3, b3) = layers
        w1, w2 = w1.to(dtype).contiguous(), w2.to(dtype).contiguous()
        b1, b2 = b1.float().contiguous(), b2.float().contiguous()
        w3p = torch.zeros(hidden, _ACT_PAD, dtype=dtype, device=dev)
        w3p[:, :ACT_DIM] = w3
        b3p = torch.zeros(_ACT_PAD, device=dev)
        b3p[:ACT_DIM] = b3
        wap = torch.zeros(_ACT_PAD, hidden, device=dev)
        wap[:ACT_DIM] = w_act
        sch = policy.schedule
        isa = sch.inv_sqrt_alpha.float().contiguous()
        c = (sch.coef_eps * sch.inv_sqrt_alpha).float().contiguous()
        sig = sch.sigma_step.float().contiguous()
        table, b_act = table.float().contiguous(), b_act.float()
    net, scratch = policy.net, {}

    def sample(obs: torch.Tensor, mode: torch.Tensor | None = None, generator=None, *,
               noise: tuple[torch.Tensor, torch.Tensor] | None = None, validate: bool = True) -> torch.Tensor:
        if obs.dim() != 2 or obs.shape[0] < 1:
            raise ValueError(f"observation must be (B, 36) with B >= 1, got {tuple(obs.shape)}")
        obs_n, m = policy._inputs(obs, mode, validate)
        b = obs_n.shape[0]
        if noise is None:
            a0 = _randn((b, ACT_DIM), dev, generator)
            z = _randn((steps, b, ACT_DIM), dev, generator, batch_dim=1)
        else:
            a0, z = noise
            if tuple(a0.shape) != (b, ACT_DIM) or tuple(z.shape) != (steps, b, ACT_DIM):
                raise ValueError(f"noise must be a_N ({b}, {ACT_DIM}) and z ({steps}, {b}, {ACT_DIM}), got "
                                 f"{tuple(a0.shape)} and {tuple(z.shape)}")
        grid = -(-b // block_rows)
        if b not in scratch:
            scratch[b] = tuple(torch.empty(grid * block_rows, hidden, dtype=dtype, device=dev) for _ in range(2))
        s1, s2 = scratch[b]
        out = torch.empty(b, ACT_DIM, device=dev)
        with torch.no_grad():
            prep = (net.prepare(net.condition(obs_n, m)) + b_act).float().contiguous()
            ddpm_rows[(grid,)](prep, table, wap, w1, b1, w2, b2, w3p, b3p, isa, c, sig,
                               a0.float().contiguous(), z.float().contiguous(), out, s1, s2, b,
                               STEPS=steps, H=hidden, A=ACT_DIM, AP=_ACT_PAD, BM=block_rows, BN=block_n,
                               BK=block_k, PREC=precision, num_warps=num_warps)
        return policy.to_action(out, m)

    return sample
