"""Marginal covariances at the solution: p_tb (frame b) per sample, and the calibration variables.

``gtsam.Marginals`` factors with Cholesky, which can refuse per-sample IMU
chains; here the linearised graph is eliminated with QR into a Bayes tree and
the joint marginal of each sample's trunk and hand poses (12 x 12) is
propagated through ``p_tb = R_gb^T (p_t - p_b)``:
``C = J C_12 J^T`` with ``J = [dp/d trunk, dp/d hand]``.
"""

from __future__ import annotations

import gtsam
import numpy as np

from factors import keys
from factors.relative import relative_pose
from fgtrack.smoother.lm import linearize


def p_tb_covariance(graph: gtsam.NonlinearFactorGraph, values: gtsam.Values, n: int, batches=(),
                    ordering: gtsam.Ordering | None = None, samples=None) -> np.ndarray:
    """(n, 3, 3) marginal covariance [m^2] of p_tb at each sample.

    Parameters
    ----------
    graph : gtsam.NonlinearFactorGraph
        The factors gtsam linearises (``Problem.rest``).
    values : gtsam.Values
        The solution (the linearisation point).
    n : int
        Number of samples.
    batches : sequence
        Factors linearised in bulk, not in ``graph`` (see :mod:`fgtrack.smoother.lm`).
    ordering : gtsam.Ordering, optional
        Elimination order; default COLAMD.
    samples : (K,) int array, optional
        Only these samples (the keyframes), rows in this order: (K, 3, 3).
    """
    gfg = linearize(graph, values, batches)
    if ordering is None:
        ordering = gtsam.Ordering.ColamdNonlinearFactorGraph(graph)
    tree = gfg.eliminateMultifrontal(ordering, gtsam.EliminateQR)
    samples = range(n) if samples is None else samples
    out = np.empty((len(samples), 3, 3))
    for r, k in enumerate(samples):
        kx, kh = keys.trunk_pose(k), keys.hand_pose(k)
        joint = tree.jointMarginalCovariance([kx, kh])
        C = np.block([[joint.at(kx, kx), joint.at(kx, kh)], [joint.at(kh, kx), joint.at(kh, kh)]])
        rel = relative_pose(values.atPose3(kx), values.atPose3(kh), jacobians=True)
        J = np.hstack([rel.dp_trunk, rel.dp_hand])
        out[r] = J @ C @ J.T
    return out


def calibration_sigma(graph: gtsam.NonlinearFactorGraph, values: gtsam.Values, layout, n_mag: int, batches=(),
                      ordering: gtsam.Ordering | None = None) -> dict:
    """Posterior 1-sigma of the calibration variables of ``layout`` (robust weights at the solution).

    Compared with the prior sigma it shows what the data told: a parameter
    the motion cannot separate keeps a posterior sigma close to its prior's.

    Returns
    -------
    dict
        Only the groups of ``layout``: ``moment_scale`` (1,), ``magnet_position``
        (3,) m, ``mag_position`` (L, 3) m, ``mag_gain`` (L, 3, 3) (entries of A_l).
    """
    if layout == type(layout)():
        return {}
    gfg = linearize(graph, values, batches)
    if ordering is None:
        ordering = gtsam.Ordering.ColamdNonlinearFactorGraph(graph)
    tree = gfg.eliminateMultifrontal(ordering, gtsam.EliminateQR)
    sd = lambda key: np.sqrt(np.diag(tree.marginalCovariance(key)))
    out = {}
    if layout.scale:
        out["moment_scale"] = sd(keys.MOMENT_SCALE)
    if layout.magnet:
        out["magnet_position"] = sd(keys.MAGNET_OFFSET)
    if layout.positions:
        out["mag_position"] = np.stack([sd(keys.mag_position(l)) for l in range(n_mag)])
    if layout.maps:
        out["mag_gain"] = np.stack([sd(keys.mag_calibration(l)).reshape(3, 3) for l in range(n_mag)])
    return out
