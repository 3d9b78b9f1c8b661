"""Relative strapdown kinematics of the target w.r.t. the base (paper eq. 19-22).

With ``w = w_b - b_gb`` the base angular rate and ``f`` bias-corrected specific
forces, the hand moves relative to the trunk, in frame b, as

    dp/dt = v
    dv/dt = R_bt f_t - f_b  [ - 2 w x v - dw/dt x p - w x (w x p) ]     (eq. 19 + rotating-frame terms)
    dR_bt/dt = R_bt [w_t - R_bt^T w]x                                    (eq. 20-21)
    dR_gb/dt = R_gb [w]x

Gravity cancels in the difference of specific forces, so the relative motion
does not depend on R_gb. The bracketed terms (Coriolis, angular acceleration,
centripetal) are what eq. 19 leaves out; ``full=False`` gives the paper's form.
The base IMU sits at the origin of frame b.

Vectorised over leading dimensions where noted, no input checking.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from fgtrack.rotations import exp_so3, skew

# Index permutations for the cross product; np.cross costs about 15 us per call on
# 3-vectors, which dominates a per-sample filter loop, this about 1 us.
_I1 = np.array([1, 2, 0])
_I2 = np.array([2, 0, 1])


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``np.cross(a, b)`` for (..., 3) arrays (broadcasting), without its overhead."""
    if a.ndim == 1 and b.ndim == 1:
        # One pair of vectors (the filter's per-sample case): scalar arithmetic is fastest.
        a0, a1, a2 = a.tolist()
        b0, b1, b2 = b.tolist()
        return np.array([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0])
    return a[..., _I1] * b[..., _I2] - a[..., _I2] * b[..., _I1]


def _rotate(R: np.ndarray, x: np.ndarray) -> np.ndarray:
    """``R @ x`` for (..., 3, 3) and (..., 3), broadcasting (einsum's overhead avoided)."""
    return (R @ x[..., None])[..., 0]


def _broadcast(x: np.ndarray, shape: tuple) -> np.ndarray:
    return x if x.shape == shape else np.broadcast_to(x, shape)


@dataclass
class AccelerationJacobians:
    """Jacobians of :func:`relative_acceleration`, each (..., 3, 3).

    Attributes
    ----------
    p : w.r.t. p_tb [1/s^2]
    v : w.r.t. v_tb [1/s]
    theta_bt : w.r.t. the right perturbation of R_bt [m/s^2/rad]
    target_acc_bias : w.r.t. the target accelerometer bias
    base_gyr_bias : w.r.t. the base gyroscope bias [m/s]
    """

    p: np.ndarray
    v: np.ndarray
    theta_bt: np.ndarray
    target_acc_bias: np.ndarray
    base_gyr_bias: np.ndarray


def relative_acceleration(p, v, R_bt, f_t, f_b, w_b, wdot_b, full: bool = True, jacobians: bool = False):
    """Acceleration of the target relative to the base, in frame b (eq. 19).

    Parameters
    ----------
    p, v : (..., 3) arrays, m and m/s
        Relative position and velocity in frame b.
    R_bt : (..., 3, 3) array
    f_t, f_b : (..., 3) arrays, m/s^2
        Bias-corrected specific forces of target and base, each in its own frame.
    w_b : (..., 3) array, rad/s
        Bias-corrected base angular rate.
    wdot_b : (..., 3) array, rad/s^2
        Base angular acceleration (from differenced gyro samples).
    full : bool
        Include the rotating-frame terms (Coriolis, angular acceleration, centripetal).
    jacobians : bool

    Returns
    -------
    a : (..., 3) array, m/s^2
    jac : AccelerationJacobians
        Only when ``jacobians``; ``target_acc_bias`` is d a / d b_ta (a decreases
        with the bias), ``base_gyr_bias`` is d a / d b_gb.
    """
    p = np.asarray(p, dtype=float)
    v = np.asarray(v, dtype=float)
    R_bt = np.asarray(R_bt, dtype=float)
    f_t, f_b = np.asarray(f_t, dtype=float), np.asarray(f_b, dtype=float)
    f_tb = _rotate(R_bt, f_t)
    a = f_tb - f_b
    if full:
        w_b, wdot_b = np.asarray(w_b, dtype=float), np.asarray(wdot_b, dtype=float)
        wxp = _cross(w_b, p)
        a = a - 2.0 * _cross(w_b, v) - _cross(wdot_b, p) - _cross(w_b, wxp)
    if not jacobians:
        return a
    shape = a.shape + (3,)
    d_theta = -R_bt @ skew(f_t)
    d_ba = -R_bt
    if full:
        W = skew(w_b)
        d_p = -(skew(wdot_b) + W @ W)
        d_v = -2.0 * W
        # a depends on w through -2 w x v - w x (w x p); w = gyro - bias.
        d_w = skew(2.0 * v + wxp) + W @ skew(p)      # [.]x is linear: one skew for two terms
        d_bg = -d_w
    else:
        d_p = d_v = d_bg = np.zeros(shape)
    return a, AccelerationJacobians(p=_broadcast(d_p, shape), v=_broadcast(d_v, shape),
                                    theta_bt=d_theta, target_acc_bias=_broadcast(d_ba, shape),
                                    base_gyr_bias=_broadcast(d_bg, shape))


