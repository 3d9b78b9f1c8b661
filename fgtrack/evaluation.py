"""Accuracy of an estimate against a reference: pure metrics and alignment, no I/O.

Error definitions follow Kortier et al. (Experimental methods / Results):

- **position error** ``|p_est - p_ref|`` of the hand position relative to the trunk
  (frame b), 3-D, in mm;
- **relative orientation error**: the smallest angle about which the estimated
  ``q_bt`` has to be rotated to coincide with the reference ``q_bt``, in degrees;
- **global orientation error**: the same for ``q_gb`` (trunk in the global frame);
  with the BROAD paper (Laidig et al. 2021), of the error quaternion in frame g
  ``q_err = q_gb_est q_gb_ref^-1``: total angle, **heading** error
  ``2 atan(|z / w|)`` (about the vertical) and **inclination** error
  ``2 acos(sqrt(w^2 + z^2))`` (the rest), with no heading offset removed;
- **SNR** of magnetometer l (eq. 23): ``20 log10 ||y_l||`` of the normalized reading;
  the magnet's signal counts as usable above :data:`SNR_THRESHOLD_DB` (0.5 dB).

The estimate is interpolated onto the reference's times (linear for positions and
covariances, slerp for quaternions); a reference sample outside the estimate's time
range, or next to a non-finite estimate sample, is *not covered* and left out of the
error statistics. The first ``skip`` seconds after the recording's first sample are
left out of everything (the paper discards 10 s). Where the reference has
``valid`` (``/reference/valid``, e.g. BROAD's movement phases), only its valid
samples count.

A trunk-only recording (or estimate) has global orientation errors only; the
position, relative orientation, SNR and NEES statistics are None there.

Alignment for real optical data (both optional, both applied to the *reference*):

- time: :func:`estimate_time_offset` finds the offset ``dt`` to add to the
  reference's times that maximises the correlation between the hand gyroscope's
  angular speed ``|omega_t|`` and the angular speed of the reference's
  ``q_gt = q_gb q_bt`` (trunk-only: the base gyroscope and ``q_gb``), with
  sub-sample (parabolic) precision;
- rotation: :func:`estimate_rotation_alignment` finds constant rotations
  ``X = q_{t t'}`` (hand sensor frame t to the reference's hand body frame t', on the
  right of ``q_bt``) and ``Y = q_{g' g}`` (the reference's global frame g' from the
  magnetic global frame g, on the left of ``q_gb``) such that
  ``q_bt_ref ~ q_bt X`` and ``q_gb_ref ~ Y q_gb``; they are the quaternion averages
  (Markley's eigenvector method, scipy's ``Rotation.mean``) of ``q_bt_est^-1 q_bt_ref``
  and ``q_gb_ref q_gb_est^-1`` (trunk-only: Y alone). The reference's trunk body frame is assumed to be the
  base IMU frame (positions are not rotated).

Note that the rotation alignment is estimated from the estimate itself, so it also
absorbs any constant orientation error of the estimator; use it only where the
frames really differ (optical data), never on simulations.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field, fields
from typing import Mapping

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

from fgtrack.errors import InputError
from fgtrack.interpolation import cubic_hermite
from fgtrack.models.magnetic import snr_db as _snr_db_normalized
from fgtrack.rotations import quat_angle, quat_conj, quat_mul, quat_to_rotvec
from fgtrack.types import Estimate, Recording, Reference

#: The paper's threshold [dB] above which the magnet's signal counts as usable
#: (the same value as :data:`fgtrack.summary.SNR_THRESHOLD_DB`).
SNR_THRESHOLD_DB = 0.5
#: Seconds discarded at the start of every trial in the paper.
DEFAULT_SKIP_S = 10.0
#: Default half-width [s] of the time-offset search.
DEFAULT_MAX_OFFSET_S = 1.0
#: Format name and version of :meth:`EvaluationResult.to_dict`.
RESULT_FORMAT = "fgtrack-evaluation"
RESULT_FORMAT_VERSION = 1

_IDENTITY = np.array([1.0, 0.0, 0.0, 0.0])


# --------------------------------------------------------------------------- result objects


@dataclass
class ErrorSeries:
    """Estimate and reference on the reference's times, and the errors between them.

    Every array has one row per finite reference sample at or after ``t_min``;
    rows that are not covered (``covered`` False) hold NaN in the estimate and
    error arrays. Without relative quantities (a trunk-only recording or
    estimate) the position and ``q_bt`` arrays are None.

    Attributes
    ----------
    time : (M,) array, s
    covered : (M,) bool array
    p_est, p_ref : (M, 3) arrays, m, or None
    q_bt_est, q_bt_ref : (M, 4) arrays or None
    q_gb_est, q_gb_ref : (M, 4) arrays
    cov_p_tb : (M, 3, 3) array, m^2, or None
    pos_err_mm : (M,) array, ``|p_est - p_ref|``, or None
    dist_err_mm : (M,) array, ``|p_est| - |p_ref|`` (the paper's distance difference), or None
    rel_err_deg : (M,) array or None
    glob_err_deg : (M,) array, total angle of ``q_err = q_gb_est q_gb_ref^-1``
    heading_err_deg, incl_err_deg : (M,) arrays
        Its heading ``2 atan(|z/w|)`` and inclination ``2 acos(sqrt(w^2 + z^2))`` parts.
    valid : (M,) bool array
        The reference's ``valid`` (all True without one): the samples that count.
    """

    time: np.ndarray
    covered: np.ndarray
    p_est: np.ndarray
    p_ref: np.ndarray
    q_bt_est: np.ndarray
    q_bt_ref: np.ndarray
    q_gb_est: np.ndarray
    q_gb_ref: np.ndarray
    cov_p_tb: np.ndarray | None
    pos_err_mm: np.ndarray
    dist_err_mm: np.ndarray
    rel_err_deg: np.ndarray
    glob_err_deg: np.ndarray
    heading_err_deg: np.ndarray | None = None
    incl_err_deg: np.ndarray | None = None
    valid: np.ndarray | None = None

    @property
    def counted(self) -> np.ndarray:
        """Samples in the statistics: covered and valid, (M,) bool."""
        return self.covered & (True if self.valid is None else self.valid)


@dataclass
class EvaluationResult:
    """Accuracy of one estimate; :meth:`to_dict` gives the stable JSON form.

    Keys of :meth:`to_dict` (format ``"fgtrack-evaluation"`` version 1; a value is
    None where it is undefined, e.g. no covered sample, no covariance, no alignment):

    - ``format``, ``format_version``: ``"fgtrack-evaluation"``, ``1``
    - ``method``: the estimate's method attribute (``"ekf"``, ``"smoother"``)
    - ``n_mag``: magnetometers of the recording evaluated against (their SNR is reported)
    - ``skip_s``: seconds left out after the recording's first sample
    - ``n_reference``: finite reference samples after the skip (and valid, with
      ``/reference/valid``)
    - ``n_covered``: of those, the samples with a finite (interpolated) estimate
    - ``coverage``: ``n_covered / n_reference`` (fraction 0..1)
    - ``pos_rms_mm``: RMS of the 3-D position error ``|p_est - p_ref|``
    - ``pos_mean_mm``, ``pos_p95_mm``, ``pos_max_mm``: its mean, 95th percentile, maximum
    - ``pos_rms_xyz_mm``: RMS per component of frame b (list of 3)
    - ``dist_rms_mm``: RMS of the distance difference ``|p_est| - |p_ref|``
    - ``rel_rms_deg``, ``rel_p95_deg``, ``rel_max_deg``: relative orientation (q_bt) error angle
    - ``glob_rms_deg``, ``glob_p95_deg``, ``glob_max_deg``: global orientation (q_gb) error angle
    - ``snr_threshold_db``: 0.5
    - ``snr_below_fraction``: share of the recording's samples after the skip in which no
      magnetometer's SNR exceeds the threshold (samples with every magnetometer missing left out)
    - ``snr_below_fraction_per_mag``: the same per magnetometer (list of L)
    - ``snr_median_db_per_mag``: median SNR per magnetometer (list of L)
    - ``nees_mean``: mean NEES of p_tb over the covered samples (3 dof: ~3 if consistent)
    - ``nees_interval_95``: [lo, hi], the 95 % interval of the mean NEES of a consistent
      estimator, ``chi2(3K).ppf([.025, .975]) / K`` for K samples (it assumes independent
      samples, so it is optimistic for errors correlated in time)
    - ``nees_in_interval_fraction``: share of the samples whose NEES lies in the per-sample
      95 % interval ``chi2(3).ppf([.025, .975])`` (~0.95 if consistent)
    - ``nees_samples_effective``: what the samples are worth as independent ones, given how
      their errors are correlated in time (:func:`effective_samples`): a constant error,
      about 1.5
    - ``nees_interval_95_correlated``: the 95 % interval of the mean NEES of a consistent
      estimator with errors as correlated as these, ``chi2(3 K').ppf([.025, .975]) / K'``
      for K' effective samples: what a single trial can tell
    - ``time_offset_s``: offset added to the reference's times (``align_time``), else None
    - ``rel_alignment_q``, ``rel_alignment_deg``: X = q_tt' and its angle (``align_rotation``),
      with q_bt_ref ~ q_bt X; else None
    - ``glob_alignment_q``, ``glob_alignment_deg``: Y = q_g'g and its angle, with
      q_gb_ref ~ Y q_gb; else None
    - ``glob_ori_rms_deg``, ``heading_rms_deg``, ``inclination_rms_deg``: the BROAD
      paper's metrics: RMS of the total angle (equal to ``glob_rms_deg``), the heading
      ``2 atan(|z/w|)`` and the inclination ``2 acos(sqrt(w^2 + z^2))`` of
      ``q_err = q_gb_est q_gb_ref^-1``, no heading offset removed

    Position, relative orientation, SNR and NEES values are None (SNR lists empty)
    for a trunk-only recording or estimate. ``series`` (the error time series) is not
    part of the dictionary.
    """

    method: str | None
    n_mag: int
    skip_s: float
    n_reference: int
    n_covered: int
    coverage: float | None
    pos_rms_mm: float | None
    pos_mean_mm: float | None
    pos_p95_mm: float | None
    pos_max_mm: float | None
    pos_rms_xyz_mm: list | None
    dist_rms_mm: float | None
    rel_rms_deg: float | None
    rel_p95_deg: float | None
    rel_max_deg: float | None
    glob_rms_deg: float | None
    glob_p95_deg: float | None
    glob_max_deg: float | None
    snr_threshold_db: float
    snr_below_fraction: float | None
    snr_below_fraction_per_mag: list
    snr_median_db_per_mag: list
    nees_mean: float | None = None
    nees_interval_95: list | None = None
    nees_in_interval_fraction: float | None = None
    time_offset_s: float | None = None
    rel_alignment_q: list | None = None
    rel_alignment_deg: float | None = None
    glob_alignment_q: list | None = None
    glob_alignment_deg: float | None = None
    glob_ori_rms_deg: float | None = None
    heading_rms_deg: float | None = None
    inclination_rms_deg: float | None = None
    nees_samples_effective: float | None = None
    nees_interval_95_correlated: list | None = None
    series: ErrorSeries | None = field(default=None, repr=False, compare=False)

    def to_dict(self) -> dict:
        """The stable JSON-serialisable form (keys in the class docstring); NaN becomes None."""
        out = {"format": RESULT_FORMAT, "format_version": RESULT_FORMAT_VERSION}
        for f in fields(self):
            if f.name != "series":
                out[f.name] = _jsonable(getattr(self, f.name))
        return out

    @classmethod
    def from_dict(cls, d: Mapping) -> "EvaluationResult":
        """Inverse of :meth:`to_dict` (without ``series``); unknown keys are ignored."""
        if d.get("format", RESULT_FORMAT) != RESULT_FORMAT:
            raise InputError(f"format: {d.get('format')!r}, expected {RESULT_FORMAT!r}")
        names = {f.name for f in fields(cls)} - {"series"}
        return cls(**{k: v for k, v in d.items() if k in names})


# --------------------------------------------------------------------------- evaluation


def evaluate(
    recording: Recording,
    estimate: Estimate,
    skip: float = DEFAULT_SKIP_S,
    align_time: bool = False,
    align_rotation: bool = False,
    max_offset: float = DEFAULT_MAX_OFFSET_S,
) -> EvaluationResult:
    """Accuracy of ``estimate`` against ``recording.reference``.

    Parameters
    ----------
    recording : Recording
        Must have a reference. Its magnetometers give the SNR statistics, so pass
        the magnetometer subset the estimate used (e.g. ``select_magnetometers([0])``).
    estimate : Estimate
    skip : float, s
        Left out after ``recording.time[0]`` (on the recording's clock).
    align_time : bool
        Estimate and apply a time offset of the reference (:func:`estimate_time_offset`).
    align_rotation : bool
        Estimate and apply constant frame rotations of the reference
        (:func:`estimate_rotation_alignment`), after the time alignment.
    max_offset : float, s
        Half-width of the time-offset search.

    Returns
    -------
    EvaluationResult
        With ``series`` set.

    Raises
    ------
    InputError
        ``"/reference: missing, cannot evaluate"`` without a reference; alignment
        that finds nothing to align.
    """
    ref = recording.reference
    if ref is None:
        raise InputError("/reference: missing, cannot evaluate")
    t_min = float(recording.time[0]) + float(skip)
    offset = None
    if align_time:
        offset = estimate_time_offset(recording, max_offset=max_offset)
        ref = shift_reference(ref, offset)
    X = Y = None
    if align_rotation:
        X, Y = estimate_rotation_alignment(ref, estimate, t_min=t_min)
        ref = apply_rotation_alignment(ref, X, Y)
    s = error_series(ref, estimate, t_min=t_min)

    c = s.counted
    n_ref, n_cov = int(np.sum(s.valid)), int(np.sum(c))
    relative = s.p_est is not None
    empty = np.zeros(0)
    pe = s.pos_err_mm[c] if relative else empty
    rel = s.rel_err_deg[c] if relative else empty
    if recording.setup.has_magnet:
        snr = recording_snr_db(recording)[recording.time >= t_min]
        below_all, below_per, median_per = _snr_stats(snr, SNR_THRESHOLD_DB)
    else:  # no magnet, no signal to speak of
        below_all, below_per, median_per = None, [], []
    nees = _nees_stats(s) if s.cov_p_tb is not None else (None,) * 5
    return EvaluationResult(
        method=estimate.method,
        n_mag=int(recording.setup.n_mag),
        skip_s=float(skip),
        n_reference=n_ref,
        n_covered=n_cov,
        coverage=n_cov / n_ref if n_ref else None,
        pos_rms_mm=_rms(pe),
        pos_mean_mm=_stat(np.mean, pe),
        pos_p95_mm=_stat(lambda x: np.percentile(x, 95), pe),
        pos_max_mm=_stat(np.max, pe),
        pos_rms_xyz_mm=([_rms(1e3 * (s.p_est[c, i] - s.p_ref[c, i])) for i in range(3)]
                        if n_cov and relative else None),
        dist_rms_mm=_rms(s.dist_err_mm[c]) if relative else None,
        rel_rms_deg=_rms(rel),
        rel_p95_deg=_stat(lambda x: np.percentile(x, 95), rel),
        rel_max_deg=_stat(np.max, rel),
        glob_rms_deg=_rms(s.glob_err_deg[c]),
        glob_p95_deg=_stat(lambda x: np.percentile(x, 95), s.glob_err_deg[c]),
        glob_max_deg=_stat(np.max, s.glob_err_deg[c]),
        snr_threshold_db=SNR_THRESHOLD_DB,
        snr_below_fraction=below_all,
        snr_below_fraction_per_mag=below_per,
        snr_median_db_per_mag=median_per,
        nees_mean=nees[0],
        nees_interval_95=nees[1],
        nees_in_interval_fraction=nees[2],
        nees_samples_effective=nees[3],
        nees_interval_95_correlated=nees[4],
        time_offset_s=offset,
        rel_alignment_q=None if X is None else X.tolist(),
        rel_alignment_deg=None if X is None else float(np.degrees(quat_angle(_IDENTITY, X))),
        glob_alignment_q=None if Y is None else Y.tolist(),
        glob_alignment_deg=None if Y is None else float(np.degrees(quat_angle(_IDENTITY, Y))),
        glob_ori_rms_deg=_rms(s.glob_err_deg[c]),
        heading_rms_deg=_rms(s.heading_err_deg[c]),
        inclination_rms_deg=_rms(s.incl_err_deg[c]),
        series=s,
    )


def error_series(ref: Reference, estimate: Estimate, t_min: float = -np.inf) -> ErrorSeries:
    """The estimate interpolated onto the reference's times at or after ``t_min``, and the errors.

    Parameters
    ----------
    ref : Reference
    estimate : Estimate
    t_min : float, s

    Returns
    -------
    ErrorSeries
    """
    keep = ref.time >= t_min
    t = ref.time[keep]
    relative = ref.p_tb is not None and estimate.p_tb is not None
    q_gb_ref = ref.q_gb[keep]
    q_gb_est = interpolate_slerp(estimate.time, estimate.q_gb, t)
    valid = np.ones(t.shape, dtype=bool) if ref.valid is None else np.asarray(ref.valid, dtype=bool)[keep]
    finite_ref = _finite_rows(q_gb_ref)
    covered = _finite_rows(q_gb_est)
    rel = {}
    if relative:
        rel = {"p_ref": ref.p_tb[keep], "q_bt_ref": ref.q_bt[keep],
               "p_est": interpolate_linear(estimate.time, estimate.p_tb, t),
               "q_bt_est": interpolate_slerp(estimate.time, estimate.q_bt, t)}
        finite_ref &= _finite_rows(rel["p_ref"]) & _finite_rows(rel["q_bt_ref"])
        covered &= _finite_rows(rel["p_est"]) & _finite_rows(rel["q_bt_est"])
    cov = None
    if relative and estimate.cov_p_tb is not None:
        cov = interpolate_linear(estimate.time, estimate.cov_p_tb.reshape(-1, 9), t).reshape(-1, 3, 3)[finite_ref]
    # Non-finite reference rows are not reference samples at all.
    covered = (finite_ref & covered)[finite_ref]
    t, valid, q_gb_ref, q_gb_est = t[finite_ref], valid[finite_ref], q_gb_ref[finite_ref], q_gb_est[finite_ref]
    rel = {k: v[finite_ref] for k, v in rel.items()}
    nan = ~covered
    with np.errstate(invalid="ignore"):
        glob, heading, incl = orientation_errors_deg(q_gb_est, q_gb_ref)
        errors = {}
        if relative:
            errors = {
                "pos_err_mm": 1e3 * np.linalg.norm(rel["p_est"] - rel["p_ref"], axis=-1),
                "dist_err_mm": 1e3 * (np.linalg.norm(rel["p_est"], axis=-1) - np.linalg.norm(rel["p_ref"], axis=-1)),
                "rel_err_deg": np.degrees(quat_angle(rel["q_bt_est"], rel["q_bt_ref"])),
            }
    for a in (glob, heading, incl, *errors.values()):
        a[nan] = np.nan
    return ErrorSeries(
        time=t, covered=covered, p_est=rel.get("p_est"), p_ref=rel.get("p_ref"), q_bt_est=rel.get("q_bt_est"),
        q_bt_ref=rel.get("q_bt_ref"), q_gb_est=q_gb_est, q_gb_ref=q_gb_ref, cov_p_tb=cov,
        pos_err_mm=errors.get("pos_err_mm"), dist_err_mm=errors.get("dist_err_mm"),
        rel_err_deg=errors.get("rel_err_deg"), glob_err_deg=glob, heading_err_deg=heading, incl_err_deg=incl,
        valid=valid,
    )


def orientation_errors_deg(q_est: np.ndarray, q_ref: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The BROAD paper's errors of ``q_err = q_est q_ref^-1`` (in the global frame), degrees.

    Parameters
    ----------
    q_est, q_ref : (..., 4) arrays
        Global orientations q_gb (w, x, y, z).

    Returns
    -------
    total, heading, inclination : (...) arrays, deg
        The rotation angle of ``q_err``; its heading part ``2 atan(|z / w|)``
        (rotation about the vertical); its inclination part
        ``2 acos(sqrt(w^2 + z^2))``. All invariant to the quaternions' signs
        and accurate for small angles.
    """
    q = quat_mul(q_est, quat_conj(q_ref))
    w, z = q[..., 0], q[..., 3]
    total = 2.0 * np.arctan2(np.linalg.norm(q[..., 1:], axis=-1), np.abs(w))
    heading = 2.0 * np.arctan2(np.abs(z), np.abs(w))
    # 2 acos(sqrt(w^2 + z^2)) written with atan2: acos loses half the digits near 1.
    inclination = 2.0 * np.arctan2(np.hypot(q[..., 1], q[..., 2]), np.hypot(w, z))
    return np.degrees(total), np.degrees(heading), np.degrees(inclination)


def gap_oracle_error_mm(ref: Reference, t: np.ndarray, start: float, length: float,
                        causal: bool = False) -> np.ndarray:
    """Position error [mm] of an oracle's bridge over a gap without any data, at the times ``t``.

    A yardstick for judging an estimator's error inside a gap, not an estimate:
    the oracle knows the reference at the gap's edges. Offline (default): the
    cubic Hermite between the reference positions and velocities (central
    differences) at the last sample before ``start`` and the first at or after
    ``start + length``, the minimum-acceleration path that a smoother without data
    inside the gap can at best produce. Causal: the reference position at the last
    sample before the gap, held.

    Parameters
    ----------
    ref : Reference
        With finite rows around the gap.
    t : (K,) array, s
        Query times.
    start, length : float, s
        The gap ``start <= t < start + length``.
    causal : bool

    Returns
    -------
    (K,) array, mm
        NaN outside the gap.
    """
    t = np.asarray(t, dtype=float)
    tr, p = ref.time, ref.p_tb
    i0 = int(np.searchsorted(tr, start)) - 1
    i1 = int(np.searchsorted(tr, start + length))
    if i0 < 1 or i1 >= tr.size - 1:
        raise InputError(f"gap {start:g}+{length:g} s: the reference must extend past both of its ends")
    inside = (t >= start) & (t < start + length)
    if causal:
        bridged = np.broadcast_to(p[i0], (int(inside.sum()), 3))
    else:
        h = tr[i1] - tr[i0]
        v0, v1 = ((p[i + 1] - p[i - 1]) / (tr[i + 1] - tr[i - 1]) for i in (i0, i1))
        bridged = cubic_hermite((t[inside] - tr[i0]) / h, p[i0], v0 * h, p[i1], v1 * h)
    out = np.full(t.shape, np.nan)
    out[inside] = 1e3 * np.linalg.norm(bridged - interpolate_linear(tr, p, t[inside]), axis=1)
    return out


def magnetometers_used(estimate: Estimate, n_mag: int) -> list[int] | None:
    """The magnetometer subset an estimate says it used (attribute ``magnetometers``), or None for all.

    The attribute is ``"all"``, a comma-separated list of indices (``"0"``, ``"0,2"``) or a
    list of ints; absent means all.

    Raises
    ------
    InputError
        If it names indices the recording does not have.
    """
    v = estimate.attrs.get("magnetometers")
    if v is None or (isinstance(v, str) and v.strip().lower() in ("", "all")):
        return None
    try:
        idx = [int(x) for x in (v.split(",") if isinstance(v, str) else np.atleast_1d(v))]
    except (TypeError, ValueError):
        raise InputError(f"attrs magnetometers: {v!r}, expected 'all' or indices such as '0,2'") from None
    if not idx or any(not 0 <= i < n_mag for i in idx):
        raise InputError(f"attrs magnetometers: {v!r}, but the recording has magnetometers 0..{n_mag - 1}")
    return None if sorted(idx) == list(range(n_mag)) else idx


def recording_snr_db(recording: Recording) -> np.ndarray:
    """SNR (eq. 23) of every magnetometer sample, (N, L) dB; NaN where a sample is missing."""
    mag = recording.mag
    if recording.setup.mag_unit == "uT":
        mag = mag / recording.setup.earth_field_uT
    with np.errstate(divide="ignore", invalid="ignore"):
        return _snr_db_normalized(mag)


def snr_above(snr: np.ndarray, threshold_db: float = SNR_THRESHOLD_DB) -> np.ndarray:
    """Samples in which some magnetometer's SNR exceeds the threshold: (N, L) -> (N,) bool."""
    with np.errstate(invalid="ignore"):
        return np.any(np.nan_to_num(snr, nan=-np.inf) > threshold_db, axis=-1)


# --------------------------------------------------------------------------- interpolation


def _bracket(t: np.ndarray, tq: np.ndarray):
    """Left index and weight of each query time in ``t``; ``inside`` False outside [t0, tN]."""
    tq = np.asarray(tq, dtype=float)
    n = t.shape[0]
    inside = (tq >= t[0]) & (tq <= t[-1])
    if n == 1:
        return np.zeros(tq.shape, int), np.zeros(tq.shape), inside
    i0 = np.clip(np.searchsorted(t, tq, side="right") - 1, 0, n - 2)
    w = (tq - t[i0]) / (t[i0 + 1] - t[i0])
    return i0, np.clip(w, 0.0, 1.0), inside


def interpolate_linear(t: np.ndarray, x: np.ndarray, tq: np.ndarray) -> np.ndarray:
    """Linear interpolation of rows ``x`` (N, ...) sampled at ``t`` onto ``tq`` (M,).

    NaN outside ``[t[0], t[-1]]`` (no extrapolation) and wherever a neighbour that
    carries weight is not finite; a query that hits a sample exactly takes that sample.
    """
    x = np.asarray(x, dtype=float)
    i0, w, inside = _bracket(t, tq)
    i1 = np.minimum(i0 + 1, x.shape[0] - 1)
    wb = w.reshape(w.shape + (1,) * (x.ndim - 1))
    with np.errstate(invalid="ignore"):
        out = np.where(wb == 0.0, x[i0], np.where(wb == 1.0, x[i1], (1.0 - wb) * x[i0] + wb * x[i1]))
    out[~inside] = np.nan
    return out


def interpolate_slerp(t: np.ndarray, q: np.ndarray, tq: np.ndarray) -> np.ndarray:
    """Spherical linear interpolation of unit quaternions (N, 4) at ``t`` onto ``tq`` (scipy's ``Slerp``).

    Takes the shorter arc; NaN rules as :func:`interpolate_linear`; a query
    that hits a sample exactly takes that sample.
    """
    q = np.asarray(q, dtype=float)
    i0, w, inside = _bracket(t, tq)
    i1 = np.minimum(i0 + 1, q.shape[0] - 1)
    finite = _finite_rows(q)
    out = np.full(i0.shape + (4,), np.nan)
    between = inside & (w > 0.0) & (w < 1.0) & finite[i0] & finite[i1]
    if between.any() and q.shape[0] > 1:
        # Slerp needs finite rotations: missing rows become the identity, and no query uses them.
        rots = Rotation.from_quat(np.where(finite[:, None], q, _IDENTITY), scalar_first=True)
        times = np.asarray(t, dtype=float)
        mid = Slerp(times, rots)(np.asarray(tq, dtype=float)[between]).as_quat(scalar_first=True)
        # Keep the sign of the left sample, as the interpolated path starts from it.
        flip = np.sum(mid * q[i0[between]], axis=-1) < 0
        out[between] = np.where(flip[:, None], -mid, mid)
    out = np.where((w == 0.0)[:, None], q[i0], np.where((w == 1.0)[:, None], q[i1], out))
    out[~inside] = np.nan
    return out


# --------------------------------------------------------------------------- alignment


def reference_angular_speed(ref: Reference) -> tuple[np.ndarray, np.ndarray]:
    """Angular speed of the hand from the reference, ``|omega|`` of ``q_gt = q_gb q_bt`` (trunk-only: of ``q_gb``).

    Differentiates consecutive samples, ``|Log(q_gt[k]^-1 q_gt[k+1])| / dt``, and
    assigns each value to the midpoint time (no half-sample bias).

    Returns
    -------
    t_mid : (M-1,) array, s
    speed : (M-1,) array, rad/s
    """
    q_gt = ref.q_gb if ref.q_bt is None else quat_mul(ref.q_gb, ref.q_bt)
    dq = quat_mul(quat_conj(q_gt[:-1]), q_gt[1:])
    with np.errstate(invalid="ignore"):
        ang = np.linalg.norm(quat_to_rotvec(dq), axis=-1)
    dt = np.diff(ref.time)
    return 0.5 * (ref.time[:-1] + ref.time[1:]), ang / dt


def estimate_time_offset(
    recording: Recording,
    reference: Reference | None = None,
    max_offset: float = DEFAULT_MAX_OFFSET_S,
) -> float:
    """Offset [s] to add to the reference's times to put them on the recording's clock.

    Maximises the Pearson correlation between the hand gyroscope's angular speed
    ``|recording.target_gyr|`` (trunk-only: ``|recording.base_gyr|``) at the recording's times and the reference's angular
    speed (:func:`reference_angular_speed`) shifted by the candidate offset, over
    offsets ``k * dt`` with ``|k dt| <= max_offset`` (dt the recording's median
    period), then refines the peak by parabolic interpolation, twice (on the sample
    grid, then on a quarter-sample grid around the first estimate).

    Parameters
    ----------
    recording : Recording
    reference : Reference, optional
        Defaults to ``recording.reference``.
    max_offset : float, s

    Raises
    ------
    InputError
        Without a reference, without motion, or if the peak lies at the edge of
        the search range.
    """
    ref = recording.reference if reference is None else reference
    if ref is None:
        raise InputError("/reference: missing, cannot align")
    gyro = np.linalg.norm(recording.base_gyr if ref.q_bt is None else recording.target_gyr, axis=-1)
    t_mid, speed = reference_angular_speed(ref)
    dt = recording.dt
    k_max = max(1, int(math.floor(max_offset / dt)))

    def corr(delta: float) -> float:
        r = interpolate_linear(t_mid, speed, recording.time - delta)
        ok = np.isfinite(r) & np.isfinite(gyro)
        if np.sum(ok) < 10:
            return -np.inf
        a, b = gyro[ok] - gyro[ok].mean(), r[ok] - r[ok].mean()
        den = math.sqrt(float(np.dot(a, a) * np.dot(b, b)))
        return float(np.dot(a, b) / den) if den > 0 else -np.inf

    lags = np.arange(-k_max, k_max + 1) * dt
    c = np.array([corr(d) for d in lags])
    if not np.any(np.isfinite(c)):
        raise InputError("time alignment: no overlap or no motion between the hand gyroscope and the reference")
    j = int(np.argmax(c))
    if j == 0 or j == lags.size - 1:
        raise InputError(
            f"time alignment: correlation peak at the edge of the search range (+-{max_offset:g} s); "
            "widen the search range")
    delta = lags[j] + dt * _parabola_peak(c[j - 1], c[j], c[j + 1])
    h = 0.25 * dt
    delta += h * _parabola_peak(corr(delta - h), corr(delta), corr(delta + h))
    return float(delta)


def _parabola_peak(cm: float, c0: float, cp: float) -> float:
    """Vertex of the parabola through (-1, cm), (0, c0), (1, cp), clipped to [-1, 1]."""
    den = cm - 2.0 * c0 + cp
    if not np.isfinite(den) or den >= 0:
        return 0.0
    return float(np.clip(0.5 * (cm - cp) / den, -1.0, 1.0))


def shift_reference(ref: Reference, offset: float) -> Reference:
    """The reference with ``offset`` [s] added to its times."""
    return dataclasses.replace(ref, time=ref.time + offset)


def average_quaternion(q: np.ndarray, weights: np.ndarray | None = None) -> np.ndarray:
    """Mean rotation of unit quaternions (K, 4), sign-invariant (Markley et al. 2007; scipy's ``Rotation.mean``).

    The eigenvector of the largest eigenvalue of ``sum w_k q_k q_k^T``; returned with w >= 0.
    """
    rots = Rotation.from_quat(np.asarray(q, dtype=float), scalar_first=True)
    return rots.mean(weights=weights).as_quat(canonical=True, scalar_first=True)


def estimate_rotation_alignment(ref: Reference, estimate: Estimate, t_min: float = -np.inf):
    """Constant frame rotations between the reference and the sensors.

    Returns
    -------
    X : (4,) array or None
        ``q_tt'``, with ``q_bt_ref ~ q_bt_est X``: average of ``q_bt_est^-1 q_bt_ref``
        (None without relative orientations: trunk-only).
    Y : (4,) array
        ``q_g'g``, with ``q_gb_ref ~ Y q_gb_est``: average of ``q_gb_ref q_gb_est^-1``.

    Raises
    ------
    InputError
        If no reference sample at or after ``t_min`` is covered by the estimate.
    """
    s = error_series(ref, estimate, t_min=t_min)
    c = s.counted
    if not np.any(c):
        raise InputError("rotation alignment: no reference sample is covered by the estimate")
    X = None if s.q_bt_est is None else average_quaternion(quat_mul(quat_conj(s.q_bt_est[c]), s.q_bt_ref[c]))
    Y = average_quaternion(quat_mul(s.q_gb_ref[c], quat_conj(s.q_gb_est[c])))
    return X, Y


def apply_rotation_alignment(ref: Reference, X: np.ndarray | None, Y: np.ndarray) -> Reference:
    """The reference expressed in the sensor frames: ``q_bt_ref X^-1`` (if X) and ``Y^-1 q_gb_ref``."""
    q_bt = ref.q_bt if X is None else quat_mul(ref.q_bt, quat_conj(X))
    return dataclasses.replace(ref, q_bt=q_bt, q_gb=quat_mul(quat_conj(Y), ref.q_gb))


# --------------------------------------------------------------------------- formatting


#: Rows of :func:`format_results`: (label, key, format).
TABLE_ROWS = (
    ("position RMS [mm]", "pos_rms_mm", "{:.1f}"),
    ("position p95 [mm]", "pos_p95_mm", "{:.1f}"),
    ("distance RMS [mm]", "dist_rms_mm", "{:.1f}"),
    ("relative orientation RMS [deg]", "rel_rms_deg", "{:.2f}"),
    ("global orientation RMS [deg]", "glob_rms_deg", "{:.2f}"),
    ("  heading RMS [deg]", "heading_rms_deg", "{:.2f}"),
    ("  inclination RMS [deg]", "inclination_rms_deg", "{:.2f}"),
    ("coverage [%]", "coverage", "pct"),
    ("SNR < 0.5 dB [% of time]", "snr_below_fraction", "pct"),
    ("NEES mean (3 dof)", "nees_mean", "{:.2f}"),
    ("time offset [ms]", "time_offset_s", "ms"),
    ("relative alignment [deg]", "rel_alignment_deg", "{:.2f}"),
    ("global alignment [deg]", "glob_alignment_deg", "{:.2f}"),
)


def format_results(results: Mapping[str, EvaluationResult]) -> str:
    """A plain-text table, one column per labelled result; rows that are None everywhere are left out."""
    labels = list(results)
    cells = []
    for title, key, fmt in TABLE_ROWS:
        values = [getattr(results[k], key) for k in labels]
        if all(v is None for v in values):
            continue
        if key == "nees_mean":
            parts = []
            for r in (results[k] for k in labels):
                if r.nees_mean is None:
                    parts.append("n/a")
                else:
                    lo, hi = r.nees_interval_95_correlated or r.nees_interval_95
                    parts.append(f"{r.nees_mean:.2f} [{lo:.2f}, {hi:.2f}]")
            cells.append((title + " [95% interval, correlated errors]", parts))
            continue
        cells.append((title, [_fmt(v, fmt) for v in values]))
    r0 = results[labels[0]]
    header = f"after the first {r0.skip_s:g} s, {r0.n_reference} reference samples, {r0.n_mag} magnetometer(s)"
    w0 = max(len(t) for t, _ in cells)
    widths = [max(len(lab), *(len(c[1][i]) for c in cells)) for i, lab in enumerate(labels)]
    lines = [header, " " * w0 + "".join(f"  {lab:>{w}}" for lab, w in zip(labels, widths))]
    for title, parts in cells:
        lines.append(f"{title:<{w0}}" + "".join(f"  {p:>{w}}" for p, w in zip(parts, widths)))
    return "\n".join(lines)


def _fmt(v, fmt: str) -> str:
    if v is None:
        return "n/a"
    if fmt == "pct":
        return f"{100 * v:.1f}"
    if fmt == "ms":
        return f"{1e3 * v:.1f}"
    return fmt.format(v)


# --------------------------------------------------------------------------- helpers


def _finite_rows(a: np.ndarray) -> np.ndarray:
    return np.all(np.isfinite(a.reshape(a.shape[0], -1)), axis=1)


def _rms(x: np.ndarray) -> float | None:
    return float(np.sqrt(np.mean(np.square(x)))) if np.size(x) else None


def _stat(f, x: np.ndarray) -> float | None:
    return float(f(x)) if np.size(x) else None


def _snr_stats(snr: np.ndarray, threshold: float):
    """Share below threshold of all magnetometers together and of each, and median per magnetometer."""
    valid = np.isfinite(snr)
    any_valid = valid.any(axis=1)
    above = snr_above(snr, threshold)
    below_all = float(np.mean(~above[any_valid])) if any_valid.any() else None
    per, med = [], []
    for l in range(snr.shape[1]):
        v = valid[:, l]
        per.append(float(np.mean(snr[v, l] <= threshold)) if v.any() else None)
        med.append(float(np.median(snr[v, l])) if v.any() else None)
    return below_all, per, med


def _nees_stats(s: ErrorSeries):
    """Mean NEES of p_tb, its 95 % intervals for a consistent estimator (independent samples; samples as
    correlated as the errors are), share of samples inside theirs, effective number of samples."""
    from scipy.stats import chi2

    c = s.covered & _finite_rows(s.cov_p_tb)
    e = s.p_est[c] - s.p_ref[c]
    P = s.cov_p_tb[c]
    none = (None,) * 5
    if not e.shape[0]:
        return none
    z = whitened_errors(e, P)
    z = z[np.all(np.isfinite(z), axis=1)]
    nees = np.sum(z * z, axis=1)
    K = nees.size
    if not K:
        return none
    lo, hi = chi2.ppf([0.025, 0.975], 3 * K) / K
    plo, phi = chi2.ppf([0.025, 0.975], 3)
    inside = float(np.mean((nees >= plo) & (nees <= phi)))
    k_eff = effective_samples(z)
    clo, chi = 3.0 * chi2.ppf([0.025, 0.975], 3 * k_eff) / (3 * k_eff)
    return float(np.mean(nees)), [float(lo), float(hi)], inside, float(k_eff), [float(clo), float(chi)]


def effective_samples(z: np.ndarray) -> float:
    """How many independent samples a series of whitened errors is worth for its mean NEES.

    Under consistency ``z_k`` (K, d) is zero-mean with unit covariance but may
    be correlated in time; with ``rho(j)`` its autocorrelation at lag j (about
    zero, not about the sample mean: a constant error is a correlation, not a
    mean), the mean NEES has the variance of ``K / tau`` independent samples,
    ``tau = 1 + 2 sum_j rho(j)^2`` (for Gaussian z, ``cov(|z_k|^2, |z_l|^2)
    = 2 d rho^2``), summed over lags up to five times the running ``tau``
    (Sokal's window). An error that stays the same over the series is worth
    about 1.5 samples, white errors K.

    Parameters
    ----------
    z : (K, d) array
        Whitened errors in time order (``|z_k|^2`` the NEES of sample k).

    Returns
    -------
    float
        Between 1 and K.
    """
    K = z.shape[0]
    if K < 2:
        return float(K)
    n = 1 << int(np.ceil(np.log2(2 * K)))
    f = np.fft.rfft(z, n=n, axis=0)
    acf = np.fft.irfft(np.sum(f * np.conj(f), axis=1), n=n)[:K]
    if acf[0] <= 0.0:
        return float(K)
    rho2 = (acf / acf[0]) ** 2
    tau = 1.0
    for j in range(1, K):
        tau += 2.0 * rho2[j]
        if j >= 5.0 * tau:
            break
    return float(min(K, max(1.0, K / tau)))


def whitened_errors(e: np.ndarray, P: np.ndarray) -> np.ndarray:
    """Whitened errors ``C_k^-1 e_k`` with ``P_k = C_k C_k^T`` (Cholesky): ``|z_k|^2`` is sample k's NEES.

    Parameters
    ----------
    e : (K, d) array
        Errors (estimate - reference), any unit.
    P : (K, d, d) array
        Their covariances, that unit squared.

    Returns
    -------
    (K, d) array
        Dimensionless; NaN rows where ``P_k`` is not positive definite.
    """
    try:
        return np.linalg.solve(np.linalg.cholesky(P), e[..., None])[..., 0]
    except np.linalg.LinAlgError:  # a singular covariance somewhere: per sample
        z = np.full(e.shape, np.nan)
        for k in range(e.shape[0]):
            try:
                z[k] = np.linalg.solve(np.linalg.cholesky(P[k]), e[k])
            except np.linalg.LinAlgError:
                pass
        return z


def _jsonable(v):
    if isinstance(v, np.ndarray):
        return [_jsonable(x) for x in v.tolist()]
    if isinstance(v, (list, tuple)):
        return [_jsonable(x) for x in v]
    if isinstance(v, np.generic):
        v = v.item()
    if isinstance(v, float) and not math.isfinite(v):
        return None
    return v
