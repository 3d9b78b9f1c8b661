"""Documented sensor noise defaults and the magnetometer error model shared by both estimators.

Defaults are for Xsens MTw-class IMUs and HMC5883L-class magnetometers (the
paper's hardware). Densities make them independent of the sample rate: a
white-noise density ``d`` gives a per-sample standard deviation ``d * sqrt(rate)``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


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

    def gyr_sigma(self, rate: float) -> float:
        """Per-sample gyroscope noise [rad/s] at ``rate`` [Hz]."""
        return self.gyr_noise_density * np.sqrt(rate)

    def acc_sigma(self, rate: float) -> float:
        """Per-sample accelerometer noise [m/s^2] at ``rate`` [Hz]."""
        return self.acc_noise_density * np.sqrt(rate)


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
