"""Rotation errors of estimated magnetometer orientations, per axis (board alignment tests)."""

from __future__ import annotations

import numpy as np

from fgtrack.rotations import log_so3, quat_to_rot


def axis_errors(q_est, q_true) -> np.ndarray:
    """Rotation errors (L, 3) of q_bl about each axis of frame b, rad: log(R_bl,est R_bl,true^T)."""
    return np.array([log_so3(quat_to_rot(e) @ quat_to_rot(t).T) for e, t in zip(q_est, q_true)])
