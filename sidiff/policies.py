"""The policy registry: every method the recipes run, by name, built for one env.

A method is a name in the registry (the teachers and baselines below, and whatever a user registers with
:func:`register_policy`), the path of a checkpoint folder or of an ONNX file. ``make_policy(name, env)`` returns a fresh
TensorDict policy for the env's worlds (teachers keep per-world state) built with the env's tick and task;
``policy_schedule(name)`` is the schedule the method runs under (``PegInHoleEnv(schedule=...)``).

| name | schedule | what |
|---|---|---|
| ``teacher-d`` | two_stage | Algorithm 1 with the footnote's fixed parameters, then the wiggle insertion teacher |
| ``teacher-r`` | two_stage | Algorithm 1 with its randomized parameters, then the wiggle insertion teacher |
| ``insertion-teacher`` | single_stage | the wiggle insertion teacher alone (1kHz-BT) |
| ``push-down`` | single_stage | a constant 7 N push along -z_E |
| a checkpoint folder | two_stage with a mode token or search data, else single_stage | the trained DDPM |
| a FORGE checkpoint folder (``kind: forge``) | single_stage | the PPO agent of :mod:`sidiff.forge` |
| a ``*.onnx`` file | its sidecar's (default single_stage) | a user's policy, TacDiffusion's interface |
| ``SEARCH+INSERTION`` | two_stage | method SEARCH in mode 0, method INSERTION in mode 1 (stage isolation) |

A staged method composes two methods with :class:`sidiff.teachers.StagedPolicy`: ``teacher-r+insertion-teacher``
is Teacher-R again; ``outputs/runs/x/last+insertion-teacher`` runs a checkpoint's search with the wiggle
teacher's insertion. Both halves are built with the same ``seed`` and see every tick, so a half's per-world
state follows the trial and a teacher half makes the draws its own method makes. A name that is itself a
checkpoint folder or ONNX file is never split.

Checkpoints load through ``sidiff.diffusion`` (FORGE ones through ``sidiff.forge``), ONNX files through
``sidiff.onnx_policy``.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from sidiff.env import SCHEDULES

__all__ = ["PolicyEntry", "register_policy", "available_policies", "policy_schedule", "make_policy",
           "is_checkpoint", "is_onnx", "split_staged", "checkpoint_sampling"]


@dataclass(frozen=True)
class PolicyEntry:
    """A registered method: ``factory(env, seed)`` builds its policy for ``env``; it runs under ``schedule``."""

    name: str
    schedule: str
    factory: Callable[[Any, int], Any]
    description: str = ""


_REGISTRY: dict[str, PolicyEntry] = {}
#: Other names of registered methods.
ALIASES = {"insertion": "insertion-teacher", "pushdown": "push-down"}


def register_policy(name: str, schedule: str, factory: Callable[[Any, int], Any], description: str = "",
                    *, replace: bool = False) -> None:
    """Add a method: ``factory(env, seed)`` returns a TensorDict policy for ``env``'s worlds."""
    if schedule not in SCHEDULES:
        raise ValueError(f"schedule of policy {name!r} must be one of {SCHEDULES}, got {schedule!r}")
    if name in _REGISTRY and not replace:
        raise ValueError(f"policy {name!r} is registered already (pass replace=True to override it)")
    _REGISTRY[name] = PolicyEntry(name, schedule, factory, description)


def available_policies() -> list[str]:
    """Registered method names (checkpoint folders come on top of these)."""
    return sorted(_REGISTRY)


def is_onnx(name: str | Path) -> bool:
    """Whether ``name`` is an ONNX policy file (``*.onnx``; :mod:`sidiff.onnx_policy`)."""
    return str(name).endswith(".onnx")


def is_checkpoint(name: str | Path) -> bool:
    """Whether ``name`` is a checkpoint folder (it holds ``model.safetensors``)."""
    return (Path(name) / "model.safetensors").is_file()


def _unknown(name: str | Path) -> ValueError:
    return ValueError(f"unknown policy {str(name)!r}: not one of {', '.join(available_policies())} and not a "
                      "checkpoint folder (a folder with model.safetensors) and not an ONNX file (*.onnx)")


def _canonical(name: str | Path) -> str | Path:
    return ALIASES.get(str(name), name)


