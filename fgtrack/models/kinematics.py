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

The single-sample forms are compiled kernels (:mod:`fgtrack.models.jit`):
:func:`relative_acceleration` loops :func:`relative_acceleration_kernel` over
its (broadcast) samples and :func:`strapdown_step` calls
:func:`strapdown_kernel`. No input checking.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from fgtrack.models.jit import exp_so3_into, mat3_mul, mat3_tvec, njit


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
    vecs = [np.zeros(3) if x is None else np.asarray(x, dtype=float) for x in (p, v, f_t, f_b, w_b, wdot_b)]
    R_bt = np.asarray(R_bt, dtype=float)
    shape = np.broadcast_shapes(R_bt.shape[:-2], *(x.shape[:-1] for x in vecs))
    flat = [np.ascontiguousarray(np.broadcast_to(x, shape + (3,)).reshape(-1, 3)) for x in vecs]
    R = np.broadcast_to(R_bt, shape + (3, 3))
    n = flat[0].shape[0]
    a = np.empty((n, 3))
    jac = np.empty((n, 4, 3, 3))
    _relative_acceleration_many(flat[0], flat[1], np.ascontiguousarray(R.reshape(-1, 3, 3)), *flat[2:],
                                full, jacobians, a, jac)
    a = a.reshape(shape + (3,))
    if not jacobians:
        return a
    jac = jac.reshape(shape + (4, 3, 3))
    return a, AccelerationJacobians(p=jac[..., 0, :, :], v=jac[..., 1, :, :], theta_bt=jac[..., 2, :, :],
                                    target_acc_bias=-R.copy(), base_gyr_bias=jac[..., 3, :, :])


@njit
def relative_acceleration_kernel(p, v, R_bt, f_t, f_b, w, wd, full, jacobians, a, jac):
    """:func:`relative_acceleration` of one sample, compiled: fills ``a`` (3,) and, with ``jacobians``,
    ``jac`` (4, 3, 3): w.r.t. p [1/s^2], v [1/s], θ_bt [m/s^2/rad] and b_gb [m/s] (w.r.t. b_at it is -R_bt).

    ``w`` is the bias-corrected base rate and ``wd`` its derivative.
    """
    for i in range(3):
        a[i] = R_bt[i, 0] * f_t[0] + R_bt[i, 1] * f_t[1] + R_bt[i, 2] * f_t[2] - f_b[i]
    w0, w1, w2 = w[0], w[1], w[2]
    p0, p1, p2 = p[0], p[1], p[2]
    q0, q1, q2 = w1 * p2 - w2 * p1, w2 * p0 - w0 * p2, w0 * p1 - w1 * p0          # w x p
    if full:
        v0, v1, v2 = v[0], v[1], v[2]
        d0, d1, d2 = wd[0], wd[1], wd[2]
        a[0] -= 2.0 * (w1 * v2 - w2 * v1) + (d1 * p2 - d2 * p1) + (w1 * q2 - w2 * q1)
        a[1] -= 2.0 * (w2 * v0 - w0 * v2) + (d2 * p0 - d0 * p2) + (w2 * q0 - w0 * q2)
        a[2] -= 2.0 * (w0 * v1 - w1 * v0) + (d0 * p1 - d1 * p0) + (w0 * q1 - w1 * q0)
    if not jacobians:
        return
    # d_theta = -R [f_t]x
    f0, f1, f2 = f_t[0], f_t[1], f_t[2]
    for i in range(3):
        jac[2, i, 0] = R_bt[i, 2] * f1 - R_bt[i, 1] * f2
        jac[2, i, 1] = R_bt[i, 0] * f2 - R_bt[i, 2] * f0
        jac[2, i, 2] = R_bt[i, 1] * f0 - R_bt[i, 0] * f1
    if not full:
        jac[0, :, :] = 0.0
        jac[1, :, :] = 0.0
        jac[3, :, :] = 0.0
        return
    # d_p = -([wd]x + [w]x [w]x) = -[wd]x - w w^T + |w|^2 I
    _minus_skew_minus_outer(wd[0], wd[1], wd[2], w0, w1, w2, w0, w1, w2, w0 * w0 + w1 * w1 + w2 * w2, jac[0])
    # d_v = -2 [w]x
    _minus_skew_minus_outer(2.0 * w0, 2.0 * w1, 2.0 * w2, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, jac[1])
    # d_bg = -([2 v + w x p]x + [w]x [p]x), with [w]x [p]x = p w^T - (w.p) I
    _minus_skew_minus_outer(2.0 * v[0] + q0, 2.0 * v[1] + q1, 2.0 * v[2] + q2, p0, p1, p2, w0, w1, w2,
                            w0 * p0 + w1 * p1 + w2 * p2, jac[3])


