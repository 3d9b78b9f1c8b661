"""Input preparation: everything the filter needs that depends on the measurements only.

Held and bridged IMU inputs with their gap ages and errors (:mod:`fgtrack.bridging`),
NaN and saturation masks, stillness and level flags (the GLRT), the
relative-accelerometer gate, visibility of the magnet and the measured
magnetometer noise floor are computed for the whole recording before the
loop (each is causal: sample k uses the data up to k only), so the per-sample
work is the compiled kernels' alone.
"""

from __future__ import annotations

import warnings
from dataclasses import asdict, dataclass
from functools import partial
from typing import NamedTuple

import numpy as np

from fgtrack.bridging import bridge_error_sigma, extrapolate_missing, hold_missing, samples_since_valid
from fgtrack.ekf.layout import U_COLS, U_FB, U_FT, U_TIME
from fgtrack.ekf.options import EkfOptions
from fgtrack.models.magnetic import MagneticParams
from fgtrack.models.noise import MIN_NOISE_SAMPLES, magnetometer_sigma, windowed_white_noise
from fgtrack.models.stillness import GlrtOptions, detect_still
from fgtrack.types import Recording


class Data(NamedTuple):
    """The per-sample inputs of the compiled loop, (N, ...) arrays (see :mod:`fgtrack.ekf.layout` for ``step``)."""

    step: np.ndarray          # (N, U_COLS): held f_b, w_b, f_t, w_t, time, gap ages, bridge errors
    mag: np.ndarray           # (N, L, 3), zeros where invalid
    mag_valid: np.ndarray     # (N, L, 3) bool
    mag_any: np.ndarray       # (N,) bool
    mag_all: np.ndarray       # (N,) bool: every axis of every magnetometer valid
    visible: np.ndarray       # (N,) bool: the magnet's field shows in the readings
    sigma_inc_b: np.ndarray   # (N,) inclination noise of the base [m/s^2], inf: no update
    sigma_inc_t: np.ndarray   # (N,) the same for the target
    relative: np.ndarray      # (N,) bool: the relative accelerometer model applies
    zupt: np.ndarray          # (N,) bool: both units still
    gap_end_b: np.ndarray     # (N,) bool: the base IMU's first sample after a long gap
    gap_end_t: np.ndarray     # (N,) bool: the same for the target IMU
    noise_floor_sq: np.ndarray  # (N,) squared magnetometer noise floor in force at each sample


@dataclass
class Inputs:
    """:class:`Data` and what the Python side (start, recovery, diagnostics) needs besides."""

    data: Data
    time: np.ndarray
    mag_raw: np.ndarray
    mag_sat: np.ndarray       # (N, L, 3) int8: -1 / +1 where an axis is saturated (clipped), else 0
    mag_limit: float          # its limit, unit of /mag
    still_b: np.ndarray
    still_t: np.ndarray

    @property
    def f_b(self) -> np.ndarray:
        return self.data.step[:, U_FB:U_FB + 3]

    @property
    def f_t(self) -> np.ndarray:
        return self.data.step[:, U_FT:U_FT + 3]

    def saturation(self, k: int) -> dict:
        """:class:`fgtrack.initialization.PoseFit` keywords for sample k's saturated axes."""
        if not self.mag_sat[k].any():
            return {}
        return {"saturated": self.mag_sat[k], "limit": self.mag_limit}


def _slow(gyr: np.ndarray, time: np.ndarray, max_rate: float, max_angular_acc: float, lag: int = 3) -> np.ndarray:
    """Samples whose rate [rad/s] and angular acceleration [rad/s^2] are small, (N,) bool.

    A turning unit away from the centre of rotation feels ``dw/dt x r`` even
    while its rate passes through zero; the angular acceleration shows it. It
    is differenced over ``lag`` samples (causal), which divides the gyroscope
    noise in it by about ``lag``. A lost sample counts as its last valid one
    (else every sample within ``lag`` of a lost packet would count as fast).
    """
    gyr = hold_missing(gyr)
    with np.errstate(invalid="ignore"):
        wdot = np.full(len(time), np.inf)
        wdot[lag:] = np.linalg.norm(gyr[lag:] - gyr[:-lag], axis=1) / (time[lag:] - time[:-lag])
        return (np.linalg.norm(gyr, axis=1) < max_rate) & (wdot < max_angular_acc)


