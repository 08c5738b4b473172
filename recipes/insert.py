"""Main job (until the policy lands): a short simulated insertion on the CPU that reports the depth
reached, the forces seen and the time taken.

    python recipes/insert.py --shape cuboid --num-envs 2 --seconds 2
    python recipes/insert.py --backend warp          # the same on MuJoCo Warp (Warp's CPU device here)
"""

from __future__ import annotations

import argparse
import time

import torch
from tqdm import tqdm

from sidiff.cli import add_common_args, run_recipe
from sidiff.sim import BACKENDS, make_sim


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_common_args(ap)
    ap.add_argument("--backend", choices=("auto", *BACKENDS), default="auto",
                    help="physics backend (default auto: MuJoCo C on the CPU, MuJoCo Warp on CUDA)")
    ap.add_argument("--num-envs", type=int, default=2, help="parallel worlds (default: 2)")
    ap.add_argument("--offset-mm", type=float, default=0.0, help="x misalignment of odd worlds [mm]")
    ap.add_argument("--depth-mm", type=float, default=20.0, help="desired-pose shift into the hole [mm]")
    ap.add_argument("--seconds", type=float, default=2.0, help="simulated time [s]")
    ap.add_argument("--push", type=float, default=3.0,
                    help="feed-forward push into the hole [N] (the joint friction holds a few mm of spring error)")
    args = ap.parse_args(argv)
    if not (args.seconds > 0 and args.num_envs >= 1):
        ap.error(f"--seconds must be > 0 and --num-envs >= 1, got {args.seconds} and {args.num_envs}")

    t0 = time.perf_counter()
    sim = make_sim(args.shape, clearance=args.clearance, num_envs=args.num_envs, backend=args.backend,
                   device=args.device)
    build_s = time.perf_counter() - t0
    off = torch.zeros(args.num_envs, 2, dtype=torch.float64)
    off[1::2, 0] = args.offset_mm * 1e-3
    sim.reset(off)
    sim.shift_desired_along_z(-args.depth_mm * 1e-3)
    f_ff = torch.zeros(args.num_envs, 6, dtype=sim.dtype, device=sim.device)
    f_ff[:, 2] = -args.push  # z_E points out of the hole
    steps = int(round(args.seconds / sim.dt))
    peak = torch.zeros(args.num_envs, dtype=sim.dtype, device=sim.device)
    t1 = time.perf_counter()
    for _ in tqdm(range(steps), desc="simulating", unit="step", mininterval=0.5):
        sig = sim.control_step(f_ff)
        peak = torch.maximum(peak, sig.f_ext[:, :3].norm(dim=1))
    run_s = time.perf_counter() - t1
    depth = sim.depth()
    print(f"shape={sim.spec.name} clearance={[round(c * 1e3, 3) for c in sim.spec.clearance]} mm, "
          f"{args.num_envs} worlds, {args.seconds:.2f} s simulated, backend {sim.backend.name} on {sim.device}")
    for i in range(args.num_envs):
        print(f"  world {i}: offset {off[i, 0] * 1e3:+.1f} mm -> depth {depth[i] * 1e3:6.2f} mm, "
              f"peak |f_ext| {peak[i]:6.2f} N, final f_ext,z {sig.f_ext[i, 2]:+6.2f} N")
    print(f"build {build_s:.1f} s, run {run_s:.2f} s wall ({steps * args.num_envs / run_s:,.0f} env-steps/s)")
    return {"depth": depth, "peak_force": peak, "run_s": run_s}


if __name__ == "__main__":
    run_recipe(main)
