"""Measurement and process models of one body segment: an IMU with rigidly mounted magnetometers.

- :func:`earth_field_reading`: the earth field as a magnetometer reads it
  through its calibration map and hard-iron offset;
- :func:`velocity_increment`: the strapdown velocity change over an interval
  from the mean specific force.

A magnetometer l rigidly mounted on the base (orientation ``R_bl``) reads

    h = D_l R_bl^T R_gb^T B_g + o_l

with ``B_g`` the earth field in frame g, ``D_l`` its residual 3x3 calibration
map (soft iron, scale and cross-axis error; identity when perfectly calibrated)
and ``o_l`` its hard-iron offset (a magnet or magnetised part fixed to the
board: a constant field in the sensor frame). Perturbations of ``R_gb`` are on
the right (``R_gb Exp(dtheta)``), as everywhere in fgtrack.

The kernels are compiled with numba and evaluate one sample; the EKF calls
them per update and the smoother's factors wrap them.
"""

from __future__ import annotations

import numpy as np
from fgtrack.models.jit import njit, skew_into


@njit
def skew3(v):
    """``[v]x`` of a (3,) vector as a new (3, 3) array (:func:`fgtrack.models.jit.skew_into`)."""
    S = np.empty((3, 3))
    skew_into(v[0], v[1], v[2], S)
    return S


@njit
def earth_field_reading(R_gb, B_g, D, offset, R_bl):
    """Predicted reading of one magnetometer in the earth field, with Jacobians.

    Parameters
    ----------
    R_gb : (3, 3) float array
        Global orientation of the base.
    B_g : (3,) float array, unit of /mag
        Earth field in frame g (the heading gauge makes its y component 0;
        callers keep only the x and z columns of ``H_B``).
    D : (3, 3) float array
        Calibration map of the magnetometer (dimensionless).
    offset : (3,) float array, unit of /mag
        Hard-iron offset in the magnetometer's frame.
    R_bl : (3, 3) float array
        Orientation of the magnetometer on the base.

    Returns
    -------
    h : (3,) array, unit of /mag
        Predicted reading in frame l.
    H_theta : (3, 3) array
        d h / d theta for ``R_gb Exp(theta)`` (unit of /mag per rad).
    H_B : (3, 3) array
        d h / d B_g (dimensionless).
    H_D : (3, 9) array
        d h / d vec(D), D flattened row-major (unit of /mag).
    """
    v = R_gb.T @ B_g                       # field in frame b
    w = R_bl.T @ v                         # field in frame l
    h = D @ w + offset
    # R_gb Exp(d) gives (I - [d]x) R_gb^T B = v + [v]x d.
    S = skew3(v)
    DR = D @ R_bl.T
    H_theta = DR @ S
    H_B = DR @ R_gb.T
    H_D = np.zeros((3, 9))
    for i in range(3):
        for j in range(3):
            H_D[i, 3 * i + j] = w[j]
    return h, H_theta, H_B, H_D


@njit
def velocity_increment(R_gb, f_mean, acc_bias, gravity, T):
    """Velocity change in frame g over an interval of ``T`` seconds, with Jacobians.

    ``dv = (R_gb (f - b_a) - (0, 0, g)) T``, with ``f`` the specific force
    averaged over the interval and expressed in the frame at its end, and
    ``R_gb`` the orientation there.

    Parameters
    ----------
    R_gb : (3, 3) float array
    f_mean : (3,) float array, m/s^2
    acc_bias : (3,) float array, m/s^2
    gravity : float, m/s^2
    T : float, s

    Returns
    -------
    dv : (3,) array, m/s
    H_theta : (3, 3) array
        d dv / d theta for ``R_gb Exp(theta)`` (m/s per rad).
    H_bias : (3, 3) array
        d dv / d b_a (s).
    """
    f = f_mean - acc_bias
    dv = (R_gb @ f) * T
    dv[2] -= gravity * T
    # R Exp(d) f = R f - R [f]x d.
    H_theta = -(R_gb @ skew3(f)) * T
    H_bias = -R_gb * T
    return dv, H_theta, H_bias


def timing_sigma(rate, h, tau):
    """1-sigma per axis of a reading's error when its time is uncertain by ``tau`` while the sensor turns.

    A reading ``h`` of a field fixed in frame g, taken ``tau`` seconds off,
    differs by about ``(w x h) tau`` (``w`` the angular rate in the sensor's
    frame); spread over the three axes.

    Parameters
    ----------
    rate : (3,) array, rad/s
    h : (3,) array (any unit)
    tau : float, s

    Returns
    -------
    float, unit of ``h``
    """
    c0 = rate[1] * h[2] - rate[2] * h[1]
    c1 = rate[2] * h[0] - rate[0] * h[2]
    c2 = rate[0] * h[1] - rate[1] * h[0]
    return float(np.sqrt(c0 * c0 + c1 * c1 + c2 * c2)) * tau / np.sqrt(3.0)
