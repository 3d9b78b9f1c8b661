"""Clock and frame alignment of a magnetometer board that is rigid with the base IMU.

In magnetometer l's frame a field that is constant in the room obeys

    dB_l/dt = -w_l x (B_l - c_l),    w_l = R_lb (w_b - b_g),

with w_b the base gyroscope's rate, b_g its bias and c_l whatever is constant
in frame l (hard iron, a magnet held still relative to the trunk). Any
recording in which the trunk turns therefore fixes, with no other reference,
the board's clock relative to the IMU's (time offset, and drift on long logs:
``t_base = t_board + offset + drift (t_board - t0)``) and each magnetometer's
rotation q_bl.

:func:`align_board` does it in two steps: a search over offsets in which the
equation, with ``R_lb`` and ``[c_l]x R_lb`` as free 3x3 matrices, is linear
(least squares per offset), then a nonlinear least-squares refinement of all
parameters (offset, drift, q_bl, c_l, b_g). A turn about one axis only (a seated
trunk turning about its long axis) leaves each board magnetometer's rotation
about that axis unobservable from this equation; a *reference* magnetometer
whose frame is known and whose samples are on the IMU's clock (the base IMU's
own magnetometer) fixes it: in frame b both see the same earth field,
``R_bl (B_l - c_l) = R_br (B_r - c_r)``, added as a second block of residuals
(each block weighted by its own residual RMS). The clock is then taken from the
rate law alone and held (its uncertainty carried into the other parameters'):
comparing field values, the second block is pulled by any field that changes in
step with the turns, such as a magnet on a hand that moves as the trunk turns.

A room's field is not uniform (steel in floors, desks and walls), so
magnetometers tens of centimetres apart see fields that differ by hundredths of
a uT, turning with the trunk: ``G_b (r_l - r_r)`` in the second block, with G_b
the field's gradient in frame b and r_l the magnetometers' positions. A turn about
one axis cannot tell that term from each magnetometer's rotation about the axis
(a free gradient, five parameters of a symmetric traceless matrix, leaves those
rotations several times looser than the effect it would remove), so the fit
assumes a uniform field and takes the gradient as a *consider* parameter: its
prior 1-sigma (``AlignmentOptions.gradient_sigma``), propagated through the
least squares (the residuals are linear in it; G_b = A^T G A with A = R_b0b
from the gyroscope, and the derivative block's ``R_lb G_b (w x r_l)``), widens
the reported uncertainty by the bias such a gradient would cause (the trunk's
translation through the gradient, alike for all magnetometers, is left out).

Uncertainties are the Gauss-Newton covariance scaled by the residuals' variance
and their correlation time (the derivative filter makes neighbouring residuals
correlated), plus the spread that the clock (where held) and the gradient bring.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import least_squares
from scipy.signal import savgol_filter

from fgtrack.errors import InputError
from fgtrack.rotations import exp_so3, nearest_rotation, quat_to_rot, rot_to_quat, skew


#: The clock's own fit (the rate law alone) searches this many board periods either side of the coarse offset.
COARSE_REFINE_STEPS = 8


@dataclass
class AlignmentOptions:
    """Options of :func:`align_board`.

    Attributes
    ----------
    max_offset : float, s
        Offsets searched: within +- this of ``offset_guess``.
    offset_guess : float, s
    estimate_offset : bool
        False: the board shares the IMU's clock (only q_bl, c_l, b_g are estimated).
    estimate_drift : bool or None
        None: estimate the drift when the log is longer than ``drift_min_duration``.
    drift_min_duration : float, s
        Below this a drift of tens of ppm moves the clock by well under a sample
        and is not separable from the offset.
    derivative_window : float, s
        Savitzky-Golay window of the field's time derivative (quadratic fit):
        wide enough to average the magnetometer noise, short against seated
        trunk motion (below about 3 Hz).
    min_rotation : float, rad
        The trunk must turn at least this much in total.
    gradient_sigma : float, 1/m
        With a reference magnetometer and the magnetometers' positions: the 1-sigma
        of each of the five components of the room field's gradient, relative to
        the field's magnitude (0.01/m: 0.5 uT/m in a 50 uT field, a room's field
        away from steel), whose effect the reported uncertainty includes (see
        :func:`align_board`). 0: the field taken as uniform.
    """

    max_offset: float = 3.0
    offset_guess: float = 0.0
    estimate_offset: bool = True
    estimate_drift: bool | None = None
    drift_min_duration: float = 300.0
    derivative_window: float = 0.15
    min_rotation: float = 1.0
    gradient_sigma: float = 0.01


@dataclass
class BoardAlignment:
    """Result of :func:`align_board`.

    Attributes
    ----------
    offset, offset_sigma : float, s
        ``t_base = t_board + offset + drift (t_board - t0)``.
    drift, drift_sigma : float
        Dimensionless (1e-6 = 1 ppm); 0 and 0 when not estimated.
    t0 : float, s
        Board time the drift is referred to.
    q_bl : (L, 4) array
    q_bl_sigma : (L, 3) array, rad
        1-sigma of the rotation error about each axis of frame b.
    constant_field : (L, 3) array
        c_l, in the unit of the readings.
    gyr_bias : (3,) array, rad/s
    residual_rms : float
        Of dB/dt, unit of the readings per s.
    rotation : float, rad
        Total trunk rotation the estimate rests on.
    extra : dict
        ``clock_covariance``: (offset, drift) covariance where the clock was fitted here.
    """

    offset: float
    offset_sigma: float
    drift: float
    drift_sigma: float
    t0: float
    q_bl: np.ndarray
    q_bl_sigma: np.ndarray
    constant_field: np.ndarray
    gyr_bias: np.ndarray
    residual_rms: float
    rotation: float
    extra: dict = field(default_factory=dict)

    def to_base_time(self, t_board: np.ndarray) -> np.ndarray:
        """Board times on the base IMU's clock."""
        return np.asarray(t_board, dtype=float) + self.offset + self.drift * (np.asarray(t_board) - self.t0)

    def report(self, names: list[str] | None = None) -> list[str]:
        """Human-readable lines (``names``: of the magnetometers, default ``magnetometer 0``, ...)."""
        lines = [f"board clock: offset {1e3 * self.offset:+.2f} ms (1-sigma {1e3 * self.offset_sigma:.2f} ms)"
                 + (f", drift {1e6 * self.drift:+.1f} ppm (1-sigma {1e6 * self.drift_sigma:.1f})"
                    if self.drift_sigma > 0 else ", drift not estimated"),
                 f"  from {np.rad2deg(self.rotation):.0f} deg of trunk rotation, "
                 f"residual {self.residual_rms:.3g} per s"]
        names = names or [f"magnetometer {l}" for l in range(len(self.q_bl))]
        for name, q, s in zip(names, self.q_bl, self.q_bl_sigma):
            lines.append(f"  {name}: q_bl = [{', '.join(f'{v:.6f}' for v in q)}]  "
                         f"(1-sigma {np.rad2deg(np.max(s)):.3f} deg)")
        return lines


