"""sidiff.signals: amplitude spectra and band shares on known signals; the insertion recorder and the
probe's spectra comparison on a few short CPU trials."""

import importlib.util
import json
import math
import sys
from pathlib import Path

import pytest
import torch

from sidiff.signals import CHANNELS, REAL_INSERTION, amplitude_spectrum, band_share, mean_spectrum


def test_a_sine_reads_its_amplitude_at_its_frequency():
    dt, t = 0.01, torch.arange(500, dtype=torch.float64) * 0.01       # 5 s at 100 Hz: 1.2 Hz on a bin
    x = 3.0 + 2.0 * torch.sin(2 * math.pi * 1.2 * t) + 0.1 * torch.sin(2 * math.pi * 20.0 * t)
    f, a = amplitude_spectrum(x, dt)
    assert f.shape == a.shape == (251,) and f[-1] == pytest.approx(50.0)
    assert float(f[a.argmax()]) == pytest.approx(1.2)
    assert float(a.max()) == pytest.approx(2.0, rel=1e-3)                # the mean (3.0) is removed
    assert float(a[(f - 20.0).abs().argmin()]) == pytest.approx(0.1, rel=1e-2)
    share = band_share(f, a, REAL_INSERTION["ff_band_hz"])
    assert 0.95 < share < 1.0 and band_share(f, a, (10.0, 30.0)) < 0.01
    assert band_share(f, torch.zeros_like(a), (0.6, 2.5)) == 0.0


def test_mean_spectrum_pads_series_of_other_lengths_to_one_grid():
    dt = 0.01
    series = [torch.sin(2 * math.pi * 2.0 * torch.arange(n, dtype=torch.float64) * dt) for n in (200, 300, 400)]
    f, a = mean_spectrum(series, dt, nfft=512)
    assert f.shape == a.shape == (257,) and abs(float(f[a.argmax()]) - 2.0) < 0.2


@pytest.mark.parametrize("x, dt, match", [(torch.tensor([0.0, float("nan"), 1.0, 2.0, 3.0]), 0.01, "non-finite"),
                                          (torch.zeros(3), 0.01, "at least 4"),
                                          (torch.zeros(8), 0.0, "dt must be"),
                                          (torch.zeros(8), float("nan"), "dt must be")])
def test_bad_signals_are_named(x, dt, match):
    with pytest.raises(ValueError, match=match):
        amplitude_spectrum(x, dt)


def test_bad_band_and_short_nfft_are_named():
    with pytest.raises(ValueError, match="band"):
        band_share(torch.arange(4.0), torch.ones(4), (2.5, 0.6))
    with pytest.raises(ValueError, match="nfft 4"):
        amplitude_spectrum(torch.zeros(8), 0.01, nfft=4)
    with pytest.raises(ValueError, match="no series"):
        mean_spectrum([], 0.01, 8)


def _probe_insertion():
    """recipes/probe_insertion.py as a module (registered in sys.modules: its dataclasses look it up)."""
    path = Path(__file__).resolve().parents[1] / "recipes" / "probe_insertion.py"
    spec = importlib.util.spec_from_file_location("recipe_probe_insertion", path)
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod
    spec.loader.exec_module(mod)
    return mod


@pytest.mark.slow
def test_probe_spectra_compares_the_wiggle_with_the_real_episodes(tmp_path):
    """recipes/probe_insertion.py spectra: the wiggle teacher's insertions from aligned starts, one row per
    signal with the real reference beside it, a figure and the JSON."""
    mod = _probe_insertion()
    out = mod.main(["spectra", "--methods", "insertion-teacher", "--distances", "0", "--max-time", "1.2",
                    "--out", str(tmp_path)])
    rows = {r["signal"]: r for r in out["spectra"]}
    assert set(rows) == set(CHANNELS)
    assert json.loads((tmp_path / "probe_insertion.json").read_text())["spectra"] == out["spectra"]
    assert (tmp_path / "spectra_insertion-teacher.png").stat().st_size > 10_000
    # the teacher's F_ff: the real expert's amplitudes (1.5 / 2.4 N) at 1.2 Hz, in the 0.6-2.5 Hz band
    assert rows["F_ff,x"]["p99_abs"] == pytest.approx(1.5, abs=0.05)
    assert rows["F_ff,y"]["p99_abs"] == pytest.approx(2.4, abs=0.05)
    if rows["F_ff,x"]["peak_hz"] is not None:   # only trials >= 0.8 s long give spectra
        assert 0.6 <= rows["F_ff,x"]["peak_hz"] <= 2.5 and rows["F_ff,x"]["band_share_0.6-2.5Hz"] > 0.5
    # the push: F_ff,z -8 N, the commanded f_in,z at or beyond it (impedance z adds K_z's pull)
    assert rows["F_ff,z"]["p50"] == pytest.approx(-8.0, abs=1e-3) and rows["f_in,z"]["p99"] < -5.0
    assert rows["f_ext,z"]["p50"] > 0.0        # pressing reads positive


@pytest.mark.slow
def test_probe_yaw_counts_successes_by_the_holes_yaw_for_each_torque(tmp_path):
    """recipes/probe_insertion.py yaw: one row per wiggle amplitude over the same aligned trials, the
    successes split into four |yaw| bins that hold every trial; a hole that does not turn is refused."""
    mod = _probe_insertion()
    out = mod.main(["yaw", "--hole-yaw", "0.6", "--yaw-torques", "0", "5", "--trials", "3", "--max-time", "0.4",
                    "--out", str(tmp_path)])
    rows = out["yaw"]
    assert [r["yaw_torque_Nm"] for r in rows] == [0.0, 5.0]
    bins = [k for k in rows[0] if k.startswith("yaw ")]
    assert bins == ["yaw 0.00-0.15 deg", "yaw 0.15-0.30 deg", "yaw 0.30-0.45 deg", "yaw 0.45-0.60 deg"]
    for r in rows:
        won = sum(int(r[b].split("/")[0]) for b in bins)
        assert sum(int(r[b].split("/")[1]) for b in bins) == 3 and f"{won}/3" == r["successes"]
    assert [r[b].split("/")[1] for b in bins] == [rows[1][b].split("/")[1] for b in bins]  # the same trials
    assert json.loads((tmp_path / "probe_insertion.json").read_text())["yaw"] == rows
    with pytest.raises(ValueError, match="hole-yaw"):
        mod.main(["yaw", "--hole-yaw", "0", "--trials", "1", "--out", str(tmp_path)])


@pytest.mark.slow
def test_probe_reach_shows_the_joint_frictions_radial_stiffening(tmp_path):
    """recipes/probe_insertion.py reach: a 6 N lateral push on the pressed peg moves the hand sideways (y_B)
    more than three times as far as radially (x_B) with the arm joints' friction, and about equally far in
    every direction without it."""
    mod = _probe_insertion()
    (row,) = mod.main(["reach", "--lateral-forces", "6", "--out", str(tmp_path / "f")])["reach"]
    radial = max(row["travel +x_B [mm]"], row["travel -x_B [mm]"])
    sideways = min(row["travel +y_B [mm]"], row["travel -y_B [mm]"])
    assert radial > 0.5 and sideways > 3 * radial
    (free,) = mod.main(["reach", "--lateral-forces", "6", "--no-joint-friction", "--out", str(tmp_path / "n")])["reach"]
    travels = [free[f"travel {k} [mm]"] for k in mod.REACH_DIRECTIONS]
    assert min(travels) > 0.8 * max(travels) and min(travels) > sideways
    assert json.loads((tmp_path / "n" / "probe_insertion.json").read_text())["reach"] == [free]
