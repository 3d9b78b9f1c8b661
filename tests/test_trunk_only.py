"""Trunk-only recordings and estimates (the base unit alone): reading, validation, writing."""

from __future__ import annotations

import json

import h5py
import numpy as np
import pytest

from fgtrack.cli import main
from fgtrack.errors import InputError
from fgtrack.recording import read_estimate, read_recording, write_estimate, write_recording
from fgtrack.rotations import quat_to_rot, rotvec_to_quat
from fgtrack.types import Estimate, Recording, Reference, Setup

N = 300
DT = 0.0035


def trunk_only_recording(n: int = N, with_reference: bool = True) -> Recording:
    """A 9-axis IMU turning about z and tilting; the magnetometer at the IMU's origin reads the earth field in uT."""
    rng = np.random.default_rng(3)
    time = 2.0 + DT * np.arange(n)
    phase = 2 * np.pi * 0.7 * (time - time[0])
    q_gb = rotvec_to_quat(np.column_stack([0.3 * np.sin(phase), 0.2 * np.cos(phase), 1.5 * phase]))
    R_bg = np.swapaxes(quat_to_rot(q_gb), -1, -2)
    dip = np.deg2rad(65.0)
    field_g = 49.0 * np.array([np.cos(dip), 0.0, -np.sin(dip)])
    rec = Recording(
        time=time,
        base_acc=R_bg @ [0.0, 0.0, 9.81] + rng.normal(scale=0.05, size=(n, 3)),
        base_gyr=rng.normal(scale=0.5, size=(n, 3)),
        target_acc=None, target_gyr=None,
        mag=(R_bg @ field_g)[:, None, :] + rng.normal(scale=0.3, size=(n, 1, 3)),
        setup=Setup(mag_position=[[0.0, 0.0, 0.0]], magnet_position=None, magnet_moment=None,
                    earth_field_uT=49.0, mag_unit="uT"),
        attrs={"source": "test"},
    )
    if with_reference:
        q_ref = q_gb.copy()
        q_ref[10:14] = np.nan                          # markers lost
        valid = np.ones(n, dtype=bool)
        valid[:50] = False
        rec.reference = Reference(time=time.copy(), p_tb=None, q_bt=None, q_gb=q_ref, valid=valid)
    return rec


def trunk_only_estimate(n: int = N) -> Estimate:
    rec = trunk_only_recording(n)
    q = np.where(np.isnan(rec.reference.q_gb), [1.0, 0.0, 0.0, 0.0], rec.reference.q_gb)
    cov = np.tile(np.diag([1e-4, 1e-4, 4e-4]), (n, 1, 1))
    return Estimate(time=rec.time, p_tb=None, v_tb=None, q_bt=None, q_gb=q, method="vqf",
                    earth_field=np.array([20.7, 0.0, -44.4]), cov_q_gb=cov,
                    extra={"bias/base_gyr": np.zeros((n, 3))}, attrs={"options": "tau=3"})


@pytest.fixture
def rec_file(tmp_path):
    path = tmp_path / "trunk.h5"
    write_recording(path, trunk_only_recording())
    return path


@pytest.fixture
def est_file(tmp_path):
    path = tmp_path / "est.h5"
    write_estimate(path, trunk_only_estimate())
    return path


def test_trunk_only_recording_round_trip(rec_file):
    rec = trunk_only_recording()
    back = read_recording(rec_file)
    assert back.trunk_only and back.target_acc is None and back.target_gyr is None
    assert not back.setup.has_magnet
    assert back.setup.magnet_position is None and back.setup.magnet_moment is None
    assert back.setup.magnet_orientation is None
    for name in ("time", "base_acc", "base_gyr", "mag"):
        np.testing.assert_array_equal(getattr(back, name), getattr(rec, name), err_msg=name)
    assert back.reference.p_tb is None and back.reference.q_bt is None
    np.testing.assert_array_equal(back.reference.q_gb, rec.reference.q_gb)
    assert back.reference.valid.dtype == bool
    np.testing.assert_array_equal(back.reference.valid, rec.reference.valid)
    assert back.reference.extra == {} and back.attrs == {"source": "test"}
    with h5py.File(rec_file, "r") as f:
        assert "target" not in f
        assert not any(name.startswith("magnet") for name in f["setup"])
        assert sorted(f["reference"]) == ["q_gb", "time", "valid"]


def test_full_recording_is_not_trunk_only(tmp_path):
    from test_recording import synthetic_recording

    rec = synthetic_recording()
    write_recording(tmp_path / "r.h5", rec)
    back = read_recording(tmp_path / "r.h5")
    assert not back.trunk_only and back.setup.has_magnet and back.reference.valid is None


def test_valid_mask_on_a_full_recording_round_trips(tmp_path):
    from test_recording import synthetic_recording

    rec = synthetic_recording()
    rec.reference.valid = np.arange(rec.n) % 3 == 0
    write_recording(tmp_path / "r.h5", rec)
    np.testing.assert_array_equal(read_recording(tmp_path / "r.h5").reference.valid, rec.reference.valid)


