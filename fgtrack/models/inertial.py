"""Accelerometer measurement models (paper eq. 16-17).

An accelerometer measures specific force in its own frame. Frame g has z up and
gravity ``(0, 0, -g)``, so a unit at rest with orientation ``R_gx`` reads
``R_gx^T (0, 0, g)``. Perturbations are on the right (``R <- R Exp(dtheta)``).
The residuals are 3-D (measured minus predicted), which, unlike a 2-D
sin(angle) residual, has no false minimum for an upside-down orientation.

Vectorised over leading dimensions, no input checking.
"""

from __future__ import annotations

import numpy as np

from fgtrack.rotations import skew

#: Identity Jacobian w.r.t. a bias, shared and read-only (np.eye per call costs more than the model).
_EYE3 = np.eye(3)
_EYE3.flags.writeable = False


def gravity_up(gravity: float) -> np.ndarray:
    """Specific force of a unit at rest, in frame g: ``(0, 0, g)`` [m/s^2]."""
    return np.array([0.0, 0.0, float(gravity)])


def inclination_model(R_gb, gravity: float, R_bt=None, bias=None, jacobians: bool = False):
    """Accelerometer reading of a still unit: gravity inclination (eq. 16).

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
    u = gravity_up(gravity)
    R = np.asarray(R_gb, dtype=float)
    if R_bt is not None:
        R = R @ np.asarray(R_bt, dtype=float)
    g_x = (u @ R)                                   # R^T u, (..., 3)
    h = g_x if bias is None else g_x + bias
    if not jacobians:
        return h
    S = skew(g_x)
    if R_bt is None:
        return h, S, None, _EYE3
    # R_gb Exp(d) R_bt = R_gb R_bt Exp(R_bt^T d): the base perturbation enters rotated.
    return h, S @ np.swapaxes(R_bt, -1, -2), S, _EYE3


def relative_accelerometer_model(R_bt, base_acc, target_bias=None, jacobians: bool = False):
    """Target accelerometer predicted from the base one when both feel the same acceleration (eq. 17).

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
    f = (np.asarray(base_acc, dtype=float)[..., None, :] @ np.asarray(R_bt, dtype=float))[..., 0, :]   # R_bt^T y_b
    h = f if target_bias is None else f + target_bias
    if not jacobians:
        return h
    return h, skew(f), _EYE3
