"""Read, validate and write recording and estimate files (format version 1).

The file contract is ``recording-format.md`` ("fgtrack file formats"). Readers
validate everything and raise :class:`~fgtrack.errors.InputError` whose
message begins with the HDF5 path of the first problem (``"/base/gyr: shape
(10, 2), expected (N, 3)"``, ``"attrs format: ..."``) or, for problems with the
file itself, with the file system path. Messages about the contents end with
``" (in FILE)"`` so that a user of a command reading several files knows which
one is wrong.

Writers are atomic (a temporary file in the target's directory, then
:func:`os.replace`) and read the temporary file back through the same
validation before replacing, so they never leave a file a reader would reject.
"""

from __future__ import annotations

import dataclasses
import warnings
import os
import secrets
from typing import Callable

import h5py
import numpy as np

from fgtrack.errors import InputError
from fgtrack.types import DEFAULT_SIGMA, Estimate, Recording, Reference, Setup

RECORDING_FORMAT = "fgtrack-recording"
ESTIMATE_FORMAT = "fgtrack-estimate"
FORMAT_VERSION = 1
#: Values of the ``unit`` attribute of ``/mag``.
MAG_UNITS = ("normalized", "uT")
#: Largest accepted deviation of a quaternion's norm from 1.
QUAT_NORM_TOL = 1e-6

# (name, shape, kind, required in /setup). Shapes use N, L, M for the sizes
# set by /time, /setup/mag_position and /reference/time. "magnet": required
# when the recording has a /target, absent in a trunk-only recording.
_SETUP_SPEC = (
    ("mag_position", ("L", 3), "finite", True),
    ("mag_orientation", ("L", 4), "quaternion", False),
    ("magnet_position", (3,), "finite", "magnet"),
    ("magnet_orientation", (4,), "quaternion", "magnet-optional"),
    ("magnet_moment", (3,), "finite", "magnet"),
    ("earth_field_uT", (), "positive", True),
    ("gravity", (), "positive", False),
    ("mag_range", (), "positive", False),
)
_SENSOR_PATHS = ("/base/acc", "/base/gyr", "/target/acc", "/target/gyr")
_REFERENCE_CORE = ("time", "p_tb", "q_bt", "q_gb", "valid")
#: What a trunk-only recording's reference and estimate lack.
_RELATIVE_REFERENCE = ("p_tb", "q_bt")
_RELATIVE_ESTIMATE = ("p_tb", "v_tb", "q_bt")
_ESTIMATE_CORE = ("time", "p_tb", "v_tb", "q_bt", "q_gb", "earth_field", "cov/p_tb", "cov/q_gb")
_TRUNK_ONLY = "a trunk-only recording (no /target)"
_HDF5_SIGNATURE = b"\x89HDF\r\n\x1a\n"


# --------------------------------------------------------------------------- public API


def read_recording(path, check_units: bool = True) -> Recording:
    """Read and validate a recording file.

    Parameters
    ----------
    path : str or os.PathLike
    check_units : bool
        Also refuse values that cannot be in their stated unit (gyroscope in
        deg/s, accelerometer in g, mislabelled magnetometer unit) and warn
        (:class:`fgtrack.plausibility.UnitWarning`) about merely unusual ones;
        see :mod:`fgtrack.plausibility`. False turns the check off.

    Returns
    -------
    Recording
        ``setup.sigma`` holds every key of :data:`DEFAULT_SIGMA` (the file's
        value or the default); ``reference`` is None if the file has none. A
        file without ``/target`` is a trunk-only recording
        (``rec.trunk_only``): no target arrays, no magnet in the setup, no
        ``p_tb``/``q_bt`` in the reference.

    Raises
    ------
    InputError
        If the file is missing, not HDF5, anything in it breaks the format, or
        (with ``check_units``) its values cannot be in their stated units.
    """
    rec = _read_file(path, _recording_from_file)
    if check_units:
        from fgtrack.plausibility import check_units as _check

        try:
            _check(rec)
        except InputError as exc:
            raise InputError(f"{exc} (in {os.fspath(path)})") from None
    return rec


