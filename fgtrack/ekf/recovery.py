"""Recovery: re-determining the pose after a long IMU gap, and (re)locating the magnet.

Both work on the filter through its public restart API
(:meth:`fgtrack.ekf.filter.ErrorStateEkf.reset_pose` and friends) with the
pose fits of :mod:`fgtrack.initialization`; with too few magnetometer axes
for one sample, through a bank of hypotheses (:mod:`fgtrack.acquisition`).
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from fgtrack import acquisition
from fgtrack.ekf.state import NEVER
from fgtrack.initialization import (PoseFit, earth_field_b, pose_covariance, solve_pose_fit,
                                   tilt_rotation)

_UP = np.array([0.0, 0.0, 1.0])


def try_reacquire(ekf, k: int) -> None:
    """Locate the magnet by the multi-start fit at sample k and restart the pose from it.

    The orientations and earth field are the filter's; the fit frees the
    position and the hand's heading about the vertical (only the position
    with one magnetometer). Used when the filter has no fix yet, or when a
    big error has the gates rejecting most magnetometers: the fit then
    replaces the state only if it explains the readings better. Attempts are
    ``GateOptions.reacquire_interval`` samples apart.
    """
    o = ekf.options
    if k - ekf.last_attempt < o.gates.reacquire_interval or ekf.bank is not None:
        return
    ekf.last_attempt = k
    inp = ekf.inputs
    y, valid = inp.data.mag[k], inp.data.mag_valid[k]
    B_b = ekf.earth_field_b()
    R_gt = ekf.R_gb @ ekf.R_bt
    n_valid = int(np.count_nonzero(valid))
    # An earth field learned without a fix on the magnet holds the part of a far magnet's field
    # that is the same at every magnetometer: fitted afresh with the pose where the axes allow.
    free_field = o.init.refit_earth_field and not ekf.earth_field_trusted and n_valid >= 8
    fit = PoseFit(y, valid, ekf.R_gb.copy(), R_gt, ekf.params, o.noise, ekf.unit_per_uT, fit_heading=n_valid >= 6,
                  B_b=None if free_field else B_b, orientation_sigma=ekf.tilt_sigma(R_gt.T @ _UP),
                  **inp.saturation(k))
    if n_valid < 6:
        # One sample cannot locate the magnet: over a window, by a bank of copies.
        if ekf.bank is None:
            ekf.bank = acquisition.start_bank(ekf, k, fit)
        return
    res = solve_pose_fit(fit, o.init)
    if res is None or not res.found(o.init):
        return
    if not ekf.lost:
        y_now, _, sig = fit.predict(ekf.p.copy(), 0.0, B_b)
        cost_now = np.sum(((y - y_now) / sig[:, None])[valid] ** 2)
        if cost_now <= 2.0 * res.cost + 10.0:
            return
    if free_field:
        ekf.restart_earth_field(res.B_b)
    ekf.reset_pose(res.p_tb, res.R_bt, pose_covariance(res.cov_pose, o.init), res.pose_per_calibration)
    ekf.lost = False
    ekf.earth_field_trusted = True
    if res.alternatives and o.init.ambiguous_fit_bank and ekf.bank is None:
        # The sample leaves other poses open: the motion that follows decides, the fix runs on meanwhile.
        ekf.bank = acquisition.HypothesisBank(ekf, k, res.alternatives, keep_main=True)


def restart_calibration(ekf, k: int) -> None:
    """Forget a fix that the calibration has absorbed: calibration back to its prior, the pose lost.

    A calibration state far outside its prior (``GateOptions.calibration_limit``
    prior sigmas; the magnet's moment known to a few per cent, the maps to
    their build tolerances) is no calibration: it is a wrong pose that the
    states most free to explain it took up. The maps and the moment scale
    restart at their priors, uncorrelated, and the magnet is located afresh
    (:func:`try_reacquire`), the earth field with it where the axes allow.
    After ``GateOptions.calibration_restarts`` restarts the check is off: a
    calibration that keeps leaving its prior says the setup's sigmas are
    too small, not that the fixes are wrong.
    """
    ekf.n_calibration_restarts += 1
    if ekf.n_calibration_restarts >= ekf.options.gates.calibration_restarts:
        ekf.model = ekf.model._replace(cal_limit=np.inf)
    ekf.reset_calibration()
    # A running bank goes too: its alternatives came from the same sample as the refuted fix, and a
    # fresh fit of the current readings is the better start.
    go_lost(ekf)
    ekf.earth_field_trusted = False


def go_lost(ekf) -> None:
    """No fix: the position held where it is, pose covariance at the lost sigmas, a re-acquisition due at once."""
    o = ekf.options.init
    cov = np.diag([o.sigma_position_lost**2] * 3 + [o.sigma_relative_heading_lost**2] * 3)
    ekf.reset_pose(ekf.p.copy(), ekf.R_bt.copy(), cov)
    ekf.lost = True
    ekf.last_attempt = NEVER
    ekf.bank = None
    ekf.p_hold = ekf.p


def trunk_orientation(up_g: np.ndarray, B_g: np.ndarray, f_b: np.ndarray, B_b: np.ndarray,
                      sigma_tilt: float, sigma_heading: float) -> np.ndarray:
    """R_gb from the vertical and the earth field seen in both frames (Wahba's problem), (3, 3).

    The weighted least-squares rotation taking the directions of ``f_b``
    (the specific force of a still unit: up) and ``B_b`` to those of
    ``up_g`` and ``B_g`` (:meth:`scipy.spatial.transform.Rotation.align_vectors`),
    weights the inverse variances of the directions [rad].
    """
    a = np.array([up_g, B_g], dtype=float)
    b = np.array([f_b, B_b], dtype=float)
    a /= np.linalg.norm(a, axis=1, keepdims=True)
    b /= np.linalg.norm(b, axis=1, keepdims=True)
    rot, _ = Rotation.align_vectors(a, b, weights=[1.0 / sigma_tilt**2, 1.0 / sigma_heading**2])
    return rot.as_matrix()


def reset_after_gap(ekf, k: int) -> None:
    """Re-determine what the data at sample k can after a long IMU gap (see ``GapOptions.reset_s``).

    After a base gap: the trunk's inclination from its accelerometer and
    its heading from the magnetometers' common field (the earth field in
    b fitted jointly with the magnet, as at the start; Wahba's problem with
    the filter's ``B_g``). After either: the hand's inclination from its
    accelerometer and the relative pose by the multi-start fit (the
    filter's orientation and earth field fixed). Covariances of the
    re-determined parts are restarted, uncorrelated with the rest; if the
    fit does not find the magnet the filter goes lost (two or more
    magnetometers) and re-acquires it when it shows.
    """
    inp, o = ekf.inputs, ekf.options
    base = ekf.gap_pending_b
    ekf.gap_pending_b = ekf.gap_pending_t = False
    ekf.n_gap_resets += 1
    y, valid = inp.data.mag[k], inp.data.mag_valid[k]
    f_b, f_t = inp.f_b[k], inp.f_t[k]
    g = ekf.gravity

    def tilt_sigma(f):
        return float(np.hypot(o.gaps.tilt_floor, o.gaps.tilt_factor * abs(np.linalg.norm(f) - g) / g))

    sig_b, sig_t = tilt_sigma(f_b), tilt_sigma(f_t)
    R_tilt_t = tilt_rotation(f_t)
    n_valid = int(np.count_nonzero(valid))
    params = ekf.params
    if base:
        B_b = None
        if n_valid >= 9:
            fit = PoseFit(y, valid, tilt_rotation(f_b), R_tilt_t, params, o.noise, ekf.unit_per_uT,
                          orientation_sigma=sig_t, **inp.saturation(k))
            res = solve_pose_fit(fit, o.init)
            if res is not None and res.found(o.init):
                B_b = res.B_b
        if B_b is None:
            full = valid.all(axis=1)
            B_b = earth_field_b(y, params, full) if full.any() else ekf.earth_field_b()
        R_gb = trunk_orientation(_UP, ekf.B_g, f_b, B_b, sig_b, np.deg2rad(2.0))
        ekf.reset_orientation_gb(R_gb, sig_b**2 + o.init.sigma_angle**2)
    res = None
    if n_valid >= 6:
        fit = PoseFit(y, valid, ekf.R_gb.copy(), R_tilt_t, params, o.noise, ekf.unit_per_uT,
                      B_b=ekf.earth_field_b(), orientation_sigma=sig_t, **inp.saturation(k))
        res = solve_pose_fit(fit, o.init)
    if res is not None and res.found(o.init):
        cov = pose_covariance(res.cov_pose, o.init)
        cov[3:, 3:] += sig_t**2 * np.eye(3)
        ekf.reset_pose(res.p_tb, res.R_bt, cov, res.pose_per_calibration)
        ekf.lost = False
    elif not ekf.lost:
        # No fit (one sample leaves a family of poses with one magnetometer, or a far magnet shows
        # too weakly): the coasted pose, its covariance grown over the gap, is the better start;
        # the gates and the re-acquisition (a bank with one magnetometer) take over if it is wrong.
        pass
    else:
        go_lost(ekf)
