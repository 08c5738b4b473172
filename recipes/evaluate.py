"""Run the evaluation protocol (paper Sec. IV-B) and write the table and the success heatmap.

The protocol is ``envs/task.toml`` ``[protocol]`` (8 regions x {2, 3, 4, 5} mm x 3 trials = 96 trials per
shape and method) with the task's cut-off (6 s); every field is a flag below. Methods come from the policy
registry (sidiff.policies): teacher-d, teacher-r, insertion-teacher, push-down, or a checkpoint folder.

    python recipes/evaluate.py --method teacher-d --method teacher-r --shape cuboid --out outputs/eval
    python recipes/evaluate.py --method ours=outputs/run1/last --shape cuboid --shape hexagonal_prism --out outputs/eval
A method may carry a label, ``LABEL=METHOD``: the label names it in the results and tables, and a label the
paper uses (ours, tacdiffusion, teacher-d, teacher-r, ours-no-mode, ours-no-bbs, ours-teacher-d-data) puts
the paper's figures beside it. Writes OUT/results.json, OUT/table.md, the paper-layout tables
OUT/table1.md|csv (and OUT/table2.md|csv for the ablations), and OUT/heatmap_<method>_<shape>.png (and,
with --record K, OUT/episodes_<method>_<shape>.rrd of the first K trials). results.json and table.md are
rewritten (atomically) after every method and shape, so a run cut short keeps what it finished; ``--resume``
then runs only the rest, keeping each entry of OUT/results.json run with the same method, shape, clearance,
seed, sampling, scene, trials, num-envs, device and code revision (git HEAD).

``--scene PATH`` and ``--set SECTION.KEY=VALUE`` (repeatable) run the protocol on another scene: a
calibration scan without code (docs/evaluation.md, "Another scene"); results.json records both.

    python recipes/evaluate.py --method teacher-r --set robot.armature=0.03 --out outputs/eval/armature_0.03
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import torch

from sidiff.checkpoint import code_revision
from sidiff.cli import (
    add_common_args,
    add_config_args,
    add_scene_args,
    config_from_args,
    non_negative_int,
    positive_int,
    run_recipe,
    scene_from_args,
    scene_info,
    scene_label,
)
from sidiff.config import ProtocolConfig, TaskConfig, load_protocol_config, load_task_config
from sidiff.data import write_json_atomic, write_text_atomic
from sidiff.diffusion import SAMPLERS, TRITON_PRECISIONS, check_dither, check_sampling
from sidiff.env import SCHEDULES
from sidiff.evaluation import run_trials
from sidiff.figures import plot_heatmap
from sidiff.placement import evaluation_grid
from sidiff.policies import available_policies, checkpoint_sampling, is_checkpoint, split_staged
from sidiff.report import write_tables
from sidiff.shapes import load_shape
from sidiff.sim import BACKENDS, resolve_fused


def _key(method: str) -> str:
    """A results key unique per method: the name, or a checkpoint folder's path with '/' as '_' (a staged
    method: its two halves' keys joined by '+')."""
    staged = split_staged(method)
    if staged is not None:
        return "+".join(_key(half) for half in staged)
    if not is_checkpoint(method):
        return method
    return Path(method).as_posix().strip("/").replace("/", "_")


def split_label(spec: str) -> tuple[str, str]:
    """``LABEL=METHOD`` -> (label, method); a bare method is its own label (a checkpoint: its key)."""
    label, sep, method = spec.partition("=")
    if not sep:
        return _key(spec), spec
    if not label or not method:
        raise SystemExit(f"evaluate.py: --method {spec!r}: expected LABEL=METHOD")
    return label, method


def _previous_results(path: Path) -> dict:
    """OUT/results.json of an earlier run for ``--resume`` (none: an empty dict); a cut or foreign file is
    named in the error."""
    if not path.is_file():
        return {}
    try:
        old = json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise SystemExit(f"evaluate.py: --resume: {path} is not valid JSON ({exc}); move it away to start "
                         "over") from None
    if not isinstance(old, dict) or not all(isinstance(v, dict) for v in old.values()):
        raise SystemExit(f"evaluate.py: --resume: {path} is not an evaluate.py results file")
    return old


def _table_row(key: str, r: dict) -> str:
    """One row of table.md from a results.json entry."""
    label, _, shape = key.rpartition("/")
    t = r["mean_success_time"]
    succ_t = "-" if t is None or t != t else f"{t:.2f}"
    lo, hi = r["ci95"]
    o = r["outcomes"]
    return (f"| {label} | {shape} | {100 * r['success_rate']:.1f} % | [{100 * lo:.1f}, {100 * hi:.1f}] % | "
            f"{r['mean_time']:.2f} | {succ_t} | {o['timeout']} | {o['reflex']} | {o['blow_up']} | "
            f"{r.get('overflowed_trials', 0)} |")


