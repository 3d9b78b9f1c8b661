"""``fgtrack info`` and the statistics behind it (fgtrack.summary)."""

from __future__ import annotations

import json

import h5py
import numpy as np
import pytest

from fgtrack.cli import main
from fgtrack.recording import write_recording
from fgtrack.summary import longest_run, magnet_distances, summarize
from fgtrack.types import Reference, Setup
from test_recording import MALFORMED, N, synthetic_recording


def crafted_recording():
    """A recording whose statistics are known by construction.

    Dropouts: base IMU rows 10-14, target IMU row 3, magnetometer 2 rows 50-59.
    Readings along x with norms: magnetometer 0 is 1 then 2 (0 dB, 6 dB), 1 is 1.5
    (3.5 dB), 2 is 1.05 (0.42 dB), 3 is 1.07 (0.59 dB). The magnet moves from
    (0.5, 0, 0) to (0.7, 0, 0) in the base frame.
    """
    rec = synthetic_recording()
    rec.base_acc[10:15] = np.nan
    rec.base_gyr[10:15] = np.nan
    rec.target_acc[3] = np.nan
    rec.target_gyr[3] = np.nan
    norms = np.empty((N, 4))
    norms[:, 0] = np.where(np.arange(N) < N // 2, 1.0, 2.0)
    norms[:, 1:] = [1.5, 1.05, 1.07]
    rec.mag = np.zeros((N, 4, 3))
    rec.mag[..., 0] = norms
    rec.mag[50:60, 2] = np.nan
    rec.setup.magnet_position = np.array([0.0, 0.0, 0.02])
    ref = rec.reference
    ref.q_bt = np.tile([1.0, 0.0, 0.0, 0.0], (N, 1))
    ref.p_tb = np.column_stack([np.linspace(0.5, 0.7, N), np.zeros(N), np.full(N, -0.02)])
    return rec


# --------------------------------------------------------------------------- summary


def test_longest_run():
    assert longest_run(np.array([0, 1, 1, 0, 1, 1, 1], dtype=bool)) == 3
    assert longest_run(np.zeros(5, dtype=bool)) == 0
    assert longest_run(np.ones(4, dtype=bool)) == 4


def test_dropouts():
    d = summarize(crafted_recording())["dropouts"]
    assert (d["base"]["count"], d["base"]["longest_gap_samples"]) == (5, 5)
    assert d["base"]["percent"] == pytest.approx(2.5)
    assert d["base"]["longest_gap_s"] == pytest.approx(0.05)
    assert (d["target"]["count"], d["target"]["longest_gap_s"]) == (1, pytest.approx(0.01))
    assert [m["count"] for m in d["mag"]] == [0, 0, 10, 0]
    assert d["mag"][2]["percent"] == pytest.approx(5.0)
    assert d["mag"][2]["longest_gap_s"] == pytest.approx(0.1)


def test_timing():
    s = summarize(crafted_recording())
    assert (s["n_samples"], s["n_mag"], s["time_gaps"]) == (N, 4, 0)
    assert s["duration_s"] == pytest.approx(1.99)
    assert s["sample_rate_hz"] == pytest.approx(100.0)


@pytest.mark.parametrize("unit", ["normalized", "uT"])
def test_snr_fraction_above_half_a_decibel(unit):
    rec = crafted_recording()
    if unit == "uT":
        rec.mag *= rec.setup.earth_field_uT
        rec.setup.mag_unit = "uT"
    snr = summarize(rec)["snr"]
    assert snr["threshold_db"] == 0.5
    assert snr["fraction_above"] == [0.5, 1.0, 0.0, 1.0]
    assert snr["fraction_above_any"] == 1.0
    assert snr["median_db"][1] == pytest.approx(20 * np.log10(1.5))


def test_saturation():
    rec = crafted_recording()
    assert summarize(rec)["saturation"] is None
    rec.setup.mag_range = 1.9
    assert summarize(rec)["saturation"] == {"mag_range": 1.9, "count": [100, 0, 0, 0], "total": 100}


def test_magnet_distances():
    ref = summarize(crafted_recording())["reference"]["distance_m"]
    assert ref["mag"][0] == pytest.approx({"min": 0.5, "median": 0.6, "max": 0.7})
    assert ref["mag"][2]["min"] == pytest.approx(np.hypot(0.5, 0.1))
    assert ref["nearest"] == pytest.approx({"min": 0.4, "median": 0.5, "max": 0.6})


def test_magnet_distances_use_the_true_setup_and_the_rotation():
    rec = crafted_recording()
    ref = rec.reference
    np.testing.assert_allclose(magnet_distances(ref, rec.setup)[0], [0.5, 0.4, np.hypot(0.5, 0.1), np.hypot(0.4, 0.1)])
    ref.setup = Setup(rec.setup.mag_position, [0.0, 0.0, 0.12], rec.setup.magnet_moment, 50.0)
    assert magnet_distances(ref, rec.setup)[0, 0] == pytest.approx(np.hypot(0.5, 0.1))
    # 90 deg about x maps the magnet offset (0, 0, 0.12) onto (0, -0.12, 0); p_tb is (0.5, 0, -0.02).
    ref.q_bt = np.tile([np.sqrt(0.5), np.sqrt(0.5), 0.0, 0.0], (N, 1))
    assert magnet_distances(ref, rec.setup)[0, 0] == pytest.approx(np.sqrt(0.5**2 + 0.12**2 + 0.02**2))


def test_summary_without_reference():
    rec = crafted_recording()
    rec.reference = None
    s = summarize(rec)
    assert s["reference"] is None
    assert s["snr"]["fraction_above"][0] == 0.5


# --------------------------------------------------------------------------- CLI


@pytest.fixture
def crafted_file(tmp_path):
    path = tmp_path / "trial.h5"
    rec = crafted_recording()
    rec.setup.mag_range = 1.9
    write_recording(path, rec)
    return path


def test_info_prints_the_summary(crafted_file, capsys):
    assert main(["info", str(crafted_file)]) == 0
    out, err = capsys.readouterr()
    assert err == ""
    assert f"{crafted_file}: valid fgtrack recording" in out
    assert "N = 200 over 1.990 s, 100.00 Hz" in out
    assert "L = 4, unit normalized, earth field 50 uT" in out
    assert "  base IMU              5   2.50%      0.050 s" in out
    assert "  magnetometer 2       10   5.00%      0.100 s" in out
    assert "100 samples reach mag_range 1.9 (per magnetometer: 100, 0, 0, 0)" in out
    assert "  magnetometer 0    50.0%" in out
    assert "  nearest                              0.400    0.500    0.600" in out
    assert "condition=nominal, seed=7" in out


def test_info_json(crafted_file, capsys):
    assert main(["info", str(crafted_file), "--json"]) == 0
    s = json.loads(capsys.readouterr().out)
    assert s["n_samples"] == N
    assert s["dropouts"]["target"]["count"] == 1
    assert s["snr"]["fraction_above"] == [0.5, 1.0, 0.0, 1.0]
    assert s["reference"]["distance_m"]["nearest"]["min"] == pytest.approx(0.4)
    assert s["attrs"] == {"condition": "nominal", "seed": 7}


def test_info_without_reference(tmp_path, capsys):
    write_recording(tmp_path / "r.h5", synthetic_recording(with_reference=False))
    assert main(["info", str(tmp_path / "r.h5")]) == 0
    out = capsys.readouterr().out
    assert "reference        none" in out and "distance" not in out


def _assert_one_line_error(capsys, expected: str):
    out, err = capsys.readouterr()
    assert out == ""
    assert err.count("\n") == 1 and "Traceback" not in err, err
    assert err.startswith(f"fgtrack info: error: {expected}"), err


@pytest.mark.parametrize("case", list(MALFORMED))
def test_info_rejects_malformed_files(tmp_path, capsys, case):
    path = tmp_path / "trial.h5"
    write_recording(path, synthetic_recording())
    mutate, expected = MALFORMED[case]
    with h5py.File(path, "r+") as f:
        mutate(f)
    assert main(["info", str(path)]) == 2
    _assert_one_line_error(capsys, expected)


def test_info_rejects_a_non_hdf5_file(tmp_path, capsys):
    path = tmp_path / "trial.h5"
    path.write_bytes(b"\x00" * 100)
    assert main(["info", str(path)]) == 2
    _assert_one_line_error(capsys, f"{path}: not an HDF5 file")


def test_info_rejects_a_truncated_file(tmp_path, capsys):
    path = tmp_path / "trial.h5"
    write_recording(path, synthetic_recording())
    path.write_bytes(path.read_bytes()[:5000])
    assert main(["info", str(path)]) == 2
    _assert_one_line_error(capsys, f"{path}: truncated or corrupt HDF5 file")


def test_info_rejects_a_missing_file(tmp_path, capsys):
    assert main(["info", str(tmp_path / "none.h5")]) == 2
    _assert_one_line_error(capsys, f"{tmp_path / 'none.h5'}: no such file")


def test_info_needs_a_recording(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["info"])
    assert exc.value.code == 2
    assert "RECORDING" in capsys.readouterr().err


def test_reference_object_is_unchanged_by_summary():
    rec = crafted_recording()
    p_tb = rec.reference.p_tb.copy()
    summarize(rec)
    assert isinstance(rec.reference, Reference)
    np.testing.assert_array_equal(rec.reference.p_tb, p_tb)


def test_reference_dropouts_are_left_out_of_the_summary(tmp_path, capsys):
    # An optical reference loses markers: NaN rows are valid and must not turn the statistics into NaN.
    rec = crafted_recording()
    rec.reference.p_tb[[3, 7]] = np.nan
    ref = summarize(rec)["reference"]
    assert ref["missing_samples"] == 2
    assert all(np.isfinite(v) for d in ref["distance_m"]["mag"] + [ref["distance_m"]["nearest"]] for v in d.values())
    write_recording(tmp_path / "r.h5", rec)
    assert main(["info", "--json", str(tmp_path / "r.h5")]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["reference"]["missing_samples"] == 2
    assert main(["info", str(tmp_path / "r.h5")]) == 0
    assert "nan" not in capsys.readouterr().out
