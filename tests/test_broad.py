"""Importing BROAD trials (fgtrack.broad, ``fgtrack import broad``)."""

from __future__ import annotations


import h5py
import numpy as np
import pytest
import scipy.io

from conftest import broad_dir
from fgtrack.broad import BROAD_RATE_HZ, Q_G_ENU, read_broad
from fgtrack.cli import main
from fgtrack.errors import InputError
from fgtrack.recording import read_recording, write_recording
from fgtrack.rotations import quat_conj, quat_mul, quat_to_rot
from fgtrack.simulation import SimulationOptions, simulate_trunk_only


DATA = broad_dir()
TRIAL = None if DATA is None else DATA / "02_undisturbed_slow_rotation_B.hdf5"
needs_data = pytest.mark.skipif(TRIAL is None or not TRIAL.exists(),
                                reason="the shared BROAD trials (../shared/data/broad or $FGTRACK_BROAD_DIR) are absent")


# --------------------------------------------------------------------------- synthetic trials


def simulated_trial(seconds: float = 6.0) -> tuple[dict, dict, np.ndarray]:
    """A BROAD-style trial made from the trunk-only simulator: fields, attributes and the true q_gb."""
    rec = simulate_trunk_only(SimulationOptions(condition=2, seed=5, duration=seconds, rate=BROAD_RATE_HZ,
                                                n_mag=1, mag_unit="uT"))
    q_gb = rec.reference.q_gb
    fields = {
        "imu_gyr": np.nan_to_num(rec.base_gyr), "imu_acc": np.nan_to_num(rec.base_acc),
        "imu_mag": np.nan_to_num(rec.mag[:, 0]),
        "opt_quat": quat_mul(quat_conj(Q_G_ENU), q_gb),           # sensor -> ENU
        "opt_pos": np.zeros((rec.n, 3)),
        "movement": np.arange(rec.n) > rec.n // 4,
    }
    fields["opt_quat"][5:9] = np.nan
    attrs = {"sampling_rate": 285.7142857142857,
             "info": "Berlin Robust Orientation Estimation Assessment Dataset (BROAD)\n\nTrial: 99_simulated\ntest"}
    return fields, attrs, q_gb


def write_hdf5(path, fields, attrs):
    with h5py.File(path, "w") as f:
        for name, value in fields.items():
            f[name] = value
        for name, value in attrs.items():
            f.attrs[name] = value


def write_mat(path, fields, attrs):
    scipy.io.savemat(path, {**fields, **attrs})


def write_mat73(path, fields, attrs):
    """A MATLAB v7.3 file as MATLAB writes it: HDF5 behind a 512-byte header, arrays column-major."""
    with h5py.File(path, "w", userblock_size=512) as f:
        for name, value in {**fields, **attrs}.items():
            if isinstance(value, str):
                ds = f.create_dataset(name, data=np.array([[ord(c)] for c in value], dtype=np.uint16))
                ds.attrs["MATLAB_class"] = np.bytes_("char")
            else:
                a = np.atleast_2d(np.asarray(value))
                data = a.astype(np.uint8) if a.dtype == bool else a
                ds = f.create_dataset(name, data=data.T)
                ds.attrs["MATLAB_class"] = np.bytes_("logical" if a.dtype == bool else "double")
    with open(path, "r+b") as fh:
        fh.write(b"MATLAB 7.3 MAT-file, Platform: GLNXA64, Created on: test HDF5 schema 1.00 .".ljust(128))


@pytest.fixture(scope="module")
def trial():
    return simulated_trial()


