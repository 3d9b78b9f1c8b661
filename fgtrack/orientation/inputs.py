"""What both orientation estimators take from a recording: checked arrays, noise levels, keyframes, stillness."""

from __future__ import annotations

import dataclasses
import functools
from dataclasses import dataclass

import numpy as np

from fgtrack.errors import InputError
from fgtrack.models.noise import NoiseParameters, turn_noise_density, white_noise_sigma
from fgtrack.models.stillness import GlrtOptions, detect_still, glrt_threshold
from fgtrack.orientation.options import OrientationOptions
from fgtrack.orientation.preintegration import INSTANT, PRECEDING
from fgtrack.rotations import quat_to_rot

#: Fewest samples a recording must have.
MIN_SAMPLES = 10


@dataclass
class OrientationInputs:
    """A recording prepared for orientation estimation.

    Attributes
    ----------
    time : (N,) array, s
    dt : (N,) array, s
        ``t_{k+1} - t_k``; the last entry repeats the one before.
    gyr, acc : (N, 3) arrays (NaN rows where lost)
    mag : (N, L, 3) array, unit of /mag, of the magnetometers used
    R_bl : (L, 3, 3) array
    mags : tuple of int
        Indices of the magnetometers used in the recording.
    rate : float, Hz
    gravity : float, m/s^2
    field_norm : float, unit of /mag
        The earth field's norm in the unit of /mag (1 for normalized readings).
    noise : NoiseParameters
        Resolved: datasheet floors raised to what the data shows.
    density_sq : (N,) array, rad^2/s
        Gyroscope white-noise density squared per sample, turn noise included.
    keyframes : (K,) int array
        Sample indices of the update instants / keyframes (first and last sample included).
    rest_samples : int
        Samples in the stillness detector's window.
    timing : int
        Gyroscope sample timing code (:mod:`fgtrack.orientation.preintegration`).
    """

    time: np.ndarray
    dt: np.ndarray
    gyr: np.ndarray
    acc: np.ndarray
    mag: np.ndarray
    R_bl: np.ndarray
    mags: tuple
    rate: float
    gravity: float
    field_norm: float
    noise: NoiseParameters
    density_sq: np.ndarray
    keyframes: np.ndarray
    rest_samples: int = 3
    timing: int = 1

    @property
    def n(self) -> int:
        return self.time.shape[0]

    @property
    def n_mag(self) -> int:
        return self.mag.shape[1]



