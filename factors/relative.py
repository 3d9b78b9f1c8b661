"""The relative state (hand w.r.t. trunk) from the two global poses, with Jacobians.

Trunk pose ``T_gb = (R_gb, p_b)`` and hand pose ``T_gt = (R_gt, p_t)`` in frame g;

    p_tb = R_gb^T (p_t - p_b),    R_bt = R_gb^T R_gt,
    v_tb = R_gb^T (v_t - v_b) - w_b x p_tb        (d p_tb / dt, frame b)

Pose3 tangents are ``[dtheta; drho]``, right-perturbed with the translation in
the body frame (``R <- R Exp(dtheta)``, ``p <- p + R drho``), as in GTSAM.
"""

from __future__ import annotations

from dataclasses import dataclass

import gtsam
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


# --------------------------------------------------------------------------- states between keyframes


@dataclass
class ImuDeltas:
    """Preintegrated IMU deltas from each sample's keyframe to the sample, one unit (gtsam's convention).

    Attributes
    ----------
    dt : (N,) array, s
        Time from the keyframe to the sample (0 at a keyframe).
    dR : (N, 3, 3) array
        Rotation of the body frame at the sample w.r.t. the keyframe's, ``R_j = R_i dR``.
    dp, dv : (N, 3) arrays, m and m/s
        Position and velocity deltas in the keyframe's body frame, gravity excluded.
    """

    dt: np.ndarray
    dR: np.ndarray
    dp: np.ndarray
    dv: np.ndarray

    @classmethod
    def identity(cls, n: int) -> "ImuDeltas":
        """Deltas of ``n`` samples that are all keyframes."""
        return cls(np.zeros(n), np.tile(np.eye(3), (n, 1, 1)), np.zeros((n, 3)), np.zeros((n, 3)))


def predict_state(R_i, p_i, v_i, dt, dR, dp, dv, gravity, jacobians: bool = False):
    """A unit's state at a sample predicted from its keyframe's by the preintegrated IMU delta.

    ``R_j = R_i dR``, ``p_j = p_i + v_i dt + 1/2 g dt^2 + R_i dp``, ``v_j = v_i + g dt + R_i dv``
    (gtsam's ``NavState`` prediction; the deltas are at the bias they were
    preintegrated with, their bias Jacobian is neglected). Vectorised over
    leading dimensions ``...``.

    Parameters
    ----------
    R_i : (..., 3, 3) array
    p_i, v_i : (..., 3) arrays, m and m/s (frame g)
    dt : (...) array, s
    dR, dp, dv : (..., 3, 3), (..., 3), (..., 3) arrays (:class:`ImuDeltas`)
    gravity : (3,) array, m/s^2
        Gravity in g, e.g. (0, 0, -9.81).
    jacobians : bool

    Returns
    -------
    R_j : (..., 3, 3) array
    p_j, v_j : (..., 3) arrays
    D_pose : (..., 6, 6) array
        d [tangent of Pose3 j] / d [tangent of Pose3 i] (both ``[dtheta; drho]``, right).
    D_vel : (..., 6, 3) array
        d [tangent of Pose3 j] / d v_i.
        (Only when ``jacobians``.)
    """
    dt = np.asarray(dt, dtype=float)
    g = np.asarray(gravity, dtype=float)
    R_j = R_i @ dR
    p_j = p_i + v_i * dt[..., None] + 0.5 * g * (dt * dt)[..., None] + (R_i @ dp[..., None])[..., 0]
    v_j = v_i + g * dt[..., None] + (R_i @ dv[..., None])[..., 0]
    if not jacobians:
        return R_j, p_j, v_j
    # R_i Exp(phi): R_j -> R_j Exp(dR^T phi), p_j -> p_j - R_i [dp]x phi; p_i + R_i rho: p_j + R_i rho.
    # Translation tangent of j: rho_j = R_j^T dp_j.
    dRt = np.swapaxes(dR, -1, -2)
    D_pose = np.zeros(dt.shape + (6, 6))
    D_pose[..., :3, :3] = dRt
    D_pose[..., 3:, :3] = -dRt @ skew(dp)
    D_pose[..., 3:, 3:] = dRt
    D_vel = np.zeros(dt.shape + (6, 3))
    D_vel[..., 3:, :] = np.swapaxes(R_j, -1, -2) * dt[..., None, None]
    return R_j, p_j, v_j, D_pose, D_vel


@dataclass
class SamplePrediction:
    """How a sample between keyframes is predicted from its keyframe (both units).

    Attributes
    ----------
    keyframe : int
        Sample index of the preceding keyframe (the index of its variables).
    dt : float, s
    trunk, hand : tuple of (3, 3), (3,), (3,) arrays
        ``(dR, dp, dv)`` of each unit's preintegration from the keyframe to the sample.
    gravity : (3,) array, m/s^2
        Gravity in g.
    """

    keyframe: int
    dt: float
    trunk: tuple
    hand: tuple
    gravity: np.ndarray


def predicted_poses(values, pred: SamplePrediction, k_trunk: int, k_hand: int, k_vb: int, k_vt: int,
                    jacobians: bool = False):
    """Both units' predicted rotations and positions at the sample, from the keyframe variables in ``values``.

    Returns ``(R_gb, p_b, R_gt, p_t)`` and, when ``jacobians``,
    ``(D_trunk (6, 6), D_vb (6, 3), D_hand (6, 6), D_vt (6, 3))`` (:func:`predict_state`).
    """
    out, jac = [], []
    for kp, kv, (dR, dp, dv) in ((k_trunk, k_vb, pred.trunk), (k_hand, k_vt, pred.hand)):
        pose = values.atPose3(kp)
        r = predict_state(pose.rotation().matrix(), pose.translation(), values.atVector(kv), pred.dt, dR, dp, dv,
                          pred.gravity, jacobians)
        out += [r[0], r[1]]
        jac += list(r[3:])
    return (tuple(out), tuple(jac)) if jacobians else tuple(out)


class LinearPairs:
    """Linearised two-key factors built in bulk: whitened blocks to gtsam JacobianFactors, with diag(J^T J).

    Shared by the batches of small factors (:class:`factors.constraints.VolumeBatch`,
    :class:`factors.inertial.InclinationBatch`); gtsam's Python JacobianFactor takes
    up to three keys, so these need no stand-in factor.
    """

    def __init__(self):
        self.diagonal = []

    def graph(self, k1, A1, k2, A2, e) -> gtsam.GaussianFactorGraph:
        """Factors ``|A1 d1 + A2 d2 + e|^2`` (already whitened) for rows n of (n, m, d) blocks; sets :attr:`diagonal`."""
        out = gtsam.GaussianFactorGraph()
        m = e.shape[1]
        unit = gtsam.noiseModel.Unit.Create(m)
        for a, b, H1, H2, r in zip(np.asarray(k1).tolist(), np.asarray(k2).tolist(), A1, A2, -e):
            out.add(gtsam.JacobianFactor(a, H1, b, H2, r, unit))
        self.diagonal = [(np.asarray(k1, dtype=np.uint64), np.sum(A1 * A1, axis=1)),
                         (np.asarray(k2, dtype=np.uint64), np.sum(A2 * A2, axis=1))]
        return out
