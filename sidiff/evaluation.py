"""The evaluation protocol (paper Sec. IV-B): trials at given placements, a 6 s cut-off, success
rate and average times."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import torch
from tensordict import TensorDict
from tqdm import tqdm

from sidiff.env import PegInHoleEnv

__all__ = ["TrialResults", "run_trials"]


@dataclass
class TrialResults:
    """Per-trial outcome: ``offsets`` (T, 2) [m], ``success`` (T,) bool, ``time`` (T,) [s] (6 s for a
    failure)."""

    offsets: torch.Tensor
    success: torch.Tensor
    time: torch.Tensor

    @property
    def success_rate(self) -> float:
        return float(self.success.float().mean())

    @property
    def mean_time(self) -> float:
        """Average time over all trials, failures counted at the cut-off [s]."""
        return float(self.time.mean())

    @property
    def mean_success_time(self) -> float:
        """Average time over successful trials [s] (nan without any)."""
        return float(self.time[self.success].mean()) if bool(self.success.any()) else float("nan")


def run_trials(make_policy: Callable[[int], Callable], offsets: torch.Tensor, *, shape: str = "cuboid",
               clearance: float | None = None, num_envs: int = 32, schedule: str = "two_stage",
               progress: bool = True, record: str | None = None, record_worlds: int = 0,
               **env_kwargs) -> TrialResults:
    """Run one trial per row of ``offsets`` (T, 2) [m], ``num_envs`` at a time.

    Args:
        make_policy: ``make_policy(num_envs)`` returns a fresh TensorDict policy (teacher state is per
            world); it is called once per batch of trials.
        record: ``.rrd`` path: record the first ``record_worlds`` trials to Rerun.
    """
    total = offsets.shape[0]
    succ = torch.zeros(total, dtype=torch.bool)
    times = torch.zeros(total, dtype=torch.float64)
    env = None
    bar = tqdm(total=total, desc=f"trials {shape}", unit="trial", disable=not progress)
    for start in range(0, total, num_envs):
        chunk = offsets[start:start + num_envs]
        n = chunk.shape[0]
        if env is None or env.num_envs != n:
            env = PegInHoleEnv(shape, clearance=clearance, num_envs=n, schedule=schedule, **env_kwargs)
        policy = make_policy(n)
        td = env.reset(TensorDict({"offset": chunk.to(torch.float64)}, [n]))
        if record and start == 0 and record_worlds > 0:
            from sidiff.viz import EpisodeRecorder  # noqa: PLC0415

            env.attach_recorder(EpisodeRecorder(record, env.sim, worlds=list(range(min(record_worlds, n)))))
        elif env.recorder is not None:
            env.recorder.close()
            env.attach_recorder(None)
        done = torch.zeros(n, dtype=torch.bool)
        ok = torch.zeros(n, dtype=torch.bool)
        t_end = torch.full((n,), env.max_time, dtype=torch.float64)
        while not bool(done.all()):
            td = policy(td)
            out = env.step(td)["next"]
            d = out["done"].reshape(-1).cpu() & ~done  # bookkeeping on the CPU, whatever the env's device
            ok |= d & out["success"].reshape(-1).cpu()
            t_end = torch.where(d, out["time"].reshape(-1).to("cpu", torch.float64), t_end)
            done |= d
            td = out
        t_end = torch.where(ok, t_end, torch.full_like(t_end, env.max_time))
        succ[start:start + n] = ok
        times[start:start + n] = t_end
        bar.update(n)
    bar.close()
    if env is not None and env.recorder is not None:
        env.recorder.close()
        env.attach_recorder(None)
    return TrialResults(offsets=offsets, success=succ, time=times)
