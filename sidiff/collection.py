"""Demonstration collection: teachers run through ``torchrl.collectors.Collector`` over
``PegInHoleEnv``; finished episodes are filtered (paper Sec. IV-A) and written, one item per policy
tick, to a TensorDict replay buffer on disk (schema in :mod:`sidiff.data`).

Search demonstrations: ``schedule="search_only"`` with Algorithm 1 (Teacher-R by default), placed in contact
within ``task.max_offset`` of the hole; kept when the search succeeds (``task.switch_depth`` reached and held
``task.search_hold``) within ``max_duration`` (2.5 s). Insertion demonstrations: ``schedule="single_stage"``
with the wiggle teacher from starts within ``task.insertion_offset`` (2 mm, as far off the hole's axis as a
search hands over); kept when they succeed. Switch demonstrations (``switch_trials``, 0 by default, not in the
paper): two-stage trials of Teacher-R with the wiggle teacher after the switch, placed as the search trials;
when a trial succeeds its mode-1 ticks are kept as insertion demonstrations, so that the insertion data also
starts where a search hands over (the history frames of the first insertion ticks hold the search's).
The task is one :class:`~sidiff.config.TaskConfig`.

Trials are counted and kept by trial id, not by finishing order: world i of worker w runs trials
``w * num_envs + i + j * workers * num_envs``, each placed (and, for Teacher-R, drawn) from its own seed, and
the buffer receives trials 0, 1, 2, ... in that order (a trial that finishes early waits for the ones before
it). The output folder holds the buffer and ``sidiff_buffer.json`` with per-episode records (kind, trial,
success, duration, kept) and the trial counters; collecting again into the same folder resumes after the
last saved trial and redoes exactly the ones not saved, so a resumed collection equals an uninterrupted one
(bit for bit on the CPU). A kill during a save loses nothing saved before it (:func:`recover`).
"""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
from collections import defaultdict
from dataclasses import asdict, dataclass, field
from functools import partial
from pathlib import Path

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.envs import TransformedEnv
from tqdm import tqdm

from sidiff import layout as L
from sidiff.config import SceneConfig, TaskConfig, load_scene_config, load_task_config, scene_differences, scene_record
from sidiff.data import DatasetError, load_buffer, make_buffer, save_buffer
from sidiff.env import PegInHoleEnv
from sidiff.teachers import InsertionTeacher, SearchTeacher, StagedPolicy

KINDS = ("search", "insertion", "switch")  # collected in this order

__all__ = ["KINDS", "CollectConfig", "collect", "filter_episode", "make_collector", "make_env", "make_teacher",
           "recover"]


@dataclass(frozen=True)
class CollectConfig:
    """What to collect. Counts are trials (attempts), as in the paper: 300 search trials, 1,500
    insertion demonstrations. ``switch_trials``: two-stage Teacher-R trials whose insertion ticks are kept
    (module docstring). ``max_duration``: search demonstrations finished later are dropped [s].
    ``device``: the envs' (``cuda`` runs MuJoCo Warp; the teachers follow the env's tensors, no host sync per
    tick); the buffer is written on the CPU.
    ``task``: offsets, hold and cut-off (``envs/task.toml``). ``scene``: the scene config (``None``: the
    shipped ``envs/scene.toml``); the buffer's sidecar records the one used, and a resume on another is
    refused."""

    shape: str = "cuboid"
    search_trials: int = 300
    insertion_trials: int = 1500
    switch_trials: int = 0
    num_envs: int = 16
    max_duration: float = 2.5
    randomized: bool = True
    seed: int = 0
    record: str | None = None
    record_worlds: int = 0
    workers: int = 1
    device: str = "cpu"
    task: TaskConfig = field(default_factory=load_task_config)
    scene: SceneConfig | None = None

    def __post_init__(self) -> None:
        if min(self.search_trials, self.insertion_trials, self.switch_trials) < 0 or self.num_envs < 1:
            raise ValueError(f"trial counts must be >= 0 and num_envs >= 1, got search {self.search_trials}, "
                             f"insertion {self.insertion_trials}, switch {self.switch_trials}, "
                             f"num_envs {self.num_envs}")
        if not isinstance(self.workers, int) or self.workers < 1:
            raise ValueError(f"workers must be a positive int, got {self.workers!r}")
        if isinstance(self.record_worlds, bool) or not isinstance(self.record_worlds, int) or self.record_worlds < 0:
            raise ValueError(f"record_worlds must be an int >= 0, got {self.record_worlds!r}")
        if self.workers > 1 and self.record and self.record_worlds > 0:
            raise ValueError("recording (record=...) needs the env in this process: use workers=1")
        if not self.max_duration > 0:
            raise ValueError(f"max_duration must be positive, got {self.max_duration!r}")


