"""The error-state EKF object: its state, its per-sample steps and the clone / restart API.

The numbers live in one :class:`fgtrack.ekf.state.State` (changed in place):
the compiled steps (:mod:`fgtrack.ekf.propagator`, :mod:`fgtrack.ekf.correction`)
and the Python steps that handle rare events (:mod:`fgtrack.ekf.recovery`,
:mod:`fgtrack.acquisition`) work on the same arrays.
"""

from __future__ import annotations

import copy

import numpy as np

from fgtrack.ekf.correction import hold_if_lost, measurement_update
from fgtrack.ekf.inputs import prepare_inputs
from fgtrack.ekf.loop import calibration_departed
from fgtrack.ekf.layout import B_G, BA_T, BG_B, BG_T, P_TB, TH_BT, TH_GB, V_TB, StateLayout, calibration_prior
from fgtrack.ekf.options import EkfOptions
from fgtrack.ekf.propagator import propagate
from fgtrack.ekf.state import (F_ACC_MODE, F_BANK, F_HAVE_LIN, F_HOLD_CAL, F_LAST_ATTEMPT, F_LOST, F_N_REJECTING, F_N_ROWS,
                               F_PENDING_B, F_PENDING_T, F_ZUPT, NEVER, copy_state, make_model, new_state)
from fgtrack.initialization import heading_from_field, initial_state
from fgtrack.models.constraints import MeasurementVolume
from fgtrack.models.magnetic import MagneticParams
from fgtrack.models.noise import magnetometer_sigma
from fgtrack.types import Recording

_I3 = np.eye(3)


def _flag(i: int, doc: str):
    """A property reading and writing ``state.flags[i]`` (as bool or int per ``doc``'s first word)."""
    as_bool = doc.startswith("bool")

    def get(self):
        v = int(self.state.flags[i])
        return bool(v) if as_bool else v

    def set_(self, value):
        self.state.flags[i] = int(value)
    return property(get, set_, doc=doc)


