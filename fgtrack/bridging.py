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

from fgtrack.models.jit import njit


def _last_valid(ok: np.ndarray) -> np.ndarray:
    """Index of the last valid row at or before each row, -1 before the first, (N,) int."""
    last = np.where(ok, np.arange(len(ok)), -1)
    np.maximum.accumulate(last, out=last)
    return last


def samples_since_valid(ok: np.ndarray) -> np.ndarray:
    """For each sample, how many samples ago the last valid one was (0 where valid), (N,) int.

    Before the first valid sample the count is taken from the start.
    """
    idx = np.arange(len(ok))
    last = _last_valid(ok)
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
    idx = _last_valid(ok)
    idx[idx < 0] = np.argmax(ok)
    return x[idx]


def _last_lines(x: np.ndarray, ok: np.ndarray, time: np.ndarray, fit_span: float) -> tuple:
    """The least-squares line through the last three valid rows up to each valid row i.

    Returns ``fit`` (N,) bool (i valid, two valid rows before it, the three
    within ``fit_span``), and the line's mean time ``tm`` (N,), mean value
    ``xm`` (N, 3) and slope (N, 3), indexed by i (zeros where not ``fit``).
    """
    n = len(x)
    xv = np.where(ok[:, None], x, 0.0)
    last = _last_valid(ok)
    before = np.concatenate([[-1], last[:-1]])             # the last valid row strictly before each one
    i1 = np.arange(n)
    i2 = np.where(ok, before, -1)
    i3 = np.where(i2 >= 0, before[np.maximum(i2, 0)], -1)
    fit = ok & (i3 >= 0)
    fit[fit] &= time[fit] - time[i3[fit]] <= fit_span
    j = np.stack([i3, i2, i1], axis=1)[fit]                                # (m, 3)
    t = time[j]
    tm = np.zeros(n)
    xm = np.zeros((n, 3))
    slope = np.zeros((n, 3))
    tm[fit] = t.mean(axis=1)
    xs = xv[j]
    xm[fit] = xs.mean(axis=1)
    d = t - tm[fit][:, None]
    slope[fit] = np.einsum("ms,msa->ma", d, xs - xm[fit][:, None, :]) / np.sum(d * d, axis=1, keepdims=True)
    return fit, tm, xm, slope


def _continue(lines: tuple, time: np.ndarray, j: np.ndarray, k: np.ndarray, horizon: float) -> np.ndarray:
    """The lines of :func:`_last_lines` ending at rows ``j``, continued to the times of rows ``k`` (m, 3).

    Followed for ``horizon`` seconds after ``j``, held from there.
    """
    _, tm, xm, slope = lines
    return xm[j] + slope[j] * (np.minimum(time[k], time[j] + horizon) - tm[j])[:, None]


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
    lines = _last_lines(x, ok, time, fit_span)
    last = _last_valid(ok)
    k = np.flatnonzero(~ok & (last >= 0))
    j = last[k]
    k, j = k[lines[0][j]], j[lines[0][j]]
    out[k] = _continue(lines, time, j, k, horizon)
    return out


@njit
def _continuation_errors(xv, ok, fit, tm, xm, slope, time, horizon, max_age, s2, cnt):
    """Cumulative sums over k of the squared error (mean over axes) of the line ending ``a`` rows
    before each valid row k, continued to it (:func:`_continue`), and of their count:
    ``s2[a, k + 1]``, ``cnt[a, k + 1]`` for ages ``a = 1 .. max_age``."""
    n = xv.shape[0]
    for a in range(1, max_age + 1):
        for k in range(n):
            e2, c = 0.0, 0.0
            j = k - a
            if j >= 0 and ok[k] and fit[j]:
                dtj = min(time[k], time[j] + horizon) - tm[j]
                for q in range(3):
                    d = xv[k, q] - (xm[j, q] + slope[j, q] * dtj)
                    e2 += d * d
                e2 /= 3.0
                c = 1.0
            s2[a, k + 1] = s2[a, k] + e2
            cnt[a, k + 1] = cnt[a, k] + c


def bridge_error_sigma(x: np.ndarray, time: np.ndarray, horizon: float, fit_span: float, max_age: int,
                       window: float, prior_rate: float, prior_count: float = 5.0) -> np.ndarray:
    """Per-axis 1-sigma of :func:`extrapolate_missing`'s error at each lost sample, measured causally.

    At every valid sample ``k`` and for every age ``a = 1 .. max_age``, the
    continuation from the last three valid samples up to ``k - a`` (where
    ``k - a`` is valid) is compared with the measured ``x_k``. The mean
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
    last = _last_valid(ok)
    lost = np.flatnonzero(~ok & (last >= 0))
    a_lost = np.minimum(age[lost], max_age)
    # The same lines as the bridge's, fitted once for every age.
    lines = _last_lines(x, ok, time, fit_span)
    fit = lines[0]
    idx = np.arange(n)
    lo = np.maximum(idx + 1 - w, 0)
    hi = idx + 1
    s2, cnt = np.zeros((max_age + 1, n + 1)), np.zeros((max_age + 1, n + 1))
    _continuation_errors(xv, ok, fit, lines[1], lines[2], lines[3], np.asarray(time, dtype=float), float(horizon),
                         max_age, s2, cnt)
    for a in range(1, max_age + 1):
        sel = a_lost == a
        at = last[lost[sel]]
        prior2 = (prior_rate * a * dt) ** 2
        var = (s2[a, hi[at]] - s2[a, lo[at]] + prior_count * prior2) / (cnt[a, hi[at]] - cnt[a, lo[at]] + prior_count)
        sigma[lost[sel]] = np.sqrt(var)
    beyond = age[lost] > max_age
    sigma[lost[beyond]] *= age[lost[beyond]] / max_age
    return sigma
