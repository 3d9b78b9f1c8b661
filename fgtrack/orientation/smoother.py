"""Offline GTSAM smoother of a body segment's global orientation (trunk-only recordings).

Keyframes every ``keyframe_interval``; between them the gyroscope is
preintegrated sample by sample (:mod:`fgtrack.orientation.preintegration`)
into gtsam's ``AHRSFactor`` (C++). Variables: ``R_gb`` per keyframe, the
gyroscope bias per block of ``BIAS_BLOCK`` seconds (a random walk between
blocks), the velocity in g per keyframe, one accelerometer bias, the earth field ``(B_x, B_z)``, and per
magnetometer its residual calibration map and a hard-iron offset per segment
(segments split where the causal EKF found the board's own field changed:
a magnet attached or removed; after a first solution a segment whose offset
matches an earlier segment's again, the magnet removed or a passing source
taken for a change, is linked back to it as one state). Measurements per keyframe: the accelerometer
averaged over a centred window as gravity while still, the strapdown velocity
(zero while still, bounded in motion: :class:`OrientationOptions`), and each
magnetometer reading of the earth field (robust Huber loss: disturbances the tests let through are
down-weighted), both thin factors over the kernels the EKF calls
(:mod:`factors.orientation`); readings the EKF found disturbed are left out,
and the gyroscope carries the heading through them; after a first solution
the readings whose smoothed residual the earth field cannot explain (its part
that no heading change moves: norm and dip) are left out with their
neighbourhood (``undisturbed_time``) and the problem is solved again. The zero-rate of still
periods enters as a prior on the bias block. Levenberg-Marquardt is driven
from Python (:func:`fgtrack.smoother.lm.levenberg_marquardt`), started from
the EKF's estimate.
"""

from __future__ import annotations

import time as _time

import gtsam
import numpy as np
from scipy.stats import chi2

from factors import orientation as fo
from fgtrack.models.noise import correlated_sigma, magnetometer_sigma
from fgtrack.models.segment import timing_sigma
from fgtrack.orientation.ekf import run_orientation_ekf
from fgtrack.orientation.inputs import prepare, still
from fgtrack.orientation.options import OrientationOptions
from fgtrack.orientation.preintegration import _exp, integrate_all, integrate_window, rotated_means
from fgtrack.rotations import log_so3, quat_to_rot, rot_to_quat
from fgtrack.smoother.lm import levenberg_marquardt
from fgtrack.errors import InputError
from fgtrack.types import Estimate

#: Seconds per gyroscope-bias block.
BIAS_BLOCK = 10.0
#: Huber threshold of the magnetometer factors, in sigmas.
HUBER_K = 1.345


