"""Reading, validating and writing recording and estimate files (fgtrack.recording)."""

from __future__ import annotations

import os

import h5py
import numpy as np
import pytest

from fgtrack.errors import InputError
from fgtrack.recording import (
    _write_atomically,
    read_estimate,
    read_recording,
    write_estimate,
    write_recording,
)
from fgtrack.rotations import quat_to_rot, rotvec_to_quat
from fgtrack.types import DEFAULT_SIGMA, Estimate, Recording, Reference, Setup, setup_sigma

N, L = 200, 4
DT = 0.01


def synthetic_recording(n: int = N, with_reference: bool = True) -> Recording:
    """A valid recording: L = 4 magnetometers on the trunk, the hand moving on a circle ~0.2 m away.

    The magnetometer readings are the earth field plus the magnet's dipole field
    (normalized units), so their SNR is physically plausible.
    """
    rng = np.random.default_rng(1)
    time = 10.0 + DT * np.arange(n)
    phase = 2 * np.pi * 0.5 * (time - time[0])
    p_tb = np.column_stack([0.05 + 0.15 * np.cos(phase), 0.15 * np.sin(phase), np.full(n, 0.2)])
    q_bt = rotvec_to_quat(np.column_stack([0.3 * np.sin(phase), 0.2 * np.cos(phase), 0.1 * phase]))
    q_gb = rotvec_to_quat(np.column_stack([np.zeros(n), np.zeros(n), 0.2 * np.sin(phase)]))
    setup = Setup(
        mag_position=[[0.0, 0.0, 0.0], [0.1, 0.0, 0.0], [0.0, 0.1, 0.0], [0.1, 0.1, 0.0]],
        mag_orientation=rotvec_to_quat(rng.normal(scale=0.3, size=(L, 3))),
        magnet_position=[0.0, 0.01, 0.02],
        magnet_orientation=rotvec_to_quat([0.0, 0.1, 0.0]),
        magnet_moment=[0.0, 0.0, 0.4],
        earth_field_uT=50.0,
        mag_unit="normalized",
    )
    mag = _dipole_plus_earth(setup, p_tb, q_bt, q_gb)
    rec = Recording(
        time=time,
        base_acc=rng.normal(size=(n, 3)) + [0, 0, 9.81],
        base_gyr=rng.normal(scale=0.1, size=(n, 3)),
        target_acc=rng.normal(size=(n, 3)) + [0, 0, 9.81],
        target_gyr=rng.normal(scale=0.5, size=(n, 3)),
        mag=mag,
        setup=setup,
        attrs={"condition": "nominal", "seed": 7},
    )
    if with_reference:
        rec.reference = Reference(time=time.copy(), p_tb=p_tb, q_bt=q_bt, q_gb=q_gb)
    return rec


def _dipole_plus_earth(setup: Setup, p_tb, q_bt, q_gb) -> np.ndarray:
    """(N, L, 3) readings in each magnetometer's frame, normalized units."""
    dip = np.deg2rad(60.0)
    earth_g = np.array([np.cos(dip), 0.0, -np.sin(dip)])
    R_bt = quat_to_rot(q_bt)
    moment_b = R_bt @ (quat_to_rot(setup.magnet_orientation) @ setup.magnet_moment)
    r = (p_tb + R_bt @ setup.magnet_position)[:, None, :] - setup.mag_position[None]
    d = np.linalg.norm(r, axis=-1, keepdims=True)
    m = moment_b[:, None, :]
    dipole_b = setup.field_scale * (3 * r * np.sum(m * r, axis=-1, keepdims=True) / d**5 - m / d**3)
    field_b = dipole_b + (np.swapaxes(quat_to_rot(q_gb), -1, -2) @ earth_g)[:, None, :]
    R_lb = np.swapaxes(quat_to_rot(setup.mag_orientation), -1, -2)
    return np.einsum("lij,nlj->nli", R_lb, field_b)


