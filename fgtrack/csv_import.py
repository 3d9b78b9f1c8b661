"""Import CSV/TSV exports of IMUs and magnetometer boards into a recording (``fgtrack import csv``).

An import configuration (TOML, see ``docs/import.md``) names each device's
files, columns, units, time column and clock, and the setup file
(:mod:`fgtrack.setup_file`). The devices are brought onto one time base, the
base IMU's samples:

- the base IMU's own lost packets (a step of k periods in its time column)
  become k - 1 rows of NaN at the nominal times, never filled; a gap longer
  than ``max_gap_s`` is refused;
- every other device is mapped onto the base clock (``clock = "base"``, a
  given offset and drift, or ``"estimate"``: :func:`fgtrack.clock_alignment.align_board`)
  and interpolated (cubic Hermite) onto the base's times; a base time that falls
  between two samples of the device more than 1.5 of its periods apart, or
  outside its log, is a NaN row of that device (a time at one of its samples,
  within the clocks' rounding, keeps it);
- magnetometer readings are converted to microtesla, calibrated (the setup's
  calibration file, :mod:`fgtrack.mag_calibration`) and written in the setup's unit.
"""

from __future__ import annotations

import csv
import io
import math
import os
from array import array
from dataclasses import dataclass, field

import numpy as np

from fgtrack.errors import InputError
from fgtrack.files import write_text_atomically
from fgtrack.types import setup_sigma
from fgtrack.setup_file import read_setup_file
from fgtrack.toml_config import Table, read_toml
from fgtrack.types import Recording

#: Standard gravity [m/s^2]: the "g" of accelerometer exports.
STANDARD_GRAVITY = 9.80665
GYR_UNITS = {"rad/s": 1.0, "deg/s": math.pi / 180.0}
ACC_UNITS = {"m/s^2": 1.0, "m/s2": 1.0, "g": STANDARD_GRAVITY}
#: Magnetometer units in microtesla ("normalized": times the setup's earth field; "counts": times uT_per_count).
MAG_UNITS_UT = {"uT": 1.0, "nT": 1e-3, "mG": 0.1, "gauss": 100.0, "T": 1e6, "normalized": None, "counts": None}
TIME_UNITS = {"s": 1.0, "ms": 1e-3, "us": 1e-6, "ns": 1e-9}
DELIMITERS = {",": ",", "\t": "\t", "tab": "\t", ";": ";", " ": " ", "whitespace": " "}
#: Default of ``max_gap_s``: the longest loss of the base IMU accepted.
DEFAULT_MAX_GAP_S = 5.0
#: A step of the base IMU's time column this far from a whole number of periods is a timing error.
PERIOD_TOLERANCE = 0.25
#: Times within this many periods of a straight line (rounded timestamps of a regular clock) become the line.
REGULAR_CLOCK_TOLERANCE = 0.1


@dataclass
class DeviceLog:
    """One device's samples on its own clock, in SI units (rad/s, m/s^2, uT).

    Attributes
    ----------
    name : str
    time : (n,) array, s
    arrays : dict of (n, 3) arrays
        ``acc``, ``gyr`` and ``mag0``, ``mag1``, ... as present.
    clock : str or dict
        ``"base"``, ``"estimate"`` or ``{"offset": s, "drift": dimensionless}``.
    orientation : str or None
        Boards: ``"setup"`` (keep the setup's q_bl) or ``"estimate"`` (from the clock's alignment).
    """

    name: str
    time: np.ndarray
    arrays: dict
    clock: object = "base"
    source: str = ""
    orientation: str | None = None


@dataclass
class ImportResult:
    """A recording and what the import did (printed by the CLI).

    Attributes
    ----------
    recording : Recording
    report : list of str
    alignments : dict
        Device name -> :class:`fgtrack.clock_alignment.BoardAlignment` where the clock was estimated.
    """

    recording: Recording
    report: list = field(default_factory=list)
    alignments: dict = field(default_factory=dict)


# --------------------------------------------------------------------------- reading delimited text


def _open_text(path: str):
    if not os.path.isfile(path):
        raise InputError(f"{path}: no such file")
    with open(path, "rb") as fh:
        head = fh.read(4096)
    if b"\x00" in head:
        raise InputError(f"{path}: binary data, expected a text export (CSV/TSV)")
    return open(path, "r", encoding="utf-8", errors="strict", newline="")


def _split(line: str, delimiter: str) -> list[str]:
    if delimiter == " ":
        return line.split()
    return next(csv.reader(io.StringIO(line), delimiter=delimiter))


