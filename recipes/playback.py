"""Record a policy on chosen shapes and placements to a Rerun .rrd file.

    python recipes/playback.py --policy teacher-r --shape cuboid --offset-mm 3 0 --out outputs/teacher_r.rrd
    python recipes/playback.py --policy outputs/run1/last --offset-mm 2 2 --offset-mm -4 0 --out outputs/ours.rrd
    rerun outputs/ours.rrd            # or: rerun outputs/ours.rrd --web-viewer
"""

from __future__ import annotations

import argparse

import torch
from tensordict import TensorDict
from tqdm import tqdm

from sidiff.env import PegInHoleEnv
from sidiff.teachers import InsertionTeacher, SearchTeacher, StagedPolicy
from sidiff.viz import EpisodeRecorder


def make_policy(name: str, n: int):
    if name == "teacher-d":
        return StagedPolicy(SearchTeacher(n, randomized=False), InsertionTeacher(n)), "two_stage"
    if name == "teacher-r":
        return StagedPolicy(SearchTeacher(n, randomized=True), InsertionTeacher(n)), "two_stage"
    if name == "insertion":
        return InsertionTeacher(n), "single_stage"
    from sidiff.checkpoint import load_checkpoint  # noqa: PLC0415
    from sidiff.diffusion import make_actor  # noqa: PLC0415

    policy, _ = load_checkpoint(name)
    return make_actor(policy.eval()), "two_stage" if policy.cfg.use_mode else "single_stage"


def main(argv: list[str] | None = None) -> str:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--policy", default="teacher-r", help="teacher-d | teacher-r | insertion | checkpoint folder")
    ap.add_argument("--shape", default="cuboid")
    ap.add_argument("--offset-mm", type=float, nargs=2, action="append", metavar=("X", "Y"),
                    help="x-y misalignment of one world [mm]; repeat for several worlds (default: 3 0)")
    ap.add_argument("--seconds", type=float, default=6.0, help="trial cut-off [s]")
    ap.add_argument("--out", default="outputs/playback.rrd")
    args = ap.parse_args(argv)
    offsets = torch.tensor(args.offset_mm or [[3.0, 0.0]], dtype=torch.float64) * 1e-3
    n = offsets.shape[0]
    policy, schedule = make_policy(args.policy, n)
    env = PegInHoleEnv(args.shape, num_envs=n, schedule=schedule, max_time=args.seconds)
    td = env.reset(TensorDict({"offset": offsets}, [n]))
    rec = EpisodeRecorder(args.out, env.sim, worlds=list(range(n)))
    done = torch.zeros(n, dtype=torch.bool)
    ticks = int(round(args.seconds / (env.decimation * env.sim.dt)))
    with torch.no_grad():
        for _ in tqdm(range(ticks), desc="recording", unit="tick"):
            td = policy(td)
            td = env.step(td)["next"]
            rec.log_tick(float(env.sim.time[0]), mode=td["mode"], z_disp=td["z_disp"])
            fin = td["done"].reshape(-1) & ~done
            for w in torch.nonzero(fin).flatten().tolist():
                rec.log_outcome(float(td["time"][w]), w, bool(td["success"][w]),
                                f"offset ({offsets[w, 0] * 1e3:.1f}, {offsets[w, 1] * 1e3:.1f}) mm")
            done |= fin
            if bool(done.all()):
                break
    rec.close()
    print(f"wrote {args.out}: {n} world(s), outcomes: {td['success'].reshape(-1).tolist()}")
    return args.out


if __name__ == "__main__":
    main()