@njit
def _minus_skew_minus_outer(c0, c1, c2, u0, u1, u2, w0, w1, w2, d, out):
    """``out = -[c]x - u w^T + d I`` (3, 3)."""
    out[0, 0], out[0, 1], out[0, 2] = d - u0 * w0, c2 - u0 * w1, -c1 - u0 * w2
    out[1, 0], out[1, 1], out[1, 2] = -c2 - u1 * w0, d - u1 * w1, c0 - u1 * w2
    out[2, 0], out[2, 1], out[2, 2] = c1 - u2 * w0, -c0 - u2 * w1, d - u2 * w2


@njit
def _relative_acceleration_many(p, v, R, f_t, f_b, w, wd, full, jacobians, a, jac):
    for i in range(p.shape[0]):
        relative_acceleration_kernel(p[i], v[i], R[i], f_t[i], f_b[i], w[i], wd[i], full, jacobians, a[i], jac[i])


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
    u0 = np.concatenate([u0.f_b, u0.w_b, u0.f_t, u0.w_t]).astype(float)
    u1 = np.concatenate([u1.f_b, u1.w_b, u1.f_t, u1.w_t]).astype(float)
    p1, v1, R_bt1, R_gb1 = np.empty(3), np.empty(3), np.empty((3, 3)), np.empty((3, 3))
    jac, rates = np.empty((4, 3, 3)), np.empty((2, 3))
    strapdown_kernel(np.asarray(p, dtype=float), np.asarray(v, dtype=float), np.asarray(R_bt, dtype=float),
                     np.asarray(R_gb, dtype=float), u0, u1, float(dt), full, p1, v1, R_bt1, R_gb1, jac, rates)
    if not jacobians:
        return p1, v1, R_bt1, R_gb1
    return p1, v1, R_bt1, R_gb1, AccelerationJacobians(p=jac[0], v=jac[1], theta_bt=jac[2],
                                                       target_acc_bias=-np.asarray(R_bt, dtype=float),
                                                       base_gyr_bias=jac[3])


@njit
def strapdown_kernel(p, v, R_bt, R_gb, u0, u1, dt, full, p1, v1, R_bt1, R_gb1, jac, rates):
    """:func:`strapdown_step` compiled, on arrays: the one implementation of the rule.

    ``u0``, ``u1`` hold the bias-corrected ``f_b, w_b, f_t, w_t`` of both samples
    (12 floats; more are ignored). Fills ``p1, v1`` (3,), ``R_bt1, R_gb1``
    (3, 3), ``jac`` (4, 3, 3): the relative acceleration's Jacobians at the
    start (:func:`relative_acceleration_kernel`) and ``rates`` (2, 3): the mean
    rates ``w_t``, ``w_b`` over the interval. The outputs must not alias the inputs.
    """
    wd, wbm, wtm = np.empty(3), np.empty(3), np.empty(3)
    for i in range(3):
        wd[i] = (u1[3 + i] - u0[3 + i]) / dt
        wbm[i] = 0.5 * (u0[3 + i] + u1[3 + i])
        wtm[i] = 0.5 * (u0[9 + i] + u1[9 + i])
    E, R_mid = np.empty((3, 3)), np.empty((3, 3))
    exp_so3_into(dt * wbm[0], dt * wbm[1], dt * wbm[2], E)
    mat3_mul(R_gb, E, R_gb1)
    # relative rate w_t - R_bt^T w_b at the start, then at the midpoint with R_bt predicted there
    c = np.empty(3)
    mat3_tvec(R_bt, u0[3:6], c)
    h = 0.5 * dt
    exp_so3_into(h * (u0[9] - c[0]), h * (u0[10] - c[1]), h * (u0[11] - c[2]), E)
    mat3_mul(R_bt, E, R_mid)
    mat3_tvec(R_mid, wbm, c)
    exp_so3_into(dt * (wtm[0] - c[0]), dt * (wtm[1] - c[1]), dt * (wtm[2] - c[2]), E)
    mat3_mul(R_bt, E, R_bt1)
    a0, a1 = np.empty(3), np.empty(3)
    relative_acceleration_kernel(p, v, R_bt, u0[6:9], u0[0:3], u0[3:6], wd, full, True, a0, jac)
    pp, vp = np.empty(3), np.empty(3)
    for i in range(3):
        pp[i] = p[i] + dt * v[i] + 0.5 * dt * dt * a0[i]
        vp[i] = v[i] + dt * a0[i]
    relative_acceleration_kernel(pp, vp, R_bt1, u1[6:9], u1[0:3], u1[3:6], wd, full, False, a1, jac)
    c6 = dt * dt / 6.0
    for i in range(3):
        p1[i] = p[i] + dt * v[i] + c6 * (2.0 * a0[i] + a1[i])
        v1[i] = v[i] + h * (a0[i] + a1[i])
        rates[0, i] = wtm[i]
        rates[1, i] = wbm[i]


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