def _uniform(t: np.ndarray, x: np.ndarray):
    """``x`` (n, ...) resampled on a uniform grid at the median period; NaN across gaps."""
    ok = np.all(np.isfinite(x.reshape(x.shape[0], -1)), axis=1) & np.isfinite(t)
    t, x = t[ok], x[ok]
    if t.size < 10:
        raise InputError("board alignment: fewer than 10 valid magnetometer samples")
    dt = float(np.median(np.diff(t)))
    grid = t[0] + dt * np.arange(int(np.floor((t[-1] - t[0]) / dt)) + 1)
    j = np.clip(np.searchsorted(t, grid, side="right") - 1, 0, t.size - 2)
    w = ((grid - t[j]) / (t[j + 1] - t[j])).reshape((-1,) + (1,) * (x.ndim - 1))
    y = (1 - w) * x[j] + w * x[j + 1]
    y[(t[j + 1] - t[j]) > 1.5 * dt] = np.nan
    return grid, y, dt


def _interp_rows(t: np.ndarray, x: np.ndarray, tq: np.ndarray) -> np.ndarray:
    """Linear interpolation of rows of ``x`` (n, 3) at ``tq``; NaN outside and across NaN rows."""
    out = np.full((tq.size, x.shape[1]), np.nan)
    inside = (tq >= t[0]) & (tq <= t[-1])
    j = np.clip(np.searchsorted(t, tq[inside], side="right") - 1, 0, t.size - 2)
    w = ((tq[inside] - t[j]) / (t[j + 1] - t[j]))[:, None]
    out[inside] = (1 - w) * x[j] + w * x[j + 1]
    return out