def prepare(rec, options: OrientationOptions, interval: float | None = None) -> OrientationInputs:
    """Check a recording and options and derive what both estimators need.

    Parameters
    ----------
    rec : fgtrack.types.Recording
        Its base unit and magnetometers are used (a trunk-only recording, or
        the trunk of a full one).
    options : OrientationOptions
    interval : float, s, optional
        Time between keyframes (default ``options.update_interval``).

    Returns
    -------
    OrientationInputs

    Raises
    ------
    InputError
        For too few samples, no magnetometer, unknown magnetometer indices,
        data with no finite sample, or options out of range.
    """
    time = np.asarray(rec.time, dtype=float)
    gyr = np.ascontiguousarray(rec.base_gyr, dtype=float)
    acc = np.ascontiguousarray(rec.base_acc, dtype=float)
    mag = np.asarray(rec.mag, dtype=float)
    n = time.shape[0]
    if n < MIN_SAMPLES:
        raise InputError(f"/time: {n} samples; the orientation estimators need at least {MIN_SAMPLES}")
    if gyr.shape != (n, 3) or acc.shape != (n, 3):
        raise InputError(f"/base: gyr {gyr.shape} and acc {acc.shape}, expected ({n}, 3)")
    if mag.ndim != 3 or mag.shape[0] != n or mag.shape[2] != 3 or mag.shape[1] == 0:
        raise InputError(f"/mag: shape {mag.shape}, expected ({n}, L, 3) with L >= 1")
    if not np.all(np.diff(time) > 0):
        raise InputError("/time: not strictly increasing")
    for name, value, lo in (("update_interval", options.update_interval, 0.0),
                            ("keyframe_interval", options.keyframe_interval, 0.0),
                            ("velocity_sigma", options.velocity_sigma, 0.0),
                            ("velocity_correlation", options.velocity_correlation, 0.0),
                            ("still_velocity_sigma", options.still_velocity_sigma, 0.0),
                            ("acc_still_sigma", options.acc_still_sigma, 0.0),
                            ("hard_iron_sigma", options.hard_iron_sigma, 0.0),
                            ("hard_iron_change_sigma", options.hard_iron_change_sigma, 0.0),
                            ("mag_map_sigma", options.mag_map_sigma, 0.0),
                            ("earth_field_sigma", options.earth_field_sigma, 0.0),
                            ("zero_rate_sigma", options.zero_rate_sigma, 0.0),
                            ("rest_window", options.rest_window, 0.0),
                            ("reference_interval", options.reference_interval, 0.0)):
        if not (np.isfinite(value) and value > lo):
            raise InputError(f"OrientationOptions.{name} = {value!r}: must be a positive number")
    if not (np.isfinite(options.mag_timing_sigma) and options.mag_timing_sigma >= 0.0):
        raise InputError(f"OrientationOptions.mag_timing_sigma = {options.mag_timing_sigma!r}: must be >= 0")
    if options.gyr_timing not in ("preceding", "instant"):
        raise InputError(f"OrientationOptions.gyr_timing = {options.gyr_timing!r}: expected 'preceding' or 'instant'")
    if not 0.0 < options.disturbance_probability < 1.0:
        raise InputError(f"OrientationOptions.disturbance_probability = {options.disturbance_probability!r}: "
                         "must be in (0, 1)")
    L = mag.shape[1]
    mags = tuple(range(L)) if options.magnetometers is None else tuple(int(m) for m in options.magnetometers)
    if not mags or any(m < 0 or m >= L for m in mags):
        raise InputError(f"magnetometers {options.magnetometers!r}: the recording has magnetometers 0..{L - 1}")
    mag = np.ascontiguousarray(mag[:, list(mags)])
    for name, a in (("/base/gyr", gyr), ("/base/acc", acc), ("/mag", mag)):
        if not np.any(np.all(np.isfinite(a.reshape(n, -1)), axis=1)):
            raise InputError(f"{name}: no finite sample")
    R_bl = quat_to_rot(np.asarray(rec.setup.mag_orientation, dtype=float)[list(mags)])

    dt = np.empty(n)
    dt[:-1] = np.diff(time)
    dt[-1] = dt[-2]
    rate = 1.0 / float(np.median(dt))
    field_norm = 1.0 if rec.setup.mag_unit == "normalized" else float(rec.setup.earth_field_uT)
    noise = _noise_from_data(options, gyr, acc, mag, rate, float(rec.setup.earth_field_uT) / field_norm)

    spacing = max(1, int(round((options.update_interval if interval is None else interval) * rate)))
    keyframes = np.arange(0, n, spacing)
    if keyframes[-1] != n - 1:
        keyframes = np.append(keyframes, n - 1)

    w = np.where(np.all(np.isfinite(gyr), axis=1)[:, None], gyr, 0.0)
    density_sq = noise.gyr_noise_density**2 + turn_noise_density(np.sum(w * w, axis=1), noise)

    out = OrientationInputs(time=time, dt=dt, gyr=gyr, acc=acc, mag=mag, R_bl=np.ascontiguousarray(R_bl),
                            mags=mags, rate=rate, gravity=float(rec.setup.gravity), field_norm=field_norm,
                            noise=noise, density_sq=density_sq, keyframes=keyframes.astype(np.int64))
    out.rest_samples = max(3, int(round(options.rest_window * rate)))
    out.timing = INSTANT if options.gyr_timing == "instant" else PRECEDING
    return out


