"""Train the mode-conditioned force-domain DDPM from a demonstration buffer on disk.

    python recipes/train.py --data outputs/demos --out outputs/run1            # paper defaults
    python recipes/train.py --synthetic 20000 --out outputs/toy --epochs 20 --batch-size 1024
    python recipes/train.py ... --no-mode-embedding      # ablation
    python recipes/train.py ... --no-bbs                 # ablation
    python recipes/train.py ... --modes 1 --no-mode-embedding --no-bbs   # TacDiffusion: insertion data only
    torchrun --standalone --nproc_per_node 2 recipes/train.py ...   # data-parallel (gloo on CPU, NCCL on CUDA)
Re-running with the same --out resumes from outputs/.../last exactly (use --no-resume to start over; another
--epochs needs --extend).
With torchrun, --batch-size is the global batch: each rank draws batch-size / nproc balanced samples.
"""

from __future__ import annotations

import argparse
import os

from sidiff.cli import add_config_args, config_from_args, run_recipe
from sidiff.data import load_buffer, select_modes, synthetic_two_mode
from sidiff.diffusion import DiffusionConfig
from sidiff.training import TrainConfig, train


def main(argv: list[str] | None = None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    src = ap.add_mutually_exclusive_group(required=True)
    src.add_argument("--data", help="replay buffer folder written by the collection recipe")
    src.add_argument("--synthetic", type=int, metavar="N", help="train on N samples of the synthetic two-mode set")
    ap.add_argument("--out", required=True, help="output folder (checkpoints, train_log.jsonl)")
    ap.add_argument("--no-bbs", action="store_true", help="ablation: uniform batches (= --no-balanced)")
    ap.add_argument("--no-mode-embedding", action="store_true", help="ablation: no mode token (= --no-use-mode)")
    ap.add_argument("--modes", type=int, nargs="+", choices=(0, 1), default=None,
                    help="train only on the samples of these modes (0 search, 1 insertion; default both)")
    ap.add_argument("--no-resume", action="store_true", help="start over instead of resuming OUT/last")
    ap.add_argument("--no-progress", action="store_true", help="no progress bar")
    ap.add_argument("--extend", action="store_true",
                    help="resume OUT/last with another --epochs: the cosine is re-planned over the new epochs")
    add_config_args(ap, TrainConfig, group="training")
    # sample_levels: a distilled policy's consistency levels; train.py makes a DDPM
    add_config_args(ap, DiffusionConfig, group="policy", exclude=("num_modes", "sample_levels"))
    args = ap.parse_args(argv)

    pcfg = config_from_args(DiffusionConfig, args, **({"use_mode": False} if args.no_mode_embedding else {}))
    tcfg = config_from_args(TrainConfig, args, **({"balanced": False} if args.no_bbs else {}))
    data = load_buffer(args.data) if args.data else synthetic_two_mode(args.synthetic, seed=tcfg.seed)
    prov = {"data": args.data or f"synthetic_two_mode({args.synthetic}, seed={tcfg.seed})", "seed": tcfg.seed}
    if args.modes is not None:
        data = select_modes(data, args.modes)
        prov["modes"] = sorted(set(args.modes))
    policy = train(data, args.out, pcfg, tcfg, provenance=prov, resume=not args.no_resume, extend=args.extend,
                   progress=not args.no_progress)
    if os.environ.get("RANK", "0") == "0":
        print(f"checkpoint: {args.out}/last ({sum(p.numel() for p in policy.parameters()):,} parameters)")
    return policy


if __name__ == "__main__":
    run_recipe(main)
