"""Figures of the evaluation: heatmaps by region x distance and the F_ff trace of one trial.

Both write PNG files with matplotlib's Agg backend (no display needed). Frames: F_ff is in the EE frame
(docs/frames.md): f_x, f_y, f_z [N] and m_x, m_y, m_z [N m]; negative f_z pushes into the hole.
"""

from __future__ import annotations

from pathlib import Path

import torch

__all__ = ["plot_heatmap", "plot_insertion_signals", "plot_level_scan", "plot_trace", "plot_training_curve"]


def _plt():
    import matplotlib  # noqa: PLC0415

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # noqa: PLC0415

    return plt


def plot_heatmap(success: torch.Tensor, time: torch.Tensor, distances, trials: int, path: str | Path,
                 title: str) -> Path:
    """Success rate and average time (failures at the cut-off) by region x distance, as the paper's heatmap
    figure. ``success`` and ``time`` (T,) in the protocol's order: regions x distances x trials."""
    plt = _plt()
    nd = len(distances)
    regions = success.numel() // (nd * trials)
    if regions * nd * trials != success.numel():
        raise ValueError(f"plot_heatmap: {success.numel()} trials are not regions x {nd} distances x {trials}")
    grids = (success.float().reshape(regions, nd, trials).mean(-1).numpy(),
             time.float().reshape(regions, nd, trials).mean(-1).numpy())
    fig, axes = plt.subplots(1, 2, figsize=(8.5, 3.5))
    for ax, grid, label, cmap, vmax in ((axes[0], grids[0], "success rate", "viridis", 1.0),
                                         (axes[1], grids[1], "average time [s]", "magma_r", None)):
        im = ax.imshow(grid.T, vmin=0, vmax=vmax, cmap=cmap, origin="lower", aspect="auto")
        ax.set_xticks(range(regions), [str(r + 1) for r in range(regions)])
        ax.set_yticks(range(nd), [f"{d * 1e3:g}" for d in distances])
        ax.set_xlabel("region")
        ax.set_ylabel("initial misalignment [mm]")
        fig.colorbar(im, ax=ax, label=label)
    return _save(plt, fig, title, path)


def _save(plt, fig, title: str, path: str | Path) -> Path:
    """Title, lay out, write ``path`` (PNG, parent folders made) and close ``fig``."""
    fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def plot_trace(trace: dict, path: str | Path, title: str = "") -> Path:
    """F_ff of one trial over time with the stage switch marked, as the paper's trace figure, and the
    sensed f_ext and the z displacement below. ``trace``: :func:`sidiff.evaluation.record_trace`'s dict
    (``time`` (T,) [s], ``action`` (T, 6), ``mode`` (T,), ``wrench_ext`` (T, 6), ``z_disp`` (T,) [m])."""
    plt = _plt()
    t = trace["time"].numpy()
    a, w = trace["action"].numpy(), trace["wrench_ext"].numpy()
    mode = trace["mode"].numpy()
    switch = t[mode.argmax()] if bool((mode == 1).any()) and mode[0] == 0 else None
    fig, axes = plt.subplots(3, 1, figsize=(7, 7), sharex=True)
    names = ("f_x", "f_y", "f_z", "m_x", "m_y", "m_z")
    for j in range(3):
        axes[0].plot(t, a[:, j], label=f"{names[j]} [N]")
    for j in range(3, 6):
        axes[0].plot(t, a[:, j], "--", label=f"{names[j]} [N m]")
    axes[0].set_ylabel("F_ff")
    axes[0].legend(ncol=3, fontsize=7)
    for j in range(3):
        axes[1].plot(t, w[:, j], label=f"{names[j]} [N]")
    axes[1].set_ylabel("sensed f_ext [N]")
    axes[1].legend(ncol=3, fontsize=7)
    axes[2].plot(t, 1e3 * trace["z_disp"].numpy(), color="k")
    axes[2].set_ylabel("z displacement [mm]")
    axes[2].set_xlabel("time [s]")
    for ax in axes:
        if switch is not None:
            ax.axvline(switch, color="r", lw=1, ls=":")
        ax.grid(alpha=0.3)
    if switch is not None:
        axes[0].annotate("search -> insertion", (switch, axes[0].get_ylim()[1]), fontsize=7, color="r",
                         ha="left", va="top")
    return _save(plt, fig, title or ("success" if trace.get("success") else "failure"), path)


