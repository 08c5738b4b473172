"""Train the FORGE-style RL baseline with TorchRL PPO (sidiff.forge, sidiff.rl; docs/forge.md).

    python recipes/train_rl.py --out outputs/forge --device cuda --num-envs 4096 --iterations 300
    python recipes/train_rl.py --out outputs/forge --device cuda --max-minutes 9     # one job; run again to resume
    python recipes/train_rl.py --out outputs/forge_tiny --num-envs 4 --horizon 8 --iterations 3 --minibatches 2
    python recipes/train_rl.py --out outputs/forge --device cuda --iterations 400 --extend   # 100 more at 0.1 mm
    python recipes/evaluate.py --method forge=outputs/forge/last --device cuda --num-envs 96 --out outputs/eval

Re-running with the same --out resumes from OUT/last (--no-resume starts over); a finished run goes on only
with --extend and a larger --iterations (its curriculum stages kept, the added iterations at the last
clearance). Writes OUT/last (the
checkpoint), OUT/train_log.jsonl and OUT/training_curve.png. The curriculum (--curriculum, clearances in m;
--stage-fractions, the share of the iterations of each) defaults to FORGE's 1 -> 0.4 -> 0.1 mm on the cuboid.
``--scene`` / ``--set SECTION.KEY=VALUE`` train on another scene (docs/evaluation.md, "Another scene"), e.g.
``--set pose_error.hole_yaw=1.0``; the checkpoint records the scene, and a resume on another is refused.
"""

from __future__ import annotations

import argparse
import functools

from sidiff.cli import add_config_args, add_scene_args, config_from_args, run_recipe, scene_from_args
from sidiff.forge import ForgeConfig, make_forge_env
from sidiff.rl import PPOConfig, train_forge


def main(argv: list[str] | None = None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", required=True, help="run folder (checkpoint, log, curve)")
    ap.add_argument("--device", default="cpu", help="cpu or cuda[:k] (cuda runs MuJoCo Warp; default cpu)")
    ap.add_argument("--max-minutes", type=float, default=None,
                    help="end this job cleanly after the iteration that passes this many minutes (resume later)")
    ap.add_argument("--no-resume", action="store_true", help="start over instead of resuming OUT/last")
    ap.add_argument("--extend", action="store_true",
                    help="resume a run with a larger --iterations (stages kept; the added ones at the last clearance)")
    ap.add_argument("--no-progress", action="store_true", help="no progress bar")
    ap.add_argument("--fused", action=argparse.BooleanOptionalAction, default=None,
                    help="the env's controller and sensing as two Warp kernels a step (sidiff.sim.fused; cuda only; "
                         "the default there); --no-fused: the torch step")
    add_config_args(ap, PPOConfig, group="ppo")
    add_config_args(ap, ForgeConfig, group="agent")
    add_scene_args(ap)
    args = ap.parse_args(argv)
    try:
        scene = scene_from_args(args)
    except ValueError as exc:
        ap.error(str(exc))
    if args.max_minutes is not None and not args.max_minutes > 0:
        raise ValueError(f"--max-minutes must be positive, got {args.max_minutes!r}")
    if args.fused and not str(args.device).startswith("cuda"):
        ap.error(f"--fused runs on MuJoCo Warp on CUDA: give --device cuda, got --device {args.device}")
    ppo = config_from_args(PPOConfig, args)
    cfg = config_from_args(ForgeConfig, args)
    factory = None if args.fused is None else functools.partial(make_forge_env, fused=args.fused)
    last = train_forge(args.out, cfg, ppo, device=args.device, resume=not args.no_resume,
                       max_minutes=args.max_minutes, progress=not args.no_progress, extend=args.extend,
                       env_factory=factory, scene_cfg=scene)
    print(f"checkpoint: {last}")
    print(f"training curve: {last.parent / 'training_curve.png'}")
    return last


if __name__ == "__main__":
    run_recipe(main)