def write_recording(path, rec: Recording) -> None:
    """Write a recording file atomically.

    Optional entries (``/setup/mag_range``, ``/setup/sigma/*``, ``/reference``)
    are written only when ``rec`` has them; ``rec.attrs`` become file attributes.

    Raises
    ------
    InputError
        If ``rec`` would make an invalid file (nothing is written then).
    """
    _write_atomically(path, lambda f: _fill_recording(f, rec), _recording_from_file)


def read_estimate(path) -> Estimate:
    """Read and validate an estimate file (finite everywhere, unit quaternions).

    An estimate without ``/p_tb``, ``/v_tb`` and ``/q_bt`` is a trunk-only
    estimate (``est.trunk_only``); ``/cov/p_tb`` and ``/cov/q_gb`` are
    optional, finite, symmetric covariances with non-negative variances.

    Raises
    ------
    InputError
        If the file is missing, not HDF5, or anything in it breaks the format.
    """
    return _read_file(path, _estimate_from_file)


def write_estimate(path, est: Estimate) -> None:
    """Write an estimate file atomically; ``est.extra`` entries become datasets under their names.

    Raises
    ------
    InputError
        If ``est`` would make an invalid file (nothing is written then).
    """
    _write_atomically(path, lambda f: _fill_estimate(f, est), _estimate_from_file)


# --------------------------------------------------------------------------- file handling


def _read_file(path, parse: Callable[[h5py.File], object]):
    path = os.fspath(path)
    f = _open_for_reading(path)
    try:
        with f:
            return parse(f)
    except InputError as exc:
        exc.args = (f"{exc} (in {path})",)
        raise
    except OSError as exc:  # the superblock was fine but data blocks are not
        raise InputError(f"{path}: truncated or corrupt HDF5 file ({exc})") from exc


def _open_for_reading(path: str) -> h5py.File:
    if not os.path.exists(path):
        raise InputError(f"{path}: no such file")
    if os.path.isdir(path):
        raise InputError(f"{path}: is a directory, expected an HDF5 file")
    try:
        return h5py.File(path, "r")
    except OSError as exc:
        raise InputError(f"{path}: {_open_problem(path, exc)}") from exc


def _open_problem(path: str, exc: OSError) -> str:
    """Why h5py could not open ``path``, in words a user can act on."""
    try:
        with open(path, "rb") as fh:
            head = fh.read(len(_HDF5_SIGNATURE))
    except OSError as err:
        return os.strerror(err.errno) if err.errno else str(err)
    if head == _HDF5_SIGNATURE:  # h5py's text says what is wrong (e.g. "truncated file: eof = ...")
        return f"truncated or corrupt HDF5 file ({exc})"
    return "not an HDF5 file"


def _write_atomically(path, fill: Callable[[h5py.File], None], check: Callable[[h5py.File], object]) -> None:
    """Create ``path`` through a temporary file: fill it, validate it, then rename.

    The temporary file sits in the target's directory so that ``os.replace`` is
    a rename on one file system; it is removed on any exception, including
    KeyboardInterrupt, and an existing ``path`` stays untouched then.
    """
    path = os.fspath(path)
    if os.path.isdir(path):
        raise InputError(f"{path}: is a directory")
    directory, name = os.path.split(os.path.abspath(path))
    tmp = os.path.join(directory, f".{name}.{secrets.token_hex(4)}.tmp")
    try:
        f = h5py.File(tmp, "x")  # "x": never clobber a file of the same (random) name
    except OSError as exc:
        reason = os.strerror(exc.errno) if exc.errno else "cannot create a file in its directory"
        raise InputError(f"{path}: cannot write ({reason})") from exc
    try:
        with f:
            fill(f)
        with h5py.File(tmp, "r") as f:
            check(f)
        os.replace(tmp, path)
    except InputError as exc:
        _remove(tmp)
        exc.args = (f"{exc} (refusing to write {path})",)
        raise
    except BaseException:
        _remove(tmp)
        raise


def _remove(path: str) -> None:
    try:
        os.remove(path)
    except FileNotFoundError:
        pass


# --------------------------------------------------------------------------- validation helpers


class _Sizes:
    """Array sizes (N, L, M) fixed by the first dataset that has them, and where from."""

    def __init__(self):
        self.value = {}
        self.origin = {}

    def bind(self, name, value, origin):
        self.value[name] = value
        self.origin[name] = origin


def _shape_str(spec) -> str:
    items = [str(s) for s in spec]
    return "(" + ", ".join(items) + ("," if len(items) == 1 else "") + ")"


