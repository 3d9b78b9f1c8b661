"""Accelerometer pseudo-measurement factors (paper eq. 16-17), used only where gated.

- :func:`inclination_factor`: a still unit's accelerometer reads gravity,
  ``y = R_gx^T (0, 0, g) + b_a`` (3-D residual: no false minimum upside down).
  Variables: the unit's pose and its bias (tangent ``[acc; gyr]``).
- :func:`relative_accelerometer_factor`: when hand and trunk feel the same
  acceleration, ``y_t = R_bt^T y_b + b_ta``; gives the relative heading.
  Variables: trunk pose, hand pose, hand bias.

Models: :mod:`fgtrack.models.inertial`; here only the chain rule to the poses.
"""

from __future__ import annotations

import gtsam
import numpy as np

from factors.keys import read_poses
from factors.relative import LinearPairs, relative_pose
from fgtrack.models.inertial import inclination_model, relative_accelerometer_model

_BIAS_ACC = np.hstack([np.eye(3), np.zeros((3, 3))])  # d b_a / d[bias tangent]
_ZERO3 = np.zeros((3, 3))


def inclination_factor(k_pose: int, k_bias: int, acc: np.ndarray, gravity: float, sigma: float):
    """Gravity inclination of one still unit.

    Parameters
    ----------
    k_pose, k_bias : int
        Keys of the unit's Pose3 (in g) and its ``imuBias.ConstantBias``.
    acc : (3,) array, m/s^2
        Accelerometer reading (specific force, own frame).
    gravity : float, m/s^2
    sigma : float, m/s^2
        Per-axis 1-sigma (sensor noise plus the motion a still test lets through).

    Returns
    -------
    gtsam.CustomFactor
        Error ``h - acc`` (3,).
    """
    acc = np.asarray(acc, dtype=float).copy()
    g = float(gravity)

    def error(this, values, H):
        R = values.atPose3(k_pose).rotation().matrix()
        b_a = values.atConstantBias(k_bias).accelerometer()
        if H is None:
            return inclination_model(R, g, bias=b_a) - acc
        h, H_rot, _, _ = inclination_model(R, g, bias=b_a, jacobians=True)
        H[0] = np.hstack([H_rot, _ZERO3])
        H[1] = _BIAS_ACC
        return h - acc

    return gtsam.CustomFactor(gtsam.noiseModel.Isotropic.Sigma(3, sigma), [k_pose, k_bias], error)


def relative_accelerometer_factor(k_trunk: int, k_hand: int, k_hand_bias: int, acc_t: np.ndarray,
                                  acc_b: np.ndarray, sigma: float):
    """Hand accelerometer predicted from the trunk's when both feel the same acceleration.

    Parameters
    ----------
    k_trunk, k_hand, k_hand_bias : int
        Keys of trunk pose, hand pose and hand bias.
    acc_t : (3,) array, m/s^2
        Hand accelerometer reading.
    acc_b : (3,) array, m/s^2
        Trunk accelerometer reading, corrected by the trunk bias of the initial
        guess (the trunk bias is held out of this factor: the hand's dominates).
    sigma : float, m/s^2

    Returns
    -------
    gtsam.CustomFactor
        Error ``h - acc_t`` (3,).
    """
    acc_t = np.asarray(acc_t, dtype=float).copy()
    acc_b = np.asarray(acc_b, dtype=float).copy()

    def error(this, values, H):
        want = H is not None
        rel = relative_pose(values.atPose3(k_trunk), values.atPose3(k_hand), want)
        b_t = values.atConstantBias(k_hand_bias).accelerometer()
        if not want:
            return relative_accelerometer_model(rel.R_bt, acc_b, b_t) - acc_t
        h, H_bt, _ = relative_accelerometer_model(rel.R_bt, acc_b, b_t, jacobians=True)
        H[0] = H_bt @ rel.dbt_trunk
        H[1] = H_bt @ rel.dbt_hand
        H[2] = _BIAS_ACC
        return h - acc_t

    return gtsam.CustomFactor(gtsam.noiseModel.Isotropic.Sigma(3, sigma), [k_trunk, k_hand, k_hand_bias], error)


class InclinationBatch:
    """All inclination factors of a problem, evaluated in one vectorised model call.

    Same factors as :func:`inclination_factor` (:meth:`add` returns it);
    :meth:`linearize` and :meth:`error` serve the optimiser without per-factor
    callbacks (protocol of :class:`factors.magnetometer.MagnetometerBatch`).
    """

    def __init__(self, gravity: float):
        self.gravity = float(gravity)
        self._pose, self._bias, self._acc, self._sigma = [], [], [], []
        self._pairs = LinearPairs()

    def __len__(self) -> int:
        return len(self._pose)

    def add(self, k_pose: int, k_bias: int, acc: np.ndarray, sigma: float) -> gtsam.CustomFactor:
        """The factor of one still unit's reading ``acc`` (arguments as :func:`inclination_factor`)."""
        self.record(k_pose, k_bias, acc, sigma)
        return inclination_factor(k_pose, k_bias, acc, self.gravity, sigma)

    def record(self, k_pose: int, k_bias: int, acc: np.ndarray, sigma: float) -> None:
        """A factor for :meth:`linearize` and :meth:`error` only (no gtsam factor is built)."""
        self._pose.append(k_pose)
        self._bias.append(k_bias)
        self._acc.append(np.asarray(acc, dtype=float))
        self._sigma.append(float(sigma))

    def factors(self) -> gtsam.NonlinearFactorGraph:
        """gtsam factors of everything recorded (for optimisers that linearise factor by factor)."""
        graph = gtsam.NonlinearFactorGraph()
        for args in zip(self._pose, self._bias, self._acc, self._sigma):
            graph.add(inclination_factor(*args[:3], self.gravity, args[3]))
        return graph

    def _residual(self, values, jacobians: bool):
        R, _ = read_poses(values, np.array(self._pose, dtype=np.uint64))
        biases = {k: values.atConstantBias(k).accelerometer() for k in set(self._bias)}
        b_a = np.stack([biases[k] for k in self._bias])
        out = inclination_model(R, self.gravity, bias=b_a, jacobians=jacobians)
        h = out[0] if jacobians else out
        sigma = np.array(self._sigma)[:, None]
        return (h - np.stack(self._acc)) / sigma, sigma, (out[1] if jacobians else None)

    def error(self, values: gtsam.Values) -> float:
        """Sum of the factors' errors at ``values``."""
        if not len(self):
            return 0.0
        e = self._residual(values, False)[0]
        return 0.5 * float(np.sum(e * e))

    def linearize(self, values: gtsam.Values) -> gtsam.GaussianFactorGraph:
        """The factors linearised at ``values`` (whitened)."""
        if not len(self):
            return gtsam.GaussianFactorGraph()
        e, sigma, H_rot = self._residual(values, True)
        n = e.shape[0]
        A_pose = np.concatenate([H_rot, np.zeros((n, 3, 3))], axis=2) / sigma[..., None]
        A_bias = np.broadcast_to(_BIAS_ACC, (n, 3, 6)) / sigma[..., None]
        return self._pairs.graph(np.array(self._pose), A_pose, np.array(self._bias), A_bias, e)

    def diagonal(self):
        """diag(J^T J) of the last :meth:`linearize` (as :meth:`factors.magnetometer.MagnetometerBatch.diagonal`)."""
        return self._pairs.diagonal
