"""Soak (not a test): a collection killed with SIGKILL at random moments and resumed each time must equal
the uninterrupted one: nothing lost, nothing duplicated, the same buffer trial for trial, bit for bit.

    python recipes/soak_collection.py --search-trials 20 --insertion-trials 60 --kills 5 --out outputs/soak
Prints the trials, the kill times and the comparison, with the machine named.
"""

from __future__ import annotations

import argparse
import json
import random
import shutil
import subprocess
import sys
import time
from pathlib import Path

from sidiff.cli import positive_int, run_recipe
from sidiff.machine import machine_name

CHILD = """
import dataclasses, sys
from sidiff.collection import CollectConfig, collect
from sidiff.config import load_task_config
out, s, i, n, t = sys.argv[1], int(sys.argv[2]), int(sys.argv[3]), int(sys.argv[4]), float(sys.argv[5])  # noqa
task = dataclasses.replace(load_task_config(), max_time=t)
e = int(sys.argv[6])
collect(out, CollectConfig(search_trials=s, insertion_trials=i, num_envs=n, task=task), progress=False, save_every=e)
"""


def _collect(out: Path, args, timeout: float | None = None) -> bool:
    """Run one collection process; True when it finished, False when it was killed at ``timeout`` [s]."""
    cmd = [sys.executable, "-c", CHILD, str(out), str(args.search_trials), str(args.insertion_trials),
           str(args.num_envs), str(args.max_time), str(args.save_every)]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        proc.wait(timeout=timeout)
        if proc.returncode != 0:
            raise RuntimeError(f"collection exited with {proc.returncode}")
        return True
    except subprocess.TimeoutExpired:
        proc.kill()  # SIGKILL: no finally, no atexit
        proc.wait()
        return False


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--search-trials", type=int, default=20)
    ap.add_argument("--insertion-trials", type=int, default=60)
    ap.add_argument("--num-envs", type=positive_int, default=4)
    ap.add_argument("--max-time", type=float, default=2.0, help="trial cut-off [s]")
    ap.add_argument("--kills", type=int, default=5, help="SIGKILLs at random moments")
    ap.add_argument("--save-every", type=positive_int, default=4, help="trials between saves")
    ap.add_argument("--kill-range", type=float, nargs=2, default=(0.2, 0.45), metavar=("LO", "HI"),
                    help="each kill at a uniform share of the uninterrupted run's time (default 0.2 0.45)")
    ap.add_argument("--seed", type=int, default=0, help="seed of the kill times")
    ap.add_argument("--out", default="outputs/soak")
    args = ap.parse_args(argv)
    root = Path(args.out)
    shutil.rmtree(root, ignore_errors=True)
    root.mkdir(parents=True)
    t0 = time.perf_counter()
    _collect(root / "full", args)
    full_s = time.perf_counter() - t0
    rng = random.Random(args.seed)
    kills = []
    progress = []
    for _ in range(args.kills):
        at = rng.uniform(*args.kill_range) * full_s  # from the process's start, imports included
        if _collect(root / "cut", args, timeout=at):
            break
        kills.append(round(at, 2))
        side = root / "cut" / "sidiff_buffer.json"
        progress.append(json.loads(side.read_text())["trials"] if side.is_file() else None)
    _collect(root / "cut", args)
    from sidiff.data import SCHEMA, load_buffer  # noqa: PLC0415

    a, b = load_buffer(root / "full"), load_buffer(root / "cut")
    da, db = a.storage[: len(a)], b.storage[: len(b)]
    same = len(a) == len(b) and all(bool((da[k] == db[k]).all()) for k in SCHEMA)
    ea = json.loads((root / "full" / "sidiff_buffer.json").read_text())["episodes"]
    eb = json.loads((root / "cut" / "sidiff_buffer.json").read_text())["episodes"]
    result = {"machine": machine_name("cpu"), "uninterrupted_s": round(full_s, 1), "kills_at_s": kills,
              "saved_trials_after_each_kill": progress,
              "episodes": [len(ea), len(eb)], "items": [len(a), len(b)], "episode_records_equal": ea == eb,
              "buffers_bit_identical": same}
    print(json.dumps(result, indent=1))
    return result


if __name__ == "__main__":
    run_recipe(main)
