"""The measurement updaters, one per measurement type (compiled).

Each ``fill_*`` writes its rows of the joint update -- ``H`` (m, n), the
innovations ``r`` and variances ``Rv`` -- from row ``m`` on, labels them in
``row_id`` and returns the next free row: magnetometers (every valid axis),
accelerometers (inclination of each unit, or the relative model for the
target), zero velocity (both units still, or the hand outside the measurement
volume). Each ``gate_*`` then drops or reweights its rows given the joint
innovation covariance ``S``. The models are :mod:`fgtrack.models`' kernels.
"""

from __future__ import annotations

import math

import numpy as np

from fgtrack.ekf.layout import B_G_0, BA_T_0, P_TB_0, TH_BT_0, TH_GB_0, U_FB, U_FT, V_TB_0
from fgtrack.ekf.state import (ACC_INCLINATION, ACC_NONE, ACC_RELATIVE, F_ACC_MODE, F_LOST, F_N_REJECTING, F_T_ROW,
                               F_ZUPT, MAG_ACCEPTED, MAG_INFLATED, MAG_REJECTED, MAG_UNUSED)
from fgtrack.models.constraints import inside_kernel
from fgtrack.models.inertial import inclination_kernel, relative_accelerometer_kernel
from fgtrack.models.jit import njit
from fgtrack.models.magnetic import geometry_jacobians, magnetometer_kernel
from fgtrack.models.noise import magnetometer_variance


@njit
def _set_block(H, row, col, B, i):
    """``H[row, col:col+3] = B[i]``."""
    H[row, col] = B[i, 0]
    H[row, col + 1] = B[i, 1]
    H[row, col + 2] = B[i, 2]


@njit
def fill_magnetometers(model, data, s, k, m):
    """MAG rows: every valid axis of every magnetometer (noise from :func:`magnetometer_variance`).

    Without a position fix (``lost``) only the earth field is modelled: the
    magnet's terms are unknown (moment scale 0, no position or relative
    orientation columns), with the noise its unseen field may add.
    """
    L, x = model.n_mag, s.x
    lost = s.flags[F_LOST] != 0
    if model.calibrate:
        A = x[model.cal0:model.cal0 + 9 * L].copy().reshape((L, 3, 3))
        scale = x[model.ms]
    else:
        A = model.calibration0
        scale = model.moment_scale0
    if lost:
        scale = 0.0
    geometry = model.geo0 < model.n
    if geometry:
        g0 = model.geo0
        magnet_position = model.magnet_position + x[g0:g0 + 3]
        mag_position = model.mag_position + x[g0 + 3:g0 + 3 + 3 * L].copy().reshape((L, 3))
    else:
        magnet_position, mag_position = model.magnet_position, model.mag_position
    y, earth, d_s, zl = np.empty((L, 3)), np.empty((L, 3)), np.empty((L, 3)), np.empty((L, 3))
    d_p, d_bt, d_gb, d_B = np.empty((L, 3, 3)), np.empty((L, 3, 3)), np.empty((L, 3, 3)), np.empty((L, 3, 3))
    d_mb, d_pm = np.empty((L, 3, 3)), np.empty((L, 3, 3))
    magnetometer_kernel(x[P_TB_0:P_TB_0 + 3], s.R[0], s.R[1], x[B_G_0:B_G_0 + 3], mag_position, model.mag_rotation, A,
                        model.m_t, magnet_position, model.field_scale, scale,
                        y, earth, d_p, d_bt, d_gb, d_B, d_s, zl, d_mb)
    if geometry:
        geometry_jacobians(d_p, s.R[0], d_pm)
    H = s.H
    for l in range(L):
        e2 = earth[l, 0] ** 2 + earth[l, 1] ** 2 + earth[l, 2] ** 2
        m2 = scale * scale * (d_s[l, 0] ** 2 + d_s[l, 1] ** 2 + d_s[l, 2] ** 2)
        var = magnetometer_variance(e2, m2, data.noise_floor_sq[k], model.earth_relative_sq,
                                    model.magnet_relative_sq)
        if lost:
            var += model.lost_var
        for a in range(3):
            if not data.mag_valid[k, l, a]:
                continue
            H[m, :] = 0.0
            if not lost:
                _set_block(H, m, P_TB_0, d_p[l], a)
                _set_block(H, m, TH_BT_0, d_bt[l], a)
            _set_block(H, m, B_G_0, d_B[l], a)
            _set_block(H, m, TH_GB_0, d_gb[l], a)
            if model.calibrate:
                # d y_la / d A_l[a, j] = (R_bl^T z_l)_j: the only non-zero entries of the calibration block
                for j in range(3):
                    H[m, model.cal0 + 9 * l + 3 * a + j] = zl[l, j]
                H[m, model.ms] = 0.0 if lost else d_s[l, a]
                if geometry and not lost:
                    _set_block(H, m, model.geo0, d_pm[l], a)
                    for j in range(3):  # d y_l / d p^b_l = -d y_l / d p_tb
                        H[m, model.geo0 + 3 + 3 * l + j] = -d_p[l, a, j]
            s.r[m] = data.mag[k, l, a] - y[l, a]
            s.Rv[m] = var
            s.row_id[m] = 3 * l + a
            m += 1
    return m


