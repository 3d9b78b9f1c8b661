"""Time update from sample k-1 to k: strapdown of the nominal state, covariance through F (compiled).

The nominal step is :func:`fgtrack.models.kinematics.strapdown_kernel` (both
samples' inputs, bias-corrected). The error dynamics ``A`` hold the relative
acceleration's Jacobians (from the same kernel: w.r.t. p, v, θ_bt, b_gb; w.r.t.
b_at it is ``-R_bt``) and the error-angle dynamics of
:func:`fgtrack.models.kinematics.relative_angular_velocity`:
``dθ_bt' = -[w_t]x dθ_bt - db_gt + R_bt^T db_gb``, ``dθ_gb' = -[w_b]x dθ_gb - db_gb``.
Gyroscope noise enters like the bias errors, accelerometer noise through
R_bt (target) and -I (base). (The noise of the differenced base rates in the
angular-acceleration term is left out: it is anti-correlated from sample to
sample and does not accumulate.) ``Phi = I + A dt + (A dt)^2 / 2`` and
``Q = (G diag(qn) G^T + diag(q_walk)) dt`` act on the 24 kinematic states; the
calibration states are constant, so only their cross-covariances move.
"""

from __future__ import annotations

import math

import numpy as np

from fgtrack.ekf.layout import (BA_T_0, BG_B_0, N_NOISE, N_STATE, NOISE_ACC_B, NOISE_ACC_T, NOISE_GYR_B,
                                NOISE_GYR_T, P_TB_0, TH_BT_0, TH_GB_0, U_AGE_B, U_AGE_T, U_COLS, U_SIGMA, U_TIME,
                                V_TB_0)
from fgtrack.ekf.linalg import row_pattern, sparse_times
from fgtrack.ekf.state import F_HAVE_LIN, F_LIN_GAP
from fgtrack.models.jit import njit
from fgtrack.models.kinematics import strapdown_kernel


@njit
def linearize(s, jac, R_bt, w_t, w_b):
    """Write the changing blocks of A and G from the start Jacobians ``jac`` and the mean rates."""
    A, G = s.A, s.G
    v, th, gb = V_TB_0, TH_GB_0, BG_B_0
    for i in range(3):
        for j in range(3):
            A[v + i, P_TB_0 + j] = jac[0, i, j]
            A[v + i, V_TB_0 + j] = jac[1, i, j]
            A[v + i, TH_BT_0 + j] = jac[2, i, j]
            A[v + i, BA_T_0 + j] = -R_bt[i, j]
            A[v + i, gb + j] = jac[3, i, j]
            A[TH_BT_0 + i, gb + j] = R_bt[j, i]                    # R_bt^T db_gb
            G[v + i, NOISE_ACC_T + j] = R_bt[i, j]
            G[v + i, NOISE_GYR_B + j] = jac[3, i, j]
            G[TH_BT_0 + i, NOISE_GYR_B + j] = R_bt[j, i]
    _minus_skew(A, TH_BT_0, w_t)
    _minus_skew(A, th, w_b)


@njit
def _minus_skew(A, i, w):
    """``A[i:i+3, i:i+3] = -[w]x``."""
    A[i + 0, i + 0], A[i + 0, i + 1], A[i + 0, i + 2] = 0.0, w[2], -w[1]
    A[i + 1, i + 0], A[i + 1, i + 1], A[i + 1, i + 2] = -w[2], 0.0, w[0]
    A[i + 2, i + 0], A[i + 2, i + 1], A[i + 2, i + 2] = w[1], -w[0], 0.0


@njit
def turn_noise(c, qn, R_bt, w_t, w_b, out):
    """Input noise densities with the gyroscopes' scale errors while turning (``out``, (N_NOISE,)).

    :func:`fgtrack.models.noise.turn_noise_density` for the base gyroscope
    (the trunk's global orientation). The hand's term follows the relative
    rate ``w_t - R_bt^T w_b`` rather than ``w_t``: where the hand turns with
    the trunk the magnetometers hardly separate the relative orientation from
    their calibration, and loosening it there cost more than the drift it allows.
    """
    out[:] = qn
    d2 = 0.0
    b2 = 0.0
    for i in range(3):
        d = w_t[i] - (R_bt[0, i] * w_b[0] + R_bt[1, i] * w_b[1] + R_bt[2, i] * w_b[2])
        d2 += d * d
        b2 += w_b[i] * w_b[i]
    for i in range(3):
        out[NOISE_GYR_T + i] += c * d2
        out[NOISE_GYR_B + i] += c * b2


@njit
def gap_noise(qn, sigma, dt, out):
    """Input noise densities over an interval whose IMU inputs are bridged.

    ``sigma`` is the bridge's error (base acc, base gyr, target acc, target
    gyr; :func:`fgtrack.bridging.bridge_error_sigma`). An input wrong by sigma
    over the interval dt adds ``sigma^2 dt^2`` of variance: a density of ``sigma^2 dt``.
    """
    out[:] = qn
    for i in range(3):
        out[NOISE_ACC_B + i] += sigma[0] * sigma[0] * dt
        out[NOISE_GYR_B + i] += sigma[1] * sigma[1] * dt
        out[NOISE_ACC_T + i] += sigma[2] * sigma[2] * dt
        out[NOISE_GYR_T + i] += sigma[3] * sigma[3] * dt


