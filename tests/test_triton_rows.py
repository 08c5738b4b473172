"""The one-kernel Triton DDPM chain for a batch (sidiff.triton_rows) against the eager chain.

On the CPU the kernel runs under Triton's interpreter (TRITON_INTERPRET=1, read when the module is
imported, so in a subprocess) on a small net in float32 (the interpreter's bfloat16 products are not
usable); on a GPU (marker ``gpu``) on the full-size net in bfloat16 and TF32, eager and replayed from a
CUDA graph.
"""

import os
import subprocess
import sys
import textwrap

import pytest
import torch

pytest.importorskip("triton")  # a dependency of torch on Linux and in the dev extra

_CHECK = textwrap.dedent("""
    import torch
    from sidiff.diffusion import DiffusionConfig, ForceDiffusionPolicy
    from sidiff.triton_rows import fused_ddpm_rows

    dev = torch.device(DEVICE)
    torch.manual_seed(0)
    pol = ForceDiffusionPolicy(DiffusionConfig(embed_dim=EMBED, hidden_dim=HIDDEN)).eval()
    with torch.no_grad():  # away from the initialisation, with normalisation statistics that matter
        for p in pol.parameters():
            p.add_(torch.randn_like(p) * 0.05)
        pol.set_normalization(torch.randn(256, 36) * 3 + 1, torch.randn(256, 6) * 5 - 2, torch.randint(0, 2, (256,)))
    pol = pol.to(dev)
    for dtype, prec, tol in CASES:
        f = fused_ddpm_rows(pol, block_rows=BM, block_n=BN, block_k=BK, dtype=dtype, precision=prec)
        for seed, b in ((3, BATCH), (4, 1)):  # a batch that leaves the last program part empty, and one row
            obs = torch.randn(b, 36, device=dev) * 3
            mode = torch.randint(0, 2, (b,), device=dev)
            got = f(obs, mode, generator=torch.Generator(dev).manual_seed(seed))
            with torch.no_grad():
                ref = pol.sample(obs, mode, sampler="ddpm", generator=torch.Generator(dev).manual_seed(seed))
            assert got.shape == (b, 6) and torch.isfinite(got).all()
            assert ref.abs().max() > 0.5  # a real output, not a near-zero one
            err = (got - ref).abs()
            print(dtype, prec, b, "max deviation", float(err.max()), "mean", float(err.mean()))
            assert float(err.mean()) < tol, (dtype, prec, float(err.mean()))
    try:
        f(torch.zeros(2, 36, device=dev), torch.zeros(2, dtype=torch.long, device=dev),
          noise=(torch.zeros(2, 6, device=dev), torch.zeros(3, 2, 6, device=dev)))
    except ValueError as exc:
        assert "(3, 2, 6)" in str(exc), exc
    else:
        raise AssertionError("wrongly shaped noise accepted")
    print("checked")
""")


def _run(device: str, cases: str, *, embed: int, hidden: int, bm: int, bn: int, bk: int, batch: int,
         interpret: bool) -> str:
    env = dict(os.environ)
    if interpret:
        env["TRITON_INTERPRET"] = "1"
    code = _CHECK
    for key, val in (("DEVICE", repr(device)), ("CASES", cases), ("EMBED", str(embed)), ("HIDDEN", str(hidden)),
                     ("BATCH", str(batch)), ("BM", str(bm)), ("BN", str(bn)), ("BK", str(bk))):
        code = code.replace(key, val)
    res = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=900)
    assert res.returncode == 0, res.stdout + res.stderr
    assert "checked" in res.stdout
    print(res.stdout)  # the deviations, shown with pytest -rA
    return res.stdout


def test_the_batch_kernel_equals_the_eager_chain_in_the_interpreter():
    # 37 rows in programs of 16: the third program has 5 rows and 11 masked ones
    out = _run("cpu", '((torch.float32, "ieee", 1e-4),)', embed=32, hidden=64, bm=16, bn=32, bk=16, batch=37,
               interpret=True)
    assert "max deviation" in out


