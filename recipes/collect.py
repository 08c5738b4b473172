"""Collect teacher demonstrations into a replay buffer on disk (docs/data.md).

    python recipes/collect.py --out outputs/demos                      # 300 search + 1,500 insertion trials
    python recipes/collect.py --out outputs/tiny --search-trials 4 --insertion-trials 4 --num-envs 4
    python recipes/collect.py --out outputs/demos --workers 2           # torchrl MultiSyncCollector, 2 processes
Running again with the same --out resumes where it stopped.
"""

from __future__ import annotations

import argparse
import json

from sidiff.collection import CollectConfig, collect


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", required=True, help="buffer folder (created or resumed)")
    ap.add_argument("--shape", default="cuboid")
    ap.add_argument("--search-trials", type=int, default=300)
    ap.add_argument("--insertion-trials", type=int, default=1500)
    ap.add_argument("--num-envs", type=int, default=16)
    ap.add_argument("--max-duration", type=float, default=2.5, help="keep searches finished within this [s]")
    ap.add_argument("--teacher", choices=["R", "D"], default="R", help="search teacher: randomized or fixed")
    ap.add_argument("--max-time", type=float, default=6.0, help="trial cut-off [s]")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--workers", type=int, default=1,
                    help="collector processes (torchrl MultiSyncCollector), each with its own --num-envs worlds")
    ap.add_argument("--record", default=None, metavar="FILE.rrd",
                    help="save Rerun recordings (FILE_search.rrd, FILE_insertion.rrd) of the first worlds' episodes")
    ap.add_argument("--record-worlds", type=int, default=1, help="how many worlds to record with --record")
    args = ap.parse_args(argv)
    cfg = CollectConfig(shape=args.shape, search_trials=args.search_trials, insertion_trials=args.insertion_trials,
                        num_envs=args.num_envs, max_duration=args.max_duration, randomized=args.teacher == "R",
                        seed=args.seed, max_time=args.max_time, record=args.record, workers=args.workers,
                        record_worlds=args.record_worlds if args.record else 0)
    summary = collect(args.out, cfg)
    print(json.dumps(summary, indent=2))
    return summary


if __name__ == "__main__":
    main()