@njit
def fill_accelerometers(model, data, s, k, m):
    """ACC rows: the base's inclination; the target's inclination or the relative accelerometer model."""
    L, x = model.n_mag, s.x
    H = s.H
    h, H_gb, H_bt = np.empty(3), np.empty((3, 3)), np.empty((3, 3))
    s.flags[F_ACC_MODE] = ACC_NONE
    s.flags[F_T_ROW] = -1
    sig_b = data.sigma_inc_b[k]
    if math.isfinite(sig_b):
        inclination_kernel(s.R[1], model.gravity, s.R[0], x[BA_T_0:BA_T_0 + 3], False, h, H_gb, H_bt)
        for i in range(3):
            H[m, :] = 0.0
            _set_block(H, m, TH_GB_0, H_gb, i)
            if model.bab0 < model.n:
                H[m, model.bab0 + i] = 1.0         # the base's bias enters additively
            s.r[m] = data.step[k, U_FB + i] - h[i]
            s.Rv[m] = sig_b * sig_b
            s.row_id[m] = 3 * L + i
            m += 1
    relative = data.relative[k]
    sig_t = data.sigma_inc_t[k]
    if not (relative or math.isfinite(sig_t)):
        return m
    if relative:
        relative_accelerometer_kernel(s.R[0], data.step[k, U_FB:U_FB + 3], x[BA_T_0:BA_T_0 + 3], h, H_bt)
        var = model.relative_var
        s.flags[F_ACC_MODE] = ACC_RELATIVE
    else:
        inclination_kernel(s.R[1], model.gravity, s.R[0], x[BA_T_0:BA_T_0 + 3], True, h, H_gb, H_bt)
        var = sig_t * sig_t
        s.flags[F_ACC_MODE] = ACC_INCLINATION
    s.flags[F_T_ROW] = m
    for i in range(3):
        H[m, :] = 0.0
        if not relative:
            _set_block(H, m, TH_GB_0, H_gb, i)
        _set_block(H, m, TH_BT_0, H_bt, i)
        H[m, BA_T_0 + i] = 1.0                     # the bias enters additively
        if relative and model.bab0 < model.n:
            for j in range(3):                     # h = R_bt^T (f_b - b_ab) + b_at
                H[m, model.bab0 + j] = -s.R[0][j, i]
        s.r[m] = data.step[k, U_FT + i] - h[i]
        s.Rv[m] = var
        s.row_id[m] = 3 * L + 3 + i
        m += 1
    return m


@njit
def fill_zero_velocity(model, data, s, k, m):
    """ZUPT rows: ``v_tb = 0`` while both units are still or the hand is outside the measurement volume."""
    x = s.x
    flag = data.zupt[k] or not inside_kernel(x[P_TB_0:P_TB_0 + 3], model.volume_center, model.volume_half)
    s.flags[F_ZUPT] = 1 if flag else 0
    if not flag:
        return m
    for i in range(3):
        s.H[m, :] = 0.0
        s.H[m, V_TB_0 + i] = 1.0
        s.r[m] = -x[V_TB_0 + i]
        s.Rv[m] = model.zupt_var
        s.row_id[m] = 3 * model.n_mag + 6 + i
        m += 1
    return m