def plot_insertion_signals(records: list[dict], summary: dict, path: str | Path, title: str = "") -> Path:
    """The insertion stage against the real episodes' magnitudes (:data:`sidiff.signals.REAL_INSERTION`,
    grey): one trial's f_ext,z, f_in,z and F_ff,x/y over time (the longest successful insertion, else the
    longest); the mean amplitude spectra of F_ff and of the sensed f_ext with the real wiggle's band shaded;
    and each signal's 99th percentile of |.| beside the real maximum. ``records`` and ``summary``:
    :func:`sidiff.signals.record_insertions` and :func:`sidiff.signals.summarize_insertions`."""
    from sidiff.signals import REAL_INSERTION as R  # noqa: PLC0415

    plt = _plt()
    fig, axes = plt.subplots(2, 2, figsize=(10, 7))
    ok = [r for r in records if r["success"] and r["time"].numel()] or [r for r in records if r["time"].numel()]
    ax = axes[0, 0]
    if ok:
        r = max(ok, key=lambda r: r["time"].numel())
        t = (r["time"] - r["time"][0]).numpy()
        ax.axhspan(*R["f_ext_z_range_N"], color="0.85", label="real f_ext,z")
        ax.axhspan(*R["f_in_z_range_N"], color="0.65", label="real f_in,z")
        for c, style in (("f_ext,z", "-"), ("f_in,z", "-"), ("F_ff,x", "--"), ("F_ff,y", "--")):
            ax.plot(t, r[c].numpy(), style, lw=1, label=c)
        ax.set_title(f"trial {r['trial']} ({'success' if r['success'] else 'failure'})", fontsize=8)
    ax.set_xlabel("time in the insertion stage [s]")
    ax.set_ylabel("[N]")
    ax.legend(fontsize=6, ncol=3)
    lo, hi = R["ff_band_hz"]
    for ax, names, label in ((axes[0, 1], ("F_ff,x", "F_ff,y", "F_ff,rx", "F_ff,ry", "F_ff,rz"), "F_ff"),
                             (axes[1, 0], ("f_ext,x", "f_ext,y", "f_ext,z"), "sensed f_ext")):
        ax.axvspan(lo, hi, color="0.85", label=f"real wiggle {lo:g}-{hi:g} Hz")
        for c in names:
            if c in summary["spectra"]:
                f, a = summary["spectra"][c]
                ax.plot(f.numpy(), a.numpy(), lw=1, label=c)
        ax.set_xscale("log")
        ax.set_xlim(0.2, 1.0 / (2 * summary["dt_s"]))
        ax.set_xlabel("frequency [Hz]")
        ax.set_ylabel(f"{label} amplitude [N, N m]")
        ax.legend(fontsize=6)
        ax.set_title(f"mean amplitude spectrum, {summary['spectral_trials']} insertions", fontsize=8)
    ax = axes[1, 1]
    real = {**R["ff_abs_max"], "f_in,x": R["f_in_xy_abs_max_N"], "f_in,y": R["f_in_xy_abs_max_N"],
            "f_ext,z": R["f_ext_z_range_N"][1], "w_z": R["w_z_abs_max_rad_s"]}
    names = list(real)
    ys = range(len(names))
    ax.barh(list(ys), [summary["channels"][c]["p99_abs"] for c in names], color="C0", label="sim, p99 |.|")
    ax.scatter([real[c] for c in names], list(ys), color="k", marker="|", s=200, label="real, max |.|")
    ax.set_yticks(list(ys), names, fontsize=7)
    ax.set_xlabel("[N, N m, rad/s]")
    ax.legend(fontsize=6)
    return _save(plt, fig, title or "insertion signals against the real episodes", path)


