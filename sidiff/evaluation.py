"""The evaluation protocol (paper Sec. IV-B; ``envs/task.toml`` ``[protocol]``): trials at given placements,
the task's cut-off, success rate and average times."""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import torch
from tensordict import TensorDict
from torchrl.envs import TransformedEnv
from tqdm import tqdm

from sidiff.env import PegInHoleEnv
from sidiff.placement import sample_pose_errors, trial_generator
from sidiff.teachers import trial_params_of

__all__ = ["TrialResults", "record_trace", "run_trials", "wilson_interval"]


def wilson_interval(k: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """The Wilson score interval (95 % for z = 1.96) of ``k`` successes in ``n`` trials, as fractions
    (nan, nan) for n = 0."""
    if n == 0:
        return (float("nan"), float("nan"))
    p = k / n
    den = 1 + z * z / n
    mid = (p + z * z / (2 * n)) / den
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / den
    return (mid - half, mid + half)


@dataclass
class TrialResults:
    """Per-trial outcome: ``offsets`` (T, 2) [m], ``success`` (T,) bool, ``time`` (T,) [s] (6 s for a
    failure), ``reflex`` (T,) bool (a reflex stopped the trial), ``blown_up`` (T,) bool (a numerical blow-up
    ended it: a bug, counted apart), ``pose_error`` (T, 5) [rad] (the trial's pose errors), ``overflow`` (T,)
    int32 (the engine's capacity overflows during the trial, bits of
    :meth:`sidiff.sim.backend.PhysicsBackend.overflow`; non-zero: the trial ran on dropped contacts or
    constraint rows and does not measure the task), ``engine_overflow`` (T,) int32 (the engine's own flags
    behind it, iteration limits included: :meth:`~sidiff.sim.backend.PhysicsBackend.engine_overflow`) and
    ``engine_flags`` (each flag's name -> the number of trials that raised it). A failure that is
    neither reflex nor blow-up is a timeout. ``params``: the policy's per-trial draws, name -> (T,) float64
    (a staged teacher's Algorithm 1 parameters, :meth:`sidiff.teachers.SearchTeacher.trial_params`), or
    ``None`` for a policy without any."""

    offsets: torch.Tensor
    success: torch.Tensor
    time: torch.Tensor
    reflex: torch.Tensor | None = None
    blown_up: torch.Tensor | None = None
    pose_error: torch.Tensor | None = None
    params: dict[str, torch.Tensor] | None = None
    overflow: torch.Tensor | None = None
    engine_overflow: torch.Tensor | None = None
    engine_flags: dict[str, int] | None = None

    def __post_init__(self) -> None:
        t = self.success.shape[0]
        if self.overflow is None:
            self.overflow = torch.zeros(t, dtype=torch.int32)
        if self.engine_overflow is None:
            self.engine_overflow = torch.zeros(t, dtype=torch.int32)
        if self.engine_flags is None:
            self.engine_flags = {}
        if self.reflex is None:
            self.reflex = torch.zeros(t, dtype=torch.bool)
        if self.blown_up is None:
            self.blown_up = torch.zeros(t, dtype=torch.bool)
        if self.pose_error is None:
            self.pose_error = torch.zeros(t, 5, dtype=torch.float64)

    @property
    def labels(self) -> list[str]:
        """Each trial's outcome: ``success``, else ``reflex``, else ``blow_up``, else ``timeout``."""
        return ["success" if s else "reflex" if r else "blow_up" if b else "timeout"
                for s, r, b in zip(self.success.tolist(), self.reflex.tolist(), self.blown_up.tolist(), strict=True)]

    @property
    def outcomes(self) -> dict[str, int]:
        """Counts of ``success``, ``timeout``, ``reflex`` and ``blow_up``."""
        labels = self.labels
        return {k: labels.count(k) for k in ("success", "timeout", "reflex", "blow_up")}

    @property
    def success_rate(self) -> float:
        return float(self.success.float().mean())

    @property
    def interval(self) -> tuple[float, float]:
        """95 % Wilson interval of the success rate, as fractions."""
        return wilson_interval(int(self.success.sum()), int(self.success.numel()))

    @property
    def mean_time(self) -> float:
        """Average time over all trials, failures counted at the cut-off [s]."""
        return float(self.time.mean())

    @property
    def mean_success_time(self) -> float:
        """Average time over successful trials [s] (nan without any)."""
        return float(self.time[self.success].mean()) if bool(self.success.any()) else float("nan")


def run_trials(policy: str | Path | Callable[[int], Callable], offsets: torch.Tensor, *, shape: str = "cuboid",
               clearance: float | None = None, num_envs: int = 32, schedule: str | None = None,
               progress: bool = True, record: str | Path | None = None, record_worlds: int = 0, seed: int = 0,
               on_step: Callable | None = None, first_trial: int = 0, sampling: dict | None = None,
               **env_kwargs) -> TrialResults:
    """Run one trial per row of ``offsets`` (T, 2) [m], ``num_envs`` at a time, until each ends (success,
    the task's cut-off or a blow-up).

    Args:
        policy: a method of the policy registry (:mod:`sidiff.policies`: a name or a checkpoint folder), or
            ``make_policy(num_envs)`` returning a fresh TensorDict policy. Either is built once per batch of
            trials (teacher state is per world).
        schedule: the env's schedule (default: the registry's for a method name, else ``"two_stage"``).
        record: ``.rrd`` path: record the first ``record_worlds`` trials to Rerun
            (:class:`sidiff.viz.RerunRecorder`).
        seed: seeds each trial's pose errors (trial k's from :func:`sidiff.placement.trial_generator` of
            ``(seed, k)``: the same trials for every method), its sensor noise (on the CPU, from
            :func:`sidiff.placement.noise_seed` of ``(seed, k)``), a randomized teacher's draws (from
            ``(seed, k)``) and a diffusion checkpoint's sampling noise (on the CPU from its own generator
            per trial, :class:`sidiff.diffusion.PerTrialSampling`; on CUDA from torch's RNG, forked per
            batch and seeded with ``seed`` + the batch's first trial: the caller's RNG is left as it was,
            and the same call gives the same trials). On the CPU a trial of a teacher, a push-down or a
            diffusion checkpoint therefore does not depend on ``num_envs``, on the batches before it or
            on how a run is split (an ONNX or FORGE policy's noise is drawn per batch, from ``seed`` + the
            batch's first trial). On CUDA the sensor noise is the device RNG's, seeded per batch too.
        sampling: a DDPM checkpoint's sampler settings (``{"sampler": "ddim", "steps": 10, "eta": 1.0}``;
            :func:`sidiff.diffusion.make_actor`); default the 50-step DDPM chain.
        first_trial: the trial index of ``offsets``' first row (its pose errors and seeds are those of that
            trial of a larger run: a run split into parts gives the same trials).
        on_step: called as ``on_step(td, first)`` after every env step, with the step's TensorDict (the policy's
            ``action`` and the ``next`` keys) and the index of the batch's first trial (world i runs trial
            ``first + i``; worlds already done still appear): probes read per-tick signals through it.
        env_kwargs: more :class:`~sidiff.env.PegInHoleEnv` arguments (``device``, ``task``, ``max_time``, ...).
    """
    from sidiff.policies import policy_schedule  # noqa: PLC0415

    named = isinstance(policy, (str, Path))
    if schedule is None:
        schedule = policy_schedule(policy) if named else "two_stage"
    device = torch.device(env_kwargs.get("device", "cpu"))
    with torch.random.fork_rng(devices=[device.index or 0] if device.type == "cuda" else []):
        return _run_trials(policy, offsets, named, shape=shape, clearance=clearance, num_envs=num_envs,
                           schedule=schedule, progress=progress, record=record, record_worlds=record_worlds,
                           seed=seed, on_step=on_step, first_trial=first_trial, sampling=sampling,
                           **env_kwargs)


def _run_trials(policy, offsets: torch.Tensor, named: bool, *, shape, clearance, num_envs, schedule, progress,
                record, record_worlds, seed, on_step, first_trial, sampling=None, **env_kwargs) -> TrialResults:
    from sidiff.policies import make_policy  # noqa: PLC0415

    total = offsets.shape[0]
    succ = torch.zeros(total, dtype=torch.bool)
    reflex = torch.zeros(total, dtype=torch.bool)
    blown = torch.zeros(total, dtype=torch.bool)
    times = torch.zeros(total, dtype=torch.float64)
    pose_err = torch.zeros(total, 5, dtype=torch.float64)
    overflow = torch.zeros(total, dtype=torch.int32)
    engine = torch.zeros(total, dtype=torch.int32)
    flags: dict[str, int] = {}
    params: dict[str, torch.Tensor] | None = None
    env = None
    bar = tqdm(total=total, desc=f"trials {shape}", unit="trial", disable=not progress)
    for start in range(0, total, num_envs):
        chunk = offsets[start:start + num_envs]
        n = chunk.shape[0]
        if env is None or env.num_envs != n or (start > 0 and isinstance(env, TransformedEnv)):
            if env is not None:
                env.close()
            env = PegInHoleEnv(shape, clearance=clearance, num_envs=n, schedule=schedule, trial_seed=seed,
                               **env_kwargs)
            if record and start == 0 and record_worlds > 0:
                from sidiff.viz import RerunRecorder  # noqa: PLC0415

                env = TransformedEnv(env, RerunRecorder(record, worlds=list(range(min(record_worlds, n)))))
        base = env.base_env if isinstance(env, TransformedEnv) else env
        batch_seed = seed + first_trial + start  # the batch's seed of a diffusion or FORGE policy's sampling
        pol = (make_policy(policy, base, seed=seed, sampling=sampling, sampling_seed=batch_seed,
                           per_trial=base.sim.device.type == "cpu") if named else policy(n))
        ids = torch.arange(first_trial + start, first_trial + start + n, dtype=torch.long)
        err = torch.cat([sample_pose_errors(1, base.sim.cfg.pose_error,
                                            trial_generator(seed, first_trial + start + i))
                         for i in range(n)])
        pose_err[start:start + n] = err
        td = env.reset(TensorDict({"offset": chunk.to(torch.float64), "reset_pose_error": err,
                                   "reset_trial": ids}, [n]))
        done = torch.zeros(n, dtype=torch.bool)
        ok = torch.zeros(n, dtype=torch.bool)
        rx = torch.zeros(n, dtype=torch.bool)
        bl = torch.zeros(n, dtype=torch.bool)
        t_end = torch.full((n,), base.max_time, dtype=torch.float64)
        torch.manual_seed(batch_seed)  # inside run_trials' fork of the caller's RNG (CUDA: the sensor noise's too)
        first_tick = True
        while not bool(done.all()):
            td = pol(td)
            if first_tick:  # the trials' draws are made on their first tick
                first_tick = False
                drawn = trial_params_of(pol)
                if drawn is not None:
                    if params is None:
                        params = {k: torch.full((total,), float("nan"), dtype=torch.float64) for k in drawn}
                    for k, v in drawn.items():
                        params[k][start:start + n] = v.reshape(-1)[:n].to(torch.float64)
            if bool(done.any()):  # a finished trial's world holds still (F_ff = 0) until the batch is done:
                # pushed on after a reflex stop it could blow up, which would cost time and count nothing
                td.set("action", td["action"].masked_fill(done.to(td["action"].device)[:, None], 0.0))
            stepped = env.step(td)
            if on_step is not None:
                on_step(stepped, first_trial + start)
            out = stepped["next"]
            d = out["done"].reshape(-1).cpu() & ~done  # bookkeeping on the CPU, whatever the env's device
            ok |= d & out["success"].reshape(-1).cpu()
            rx |= d & out["reflex"].reshape(-1).cpu()
            t_now = out["time"].reshape(-1).to("cpu", torch.float64)
            bl |= d & out["truncated"].reshape(-1).cpu() & ~rx & (t_now < base.max_time - 1e-6)
            t_end = torch.where(d, t_now, t_end)
            done |= d
            td = out
        t_end = torch.where(ok, t_end, torch.full_like(t_end, base.max_time))
        succ[start:start + n] = ok
        reflex[start:start + n] = rx & ~ok
        blown[start:start + n] = bl & ~ok
        times[start:start + n] = t_end
        backend = base.sim.backend
        overflow[start:start + n] = backend.overflow()[:n]  # since the chunk's reset: its own trials
        engine[start:start + n] = backend.engine_overflow()[:n]
        for bits, count in zip(*engine[start:start + n].unique(return_counts=True), strict=True):
            for name in backend.engine_overflow_names(int(bits)) if int(bits) else ():
                flags[name] = flags.get(name, 0) + int(count)
        bar.update(n)
    bar.close()
    if env is not None:
        env.close()
    over = int((overflow != 0).sum())
    if over:
        import functools  # noqa: PLC0415
        import operator  # noqa: PLC0415
        import warnings  # noqa: PLC0415

        from sidiff.sim.backend import overflow_names  # noqa: PLC0415

        bits = functools.reduce(operator.or_, overflow.unique().tolist(), 0)
        named = ", ".join(f"{k} in {v} trials" for k, v in sorted(flags.items()))
        warnings.warn(f"{shape}: {over} of {total} trials overflowed the physics engine's fixed buffers "
                      f"({', '.join(overflow_names(bits))} dropped; engine flags: {named}): they ran on incomplete "
                      "contacts and do not measure the task; raise [contact] nconmax / njmax (docs/physics.md)",
                      RuntimeWarning,
                      stacklevel=3)
    return TrialResults(offsets=offsets, success=succ, time=times, reflex=reflex, blown_up=blown, pose_error=pose_err,
                        params=params, overflow=overflow, engine_overflow=engine, engine_flags=flags)


def record_trace(policy: str | Path | Callable[[int], Callable], offset: torch.Tensor, *, shape: str = "cuboid",
                 seed: int = 0, trial: int = 0, **kwargs) -> dict:
    """One trial at ``offset`` (2,) [m], tick by tick: ``time`` (T,) [s], ``action`` (T, 6) (F_ff, EE
    frame), ``mode`` (T,), ``wrench_ext`` (T, 6) (sensed), ``z_disp`` (T,) [m], and ``success`` (bool).
    ``trial`` gives it the pose errors of trial ``trial`` of :func:`run_trials` with this ``seed``. Other
    arguments as :func:`run_trials` (``clearance``, ``schedule``, ``task``, ``device``, ...)."""
    rows: dict[str, list[torch.Tensor]] = {"time": [], "action": [], "mode": [], "wrench_ext": [], "z_disp": []}

    def keep(td, first):
        nx = td["next"]
        rows["action"].append(td["action"][0].detach().to("cpu", torch.float32))
        rows["time"].append(nx["time"][0, 0].to("cpu", torch.float32))
        rows["mode"].append(nx["mode"][0, 0].cpu())
        rows["wrench_ext"].append(nx["wrench_ext"][0].to("cpu", torch.float32))
        rows["z_disp"].append(nx["z_disp"][0, 0].to("cpu", torch.float32))

    res = run_trials(policy, offset.reshape(1, 2).to(torch.float64), shape=shape, num_envs=1, seed=seed,
                     first_trial=trial, on_step=keep, progress=False, **kwargs)
    out = {k: torch.stack(v) for k, v in rows.items()}
    out["success"] = bool(res.success[0])
    return out