def _linear_cost(B: np.ndarray, dB: np.ndarray, w: np.ndarray) -> tuple[float, np.ndarray]:
    """Residual sum of squares of ``dB = [B]x M w - N w`` (M, N free 3x3) and the M of each magnetometer.

    B, dB : (K, L, 3); w : (K, 3).
    """
    cost, Ms = 0.0, []
    for l in range(B.shape[1]):
        # Row k, component i: sum_jm [B]x_ij M_jm w_m - sum_m N_im w_m.
        S = skew(B[:, l])                                              # (K, 3, 3)
        A_M = np.einsum("kij,km->kijm", S, w).reshape(-1, 9)           # vec(M) row-major (j, m)
        A_N = -np.einsum("im,kn->kimn", np.eye(3), w).reshape(-1, 9)   # vec(N) row-major (i, n)
        A = np.hstack([A_M, A_N])
        y = dB[:, l].reshape(-1)
        # Normal equations: an (18, 18) solve per offset instead of an SVD of A (the search's cost).
        AtA, Aty = A.T @ A, A.T @ y
        try:
            x = np.linalg.solve(AtA, Aty)
        except np.linalg.LinAlgError:
            x = np.linalg.lstsq(A, y, rcond=None)[0]
        cost += float(y @ y - x @ Aty)
        Ms.append(x[:9].reshape(3, 3))
    return cost, np.array(Ms)


def _rms(r: np.ndarray) -> float:
    nz = r[r != 0.0]
    return float(np.sqrt(np.mean(nz**2))) if nz.size else 0.0


def _correlation_factor(series: np.ndarray, max_lag: int) -> float:
    """1 + 2 sum of the positive autocorrelations of residual series (K, C) up to ``max_lag``:
    the factor by which correlated residuals inflate a least-squares variance."""
    x = series - series.mean(axis=0)
    den = np.sum(x * x, axis=0)
    den[den == 0] = np.inf
    rho = [float(np.mean(np.sum(x[:-k] * x[k:], axis=0) / den)) for k in range(1, max_lag + 1)]
    return max(1.0, 1.0 + 2.0 * float(np.sum(np.clip(rho, 0.0, None))))


def _gyro_attitude(t: np.ndarray, w: np.ndarray) -> np.ndarray:
    """R_b0b(t) (K, 3, 3) from rates ``w`` (K, 3) in frame b at times ``t``: trapezoidal rates, exact steps."""
    w = np.where(np.isfinite(w), w, 0.0)
    steps = exp_so3(0.5 * (w[1:] + w[:-1]) * np.diff(t)[:, None])
    A = np.empty((t.size, 3, 3))
    A[0] = np.eye(3)
    for k, S in enumerate(steps):
        A[k + 1] = A[k] @ S
    return A


def _gradient_matrix(g: np.ndarray) -> np.ndarray:
    """The symmetric traceless 3x3 gradient of a source-free field from its five parameters."""
    return np.array([[g[0], g[1], g[2]], [g[1], g[3], g[4]], [g[2], g[4], -g[0] - g[3]]])


