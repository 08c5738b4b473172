"""The SI-Diff experiment end to end: collect -> train -> evaluate -> tables and figures, in one command.

    python recipes/reproduce.py --preset quick --out outputs/quick                 # 2-core CPU, < 15 min
    python recipes/reproduce.py --preset paper --device cuda --out outputs/paper   # the paper's counts

Each stage runs the recipe that does it alone (collect.py, train.py, evaluate.py), so every stage is
resumable: run the same command again after a kill (or split a long run into jobs of a few minutes with
``--stages``) and finished work is kept: collections and training resume, an evaluation whose
``results.json`` exists is skipped. Writes, under OUT:
    demos_r/, demos_d/                the Teacher-R (and, for Table II, Teacher-D) demonstration buffers
    runs/<label>/last                 the checkpoints (ours, tacdiffusion, forge, ours-distilled, the Table II variants)
    eval/<label>_<shape>_<mm>/        each evaluation (results.json, table.md, heatmap_*.png)
    table1.md|csv, table2.md|csv      Table I and II in the paper's layout, the paper's figures beside
    trace_<label>.png                 the F_ff trace of a successful trial, the stage switch marked
The FORGE baseline (``forge``: recipes/train_rl.py, docs/forge.md) is a method of the ``paper`` preset and
joins any preset with ``--forge``. ``--distill`` adds ``ours-distilled`` (not in the paper): ``ours`` distilled
into the 2-step consistency sampler (recipes/distill.py, docs/policy.md) in the train stage and evaluated as a
method of Table I; ``--tune-levels`` then chooses its sampler's second level on validation trials (seed
SEED + 1000, the preset's trial count; recipes/tune_levels.py, OUT/levels/) and writes it into the checkpoint
before the evaluation. The ``quick`` preset's counts are small (stated in its table's header):
it shows the pipeline, not the paper's figures.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

from sidiff.cli import positive_int, run_recipe
from sidiff.data import write_json_atomic, write_text_atomic
from sidiff.diffusion import check_dither

HERE = Path(__file__).resolve().parent


@dataclass(frozen=True)
class Preset:
    search_trials: int
    insertion_trials: int
    collect_envs: int
    epochs: int
    batch_size: int
    eval_envs: int
    trials: int  # per region and distance
    rows: tuple[tuple[str, float], ...]  # (shape, clearance [mm]) of Table I
    methods: tuple[str, ...]  # Table I methods
    ablations: tuple[str, ...] = ()  # Table II variants (cuboid)
    rl: tuple[int, int, int] = (8, 8, 20)  # the FORGE baseline's PPO: worlds, actions per batch, iterations
    distill_epochs: int = 60  # ``--distill``: consistency distillation of "ours" (recipes/distill.py)


_ALL_ROWS = (("cuboid", 0.1), ("hexagonal_prism", 0.1), ("hexagonal_prism", 0.2), ("pentagonal_prism", 0.1),
             ("pentagonal_prism", 0.2), ("triangular_prism", 0.1), ("triangular_prism", 0.2), ("cylinder", 0.1),
             ("usb_a", 0.5))  # USB-A: its own (nominal) clearance, sidiff.paper.TABLE_I_ROWS

PRESETS = {
    "quick": Preset(search_trials=24, insertion_trials=48, collect_envs=8, epochs=60, batch_size=1024,
                    eval_envs=16, trials=1, rows=(("cuboid", 0.1),), methods=("ours", "teacher-r"),
                    distill_epochs=10),
    "paper": Preset(search_trials=300, insertion_trials=1500, collect_envs=256, epochs=2000, batch_size=4096,
                    eval_envs=96, trials=3, rows=_ALL_ROWS,
                    methods=("ours", "tacdiffusion", "teacher-d", "teacher-r", "forge"),
                    ablations=("ours-teacher-d-data", "ours-no-mode", "ours-no-bbs"), rl=(4096, 16, 300)),
}

#: How each learned method is trained: (buffer, extra train.py flags).
_TRAINING = {
    "ours": ("demos_r", []),
    "tacdiffusion": ("demos_r", ["--modes", "1", "--no-mode-embedding", "--no-bbs"]),
    "ours-no-mode": ("demos_r", ["--no-mode-embedding"]),
    "ours-no-bbs": ("demos_r", ["--no-bbs"]),
    "ours-teacher-d-data": ("demos_d", []),
}
_STAGES = ("collect", "train", "evaluate", "report")
DISTILLED = "ours-distilled"  # "ours" distilled by recipes/distill.py (``--distill``; trained in the train stage)


def _run(args: list[str], log) -> None:
    cmd = [sys.executable, *args]
    print("$", " ".join(cmd[1:]), flush=True)
    t0 = time.perf_counter()
    r = subprocess.run(cmd, check=False)
    if r.returncode != 0:
        raise SystemExit(f"reproduce.py: {Path(args[0]).name} exited {r.returncode}; fix it and re-run the same "
                         "command (finished work is kept)")
    log.write(json.dumps({"cmd": args, "seconds": round(time.perf_counter() - t0, 1)}) + "\n")
    log.flush()


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--preset", choices=sorted(PRESETS), default="quick", help="counts (default quick)")
    ap.add_argument("--out", default="outputs/reproduce", help="output folder (default outputs/reproduce)")
    ap.add_argument("--device", default="cpu", help="cpu or cuda[:k] for collection, training and evaluation")
    ap.add_argument("--stages", nargs="+", choices=_STAGES, default=list(_STAGES),
                    help="run only these stages (default all, in order)")
    ap.add_argument("--seed", type=int, default=0, help="seed of collection, training and evaluation (default 0)")
    ap.add_argument("--epochs", type=positive_int, default=None, help="override the preset's training epochs")
    ap.add_argument("--search-trials", type=int, default=None, help="override the preset's search trials")
    ap.add_argument("--insertion-trials", type=int, default=None, help="override the preset's insertion trials")
    ap.add_argument("--trials", type=positive_int, default=None,
                    help="override the preset's evaluation trials per region and distance")
    ap.add_argument("--max-time", type=float, default=None,
                    help="evaluation cut-off [s] (default the task's 6 s; shorter only for smoke runs)")
    ap.add_argument("--regions", type=positive_int, default=8, help="evaluation regions (default 8)")
    ap.add_argument("--distances-mm", type=float, nargs="+", default=None,
                    help="evaluation misalignments [mm] (default the protocol's 2 3 4 5)")
    ap.add_argument("--workers", type=positive_int, default=1, help="collection processes (default 1)")
    ap.add_argument("--forge", action="store_true", help="add the FORGE baseline (PPO) to the preset's methods")
    ap.add_argument("--rl-iterations", type=positive_int, default=None, help="override the preset's PPO iterations")
    ap.add_argument("--distill", action="store_true",
                    help="add 'ours-distilled': 'ours' distilled into the 2-step consistency sampler "
                         "(not in the paper)")
    ap.add_argument("--distill-epochs", type=positive_int, default=None,
                    help="override the preset's distillation epochs")
    ap.add_argument("--tune-levels", action="store_true",
                    help="with --distill: choose the distilled sampler's second level on validation trials "
                         "(recipes/tune_levels.py, seed SEED + 1000) and write it into its checkpoint")
    ap.add_argument("--dither", type=float, default=0.0, metavar="N",
                    help="train 'ours' and the Table II variants with this dither [N] as their own (train.py "
                         "--dither; 'ours-distilled' inherits it; docs/policy.md, \"Dither\"): every evaluation "
                         "of them runs dithered. The TacDiffusion baseline keeps none. Default 0; the shipped "
                         "pair's, chosen on validation trials, is 3")
    ap.add_argument("--no-progress", action="store_true", help="no progress bars in any stage")
    args = ap.parse_args(argv)
    try:
        check_dither(args.dither)
    except ValueError as exc:
        ap.error(f"--dither: {exc}")
    if args.tune_levels and not args.distill:
        ap.error("--tune-levels chooses the levels of the distilled policy: add --distill")
    p = PRESETS[args.preset]
    over = {k: getattr(args, k) for k in ("epochs", "search_trials", "insertion_trials", "trials")
            if getattr(args, k) is not None}
    if args.forge and "forge" not in p.methods:
        over["methods"] = (*p.methods, "forge")
    if args.distill and DISTILLED not in p.methods:
        base = over.get("methods", p.methods)
        over["methods"] = (*base, *(() if "ours" in base else ("ours",)), DISTILLED)
    if args.distill_epochs is not None:
        over["distill_epochs"] = args.distill_epochs
    if args.rl_iterations is not None:
        over["rl"] = (*p.rl[:2], args.rl_iterations)
    p = dataclasses.replace(p, **over)
    epochs = p.epochs
    quiet = ["--no-progress"] if args.no_progress else []
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    write_json_atomic(out / "preset.json", {"preset": args.preset, "seed": args.seed, "device": args.device,
                                                 "regions": args.regions, "distances_mm": args.distances_mm,
                                                 "dither": args.dither,
                                                 **dataclasses.asdict(p)}, indent=1)
    learned = [m for m in (*p.methods, *p.ablations) if m in _TRAINING]
    buffers = {_TRAINING[m][0] for m in learned}
    dist = ["--distances-mm", *map(str, args.distances_mm)] if args.distances_mm else []  # the trials run
    if args.max_time is not None:
        dist += ["--max-time", str(args.max_time)]
    with (out / "commands.jsonl").open("a") as log:
        if "collect" in args.stages:
            for buf in sorted(buffers):
                teacher = "R" if buf == "demos_r" else "D"
                _run([str(HERE / "collect.py"), "--out", str(out / buf), "--teacher", teacher,
                      "--search-trials", str(p.search_trials), "--insertion-trials", str(p.insertion_trials),
                      "--num-envs", str(p.collect_envs), "--seed", str(args.seed), "--workers", str(args.workers),
                      "--device", args.device, *quiet], log)
        if "train" in args.stages:
            for m in learned:
                buf, extra = _TRAINING[m]
                dither = ["--dither", f"{args.dither:g}"] if args.dither > 0 and m != "tacdiffusion" else []
                _run([str(HERE / "train.py"), "--data", str(out / buf), "--out", str(out / "runs" / m),
                      "--epochs", str(epochs), "--batch-size", str(p.batch_size), "--seed", str(args.seed),
                      "--device", args.device, *extra, *dither, *quiet], log)
            if DISTILLED in p.methods:
                _run([str(HERE / "distill.py"), "--teacher", str(out / "runs" / "ours" / "last"), "--data",
                      str(out / "demos_r"), "--out", str(out / "runs" / DISTILLED), "--epochs", str(p.distill_epochs),
                      "--batch-size", str(p.batch_size), "--seed", str(args.seed), "--device", args.device,
                      *quiet], log)
                if args.tune_levels:
                    _run([str(HERE / "tune_levels.py"), "--checkpoint", str(out / "runs" / DISTILLED / "last"),
                          "--seed", str(args.seed + 1000), "--trials", str(p.trials), "--regions", str(args.regions),
                          "--num-envs", str(p.eval_envs), "--device", args.device, "--out", str(out / "levels"),
                          "--write", *quiet, *dist], log)
            if "forge" in p.methods:
                envs, horizon, iters = p.rl
                _run([str(HERE / "train_rl.py"), "--out", str(out / "runs" / "forge"), "--num-envs", str(envs),
                      "--horizon", str(horizon), "--iterations", str(iters), "--seed", str(args.seed),
                      "--device", args.device, *quiet], log)
        if "evaluate" in args.stages:
            jobs = [(m, shape, mm) for shape, mm in p.rows for m in p.methods]
            jobs += [(m, "cuboid", 0.1) for m in p.ablations]
            for m, shape, mm in jobs:
                folder = out / "eval" / f"{m}_{shape}_{mm:g}"
                if (folder / "results.json").is_file():
                    continue
                src = str(out / "runs" / m / "last") if m in _TRAINING or m in ("forge", DISTILLED) else m
                _run([str(HERE / "evaluate.py"), "--method", f"{m}={src}", "--shape", shape,
                      "--clearance", f"{mm * 1e-3:g}", "--trials", str(p.trials), "--num-envs", str(p.eval_envs),
                      "--regions", str(args.regions), "--seed", str(args.seed), "--device", args.device,
                      "--out", str(folder), *quiet, *dist], log)
    written = {}
    if "report" in args.stages:
        written = _report(out, p, args)
    return written


def _report(out: Path, p: Preset, args) -> dict:
    import torch  # noqa: PLC0415

    from sidiff.evaluation import record_trace  # noqa: PLC0415
    from sidiff.figures import plot_trace  # noqa: PLC0415
    from sidiff.report import write_tables  # noqa: PLC0415

    entries = []
    for f in sorted((out / "eval").glob("*/results.json")):
        entries.extend(json.loads(f.read_text()).values())
    if not entries:
        raise SystemExit(f"reproduce.py: no evaluation results under {out / 'eval'}: run the evaluate stage first")
    paths = write_tables(entries, out)
    nd = len(args.distances_mm) if args.distances_mm else 4
    note = (f"<!-- preset {args.preset}: {p.search_trials} search + {p.insertion_trials} insertion trials of "
            f"demonstrations, {p.epochs} epochs, {args.regions * nd * p.trials} trials per cell, "
            f"seed {args.seed} -->\n")
    for name in ("table1.md", "table2.md"):
        if name in paths:
            write_text_atomic(paths[name], note + paths[name].read_text())
    for e in entries:  # the F_ff trace of the first successful trial of each learned method on the cuboid
        if e["shape"] != "cuboid" or e["method"] not in _TRAINING or not any(e["success"]):
            continue
        k = e["success"].index(True)
        src = out / "runs" / e["method"] / "last"
        with torch.no_grad():
            trace = record_trace(str(src), torch.tensor(e["offsets_m"][k]), shape="cuboid", seed=args.seed, trial=k,
                                 device=args.device, clearance=e["clearance_mm"] * 1e-3)
        paths[f"trace_{e['method']}"] = plot_trace(trace, out / f"trace_{e['method']}.png",
                                                   f"{e['method']} on the cuboid, trial {k}")
    print((out / "table1.md").read_text())
    for name, path in paths.items():
        print(f"{name}: {path}")
    return {k: str(v) for k, v in paths.items()}


if __name__ == "__main__":
    run_recipe(main)
