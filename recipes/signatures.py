"""How an evaluation's failures are spread: by distance (with a trend test), by the start direction in the
base frame, and for Teacher-R by its press draw; the paper's distance profile beside each row it has.

    python recipes/signatures.py outputs/eval/shipped_288 outputs/eval/scan_a outputs/eval/scan_b

Each argument is an evaluation folder (its results.json) or a results.json file; every entry (method/shape)
in it gets one line. The calibration reads these beside the totals (docs/evaluation.md, "Calibration
signatures"): the paper's failures do not grow with the distance, and its Teacher-R is not a function of
its press, so a scene that matches the totals with the wrong spread is not calibrated.
"""

from __future__ import annotations

import argparse

from sidiff.cli import run_recipe, scene_label
from sidiff.paper import paper_row
from sidiff.report import distance_trend, load_results, signatures


def _frac(k: int, n: int) -> str:
    return f"{k} / {n}"


def main(argv: list[str] | None = None) -> list[dict]:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("results", nargs="+", help="evaluation folders or results.json files")
    args = ap.parse_args(argv)
    print("| results | method / shape | scene | failures by distance | trend z, p | +-x_B | +-y_B | diagonals "
          "| x against y, p | press thirds (Teacher-R) |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    rows: list[dict] = []
    for path in args.results:
        for key, entry in load_results(path)[1].items():
            sig = signatures(entry)
            fails = " / ".join(str(f) for _, f, _ in sig.distance)
            per = {n for *_, n in sig.distance}
            fails += f" (of {per.pop()})" if len(per) == 1 else ""
            d = sig.direction
            press = ", ".join(_frac(*t) for t in sig.press) if sig.press else "-"
            print(f"| {path} | {key} | {scene_label(entry.get('scene'))} | {fails} | {sig.trend_z:+.1f}, "
                  f"{sig.trend_p:.2g} | {_frac(*d['x'])} | {_frac(*d['y'])} | {_frac(*d['diagonal'])} | "
                  f"{sig.direction_p:.2g} | {press} |")
            rows.append({"results": path, "key": key, **sig.__dict__})
            ref = paper_row(entry["shape"], float(entry["clearance_mm"]), entry.get("paper_method", entry["method"]))
            if ref is not None:
                pf = [ref.per_distance - k for k in ref.successes]
                z, p = distance_trend(pf, [ref.per_distance] * 4, [2.0, 3.0, 4.0, 5.0])
                print(f"| paper | {key} | real robot | {' / '.join(map(str, pf))} (of {ref.per_distance}) | "
                      f"{z:+.1f}, {p:.2g} | - | - | - | - | - |")
    return rows


if __name__ == "__main__":
    run_recipe(main)