def _guess_delimiter(line: str) -> str:
    for d in ("\t", ",", ";"):
        if d in line:
            return d
    return " "


def read_columns(path: str, columns: list[str], delimiter: str | None, comment: str | None,
                 header_row: int | None, names: list[str] | None = None) -> dict:
    """The named numeric columns of a delimited text file, streamed line by line.

    Memory is 8 bytes per value of the columns asked for (below the file's size, each value
    taking at least two characters there);
    an empty field reads as NaN (a lost sample).

    Parameters
    ----------
    path : str
    columns : list of str
        Column names (from the header row or ``names``).
    delimiter : str or None
        None: guessed from the header (tab, comma, semicolon, else whitespace).
    comment : str or None
        Lines starting with it are skipped.
    header_row : int or None
        Index among the non-comment lines of the line holding the names
        (0: the first); None: no header, ``names`` give them.
    names : list of str or None

    Returns
    -------
    dict of (n,) float arrays

    Raises
    ------
    InputError
        Naming the file and line: a missing column, a row too short, a field that is no number.
    """
    out = {c: array("d") for c in columns}  # 8 bytes a value: memory below the file's own size
    with _open_text(path) as fh:
        index = None
        content = -1
        try:
            for lineno, line in enumerate(fh, start=1):
                stripped = line.strip()
                if not stripped or (comment and stripped.startswith(comment)):
                    continue
                content += 1
                if index is None:
                    if delimiter is None:
                        delimiter = _guess_delimiter(stripped)
                    if header_row is not None and content < header_row:
                        continue
                    if header_row is not None:
                        header = [h.strip() for h in _split(stripped, delimiter)]
                    else:
                        header = list(names or [])
                    missing = [c for c in columns if c not in header]
                    if missing:
                        where = f"line {lineno}" if header_row is not None else "names"
                        raise InputError(f"{path}: {where}: no column {missing[0]!r} (columns: {', '.join(header)})")
                    index = [header.index(c) for c in columns]
                    need = max(index) + 1
                    if header_row is not None:
                        continue
                fields = _split(stripped, delimiter)
                if len(fields) < need:
                    raise InputError(f"{path}: line {lineno}: {len(fields)} fields, expected at least {need}")
                for c, i in zip(columns, index):
                    value = fields[i].strip()
                    if not value or value.lower() == "nan":
                        out[c].append(math.nan)
                        continue
                    try:
                        out[c].append(float(value))
                    except ValueError:
                        raise InputError(f"{path}: line {lineno}: column {c!r}: {value!r} is not a number") from None
        except UnicodeDecodeError as exc:
            raise InputError(f"{path}: not UTF-8 text ({exc.reason})") from None
    if index is None or not out[columns[0]]:
        raise InputError(f"{path}: no data rows")
    return {c: np.frombuffer(v, dtype=float).copy() for c, v in out.items()}


# --------------------------------------------------------------------------- configuration


def _time_seconds(t: Table, raw: np.ndarray, path: str) -> np.ndarray:
    unit = t.string("unit", default="s", choices=tuple(TIME_UNITS)) if "scale" not in t else None
    scale = t.number("scale", positive=True) if unit is None else TIME_UNITS[unit]
    wrap = t.number("wrap", positive=True)
    if np.any(~np.isfinite(raw)):
        raise InputError(f"{path}: time column has an empty or non-numeric value at row "
                         f"{int(np.flatnonzero(~np.isfinite(raw))[0])}")
    if wrap is not None:  # a counter that rolls over (e.g. Xsens SampleTimeFine at 2^32)
        steps = np.diff(raw)
        raw = raw + wrap * np.concatenate([[0], np.cumsum(steps < -0.5 * wrap)])
    return raw * scale


def _sensor(t: Table, kind: str, setup) -> tuple[list[str], float]:
    """Column names and the factor to SI (rad/s, m/s^2, uT) of one 3-axis sensor table."""
    cols = t.strings("columns", length=3)
    if kind == "gyr":
        factor = GYR_UNITS[t.string("unit", choices=tuple(GYR_UNITS))]
    elif kind == "acc":
        factor = ACC_UNITS[t.string("unit", choices=tuple(ACC_UNITS))]
    else:
        unit = t.string("unit", choices=tuple(MAG_UNITS_UT))
        if unit == "counts":
            factor = t.number("uT_per_count", positive=True, required=True)
        elif unit == "normalized":
            factor = setup.earth_field_uT
        else:
            factor = MAG_UNITS_UT[unit]
    t.finish()
    return cols, factor


