"""The magnetometer noise measured from the readings (fgtrack.models.noise)."""

from __future__ import annotations

import numpy as np
import pytest

from fgtrack.models.noise import (MIN_NOISE_SAMPLES, NoiseParameters, correlated_sigma, measured_mag_noise,
                                 white_noise_sigma)
from fgtrack.simulation import SimulationOptions, simulate
from fgtrack.simulation.sensors import MagnetometerErrorOptions


def test_white_noise_of_a_slow_signal_is_recovered_and_lost_rows_are_left_out():
    rng = np.random.default_rng(0)
    t = np.arange(0.0, 30.0, 1 / 60)
    signal = np.stack([np.sin(0.5 * t), np.cos(0.3 * t), 0.2 * t], axis=1)[:, None, :] * [[1.0], [2.0]]
    sigma = np.array([0.01, 0.03])
    y = signal + rng.normal(size=signal.shape) * sigma[None, :, None]
    y[rng.random(t.size) < 0.1, 1] = np.nan
    np.testing.assert_allclose(white_noise_sigma(y), sigma, rtol=0.05)
    assert np.isnan(white_noise_sigma(y[:MIN_NOISE_SAMPLES])).all()


@pytest.mark.parametrize("condition", [1, 3])
@pytest.mark.parametrize("noise_uT", [0.2, 0.6])
def test_realistic_readings_give_the_simulated_noise(condition, noise_uT):
    # The magnet moving near the magnetometers must not count as noise.
    rec = simulate(SimulationOptions(condition=condition, seed=2, duration=20.0,
                                     magnetometer=MagnetometerErrorOptions(noise_uT=noise_uT)))
    measured = white_noise_sigma(rec.mag) * rec.setup.earth_field_uT
    np.testing.assert_allclose(measured, noise_uT, rtol=0.05)


def test_measured_noise_only_raises_the_floor_and_can_be_switched_off():
    rng = np.random.default_rng(1)
    quiet = rng.normal(size=(600, 2, 3)) * 0.1
    loud = rng.normal(size=(600, 2, 3)) * 0.5
    noise = NoiseParameters(mag_noise_uT=0.2)
    assert measured_mag_noise(noise, quiet, 1.0).mag_noise_uT == 0.2
    assert measured_mag_noise(noise, loud, 1.0).mag_noise_uT == pytest.approx(0.5, rel=0.05)
    # Normalized readings: the unit converts back to uT.
    assert measured_mag_noise(noise, loud / 49.0, 1 / 49.0).mag_noise_uT == pytest.approx(0.5, rel=0.05)
    off = NoiseParameters(mag_noise_uT=0.2, mag_noise_from_data=False)
    assert measured_mag_noise(off, loud, 1.0) is off


@pytest.mark.parametrize("noise_uT, expected", [(0.2, 0.2), (0.6, 0.6)])
def test_the_ekf_weights_the_readings_by_the_measured_noise(noise_uT, expected):
    from fgtrack.ekf import EkfOptions, run_ekf
    from fgtrack.errors import InputError

    rec = simulate(SimulationOptions(condition=3, seed=1, duration=15.0,
                                     magnetometer=MagnetometerErrorOptions(noise_uT=noise_uT)))
    est = run_ekf(rec)
    # Causal, over 10 s windows: the largest floor used is within 15 % of the truth (the maximum over
    # windows and magnetometers of a 5 %-accurate estimate), and never below the default floor.
    assert 0.2 <= est.attrs["mag_noise_uT_max"] <= expected * 1.15
    assert est.attrs["mag_noise_uT_max"] >= expected * 0.95
    fixed = run_ekf(rec, EkfOptions(noise=NoiseParameters(mag_noise_from_data=False)))
    assert fixed.attrs["mag_noise_uT_max"] == pytest.approx(0.2, rel=1e-12)
    with pytest.raises(InputError, match="noise_window"):
        run_ekf(rec, EkfOptions(noise_window=0.0))


@pytest.mark.parametrize("n, interval, tau", [(1, 1 / 30, 0.25), (2, 1 / 30, 0.25), (40, 1 / 60, 0.25),
                                              (40, 0.1, 0.05), (25, 1 / 30, 0.0)])
def test_correlated_sigma_carries_the_gls_information_of_an_ar1_error(n, interval, tau):
    # n factors of the returned sigma, treated as independent, carry what the GLS with the
    # exponential (AR(1)) covariance knows about a constant: 1' C^-1 1.
    sigma = 0.01
    lag = interval * np.abs(np.subtract.outer(np.arange(n), np.arange(n)))
    C = sigma**2 * (np.exp(-lag / tau) if tau > 0 else np.eye(n))
    gls = np.ones(n) @ np.linalg.solve(C, np.ones(n))
    s_n = correlated_sigma(sigma, n, interval, tau)
    np.testing.assert_allclose(n / s_n**2, gls, rtol=1e-9)
    assert s_n >= sigma and (n > 1 and tau > 0) == (s_n > sigma * (1 + 1e-12))


def test_correlated_information_of_a_long_run_follows_its_duration_not_the_rate():
    sigma, tau, T = 0.01, 0.25, 20.0
    info = [n / correlated_sigma(sigma, n, T / n, tau)**2 for n in (300, 600, 1200, 2400)]
    np.testing.assert_allclose(info, (1 + T / (2 * tau)) / sigma**2, rtol=0.01)
    # independent factors would claim the sample count instead
    assert 2400 / sigma**2 > 50 * info[-1]


def test_turn_noise_carries_a_scale_error_over_one_turn():
    # A gyroscope wrong by s * w for one correlation time tau is off by s * w * tau at its end; white noise
    # of the turn density accumulates the same variance over tau.
    from fgtrack.models.noise import NoiseParameters, turn_noise_density
    nz = NoiseParameters(gyr_scale_sigma=0.004, gyr_scale_correlation=0.8)
    w = np.array([0.0, 0.5, 2.0])
    var = turn_noise_density(w**2, nz) * nz.gyr_scale_correlation
    np.testing.assert_allclose(np.sqrt(var), nz.gyr_scale_sigma * w * nz.gyr_scale_correlation)
    assert turn_noise_density(4.0, NoiseParameters(gyr_scale_sigma=0.0)) == 0.0
