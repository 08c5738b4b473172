"""Benchmark (not a test): full-chain DDPM actions/s of the policy, eager and CUDA-graph captured,
plus the reduced-step DDIM sampler and a distilled policy's consistency sampler (their protocol figures are
in docs/benchmarks.md).

    python recipes/bench_policy.py --device cpu --batch 1 256
    python recipes/bench_policy.py --device cuda --batch 1 4096
    python recipes/bench_policy.py --device cpu --batch 1 --threads 2 --compile   # + the compiled chain
    python recipes/bench_policy.py --device cuda --batch 1 --compile --triton-cols 4 8 16   # + one-kernel chain
    python recipes/bench_policy.py --device cuda --batch 4096 --triton-rows   # + one-kernel chain for a batch
"""

from __future__ import annotations

import argparse
import time

import torch

from sidiff.cli import run_recipe
from sidiff.diffusion import DiffusionConfig, ForceDiffusionPolicy, compile_ddpm
from sidiff.machine import machine_name


def _time(fn, sync, min_s: float = 1.0) -> float:
    fn()
    sync()
    n, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < min_s:
        fn()
        n += 1
    sync()
    return n / (time.perf_counter() - t0)


def _graph(fn):
    """``fn`` captured in a CUDA graph after three warm-up calls on a side stream; returns its replay."""
    stream = torch.cuda.Stream()
    stream.wait_stream(torch.cuda.current_stream())
    with torch.cuda.stream(stream), torch.no_grad():
        for _ in range(3):
            fn()
    torch.cuda.current_stream().wait_stream(stream)
    graph = torch.cuda.CUDAGraph()
    with torch.no_grad(), torch.cuda.graph(graph):
        fn()
    return graph.replay


def _compiled_rows(policy, obs, mode, label, sync) -> None:
    """The chain compiled by TorchInductor (C++ wrapper on the CPU; on CUDA its Triton kernels, also
    replayed from a CUDA graph)."""
    b, cuda = obs.shape[0], obs.device.type == "cuda"
    try:
        fast = compile_ddpm(policy, cpp_wrapper=not cuda)
        with torch.inference_mode():
            fast(obs, mode)  # compiles
            rate = _time(lambda o=obs, m=mode, f=fast: f(o, m), sync)
        kind = "Triton kernels" if cuda else "C++ wrapper"
        print(f"| {b} | {label} | compiled (TorchInductor, {kind}) | {rate:,.1f} | {rate * b:,.0f} |")
        if cuda:
            rate = _time(_graph(lambda o=obs, m=mode, f=fast: f(o, m, validate=False)), sync)
            print(f"| {b} | {label} | compiled + CUDA graph | {rate:,.1f} | {rate * b:,.0f} |")
    except Exception as exc:  # a benchmark row, not the run: report and go on
        print(f"| {b} | {label} | compiled: failed ({type(exc).__name__}: {str(exc)[:200]}) | | |")


def _triton_rows(policy, obs, mode, cols_list, sync) -> None:
    """The one-kernel chain (sidiff.triton_chain) at batch 1 for each grid, eager and in a CUDA graph, with
    its largest deviation from the eager chain under the same draws [N, N m]."""
    from sidiff.triton_chain import fused_ddpm_triton  # noqa: PLC0415

    for cols in cols_list:
        for warps in (4, 8):
            try:
                fused = fused_ddpm_triton(policy, cols=cols, num_warps=warps)
                with torch.no_grad():
                    ref = policy.sample(obs, mode, sampler="ddpm", generator=torch.Generator(obs.device).manual_seed(1))
                    got = fused(obs, mode, generator=torch.Generator(obs.device).manual_seed(1))
                dev = float((got - ref).abs().max())
                progs = policy.cfg.hidden_dim // cols
                label = f"fused, one Triton kernel ({progs} programs, {warps} warps; max dev {dev:.1e} N)"
                rate = _time(lambda o=obs, m=mode, f=fused: f(o, m), sync)
                print(f"| 1 | DDPM-50 | {label} | {rate:,.1f} | {rate:,.0f} |")
                rate = _time(_graph(lambda o=obs, m=mode, f=fused: f(o, m, validate=False)), sync)
                print(f"| 1 | DDPM-50 | {label}, CUDA graph | {rate:,.1f} | {rate:,.0f} |")
            except Exception as exc:  # a benchmark row, not the run: report and go on
                why = f"{type(exc).__name__}: {exc}"
                print(f"| 1 | DDPM-50 | fused Triton, cols {cols}, {warps} warps: failed ({why}) | | |")


