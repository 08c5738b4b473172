"""The paper's reported real-robot figures (SI-Diff, RA-L 2026, Tables I and II), as reference data.

These are facts quoted for side-by-side comparison in reports (:mod:`sidiff.report`); nothing in the
simulator or the training is tuned on them except where docs/results.md says so (the teachers' calibration).

A Table I row is keyed ``(shape, clearance_mm)``; every method's entry is a :class:`PaperRow`: successes per
initial misalignment of 2 / 3 / 4 / 5 mm (of 24 each, 8 regions x 3 trials), the overall success rate [%],
the average time over all trials (failures at the 6 s cut-off) and over successes [s].
"""

from __future__ import annotations

from dataclasses import dataclass

__all__ = ["PAPER_TABLE_I", "PAPER_TABLE_II", "TABLE_I_ROWS", "PaperRow", "paper_row"]


@dataclass(frozen=True)
class PaperRow:
    """One method on one Table I row: ``successes`` per distance (2, 3, 4, 5 mm) of ``per_distance`` trials,
    ``rate`` [%], ``time_all`` and ``time_success`` [s]."""

    successes: tuple[int, int, int, int]
    rate: float
    time_all: float
    time_success: float
    per_distance: int = 24


def _r(s: tuple[int, int, int, int], rate: float, t_all: float, t_suc: float) -> PaperRow:
    return PaperRow(s, rate, t_all, t_suc)


#: The nine rows of Table I in the paper's order: (shape name, clearance [mm]). The paper gives no clearance
#: for the standard USB-A connector (it calls it "a large-clearance task"): its row is keyed by the
#: clearance of ``envs/shapes/usb_a.toml`` (USB 2.0 nominal dimensions, 0.5 mm across the narrower width).
TABLE_I_ROWS: tuple[tuple[str, float], ...] = (
    ("cuboid", 0.1), ("hexagonal_prism", 0.1), ("hexagonal_prism", 0.2), ("pentagonal_prism", 0.1),
    ("pentagonal_prism", 0.2), ("triangular_prism", 0.1), ("triangular_prism", 0.2), ("cylinder", 0.1),
    ("usb_a", 0.5),
)

