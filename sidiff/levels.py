"""Choosing a diffusion checkpoint's execution settings by evaluation: a distilled policy's consistency-sampler
levels (docs/policy.md, "Choosing the levels") and any diffusion policy's dither.

A distilled (consistency) policy's 2-step sampler runs ``a_0 = f(a_top)``, re-noises that estimate to a
second level ``K`` and returns ``f(a_K)`` (:meth:`sidiff.diffusion.ForceDiffusionPolicy.sample`). How well
the policy does depends on ``K`` and not monotonically, and differently for every checkpoint, so ``K`` is a
checkpoint's setting (``DiffusionConfig.sample_levels``), chosen here by running the evaluation protocol at
each candidate and keeping the middle of the plateau around the best:

1. :func:`scan_levels` evaluates the candidates (one :func:`sidiff.evaluation.run_trials` each, on a seed
   the final evaluation does not use) and keeps each candidate's outcome in ``out/level_<K>.json``, so that
   a killed scan resumes;
2. :func:`plateau` takes the best candidate (most successes) and widens it to the contiguous run of
   candidates, in order of ``K``, whose success rate lies at or above the lower end of the best one's 95 %
   Wilson interval; :func:`choose_level` returns that run's middle (the lower of two middles), a choice
   that does not hang on the noise of one best point;
3. :func:`write_sample_levels` records the choice in the checkpoint's ``config.json`` (the weights are not
   touched; the scan that chose it goes under ``provenance.sample_levels_scan``).

A diffusion checkpoint's dither (``DiffusionConfig.dither``: white noise of that std [N] on the sampled
F_ff's f_x and f_y every tick, docs/policy.md, "Dither") is chosen the same way: :func:`scan_dither` over
the candidates (records ``out/dither_<N>.json``), the same plateau rule, and :func:`write_dither`
(``provenance.dither_scan``).
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path

import torch

from sidiff.checkpoint import CheckpointError, read_config, read_meta, verify_weights
from sidiff.data import write_json_atomic
from sidiff.diffusion import DiffusionConfig, check_dither, check_levels
from sidiff.evaluation import wilson_interval

__all__ = ["DEFAULT_FRACTIONS", "DEFAULT_DITHERS", "default_candidates", "plateau", "choose_level", "scan_levels",
           "scan_dither", "dither_file", "write_sample_levels", "write_dither"]

#: The default candidates' second levels as fractions of the DDPM steps N (3, 6, 9, 12, 18, 24, 36 for N = 50).
DEFAULT_FRACTIONS = (0.06, 0.12, 0.18, 0.24, 0.36, 0.48, 0.72)


#: The default dither candidates [N] of ``recipes/tune_levels.py --dither`` (0: none, the baseline).
DEFAULT_DITHERS = (0.0, 1.0, 2.0, 3.0, 4.0)


def default_candidates(steps: int) -> list[int]:
    """The default second levels for an ``steps``-step DDPM schedule: :data:`DEFAULT_FRACTIONS` of it,
    rounded, distinct, each in [1, steps - 2]."""
    if steps < 3:
        raise ValueError(f"a 2-level consistency sampler needs a schedule of >= 3 steps, got {steps}")
    return sorted({min(steps - 2, max(1, round(f * steps))) for f in DEFAULT_FRACTIONS})


def _check_rates(rates: Mapping[int, tuple[int, int]]) -> None:
    if not rates:
        raise ValueError("no candidate levels were evaluated")
    for k, (s, n) in rates.items():
        if n <= 0 or not 0 <= s <= n:
            raise ValueError(f"level {k}: {s} successes of {n} trials is not a rate")


def plateau(rates: Mapping[int, tuple[int, int]]) -> list[int]:
    """The candidates around the best, as ``rates`` ({K: (successes, trials)}) give them: the best one (most
    successes per trial; on a tie the lowest K) and its neighbours in order of K, as far as their success
    rates stay at or above the lower end of the best's 95 % Wilson interval. Sorted ascending."""
    _check_rates(rates)
    levels = sorted(rates)
    rate = {k: rates[k][0] / rates[k][1] for k in levels}
    best = max(levels, key=lambda k: (rate[k], -k))
    lo, _ = wilson_interval(*rates[best])
    i = j = levels.index(best)
    while i > 0 and rate[levels[i - 1]] >= lo:
        i -= 1
    while j + 1 < len(levels) and rate[levels[j + 1]] >= lo:
        j += 1
    return levels[i:j + 1]


