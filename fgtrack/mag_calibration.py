"""Hard- and soft-iron calibration of magnetometers from a recording turned through many orientations.

A magnetometer reads ``r = S b + o + noise`` with b the field in its frame
(earth field only: the magnet away), S the soft-iron and scale map, o the hard
iron. Turned through many orientations, the readings lie on an ellipsoid;
:func:`fit_magnetometer` fits it (an algebraic fit, then geometric least
squares on ``|C (r - o)| = |B_earth|``) and returns the symmetric map C and the
offset o with their covariance, so that ``C (r - o)`` has the earth field's
norm in every orientation. The norm is the setup's ``earth_field_uT``.

The fit leaves a rotation open (C S is a rotation, not the identity): the
magnetometer's calibrated frame is a little rotated from its nominal one. When
the recording has the base IMU's gyroscope, that rotation is estimated too, as
q_bl, from ``dB/dt = -w x B`` (:func:`fgtrack.clock_alignment.align_board`,
same clock), and written with the calibration.

The calibration file (TOML, :func:`write_calibration`) holds per magnetometer
``map`` C, ``offset`` o [uT], their 1-sigma, ``map_sigma`` (the per-entry
1-sigma of the residual map D, C_true C^-1 = I + D, plus the orientation's
uncertainty off the diagonal and a floor, see :class:`CalibrationOptions`),
optionally ``orientation`` and its sigma, and the fit's report.
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import least_squares

from fgtrack.errors import InputError
from fgtrack.files import write_text_atomically
from fgtrack.toml_config import read_toml

#: Fibonacci-sphere directions used to measure the coverage of orientations.
_COVERAGE_POINTS = 200
#: A direction counts as covered when a calibrated reading lies within this angle of it [rad].
_COVERAGE_RADIUS = math.radians(20.0)


@dataclass
class CalibrationOptions:
    """Options of :func:`calibrate_recording`.

    Attributes
    ----------
    map_sigma_floor : float
        Least 1-sigma of each map entry written as ``mag_map``: sensitivity
        drifts with temperature (about 0.01-0.03 %/K for AMR and Hall sensors)
        and over time, which a fit on one recording cannot see.
    min_coverage : float
        Refuse a recording whose calibrated readings cover less of the sphere.
    estimate_orientation : bool
        Estimate q_bl from the base gyroscope when the recording shows rotation.
    """

    map_sigma_floor: float = 5e-4
    min_coverage: float = 0.3
    estimate_orientation: bool = True


@dataclass
class MagnetometerFit:
    """Calibration of one magnetometer.

    Attributes
    ----------
    map : (3, 3) array
        C: calibrated = C (raw - offset), both in uT.
    offset, offset_sigma : (3,) arrays, uT
    map_sigma : (3, 3) array
        Per-entry 1-sigma of the residual map D (dimensionless).
    rms_before, rms_after : float, uT
        RMS of ``|r| - B`` and ``|C (r - o)| - B``.
    coverage : float
        Share of directions with a reading within 20 degrees.
    n_samples : int
    orientation, orientation_sigma : (4,) and (3,) arrays or None
        q_bl of the calibrated frame and its 1-sigma [rad] (from the gyroscope).
    """

    map: np.ndarray
    offset: np.ndarray
    offset_sigma: np.ndarray
    map_sigma: np.ndarray
    rms_before: float
    rms_after: float
    coverage: float
    n_samples: int
    orientation: np.ndarray | None = None
    orientation_sigma: np.ndarray | None = None


@dataclass
class Calibration:
    """Calibration of every magnetometer of a setup (the calibration file).

    Attributes
    ----------
    magnetometers : list of MagnetometerFit
    earth_field_uT : float
    source : str
        The recording it came from.
    """

    magnetometers: list
    earth_field_uT: float
    source: str = ""
    report: list = field(default_factory=list)

    @property
    def n_mag(self) -> int:
        return len(self.magnetometers)

    @property
    def map_sigma(self) -> np.ndarray:
        """(L, 3, 3): ``/setup/sigma/mag_map``."""
        return np.array([m.map_sigma for m in self.magnetometers])

    def apply(self, l: int, raw_uT: np.ndarray) -> np.ndarray:
        """Calibrated readings ``C_l (raw - o_l)`` of magnetometer l, (n, 3) uT."""
        m = self.magnetometers[l]
        return (np.asarray(raw_uT, float) - m.offset) @ m.map.T


# --------------------------------------------------------------------------- fit


def _sym(p: np.ndarray) -> np.ndarray:
    a, b, c, d, e, f = p
    return np.array([[a, d, e], [d, b, f], [e, f, c]])


def _algebraic_ellipsoid(r: np.ndarray, norm: float) -> tuple[np.ndarray, np.ndarray]:
    """Initial C (symmetric) and o from the quadric through the points."""
    x, y, z = r.T
    D = np.column_stack([x * x, y * y, z * z, 2 * x * y, 2 * x * z, 2 * y * z, 2 * x, 2 * y, 2 * z])
    v, *_ = np.linalg.lstsq(D, np.ones(len(r)), rcond=None)
    A = _sym(v[[0, 1, 2, 3, 4, 5]])
    try:
        o = -np.linalg.solve(A, v[6:9])
    except np.linalg.LinAlgError:
        raise InputError("magnetometer calibration: readings do not determine an ellipsoid "
                         "(turn the board through many orientations)") from None
    M = A / (1.0 + o @ A @ o)
    w, V = np.linalg.eigh(M)
    if not np.all(w > 0):
        raise InputError("magnetometer calibration: readings do not lie on an ellipsoid "
                         "(too few orientations, or a magnet or iron nearby)")
    return norm * (V * np.sqrt(w)) @ V.T, o


def coverage(directions: np.ndarray) -> float:
    """Share of the sphere's directions that have a unit vector of ``directions`` (n, 3) within 20 degrees."""
    k = np.arange(_COVERAGE_POINTS) + 0.5
    polar = np.arccos(1 - 2 * k / _COVERAGE_POINTS)
    azim = np.pi * (1 + 5**0.5) * k
    grid = np.column_stack([np.cos(azim) * np.sin(polar), np.sin(azim) * np.sin(polar), np.cos(polar)])
    u = directions / np.linalg.norm(directions, axis=1, keepdims=True)
    step = max(1, len(u) // 5000)
    cosines = grid @ u[::step].T
    return float(np.mean(np.max(cosines, axis=1) >= math.cos(_COVERAGE_RADIUS)))


def fit_magnetometer(raw_uT: np.ndarray, earth_field_uT: float,
                     options: CalibrationOptions | None = None) -> MagnetometerFit:
    """Ellipsoid fit of one magnetometer's readings (n, 3) [uT]; NaN rows are skipped.

    Raises
    ------
    InputError
        Too few samples, readings that are not an ellipsoid, or too little of the sphere covered.
    """
    o = options or CalibrationOptions()
    r = np.asarray(raw_uT, float)
    r = r[np.all(np.isfinite(r), axis=1)]
    if len(r) < 50:
        raise InputError(f"magnetometer calibration: {len(r)} valid samples, expected at least 50")
    B = float(earth_field_uT)
    C0, o0 = _algebraic_ellipsoid(r, B)
    p0 = np.concatenate([C0[[0, 1, 2, 0, 0, 1], [0, 1, 2, 1, 2, 2]], o0])

    def residual(p):
        return np.linalg.norm((r - p[6:]) @ _sym(p[:6]).T, axis=1) - B

    sol = least_squares(residual, p0, method="lm", x_scale=np.concatenate([np.full(6, 0.01), np.full(3, 1.0)]))
    C, off = _sym(sol.x[:6]), sol.x[6:]
    res = sol.fun
    var = float(res @ res) / max(1, len(r) - 9)
    cov = np.linalg.pinv(sol.jac.T @ sol.jac) * var
    # D = C_true C^-1 - I, to first order dC C^-1: its entries' covariance from that of C's six parameters.
    Ci = np.linalg.inv(C)
    G = np.column_stack([(_sym(np.eye(6)[i]) @ Ci).ravel() for i in range(6)])
    sd_D = np.sqrt(np.maximum(np.diag(G @ cov[:6, :6] @ G.T), 0.0)).reshape(3, 3)
    calibrated = (r - off) @ C.T
    cover = coverage(calibrated)
    if cover < o.min_coverage:
        raise InputError(f"magnetometer calibration: orientations cover {100 * cover:.0f} % of the sphere, "
                         f"expected at least {100 * o.min_coverage:.0f} % (turn the board more)")
    return MagnetometerFit(
        map=C, offset=off, offset_sigma=np.sqrt(np.maximum(np.diag(cov)[6:], 0.0)),
        map_sigma=np.sqrt(sd_D**2 + o.map_sigma_floor**2),
        rms_before=float(np.sqrt(np.mean((np.linalg.norm(r, axis=1) - B) ** 2))),
        rms_after=float(np.sqrt(np.mean(res**2))), coverage=cover, n_samples=len(r),
    )


def calibrate_recording(recording, options: CalibrationOptions | None = None) -> Calibration:
    """Calibrate every magnetometer of a recording made with the board turned and the magnet away.

    With the base gyroscope showing enough rotation, each calibrated frame's
    rotation q_bl is estimated too, and its 1-sigma enters ``map_sigma`` off
    the diagonal (a rotation error is an antisymmetric part of the map).

    Parameters
    ----------
    recording : Recording
        ``/mag`` in either unit (converted with ``earth_field_uT``).
    options : CalibrationOptions
    """
    from fgtrack.clock_alignment import AlignmentOptions, align_board

    o = options or CalibrationOptions()
    setup = recording.setup
    to_uT = 1.0 if setup.mag_unit == "uT" else setup.earth_field_uT
    raw = recording.mag * to_uT
    fits = [fit_magnetometer(raw[:, l], setup.earth_field_uT, o) for l in range(setup.n_mag)]
    report = []
    if o.estimate_orientation:
        cal = Calibration(fits, setup.earth_field_uT)
        calibrated = np.stack([cal.apply(l, raw[:, l]) for l in range(setup.n_mag)], axis=1)
        try:
            a = align_board(recording.time, recording.base_gyr, recording.time, calibrated,
                            AlignmentOptions(estimate_offset=False))
        except InputError as exc:
            report.append(f"orientation not estimated: {exc}")
        else:
            off_diag = ~np.eye(3, dtype=bool)
            for f, q, s in zip(fits, a.q_bl, a.q_bl_sigma):
                f.orientation, f.orientation_sigma = q, s
                f.map_sigma = np.where(off_diag, np.sqrt(f.map_sigma**2 + float(np.max(s)) ** 2), f.map_sigma)
    for l, f in enumerate(fits):
        report.append(f"magnetometer {l}: |B| error RMS {f.rms_before:.3f} uT before, {f.rms_after:.3f} uT after; "
                      f"offset [{', '.join(f'{v:.2f}' for v in f.offset)}] uT; coverage {100 * f.coverage:.0f} %; "
                      f"map 1-sigma max {100 * f.map_sigma.max():.3f} %")
        if f.orientation is not None:
            report.append(f"  q_bl [{', '.join(f'{v:.6f}' for v in f.orientation)}] "
                          f"(1-sigma {np.rad2deg(np.max(f.orientation_sigma)):.3f} deg)")
    return Calibration(fits, setup.earth_field_uT, report=report)


# --------------------------------------------------------------------------- file


def _fmt(x) -> str:
    a = np.asarray(x, float)
    if a.ndim == 0:
        return repr(float(a))
    return "[" + ", ".join(_fmt(v) for v in a) + "]"


def write_calibration(path, cal: Calibration) -> None:
    """Write the calibration file (TOML) atomically."""
    path = os.fspath(path)
    lines = ["# Magnetometer calibration (fgtrack calibrate magnetometers): calibrated = map (raw - offset), uT.",
             "# map_sigma: per-entry 1-sigma of the residual map, written to /setup/sigma/mag_map at import.",
             f"earth_field_uT = {cal.earth_field_uT!r}", f"source = {json.dumps(str(cal.source))}", ""]  # a JSON string is a TOML basic string
    for f in cal.magnetometers:
        lines += ["[[magnetometer]]", f"map = {_fmt(f.map)}", f"offset = {_fmt(f.offset)}",
                  f"offset_sigma = {_fmt(f.offset_sigma)}", f"map_sigma = {_fmt(f.map_sigma)}"]
        if f.orientation is not None:
            lines += [f"orientation = {_fmt(f.orientation)}", f"orientation_sigma = {_fmt(f.orientation_sigma)}"]
        lines += [f"rms_before_uT = {f.rms_before!r}", f"rms_after_uT = {f.rms_after!r}",
                  f"coverage = {f.coverage!r}", f"n_samples = {f.n_samples}", ""]
    write_text_atomically(path, "\n".join(lines))


def read_calibration(path) -> Calibration:
    """Read a calibration file.

    Raises
    ------
    InputError
        Naming the file and key of the first problem.
    """
    top = read_toml(path)
    earth = top.number("earth_field_uT", positive=True, required=True)
    source = top.string("source", default="")
    fits = []
    for t in top.tables("magnetometer"):
        C = t.array("map", (3, 3))
        if not np.linalg.det(C) > 0:
            raise t.error("map", "not an invertible map with positive determinant")
        sigma = t.array("map_sigma", (3, 3))
        if not np.all(sigma > 0):
            raise t.error("map_sigma", "expected positive values")
        q = t.array("orientation", (4,), required=False)
        if q is not None and abs(np.linalg.norm(q) - 1) > 1e-6:
            raise t.error("orientation", "not a unit quaternion")
        fits.append(MagnetometerFit(
            map=C, offset=t.array("offset", (3,)), offset_sigma=t.array("offset_sigma", (3,)), map_sigma=sigma,
            rms_before=t.number("rms_before_uT", default=math.nan), rms_after=t.number("rms_after_uT", default=math.nan),
            coverage=t.number("coverage", default=math.nan), n_samples=t.integer("n_samples", default=0),
            orientation=q, orientation_sigma=t.array("orientation_sigma", (3,), required=False),
        ))
        t.finish()
    if not fits:
        raise top.error("magnetometer", "no [[magnetometer]] tables")
    top.finish()
    return Calibration(fits, earth, source=source)


def plot_calibration(path, recording, cal: Calibration) -> None:
    """Figure: |B| before and after per magnetometer, and the directions the readings covered."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from fgtrack.plotting import save_figure

    setup = recording.setup
    raw = recording.mag * (1.0 if setup.mag_unit == "uT" else setup.earth_field_uT)
    L = cal.n_mag
    fig, axes = plt.subplots(2, L, figsize=(3.2 * L, 6), squeeze=False)
    for l in range(L):
        r = raw[:, l]
        c = cal.apply(l, r)
        ax = axes[0, l]
        ax.plot(recording.time, np.linalg.norm(r, axis=1), lw=0.6, label="raw")
        ax.plot(recording.time, np.linalg.norm(c, axis=1), lw=0.6, label="calibrated")
        ax.axhline(cal.earth_field_uT, color="k", lw=0.5)
        ax.set_title(f"magnetometer {l}")
        ax.set_xlabel("time [s]")
        ax.set_ylabel("|B| [uT]")
        ax.legend(fontsize=7)
        u = c / np.linalg.norm(c, axis=1, keepdims=True)
        ax = axes[1, l]
        ax.plot(np.degrees(np.arctan2(u[:, 1], u[:, 0])), np.degrees(np.arcsin(np.clip(u[:, 2], -1, 1))), ".", ms=1)
        ax.set_xlim(-180, 180)
        ax.set_ylim(-90, 90)
        ax.set_xlabel("azimuth [deg]")
        ax.set_ylabel("elevation [deg]")
        ax.set_title(f"coverage {100 * cal.magnetometers[l].coverage:.0f} %")
    fig.tight_layout()
    save_figure(fig, path, dpi=120)
    plt.close(fig)
