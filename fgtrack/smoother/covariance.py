"""Marginal covariance of p_tb (frame b) from the Gaussian factor graph at the solution.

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
    values : gtsam.Values
        The solution (the linearisation point).
    n : int
        Number of samples.
    batches : sequence
        Vectorised factor evaluators to prepare (see :mod:`fgtrack.smoother.lm`).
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
