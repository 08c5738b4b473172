"""Benchmark (not a test): PegInHoleEnv throughput in controlled 1 ms env-steps/s (policy ticks x
decimation x worlds), zero-action policy; CPU (MuJoCo C backend) or CUDA (MuJoCo Warp). With ``--policy``
the named method (a checkpoint folder or a registered teacher) acts on every tick instead: the policy-in-the-
loop rate, resets included, with the memory the card holds per world.

    python recipes/bench_env.py --num-envs 1 8 32 --ticks 100
    python recipes/bench_env.py --device cuda --num-envs 1 1024 4096 --ticks 50
    python recipes/bench_env.py --device cuda --num-envs 4096 --ticks 50 --policy checkpoints/sidiff-cuboid
    python recipes/bench_env.py --device cuda --num-envs 4096 --ticks 50 \
        --policy checkpoints/sidiff-cuboid --triton bf16 --split   # + policy and env times apart
    python recipes/bench_env.py --device cuda --num-envs 4096 --ticks 20 --policy push-down \
        --graph off --profile 5   # + where the env's tick goes: Warp (physics) against torch kernels
    python recipes/bench_env.py --device cuda --num-envs 16384 --ticks 20 --policy push-down \
        --set contact.iterations=8   # another scene: here the solver's Newton iterations capped at 8
    python recipes/bench_env.py --device cuda --num-envs 16384 32768 --ticks 20 --newton-fk   # the A/B
        # baseline: Newton's forward kinematics kept after every step (skipped by default)

``--profile K`` runs K more env steps under ``torch.profiler`` (the policy's call outside it) and prints the
device time per tick by kind of kernel: Warp's (MuJoCo Warp's physics and collision, the backend's own), and
torch's (the controller, sensing and bookkeeping), with the busiest kernels. ``--graph off`` keeps every
launch visible and apart; under a CUDA graph the totals stand but the profiler may see the graph only. On
the CPU the same table lists torch's operators by CPU time.
"""

from __future__ import annotations

import argparse
import sys
import time

import torch
from tensordict import TensorDict

