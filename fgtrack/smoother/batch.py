"""Smoothing one stretch of samples in batch: build, optimise, read the result back."""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import gtsam
import numpy as np

from factors import keys
from factors.calibration import read_params
from factors.magnetometer import earth_field_3d
from factors.relative import predict_state, relative_pose, relative_velocity
from fgtrack.rotations import rot_to_quat
from fgtrack.smoother.covariance import calibration_sigma, p_tb_covariance
from fgtrack.smoother.disturbance import detect_disturbed, whitened_residual
from fgtrack.smoother.initial import InitialGuess
from fgtrack.smoother.lm import levenberg_marquardt
from fgtrack.smoother.options import SmootherOptions
from fgtrack.smoother.problem import Problem, build_problem, fill_missing, saturated_axes


@dataclass
class StretchResult:
    """Per-sample estimates of one stretch (N samples) and how the optimisation went.

    Attributes
    ----------
    p_tb, v_tb : (N, 3) arrays, m and m/s, frame b
    q_bt, q_gb : (N, 4) arrays
    earth_field : (N, 3) array, unit of /mag
    bias_base, bias_target : (N, 6) arrays, [acc; gyr]
    cov_p_tb : (N, 3, 3) array or None, m^2
    mag_disturbed : (N, L) bool array or None
        Magnetometer readings detected as locally disturbed and left out.
    params : MagneticParams
        Calibrated magnetic parameters.
    info : dict
        Iterations, costs, timings, factor counts.
    calibration_sigma : dict or None
        Posterior 1-sigma of the calibration variables
        (:func:`fgtrack.smoother.covariance.calibration_sigma`), when asked for.
    """

    p_tb: np.ndarray
    v_tb: np.ndarray
    q_bt: np.ndarray
    q_gb: np.ndarray
    earth_field: np.ndarray
    bias_base: np.ndarray
    bias_target: np.ndarray
    params: object
    cov_p_tb: np.ndarray | None = None
    info: dict = field(default_factory=dict)
    mag_disturbed: np.ndarray | None = None
    calibration_sigma: dict | None = None


def sample_states(values: gtsam.Values, problem: Problem, k: int):
    """Trunk and hand Pose3 and velocities of sample ``k``: its own variables, or predicted from its keyframe."""
    kf = problem.keyframes
    pred = None if kf is None else kf.prediction(k)
    if pred is None:
        return (values.atPose3(keys.trunk_pose(k)), values.atPose3(keys.hand_pose(k)),
                values.atVector(keys.trunk_vel(k)), values.atVector(keys.hand_vel(k)))
    out = []
    i = pred.keyframe
    for kp, kv, (dR, dp, dv) in ((keys.trunk_pose, keys.trunk_vel, pred.trunk), (keys.hand_pose, keys.hand_vel,
                                                                                 pred.hand)):
        pose = values.atPose3(kp(i))
        R, p, v = predict_state(pose.rotation().matrix(), pose.translation(), values.atVector(kv(i)), pred.dt,
                                dR, dp, dv, pred.gravity)
        out.append((gtsam.Pose3(gtsam.Rot3(R), p), v))
    (trunk, v_b), (hand, v_t) = out
    return trunk, hand, v_b, v_t


def read_states(values: gtsam.Values, problem: Problem, rec, n: int, start: int = 0) -> dict:
    """Relative state of samples ``start:n`` from the global one at ``values`` (samples between keyframes predicted)."""
    gyr_b = fill_missing(rec.time, rec.base_gyr)
    m = n - start
    out = {name: np.empty((m, d)) for name, d in
           (("p_tb", 3), ("v_tb", 3), ("q_bt", 4), ("q_gb", 4), ("bias_base", 6), ("bias_target", 6))}
    R_bt = np.empty((m, 3, 3))
    R_gb = np.empty((m, 3, 3))
    for i, k in enumerate(range(start, n)):
        trunk, hand, v_b, v_t = sample_states(values, problem, k)
        j = int(problem.bias_block[k])
        bb, bt = values.atConstantBias(keys.trunk_bias(j)), values.atConstantBias(keys.hand_bias(j))
        rel = relative_pose(trunk, hand)
        out["p_tb"][i] = rel.p_tb
        R_bt[i], R_gb[i] = rel.R_bt, rel.R_gb
        out["v_tb"][i] = relative_velocity(trunk, hand, v_b, v_t, gyr_b[k] - bb.gyroscope())
        out["bias_base"][i] = bb.vector()
        out["bias_target"][i] = bt.vector()
    out["q_bt"], out["q_gb"] = rot_to_quat(R_bt), rot_to_quat(R_gb)
    knot = problem.knot[start:n]
    fields = {j: values.atVector(keys.earth_field(int(j))) for j in np.unique(knot)}
    out["earth_field"] = earth_field_3d(np.stack([fields[j] for j in knot]))
    return out


