"""Gyroscope preintegration between keyframes, compiled with numba (the per-sample loop of both estimators).

How a sample relates to the rate between samples is the sensor's: either the
rate at its instant (a simulator; integrated by the trapezoid,
``R_{k+1} = R_k Exp(((w_k + w_{k+1}) / 2 - b) dt_k)``) or the mean over the
sample period ending at it (a MEMS output filter that averages and decimates;
``R_{k+1} = R_k Exp((w_{k+1} - b) dt_k)``). The two differ by half a sample,
about a degree at 10 rad/s and 285 Hz.
Between keyframes i and j the preintegrated rotation ``dR_ij``, its Jacobian
w.r.t. the gyroscope bias and its noise covariance follow Forster et al.
(2017, "On-manifold preintegration"): with right perturbations,
``R_j = R_i dR_ij(b) Exp(n)`` and ``dR_ij(b + db) = dR_ij(b) Exp(J_b db)``.
A lost gyroscope sample (NaN row) is bridged with the last valid rate.
"""

from __future__ import annotations

import numpy as np
from fgtrack.models.jit import exp_so3_into, njit, right_jacobian_into


@njit
def _exp(phi):
    """SO(3) exponential of a rotation vector and the right Jacobian ``J_r(phi)`` (the kernels of :mod:`fgtrack.models.jit`)."""
    R = np.empty((3, 3))
    Jr = np.empty((3, 3))
    exp_so3_into(phi[0], phi[1], phi[2], R)
    right_jacobian_into(phi[0], phi[1], phi[2], Jr)
    return R, Jr


#: Sample timing codes of :func:`integrate_window` and :func:`integrate_all` (see ``OrientationOptions.gyr_timing``).
INSTANT, PRECEDING = 0, 1


@njit
def _step_rate(gyr, k, last_rate, timing):
    """Mean rate over ``[t_k, t_k+1]``; a lost sample is replaced by the last valid rate (updated in place).

    ``timing`` INSTANT: samples are rates at their instants (trapezoid of
    samples k and k+1); PRECEDING: sample k+1 is the mean over the period
    that ends at it (a sensor's decimation filter).
    """
    w = gyr[k]
    if np.isfinite(w[0]) and np.isfinite(w[1]) and np.isfinite(w[2]):
        last_rate[:] = w
    a = last_rate.copy()
    if k + 1 < gyr.shape[0]:
        w1 = gyr[k + 1]
        if np.isfinite(w1[0]) and np.isfinite(w1[1]) and np.isfinite(w1[2]):
            return 0.5 * (a + w1) if timing == INSTANT else w1.copy()
    return a


@njit
def integrate_window(gyr, acc, dt, bias, start, end, density_sq, last_rate, timing):
    """Preintegrate samples ``start .. end-1`` and average the accelerometer in the frame at ``end``.

    Parameters
    ----------
    gyr : (N, 3) array, rad/s
    acc : (N, 3) array, m/s^2
    dt : (N,) array, s
        ``t_{k+1} - t_k`` (the last entry repeats the one before).
    bias : (3,) array, rad/s
        Gyroscope bias to subtract.
    start, end : int
        Keyframes i = start and j = end (``end > start``).
    density_sq : (N,) array, rad^2/s
        White-noise density squared of the rate error per sample (sensor noise
        plus turn noise).
    last_rate : (3,) array, rad/s
        Rate to hold if ``gyr[start]`` is lost; updated in place.
    timing : int
        :data:`INSTANT` or :data:`PRECEDING` (how a sample relates to the rate over time).

    Returns
    -------
    dR : (3, 3) array
        Rotation from frame b at ``start`` to frame b at ``end``.
    J_b : (3, 3) array
        d Log(dR) / d bias (rad per rad/s).
    cov : (3, 3) array, rad^2
        Covariance of the rotation error at ``end``.
    dR_seq, J_seq, cov_seq : (end-start+1, 3, 3) arrays
        The same for every sample from ``start`` to ``end`` (index 0 is the identity).
    acc_mean : (3,) array, m/s^2
        Mean of the finite accelerometer samples ``start+1 .. end``, each
        rotated into the frame at ``end``; NaN if there is none.
    """
    n = end - start
    dR_seq = np.zeros((n + 1, 3, 3))
    J_seq = np.zeros((n + 1, 3, 3))
    cov_seq = np.zeros((n + 1, 3, 3))
    dR = np.eye(3)
    J = np.zeros((3, 3))
    C = np.zeros((3, 3))
    dR_seq[0] = dR
    for m in range(n):
        k = start + m
        phi = (_step_rate(gyr, k, last_rate, timing) - bias) * dt[k]
        E, Jr = _exp(phi)
        Et = E.T
        C = Et @ C @ E + (density_sq[k] * dt[k]) * (Jr @ Jr.T)
        J = Et @ J - Jr * dt[k]
        dR = dR @ E
        dR_seq[m + 1] = dR
        J_seq[m + 1] = J
        cov_seq[m + 1] = C
    total = np.zeros(3)
    count = 0
    RjT = dR.T
    for m in range(1, n + 1):
        a = acc[start + m]
        if np.isfinite(a[0]) and np.isfinite(a[1]) and np.isfinite(a[2]):
            total += RjT @ (dR_seq[m] @ a)
            count += 1
    acc_mean = np.full(3, np.nan) if count == 0 else total / count
    return dR, J, C, dR_seq, J_seq, cov_seq, acc_mean


@njit
def integrate_all(gyr, dt, bias, timing):
    """Dead-reckoned orientation of every sample relative to the first, (N, 3, 3).

    Used to rotate samples around a keyframe into its frame (windows of a few
    tens of milliseconds, where the bias's drift is negligible).
    """
    n = gyr.shape[0]
    out = np.zeros((n, 3, 3))
    R = np.eye(3)
    rate = np.zeros(3)
    out[0] = R
    for k in range(n - 1):
        E, _ = _exp((_step_rate(gyr, k, rate, timing) - bias) * dt[k])
        R = R @ E
        out[k + 1] = R
    return out


@njit
def rotated_means(y, R_all, anchors, starts, ends):
    """Mean of ``R_a^T R_i y_i`` over the finite samples ``i in [starts[j], ends[j])``, a = anchors[j].

    Parameters
    ----------
    y : (N, 3) array
    R_all : (N, 3, 3) array
        Orientation of every sample relative to a common frame (:func:`integrate_all`).
    anchors, starts, ends : (K,) int arrays

    Returns
    -------
    mean : (K, 3) array (NaN where a window has no finite sample)
    count : (K,) int array
    """
    K = anchors.shape[0]
    mean = np.full((K, 3), np.nan)
    count = np.zeros(K, dtype=np.int64)
    for j in range(K):
        RaT = R_all[anchors[j]].T
        total = np.zeros(3)
        c = 0
        for i in range(starts[j], ends[j]):
            v = y[i]
            if np.isfinite(v[0]) and np.isfinite(v[1]) and np.isfinite(v[2]):
                total += RaT @ (R_all[i] @ v)
                c += 1
        if c > 0:
            mean[j] = total / c
        count[j] = c
    return mean, count
