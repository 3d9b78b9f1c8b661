"""Import a trial of the BROAD dataset (its ``.hdf5`` or ``.mat`` file) as a trunk-only recording.

A ``.mat`` file may be MATLAB v5 (read with ``scipy.io.loadmat``) or v7.3
(HDF5 with column-major arrays, read with h5py); the fields are the same.

BROAD (Laidig, Caruso, Cereatti, Seel: "BROAD - A Benchmark for Robust Inertial
Orientation Estimation", Data 6(7):72, 2021, doi:10.3390/data6070072; data
CC BY 4.0) holds one 9-axis IMU per trial with an optical reference. A trial
has ``imu_gyr`` (N, 3) rad/s, ``imu_acc`` (N, 3) m/s^2, ``imu_mag`` (N, 3) uT
(the dataset's calibration applied), ``opt_quat`` (N, 4) the optical
orientation sensor -> ENU (scalar first, NaN rows where the markers were
lost), ``opt_pos`` (N, 3) m in ENU, ``movement`` (N,) bool and the attributes
(HDF5) or variables (.mat) ``sampling_rate`` (Hz) and ``info`` (text).

The recording (see README "Trunk-only recordings"):

- frame b is the IMU's frame; time is ``k / sampling_rate`` with the rate
  2000/7 Hz exactly where the file states it (285.714...);
- one magnetometer at the IMU's origin (``/setup/mag_position`` (0, 0, 0)),
  unit uT; ``/setup/earth_field_uT`` is the median field norm while the IMU
  is still (the whole trial if it never is);
- ``/reference/q_gb = q_g_enu * opt_quat`` with the fixed rotation
  :data:`Q_G_ENU` from ENU (x east, y north, z up) to frame g (x magnetic
  north, y west, z up): east -> -y, north -> x, up -> z, a turn of -90 deg
  about z. The dataset ties the optical heading to magnetic north, so no
  heading is fitted. NaN rows stay NaN rows;
- ``/reference/valid`` is ``movement``; ``/reference/position_g`` is
  ``opt_pos`` rotated into frame g (m);
- attributes ``source`` (the citation), ``trial`` (its name, from ``info``
  or the file name) and ``info`` (the dataset's description).
"""

from __future__ import annotations

import os

import numpy as np

from fgtrack.errors import InputError
from fgtrack.rotations import quat_mul, quat_to_rot
from fgtrack.types import Recording, Reference, Setup

#: q_g_enu: frame g (x magnetic north, y west, z up) from ENU (x east, y north, z up).
Q_G_ENU = np.array([np.sqrt(0.5), 0.0, 0.0, -np.sqrt(0.5)])
#: The rate of the dataset's IMU (myon aktos-t) [Hz].
BROAD_RATE_HZ = 2000.0 / 7.0
#: Citation and licence, kept with every imported trial (the licence requires attribution).
SOURCE = ("BROAD: D. Laidig, M. Caruso, A. Cereatti, T. Seel, 'BROAD - A Benchmark for Robust Inertial "
          "Orientation Estimation', Data 6(7):72, 2021, doi:10.3390/data6070072 (data CC BY 4.0)")
#: The datasets of a trial: (name, columns); N is set by imu_gyr.
FIELDS = (("imu_gyr", 3), ("imu_acc", 3), ("imu_mag", 3), ("opt_quat", 4), ("movement", None))
OPTIONAL_FIELDS = (("opt_pos", 3),)
#: The IMU counts as still below this angular rate [rad/s] (gyro noise is ~0.01 rad/s)
#: for the earth-field level ...
STILL_RATE = 0.1
#: ... if there are at least this many seconds of it.
MIN_STILL_S = 1.0
# Largest deviation of an optical quaternion's norm from 1 that is rounding (renormalised).
_QUAT_ROUNDING = 1e-3
_HDF5_SIGNATURE = b"\x89HDF\r\n\x1a\n"
_MAT_SIGNATURE = b"MATLAB 5.0 MAT-file"
# A MATLAB v7.3 file is HDF5 behind a 512-byte header that starts with this.
_MAT73_SIGNATURE = b"MATLAB 7.3 MAT-file"


def read_broad(path) -> Recording:
    """Read a BROAD trial (``.hdf5`` or ``.mat``) as a trunk-only :class:`~fgtrack.types.Recording`.

    Parameters
    ----------
    path : str or os.PathLike

    Returns
    -------
    Recording
        See the module docstring for what each entry holds.

    Raises
    ------
    InputError
        If the file is missing, neither HDF5 nor a MATLAB file, or not a
        BROAD trial (a field missing, of the wrong shape or type, values not
        finite where they must be); the message names the field and ends with
        ``(in FILE)``.
    """
    path = os.fspath(path)
    fields, attrs = _load(path)
    try:
        return _recording(fields, attrs, os.path.splitext(os.path.basename(path))[0])
    except InputError as exc:
        raise InputError(f"{exc} (in {path})") from None