def test_settings_the_batch_kernel_cannot_run_are_refused():
    from sidiff.diffusion import DiffusionConfig, ForceDiffusionPolicy
    from sidiff.triton_rows import fused_ddpm_rows

    pol = ForceDiffusionPolicy(DiffusionConfig())
    with pytest.raises(ValueError, match="transformer"):
        fused_ddpm_rows(ForceDiffusionPolicy(DiffusionConfig(arch="transformer")))
    with pytest.raises(ValueError, match="consistency"):
        fused_ddpm_rows(ForceDiffusionPolicy(DiffusionConfig(objective="consistency")))
    with pytest.raises(ValueError, match="hidden width"):
        fused_ddpm_rows(ForceDiffusionPolicy(DiffusionConfig(hidden_dim=384)))
    with pytest.raises(ValueError, match="block_rows.*24"):
        fused_ddpm_rows(pol, block_rows=24)
    with pytest.raises(ValueError, match="block_n = 1024"):
        fused_ddpm_rows(pol, block_n=1024)
    with pytest.raises(ValueError, match="float16"):
        fused_ddpm_rows(pol, dtype=torch.float16)
    with pytest.raises(ValueError, match="'fp8'"):
        fused_ddpm_rows(pol, precision="fp8")
    f = fused_ddpm_rows(pol, dtype=torch.float32, precision="ieee")
    with pytest.raises(ValueError, match=r"\(36,\)"):
        f(torch.zeros(36))
    # the default tiles (256 wide for bf16) narrow to a smaller net; a tile given explicitly is kept and checked
    fused_ddpm_rows(ForceDiffusionPolicy(DiffusionConfig(embed_dim=32, hidden_dim=64)))
    with pytest.raises(ValueError, match="block_n = 256 must divide the hidden width 64"):
        fused_ddpm_rows(ForceDiffusionPolicy(DiffusionConfig(embed_dim=32, hidden_dim=64)), block_n=256)


@pytest.mark.gpu
def test_the_batch_kernel_equals_the_eager_chain_on_the_gpu():
    # the full-size net; 1,000 rows in programs of 32 (the last one part empty). bf16 operands deviate by
    # about torch's bf16 autocast (0.025 N mean at batch 4,096, docs/benchmarks.md)
    _run("cuda", '((torch.bfloat16, "tf32", 0.1), (torch.float32, "tf32", 0.02), (torch.float32, "ieee", 1e-4))',
         embed=128, hidden=512, bm=32, bn=64, bk=64, batch=1000, interpret=False)


@pytest.mark.gpu
def test_the_batch_kernel_replays_from_a_cuda_graph():
    from sidiff.diffusion import DiffusionConfig, ForceDiffusionPolicy
    from sidiff.triton_rows import fused_ddpm_rows

    dev = torch.device("cuda")
    torch.manual_seed(1)
    pol = ForceDiffusionPolicy(DiffusionConfig()).eval()
    with torch.no_grad():
        for p in pol.parameters():
            p.add_(torch.randn_like(p) * 0.02)
    pol = pol.to(dev)
    f = fused_ddpm_rows(pol, dtype=torch.float32, precision="ieee")
    b = 256
    obs, mode = torch.randn(b, 36, device=dev), torch.randint(0, 2, (b,), device=dev)
    a, z = torch.zeros(b, 6, device=dev), torch.zeros(50, b, 6, device=dev)
    f(obs, mode, noise=(a, z))  # compiles and allocates the scratch
    graph = torch.cuda.CUDAGraph()
    with torch.cuda.graph(graph):
        out = f(obs, mode, noise=(a, z), validate=False)
    for seed in (11, 12, 13):
        gen = torch.Generator(dev).manual_seed(seed)  # the draws of sample(), in its order: a_N, then z
        a.copy_(torch.randn(b, 6, device=dev, generator=gen))
        z.copy_(torch.randn(50, b, 6, device=dev, generator=gen))
        graph.replay()
        with torch.no_grad():
            ref = pol.sample(obs, mode, sampler="ddpm", generator=torch.Generator(dev).manual_seed(seed))
        assert float((out - ref).abs().max()) < 1e-3


def test_make_actor_refuses_a_triton_chain_it_cannot_run():
    from sidiff.diffusion import DiffusionConfig, ForceDiffusionPolicy, make_actor

    pol = ForceDiffusionPolicy(DiffusionConfig()).eval()
    with pytest.raises(ValueError, match="'fp8'"):
        make_actor(pol, triton="fp8")
    with pytest.raises(ValueError, match="compile"):
        make_actor(pol, triton="bf16", compile=True)
    with pytest.raises(ValueError, match="sampler='ddim'"):
        make_actor(pol, triton="bf16", sampler="ddim", steps=10)
    with pytest.raises(ValueError, match="CUDA, got a policy on cpu"):
        make_actor(pol, triton="bf16")