@dataclass
class Solved:
    """A stretch's problem solved: the problem, the LM outcome, readings left out, timings.

    Attributes
    ----------
    problem : Problem
        The problem of the calibrated stage (the one ``lm`` solved).
    lm : LMResult
        Iterations and QR steps of both stages.
    disturbed : (N, L) bool array
    build_seconds, lm_seconds : float
    """

    problem: Problem
    lm: object
    disturbed: np.ndarray
    build_seconds: float
    lm_seconds: float


def solve_stretch(rec, guess: InitialGuess, options: SmootherOptions, problem: Problem | None = None,
                  start: gtsam.Values | None = None, lm_options: dict | None = None) -> Solved:
    """Build the problem of ``rec`` (unless given) and solve it by Levenberg-Marquardt.

    Parameters
    ----------
    rec, guess, options
        As :func:`smooth_stretch`.
    problem : Problem, optional
        Built already (e.g. a fixed-lag window with its carried prior); solved
        in the stages it has.
    start : gtsam.Values, optional
        Initial values replacing the problem's for the keys it holds.
    lm_options : dict, optional
        Further keyword arguments of :func:`fgtrack.smoother.lm.levenberg_marquardt`
        (its stopping rules, e.g. for a fixed-lag window).
    """
    t0 = time.perf_counter()
    if problem is None:
        problem = build_problem(rec, guess, options)
    t_build = time.perf_counter() - t0
    run = lambda p, values, its, tol: levenberg_marquardt(p.rest, values, its, options.lambda_initial, tol,
                                                          options.verbose, p.batches, p.ordering,
                                                          options.on_iteration, **(lm_options or {}))
    values, iterations, qr_steps = problem.values, 0, 0
    if start is not None:
        values = gtsam.Values(values)
        values.update(start)
    disturbed = np.zeros((rec.n, rec.setup.n_mag), dtype=bool)
    if problem.stage1 is not None:
        # Only into the right basin: the calibrated stage refines anyway.
        first = run(problem.stage1, problem.stage1.values, options.stage1_iterations, options.stage1_tolerance)
        iterations, qr_steps = first.iterations, first.qr_steps
        if options.detect_disturbance:
            # Uncalibrated, a local disturbance stays in its magnetometer's residual: leave those readings out.
            b1 = problem.stage1.batches[0]
            res = b1.residuals(first.values, rec.n)
            res[saturated_axes(rec.mag, rec.setup.mag_range)] = np.nan  # left out of the factors
            r = whitened_residual(res, b1.sigma)
            disturbed = detect_disturbed(r, rec.dt, options.disturbance_window, options.disturbance_ratio,
                                         options.disturbance_floor)
            if disturbed.any():
                problem = build_problem(rec, guess, options, exclude=disturbed)
        values = gtsam.Values(problem.values)
        values.update(first.values)  # the states; calibration variables stay at the setup
    lm = run(problem, values, options.max_iterations, options.relative_tolerance)
    lm.iterations += iterations
    lm.qr_steps += qr_steps
    return Solved(problem, lm, disturbed, t_build, time.perf_counter() - t0 - t_build)


def smooth_stretch(rec, guess: InitialGuess, options: SmootherOptions) -> StretchResult:
    """Batch Levenberg-Marquardt over all samples of ``rec`` (a recording or a window of one).

    Parameters
    ----------
    rec : fgtrack.types.Recording
        With the selected magnetometers only.
    guess : InitialGuess
        One row per sample of ``rec``.
    options : SmootherOptions

    Returns
    -------
    StretchResult
    """
    solved = solve_stretch(rec, guess, options)
    problem, lm, disturbed = solved.problem, solved.lm, solved.disturbed
    t_build, t_lm = solved.build_seconds, solved.lm_seconds
    states = read_states(lm.values, problem, rec, rec.n)
    cov = None
    if options.covariance:
        # Between keyframes: the preceding keyframe's covariance (a few sample intervals of IMU prediction add little).
        kf = problem.keyframes
        cov = p_tb_covariance(problem.rest, lm.values, rec.n, problem.batches, problem.ordering,
                              samples=kf.index)[np.searchsorted(kf.index, kf.anchor)]
    cal_sigma = calibration_sigma(problem.rest, lm.values, problem.layout, rec.setup.n_mag, problem.batches,
                                  problem.ordering) if options.covariance or options.calibration_covariance else None
    info = dict(iterations=lm.iterations, initial_cost=lm.initial_cost, final_cost=lm.final_cost,
                converged=lm.converged, solver=lm.solver, qr_steps=lm.qr_steps, build_seconds=t_build, lm_seconds=t_lm,
                n_factors=problem.n_factors, n_variables=problem.values.size(),
                mag_disturbed=int(disturbed.sum()), **{f"factors_{k}": v for k, v in problem.counts.items()})
    return StretchResult(params=read_params(lm.values, rec.setup, problem.layout), cov_p_tb=cov, info=info,
                         mag_disturbed=disturbed, calibration_sigma=cal_sigma, **states)