#: the one-kernel batch chain's configurations timed by --triton-rows: (rows a program, tile n, tile k, warps, dtype)
#: (the likeliest first, so that a run cut short still has them)
_ROWS_CONFIGS = [(32, 256, 64, 8, torch.bfloat16), (32, 256, 128, 8, torch.bfloat16), (32, 128, 64, 4, torch.bfloat16),
                 (64, 256, 64, 8, torch.bfloat16), (32, 256, 32, 8, torch.bfloat16), (32, 128, 128, 4, torch.bfloat16),
                 (32, 64, 64, 4, torch.bfloat16), (16, 64, 64, 4, torch.bfloat16), (32, 128, 32, 8, torch.float32)]
_ROWS_CONFIGS += [(bm, bn, bk, w, torch.bfloat16) for bm in (16, 32, 64) for bn, bk in ((64, 64), (128, 64), (64, 128))
                  for w in (4, 8) if (bm, bn, bk, w, torch.bfloat16) not in _ROWS_CONFIGS]


def _triton_batch_rows(policy, obs, mode, sync, limit: int | None = None) -> None:
    """The one-kernel chain for a batch (sidiff.triton_rows) in each configuration of ``_ROWS_CONFIGS``,
    eager and in a CUDA graph, with its largest and mean deviation from the float32 eager chain under the
    same draws [N, N m]."""
    from sidiff.triton_rows import fused_ddpm_rows  # noqa: PLC0415

    b = obs.shape[0]
    with torch.no_grad():
        ref = policy.sample(obs, mode, sampler="ddpm", generator=torch.Generator(obs.device).manual_seed(1))
    for bm, bn, bk, warps, dtype in _ROWS_CONFIGS[:limit]:
        name = "bf16" if dtype == torch.bfloat16 else "TF32"
        try:
            fused = fused_ddpm_rows(policy, block_rows=bm, block_n=bn, block_k=bk, dtype=dtype, num_warps=warps)
            with torch.no_grad():
                got = fused(obs, mode, generator=torch.Generator(obs.device).manual_seed(1))
            err = (got - ref).abs()
            label = (f"one Triton kernel, {name}, {bm} rows x {bn}/{bk} tiles, {warps} warps "
                     f"(max dev {float(err.max()):.1e}, mean {float(err.mean()):.1e} N)")
            rate = _time(lambda o=obs, m=mode, f=fused: f(o, m), sync)
            print(f"| {b} | DDPM-50 | {label} | {rate:,.1f} | {rate * b:,.0f} |")
            rate = _time(_graph(lambda o=obs, m=mode, f=fused: f(o, m, validate=False)), sync)
            print(f"| {b} | DDPM-50 | {label}, CUDA graph | {rate:,.1f} | {rate * b:,.0f} |")
        except Exception as exc:  # a benchmark row, not the run: report and go on
            print(f"| {b} | DDPM-50 | one Triton kernel {name} {bm}/{bn}/{bk}/{warps}: failed "
                  f"({type(exc).__name__}: {str(exc)[:200]}) | | |")


