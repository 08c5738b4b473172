"""The insertion stage's signals, recorded trial by trial and summarised for a side-by-side look at real
Franka insertion episodes: amplitude spectra, the share of each signal's power in a frequency band, and
percentiles.

Signals are the env's per-tick keys (one sample per policy tick, 100 Hz by default), EE frame E, SI units:
``F_ff`` (the action), ``f_ext`` / ``m_ext`` (the sensed external wrench, ``wrench_ext``), ``f_in`` /
``m_in`` (``wrench_in``), and ``w`` (the angular velocity of the observation). Sign convention as the
observation's (docs/frames.md): a pressing peg reads a positive ``f_ext,z``.

:data:`REAL_INSERTION` holds the magnitudes read from the TacDiffusion repository's plotted real test
episodes (cuboid-class peg, 0.1 mm clearance) and from the real wiggle expert's F_ff; they are facts read
off plots, not data, and the comparison is of ranges and bands, not of sample-by-sample traces.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from pathlib import Path

import torch

from sidiff import layout as L

__all__ = ["REAL_INSERTION", "CHANNELS", "amplitude_spectrum", "mean_spectrum", "band_share",
           "record_insertions", "summarize_insertions"]

#: Real references (read off the plots), in this project's signs: per insertion of about 2.45 s, f_ext,z
#: between 2 and 10 N and never 0 (positive while the peg presses, as here); f_in,z constant at a push of
#: 5.5-6.0 N equal to the commanded F_ff,z (here a push is a negative F_ff,z and f_in,z, so the range reads
#: -6.0 to -5.5 N); f_in,x/y within +-3.5 N; |w_z| up to 1 rad/s; the wiggle expert's F_ff smooth sines of
#: 0.6-2.5 Hz with f_x +-1.5 N, f_y +-2.4 N and torques up to +-2.6 N m.
REAL_INSERTION: dict[str, object] = {
    "duration_s": 2.45,
    "f_ext_z_range_N": (2.0, 10.0),
    "f_in_z_range_N": (-6.0, -5.5),
    "f_in_xy_abs_max_N": 3.5,
    "w_z_abs_max_rad_s": 1.0,
    "ff_band_hz": (0.6, 2.5),
    "ff_abs_max": {"F_ff,x": 1.5, "F_ff,y": 2.4, "F_ff,rx": 2.6, "F_ff,ry": 2.6, "F_ff,rz": 2.6},
}

#: The recorded channels: name -> (TensorDict key, column). ``observation`` columns by :mod:`sidiff.layout`.
CHANNELS: dict[str, tuple[str, int]] = {
    **{f"F_ff,{a}": (L.ACTION, j) for j, a in enumerate(L.ACTION_AXES)},
    **{f"f_ext,{a}": (L.WRENCH_EXT, j) for j, a in enumerate("xyz")},
    **{f"m_ext,{a}": (L.WRENCH_EXT, 3 + j) for j, a in enumerate("xyz")},
    **{f"f_in,{a}": (L.WRENCH_IN, j) for j, a in enumerate("xyz")},
    "w_z": (L.OBSERVATION, L.obs_index("w_z")),
}


def amplitude_spectrum(x: torch.Tensor, dt: float, nfft: int | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """One-sided amplitude spectrum of ``x`` (T,) sampled every ``dt`` [s]: the mean removed, a Hann
    window, zero-padded to ``nfft`` (default T). Scaled so that a sine of amplitude A whose frequency
    falls on a bin reads A there. Returns ``(freqs (nfft // 2 + 1,) [Hz], amplitude (same,))``, in x's unit."""
    x = torch.as_tensor(x, dtype=torch.float64).reshape(-1)
    if x.numel() < 4 or not bool(torch.isfinite(x).all()):
        raise ValueError(f"amplitude_spectrum: need at least 4 finite samples, got {x.numel()} "
                         f"({int((~torch.isfinite(x)).sum())} non-finite)")
    if not (dt > 0 and math.isfinite(dt)):
        raise ValueError(f"amplitude_spectrum: dt must be a positive number of seconds, got {dt!r}")
    n = x.numel()
    nfft = nfft or n
    if nfft < n:
        raise ValueError(f"amplitude_spectrum: nfft {nfft} is shorter than the signal's {n} samples")
    win = torch.hann_window(n, periodic=False, dtype=torch.float64)
    spec = torch.fft.rfft((x - x.mean()) * win, n=nfft).abs() * (2.0 / win.sum())
    return torch.fft.rfftfreq(nfft, d=dt, dtype=torch.float64), spec


def mean_spectrum(series: Sequence[torch.Tensor], dt: float, nfft: int) -> tuple[torch.Tensor, torch.Tensor]:
    """The amplitude spectra of several series (each (T_i,), T_i <= ``nfft``) on one grid, averaged in power
    (root of the mean squared amplitude). Returns ``(freqs (nfft // 2 + 1,) [Hz], amplitude (same,))``."""
    if not series:
        raise ValueError("mean_spectrum: no series given")
    specs = [amplitude_spectrum(s, dt, nfft) for s in series]
    return specs[0][0], torch.stack([a for _, a in specs]).pow(2).mean(0).sqrt()


def band_share(freqs: torch.Tensor, amp: torch.Tensor, band: tuple[float, float]) -> float:
    """The share of the power above 0 Hz that lies in ``band`` = (lo, hi) [Hz] (0 for a flat-zero signal)."""
    lo, hi = band
    if not (0 <= lo < hi):
        raise ValueError(f"band_share: band must be (lo, hi) with 0 <= lo < hi [Hz], got {band!r}")
    p = amp.pow(2)
    p = torch.where(freqs > 0, p, torch.zeros_like(p))
    total = float(p.sum())
    return float(p[(freqs >= lo) & (freqs <= hi)].sum()) / total if total > 0 else 0.0


def record_insertions(policy: str | Path | Callable[[int], Callable], offsets: torch.Tensor,
                      **kwargs) -> tuple[list[dict], object]:
    """Run one trial per row of ``offsets`` (T, 2) [m] with :func:`sidiff.evaluation.run_trials` (``kwargs``
    as there) and keep, per trial, the ticks it spent in the insertion mode before it ended: a dict with
    ``time`` (k,) [s] and one (k,) float64 tensor per :data:`CHANNELS` name, plus ``success`` (bool) and
    ``trial`` (int). Returns ``(records, TrialResults)``."""
    from sidiff.evaluation import run_trials  # noqa: PLC0415

    total = offsets.shape[0]
    rows: list[dict[str, list[torch.Tensor]]] = [{"time": [], **{c: [] for c in CHANNELS}} for _ in range(total)]

    def keep(td, first):
        nxt = td["next"]
        live = (~td["done"].reshape(-1) & (td[L.MODE].reshape(-1) == L.INSERTION)).cpu()
        src = {L.ACTION: td[L.ACTION], L.WRENCH_EXT: nxt[L.WRENCH_EXT], L.WRENCH_IN: nxt[L.WRENCH_IN],
               L.OBSERVATION: nxt[L.OBSERVATION]}
        src = {k: v.detach().to("cpu", torch.float64) for k, v in src.items()}
        t = nxt[L.TIME].reshape(-1).detach().to("cpu", torch.float64)
        for i in torch.nonzero(live).reshape(-1).tolist():
            if first + i >= total:
                continue
            r = rows[first + i]
            r["time"].append(t[i])
            for c, (key, col) in CHANNELS.items():
                r[c].append(src[key][i, col])

    res = run_trials(policy, offsets, on_step=keep, **kwargs)
    out = []
    for k, r in enumerate(rows):
        rec = {c: torch.stack(v) if v else torch.zeros(0, dtype=torch.float64) for c, v in r.items()}
        rec["success"], rec["trial"] = bool(res.success[k]), k
        out.append(rec)
    return out, res


def summarize_insertions(records: Sequence[dict], dt: float, *, min_duration: float = 0.8,
                         band: tuple[float, float] = (0.6, 2.5)) -> dict:
    """Per channel over the insertion ticks of ``records`` (:func:`record_insertions`): the 1st / 50th /
    99th percentiles and the 99th percentile of the magnitude over all ticks; and, over the trials whose
    insertion lasted at least ``min_duration`` [s] (shorter ones cannot resolve ``band``), the mean
    amplitude spectrum's peak frequency [Hz] and the share of its power in ``band``. Also the share of
    ticks with f_ext,z below 0.5 N after the trial's first contact (f_ext,z >= 2 N; the real estimate is
    never 0 while the peg pushes), the 99th
    percentile of |f_ext| (the force's norm) and the trial counts. Returns
    ``{"channels": {name: {...}}, "spectra": {name: (freqs, amp)}, ...}``."""
    ticks = [r for r in records if r["time"].numel() > 0]
    if not ticks:
        raise ValueError("summarize_insertions: no trial reached the insertion mode")
    long = [r for r in ticks if r["time"].numel() * dt >= min_duration]
    nfft = 1 << max(4, math.ceil(math.log2(max(r["time"].numel() for r in ticks))))
    out: dict = {"trials": len(records), "with_insertion": len(ticks), "spectral_trials": len(long),
                 "dt_s": dt, "band_hz": band, "channels": {}, "spectra": {}}
    for c in CHANNELS:
        x = torch.cat([r[c] for r in ticks])
        q = torch.quantile(x, torch.tensor([0.01, 0.5, 0.99], dtype=torch.float64))
        row = {"p01": float(q[0]), "p50": float(q[1]), "p99": float(q[2]),
               "p99_abs": float(torch.quantile(x.abs(), 0.99))}
        if long:
            f, a = mean_spectrum([r[c] for r in long], dt, nfft)
            out["spectra"][c] = (f, a)
            row["peak_hz"] = float(f[1:][a[1:].argmax()])
            row["band_share"] = band_share(f, a, band)
        out["channels"][c] = row
    # after the first contact (f_ext,z >= 2 N): a single-stage trial starts a few ticks above the rim
    after = [r["f_ext,z"][int(torch.nonzero(r["f_ext,z"] >= 2.0)[0]):] for r in ticks
             if bool((r["f_ext,z"] >= 2.0).any())]
    fz = torch.cat(after) if after else torch.zeros(0, dtype=torch.float64)
    out["f_ext_z_below_0.5N"] = float((fz < 0.5).double().mean()) if fz.numel() else float("nan")
    norm = torch.cat([torch.stack([r[f"f_ext,{a}"] for a in "xyz"]).norm(dim=0) for r in ticks])
    out["f_ext_norm_p99"] = float(torch.quantile(norm, 0.99))
    out["insertion_s_median"] = float(torch.tensor([r["time"].numel() * dt for r in ticks]).median())
    return out