def relative_angular_velocity(R_bt, w_t, w_b):
    """Angular velocity of the target w.r.t. the base, in frame t (eq. 20).

    Parameters
    ----------
    R_bt : (..., 3, 3) array
    w_t, w_b : (..., 3) arrays, rad/s
        Bias-corrected gyroscope rates of target and base.

    Returns
    -------
    (..., 3) array, rad/s

    Notes
    -----
    With right perturbations the error angle of R_bt evolves as
    ``d(dtheta_bt)/dt = -[w_t]x dtheta_bt - db_gt + R_bt^T db_gb`` and that of
    R_gb as ``d(dtheta_gb)/dt = -[w_b]x dtheta_gb - db_gb`` (eq. 22 without
    its small-angle simplification of the base-bias term).
    """
    w_b = np.asarray(w_b, dtype=float)
    return np.asarray(w_t) - (w_b[..., None, :] @ np.asarray(R_bt, dtype=float))[..., 0, :]


@dataclass
class ImuPair:
    """Bias-corrected inputs of both IMUs at one sample, each (..., 3) in its own frame.

    Attributes
    ----------
    f_b, w_b : base specific force [m/s^2] and angular rate [rad/s]
    f_t, w_t : target specific force and angular rate
    """

    f_b: np.ndarray
    w_b: np.ndarray
    f_t: np.ndarray
    w_t: np.ndarray


def strapdown_step(p, v, R_bt, R_gb, u0: ImuPair, u1: ImuPair, dt: float, full: bool = True,
                   jacobians: bool = False):
    """Propagate the relative state over one sample interval.

    The inputs are taken as varying linearly between the samples at the start
    (``u0``) and end (``u1``) of the interval: orientations use the mid-interval
    rate, position and velocity a trapezoidal (Heun) rule, and the base angular
    acceleration is the difference of the two base rates. This is second order
    in ``dt``; the paper's zero-order hold (eq. 21-22) is first order.

    Parameters
    ----------
    p, v : (3,) arrays, m and m/s
    R_bt, R_gb : (3, 3) arrays
    u0, u1 : ImuPair
    dt : float, s
    full : bool
        Include the rotating-frame terms.
    jacobians : bool
        Also return the :class:`AccelerationJacobians` of the relative
        acceleration at the start of the interval (state ``p, v, R_bt``, inputs
        ``u0``), which a filter needs for its transition matrix; computing them
        here saves a second evaluation of the acceleration.

    Returns
    -------
    p, v, R_bt, R_gb : the state at the end of the interval
    jac : AccelerationJacobians
        Only when ``jacobians``.
    """
    wdot = (u1.w_b - u0.w_b) / dt
    w_b_mid = 0.5 * (u0.w_b + u1.w_b)
    w_t_mid = 0.5 * (u0.w_t + u1.w_t)
    R_gb1 = R_gb @ exp_so3(dt * w_b_mid)
    # Relative rate at mid-interval, with R_bt predicted to the midpoint.
    R_mid = R_bt @ exp_so3(0.5 * dt * relative_angular_velocity(R_bt, u0.w_t, u0.w_b))
    R_bt1 = R_bt @ exp_so3(dt * relative_angular_velocity(R_mid, w_t_mid, w_b_mid))
    a0 = relative_acceleration(p, v, R_bt, u0.f_t, u0.f_b, u0.w_b, wdot, full, jacobians)
    if jacobians:
        a0, jac = a0
    p_pred = p + dt * v + 0.5 * dt * dt * a0
    v_pred = v + dt * a0
    a1 = relative_acceleration(p_pred, v_pred, R_bt1, u1.f_t, u1.f_b, u1.w_b, wdot, full)
    p1 = p + dt * v + dt * dt / 6.0 * (2.0 * a0 + a1)
    v1 = v + 0.5 * dt * (a0 + a1)
    if jacobians:
        return p1, v1, R_bt1, R_gb1, jac
    return p1, v1, R_bt1, R_gb1


def integrate(p0, v0, R_bt0, R_gb0, f_b, w_b, f_t, w_t, time, full: bool = True):
    """Dead-reckon the relative state over a whole sequence with :func:`strapdown_step`.

    Parameters
    ----------
    p0, v0 : (3,) arrays, m and m/s
    R_bt0, R_gb0 : (3, 3) arrays
    f_b, w_b, f_t, w_t : (N, 3) arrays
        Bias-corrected IMU samples.
    time : (N,) array, s
    full : bool

    Returns
    -------
    p, v : (N, 3) arrays
    R_bt, R_gb : (N, 3, 3) arrays
    """
    n = len(time)
    p = np.empty((n, 3))
    v = np.empty((n, 3))
    R_bt = np.empty((n, 3, 3))
    R_gb = np.empty((n, 3, 3))
    p[0], v[0], R_bt[0], R_gb[0] = p0, v0, R_bt0, R_gb0
    for k in range(n - 1):
        u0 = ImuPair(f_b[k], w_b[k], f_t[k], w_t[k])
        u1 = ImuPair(f_b[k + 1], w_b[k + 1], f_t[k + 1], w_t[k + 1])
        p[k + 1], v[k + 1], R_bt[k + 1], R_gb[k + 1] = strapdown_step(
            p[k], v[k], R_bt[k], R_gb[k], u0, u1, time[k + 1] - time[k], full)
    return p, v, R_bt, R_gb