def test_valid_written_as_integers_is_read(rec_file):
    with h5py.File(rec_file, "r+") as f:
        del f["reference/valid"]
        f["reference/valid"] = (np.arange(N) % 2).astype(np.uint8)
    np.testing.assert_array_equal(read_recording(rec_file).reference.valid, np.arange(N) % 2 == 1)


def _replace(path, name, value):
    with h5py.File(path, "r+") as f:
        if name in f:
            del f[name]
        if value is not None:
            f[name] = value


@pytest.mark.parametrize("name, value, message", [
    ("setup/magnet_position", [0.0, 0.0, 0.01], "/setup/magnet_position: present in a trunk-only recording"),
    ("setup/magnet_moment", [0.0, 0.0, 0.1], "/setup/magnet_moment: present in a trunk-only recording"),
    ("reference/p_tb", np.zeros((N, 3)), "/reference/p_tb: present in a trunk-only recording"),
    ("reference/q_bt", np.tile([1.0, 0, 0, 0], (N, 1)), "/reference/q_bt: present in a trunk-only recording"),
    ("reference/valid", np.ones(N - 1, dtype=bool), "/reference/valid: shape (299,), expected (M,) with M = 300"),
    ("reference/valid", np.ones(N, dtype=float), "/reference/valid: dtype float64, expected booleans"),
    ("reference/valid", np.full(N, 2, dtype=np.int8), "/reference/valid: 2 at index 0, expected booleans"),
    ("reference/q_gb", None, "/reference/q_gb: missing"),
    ("target", np.zeros(3), "/target: is a dataset, expected a group"),
])
def test_malformed_trunk_only_recording_is_refused(rec_file, name, value, message):
    _replace(rec_file, name, value)
    with pytest.raises(InputError) as err:
        read_recording(rec_file)
    assert str(err.value).startswith(message)
    assert str(err.value).endswith(f"(in {rec_file})")


def test_recording_with_target_still_needs_its_magnet(tmp_path):
    from test_recording import synthetic_recording

    write_recording(tmp_path / "r.h5", synthetic_recording())
    _replace(tmp_path / "r.h5", "setup/magnet_moment", None)
    with pytest.raises(InputError, match=r"^/setup/magnet_moment: missing"):
        read_recording(tmp_path / "r.h5")


def test_a_magnet_without_a_hand_unit_is_not_written(tmp_path):
    rec = trunk_only_recording()
    rec.setup = Setup(mag_position=[[0.0, 0.0, 0.0]], magnet_position=[0, 0, 0.01], magnet_moment=[0, 0, 0.1],
                      earth_field_uT=49.0, mag_unit="uT")
    with pytest.raises(InputError, match="/setup/magnet_position: present in a trunk-only recording"):
        write_recording(tmp_path / "r.h5", rec)
    assert not (tmp_path / "r.h5").exists()


def test_setup_needs_both_magnet_entries_or_neither():
    with pytest.raises(InputError, match="magnet_position and magnet_moment"):
        Setup(mag_position=[[0.0, 0.0, 0.0]], magnet_position=[0, 0, 0.01], magnet_moment=None, earth_field_uT=49.0)


def test_trunk_only_estimate_round_trip(est_file):
    est = trunk_only_estimate()
    back = read_estimate(est_file)
    assert back.trunk_only and back.p_tb is None and back.v_tb is None and back.q_bt is None
    assert back.cov_p_tb is None
    np.testing.assert_array_equal(back.q_gb, est.q_gb)
    np.testing.assert_array_equal(back.cov_q_gb, est.cov_q_gb)
    np.testing.assert_array_equal(back.earth_field, est.earth_field)
    assert back.method == "vqf" and back.attrs == {"options": "tau=3"}
    assert list(back.extra) == ["bias/base_gyr"]
    with h5py.File(est_file, "r") as f:
        assert sorted(f) == ["bias", "cov", "earth_field", "q_gb", "time"] and list(f["cov"]) == ["q_gb"]


def test_cov_q_gb_on_a_full_estimate_round_trips(tmp_path):
    from test_recording import synthetic_estimate

    est = synthetic_estimate()
    est.cov_q_gb = np.tile(1e-3 * np.eye(3), (est.time.shape[0], 1, 1))
    write_estimate(tmp_path / "e.h5", est)
    back = read_estimate(tmp_path / "e.h5")
    assert not back.trunk_only
    np.testing.assert_array_equal(back.cov_q_gb, est.cov_q_gb)
    assert "cov/q_gb" not in back.extra


def _bad_cov(kind):
    cov = np.tile(np.diag([1e-4, 1e-4, 4e-4]), (N, 1, 1))
    if kind == "negative":
        cov[7, 1, 1] = -1e-4
    elif kind == "asymmetric":
        cov[9, 0, 1] = 1e-5
    elif kind == "shape":
        cov = cov[:, :2, :2]
    return cov