# --------------------------------------------------------------------------- file access


def _load(path: str) -> tuple[dict, dict]:
    """The trial's arrays and its ``sampling_rate`` and ``info``, from HDF5 or a MATLAB (v5 or v7.3) file."""
    if not os.path.exists(path):
        raise InputError(f"{path}: no such file")
    if os.path.isdir(path):
        raise InputError(f"{path}: is a directory, expected a BROAD trial (.hdf5 or .mat)")
    with open(path, "rb") as fh:
        head = fh.read(len(_MAT_SIGNATURE))
    if head.startswith(_HDF5_SIGNATURE) or head.startswith(_MAT73_SIGNATURE):
        return _load_hdf5(path)
    if head.startswith(_MAT_SIGNATURE):
        return _load_mat(path)
    raise InputError(f"{path}: not a BROAD trial (neither an HDF5 nor a MATLAB file)")


def _load_hdf5(path: str) -> tuple[dict, dict]:
    import h5py

    from fgtrack.recording import check_stored

    try:
        with h5py.File(path, "r") as f:
            datasets = {name: f[name] for name in f if isinstance(f[name], h5py.Dataset)}
            matlab = {name: _plain_text(ds.attrs["MATLAB_class"]) for name, ds in datasets.items()
                      if "MATLAB_class" in ds.attrs}
            for name, ds in datasets.items():  # each declared size against the storage the file holds
                check_stored(f"/{name}", ds)
            fields = {name: ds[()] for name, ds in datasets.items()}
            attrs = {k: f.attrs[k] for k in ("sampling_rate", "info") if k in f.attrs}
    except OSError as exc:
        raise InputError(f"{path}: truncated or corrupt HDF5 file ({exc})") from exc
    except InputError as exc:
        raise InputError(f"{exc} (in {path})") from None
    _require_trial(fields, path)
    if matlab:  # MATLAB v7.3: column-major arrays come back transposed, text as UTF-16 codes
        fields = {name: ("".join(map(chr, v.ravel())) if matlab.get(name) == "char" else np.asarray(v).T)
                  for name, v in fields.items()}
        attrs = {k: fields.pop(k) for k in ("sampling_rate", "info") if k in fields}
        fields = _matlab_vectors(fields)
    return fields, attrs


def _load_mat(path: str) -> tuple[dict, dict]:
    import scipy.io

    try:
        data = scipy.io.loadmat(path, squeeze_me=False)
    except (ValueError, TypeError, OSError) as exc:
        raise InputError(f"{path}: unreadable MATLAB file ({exc})") from exc
    data = {k: v for k, v in data.items() if not k.startswith("__")}
    _require_trial(data, path)
    attrs = {k: data.pop(k) for k in ("sampling_rate", "info") if k in data}
    return _matlab_vectors(data), attrs


def _matlab_vectors(fields: dict) -> dict:
    """MATLAB stores every array as at least 2-D: the (N,) ``movement`` comes back (1, N) or (N, 1)."""
    v = fields.get("movement")
    if v is not None and np.ndim(v) == 2 and 1 in np.shape(v):
        fields = {**fields, "movement": np.asarray(v).reshape(-1)}
    return fields


def _plain_text(value) -> str:
    return value.decode("ascii", errors="replace") if isinstance(value, (bytes, np.bytes_)) else str(value)


def _require_trial(fields: dict, path: str) -> None:
    names = [name for name, _ in FIELDS]
    if not any(name in fields for name in names):
        raise InputError(f"{path}: not a BROAD trial (none of {', '.join(names)})")


# --------------------------------------------------------------------------- conversion


def _recording(fields: dict, attrs: dict, stem: str) -> Recording:
    arrays = _checked_fields(fields)
    n = arrays["imu_gyr"].shape[0]
    rate = _sampling_rate(attrs)
    time = np.arange(n) / rate
    gyr, acc, mag = arrays["imu_gyr"], arrays["imu_acc"], arrays["imu_mag"]
    lost = np.isnan(gyr).all(axis=1) | np.isnan(acc).all(axis=1)   # a lost IMU sample is lost by both
    gyr, acc = (np.where(lost[:, None], np.nan, a) for a in (gyr, acc))
    info = _text(attrs.get("info", ""))
    reference = Reference(
        time=time.copy(), p_tb=None, q_bt=None,
        q_gb=quat_mul(Q_G_ENU, arrays["opt_quat"]),
        valid=arrays["movement"],
    )
    if "opt_pos" in arrays:
        reference.extra["position_g"] = arrays["opt_pos"] @ quat_to_rot(Q_G_ENU).T
    setup = Setup(mag_position=[[0.0, 0.0, 0.0]], magnet_position=None, magnet_moment=None,
                  earth_field_uT=earth_field_level(gyr, mag, rate), mag_unit="uT")
    return Recording(
        time=time, base_acc=acc, base_gyr=gyr, target_acc=None, target_gyr=None, mag=mag[:, None, :],
        setup=setup, reference=reference,
        attrs={"source": SOURCE, "trial": _trial_name(info, stem), "info": info},
    )


