"""Paper-layout tables: counts per distance, Wilson intervals, the paper's figures beside, CSV."""

from __future__ import annotations

import csv
import math

import pytest

from sidiff.paper import PAPER_TABLE_I, PAPER_TABLE_II, TABLE_I_ROWS, paper_row
from sidiff.report import distance_trend, paired_comparison, per_distance, signatures, table_i, table_ii, write_tables


def _entry(method: str, shape: str = "cuboid", clearance_mm: float = 0.1, fails_at: tuple[float, ...] = ()):
    """8 regions x {2, 3, 4, 5} mm x 3 trials; trials at the distances in ``fails_at`` [mm] fail once per
    region; successes take 2 s."""
    offsets, success, time = [], [], []
    for r in range(8):
        ang = 2 * math.pi * r / 8
        for d in (2e-3, 3e-3, 4e-3, 5e-3):
            for k in range(3):
                offsets.append([d * math.cos(ang), d * math.sin(ang)])
                ok = not (k == 0 and round(d * 1e3) in fails_at)
                success.append(ok)
                time.append(2.0 if ok else 6.0)
    return {"method": method, "shape": shape, "clearance_mm": clearance_mm, "offsets_m": offsets,
            "success": success, "time": time}


def test_paper_data_is_consistent():
    assert set(PAPER_TABLE_I) == set(TABLE_I_ROWS)
    for row, methods in PAPER_TABLE_I.items():
        for method, ref in methods.items():
            # the rate is the counts' share (the paper rounds, sometimes down)
            assert abs(100 * sum(ref.successes) / 96 - ref.rate) < 0.15, (row, method)
    assert paper_row("cuboid", 0.1, "ours").rate == 95.8
    assert paper_row("cuboid", 0.2, "ours") is None and paper_row("cuboid", 0.1, "mine") is None
    assert PAPER_TABLE_II["ours-no-mode"] == (40.6, 4.23)


def test_per_distance_counts():
    groups = per_distance(_entry("teacher-r", fails_at=(4, 5)))
    assert [(round(d * 1e3, 3), k, n) for d, k, n in groups] == [(2.0, 24, 24), (3.0, 24, 24), (4.0, 16, 24),
                                                                  (5.0, 16, 24)]


def test_table_i_layout_and_paper_rows():
    entries = [_entry("teacher-r", fails_at=(5,)), _entry("ours"),
               _entry("ours", shape="hexagonal_prism", clearance_mm=0.2, fails_at=(2,)), _entry("mine")]
    md, records = table_i(entries)
    lines = md.splitlines()
    # measured line, then the paper's figures for that method and row
    assert lines[2].startswith("| cuboid | 0.1 | teacher-r | sim | 24/24 | 24/24 | 24/24 | 16/24 | 91.7 |")
    assert lines[3].startswith("| cuboid | 0.1 | teacher-r | paper | 22/24 | 22/24 | 21/24 | 20/24 | 88.5 |")
    assert "| cuboid | 0.1 | ours | paper | 24/24 | 23/24 | 23/24 | 22/24 | 95.8 |" in md
    assert "| hexagonal_prism | 0.2 | ours | sim | 16/24 | 24/24 |" in md
    assert "| cuboid | 0.1 | mine | sim |" in md and "| mine | paper |" not in md
    sim = [r for r in records if r["source"] == "sim" and r["method"] == "teacher-r"][0]
    assert sim["successes"] == 88 and sim["trials"] == 96
    assert sim["ci95_lo"] < sim["rate"] < sim["ci95_hi"]
    assert sim["time_all"] == pytest.approx((88 * 2 + 8 * 6) / 96, abs=1e-3)
    assert sim["time_success"] == pytest.approx(2.0)


def test_table_ii_orders_the_ablations():
    entries = [_entry("ours"), _entry("ours-no-mode", fails_at=(2, 3, 4, 5)), _entry("teacher-r")]
    md, records = table_ii(entries)
    assert [r["variant"] for r in records] == ["ours-no-mode", "ours"]
    assert records[0]["paper_rate"] == 40.6 and records[0]["rate"] == pytest.approx(66.67, abs=0.01)
    assert "teacher-r" not in md


def test_write_tables(tmp_path):
    paths = write_tables([_entry("ours"), _entry("ours-no-bbs")], tmp_path)
    assert set(paths) == {"table1.md", "table1.csv", "table2.md", "table2.csv"}
    rows = list(csv.DictReader(paths["table1.csv"].open()))
    assert {r["source"] for r in rows} == {"sim", "paper"}
    assert any(r["method"] == "ours-no-bbs" and r["source"] == "sim" for r in rows)
    assert "92.7" in paths["table2.md"].read_text()


def test_empty_entry_is_named():
    e = _entry("ours")
    e.update(success=[], time=[], offsets_m=[])
    with pytest.raises(ValueError, match="'ours' on 'cuboid' has no trials"):
        table_i([e])


