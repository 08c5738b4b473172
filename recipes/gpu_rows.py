"""The GPU rows of docs/benchmarks.md in one command (benchmarks, not tests), resumable step by step.

    python recipes/gpu_rows.py --out outputs/gpu_rows --data outputs/demos_off2 --data-d outputs/demos_d_off2  # all
    python recipes/gpu_rows.py --out outputs/gpu_rows --only policy-bench triton-tests  # some steps
    python recipes/gpu_rows.py --out outputs/gpu_rows --dry-run                         # the commands

Each step is one recipe run with the flags docs/benchmarks.md gives; its output goes to ``OUT/logs/NAME.log``
and a finished step (exit 0) writes ``OUT/logs/NAME.done`` with its wall time, so a run cut by a job's time
limit is started again with the same command and goes on with the first unfinished step (the training step
resumes its own checkpoint). ``--budget-s`` starts no step after that many seconds, for jobs of a fixed
length; a resumable step (``forge-train``) is given the budget left as its ``--max-minutes`` and is done only
when its run has reached its last iteration, so the same command in the next job resumes it.
``--deadline-s`` is the hard limit a budget is not: the step still running at that second is killed (its log
kept, no ``.done``), no step starts after it, and ``--pack`` still writes its archive, so a job that must
end by its own time limit brings back what the steps before it measured. Needs a CUDA
device; the env steps also need Warp, Newton and MuJoCo Warp, the training steps only
torch, tensordict and torchrl. ``--data`` is a demonstration buffer (``recipes/collect.py``); without it the
training steps train on the buffer the ``collect`` step writes with the CUDA env. ``--data-d`` is Teacher-D's
buffer for Table II's teacher-d variant (default: the ``collect-d`` step's).
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import torch

from sidiff.cli import positive_int, run_recipe
from sidiff.machine import machine_name

ROOT = Path(__file__).resolve().parent.parent
FORGE_ITERATIONS = 300  #: forge-train's PPO iterations (4,096 x 16 actions each)
#: seconds a resumable step's recipe spends outside its own --max-minutes clock (imports, env build, CUDA-graph
#: capture before it, the last save after): taken off the budget it is given, so that it ends before the deadline
RESUME_MARGIN_S = 45
KEPT = range(250, 2001, 250)  #: the training step's kept epochs (--keep-every 250)
SHAPES = ["cuboid", "cylinder", "usb_a", "hexagonal_prism", "pentagonal_prism", "triangular_prism"]


#: MuJoCo Warp's own benchmark on the contact-rich scene its wheel ships, at the world counts given.
_MJW_ANCHOR = """
import pathlib, subprocess, sys
import mujoco_warp
scene = pathlib.Path(mujoco_warp.__file__).parent / "test_data" / "aloha_pot" / "scene.xml"
for n in sys.argv[1:]:
    print(f"aloha_pot, {n} worlds:", flush=True)
    subprocess.run([sys.executable, "-m", "mujoco_warp.testspeed", str(scene), "--nworld", n, "--nstep", "200",
                    "--format", "short"], check=True)
