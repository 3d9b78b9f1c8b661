"""Causal bridging of lost IMU samples for the filter, and the bridge's own error measured on the data.

A wireless IMU loses packets in bursts of a few samples. A causal filter
cannot interpolate towards a sample it has not seen; it continues the input
along the line through the last three valid samples
(:func:`extrapolate_missing`) and needs to know how wrong that continuation is
(its process noise while bridging). That error depends on how the person moves
right now, so it is measured from the recording itself
(:func:`bridge_error_sigma`): at every valid sample, the same continuation
from the samples ``a`` before it is compared with what was measured.
"""

from __future__ import annotations

import numpy as np


def samples_since_valid(ok: np.ndarray) -> np.ndarray:
    """For each sample, how many samples ago the last valid one was (0 where valid), (N,) int.

    Before the first valid sample the count is taken from the start.
    """
    idx = np.arange(len(ok))
    last = np.where(ok, idx, -1)
    np.maximum.accumulate(last, out=last)
    return np.where(last >= 0, idx - last, idx + 1)


def hold_missing(x: np.ndarray) -> np.ndarray:
    """Replace NaN rows by the last finite row (the first finite one before it).

    Parameters
    ----------
    x : (N, 3) array

    Returns
    -------
    (N, 3) array, finite wherever any row is finite (zeros if none is)
    """
    ok = np.all(np.isfinite(x), axis=1)
    if not ok.any():
        return np.zeros_like(x)
    idx = np.where(ok, np.arange(len(x)), 0)
    np.maximum.accumulate(idx, out=idx)
    idx[: np.argmax(ok)] = np.argmax(ok)
    return x[idx]


def _line_at(x: np.ndarray, time: np.ndarray, j: np.ndarray, at: np.ndarray) -> np.ndarray:
    """Least-squares line through the rows ``j`` (m, 3) of ``x``, evaluated at the times ``at`` (m,)."""
    t = time[j]
    tm = t.mean(axis=1, keepdims=True)
    xs = x[j]                                                             # (m, 3 samples, 3 axes)
    xm = xs.mean(axis=1)
    d = t - tm
    slope = np.einsum("ms,msa->ma", d, xs - xm[:, None, :]) / np.sum(d * d, axis=1, keepdims=True)
    return xm + slope * (at - tm[:, 0])[:, None]


def extrapolate_missing(x: np.ndarray, time: np.ndarray, horizon: float, fit_span: float) -> np.ndarray:
    """Bridge lost rows causally by the line through the last three valid rows.

    Human motion is smooth at 60 Hz: over a burst of a few lost samples a
    gyroscope's rate and an accelerometer's specific force (which also turns
    with the unit) change almost linearly, so a line fitted (least squares) to
    the last three valid samples predicts them two to four times better than
    holding the last one while the unit moves, for a few hundredths of a m/s^2
    more noise while it is still. The line is followed for ``horizon`` seconds
    after the last valid sample and held from there; where the last three
    valid samples span more than ``fit_span`` seconds the last one is held
    (:func:`hold_missing`).

    Parameters
    ----------
    x : (N, 3) array, NaN rows lost
    time : (N,) array, s
    horizon : float, s (0: hold)
    fit_span : float, s

    Returns
    -------
    (N, 3) array, finite wherever any row of ``x`` is finite (zeros if none is)
    """
    ok = np.all(np.isfinite(x), axis=1)
    out = hold_missing(x)
    if ok.all() or not ok.any() or horizon <= 0:
        return out
    n = len(x)
    last = np.where(ok, np.arange(n), -1)
    np.maximum.accumulate(last, out=last)
    before = np.concatenate([[-1], last[:-1]])             # the last valid sample strictly before each one
    k = np.flatnonzero(~ok & (last >= 0))
    j1 = last[k]
    j2 = before[j1]
    j3 = np.where(j2 >= 0, before[np.maximum(j2, 0)], -1)
    use = j3 >= 0
    use[use] &= time[j1[use]] - time[j3[use]] <= fit_span
    k, j = k[use], np.stack([j3[use], j2[use], j1[use]], axis=1)
    out[k] = _line_at(x, time, j, np.minimum(time[k], time[j[:, -1]] + horizon))
    return out