def _inclination_sigma(level: np.ndarray, ok: np.ndarray, options: EkfOptions) -> np.ndarray:
    """Per-sample inclination noise [m/s^2]: small when level, inflated when moving; inf = no update.

    Moving samples are used on every ``moving_every``-th sample with the noise
    scaled to carry the information of all of them.
    """
    a = options.accelerometer
    n = max(int(a.moving_every), 1)
    moving = np.where(np.arange(len(level)) % n == 0, a.sigma_moving / np.sqrt(n), np.inf)
    return np.where(ok, np.where(level, a.sigma_still, moving), np.inf)


def _gap_ends(age: np.ndarray, time: np.ndarray, min_gap: float) -> np.ndarray:
    """First valid samples after at least ``min_gap`` seconds without one (not the recording's first), (N,) bool."""
    out = np.zeros(len(age), dtype=bool)
    if len(age) < 2:
        return out
    k = np.flatnonzero((age[1:] == 0) & (age[:-1] > 0)) + 1
    last = k - age[k - 1] - 1                  # the last valid sample before the gap
    ok = (last >= 0) & (time[k] - time[np.maximum(last, 0)] >= min_gap)
    out[k[ok]] = True
    return out


def noise_floor(mag: np.ndarray, time: np.ndarray, options: EkfOptions, unit_per_uT: float) -> np.ndarray:
    """Squared magnetometer noise floor in force at each sample, (N,), unit of /mag squared.

    With ``noise.mag_noise_from_data`` it is re-measured once a second
    (:func:`fgtrack.models.noise.white_noise_sigma` over the last
    ``noise_window`` seconds, from half that time on) and never below the
    datasheet's ``noise.mag_noise_uT``; else that floor throughout.
    """
    n = len(time)
    floor2 = (options.noise.mag_noise_uT * unit_per_uT) ** 2
    out = np.full(n, floor2)
    if not options.noise.mag_noise_from_data:
        return out
    dt = float(np.median(np.diff(time))) if n > 1 else 1.0
    stride = max(1, int(round(1.0 / dt)))
    window = max(MIN_NOISE_SAMPLES + 2, int(round(options.noise_window / dt)))
    first = -(-window // 2)                    # 2 k >= window
    first += -first % stride
    ks = np.arange(first, n, stride)
    sigma = windowed_white_noise(mag, ks, window)
    current = floor2
    for k, sig in zip(ks.tolist(), sigma):
        sig = sig[np.isfinite(sig)]
        if sig.size:
            current = max(floor2, float(sig.max()) ** 2)
        out[k:k + stride] = current
    return out


def magnet_visible(mag: np.ndarray, valid: np.ndarray, params: MagneticParams, earth_norm: float,
                   sigma: float, snr: float) -> np.ndarray:
    """Whether the magnet's field shows in each sample, without using the state.

    The readings mapped into frame b share the earth field; with two or more
    magnetometers the magnet shows as their spread about the median, with one
    as a norm different from the earth field's.

    Parameters
    ----------
    mag : (N, L, 3) array, unit of /mag
    valid : (N, L, 3) bool array
    params : MagneticParams
    earth_norm : float
        Norm of the earth field, unit of /mag.
    sigma : float
        Per-axis sigma of a reading of the earth field alone, unit of /mag.
    snr : float
        Spread (or norm difference) in units of ``sigma`` that counts as visible.

    Returns
    -------
    (N,) bool array
    """
    M_inv = np.linalg.inv(params.calibration @ np.swapaxes(params.mag_rotation, -1, -2))    # (L, 3, 3)
    ok = valid.all(axis=2)                                                                 # (N, L)
    z = np.einsum("lij,nlj->nli", M_inv, np.where(valid, mag, 0.0))
    if mag.shape[1] == 1:
        dev = np.where(ok[:, 0], np.abs(np.linalg.norm(z[:, 0], axis=-1) - earth_norm), 0.0)
    else:
        z = np.where(ok[..., None], z, np.nan)
        enough = ok.sum(axis=1) >= 2
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)     # all-NaN samples
            dev = np.nanmax(np.linalg.norm(z - np.nanmedian(z, axis=1, keepdims=True), axis=-1), axis=1)
        dev = np.where(enough, np.nan_to_num(dev, nan=0.0), 0.0)
        # Samples with a magnetometer missing axes (saturated): the residual of the
        # least-squares common field on every valid axis (more axes than its 3 unknowns).
        partial_ = (valid.any(axis=2) & ~ok).any(axis=1) & (valid.sum(axis=(1, 2)) >= 5)
        if partial_.any():
            M = params.calibration @ np.swapaxes(params.mag_rotation, -1, -2)            # (L, 3, 3)
            w = valid[partial_].astype(float)                                           # (n, L, 3)
            yv = np.where(valid[partial_], mag[partial_], 0.0)
            A = np.einsum("nli,lij,lik->njk", w, M, M)
            b = np.einsum("nli,lij,nli->nj", w, M, yv)
            B = np.linalg.solve(A + 1e-12 * np.eye(3), b[..., None])[..., 0]
            res = np.where(valid[partial_], yv - np.einsum("lij,nj->nli", M, B), 0.0)
            dev[partial_] = np.maximum(dev[partial_], np.abs(res).max(axis=(1, 2)))
    return dev >= snr * sigma


