"""The joint measurement update and the orientation update (compiled).

At each sample every updater of :mod:`fgtrack.ekf.updaters` fills its rows,
the gates drop what fails, and one Kalman update of all kept rows follows:
with ``S = H P H^T + R = C C^T`` (Cholesky) and ``Y = C^-1 H P``,
``dx = Y^T C^-1 r`` and ``P <- P - Y^T Y`` (symmetric by construction). Then
the orientation update (eq. 3-4): nominal state corrected, error state reset.
"""

from __future__ import annotations

import math

import numpy as np

from fgtrack.ekf.linalg import cholesky, forward_substitute, row_pattern, sparse_times, subtract_gram, times_sparse_t
from fgtrack.ekf.layout import P_TB_0, TH_BT_0, TH_GB_0, V_TB_0
from fgtrack.ekf.state import ACC_RELATIVE, F_ACC_MODE, F_HOLD_CAL, F_LOST, F_N_ROWS, F_N_UPDATES, MAG_UNUSED
from fgtrack.ekf.updaters import (fill_accelerometers, fill_magnetometers, fill_zero_velocity, gate_magnetometers,
                                  gate_relative)
from fgtrack.models.jit import njit, rotate_right

#: Every this many updates P is made exactly symmetric again (the time update's rounding drifts it slowly).
SYMMETRIZE_EVERY = 8


@njit
def hold_if_lost(s):
    """Without a fix nothing measures the position: hold it (the paper's zero start), velocity zero."""
    if s.flags[F_LOST] != 0:
        s.x[P_TB_0:P_TB_0 + 3] = s.p_hold
        s.x[V_TB_0:V_TB_0 + 3] = 0.0


@njit
def _fill_rows(model, data, s, k, use_mag):
    """Every updater's rows at the current state; returns their number."""
    m = 0
    if use_mag:
        m = fill_magnetometers(model, data, s, k, m)
    else:
        s.status[:] = MAG_UNUSED
        s.nis[:] = np.nan
    m = fill_accelerometers(model, data, s, k, m)
    return fill_zero_velocity(model, data, s, k, m)


@njit
def _innovation_covariance(s, P, m):
    """``HP = H P`` and ``S = H P H^T + R`` of the first m rows, in the work buffers."""
    w = s.work
    row_pattern(s.H, m, w.cols, w.counts)
    sparse_times(s.H, m, w.cols, w.counts, P, w.HP)
    times_sparse_t(w.HP, m, s.H, m, w.cols, w.counts, w.S)
    for i in range(m):
        w.S[i, i] += s.Rv[i]


@njit
def _update(s, r, mk, c0):
    """Kalman update of P in place with the first mk (compacted) rows; consider states from c0 on."""
    n = s.P.shape[0]
    if c0 < n:
        P_con = s.P[c0:, c0:].copy()
    dx = kalman_update(s.P, s.work, r, mk)
    if c0 < n:
        s.P[c0:, c0:] = P_con
        dx[c0:] = 0.0
    return dx


@njit
def measurement_update(model, data, s, k):
    """Joint MAG + ACC + ZUPT update at sample k, then the orientation update.

    Where the first update moves the position by more than
    ``model.iterate_position`` (a loose fix: the dipole's curvature over such
    a step is no longer small against the noise), it is iterated (an
    iterated EKF): the rows are linearised again at the updated state,
    ``dx = K_i (r_i + H_i dx_i)`` with the prior covariance, up to
    ``model.iterations`` times, with the first pass's gating kept.
    """
    hold_if_lost(s)
    lost = s.flags[F_LOST] != 0
    # While lost, a visible magnet would be modelled wrongly: no MAG then.
    use_mag = data.mag_any[k] and not (lost and data.visible[k])
    iterate = model.iterations > 1 and not lost
    if iterate:
        x0, R0, P0 = s.x.copy(), s.R.copy(), s.P.copy()
    m = _fill_rows(model, data, s, k, use_mag)
    s.flags[F_N_ROWS] = m
    if m == 0:
        return
    w = s.work
    _innovation_covariance(s, s.P, m)
    S = w.S
    if iterate:
        s_diag = np.empty(m)
        for i in range(m):
            s_diag[i] = S[i, i]
    keep = np.ones(m, dtype=np.bool_)
    if use_mag:
        gate_magnetometers(model, data, s, k, S, keep)
    if s.flags[F_ACC_MODE] == ACC_RELATIVE:
        gate_relative(model, s, S, keep)
    if iterate:
        inflation = np.empty(m)              # what the gates added to S (a magnetometer's recovery)
        for i in range(m):
            inflation[i] = S[i, i] - s_diag[i]
    mk = _compact(w, s.r, keep, m)
    if mk == 0:
        return
    # Without a fix the readings hold the magnet's field, unmodelled: the maps would take it up.
    hold = model.calibrate and (k < s.flags[F_HOLD_CAL] or (model.hold_cal_lost and s.flags[F_LOST] != 0))
    # Schmidt (consider) update: the consider states keep their value and variance; the other
    # states' gains and their cross-covariances with them are the full filter's.
    # (the geometry, where consider, and the base accelerometer bias: the state's tail)
    c0 = model.cal0 if hold else (model.geo0 if model.geo_consider else model.bab0)
    dx = _update(s, s.r, mk, c0)
    if iterate and _norm3(dx, P_TB_0) > model.iterate_position:
        flags, status, nis = s.flags.copy(), s.status.copy(), s.nis.copy()
        mask = _angle_mask(model.n)
        for _ in range(model.iterations - 1):
            s.x[:] = x0
            s.R[:] = R0
            retract(s.x, s.R, dx, mask)
            if _fill_rows(model, data, s, k, use_mag) != m:
                break                        # another set of rows (e.g. the volume's edge crossed)
            for i in range(m):
                acc = 0.0
                for j in range(model.n):
                    acc += s.H[i, j] * dx[j]
                s.r[i] += acc
            _innovation_covariance(s, P0, m)
            for i in range(m):
                S[i, i] += inflation[i]
            _compact(w, s.r, keep, m)
            s.P[:, :] = P0
            new = _update(s, s.r, mk, c0)
            step = 0.0
            for i in range(3):
                step += (new[P_TB_0 + i] - dx[P_TB_0 + i]) ** 2
            dx = new
            if math.sqrt(step) < 0.1 * model.iterate_position:
                break
        s.x[:] = x0
        s.R[:] = R0
        s.flags[:] = flags
        s.status[:] = status
        s.nis[:] = nis
    s.flags[F_N_UPDATES] += 1
    if s.flags[F_N_UPDATES] % SYMMETRIZE_EVERY == 0:
        symmetrize(s.P)
    inject(model, s, dx)


