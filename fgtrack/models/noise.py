"""Documented sensor noise defaults and the magnetometer error model shared by both estimators.

Defaults are for Xsens MTw-class IMUs and HMC5883L-class magnetometers (the
paper's hardware). Densities make them independent of the sample rate: a
white-noise density ``d`` gives a per-sample standard deviation ``d * sqrt(rate)``.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from fgtrack.models.jit import njit


@dataclass
class NoiseParameters:
    """Sensor noise and model-error parameters (1-sigma).

    Attributes
    ----------
    gyr_noise_density : float, rad/s/sqrt(Hz)
        0.01 deg/s/sqrt(Hz).
    acc_noise_density : float, m/s^2/sqrt(Hz)
        200 ug/sqrt(Hz).
    gyr_bias_walk : float, rad/s^2/sqrt(Hz)
        Bias random walk of the gyroscopes.
    acc_bias_walk : float, m/s^3/sqrt(Hz)
    gyr_bias_initial : float, rad/s
        Turn-on gyroscope bias left after factory calibration.
    acc_bias_initial : float, m/s^2
    mag_noise_uT : float, uT
        Magnetometer white noise per sample.
    mag_earth_relative : float
        Model error proportional to the earth field: residual calibration
        scale and misalignment (a few tenths of a percent) and field gradients.
    mag_magnet_relative : float
        Model error proportional to the magnet's field: moment from a datasheet,
        ruler-measured offsets, the dipole approximation of a real magnet.
    earth_field_walk_uT : float, uT/sqrt(s)
        Random walk of the earth field as the trunk moves through gradients.
    mag_noise_from_data : bool
        Raise ``mag_noise_uT`` to the white noise measured in the readings
        (:func:`white_noise_sigma`) where that is larger: a datasheet floor is
        a best case, and weighting noisier readings as if they were quiet lets
        them overrule every prior (the smoother's calibration wanders).
    gyr_scale_sigma : float
        Residual scale and axis error of a calibrated MEMS gyroscope
        (relative, 1-sigma; 0.1-0.5 % is typical): through a fast turn an
        error proportional to the rate that no bias follows. Both estimators
        add it as process noise while a unit turns (:func:`turn_noise_density`),
        so that they do not trust dead reckoning through turns more than the
        magnetometers. 0 turns it off.
    gyr_scale_correlation : float, s
        How long such an error lasts: about one turn.
    """

    gyr_noise_density: float = np.deg2rad(0.01)
    acc_noise_density: float = 200e-6 * 9.81
    gyr_bias_walk: float = 2e-5
    acc_bias_walk: float = 2e-4
    gyr_bias_initial: float = np.deg2rad(0.3)
    acc_bias_initial: float = 0.05
    mag_noise_uT: float = 0.2
    mag_earth_relative: float = 0.005
    mag_magnet_relative: float = 0.05
    earth_field_walk_uT: float = 0.05
    mag_noise_from_data: bool = True
    gyr_scale_sigma: float = 0.003
    gyr_scale_correlation: float = 1.0

    def gyr_sigma(self, rate: float) -> float:
        """Per-sample gyroscope noise [rad/s] at ``rate`` [Hz]."""
        return self.gyr_noise_density * np.sqrt(rate)

    def acc_sigma(self, rate: float) -> float:
        """Per-sample accelerometer noise [m/s^2] at ``rate`` [Hz]."""
        return self.acc_noise_density * np.sqrt(rate)


def turn_noise_density(rate_sq, noise: NoiseParameters):
    """Gyroscope noise density [rad^2/s] added per axis while a unit turns at ``|w|^2 = rate_sq`` [rad^2/s^2].

    A scale error s makes the rate wrong by about ``s |w|`` for as long as the
    turn lasts (``tau``): as white noise, a density of ``(s |w|)^2 tau``.

    Parameters
    ----------
    rate_sq : float or array, rad^2/s^2
    noise : NoiseParameters

    Returns
    -------
    float or array (shape of ``rate_sq``), rad^2/s
    """
    return noise.gyr_scale_sigma**2 * noise.gyr_scale_correlation * rate_sq


def magnetometer_sigma(earth_part, magnet_part, noise: NoiseParameters, unit_per_uT: float) -> np.ndarray:
    """Per-axis standard deviation of a magnetometer reading, model error included.

    ``sigma^2 = noise^2 + (c_e |B_earth|)^2 + (c_m |B_magnet|)^2``: the sensor's
    noise floor plus errors that grow with each field's size, so that an
    estimator stays consistent on real data where the setup is known to a few
    percent and millimetres.

    Parameters
    ----------
    earth_part : (..., 3) array, unit of /mag
        Predicted earth-field part of the reading.
    magnet_part : (..., 3) array, unit of /mag
        Predicted magnet part of the reading.
    noise : NoiseParameters
    unit_per_uT : float
        1 for readings in uT, ``1 / earth_field_uT`` for normalized readings.

    Returns
    -------
    (...) array, unit of /mag
    """
    e2 = (earth_part * earth_part).sum(axis=-1)      # squared norms (np.linalg.norm's overhead avoided)
    m2 = (magnet_part * magnet_part).sum(axis=-1)
    floor = noise.mag_noise_uT * unit_per_uT
    return np.sqrt(floor**2 + noise.mag_earth_relative**2 * e2 + noise.mag_magnet_relative**2 * m2)


@njit
def magnetometer_variance(earth_sq, magnet_sq, floor_sq, earth_relative_sq, magnet_relative_sq):
    """:func:`magnetometer_sigma` squared for one magnetometer, compiled, from the squared norms
    of the reading's earth and magnet parts and the squared coefficients (the EKF's form)."""
    return floor_sq + earth_relative_sq * earth_sq + magnet_relative_sq * magnet_sq


#: At least this many finite second differences per magnetometer for :func:`white_noise_sigma`.
MIN_NOISE_SAMPLES = 30


def white_noise_sigma(y: np.ndarray) -> np.ndarray:
    """White-noise standard deviation of each magnetometer, measured from its readings.

    The second difference ``y[k+1] - 2 y[k] + y[k-1]`` of a signal sampled much
    faster than it changes is the noise's, with variance ``6 sigma^2``; the
    median absolute value over all samples and axes (1.4826 MAD: a Gaussian's
    sigma) ignores the samples where the field itself changes fast, so the
    estimate needs no model of the motion.

    Parameters
    ----------
    y : (N, L, 3) array, unit of /mag
        Readings; rows with NaN (lost) are left out with their neighbours.

    Returns
    -------
    (L,) array, unit of /mag
        NaN for a magnetometer with fewer than :data:`MIN_NOISE_SAMPLES`
        finite second differences.
    """
    return windowed_white_noise(y, np.array([len(y) - 1]), len(y))[0]


def windowed_white_noise(y: np.ndarray, ends: np.ndarray, window: int) -> np.ndarray:
    """:func:`white_noise_sigma` of ``y[k + 1 - window : k + 1]`` for every ``k`` in ``ends``, (len(ends), L).

    The second differences are taken once for all windows (a window then
    holds those whose three rows it holds).
    """
    y = np.asarray(y, dtype=float)
    L = y.shape[1]
    d = np.abs(y[2:] - 2.0 * y[1:-1] + y[:-2])              # (N-2, L, 3): row i is centred on sample i + 1
    good = np.all(np.isfinite(d), axis=2)                    # (N-2, L)
    out = np.full((len(ends), L), np.nan)
    for i, k in enumerate(np.asarray(ends).tolist()):
        lo, hi = max(0, k + 1 - window), max(0, k - 1)       # rows lo+1 .. k-1 of y are centres in the window
        for l in range(L):
            v = d[lo:hi, l][good[lo:hi, l]]
            if v.shape[0] >= MIN_NOISE_SAMPLES:
                out[i, l] = 1.4826 * np.median(v) / np.sqrt(6.0)
    return out


def measured_mag_noise(noise: NoiseParameters, mag: np.ndarray, unit_per_uT: float) -> NoiseParameters:
    """``noise`` with ``mag_noise_uT`` raised to the largest measured white noise of ``mag``.

    Parameters
    ----------
    noise : NoiseParameters
        Unchanged (returned as is) when ``noise.mag_noise_from_data`` is False.
    mag : (N, L, 3) array, unit of /mag
    unit_per_uT : float
        1 for readings in uT, ``1 / earth_field_uT`` for normalized readings.

    Returns
    -------
    NoiseParameters
        A copy; ``mag_noise_uT`` never below ``noise.mag_noise_uT``.
    """
    if not noise.mag_noise_from_data:
        return noise
    sigma = white_noise_sigma(mag) / unit_per_uT
    sigma = sigma[np.isfinite(sigma)]
    if sigma.size == 0:
        return noise
    return dataclasses.replace(noise, mag_noise_uT=max(noise.mag_noise_uT, float(sigma.max())))


def correlated_sigma(sigma: float, n, interval: float, correlation_time: float) -> np.ndarray:
    """Per-factor 1-sigma for ``n`` factors on one run of a time-correlated error, treated as independent.

    Pseudo-measurements such as "a still unit has zero velocity" err by what the
    unit really does (sway, soft tissue, a detector late at the onset of motion),
    an error correlated over many samples; ``n`` independent factors of 1-sigma
    ``sigma`` would claim ``n`` times the information of one. With an
    exponential autocorrelation ``sigma^2 exp(-|s| / tau)`` (AR(1),
    ``rho = exp(-interval / tau)`` between factors), the information that ``n``
    equally spaced samples carry about a constant (the GLS ``1' C^-1 1``) is

        I(n) = (1 + (n - 1) tanh(interval / (2 tau))) / sigma^2,

    one sample's for ``n = 1``, about ``(1 + T / (2 tau)) / sigma^2`` for a run of
    ``T = n interval >> interval``, independent of the sample or keyframe rate.
    Spreading it evenly over the ``n`` factors gives each ``sigma sqrt(n / (I sigma^2))``;
    ``tau = 0`` gives ``sigma`` (independent errors).

    Parameters
    ----------
    sigma : float
        Stationary 1-sigma of the error (any unit; the result has it).
    n : int or array of int
        Factors in the run (>= 1).
    interval : float, s
        Time between consecutive factors of the run.
    correlation_time : float, s
        tau, time constant of the autocorrelation (>= 0).

    Returns
    -------
    float array shaped like ``n``
    """
    n = np.asarray(n, dtype=float)
    c = 1.0 if correlation_time <= 0 else np.tanh(interval / (2.0 * correlation_time))
    return sigma * np.sqrt(n / (1.0 + (n - 1.0) * c))