def _rest_flags(rec: Recording, options: EkfOptions):
    """Still (GLRT), level (inclination usable) and relative-model flags of both units, (N,) bool each."""
    g, r, a = rec.setup.gravity, options.rest, options.accelerometer
    glrt = GlrtOptions(**{**asdict(r.glrt), "causal": True})
    acc_b_ok = np.all(np.isfinite(rec.base_acc), axis=1)
    acc_t_ok = np.all(np.isfinite(rec.target_acc), axis=1)
    # Lost samples are left out of the windows (stillness.py); a unit stays "moving" only while too many are lost.
    still_b = detect_still(rec.base_acc, rec.base_gyr, g, glrt)
    still_t = detect_still(rec.target_acc, rec.target_gyr, g, glrt)
    # For the inclination the sample itself must also be slow: the trailing window reacts to the
    # onset of motion a few samples late, and a turning trunk's IMU feels dw/dt x r. The GLRT's
    # tremor-tolerant noise levels would read tilts of a few tenths of a degree into the
    # inclination: the level test uses the stricter ones of glrt_level.
    lv = GlrtOptions(**{**asdict(r.glrt_level), "causal": True})
    max_rate = r.still_rate_factor * lv.sigma_gyr
    level_b = detect_still(rec.base_acc, rec.base_gyr, g, lv) & _slow(rec.base_gyr, rec.time, max_rate,
                                                                       r.still_angular_acc)
    level_t = detect_still(rec.target_acc, rec.target_gyr, g, lv) & _slow(rec.target_gyr, rec.time, max_rate,
                                                                           r.still_angular_acc)
    with np.errstate(invalid="ignore"):
        norm_diff = np.abs(np.linalg.norm(rec.target_acc, axis=1) - np.linalg.norm(rec.base_acc, axis=1))
    # Both units feel the same acceleration only if neither turns nor spins up:
    # the hand at p from the trunk's IMU feels dw/dt x p + w x (w x p) more.
    slow = (_slow(rec.base_gyr, rec.time, a.relative_rate_gate, r.still_angular_acc)
            & _slow(rec.target_gyr, rec.time, a.relative_rate_gate, r.still_angular_acc))
    with np.errstate(invalid="ignore"):
        relative = acc_b_ok & acc_t_ok & (norm_diff < a.relative_norm_gate) & slow & ~(still_b & still_t)
    return (acc_b_ok, acc_t_ok, still_b, still_t, _inclination_sigma(level_b, acc_b_ok, options),
            _inclination_sigma(level_t, acc_t_ok, options), relative)


