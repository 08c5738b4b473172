"""The one-kernel Triton DDPM chain (sidiff.triton_chain) against the eager chain.

On the CPU the kernel runs under Triton's interpreter (TRITON_INTERPRET=1, read when the module is
imported, so in a subprocess) with a grid of one program; on a GPU (marker ``gpu``) with the default grid
of 64 programs and their grid barriers, eager and replayed from a CUDA graph.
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
    from sidiff.triton_chain import check_grid, fused_ddpm_triton

    dev = torch.device(DEVICE)
    torch.manual_seed(0)
    pol = ForceDiffusionPolicy(DiffusionConfig()).eval()
    with torch.no_grad():  # away from the initialisation, with normalisation statistics that matter
        for p in pol.parameters():
            p.add_(torch.randn_like(p) * 0.02)
        pol.set_normalization(torch.randn(256, 36) * 3 + 1, torch.randn(256, 6) * 5 - 2, torch.randint(0, 2, (256,)))
    pol = pol.to(dev)
    f = fused_ddpm_triton(pol, cols=COLS)
    worst = 0.0
    for seed, m in ((3, 0), (4, 1), (5, 1)):  # again and again: the barrier counter must reset itself
        obs = torch.randn(1, 36, device=dev) * 3
        mode = torch.tensor([m], device=dev)
        got = f(obs, mode, generator=torch.Generator(dev).manual_seed(seed))
        with torch.no_grad():
            ref = pol.sample(obs, mode, sampler="ddpm", generator=torch.Generator(dev).manual_seed(seed))
        assert got.shape == (1, 6) and torch.isfinite(got).all()
        assert ref.abs().max() > 0.5  # a real output, not a near-zero one
        worst = max(worst, float((got - ref).abs().max()))
    assert worst < 1e-4, worst
    try:
        f(torch.zeros(2, 36, device=dev))
    except ValueError as exc:
        assert "(2, 36)" in str(exc), exc
    else:
        raise AssertionError("batch 2 accepted")
    for bad in (3, 0, 1024):
        try:
            check_grid(512, bad, dev)
        except ValueError as exc:
            assert str(bad) in str(exc), exc
        else:
            raise AssertionError(f"cols={bad} accepted")
    print("max deviation", worst)
""")


def _run(device: str, cols: int, interpret: bool) -> str:
    env = dict(os.environ)
    if interpret:
        env["TRITON_INTERPRET"] = "1"
    code = _CHECK.replace("DEVICE", repr(device)).replace("COLS", str(cols))
    res = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, res.stdout + res.stderr
    return res.stdout


def test_the_one_kernel_chain_equals_the_eager_chain_in_the_interpreter():
    out = _run("cpu", 512, interpret=True)  # one program owns every column: the barriers pass at once
    assert "max deviation" in out


def test_a_policy_the_kernel_cannot_run_is_refused():
    from sidiff.diffusion import DiffusionConfig, ForceDiffusionPolicy
    from sidiff.triton_chain import fused_ddpm_triton

    with pytest.raises(ValueError, match="transformer"):
        fused_ddpm_triton(ForceDiffusionPolicy(DiffusionConfig(arch="transformer")))
    with pytest.raises(ValueError, match="hidden width"):
        fused_ddpm_triton(ForceDiffusionPolicy(DiffusionConfig(hidden_dim=384)))


@pytest.mark.gpu
def test_the_one_kernel_chain_equals_the_eager_chain_on_the_gpu():
    _run("cuda", 8, interpret=False)


@pytest.mark.gpu
def test_the_one_kernel_chain_replays_from_a_cuda_graph():
    from sidiff.diffusion import DiffusionConfig, ForceDiffusionPolicy
    from sidiff.triton_chain import fused_ddpm_triton

    dev = torch.device("cuda")
    torch.manual_seed(1)
    pol = ForceDiffusionPolicy(DiffusionConfig()).eval()
    with torch.no_grad():
        for p in pol.parameters():
            p.add_(torch.randn_like(p) * 0.02)
    pol = pol.to(dev)
    f = fused_ddpm_triton(pol)
    obs, mode = torch.randn(1, 36, device=dev), torch.tensor([1], device=dev)
    a, z = torch.zeros(1, 6, device=dev), torch.zeros(50, 1, 6, device=dev)
    f(obs, mode, noise=(a, z))  # compiles
    graph = torch.cuda.CUDAGraph()
    with torch.cuda.graph(graph):
        out = f(obs, mode, noise=(a, z), validate=False)
    for seed in (11, 12, 13):
        gen = torch.Generator(dev).manual_seed(seed)  # the draws of sample(), in its order: a_N, then z
        a.copy_(torch.randn(1, 6, device=dev, generator=gen))
        z.copy_(torch.randn(50, 1, 6, device=dev, generator=gen))
        graph.replay()
        with torch.no_grad():
            ref = pol.sample(obs, mode, sampler="ddpm", generator=torch.Generator(dev).manual_seed(seed))
        assert float((out - ref).abs().max()) < 1e-4