@njit
def quadratic_form(S, r, i0, n):
    """``r_i^T S_ii^-1 r_i`` of the block of rows ``i0 .. i0+n`` (symmetric positive definite, n <= 3)."""
    Lc = np.zeros((n, n))
    for j in range(n):
        d = S[i0 + j, i0 + j]
        for q in range(j):
            d -= Lc[j, q] * Lc[j, q]
        if not d > 0.0:
            return np.inf
        Lc[j, j] = math.sqrt(d)
        for i in range(j + 1, n):
            e = S[i0 + i, i0 + j]
            for q in range(j):
                e -= Lc[i, q] * Lc[j, q]
            Lc[i, j] = e / Lc[j, j]
    out = 0.0
    z = np.empty(n)
    for i in range(n):
        e = r[i0 + i]
        for q in range(i):
            e -= Lc[i, q] * z[q]
        z[i] = e / Lc[i, i]
        out += z[i] * z[i]
    return out


@njit
def gate_magnetometers(model, data, s, k, S, keep):
    """Chi-square gate per magnetometer on its valid axes (rows 0 .. of S, in order).

    A magnetometer rejected ``mag_recover`` times in a row is used with its
    noise inflated by ``d^2 / threshold`` (S's diagonal updated) -- unless the
    others agree with the state (a local disturbance: it stays rejected, and
    does not count towards the recovery, which is for a wrong state). Sets
    ``keep`` False on the rows dropped and the status, NIS and disturbed flags.
    """
    L = model.n_mag
    complete = data.mag_all[k]
    d2, thr = np.zeros(L), np.empty(L)
    start, nv = np.empty(L, dtype=np.int64), np.zeros(L, dtype=np.int64)
    i0 = 0
    for l in range(L):
        start[l] = i0
        for a in range(3):
            if data.mag_valid[k, l, a]:
                nv[l] += 1
        if nv[l] > 0:
            d2[l] = quadratic_form(S, s.r, i0, nv[l])
        thr[l] = model.dof_threshold[nv[l]]
        i0 += nv[l]
    lost = s.flags[F_LOST] != 0
    if complete and s.flags[F_N_REJECTING] == 0 and np.all(d2 <= thr):
        # The common case: every magnetometer present and consistent.
        s.status[:] = MAG_ACCEPTED
        s.nis[:] = d2
        s.disturbed[:] = False
        return
    ok = d2 <= thr
    present = nv > 0
    passed = ok & present
    n_passed, n_present = np.sum(passed), np.sum(present)
    n_rejecting = 0
    for l in range(L):
        others_ok = n_passed - (1 if passed[l] else 0)
        others = n_present - (1 if present[l] else 0)
        s.disturbed[l] = present[l] and not ok[l] and others_ok >= 2 and 2 * others_ok >= others
        if ok[l] or not present[l] or s.disturbed[l]:
            s.rejections[l] = 0
        else:
            s.rejections[l] += 1
        if s.rejections[l] >= model.mag_recover:
            n_rejecting += 1
    s.flags[F_N_REJECTING] = n_rejecting
    for l in range(L):
        # Without a fix a rejection is the magnet's field, not a wrong state: forcing the
        # earth-field-only model onto it would corrupt the earth field and calibration.
        inflate = (present[l] and not ok[l] and not s.disturbed[l] and s.rejections[l] >= model.mag_recover
                   and not lost)
        if ok[l] and present[l]:
            s.status[l] = MAG_ACCEPTED
        elif inflate:
            s.status[l] = MAG_INFLATED
        elif present[l]:
            s.status[l] = MAG_REJECTED
        else:
            s.status[l] = MAG_UNUSED
        s.nis[l] = d2[l] if present[l] else np.nan
        for i in range(start[l], start[l] + nv[l]):
            if inflate:
                S[i, i] += (d2[l] / thr[l] - 1.0) * s.Rv[i]
            keep[i] = ok[l] or inflate


@njit
def gate_relative(model, s, S, keep):
    """Drop the relative accelerometer rows when their innovation fails the gate.

    Its gates on norms and rates admit samples where the hand still
    accelerates relative to the trunk; those show as outliers here.
    """
    t = s.flags[F_T_ROW]
    if quadratic_form(S, s.r, t, 3) <= model.relative_threshold:
        return
    s.flags[F_ACC_MODE] = ACC_NONE
    keep[t:t + 3] = False