def full_recording() -> Recording:
    """Every optional entry present: sigma, mag_range, gravity, a true setup and reference extras."""
    rec = synthetic_recording()
    rec.setup.mag_range = 8.0
    rec.setup.gravity = 9.80665
    rec.setup.sigma = {**DEFAULT_SIGMA, "magnet_moment": 0.05, "mag_gain": np.array([0.001, 0.002, 0.003, 0.004])}
    rec.reference.setup = Setup(
        mag_position=rec.setup.mag_position + 0.001,
        mag_orientation=rec.setup.mag_orientation,
        magnet_position=rec.setup.magnet_position,
        magnet_orientation=rec.setup.magnet_orientation,
        magnet_moment=rec.setup.magnet_moment * 1.02,
        earth_field_uT=49.5,
        mag_unit="normalized",
        gravity=9.80665,
        mag_range=8.0,
        sigma=dict(rec.setup.sigma),
    )
    rec.reference.extra = {"v_tb": np.ones((N, 3)), "bias/base_gyr": np.full(3, 0.01)}
    return rec


def synthetic_estimate(n: int = N) -> Estimate:
    rec = synthetic_recording(n)
    return Estimate(
        time=rec.time, p_tb=rec.reference.p_tb + 0.001, v_tb=np.zeros((n, 3)),
        q_bt=rec.reference.q_bt, q_gb=rec.reference.q_gb, method="smoother",
        earth_field=np.tile([0.5, 0.0, -0.866], (n, 1)),
        cov_p_tb=np.tile(1e-4 * np.eye(3), (n, 1, 1)),
        extra={"calibration/moment_scale": np.array(1.01), "bias/base_gyr": np.zeros((n, 3)),
               "cov/q_bt": np.tile(1e-3 * np.eye(3), (n, 1, 1))},
        attrs={"iterations": 12, "cost": 3.5, "options": "window=none"},
    )


def assert_setup_equal(a: Setup, b: Setup) -> None:
    for name in ("mag_position", "mag_orientation", "magnet_position", "magnet_orientation", "magnet_moment"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)
    assert (a.earth_field_uT, a.mag_unit, a.gravity, a.mag_range) == (b.earth_field_uT, b.mag_unit, b.gravity, b.mag_range)
    assert a.sigma.keys() == b.sigma.keys()
    for key in a.sigma:
        np.testing.assert_array_equal(a.sigma[key], b.sigma[key], err_msg=key)


def assert_recording_equal(a: Recording, b: Recording) -> None:
    for name in ("time", "base_acc", "base_gyr", "target_acc", "target_gyr", "mag"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)
    assert_setup_equal(a.setup, b.setup)
    assert a.attrs == b.attrs
    assert (a.reference is None) == (b.reference is None)
    if a.reference is not None:
        for name in ("time", "p_tb", "q_bt", "q_gb"):
            np.testing.assert_array_equal(getattr(a.reference, name), getattr(b.reference, name), err_msg=name)
        assert (a.reference.setup is None) == (b.reference.setup is None)
        if a.reference.setup is not None:
            assert_setup_equal(a.reference.setup, b.reference.setup)
        assert a.reference.extra.keys() == b.reference.extra.keys()
        for key in a.reference.extra:
            np.testing.assert_array_equal(a.reference.extra[key], b.reference.extra[key], err_msg=key)


@pytest.fixture
def recording_file(tmp_path):
    """A valid recording file with a reference; tests corrupt it in place."""
    path = tmp_path / "trial.h5"
    write_recording(path, synthetic_recording())
    return path


# --------------------------------------------------------------------------- round trips


def test_full_recording_round_trip(tmp_path):
    rec = full_recording()
    write_recording(tmp_path / "r.h5", rec)
    assert_recording_equal(read_recording(tmp_path / "r.h5"), rec)


