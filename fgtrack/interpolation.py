"""The cubic Hermite interpolant, once: used to bridge lost inputs, total gaps and the gap oracle."""

from __future__ import annotations

import numpy as np
from scipy.interpolate import CubicHermiteSpline


def cubic_hermite(s: np.ndarray, p0: np.ndarray, m0: np.ndarray, p1: np.ndarray, m1: np.ndarray,
                  derivative: bool = False) -> np.ndarray:
    """The cubic through ``p0`` and ``p1`` with end slopes ``m0`` and ``m1``, at fractions ``s`` of the interval.

    Parameters
    ----------
    s : (K,) array
        Position in the interval, 0 at ``p0`` and 1 at ``p1``.
    p0, p1 : (D,) or (M, D) arrays
        End values; (M, D): M interpolants, one per row, all evaluated at ``s``.
    m0, m1 : arrays shaped like ``p0``
        End slopes per unit of ``s``: the time derivative times the interval's duration.
    derivative : bool
        Return d/ds instead of the value (divide by the duration for a time derivative).

    Returns
    -------
    (K, D) or (K, M, D) array
    """
    spline = CubicHermiteSpline([0.0, 1.0], np.stack([p0, p1]), np.stack([m0, m1]), axis=0)
    return spline(np.asarray(s, dtype=float), nu=1 if derivative else 0)
