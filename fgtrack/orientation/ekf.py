"""Causal error-state EKF of a body segment's global orientation (an IMU with rigidly mounted magnetometers).

State: ``R_gb`` (error ``theta``, right perturbation, frame b), gyroscope bias
``b_g``, accelerometer bias ``b_a``, the earth field ``B_g = (B_x, 0, B_z)``,
the velocity ``v_g``
(the heading gauge: frame g's x axis is the horizontal field) and per
magnetometer l its hard-iron offset ``o_l`` and calibration map ``D_l``
(row-major). Between updates the gyroscope is preintegrated sample by sample
(:mod:`fgtrack.orientation.preintegration`, numba); every
``update_interval`` the filter takes

- a zero-rate update of the gyroscope bias while the unit is still (causal GLRT),
- the velocity in g, integrated from the accelerometer
  (:func:`fgtrack.models.segment.velocity_increment`), as zero
  while still and as bounded (``velocity_sigma``) in motion: a wrong
  inclination makes it grow, so the linear acceleration averages out,
- while still, the accelerometer averaged over the interval as gravity
  (:func:`fgtrack.models.inertial.inclination_model`),
- each magnetometer through :func:`fgtrack.models.segment.earth_field_reading`,
  unless its reading fails either disturbance test: the heading-free one (norm
  and dip against the estimated field, with the estimate's uncertainty) or
  the field-change one (the reading against a trusted reading of the last
  ``reference_interval`` rotated by the gyroscope: offset-free, it sees a
  field that changes while the body does not turn). A failure lasting
  ``undisturbed_time`` means the board's own field changed (a magnet attached
  or removed): the offset is learned afresh. Meanwhile the gyroscope carries
  the heading.
"""

from __future__ import annotations

import time as _time

import numpy as np
from scipy.stats import chi2

from fgtrack.models.segment import earth_field_reading, timing_sigma, velocity_increment
from fgtrack.models.inertial import inclination_model
from fgtrack.models.noise import correlated_sigma, magnetometer_sigma
from fgtrack.orientation.inputs import OrientationInputs, initial_orientation, prepare, still
from fgtrack.orientation.options import OrientationOptions
from fgtrack.orientation.preintegration import _exp, integrate_window
from fgtrack.rotations import rot_to_quat
from fgtrack.types import Estimate

_TH, _BG, _BA, _B, _V = slice(0, 3), slice(3, 6), slice(6, 9), slice(9, 11), slice(11, 14)
_EZ = np.array([0.0, 0.0, 1.0])


def _mag_slices(l: int) -> tuple[slice, slice]:
    base = 14 + 12 * l
    return slice(base, base + 3), slice(base + 3, base + 12)


class _Reference:
    """A trusted magnetometer reading, the orientation then, and the gyroscope's rotation variance since."""

    def __init__(self, y, R, time):
        self.y, self.R, self.time, self.rot_var = y.copy(), R.copy(), float(time), 0.0


