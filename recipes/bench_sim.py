"""Benchmark (not a test): controlled 1 ms physics steps per second, controller in the loop, for several
world counts. CPU: MuJoCo C; CUDA: MuJoCo Warp, eager and with CUDA graphs of the policy tick
(``PegInHoleSimWarp(graph=...)``). Prints a Markdown table with the machine named; on CUDA each graph row
also gives the largest depth difference to an eager twin stepped alongside with the same commands.

    python recipes/bench_sim.py --num-envs 1 8 64 --ticks 100
    python recipes/bench_sim.py --device cuda --num-envs 1 4096 16384 --graph off whole split
    python recipes/bench_sim.py --device cuda --num-envs 4096 16384 --graph whole --placement press --warmup 30 \
        --ticks 20 --no-fused  # every peg pressed onto the board, the torch step (default: sidiff.sim.fused)

``--placement half`` (default): half the worlds 3 mm off the hole on the surface, half over it, the desired pose
20 mm below the start and F_ff,z = -5 N. ``press``: every world 3 mm off along x, the desired pose at the start,
F_ff,z = -7 N (contact-loaded). ``protocol``: the placements the env draws for a trial (uniform over the
task's 5 mm disk, seed 0) with the scene's per-trial pose errors, the desired pose at the start, F_ff,z =
-7 N: what ``bench_env.py --policy push-down`` simulates, without the env layer (TensorDicts, sensing,
termination), so the two rows at one world count separate the env's own cost from the contact work.
On CUDA the fused step (the default there) is timed; ``--no-fused`` times the torch step. The eager twin
is always the torch step.
"""

from __future__ import annotations

import argparse
import time

import torch

from sidiff.cli import run_recipe
from sidiff.config import load_task_config
from sidiff.machine import machine_name
from sidiff.placement import sample_offsets, sample_pose_errors
from sidiff.sim import PegInHoleSim, resolve_fused


def _make(shape: str, n: int, device: str, graph: str, placement: str = "half", fused: bool = False):
    if device.startswith("cuda"):
        from sidiff.sim import PegInHoleSimWarp  # noqa: PLC0415

        sim = PegInHoleSimWarp(shape, num_envs=n, device=device, graph=graph, fused=fused)
    else:
        sim = PegInHoleSim(shape, num_envs=n)
    off = torch.zeros(n, 2, dtype=torch.float64)
    if placement == "press":  # every peg on the surface
        off[:, 0] = 3e-3
        sim.reset(off)
    elif placement == "protocol":  # the env's draws for a trial, seed 0
        g = torch.Generator().manual_seed(0)
        off = sample_offsets(n, load_task_config().max_offset, g)
        err = sample_pose_errors(n, sim.cfg.pose_error, g)
        sim.reset(off, pose_error=err.to(sim.p_des.device, sim.p_des.dtype))
    else:
        off[1::2, 0] = 3e-3  # half the worlds in contact on the surface, half inserting
        sim.reset(off)
        sim.shift_desired_along_z(-0.02)
    return sim


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--num-envs", type=int, nargs="+", default=[1, 8, 64])
    ap.add_argument("--ticks", type=int, default=100, help="timed policy ticks (decimation x 1 ms) per size")
    ap.add_argument("--shape", default="cuboid")
    ap.add_argument("--threads", type=int, default=1, help="torch intra-op threads")
    ap.add_argument("--device", default="cpu", help="cpu (MuJoCo C) or cuda[:k] (MuJoCo Warp)")
    ap.add_argument("--repeats", type=int, default=1,
                    help="time this many runs of --ticks in a row and report the fastest (robust to a busy machine)")
    ap.add_argument("--graph", nargs="+", default=["off"], choices=["off", "whole", "split", "auto"],
                    help="CUDA: PegInHoleSimWarp graph modes to time")
    ap.add_argument("--placement", choices=("half", "press", "protocol"), default="half",
                    help="half: half the worlds on the surface, half inserting (default); press: all on the "
                    "surface; protocol: the env's trial draws with pose errors, pushed down")
    ap.add_argument("--warmup", type=int, default=5, help="untimed ticks first (kernel loads, capture; default 5)")
    ap.add_argument("--fused", action=argparse.BooleanOptionalAction, default=None,
                    help="CUDA: time the fused step (sidiff.sim.fused; the default there) or, with --no-fused, the "
                         "torch step; the eager twin keeps the torch step")
    args = ap.parse_args(argv)
    if args.warmup < 1:
        raise ValueError(f"--warmup must be >= 1, got {args.warmup}")
    if args.ticks < 1 or args.repeats < 1:
        raise ValueError(f"--ticks and --repeats must be >= 1, got {args.ticks} and {args.repeats}")
    torch.set_num_threads(args.threads)
    cuda = args.device.startswith("cuda")
    modes = args.graph if cuda else ["off"]
    fused = cuda and resolve_fused(args.fused, "warp", args.device)  # MuJoCo C on the CPU: the torch step
    print(f"machine: {machine_name(args.device)}, torch {torch.__version__}, device {args.device}, "
          f"{'MuJoCo Warp' if cuda else 'MuJoCo C'}, placement {args.placement}"
          + ((", fused step" if fused else ", the torch step") if cuda else ""))
    print("| worlds | mode | steps/s per world | env-steps/s total | real-time factor | max depth diff to eager [m] |")
    print("|---:|---|---:|---:|---:|---:|")
    sync = torch.cuda.synchronize if cuda else (lambda: None)
    for n in args.num_envs:
        for mode in modes:
            try:
                sim = _make(args.shape, n, args.device, mode, args.placement, fused)
                twin = _make(args.shape, n, args.device, "off", args.placement) if mode != "off" or fused else None
            except Exception as exc:  # noqa: BLE001 - a benchmark reports and goes on with the next size
                print(f"| {n} | {mode} | failed: {type(exc).__name__}: {str(exc)[:100]} | | | |")
                continue
            f = torch.zeros(n, 6, dtype=sim.p_des.dtype, device=sim.p_des.device)
            f[:, 2] = -5.0 if args.placement == "half" else -7.0
            dec = sim.cfg.controller.decimation
            for _ in range(args.warmup):  # the first ticks load kernels and capture the graph
                sim.policy_step(f)
            sync()
            rate = 0.0
            for _ in range(args.repeats):
                t = time.perf_counter()
                for _ in range(args.ticks):
                    sim.policy_step(f)
                sync()
                rate = max(rate, args.ticks * dec / (time.perf_counter() - t))
            diff = ""
            if twin is not None:
                for _ in range(args.warmup + args.ticks * args.repeats):
                    twin.policy_step(f)
                diff = f"{float((sim.depth() - twin.depth()).abs().max()):.2e}"
            used = getattr(sim, "graph_used", mode)
            label = (mode if used == mode else f"{mode} -> {used}") + (", fused" if sim.fused is not None else "")
            print(f"| {n} | {label} | {rate:,.0f} | {rate * n:,.0f} | {rate * sim.dt:.2f} | {diff} |", flush=True)
            del sim, twin
            if cuda:
                torch.cuda.empty_cache()


if __name__ == "__main__":
    run_recipe(main)
