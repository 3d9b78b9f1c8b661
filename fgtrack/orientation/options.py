"""Options of the trunk-orientation estimators (one body segment: an IMU and rigidly mounted magnetometers)."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from fgtrack.models.noise import NoiseParameters


def mems_noise() -> NoiseParameters:
    """Datasheet-class consumer MEMS IMU and magnetometer (BMI160 / ICM-20948 / LIS3MDL class).

    Gyroscope 0.01 deg/s/sqrt(Hz), turn-on bias after calibration up to about
    1 deg/s; accelerometer 200 ug/sqrt(Hz), offset 0.05 m/s^2; magnetometer
    0.3 uT rms. Where a recording shows more noise the estimators measure it
    (:attr:`OrientationOptions.noise_from_data`).
    """
    return NoiseParameters(
        gyr_noise_density=np.deg2rad(0.01),
        acc_noise_density=200e-6 * 9.81,
        gyr_bias_walk=2e-5,
        acc_bias_walk=2e-4,
        gyr_bias_initial=np.deg2rad(1.0),
        acc_bias_initial=0.05,
        mag_noise_uT=0.3,
        mag_earth_relative=0.02,
        earth_field_walk_uT=0.05,
    )


@dataclass
class OrientationOptions:
    """Options shared by :func:`fgtrack.orientation.run_orientation_ekf` and
    :func:`fgtrack.orientation.run_orientation_smoother`.

    Attributes
    ----------
    noise : NoiseParameters
        Sensor noise floors (:func:`mems_noise`). ``mag_earth_relative`` is the
        model error of a reading relative to the earth field: residual
        calibration, the field's non-uniformity indoors (1-sigma per axis).
    noise_from_data : bool
        Raise the gyroscope, accelerometer and magnetometer noise to the white
        noise measured in the recording (:func:`fgtrack.models.noise.white_noise_sigma`)
        where that is larger.
    magnetometers : tuple of int or None
        Magnetometer indices to use (default all).
    update_interval : float, s
        Time between the EKF's measurement updates; the gyroscope is
        integrated at every sample in between and the accelerometer averaged
        over the interval.
    keyframe_interval : float, s
        Time between the smoother's keyframes (the same in between).
    velocity_sigma : float, m/s
        Speed of a body segment (1-sigma per axis, in frame g). The
        accelerometer enters through the strapdown velocity: a segment does
        not travel far, so its velocity stays bounded, and a wrong inclination
        would make it grow by ``g sin(error)`` per second. This averages the
        linear acceleration out over seconds (its integral is bounded), where
        treating each reading as gravity would not.
    velocity_correlation : float, s
        Correlation time of the velocity (a movement's duration):
        consecutive pseudo-measurements share one error
        (:func:`fgtrack.models.noise.correlated_sigma`).
    still_velocity_sigma : float, m/s
        Velocity of a unit declared still.
    acc_still_sigma : float, m/s^2
        Linear acceleration of a still unit (sway, tremor, table vibration):
        while still the accelerometer is also taken as gravity.
    acc_correlation : float, s
        Correlation time of a still unit's residual acceleration.
    mag_timing_sigma : float, s
        Uncertainty of a magnetometer reading's time relative to the
        gyroscope (about one output period of a 100-Hz MEMS magnetometer with
        its filters): while the body turns fast it adds an error
        (:func:`fgtrack.models.segment.timing_sigma`), so the gyroscope
        carries the heading through fast turns.
    mag_correlation : float, s
        Correlation time of the magnetometer's model error (it changes as the
        body turns).
    hard_iron_sigma : float
        Prior 1-sigma of each magnetometer's hard-iron offset per axis,
        relative to the earth field's norm: what a calibration leaves (the
        recording's /mag is calibrated).
    hard_iron_change_sigma : float
        The same after the board's own field changed (a magnet or magnetised
        part attached: it can exceed the earth field).
    mag_map_sigma : float
        Prior 1-sigma of each entry of a magnetometer's residual calibration map.
    earth_field_sigma : float
        Prior 1-sigma of the earth field's components relative to its norm.
    zero_rate_sigma : float, rad/s
        Rate a unit declared still may still have (1-sigma): the zero-rate
        update of the gyroscope bias.
    rest_window : float, s
        Window of the stillness detector.
    disturbance_probability : float
        False-alarm probability of the heading-free magnetic disturbance test
        (norm and dip of a reading against the estimated earth field).
    undisturbed_time : float, s
        A magnetometer that fails the disturbance tests this long is taken to
        have a new hard-iron offset (learned afresh).
    reference_interval : float, s
        Age at which the field-change test's trusted reading is renewed.
    initial_inclination_sigma, initial_heading_sigma : float, rad
    gyr_timing : str
        ``"preceding"``: a gyroscope sample is the mean rate over the sample
        period that ends at it (what a MEMS IMU's averaging and decimating
        output filter delivers; default); ``"instant"``: the rate at the
        sample's instant (a simulator's ideal samples).
    """

    noise: NoiseParameters = field(default_factory=mems_noise)
    noise_from_data: bool = True
    magnetometers: tuple | None = None
    update_interval: float = 1.0 / 30.0
    keyframe_interval: float = 0.1
    velocity_sigma: float = 0.5
    velocity_correlation: float = 1.0
    still_velocity_sigma: float = 0.01
    acc_still_sigma: float = 0.05
    acc_correlation: float = 0.3
    mag_correlation: float = 1.0
    mag_timing_sigma: float = 0.01
    hard_iron_sigma: float = 0.05
    hard_iron_change_sigma: float = 1.0
    mag_map_sigma: float = 0.02
    earth_field_sigma: float = 0.2
    zero_rate_sigma: float = np.deg2rad(0.1)
    rest_window: float = 0.2
    disturbance_probability: float = 1e-3
    undisturbed_time: float = 0.5
    reference_interval: float = 2.0
    initial_inclination_sigma: float = np.deg2rad(5.0)
    initial_heading_sigma: float = np.deg2rad(30.0)
    gyr_timing: str = "preceding"
