"""Statistics of a recording for ``fgtrack info``: pure functions, no I/O.

:func:`summarize` returns a dict of plain Python values (JSON-serialisable;
undefined statistics are None) so that the CLI only formats it.
"""

from __future__ import annotations

import numpy as np

from fgtrack.rotations import quat_to_rot
from fgtrack.types import Recording, Reference, Setup

#: The paper's threshold [dB] above which the magnet's signal counts as usable.
SNR_THRESHOLD_DB = 0.5
# A sample interval longer than this many median periods is a gap in /time itself.
_TIME_GAP_FACTOR = 1.5


def summarize(rec: Recording, snr_threshold_db: float = SNR_THRESHOLD_DB) -> dict:
    """Everything ``fgtrack info`` reports about a (validated) recording.

    Parameters
    ----------
    rec : Recording
    snr_threshold_db : float, dB

    Returns
    -------
    dict
        ``n_samples``, ``n_mag``, ``duration_s``, ``sample_period_s``,
        ``sample_rate_hz``, ``time_gaps``, ``mag_unit``, ``earth_field_uT``,
        ``attrs``, ``trunk_only``, ``dropouts`` (``base``, ``target``: one
        dict each, ``target`` None for a trunk-only recording; ``mag``: a list
        over magnetometers; see :func:`dropout_stats`), ``saturation`` (None
        without ``mag_range``), ``snr`` (None for a trunk-only recording: no
        magnet) and ``reference`` (None without one).
    """
    dt = rec.dt
    return {
        "trunk_only": rec.trunk_only,
        "n_samples": rec.n,
        "n_mag": rec.setup.n_mag,
        "duration_s": float(rec.time[-1] - rec.time[0]),
        "sample_period_s": dt,
        "sample_rate_hz": 1.0 / dt,
        "time_gaps": int(np.sum(np.diff(rec.time) > _TIME_GAP_FACTOR * dt)),
        "mag_unit": rec.setup.mag_unit,
        "earth_field_uT": rec.setup.earth_field_uT,
        "attrs": {k: _jsonable(v) for k, v in rec.attrs.items()},
        "dropouts": {
            "base": dropout_stats(missing_rows(rec.base_acc) | missing_rows(rec.base_gyr), dt),
            "target": (None if rec.trunk_only
                       else dropout_stats(missing_rows(rec.target_acc) | missing_rows(rec.target_gyr), dt)),
            "mag": [dropout_stats(m, dt) for m in missing_rows(rec.mag).T],
        },
        "saturation": _saturation_summary(rec.mag, rec.setup.mag_range),
        "snr": None if rec.trunk_only else _snr_summary(snr_db(rec.mag, rec.setup), snr_threshold_db),
        "reference": _reference_summary(rec.reference, rec.setup),
    }


def missing_rows(a: np.ndarray) -> np.ndarray:
    """Missing samples of a sensor array: rows that are NaN along the last axis, shape ``a.shape[:-1]``."""
    return np.isnan(a).all(axis=-1)


def longest_run(mask: np.ndarray) -> int:
    """Length of the longest run of True in a 1-D boolean array."""
    padded = np.concatenate([[0], np.asarray(mask, dtype=np.int8), [0]])
    edges = np.flatnonzero(np.diff(padded))
    return int(np.max(edges[1::2] - edges[0::2])) if edges.size else 0


def dropout_stats(missing: np.ndarray, dt: float) -> dict:
    """Count, percentage and longest gap of the missing samples of one unit.

    Parameters
    ----------
    missing : (N,) bool array
    dt : float, s
        Median sample period; the longest gap in seconds is its length in
        samples times ``dt``.

    Returns
    -------
    dict with ``count``, ``percent``, ``longest_gap_samples``, ``longest_gap_s``
    """
    run = longest_run(missing)
    return {
        "count": int(np.sum(missing)),
        "percent": 100.0 * float(np.mean(missing)),
        "longest_gap_samples": run,
        "longest_gap_s": run * dt,
    }


def saturation_counts(mag: np.ndarray, mag_range: float) -> np.ndarray:
    """Samples per magnetometer with a component whose magnitude reaches ``mag_range``.

    Parameters
    ----------
    mag : (N, L, 3) array, unit of /mag (NaN rows are missing samples)
    mag_range : float, unit of /mag

    Returns
    -------
    (L,) int array
    """
    with np.errstate(invalid="ignore"):
        return np.sum(np.any(np.abs(mag) >= mag_range, axis=-1), axis=0)


