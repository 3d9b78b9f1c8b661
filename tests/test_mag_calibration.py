"""Magnetometer hard/soft-iron calibration (fgtrack.mag_calibration, ``fgtrack calibrate magnetometers``)."""

from __future__ import annotations

import numpy as np
import pytest

from fgtrack.simulation.exports import HMC_UT_PER_COUNT, board_log, xsens_export
from fgtrack.cli import main
from fgtrack.errors import InputError
from fgtrack.mag_calibration import calibrate_recording, fit_magnetometer, read_calibration, write_calibration
from fgtrack.recording import read_recording, write_recording
from fgtrack.rotations import quat_to_rot
from fgtrack.simulation.calibration_motion import CalibrationTrialOptions, simulate_calibration_trial
from test_csv_import import setup_toml


@pytest.fixture(scope="module")
def trial():
    """60 s of rotations: 5 % scale, 3 deg misalignment, 10 uT offsets, 0.2 uT noise (the defaults)."""
    return simulate_calibration_trial(CalibrationTrialOptions(duration=60.0, seed=2))


@pytest.fixture(scope="module")
def calibration(trial):
    return calibrate_recording(trial)


def test_calibration_recovers_map_and_offset(trial, calibration):
    S, off = trial.reference.extra["soft_iron"], trial.reference.extra["hard_iron"]
    R_bl = quat_to_rot(trial.reference.setup.mag_orientation)
    for l, f in enumerate(calibration.magnetometers):
        # The ellipsoid leaves a rotation open: C S must be a rotation...
        sv = np.linalg.svd(f.map @ S[l], compute_uv=False)
        assert np.max(np.abs(sv - 1)) <= 0.003, sv
        # ... which the gyroscope resolves: the whole map from the board frame to calibrated readings.
        full = quat_to_rot(f.orientation) @ f.map @ S[l] @ R_bl[l].T
        assert np.max(np.abs(full - np.eye(3))) <= 0.003, full
        assert np.max(np.abs(f.offset - off[l])) <= 0.2
        assert f.rms_after < 0.3 < f.rms_before and f.coverage > 0.8
        # The reported uncertainty covers the error.
        D = np.linalg.inv(full) - np.eye(3)
        assert np.all(np.abs(D) <= 3 * f.map_sigma), (D, f.map_sigma)


def test_cli_writes_calibration_report_and_figure(tmp_path, trial, calibration, capsys):
    rec_path = tmp_path / "cal.h5"
    write_recording(rec_path, trial)
    out, fig = tmp_path / "cal.toml", tmp_path / "cal.png"
    assert main(["calibrate", "magnetometers", str(rec_path), "-o", str(out), "--figure", str(fig)]) == 0
    text = capsys.readouterr().out
    assert "uT before" in text and "coverage" in text and fig.stat().st_size > 10_000
    back = read_calibration(out)
    for a, b in zip(back.magnetometers, calibration.magnetometers):
        np.testing.assert_allclose(a.map, b.map, rtol=1e-12)
        np.testing.assert_allclose(a.offset, b.offset, rtol=1e-12)
        np.testing.assert_allclose(a.map_sigma, b.map_sigma, rtol=1e-12)


def test_import_applies_calibration_and_writes_mag_map(tmp_path, trial, calibration):
    """Raw board counts + calibration file named by the setup -> calibrated /mag, /setup/sigma/mag_map, q_bl."""
    write_calibration(tmp_path / "cal.toml", calibration)
    (tmp_path / "setup.toml").write_text(setup_toml(trial, extra='calibration = "cal.toml"').replace(
        "orientation = [1.0, 0.0, 0.0, 0.0]\n", ""))
    xsens_export(tmp_path / "trunk.txt", trial.time, trial.base_acc, trial.base_gyr, start_fine=0, gyr_unit="rad/s")
    xsens_export(tmp_path / "hand.txt", trial.time, trial.target_acc, trial.target_gyr, start_fine=0,
                 gyr_unit="rad/s")
    board_log(tmp_path / "board.csv", trial.time, trial.mag, quantize=False)
    imu = ('comment = "//"\ntime = { column = "SampleTimeFine", scale = 1e-4 }\n'
           'acc = { columns = ["Acc_X", "Acc_Y", "Acc_Z"], unit = "m/s^2" }\n'
           'gyr = { columns = ["Gyr_X", "Gyr_Y", "Gyr_Z"], unit = "rad/s" }\n')
    mags = ",\n".join(f'  {{ columns = ["x{l}", "y{l}", "z{l}"], unit = "counts", uT_per_count = {HMC_UT_PER_COUNT} }}'
                      for l in range(trial.setup.n_mag))
    (tmp_path / "import.toml").write_text(
        f'setup = "setup.toml"\n[base]\nfiles = "trunk.txt"\n{imu}[target]\nfiles = "hand.txt"\n{imu}'
        f'[[magnetometers]]\nfiles = "board.csv"\ntime = {{ column = "micros", unit = "us" }}\nmag = [\n{mags}\n]\n')
    assert main(["import", "csv", str(tmp_path / "import.toml"), "-o", str(tmp_path / "rec.h5")]) == 0
    rec = read_recording(tmp_path / "rec.h5")
    np.testing.assert_allclose(rec.setup.sigma["mag_map"], calibration.map_sigma)
    np.testing.assert_allclose(rec.setup.mag_orientation, [f.orientation for f in calibration.magnetometers])
    norm = np.linalg.norm(rec.mag, axis=-1)
    assert np.nanmax(np.abs(norm - trial.setup.earth_field_uT)) < 1.5  # 0.2 uT noise, 6 sigma over 24000 samples
    # In frame b the calibrated magnetometers agree: the same earth field.
    B_b = np.einsum("lij,nlj->nli", quat_to_rot(rec.setup.mag_orientation), rec.mag)
    assert np.nanmax(np.abs(B_b - B_b[:, :1])) < 1.5


def test_too_few_orientations_refused():
    rng = np.random.default_rng(0)
    angle = rng.uniform(0, 2 * np.pi, 2000)  # turned about one axis only: a circle, no ellipsoid
    raw = 49.0 * np.column_stack([np.cos(angle), np.sin(angle), np.zeros_like(angle)]) + rng.normal(0, 0.2, (2000, 3))
    with pytest.raises(InputError, match="magnetometer calibration"):
        fit_magnetometer(raw, 49.0)


@pytest.mark.parametrize("edit, message", [
    (lambda s: s.replace("map = [[", "map = [[-", 1), r"magnetometer\[0\].map: not an invertible map"),
    (lambda s: s.replace("map_sigma = [[", "map_sigma = [[-", 1), r"magnetometer\[0\].map_sigma: expected positive"),
    (lambda s: s.replace("offset = [", "offset = [1.0, ", 1), r"magnetometer\[0\].offset: shape \(4,\)"),
    (lambda s: s.replace("earth_field_uT", "earth_field", 1), r"earth_field_uT: missing"),
])
def test_malformed_calibration_file(tmp_path, calibration, edit, message):
    path = tmp_path / "cal.toml"
    write_calibration(path, calibration)
    path.write_text(edit(path.read_text()))
    with pytest.raises(InputError, match=message):
        read_calibration(path)