def _imu_steps(rec: Recording, options: EkfOptions, acc_b_ok, acc_t_ok):
    """The (N, U_COLS) input rows (bridged inputs, time, gap ages, bridge errors) and both gap ages."""
    gp = options.gaps
    bridge = partial(extrapolate_missing, time=rec.time, horizon=gp.extrapolate_s, fit_span=gp.extrapolate_fit_span)
    dt_med = float(np.median(np.diff(rec.time))) if rec.n > 1 else 1.0
    bridge_sigma = partial(bridge_error_sigma, time=rec.time, horizon=gp.extrapolate_s,
                           fit_span=gp.extrapolate_fit_span, window=gp.bridge_window,
                           max_age=max(1, int(np.ceil(gp.hold_s / dt_med))))
    sig = [bridge_sigma(rec.base_acc, prior_rate=gp.jerk), bridge_sigma(rec.base_gyr, prior_rate=gp.angular_acc),
           bridge_sigma(rec.target_acc, prior_rate=gp.jerk), bridge_sigma(rec.target_gyr, prior_rate=gp.angular_acc)]
    age_b = samples_since_valid(acc_b_ok & np.all(np.isfinite(rec.base_gyr), axis=1))
    age_t = samples_since_valid(acc_t_ok & np.all(np.isfinite(rec.target_gyr), axis=1))
    time = np.asarray(rec.time, dtype=float)
    step = np.concatenate([bridge(rec.base_acc), bridge(rec.base_gyr), bridge(rec.target_acc), bridge(rec.target_gyr),
                           time[:, None], age_b[:, None], age_t[:, None], np.stack(sig, axis=1)], axis=1)
    assert step.shape[1] == U_COLS
    return np.ascontiguousarray(step), age_b, age_t


def prepare_inputs(rec: Recording, options: EkfOptions, unit_per_uT: float) -> Inputs:
    """Vectorised preprocessing of a recording for the filter loop."""
    acc_b_ok, acc_t_ok, still_b, still_t, sigma_inc_b, sigma_inc_t, relative = _rest_flags(rec, options)
    step, age_b, age_t = _imu_steps(rec, options, acc_b_ok, acc_t_ok)
    mag_valid = np.isfinite(rec.mag)
    mag_sat = np.zeros(rec.mag.shape, dtype=np.int8)
    limit = np.inf
    if rec.setup.mag_range is not None:
        limit = 0.999 * float(rec.setup.mag_range)
        with np.errstate(invalid="ignore"):
            clipped = mag_valid & (np.abs(rec.mag) >= limit)
        mag_valid &= ~clipped
        mag_sat[clipped] = np.sign(rec.mag[clipped]).astype(np.int8)
    earth_norm = rec.setup.earth_field_uT * unit_per_uT
    sigma = float(magnetometer_sigma(np.array([earth_norm, 0.0, 0.0]), np.zeros(3), options.noise, unit_per_uT))
    visible = magnet_visible(rec.mag, mag_valid, MagneticParams.from_setup(rec.setup), earth_norm, sigma,
                             options.init.visible_snr)
    time = step[:, U_TIME]
    data = Data(step=step, mag=np.ascontiguousarray(np.where(mag_valid, rec.mag, 0.0)), mag_valid=mag_valid,
                mag_any=mag_valid.any(axis=(1, 2)), mag_all=mag_valid.all(axis=(1, 2)), visible=visible,
                sigma_inc_b=sigma_inc_b, sigma_inc_t=sigma_inc_t, relative=relative, zupt=still_b & still_t,
                gap_end_b=_gap_ends(age_b, time, options.gaps.reset_s),
                gap_end_t=_gap_ends(age_t, time, options.gaps.reset_s),
                noise_floor_sq=noise_floor(rec.mag, time, options, unit_per_uT))
    return Inputs(data=data, time=np.asarray(rec.time, dtype=float), mag_raw=rec.mag, mag_sat=mag_sat,
                  mag_limit=limit, still_b=still_b, still_t=still_t)
