"""Distil a trained DDPM checkpoint into a few-step consistency sampler (sidiff.distill; docs/policy.md).

    python recipes/distill.py --teacher checkpoints/sidiff-cuboid --data outputs/demos_r --out outputs/runs/cm
    python recipes/evaluate.py --method cm=outputs/runs/cm/last --sampler-steps 2   # its own sampler, 2 steps
Re-running with the same --out resumes from OUT/last (--no-resume starts over).
"""

from __future__ import annotations

import argparse

from sidiff.cli import add_config_args, config_from_args, run_recipe
from sidiff.data import load_buffer
from sidiff.distill import DistillConfig, distill


def main(argv: list[str] | None = None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--teacher", required=True, help="DDPM checkpoint folder (e.g. checkpoints/sidiff-cuboid)")
    ap.add_argument("--data", required=True, help="replay buffer folder (the teacher's demonstrations)")
    ap.add_argument("--out", required=True, help="output folder (OUT/last, distill_log.jsonl)")
    ap.add_argument("--no-resume", action="store_true", help="start over instead of resuming OUT/last")
    ap.add_argument("--no-progress", action="store_true", help="no progress bar")
    add_config_args(ap, DistillConfig, group="distillation")
    args = ap.parse_args(argv)
    cfg = config_from_args(DistillConfig, args)
    student = distill(args.teacher, load_buffer(args.data), args.out, cfg, provenance={"data": args.data},
                      resume=not args.no_resume, progress=not args.no_progress)
    print(f"checkpoint: {args.out}/last (objective {student.cfg.objective}, "
          f"{sum(p.numel() for p in student.parameters()):,} parameters)")
    return student


if __name__ == "__main__":
    run_recipe(main)
