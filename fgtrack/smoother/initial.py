"""The smoother's initial guess: per-sample relative state from a causal estimate, lifted to global states.

The EKF (or any :class:`fgtrack.types.Estimate`) gives p_tb, v_tb, q_bt, q_gb
and the earth field; the smoother's variables are two global navigation states.
The trunk's global position and velocity are unobserved by the EKF: they start
at zero (a seated trunk) and the first LM step, which is nearly linear in
them, moves them onto the trunk's IMU.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from fgtrack.rotations import quat_to_rot
from fgtrack.types import Extra


@dataclass
class InitialGuess:
    """Per-sample initial values, N samples.

    Attributes
    ----------
    R_gb, R_bt : (N, 3, 3) arrays
    p_tb, v_tb : (N, 3) arrays, m and m/s (frame b)
    p_b, v_b : (N, 3) arrays, m and m/s (frame g): the trunk's global position and velocity
    bias_base, bias_target : (N, 6) arrays
        IMU biases ``[acc (m/s^2); gyr (rad/s)]``.
    earth_field : (N, 3) array, unit of /mag
    """

    R_gb: np.ndarray
    R_bt: np.ndarray
    p_tb: np.ndarray
    v_tb: np.ndarray
    p_b: np.ndarray
    v_b: np.ndarray
    bias_base: np.ndarray
    bias_target: np.ndarray
    earth_field: np.ndarray

    def slice(self, k0: int, k1: int) -> "InitialGuess":
        """Samples ``k0:k1``."""
        return InitialGuess(*(getattr(self, f)[k0:k1] for f in self.__dataclass_fields__))


def _extra_bias(extra: dict, name: str, n: int) -> np.ndarray:
    """An estimate's bias ``extra[name]`` as (n, 3) (zeros where it has none or it is unusable)."""
    if name in extra:
        b = np.asarray(extra[name], dtype=float)
        b = np.broadcast_to(b, (n, 3)) if b.ndim == 1 else b
        if b.shape == (n, 3) and np.all(np.isfinite(b)):
            return np.array(b)
    return np.zeros((n, 3))


def enforce_heading_gauge(B: np.ndarray) -> np.ndarray:
    """Earth field with its y component zeroed and the norm of the horizontal part kept, (..., 3)."""
    B = np.array(B, dtype=float)
    B[..., 0] = np.hypot(B[..., 0], B[..., 1])
    B[..., 1] = 0.0
    return B


def from_estimate(estimate, n: int) -> InitialGuess:
    """Initial guess from a causal estimate with one row per sample.

    Parameters
    ----------
    estimate : fgtrack.types.Estimate
    n : int
        Number of samples of the recording.
    """
    B = np.asarray(estimate.earth_field, dtype=float)
    B = np.broadcast_to(B, (n, 3)) if B.ndim == 1 else B
    extra = estimate.extra or {}
    bias_base = np.hstack([_extra_bias(extra, Extra.BIAS_BASE_ACC, n), _extra_bias(extra, Extra.BIAS_BASE_GYR, n)])
    bias_target = np.hstack([_extra_bias(extra, Extra.BIAS_TARGET_ACC, n),
                             _extra_bias(extra, Extra.BIAS_TARGET_GYR, n)])
    p_tb, v_tb = np.array(estimate.p_tb, dtype=float), np.array(estimate.v_tb, dtype=float)
    lost = np.asarray(extra.get(Extra.LOST, np.zeros(n)), dtype=bool).reshape(-1)
    if lost.shape == (n,) and lost.any() and not lost.all():
        # No position fix yet (e.g. the magnet out of reach at the start): hold the nearest fix, at rest.
        found = np.flatnonzero(~lost)
        nearest = found[np.clip(np.searchsorted(found, np.arange(n)), 0, found.size - 1)]
        p_tb[lost], v_tb[lost] = p_tb[nearest[lost]], 0.0
    return InitialGuess(
        R_gb=quat_to_rot(estimate.q_gb), R_bt=quat_to_rot(estimate.q_bt),
        p_tb=p_tb, v_tb=v_tb,
        p_b=np.zeros((n, 3)), v_b=np.zeros((n, 3)),
        bias_base=bias_base, bias_target=bias_target, earth_field=enforce_heading_gauge(B),
    )
