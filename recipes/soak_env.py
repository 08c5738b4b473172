"""Soak (not a test): many policy ticks of PegInHoleEnv under a TorchRL collector with auto-resets, counting
NaNs, reflex stops (an outcome) and numerical blow-ups (a bug) and following the memory (host RSS; on CUDA
also the device's allocated memory).

    python recipes/soak_env.py --ticks 10000 --num-envs 8 --policy random
    python recipes/soak_env.py --ticks 1000000 --num-envs 4096 --device cuda --policy teacher-r
Prints a line per report interval and a summary, with the machine named.
"""

from __future__ import annotations

import argparse
import json
import time

import torch

from sidiff.cli import add_common_args, positive_int, run_recipe
from sidiff.machine import machine_name


def _rss_mb() -> float:
    with open("/proc/self/status") as fh:
        for line in fh:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    return float("nan")


def main(argv: list[str] | None = None) -> dict:
    from torchrl.collectors import Collector  # noqa: PLC0415

    from sidiff.env import PegInHoleEnv  # noqa: PLC0415
    from sidiff.policies import make_policy, policy_schedule  # noqa: PLC0415

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_common_args(ap)
    ap.add_argument("--num-envs", type=positive_int, default=8)
    ap.add_argument("--ticks", type=positive_int, default=10_000, help="policy ticks per world")
    ap.add_argument("--policy", default="random", help="random | a registered method (teacher-r, ...)")
    ap.add_argument("--reports", type=positive_int, default=10, help="report lines")
    args = ap.parse_args(argv)
    schedule = "two_stage" if args.policy == "random" else policy_schedule(args.policy)
    env = PegInHoleEnv(args.shape, clearance=args.clearance, num_envs=args.num_envs, device=args.device,
                       schedule=schedule, seed=0)
    policy = None if args.policy == "random" else make_policy(args.policy, env)
    per_batch = max(1, args.ticks // args.reports)
    collector = Collector(env, policy=policy, frames_per_batch=per_batch * args.num_envs,
                          total_frames=per_batch * args.num_envs * args.reports, auto_register_policy_transforms=False)
    cuda = env.device.type == "cuda"
    nan = blowups = trials = reflexes = successes = 0
    rss0, rows, t0 = _rss_mb(), [], time.perf_counter()
    for k, batch in enumerate(collector):
        obs = batch["next", "observation"]
        nan += int((~torch.isfinite(obs)).any(dim=-1).sum())
        done = batch["next", "done"].reshape(-1)
        trials += int(done.sum())
        early = batch["next", "time"].reshape(-1) < env.max_time - 1e-6  # truncated before the cut-off
        reflex = batch["next", "reflex"].reshape(-1) & done  # the Franka-like reflex stopped it: an outcome
        reflexes += int(reflex.sum())
        blowups += int((batch["next", "truncated"].reshape(-1) & early & ~reflex).sum())  # a numerical blow-up: a bug
        successes += int((batch["next", "success"].reshape(-1) & done).sum())
        row = {"ticks": (k + 1) * per_batch, "rss_mb": round(_rss_mb(), 1),
               "wall_s": round(time.perf_counter() - t0, 1)}
        if cuda:
            row["cuda_alloc_mb"] = round(torch.cuda.memory_allocated(env.device) / 2**20, 1)
        rows.append(row)
        print(json.dumps(row), flush=True)
    backend = env.sim.backend  # episodes that ran on dropped contacts: counted at each (auto-)reset, and now
    overflowed = backend.overflowed_episodes() + int((backend.overflow() != 0).sum())
    collector.shutdown()
    summary = {"machine": machine_name(args.device), "worlds": args.num_envs, "ticks": args.ticks,
               "policy": args.policy, "non_finite_observations": nan, "blow_ups": blowups, "reflex_stops": reflexes,
               "successes": successes, "trials_ended": trials, "overflowed_episodes": overflowed,
               "rss_mb_start": round(rss0, 1), "rss_mb_peak": max(r["rss_mb"] for r in rows),
               "rss_mb_drift_second_half": round(rows[-1]["rss_mb"] - rows[len(rows) // 2]["rss_mb"], 1)}
    print(json.dumps(summary, indent=1))
    return summary


if __name__ == "__main__":
    run_recipe(main)