@pytest.mark.parametrize("writer, name", [(write_hdf5, "t.hdf5"), (write_mat, "t.mat"), (write_mat73, "t73.mat")])
def test_a_trial_becomes_a_trunk_only_recording_with_the_reference_in_frame_g(trial, tmp_path, writer, name):
    fields, attrs, q_gb = trial
    writer(tmp_path / name, fields, attrs)
    rec = read_broad(tmp_path / name)
    n = fields["imu_gyr"].shape[0]
    assert rec.trunk_only and rec.n == n and rec.setup.n_mag == 1
    np.testing.assert_array_equal(rec.setup.mag_position, [[0.0, 0.0, 0.0]])
    np.testing.assert_allclose(rec.time, np.arange(n) * 7.0 / 2000.0, rtol=0, atol=1e-12)
    assert rec.setup.mag_unit == "uT"
    np.testing.assert_array_equal(rec.base_gyr, fields["imu_gyr"])
    np.testing.assert_array_equal(rec.mag[:, 0], fields["imu_mag"])
    finite = np.isfinite(fields["opt_quat"][:, 0])
    np.testing.assert_array_equal(np.isfinite(rec.reference.q_gb[:, 0]), finite)
    same_sign = np.sign(np.sum(rec.reference.q_gb[finite] * q_gb[finite], axis=1))[:, None]
    np.testing.assert_allclose(same_sign * rec.reference.q_gb[finite], q_gb[finite], atol=1e-12)
    np.testing.assert_array_equal(rec.reference.valid, fields["movement"])
    assert rec.attrs["trial"] == "99_simulated" and rec.attrs["info"].startswith("Berlin")
    assert "doi:10.3390/data6070072" in rec.attrs["source"]
    # The simulated base unit reads the earth field of the lab (49 uT) plus noise and calibration residuals.
    assert rec.setup.earth_field_uT == pytest.approx(49.0, rel=0.02)


def test_the_fixed_rotation_from_enu_to_g():
    R_g_enu = quat_to_rot(Q_G_ENU)
    east, north, up = np.eye(3)
    np.testing.assert_allclose(R_g_enu @ east, [0.0, -1.0, 0.0], atol=1e-15)
    np.testing.assert_allclose(R_g_enu @ north, [1.0, 0.0, 0.0], atol=1e-15)
    np.testing.assert_allclose(R_g_enu @ up, [0.0, 0.0, 1.0], atol=1e-15)


def test_the_rate_is_2000_over_7_and_other_rates_are_kept(trial, tmp_path):
    fields, attrs, _ = trial
    write_hdf5(tmp_path / "a.hdf5", fields, {**attrs, "sampling_rate": 285.714})
    assert 1.0 / np.mean(np.diff(read_broad(tmp_path / "a.hdf5").time)) == pytest.approx(2000 / 7, rel=1e-12)
    write_hdf5(tmp_path / "b.hdf5", fields, {**attrs, "sampling_rate": 100.0})
    assert read_broad(tmp_path / "b.hdf5").dt == pytest.approx(0.01)


# --------------------------------------------------------------------------- refused files


def _bad(trial, change):
    fields, attrs, _ = trial
    fields, attrs = dict(fields), dict(attrs)
    change(fields, attrs)
    return fields, attrs


def _partial_nan(f, a):
    f["imu_acc"] = f["imu_acc"].copy()
    f["imu_acc"][3, 1] = np.nan


def _not_unit(f, a):
    f["opt_quat"] = f["opt_quat"].copy()
    f["opt_quat"][20] *= 1.1


@pytest.mark.parametrize("change, message", [
    (lambda f, a: f.pop("imu_mag"), "imu_mag: missing, expected a BROAD trial's"),
    (lambda f, a: f.update(imu_acc=f["imu_acc"][:, :2]), "imu_acc: shape (1714, 2), expected (N, 3)"),
    (lambda f, a: f.update(opt_quat=f["opt_quat"][:-1]), "opt_quat: shape (1713, 4), expected (N, 4) with N = 1714"),
    (lambda f, a: f.update(movement=f["movement"].astype(float) * 0.5), "movement: dtype float64, expected booleans"),
    (lambda f, a: a.pop("sampling_rate"), "sampling_rate: missing"),
    (lambda f, a: a.update(sampling_rate=-1.0), "sampling_rate: -1.0, expected a positive number"),
    (_partial_nan, "imu_acc: partial NaN row at index 3"),
    (_not_unit, "opt_quat: norm 1.1 at index 20, expected unit quaternions"),
])
@pytest.mark.parametrize("writer, name", [(write_hdf5, "t.hdf5"), (write_mat, "t.mat"), (write_mat73, "t73.mat")])
def test_a_broken_trial_is_refused_naming_the_field(trial, tmp_path, change, message, writer, name):
    fields, attrs = _bad(trial, change)
    writer(tmp_path / name, fields, attrs)
    with pytest.raises(InputError) as err:
        read_broad(tmp_path / name)
    assert str(err.value).startswith(message)
    assert str(err.value).endswith(f"(in {tmp_path / name})")


