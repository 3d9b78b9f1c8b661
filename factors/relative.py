"""The relative state (hand w.r.t. trunk) from the two global poses, with Jacobians.

Trunk pose ``T_gb = (R_gb, p_b)`` and hand pose ``T_gt = (R_gt, p_t)`` in frame g;

    p_tb = R_gb^T (p_t - p_b),    R_bt = R_gb^T R_gt,
    v_tb = R_gb^T (v_t - v_b) - w_b x p_tb        (d p_tb / dt, frame b)

Pose3 tangents are ``[dtheta; drho]``, right-perturbed with the translation in
the body frame (``R <- R Exp(dtheta)``, ``p <- p + R drho``), as in GTSAM.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from fgtrack.rotations import skew


@dataclass
class RelativePose:
    """Relative pose and its Jacobians w.r.t. the two Pose3 tangents.

    Attributes
    ----------
    p_tb : (3,) array, m
    R_bt, R_gb : (3, 3) arrays
    dp_trunk, dp_hand : (3, 6) arrays
        d p_tb / d[trunk tangent], d p_tb / d[hand tangent].
    dbt_trunk, dbt_hand : (3, 6) arrays
        d theta_bt (right perturbation of R_bt) / d tangents.
    dgb_trunk : (3, 6) array
        d theta_gb / d trunk tangent (the hand does not enter).
    """

    p_tb: np.ndarray
    R_bt: np.ndarray
    R_gb: np.ndarray
    dp_trunk: np.ndarray | None = None
    dp_hand: np.ndarray | None = None
    dbt_trunk: np.ndarray | None = None
    dbt_hand: np.ndarray | None = None
    dgb_trunk: np.ndarray | None = None


def relative_pose_arrays(R_gb, p_b, R_gt, p_t, jacobians: bool = False) -> RelativePose:
    """:func:`relative_pose` on arrays, vectorised over leading dimensions ``...``.

    Parameters
    ----------
    R_gb, R_gt : (..., 3, 3) arrays
    p_b, p_t : (..., 3) arrays, m
    jacobians : bool

    Returns
    -------
    RelativePose
        With (..., 3), (..., 3, 3) and (..., 3, 6) arrays.
    """
    R_bg = np.swapaxes(R_gb, -1, -2)
    p_tb = (R_bg @ (p_t - p_b)[..., None])[..., 0]
    R_bt = R_bg @ R_gt
    if not jacobians:
        return RelativePose(p_tb, R_bt, R_gb)
    # R_gb Exp(phi): p_tb -> Exp(-phi) p_tb = p_tb + [p_tb]x phi; R_bt -> R_bt Exp(-R_bt^T phi).
    # Trunk translation moves p_b by R_gb rho: p_tb -> p_tb - rho. Hand: p_tb -> p_tb + R_bt rho_t.
    shape = p_tb.shape[:-1] + (3, 6)
    eye = np.eye(3)
    dp_trunk = np.zeros(shape)
    dp_trunk[..., :3] = skew(p_tb)
    dp_trunk[..., 3:] = -eye
    dp_hand = np.zeros(shape)
    dp_hand[..., 3:] = R_bt
    dbt_trunk = np.zeros(shape)
    dbt_trunk[..., :3] = -np.swapaxes(R_bt, -1, -2)
    dbt_hand = np.zeros(shape)
    dbt_hand[..., :3] = eye
    dgb_trunk = np.zeros(shape)
    dgb_trunk[..., :3] = eye
    return RelativePose(p_tb, R_bt, R_gb, dp_trunk, dp_hand, dbt_trunk, dbt_hand, dgb_trunk)


def relative_pose(trunk, hand, jacobians: bool = False) -> RelativePose:
    """Relative pose of the hand in the trunk frame.

    Parameters
    ----------
    trunk, hand : gtsam.Pose3
        T_gb and T_gt.
    jacobians : bool

    Returns
    -------
    RelativePose
    """
    return relative_pose_arrays(trunk.rotation().matrix(), trunk.translation(), hand.rotation().matrix(),
                                hand.translation(), jacobians)


def relative_velocity(trunk, hand, v_b, v_t, w_b, jacobians: bool = False):
    """Hand velocity relative to the trunk, in frame b: ``R_gb^T (v_t - v_b) - w_b x p_tb``.

    Parameters
    ----------
    trunk, hand : gtsam.Pose3
    v_b, v_t : (3,) arrays, m/s
        Global velocities of trunk and hand (frame g).
    w_b : (3,) array, rad/s
        Base angular rate (bias-corrected gyroscope), frame b.
    jacobians : bool

    Returns
    -------
    v_tb : (3,) array, m/s
    H : tuple of (3, 6), (3, 6), (3, 3), (3, 3) arrays
        w.r.t. the trunk tangent, hand tangent, v_b and v_t (when ``jacobians``).
    """
    rel = relative_pose(trunk, hand, jacobians)
    dv_b = rel.R_gb.T @ (np.asarray(v_t) - np.asarray(v_b))
    W = skew(w_b)
    v_tb = dv_b - W @ rel.p_tb
    if not jacobians:
        return v_tb
    H_trunk = np.hstack([skew(dv_b), np.zeros((3, 3))]) - W @ rel.dp_trunk
    H_hand = -W @ rel.dp_hand
    return v_tb, (H_trunk, H_hand, -rel.R_gb.T, rel.R_gb.T)