def filter_episode(kind: str, success: bool, duration: float, max_duration: float) -> bool:
    """The paper's filter: search episodes are kept when successful within ``max_duration`` [s];
    insertion and switch episodes when successful."""
    if kind == "search":
        return success and duration <= max_duration + 1e-9
    if kind in ("insertion", "switch"):
        return success
    raise ValueError(f"unknown episode kind {kind!r}")


def _episodes(collector):
    """Yield finished episodes (TensorDict [T]) from a collector's [env, time] batches (or the
    [worker, env, time] batches of a ``MultiSyncCollector`` with ``cat_results="stack"``), without end."""
    pending: dict[tuple[int, int], list[TensorDictBase]] = defaultdict(list)
    for batch in collector:
        batch = batch.cpu()  # one transfer per batch (a CUDA env's), the per-episode split on the host
        if batch.ndim == 3:
            batch = batch.reshape(-1, batch.shape[-1])
        n, t = batch.batch_size
        dones = batch["next", "done"].reshape(n, t)
        trajs = batch["collector", "traj_ids"].reshape(n, t)
        # a row's frames split into runs of one trajectory: a run ends at a done, where the trajectory id
        # changes, or at the batch's end; one slice a run, not one index a frame (62 us a frame before)
        ends = dones | torch.cat([trajs[:, 1:] != trajs[:, :-1], torch.ones(n, 1, dtype=torch.bool)], dim=1)
        prev = start = -1
        for i, k in torch.nonzero(ends).tolist():  # row-major: each row's runs in order
            if i != prev:
                prev, start = i, 0
            key = (i, int(trajs[i, k]))  # a trajectory is unique per row of the batch
            pending[key].append(batch[i, start:k + 1])
            start = k + 1
            if bool(dones[i, k]):
                parts = pending.pop(key)
                yield torch.cat(parts) if len(parts) > 1 else parts[0].clone()


def make_env(kind: str, cfg: CollectConfig, seed: int, worker: int = 0, first_trial: int = 0) -> PegInHoleEnv:
    """The env of one collection ``kind`` ("search", "insertion" or "switch") in worker ``worker``: its worlds run the
    trials ``worker * num_envs + i + j * workers * num_envs`` from ``first_trial`` on, each placed from its own
    seed (``PegInHoleEnv(trial_seed=...)``). A module-level function, so that ``functools.partial(make_env,
    ...)`` pickles into collector worker processes."""
    ids = dict(trial_seed=seed, trial_offset=worker * cfg.num_envs, trial_stride=cfg.workers * cfg.num_envs,
               trial_start=first_trial)
    if kind == "search":
        return PegInHoleEnv(cfg.shape, num_envs=cfg.num_envs, seed=seed, schedule="search_only", task=cfg.task,
                            device=cfg.device, scene_cfg=cfg.scene, **ids)
    if kind == "insertion":
        task = dataclasses.replace(cfg.task, max_offset=max(cfg.task.insertion_offset, 1e-9))
        return PegInHoleEnv(cfg.shape, num_envs=cfg.num_envs, seed=seed, schedule="single_stage", task=task,
                            device=cfg.device, scene_cfg=cfg.scene, **ids)
    if kind == "switch":
        return PegInHoleEnv(cfg.shape, num_envs=cfg.num_envs, seed=seed, schedule="two_stage", task=cfg.task,
                            device=cfg.device, scene_cfg=cfg.scene, **ids)
    raise ValueError(f"unknown collection kind {kind!r}")


def _tick(cfg: CollectConfig) -> float:
    """The env's tick: the scene config's decimation x dt (the envs here use the scene's decimation)."""
    return (cfg.scene or load_scene_config()).controller.tick


