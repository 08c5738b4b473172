"""Tables in the paper's layout from evaluation results, with the paper's figures side by side.

An evaluation entry (one method on one shape and clearance, as ``recipes/evaluate.py`` writes them to
``results.json``) is a dict with ``method`` (its label), ``shape``, ``clearance_mm``, ``success`` (T,) bools,
``time`` (T,) [s] and ``offsets_m`` (T, 2) [m]. :func:`table_i` gives Table I's layout (successes per
initial misalignment, success rate with its 95 % Wilson interval, average times over all trials and over
successes) with the paper's row under each measured row; :func:`table_ii` gives the ablation table;
:func:`write_tables` writes both as Markdown and CSV.
"""

from __future__ import annotations

import csv
import io
import json
import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

from sidiff.data import write_text_atomic
from sidiff.evaluation import wilson_interval
from sidiff.paper import PAPER_TABLE_II, TABLE_I_ROWS, paper_row

__all__ = ["PairedComparison", "Signatures", "distance_trend", "load_results", "paired_comparison", "per_distance",
           "signatures", "table_i", "table_ii", "write_tables"]

_DISTANCE_DECIMALS = 4  # offsets are grouped by distance rounded to 0.1 mm


@dataclass(frozen=True)
class PairedComparison:
    """Method A against method B on the same trials. ``n`` is the number of trial pairs;
    ``both``, ``only_a``, ``only_b``, ``neither`` count them by outcome. ``diff`` is the success rate of A
    minus that of B, and ``ci95`` its 95 % interval (the score-based interval for paired proportions of
    Newcombe, Stat. Med. 17:2635, 1998, method 10), both as fractions. ``p_value`` is the exact two-sided McNemar test
    (a binomial test of ``only_a`` against ``only_b``)."""

    n: int
    both: int
    only_a: int
    only_b: int
    neither: int
    diff: float
    ci95: tuple[float, float]
    p_value: float


def paired_comparison(success_a: Sequence[bool], success_b: Sequence[bool]) -> PairedComparison:
    """Compare two methods trial by trial: ``success_a`` and ``success_b`` (T,) bools of the same trials
    (the same placements, pose errors and seeds; ``recipes/compare.py`` checks this from the results).
    Pairing removes the trials' shared difficulty from the comparison. It can establish a difference that
    two separate Wilson intervals cannot."""
    if len(success_a) != len(success_b) or len(success_a) == 0:
        raise ValueError(f"paired_comparison needs two equally long, non-empty outcome lists, got "
                         f"{len(success_a)} and {len(success_b)}")
    pairs = [(bool(x), bool(y)) for x, y in zip(success_a, success_b, strict=True)]
    n = len(pairs)
    a = sum(x and y for x, y in pairs)
    b = sum(x and not y for x, y in pairs)
    c = sum(y and not x for x, y in pairs)
    d = n - a - b - c
    p1, p2 = (a + b) / n, (a + c) / n
    l1, u1 = wilson_interval(a + b, n)
    l2, u2 = wilson_interval(a + c, n)
    den = math.sqrt((a + b) * (c + d) * (a + c) * (b + d))
    num = a * d - b * c
    # Newcombe's continuity-corrected phi (method 10): shrunk towards 0 by n / 2, and 0 when undefined
    phi = 0.0 if den == 0 else (max(num - n / 2, 0.0) if num > 0 else num) / den
    lo = (p1 - p2) - math.sqrt(max((p1 - l1) ** 2 - 2 * phi * (p1 - l1) * (u2 - p2) + (u2 - p2) ** 2, 0.0))
    hi = (p1 - p2) + math.sqrt(max((u1 - p1) ** 2 - 2 * phi * (u1 - p1) * (p2 - l2) + (p2 - l2) ** 2, 0.0))
    m, k = b + c, min(b, c)
    tail = sum(math.comb(m, i) for i in range(k + 1)) / 2.0**m if m else 1.0
    return PairedComparison(n, a, b, c, d, p1 - p2, (lo, hi), min(1.0, 2.0 * tail))