def test_minimal_recording_round_trip_keeps_optional_entries_absent(tmp_path):
    rec = synthetic_recording(with_reference=False)
    write_recording(tmp_path / "r.h5", rec)
    back = read_recording(tmp_path / "r.h5")
    assert back.reference is None
    assert back.setup.mag_range is None
    assert back.setup.gravity == 9.81
    assert back.setup.sigma == DEFAULT_SIGMA
    with h5py.File(tmp_path / "r.h5", "r") as f:
        assert "reference" not in f and "sigma" not in f["setup"] and "mag_range" not in f["setup"]
    rec.setup.sigma = dict(DEFAULT_SIGMA)
    assert_recording_equal(back, rec)


def test_written_file_follows_the_format(tmp_path):
    write_recording(tmp_path / "r.h5", full_recording())
    with h5py.File(tmp_path / "r.h5", "r") as f:
        assert f.attrs["format"] == "fgtrack-recording"
        assert f.attrs["format_version"] == 1
        assert f.attrs["seed"] == 7 and f.attrs["condition"] == "nominal"
        assert f["mag"].attrs["unit"] == "normalized"
        assert f["mag"].shape == (N, L, 3) and f["mag"].compression is None
        assert f["setup/earth_field_uT"].shape == () and f["setup/magnet_moment"].shape == (3,)
        assert f["setup/sigma/mag_gain"].shape == (L,)
        assert f["reference/setup/magnet_moment"][2] == pytest.approx(0.408)
        assert f["reference/bias/base_gyr"].shape == (3,)


def test_identity_orientations_and_missing_samples_are_read(tmp_path):
    rec = synthetic_recording()
    rec.base_acc[5] = np.nan
    rec.base_gyr[5] = np.nan
    rec.mag[7:9, 2] = np.nan
    write_recording(tmp_path / "r.h5", rec)
    with h5py.File(tmp_path / "r.h5", "r+") as f:
        del f["setup/mag_orientation"], f["setup/magnet_orientation"]
    back = read_recording(tmp_path / "r.h5")
    np.testing.assert_array_equal(back.setup.mag_orientation, np.tile([1.0, 0, 0, 0], (L, 1)))
    np.testing.assert_array_equal(back.setup.magnet_orientation, [1.0, 0, 0, 0])
    assert np.isnan(back.base_gyr[5]).all() and np.isnan(back.mag[7:9, 2]).all()
    assert np.isfinite(back.mag[7:9, [0, 1, 3]]).all()


def test_reference_setup_entries_default_to_setup(recording_file):
    with h5py.File(recording_file, "r+") as f:
        f["reference/setup/magnet_moment"] = [0.0, 0.0, 0.5]
    rec = read_recording(recording_file)
    true = rec.reference.setup
    np.testing.assert_array_equal(true.magnet_moment, [0.0, 0.0, 0.5])
    np.testing.assert_array_equal(true.mag_position, rec.setup.mag_position)
    np.testing.assert_array_equal(true.magnet_position, rec.setup.magnet_position)
    assert true.earth_field_uT == rec.setup.earth_field_uT == 50.0
    np.testing.assert_array_equal(rec.setup.magnet_moment, [0.0, 0.0, 0.4])


def test_sigma_defaults_and_helper(recording_file):
    with h5py.File(recording_file, "r+") as f:
        f["setup/sigma/magnet_position"] = 0.005
    setup = read_recording(recording_file).setup
    assert setup.sigma["magnet_position"] == 0.005
    assert setup.sigma["mag_gain"] == 0.004
    assert setup_sigma(setup, "magnet_moment") == 0.03
    assert setup_sigma(Setup([[0, 0, 0]], [0, 0, 0], [0, 0, 1], 50.0), "mag_orientation") == 0.01
    with pytest.raises(KeyError):
        setup_sigma(setup, "magnet_mass")