@pytest.mark.parametrize("name, value, message", [
    ("p_tb", np.zeros((N, 3)), "/v_tb: missing"),
    ("cov/p_tb", np.tile(np.eye(3), (N, 1, 1)), "/cov/p_tb: present without /p_tb"),
    ("cov/q_gb", _bad_cov("negative"), "/cov/q_gb: variance -0.0001 at index (7, 1), expected non-negative"),
    ("cov/q_gb", _bad_cov("asymmetric"), "/cov/q_gb: not symmetric at index 9"),
    ("cov/q_gb", _bad_cov("shape"), "/cov/q_gb: shape (300, 2, 2), expected (N, 3, 3)"),
    ("q_gb", None, "/q_gb: missing"),
])
def test_malformed_trunk_only_estimate_is_refused(est_file, name, value, message):
    _replace(est_file, name, value)
    with pytest.raises(InputError) as err:
        read_estimate(est_file)
    assert str(err.value).startswith(message)


def test_info_says_trunk_only(rec_file, capsys):
    assert main(["info", str(rec_file)]) == 0
    out = capsys.readouterr().out
    assert f"{rec_file}: valid fgtrack recording, trunk only" in out
    assert "target IMU" not in out and "SNR" not in out and "magnet to magnetometer" not in out
    assert "250 samples count for error metrics" in out
    assert "missing        4 samples" in out
    assert main(["info", str(rec_file), "--json"]) == 0
    s = json.loads(capsys.readouterr().out)
    assert s["trunk_only"] is True and s["dropouts"]["target"] is None and s["snr"] is None
    assert s["reference"]["distance_m"] is None and s["reference"]["valid_samples"] == 250


# --------------------------------------------------------------------------- simulator


def test_simulated_trunk_only_is_the_base_unit_of_the_full_trial():
    from fgtrack.simulation import SimulationOptions, simulate, simulate_trunk_only

    options = SimulationOptions(condition=2, seed=4, duration=6.0, rate=2000 / 7)
    full, trunk = simulate(options), simulate_trunk_only(options)
    assert trunk.trunk_only and not trunk.setup.has_magnet and trunk.reference.p_tb is None
    assert trunk.dt == pytest.approx(0.0035)
    for name in ("time", "base_acc", "base_gyr"):
        np.testing.assert_array_equal(getattr(trunk, name), getattr(full, name), err_msg=name)
    np.testing.assert_array_equal(trunk.reference.q_gb, full.reference.q_gb)
    np.testing.assert_array_equal(np.isnan(trunk.mag), np.isnan(full.mag))
    assert sorted(trunk.reference.extra) == ["base_acc_bias", "base_gyr_bias", "earth_field", "mag_calibration"]
    assert not any(k.startswith("magnet_") for k in trunk.setup.sigma)


def test_ideal_trunk_only_magnetometer_reads_the_earth_field_in_frame_b():
    from fgtrack.simulation import SimulationOptions, simulate_trunk_only

    rec = simulate_trunk_only(SimulationOptions(condition=3, seed=2, duration=4.0, rate=2000 / 7, n_mag=1,
                                                mag_unit="uT", ideal=True))
    R_bg = np.swapaxes(quat_to_rot(rec.reference.q_gb), -1, -2)
    expected = np.einsum("nij,nj->ni", R_bg, rec.reference.extra["earth_field"])
    np.testing.assert_allclose(rec.mag[:, 0], expected, atol=1e-9)
    assert np.linalg.norm(rec.mag[0, 0]) == pytest.approx(rec.setup.earth_field_uT)


def test_simulate_cli_trunk_only_at_any_rate(tmp_path, capsys):
    path = tmp_path / "t.h5"
    assert main(["simulate", "--condition", "2", "--seed", "1", "--duration", "3", "--trunk-only",
                 "--rate", "285.7142857", "--magnetometers", "1", "--unit", "uT", "-o", str(path)]) == 0
    assert "285.7 Hz" in capsys.readouterr().out
    rec = read_recording(path)
    assert rec.trunk_only and rec.n == 857 and rec.dt == pytest.approx(0.0035, rel=1e-6)
    assert rec.setup.n_mag == 1 and np.all(rec.setup.mag_position == 0)
    assert main(["simulate", "--condition", "1", "--seed", "1", "--trunk-only", "--out-of-reach", "1:1",
                 "-o", str(tmp_path / "x.h5")]) == 2
    assert "out-of-reach fault" in capsys.readouterr().err


def test_filter_and_smooth_take_a_trunk_only_recording_to_the_orientation_estimators(rec_file, tmp_path):
    for command in ("filter", "smooth"):
        out = tmp_path / f"{command}.h5"
        assert main([command, str(rec_file), "-o", str(out)]) == 0
        est = read_estimate(out)
        assert est.trunk_only and est.q_gb.shape == (N, 4) and est.cov_q_gb.shape == (N, 3, 3)
