"""Record a policy on chosen shapes and placements to a Rerun .rrd file.

    python recipes/playback.py --policy teacher-r --shape cuboid --offset-mm 3 0 --out outputs/teacher_r.rrd
    python recipes/playback.py --policy outputs/run1/last --offset-mm 2 2 --offset-mm -4 0 --out outputs/ours.rrd
    rerun outputs/ours.rrd            # or: rerun outputs/ours.rrd --web-viewer
"""

from __future__ import annotations

import argparse

import torch

from sidiff.cli import add_common_args, add_config_args, config_from_args, run_recipe
from sidiff.config import TaskConfig, load_task_config
from sidiff.evaluation import run_trials
from sidiff.policies import available_policies


def main(argv: list[str] | None = None) -> str:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--policy", default="teacher-r",
                    help=f"{' | '.join(available_policies())} | a checkpoint folder (default teacher-r)")
    add_common_args(ap)
    ap.add_argument("--offset-mm", type=float, nargs=2, action="append", metavar=("X", "Y"),
                    help="x-y misalignment of one world [mm]; repeat for several worlds (default: 3 0)")
    ap.add_argument("--seconds", type=float, default=None, help="trial cut-off [s] (alias of --max-time)")
    ap.add_argument("--seed", type=int, default=0, help="seed of the randomized teacher's draws (default 0)")
    add_config_args(ap, TaskConfig, group="task", base=load_task_config(),
                    exclude=("search_hold", "max_offset", "insertion_offset"))
    ap.add_argument("--out", default="outputs/playback.rrd", help="output .rrd file")
    args = ap.parse_args(argv)
    extra = {} if args.seconds is None else {"max_time": args.seconds}
    task = config_from_args(TaskConfig, args, base=load_task_config(), **extra)
    offsets = torch.tensor(args.offset_mm or [[3.0, 0.0]], dtype=torch.float64) * 1e-3
    n = offsets.shape[0]
    with torch.no_grad():
        res = run_trials(args.policy, offsets, shape=args.shape, clearance=args.clearance, num_envs=n, task=task,
                         device=args.device, record=args.out, record_worlds=n, seed=args.seed)
    print(f"wrote {args.out}: {n} world(s), outcomes: {res.success.tolist()}, times [s]: "
          f"{[round(t, 2) for t in res.time.tolist()]}")
    return args.out


if __name__ == "__main__":
    run_recipe(main)