class ErrorStateEkf:
    """The filter's state and its per-sample steps (see :mod:`fgtrack.ekf`).

    Built by :func:`fgtrack.ekf.run_ekf`; exposed for tests, experiments and
    the acquisition bank. ``x`` is the nominal state laid out like the error
    state (:mod:`fgtrack.ekf.layout`; its angle slots stay zero), the rotations
    are ``R_bt`` and ``R_gb``; ``P`` is the error covariance. Assigning to any
    of them copies into the state's arrays.

    Parameters
    ----------
    rec : Recording
        With the magnetometers already selected.
    options : EkfOptions
    """

    def __init__(self, rec: Recording, options: EkfOptions):
        self.options = options
        self.setup = rec.setup
        self.L = rec.setup.n_mag
        self.gravity = rec.setup.gravity
        self.unit_per_uT = 1.0 if rec.setup.mag_unit == "uT" else 1.0 / rec.setup.earth_field_uT
        self.volume = options.volume or MeasurementVolume.around(rec.setup.mag_position, 0.8)
        self.layout = StateLayout(self.L, options.calibrate, options.geometry != "none",
                                  options.base_acc_bias == "consider")
        self.inputs = prepare_inputs(rec, options, self.unit_per_uT)
        self._params = MagneticParams.from_setup(rec.setup)
        cal_prior = cal_sigma = None
        if self.layout.calibrate:
            cal_prior = np.concatenate([self._params.calibration.ravel(), [self._params.moment_scale]]
                                       + ([np.zeros(3 + 3 * self.L)] if self.layout.has_geometry else []))
            cal_sigma = calibration_prior(rec.setup, self.layout.has_geometry)
            if not options.estimate_moment_scale:
                cal_sigma[self.layout.moment_scale.start - self.layout.cal.start] = 0.0
        self.model = make_model(self.layout, options, rec.setup, self._params, self.volume, self.unit_per_uT,
                                self._lost_variance(), cal_prior, cal_sigma)
        self.n_calibration_restarts = 0
        self.state = new_state(self.model)
        self.bank = None
        self.n_gap_resets = 0
        self.n_banks = 0                  # acquisition banks started
        self.n_banks_adopted = 0          # ... that replaced the filter's fix (or lack of one) by a hypothesis
        if self.layout.calibrate:
            self.x[self.layout.calibration] = self.model.cal_prior
        self._start(rec)

    def _lost_variance(self) -> float:
        """Model noise of the earth-field-only readings while lost (one magnetometer).

        While lost, a reading the visibility test passes may still hold the
        magnet's field: one magnetometer's test is on the norm, which a field m
        perpendicular to the earth's B changes by only |m|^2 / 2|B|, so |m| up
        to sqrt(2 snr sigma |B|) goes unseen. It is that much noise on the
        earth-field-only model (with more magnetometers the test compares them
        and bounds the field itself).
        """
        o = self.options
        earth_norm = self.setup.earth_field_uT * self.unit_per_uT
        sig = float(magnetometer_sigma(np.array([earth_norm, 0.0, 0.0]), np.zeros(3), o.noise, self.unit_per_uT))
        return 2.0 * o.init.visible_snr * sig * earth_norm if self.L == 1 else 0.0

    # ---------------------------------------------------------------- state access

    def _array(name):
        def get(self):
            return getattr(self.state, name)

        def set_(self, value):
            getattr(self.state, name)[...] = value
        return property(get, set_)

    x = _array("x")
    P = _array("P")
    p_hold = _array("p_hold")
    rejections = _array("rejections")
    mag_status = _array("status")
    mag_nis = _array("nis")
    disturbed = _array("disturbed")
    del _array

    def _rotation(i):
        def get(self):
            return self.state.R[i]

        def set_(self, value):
            self.state.R[i] = value
        return property(get, set_)

    R_bt, R_gb = _rotation(0), _rotation(1)
    del _rotation

    p = property(lambda self: self.x[P_TB])
    v = property(lambda self: self.x[V_TB])
    B_g = property(lambda self: self.x[B_G])
    b_gt = property(lambda self: self.x[BG_T])
    b_at = property(lambda self: self.x[BA_T])
    b_gb = property(lambda self: self.x[BG_B])

    lost = _flag(F_LOST, "bool: no position fix (the position is held)")
    n_rejecting = _flag(F_N_REJECTING, "int: magnetometers rejected mag_recover times or more in a row")
    last_attempt = _flag(F_LAST_ATTEMPT, "int: sample of the last re-acquisition attempt")
    gap_pending_b = _flag(F_PENDING_B, "bool: a long base-IMU gap ended and the reset waits for magnetometers")
    gap_pending_t = _flag(F_PENDING_T, "bool: the same for the target IMU")
    acc_mode = _flag(F_ACC_MODE, "int: ACC_* of the last update")
    zupt_flag = _flag(F_ZUPT, "bool: the last update had the zero-velocity rows")

    @property
    def bank(self):
        """The running :class:`fgtrack.acquisition.HypothesisBank`, or None."""
        return self._bank

    @bank.setter
    def bank(self, value):
        self._bank = value
        self.state.flags[F_BANK] = value is not None

    @property
    def params(self) -> MagneticParams:
        """The magnetometer model's parameters with the state's calibration maps and moment scale."""
        p = copy.copy(self._params)
        if self.layout.calibrate:
            p.calibration = self.x[self.layout.cal].reshape(self.L, 3, 3).copy()
            p.moment_scale = float(self.x[self.layout.moment_scale.start])
            if self.layout.has_geometry:
                p.magnet_position = p.magnet_position + self.x[self.layout.magnet_offset]
                p.mag_position = p.mag_position + self.x[self.layout.mag_positions].reshape(self.L, 3)
        return p

    @property
    def rows_used(self) -> np.ndarray:
        """Labels of the rows of the last joint update (``3 l + a``: magnetometer l's axis a; then
        ``3 L + 0..2`` base accelerometer, ``3 L + 3..5`` target, ``3 L + 6..8`` zero velocity)."""
        return self.state.row_id[: self.state.flags[F_N_ROWS]].copy()

    # ---------------------------------------------------------------- start

    def _start(self, rec: Recording) -> None:
        o, inp = self.options, self.inputs
        d = inp.data
        n0 = min(o.init.n_samples, len(inp.time))
        st = initial_state(rec.base_acc[:n0], rec.target_acc[:n0], rec.mag[:n0], self.params, o.noise,
                           self.unit_per_uT, d.mag_valid[:n0], still=bool(d.zupt[n0 - 1]), options=o.init,
                           saturated=np.where(d.mag_valid[:n0].any(axis=0), 0, inp.mag_sat[n0 - 1]),
                           limit=inp.mag_limit)
        self.init = st
        # Without a fix the magnet is located when it shows (with too few axes for one sample,
        # over a window: fgtrack.acquisition).
        self.lost = not st.magnet_found
        self.earth_field_trusted = st.magnet_found
        self.last_attempt = NEVER
        self.p_hold = st.p_tb
        x = self.x
        x[P_TB], x[V_TB] = st.p_tb, st.v_tb
        self.R_bt, self.R_gb = st.R_bt, st.R_gb
        n = self.layout.n
        P = np.zeros((n, n))
        pose = np.r_[P_TB, TH_BT]
        P[np.ix_(pose, pose)] = st.cov_pose
        P[V_TB, V_TB] = st.sigma_velocity**2 * _I3
        P[BG_T, BG_T] = P[BG_B, BG_B] = o.noise.gyr_bias_initial**2 * _I3
        P[BA_T, BA_T] = o.noise.acc_bias_initial**2 * _I3
        P[TH_GB, TH_GB] = st.cov_gb
        P[self.layout.base_acc, self.layout.base_acc] = o.noise.acc_bias_initial**2 * np.eye(
            self.layout.base_acc.stop - self.layout.base_acc.start)
        self.P = P
        self.reset_earth_field(st.B_g, st.sigma_earth_field)
        self.reset_calibration()
        if st.magnet_found:
            self.correlate_pose_with_calibration(st.pose_per_calibration)
        self.state.flags[F_HOLD_CAL] = 0
        if st.magnet_found:
            self.hold_calibration(0)
        if st.magnet_found and st.alternatives and o.init.ambiguous_fit_bank:
            from fgtrack import acquisition

            self.bank = acquisition.HypothesisBank(self, 0, st.alternatives, keep_main=True)

    def start_at(self, p_tb: np.ndarray, v_tb: np.ndarray, R_bt: np.ndarray, R_gb: np.ndarray,
                 sigma_position: float, sigma_angle: float, B_g: np.ndarray | None = None) -> None:
        """Replace the initial fix by a given pose (e.g. the truth, to separate tracking from the start).

        Parameters
        ----------
        p_tb, v_tb : (3,) arrays, m, m/s
        R_bt, R_gb : (3, 3) arrays
        sigma_position : float, m
            1-sigma of p_tb; its correlations with the other states are cleared.
        sigma_angle : float, rad
            1-sigma of the relative orientation (likewise).
        B_g : (3,) array, optional
            Earth field in frame g, unit of /mag (else the start's).
        """
        x, P = self.x, self.P
        x[P_TB], x[V_TB] = p_tb, v_tb
        if B_g is not None:
            x[B_G] = B_g
        self.R_bt, self.R_gb = R_bt, R_gb
        self.lost = False
        self.earth_field_trusted = True
        for sl in (P_TB, TH_BT):
            P[sl, :] = 0.0
            P[:, sl] = 0.0
        P[P_TB, P_TB] = sigma_position**2 * _I3
        P[TH_BT, TH_BT] = sigma_angle**2 * _I3

    # ---------------------------------------------------------------- clone / restart API

    def clone(self) -> "ErrorStateEkf":
        """A copy with its own state (arrays copied) sharing the read-only inputs and model, no bank."""
        h = copy.copy(self)
        h.state = copy_state(self.state)
        h.bank = None
        return h

    def restart_counters(self) -> None:
        """Forget the gate history and the linearisation (a copy starting a hypothesis)."""
        self.rejections[:] = 0
        self.n_rejecting = 0
        self.state.flags[F_HAVE_LIN] = 0

    def reset_pose(self, p: np.ndarray, R_bt: np.ndarray, cov_pose: np.ndarray,
                   pose_per_calibration: np.ndarray | None = None) -> None:
        """Restart position, velocity and relative orientation with a new covariance.

        ``cov_pose`` (6, 6) is that of ``(p_tb [m], dθ_bt [rad])``; the
        velocity restarts at zero with ``init.sigma_velocity_moving``. The
        restarted states are uncorrelated with the rest but for the
        calibration, given ``pose_per_calibration`` (see
        :meth:`correlate_pose_with_calibration`).
        """
        self.x[P_TB], self.x[V_TB], self.R_bt = p, 0.0, R_bt
        P = self.P
        for sl in (P_TB, V_TB, TH_BT):
            P[sl, :] = 0.0
            P[:, sl] = 0.0
        pose = np.r_[P_TB, TH_BT]
        P[np.ix_(pose, pose)] = cov_pose
        P[V_TB, V_TB] = self.options.init.sigma_velocity_moving**2 * _I3
        self.rejections[:] = 0
        self.n_rejecting = 0
        self.correlate_pose_with_calibration(pose_per_calibration)

    def correlate_pose_with_calibration(self, pose_per_calibration: np.ndarray | None) -> None:
        """Give a pose from a magnetic fit its covariance with the calibration states.

        The fit took the calibration as exact, so its pose error is
        ``D dc`` plus the noise's (``D`` = ``pose_per_calibration``, (6, 12 L + 4),
        :attr:`fgtrack.initialization.FitResult.pose_per_calibration`): with
        the calibration's covariance ``P_c`` the pose's covariance grows by
        ``D P_c D^T`` and its covariance with the calibration is ``-D P_c``
        (error state = truth - estimate), and its covariance with every other
        state is ``-D`` times the calibration's, so what the filter learns of
        the calibration later moves the pose with it. No-op for None, without
        calibration states or with ``init.correlate_calibration`` off.
        """
        D = pose_per_calibration
        if D is None or not self.layout.calibrate or not self.options.init.correlate_calibration \
                or not np.all(np.isfinite(D)):
            return
        P = self.P
        cal = np.arange(self.layout.calibration.start, self.layout.calibration.stop)
        D = D[:, :cal.size]                          # without geometry states: the maps and the scale
        pose = np.r_[P_TB, TH_BT]
        P_c = P[np.ix_(cal, cal)]
        # Along directions the fit left free the linear sensitivity means nothing: scaled down to the
        # pose covariance's ceiling (any scale keeps the joint covariance positive definite).
        o = self.options.init
        cap = max(o.sigma_position_lost, o.sigma_relative_heading_lost)
        top = float(np.sqrt(max(np.linalg.eigvalsh(D @ P_c @ D.T)[-1], 0.0)))
        if top > cap:
            D = D * (cap / top)
        # pose error = -D (calibration error) + the fit's own: its covariance with every state
        # follows from the calibration's (the pose's rows are zero here but for its own block)
        own = P[np.ix_(pose, pose)].copy()
        rows = -D @ P[cal, :]
        rows[:, pose] = 0.0
        P[pose, :] = rows
        P[:, pose] = rows.T
        P[np.ix_(pose, pose)] = own + D @ P_c @ D.T

    def hold_calibration(self, k: int) -> None:
        """Hold the calibration states at their values (consider states) for ``init.calibration_hold_s``
        from sample k on: the first fix on the magnet is confirmed by the pose before the calibration follows.

        Used for the fix of the first samples only: after a re-acquisition (the filter had no fix, or a
        wrong one) the calibration must stay free to follow a wrong fix that a later one replaces."""
        t = self.inputs.time
        end = int(np.searchsorted(t, t[min(k, len(t) - 1)] + self.options.init.calibration_hold_s))
        self.state.flags[F_HOLD_CAL] = max(int(self.state.flags[F_HOLD_CAL]), end)

    def reset_earth_field(self, B_g: np.ndarray, sigma_relative: float) -> None:
        """Restart the earth field at ``B_g`` (``B_g[1] == 0``), 1-sigma ``sigma_relative`` times its norm
        in x and z (uncorrelated); y is the heading gauge and keeps zero variance."""
        self.x[B_G] = B_g
        P = self.P
        P[B_G, :] = 0.0
        P[:, B_G] = 0.0
        sB = sigma_relative * float(np.linalg.norm(B_g))
        P[B_G.start, B_G.start] = P[B_G.stop - 1, B_G.stop - 1] = sB**2

    def reset_calibration(self) -> None:
        """Restart the calibration states (maps, moment scale, geometry) at their priors, uncorrelated (no-op
        without them)."""
        if not self.layout.calibrate:
            return
        c = np.arange(self.layout.calibration.start, self.layout.calibration.stop)
        self.x[c] = self.model.cal_prior
        P = self.P
        P[c, :] = 0.0
        P[:, c] = 0.0
        P[c, c] = self.model.cal_sigma**2

    def restart_earth_field(self, B_b: np.ndarray) -> None:
        """Restart the earth field and the trunk's heading from the field ``B_b`` in frame b (a pose fit's).

        The trunk keeps its inclination; its heading and ``B_g`` are the
        start's (:func:`fgtrack.initialization.heading_from_field`), with the
        start's covariances, uncorrelated with the rest.
        """
        o = self.options.init
        R_gb, B_g = heading_from_field(self.R_gb, B_b)
        self.reset_orientation_gb(R_gb, o.sigma_angle**2)
        self.reset_earth_field(B_g, o.sigma_earth_field)

    def reset_orientation_gb(self, R_gb: np.ndarray, variance: float) -> None:
        """Restart the trunk's orientation with an isotropic error variance [rad^2] (uncorrelated)."""
        self.R_gb = R_gb
        P = self.P
        P[TH_GB, :] = 0.0
        P[:, TH_GB] = 0.0
        P[TH_GB, TH_GB] = variance * _I3

    def adopt(self, h: "ErrorStateEkf") -> None:
        """Continue from copy ``h`` (which has already run the current sample)."""
        s, t = self.state, h.state
        for name in ("x", "R", "P", "rejections", "status", "nis", "disturbed"):
            getattr(s, name)[...] = getattr(t, name)
        self.n_rejecting, self.acc_mode, self.zupt_flag = h.n_rejecting, h.acc_mode, h.zupt_flag
        s.flags[F_HAVE_LIN] = 0                 # re-linearise the transition at the next sample
        self.lost = False

    def tilt_sigma(self, axis: np.ndarray) -> float:
        """1-sigma [rad] of R_bt's error angle perpendicular to ``axis`` (frame t), per axis."""
        C = self.P[TH_BT, TH_BT]
        return float(np.sqrt(max(np.trace(C) - axis @ C @ axis, 0.0) / 2.0))

    def earth_field_b(self) -> np.ndarray:
        """The filter's earth field in frame b, ``R_gb^T B_g``."""
        return self.R_gb.T @ self.B_g

    # ---------------------------------------------------------------- per-sample steps

    def propagate(self, k: int) -> None:
        """Time update from sample k-1 to k (state and covariance)."""
        propagate(self.model, self.inputs.data, self.state, k)

    def update(self, k: int) -> None:
        """Sample k's measurement update, with the events the compiled loop leaves to Python.

        A long IMU gap that ended resets the pose (:func:`fgtrack.ekf.recovery.reset_after_gap`);
        a visible magnet while lost or while most magnetometers keep being
        rejected is (re)located (:func:`fgtrack.ekf.recovery.try_reacquire`);
        a running bank of hypotheses advances and may be adopted.
        """
        from fgtrack.ekf import recovery

        d = self.inputs.data
        hold_if_lost(self.state)
        if d.gap_end_b[k]:
            self.gap_pending_b = True
        if d.gap_end_t[k]:
            self.gap_pending_t = True
        if (self.gap_pending_b or self.gap_pending_t) and d.mag_any[k]:
            recovery.reset_after_gap(self, k)
        if not self.lost and calibration_departed(self.model, self.state):
            recovery.restart_calibration(self, k)
        if d.visible[k] and (self.lost or 2 * self.n_rejecting > self.L):
            recovery.try_reacquire(self, k)
        if self.bank is not None and self._step_bank(k):
            return
        measurement_update(self.model, d, self.state, k)

    def _step_bank(self, k: int) -> bool:
        """Advance the acquisition bank through sample k; True if the filter adopted a copy (k done)."""
        bank = self.bank
        res = bank.step(k)
        if res is None:
            return False
        self.bank, self.last_attempt = None, k
        if res is False or (bank.main_copy >= 0 and res is bank.hyps[bank.main_copy]):
            return False                    # the filter's own fix won (or nothing did): it runs on
        self.adopt(res)
        self.n_banks_adopted += 1
        return True

