"""Zero-velocity update and the measurement-volume bound (paper eq. 18).

Vectorised over leading dimensions, no input checking; :func:`inside_kernel`
is the compiled single-sample test of the volume bound (:mod:`fgtrack.models.jit`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from fgtrack.models.jit import njit

#: Identity Jacobian, shared and read-only (np.eye per call costs more than the model).
_EYE3 = np.eye(3)
_EYE3.flags.writeable = False


def zero_velocity_model(v_tb, jacobians: bool = False):
    """Zero-velocity pseudo-measurement ``h = v_tb`` (measured value 0).

    Parameters
    ----------
    v_tb : (..., 3) array, m/s
    jacobians : bool

    Returns
    -------
    h : (..., 3) array, m/s
    H_v : (3, 3) array
        Identity, w.r.t. v_tb.
    """
    h = np.asarray(v_tb, dtype=float)
    return (h, _EYE3) if jacobians else h


@dataclass
class MeasurementVolume:
    """Axis-aligned box in frame b that the hand cannot leave (the paper's cubic volume).

    Attributes
    ----------
    center : (3,) array, m
    half_size : (3,) array, m
    """

    center: np.ndarray
    half_size: np.ndarray

    def __post_init__(self):
        self.center = np.asarray(self.center, dtype=float).reshape(3)
        self.half_size = np.broadcast_to(np.asarray(self.half_size, dtype=float), (3,)).copy()

    @classmethod
    def around(cls, mag_position: np.ndarray, reach: float = 0.8) -> "MeasurementVolume":
        """A box centred on the magnetometer array, ``reach`` [m] to every side.

        An arm reaches about 0.7 m from the shoulder, so the default is generous.
        """
        c = np.mean(np.asarray(mag_position, dtype=float).reshape(-1, 3), axis=0)
        return cls(center=c, half_size=np.full(3, reach))

    def contains(self, p_tb) -> np.ndarray:
        """True where ``p_tb`` (..., 3) [m] is inside the box, shape (...)."""
        return np.all(np.abs(np.asarray(p_tb) - self.center) <= self.half_size, axis=-1)

    def excess(self, p_tb, jacobians: bool = False):
        """Soft bound: per-axis distance outside the box (zero inside).

        Parameters
        ----------
        p_tb : (..., 3) array, m
        jacobians : bool

        Returns
        -------
        e : (..., 3) array, m
            ``max(0, |p - c| - half_size) * sign(p - c)`` per axis.
        H : (..., 3, 3) array
            Diagonal, w.r.t. p_tb (when ``jacobians``).
        """
        d = np.asarray(p_tb, dtype=float) - self.center
        over = np.abs(d) - self.half_size
        outside = over > 0
        e = np.where(outside, over * np.sign(d), 0.0)
        if not jacobians:
            return e
        H = np.zeros(e.shape + (3,))
        idx = np.arange(3)
        H[..., idx, idx] = outside.astype(float)
        return e, H


@njit
def inside_kernel(p_tb, center, half_size):
    """:meth:`MeasurementVolume.contains` for one (3,) position, compiled (False for NaN)."""
    for i in range(3):
        if not abs(p_tb[i] - center[i]) <= half_size[i]:
            return False
    return True