def snr_db(mag: np.ndarray, setup: Setup) -> np.ndarray:
    """The paper's SNR_l = 20 log10 ||y_l||, y in normalized units (earth field norm 1).

    Parameters
    ----------
    mag : (N, L, 3) array, unit ``setup.mag_unit``
    setup : Setup

    Returns
    -------
    (N, L) array, dB; NaN for missing samples
    """
    y = mag / setup.earth_field_uT if setup.mag_unit == "uT" else mag
    with np.errstate(divide="ignore"):
        return 20.0 * np.log10(np.linalg.norm(y, axis=-1))


def magnet_distances(ref: Reference, setup: Setup) -> np.ndarray:
    """Distance from the magnet centre to each magnetometer over the reference trajectory.

    ``r_l = p_tb + R_bt p^t_m - p^b_l``, with the reference's true setup if it has one.

    Parameters
    ----------
    ref : Reference
    setup : Setup
        Used where ``ref.setup`` is None.

    Returns
    -------
    (M, L) array, m
    """
    setup = ref.setup if ref.setup is not None else setup
    magnet_b = ref.p_tb + quat_to_rot(ref.q_bt) @ setup.magnet_position
    r = magnet_b[:, None, :] - setup.mag_position[None, :, :]
    return np.linalg.norm(r, axis=-1)


def _snr_summary(snr: np.ndarray, threshold_db: float) -> dict:
    valid = ~np.isnan(snr)
    above = valid & (np.where(valid, snr, -np.inf) > threshold_db)
    any_valid = valid.any(axis=1)
    return {
        "threshold_db": threshold_db,
        "fraction_above": [_fraction(above[:, l], valid[:, l]) for l in range(snr.shape[1])],
        "fraction_above_any": _fraction(above.any(axis=1), any_valid),
        "median_db": [_finite_or_none(np.median(s[v])) if v.any() else None for s, v in zip(snr.T, valid.T)],
    }


def _fraction(hits: np.ndarray, valid: np.ndarray):
    """Share of the valid samples that are hits; None if there are no valid samples."""
    n = int(np.sum(valid))
    return float(np.sum(hits & valid)) / n if n else None


def _saturation_summary(mag: np.ndarray, mag_range: float | None) -> dict | None:
    if mag_range is None:
        return None
    counts = saturation_counts(mag, mag_range)
    return {"mag_range": mag_range, "count": [int(c) for c in counts], "total": int(np.sum(counts))}


def _reference_summary(ref: Reference | None, setup: Setup) -> dict | None:
    """Reference statistics; a trunk-only reference (no magnet) has ``distance_m`` None."""
    if ref is None:
        return None
    summary = {
        "n_samples": int(ref.time.shape[0]),
        "duration_s": float(ref.time[-1] - ref.time[0]),
        "true_setup": ref.setup is not None,
        "extra": sorted(ref.extra),
        "distance_m": None,
        # An optical reference drops markers: NaN rows are allowed and left out of the statistics.
        "missing_samples": int(np.sum(~np.all(np.isfinite(ref.q_gb if ref.p_tb is None else ref.p_tb), axis=1))),
        "valid_samples": None if ref.valid is None else int(np.sum(ref.valid)),
    }
    if ref.p_tb is not None:
        dist = magnet_distances(ref, setup)
        summary["distance_m"] = {"mag": [_stats(d) for d in dist.T], "nearest": _stats(np.min(dist, axis=1))}
    return summary


def _stats(x: np.ndarray) -> dict:
    x = np.asarray(x, dtype=float)
    x = x[np.isfinite(x)]
    if not x.size:
        return {"min": None, "median": None, "max": None}
    return {"min": float(np.min(x)), "median": float(np.median(x)), "max": float(np.max(x))}


def _finite_or_none(x):
    x = float(x)
    return x if np.isfinite(x) else None


def _jsonable(value):
    """Attribute values as JSON types (arrays as lists, non-finite numbers as None)."""
    if isinstance(value, np.ndarray):
        return [_jsonable(v) for v in value.tolist()]
    if isinstance(value, np.generic):
        value = value.item()
    if isinstance(value, float) and not np.isfinite(value):
        return None
    return value