def _checked_fields(fields: dict) -> dict:
    """The trial's arrays as float (movement bool), shape-checked, with whole NaN rows only."""
    for name, _ in FIELDS:
        if name not in fields:
            raise InputError(f"{name}: missing, expected a BROAD trial's {', '.join(n for n, _ in FIELDS)}")
    out, n = {}, None
    for name, cols in FIELDS + OPTIONAL_FIELDS:
        if name not in fields:
            continue
        a = np.asarray(fields[name])
        expected = "(N,)" if cols is None else f"(N, {cols})"
        if not (a.ndim == 1 if cols is None else a.ndim == 2 and a.shape[1] == cols):
            raise InputError(f"{name}: shape {a.shape}, expected {expected}")
        if n is None:
            n = a.shape[0]
        elif a.shape[0] != n:
            raise InputError(f"{name}: shape {a.shape}, expected {expected} with N = {n} from imu_gyr")
        if cols is None:
            out[name] = _mask(name, a)
        elif a.dtype.kind not in "fiu":
            raise InputError(f"{name}: dtype {a.dtype}, expected numbers")
        else:
            out[name] = _whole_nan_rows(name, a.astype(float))
    if n < 2:
        raise InputError(f"imu_gyr: {n} samples, expected at least 2")
    out["opt_quat"] = _unit_rows(out["opt_quat"])
    return out


def _mask(name: str, a: np.ndarray) -> np.ndarray:
    if a.dtype.kind == "b":
        return a.astype(bool)
    if a.dtype.kind in "iu" and np.isin(a, (0, 1)).all():
        return a.astype(bool)
    raise InputError(f"{name}: dtype {a.dtype}, expected booleans")


def _whole_nan_rows(name: str, a: np.ndarray) -> np.ndarray:
    if np.isinf(a).any():
        i, j = np.argwhere(np.isinf(a))[0]
        raise InputError(f"{name}: {a[i, j]} at index ({i}, {j}), expected finite values or a row of NaN")
    partial = np.isnan(a).any(axis=1) & ~np.isnan(a).all(axis=1)
    if partial.any():
        raise InputError(f"{name}: partial NaN row at index {int(np.flatnonzero(partial)[0])}")
    return a


def _unit_rows(q: np.ndarray) -> np.ndarray:
    """Optical quaternions renormalised where they are unit up to rounding; anything else refused."""
    norm = np.linalg.norm(q, axis=1)
    bad = np.flatnonzero(np.abs(norm - 1.0) > _QUAT_ROUNDING)  # NaN rows compare False
    if bad.size:
        raise InputError(f"opt_quat: norm {norm[bad[0]]:.6g} at index {bad[0]}, expected unit quaternions")
    return q / norm[:, None]


def _sampling_rate(attrs: dict) -> float:
    if "sampling_rate" not in attrs:
        raise InputError("sampling_rate: missing (an attribute of the HDF5 file, a variable of the .mat file)")
    try:
        rate = float(np.asarray(attrs["sampling_rate"], dtype=float).reshape(()))
    except (TypeError, ValueError):
        raise InputError(f"sampling_rate: {attrs['sampling_rate']!r}, expected a number of Hz") from None
    if not np.isfinite(rate) or rate <= 0:
        raise InputError(f"sampling_rate: {rate!r}, expected a positive number of Hz")
    # The file states the rate rounded (285.714...): the IMU's clock runs at 2000/7 Hz exactly.
    return BROAD_RATE_HZ if abs(rate - BROAD_RATE_HZ) < 1e-3 else rate


def earth_field_level(gyr: np.ndarray, mag: np.ndarray, rate: float) -> float:
    """Median magnetometer norm while the IMU is still (the whole trial if it is still for under a second).

    Parameters
    ----------
    gyr : (N, 3) array, rad/s
    mag : (N, 3) array, uT
    rate : float, Hz

    Returns
    -------
    float, uT
    """
    norm = np.linalg.norm(mag, axis=1)
    with np.errstate(invalid="ignore"):
        still = (np.linalg.norm(gyr, axis=1) < STILL_RATE) & np.isfinite(norm)
    use = still if still.sum() >= MIN_STILL_S * rate else np.isfinite(norm)
    if not use.any():
        raise InputError("imu_mag: no finite sample")
    return float(np.median(norm[use]))


def _text(value) -> str:
    value = np.asarray(value).reshape(-1)[0] if np.ndim(value) else value
    if isinstance(value, (bytes, np.bytes_)):
        value = value.decode("utf-8", errors="replace")
    return str(value)


def _trial_name(info: str, stem: str) -> str:
    for line in info.splitlines():
        if line.startswith("Trial:"):
            return line[len("Trial:"):].strip() or stem
    return stem


__all__ = ["BROAD_RATE_HZ", "Q_G_ENU", "SOURCE", "earth_field_level", "read_broad"]