def choose_level(rates: Mapping[int, tuple[int, int]]) -> int:
    """The middle of :func:`plateau` (of an even count, the lower middle)."""
    run = plateau(rates)
    return run[(len(run) - 1) // 2]


def _verified_meta(path: Path) -> dict:
    """``config.json`` of the checkpoint folder ``path``, its weights checked against their checksum."""
    meta = read_meta(path)
    verify_weights(path, meta)
    return meta


def _scan(path: Path, cands: list, sampling_of: Callable[[object], dict], file_of: Callable[[object], str],
          offsets: torch.Tensor, out: str | Path, seed: int, shape: str, clearance: float | None, num_envs: int,
          progress: bool, env_kwargs: dict) -> dict:
    """Evaluate ``path`` under ``sampling_of(c)`` for each candidate ``c`` of ``cands``, each outcome kept in
    ``out/file_of(c)`` and read back when it is there (from a scan of the same weights, seed, trials and env
    settings; anything else raises ``ValueError``). Returns {c: record}."""
    from sidiff.evaluation import run_trials  # noqa: PLC0415  (looked up per call: tests stand it in)

    sha = _verified_meta(path).get("sha256", {}).get("model.safetensors", "unknown")
    offsets = torch.as_tensor(offsets, dtype=torch.float64).reshape(-1, 2)
    env = {k: (dataclasses.asdict(v) if dataclasses.is_dataclass(v) else v) for k, v in env_kwargs.items()}
    env.setdefault("device", "cpu")
    ident = json.loads(json.dumps({"checkpoint_sha256": sha, "seed": int(seed), "shape": shape,
                                   "clearance": clearance, "env": env, "offsets_m": offsets.tolist()}, default=str))
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    found: dict = {}
    for c in cands:
        f = out / file_of(c)
        if f.is_file():
            try:
                rec = json.loads(f.read_text())
            except json.JSONDecodeError as exc:
                raise ValueError(f"{f}: not valid JSON ({exc}); move it away to re-run candidate {c}") from exc
            differ = [name for name, v in ident.items() if rec.get(name) != v]
            if differ:
                raise ValueError(f"{f} is from another scan (these differ: {', '.join(differ)}); give another out "
                                 "folder or move it away")
            found[c] = rec
            continue
        sampling = sampling_of(c)
        with torch.no_grad():
            res = run_trials(str(path), offsets, shape=shape, clearance=clearance, num_envs=num_envs, seed=seed,
                             progress=progress, sampling=sampling, **env_kwargs)
        rec = {**ident, **sampling, "successes": int(res.success.sum()), "trials": len(res.success),
               "success_rate": res.success_rate, "ci95": list(res.interval), "mean_time": res.mean_time,
               "outcomes": res.outcomes, "success": res.success.tolist()}
        found[c] = rec
        write_json_atomic(f, rec)
    return found


def scan_levels(checkpoint: str | Path, candidates: Sequence[int], offsets: torch.Tensor, *, out: str | Path,
                seed: int, shape: str = "cuboid", clearance: float | None = None, num_envs: int = 16,
                progress: bool = True, **env_kwargs) -> dict[int, dict]:
    """Evaluate the consistency checkpoint ``checkpoint`` with the levels ``[top, K]`` for each ``K`` of
    ``candidates`` on the trials ``offsets`` (T, 2) [m] (:func:`sidiff.evaluation.run_trials`, seeded with
    ``seed``). Each candidate's outcome is written to ``out/level_<K>.json`` as it finishes and read back
    instead of re-run when it is there (a scan of the same checkpoint weights, seed, trials and env settings
    ``env_kwargs``, :class:`~sidiff.env.PegInHoleEnv`'s ``device``, ``task``, ...: anything else raises
    ``ValueError``). Returns {K: that record}: ``successes``, ``trials``, ``success_rate``, ``ci95``,
    ``mean_time`` [s], ``outcomes``, ``success`` (per trial), ``levels``. The checkpoint's own dither
    applies (:func:`scan_dither` scans that)."""
    path = Path(checkpoint)
    cfg: DiffusionConfig = read_config(path)
    if cfg.objective != "consistency":
        raise ValueError(f"{path}: levels are a distilled policy's setting; this checkpoint's objective is "
                         f"{cfg.objective!r} (distil it first: recipes/distill.py)")
    top = cfg.steps - 1
    cands = [int(k) for k in candidates]
    if not cands:
        raise ValueError("no candidate levels given")
    for k in cands:
        check_levels([top, k], cfg.steps, "candidate levels")
    if len(set(cands)) != len(cands):
        raise ValueError(f"candidate levels repeat: {cands}")
    return _scan(path, cands, lambda k: {"levels": [top, k]}, lambda k: f"level_{k}.json", offsets, out, seed,
                 shape, clearance, num_envs, progress, env_kwargs)


def dither_file(dither: float) -> str:
    """The file name of one dither candidate's record: ``dither_<N>.json`` with N [N] in 3 decimals."""
    return f"dither_{dither:.3f}.json"


def scan_dither(checkpoint: str | Path, candidates: Sequence[float], offsets: torch.Tensor, *, out: str | Path,
                seed: int, shape: str = "cuboid", clearance: float | None = None, num_envs: int = 16,
                progress: bool = True, **env_kwargs) -> dict[float, dict]:
    """Evaluate the diffusion checkpoint ``checkpoint`` (DDPM or distilled, each with its own sampler) with
    each dither [N] of ``candidates`` (0 included: none) on the trials ``offsets`` (T, 2) [m], as
    :func:`scan_levels` does (records in ``out/dither_<N>.json``, resumed and checked the same way).
    Returns {N: record}, the record's ``dither`` the candidate."""
    path = Path(checkpoint)
    read_config(path)  # a diffusion checkpoint, else CheckpointError names the fault
    cands = [check_dither(c) for c in candidates]
    if not cands:
        raise ValueError("no candidate dithers given")
    if len({dither_file(c) for c in cands}) != len(cands):
        raise ValueError(f"candidate dithers repeat (to 3 decimals): {cands}")
    return _scan(path, cands, lambda n: {"dither": n}, dither_file, offsets, out, seed, shape, clearance, num_envs,
                 progress, env_kwargs)


def _write_policy(path: Path, meta: dict, policy: dict, scan_key: str, scan: dict | None, previous) -> Path:
    """Write ``path/config.json`` atomically with ``meta``'s policy section replaced by ``policy`` (checked:
    the whole config must still parse) and ``scan`` plus ``previous`` under ``provenance.<scan_key>``."""
    DiffusionConfig(**policy)  # the whole config still parses
    prov = {**meta.get("provenance", {}), scan_key: {**(scan or {}), "previous": previous}}
    return write_json_atomic(path / "config.json", {**meta, "policy": policy, "provenance": prov}, indent=2)


def write_sample_levels(checkpoint: str | Path, levels: Sequence[int], scan: dict | None = None) -> Path:
    """Set the consistency checkpoint ``checkpoint``'s own levels (``policy.sample_levels`` in its
    ``config.json``, written atomically; the weights and their checksum stay as they are) and record ``scan``
    (what chose them) under ``provenance.sample_levels_scan``; the levels it had before go under that
    record's ``previous``. Returns the config file."""
    path = Path(checkpoint)
    meta = _verified_meta(path)
    policy = dict(meta.get("policy", {}))
    if policy.get("objective") != "consistency":
        raise CheckpointError(f"{path}: levels are a distilled policy's setting; this checkpoint's objective is "
                              f"{policy.get('objective')!r}")
    checked = check_levels([int(k) for k in levels], int(policy.get("steps", 0)), "sample_levels")
    previous = policy.get("sample_levels")
    policy["sample_levels"] = list(checked)
    return _write_policy(path, meta, policy, "sample_levels_scan", scan, previous)


def write_dither(checkpoint: str | Path, dither: float, scan: dict | None = None) -> Path:
    """Set the diffusion checkpoint ``checkpoint``'s own dither [N] (``policy.dither`` in its
    ``config.json``, written atomically; the weights and their checksum stay as they are; 0 removes it) and
    record ``scan`` (what chose it) under ``provenance.dither_scan``, the dither it had before under that
    record's ``previous``. Returns the config file."""
    path = Path(checkpoint)
    meta = _verified_meta(path)
    policy = dict(meta.get("policy", {}))
    previous = float(policy.pop("dither", 0.0))
    if check_dither(dither) > 0:
        policy["dither"] = float(dither)
    return _write_policy(path, meta, policy, "dither_scan", scan, previous)
