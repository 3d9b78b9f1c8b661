"""Zero-velocity and measurement-volume factors (paper eq. 18 and section II-B3).

- :func:`zero_velocity_factor`: a still unit's global velocity is zero; a C++
  ``PriorFactorVector`` (about 50x cheaper than a Python factor).
- :func:`relative_zero_velocity_factor`: the hand does not move relative to the
  trunk, ``v_tb = R_gb^T (v_t - v_b) - w_b x p_tb = 0`` (trunk may rotate).
- :func:`volume_factor`: soft bound keeping p_tb inside the measurement volume,
  :meth:`fgtrack.models.constraints.MeasurementVolume.excess` (zero inside).
"""

from __future__ import annotations

import gtsam
import numpy as np

from factors.keys import read_poses
from factors.relative import LinearPairs, relative_pose, relative_pose_arrays, relative_velocity
from fgtrack.models.constraints import MeasurementVolume, zero_velocity_model


def zero_velocity_factor(k_vel: int, sigma: float) -> gtsam.NonlinearFactor:
    """C++ prior ``v = 0`` on a velocity variable (3,), 1-sigma ``sigma`` [m/s]."""
    return gtsam.PriorFactorVector(k_vel, np.zeros(3), gtsam.noiseModel.Isotropic.Sigma(3, sigma))


def relative_zero_velocity_factor(k_trunk: int, k_hand: int, k_vb: int, k_vt: int, w_b: np.ndarray,
                                  sigma: float) -> gtsam.CustomFactor:
    """Zero velocity of the hand relative to the trunk.

    Parameters
    ----------
    k_trunk, k_hand, k_vb, k_vt : int
        Keys of trunk pose, hand pose, trunk velocity and hand velocity.
    w_b : (3,) array, rad/s
        Trunk angular rate (gyroscope corrected by the initial-guess bias).
    sigma : float, m/s

    Returns
    -------
    gtsam.CustomFactor
        Error ``v_tb`` (3,).
    """
    w_b = np.asarray(w_b, dtype=float).copy()

    def error(this, values, H):
        args = (values.atPose3(k_trunk), values.atPose3(k_hand), values.atVector(k_vb), values.atVector(k_vt), w_b)
        if H is None:
            return zero_velocity_model(relative_velocity(*args))
        v_tb, (H_trunk, H_hand, H_vb, H_vt) = relative_velocity(*args, jacobians=True)
        h, H_v = zero_velocity_model(v_tb, jacobians=True)
        H[0], H[1], H[2], H[3] = H_v @ H_trunk, H_v @ H_hand, H_v @ H_vb, H_v @ H_vt
        return h

    return gtsam.CustomFactor(gtsam.noiseModel.Isotropic.Sigma(3, sigma), [k_trunk, k_hand, k_vb, k_vt], error)


def volume_factor(k_trunk: int, k_hand: int, volume: MeasurementVolume, sigma: float) -> gtsam.CustomFactor:
    """Soft measurement-volume bound on p_tb: error = distance outside the box [m], 1-sigma ``sigma``."""

    def error(this, values, H):
        want = H is not None
        rel = relative_pose(values.atPose3(k_trunk), values.atPose3(k_hand), want)
        if not want:
            return volume.excess(rel.p_tb)
        e, H_e = volume.excess(rel.p_tb, jacobians=True)
        H[0] = H_e @ rel.dp_trunk
        H[1] = H_e @ rel.dp_hand
        return e

    return gtsam.CustomFactor(gtsam.noiseModel.Isotropic.Sigma(3, sigma), [k_trunk, k_hand], error)


class VolumeBatch:
    """All measurement-volume factors of a problem, evaluated in one vectorised model call.

    Same factors as :func:`volume_factor` (:meth:`add` returns it, for graphs
    that gtsam optimises itself); :meth:`linearize` and :meth:`error` serve the
    optimiser without per-factor callbacks (protocol of
    :class:`factors.magnetometer.MagnetometerBatch`). A factor inside the box
    has zero error and Jacobian, so only those outside become Jacobian factors.
    """

    def __init__(self, volume: MeasurementVolume, sigma: float):
        self.volume, self.sigma = volume, float(sigma)
        self._keys = ([], [])
        self._pairs = LinearPairs()

    def __len__(self) -> int:
        return len(self._keys[0])

    def add(self, k_trunk: int, k_hand: int) -> gtsam.CustomFactor:
        """The factor on trunk pose ``k_trunk`` and hand pose ``k_hand``, served by this batch."""
        self.record(k_trunk, k_hand)
        return volume_factor(k_trunk, k_hand, self.volume, self.sigma)

    def record(self, k_trunk: int, k_hand: int) -> None:
        """A factor for :meth:`linearize` and :meth:`error` only (no gtsam factor is built)."""
        self._keys[0].append(k_trunk)
        self._keys[1].append(k_hand)

    def factors(self) -> gtsam.NonlinearFactorGraph:
        """gtsam factors of everything recorded (for optimisers that linearise factor by factor)."""
        graph = gtsam.NonlinearFactorGraph()
        for kt, kh in zip(*self._keys):
            graph.add(volume_factor(kt, kh, self.volume, self.sigma))
        return graph

    def _relative(self, values, jacobians: bool):
        kt, kh = (np.array(k, dtype=np.uint64) for k in self._keys)
        R, p = read_poses(values, np.concatenate([kt, kh]))
        n = kt.size
        return kt, kh, relative_pose_arrays(R[:n], p[:n], R[n:], p[n:], jacobians)

    def error(self, values: gtsam.Values) -> float:
        """Sum of the factors' errors at ``values``."""
        if not len(self):
            return 0.0
        e = self.volume.excess(self._relative(values, False)[2].p_tb) / self.sigma
        return 0.5 * float(np.sum(e * e))

    def linearize(self, values: gtsam.Values) -> gtsam.GaussianFactorGraph:
        """The factors outside the box, linearised at ``values`` (whitened)."""
        if not len(self):
            return gtsam.GaussianFactorGraph()
        kt, kh, rel = self._relative(values, True)
        e, H = self.volume.excess(rel.p_tb, jacobians=True)
        out = np.any(e != 0, axis=1)
        return self._pairs.graph(kt[out], (H @ rel.dp_trunk)[out] / self.sigma, kh[out],
                                 (H @ rel.dp_hand)[out] / self.sigma, e[out] / self.sigma)

    def diagonal(self):
        """diag(J^T J) of the last :meth:`linearize` (as :meth:`factors.magnetometer.MagnetometerBatch.diagonal`)."""
        return self._pairs.diagonal