def still(inp: OrientationInputs, options: OrientationOptions, acc, gyr, bias, bias_var: float,
          causal: bool) -> np.ndarray:
    """Stillness per sample (GLRT over ``rest_window``) of bias-corrected rates.

    A unit counts as still only if its rate, after removing the bias estimate,
    is within the zero-rate sigma, the sensor noise and the bias's own
    uncertainty: a slow turn is not mistaken for bias.

    Parameters
    ----------
    inp : OrientationInputs
    options : OrientationOptions
    acc, gyr : (M, 3) arrays
        Samples (all of the recording, or a trailing window for the filter).
    bias : (3,) or (M, 3) array, rad/s
    bias_var : float, rad^2/s^2
        Variance per axis of the bias estimate.
    causal : bool

    Returns
    -------
    (M,) bool array
    """
    per_sample_gyr = inp.noise.gyr_noise_density * np.sqrt(inp.rate)
    per_sample_acc = inp.noise.acc_noise_density * np.sqrt(inp.rate)
    window = min(inp.rest_samples, acc.shape[0])
    glrt = GlrtOptions(window=window, causal=causal, threshold=_threshold(window),
                       sigma_acc=float(np.hypot(options.acc_still_sigma, per_sample_acc)),
                       sigma_gyr=float(np.sqrt(options.zero_rate_sigma**2 + per_sample_gyr**2 + bias_var)))
    return detect_still(acc, gyr - bias, inp.gravity, glrt)


@functools.lru_cache(maxsize=64)
def _threshold(window: int) -> float:
    return glrt_threshold(window, GlrtOptions.false_alarm)


def _noise_from_data(options, gyr, acc, mag, rate, uT_per_unit) -> NoiseParameters:
    """Datasheet floors of ``options.noise`` raised to the white noise the recording shows."""
    noise = options.noise
    if not options.noise_from_data:
        return noise
    sqrt_rate = np.sqrt(rate)
    changes = {}
    g = white_noise_sigma(gyr[:, None, :])[0]
    if np.isfinite(g):
        changes["gyr_noise_density"] = max(noise.gyr_noise_density, g / sqrt_rate)
    a = white_noise_sigma(acc[:, None, :])[0]
    if np.isfinite(a):
        changes["acc_noise_density"] = max(noise.acc_noise_density, a / sqrt_rate)
    # A magnetometer resampled from a slower output rate (linear interpolation) shows no second
    # differences between its own samples: measure also at the strides of outputs down to 100 Hz.
    strides = range(1, max(1, int(round(0.01 * rate))) + 1)
    m = np.array([white_noise_sigma(mag[::d]) for d in strides])
    m = np.max(np.where(np.isfinite(m), m, -np.inf), axis=0)     # a stride with no valid pair counts for nothing
    m = m[np.isfinite(m)]
    if m.size:
        changes["mag_noise_uT"] = max(noise.mag_noise_uT, float(m.max()) * uT_per_unit)
    return dataclasses.replace(noise, **changes)


def initial_orientation(inp: OrientationInputs, offsets=None) -> tuple[np.ndarray, np.ndarray]:
    """Orientation and earth field from the first samples: gravity up, the horizontal field north.

    Parameters
    ----------
    inp : OrientationInputs
    offsets : (L, 3) array, optional
        Hard-iron offsets to remove first (default zero).

    Returns
    -------
    R_gb : (3, 3) array
    B_g : (3,) array, unit of /mag, ``B_y = 0``
    """
    n0 = max(3, int(round(0.1 * inp.rate)))
    a = inp.acc[:n0]
    a = a[np.all(np.isfinite(a), axis=1)]
    if a.shape[0] == 0:
        a = inp.acc[np.all(np.isfinite(inp.acc), axis=1)][:1]
    up = a.mean(axis=0)
    up = up / np.linalg.norm(up)
    m_b = np.zeros(3)
    for l in range(inp.n_mag):
        y = inp.mag[:, l]
        y = y[np.all(np.isfinite(y), axis=1)][:n0]
        if y.shape[0]:
            o = np.zeros(3) if offsets is None else offsets[l]
            m_b += inp.R_bl[l] @ (y.mean(axis=0) - o)
    north = m_b - (m_b @ up) * up
    if np.linalg.norm(north) < 1e-9 * max(np.linalg.norm(m_b), 1e-300):
        north = np.cross(up, [1.0, 0.0, 0.0]) if abs(up[0]) < 0.9 else np.cross(up, [0.0, 1.0, 0.0])
    north = north / np.linalg.norm(north)
    west = np.cross(up, north)
    R_gb = np.vstack([north, west, up])
    B = R_gb @ (m_b / max(inp.n_mag, 1))
    return R_gb, np.array([B[0], 0.0, B[2]])