@njit
def transition(s, model, dt, qn):
    """Phi and Q of the interval dt from A, G and the noise densities qn (and Phi's row pattern)."""
    w = s.work
    Ad = s.A * dt
    row_pattern(Ad, N_STATE, w.cols, w.counts)
    Phi = s.Phi
    sparse_times(Ad, N_STATE, w.cols, w.counts, Ad, Phi)          # (A dt)^2
    for i in range(N_STATE):
        for j in range(N_STATE):
            Phi[i, j] = Ad[i, j] + 0.5 * Phi[i, j]
        Phi[i, i] += 1.0
    Q, G = s.Q, s.G
    row_pattern(G, N_STATE, w.cols, w.counts)
    Q[:, :] = 0.0
    for i in range(N_STATE):
        if w.counts[i] == 0:
            continue
        for j in range(i + 1):
            acc = 0.0
            for c in range(w.counts[i]):
                q = w.cols[i, c]
                acc += G[i, q] * qn[q] * G[j, q]
            Q[i, j] = acc * dt
            Q[j, i] = acc * dt
    for i in range(N_STATE):
        Q[i, i] += model.q_walk[i] * dt
    s.dt_lin[0] = dt


@njit
def propagate_covariance(s, model):
    """``P <- Phi P Phi^T + Q`` on the kinematic block, ``Phi P`` on its cross-covariances."""
    c = N_STATE
    P, w = s.P, s.work
    row_pattern(s.Phi, c, w.cols, w.counts)
    sparse_times(s.Phi, c, w.cols, w.counts, P, w.top)                # Phi P[:24], (24, n)
    for i in range(c):                                                # (Phi P[:24, :24])^T = P[:24, :24] Phi^T
        for j in range(c):
            w.kinT[j, i] = w.top[i, j]
    sparse_times(s.Phi, c, w.cols, w.counts, w.kinT, w.kin)           # Phi P Phi^T on the kinematic block
    for i in range(c):
        for j in range(c):
            P[i, j] = w.kin[i, j] + s.Q[i, j]
        for j in range(c, model.n):
            P[i, j] = w.top[i, j]
            P[j, i] = w.top[i, j]


@njit
def propagate(model, data, s, k):
    """Time update from sample k-1 to k (state and covariance).

    F is re-linearised every ``relinearize_every`` samples (it changes little
    in 17 ms). While an IMU's input has been bridged longer than
    ``GapOptions.hold_s`` it is not integrated: the relative pose coasts.
    """
    x, step = s.x, data.step
    u0, u1 = np.empty(U_COLS), np.empty(U_COLS)
    for i in range(U_COLS):
        b = x[model.step_bias[i]]
        u0[i] = step[k - 1, i] - b
        u1[i] = step[k, i] - b
    dt = u1[U_TIME] - u0[U_TIME]
    relin = s.flags[F_HAVE_LIN] == 0 or k % model.relinearize_every == 0
    age_b, age_t = max(u0[U_AGE_B], u1[U_AGE_B]), max(u0[U_AGE_T], u1[U_AGE_T])
    coast_b, coast_t = age_b * dt > model.hold_s, age_t * dt > model.hold_s
    if coast_b and coast_t:
        relin = False
    p1, v1, R_bt1, R_gb1 = np.empty(3), np.empty(3), np.empty((3, 3)), np.empty((3, 3))
    jac, rates = np.empty((4, 3, 3)), np.empty((2, 3))
    R_bt0 = s.R[0].copy()
    strapdown_kernel(x[P_TB_0:P_TB_0 + 3], x[V_TB_0:V_TB_0 + 3], R_bt0, s.R[1], u0, u1, dt, model.full, p1, v1, R_bt1, R_gb1, jac, rates)
    if coast_b or coast_t:
        # Held inputs no longer trusted: coast (see GapOptions.hold_s).
        decay = math.exp(-dt / model.velocity_tau)
        for i in range(3):
            x[P_TB_0 + i] += x[V_TB_0 + i] * dt
            x[V_TB_0 + i] *= decay
        if not coast_b:
            s.R[1, :, :] = R_gb1
    else:
        x[P_TB_0:P_TB_0 + 3] = p1
        x[V_TB_0:V_TB_0 + 3] = v1
        s.R[0, :, :] = R_bt1
        s.R[1, :, :] = R_gb1
    if relin:
        linearize(s, jac, R_bt0, rates[0], rates[1])
        s.flags[F_HAVE_LIN] = 1
        if model.turn_density != 0.0:
            turn_noise(model.turn_density, model.qn, R_bt0, rates[0], rates[1], s.qn_now)
    gap = age_b > 0 or age_t > 0
    qn = s.qn_now
    if gap:
        sigma = np.empty(4)
        for i in range(4):
            sigma[i] = max(u0[U_SIGMA + i], u1[U_SIGMA + i])
        qn = np.empty(N_NOISE)
        gap_noise(s.qn_now, sigma, dt, qn)
    # Phi and Q are reused while neither A, dt nor the noise densities changed.
    if relin or dt != s.dt_lin[0] or gap or s.flags[F_LIN_GAP] != 0:
        transition(s, model, dt, qn)
    s.flags[F_LIN_GAP] = 1 if gap else 0
    propagate_covariance(s, model)