"""


@dataclass(frozen=True)
class Step:
    """One benchmark run: ``argv`` after the interpreter (a recipe path or ``-m module``)."""

    name: str
    argv: tuple[str, ...]
    what: str
    #: the recipe takes ``--max-minutes`` (a resumable run): under ``--budget-s`` it gets the budget left, and
    #: the step is done only once ``finished`` says so (else the next job resumes it)
    resumable: bool = False
    finished: Callable[[], bool] | None = None


def forge_finished(run: Path) -> bool:
    """Whether the PPO run in ``run`` (``recipes/train_rl.py --out``) reached its last iteration."""
    from sidiff.checkpoint import CheckpointError, read_meta  # noqa: PLC0415
    from sidiff.forge import FORMAT_VERSION  # noqa: PLC0415

    try:
        train = read_meta(run / "last", FORMAT_VERSION, kind="FORGE checkpoint")["train"]
    except CheckpointError:  # no checkpoint yet (or a foreign one: train_rl.py names the fault when it resumes)
        return False
    return int(train["iteration"]) >= int(train["ppo"]["iterations"])


#: Table II's variants: (name, buffer, train.py flags, distill.py flags), trained and distilled as the shipped pair.
_TABLE2 = (("full", "r", (), ()), ("no-bbs", "r", ("--no-bbs",), ("--no-balanced",)),
           ("no-mode", "r", ("--no-mode-embedding",), ()), ("teacher-d-data", "d", (), ()))


def _table2(out: Path, demos: Path, demos_d: Path) -> list[Step]:
    """Table II on one card: each variant's DDPM (300 epochs, the shipped recipe), its 2-step student, and
    both evaluated on the cuboid (288 trials each; the students at the shipped student's levels 49, 6)."""
    runs, plan = out / "runs", []
    for name, src, train_flags, distill_flags in _TABLE2:
        data = str(demos if src == "r" else demos_d)
        plan.append(Step(f"t2-train-{name}", ("recipes/train.py", "--data", data, "--out", str(runs / f"t2_{name}"),
                                              "--epochs", "300", "--save-every", "50", *train_flags, "--device",
                                              "cuda", "--no-progress"),
                         f"Table II, {name}: the DDPM-50, 300 epochs as the shipped checkpoint"))
        plan.append(Step(f"t2-distill-{name}", ("recipes/distill.py", "--teacher", str(runs / f"t2_{name}" / "last"),
                                                "--data", data, "--out", str(runs / f"t2_{name}_cm"), "--epochs",
                                                "60", "--seed", "2", *distill_flags, "--device", "cuda",
                                                "--no-progress"),
                         f"Table II, {name}: its 2-step student, distilled as the shipped one"))
    for kind, suffix, extra in (("ddpm", "", ()), ("student", "_cm", ("--sampler-levels", "49", "6")),
                                ("ddpm-dither", "", ("--dither", "3")),
                                ("student-dither", "_cm", ("--sampler-levels", "49", "6", "--dither", "3"))):
        methods = [a for name, *_ in _TABLE2 for a in ("--method", f"{name}={runs / f't2_{name}{suffix}' / 'last'}")]
        plan.append(Step(f"t2-eval-{kind}", ("recipes/evaluate.py", "--device", "cuda", "--num-envs", "288",
                                             "--trials", "9", *methods, *extra, "--out", str(out / f"eval_t2_{kind}"),
                                             "--no-progress"),
                         f"Table II: the four {kind} variants on the cuboid, 288 trials each (-dither: at the "
                         "shipped pair's 3 N, docs/policy.md)"))
    return plan


def steps(out: Path, data: Path | None, data_d: Path | None = None) -> list[Step]:
    """The GPU rows in the order they run (the cheap, self-contained ones first). ``data`` and ``data_d``:
    Teacher-R and Teacher-D demonstration buffers (default: those the ``collect`` steps write)."""
    runs = out / "runs"
    demos = data if data is not None else out / "demos_gpu"
    demos_d = data_d if data_d is not None else out / "demos_gpu_d"
    ddpm, student = "checkpoints/sidiff-cuboid-offaxis", "checkpoints/sidiff-cuboid-offaxis-consistency"
    press = ("recipes/bench_env.py", "--device", "cuda", "--num-envs", "4096", "16384", "--ticks", "20", "--policy",
             "push-down")
    ddpm_triton = ("recipes/bench_env.py", "--device", "cuda", "--num-envs", "4096", "--ticks", "20", "--policy", ddpm,
                   "--triton", "bf16", "--split")
    it8 = ("--set", "contact.iterations=8")  # the solver's Newton iterations capped (docs/physics.md, [contact])
    fused = ("--fused",)  # the controller and sensing as two Warp kernels a step (sidiff.sim.fused; CUDA's default)
    torch_step = ("--no-fused",)  # the torch step instead: the baselines of the fused rows
    teacher_r = ("recipes/evaluate.py", "--method", "teacher-r", "--device", "cuda", "--num-envs", "288", "--trials",
                 "9", "--shape", "cuboid", "--no-progress")
    rows = [a for s in SHAPES for a in ("--shape", s)]  # the six shapes at their 0.1 mm clearance
    prisms = [a for s in SHAPES[3:] for a in ("--shape", s)]
    yaw1 = ("--set", "pose_error.hole_yaw=1.0")  # the hole turned by up to 1 deg (shipped: 0.3)

    def forge_train(name: str, run: str, what: str, *extra: str) -> Step:
        """A FORGE training run into ``runs/run`` (the paper-sized PPO settings plus ``extra``), resumable."""
        return Step(name, ("recipes/train_rl.py", "--out", str(runs / run), "--device", "cuda", "--num-envs", "4096",
                           "--iterations", str(FORGE_ITERATIONS), "--minibatches", "8", "--epochs", "5", *extra,
                           "--no-progress"), what, resumable=True, finished=lambda: forge_finished(runs / run))

    def forge_eval(name: str, label: str, run: str, result: str, what: str, *args: str) -> Step:
        """``runs/run``'s agent as method ``label`` on the protocol's rows given in ``args``, 288 trials each."""
        return Step(name, ("recipes/evaluate.py", "--method", f"{label}={runs / run / 'last'}", "--device", "cuda",
                           "--num-envs", "288", "--trials", "9", *args, "--out", str(out / result), "--resume",
                           "--no-progress"), what)

    return [
        Step("policy-bench", ("recipes/bench_policy.py", "--device", "cuda", "--batch", "1", "4096", "--tf32", "--bf16",
                              "--triton-cols", "8", "16", "--compile", "--triton-rows"),
             "batch-1 and batch-4096 actions/s: the 50-step chain eager, CUDA graph, one Triton kernel, "
             "TorchInductor; few-step"),
        Step("triton-tests", ("-m", "pytest", "-q", "-m", "gpu", "tests/test_triton_chain.py",
                              "tests/test_triton_rows.py", "-p", "no:cacheprovider"),
             "the one-kernel chains (batch 1 with 64 programs, and a batch) against the eager chain, eager and "
             "replayed"),
        Step("cuda-env-tests", ("-m", "pytest", "-q", "-m", "gpu", "tests/test_env_cuda.py", "-p", "no:cacheprovider"),
             "the CUDA env's tests: graphs against eager, collectors, teachers, run_trials with worlds ending apart"),
        Step("collect", ("recipes/collect.py", "--device", "cuda", "--out", str(out / "demos_gpu"),
                         "--num-envs", "512", "--no-progress"),
             "the paper-sized collection (300 search + 1,500 insertion trials) on the CUDA env, timed"),
        Step("train-2000", ("recipes/train.py", "--data", str(demos), "--out", str(runs / "ours2000"),
                            "--epochs", "2000", "--save-every", "50", "--keep-every", "250", "--device", "cuda",
                            "--no-progress"),
             "the paper's 2,000 epochs, every 250th epoch kept for success against training length"),
        Step("distill-2000", ("recipes/distill.py", "--teacher", str(runs / "ours2000" / "last"), "--data", str(demos),
                              "--out", str(runs / "cm2000"), "--epochs", "60", "--seed", "2", "--device", "cuda",
                              "--no-progress"),
             "the 2-step consistency student of the 2,000-epoch DDPM"),
        Step("levels-2000", ("recipes/tune_levels.py", "--checkpoint", str(runs / "cm2000" / "last"), "--device",
                             "cuda", "--num-envs", "288", "--out", str(out / "levels_cm2000"), "--write",
                             "--no-progress"),
             "the student's second level, chosen on 288 validation trials (seed 1000) per candidate, written into it"),
        Step("epochs-eval", ("recipes/evaluate.py", "--device", "cuda", "--num-envs", "96", "--shape", "cuboid",
                             *[a for e in KEPT for a in ("--method", f"e{e}={runs / 'ours2000' / f'epoch_{e:05d}'}")],
                             "--method", f"cm2000={runs / 'cm2000' / 'last'}", "--out", str(out / "eval_epochs"),
                             "--no-progress"),
             "success against training length: the kept DDPM-50 snapshots and the student, 96 cuboid trials each"),
        Step("student-shapes", ("recipes/evaluate.py", "--device", "cuda", "--num-envs", "288", "--trials", "9",
                                "--method", f"cm2000={runs / 'cm2000' / 'last'}", "--shape", "cuboid", "--shape",
                                "cylinder", "--shape", "usb_a", "--out", str(out / "eval_student"), "--no-progress"),
             "the 2,000-epoch student on the cuboid and the two unseen shapes of issue 15, 288 trials each"),
        Step("env-scaling", ("recipes/bench_env.py", "--device", "cuda", "--num-envs", "4096", "16384", "32768",
                             "--ticks", "20"),
             "env-steps/s and CUDA memory per world at 4,096 / 16,384 / 32,768 worlds"),
        Step("env-scaling-fk", ("recipes/bench_env.py", "--device", "cuda", "--num-envs", "16384", "32768",
                                "--ticks", "20", "--newton-fk"),
             "env-scaling's two large rows with Newton's forward kinematics kept after every step (skipped by "
             "default since session 47): the A/B baseline of that cut, run beside env-scaling"),
        Step("env-press", (*press, *torch_step),
             "the env with every peg pressed onto the board (push-down, 7 N): the contact-loaded rate to set "
             "beside mjw-anchor's contact-rich scene (the zero-action rows have no peg contact)"),
        Step("sim-protocol", ("recipes/bench_sim.py", "--device", "cuda", "--num-envs", "4096", "16384", "--graph",
                              "whole", "--placement", "protocol", "--warmup", "5", "--ticks", "20", *torch_step),
             "the physics of env-press without the env layer (the env's trial draws with pose errors, 7 N down): "
             "env-press over sim-protocol is the env's own share, sim-protocol over the press placement the contact's"),
        Step("env-press-it8", (*press, *torch_step, *it8),
             "env-press with the solver's Newton iterations capped at 8 (default 50): MuJoCo Warp iterates until the "
             "batch's slowest world converges (about 13 a step against 2.3 a world on MuJoCo C)"),
        Step("fused-tests", ("-m", "pytest", "-q", "-m", "gpu", "tests/test_env_cuda.py", "-k", "fused",
                             "-p", "no:cacheprovider"),
             "the fused step replayed from a whole and a split capture and eager, against the torch step"),
        Step("env-press-fused", (*press, *fused),
             "env-press with the fused step (two Warp kernels a physics step for the controller and sensing, against "
             "about 250 torch launches)"),
        Step("env-press-fused-fk", (*press, *fused, "--newton-fk"),
             "env-press-fused with Newton's forward kinematics kept after every step: the contact-loaded A/B of "
             "that cut (env-scaling-fk is the zero-action one)"),
        Step("fused-eval-base", (*teacher_r, *torch_step, "--out", str(out / "eval_fused_base")),
             "Teacher-R on 288 cuboid trials on the CUDA env with the torch step: the baseline of fused-eval"),
        Step("fused-eval", (*teacher_r, "--fused", "--out", str(out / "eval_fused")),
             "the same trials with the fused step: protocol success unchanged?"),
        Step("env-profile", ("recipes/bench_env.py", "--device", "cuda", "--num-envs", "4096", "16384", "--ticks",
                             "10", "--policy", "push-down", "--graph", "off", "--profile", "5", *torch_step),
             "where the contact-loaded tick goes (issue 17's 10 M target): Warp's physics against torch's controller "
             "and sensing kernels, device milliseconds a tick and launches, eager so that every kernel is seen"),
        Step("env-profile-zero", ("recipes/bench_env.py", "--device", "cuda", "--num-envs", "16384", "32768",
                                  "--ticks", "10", "--graph", "off", "--profile", "5"),
             "where the zero-action tick goes with the fused step (issue 17's 10 M at 16,384+ worlds): device "
             "milliseconds a tick by kernel, eager"),
        Step("env-ddpm", ("recipes/bench_env.py", "--device", "cuda", "--num-envs", "4096", "--ticks", "20",
                          "--policy", ddpm, "--split", *torch_step),
             "policy (DDPM-50) and env in the loop at 4,096 worlds"),
        Step("env-ddpm-triton", (*ddpm_triton, *torch_step),
             "the same with the DDPM-50 chain as one Triton kernel for the batch (bf16)"),
        Step("env-ddpm-triton-it8", (*ddpm_triton, *torch_step, *it8),
             "env-ddpm-triton with the solver's Newton iterations capped at 8: the policy-and-env target at 4,096 "
             "worlds with both levers in"),
        Step("env-ddpm-triton-fused", (*ddpm_triton, *fused),
             "env-ddpm-triton with the fused step: the policy-and-env target at 4,096 worlds"),
        Step("env-student", ("recipes/bench_env.py", "--device", "cuda", "--num-envs", "4096", "--ticks", "20",
                             "--policy", student),
             "policy (2-step student) and env in the loop at 4,096 worlds"),
        Step("mjw-anchor", ("-c", _MJW_ANCHOR, "4096", "16384"),
             "MuJoCo Warp's own testspeed on the contact-rich aloha_pot scene its wheel ships, same card"),
        Step("soak", ("recipes/soak_env.py", "--device", "cuda", "--num-envs", "4096", "--ticks", "2000",
                      "--policy", "teacher-r", "--reports", "5"),
             "8.2 M world-ticks of Teacher-R under a collector: NaNs, blow-ups, memory drift"),
        Step("collect-d", ("recipes/collect.py", "--device", "cuda", "--teacher", "D", "--out", str(demos_d),
                           "--num-envs", "512", "--no-progress"),
             "Teacher-D's demonstrations for Table II (used when --data-d is not given)"),
        *_table2(out, demos, demos_d),
        Step("blowups-01", ("recipes/evaluate.py", "--method", "teacher-r", "--device", "cuda", "--num-envs", "1152",
                            "--trials", "36", *rows, "--out", str(out / "eval_01"), "--resume", "--no-progress"),
             "Teacher-R, 1,152 trials on each 0.1 mm row of Table I: the blow-up count"),
        Step("cylinder-flags", ("recipes/evaluate.py", "--method", "teacher-r", "--device", "cuda", "--num-envs",
                                "1152", "--trials", "36", "--shape", "cylinder", "--out", str(out / "eval_cyl"),
                                "--resume", "--no-progress"),
             "Teacher-R on the cylinder alone, 1,152 trials: which engine flag its overflowed trials raise"),
        Step("blowups-02", ("recipes/evaluate.py", "--method", "teacher-r", "--device", "cuda", "--num-envs", "1152",
                            "--trials", "36", "--clearance", "0.0002", *prisms, "--out", str(out / "eval_02"),
                            "--resume", "--no-progress"),
             "the same on the three prisms at 0.2 mm (10,368 trials over the nine rows)"),
        Step("teacher-d-01", ("recipes/evaluate.py", "--method", "teacher-d", "--device", "cuda", "--num-envs",
                              "1152", "--trials", "36", *rows, "--out", str(out / "eval_d_01"), "--resume",
                              "--no-progress"),
             "Teacher-D, 1,152 trials on each 0.1 mm row: the teachers' order beside blowups-01"),
        Step("teacher-d-02", ("recipes/evaluate.py", "--method", "teacher-d", "--device", "cuda", "--num-envs",
                              "1152", "--trials", "36", "--clearance", "0.0002", *prisms, "--out",
                              str(out / "eval_d_02"), "--resume", "--no-progress"),
             "the same on the three prisms at 0.2 mm"),
        Step("ddpm-eval", ("recipes/evaluate.py", "--device", "cuda", "--num-envs", "288", "--trials", "9",
                           "--method", f"ddpm={ddpm}", "--shape", "cuboid", "--shape", "usb_a",
                           "--out", str(out / "eval_ddpm"), "--resume", "--no-progress"),
             "the shipped DDPM-50 on the cuboid and USB-A, 288 trials each: the baseline of triton-eval"),
        Step("triton-eval", ("recipes/evaluate.py", "--device", "cuda", "--num-envs", "288", "--trials", "9",
                             "--method", f"ddpm={ddpm}", "--shape", "cuboid", "--shape", "usb_a", "--triton",
                             "bf16", "--out", str(out / "eval_triton"), "--resume", "--no-progress"),
             "the same trials and draws with the chain as one Triton kernel in bf16: protocol success unchanged?"),
        forge_train("forge-train", "forge",
                    f"the FORGE-style PPO baseline (issue 18): 4,096 worlds x 16 actions, {FORGE_ITERATIONS} "
                    "iterations over the 1 -> 0.4 -> 0.1 mm curriculum, resumed across jobs; its curve and wall time"),
        forge_eval("forge-eval-01", "forge", "forge", "eval_forge_01",
                   "the PPO agent on the six 0.1 mm rows of Table I, 288 trials each", *rows),
        forge_eval("forge-eval-02", "forge", "forge", "eval_forge_02", "the same on the three prisms at 0.2 mm",
                   "--clearance", "0.0002", *prisms),
        forge_train("forge-train-yaw", "forge_yaw",
                    "forge-train with the hole's yaw error drawn in +-1 deg (the shipped +-0.3 deg is below every "
                    "shape's cliff, docs/results.md): an agent that must learn to turn the peg, for issue 18's prism "
                    "pattern", *yaw1),
        forge_eval("forge-eval-yaw", "forge-yaw", "forge_yaw", "eval_forge_yaw",
                   "the yaw-trained agent on the six 0.1 mm rows of Table I at the shipped scene, beside forge-eval-01",
                   *rows),
        Step("soak-random", ("recipes/soak_env.py", "--device", "cuda", "--num-envs", "4096", "--ticks", "2000",
                             "--policy", "random", "--reports", "5"),
             "8.2 M world-ticks of uniform random F_ff under a collector: NaNs, blow-ups, memory drift"),
        forge_train("forge-train-yaw-m5", "forge_yaw_m5",
                    "forge-train-yaw with torques up to 5 N m an axis: the shipped 0.5 N m turns the hand by about "
                    "0.05 deg, too little to enter a hole turned past 0.3 deg; a 5 N m yaw wiggle enters every hole "
                    "to 0.6 deg (docs/results.md)", *yaw1, "--torque-scale", "5.0"),
        forge_eval("forge-eval-yaw-m5", "forge-yaw-m5", "forge_yaw_m5", "eval_forge_yaw_m5",
                   "that agent on the six 0.1 mm rows at the shipped scene", *rows),
        forge_eval("forge-eval-yaw-m5-06", "forge-yaw-m5", "forge_yaw_m5", "eval_forge_yaw_m5_06",
                   "the same with the hole's yaw in +-0.6 deg, beyond the cuboid's and the triangle's 0.3-0.45 deg "
                   "cliff: does a turning agent keep its training shape and lose the prisms (the paper's pattern)?",
                   *rows, "--set", "pose_error.hole_yaw=0.6"),
    ]


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", default="outputs/gpu_rows", help="output folder (default outputs/gpu_rows)")
    ap.add_argument("--data", default=None, help="demonstration buffer for the training steps (default: collect's)")
    ap.add_argument("--data-d", default=None,
                    help="Teacher-D demonstration buffer for Table II's teacher-d variant (default: collect-d's)")
    ap.add_argument("--only", nargs="+", default=None, metavar="STEP", help="run these steps (default: all)")
    ap.add_argument("--budget-s", type=positive_int, default=None,
                    help="start no step after this many seconds (the step in flight finishes)")
    ap.add_argument("--deadline-s", type=positive_int, default=None,
                    help="kill the step still running this many seconds after the start and start no more "
                         "(the pack is still written)")
    ap.add_argument("--redo", action="store_true", help="run finished steps again")
    ap.add_argument("--dry-run", action="store_true", help="print the commands and exit")
    ap.add_argument("--pack", default=None, metavar="TGZ",
                    help="at the end, write OUT's logs and result files (results.json, tables, heatmaps) into "
                         "this one .tar.gz, for a job that can bring back only a few files")
    args = ap.parse_args(argv)
    out = Path(args.out).resolve()  # the steps run in the repository root
    plan = steps(out, *(Path(d).resolve() if d else None for d in (args.data, args.data_d)))
    names = [s.name for s in plan]
    if args.only:
        unknown = [n for n in args.only if n not in names]
        if unknown:
            ap.error(f"--only: unknown step(s) {unknown} (one of {names})")
        plan = [s for s in plan if s.name in args.only]
    for flag, d in (("--data", args.data), ("--data-d", args.data_d)):
        if d is not None and not Path(d).is_dir():
            ap.error(f"{flag} {d!r}: no such buffer folder")
    if not args.dry_run and not torch.cuda.is_available():  # on a CPU the GPU tests would pass by skipping
        ap.error("needs a CUDA device, and torch sees none (--dry-run prints the commands)")
    if args.dry_run:
        for s in plan:
            print(f"{s.name}: {s.what}\n    python {' '.join(s.argv)}")
        return {"steps": [s.name for s in plan]}
    logs = out / "logs"
    logs.mkdir(parents=True, exist_ok=True)
    print(f"machine: {machine_name()}")
    t0, summary = time.monotonic(), {}
    for s in plan:
        done = logs / f"{s.name}.done"
        if done.exists() and not args.redo:
            summary[s.name] = f"done before ({done.read_text().strip()})"
            continue
        if args.budget_s is not None and time.monotonic() - t0 > args.budget_s:
            summary[s.name] = "not started (budget)"
            continue
        left = None if args.deadline_s is None else args.deadline_s - (time.monotonic() - t0)
        if left is not None and left <= 0:
            summary[s.name] = "not started (deadline)"
            continue
        print(f"== {s.name}: {s.what}", flush=True)
        t = time.monotonic()
        argv = list(s.argv)
        if s.resumable and args.budget_s is not None:  # end cleanly within the budget; the next job resumes
            argv += ["--max-minutes", f"{max(0.5, (args.budget_s - (t - t0) - RESUME_MARGIN_S) / 60):.2f}"]
        with open(logs / f"{s.name}.log", "a" if s.resumable else "w") as fh:
            try:
                rc = subprocess.run([sys.executable, *argv], cwd=ROOT, stdout=fh, stderr=subprocess.STDOUT,
                                    timeout=left).returncode
            except subprocess.TimeoutExpired:
                rc = None
        wall = time.monotonic() - t
        if rc is None:  # killed at the deadline: its log stays, it is not done, nothing after it starts
            summary[s.name] = f"killed at the deadline ({args.deadline_s} s), {wall:.1f} s"
            print(f"    killed at the deadline after {wall:.1f} s (log: {logs / f'{s.name}.log'})", flush=True)
            continue
        cut = rc == 0 and s.finished is not None and not s.finished()
        if rc == 0 and not cut:
            done.write_text(f"{wall:.1f} s\n")
        summary[s.name] = f"rc {rc}, {wall:.1f} s" + (", cut: run the same command to resume" if cut else "")
        tail = (logs / f"{s.name}.log").read_text().splitlines()[-6:]
        print("\n".join(f"    {line}" for line in tail), flush=True)
        if cut:  # the steps after it need its result
            break
    print("| step | status |\n|---|---|")
    for name, status in summary.items():
        print(f"| {name} | {status} |")
    if args.pack:
        print(f"packed {_pack(out, Path(args.pack))}")
    return summary


#: what --pack keeps of OUT: the logs and each evaluation's results (not checkpoints or buffers)
_PACKED = ("*.log", "*.done", "results.json", "*.md", "*.csv", "*.png")


def _pack(out: Path, tgz: Path) -> str:
    """OUT's logs and result files in one .tar.gz at ``tgz``; the count of files and the size."""
    import tarfile  # noqa: PLC0415

    files = sorted({p for pat in _PACKED for p in out.rglob(pat) if p.is_file()})
    tgz.parent.mkdir(parents=True, exist_ok=True)
    with tarfile.open(tgz, "w:gz") as tar:
        for p in files:
            tar.add(p, arcname=str(p.relative_to(out.parent)))
    return f"{len(files)} files, {tgz.stat().st_size / 2**20:.1f} MB: {tgz}"


if __name__ == "__main__":
    run_recipe(main)