def test_files_that_are_not_broad_trials_exit_2_with_one_line(tmp_path, capsys):
    text = tmp_path / "notes.txt"
    text.write_text("hello\n")
    recording = tmp_path / "rec.h5"
    write_recording(recording, simulate_trunk_only(SimulationOptions(condition=1, seed=0, duration=1.0)))
    scipy.io.savemat(tmp_path / "other.mat", {"x": np.ones(3)})
    cases = [(text, "neither an HDF5 nor a MATLAB file"),
             (recording, "not a BROAD trial (none of imu_gyr, imu_acc, imu_mag, opt_quat, movement)"),
             (tmp_path / "other.mat", "not a BROAD trial (none of"),
             (tmp_path / "absent.hdf5", "no such file")]
    for path, words in cases:
        assert main(["import", "broad", str(path), "-o", str(tmp_path / "out.h5")]) == 2
        err = capsys.readouterr().err
        assert err.startswith("fgtrack import: error: ") and words in err and err.count("\n") == 1, err
    assert not (tmp_path / "out.h5").exists()


# --------------------------------------------------------------------------- the shared trials


@needs_data
def test_import_a_shared_trial_from_the_cli(tmp_path, capsys):
    out = tmp_path / "02.h5"
    assert main(["import", "broad", str(TRIAL), "-o", str(out)]) == 0
    line = capsys.readouterr().out
    assert "trunk-only recording 02_undisturbed_slow_rotation_B" in line and "285.714 Hz" in line
    rec = read_recording(out)
    with h5py.File(TRIAL, "r") as f:
        opt_quat, movement, gyr = f["opt_quat"][()], f["movement"][()], f["imu_gyr"][()]
        info = f.attrs["info"]
    assert rec.trunk_only and rec.n == gyr.shape[0]
    np.testing.assert_array_equal(rec.base_gyr, gyr)
    np.testing.assert_array_equal(rec.reference.valid, movement)
    np.testing.assert_array_equal(np.isnan(rec.reference.q_gb).all(axis=1), np.isnan(opt_quat).all(axis=1))
    assert np.isnan(opt_quat).any()                     # the trial has marker losses: kept as NaN rows
    assert rec.attrs["info"] == info and rec.attrs["trial"] == "02_undisturbed_slow_rotation_B"
    assert 25.0 < rec.setup.earth_field_uT < 65.0
    assert main(["info", str(out)]) == 0
    assert "trunk only" in capsys.readouterr().out


@needs_data
def test_on_a_still_stretch_gravity_and_field_rotated_by_the_reference_agree_with_frame_g():
    rec = read_broad(TRIAL)
    q = rec.reference.q_gb
    still = (np.isfinite(q[:, 0]) & (np.linalg.norm(rec.base_gyr, axis=1) < 0.05) & ~rec.reference.valid)
    assert still.sum() > 1000
    R_gb = quat_to_rot(q[still])
    up = np.einsum("nij,nj->ni", R_gb, rec.base_acc[still]).mean(axis=0)  # specific force at rest: against gravity
    field = np.median(np.einsum("nij,nj->ni", R_gb, rec.mag[still, 0]), axis=0)
    assert np.degrees(np.arccos(up[2] / np.linalg.norm(up))) < 1.0          # gravity along -z
    assert field[0] > 0 and abs(np.degrees(np.arctan2(field[1], field[0]))) < 3.0   # field in the x-z plane, +x
    assert field[2] < 0                                                    # northern hemisphere: dips down


@needs_data
def test_a_mat_file_of_a_shared_trial_gives_the_same_recording(tmp_path):
    with h5py.File(TRIAL, "r") as f:
        fields = {name: f[name][:4000] for name in f}
        attrs = {k: f.attrs[k] for k in f.attrs}
    write_mat(tmp_path / "02.mat", fields, attrs)
    write_hdf5(tmp_path / "02.hdf5", fields, attrs)
    a, b = read_broad(tmp_path / "02.mat"), read_broad(tmp_path / "02.hdf5")
    for name in ("time", "base_acc", "base_gyr", "mag"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)
    np.testing.assert_array_equal(a.reference.q_gb, b.reference.q_gb)
    np.testing.assert_array_equal(a.reference.valid, b.reference.valid)
    assert a.attrs == b.attrs and a.setup.earth_field_uT == b.setup.earth_field_uT