def _clock(t: Table):
    value = t.raw("clock", "base")
    if isinstance(value, str):
        if value not in ("base", "estimate"):
            raise t.error("clock", f"{value!r}, expected \"base\", \"estimate\" or {{offset = s, drift = 0}}")
        return value
    c = t.table("clock")
    out = {"offset": c.number("offset", required=True), "drift": c.number("drift", default=0.0)}
    c.finish()
    return out


def _device(t: Table, name: str, kinds: tuple, setup) -> DeviceLog:
    """Read one device table (``[base]``, ``[target]`` or one ``[[magnetometers]]``)."""
    files = [t.path("files")] if isinstance(t.raw("files"), str) else None
    if files is None:
        names = t.strings("files")
        base = os.path.dirname(os.path.abspath(t.file))
        files = [n if os.path.isabs(n) else os.path.join(base, n) for n in names]
    delim = t.raw("delimiter")
    if delim is not None:
        delim = t.string("delimiter", choices=tuple(DELIMITERS))
        delim = DELIMITERS[delim]
    comment = t.string("comment", default="") or None
    header_row = t.integer("header_row", default=0, minimum=0)
    names = t.strings("names", required=False)
    if names is not None:
        header_row = None
    time_t = t.table("time")
    time_col = time_t.string("column", default=None) if "column" in time_t else time_t.require("column")
    sensors = []  # (key, columns, factor)
    for kind in kinds:
        if kind == "mag":
            if "mag" in t:
                for i, s in enumerate(t.tables("mag") if isinstance(t.raw("mag"), list) else [t.table("mag")]):
                    sensors.append((f"mag{i}", *_sensor(s, "mag", setup)))
        elif kind in t:
            sensors.append((kind, *_sensor(t.table(kind), kind, setup)))
    if "acc" in kinds and not any(k == "acc" for k, *_ in sensors):
        raise t.error("acc", "missing (an IMU needs acc and gyr)")
    if "gyr" in kinds and not any(k == "gyr" for k, *_ in sensors):
        raise t.error("gyr", "missing (an IMU needs acc and gyr)")
    clock = _clock(t)
    orientation = t.string("orientation", default="setup", choices=("setup", "estimate")) if "mag" in kinds else None
    if orientation == "estimate" and clock != "estimate":
        raise t.error("orientation", "\"estimate\" needs clock = \"estimate\" (both come from one alignment)")
    t.finish()
    columns = [time_col] + [c for _, cols, _ in sensors for c in cols]
    times, arrays = [], {k: [] for k, *_ in sensors}
    for path in files:
        data = read_columns(path, columns, delim, comment, header_row, names)
        times.append(_time_seconds(time_t, data[time_col], path))
        for key, cols, factor in sensors:
            arrays[key].append(factor * np.column_stack([data[c] for c in cols]))
    time_t.finish()
    time = np.concatenate(times)
    bad = np.flatnonzero(np.diff(time) <= 0)
    if bad.size:
        i = int(bad[0]) + 1
        raise InputError(f"{t.where()}: time not strictly increasing at sample {i} ({time[i]:.6g} s after "
                         f"{time[i - 1]:.6g} s; files {', '.join(os.path.basename(f) for f in files)})")
    arrays = {k: np.concatenate(v) for k, v in arrays.items()}
    lost = np.zeros(time.size, bool)
    for k, a in arrays.items():  # a sample with any empty field is lost as a whole
        a[np.any(~np.isfinite(a), axis=1)] = np.nan
        if k in ("acc", "gyr"):
            lost |= np.isnan(a[:, 0])
    for k in ("acc", "gyr"):  # an IMU packet is lost for both its sensors
        if k in arrays:
            arrays[k][lost] = np.nan
    return DeviceLog(name=name, time=time, arrays=arrays, clock=clock, source=", ".join(files),
                     orientation=orientation)


# --------------------------------------------------------------------------- time base


