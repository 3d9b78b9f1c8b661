"""The smoother's bridge over lost IMU samples: the error it claims must cover the error it makes."""

import numpy as np

from fgtrack.smoother.problem import bridge


def _signal(t):
    # Smooth motion with rare sharp events (a grasp, a stop): a tanh step of 0.1 s every 10 s.
    steps = sum(np.tanh((t - c) / 0.05) for c in np.arange(1.0, t[-1], 10.0))
    return np.stack([np.sin(1.3 * t) + 0.8 * steps, np.cos(0.7 * t), 0.3 * steps], axis=1)


def test_claimed_error_covers_gaps_at_sharp_changes():
    rate = 60.0
    t = np.arange(0.0, 30.0, 1.0 / rate)
    rng = np.random.default_rng(3)
    truth = _signal(t) + 0.01 * rng.standard_normal((t.size, 3))
    x = truth.copy()
    starts = np.arange(20, t.size - 40, 37)          # bursts of 4 lost samples everywhere, events included
    for a in starts:
        x[a:a + 4] = np.nan
    filled, err = bridge(t, x)
    lost = ~np.all(np.isfinite(x), axis=1)
    assert np.all(np.isfinite(filled)) and np.all(err[lost] > 0) and np.all(err[~lost] == 0)
    assert np.array_equal(filled[~lost], truth[~lost])
    # Per gap: actual RMS error against the claimed 1-sigma. The recording-wide figure alone understates
    # the gaps at the events several times; with the interpolants' disagreement no gap is far beyond it.
    z = []
    for a in starts:
        actual = np.sqrt(np.mean((filled[a:a + 4] - truth[a:a + 4]) ** 2))
        z.append(actual / np.sqrt(np.mean(err[a:a + 4] ** 2)))
    z = np.asarray(z)
    assert z.max() < 2.0, z.max()          # 4.1 with the recording-wide figure alone
    assert 0.3 < np.sqrt(np.mean(z**2)) < 1.2