def _check_shape(path: str, shape: tuple, specs: list, sizes: _Sizes) -> None:
    """Check ``shape`` against alternatives ``specs`` (tuples of ints and size names).

    A size name not yet known is bound by the first spec that fits.
    """
    mismatch = None
    for spec in specs:
        if len(shape) != len(spec) or any(isinstance(s, int) and s != d for s, d in zip(spec, shape)):
            continue
        wrong = [s for s, d in zip(spec, shape) if isinstance(s, str) and sizes.value.get(s, d) != d]
        if not wrong:
            for s, d in zip(spec, shape):
                if isinstance(s, str) and s not in sizes.value:
                    sizes.bind(s, d, path)
            return
        mismatch = wrong[0]
    expected = " or ".join(_shape_str(s) for s in specs)
    if mismatch is not None:
        expected += f" with {mismatch} = {sizes.value[mismatch]} from {sizes.origin[mismatch]}"
    raise InputError(f"{path}: shape {shape}, expected {expected}")


def _dataset(f: h5py.File, path: str, required: bool = True) -> h5py.Dataset | None:
    obj = f.get(path)
    if obj is None:
        if required:
            raise InputError(f"{path}: missing")
        return None
    if not isinstance(obj, h5py.Dataset):
        raise InputError(f"{path}: is a group, expected a dataset")
    return obj


def _read_numeric(f, path: str, specs, sizes: _Sizes, required: bool = True) -> np.ndarray | None:
    """A numeric dataset as a float array, shape- and storage-checked before it is read; None if absent."""
    ds = _dataset(f, path, required)
    if ds is None:
        return None
    if ds.dtype.kind not in "fiu":
        raise InputError(f"{path}: dtype {ds.dtype}, expected numbers")
    _check_shape(path, ds.shape, specs if isinstance(specs, list) else [specs], sizes)
    check_stored(path, ds)
    return np.asarray(ds[()], dtype=float)


#: Largest accepted ratio of a chunked dataset's declared bytes to the bytes the file stores for
#: it: deflate (gzip, HDF5's usual filter) cannot compress more than 1032:1 (a mask of long runs
#: reaches several hundred), so this bounds what a reader allocates to about a thousand times the file.
MAX_COMPRESSION_RATIO = 1100


