"""Run the evaluation protocol (paper Sec. IV-B) and write the table and the success heatmap.

8 regions x {2, 3, 4, 5} mm x 3 trials = 96 trials per shape and method, 6 s cut-off.

    python recipes/evaluate.py --method teacher-d --method teacher-r --shape cuboid --out outputs/eval
    python recipes/evaluate.py --method outputs/run1/last --shape cuboid --shape hexagonal_prism --out outputs/eval
Writes OUT/results.json, OUT/table.md and OUT/heatmap_<method>_<shape>.png (and, with --record K,
OUT/episodes_<method>_<shape>.rrd of the first K trials).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import torch

from sidiff.evaluation import run_trials
from sidiff.placement import EVAL_DISTANCES, EVAL_REGIONS, evaluation_grid


def _factory(method: str):
    """(make_policy(n), schedule) for a method name or a checkpoint folder."""
    from sidiff.teachers import InsertionTeacher, PushDown, SearchTeacher, StagedPolicy  # noqa: PLC0415

    if method in ("teacher-d", "teacher-r"):
        rnd = method == "teacher-r"
        return (lambda n: StagedPolicy(SearchTeacher(n, randomized=rnd), InsertionTeacher(n))), "two_stage"
    if method == "insertion-teacher":
        return (lambda n: InsertionTeacher(n)), "single_stage"
    if method == "push-down":
        return (lambda n: PushDown(n)), "single_stage"
    from sidiff.checkpoint import load_checkpoint  # noqa: PLC0415
    from sidiff.diffusion import make_actor  # noqa: PLC0415

    policy, _ = load_checkpoint(method)
    actor = make_actor(policy.eval())
    return (lambda n: actor), ("two_stage" if policy.cfg.use_mode else "single_stage")


def _heatmap(res, distances, path: Path, title: str) -> None:
    import matplotlib  # noqa: PLC0415

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # noqa: PLC0415

    trials = len(res.success) // (len(EVAL_REGIONS) * len(distances))
    grid = res.success.float().reshape(len(EVAL_REGIONS), len(distances), trials).mean(-1).numpy()
    fig, ax = plt.subplots(figsize=(4.5, 3.5))
    im = ax.imshow(grid.T, vmin=0, vmax=1, cmap="viridis", origin="lower", aspect="auto")
    ax.set_xticks(range(len(EVAL_REGIONS)), [str(r) for r in EVAL_REGIONS])
    ax.set_yticks(range(len(distances)), [f"{d * 1e3:g}" for d in distances])
    ax.set_xlabel("region")
    ax.set_ylabel("initial misalignment [mm]")
    ax.set_title(title, fontsize=9)
    fig.colorbar(im, ax=ax, label="success rate")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--method", action="append",
                    help="teacher-d | teacher-r | insertion-teacher | push-down | checkpoint")
    ap.add_argument("--shape", action="append", help="shape spec name (repeatable; default cuboid)")
    ap.add_argument("--clearance", type=float, default=None, help="override [m]")
    ap.add_argument("--trials", type=int, default=3, help="trials per region and distance")
    ap.add_argument("--distances-mm", type=float, nargs="+", default=[d * 1e3 for d in EVAL_DISTANCES])
    ap.add_argument("--max-time", type=float, default=6.0, help="cut-off [s]")
    ap.add_argument("--num-envs", type=int, default=32)
    ap.add_argument("--out", default="outputs/eval")
    ap.add_argument("--record", type=int, default=0, metavar="K",
                    help="save a Rerun recording of the first K trials per method and shape")
    args = ap.parse_args(argv)
    methods = args.method or ["teacher-d", "teacher-r"]
    shapes = args.shape or ["cuboid"]
    distances = tuple(d * 1e-3 for d in args.distances_mm)
    offsets = evaluation_grid(args.trials, distances)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    results = {}
    lines = ["| method | shape | success rate | avg time, all [s] | avg time, successes [s] |",
             "|---|---|---:|---:|---:|"]
    for method in methods:
        make, schedule = _factory(method)
        for shape in shapes:
            with torch.no_grad():
                key = f"{Path(method).name if '/' in method else method}/{shape}"
                rrd = str(out / f"episodes_{key.replace('/', '_')}.rrd") if args.record else None
                res = run_trials(make, offsets, shape=shape, clearance=args.clearance, num_envs=args.num_envs,
                                 schedule=schedule, max_time=args.max_time, record=rrd, record_worlds=args.record)
            results[key] = {"success_rate": res.success_rate, "mean_time": res.mean_time,
                            "mean_success_time": res.mean_success_time, "trials": len(res.success),
                            "success": res.success.tolist(), "time": res.time.tolist(),
                            "offsets_m": res.offsets.tolist()}
            succ_t = "-" if res.mean_success_time != res.mean_success_time else f"{res.mean_success_time:.2f}"
            lines.append(f"| {method} | {shape} | {100 * res.success_rate:.1f} % | {res.mean_time:.2f} | {succ_t} |")
            _heatmap(res, distances, out / f"heatmap_{key.replace('/', '_')}.png", f"{method} on {shape}")
    (out / "results.json").write_text(json.dumps(results, indent=1))
    table = "\n".join(lines) + "\n"
    (out / "table.md").write_text(table)
    print(table)
    return results


if __name__ == "__main__":
    main()
