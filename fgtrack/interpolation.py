"""The cubic Hermite interpolant, once: used to bridge lost inputs, total gaps and the gap oracle."""

from __future__ import annotations

import numpy as np


def cubic_hermite(s: np.ndarray, p0: np.ndarray, m0: np.ndarray, p1: np.ndarray, m1: np.ndarray,
                  derivative: bool = False) -> np.ndarray:
    """The cubic through ``p0`` and ``p1`` with end slopes ``m0`` and ``m1``, at fractions ``s`` of the interval.

    Parameters
    ----------
    s : (K,) array
        Position in the interval, 0 at ``p0`` and 1 at ``p1``.
    p0, p1 : (..., D) arrays
        End values (a leading axis broadcasts against ``s``).
    m0, m1 : (..., D) arrays
        End slopes per unit of ``s``: the time derivative times the interval's duration.
    derivative : bool
        Return d/ds instead of the value (divide by the duration for a time derivative).

    Returns
    -------
    (K, D) array
    """
    s = np.asarray(s, dtype=float)[:, None]
    s2, s3 = s * s, s * s * s
    if derivative:
        return (6 * s2 - 6 * s) * p0 + (3 * s2 - 4 * s + 1) * m0 + (-6 * s2 + 6 * s) * p1 + (3 * s2 - 2 * s) * m1
    return (2 * s3 - 3 * s2 + 1) * p0 + (s3 - 2 * s2 + s) * m0 + (-2 * s3 + 3 * s2) * p1 + (s3 - s2) * m1
