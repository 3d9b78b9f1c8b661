"""Bridging total gaps (no unit has any data) of a solved trajectory by the minimum-acceleration path.

Inside a gap where both IMUs and every magnetometer are lost, the graph holds only
preintegrated interpolated inputs with inflated covariance: the trunk and hand are
each integrated through interpolated specific forces and rates, and the small
orientation errors of the two chains leak gravity into the relative position,
an error that grows with the square of the gap's length. Without data, the most
probable relative path under a white-acceleration prior, given the solved states at
both edges, is the cubic Hermite through the edge positions and velocities; its
yardstick is the same curve through the true edge states
(:func:`fgtrack.evaluation.gap_oracle_error_mm`; ``experiments/robustness.py --faults gap``).
Orientations are left as solved (the gyroscope bridge keeps their shape).
"""

from __future__ import annotations

import numpy as np

from fgtrack.interpolation import cubic_hermite
from fgtrack.types import Recording


def total_gap_runs(rec: Recording, min_duration: float) -> list[tuple[int, int]]:
    """Runs of samples where no unit has data, lasting at least ``min_duration`` s.

    Parameters
    ----------
    rec : Recording
    min_duration : float, s
        Shorter runs are left to the bridged inputs (interpolating a few lost
        samples is more accurate than any kinematic prior).

    Returns
    -------
    list of (a, b)
        Sample ranges ``a:b`` of the runs, each with a real sample on both sides
        (runs at the recording's ends have no far edge and are left alone).
    """
    lost = (~np.all(np.isfinite(rec.base_acc), axis=1) & ~np.all(np.isfinite(rec.base_gyr), axis=1)
            & ~np.all(np.isfinite(rec.target_acc), axis=1) & ~np.all(np.isfinite(rec.target_gyr), axis=1)
            & ~np.any(np.all(np.isfinite(rec.mag), axis=2), axis=1))
    edges = np.diff(np.concatenate([[0], lost.astype(np.int8), [0]]))
    starts, ends = np.flatnonzero(edges == 1), np.flatnonzero(edges == -1)
    out = []
    for a, b in zip(starts, ends):
        if a == 0 or b == rec.n:
            continue
        if rec.time[b] - rec.time[a - 1] >= min_duration:
            out.append((int(a), int(b)))
    return out


def hermite_bridge(time: np.ndarray, p: np.ndarray, v: np.ndarray, a: int, b: int) -> tuple[np.ndarray, np.ndarray]:
    """Positions and velocities on ``a:b`` from the cubic Hermite between samples ``a-1`` and ``b``.

    Parameters
    ----------
    time : (N,) array, s
    p : (N, 3) array, m
    v : (N, 3) array, m/s
        Velocities at the edges (d p / d t in the same frame as ``p``).
    a, b : int
        The bridged range; ``a - 1`` and ``b`` are its edge samples.

    Returns
    -------
    p_ab : (b - a, 3) array, m
    v_ab : (b - a, 3) array, m/s
    """
    h = time[b] - time[a - 1]
    s = (time[a:b] - time[a - 1]) / h
    p0, p1, m0, m1 = p[a - 1], p[b], v[a - 1] * h, v[b] * h
    pos = cubic_hermite(s, p0, m0, p1, m1)
    vel = cubic_hermite(s, p0, m0, p1, m1, derivative=True) / h
    return pos, vel


def bridge_total_gaps(rec: Recording, p_tb: np.ndarray, v_tb: np.ndarray,
                      min_duration: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The relative trajectory with every total gap replaced by its Hermite bridge.

    Parameters
    ----------
    rec : Recording
    p_tb : (N, 3) array, m
    v_tb : (N, 3) array, m/s
        d p_tb / d t in frame b (the smoother's relative velocity).
    min_duration : float, s
        See :func:`total_gap_runs`; ``inf`` bridges nothing.

    Returns
    -------
    p_tb, v_tb : (N, 3) arrays
        Copies, bridged.
    bridged : (N,) bool array
        The samples replaced.
    """
    p, v = np.array(p_tb, dtype=float), np.array(v_tb, dtype=float)
    bridged = np.zeros(rec.n, dtype=bool)
    for a, b in total_gap_runs(rec, min_duration):
        p[a:b], v[a:b] = hermite_bridge(rec.time, p, v, a, b)
        bridged[a:b] = True
    return p, v, bridged