def bridge_error_sigma(x: np.ndarray, time: np.ndarray, horizon: float, fit_span: float, max_age: int,
                       window: float, prior_rate: float, prior_count: float = 5.0) -> np.ndarray:
    """Per-axis 1-sigma of :func:`extrapolate_missing`'s error at each lost sample, measured causally.

    At every valid sample ``k`` and for every age ``a = 1 .. max_age``, the
    continuation from the three valid samples ending at ``k - a`` (consecutive
    ones, the common case) is compared with the measured ``x_k``. The mean
    square of these errors over the last ``window`` seconds, blended with
    ``prior_count`` pseudo-errors of ``prior_rate * a * dt`` (what is assumed
    before the recording has shown anything), is the variance used at a lost
    sample of age ``a``; it is read at the last valid sample before it, so the
    result is causal. Ages beyond ``max_age`` scale the last one linearly.

    Parameters
    ----------
    x : (N, 3) array, NaN rows lost
    time : (N,) array, s
    horizon, fit_span : float, s
        As for :func:`extrapolate_missing`.
    max_age : int
        Largest age measured, samples.
    window : float, s
        Trailing window of the mean square.
    prior_rate : float, unit of x per s
        Error growth assumed without data.
    prior_count : float
        Weight of that assumption, in errors.

    Returns
    -------
    (N,) array, unit of x: 0 at valid samples
    """
    n = len(x)
    ok = np.all(np.isfinite(x), axis=1)
    age = samples_since_valid(ok)
    sigma = np.zeros(n)
    if ok.all() or not ok.any():
        return sigma
    dt = float(np.median(np.diff(time))) if n > 1 else 1.0
    w = max(1, int(round(window / dt)))
    max_age = max(1, int(max_age))
    xv = np.where(ok[:, None], x, 0.0)
    last = np.where(ok, np.arange(n), -1)
    np.maximum.accumulate(last, out=last)
    lost = np.flatnonzero(~ok & (last >= 0))
    a_lost = np.minimum(age[lost], max_age)
    # The line through each three consecutive valid samples, indexed by its last one: mean time,
    # mean value and slope (the same least squares as _line_at, fitted once for every age).
    i = np.arange(2, n)
    fit = np.zeros(n, dtype=bool)
    fit[i] = ok[i] & ok[i - 1] & ok[i - 2] & (time[i] - time[i - 2] <= fit_span)
    tm = np.zeros(n)
    xm = np.zeros((n, 3))
    slope = np.zeros((n, 3))
    tm[i] = (time[i] + time[i - 1] + time[i - 2]) / 3.0
    xm[i] = (xv[i] + xv[i - 1] + xv[i - 2]) / 3.0
    num = sum((time[i - m] - tm[i])[:, None] * (xv[i - m] - xm[i]) for m in range(3))
    den = sum((time[i - m] - tm[i]) ** 2 for m in range(3))
    slope[i] = num / np.where(den > 0, den, 1.0)[:, None]
    idx = np.arange(n)
    lo = np.maximum(idx + 1 - w, 0)
    hi = idx + 1
    for a in range(1, max_age + 1):
        k = np.arange(a, n)
        j = k - a
        good = ok[k] & fit[j]
        k, j = k[good], j[good]
        pred = xm[j] + slope[j] * (np.minimum(time[k], time[j] + horizon) - tm[j])[:, None]
        e2 = np.zeros(n)
        e2[k] = np.mean((xv[k] - pred) ** 2, axis=1)
        cnt = np.zeros(n)
        cnt[k] = 1.0
        s2 = np.concatenate([[0.0], np.cumsum(e2)])
        c = np.concatenate([[0.0], np.cumsum(cnt)])
        sel = a_lost == a
        at = last[lost[sel]]
        prior2 = (prior_rate * a * dt) ** 2
        var = (s2[hi[at]] - s2[lo[at]] + prior_count * prior2) / (c[hi[at]] - c[lo[at]] + prior_count)
        sigma[lost[sel]] = np.sqrt(var)
    beyond = age[lost] > max_age
    sigma[lost[beyond]] *= age[lost[beyond]] / max_age
    return sigma
