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
    ap.add_argument("--device", default="cpu", help="cpu (MuJoCo C) or cuda[:k] (MuJoCo Warp)")
    ap.add_argument("--graph", action="store_true", help="CUDA: also time a CUDA-graph-captured step")
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    cuda = args.device.startswith("cuda")
    print(f"machine: {machine_name(args.device)}, torch {torch.__version__}, device {args.device}, "
          f"{'MuJoCo Warp' if cuda else 'MuJoCo C'}")
    print("| worlds | mode | steps/s per world | env-steps/s total | real-time factor |")
    print("|---:|---|---:|---:|---:|")
    sync = torch.cuda.synchronize if cuda else (lambda: None)
    for n in args.num_envs:
        if cuda:
            from sidiff.sim_warp import PegInHoleSimWarp  # noqa: PLC0415

            sim = PegInHoleSimWarp(args.shape, num_envs=n, device=args.device)
        else:
            sim = PegInHoleSim(args.shape, num_envs=n)
        off = torch.zeros(n, 2, dtype=torch.float64)
        off[1::2, 0] = 3e-3  # half the worlds in contact on the surface, half inserting
        sim.reset(off)
        sim.shift_desired_along_z(-0.02)
        f = torch.zeros(n, 6, dtype=sim.p_des.dtype, device=sim.p_des.device)
        f[:, 2] = -5.0
        for _ in range(50):
            sim._step(f)  # validated above; the timed loop is the 1 kHz step itself
        sync()
        t = time.perf_counter()
        for _ in range(args.steps):
            sim._step(f)
        sync()
        rate = args.steps / (time.perf_counter() - t)
        print(f"| {n} | eager | {rate:,.0f} | {rate * n:,.0f} | {rate * sim.dt:.2f} |")
        if cuda and args.graph:
            print(_graph_row(sim, f, n, args.steps, sync))


def _graph_row(sim, f, n: int, steps: int, sync) -> str:
    import warp as wp  # noqa: PLC0415

    try:
        graph = torch.cuda.CUDAGraph()
        stream = torch.cuda.Stream()
        stream.wait_stream(torch.cuda.current_stream())
        with torch.cuda.stream(stream), wp.ScopedStream(wp.stream_from_torch(stream)):
            for _ in range(3):
                sim._step(f)
            sync()
            # torch opens the capture; Warp is told (external=True) so that it defers its frees
            with torch.cuda.graph(graph, stream=stream, capture_error_mode="thread_local"):
                wp.capture_begin(device=wp.device_from_torch(f.device), stream=wp.stream_from_torch(stream),
                                 external=True)
                try:
                    sim._step(f)
                finally:
                    wp.capture_end(device=wp.device_from_torch(f.device), stream=wp.stream_from_torch(stream))
        torch.cuda.current_stream().wait_stream(stream)
        for _ in range(10):
            graph.replay()
        sync()
        t = time.perf_counter()
        for _ in range(steps):
            graph.replay()
        sync()
        rate = steps / (time.perf_counter() - t)
        return f"| {n} | CUDA graph | {rate:,.0f} | {rate * n:,.0f} | {rate * sim.dt:.2f} |"
    except Exception as exc:  # noqa: BLE001 - report why capture failed, keep the eager figures
        return f"| {n} | CUDA graph | capture failed: {type(exc).__name__}: {str(exc)[:80]} | | |"


if __name__ == "__main__":
    main()
