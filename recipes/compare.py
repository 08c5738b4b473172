"""Compare two methods trial by trial on the same evaluation trials: the paired difference of their success
rates with its 95 % interval and the exact McNemar test (sidiff.report.paired_comparison).

    python recipes/compare.py --a outputs/eval/cm_s0 outputs/eval/cm_s1 --b outputs/eval/tr_s0 outputs/eval/tr_s1

Each --a / --b argument is an evaluation folder (its results.json) or a results.json file. With several,
the i-th of --a is paired with the i-th of --b (for example one folder per --seed) and the pairs are pooled.
A results file that holds several entries (methods or shapes) needs --a-key / --b-key to pick one
("method/shape", as results.json names them). Pairing is checked: both files of a pair must hold the same
trials (seed, shape, clearance, placements and pose errors). Two sides run on different scenes (the entries'
``scene``, from ``evaluate.py --scene/--set``) are still the same trials, a scene A/B: the output says so and
names both.
"""

from __future__ import annotations

import argparse

from sidiff.cli import run_recipe, scene_label
from sidiff.report import load_results, paired_comparison


def _entry(path: str, key: str | None) -> dict:
    p, res = load_results(path)
    if key is None:
        if len(res) != 1:
            raise ValueError(f"{p} holds {len(res)} entries ({', '.join(res)}): pick one with --a-key/--b-key")
        key = next(iter(res))
    if key not in res:
        raise ValueError(f"{p}: no entry {key!r} (it has {', '.join(res)})")
    return res[key]


def _check_pair(a: dict, b: dict, pa: str, pb: str) -> None:
    for field in ("seed", "shape", "clearance_mm", "offsets_m", "pose_error_rad"):
        if a.get(field) != b.get(field):
            raise ValueError(f"{pa} and {pb} are not the same trials: their {field!r} differ")


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--a", nargs="+", required=True, help="method A's evaluation folders or results.json files")
    ap.add_argument("--b", nargs="+", required=True, help="method B's, paired in order with --a")
    ap.add_argument("--a-key", default=None, help="the entry of A's results files (method/shape)")
    ap.add_argument("--b-key", default=None, help="the entry of B's results files (method/shape)")
    args = ap.parse_args(argv)
    if len(args.a) != len(args.b):
        raise ValueError(f"--a has {len(args.a)} results and --b {len(args.b)}: they are paired in order")
    sa: list[bool] = []
    sb: list[bool] = []
    scenes: list[tuple[str, str]] = []
    for pa, pb in zip(args.a, args.b, strict=True):
        ea, eb = _entry(pa, args.a_key), _entry(pb, args.b_key)
        _check_pair(ea, eb, pa, pb)
        sa += ea["success"]
        sb += eb["success"]
        na, nb = scene_label(ea.get("scene")), scene_label(eb.get("scene"))
        if na != nb:
            scenes.append((na, nb))
    names = (ea["method"], eb["method"])
    r = paired_comparison(sa, sb)
    lo, hi = r.ci95
    print(f"{names[0]} (A) against {names[1]} (B), {r.n} paired trials ({len(args.a)} result pair(s))")
    print(f"success: A {100 * (r.both + r.only_a) / r.n:.1f} %, B {100 * (r.both + r.only_b) / r.n:.1f} %")
    print(f"both {r.both}, only A {r.only_a}, only B {r.only_b}, neither {r.neither}")
    print(f"A - B: {100 * r.diff:+.1f} points, 95 % interval [{100 * lo:+.1f}, {100 * hi:+.1f}]; "
          f"exact McNemar p = {r.p_value:.3g}")
    scenes = list(dict.fromkeys(scenes))  # each pair of scenes once, in order
    for na, nb in scenes:
        print(f"the same trials on two scenes: A on {na}, B on {nb}")
    return {"a": names[0], "b": names[1], **r.__dict__, "scenes": scenes}


if __name__ == "__main__":
    run_recipe(main)