def _kabsch(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """R minimising sum |R^T (a_k - mean a) - (b_k - mean b)|^2, i.e. R_lb with a in frame l, b in frame b."""
    H = (a - a.mean(axis=0)).T @ (b - b.mean(axis=0))      # sum a b^T
    return nearest_rotation(H)


def align_board(t_gyr: np.ndarray, gyr: np.ndarray, t_mag: np.ndarray, mag: np.ndarray,
                options: AlignmentOptions | None = None, reference_mag: np.ndarray | None = None,
                reference_q_bl: np.ndarray | None = None, positions: np.ndarray | None = None,
                reference_position: np.ndarray | None = None) -> BoardAlignment:
    """Estimate the board's clock (offset, drift) and each magnetometer's rotation q_bl.

    Parameters
    ----------
    t_gyr : (N,) array, s
        Base IMU sample times (its own clock, the time base).
    gyr : (N, 3) array, rad/s
        Base gyroscope, frame b; NaN rows for lost samples.
    t_mag : (M,) array, s
        Board sample times on the board's clock.
    mag : (M, L, 3) array
        Readings in any one unit (calibrated or not: offsets are estimated as c_l;
        a scale error does not change the rotation).
    options : AlignmentOptions
    reference_mag : (N, 3) array or None
        A reference magnetometer's readings at ``t_gyr`` (same unit as ``mag``).
    reference_q_bl : (4,) array or None
        Its rotation q_br (identity if None).
    positions : (L, 3) array or None, m
        The magnetometers' positions in frame b; with ``reference_mag``, the
        uncertainty includes that of a field gradient (``options.gradient_sigma``).
    reference_position : (3,) array or None, m
        The reference magnetometer's position (origin of b if None).

    Returns
    -------
    BoardAlignment

    Raises
    ------
    InputError
        Too little rotation, or the best offset at the edge of the search range.
    """
    o = options or AlignmentOptions()
    t_gyr, gyr = np.asarray(t_gyr, float), np.asarray(gyr, float)
    ok = np.all(np.isfinite(gyr), axis=1)
    t_gyr, gyr = t_gyr[ok], gyr[ok]
    if reference_mag is not None:
        ref = np.asarray(reference_mag, float)[ok]
        R_br = quat_to_rot(np.asarray([1.0, 0, 0, 0] if reference_q_bl is None else reference_q_bl, float))
        ref_b = ref @ R_br.T
    grid, B, dt = _uniform(np.asarray(t_mag, float), np.asarray(mag, float))
    L = B.shape[1]
    win = max(5, int(round(o.derivative_window / dt)) | 1)
    if reference_mag is not None:
        # Smoothed like the board's readings: linear interpolation of white noise has a variance that
        # varies within a sample period, which would pull the offset towards the samples' midpoints.
        t_ref, ref_u, dt_ref = _uniform(t_gyr, ref_b)
        ref_s = savgol_filter(ref_u, max(5, int(round(o.derivative_window / dt_ref)) | 1), 2, axis=0, mode="nearest")
        t_gyr_ref = t_ref
    else:
        t_gyr_ref = ref_s = None
    Bs = savgol_filter(B, win, 2, axis=0, mode="nearest")
    dB = savgol_filter(B, win, 2, deriv=1, delta=dt, axis=0, mode="nearest")
    valid = np.all(np.isfinite(dB.reshape(dB.shape[0], -1)), axis=1)
    # A NaN in the window spoils the filter's output there: drop samples within half a window of a gap.
    near_gap = np.convolve(~np.all(np.isfinite(B.reshape(B.shape[0], -1)), axis=1), np.ones(win), "same") > 0
    keep = valid & ~near_gap
    keep[: win // 2] = keep[-(win // 2):] = False
    tau, Bs, dB = grid[keep], Bs[keep], dB[keep]
    duration = float(tau[-1] - tau[0]) if tau.size else 0.0
    drift_on = (duration > o.drift_min_duration) if o.estimate_drift is None else bool(o.estimate_drift)
    drift_on = drift_on and o.estimate_offset
    t0 = float(tau[0]) if tau.size else 0.0

    def omega(offset, drift):
        return _interp_rows(t_gyr, gyr, tau + offset + drift * (tau - t0))

    # ---- coarse: linear least squares per candidate offset
    if o.estimate_offset:
        step = dt
        lags = o.offset_guess + step * np.arange(-int(o.max_offset / step), int(o.max_offset / step) + 1)
        costs = np.full(lags.size, np.inf)
        sub = slice(None, None, max(1, int(round(0.02 / dt))))  # 50 Hz is enough to find the peak
        for i, lag in enumerate(lags):
            w = omega(lag, 0.0)[sub]
            good = np.all(np.isfinite(w), axis=1)
            if good.sum() < 0.5 * w.shape[0]:
                continue
            costs[i] = _linear_cost(Bs[sub][good], dB[sub][good], w[good])[0] / good.sum()
        if not np.any(np.isfinite(costs)):
            raise InputError("board alignment: the board's samples and the base IMU's do not overlap "
                             f"within +-{o.max_offset:g} s of {o.offset_guess:g} s")
        j = int(np.argmin(costs))
        if j == 0 or j == lags.size - 1 or not np.isfinite(costs[j - 1]) or not np.isfinite(costs[j + 1]):
            raise InputError(f"board alignment: best clock offset at the edge of the search range "
                             f"(+-{o.max_offset:g} s); widen it")
        cm, c0, cp = costs[j - 1], costs[j], costs[j + 1]
        den = cm - 2 * c0 + cp
        offset0 = float(lags[j] + (0.5 * step * (cm - cp) / den if den > 0 else 0.0))
    else:
        offset0 = o.offset_guess
    w0 = omega(offset0, 0.0)
    good = np.all(np.isfinite(w0), axis=1)
    rotation = float(np.sum(np.linalg.norm(w0[good], axis=1)) * dt)
    if rotation < o.min_rotation:
        raise InputError(f"board alignment: the trunk turned only {np.rad2deg(rotation):.0f} deg in total; "
                         "use a recording in which it turns")
    if reference_mag is None:
        _, M0 = _linear_cost(Bs[good], dB[good], w0[good])
        R0 = np.array([nearest_rotation(M) for M in M0])              # R_lb
    else:
        rb = _interp_rows(t_gyr_ref, ref_s, tau + offset0)
        both = np.all(np.isfinite(rb), axis=1)
        R0 = np.array([_kabsch(Bs[both, l], rb[both]) for l in range(L)])
    clock = None
    if reference_mag is not None and o.estimate_offset:
        # The clock from the rate law alone. The reference block compares field values, which a magnet
        # moving near the board as the trunk turns (a hand reaching while the trunk turns) shifts in step
        # with the turn, pulling the clock towards the hand's timing; the law's derivatives hold up.
        clock = align_board(t_gyr, gyr, t_mag, mag, dataclasses.replace(
            o, offset_guess=offset0, max_offset=COARSE_REFINE_STEPS * dt, gradient_sigma=0.0))
    fit_clock = o.estimate_offset and clock is None
    drift_fit = drift_on and fit_clock
    clock_fixed = [offset0, 0.0] if clock is None else [clock.offset, clock.drift]
    # ---- fine: all parameters, nonlinear least squares
    n_clock = int(fit_clock) + int(drift_fit)
    n_ref = 0 if reference_mag is None else 3
    gradient_on = o.gradient_sigma > 0 and reference_mag is not None and positions is not None
    if gradient_on:
        r_l = np.asarray(positions, float).reshape(L, 3)
        r_lr = r_l - (np.zeros(3) if reference_position is None else np.asarray(reference_position, float))

    def unpack(p):
        offset = p[0] if fit_clock else clock_fixed[0]
        drift = p[1] if drift_fit else clock_fixed[1]
        rest = p[n_clock:]
        phi = rest[: 3 * L].reshape(L, 3)
        c = rest[3 * L: 6 * L].reshape(L, 3)
        bias = rest[6 * L: 6 * L + 3]
        c_ref = rest[6 * L + 3:]
        return offset, drift, phi, c, bias, c_ref

    weights = [1.0, 1.0]

    def blocks(p, G_b=None):
        """The residual blocks; ``G_b`` (K, 3, 3): a gradient of the field in frame b at each sample."""
        offset, drift, phi, c, bias, c_ref = unpack(p)
        t_base = tau + offset + drift * (tau - t0)
        w = _interp_rows(t_gyr, gyr, t_base) - bias
        R = R0 @ exp_so3(phi)                                              # R_lb Exp(phi): perturbation in frame b
        w_l = np.einsum("lij,kj->kli", R, w)
        r = dB / (1.0 + drift) + np.cross(w_l, Bs - c)
        if G_b is not None:  # magnetometer l moving through the gradient as the trunk turns, frame l
            r -= np.einsum("lij,kjm,klm->kli", R, G_b, np.cross(w[:, None, :], r_l[None]))
        r[~np.isfinite(r)] = 0.0                                           # samples outside the IMU's span
        out = [r.reshape(-1)]
        if reference_mag is not None:
            rb = _interp_rows(t_gyr_ref, ref_s, t_base) - c_ref
            a = np.einsum("lji,klj->kli", R, Bs - c) - rb[:, None, :]     # R_bl (B_l - c_l) - (B_r - c_r)
            if G_b is not None:
                a -= np.einsum("kij,lj->kli", G_b, r_lr)
            a[~np.isfinite(a)] = 0.0
            out.append(a.reshape(-1))
        return out

    def residual(p, G_b=None):
        return np.concatenate([w * r for w, r in zip(weights, blocks(p, G_b))])

    # c_l starts at the least-squares mean of B: a constant field in frame l.
    c_init = np.zeros((L, 3))
    field_norm = float(np.nanmedian(np.linalg.norm(Bs, axis=-1)))
    field_scale = max(1e-3, 0.01 * field_norm)
    p0 = np.concatenate([[offset0] if fit_clock else [], [0.0] if drift_fit else [],
                         np.zeros(3 * L), c_init.ravel(), np.zeros(3), np.zeros(n_ref)])
    x_scale = np.concatenate([[1e-3] * int(fit_clock), [1e-5] * int(drift_fit), np.full(3 * L, 1e-3),
                              np.full(3 * L, field_scale), np.full(3, 1e-3), np.full(n_ref, field_scale)])
    sol = least_squares(residual, p0, x_scale=x_scale, method="lm")
    if reference_mag is not None:  # weight each block by its residual RMS, then solve again
        weights[:] = [1.0 / max(_rms(r), 1e-12) for r in blocks(sol.x)]
        sol = least_squares(residual, sol.x, x_scale=x_scale, method="lm")
    offset, drift, phi, c, bias, _ = unpack(sol.x)
    R_lb = R0 @ exp_so3(phi)
    r = sol.fun
    n_res = int(np.count_nonzero(r))
    dof = max(1, n_res - sol.x.size)
    var = float(r @ r) / dof
    # Correlation of neighbouring residuals (the derivative filter, slow model errors) inflates the variance.
    inflation = max(_correlation_factor(b.reshape(-1, 3 * L), 2 * win) for b in blocks(sol.x))
    J = sol.jac
    try:
        JtJ_inv = np.linalg.inv(J.T @ J)
    except np.linalg.LinAlgError:
        JtJ_inv = np.full((sol.x.size, sol.x.size), np.inf)
    cov = JtJ_inv * var * inflation

    def consider(columns, C):
        """Add the spread of parameters held fixed: ``columns`` (rows, m) the residuals' change per unit of
        each, C (m, m) their covariance; the residuals are linear in them over their spread."""
        S = -JtJ_inv @ (J.T @ columns)
        return S @ C @ S.T

    finite = np.all(np.isfinite(JtJ_inv))
    if clock is not None and finite:  # the clock's uncertainty, from its own fit, in the other parameters'
        C = clock.extra["clock_covariance"]
        steps = np.sqrt(np.diag(C))
        cols = []
        for i, h in enumerate(steps):
            saved = list(clock_fixed)
            clock_fixed[i] += h if h > 0 else 1.0
            cols.append((residual(sol.x) - sol.fun) / (h if h > 0 else 1.0))
            clock_fixed[:] = saved
        cov = cov + consider(np.stack(cols, axis=1), C)
    if gradient_on and finite:
        # The gradient as a consider parameter: each of its five components of prior 1-sigma sigma_g.
        sigma_g = o.gradient_sigma * field_norm
        A = _gyro_attitude(tau, _interp_rows(t_gyr, gyr, tau + offset + drift * (tau - t0)) - bias)
        J_g = np.stack([residual(sol.x, np.einsum("kji,jm,kmn->kin", A, _gradient_matrix(e), A)) - sol.fun
                        for e in np.eye(5)], axis=1)                     # per unit of each component
        cov = cov + consider(J_g, sigma_g**2 * np.eye(5))
    sd = np.sqrt(np.abs(np.diag(cov)))
    sd_phi = sd[n_clock: n_clock + 3 * L].reshape(L, 3)
    q_bl = rot_to_quat(np.swapaxes(R_lb, -1, -2))
    b0 = blocks(sol.x)[0]
    return BoardAlignment(
        offset=float(offset), drift=float(drift), t0=t0,
        offset_sigma=clock.offset_sigma if clock is not None else float(sd[0]) if fit_clock else 0.0,
        drift_sigma=clock.drift_sigma if clock is not None else float(sd[1]) if drift_fit else 0.0,
        q_bl=np.where(q_bl[:, :1] < 0, -q_bl, q_bl), q_bl_sigma=sd_phi,
        constant_field=c, gyr_bias=np.asarray(bias, float),
        residual_rms=_rms(b0), rotation=rotation,
        extra={"clock_covariance": cov[:n_clock, :n_clock]} if fit_clock else {},
    )

