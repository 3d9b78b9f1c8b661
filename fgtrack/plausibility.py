"""Checks for unit mistakes in a recording that is well-formed but implausible.

The file format fixes the units (rad/s, m/s^2, the mag ``unit`` attribute), but
the commonest real mistakes pass a structural check: gyroscopes in deg/s,
accelerometers in g, microtesla labelled ``normalized`` or the other way round.

Two kinds of finding:

- a *refusal* (:class:`~fgtrack.errors.InputError`) where the values cannot be
  in the stated unit: a median gyroscope rate above the full-scale range of
  body-worn gyroscopes, a gyroscope that turns ~57 times faster than the
  gravity and field directions it should follow, a median specific force far
  from gravity, a magnetometer level that matches the other unit;
- a *warning* (:class:`UnitWarning`) where the values are merely unusual (a
  fast-turning hand or hand-held board, a magnet near the magnetometers), with
  the evidence in the message.

The evidence for the gyroscope's scale is physical: a direction fixed in frame
g (gravity, the earth field) turns in the sensor frame as ``du/dt = -w x u``,
so the least-squares ratio of the measured turn rate of the accelerometer and
magnetometer directions to the gyroscope's prediction is 1 for rad/s and
pi/180 for deg/s.

Each check uses robust statistics over the whole recording. ``check_units``
(and ``read_recording(..., check_units=False)``, CLI ``--no-unit-check``)
turns them off.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass

import numpy as np

from fgtrack.errors import InputError
from fgtrack.rotations import quat_to_rot
from fgtrack.types import Recording

#: Largest full-scale range of body-worn MEMS gyroscopes [rad/s] (2000 deg/s):
#: a median rate above it cannot be in rad/s.
GYR_FULL_SCALE = np.deg2rad(2000.0)
#: Above this median rate [rad/s] (170 deg/s) the check looks at the scale evidence.
USUAL_MEDIAN_GYR = 3.0
#: Median specific-force norms outside these factors of g cannot be in m/s^2 ...
ACC_NORM_LIMITS = (0.25, 4.0)
#: ... and outside these they are unusual.
ACC_NORM_RANGE = (0.5, 2.0)
#: The magnetometer least affected by the magnet reads about the earth field: factors of it.
MAG_NORM_RANGE = (0.4, 2.5)
#: A fitted gyroscope scale within this factor of 1 confirms rad/s, within it of pi/180 shows deg/s.
SCALE_TOLERANCE = 2.0
#: Samples whose norm departs from gravity or the usual field by more than this share
#: are left out of the scale evidence (accelerating, or disturbed).
FIXED_NORM_TOLERANCE = 0.05
# Finite differences over about this span [s]: long enough to average sensor noise,
# short enough that the turn within it stays small at several rad/s.
_DIFF_SPAN_S = 0.02


class UnitWarning(UserWarning):
    """Values that are unusual for their stated unit but may be right."""


@dataclass
class UnitFindings:
    """What :func:`unit_findings` found: messages naming the HDF5 path and the evidence."""

    refusals: list
    warnings: list


def _median_norm(a: np.ndarray) -> float:
    n = np.linalg.norm(a, axis=-1)
    n = n[np.isfinite(n)]
    return float(np.median(n)) if n.size else float("nan")


def gyro_scale(time: np.ndarray, gyr: np.ndarray, directions) -> float | None:
    """Least-squares ratio of the measured turn rate of fixed directions to the gyroscope's.

    Parameters
    ----------
    time : (N,) array, s
    gyr : (N, 3) array
        Angular rate in the unit to be checked, frame s.
    directions : list of ((N, 3) array, (3, 3) array)
        Vectors that stay (nearly) fixed in frame g (specific force, magnetic
        field), each with the rotation R_vs from frame s into the frame the
        vector is measured in.

    Returns
    -------
    float or None
        s minimising sum |du/dt + s (R_vs w) x u|^2 over all samples: 1 if
        ``gyr`` is in rad/s, pi/180 if in deg/s; None without usable samples.
    """
    n = time.shape[0]
    h = max(1, int(round(_DIFF_SPAN_S / max(np.median(np.diff(time)), 1e-9) / 2)))
    if n < 2 * h + 2:
        return None
    num = den = 0.0
    for vec, R_vs in directions:
        with np.errstate(invalid="ignore", divide="ignore"):
            u = vec / np.linalg.norm(vec, axis=-1, keepdims=True)
        du = (u[2 * h:] - u[:-2 * h]) / (time[2 * h:] - time[:-2 * h])[:, None]
        pred = -np.cross(gyr[h:-h] @ R_vs.T, u[h:-h])
        ok = np.isfinite(du).all(axis=1) & np.isfinite(pred).all(axis=1)
        num += float(np.sum(du[ok] * pred[ok]))
        den += float(np.sum(pred[ok] ** 2))
    return num / den if den > 0 else None


def _near_level(vec: np.ndarray, level: float) -> np.ndarray:
    """``vec`` with NaN rows where its norm departs from ``level`` by more than :data:`FIXED_NORM_TOLERANCE`.

    A specific force of norm g is (nearly) gravity alone and a field of the
    usual norm (nearly) the earth field alone: directions fixed in frame g.
    """
    out = np.array(vec, dtype=float)
    with np.errstate(invalid="ignore"):
        out[~(np.abs(np.linalg.norm(out, axis=-1) - level) <= FIXED_NORM_TOLERANCE * level)] = np.nan
    return out


def _gyro_findings(rec: Recording, unit: str, found: UnitFindings) -> None:
    gyr = getattr(rec, f"{unit}_gyr")
    rate = _median_norm(gyr)
    path = f"/{unit}/gyr"
    if not rate > USUAL_MEDIAN_GYR:
        return
    if rate > GYR_FULL_SCALE:
        found.refusals.append(
            f"{path}: median rate {rate:.3g} rad/s is above the full-scale range of body-worn gyroscopes "
            f"({GYR_FULL_SCALE:.3g} rad/s = 2000 deg/s); the gyroscope looks recorded in deg/s (expected rad/s)")
        return
    directions = [(_near_level(getattr(rec, f"{unit}_acc"), rec.setup.gravity), np.eye(3))]
    if unit == "base":
        directions += [(_near_level(rec.mag[:, l], _median_norm(rec.mag[:, l])), quat_to_rot(q).T)
                       for l, q in enumerate(rec.setup.mag_orientation)]
    scale = gyro_scale(rec.time, gyr, directions)
    sources = "accelerometer and magnetometer" if unit == "base" else "accelerometer"
    tol = np.log(SCALE_TOLERANCE)
    positive = scale is not None and scale > 0
    if positive and abs(np.log(scale / np.deg2rad(1.0))) < tol:
        found.refusals.append(
            f"{path}: median rate {rate:.3g} rad/s, and the {sources} directions turn at {scale:.3g} times the "
            f"gyroscope's rate (pi/180 = 0.0175 for deg/s); the gyroscope is recorded in deg/s (expected rad/s)")
    elif not (positive and abs(np.log(scale)) < tol):  # a confirmed scale of about 1 needs no word
        evidence = ("no usable accelerometer or magnetometer samples to confirm the unit" if scale is None
                    else f"the {sources} directions turn at {scale:.3g} times the gyroscope's rate (1 for rad/s)")
        found.warnings.append(f"{path}: median rate {rate:.3g} rad/s is high for body motion; {evidence}")


def _acc_findings(rec: Recording, unit: str, found: UnitFindings) -> None:
    g = rec.setup.gravity
    acc = _median_norm(getattr(rec, f"{unit}_acc"))
    msg = f"/{unit}/acc: median norm {acc:.3g} m/s^2, expected about {g:.3g}"
    lo, hi = ACC_NORM_LIMITS
    if not lo * g <= acc <= hi * g:
        hint = "; the accelerometer looks recorded in g (expected m/s^2)" if 0.5 <= acc <= 2.0 else ""
        found.refusals.append(msg + hint)
    elif not ACC_NORM_RANGE[0] * g <= acc <= ACC_NORM_RANGE[1] * g:
        found.warnings.append(msg + " (unusual for body motion)")


def _mag_findings(rec: Recording, found: UnitFindings) -> None:
    norms = np.linalg.norm(rec.mag, axis=-1)                     # (N, L)
    with np.errstate(all="ignore"):
        quietest = np.nanmin(np.where(np.isfinite(norms), norms, np.inf), axis=1)
    quietest = quietest[np.isfinite(quietest)]
    if quietest.size == 0:
        return
    level = float(np.median(quietest))
    unit, earth = rec.setup.mag_unit, rec.setup.earth_field_uT
    expected = 1.0 if unit == "normalized" else earth
    lo, hi = MAG_NORM_RANGE
    if lo * expected <= level <= hi * expected:
        return
    msg = f"/mag: median field {level:.3g} {unit} far from the earth field ({expected:.3g} {unit})"
    if unit == "normalized" and lo * earth <= level <= hi * earth:
        found.refusals.append(msg + "; the readings look like uT labelled 'normalized'")
    elif unit == "uT" and lo <= level <= hi:
        found.refusals.append(msg + "; the readings look normalized but are labelled 'uT'")
    else:
        found.warnings.append(msg + " (a magnet near the magnetometers, or a calibration problem)")


def unit_findings(rec: Recording) -> UnitFindings:
    """Unit mistakes (refusals) and unusual values (warnings), each naming the HDF5 path and the evidence.

    Parameters
    ----------
    rec : Recording

    Returns
    -------
    UnitFindings
    """
    found = UnitFindings([], [])
    for unit in ("base",) if rec.trunk_only else ("base", "target"):
        _gyro_findings(rec, unit, found)
        _acc_findings(rec, unit, found)
    _mag_findings(rec, found)
    return found


def unit_problems(rec: Recording) -> list[str]:
    """The refusals of :func:`unit_findings`: values that cannot be in their stated unit; empty if none."""
    return unit_findings(rec).refusals


def check_units(rec: Recording) -> None:
    """Raise :class:`InputError` with the first unit mistake; warn (:class:`UnitWarning`) about unusual values."""
    found = unit_findings(rec)
    if found.refusals:
        raise InputError(found.refusals[0])
    for message in found.warnings:
        warnings.warn(message, UnitWarning, stacklevel=2)
