"""Choose a diffusion checkpoint's execution settings by evaluation: a distilled policy's consistency-sampler
levels, or (``--dither``) any diffusion policy's dither (sidiff.levels; docs/policy.md).

    python recipes/tune_levels.py --checkpoint outputs/runs/cm/last --out outputs/levels_cm            # scan, report
    python recipes/tune_levels.py --checkpoint outputs/runs/cm/last --out outputs/levels_cm --write    # and keep it
    python recipes/tune_levels.py --checkpoint outputs/runs/ddpm/last --out outputs/dither --dither    # dither 0-4 N

Runs the evaluation protocol with the sampler's levels [top, K] for each candidate K (default 3 6 9 12 18 24
36 for a 50-step schedule), on a validation seed (default 1000, apart from the seeds 0, 1, 2, ... that
evaluations use: the choice is not made on the trials that report it), keeps the middle of the plateau
around the best K and prints it. Writes OUT/level_<K>.json per candidate (a re-run resumes: finished
candidates are read back), OUT/levels.md|csv and OUT/levels.png; ``--write`` sets the checkpoint's own levels
(``sample_levels`` in its config.json; the weights stay untouched). A scan costs one evaluation per candidate
(about 4 min per 288 trials on one CPU core for a 2-step student, 8 for the DDPM-50). With ``--dither`` the
candidates are dithers [N] (default 0 1 2 3 4) run with the checkpoint's own sampler, the files
OUT/dither_<N>.json, OUT/dither.md|csv|png, and ``--write`` sets the checkpoint's ``dither``.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from sidiff.cli import add_common_args, add_config_args, config_from_args, non_negative_int, positive_int, run_recipe
from sidiff.config import ProtocolConfig, TaskConfig, load_protocol_config, load_task_config
from sidiff.data import write_json_atomic, write_text_atomic
from sidiff.placement import evaluation_grid

VALIDATION_SEED = 1000


def _on_disk(out: Path, dither: bool) -> list:
    """The candidates of the ``level_<K>.json`` (or ``dither_<N>.json``) files in ``out``."""
    prefix, parse = ("dither_", float) if dither else ("level_", int)
    found = []
    for p in out.glob(f"{prefix}*.json"):
        try:
            found.append(parse(p.stem.removeprefix(prefix)))
        except ValueError:  # another file of that prefix
            continue
    return found


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--checkpoint", required=True,
                    help="a distilled (consistency) checkpoint folder; with --dither any diffusion checkpoint")
    ap.add_argument("--levels", type=non_negative_int, nargs="+", default=None, metavar="K",
                    help="candidate second levels (default: sidiff.levels.default_candidates of the schedule)")
    ap.add_argument("--dither", type=float, nargs="*", default=None, metavar="N",
                    help="scan the dither [N] instead of the levels: these candidates (none given: "
                         "sidiff.levels.DEFAULT_DITHERS, 0 1 2 3 4)")
    ap.add_argument("--seed", type=int, default=VALIDATION_SEED,
                    help=f"seed of the validation trials (default {VALIDATION_SEED}; keep it apart from the "
                         "evaluation's)")
    add_common_args(ap)
    ap.add_argument("--num-envs", type=positive_int, default=16, help="worlds simulated at a time (default 16)")
    ap.add_argument("--distances-mm", type=float, nargs="+", default=None,
                    help="initial misalignments [mm] (default: the protocol's)")
    add_config_args(ap, ProtocolConfig, exclude=("distances", "trials"), group="protocol",
                    base=load_protocol_config())
    add_config_args(ap, TaskConfig, group="task", base=load_task_config(),
                    exclude=("search_hold", "max_offset", "insertion_offset"))
    ap.add_argument("--trials", type=positive_int, default=9,
                    help="trials per region and distance (default 9: 288 trials per candidate, the count that "
                         "separates rates about 5 points apart)")
    ap.add_argument("--out", required=True, help="output folder (per-candidate results, table, plot)")
    ap.add_argument("--write", action="store_true",
                    help="set the choice as the checkpoint's own (its config.json's sample_levels, or dither)")
    ap.add_argument("--no-progress", action="store_true", help="no progress bars")
    args = ap.parse_args(argv)
    dither = args.dither is not None
    if dither and args.levels is not None:
        ap.error("--levels and --dither scan two settings: give one")

    from sidiff.checkpoint import read_config  # noqa: PLC0415
    from sidiff.diffusion import check_dither  # noqa: PLC0415
    from sidiff.figures import plot_level_scan  # noqa: PLC0415
    from sidiff.levels import (  # noqa: PLC0415
        DEFAULT_DITHERS,
        choose_level,
        default_candidates,
        plateau,
        scan_dither,
        scan_levels,
        write_dither,
        write_sample_levels,
    )

    cfg = read_config(args.checkpoint)
    top = cfg.steps - 1
    if dither:
        try:
            cands = [check_dither(n) for n in (args.dither or DEFAULT_DITHERS)]
        except ValueError as exc:
            ap.error(f"--dither: {exc}")
        scanner, defaults, name = scan_dither, list(DEFAULT_DITHERS), "dither"
    else:
        cands = args.levels if args.levels is not None else default_candidates(cfg.steps)
        scanner, defaults, name = scan_levels, default_candidates(cfg.steps), "levels"
    extra = {"trials": args.trials}
    if args.distances_mm is not None:
        extra["distances"] = tuple(d * 1e-3 for d in args.distances_mm)
    protocol = config_from_args(ProtocolConfig, args, base=load_protocol_config(), **extra)
    offsets = evaluation_grid(protocol=protocol)
    task = config_from_args(TaskConfig, args, base=load_task_config())
    out = Path(args.out)
    what = "dithers [N]" if dither else "second levels"
    print(f"scanning {len(cands)} {what} {cands} of {args.checkpoint} on {len(offsets)} trials "
          f"(seed {args.seed}, {args.shape})", flush=True)
    scan = dict(out=out, seed=args.seed, shape=args.shape, clearance=args.clearance, num_envs=args.num_envs,
                progress=not args.no_progress, device=args.device, task=task)
    found = scanner(args.checkpoint, cands, offsets, **scan)
    others = sorted(set(_on_disk(out, dither)) - set(found))  # written by another process: read back
    if others:
        found.update(scanner(args.checkpoint, others, offsets, **scan))
    missing = [k for k in defaults if k not in found]
    if missing:
        print(f"not scanned yet (default candidates): {missing}", flush=True)
    rates = {k: (r["successes"], r["trials"]) for k, r in found.items()}
    run, chosen = plateau(rates), choose_level(rates)
    head = "dither [N]" if dither else "levels"
    lines = [f"| {head} | success | 95 % interval | avg time, all [s] | reflexes | plateau |",
             "|---|---:|---|---:|---:|---|"]
    csv = [f"{'dither' if dither else 'level'},successes,trials,success_rate,ci_low,ci_high,mean_time_s,reflexes,"
           "plateau,chosen"]
    for k in sorted(found):
        r = found[k]
        lo, hi = r["ci95"]
        mark = "chosen" if k == chosen else ("yes" if k in run else "")
        cell = f"{k:g}" if dither else f"{top}, {k}"
        lines.append(f"| {cell} | {100 * r['success_rate']:.1f} % | [{100 * lo:.1f}, {100 * hi:.1f}] % | "
                     f"{r['mean_time']:.2f} | {r['outcomes'].get('reflex', 0)} | {mark} |")
        csv.append(f"{k:g},{r['successes']},{r['trials']},{r['success_rate']:.6f},{lo:.6f},{hi:.6f},"
                   f"{r['mean_time']:.4f},{r['outcomes'].get('reflex', 0)},{int(k in run)},{int(k == chosen)}")
    table = "\n".join(lines) + "\n"
    write_text_atomic(out / f"{name}.md", table)  # parallel processes may finish together
    write_text_atomic(out / f"{name}.csv", "\n".join(csv) + "\n")
    if dither:
        png = plot_level_scan(rates, chosen, run, out / "dither.png", f"{args.checkpoint}: dither, seed {args.seed}",
                              xlabel="dither std [N] on f_x, f_y")
        choice = {"dither": chosen}
    else:
        png = plot_level_scan(rates, chosen, run, out / "levels.png",
                              f"{args.checkpoint}: second level, seed {args.seed}")
        choice = {"levels": [top, chosen]}
    choice.update({"plateau": run, "seed": args.seed, "shape": args.shape, "trials": len(offsets),
                   "rates": {f"{k:g}": list(v) for k, v in sorted(rates.items())}})
    write_json_atomic(out / "choice.json", choice, indent=1)  # parallel processes may finish together
    print(table)
    print(f"plateau {run}, chosen {name} {choice[name]}")
    print(f"table: {out / (name + '.md')}\nplot: {png}\nchoice: {out / 'choice.json'}")
    if args.write:
        if dither:
            f = write_dither(args.checkpoint, chosen, choice)
        else:
            f = write_sample_levels(args.checkpoint, [top, chosen], choice)
        print(f"wrote {'dither' if dither else 'sample_levels'} {choice[name]} to {f}")
    return choice


if __name__ == "__main__":
    run_recipe(main)