def _bf16_row(policy, obs, mode, sampler, steps, label, sync, eta: float = 0.0) -> None:
    """CUDA graph of the chain under bf16 autocast; prints its rate and the mean |F_ff| deviation
    from the fp32 chain with the same noise draws [N, N m]."""
    def chain(gen=None):
        with torch.autocast("cuda", dtype=torch.bfloat16):
            return policy.sample(obs, mode, sampler=sampler, steps=steps, validate=False, generator=gen, eta=eta)

    with torch.no_grad():
        def seeded():
            return torch.Generator(obs.device).manual_seed(1)

        ref = policy.sample(obs, mode, sampler=sampler, steps=steps, generator=seeded(), eta=eta)
        low = chain(seeded()).float()
        dev = float((low - ref).abs().mean())
        stream = torch.cuda.Stream()
        stream.wait_stream(torch.cuda.current_stream())
        with torch.cuda.stream(stream):
            for _ in range(3):
                chain()
        torch.cuda.current_stream().wait_stream(stream)
        graph = torch.cuda.CUDAGraph()
        with torch.cuda.graph(graph):
            chain()
    rate = _time(graph.replay, sync)
    b = obs.shape[0]
    print(f"| {b} | {label} | CUDA graph + bf16 (mean dev. {dev:.4f} N) | {rate:,.1f} | {rate * b:,.0f} |")


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--batch", type=int, nargs="+", default=[1, 256])
    ap.add_argument("--arch", default="fc", choices=["fc", "transformer"])
    ap.add_argument("--threads", type=int, default=None)
    ap.add_argument("--ddim-steps", type=int, default=10)
    ap.add_argument("--eta", type=float, default=1.0,
                    help="also time DDIM with this noise (the respaced DDPM posterior's at 1; 0: skip the row)")
    ap.add_argument("--consistency-steps", type=int, nargs="*", default=[1, 2],
                    help="also time a distilled policy's consistency sampler at these steps (none: skip)")
    ap.add_argument("--tf32", action="store_true", help="allow TF32 matmuls on CUDA")
    ap.add_argument("--bf16", action="store_true",
                    help="also time the chain under bf16 autocast (CUDA), with its deviation from fp32 stated")
    ap.add_argument("--compile", action="store_true",
                    help="also time the DDPM chain compiled by TorchInductor (sidiff.diffusion.compile_ddpm; "
                         "the first call per batch size compiles, about 20 s on a 2-core CPU, not timed; on CUDA "
                         "also captured in a CUDA graph)")
    ap.add_argument("--triton-cols", type=int, nargs="*", default=[],
                    help="CUDA, batch 1: also time the one-kernel Triton chain (sidiff.triton_chain) with each "
                         "program owning this many trunk outputs (grid = hidden / cols)")
    ap.add_argument("--triton-rows", action="store_true",
                    help="CUDA, batch > 1: also time the one-kernel Triton chain for a batch (sidiff.triton_rows) "
                         "in a sweep of tile configurations")
    ap.add_argument("--triton-rows-limit", type=int, default=None, metavar="N",
                    help="with --triton-rows: time only the first N configurations (the likeliest first)")
    args = ap.parse_args(argv)
    if args.triton_rows_limit is not None and args.triton_rows_limit < 1:
        ap.error(f"--triton-rows-limit must be >= 1, got {args.triton_rows_limit}")
    if args.tf32:
        torch.backends.cuda.matmul.allow_tf32 = True
    if args.threads:
        torch.set_num_threads(args.threads)
    dev = torch.device(args.device)
    policy = ForceDiffusionPolicy(DiffusionConfig(arch=args.arch)).to(dev).eval()
    # the same network read as a distilled student: the rate does not depend on the weights
    student = ForceDiffusionPolicy(DiffusionConfig(arch=args.arch, objective="consistency")).to(dev).eval()
    params = sum(p.numel() for p in policy.parameters())
    sync = torch.cuda.synchronize if dev.type == "cuda" else (lambda: None)
    print(f"machine: {machine_name(args.device)}; torch {torch.__version__}; {args.arch} net, {params:,} parameters, "
          f"{policy.cfg.steps}-step DDPM, tf32={args.tf32}")
    print("| batch | sampler | mode | chains/s | actions/s |")
    print("|---:|---|---|---:|---:|")
    for b in args.batch:
        obs = torch.randn(b, 36, device=dev)
        mode = torch.randint(0, 2, (b,), device=dev)
        rows = [("ddpm", None, 0.0), ("ddim", args.ddim_steps, 0.0)]
        if args.eta > 0:
            rows.append(("ddim", args.ddim_steps, args.eta))
        rows += [("consistency", k, 0.0) for k in args.consistency_steps]
        for sampler, steps, eta in rows:
            pol = student if sampler == "consistency" else policy
            with torch.inference_mode():
                def run(o=obs, m=mode, smp=sampler, k=steps, e=eta, p=pol):
                    return p.sample(o, m, sampler=smp, steps=k, eta=e)

                rate = _time(run, sync)
            label = {"ddpm": "DDPM-50", "ddim": f"DDIM-{steps}" + (f", eta {eta:g}" if eta else ""),
                     "consistency": f"consistency-{steps} (distilled)"}[sampler]
            print(f"| {b} | {label} | eager | {rate:,.1f} | {rate * b:,.0f} |")
            if args.compile and sampler == "ddpm" and args.arch == "fc":
                _compiled_rows(policy, obs, mode, label, sync)
            if args.triton_cols and sampler == "ddpm" and args.arch == "fc" and b == 1 and dev.type == "cuda":
                _triton_rows(policy, obs, mode, args.triton_cols, sync)
            if args.triton_rows and sampler == "ddpm" and args.arch == "fc" and b > 1 and dev.type == "cuda":
                _triton_batch_rows(policy, obs, mode, sync, args.triton_rows_limit)
            if dev.type == "cuda":
                graph = torch.cuda.CUDAGraph()
                s_obs, s_mode = obs.clone(), mode.clone()
                stream = torch.cuda.Stream()
                stream.wait_stream(torch.cuda.current_stream())
                with torch.cuda.stream(stream), torch.no_grad():
                    for _ in range(3):
                        pol.sample(s_obs, s_mode, sampler=sampler, steps=steps, validate=False, eta=eta)
                torch.cuda.current_stream().wait_stream(stream)
                with torch.no_grad(), torch.cuda.graph(graph):
                    out = pol.sample(s_obs, s_mode, sampler=sampler, steps=steps, validate=False, eta=eta)
                rate = _time(graph.replay, sync)
                assert out.shape == (b, 6)
                print(f"| {b} | {label} | CUDA graph | {rate:,.1f} | {rate * b:,.0f} |")
                if args.bf16:
                    _bf16_row(pol, s_obs, s_mode, sampler, steps, label, sync, eta)


if __name__ == "__main__":
    run_recipe(main)