def split_staged(name: str | Path) -> tuple[str, str] | None:
    """``(search, insertion)`` of a staged method ``SEARCH+INSERTION``, else None (a registered name, a
    checkpoint folder or an ONNX file is never split). Raises ValueError naming the method for an empty half
    or more than one ``+``."""
    text = str(name)
    if "+" not in text or text in _REGISTRY or is_checkpoint(text) or is_onnx(text):
        return None
    parts = text.split("+")
    if len(parts) != 2 or not all(parts):
        raise ValueError(f"staged policy {text!r}: expected SEARCH+INSERTION, two methods joined by one '+'")
    return parts[0], parts[1]


def policy_schedule(name: str | Path) -> str:
    """The schedule method ``name`` runs under."""
    name = _canonical(name)
    staged = split_staged(name)
    if staged is not None:
        for half in staged:
            policy_schedule(half)  # each half must be a method: an unknown one is named here
        return "two_stage"
    if str(name) in _REGISTRY:
        return _REGISTRY[str(name)].schedule
    if is_checkpoint(name):
        return _checkpoint_schedule(Path(name))
    if is_onnx(name):
        from sidiff.onnx_policy import load_mapping  # noqa: PLC0415

        return load_mapping(name).schedule
    raise _unknown(name)


def _checkpoint_schedule(path: Path) -> str:
    """A checkpoint's schedule: two stages for a mode-conditioned policy or one trained on search samples too
    (the no-mode-embedding ablation), one stage for an insertion-only, mode-free policy (TacDiffusion's)."""
    import json  # noqa: PLC0415

    from sidiff.checkpoint import read_config  # noqa: PLC0415
    from sidiff.forge import is_forge_checkpoint  # noqa: PLC0415

    if is_forge_checkpoint(path):
        return "single_stage"
    if read_config(path).use_mode:
        return "two_stage"
    counts = json.loads((path / "config.json").read_text()).get("train", {}).get("mode_counts")
    return "two_stage" if counts and int(counts[0]) > 0 else "single_stage"


_COMPILED: dict[tuple, object] = {}


def checkpoint_sampling(name: str | Path, sampling: dict | None = None) -> dict | None:
    """The sampler a diffusion checkpoint ``name`` runs under the settings ``sampling`` (those of
    :func:`make_policy`), resolved: ``{"sampler": ..., "steps": ...}`` for the DDPM and DDIM chains,
    ``{"sampler": "consistency", "levels": [...]}`` for a distilled one (its own levels included). ``None``
    for any other method; a staged method ``SEARCH+INSERTION`` gives ``{"search": ..., "insertion": ...}``
    when either half is a diffusion checkpoint."""
    name = _canonical(name)
    staged = split_staged(name)
    if staged is not None:
        halves = [checkpoint_sampling(half, sampling) for half in staged]
        return None if halves == [None, None] else dict(zip(("search", "insertion"), halves, strict=True))
    if not is_checkpoint(name):
        return None
    from sidiff.checkpoint import read_config  # noqa: PLC0415
    from sidiff.diffusion import DDIM_STEPS, check_sampling, consistency_levels  # noqa: PLC0415
    from sidiff.forge import is_forge_checkpoint  # noqa: PLC0415

    if is_forge_checkpoint(name):
        return None
    s = dict(sampling or {})
    cfg = read_config(name)
    steps, eta, levels = s.get("steps"), s.get("eta", 0.0), s.get("levels")
    sampler = check_sampling(s.get("sampler"), steps, eta, cfg.objective, levels, cfg.steps)
    own = cfg.dither if s.get("dither") is None else float(s["dither"])  # None: the checkpoint's own
    dither = {"dither": own} if own > 0 else {}
    if sampler == "consistency":
        return {"sampler": sampler, "levels": consistency_levels(cfg, steps, levels), **dither}
    if sampler == "ddim":
        return {"sampler": sampler, "steps": steps or DDIM_STEPS, "eta": eta, **dither}
    return {"sampler": sampler, "steps": cfg.steps, **dither}