def test_estimate_round_trip(tmp_path):
    est = synthetic_estimate()
    write_estimate(tmp_path / "e.h5", est)
    back = read_estimate(tmp_path / "e.h5")
    for name in ("time", "p_tb", "v_tb", "q_bt", "q_gb", "earth_field", "cov_p_tb"):
        np.testing.assert_array_equal(getattr(back, name), getattr(est, name), err_msg=name)
    assert back.method == "smoother"
    assert back.attrs == est.attrs
    assert back.extra.keys() == est.extra.keys()
    for key in est.extra:
        np.testing.assert_array_equal(back.extra[key], est.extra[key], err_msg=key)
    with h5py.File(tmp_path / "e.h5", "r") as f:
        assert f.attrs["format"] == "fgtrack-estimate" and f.attrs["method"] == "smoother"
        assert f["calibration/moment_scale"][()] == 1.01


def test_minimal_estimate_round_trip(tmp_path):
    est = synthetic_estimate()
    est.cov_p_tb, est.extra, est.attrs = None, {}, {}
    est.earth_field = np.array([0.5, 0.0, -0.866])
    write_estimate(tmp_path / "e.h5", est)
    back = read_estimate(tmp_path / "e.h5")
    assert back.cov_p_tb is None and back.extra == {} and back.attrs == {}
    np.testing.assert_array_equal(back.earth_field, est.earth_field)


# --------------------------------------------------------------------------- malformed recordings


def _set(path, value):
    def mutate(f):
        if path in f:
            del f[path]
        f[path] = value
    return mutate


def _edit(path, fn):
    def mutate(f):
        a = f[path][()]
        fn(a)
        del f[path]
        f[path] = a
    return mutate


def _attr(obj, name, value):
    def mutate(f):
        if value is None:
            del f[obj].attrs[name]
        else:
            f[obj].attrs[name] = value
    return mutate


def _delete(path):
    def mutate(f):
        del f[path]
    return mutate


def _assign(index, value):
    def fn(a):
        a[index] = value
    return fn


MALFORMED = {
    "wrong format": (_attr("/", "format", "foo"), "attrs format: 'foo', expected 'fgtrack-recording'"),
    "missing format": (_attr("/", "format", None), "attrs format: missing"),
    "future version": (_attr("/", "format_version", 2), "attrs format_version: 2, expected 1"),
    "missing dataset": (_delete("setup/magnet_moment"), "/setup/magnet_moment: missing"),
    "missing imu": (_delete("base/gyr"), "/base/gyr: missing"),
    "wrong shape": (_set("base/gyr", np.zeros((N, 2))), "/base/gyr: shape (200, 2), expected (N, 3)"),
    "wrong length": (_set("target/acc", np.zeros((N - 1, 3))),
                     "/target/acc: shape (199, 3), expected (N, 3) with N = 200 from /time"),
    "wrong mag count": (_set("mag", np.zeros((N, 3, 3))),
                        "/mag: shape (200, 3, 3), expected (N, L, 3) with L = 4 from /setup/mag_position"),
    "string dataset": (_set("setup/earth_field_uT", "fifty"), "/setup/earth_field_uT: dtype object, expected numbers"),
    "duplicated time": (_edit("time", _assign(57, 10.56)),
                        "/time: not strictly increasing at index 57 (duplicated time 10.56 s)"),
    "decreasing time": (_edit("time", _assign(57, 10.0)), "/time: not strictly increasing at index 57 (decreasing"),
    "nan time": (_edit("time", _assign(3, np.nan)), "/time: nan at index 3"),
    "unknown unit": (_attr("mag", "unit", "gauss"), "/mag: attribute unit 'gauss' unknown, expected 'normalized' or 'uT'"),
    "missing unit": (_attr("mag", "unit", None), "/mag: attribute unit missing"),
    "non-unit quaternion": (_edit("setup/magnet_orientation", lambda q: q.__imul__(1.2)),
                            "/setup/magnet_orientation: not a unit quaternion (norm 1.2)"),
    "non-unit quaternion row": (_edit("reference/q_bt", _assign(9, [1.0, 0.1, 0, 0])),
                                "/reference/q_bt: not a unit quaternion at index 9 (norm 1.00498756)"),
    "partial nan row": (_edit("base/acc", _assign((12, 1), np.nan)), "/base/acc: partial NaN row at index 12"),
    "partial nan mag row": (_edit("mag", _assign((30, 2, 0), np.nan)), "/mag: partial NaN row at index (30, 2)"),
    "inf": (_edit("target/gyr", _assign((4, 0), np.inf)), "/target/gyr: inf at index (4, 0)"),
    "nan in one array of a unit": (_edit("base/acc", _assign(20, np.nan)),
                                   "/base/acc: row 20 is NaN but /base/gyr row 20 is not"),
    "negative earth field": (_set("setup/earth_field_uT", -50.0), "/setup/earth_field_uT: -50, expected a positive number"),
    "negative sigma": (_set("setup/sigma/mag_gain", -0.1), "/setup/sigma/mag_gain: -0.1, expected non-negative"),
    "missing reference entry": (_delete("reference/q_gb"), "/reference/q_gb: missing"),
    "reference length": (_set("reference/p_tb", np.zeros((N + 1, 3))),
                         "/reference/p_tb: shape (201, 3), expected (M, 3) with M = 200 from /reference/time"),
    "reference time": (_edit("reference/time", _assign(100, 0.0)), "/reference/time: not strictly increasing at index 100"),
    "reference nan": (_edit("reference/p_tb", _assign((2, 2), np.nan)), "/reference/p_tb: partial NaN row at index 2"),
    "reference setup shape": (_set("reference/setup/mag_position", np.zeros((3, 3))),
                              "/reference/setup/mag_position: shape (3, 3), expected (L, 3) with L = 4"),
    "group for dataset": (lambda f: (f.__delitem__("time"), f.create_group("time")), "/time: is a group, expected a dataset"),
}