from sidiff.cli import add_scene_args, non_negative_int, run_recipe, scene_from_args, scene_info, scene_label
from sidiff.diffusion import TRITON_PRECISIONS
from sidiff.env import PegInHoleEnv
from sidiff.machine import machine_name
from sidiff.policies import make_policy, policy_schedule
from sidiff.sim import GRAPH_MODES, resolve_backend, resolve_fused


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--num-envs", type=int, nargs="+", default=[1, 8, 32])
    ap.add_argument("--ticks", type=int, default=100, help="timed policy ticks per size")
    ap.add_argument("--shape", default="cuboid")
    ap.add_argument("--device", default="cpu", help="cpu (MuJoCo C) or cuda[:k] (MuJoCo Warp)")
    ap.add_argument("--policy", default=None,
                    help="a method acting on every tick (checkpoint folder, teacher-r, ...); default: zero actions")
    ap.add_argument("--triton", choices=TRITON_PRECISIONS, default=None,
                    help="with a DDPM checkpoint as --policy on CUDA: its 50-step chain as one Triton kernel for "
                         "the batch (sidiff.triton_rows) with bf16, TF32 or IEEE float32 trunk products")
    ap.add_argument("--split", action="store_true",
                    help="with --policy: after the timed ticks, time the policy call and the env's step-and-reset "
                         "apart (a device sync between them) and print the milliseconds of each per tick")
    ap.add_argument("--graph", choices=GRAPH_MODES, default="auto",
                    help="how a tick uses CUDA graphs on MuJoCo Warp (default auto; off: eager launches)")
    ap.add_argument("--fused", action=argparse.BooleanOptionalAction, default=None,
                    help="the controller and sensing as two Warp kernels a physics step (sidiff.sim.fused); "
                         "default: on with MuJoCo Warp on CUDA; --no-fused: the torch step")
    ap.add_argument("--newton-fk", action="store_true",
                    help="MuJoCo Warp: keep Newton's forward kinematics after every physics step (its body poses, "
                         "which nothing reads; default: skipped, sidiff.sim.backend.skip_newton_fk): the A/B baseline")
    ap.add_argument("--profile", type=non_negative_int, default=0, metavar="K",
                    help="after the timed ticks, profile K env steps and print the device time by kind of kernel")
    add_scene_args(ap)
    args = ap.parse_args(argv)
    try:
        scene = scene_from_args(args)
    except ValueError as exc:
        ap.error(str(exc))
    if args.triton is not None and (args.policy is None or not args.device.startswith("cuda")):
        ap.error(f"--triton {args.triton} needs a checkpoint as --policy and a cuda --device, got --policy "
                 f"{args.policy} --device {args.device}")
    torch.set_num_threads(1)
    cuda = args.device.startswith("cuda")
    sync = torch.cuda.synchronize if cuda else (lambda: None)
    backend = "warp" if args.fused else "auto"  # --fused on the CPU: MuJoCo Warp on Warp's CPU device
    try:
        fused = resolve_fused(args.fused, backend, args.device)
    except ValueError as exc:
        ap.error(str(exc))
    warp = resolve_backend(backend, args.device) == "warp"
    if args.newton_fk and not warp:
        ap.error("--newton-fk needs MuJoCo Warp: a cuda --device, or --fused on the CPU")
    print(f"machine: {machine_name(args.device)}, torch {torch.__version__}, device {args.device}")
    print(f"policy: {args.policy or 'zero actions'}" + (f", one Triton kernel ({args.triton})" if args.triton else "")
          + (", fused controller and sensing (two Warp kernels a step)" if fused else ", the torch step")
          + ((", Newton's FK after each step" if args.newton_fk else ", Newton's FK skipped")
             if warp else ""))
    if scene is not None:
        print(f"scene: {scene_label(scene_info(args))}")
    print("| worlds | policy ticks/s | env-steps/s (1 ms) | CUDA graph | peak CUDA memory per world [kB] |")
    print("|---:|---:|---:|---|---:|")
    schedule = "two_stage" if args.policy is None else policy_schedule(args.policy)
    t_run = time.perf_counter()
    for n in args.num_envs:
        if cuda:
            torch.cuda.reset_peak_memory_stats()
        t_build = time.perf_counter()
        env = PegInHoleEnv(args.shape, num_envs=n, seed=0, device=args.device, schedule=schedule, graph=args.graph,
                           scene_cfg=scene, backend=backend, fused=fused, newton_fk=args.newton_fk)
        td = env.reset()
        if args.policy is None:
            act = TensorDict({"action": torch.zeros(n, 6, device=args.device)}, [n], device=args.device)

            def tick(_td, a=act, e=env):
                e.step(a)
                return _td
        else:
            policy = make_policy(args.policy, env, sampling={"triton": args.triton} if args.triton else None)

            def tick(_td, p=policy, e=env):
                return e.step_and_maybe_reset(p(_td))[1]
        with torch.inference_mode():
            for _ in range(5):
                td = tick(td)
            sync()
            t = time.perf_counter()
            t_setup = t - t_build
            for _ in range(args.ticks):
                td = tick(td)
            sync()
        rate = args.ticks / (time.perf_counter() - t)
        split = _split_ticks(policy, env, td, args.ticks, sync) if args.split and args.policy else None
        graph = getattr(env.sim, "graph_used", "off")
        mem = f"{torch.cuda.max_memory_allocated() / n / 1024:,.0f}" if cuda else "-"
        print(f"| {n} | {rate:,.1f} | {rate * env.decimation * n:,.0f} | {graph} | {mem} |", flush=True)
        # to stderr, so the table stays one block: where a slow run's time went (build, compile and capture
        # against the timed ticks), seconds since the bench began
        print(f"  {n} worlds: build, reset and 5 warm-up ticks {t_setup:.1f} s; row done "
              f"{time.perf_counter() - t_run:.1f} s into the run", file=sys.stderr, flush=True)
        if split:
            print(f"  {n} worlds, per tick with a sync between: policy {split[0]:.2f} ms, env step and resets "
                  f"{split[1]:.2f} ms", flush=True)
        if args.profile:
            act_fn = (lambda _td, a=act: _td.set("action", a["action"])) if args.policy is None else policy
            print(profile_env(env, td, act_fn, args.profile, cuda, sync), flush=True)
        del env
        if cuda:
            torch.cuda.empty_cache()
    print(f"  all rows done {time.perf_counter() - t_run:.1f} s into the run (what a caller's wall adds is the "
          "import and the process's exit)", file=sys.stderr, flush=True)