#: Table I: method -> PaperRow per row. Method names follow the policy registry (``ours`` = SI-Diff,
#: ``tacdiffusion`` = the single-stage insertion-only policy, ``forge`` = the RL baseline).
PAPER_TABLE_I: dict[tuple[str, float], dict[str, PaperRow]] = {
    ("cuboid", 0.1): {
        "tacdiffusion": _r((15, 7, 5, 1), 29.1, 4.53, 0.96),
        "teacher-d": _r((21, 20, 20, 20), 84.3, 3.17, 2.65),
        "teacher-r": _r((22, 22, 21, 20), 88.5, 3.15, 2.79),
        "forge": _r((23, 23, 23, 19), 91.7, 2.82, 2.53),
        "ours": _r((24, 23, 23, 22), 95.8, 2.55, 2.40),
    },
    ("hexagonal_prism", 0.1): {
        "tacdiffusion": _r((15, 7, 3, 0), 26.0, 4.55, 0.92),
        "teacher-d": _r((20, 20, 19, 17), 79.2, 3.19, 2.45),
        "teacher-r": _r((20, 20, 20, 18), 81.3, 3.20, 2.55),
        "forge": _r((20, 18, 13, 11), 64.6, 3.75, 2.51),
        "ours": _r((24, 23, 21, 22), 93.7, 2.65, 2.43),
    },
    ("hexagonal_prism", 0.2): {
        "tacdiffusion": _r((16, 8, 3, 0), 28.1, 4.51, 0.85),
        "teacher-d": _r((21, 21, 20, 18), 83.3, 2.93, 2.31),
        "teacher-r": _r((21, 21, 21, 19), 85.4, 2.93, 2.40),
        "forge": _r((22, 22, 15, 13), 75.0, 3.47, 2.63),
        "ours": _r((24, 24, 22, 22), 95.8, 2.51, 2.36),
    },
    ("pentagonal_prism", 0.1): {
        "tacdiffusion": _r((16, 7, 2, 1), 27.1, 4.62, 0.91),
        "teacher-d": _r((20, 20, 19, 19), 81.3, 3.06, 2.38),
        "teacher-r": _r((21, 21, 19, 19), 83.3, 2.13, 2.55),
        "forge": _r((18, 10, 9, 6), 44.8, 4.45, 2.55),
        "ours": _r((24, 22, 22, 22), 93.7, 2.39, 2.15),
    },
    ("pentagonal_prism", 0.2): {
        "tacdiffusion": _r((17, 8, 2, 1), 29.1, 4.49, 0.83),
        "teacher-d": _r((21, 21, 20, 20), 85.4, 2.77, 2.27),
        "teacher-r": _r((22, 22, 20, 20), 87.5, 2.86, 2.41),
        "forge": _r((20, 12, 12, 10), 56.3, 4.08, 2.59),
        "ours": _r((24, 23, 22, 22), 94.8, 2.21, 2.00),
    },
    ("triangular_prism", 0.1): {
        "tacdiffusion": _r((15, 6, 3, 0), 25.0, 4.76, 1.02),
        "teacher-d": _r((20, 20, 18, 18), 79.2, 3.29, 2.42),
        "teacher-r": _r((21, 20, 19, 18), 81.3, 3.22, 2.58),
        "forge": _r((13, 11, 9, 7), 41.7, 4.62, 2.71),
        "ours": _r((23, 23, 21, 20), 90.6, 2.56, 2.20),
    },
    ("triangular_prism", 0.2): {
        "tacdiffusion": _r((17, 7, 3, 0), 28.1, 4.57, 0.93),
        "teacher-d": _r((21, 21, 19, 19), 83.3, 2.91, 2.30),
        "teacher-r": _r((22, 21, 20, 19), 85.4, 2.96, 2.44),
        "forge": _r((13, 11, 12, 8), 45.8, 4.48, 2.69),
        "ours": _r((23, 22, 21, 21), 90.6, 2.43, 2.06),
    },
    ("cylinder", 0.1): {
        "tacdiffusion": _r((16, 6, 4, 2), 29.2, 4.48, 0.80),
        "teacher-d": _r((22, 20, 20, 19), 84.4, 2.59, 1.95),
        "teacher-r": _r((22, 21, 21, 21), 88.5, 2.58, 2.13),
        "forge": _r((22, 23, 20, 20), 88.5, 2.55, 2.10),
        "ours": _r((24, 24, 23, 23), 97.9, 1.85, 1.76),
    },
    ("usb_a", 0.5): {
        "tacdiffusion": _r((17, 9, 5, 2), 34.3, 4.38, 1.30),
        "teacher-d": _r((21, 20, 19, 19), 82.3, 3.40, 2.84),
        "teacher-r": _r((22, 20, 20, 18), 83.3, 3.39, 2.94),
        "forge": _r((22, 21, 21, 20), 87.5, 3.17, 2.77),
        "ours": _r((22, 22, 22, 21), 90.6, 2.94, 2.74),
    },
}

#: Table II (cuboid): ablation -> (overall success [%], average time over all trials [s]). ``ours`` is the
#: full method; the others remove one component each.
PAPER_TABLE_II: dict[str, tuple[float, float]] = {
    "ours-teacher-d-data": (82.3, 3.22),
    "ours-no-mode": (40.6, 4.23),
    "ours-no-bbs": (92.7, 2.61),
    "ours": (95.8, 2.55),
}


def paper_row(shape: str, clearance_mm: float, method: str) -> PaperRow | None:
    """The paper's figures for ``method`` on the Table I row ``(shape, clearance_mm)``, or None where the
    paper has none (other shapes, clearances or methods)."""
    for (s, c), methods in PAPER_TABLE_I.items():
        if s == shape and abs(c - clearance_mm) < 1e-6:
            return methods.get(method)
    return None
