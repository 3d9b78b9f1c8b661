"""Accelerometer measurement models (paper eq. 16-17).

An accelerometer measures specific force in its own frame. Frame g has z up and
gravity ``(0, 0, -g)``, so a unit at rest with orientation ``R_gx`` reads
``R_gx^T (0, 0, g)``. Perturbations are on the right (``R <- R Exp(dtheta)``).
The residuals are 3-D (measured minus predicted), which, unlike a 2-D
sin(angle) residual, has no false minimum for an upside-down orientation.

The numpy functions are vectorised over leading dimensions; the ``*_kernel``
functions are their compiled single-sample forms (:mod:`fgtrack.models.jit`),
for the EKF. No input checking.
"""

from __future__ import annotations

import numpy as np

from fgtrack.models.jit import njit, skew_into

#: Identity Jacobian w.r.t. a bias, shared and read-only (np.eye per call costs more than the model).
_EYE3 = np.eye(3)
_EYE3.flags.writeable = False


def gravity_up(gravity: float) -> np.ndarray:
    """Specific force of a unit at rest, in frame g: ``(0, 0, g)`` [m/s^2]."""
    return np.array([0.0, 0.0, float(gravity)])


def inclination_model(R_gb, gravity: float, R_bt=None, bias=None, jacobians: bool = False):
    """Accelerometer reading of a still unit: gravity inclination (eq. 16).

    The vectorised form of :func:`inclination_kernel` (the one implementation).

    For the base unit pass ``R_gb`` only; for the target pass ``R_gb`` and
    ``R_bt`` (its global orientation is ``R_gb R_bt``).

    Parameters
    ----------
    R_gb : (..., 3, 3) array
        Global trunk orientation.
    gravity : float, m/s^2
    R_bt : (..., 3, 3) array, optional
        Relative orientation; given for the target unit.
    bias : (..., 3) array, m/s^2, optional
        Accelerometer bias of the unit, added to the prediction.
    jacobians : bool

    Returns
    -------
    h : (..., 3) array, m/s^2
        Predicted reading in the unit's frame.
    H_gb : (..., 3, 3) array
        w.r.t. the right perturbation of R_gb (when ``jacobians``).
    H_bt : (..., 3, 3) array or None
        w.r.t. the right perturbation of R_bt (target only).
    H_bias : (3, 3) array
        Identity: w.r.t. the bias.
    """
    target = R_bt is not None
    R_gb = np.asarray(R_gb, dtype=float)
    R_bt = np.asarray(R_bt if target else np.eye(3), dtype=float)
    b = np.asarray(np.zeros(3) if bias is None else bias, dtype=float)
    lead = np.broadcast_shapes(R_gb.shape[:-2], R_bt.shape[:-2] if target else (), b.shape[:-1])
    flat = lambda v, tail: np.ascontiguousarray(np.broadcast_to(v, lead + tail).reshape((-1,) + tail))  # noqa: E731
    Rgb, Rbt, bb = flat(R_gb, (3, 3)), flat(R_bt, (3, 3)), flat(b, (3,))
    n = Rgb.shape[0]
    h, H_gb, H_bt = np.empty((n, 3)), np.empty((n, 3, 3)), np.empty((n, 3, 3))
    _inclination_batch(Rgb, float(gravity), Rbt, bb, target, h, H_gb, H_bt)
    if not target:
        h += bb                     # the base unit's bias, where one is given (the kernel's base form has none)
    h = h.reshape(lead + (3,))
    if not jacobians:
        return h
    H_gb = H_gb.reshape(lead + (3, 3))
    return h, H_gb, (H_bt.reshape(lead + (3, 3)) if target else None), _EYE3