class _Filter:
    """State and covariance with the update step (Joseph form)."""

    def __init__(self, inp: OrientationInputs, options: OrientationOptions, uT_per_unit: float):
        self.inp, self.options, self.uT_per_unit = inp, options, uT_per_unit
        L = inp.n_mag
        self.dim = 14 + 12 * L
        self.eye = np.eye(self.dim)
        R0, B0 = initial_orientation(inp)
        self.R = R0
        self.x = np.zeros(self.dim)
        self.x[_B] = B0[[0, 2]]
        noise = inp.noise
        P = np.zeros((self.dim, self.dim))
        P[_TH, _TH] = R0.T @ np.diag([options.initial_inclination_sigma**2, options.initial_inclination_sigma**2,
                                      options.initial_heading_sigma**2]) @ R0
        P[_BG, _BG] = np.eye(3) * noise.gyr_bias_initial**2
        P[_BA, _BA] = np.eye(3) * noise.acc_bias_initial**2
        P[_B, _B] = np.eye(2) * (options.earth_field_sigma * inp.field_norm) ** 2
        P[_V, _V] = np.eye(3) * options.velocity_sigma**2
        for l in range(L):
            so, sd = _mag_slices(l)
            self.x[sd] = np.eye(3).ravel()
            P[so, so] = np.eye(3) * (options.hard_iron_sigma * inp.field_norm) ** 2
            P[sd, sd] = np.eye(9) * options.mag_map_sigma**2
        self.P = P

    @property
    def B_g(self) -> np.ndarray:
        return np.array([self.x[9], 0.0, self.x[10]])

    def propagate(self, dR, J_b, cov, T):
        """Covariance through one preintegrated interval of ``T`` seconds (the state was moved by the caller)."""
        P, noise, inp = self.P, self.inp.noise, self.inp
        A = dR.T
        top = A @ P[_TH, :] + J_b @ P[_BG, :]
        P[_TH, :] = top
        P[:, _TH] = P[:, _TH] @ A.T + P[:, _BG] @ J_b.T
        P[_TH, _TH] += cov
        P[_BG, _BG] += np.eye(3) * noise.gyr_bias_walk**2 * T
        P[_BA, _BA] += np.eye(3) * noise.acc_bias_walk**2 * T
        walk = noise.earth_field_walk_uT / self.uT_per_unit
        P[_B, _B] += np.eye(2) * walk**2 * T
        for l in range(inp.n_mag):
            so, _ = _mag_slices(l)
            P[so, so] += np.eye(3) * walk**2 * T

    def update(self, z, H_cols, H_blocks, R_diag):
        """Kalman update with innovation ``z`` and a Jacobian given as column blocks."""
        m = z.shape[0]
        H = np.zeros((m, self.dim))
        for cols, block in zip(H_cols, H_blocks):
            H[:, cols] = block
        PHt = self.P @ H.T
        S = H @ PHt + np.diag(R_diag)
        K = np.linalg.solve(S, PHt.T).T
        dx = K @ z
        IKH = self.eye - K @ H
        self.P = IKH @ self.P @ IKH.T + (K * R_diag) @ K.T
        self.P = 0.5 * (self.P + self.P.T)
        E, _ = _exp(dx[_TH])
        self.R = self.R @ E
        self.x[3:] += dx[3:]

    def propagate_velocity(self, f_mean, T, acc_var_mean):
        """Strapdown velocity over the interval from the mean specific force ``f_mean`` in the frame at its end."""
        dv, G_th, G_ba = velocity_increment(self.R, f_mean, self.x[_BA].copy(), self.inp.gravity, T)
        self.x[_V] += dv
        P = self.P
        P[_V, :] += G_th @ P[_TH, :] + G_ba @ P[_BA, :]
        P[:, _V] += P[:, _TH] @ G_th.T + P[:, _BA] @ G_ba.T
        P[_V, _V] += np.eye(3) * acc_var_mean * T * T

    def reset_offset(self, l: int, var: float):
        """Forget magnetometer l's hard-iron offset: prior variance ``var`` per axis, no correlations."""
        so, _ = _mag_slices(l)
        self.P[so, :] = 0.0
        self.P[:, so] = 0.0
        self.P[so, so] = np.eye(3) * var

    def innovation_covariance(self, H_cols, H_blocks, R_diag):
        m = H_blocks[0].shape[0]
        H = np.zeros((m, self.dim))
        for cols, block in zip(H_cols, H_blocks):
            H[:, cols] = block
        return H @ self.P @ H.T + np.diag(R_diag)