def load_results(path: str | Path) -> tuple[Path, dict[str, dict]]:
    """An evaluation's entries, keyed ``method/shape``, from its folder or its ``results.json`` (as
    ``recipes/evaluate.py`` writes them). Returns the file read and the entries; a missing file, a file that is
    not JSON or one that holds no entries raises an error naming it."""
    p = Path(path)
    p = p / "results.json" if p.is_dir() else p
    if not p.is_file():
        raise FileNotFoundError(f"{path}: no results.json (an evaluation folder or its results.json)")
    try:
        res = json.loads(p.read_text())
    except json.JSONDecodeError as exc:
        raise ValueError(f"{p}: not a results file ({exc})") from exc
    if not isinstance(res, dict) or not res:
        raise ValueError(f"{p}: holds no evaluation entries")
    return p, res


def per_distance(entry: dict) -> list[tuple[float, int, int]]:
    """``(distance [m], successes, trials)`` per initial misalignment of an evaluation entry, by distance."""
    groups: dict[float, list[int]] = {}
    for (x, y), ok in zip(entry["offsets_m"], entry["success"], strict=True):
        d = round(math.hypot(x, y), _DISTANCE_DECIMALS)
        g = groups.setdefault(d, [0, 0])
        g[0] += int(bool(ok))
        g[1] += 1
    return [(d, s, n) for d, (s, n) in sorted(groups.items())]


def distance_trend(failures: Sequence[int], trials: Sequence[int], distances: Sequence[float]) -> tuple[float, float]:
    """Cochran-Armitage test for a trend of the failure rate with the distance: ``failures`` and ``trials``
    per distance (scores ``distances``, any unit). Returns ``(z, p)``: z > 0 when failures grow with the
    distance, p two-sided (normal approximation); ``(0.0, 1.0)`` when every trial failed or none did."""
    if not (len(failures) == len(trials) == len(distances)) or not trials:
        raise ValueError(f"failures, trials and distances must have one equal, non-zero length, got "
                         f"{len(failures)}, {len(trials)}, {len(distances)}")
    if any(not 0 <= f <= n for f, n in zip(failures, trials, strict=True)):
        raise ValueError(f"failures {list(failures)} must lie within 0..trials {list(trials)}")
    total = sum(trials)
    rate = sum(failures) / total
    stat = sum(x * (f - n * rate) for x, f, n in zip(distances, failures, trials, strict=True))
    spread = sum(n * x * x for x, n in zip(distances, trials, strict=True)) - sum(
        n * x for x, n in zip(distances, trials, strict=True)) ** 2 / total
    var = rate * (1.0 - rate) * spread
    if var <= 0.0:
        return 0.0, 1.0
    z = stat / math.sqrt(var)
    return z, math.erfc(abs(z) / math.sqrt(2.0))


@dataclass(frozen=True)
class Signatures:
    """How an evaluation's failures are spread, beyond its total (docs/evaluation.md, "Calibration
    signatures"). ``distance``: ``(distance [m], failures, trials)`` per misalignment and the trend test
    (:func:`distance_trend`, ``trend_z``, ``trend_p``); ``direction``: ``(successes, trials)`` for starts
    offset along +-x_B (regions at 0 and 180 deg), along +-y_B (90 and 270 deg) and on the diagonals, with the
    two-sided Fisher exact p of x_B against y_B; ``press``: for Teacher-R entries (``teacher_params``),
    ``(successes, trials)`` per third of Algorithm 1's press range |c| in [5, 10] N, else None."""

    distance: tuple[tuple[float, int, int], ...]
    trend_z: float
    trend_p: float
    direction: dict[str, tuple[int, int]]
    direction_p: float
    press: tuple[tuple[int, int], ...] | None