def _write_results(results: dict, out: Path) -> str:
    """OUT/results.json and OUT/table.md of the entries so far, each written atomically; the table."""
    lines = ["| method | shape | success rate | 95 % interval | avg time, all [s] | avg time, successes [s] | "
             "timeouts | reflexes | blow-ups | overflowed |", "|---|---|---:|---|---:|---:|---:|---:|---:|---:|"]
    table = "\n".join(lines + [_table_row(k, r) for k, r in results.items()]) + "\n"
    write_json_atomic(out / "results.json", results, indent=1)
    write_text_atomic(out / "table.md", table)
    return table


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--method", action="append", metavar="[LABEL=]METHOD",
                    help=f"{' | '.join(available_policies())} | a checkpoint folder | SEARCH+INSERTION (one "
                         "method's search, another's insertion), optionally labelled (repeatable; default "
                         "teacher-d and teacher-r)")
    add_common_args(ap, shapes=True)
    ap.add_argument("--backend", default="auto", choices=("auto", *BACKENDS),
                    help="physics engine: auto (MuJoCo C on the CPU, MuJoCo Warp on CUDA), mujoco or warp (MuJoCo "
                         "Warp, on the CPU too: slow, but with the CUDA engine's fixed buffers and flags)")
    ap.add_argument("--num-envs", type=positive_int, default=32, help="worlds simulated at a time (default 32)")
    ap.add_argument("--seed", type=int, default=0,
                    help="seed of the randomized teachers' draws and the policies' sampling noise (default 0)")
    ap.add_argument("--schedule", choices=SCHEDULES, default=None,
                    help="run every method under this schedule (default: each method's own, from the registry)")
    ap.add_argument("--distances-mm", type=float, nargs="+", default=None,
                    help="initial misalignments [mm] (default: the protocol's)")
    add_config_args(ap, ProtocolConfig, exclude=("distances",), group="protocol", base=load_protocol_config())
    add_config_args(ap, TaskConfig, group="task", base=load_task_config(),
                    exclude=("search_hold", "max_offset", "insertion_offset"))
    add_scene_args(ap)
    ap.add_argument("--sampler", choices=SAMPLERS, default=None,
                    help="checkpoints' sampler (default: each checkpoint's own, ddpm: the paper's 50-step chain, "
                         "or consistency for a distilled one)")
    ap.add_argument("--compile", action="store_true",
                    help="run the FC DDPM checkpoints' 50-step chain compiled by TorchInductor (sidiff.diffusion."
                         "compile_ddpm; same draws, outputs equal to float rounding; about 20 s to compile per run)")
    ap.add_argument("--triton", choices=TRITON_PRECISIONS, default=None,
                    help="CUDA: run the FC DDPM checkpoints' 50-step chain as one Triton kernel for the batch "
                         "(sidiff.triton_rows; same draws) with bf16, TF32 or IEEE float32 trunk products")
    ap.add_argument("--sampler-steps", type=positive_int, default=None,
                    help="steps of the ddim (default 10) or consistency (default 2) sampler")
    ap.add_argument("--sampler-levels", type=non_negative_int, nargs="+", default=None, metavar="K",
                    help="noise levels of the consistency sampler, instead of --sampler-steps: DDPM step indices "
                         "decreasing from the top one, e.g. 49 6 (default: the checkpoint's own, docs/policy.md)")
    ap.add_argument("--eta", type=float, default=0.0,
                    help="ddim noise in [0, 1]: 0 deterministic, 1 the DDPM posterior's (default 0)")
    ap.add_argument("--fused", action=argparse.BooleanOptionalAction, default=None,
                    help="MuJoCo Warp only: the controller and sensing as two Warp kernels a physics step "
                         "(sidiff.sim.fused); default: on with MuJoCo Warp on CUDA, --no-fused the torch step")
    ap.add_argument("--dither", type=float, default=None, metavar="N",
                    help="diffusion checkpoints: white noise of this std [N] on F_ff's f_x, f_y every tick "
                         "(docs/policy.md, \"Dither\"; default: the checkpoint's own; 0: none)")
    ap.add_argument("--out", default="outputs/eval", help="output folder (default outputs/eval)")
    ap.add_argument("--record", type=non_negative_int, default=0, metavar="K",
                    help="save a Rerun recording of the first K trials per method and shape")
    ap.add_argument("--resume", action="store_true",
                    help="keep the entries of OUT/results.json run with the same settings and run the rest")
    ap.add_argument("--no-progress", action="store_true", help="no progress bars")
    args = ap.parse_args(argv)
    try:
        check_sampling(args.sampler, args.sampler_steps, args.eta, levels=args.sampler_levels)
    except ValueError as exc:
        ap.error(f"--sampler/--sampler-steps/--sampler-levels/--eta: {exc}")
    if args.sampler is None and args.eta != 0.0:  # the rest is check_sampling's
        ap.error("--eta applies to --sampler ddim")
    sampling = {"sampler": args.sampler, "steps": args.sampler_steps, "eta": args.eta}
    if args.sampler_levels is not None:
        sampling["levels"] = list(args.sampler_levels)
    try:
        if args.dither is not None:
            sampling["dither"] = check_dither(args.dither)
    except ValueError as exc:
        ap.error(f"--dither: {exc}")
    cuda = str(args.device).startswith("cuda")
    own_chain = (args.sampler in (None, "ddpm") and args.sampler_steps is None and args.eta == 0.0
                 and args.sampler_levels is None)
    for flag, on in (("--compile", args.compile), ("--triton", args.triton is not None)):
        if on and not own_chain:
            ap.error(f"{flag} runs the DDPM's own 50-step chain: leave --sampler/--sampler-steps/--sampler-levels/"
                     "--eta unset")
    if args.compile:
        sampling["compile"] = True
    if args.triton is not None:
        if args.compile:
            ap.error("--triton and --compile are two ways to run the 50-step chain: give one")
        if not cuda:
            ap.error(f"--triton runs on CUDA, got --device {args.device}")
        sampling["triton"] = args.triton
    if args.fused and (args.backend == "mujoco" or (args.backend == "auto" and not cuda)):
        ap.error(f"--fused runs on MuJoCo Warp: give --device cuda or --backend warp, got --device {args.device} "
                 f"--backend {args.backend}")
    try:
        fused = resolve_fused(args.fused, args.backend, args.device)
    except ValueError as exc:
        ap.error(str(exc))
    extra = {} if args.distances_mm is None else {"distances": tuple(d * 1e-3 for d in args.distances_mm)}
    protocol = config_from_args(ProtocolConfig, args, base=load_protocol_config(), **extra)
    task = config_from_args(TaskConfig, args, base=load_task_config())
    scene = scene_from_args(args)
    scene_entry = scene_info(args)
    if scene is not None:
        print(f"scene: {scene_label(scene_entry)}")
    methods = args.method or ["teacher-d", "teacher-r"]
    shapes = args.shape or ["cuboid"]
    offsets = evaluation_grid(protocol=protocol)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    previous = _previous_results(out / "results.json") if args.resume else {}
    revision = code_revision()
    results = {}
    for spec in methods:
        label, method = split_label(spec)
        for shape in shapes:
            key = f"{label}/{shape}"
            if key in results:
                raise SystemExit(f"evaluate.py: {method!r} on {shape!r} is given twice")
            clearance_mm = 1e3 * (args.clearance if args.clearance is not None else min(load_shape(shape).clearance))
            settings = {"method": label, "source": method, "shape": shape, "clearance_mm": clearance_mm,
                        "seed": args.seed, "sampling": sampling, "scene": scene_entry,
                        "num_envs": args.num_envs, "device": args.device, "backend": args.backend,
                        "code_revision": revision, **({"fused": True} if fused else {})}
            old = previous.get(key)
            run = checkpoint_sampling(method, sampling)  # resolved: a checkpoint's own levels and dither count
            if old is not None and all(old.get(k) == v for k, v in settings.items()) \
                    and old.get("offsets_m") == offsets.tolist() and old.get("sampler_run") == run:
                print(f"{key}: kept from {out / 'results.json'} (--resume)")
                results[key] = old
                table = _write_results(results, out)
                continue
            rrd = str(out / f"episodes_{key.replace('/', '_')}.rrd") if args.record else None
            with torch.no_grad():
                res = run_trials(method, offsets, shape=shape, clearance=args.clearance, num_envs=args.num_envs,
                                 task=task, device=args.device, record=rrd, record_worlds=args.record,
                                 seed=args.seed, progress=not args.no_progress, schedule=args.schedule,
                                 sampling=sampling, scene_cfg=scene, backend=args.backend,
                                 fused=fused)
            results[key] = {**settings, "success_rate": res.success_rate,
                            "mean_time": res.mean_time, "mean_success_time": res.mean_success_time,
                            "trials": len(res.success), "success": res.success.tolist(), "time": res.time.tolist(),
                            "offsets_m": res.offsets.tolist(), "outcomes": res.outcomes,
                            "ci95": list(res.interval),
                            "reflex": res.reflex.tolist(), "blown_up": res.blown_up.tolist(),
                            "overflowed_trials": int((res.overflow != 0).sum()), "overflow": res.overflow.tolist(),
                            "engine_flags": res.engine_flags, "engine_overflow": res.engine_overflow.tolist(),
                            "pose_error_rad": res.pose_error.tolist()}
            if run is not None:  # the sampler a diffusion checkpoint ran, its own settings resolved
                results[key]["sampler_run"] = run
            if res.params is not None:  # a staged teacher's Algorithm 1 draws, trial by trial
                results[key]["teacher_params"] = {k: v.tolist() for k, v in res.params.items()}
            plot_heatmap(res.success, res.time, protocol.distances, protocol.trials,
                         out / f"heatmap_{key.replace('/', '_')}.png", f"{label} on {shape}")
            table = _write_results(results, out)
    written = write_tables(results.values(), out)
    print(table)
    print(f"results: {out / 'results.json'}")
    for name, path in written.items():
        print(f"{name}: {path}")
    for f in sorted(out.glob("heatmap_*.png")) + sorted(out.glob("episodes_*.rrd")):
        print(f"{f.name}: {f}" + (f"  (view: rerun {f})" if f.suffix == ".rrd" else ""))
    return results


if __name__ == "__main__":
    run_recipe(main)