@pytest.mark.parametrize("case", list(MALFORMED))
def test_malformed_recording_is_rejected_naming_the_path(recording_file, case):
    mutate, expected = MALFORMED[case]
    with h5py.File(recording_file, "r+") as f:
        mutate(f)
    with pytest.raises(InputError) as info:
        read_recording(recording_file)
    message = str(info.value)
    assert message.startswith(expected), message
    assert message.endswith(f"(in {recording_file})")


def test_not_an_hdf5_file(tmp_path):
    path = tmp_path / "notes.h5"
    path.write_text("time,acc\n0,1\n")
    with pytest.raises(InputError, match=f"^{path}: not an HDF5 file$"):
        read_recording(path)


def test_truncated_file(recording_file):
    data = recording_file.read_bytes()
    recording_file.write_bytes(data[: len(data) // 2])
    with pytest.raises(InputError, match=f"^{recording_file}: truncated or corrupt HDF5 file"):
        read_recording(recording_file)


def test_missing_file(tmp_path):
    with pytest.raises(InputError, match=f"^{tmp_path / 'nope.h5'}: no such file$"):
        read_recording(tmp_path / "nope.h5")


def test_estimate_is_not_a_recording(tmp_path):
    write_estimate(tmp_path / "e.h5", synthetic_estimate())
    with pytest.raises(InputError, match="^attrs format: 'fgtrack-estimate', expected 'fgtrack-recording'"):
        read_recording(tmp_path / "e.h5")


def test_recording_is_not_an_estimate(recording_file):
    with pytest.raises(InputError, match="^attrs format: 'fgtrack-recording', expected 'fgtrack-estimate'"):
        read_estimate(recording_file)


# --------------------------------------------------------------------------- malformed estimates


@pytest.mark.parametrize("mutate, expected", [
    (_edit("p_tb", _assign((5, 1), np.nan)), "/p_tb: nan at index (5, 1)"),
    (_edit("q_gb", _assign(3, [0.0, 0.0, 0.0, 2.0])), "/q_gb: not a unit quaternion at index 3 (norm 2)"),
    (_set("v_tb", np.zeros((N, 4))), "/v_tb: shape (200, 4), expected (N, 3)"),
    (_set("earth_field", np.zeros((N, 2))), "/earth_field: shape (200, 2), expected (N, 3) or (3,)"),
    (_set("cov/p_tb", np.zeros((N, 3))), "/cov/p_tb: shape (200, 3), expected (N, 3, 3)"),
    (_attr("/", "method", None), "attrs method: missing"),
    (_delete("q_bt"), "/q_bt: missing"),
])
def test_malformed_estimate_is_rejected(tmp_path, mutate, expected):
    path = tmp_path / "e.h5"
    write_estimate(path, synthetic_estimate())
    with h5py.File(path, "r+") as f:
        mutate(f)
    with pytest.raises(InputError) as info:
        read_estimate(path)
    assert str(info.value).startswith(expected), str(info.value)


def test_estimate_with_holes_is_not_written(tmp_path):
    est = synthetic_estimate()
    est.q_bt = est.q_bt.copy()
    est.q_bt[10] = np.nan
    with pytest.raises(InputError, match=r"^/q_bt: nan at index \(10, 0\).*refusing to write"):
        write_estimate(tmp_path / "e.h5", est)
    assert os.listdir(tmp_path) == []


def test_estimate_extra_may_not_shadow_format_entries(tmp_path):
    est = synthetic_estimate()
    est.extra = {"p_tb": np.zeros((N, 3))}
    with pytest.raises(InputError, match="^/p_tb: Estimate.extra entry clashes"):
        write_estimate(tmp_path / "e.h5", est)
    assert os.listdir(tmp_path) == []


# --------------------------------------------------------------------------- atomic writes


def test_invalid_recording_is_not_written(tmp_path):
    rec = synthetic_recording()
    rec.time[50] = rec.time[49]
    with pytest.raises(InputError, match="^/time: not strictly increasing at index 50"):
        write_recording(tmp_path / "r.h5", rec)
    assert os.listdir(tmp_path) == []


def test_unstorable_attribute_leaves_no_file(tmp_path):
    rec = synthetic_recording()
    rec.attrs["options"] = {"a": 1}
    with pytest.raises(InputError, match="^attrs options: dict cannot be stored"):
        write_recording(tmp_path / "r.h5", rec)
    assert os.listdir(tmp_path) == []


@pytest.mark.parametrize("exc", [RuntimeError, KeyboardInterrupt])
def test_writer_interrupted_midway_leaves_no_file_and_keeps_the_old_one(tmp_path, exc):
    path = tmp_path / "r.h5"
    write_recording(path, synthetic_recording())
    before = path.read_bytes()

    def fill(f):
        f["time"] = np.arange(10.0)
        raise exc("interrupted")

    with pytest.raises(exc):
        _write_atomically(path, fill, check=lambda f: None)
    assert os.listdir(tmp_path) == ["r.h5"]
    assert path.read_bytes() == before


def test_write_into_missing_directory(tmp_path):
    with pytest.raises(InputError, match="nodir/r.h5: cannot write"):
        write_recording(tmp_path / "nodir" / "r.h5", synthetic_recording())


def test_unknown_setup_entries_warn_and_are_ignored(recording_file):
    path = recording_file
    with h5py.File(path, "a") as f:
        f["setup/mag_rnge"] = 8.0
        f["setup/sigma/moment"] = 0.1
    with pytest.warns(UserWarning) as caught:
        rec = read_recording(path)
    messages = " ".join(str(w.message) for w in caught)
    assert "/setup/mag_rnge: unknown entry" in messages and "/setup/sigma/moment: unknown entry" in messages
    assert "moment" not in rec.setup.sigma and rec.setup.n_mag == 4


def test_reference_with_missing_optical_samples(recording_file):
    path = recording_file
    with h5py.File(path, "a") as f:
        for name in ("p_tb", "q_bt", "q_gb"):
            a = f[f"reference/{name}"][...]
            a[5:9] = np.nan
            f[f"reference/{name}"][...] = a
    rec = read_recording(path)
    assert np.isnan(rec.reference.p_tb[5:9]).all() and np.isfinite(rec.reference.q_gb[9:]).all()
