"""Causal bridging of lost IMU samples (fgtrack.bridging)."""

import numpy as np

from fgtrack.bridging import bridge_error_sigma, extrapolate_missing, hold_missing, samples_since_valid

DT = 1.0 / 60.0


def test_hold_missing_bridges_nan_rows_causally():
    x = np.arange(15, dtype=float).reshape(5, 3)
    x[[0, 2, 3]] = np.nan
    held = hold_missing(x)
    np.testing.assert_array_equal(held[[0, 1, 2, 3, 4]], x[[1, 1, 1, 1, 4]])
    np.testing.assert_array_equal(samples_since_valid(np.isfinite(x[:, 0])), [1, 0, 1, 2, 0])


def test_extrapolation_continues_a_line_then_holds_it():
    t = np.arange(40) * DT
    line = np.stack([1.0 + 2.0 * t, -3.0 * t, 0.5 + 0 * t], axis=1)
    x = line.copy()
    x[10:20] = np.nan                                  # 10 lost samples, horizon 5 samples
    out = extrapolate_missing(x, t, horizon=5 * DT, fit_span=0.1)
    np.testing.assert_allclose(out[10:15], line[10:15], atol=1e-12)
    np.testing.assert_allclose(out[15:20], np.repeat(line[14:15], 5, axis=0), atol=1e-12)
    np.testing.assert_array_equal(out[20:], line[20:])


def test_extrapolation_is_causal_and_holds_without_a_recent_fit():
    rng = np.random.default_rng(3)
    t = np.arange(60) * DT
    x = rng.normal(size=(60, 3))
    x[30:33] = np.nan
    out = extrapolate_missing(x, t, horizon=0.1, fit_span=0.1)
    later = x.copy()
    later[33:] += 10.0                                 # what comes after the loss cannot matter
    np.testing.assert_array_equal(extrapolate_missing(later, t, horizon=0.1, fit_span=0.1)[30:33], out[30:33])
    sparse = x.copy()
    sparse[24:29] = np.nan                             # the last three valid samples span 0.1 s+: hold
    held = extrapolate_missing(sparse, t, horizon=0.1, fit_span=4.5 * DT)
    np.testing.assert_array_equal(held[30:33], np.repeat(sparse[29:30], 3, axis=0))
    np.testing.assert_array_equal(extrapolate_missing(x, t, horizon=0.0, fit_span=0.1), hold_missing(x))


def test_bridge_sigma_matches_the_extrapolation_error_of_white_noise():
    # A line through 3 samples with white noise s, read a+1 samples past their middle, is wrong by
    # s * sqrt(1 + 1/3 + (a + 1)^2 / 2) per axis: the measured sigma must find that.
    rng = np.random.default_rng(4)
    n, s = 60000, 0.05
    t = np.arange(n) * DT
    x = 0.3 * t[:, None] + rng.normal(size=(n, 3)) * s
    lost = np.zeros(n, dtype=bool)
    starts = np.arange(500, n - 10, 97)
    ages = 1 + np.arange(len(starts)) % 4                    # bursts of 1-4 samples
    for k, a in zip(starts, ages):
        lost[k:k + a] = True
    x[lost] = np.nan
    sig = bridge_error_sigma(x, t, horizon=0.1, fit_span=0.1, max_age=6, window=1e4, prior_rate=1.0,
                             prior_count=1e-9)
    assert np.all(sig[~lost] == 0.0) and np.all(sig[lost] > 0.0)
    age = samples_since_valid(~lost)
    for a in (1, 2, 3, 4):
        expected = s * np.sqrt(1 + 1 / 3 + (a + 1) ** 2 / 2)
        got = np.median(sig[lost & (age == a)][-50:])         # late: the window has seen most of the data
        assert abs(got / expected - 1.0) < 0.05, (a, got, expected)


def test_bridge_sigma_is_causal_and_follows_the_prior_without_data():
    rng = np.random.default_rng(5)
    t = np.arange(600) * DT
    x = rng.normal(size=(600, 3)) * 0.01
    x[300:303] = np.nan
    sig = bridge_error_sigma(x, t, horizon=0.1, fit_span=0.1, max_age=6, window=2.0, prior_rate=20.0)
    later = x.copy()
    later[303:] *= 100.0
    np.testing.assert_array_equal(bridge_error_sigma(later, t, horizon=0.1, fit_span=0.1, max_age=6, window=2.0,
                                                     prior_rate=20.0)[300:303], sig[300:303])
    # Lost from the fourth sample on: no error has been measured yet, so the prior rate * age.
    y = x.copy()
    y[3:8] = np.nan
    early = bridge_error_sigma(y, t, horizon=0.1, fit_span=0.1, max_age=6, window=2.0, prior_rate=20.0)
    np.testing.assert_allclose(early[3:8], 20.0 * DT * np.arange(1, 6))