def make_teacher(kind: str, cfg: CollectConfig, seed: int):
    """The teacher of one collection ``kind``, with its own per-world state (one per worker), at the envs'
    tick and with the config's task."""
    if kind == "search":
        return SearchTeacher(cfg.num_envs, randomized=cfg.randomized, task=cfg.task, seed=seed, tick_dt=_tick(cfg))
    if kind == "insertion":
        return InsertionTeacher(cfg.num_envs, tick_dt=_tick(cfg))
    if kind == "switch":
        search = SearchTeacher(cfg.num_envs, randomized=cfg.randomized, task=cfg.task, seed=seed, tick_dt=_tick(cfg))
        return StagedPolicy(search, InsertionTeacher(cfg.num_envs, tick_dt=_tick(cfg)))
    raise ValueError(f"unknown collection kind {kind!r}")


def make_collector(kind: str, cfg: CollectConfig, seed: int, first_trial: int = 0):
    """``(collector, env or None)``: a ``Collector`` over one env in this process (a ``TransformedEnv`` with a
    :class:`~sidiff.viz.RerunRecorder` when ``cfg.record``), or with
    ``cfg.workers > 1`` a ``MultiSyncCollector`` with one env and one teacher per worker process,
    numbering the trials apart (:func:`make_env`). The teachers draw per trial, so one ``seed`` serves all."""
    from torchrl.collectors import Collector, MultiSyncCollector  # noqa: PLC0415

    frames = cfg.num_envs * 50
    if cfg.workers == 1:
        env = make_env(kind, cfg, seed, 0, first_trial)
        if cfg.record and cfg.record_worlds > 0:
            from sidiff.viz import RerunRecorder  # noqa: PLC0415

            path = Path(cfg.record)
            path = path.with_name(f"{path.stem}_{kind}{path.suffix or '.rrd'}")
            env = TransformedEnv(env, RerunRecorder(path, worlds=list(range(min(cfg.record_worlds, cfg.num_envs)))))
        return Collector(env, policy=make_teacher(kind, cfg, seed), frames_per_batch=frames, total_frames=-1,
                         auto_register_policy_transforms=False), env
    collector = MultiSyncCollector(
        [partial(make_env, kind, cfg, seed, w, first_trial) for w in range(cfg.workers)],
        policy_factory=[partial(make_teacher, kind, cfg, seed) for _ in range(cfg.workers)],
        frames_per_batch=frames * cfg.workers, total_frames=-1, cat_results="stack",
        auto_register_policy_transforms=False,  # the teachers keep their own per-world state
    )
    return collector, None