def run_orientation_smoother(rec, options: OrientationOptions | None = None, initial: Estimate | None = None,
                             max_iterations: int = 20, verbose: bool = False) -> Estimate:
    """Smooth the trunk's global orientation offline.

    Parameters
    ----------
    rec : fgtrack.types.Recording
    options : OrientationOptions, optional
    initial : Estimate, optional
        The causal EKF's estimate of the same recording and options (run here if not given).
    max_iterations : int
    verbose : bool

    Returns
    -------
    Estimate
        ``q_gb`` (N, 4), ``cov_q_gb`` (N, 3, 3) [rad^2, marginals of the
        keyframes, held between them], ``earth_field`` (3,); ``extra``:
        ``gyr_bias`` per block, ``acc_bias``, ``mag_offset`` (L, 3) of the last
        segment, ``mag_offset_segments`` (per magnetometer an (S, 3) array of
        each offset segment's), ``mag_map`` (L, 3, 3).

    Raises
    ------
    InputError
        For malformed input or options.
    """
    options = options or OrientationOptions()
    clock = _time.perf_counter()
    inp = prepare(rec, options, options.keyframe_interval)
    if initial is None:
        initial = run_orientation_ekf(rec, options)
    uT_per_unit = float(rec.setup.earth_field_uT) / inp.field_norm
    noise = inp.noise
    kf = inp.keyframes
    K, L = kf.shape[0], inp.n_mag
    t_kf = inp.time[kf]
    interval = float(np.median(np.diff(t_kf))) if K > 1 else 1.0 / inp.rate
    acc_factor = float(correlated_sigma(1.0, K, interval, options.acc_correlation))
    mag_factor = float(correlated_sigma(1.0, K, interval, options.mag_correlation))
    rest_factor = float(correlated_sigma(1.0, K, interval, options.rest_window))

    # Initial values from the EKF.
    ekf_R = quat_to_rot(initial.q_gb[kf])
    ekf_kf_time = initial.extra["keyframe_time"]
    # The EKF's update at or before each keyframe (its states are at its own update instants).
    at_ekf = np.clip(np.searchsorted(ekf_kf_time, t_kf + 1e-9, side="right") - 1, 0, len(ekf_kf_time) - 1)
    ekf_bias = initial.extra["gyr_bias"]
    blocks = np.minimum((t_kf - t_kf[0]) // BIAS_BLOCK, max(0, (t_kf[-1] - t_kf[0]) // BIAS_BLOCK - 1)).astype(int)
    blocks = np.maximum(blocks, 0)
    n_blocks = int(blocks.max()) + 1
    segments = np.cumsum(initial.extra["mag_offset_reset"], axis=0)[at_ekf]      # (K, L)
    off_hist = initial.extra["mag_offset_history"][at_ekf]

    graph = gtsam.NonlinearFactorGraph()
    values = gtsam.Values()
    for j in range(K):
        values.insert(fo.orientation(j), gtsam.Rot3(ekf_R[j]))
    for b in range(n_blocks):
        values.insert(fo.gyr_bias(b), np.asarray(ekf_bias[at_ekf[np.searchsorted(blocks, b, side="right") - 1]], float))
    values.insert(fo.acc_bias(0), np.asarray(initial.extra["acc_bias"][-1], float))
    ekf_v = initial.extra["velocity"][at_ekf]
    for j in range(K):
        values.insert(fo.trunk_vel(j), np.asarray(ekf_v[j], float))
    B = np.asarray(initial.earth_field[-1] if np.ndim(initial.earth_field) == 2 else initial.earth_field, float)
    values.insert(fo.earth_field(0), np.array([B[0], B[2]]))
    for l in range(L):
        values.insert(fo.mag_calibration(l), (initial.extra["mag_map"][l] - np.eye(3)).ravel())
        for s in range(int(segments[-1, l]) + 1):
            members = np.flatnonzero(segments[:, l] == s)
            values.insert(fo.mag_offset(l, s), np.asarray(off_hist[members[-1], l] if members.size else np.zeros(3),
                                                          float))

    # Priors.
    graph.add(gtsam.PriorFactorVector(fo.earth_field(0), np.array([B[0], B[2]]),
                                      gtsam.noiseModel.Isotropic.Sigma(2, options.earth_field_sigma * inp.field_norm)))
    graph.add(gtsam.PriorFactorVector(fo.acc_bias(0), np.zeros(3),
                                      gtsam.noiseModel.Isotropic.Sigma(3, noise.acc_bias_initial)))
    graph.add(gtsam.PriorFactorVector(fo.gyr_bias(0), np.zeros(3),
                                      gtsam.noiseModel.Isotropic.Sigma(3, noise.gyr_bias_initial)))
    for b in range(1, n_blocks):
        graph.add(gtsam.BetweenFactorVector(fo.gyr_bias(b - 1), fo.gyr_bias(b), np.zeros(3),
                                            gtsam.noiseModel.Isotropic.Sigma(3, noise.gyr_bias_walk * np.sqrt(BIAS_BLOCK))))
    for l in range(L):
        graph.add(gtsam.PriorFactorVector(fo.mag_calibration(l), np.zeros(9),
                                          gtsam.noiseModel.Isotropic.Sigma(9, options.mag_map_sigma)))
        for s in range(int(segments[-1, l]) + 1):
            rel = options.hard_iron_sigma if s == 0 else options.hard_iron_change_sigma
            graph.add(gtsam.PriorFactorVector(fo.mag_offset(l, s), np.zeros(3),
                                              gtsam.noiseModel.Isotropic.Sigma(3, rel * inp.field_norm)))

    # Gyroscope chain and strapdown velocity.
    acc_var = noise.acc_noise_density**2 * inp.rate
    gyr_var = noise.gyr_noise_density**2 * inp.rate
    params = gtsam.PreintegratedRotationParams()
    params.setGyroscopeCovariance(np.eye(3) * noise.gyr_noise_density**2)
    last_rate = np.zeros(3)
    finite_gyr = np.all(np.isfinite(inp.gyr), axis=1)
    last_rate[:] = inp.gyr[np.argmax(finite_gyr)]
    for j in range(1, K):
        i0, i1 = int(kf[j - 1]), int(kf[j])
        bias_hat = values.atVector(fo.gyr_bias(int(blocks[j - 1])))
        dR, J_b, C, _, _, _, f_mean = integrate_window(inp.gyr, inp.acc, inp.dt, bias_hat.copy(), i0, i1,
                                                       inp.density_sq, last_rate, inp.timing)
        n_acc = int(np.count_nonzero(np.all(np.isfinite(inp.acc[i0 + 1:i1 + 1]), axis=1)))
        T = float(inp.time[i1] - inp.time[i0])
        if n_acc:
            sigma_v = max(np.sqrt(acc_var / n_acc) * T, 1e-9)
            graph.add(fo.velocity_factor(fo.orientation(j), fo.trunk_vel(j - 1), fo.trunk_vel(j), fo.acc_bias(0),
                                         f_mean, inp.gravity, T, gtsam.noiseModel.Isotropic.Sigma(3, sigma_v)))
        else:
            graph.add(gtsam.BetweenFactorVector(fo.trunk_vel(j - 1), fo.trunk_vel(j), np.zeros(3),
                                                gtsam.noiseModel.Isotropic.Sigma(3, options.velocity_sigma)))
        C = C + np.eye(3) * 1e-12
        pim = gtsam.PreintegratedAhrsMeasurements(params, bias_hat, float(inp.time[i1] - inp.time[i0]),
                                                  gtsam.Rot3(dR), J_b, C)
        graph.add(gtsam.AHRSFactor(fo.orientation(j - 1), fo.orientation(j), fo.gyr_bias(int(blocks[j - 1])), pim))

    # Measurements at keyframes: centred windows.
    half = max(1, int(round(0.5 * options.keyframe_interval * inp.rate)))
    starts = np.maximum(kf - half, 0)
    ends = np.minimum(kf + half + 1, inp.n)
    mean_bias = np.nanmean(ekf_bias, axis=0)
    R_all = integrate_all(inp.gyr, inp.dt, mean_bias, inp.timing)
    acc_mean, acc_count = rotated_means(inp.acc, R_all, kf, starts, ends)
    bias_at = ekf_bias[np.clip(np.searchsorted(ekf_kf_time, inp.time, side="right") - 1, 0, len(ekf_bias) - 1)]
    is_still = still(inp, options, inp.acc, inp.gyr, bias_at, float(noise.gyr_bias_walk**2 * BIAS_BLOCK), False)
    velocity_factor = float(correlated_sigma(1.0, K, interval, options.velocity_correlation))
    disturbed = initial.extra["mag_disturbed"][at_ekf]
    unit_per_uT = 1.0 / uT_per_unit
    mag_ok = np.all(np.isfinite(inp.mag), axis=2)
    rate_at = _held(inp.gyr)
    mag_factors = []
    for j in range(K):
        k = int(kf[j])
        st = bool(is_still[k])
        if st:
            w = inp.gyr[starts[j]:ends[j]]
            w = w[np.all(np.isfinite(w), axis=1)]
            if w.shape[0]:
                sigma = np.sqrt(options.zero_rate_sigma**2 + gyr_var / w.shape[0]) * rest_factor
                graph.add(gtsam.PriorFactorVector(fo.gyr_bias(int(blocks[j])), w.mean(axis=0),
                                                  gtsam.noiseModel.Isotropic.Sigma(3, sigma)))
        # Velocity: zero while still, bounded in motion; gravity while still.
        sigma_v = options.still_velocity_sigma * rest_factor if st else options.velocity_sigma * velocity_factor
        graph.add(gtsam.PriorFactorVector(fo.trunk_vel(j), np.zeros(3), gtsam.noiseModel.Isotropic.Sigma(3, sigma_v)))
        a = acc_mean[j]
        if st and acc_count[j] > 0 and np.all(np.isfinite(a)):
            sigma = np.sqrt(acc_var / acc_count[j] + options.acc_still_sigma**2) * acc_factor
            graph.add(fo.gravity_factor(fo.orientation(j), fo.acc_bias(0), a, inp.gravity,
                                        gtsam.noiseModel.Isotropic.Sigma(3, sigma)))
        for l in range(L):
            i = _nearest_valid(mag_ok[:, l], k, starts[j], ends[j])
            if disturbed[j, l] or i < 0:
                continue
            # the reading nearest the keyframe (k's may be lost): its distance in time adds to the
            # timing uncertainty below
            y, age = inp.mag[i, l], abs(float(inp.time[i] - inp.time[k]))
            Dl = values.atVector(fo.mag_calibration(l)).reshape(3, 3) + np.eye(3)
            h_earth = Dl @ (inp.R_bl[l].T @ (ekf_R[j].T @ B))
            sigma = float(magnetometer_sigma(h_earth, np.zeros(3), noise, unit_per_uT))
            rate_l = inp.R_bl[l].T @ (rate_at[k] - bias_at[k])
            sigma = float(np.hypot(sigma, timing_sigma(rate_l, h_earth, options.mag_timing_sigma + age)))
            model = gtsam.noiseModel.Robust.Create(gtsam.noiseModel.mEstimator.Huber.Create(HUBER_K),
                                                   gtsam.noiseModel.Isotropic.Sigma(3, sigma * mag_factor))
            mag_factors.append((j, l, sigma, fo.earth_field_factor(
                fo.orientation(j), fo.earth_field(0), fo.mag_calibration(l), fo.mag_offset(l, int(segments[j, l])),
                y, inp.R_bl[l], model)))

    if not mag_factors:
        raise InputError("no magnetometer reading near any keyframe (every magnetometer lost or disturbed): "
                         "the heading is unobservable")
    full = gtsam.NonlinearFactorGraph(graph)
    for _, _, _, factor in mag_factors:
        full.add(factor)
    result = levenberg_marquardt(full, values, max_iterations=max_iterations, verbose=verbose)
    # Offline, the disturbances show in the smoothed residuals: leave out the readings whose norm and dip
    # (the part no heading explains) the earth field cannot produce, with their neighbourhood, and solve again.
    keep = _undisturbed(mag_factors, result.values, inp, kf, options)
    returns = _returned_offsets(full, result.values, segments, noise.mag_noise_uT * unit_per_uT, options)
    for factor in returns:
        graph.add(factor)
    passes = 1
    if not all(keep) or returns:
        full = gtsam.NonlinearFactorGraph(graph)
        for ok, (_, _, _, factor) in zip(keep, mag_factors):
            if ok:
                full.add(factor)
        result = levenberg_marquardt(full, result.values, max_iterations=max_iterations, verbose=verbose)
        passes = 2
    graph = full
    v = result.values
    R_kf = np.array([v.atRot3(fo.orientation(j)).matrix() for j in range(K)])
    gb = np.array([v.atVector(fo.gyr_bias(b)) for b in range(n_blocks)])
    q, R_samples = _interpolate(inp, R_kf, gb[np.clip(blocks, 0, n_blocks - 1)])
    cov_kf = _keyframe_covariances(graph, v, K)
    idx = np.clip(np.searchsorted(kf, np.arange(inp.n), side="left"), 0, K - 1)
    b = v.atVector(fo.earth_field(0))
    offsets = [np.array([v.atVector(fo.mag_offset(l, s)) for s in range(int(segments[-1, l]) + 1)]) for l in range(L)]
    elapsed = _time.perf_counter() - clock
    return Estimate(
        time=inp.time.copy(), p_tb=None, v_tb=None, q_bt=None, q_gb=q, method="smoother",
        earth_field=np.array([b[0], 0.0, b[1]]), cov_q_gb=cov_kf[idx],
        extra={"gyr_bias": gb, "acc_bias": v.atVector(fo.acc_bias(0)),
               "mag_offset": np.array([o[-1] for o in offsets]), "mag_offset_segments": offsets,
               "mag_map": np.array([v.atVector(fo.mag_calibration(l)).reshape(3, 3) + np.eye(3) for l in range(L)])},
        attrs={"estimator": "orientation-smoother", "magnetometers": list(inp.mags), "iterations": result.iterations,
               "initial_cost": float(result.initial_cost), "final_cost": float(result.final_cost),
               "converged": bool(result.converged), "keyframes": int(K), "passes": passes, "smoother_seconds": float(elapsed)},
    )


def _interpolate(inp, R_kf, bias_kf):
    """Orientation of every sample: preintegrated from the keyframe before, its mismatch at the next spread linearly."""
    kf = inp.keyframes
    R = np.zeros((inp.n, 3, 3))
    last_rate = np.zeros(3)
    last_rate[:] = inp.gyr[np.argmax(np.all(np.isfinite(inp.gyr), axis=1))]
    R[kf[0]] = R_kf[0]
    for j in range(1, kf.shape[0]):
        i0, i1 = int(kf[j - 1]), int(kf[j])
        dR, _, _, dR_seq, _, _, _ = integrate_window(inp.gyr, inp.acc, inp.dt, np.asarray(bias_kf[j - 1], float),
                                                     i0, i1, inp.density_sq, last_rate, inp.timing)
        mismatch = log_so3((R_kf[j - 1] @ dR).T @ R_kf[j])
        for m in range(1, i1 - i0 + 1):
            E, _ = _exp(mismatch * (m / (i1 - i0)))
            R[i0 + m] = R_kf[j - 1] @ dR_seq[m] @ E
    return rot_to_quat(R), R


def _undisturbed(mag_factors, values, inp, kf, options) -> list:
    """Which magnetometer factors to keep: heading-free residual within the gate, away from failures."""
    gate = chi2.isf(options.disturbance_probability, 2)
    bad = np.zeros((kf.shape[0], inp.n_mag), dtype=bool)
    for j, l, sigma, factor in mag_factors:
        r = factor.unwhitenedError(values)
        R = values.atRot3(fo.orientation(j)).matrix()
        b = values.atVector(fo.earth_field(0))
        D = values.atVector(fo.mag_calibration(l)).reshape(3, 3) + np.eye(3)
        B_g = np.array([b[0], 0.0, b[1]])
        # Direction in which a heading change moves the reading; the rest is norm and dip.
        d = D @ inp.R_bl[l].T @ R.T @ np.cross([0.0, 0.0, 1.0], B_g)
        nd = np.linalg.norm(d)
        r_perp = r - (r @ d) * d / nd**2 if nd > 0 else r
        bad[j, l] = float(r_perp @ r_perp) / sigma**2 > gate
    t = inp.time[kf]
    spread = np.zeros_like(bad)
    for l in range(inp.n_mag):
        times = t[bad[:, l]]
        if times.size:
            i = np.searchsorted(times, t)
            near = np.minimum(np.abs(t - times[np.clip(i - 1, 0, times.size - 1)]),
                              np.abs(t - times[np.clip(i, 0, times.size - 1)]))
            spread[:, l] = near <= options.undisturbed_time
    return [not spread[j, l] for j, l, _, _ in mag_factors]


def _returned_offsets(graph, values, segments, floor, options) -> list:
    """Links of offset segments back to an earlier one whose offset they show again.

    A change of the board's own field starts a segment with a free offset; when
    the field returns to an earlier segment's (the magnet taken off again, or a
    passing source taken for a change), the two are one state, and a free
    offset there would leave the heading to the gyroscope alone. Segment s is
    linked to the earlier segment whose offset it matches best within the gate
    (the difference against its smoothed covariance).

    Parameters
    ----------
    graph : gtsam.NonlinearFactorGraph
        The solved graph.
    values : gtsam.Values
        Its solution.
    segments : (K, L) int array
        Offset segment of each keyframe and magnetometer.
    floor : float, unit of /mag
        Noise floor of a reading: the 1-sigma of a link.
    options : OrientationOptions

    Returns
    -------
    list of gtsam.BetweenFactorVector
    """
    L = segments.shape[1]
    present = [np.unique(segments[:, l]) for l in range(L)]
    if all(p.size < 2 for p in present):
        return []
    marginals = gtsam.Marginals(graph.linearize(values), values)
    gate = chi2.isf(options.disturbance_probability, 3)
    links = []
    for l in range(L):
        for i, s in enumerate(present[l][1:], start=1):
            k_s = fo.mag_offset(l, int(s))
            best, best_stat = None, gate
            for r in present[l][:i]:
                k_r = fo.mag_offset(l, int(r))
                d = values.atVector(k_s) - values.atVector(k_r)
                C = marginals.jointMarginalCovariance(gtsam.KeyVector([k_r, k_s])).fullMatrix()
                S = C[:3, :3] + C[3:, 3:] - C[:3, 3:] - C[3:, :3]
                stat = float(d @ np.linalg.solve(S, d))
                if stat < best_stat:
                    best, best_stat = k_r, stat
            if best is not None:
                links.append(gtsam.BetweenFactorVector(best, k_s, np.zeros(3), gtsam.noiseModel.Isotropic.Sigma(3, floor)))
    return links


def _nearest_valid(ok: np.ndarray, k: int, start: int, end: int) -> int:
    """The sample of ``start:end`` nearest ``k`` where ``ok`` holds (k itself first), or -1."""
    idx = np.flatnonzero(ok[start:end]) + start
    return int(idx[np.argmin(np.abs(idx - k))]) if idx.size else -1


def _held(a):
    """Rows of ``a`` with lost (NaN) rows replaced by the last valid one (zeros before the first)."""
    ok = np.all(np.isfinite(a), axis=1)
    idx = np.maximum.accumulate(np.where(ok, np.arange(a.shape[0]), -1))
    return np.where((idx >= 0)[:, None], a[np.maximum(idx, 0)], 0.0)


def _keyframe_covariances(graph, values, K):
    """Marginal covariance of each keyframe's rotation, from the graph linearised from Python."""
    gfg = graph.linearize(values)
    marginals = gtsam.Marginals(gfg, values)
    return np.array([marginals.marginalCovariance(fo.orientation(j)) for j in range(K)])