def signatures(entry: dict) -> Signatures:
    """The failure spread of one evaluation entry (``results.json``'s ``offsets_m`` (T, 2) [m] in the hole
    frame, whose axes are the base frame's, ``success`` (T,), optional ``teacher_params``)."""
    from scipy.stats import fisher_exact  # noqa: PLC0415

    dist = tuple((d, n - k, n) for d, k, n in per_distance(entry))  # (distance, failures, trials)
    if not dist:
        raise ValueError(f"evaluation entry {entry.get('method')!r} on {entry.get('shape')!r} has no trials")
    z, p = distance_trend([f for _, f, _ in dist], [n for *_, n in dist], [d for d, *_ in dist])
    groups = {"x": [0, 0], "y": [0, 0], "diagonal": [0, 0]}
    for (x, y), ok in zip(entry["offsets_m"], entry["success"], strict=True):
        sector = round(math.degrees(math.atan2(y, x)) / 45.0) % 8  # the protocol's regions, 45 deg apart
        g = groups["x" if sector in (0, 4) else "y" if sector in (2, 6) else "diagonal"]
        g[0] += int(bool(ok))
        g[1] += 1
    (sx, nx), (sy, ny) = groups["x"], groups["y"]
    dp = float(fisher_exact([[sx, nx - sx], [sy, ny - sy]])[1]) if nx and ny else 1.0
    press = None
    params = entry.get("teacher_params")
    if params and "c" in params and len(set(params["c"])) > 1:  # Teacher-R draws c; Teacher-D's is fixed
        thirds = [[0, 0], [0, 0], [0, 0]]
        for c, ok in zip(params["c"], entry["success"], strict=True):
            k = min(2, max(0, int((abs(float(c)) - 5.0) / (5.0 / 3.0))))
            thirds[k][0] += int(bool(ok))
            thirds[k][1] += 1
        press = tuple((a, b) for a, b in thirds)
    return Signatures(distance=dist, trend_z=z,
                      trend_p=p, direction={k: (a, b) for k, (a, b) in groups.items()}, direction_p=dp,
                      press=press)


def _summary(entry: dict) -> dict:
    succ = [bool(s) for s in entry["success"]]
    times = [float(t) for t in entry["time"]]
    k, n = sum(succ), len(succ)
    if n == 0:
        raise ValueError(f"evaluation entry {entry.get('method')!r} on {entry.get('shape')!r} has no trials")
    lo, hi = wilson_interval(k, n)
    t_suc = [t for t, s in zip(times, succ, strict=True) if s]
    return {"successes": k, "trials": n, "rate": 100.0 * k / n, "ci_lo": 100.0 * lo, "ci_hi": 100.0 * hi,
            "time_all": sum(times) / n, "time_success": sum(t_suc) / len(t_suc) if t_suc else float("nan"),
            "per_distance": per_distance(entry)}


def _fmt_t(t: float) -> str:
    return "-" if t != t else f"{t:.2f}"


def _row_key(entry: dict) -> tuple[str, float]:
    return entry["shape"], round(float(entry["clearance_mm"]), 3)


def _ordered_rows(entries: Sequence[dict]) -> list[tuple[str, float]]:
    present = {_row_key(e) for e in entries}
    known = [r for r in TABLE_I_ROWS if r in present]
    return known + sorted(present - set(known))