def plot_training_curve(rows: list[dict], path: str | Path, curriculum=(), title: str = "PPO training") -> Path:
    """The RL training curve: success rate of the trials that ended in each iteration and the mean reward
    per action against environment frames, curriculum stages shaded. ``rows``: :mod:`sidiff.rl`'s
    ``train_log.jsonl`` records (``frames``, ``success_rate``, ``reward``, ``stage``)."""
    plt = _plt()
    fig, axes = plt.subplots(2, 1, figsize=(7, 5), sharex=True)
    if rows:
        x = [r["frames"] for r in rows]
        rate = [float("nan") if r["success_rate"] is None else r["success_rate"] for r in rows]
        axes[0].plot(x, rate, color="tab:green", alpha=0.25, lw=0.8)
        w = max(1, len(rows) // 30)  # a moving window over iterations, successes / ended trials within it
        wins = [rows[max(0, i - w + 1):i + 1] for i in range(len(rows))]
        ended = [sum(r["episodes"] for r in win) for win in wins]
        won = [sum((r["success_rate"] or 0.0) * r["episodes"] for r in win) for win in wins]
        axes[0].plot(x, [k / e if e else float("nan") for k, e in zip(won, ended, strict=True)], color="tab:green",
                     label=f"over {w} iterations")
        axes[0].legend(fontsize=7, loc="lower right")
        axes[1].plot(x, [r["reward"] for r in rows], color="tab:blue", alpha=0.25, lw=0.8)
        axes[1].plot(x, [sum(r["reward"] for r in win) / len(win) for win in wins], color="tab:blue")
        for s in sorted({r["stage"] for r in rows}):
            xs = [r["frames"] for r in rows if r["stage"] == s]
            label = f"{curriculum[s] * 1e3:g} mm" if s < len(curriculum) else f"stage {s}"
            for ax in axes:
                ax.axvspan(min(xs), max(xs), alpha=0.08 * (s + 1), color="gray")
            axes[0].annotate(label, (min(xs), 1.0), fontsize=7, va="top")
    axes[0].set_ylim(-0.02, 1.02)
    axes[0].set_ylabel("success rate (ended trials)")
    axes[1].set_ylabel("mean reward per action")
    axes[1].set_xlabel("environment frames (actions x worlds)")
    for ax in axes:
        ax.grid(alpha=0.3)
    return _save(plt, fig, title, path)


def plot_level_scan(rates: dict[float, tuple[int, int]], chosen: float, plateau: list[float], path: str | Path,
                    title: str = "consistency sampler: second level",
                    xlabel: str = "second level K (DDPM step index)") -> Path:
    """Success rate against a scanned setting (the consistency sampler's second level K, or a dither [N])
    with 95 % Wilson intervals, the plateau (:func:`sidiff.levels.plateau`) shaded and the chosen value
    marked. ``rates``: {value: (successes, trials)}."""
    from sidiff.evaluation import wilson_interval  # noqa: PLC0415

    plt = _plt()
    ks = sorted(rates)
    rate = [100.0 * rates[k][0] / rates[k][1] for k in ks]
    ci = [wilson_interval(*rates[k]) for k in ks]
    lo = [r - 100.0 * c[0] for r, c in zip(rate, ci, strict=True)]
    hi = [100.0 * c[1] - r for r, c in zip(rate, ci, strict=True)]
    fig, ax = plt.subplots(figsize=(5.5, 3.2))
    half = 0.5 * min((b - a for a, b in zip(ks[:-1], ks[1:], strict=True)), default=1.0)  # half the closest spacing
    if plateau:
        ax.axvspan(min(plateau) - half, max(plateau) + half, color="tab:green", alpha=0.12, label="plateau")
    ax.errorbar(ks, rate, yerr=[lo, hi], fmt="o-", color="tab:blue", capsize=3, label="success (95 % interval)")
    ax.axvline(chosen, color="tab:red", ls="--", lw=1, label=f"chosen {chosen:g}")
    ax.set_xlabel(xlabel)
    ax.set_ylabel("success rate [%]")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, loc="lower left")
    return _save(plt, fig, title, path)
