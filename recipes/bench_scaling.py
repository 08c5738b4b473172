"""Benchmark (not a test): scaling over processes or GPUs.

Collection: teacher env-steps/s (1 ms steps) through torchrl's ``MultiSyncCollector`` with 1..N
worker processes, each with ``--num-envs`` worlds. Training: samples/s of data-parallel training
(``torchrun`` + DDP) with 1..N ranks on the synthetic two-mode set, global batch ``--batch-size``.

    python recipes/bench_scaling.py --procs 1 2                       # CPU (gloo)
    python recipes/bench_scaling.py --procs 1 2 4 --device cuda       # one GPU per rank (NCCL)
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import torch

from sidiff.cli import run_recipe
from sidiff.collection import CollectConfig, make_collector
from sidiff.machine import machine_name

ROOT = Path(__file__).resolve().parent.parent


def collection_rate(workers: int, num_envs: int, batches: int) -> float:
    """Env-steps/s of the insertion teacher over ``workers`` collector processes (the collection
    recipe's own collector: ``Collector`` for 1, ``MultiSyncCollector`` beyond)."""
    col, _ = make_collector("insertion", CollectConfig(num_envs=num_envs, workers=workers), 0)
    it = iter(col)
    next(it)  # start-up and first batch untimed
    t = time.perf_counter()
    ticks = 0
    for _ in range(batches):
        ticks += next(it).numel()
    rate = ticks * 10 / (time.perf_counter() - t)  # 10 physics steps per policy tick
    col.shutdown()
    return rate


def training_rate(procs: int, device: str, batch_size: int, samples: int, epochs: int) -> float:
    """Samples/s of ``recipes/train.py`` over ``procs`` ranks (from rank 0's log)."""
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "run"
        cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", str(procs),
               str(ROOT / "recipes" / "train.py"), "--synthetic", str(samples), "--out", str(out),
               "--epochs", str(epochs), "--batch-size", str(batch_size), "--device", device,
               "--save-every", str(epochs)]
        env = {**os.environ, "OMP_NUM_THREADS": os.environ.get("OMP_NUM_THREADS", "1"),
               "PYTHONPATH": str(ROOT), "NCCL_NVLS_ENABLE": "0", "TORCH_SYMM_MEM_DISABLE_MULTICAST": "1",
               "NVSHMEM_DISABLE_NVLS": "1"}
        subprocess.run(cmd, check=True, env=env, capture_output=True, text=True)
        rows = [json.loads(line) for line in (out / "train_log.jsonl").read_text().splitlines()]
        return float(rows[-1]["samples_per_s"])


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--procs", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--device", default="cpu", help="training device (cuda: one GPU per rank)")
    ap.add_argument("--num-envs", type=int, default=8, help="worlds per collector worker")
    ap.add_argument("--batches", type=int, default=4, help="timed collector batches (50 ticks each)")
    ap.add_argument("--batch-size", type=int, default=4096)
    ap.add_argument("--samples", type=int, default=65536)
    ap.add_argument("--epochs", type=int, default=10)
    ap.add_argument("--skip-collection", action="store_true")
    args = ap.parse_args(argv)
    print(f"machine: {machine_name()}; training device {args.device}"
          + (f" ({machine_name(args.device)} x {torch.cuda.device_count()})" if args.device == "cuda" else ""))
    print("| processes | collection env-steps/s | speed-up | training samples/s | speed-up |")
    print("|---:|---:|---:|---:|---:|")
    base_c = base_t = None
    for p in args.procs:
        c = float("nan") if args.skip_collection else collection_rate(p, args.num_envs, args.batches)
        t = training_rate(p, args.device, args.batch_size, args.samples, args.epochs)
        base_c = base_c or c
        base_t = base_t or t
        print(f"| {p} | {c:,.0f} | {c / base_c:.2f}x | {t:,.0f} | {t / base_t:.2f}x |", flush=True)


if __name__ == "__main__":
    run_recipe(main)
