"""Benchmark (not a test): controlled 1 ms physics steps per second on the CPU, controller in the
loop, for several world counts. Prints a Markdown table with the machine named.

    python recipes/bench_sim.py --num-envs 1 8 64 --steps 1000
"""

from __future__ import annotations

import argparse
import time

import torch

from sidiff.machine import machine_name
from sidiff.sim import PegInHoleSim


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--num-envs", type=int, nargs="+", default=[1, 8, 64])
    ap.add_argument("--steps", type=int, default=1000, help="timed 1 ms steps per size")
    ap.add_argument("--shape", default="cuboid")
    ap.add_argument("--threads", type=int, default=1, help="torch intra-op threads")
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    print(f"machine: {machine_name()}, torch {torch.__version__}, {args.threads} torch thread(s)")
    print("| worlds | steps/s per world | env-steps/s total | real-time factor |")
    print("|---:|---:|---:|---:|")
    for n in args.num_envs:
        sim = PegInHoleSim(args.shape, num_envs=n)
        off = torch.zeros(n, 2, dtype=torch.float64)
        off[1::2, 0] = 3e-3  # half the worlds in contact on the surface, half inserting
        sim.reset(off)
        sim.shift_desired_along_z(-0.02)
        f = torch.zeros(n, 6, dtype=torch.float64)
        f[:, 2] = -5.0
        for _ in range(50):
            sim.control_step(f)
        t = time.perf_counter()
        for _ in range(args.steps):
            sim.control_step(f)
        dt = time.perf_counter() - t
        rate = args.steps / dt
        print(f"| {n} | {rate:,.0f} | {rate * n:,.0f} | {rate * sim.dt:.2f} |")


if __name__ == "__main__":
    main()