def collect(out_dir: str | Path, cfg: CollectConfig | None = None, *, progress: bool = True,
            save_every: int = 16) -> dict:
    """Collect into ``out_dir`` (created or resumed). Returns the summary dict (also in the sidecar)."""
    cfg = cfg or CollectConfig()
    out = Path(out_dir)
    max_ticks = int(round(cfg.task.max_time / _tick(cfg))) + 1
    capacity = max(1, (cfg.search_trials + cfg.insertion_trials + cfg.switch_trials) * max_ticks)
    scene = scene_record(cfg.scene)  # as the sidecar stores it
    state = {"config": asdict(cfg), "scene": scene, "episodes": [], "trials": {kind: 0 for kind in KINDS}}
    scratch = out.with_name(out.name + ".scratch")  # live memmaps; the saved buffer is ``out``
    if scratch.exists():
        shutil.rmtree(scratch)
    recover(out)
    rb = None
    if (out / "sidiff_buffer.json").is_file():
        meta = json.loads((out / "sidiff_buffer.json").read_text())
        if meta.get("config", {}).get("shape") != cfg.shape:
            raise DatasetError(f"{out} holds {meta.get('config', {}).get('shape')!r} demonstrations, not {cfg.shape!r}")
        if "scene" in meta and meta["scene"] != scene:  # buffers from before the scene was recorded: not checked
            diff = scene_differences(meta["scene"], scene)
            raise DatasetError(f"{out} was collected on another scene (it differs in {', '.join(diff) or 'its keys'}): "
                               "resume with the scene it was started on, or collect into a new folder")
        state["episodes"] = meta.get("episodes", [])
        state["trials"].update(meta.get("trials", {}))  # a buffer from before switch trials has no counter
        if int(meta.get("len", 0)) > 0:
            old = load_buffer(out)
            rb = make_buffer(max(capacity, len(old)), scratch)
            rb.extend(old.storage[: len(old)].clone())
            del old
    if rb is None:
        rb = make_buffer(capacity, scratch)
    next_episode = len(state["episodes"])

    def save():
        # write beside, then swap: an interrupt never leaves a half-written buffer behind
        tmp = out.with_name(out.name + ".partial")
        if tmp.exists():
            shutil.rmtree(tmp)
        save_buffer(rb, tmp, **state)
        if out.exists():
            trash = out.with_name(out.name + ".old")
            if trash.exists():
                shutil.rmtree(trash)
            os.replace(out, trash)
            os.replace(tmp, out)
            shutil.rmtree(trash)
        else:
            os.replace(tmp, out)

    for kind, target in zip(KINDS, (cfg.search_trials, cfg.insertion_trials, cfg.switch_trials), strict=True):
        done = int(state["trials"][kind])  # trials 0..done-1 of this kind are in the buffer, in order
        if done >= target:
            continue
        # one seed per kind: trial k is placed and (Teacher-R) drawn from (seed, k), so a resumed run redoes
        # exactly the trials it had not saved
        seed = cfg.seed * 1000 + {"search": 0, "switch": 250, "insertion": 500}[kind]
        collector, env = make_collector(kind, cfg, seed, first_trial=done)
        bar = tqdm(total=target, initial=done, desc=f"{kind} trials", unit="ep", disable=not progress)
        since_save = 0
        finished: dict[int, TensorDictBase] = {}  # trials done out of order, waiting for the ones before them
        try:
            for ep in _episodes(collector):
                trial = int(ep[L.TRIAL][0])
                if not done <= trial < target:
                    continue  # a world past the last trial: not counted, not kept
                finished[trial] = ep
                while done in finished:
                    ep = finished.pop(done)
                    nxt = ep["next"]
                    success = bool(nxt["success"][-1])
                    duration = float(nxt["time"][-1])
                    keep = filter_episode(kind, success, duration, cfg.max_duration)
                    steps = ep.batch_size[0]
                    if kind == "switch":  # only the insertion stage is a demonstration
                        ep = ep[ep["mode"].reshape(steps) == L.INSERTION]
                        steps = ep.batch_size[0]
                        keep = keep and steps > 0
                    if keep:
                        rb.extend(TensorDict({
                            "observation": ep["observation"].float(),
                            "action": ep["action"].float(),
                            "mode": ep["mode"].reshape(steps).long(),
                            "episode": torch.full((steps,), next_episode, dtype=torch.long),
                            "time": ep["time"].reshape(steps).float(),
                        }, [steps]))
                    state["episodes"].append({"id": next_episode, "kind": kind, "trial": done, "success": success,
                                              "duration": duration, "kept": keep, "steps": int(steps)})
                    done += 1
                    state["trials"][kind] = done
                    next_episode += 1
                    since_save += 1
                    bar.update(1)
                    if since_save >= save_every:
                        save()
                        since_save = 0
                if done >= target:
                    break
        finally:
            collector.shutdown()
            bar.close()
            if isinstance(env, TransformedEnv):
                env.transform.close()
            save()
    summary = summarize(state["episodes"], rb)
    state["summary"] = summary
    save()
    rb = None  # release the live memmaps before removing them
    shutil.rmtree(scratch, ignore_errors=True)
    return summary


def recover(out: Path) -> None:
    """Bring ``out`` back to its last complete save after a kill during :func:`collect`'s save, which writes
    ``out.partial`` (its sidecar last), then renames ``out`` to ``out.old`` and ``out.partial`` to ``out``,
    then removes ``out.old``. A folder with a sidecar is complete; the newest complete one wins."""
    partial, old = out.with_name(out.name + ".partial"), out.with_name(out.name + ".old")
    complete = [(p / "sidiff_buffer.json").is_file() for p in (out, partial, old)]
    if not complete[0]:
        source = partial if complete[1] else old if complete[2] else None
        if source is not None:
            if out.exists():
                shutil.rmtree(out)
            os.replace(source, out)
    for p in (partial, old):
        if p.exists():
            shutil.rmtree(p)


def summarize(episodes: list[dict], rb) -> dict:
    out = {}
    for kind in KINDS:
        eps = [e for e in episodes if e["kind"] == kind]
        kept = [e for e in eps if e["kept"]]
        dur = [e["duration"] for e in kept]
        out[kind] = {"trials": len(eps), "kept": len(kept), "successes": sum(e["success"] for e in eps),
                     "mean_kept_duration": sum(dur) / len(dur) if dur else None}
    if len(rb):
        modes = rb.storage[: len(rb)]["mode"]
        out["samples"] = {"search": int((modes == 0).sum()), "insertion": int((modes == 1).sum())}
    else:
        out["samples"] = {"search": 0, "insertion": 0}
    return out
