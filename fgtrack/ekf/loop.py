"""The compiled run loop: samples from k on, until one needs Python.

Per sample: time update, joint measurement update, the row of every output.
The loop returns the index of the first sample whose update needs the Python
side (:meth:`fgtrack.ekf.filter.ErrorStateEkf.update`): the first sample
after a long IMU gap (the pose is re-determined), an attempt to (re)locate the
magnet, or a bank of hypotheses running (:mod:`fgtrack.acquisition`). That
sample's time update has been done.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from fgtrack.ekf.correction import measurement_update
from fgtrack.ekf.propagator import propagate
from fgtrack.ekf.state import (F_ACC_MODE, F_BANK, F_LAST_ATTEMPT, F_LOST, F_N_REJECTING, F_PENDING_B, F_PENDING_T,
                               F_ZUPT)
from fgtrack.models.jit import njit


class Outputs(NamedTuple):
    """The per-sample outputs, preallocated (N, ...)."""

    x: np.ndarray             # (N, len(cols)) the state entries in ``cols``
    cols: np.ndarray          # (c,) int64
    R: np.ndarray             # (N, 2, 3, 3)
    P: np.ndarray             # (N, n + 9): P's diagonal, then its p_tb block row-major
    status: np.ndarray        # (N, L) int8
    nis: np.ndarray           # (N, L)
    disturbed: np.ndarray     # (N, L) int8
    acc_mode: np.ndarray      # (N,) int8
    zupt: np.ndarray          # (N,) int8
    lost: np.ndarray          # (N,) int8


@njit
def record(model, s, out, k):
    """Write sample k's row of every output."""
    n = model.n
    for i in range(out.cols.shape[0]):
        out.x[k, i] = s.x[out.cols[i]]
    out.R[k] = s.R
    for i in range(n):
        out.P[k, i] = s.P[i, i]
    for i in range(3):
        for j in range(3):
            out.P[k, n + 3 * i + j] = s.P[i, j]
    for l in range(model.n_mag):
        out.status[k, l] = s.status[l]
        out.nis[k, l] = s.nis[l]
        out.disturbed[k, l] = 1 if s.disturbed[l] else 0
    out.acc_mode[k] = s.flags[F_ACC_MODE]
    out.zupt[k] = s.flags[F_ZUPT]
    out.lost[k] = s.flags[F_LOST]


@njit
def calibration_departed(model, s):
    """Whether a calibration state is more than ``model.cal_limit`` prior sigmas from its prior value
    (``GateOptions.calibration_limit``)."""
    if not model.calibrate:
        return False
    c0 = model.cal0
    for i in range(model.cal_prior.shape[0]):
        sig = model.cal_sigma[i]
        if sig > 0.0 and abs(s.x[c0 + i] - model.cal_prior[i]) > model.cal_limit * sig:
            return True
    return False


@njit
def needs_python(model, data, s, k):
    """Whether sample k's update has an event only the Python side handles (module docstring)."""
    f = s.flags
    if f[F_LOST] == 0 and calibration_departed(model, s):
        return True
    if f[F_BANK] != 0 or f[F_PENDING_B] != 0 or f[F_PENDING_T] != 0 or data.gap_end_b[k] or data.gap_end_t[k]:
        return True
    return (data.visible[k] and (f[F_LOST] != 0 or 2 * f[F_N_REJECTING] > model.n_mag)
            and k - f[F_LAST_ATTEMPT] >= model.reacquire_interval)


@njit
def run_until_event(model, data, s, out, k0, k_stop):
    """Filter samples k0, k0+1, ..., k_stop - 1 (time update of each but the first of the recording); stop at an event.

    Returns the event's sample (its time update done, its update and outputs
    not), or ``k_stop`` when those samples are done.
    """
    n = min(k_stop, data.step.shape[0])
    for k in range(k0, n):
        if k > 0:
            propagate(model, data, s, k)
        if needs_python(model, data, s, k):
            return k
        measurement_update(model, data, s, k)
        record(model, s, out, k)
    return n