def _split_ticks(policy, env, td, ticks: int, sync) -> tuple[float, float]:
    """Milliseconds per tick of the policy call and of the env's step-and-reset, timed apart."""
    t_pol = t_env = 0.0
    with torch.inference_mode():
        for _ in range(ticks):
            sync()
            t0 = time.perf_counter()
            td = policy(td)
            sync()
            t1 = time.perf_counter()
            td = env.step_and_maybe_reset(td)[1]
            sync()
            t_pol, t_env = t_pol + t1 - t0, t_env + time.perf_counter() - t1
    return 1e3 * t_pol / ticks, 1e3 * t_env / ticks


def kernel_kind(name: str) -> str:
    """``"warp"`` for a Warp kernel (MuJoCo Warp's physics, the backend's own kernels: Warp names them
    ``<function>_cuda_kernel_forward``), else ``"torch"`` (ATen, cuBLAS, cuSOLVER, Triton)."""
    return "warp" if "_cuda_kernel_" in name else "torch"


def profile_env(env, td, act_fn, ticks: int, cuda: bool, sync) -> str:
    """A Markdown report of ``ticks`` env steps under ``torch.profiler``: wall and device milliseconds per
    tick, device time and launches by kernel kind (:func:`kernel_kind`), the ten busiest kernels (CUDA);
    the ten busiest operators by CPU time (CPU). The policy's call (``act_fn``) runs outside the profile."""
    from torch.profiler import ProfilerActivity, profile

    acts = [ProfilerActivity.CPU] + ([ProfilerActivity.CUDA] if cuda else [])
    wall = 0.0
    with torch.inference_mode(), profile(activities=acts) as prof:
        for _ in range(ticks):
            td = act_fn(td)
            sync()
            t0 = time.perf_counter()
            td = env.step_and_maybe_reset(td)[1]
            sync()
            wall += time.perf_counter() - t0
    rows = prof.key_averages()
    lines = [f"  profile of {ticks} env steps at {env.num_envs} worlds: {1e3 * wall / ticks:.2f} ms a tick (wall)"]
    if cuda:
        kernels = [r for r in rows if str(r.device_type).endswith("CUDA") and r.self_device_time_total > 0]
        by = {"warp": [0.0, 0], "torch": [0.0, 0]}
        for r in kernels:
            k = by[kernel_kind(r.key)]
            k[0] += r.self_device_time_total
            k[1] += r.count
        busy = sum(v[0] for v in by.values())
        lines.append(f"  device busy {busy / 1e3 / ticks:.2f} ms a tick; " + "; ".join(
            f"{k} kernels {v[0] / 1e3 / ticks:.2f} ms ({100 * v[0] / max(busy, 1e-9):.0f} %), "
            f"{v[1] / ticks:.0f} launches" for k, v in by.items()) + " per tick")
        lines.append("  | kernel | kind | ms a tick | launches a tick |")
        lines.append("  |---|---|---:|---:|")
        for r in sorted(kernels, key=lambda r: r.self_device_time_total, reverse=True)[:10]:
            lines.append(f"  | {r.key[:90]} | {kernel_kind(r.key)} | {r.self_device_time_total / 1e3 / ticks:.3f} | "
                         f"{r.count / ticks:.1f} |")
    else:
        lines.append("  | operator | CPU ms a tick (self) | calls a tick |")
        lines.append("  |---|---:|---:|")
        for r in sorted(rows, key=lambda r: r.self_cpu_time_total, reverse=True)[:10]:
            lines.append(f"  | {r.key[:90]} | {r.self_cpu_time_total / 1e3 / ticks:.3f} | {r.count / ticks:.1f} |")
    return "\n".join(lines)


if __name__ == "__main__":
    run_recipe(main)