def make_policy(name: str | Path, env, *, seed: int = 0, sampling: dict | None = None,
                sampling_seed: int | None = None, per_trial: bool = False):
    """A fresh policy of method ``name`` for ``env`` (a ``PegInHoleEnv``: its ``num_envs``, ``tick_dt``,
    ``task`` and ``device``); ``seed`` seeds a randomized teacher's draws (trial k's from ``(seed, k)`` when
    the env numbers its trials) and, unless ``sampling_seed`` is given, the generator of a FORGE or ONNX
    policy's sampling noise. ``per_trial``: a diffusion checkpoint draws each trial's sampling noise from its
    own generator, seeded by ``(seed, trial)`` (:class:`sidiff.diffusion.PerTrialSampling`; on the CPU, for
    an env that numbers its trials), instead of from torch's RNG; a FORGE checkpoint each trial's hole-pose
    estimate noise likewise (:class:`sidiff.forge.ForgePolicy`), instead of one stream for the batch.
    ``sampling``: the DDPM checkpoints' sampler settings (``sampler``, ``steps``, ``eta``, ``compile``, ``triton`` of
    :func:`sidiff.diffusion.make_actor`; ignored by the other methods). A compiled chain is built once per
    checkpoint and device in a process and handed out again (the DDPM actor keeps no state)."""
    name = _canonical(name)
    staged = split_staged(name)
    if staged is not None:
        from sidiff.teachers import StagedPolicy  # noqa: PLC0415

        search, insertion = (make_policy(half, env, seed=seed, sampling=sampling, sampling_seed=sampling_seed,
                                         per_trial=per_trial) for half in staged)
        return StagedPolicy(search, insertion)
    if str(name) in _REGISTRY:
        return _REGISTRY[str(name)].factory(env, seed)
    sample_seed = seed if sampling_seed is None else int(sampling_seed)
    if is_checkpoint(name):
        from sidiff.checkpoint import load_checkpoint  # noqa: PLC0415
        from sidiff.diffusion import make_actor  # noqa: PLC0415
        from sidiff.forge import ForgePolicy, is_forge_checkpoint, load_forge  # noqa: PLC0415

        if per_trial and str(env.device).split(":")[0] != "cpu":
            raise ValueError(f"per_trial sampling runs on the CPU, got an env on {env.device}")
        if is_forge_checkpoint(name):
            net, _, cfg, _ = load_forge(name, device=env.device)
            return ForgePolicy(net, cfg, env, seed=seed if per_trial else sample_seed, per_trial=per_trial)

        sampling = dict(sampling or {})
        per = (seed, env.tick_dt) if per_trial else None
        if sampling.get("compile") or sampling.get("triton"):  # one built chain per checkpoint and device, reused
            # (a per-trial actor too: its generators restart at every numbered trial's first tick)
            key = (str(Path(name).resolve()), str(env.device), (Path(name) / "model.safetensors").stat().st_mtime_ns,
                   (Path(name) / "config.json").stat().st_mtime_ns, per, repr(sorted(sampling.items())))
            if key not in _COMPILED:
                policy, _ = load_checkpoint(name, device=env.device)
                _COMPILED[key] = make_actor(policy.eval(), per_trial=per, **sampling)
            return _COMPILED[key]
        policy, _ = load_checkpoint(name, device=env.device)
        return make_actor(policy.eval(), per_trial=per, **sampling)
    if is_onnx(name):
        from sidiff.onnx_policy import OnnxPolicy  # noqa: PLC0415

        return OnnxPolicy(name, seed=sample_seed)
    raise _unknown(name)


def _staged(randomized: bool):
    def build(env, seed: int):
        from sidiff.teachers import InsertionTeacher, SearchTeacher, StagedPolicy  # noqa: PLC0415

        n = env.num_envs
        return StagedPolicy(SearchTeacher(n, randomized=randomized, tick_dt=env.tick_dt, task=env.task, seed=seed),
                            InsertionTeacher(n, tick_dt=env.tick_dt))
    return build


def _insertion(env, seed: int):
    from sidiff.teachers import InsertionTeacher  # noqa: PLC0415

    return InsertionTeacher(env.num_envs, tick_dt=env.tick_dt)


def _push_down(env, seed: int):
    from sidiff.teachers import PushDown  # noqa: PLC0415

    return PushDown(env.num_envs)


register_policy("teacher-d", "two_stage", _staged(False), "Algorithm 1 (fixed parameters) + wiggle insertion")
register_policy("teacher-r", "two_stage", _staged(True), "Algorithm 1 (randomized parameters) + wiggle insertion")
register_policy("insertion-teacher", "single_stage", _insertion, "the wiggle insertion teacher alone")
register_policy("push-down", "single_stage", _push_down, "a constant 7 N push into the hole")