def run_orientation_ekf(rec, options: OrientationOptions | None = None) -> Estimate:
    """Causal EKF of the trunk's global orientation from its IMU and magnetometers.

    Parameters
    ----------
    rec : fgtrack.types.Recording
        A trunk-only recording (or the base unit of a full one).
    options : OrientationOptions, optional

    Returns
    -------
    Estimate
        ``q_gb`` (N, 4), ``cov_q_gb`` (N, 3, 3) [rad^2], ``earth_field`` (N, 3);
        no relative pose. ``extra``: at the update instants ``keyframe_time``,
        ``gyr_bias``, ``acc_bias``, ``mag_disturbed`` and ``mag_offset_reset``
        (K, L; the offset was learned afresh), ``mag_offset_history`` (K, L, 3), ``velocity`` (K, 3) in g; the final
        ``mag_offset`` (L, 3) and ``mag_map`` (L, 3, 3).

    Raises
    ------
    InputError
        For malformed input or options (see :func:`fgtrack.orientation.inputs.prepare`).
    """
    options = options or OrientationOptions()
    start_clock = _time.perf_counter()
    inp = prepare(rec, options)
    f = _Filter(inp, options, float(rec.setup.earth_field_uT) / inp.field_norm)
    n, L, kf = inp.n, inp.n_mag, inp.keyframes
    K = kf.shape[0]
    interval = float(np.median(np.diff(inp.time[kf]))) if K > 1 else 1.0 / inp.rate
    acc_factor = float(correlated_sigma(1.0, K, interval, options.acc_correlation))
    mag_factor = float(correlated_sigma(1.0, K, interval, options.mag_correlation))
    rest_factor = float(correlated_sigma(1.0, K, interval, options.rest_window))
    velocity_factor = float(correlated_sigma(1.0, K, interval, options.velocity_correlation))
    gate = chi2.isf(options.disturbance_probability, 2)
    acc_var = inp.noise.acc_noise_density**2 * inp.rate
    gyr_var = inp.noise.gyr_noise_density**2 * inp.rate
    unit_per_uT = 1.0 / f.uT_per_unit

    q_R = np.zeros((n, 3, 3))
    cov = np.zeros((n, 3, 3))
    field = np.zeros((n, 3))
    kf_bias = np.zeros((K, 3))
    kf_acc_bias = np.zeros((K, 3))
    disturbed = np.zeros((K, L), dtype=bool)
    resets = np.zeros((K, L), dtype=bool)
    kf_offset = np.zeros((K, L, 3))
    kf_velocity = np.zeros((K, 3))
    fail_since = np.full(L, np.inf)
    refs = [None] * L
    gate_change = chi2.isf(options.disturbance_probability, 3)
    still_rate_var = options.zero_rate_sigma**2 + gyr_var
    noise_floor = inp.noise.mag_noise_uT * unit_per_uT
    last_rate = np.zeros(3)
    finite_gyr = np.all(np.isfinite(inp.gyr), axis=1)
    if np.any(finite_gyr):
        last_rate[:] = inp.gyr[np.argmax(finite_gyr)]
    mag_ok = np.all(np.isfinite(inp.mag), axis=2)                         # (N, L)

    def measure(j: int, k: int, acc_mean, n_acc: int, prev: int):
        # Zero-rate update while still.
        lo = max(0, k + 1 - inp.rest_samples)
        bias_var = float(np.trace(f.P[_BG, _BG])) / 3.0
        # The detector only where the rate could be still (it costs more than the rest of an update).
        quick = abs(last_rate - f.x[_BG]).max() < 5.0 * np.sqrt(still_rate_var + bias_var)
        is_still = quick and k + 1 - lo >= 3 and bool(
            still(inp, options, inp.acc[lo:k + 1], inp.gyr[lo:k + 1], f.x[_BG], bias_var, True)[-1])
        if is_still and k > prev:
            w = inp.gyr[prev + 1:k + 1]
            w = w[np.all(np.isfinite(w), axis=1)]
            if w.shape[0]:
                var = (options.zero_rate_sigma**2 + gyr_var / w.shape[0]) * rest_factor**2
                f.update(w.mean(axis=0) - f.x[_BG], [_BG], [np.eye(3)], np.full(3, var))
        # Velocity: zero while still; otherwise bounded (a body segment does not travel far).
        if is_still:
            f.update(-f.x[_V], [_V], [np.eye(3)], np.full(3, (options.still_velocity_sigma * rest_factor) ** 2))
        else:
            f.update(-f.x[_V], [_V], [np.eye(3)], np.full(3, (options.velocity_sigma * velocity_factor) ** 2))
        # Gravity while still.
        if is_still and n_acc > 0 and np.all(np.isfinite(acc_mean)):
            var = (acc_var / n_acc + options.acc_still_sigma**2) * acc_factor**2
            h, H_th, _, H_b = inclination_model(f.R, inp.gravity, bias=f.x[_BA], jacobians=True)
            f.update(acc_mean - h, [_TH, _BA], [H_th, H_b], np.full(3, var))
        # Magnetometers.
        rate_now = last_rate.copy()
        for l in range(L):
            y, age = None, 0.0
            for i in range(k, prev, -1):
                if mag_ok[i, l]:
                    # an earlier reading (k's was lost) is compared with the orientation at k: its
                    # age adds to the timing uncertainty below
                    y, age = inp.mag[i, l], float(inp.time[k] - inp.time[i])
                    break
            if y is None:
                continue
            so, sd = _mag_slices(l)
            D = f.x[sd].reshape(3, 3)
            h, H_th, H_B, H_D = earth_field_reading(f.R, f.B_g, D, f.x[so], inp.R_bl[l])
            z = y - h
            sigma = float(magnetometer_sigma(h - f.x[so], np.zeros(3), inp.noise, unit_per_uT))
            rate_l = inp.R_bl[l].T @ (rate_now - f.x[_BG])
            sigma = float(np.hypot(sigma, timing_sigma(rate_l, h - f.x[so], options.mag_timing_sigma + age)))
            cols = [_TH, _B, so, sd]
            blocks = [H_th, H_B[:, [0, 2]], np.eye(3), H_D]
            S = f.innovation_covariance(cols, blocks, np.full(3, sigma**2))
            # Heading-free part of the innovation: what no heading error explains (norm and dip).
            d = H_th @ (f.R.T @ _EZ)
            U = _orthonormal_complement(d)
            zu = U.T @ z
            stat = float(zu @ np.linalg.solve(U.T @ S @ U, zu))
            # The reading predicted from a recent trusted one, rotated by the gyroscope: the offset
            # is constant in the sensor frame, so a field that changes without a turn is no earth field.
            ref = refs[l]
            if ref is None:
                ref = refs[l] = _Reference(y, f.R, inp.time[k])
            o = f.x[so]
            dR_ref = ref.R.T @ f.R
            M = D @ inp.R_bl[l].T @ dR_ref.T @ inp.R_bl[l] @ np.linalg.inv(D)
            e = y - (o + M @ (ref.y - o))
            A = np.eye(3) - M
            angle = float(np.arccos(np.clip((np.trace(dR_ref) - 1.0) / 2.0, -1.0, 1.0)))
            var_e = (2.0 * noise_floor**2 + (inp.noise.mag_earth_relative * angle) ** 2 * float(h @ h)
                     + float(h @ h) * ref.rot_var)
            S_e = A @ f.P[so, so] @ A.T + np.eye(3) * var_e
            stat_e = float(e @ np.linalg.solve(S_e, e))
            if stat > gate or stat_e > gate_change:
                disturbed[j, l] = True
                if not np.isfinite(fail_since[l]):
                    fail_since[l] = inp.time[k]
                if inp.time[k] - fail_since[l] < options.undisturbed_time:
                    continue
                # A lasting change: the board's own field changed (a magnet attached or removed) or a
                # field source is near. Learn the offset afresh; the gyroscope holds the heading meanwhile.
                f.reset_offset(l, (options.hard_iron_change_sigma * inp.field_norm) ** 2)
                resets[j, l] = True
                fail_since[l] = np.inf
                refs[l] = _Reference(y, f.R, inp.time[k])
            else:
                fail_since[l] = np.inf
                if inp.time[k] - ref.time >= options.reference_interval:
                    refs[l] = _Reference(y, f.R, inp.time[k])
            f.update(z, cols, blocks, np.full(3, (sigma * mag_factor) ** 2))

    def record(k_from: int, k_to: int, R_start, P_th, P_thb, P_b, dR_seq, J_seq, cov_seq):
        m = np.arange(k_to - k_from + 1)
        q_R[k_from + m] = R_start @ dR_seq
        A = np.swapaxes(dR_seq, 1, 2)
        c = A @ P_th @ dR_seq + J_seq @ P_b @ np.swapaxes(J_seq, 1, 2) + cov_seq
        cross = A @ P_thb @ np.swapaxes(J_seq, 1, 2)
        cov[k_from + m] = c + cross + np.swapaxes(cross, 1, 2)
        field[k_from + m] = f.B_g

    measure(0, 0, inp.acc[0] if np.all(np.isfinite(inp.acc[0])) else np.full(3, np.nan), 1, -1)
    q_R[0], cov[0], field[0] = f.R, f.P[_TH, _TH], f.B_g
    kf_bias[0], kf_acc_bias[0] = f.x[_BG], f.x[_BA]
    kf_offset[0] = [f.x[_mag_slices(l)[0]] for l in range(L)]
    for j in range(1, K):
        i0, i1 = int(kf[j - 1]), int(kf[j])
        dR, J_b, C, dR_seq, J_seq, cov_seq, acc_mean = integrate_window(
            inp.gyr, inp.acc, inp.dt, f.x[_BG].copy(), i0, i1, inp.density_sq, last_rate, inp.timing)
        R_start = f.R
        P_th, P_thb, P_b = f.P[_TH, _TH].copy(), f.P[_TH, _BG].copy(), f.P[_BG, _BG].copy()
        record(i0 + 1, i1, R_start, P_th, P_thb, P_b, dR_seq[1:], J_seq[1:], cov_seq[1:])
        f.R = R_start @ dR
        f.propagate(dR, J_b, C, inp.time[i1] - inp.time[i0])
        for ref in refs:
            if ref is not None:
                ref.rot_var += float(np.trace(C)) / 3.0
        n_acc = int(np.count_nonzero(np.all(np.isfinite(inp.acc[i0 + 1:i1 + 1]), axis=1)))
        if n_acc:
            f.propagate_velocity(acc_mean, inp.time[i1] - inp.time[i0], acc_var / n_acc)
        measure(j, i1, acc_mean, n_acc, i0)
        q_R[i1], cov[i1], field[i1] = f.R, f.P[_TH, _TH], f.B_g
        kf_bias[j], kf_acc_bias[j] = f.x[_BG], f.x[_BA]
        kf_offset[j] = [f.x[_mag_slices(l)[0]] for l in range(L)]
        kf_velocity[j] = f.x[_V]

    offsets = np.array([f.x[_mag_slices(l)[0]] for l in range(L)])
    maps = np.array([f.x[_mag_slices(l)[1]].reshape(3, 3) for l in range(L)])
    elapsed = _time.perf_counter() - start_clock
    return Estimate(
        time=inp.time.copy(), p_tb=None, v_tb=None, q_bt=None, q_gb=rot_to_quat(q_R), method="ekf",
        earth_field=field, cov_q_gb=cov,
        extra={"keyframe_time": inp.time[kf], "gyr_bias": kf_bias, "acc_bias": kf_acc_bias,
               "mag_disturbed": disturbed, "mag_offset_reset": resets, "mag_offset_history": kf_offset,
               "velocity": kf_velocity,
               "mag_offset": offsets, "mag_map": maps},
        attrs={"estimator": "orientation-ekf", "magnetometers": list(inp.mags),
               "update_interval": float(interval), "ekf_seconds": float(elapsed),
               "gyr_noise_density": float(inp.noise.gyr_noise_density),
               "acc_noise_density": float(inp.noise.acc_noise_density),
               "mag_noise_uT": float(inp.noise.mag_noise_uT)},
    )


def _orthonormal_complement(d: np.ndarray) -> np.ndarray:
    """(3, 2) orthonormal basis of the plane orthogonal to ``d`` (any basis if d is zero)."""
    nd = float(np.sqrt(d @ d))
    u = d / nd if nd > 1e-12 else np.array([1.0, 0.0, 0.0])
    # e1 = u x a with a the axis least aligned with u; e2 = u x e1.
    e1 = np.array([0.0, u[2], -u[1]]) if abs(u[0]) < 0.9 else np.array([-u[2], 0.0, u[0]])
    e1 /= np.sqrt(e1 @ e1)
    e2 = np.array([u[1] * e1[2] - u[2] * e1[1], u[2] * e1[0] - u[0] * e1[2], u[0] * e1[1] - u[1] * e1[0]])
    return np.column_stack([e1, e2])