def table_i(entries: Iterable[dict], *, paper: bool = True) -> tuple[str, list[dict]]:
    """Table I's layout: one line per (row, method) in the paper's row order, each measured line followed by
    the paper's figures for that method and row (``paper=True``, where the paper has them).

    Returns the Markdown table and the CSV records (one dict per line, ``source`` = ``sim`` or ``paper``).
    """
    entries = list(entries)
    lines = ["| shape | clearance [mm] | method | source | 2 mm | 3 mm | 4 mm | 5 mm | success [%] | "
             "95 % interval [%] | avg time, all [s] | avg time, successes [s] |",
             "|---|---:|---|---|---:|---:|---:|---:|---:|---|---:|---:|"]
    records: list[dict] = []
    for shape, clr in _ordered_rows(entries):
        for e in [e for e in entries if _row_key(e) == (shape, clr)]:
            s = _summary(e)
            cells = {f"{d * 1e3:g} mm": f"{k}/{n}" for d, k, n in s["per_distance"]}
            dist = [cells.get(f"{d} mm", "-") for d in (2, 3, 4, 5)]
            extra = [f"{d} = {c}" for d, c in cells.items() if d not in {"2 mm", "3 mm", "4 mm", "5 mm"}]
            method = e["method"] + (f" ({', '.join(extra)})" if extra else "")
            ci = f"[{s['ci_lo']:.1f}, {s['ci_hi']:.1f}]"
            lines.append(f"| {shape} | {clr:g} | {method} | sim | {' | '.join(dist)} | {s['rate']:.1f} | {ci} | "
                         f"{s['time_all']:.2f} | {_fmt_t(s['time_success'])} |")
            records.append({"shape": shape, "clearance_mm": clr, "method": e["method"], "source": "sim",
                            "2mm": dist[0], "3mm": dist[1], "4mm": dist[2], "5mm": dist[3],
                            "successes": s["successes"], "trials": s["trials"], "rate": round(s["rate"], 2),
                            "ci95_lo": round(s["ci_lo"], 2), "ci95_hi": round(s["ci_hi"], 2),
                            "time_all": round(s["time_all"], 3), "time_success": round(s["time_success"], 3)})
            ref = paper_row(shape, clr, e.get("paper_method", e["method"])) if paper else None
            if ref is not None:
                pd = [f"{k}/{ref.per_distance}" for k in ref.successes]
                lines.append(f"| {shape} | {clr:g} | {e['method']} | paper | {' | '.join(pd)} | {ref.rate:.1f} | - | "
                             f"{ref.time_all:.2f} | {ref.time_success:.2f} |")
                records.append({"shape": shape, "clearance_mm": clr, "method": e["method"], "source": "paper",
                                "2mm": pd[0], "3mm": pd[1], "4mm": pd[2], "5mm": pd[3],
                                "successes": sum(ref.successes), "trials": 4 * ref.per_distance,
                                "rate": ref.rate, "ci95_lo": "", "ci95_hi": "", "time_all": ref.time_all,
                                "time_success": ref.time_success})
    return "\n".join(lines) + "\n", records


def table_ii(entries: Iterable[dict]) -> tuple[str, list[dict]]:
    """Table II's layout (cuboid ablations): the entries whose ``paper_method`` (or ``method``) is one of
    the ablations of :data:`sidiff.paper.PAPER_TABLE_II`, measured beside the paper."""
    lines = ["| variant | success [%] | 95 % interval [%] | avg time, all [s] | paper success [%] | "
             "paper avg time [s] |", "|---|---:|---|---:|---:|---:|"]
    records: list[dict] = []
    order = list(PAPER_TABLE_II)
    chosen = [e for e in entries if e.get("paper_method", e["method"]) in PAPER_TABLE_II and e["shape"] == "cuboid"]
    for e in sorted(chosen, key=lambda e: order.index(e.get("paper_method", e["method"]))):
        s = _summary(e)
        rate, t = PAPER_TABLE_II[e.get("paper_method", e["method"])]
        lines.append(f"| {e['method']} | {s['rate']:.1f} | [{s['ci_lo']:.1f}, {s['ci_hi']:.1f}] | "
                     f"{s['time_all']:.2f} | {rate:.1f} | {t:.2f} |")
        records.append({"variant": e["method"], "rate": round(s["rate"], 2), "ci95_lo": round(s["ci_lo"], 2),
                        "ci95_hi": round(s["ci_hi"], 2), "time_all": round(s["time_all"], 3),
                        "paper_rate": rate, "paper_time_all": t})
    return "\n".join(lines) + "\n", records


def _csv(records: list[dict]) -> str:
    if not records:
        return ""
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=list(records[0]), lineterminator="\n")
    w.writeheader()
    w.writerows(records)
    return buf.getvalue()


def write_tables(entries: Iterable[dict], out: str | Path) -> dict[str, Path]:
    """Write ``table1.md``/``table1.csv`` and, where ablation entries exist, ``table2.md``/``table2.csv``
    into ``out``. Returns the written paths by name."""
    entries = list(entries)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    md, rec = table_i(entries)
    paths = {"table1.md": out / "table1.md", "table1.csv": out / "table1.csv"}
    write_text_atomic(paths["table1.md"], md)
    write_text_atomic(paths["table1.csv"], _csv(rec))
    md2, rec2 = table_ii(entries)
    if rec2:
        paths["table2.md"] = out / "table2.md"
        paths["table2.csv"] = out / "table2.csv"
        write_text_atomic(paths["table2.md"], md2)
        write_text_atomic(paths["table2.csv"], _csv(rec2))
    return paths

