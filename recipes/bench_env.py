"""Benchmark (not a test): PegInHoleEnv throughput in controlled 1 ms env-steps/s (policy ticks x
decimation x worlds), zero-action policy; CPU (MuJoCo C backend) or CUDA (MuJoCo Warp).

    python recipes/bench_env.py --num-envs 1 8 32 --ticks 100
    python recipes/bench_env.py --device cuda --num-envs 1 1024 4096 --ticks 50
"""

from __future__ import annotations

import argparse
import time

import torch
from tensordict import TensorDict

from sidiff.cli import run_recipe
from sidiff.env import PegInHoleEnv
from sidiff.machine import machine_name


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--num-envs", type=int, nargs="+", default=[1, 8, 32])
    ap.add_argument("--ticks", type=int, default=100, help="timed policy ticks per size")
    ap.add_argument("--shape", default="cuboid")
    ap.add_argument("--device", default="cpu", help="cpu (MuJoCo C) or cuda[:k] (MuJoCo Warp)")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    cuda = args.device.startswith("cuda")
    sync = torch.cuda.synchronize if cuda else (lambda: None)
    print(f"machine: {machine_name(args.device)}, torch {torch.__version__}, device {args.device}")
    print("| worlds | policy ticks/s | env-steps/s (1 ms) | CUDA graph |")
    print("|---:|---:|---:|---|")
    for n in args.num_envs:
        env = PegInHoleEnv(args.shape, num_envs=n, seed=0, device=args.device)
        env.reset()
        act = TensorDict({"action": torch.zeros(n, 6, device=args.device)}, [n], device=args.device)
        for _ in range(5):
            env.step(act)
        sync()
        t = time.perf_counter()
        for _ in range(args.ticks):
            env.step(act)
        sync()
        rate = args.ticks / (time.perf_counter() - t)
        graph = getattr(env.sim, "graph_used", "off")
        print(f"| {n} | {rate:,.1f} | {rate * env.decimation * n:,.0f} | {graph} |", flush=True)
        del env
        if cuda:
            torch.cuda.empty_cache()


if __name__ == "__main__":
    run_recipe(main)