def test_table_i_rows_name_real_shapes_at_their_clearances():
    """Each Table I row is a shipped shape at one of its clearances; USB-A at its own (nominal) one."""
    from sidiff.paper import PAPER_TABLE_I, TABLE_I_ROWS
    from sidiff.shapes import load_shape

    assert set(TABLE_I_ROWS) == set(PAPER_TABLE_I) and len(TABLE_I_ROWS) == 9
    for shape, mm in TABLE_I_ROWS:
        assert load_shape(shape).name == shape and 0.05 <= mm <= 1.0
    assert dict(TABLE_I_ROWS)["usb_a"] == round(1e3 * min(load_shape("usb_a").clearance), 6)


def _outcomes(both, only_a, only_b, neither):
    a = [True] * both + [True] * only_a + [False] * only_b + [False] * neither
    b = [True] * both + [False] * only_a + [True] * only_b + [False] * neither
    return a, b


def test_paired_comparison_counts_differences_and_exact_mcnemar():
    r = paired_comparison(*_outcomes(50, 10, 0, 40))
    assert (r.n, r.both, r.only_a, r.only_b, r.neither) == (100, 50, 10, 0, 40)
    assert r.diff == pytest.approx(0.10)
    assert r.p_value == pytest.approx(2 * 0.5**10)  # exact two-sided binomial on 10 against 0
    assert 0.0 < r.ci95[0] < 0.10 < r.ci95[1] < 0.2
    same = paired_comparison(*_outcomes(70, 0, 0, 30))
    assert same.diff == 0.0 and same.p_value == 1.0 and same.ci95[0] < 0.0 < same.ci95[1]
    flip = paired_comparison(*_outcomes(50, 0, 10, 40))  # swapping A and B mirrors the interval
    assert flip.diff == pytest.approx(-r.diff)
    assert flip.ci95[0] == pytest.approx(-r.ci95[1]) and flip.ci95[1] == pytest.approx(-r.ci95[0])


def test_pairing_narrows_the_interval_when_outcomes_agree():
    # the same margins (60 % against 50 %), outcomes strongly correlated or not at all
    corr = paired_comparison(*_outcomes(50, 10, 0, 40))
    indep = paired_comparison(*_outcomes(30, 30, 20, 20))
    assert corr.diff == pytest.approx(indep.diff)
    assert corr.ci95[1] - corr.ci95[0] < indep.ci95[1] - indep.ci95[0]
    assert corr.ci95[0] > 0.0 > indep.ci95[0]  # only the paired agreement separates them


def test_paired_comparison_needs_equal_nonempty_lists():
    with pytest.raises(ValueError, match="3 and 2"):
        paired_comparison([True, False, True], [True, False])
    with pytest.raises(ValueError, match="0 and 0"):
        paired_comparison([], [])


def test_distance_trend_matches_the_cochran_armitage_statistic():
    # the paper's Teacher-R failures, 2 / 2 / 3 / 4 of 24 at 2-5 mm: no clear trend
    z, p = distance_trend([2, 2, 3, 4], [24] * 4, [2, 3, 4, 5])
    assert z == pytest.approx(1.0031, abs=1e-3) and p == pytest.approx(0.3158, abs=1e-3)
    z, p = distance_trend([2, 9, 17, 29], [72] * 4, [2, 3, 4, 5])  # failures that grow with the distance
    assert z > 5.0 and p < 1e-6
    assert distance_trend([0, 0, 0], [5, 5, 5], [1, 2, 3]) == (0.0, 1.0)  # nothing failed: nothing to test
    down = distance_trend([6, 4, 2, 0], [10] * 4, [2, 3, 4, 5])
    assert down[0] < 0.0 and down == pytest.approx(distance_trend([6, 4, 2, 0], [10] * 4, [20, 30, 40, 50]))
    with pytest.raises(ValueError, match="equal"):
        distance_trend([1, 2], [3], [1, 2])
    with pytest.raises(ValueError, match=r"failures \[5\]"):
        distance_trend([5], [3], [1])


def test_signatures_split_failures_by_distance_direction_and_press():
    e = _entry("teacher-r", fails_at=(5,))  # region 1 (+x_B) also loses all of its 2 mm trials
    for i, ((x, y), _) in enumerate(zip(e["offsets_m"], e["success"], strict=True)):
        if x > 0 and abs(y) < 1e-9 and math.hypot(x, y) < 2.5e-3:
            e["success"][i] = False
    sig = signatures(e)
    assert [(round(d * 1e3), f, n) for d, f, n in sig.distance] == [(2, 3, 24), (3, 0, 24), (4, 0, 24), (5, 8, 24)]
    # 2 regions x 12 trials on each axis, 4 diagonal regions; region 1's 3 + 1 failures, region 5's 1
    assert sig.direction == {"x": (19, 24), "y": (22, 24), "diagonal": (44, 48)}
    assert 0.0 < sig.direction_p <= 1.0 and sig.press is None  # no draws recorded
    from scipy.stats import fisher_exact

    assert sig.direction_p == pytest.approx(fisher_exact([[19, 5], [22, 2]])[1])
    e["teacher_params"] = {"c": [-5.0 - 5.0 * (i % 3) / 3.0 - 0.1 for i in range(96)]}  # one draw per third
    thirds = signatures(e).press
    assert [n for _, n in thirds] == [32, 32, 32] and sum(k for k, _ in thirds) == sum(e["success"])
    e["teacher_params"] = {"c": [-7.0] * 96}  # Teacher-D: one fixed press, nothing to split
    assert signatures(e).press is None