def relative_accelerometer_model(R_bt, base_acc, target_bias=None, jacobians: bool = False):
    """Target accelerometer predicted from the base one when both feel the same acceleration (eq. 17).

    The vectorised form of :func:`relative_accelerometer_kernel` (the one implementation).

    ``h = R_bt^T y_b + b_t``; valid when hand and trunk move as one rigid body
    with negligible rotation-induced difference (a gating test decides).

    Parameters
    ----------
    R_bt : (..., 3, 3) array
    base_acc : (..., 3) array, m/s^2
        Base accelerometer reading (bias-corrected if known).
    target_bias : (..., 3) array, m/s^2, optional
    jacobians : bool

    Returns
    -------
    h : (..., 3) array, m/s^2
    H_bt : (..., 3, 3) array
        w.r.t. the right perturbation of R_bt (when ``jacobians``).
    H_bias : (3, 3) array
        Identity.
    """
    R_bt = np.asarray(R_bt, dtype=float)
    f_b = np.asarray(base_acc, dtype=float)
    b = np.asarray(np.zeros(3) if target_bias is None else target_bias, dtype=float)
    lead = np.broadcast_shapes(R_bt.shape[:-2], f_b.shape[:-1], b.shape[:-1])
    flat = lambda v, tail: np.ascontiguousarray(np.broadcast_to(v, lead + tail).reshape((-1,) + tail))  # noqa: E731
    Rbt, fb, bb = flat(R_bt, (3, 3)), flat(f_b, (3,)), flat(b, (3,))
    h, H_bt = np.empty((Rbt.shape[0], 3)), np.empty((Rbt.shape[0], 3, 3))
    _relative_accelerometer_batch(Rbt, fb, bb, h, H_bt)
    h = h.reshape(lead + (3,))
    if not jacobians:
        return h
    return h, H_bt.reshape(lead + (3, 3)), _EYE3


@njit
def inclination_kernel(R_gb, gravity, R_bt, bias, target, h, H_gb, H_bt):
    """:func:`inclination_model` of one sample with its Jacobians, compiled.

    With ``target`` False the base unit (``R_bt``, ``bias`` and ``H_bt`` are
    ignored, no bias); else the target unit. Fills ``h`` (3,), ``H_gb`` and
    ``H_bt`` (3, 3); w.r.t. the bias the Jacobian is the identity.
    """
    g_x = np.empty(3)
    for j in range(3):
        g_x[j] = gravity * R_gb[2, j]                     # R_gb^T (0, 0, g): g times R_gb's last row
    if not target:
        h[:] = g_x
        skew_into(g_x[0], g_x[1], g_x[2], H_gb)
        return
    for j in range(3):
        h[j] = gravity * (R_gb[2, 0] * R_bt[0, j] + R_gb[2, 1] * R_bt[1, j] + R_gb[2, 2] * R_bt[2, j])
    skew_into(h[0], h[1], h[2], H_bt)
    # R_gb Exp(d) R_bt = R_gb R_bt Exp(R_bt^T d): the base perturbation enters rotated
    for i in range(3):
        for j in range(3):
            H_gb[i, j] = H_bt[i, 0] * R_bt[j, 0] + H_bt[i, 1] * R_bt[j, 1] + H_bt[i, 2] * R_bt[j, 2]
    for j in range(3):
        h[j] += bias[j]


@njit
def relative_accelerometer_kernel(R_bt, base_acc, target_bias, h, H_bt):
    """:func:`relative_accelerometer_model` of one sample, compiled: fills ``h`` (3,) and ``H_bt`` (3, 3)
    (w.r.t. the bias the Jacobian is the identity)."""
    for j in range(3):
        h[j] = R_bt[0, j] * base_acc[0] + R_bt[1, j] * base_acc[1] + R_bt[2, j] * base_acc[2]
    skew_into(h[0], h[1], h[2], H_bt)
    for j in range(3):
        h[j] += target_bias[j]


@njit
def _inclination_batch(R_gb, gravity, R_bt, bias, target, h, H_gb, H_bt):
    """:func:`inclination_kernel` over the first axis."""
    for k in range(R_gb.shape[0]):
        inclination_kernel(R_gb[k], gravity, R_bt[k], bias[k], target, h[k], H_gb[k], H_bt[k])


@njit
def _relative_accelerometer_batch(R_bt, base_acc, target_bias, h, H_bt):
    """:func:`relative_accelerometer_kernel` over the first axis."""
    for k in range(R_bt.shape[0]):
        relative_accelerometer_kernel(R_bt[k], base_acc[k], target_bias[k], h[k], H_bt[k])