@njit
def _norm3(v, i0):
    return math.sqrt(v[i0] ** 2 + v[i0 + 1] ** 2 + v[i0 + 2] ** 2)


@njit
def symmetrize(P):
    """``P <- (P + P^T) / 2`` in place."""
    for i in range(P.shape[0]):
        for j in range(i):
            a = 0.5 * (P[i, j] + P[j, i])
            P[i, j] = a
            P[j, i] = a


@njit
def _compact(w, r, keep, m):
    """Move the kept rows of HP, r and S (rows and columns) to the front; returns their number."""
    j = 0
    for i in range(m):
        if not keep[i]:
            continue
        if j != i:
            w.HP[j] = w.HP[i]
            r[j] = r[i]
            for q in range(m):
                w.S[j, q] = w.S[i, q]
        j += 1
    if j < m:
        jj = 0
        for i in range(m):
            if keep[i]:
                for q in range(j):
                    w.S[q, jj] = w.S[q, i]
                jj += 1
    return j


@njit
def kalman_update(P, w, r, m):
    """``P <- P - HP^T S^-1 HP`` in place for the first m rows of the work buffers; returns
    ``dx = HP^T S^-1 r``.

    Through the Cholesky factor (``Y = C^-1 HP``); if S is not numerically
    positive definite, through an LU solve.
    """
    if not cholesky(w.S, m, w.C):
        S, HP = w.S[:m, :m].copy(), w.HP[:m].copy()
        X = np.linalg.solve(S, HP)
        P[:, :] -= np.dot(HP.T, X)
        return np.dot(X.T, r[:m].copy())
    forward_substitute(w.C, m, w.HP, r, w.Y, w.z)
    subtract_gram(P, w.Y, m)
    n = P.shape[0]
    dx = np.zeros(n)
    for q in range(m):
        zq = w.z[q]
        yq = w.Y[q]
        for j in range(n):
            dx[j] += zq * yq[j]
    return dx


@njit
def retract(x, R, dx, angle_mask):
    """Nominal state corrected by the error ``dx``: vectors added, rotations ``R Exp(dθ)`` on the right."""
    for i in range(x.shape[0]):
        if angle_mask[i]:
            continue
        x[i] += dx[i]
    rotate_right(R[0], dx[TH_BT_0], dx[TH_BT_0 + 1], dx[TH_BT_0 + 2], R[0])
    rotate_right(R[1], dx[TH_GB_0], dx[TH_GB_0 + 1], dx[TH_GB_0 + 2], R[1])


@njit
def _angle_mask(n):
    mask = np.zeros(n, dtype=np.bool_)
    mask[TH_BT_0:TH_BT_0 + 3] = True
    mask[TH_GB_0:TH_GB_0 + 3] = True
    return mask


@njit
def inject(model, s, dx):
    """Orientation update (eq. 3-4): correct the nominal state, reset the error state.

    The reset ``dθ <- dθ - dθ̂`` seen from the corrected rotation has the
    Jacobian ``I - [dθ̂]x / 2`` (first order), applied to P's angle rows
    and columns when the correction exceeds 1 mrad (below, it changes P by
    less than its rounding over a few samples).
    """
    retract(s.x, s.R, dx, _angle_mask(model.n))
    hold_if_lost(s)
    P = s.P
    for i0 in (TH_BT_0, TH_GB_0):
        d0, d1, d2 = dx[i0], dx[i0 + 1], dx[i0 + 2]
        if d0 * d0 + d1 * d1 + d2 * d2 <= 1e-6:
            continue
        G = np.eye(3)
        G[0, 1], G[0, 2], G[1, 2] = 0.5 * d2, -0.5 * d1, 0.5 * d0
        G[1, 0], G[2, 0], G[2, 1] = -0.5 * d2, 0.5 * d1, -0.5 * d0
        rows = np.dot(G, np.ascontiguousarray(P[i0:i0 + 3, :]))
        P[i0:i0 + 3, :] = rows
        cols = np.dot(np.ascontiguousarray(P[:, i0:i0 + 3]), G.T)
        P[:, i0:i0 + 3] = cols