def base_time_grid(time: np.ndarray, max_gap_s: float, where: str) -> tuple[np.ndarray, np.ndarray]:
    """The base IMU's times with its lost packets as extra rows at the nominal times.

    Returns
    -------
    grid : (N,) array, s
        The line through the samples' times where they are regular up to rounding, else the times.
    source : (N,) int array
        Index of the base sample at each row, -1 for an inserted (lost) row.

    Raises
    ------
    InputError
        For a gap longer than ``max_gap_s`` or a step far from a whole number of periods.
    """
    step = np.diff(time)
    period = float(np.median(step))
    k = np.rint(step / period).astype(int)
    gap = np.flatnonzero(step > max_gap_s)
    if gap.size:
        i = int(gap[0])
        raise InputError(f"{where}: {step[i]:.3f} s without samples after {time[i]:.3f} s, longer than "
                         f"max_gap_s = {max_gap_s:g} s")
    odd = np.flatnonzero((k >= 1) & (np.abs(step / period - k) > PERIOD_TOLERANCE) & (k > 1))
    if odd.size:
        i = int(odd[0])
        raise InputError(f"{where}: step of {step[i] * 1e3:.3f} ms after {time[i]:.6g} s is not a whole number "
                         f"of the {period * 1e3:.3f} ms period (irregular timing)")
    k = np.maximum(k, 1)
    rows = np.concatenate([[0], np.cumsum(k)])
    grid = np.empty(rows[-1] + 1)
    source = np.full(rows[-1] + 1, -1)
    grid[rows] = time
    source[rows] = np.arange(time.size)
    for i in np.flatnonzero(k > 1):
        fill = np.arange(1, k[i])
        grid[rows[i] + fill] = time[i] + fill * step[i] / k[i]
    # An IMU samples on its own regular clock; its exported times are rounded (Xsens: to 0.1 ms, 0.6 %
    # of a 60 Hz period), which would read as jitter of the sample period. Where the times lie within
    # REGULAR_CLOCK_TOLERANCE periods of a straight line through the row numbers, that line is the time base.
    n = np.arange(grid.size, dtype=float)
    fit = np.polynomial.polynomial.Polynomial.fit(n[source >= 0], time, 1)
    if np.max(np.abs(fit(n[source >= 0]) - time)) < REGULAR_CLOCK_TOLERANCE * period:
        grid = fit(n)
    return grid, source


def resample(t: np.ndarray, x: np.ndarray, tq: np.ndarray) -> np.ndarray:
    """Rows of ``x`` (n, 3) at times ``tq``: cubic Hermite with central-difference slopes (Catmull-Rom).

    Its error is of fourth order in the sample period where linear interpolation's is of
    second: a board at another rate than the IMUs adds little to the magnetometer noise even
    where the magnet's field changes fast. A slope falls back to the interval's chord where a
    neighbour is missing. NaN outside the log, across lost samples and between samples more
    than 1.5 median periods apart, except at a sample itself (within 0.1 of a period): a
    device on the base's clock and rate keeps every sample next to a lost one.
    """
    ok = np.all(np.isfinite(x), axis=1)
    t, x = t[ok], x[ok]
    out = np.full((tq.size, x.shape[1]), np.nan)
    if t.size < 2:
        return out
    period = float(np.median(np.diff(t)))
    edge = REGULAR_CLOCK_TOLERANCE * period             # a time at the first or last sample, within rounding
    inside = np.flatnonzero((tq >= t[0] - edge) & (tq <= t[-1] + edge))
    j = np.clip(np.searchsorted(t, tq[inside], side="right") - 1, 0, t.size - 2)
    h = t[j + 1] - t[j]
    chord = (x[j + 1] - x[j]) / h[:, None]

    def slope(i):  # central difference at sample i where both neighbours are near, else the chord
        lo, hi = np.clip(i - 1, 0, t.size - 1), np.clip(i + 1, 0, t.size - 1)
        good = (i > 0) & (i < t.size - 1) & (t[hi] - t[lo] <= 3.0 * period)
        central = (x[hi] - x[lo]) / np.where(good, t[hi] - t[lo], 1.0)[:, None]
        return np.where(good[:, None], central, chord)

    s = (tq[inside] - t[j]) / h
    m0, m1 = slope(j) * h[:, None], slope(j + 1) * h[:, None]
    y = _hermite_rows(s, x[j], m0, x[j + 1], m1)
    # Across a lost sample nothing is filled in, but a time at a sample (within the clocks' rounding) keeps it.
    at_sample = np.minimum(s, 1.0 - s) * h <= edge
    y[(h > 1.5 * period) & ~at_sample] = np.nan
    out[inside] = y
    return out


def _hermite_rows(s, p0, m0, p1, m1):
    """:func:`fgtrack.interpolation.cubic_hermite` with one interval per row."""
    from fgtrack.interpolation import cubic_hermite

    basis = cubic_hermite(s, np.array([1.0, 0, 0, 0]), np.array([0.0, 1, 0, 0]), np.array([0.0, 0, 1, 0]),
                          np.array([0.0, 0, 0, 1]))                      # (K, 4): the four basis functions
    return basis[:, :1] * p0 + basis[:, 1:2] * m0 + basis[:, 2:3] * p1 + basis[:, 3:] * m1