def check_stored(path: str, ds: h5py.Dataset) -> None:
    """Refuse a dataset whose declared size the file does not really hold, from its metadata alone.

    HDF5 lets a dataset declare any shape: chunks never written read as the
    fill value, so a small file can declare billions of samples and make a
    reader allocate them. Here a dataset must store every chunk its shape
    needs, at most :data:`MAX_COMPRESSION_RATIO` times smaller than its
    declared size; a contiguous one must be allocated whole inside the file;
    external and virtual storage (data outside the file) is refused.

    Raises
    ------
    InputError
        Naming ``path``, the declared size and what the file stores.
    """
    nbytes = int(np.prod(ds.shape, dtype=object)) * ds.dtype.itemsize if ds.shape else ds.dtype.itemsize
    declared = f"declares shape {ds.shape} ({nbytes} bytes)"
    if ds.is_virtual or ds.id.get_create_plist().get_external_count() > 0:
        raise InputError(f"{path}: {declared} stored outside the file (virtual or external), not supported")
    if nbytes == 0:
        return
    stored = ds.id.get_storage_size()
    if ds.chunks is not None:
        needed = int(np.prod([-(-n // c) for n, c in zip(ds.shape, ds.chunks)], dtype=object))
        have = ds.id.get_num_chunks()
        if have < needed:
            raise InputError(f"{path}: {declared} but the file stores only {have} of its {needed} chunks")
        if nbytes > MAX_COMPRESSION_RATIO * stored:
            raise InputError(f"{path}: {declared} but the file stores only {stored} bytes for it")
        return
    if ds.id.get_create_plist().get_layout() == h5py.h5d.COMPACT:  # data in the header, already read
        if stored < nbytes:
            raise InputError(f"{path}: {declared} but the file stores only {stored} bytes for it")
        return
    offset = ds.id.get_offset()
    if offset is None:
        raise InputError(f"{path}: {declared} but the file stores no data for it")
    file_size = ds.file.id.get_filesize()
    if stored < nbytes or offset + nbytes > file_size:
        raise InputError(f"{path}: {declared} at byte {offset}, beyond the file's {file_size} bytes "
                         "(truncated or corrupt)")


def _index_str(index) -> str:
    index = tuple(int(i) for i in index)
    return str(index[0]) if len(index) == 1 else str(index)


def _check_finite(path: str, a: np.ndarray) -> None:
    bad = ~np.isfinite(a)
    if bad.any():
        index = np.argwhere(bad)[0]
        raise InputError(f"{path}: {a[tuple(index)]} at index {_index_str(index)}, expected finite values")


def _missing_rows(path: str, a: np.ndarray) -> np.ndarray:
    """Mask of missing samples (rows of NaN along the last axis); anything else non-finite is an error.

    Returns
    -------
    bool array, ``a.shape[:-1]``
    """
    if np.isinf(a).any():
        index = np.argwhere(np.isinf(a))[0]
        raise InputError(
            f"{path}: {a[tuple(index)]} at index {_index_str(index)}, expected finite values or a row of NaN"
        )
    nan = np.isnan(a)
    missing = nan.all(axis=-1)
    partial = nan.any(axis=-1) & ~missing
    if partial.any():
        index = np.argwhere(partial)[0]
        raise InputError(
            f"{path}: partial NaN row at index {_index_str(index)} (a missing sample must be a whole row of NaN)"
        )
    return missing


def _check_time(path: str, t: np.ndarray, min_samples: int) -> None:
    if t.shape[0] < min_samples:
        raise InputError(f"{path}: {t.shape[0]} samples, expected at least {min_samples}")
    _check_finite(path, t)
    step = np.diff(t)
    bad = np.flatnonzero(step <= 0)
    if bad.size:
        i = int(bad[0]) + 1
        what = (f"duplicated time {t[i]:.9g} s" if step[i - 1] == 0
                else f"decreasing: {t[i]:.9g} s after {t[i - 1]:.9g} s")
        raise InputError(f"{path}: not strictly increasing at index {i} ({what})")


def _check_unit_quaternions(path: str, q: np.ndarray) -> None:
    """``q`` (..., 4), finite, must have norm 1 within :data:`QUAT_NORM_TOL`."""
    _check_finite(path, q)
    norm = np.linalg.norm(q, axis=-1)
    bad = np.abs(norm - 1.0) > QUAT_NORM_TOL
    if bad.any():
        index = np.argwhere(bad)[0] if q.ndim > 1 else ()
        where = f" at index {_index_str(index)}" if q.ndim > 1 else ""
        raise InputError(f"{path}: not a unit quaternion{where} (norm {norm[tuple(index)]:.9g})")


def _check_value(path: str, a: np.ndarray, kind: str):
    """Apply the check ``kind`` ("finite", "quaternion", "positive"); return the value to store."""
    if kind == "quaternion":
        _check_unit_quaternions(path, a)
        return a
    _check_finite(path, a)
    if kind == "positive":
        if not a > 0:
            raise InputError(f"{path}: {float(a):.9g}, expected a positive number")
        return float(a)
    return a


def _read_checked(f, path, specs, kind, sizes, required=True):
    a = _read_numeric(f, path, specs, sizes, required)
    return None if a is None else _check_value(path, a, kind)


def _check_members(f, group: str, allowed) -> None:
    """Warn about entries of ``group`` that the format does not define, and ignore them.

    Other tools may add entries of their own; a warning still shows a typo.
    """
    for name in f[group]:
        if name not in allowed:
            warnings.warn(f"{group}/{name}: unknown entry ignored, expected one of {', '.join(allowed)}",
                          stacklevel=2)


def _group(f, path: str, required: bool) -> h5py.Group | None:
    obj = f.get(path)
    if obj is None:
        if required:
            raise InputError(f"{path}: missing")
        return None
    if not isinstance(obj, h5py.Group):
        raise InputError(f"{path}: is a dataset, expected a group")
    return obj


def _plain(value):
    """An HDF5 attribute or scalar dataset value as a plain Python value (str, int, float, bool) or array."""
    if isinstance(value, (bytes, np.bytes_)):
        return value.decode("utf-8", errors="replace")
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray) and value.dtype.kind in "OS":
        return np.array([_plain(v) for v in value.ravel()], dtype=object).reshape(value.shape)
    return value


def _check_format(f: h5py.File, expected: str) -> None:
    fmt = _plain(f.attrs.get("format"))
    if fmt is None:
        raise InputError(f"attrs format: missing, expected {expected!r}")
    if not isinstance(fmt, str) or fmt != expected:
        raise InputError(f"attrs format: {fmt!r}, expected {expected!r}")
    version = _plain(f.attrs.get("format_version"))
    if version is None:
        raise InputError(f"attrs format_version: missing, expected {FORMAT_VERSION}")
    if isinstance(version, (bool, str, np.ndarray)) or version != FORMAT_VERSION:
        raise InputError(f"attrs format_version: {version!r}, expected {FORMAT_VERSION}")


def _other_attrs(f: h5py.File, reserved) -> dict:
    return {k: _plain(v) for k, v in f.attrs.items() if k not in reserved}


def _read_extra(group: h5py.Group, skip) -> dict:
    """Every dataset under ``group`` except ``skip`` (names and group prefixes), by relative name."""
    extra = {}

    def visit(name, obj):
        if isinstance(obj, h5py.Dataset) and not any(name == s or name.startswith(s + "/") for s in skip):
            check_stored(obj.name, obj)
            extra[name] = _plain(obj.asstr()[()] if h5py.check_string_dtype(obj.dtype) else obj[()])

    group.visititems(visit)
    return extra


# --------------------------------------------------------------------------- recording reader


def _recording_from_file(f: h5py.File) -> Recording:
    _check_format(f, RECORDING_FORMAT)
    trunk_only = _group(f, "/target", required=False) is None
    sizes = _Sizes()
    time = _read_numeric(f, "/time", ("N",), sizes)
    _check_time("/time", time, min_samples=2)
    values = _read_setup_values(f, "/setup", sizes, required=True, trunk_only=trunk_only)
    values["sigma"] = _read_sigma(f, sizes)
    if trunk_only:  # no magnet, so no uncertainty of one
        values["sigma"] = {k: v for k, v in values["sigma"].items() if not k.startswith("magnet_")}
    imu = _read_imus(f, sizes, trunk_only)
    mag, unit = _read_mag(f, sizes)
    setup = Setup(mag_unit=unit, **{"magnet_position": None, "magnet_moment": None, **values})
    return Recording(
        time=time, mag=mag, setup=setup, **imu,
        reference=_read_reference(f, sizes, setup, trunk_only),
        attrs=_other_attrs(f, ("format", "format_version")),
    )


def _read_setup_values(f, group: str, sizes: _Sizes, required: bool, trunk_only: bool) -> dict:
    """Setup entries under ``group`` as Setup keyword arguments; absent optional entries are left out.

    ``required=False`` (``/reference/setup``) makes every entry optional. In a
    trunk-only recording the magnet entries must be absent.
    """
    _group(f, group, required=True)
    allowed = [name for name, *_ in _SETUP_SPEC] + (["sigma"] if group == "/setup" else [])
    _check_members(f, group, allowed)
    values = {}
    for name, spec, kind, needed in _SETUP_SPEC:
        path = f"{group}/{name}"
        if isinstance(needed, str) and trunk_only:
            if path.lstrip("/") in f:
                raise InputError(f"{path}: present in {_TRUNK_ONLY}; a magnet needs a hand unit")
            continue
        value = _read_checked(f, path, spec, kind, sizes, required and needed is not False
                              and needed != "magnet-optional")
        if value is not None:
            values[name] = value
    if "L" in sizes.value and sizes.value["L"] < 1:
        raise InputError(f"{group}/mag_position: shape (0, 3), expected at least one magnetometer")
    return values


def _read_sigma(f, sizes: _Sizes) -> dict:
    """``/setup/sigma/*`` with :data:`DEFAULT_SIGMA` for missing keys."""
    sigma = dict(DEFAULT_SIGMA)
    if _group(f, "/setup/sigma", required=False) is None:
        return sigma
    _check_members(f, "/setup/sigma", list(DEFAULT_SIGMA) + ["mag_map"])
    if "mag_map" in f["/setup/sigma"]:
        sigma["mag_map"] = _read_mag_map(f, sizes)
    for key in (k for k in f["/setup/sigma"] if k in DEFAULT_SIGMA):
        path = f"/setup/sigma/{key}"
        specs = [(), ("L",)] if key.startswith("mag_") else [()]
        value = _read_numeric(f, path, specs, sizes)
        _check_finite(path, value)
        if (value < 0).any():
            raise InputError(f"{path}: {value.min():.9g}, expected non-negative values")
        sigma[key] = float(value) if value.ndim == 0 else value
    return sigma


def _read_mag_map(f, sizes: _Sizes) -> np.ndarray:
    """``/setup/sigma/mag_map`` (L, 3, 3): positive, finite (a zero sigma would be an infinite prior weight)."""
    path = "/setup/sigma/mag_map"
    value = _read_numeric(f, path, ("L", 3, 3), sizes)
    _check_finite(path, value)
    if not np.all(value > 0):
        index = np.argwhere(~(value > 0))[0]
        raise InputError(f"{path}: {value[tuple(index)]:.9g} at index {_index_str(index)}, expected positive values")
    return value


def _read_imus(f, sizes: _Sizes, trunk_only: bool) -> dict:
    """The IMU arrays as Recording keyword arguments, with each unit's missing rows consistent.

    A trunk-only recording has ``target_acc = target_gyr = None``.
    """
    arrays, missing = {"/target/acc": None, "/target/gyr": None}, {}
    units = (("/base/acc", "/base/gyr"),) + (() if trunk_only else (("/target/acc", "/target/gyr"),))
    for path in sum(units, ()):
        arrays[path] = _read_numeric(f, path, ("N", 3), sizes)
        missing[path] = _missing_rows(path, arrays[path])
    for acc, gyr in units:
        differ = np.flatnonzero(missing[acc] != missing[gyr])
        if differ.size:
            i = int(differ[0])
            nan, finite = (acc, gyr) if missing[acc][i] else (gyr, acc)
            raise InputError(
                f"{nan}: row {i} is NaN but {finite} row {i} is not "
                "(a missing sample is a row of NaN in every array of its unit)"
            )
    return {path.strip("/").replace("/", "_"): a for path, a in arrays.items()}


def _read_mag(f, sizes: _Sizes) -> tuple[np.ndarray, str]:
    mag = _read_numeric(f, "/mag", ("N", "L", 3), sizes)
    _missing_rows("/mag", mag)
    unit = _plain(f["/mag"].attrs.get("unit"))
    expected = " or ".join(repr(u) for u in MAG_UNITS)
    if unit is None:
        raise InputError(f"/mag: attribute unit missing, expected {expected}")
    if not isinstance(unit, str) or unit not in MAG_UNITS:
        raise InputError(f"/mag: attribute unit {unit!r} unknown, expected {expected}")
    return mag, unit


def _read_reference_quaternions(f, path: str, sizes: _Sizes) -> np.ndarray:
    q = _read_numeric(f, path, ("M", 4), sizes)
    present = ~_missing_rows(path, q)
    rows = np.flatnonzero(present)
    try:
        _check_unit_quaternions(path, q[present])
    except InputError as exc:  # name the row of the whole array, not of the subset
        bad = rows[np.abs(np.linalg.norm(q[present], axis=-1) - 1.0) > QUAT_NORM_TOL][0]
        raise InputError(f"{path}: not a unit quaternion at index {bad} "
                         f"(norm {np.linalg.norm(q[bad]):.9g})") from exc
    return q


def _read_reference(f, sizes: _Sizes, setup: Setup, trunk_only: bool) -> Reference | None:
    if _group(f, "/reference", required=False) is None:
        return None
    time = _read_numeric(f, "/reference/time", ("M",), sizes)
    _check_time("/reference/time", time, min_samples=1)
    # An optical reference loses markers: a missing sample is a row of NaN, as for the sensors.
    p_tb = q_bt = None
    if trunk_only:
        for name in _RELATIVE_REFERENCE:
            if f"reference/{name}" in f:
                raise InputError(f"/reference/{name}: present in {_TRUNK_ONLY}, expected only /reference/q_gb")
    else:
        p_tb = _read_numeric(f, "/reference/p_tb", ("M", 3), sizes)
        _missing_rows("/reference/p_tb", p_tb)
        q_bt = _read_reference_quaternions(f, "/reference/q_bt", sizes)
    q_gb = _read_reference_quaternions(f, "/reference/q_gb", sizes)
    true_setup = None
    if _group(f, "/reference/setup", required=False) is not None:
        values = _read_setup_values(f, "/reference/setup", sizes, required=False, trunk_only=trunk_only)
        true_setup = dataclasses.replace(setup, sigma=dict(setup.sigma), **values)
    return Reference(
        time=time, p_tb=p_tb, q_bt=q_bt, q_gb=q_gb, setup=true_setup,
        extra=_read_extra(f["/reference"], skip=_REFERENCE_CORE + ("setup",)),
        valid=_read_valid(f, "/reference/valid", sizes),
    )


def _read_valid(f, path: str, sizes: _Sizes) -> np.ndarray | None:
    """An optional (M,) mask: booleans, or integers 0 and 1 (as MATLAB and some tools write them)."""
    ds = _dataset(f, path, required=False)
    if ds is None:
        return None
    if ds.dtype.kind not in "biu":
        raise InputError(f"{path}: dtype {ds.dtype}, expected booleans")
    _check_shape(path, ds.shape, [("M",)], sizes)
    a = np.asarray(ds[()])
    if a.dtype.kind != "b":
        bad = np.flatnonzero((a != 0) & (a != 1))
        if bad.size:
            raise InputError(f"{path}: {a[bad[0]]} at index {bad[0]}, expected booleans (0 or 1)")
    return a.astype(bool)


# --------------------------------------------------------------------------- estimate reader


def _estimate_from_file(f: h5py.File) -> Estimate:
    _check_format(f, ESTIMATE_FORMAT)
    method = _plain(f.attrs.get("method"))
    if not isinstance(method, str) or not method:
        found = "missing" if method is None else repr(method)
        raise InputError(f"attrs method: {found}, expected a name such as 'ekf'")
    sizes = _Sizes()
    time = _read_numeric(f, "/time", ("N",), sizes)
    _check_time("/time", time, min_samples=1)
    # A trunk-only estimate has none of /p_tb, /v_tb, /q_bt; any other has all three.
    relative = any(name in f for name in _RELATIVE_ESTIMATE)
    if not relative and "cov/p_tb" in f:
        raise InputError("/cov/p_tb: present without /p_tb (a trunk-only estimate has no relative position)")
    return Estimate(
        time=time,
        p_tb=_read_checked(f, "/p_tb", ("N", 3), "finite", sizes, required=relative),
        v_tb=_read_checked(f, "/v_tb", ("N", 3), "finite", sizes, required=relative),
        q_bt=_read_checked(f, "/q_bt", ("N", 4), "quaternion", sizes, required=relative),
        q_gb=_read_checked(f, "/q_gb", ("N", 4), "quaternion", sizes),
        method=method,
        earth_field=_read_checked(f, "/earth_field", [("N", 3), (3,)], "finite", sizes),
        cov_p_tb=_read_covariance(f, "/cov/p_tb", sizes),
        cov_q_gb=_read_covariance(f, "/cov/q_gb", sizes),
        extra=_read_extra(f, skip=_ESTIMATE_CORE),
        attrs=_other_attrs(f, ("format", "format_version", "method")),
    )


def _read_covariance(f, path: str, sizes: _Sizes) -> np.ndarray | None:
    """An optional (N, 3, 3) covariance: finite, symmetric, non-negative diagonal."""
    cov = _read_checked(f, path, ("N", 3, 3), "finite", sizes, required=False)
    if cov is None:
        return None
    diag = np.diagonal(cov, axis1=-2, axis2=-1)
    if (diag < 0).any():
        index = np.argwhere(diag < 0)[0]
        raise InputError(f"{path}: variance {diag[tuple(index)]:.9g} at index {_index_str(index)}, "
                         "expected non-negative values")
    asym = np.abs(cov - np.swapaxes(cov, -1, -2)).max(axis=(-2, -1))
    scale = np.abs(cov).max(axis=(-2, -1))
    bad = np.flatnonzero(asym > 1e-6 * np.maximum(scale, np.finfo(float).tiny))
    if bad.size:
        raise InputError(f"{path}: not symmetric at index {bad[0]}")
    return cov


# --------------------------------------------------------------------------- writers


def _put(f: h5py.File, name: str, value) -> None:
    """A plain (uncompressed, for speed) float64 dataset."""
    f.create_dataset(name, data=np.asarray(value, dtype=float))


def _put_any(f: h5py.File, name: str, value) -> None:
    """A dataset of whatever numpy makes of ``value`` (numbers, strings); name clashes are InputError."""
    if isinstance(value, str):
        data = value
    else:
        data = np.asarray(value)
        if data.dtype.kind == "U":
            data = data.astype(object)
        elif data.dtype.kind not in "biufS" and data.dtype != object:
            raise InputError(f"/{name}: {type(value).__name__} cannot be stored as a dataset")
    try:
        f.create_dataset(name, data=data)
    except (TypeError, ValueError) as exc:
        raise InputError(f"/{name}: cannot be written ({exc})") from exc


def _put_attrs(f: h5py.File, attrs: dict, reserved) -> None:
    for key, value in attrs.items():
        if key in reserved:
            raise InputError(f"attrs {key}: reserved by the format, not a free attribute")
        if value is None or isinstance(value, (dict, set)):
            raise InputError(
                f"attrs {key}: {type(value).__name__} cannot be stored (use a string, number or numeric array)"
            )
        try:
            f.attrs[key] = value
        except (TypeError, ValueError) as exc:
            raise InputError(f"attrs {key}: cannot be stored ({exc})") from exc


def _fill_recording(f: h5py.File, rec: Recording) -> None:
    f.attrs["format"] = RECORDING_FORMAT
    f.attrs["format_version"] = FORMAT_VERSION
    _put_attrs(f, rec.attrs, reserved=("format", "format_version"))
    _put(f, "time", rec.time)
    _put(f, "base/acc", rec.base_acc)
    _put(f, "base/gyr", rec.base_gyr)
    if not rec.trunk_only:
        _put(f, "target/acc", rec.target_acc)
        _put(f, "target/gyr", rec.target_gyr)
    _put(f, "mag", rec.mag)
    f["mag"].attrs["unit"] = rec.setup.mag_unit
    _fill_setup(f, "setup", rec.setup)
    for key, value in rec.setup.sigma.items():
        if rec.setup.has_magnet or not key.startswith("magnet_"):
            _put(f, f"setup/sigma/{key}", value)
    if rec.reference is not None:
        _fill_reference(f, rec.reference)


def _fill_setup(f: h5py.File, group: str, setup: Setup) -> None:
    f.require_group(group)
    for name, *_ in _SETUP_SPEC:
        value = getattr(setup, name)
        if value is not None:
            _put(f, f"{group}/{name}", value)


def _fill_reference(f: h5py.File, ref: Reference) -> None:
    f.require_group("reference")
    for name in _REFERENCE_CORE:
        value = getattr(ref, name)
        if name == "valid" and value is not None:
            f.create_dataset("reference/valid", data=np.asarray(value, dtype=bool))
        elif value is not None:
            _put(f, f"reference/{name}", value)
    if ref.setup is not None:
        _fill_setup(f, "reference/setup", ref.setup)
    for name, value in ref.extra.items():
        if name in _REFERENCE_CORE or name == "setup" or name.startswith("setup/"):
            raise InputError(f"/reference/{name}: Reference.extra entry clashes with a format entry")
        _put_any(f, f"reference/{name}", value)


def _fill_estimate(f: h5py.File, est: Estimate) -> None:
    f.attrs["format"] = ESTIMATE_FORMAT
    f.attrs["format_version"] = FORMAT_VERSION
    f.attrs["method"] = est.method
    _put_attrs(f, est.attrs, reserved=("format", "format_version", "method"))
    for name in ("time", "p_tb", "v_tb", "q_bt", "q_gb", "earth_field"):
        if getattr(est, name) is not None:
            _put(f, name, getattr(est, name))
    for name in ("p_tb", "q_gb"):
        if getattr(est, f"cov_{name}") is not None:
            _put(f, f"cov/{name}", getattr(est, f"cov_{name}"))
    for name, value in est.extra.items():
        if any(name == s or name.startswith(s + "/") for s in _ESTIMATE_CORE):
            raise InputError(f"/{name}: Estimate.extra entry clashes with a format entry")
        _put_any(f, name, value)


__all__ = [
    "ESTIMATE_FORMAT", "FORMAT_VERSION", "MAG_UNITS", "QUAT_NORM_TOL",
    "RECORDING_FORMAT", "read_estimate", "read_recording", "write_estimate", "write_recording",
]