# --------------------------------------------------------------------------- import


def _apply_orientations(result, idx, setup, orientation, orientation_sigma, cal) -> list[str]:
    """Take a board alignment's q_bl where it is better determined than what the setup (or calibration) has.

    The alignment's 1-sigma (norm over the axes) becomes that magnetometer's
    ``sigma/mag_orientation``; a calibration's q_bl, from many orientations, is kept.
    """
    lines = []
    for j, l in enumerate(idx):
        s = float(np.linalg.norm(result.q_bl_sigma[j]))
        if cal is not None and cal.magnetometers[l].orientation is not None:
            lines.append(f"  magnetometer {l}: q_bl kept from the calibration")
        elif s < orientation_sigma[l]:
            orientation[l] = result.q_bl[j]
            orientation_sigma[l] = s
            lines.append(f"  magnetometer {l}: q_bl estimated, applied (1-sigma {np.rad2deg(s):.2f} deg)")
        else:
            lines.append(f"  magnetometer {l}: q_bl kept from the setup: the estimate's 1-sigma "
                         f"{np.rad2deg(s):.2f} deg is not below the setup's {np.rad2deg(orientation_sigma[l]):.2f} deg")
    return lines



def import_csv(config_path) -> ImportResult:
    """Read an import configuration and everything it names; return the recording.

    Raises
    ------
    InputError
        Naming the file and key or line of the first problem.
    """
    from fgtrack.clock_alignment import AlignmentOptions, align_board

    top = read_toml(config_path)
    setup_file = read_setup_file(top.path("setup"))
    setup = setup_file.setup
    max_gap = top.number("max_gap_s", default=DEFAULT_MAX_GAP_S, positive=True)
    max_offset = top.number("max_clock_offset_s", default=AlignmentOptions().max_offset, positive=True)
    gradient = top.number("field_gradient_uT_per_m", nonnegative=True)
    base = _device(top.table("base"), "base", ("acc", "gyr", "mag"), setup)
    target_t = top.table("target", required=False)   # absent: a trunk-only recording
    target = None if target_t is None else _device(target_t, "target", ("acc", "gyr"), setup)
    boards = [_device(t, f"magnetometers[{i}]", ("mag",), setup) for i, t in enumerate(top.tables("magnetometers",
                                                                                                  required=False))]
    top.finish()
    if (target is None) != (setup.magnet_position is None):
        raise InputError(f"{top.file}: " + ("no [target] (hand IMU) but the setup has a magnet" if target is None
                                            else "a [target] (hand IMU) but the setup has no [magnet]"))
    if base.clock != "base":
        raise InputError(f"{top.file}: base.clock: the base IMU is the time base, its clock cannot be {base.clock!r}")
    sources = [(base, k) for k in sorted(k for k in base.arrays if k.startswith("mag"))]
    sources += [(b, k) for b in boards for k in sorted(b.arrays)]
    if len(sources) != setup.n_mag:
        raise InputError(f"{top.file}: {len(sources)} magnetometers in the files, the setup "
                         f"{setup_file.path} has {setup.n_mag}")
    report = [f"base IMU: {base.time.size} samples, {1 / np.median(np.diff(base.time)):.2f} Hz ({base.source})"]
    grid, src = base_time_grid(base.time, max_gap, f"{top.file}: base")
    lost = int(np.sum(src < 0))
    report.append(f"  time base: {grid.size} rows over {grid[-1] - grid[0]:.3f} s, {lost} lost samples as NaN rows")
    cal = setup_file.calibration

    def mag_uT(index, values):
        return values if cal is None else cal.apply(index, values)

    def on_grid_base(a):
        out = np.full((grid.size, 3), np.nan)
        out[src >= 0] = a
        return out

    mag = np.full((grid.size, setup.n_mag, 3), np.nan)
    alignments = {}
    # The base IMU's own magnetometer, if any, is a reference of known frame on the base clock.
    ref_index = 0 if sources and sources[0][0] is base else None
    for l, (dev, key) in enumerate(sources):
        if dev is base:
            mag[:, l] = on_grid_base(mag_uT(l, dev.arrays[key]))
    orientation = setup.mag_orientation.copy()
    orientation_sigma = np.broadcast_to(np.asarray(setup_sigma(setup, "mag_orientation"), float),
                                        (setup.n_mag,)).copy()
    target_acc = target_gyr = None
    for dev in ([] if target is None else [target]) + boards:
        idx = [l for l, (d, _) in enumerate(sources) if d is dev]
        t_base = dev.time
        if dev.clock == "estimate":
            if dev is target:
                raise InputError(f"{top.file}: target.clock: \"estimate\" is for magnetometer boards; give the "
                                 "hand IMU's offset")
            raw = np.stack([mag_uT(l, dev.arrays[sources[l][1]]) for l in idx], axis=1)
            ref = None if ref_index is None else mag[:, ref_index]
            # The logs were started within max_clock_offset_s of each other.
            guess = float(base.time[0] - dev.time[0])
            result = align_board(grid, on_grid_base(base.arrays["gyr"]), dev.time, raw,
                                 AlignmentOptions(max_offset=max_offset, offset_guess=guess,
                                                  gradient_sigma=(AlignmentOptions().gradient_sigma if gradient is None
                                                                  else gradient / setup.earth_field_uT)),
                                 reference_mag=ref,
                                 reference_q_bl=None if ref_index is None else setup.mag_orientation[ref_index],
                                 positions=setup.mag_position[idx],
                                 reference_position=None if ref_index is None else setup.mag_position[ref_index])
            alignments[dev.name] = result
            t_base = result.to_base_time(dev.time)
            report.append(f"{dev.name}: clock estimated")
            report += ["  " + line for line in result.report(names=[f"magnetometer {l}" for l in idx])]
            if dev.orientation == "estimate":
                report += _apply_orientations(result, idx, setup, orientation, orientation_sigma, cal)
        elif isinstance(dev.clock, dict):
            t_base = dev.time + dev.clock["offset"] + dev.clock["drift"] * (dev.time - dev.time[0])
        if dev is target:
            target_acc, target_gyr = (resample(t_base, dev.arrays[k], grid) for k in ("acc", "gyr"))
            both = np.isfinite(target_acc[:, 0]) & np.isfinite(target_gyr[:, 0])
            target_acc[~both] = target_gyr[~both] = np.nan
        for l in idx:
            mag[:, l] = resample(t_base, mag_uT(l, dev.arrays[sources[l][1]]), grid)
        report.append(f"{dev.name}: {dev.time.size} samples, {1 / np.median(np.diff(dev.time)):.2f} Hz "
                      f"({dev.source})")
    setup.mag_orientation = orientation
    if np.any(orientation_sigma != setup_sigma(setup, "mag_orientation")):
        setup.sigma["mag_orientation"] = orientation_sigma
    mag *= 1.0 if setup.mag_unit == "uT" else 1.0 / setup.earth_field_uT
    rec = Recording(
        time=grid, base_acc=on_grid_base(base.arrays["acc"]), base_gyr=on_grid_base(base.arrays["gyr"]),
        target_acc=target_acc, target_gyr=target_gyr, mag=mag, setup=setup,
        attrs={"importer": "fgtrack import csv", "import_config": os.path.abspath(top.file)},
    )
    units = ([] if target is None else [("target", target_gyr)]) + [(f"magnetometer {l}", mag[:, l])
                                                                    for l in range(setup.n_mag)]
    for name, what in units:
        missing = int(np.sum(~np.isfinite(what[:, 0])))
        if missing:
            report.append(f"  {name}: {missing} rows NaN on the time base ({100 * missing / grid.size:.1f} %)")
    return ImportResult(recording=rec, report=report, alignments=alignments)


def write_alignments(path, alignments: dict) -> None:
    """Write estimated board clocks and rotations as TOML, to paste into the import and setup files."""
    lines = ["# Estimated by fgtrack import csv (clock = \"estimate\"): t_base = t_board + offset + drift (t_board - t0)"]
    for name, a in alignments.items():
        lines += [f"[{name.replace('[', '_').replace(']', '')}]", f"offset = {a.offset!r}",
                  f"offset_sigma = {a.offset_sigma!r}", f"drift = {a.drift!r}", f"drift_sigma = {a.drift_sigma!r}",
                  f"t0 = {a.t0!r}",
                  "q_bl = [" + ", ".join("[" + ", ".join(repr(float(v)) for v in q) + "]" for q in a.q_bl) + "]",
                  "q_bl_sigma_rad = [" + ", ".join("[" + ", ".join(repr(float(v)) for v in s) + "]"
                                                   for s in a.q_bl_sigma) + "]", ""]
    write_text_atomically(path, "\n".join(lines))
