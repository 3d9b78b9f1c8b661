"""Causal error-state extended Kalman filter (Kortier et al., section II, Fig. 3).

State (paper eq. 2), nominal values plus an error state, in this order:

=======  =========  ==========================================================
rows     symbol     meaning
=======  =========  ==========================================================
0:3      p_tb       target position in frame b [m]
3:6      v_tb       target velocity relative to the base, frame b [m/s]
6:9      dθ_bt      right error angle of R_bt: ``R_bt = R̄_bt Exp(dθ_bt)`` [rad]
9:12     B_g        earth field in frame g [unit of /mag], random walk
12:15    b_gt       target gyroscope bias [rad/s]
15:18    b_at       target accelerometer bias [m/s^2]
18:21    dθ_gb      right error angle of R_gb [rad]
21:24    b_gb       base gyroscope bias [rad/s]
24:24+9L A_l        (``calibrate``) residual calibration map of each magnetometer, row-major
24+9L    s          (``calibrate``) the magnet's moment scale
=======  =========  ==========================================================

The first 24 are the paper's eight 3-vectors; the base accelerometer bias is
not estimated (not observable, paper II-D). The calibration block (default on)
is an extension the paper suggests: residual calibration errors of a few tenths
of a percent of the earth field differ between magnetometers, and a filter that
does not estimate them reads them as the magnet's field (centimetres of error
with the hand far away). Gyroscope biases are estimated as additive errors on
nominal values (eq. 4), like every vector state.

**Heading gauge.** Frame g has x along the horizontal earth field, so ``B_g``'s
y component is zero by definition; it is kept exactly zero by giving it zero
initial variance and zero process noise (its rows of P stay zero, so no update
can move it). The trunk heading is then what the magnetometers' common field
says it is.

Each sample k runs, as in Fig. 3: time update from k-1 to k
(:func:`fgtrack.models.kinematics.strapdown_step`, both samples, covariance with
F from the models' Jacobians), then one joint measurement update of everything
available at k -- MAG (every valid magnetometer axis, noise from
:func:`fgtrack.models.noise.magnetometer_sigma`, each magnetometer gated by
chi-square, inflated after repeated rejections), ACC (inclination of each unit,
noise set by the causal GLRT, or the relative accelerometer model for the
target when both units feel the same acceleration) and ZUPT (both units still,
or the hand outside the measurement volume) -- and finally the orientation
update: nominal rotations corrected by the error angles, which are reset.

Without a fix on the magnet (it was out of reach at the start, or too few
magnetometers to locate it from one sample) the filter runs on the earth field
alone, holds the position, and tries the multi-start pose fit of
:mod:`fgtrack.initialization` whenever the magnet shows; the same fit rescues
it when a big error has the gates rejecting most magnetometers. With fewer
than 6 valid axes (one magnetometer) one sample leaves a family of poses: the
filter then runs a copy of itself from each and adopts the one that keeps
explaining the readings over the following samples (:mod:`fgtrack.acquisition`).

**Faults.** A short IMU loss is bridged by holding the last input with
process noise growing with its age; beyond ``gap_hold_s`` the held input is
no longer integrated (the relative pose coasts), and after a gap of
``gap_reset_s`` or more the orientations and the relative pose are
re-determined from the first samples back (accelerometer inclinations,
heading from the magnetometers' common field, the multi-start dipole fit).
A magnetometer failing its gate while the others agree with the state is
flagged as locally disturbed and kept out (``extra["mag_disturbed"]``);
saturated axes are left out of the updates and enter the pose fits as
one-sided constraints (:class:`fgtrack.initialization.PoseFit`).

Everything that depends only on the measurements (held IMU inputs and gap
ages, NaN and saturation masks, GLRT flags, gates, visibility of the magnet) is
computed for the whole recording before the loop, so the per-sample work is a
fixed set of small numpy operations.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import asdict, dataclass, field
from functools import partial

import numpy as np
from numpy.linalg import _umath_linalg
from scipy.linalg.lapack import dpotrf as _potrf, dtrtri as _trtri
from scipy.stats import chi2

from fgtrack import acquisition
from fgtrack.errors import InputError
from fgtrack.initialization import (InitOptions, PoseFit, earth_field_b, initial_state, pose_covariance,
                                   solve_pose_fit, tilt_rotation)
from fgtrack.models.constraints import MeasurementVolume, zero_velocity_model
from fgtrack.models.inertial import inclination_model, relative_accelerometer_model
from fgtrack.models.kinematics import AccelerationJacobians, ImuPair, strapdown_step
from fgtrack.models.magnetic import MagneticParams, magnetometer_model
from fgtrack.models.noise import (MIN_NOISE_SAMPLES, NoiseParameters, magnetometer_sigma, turn_noise_density,
                                 white_noise_sigma)
from fgtrack.recording import mag_map_prior_sigma, setup_sigma
from fgtrack.bridging import bridge_error_sigma, extrapolate_missing, hold_missing, samples_since_valid
from fgtrack.models.stillness import GlrtOptions, detect_still
from fgtrack.rotations import exp_so3, exp_so3_floats, exp_so3_list, rot_to_quat, skew
from fgtrack.types import Estimate, Recording

#: Slices of the error state (the kinematic part; see :class:`StateLayout` for the rest).
P_TB, V_TB, TH_BT, B_G = slice(0, 3), slice(3, 6), slice(6, 9), slice(9, 12)
BG_T, BA_T, TH_GB, BG_B = slice(12, 15), slice(15, 18), slice(18, 21), slice(21, 24)
N_STATE = 24

#: Codes of the per-magnetometer update status in ``extra["mag_status"]``.
MAG_UNUSED, MAG_ACCEPTED, MAG_REJECTED, MAG_INFLATED = 0, 1, 2, 3
#: Codes of ``extra["acc_mode"]``: which accelerometer model updated the target.
ACC_NONE, ACC_INCLINATION, ACC_RELATIVE = 0, 1, 2

_I3 = np.eye(3)
#: numpy's inverse and solve gufuncs without np.linalg's Python checks (same LAPACK routine, same result):
#: their wrappers cost more than inverting these small matrices. Inputs are finite, square, float64.
_inv = _umath_linalg.inv
_solve1 = _umath_linalg.solve1


@dataclass
class EkfOptions:
    """Options of :func:`run_ekf`, with documented defaults.

    Attributes
    ----------
    noise : NoiseParameters
        Sensor noise densities, bias walks, initial bias sigmas and the
        magnetometer model-error coefficients (:mod:`fgtrack.models.noise`).
    kinematics : str
        ``"full"`` (default): relative acceleration with the rotating-frame
        terms (Coriolis, angular and centripetal acceleration of the trunk);
        ``"paper"``: eq. 19 as printed, without them.
    glrt : GlrtOptions
        Stillness detector (causal window forced), applied to each IMU; both
        still gives a ZUPT. Its noise levels (0.1 m/s^2, 0.05 rad/s) are twice
        :class:`GlrtOptions`' defaults because a hand held still trembles
        (physiological tremor, 8-12 Hz, of the order of 0.1 m/s^2 and a few
        deg/s): with the stricter defaults a resting hand is seldom "still".
    magnetometers : sequence of int or None
        Indices of the magnetometers to use (``[0]`` is the paper's
        single-magnetometer case); None uses all.
    volume : MeasurementVolume or None
        The box the hand cannot leave (ZUPT outside it); None gives
        ``MeasurementVolume.around(mag_position, 0.8)``.
    init : InitOptions
        Start and re-acquisition fit (:mod:`fgtrack.initialization`).
    mag_gate : float
        Chi-square probability of the per-magnetometer innovation gate (on its
        valid axes): 0.9999 rejects a consistent reading once in 10^4.
    mag_recover : int
        After this many consecutive rejections a magnetometer is used again with
        its noise inflated so that its innovation sits on the gate (so a big
        state error cannot lock the filter out for good) -- unless the other
        magnetometers agree with the state (at least two, and at least half of
        the others present, pass their gates): then it is this sensor that is
        inconsistent (a local disturbance, flagged in ``extra["mag_disturbed"]``)
        and it stays rejected until its readings fit again.
    glrt_level : GlrtOptions
        The stricter detector (GlrtOptions' defaults, causal) that, with the two
        gates below, decides when a unit's accelerometer reads gravity only.
    still_rate_factor : float
        A unit's inclination gets the small noise when ``glrt_level``'s trailing window
        says still and the sample's own rate is below ``still_rate_factor * glrt_level.sigma_gyr``
        (the window alone lags the onset of motion) ...
    still_angular_acc : float, rad/s^2
        ... and its angular acceleration (rates differenced over 3 samples)
        below this: a trunk turning at 0.15 rad/s^2 gives a sternum IMU 0.2 m
        from the axis 0.03 m/s^2 of tangential acceleration, a 0.2 deg tilt if
        read as gravity; the differenced gyroscope noise at 60 Hz is about
        0.04 rad/s^2 per axis.
    acc_sigma_still : float, m/s^2
        Inclination noise while still: the accelerations the GLRT still admits
        (about ``sqrt(threshold) * glrt.sigma_acc``), tremor and the unestimated
        base accelerometer bias.
    acc_sigma_moving : float, m/s^2
        Inflated inclination noise while moving (accelerations of a few m/s^2
        are then read as tilt, so they must weigh little against the gyroscopes).
    moving_acc_every : int
        While moving, a unit's inclination update is applied on every this many
        samples only, its noise divided by the square root of it: the same
        information, a quarter of the work (these updates weigh little each).
    relative_sigma : float, m/s^2
        Noise of the relative accelerometer model (both accelerometers' noise,
        biases and the rotation-induced difference allowed by its gates).
    relative_norm_gate : float, m/s^2
        The relative model is used when the accelerometer norms differ by less ...
    relative_rate_gate : float, rad/s
        ... both gyroscopes read less than this, both angular accelerations
        are below ``still_angular_acc`` (a turning trunk gives the hand
        ``dw/dt x p + w x (w x p)`` more), and its innovation passes the
        ``mag_gate`` chi-square gate. It replaces the target's inclination.
    zupt_sigma : float, m/s
        Noise of the zero-velocity pseudo-measurement.
    extrapolate_s : float, s
        While an IMU's samples are missing its inputs are continued along the
        line through its last three valid samples for up to this long, then
        held (:func:`extrapolate_missing`; 0 holds the last sample). A burst
        of lost packets is mostly shorter than this.
    extrapolate_fit_span : float, s
        The three samples of that line must lie within this time, else the
        last one is held (a line through samples far apart predicts nothing).
    bridge_window : float, s
        The bridged inputs' error (process noise while bridging, so that the
        covariance grows over a burst of lost samples and the magnetometers can
        pull the state back) is measured on the recording: the same
        continuation, tried at every valid sample over the last this many
        seconds (:func:`fgtrack.bridging.bridge_error_sigma`), since it depends
        on how fast the person moves at the time.
    gap_angular_acc : float, rad/s^2
        Before the recording has shown it, the bridged rate is taken to be
        wrong by this times the time since the last real sample (weight: five
        measured errors).
    gap_jerk : float, m/s^3
        The same for the bridged specific force.
    relinearize_every : int
        The transition matrix (the relative acceleration's Jacobians) is
        re-evaluated every this many samples and reused in between: it changes
        little in 17 ms, and evaluating it is a tenth of the filter's time.
    calibrate : bool
        Also estimate each magnetometer's residual calibration map ``A_l``
        (9 entries, prior from ``setup.sigma`` mag_gain and mag_orientation)
        and the magnet's moment scale (prior ``magnet_moment``): errors of a
        few tenths of a percent of the earth field differ between
        magnetometers and would otherwise read as the magnet's field.
    estimate_moment_scale : bool
        With ``calibrate``: also the moment scale (else it stays 1).
    gap_reset_s : float, s
        After an IMU's samples were missing for at least this long, the
        orientations and the relative pose are re-determined from the data
        at its first sample back (:meth:`ErrorStateEkf._reset_after_gap`):
        the inclinations from the accelerometers, the trunk heading from the
        magnetometers' common field and the relative pose by the multi-start
        dipole fit, with covariances to match; velocity restarts at zero with
        ``init.sigma_velocity_moving``. (A held gyroscope input over seconds
        leaves the orientations tens of degrees off; updates linearised there
        throw the position out.)
    gap_hold_s : float, s
        Once an IMU has been missing this long its bridged input is no longer
        integrated: the relative pose then coasts (position on the decaying
        velocity, relative orientation kept; the trunk's orientation kept too
        if the base is missing), since a continued rate or specific force is
        wrong by more, the longer it is continued, than assuming no motion
        (over 2 s gaps in condition 3, coasting from 0.15 s instead of 0.25 s
        took the error inside the gap from 54 to 49 mm; experiments/robustness.py).
    gap_velocity_tau : float, s
        Time constant of that velocity's decay.
    gap_tilt_floor : float, rad
        1-sigma of an inclination taken from one accelerometer sample after a
        gap, added to ...
    gap_tilt_factor : float
        ... this times ``| |f| - g | / g`` [rad] (the sample's acceleration
        read as tilt).
    reacquire_interval : int
        Samples between attempts to (re)locate the magnet by the multi-start
        fit of :mod:`fgtrack.initialization` while the filter has no valid fix
        (start out of reach) or while most magnetometers keep being rejected.
    noise_window : float, s
        With ``noise.mag_noise_from_data``, the magnetometer noise floor is
        measured once a second from the readings of the last this many seconds
        (causal; :func:`fgtrack.models.noise.white_noise_sigma`; from half this
        time on), never below ``noise.mag_noise_uT``.
    """

    noise: NoiseParameters = field(default_factory=NoiseParameters)
    kinematics: str = "full"
    glrt: GlrtOptions = field(default_factory=lambda: GlrtOptions(sigma_acc=0.1, sigma_gyr=0.05, causal=True))
    glrt_level: GlrtOptions = field(default_factory=lambda: GlrtOptions(causal=True))
    magnetometers: tuple | None = None
    volume: MeasurementVolume | None = None
    init: InitOptions = field(default_factory=InitOptions)
    mag_gate: float = 0.9999
    mag_recover: int = 10
    still_rate_factor: float = 2.0
    still_angular_acc: float = 0.15
    acc_sigma_still: float = 0.2
    acc_sigma_moving: float = 3.0
    moving_acc_every: int = 4
    relative_sigma: float = 0.15
    relative_norm_gate: float = 0.1
    relative_rate_gate: float = 0.3
    zupt_sigma: float = 0.02
    extrapolate_s: float = 0.1
    extrapolate_fit_span: float = 0.1
    bridge_window: float = 2.0
    gap_angular_acc: float = 2.0
    gap_jerk: float = 20.0
    reacquire_interval: int = 15
    relinearize_every: int = 2
    gap_reset_s: float = 0.3
    gap_hold_s: float = 0.15
    gap_velocity_tau: float = 0.3
    gap_tilt_floor: float = np.deg2rad(3.0)
    gap_tilt_factor: float = 1.0
    calibrate: bool = True
    estimate_moment_scale: bool = True
    noise_window: float = 10.0

    def validate(self, n_mag: int) -> None:
        """Raise :class:`InputError` for an unusable option."""
        if self.kinematics not in ("full", "paper"):
            raise InputError(f"kinematics {self.kinematics!r}: expected 'full' or 'paper'")
        if self.magnetometers is not None:
            mags = list(self.magnetometers)
            bad = [m for m in mags if not isinstance(m, (int, np.integer)) or not 0 <= m < n_mag]
            if bad or not mags or len(set(mags)) != len(mags):
                raise InputError(f"magnetometers {mags}: expected distinct indices in 0..{n_mag - 1}")
        if not 0.0 < self.mag_gate < 1.0:
            raise InputError(f"mag_gate {self.mag_gate!r}: expected a probability in (0, 1)")
        if not self.noise_window > 0.0:
            raise InputError(f"noise_window {self.noise_window!r}: expected a positive number of seconds")
        if not (self.extrapolate_s >= 0.0 and self.extrapolate_fit_span > 0.0):
            raise InputError(f"extrapolate_s {self.extrapolate_s!r}, extrapolate_fit_span "
                             f"{self.extrapolate_fit_span!r}: expected >= 0 and > 0 seconds")


# --------------------------------------------------------------------------- preprocessing


@dataclass
class _Inputs:
    """Everything the loop needs that depends on the measurements only, (N, ...) arrays."""

    time: np.ndarray
    f_b: np.ndarray
    w_b: np.ndarray
    f_t: np.ndarray
    w_t: np.ndarray
    acc_b_ok: np.ndarray
    acc_t_ok: np.ndarray
    still_b: np.ndarray
    still_t: np.ndarray
    sigma_inc_b: np.ndarray
    sigma_inc_t: np.ndarray
    relative: np.ndarray
    zupt: np.ndarray
    mag: np.ndarray           # (N, L, 3), zeros where invalid
    mag_valid: np.ndarray     # (N, L, 3) bool
    mag_any: np.ndarray       # (N,) bool
    mag_all: np.ndarray       # (N,) bool: every axis of every magnetometer valid
    step: np.ndarray          # (N, 15): f_b, w_b, f_t, w_t (held), time, age_b, age_t: one row per time update
    age_b: np.ndarray         # (N,) int: samples since the base IMU's last valid sample
    age_t: np.ndarray         # (N,) int: the same for the target IMU
    visible: np.ndarray       # (N,) bool: the magnet's field shows in the readings
    mag_sat: np.ndarray = None     # (N, L, 3) int8: -1 / +1 where an axis is saturated (clipped), else 0
    mag_limit: float = np.inf      # its limit, unit of /mag
    gap_end_b: np.ndarray = None   # (N,) bool: the base IMU's first sample after a long gap
    gap_end_t: np.ndarray = None   # (N,) bool: the same for the target IMU

    def __post_init__(self):
        # Python lists of the per-sample flags: indexing them in the loop is
        # several times cheaper than indexing numpy arrays.
        n = len(self.time)
        if self.mag_sat is None:
            self.mag_sat = np.zeros(self.mag.shape, dtype=np.int8)
        self.sat_any_list = self.mag_sat.any(axis=(1, 2)).tolist()
        for name in ("gap_end_b", "gap_end_t"):
            if getattr(self, name) is None:
                setattr(self, name, np.zeros(n, dtype=bool))
        for name in ("acc_b_ok", "acc_t_ok", "relative", "zupt", "mag_any", "mag_all", "visible",
                     "gap_end_b", "gap_end_t"):
            setattr(self, name + "_list", getattr(self, name).tolist())
        self.inc_b_list = np.isfinite(self.sigma_inc_b).tolist()
        self.inc_t_list = np.isfinite(self.sigma_inc_t).tolist()


def _slow(gyr: np.ndarray, time: np.ndarray, max_rate: float, max_angular_acc: float, lag: int = 3) -> np.ndarray:
    """Samples whose rate [rad/s] and angular acceleration [rad/s^2] are small, (N,) bool.

    A turning unit away from the centre of rotation feels ``dw/dt x r`` even
    while its rate passes through zero; the angular acceleration shows it. It
    is differenced over ``lag`` samples (causal), which divides the gyroscope
    noise in it by about ``lag``. A lost sample counts as its last valid one
    (else every sample within ``lag`` of a lost packet would count as fast).
    """
    gyr = hold_missing(gyr)
    with np.errstate(invalid="ignore"):
        wdot = np.full(len(time), np.inf)
        wdot[lag:] = np.linalg.norm(gyr[lag:] - gyr[:-lag], axis=1) / (time[lag:] - time[:-lag])
        return (np.linalg.norm(gyr, axis=1) < max_rate) & (wdot < max_angular_acc)


def _inclination_sigma(level: np.ndarray, ok: np.ndarray, options: EkfOptions) -> np.ndarray:
    """Per-sample inclination noise [m/s^2]: small when level, inflated when moving; inf = no update.

    Moving samples are used on every ``moving_acc_every``-th sample with the
    noise scaled to carry the information of all of them.
    """
    n = max(int(options.moving_acc_every), 1)
    moving = np.where(np.arange(len(level)) % n == 0, options.acc_sigma_moving / np.sqrt(n), np.inf)
    return np.where(ok, np.where(level, options.acc_sigma_still, moving), np.inf)


def prepare_inputs(rec: Recording, options: EkfOptions) -> _Inputs:
    """Vectorised preprocessing of a recording for the filter loop."""
    g = rec.setup.gravity
    glrt = GlrtOptions(**{**asdict(options.glrt), "causal": True})
    acc_b_ok = np.all(np.isfinite(rec.base_acc), axis=1)
    acc_t_ok = np.all(np.isfinite(rec.target_acc), axis=1)
    # Lost samples are left out of the windows (stillness.py); a unit stays "moving" only while too many are lost.
    still_b = detect_still(rec.base_acc, rec.base_gyr, g, glrt)
    still_t = detect_still(rec.target_acc, rec.target_gyr, g, glrt)
    # For the inclination the sample itself must also be slow: the trailing
    # window reacts to the onset of motion a few samples late (one sample
    # weighs 1/W in T), and a turning trunk's IMU feels dw/dt x r.
    # The GLRT's tremor-tolerant noise levels would read tilts of a few tenths of a
    # degree into the inclination: the level test uses the stricter ones of glrt_level.
    lv = GlrtOptions(**{**asdict(options.glrt_level), "causal": True})
    level_b = (detect_still(rec.base_acc, rec.base_gyr, g, lv)
               & _slow(rec.base_gyr, rec.time, options.still_rate_factor * lv.sigma_gyr, options.still_angular_acc))
    level_t = (detect_still(rec.target_acc, rec.target_gyr, g, lv)
               & _slow(rec.target_gyr, rec.time, options.still_rate_factor * lv.sigma_gyr, options.still_angular_acc))
    bridge = partial(extrapolate_missing, time=rec.time, horizon=options.extrapolate_s,
                     fit_span=options.extrapolate_fit_span)
    f_b, w_b = bridge(rec.base_acc), bridge(rec.base_gyr)
    f_t, w_t = bridge(rec.target_acc), bridge(rec.target_gyr)
    dt_med = float(np.median(np.diff(rec.time))) if rec.n > 1 else 1.0
    bridge_sigma = partial(bridge_error_sigma, time=rec.time, horizon=options.extrapolate_s,
                           fit_span=options.extrapolate_fit_span, window=options.bridge_window,
                           max_age=max(1, int(np.ceil(options.gap_hold_s / dt_med))))
    sig = [bridge_sigma(rec.base_acc, prior_rate=options.gap_jerk),
           bridge_sigma(rec.base_gyr, prior_rate=options.gap_angular_acc),
           bridge_sigma(rec.target_acc, prior_rate=options.gap_jerk),
           bridge_sigma(rec.target_gyr, prior_rate=options.gap_angular_acc)]
    with np.errstate(invalid="ignore"):
        norm_diff = np.abs(np.linalg.norm(rec.target_acc, axis=1) - np.linalg.norm(rec.base_acc, axis=1))
    # Both units feel the same acceleration only if neither turns nor spins up:
    # the hand at p from the trunk's IMU feels dw/dt x p + w x (w x p) more.
    slow = (_slow(rec.base_gyr, rec.time, options.relative_rate_gate, options.still_angular_acc)
            & _slow(rec.target_gyr, rec.time, options.relative_rate_gate, options.still_angular_acc))
    with np.errstate(invalid="ignore"):
        relative = acc_b_ok & acc_t_ok & (norm_diff < options.relative_norm_gate) & slow & ~(still_b & still_t)
    mag_valid = np.isfinite(rec.mag)
    mag_sat = np.zeros(rec.mag.shape, dtype=np.int8)
    limit = np.inf
    if rec.setup.mag_range is not None:
        limit = 0.999 * float(rec.setup.mag_range)
        with np.errstate(invalid="ignore"):
            clipped = mag_valid & (np.abs(rec.mag) >= limit)
        mag_valid &= ~clipped
        mag_sat[clipped] = np.sign(rec.mag[clipped]).astype(np.int8)
    unit_per_uT = 1.0 if rec.setup.mag_unit == "uT" else 1.0 / rec.setup.earth_field_uT
    earth_norm = rec.setup.earth_field_uT * unit_per_uT
    sigma = float(magnetometer_sigma(np.array([earth_norm, 0.0, 0.0]), np.zeros(3), options.noise, unit_per_uT))
    visible = magnet_visible(rec.mag, mag_valid, MagneticParams.from_setup(rec.setup), earth_norm, sigma,
                             options.init.visible_snr)
    age_b = samples_since_valid(acc_b_ok & np.all(np.isfinite(rec.base_gyr), axis=1))
    age_t = samples_since_valid(acc_t_ok & np.all(np.isfinite(rec.target_gyr), axis=1))
    time = np.asarray(rec.time, dtype=float)
    # one row per time update; the held inputs are views of it
    step = np.concatenate([f_b, w_b, f_t, w_t, time[:, None], age_b[:, None], age_t[:, None],
                           np.stack(sig, axis=1)], axis=1)
    del f_b, w_b, f_t, w_t
    return _Inputs(
        time=time, f_b=step[:, 0:3], w_b=step[:, 3:6], f_t=step[:, 6:9], w_t=step[:, 9:12], visible=visible,
        gap_end_b=_gap_ends(age_b, time, options.gap_reset_s), gap_end_t=_gap_ends(age_t, time, options.gap_reset_s),
        acc_b_ok=acc_b_ok, acc_t_ok=acc_t_ok, still_b=still_b, still_t=still_t,
        step=step,
        age_b=age_b, age_t=age_t, mag_sat=mag_sat, mag_limit=limit,
        sigma_inc_b=_inclination_sigma(level_b, acc_b_ok, options),
        sigma_inc_t=_inclination_sigma(level_t, acc_t_ok, options),
        relative=relative, zupt=still_b & still_t,
        mag=np.where(mag_valid, rec.mag, 0.0), mag_valid=mag_valid,
        mag_any=mag_valid.any(axis=(1, 2)), mag_all=mag_valid.all(axis=(1, 2)),
    )


def _gap_ends(age: np.ndarray, time: np.ndarray, min_gap: float) -> np.ndarray:
    """First valid samples after at least ``min_gap`` seconds without one (not the recording's first), (N,) bool."""
    out = np.zeros(len(age), dtype=bool)
    if len(age) < 2:
        return out
    k = np.flatnonzero((age[1:] == 0) & (age[:-1] > 0)) + 1
    last = k - age[k - 1] - 1                  # the last valid sample before the gap
    ok = (last >= 0) & (time[k] - time[np.maximum(last, 0)] >= min_gap)
    out[k[ok]] = True
    return out


def magnet_visible(mag: np.ndarray, valid: np.ndarray, params: MagneticParams, earth_norm: float,
                   sigma: float, snr: float) -> np.ndarray:
    """Whether the magnet's field shows in each sample, without using the state.

    The readings mapped into frame b share the earth field; with two or more
    magnetometers the magnet shows as their spread about the median, with one
    as a norm different from the earth field's.

    Parameters
    ----------
    mag : (N, L, 3) array, unit of /mag
    valid : (N, L, 3) bool array
    params : MagneticParams
    earth_norm : float
        Norm of the earth field, unit of /mag.
    sigma : float
        Per-axis sigma of a reading of the earth field alone, unit of /mag.
    snr : float
        Spread (or norm difference) in units of ``sigma`` that counts as visible.

    Returns
    -------
    (N,) bool array
    """
    M_inv = np.linalg.inv(params.calibration @ np.swapaxes(params.mag_rotation, -1, -2))    # (L, 3, 3)
    ok = valid.all(axis=2)                                                                 # (N, L)
    z = np.einsum("lij,nlj->nli", M_inv, np.where(valid, mag, 0.0))
    if mag.shape[1] == 1:
        dev = np.where(ok[:, 0], np.abs(np.linalg.norm(z[:, 0], axis=-1) - earth_norm), 0.0)
    else:
        z = np.where(ok[..., None], z, np.nan)
        enough = ok.sum(axis=1) >= 2
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)     # all-NaN samples
            dev = np.nanmax(np.linalg.norm(z - np.nanmedian(z, axis=1, keepdims=True), axis=-1), axis=1)
        dev = np.where(enough, np.nan_to_num(dev, nan=0.0), 0.0)
        # Samples with a magnetometer missing axes (saturated): the residual of the
        # least-squares common field on every valid axis (more axes than its 3 unknowns).
        partial = (valid.any(axis=2) & ~ok).any(axis=1) & (valid.sum(axis=(1, 2)) >= 5)
        if partial.any():
            M = params.calibration @ np.swapaxes(params.mag_rotation, -1, -2)            # (L, 3, 3)
            w = valid[partial].astype(float)                                            # (n, L, 3)
            yv = np.where(valid[partial], mag[partial], 0.0)
            A = np.einsum("nli,lij,lik->njk", w, M, M)
            b = np.einsum("nli,lij,nli->nj", w, M, yv)
            B = np.linalg.solve(A + 1e-12 * np.eye(3), b[..., None])[..., 0]
            res = np.where(valid[partial], yv - np.einsum("lij,nj->nli", M, B), 0.0)
            dev[partial] = np.maximum(dev[partial], np.abs(res).max(axis=(1, 2)))
    return dev >= snr * sigma


# --------------------------------------------------------------------------- the filter


class ErrorStateEkf:
    """The filter's state and its per-sample steps (see the module docstring).

    Built by :func:`run_ekf`; exposed for tests and for the smoother's use.
    The nominal vector states (and the calibration entries) live in one flat
    array ``x`` laid out like the error state, the rotations in ``R_bt`` and
    ``R_gb``; ``x``'s angle slots stay zero. The properties ``p``, ``v``, ...
    are views into ``x``.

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
        self.full = options.kinematics == "full"
        self.gravity = rec.setup.gravity
        self.unit_per_uT = 1.0 if rec.setup.mag_unit == "uT" else 1.0 / rec.setup.earth_field_uT
        self.volume = options.volume or MeasurementVolume.around(rec.setup.mag_position, 0.8)
        self.volume_center = np.asarray(self.volume.center, dtype=float).reshape(3).tolist()
        self.volume_half = np.broadcast_to(np.asarray(self.volume.half_size, dtype=float), (3,)).tolist()
        self.inputs = prepare_inputs(rec, options)
        self.mag_raw = rec.mag
        self.adapt_noise = bool(options.noise.mag_noise_from_data)
        self.layout = StateLayout(self.L, options.calibrate)
        self.x = np.zeros(self.layout.n)
        self.params = MagneticParams.from_setup(rec.setup)
        if self.layout.calibrate:
            # The calibration maps are the state's entries (a view): updates reach the model.
            self.x[self.layout.cal] = self.params.calibration.ravel()
            self.params.calibration = self.x[self.layout.cal].reshape(self.L, 3, 3)
            self.x[self.layout.moment_scale] = self.params.moment_scale
        # Without a position fix only the earth field is modelled (moment scale 0).
        self.params_earth = MagneticParams.from_setup(rec.setup)
        self.params_earth.calibration = self.params.calibration
        self.params_earth.moment_scale = 0.0
        self.mag_const = _mag_constants(self.params)
        self._allocate()
        self._init_state(rec)

    # views of the nominal state
    p = property(lambda self: self.x[P_TB])
    v = property(lambda self: self.x[V_TB])
    B_g = property(lambda self: self.x[B_G])
    b_gt = property(lambda self: self.x[BG_T])
    b_at = property(lambda self: self.x[BA_T])
    b_gb = property(lambda self: self.x[BG_B])

    # ---------------------------------------------------------------- set-up

    def _allocate(self) -> None:
        L, lay = self.L, self.layout
        n = lay.n
        self.m_mag = 3 * L
        self.m = 3 * L + 9                     # rows: mags, base acc, target acc, zupt
        self.H = np.zeros((self.m, n))
        self.r = np.zeros(self.m)
        self.Rv = np.ones(self.m)
        self.use = np.zeros(self.m, dtype=bool)
        self.Hm = self.H[: self.m_mag].reshape(L, 3, n)     # views: fill the mag rows
        self.r_mag = self.r[: self.m_mag].reshape(L, 3)
        self.Hm_state = self.Hm[:, :, :N_STATE]
        self.Rv_mag = self.Rv[: self.m_mag].reshape(L, 3)
        if lay.calibrate:
            # Magnetometer l's reading depends on its own 9 calibration entries only.
            li, ai, ci = np.meshgrid(np.arange(L), np.arange(3), np.arange(9), indexing="ij")
            self.cal_rows = (3 * li + ai).ravel()
            self.cal_cols = (lay.cal.start + 9 * li + ci).ravel()
            li, ai, ji = np.meshgrid(np.arange(L), np.arange(3), np.arange(3), indexing="ij")
            self.cal_flat = ((3 * li + ai) * n + lay.cal.start + 9 * li + 3 * ai + ji).ravel()
            # The same entries as an (L, 3, 3) strided view of H: [l, a, j] -> H[3l + a, cal + 9l + 3a + j].
            st = self.H.strides[1]
            self.H_cal = np.lib.stride_tricks.as_strided(
                self.H[:, lay.cal.start:], shape=(L, 3, 3), strides=((3 * n + 9) * st, (n + 3) * st, st))
            probe = np.arange(9.0 * L).reshape(L, 3, 3)
            self.H_cal[:] = probe
            assert np.array_equal(self.H.flat[self.cal_flat], probe.ravel())
            self.H_cal[:] = 0.0
        # Flat indices of the mags' 3x3 diagonal blocks in an (m_s x m_s) S whose first
        # 3L rows are the mags (one table per possible m_s).
        li, a, b = np.meshgrid(np.arange(L), np.arange(3), np.arange(3), indexing="ij")
        self.block_idx_of = {ms: (3 * li + a) * ms + 3 * li + b for ms in range(3 * L, self.m + 1)}
        self.diag_idx = np.arange(self.m) * (self.m + 1)
        self.ms_slice = lay.moment_scale
        self.Hm_ms = self.Hm[:, :, self.ms_slice]
        self.zupt_rows = slice(self.m_mag + 6, self.m_mag + 9)
        b = slice(self.m_mag, self.m_mag + 3)
        self.acc_b_views = (self.H[b, TH_GB], self.r[b], self.Rv[b], self.use[b])
        t = slice(self.m_mag + 3, self.m_mag + 6)
        self.acc_t_views = (self.H[t, TH_GB], self.H[t, TH_BT], self.H[t, BA_T], self.r[t], self.Rv[t], self.use[t])
        _, H_v = zero_velocity_model(np.zeros(3), jacobians=True)
        self.H[self.zupt_rows, V_TB] = H_v         # the only non-zero block of these rows
        self.Rv[self.zupt_rows] = self.options.zupt_sigma**2
        # x += dx * inject_mask: the state's angle slots stay zero (the orientations take the error angles)
        self.inject_mask = np.ones(n)
        self.inject_mask[TH_BT] = self.inject_mask[TH_GB] = 0.0
        self.s1 = np.array([1.0, 1.0])             # [moment scale, 1]: MW's last two columns' weights
        self.idx_of = {}                            # rows used, by (all mags, base acc, target acc, zupt)
        # A (24 x 24) and the noise input map Gn (24 x 12) side by side: see _linearize.
        self.AG = np.zeros((N_STATE, N_STATE + 12))
        self.A, self.Gn = self.AG[:, :N_STATE], self.AG[:, N_STATE:]

        def block(r, c):                           # flat indices of a 3 x 3 block of AG, row-major
            return ((np.arange(3)[:, None] + r) * (N_STATE + 12) + c + np.arange(3)).ravel()

        g = N_STATE
        self.lin_idx = np.concatenate([block(3, c) for c in (0, 3, 6, 15, 21)]
                                      + [block(6, 6), block(6, 21), block(18, 18)]
                                      + [block(3, g + 0), block(3, g + 9), block(6, g + 9)])
        self.A[P_TB, V_TB] = _I3
        self.A[TH_BT, BG_T] = -_I3
        self.A[TH_GB, BG_B] = -_I3
        # noise inputs of Gn: acc_t, acc_b, gyr_t, gyr_b
        self.Gn[V_TB, 3:6] = -_I3
        self.Gn[TH_BT, 6:9] = -_I3
        self.Gn[TH_GB, 9:12] = -_I3
        nz = self.options.noise
        self.qn = self.qn_now = np.repeat([nz.acc_noise_density**2] * 2 + [nz.gyr_noise_density**2] * 2, 3)
        self.turn_density = float(turn_noise_density(1.0, nz))
        q = np.zeros(N_STATE)
        q[BG_T] = q[BG_B] = nz.gyr_bias_walk**2
        q[BA_T] = nz.acc_bias_walk**2
        walk = nz.earth_field_walk_uT * self.unit_per_uT
        q[9], q[11] = walk**2, walk**2             # B_g y: no process noise (gauge)
        self.q_walk = np.diag(q)
        self.eye = np.eye(N_STATE)
        self.dof_threshold = np.array([np.inf] + [chi2.ppf(self.options.mag_gate, d) for d in (1, 2, 3)])
        self.rel_threshold = chi2.ppf(self.options.mag_gate, 3)
        self.rejections = np.zeros(L, dtype=int)
        self.n_updates = 0
        self.Phi, self.Q, self.dt_lin, self.qn_lin = None, None, None, None
        self.n_rejecting = 0
        self.all_accepted = np.full(L, MAG_ACCEPTED, dtype=np.int8)
        self.no_status = np.zeros(L, dtype=np.int8)
        self.no_nis = np.full(L, np.nan)
        self.no_disturbed = np.zeros(L, dtype=bool)
        self.disturbed = self.no_disturbed
        self.mag_status, self.mag_nis = self.no_status, self.no_nis
        # x's entries subtracted from the columns of inputs.step: the biases, else an angle slot (always 0)
        self.step_bias = np.array([6] * 3 + list(range(21, 24)) + list(range(15, 18)) + list(range(12, 15)) + [6] * 7)
        nz = self.options.noise                    # magnetometer_sigma's coefficients, squared
        self.sig_floor2 = self.sig_floor2_default = self.sig_floor2_max = (nz.mag_noise_uT * self.unit_per_uT) ** 2
        t = self.inputs.time
        dt = float(np.median(np.diff(t))) if len(t) > 1 else 1.0
        self.noise_stride = max(1, int(round(1.0 / dt)))
        self.noise_window_n = max(MIN_NOISE_SAMPLES + 2, int(round(self.options.noise_window / dt)))
        self.sig_earth2, self.sig_magnet2 = nz.mag_earth_relative**2, nz.mag_magnet_relative**2
        self.sig_coef = np.array([[0.0], [self.sig_earth2]])   # [c_m^2 s^2, c_e^2], the first set per sample
        self.gap_pending_b = self.gap_pending_t = False
        self.n_gap_resets = 0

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
        self.R_bt, self.R_gb = np.array(R_bt, dtype=float), np.array(R_gb, dtype=float)
        self.lost = False
        for sl in (P_TB, TH_BT):
            P[sl, :] = 0.0
            P[:, sl] = 0.0
        P[P_TB, P_TB] = sigma_position**2 * _I3
        P[TH_BT, TH_BT] = sigma_angle**2 * _I3

    def _init_state(self, rec: Recording) -> None:
        o, inp = self.options, self.inputs
        n0 = min(o.init.n_samples, len(inp.time))
        st = initial_state(rec.base_acc[:n0], rec.target_acc[:n0], rec.mag[:n0], self.params, o.noise,
                           self.unit_per_uT, inp.mag_valid[:n0],
                           still=bool(inp.zupt[n0 - 1]), options=o.init,
                           saturated=np.where(inp.mag_valid[:n0].any(axis=0), 0, inp.mag_sat[n0 - 1]),
                           limit=inp.mag_limit)
        self.init = st
        # Without a fix the magnet is located when it shows (with too few axes for
        # one sample, over a window: fgtrack.acquisition).
        self.lost = not st.magnet_found
        self.last_attempt = -(10**9)
        self.bank = None
        self.p_hold = st.p_tb.copy()
        # While lost, a reading the visibility test passes may still hold the magnet's field:
        # one magnetometer's test is on the norm, which a field m perpendicular to the earth's
        # B changes by only |m|^2 / 2|B|, so |m| up to sqrt(2 snr sigma |B|) goes unseen. It is
        # that much noise on the earth-field-only model (with more magnetometers the test
        # compares them and bounds the field itself).
        earth_norm = self.setup.earth_field_uT * self.unit_per_uT
        sig = float(magnetometer_sigma(np.array([earth_norm, 0.0, 0.0]), np.zeros(3), o.noise, self.unit_per_uT))
        self.lost_var = 2.0 * o.init.visible_snr * sig * earth_norm if self.L == 1 else 0.0
        x = self.x
        x[P_TB], x[V_TB], x[B_G] = st.p_tb, st.v_tb, st.B_g
        self.R_bt, self.R_gb = st.R_bt.copy(), st.R_gb.copy()
        P = np.zeros((self.layout.n, self.layout.n))
        P[0:3, 0:3] = st.cov_pose[:3, :3]
        P[0:3, 6:9] = st.cov_pose[:3, 3:]
        P[6:9, 0:3] = st.cov_pose[3:, :3]
        P[6:9, 6:9] = st.cov_pose[3:, 3:]
        P[V_TB, V_TB] = st.sigma_velocity**2 * _I3
        sB = st.sigma_earth_field * np.linalg.norm(st.B_g)
        P[9, 9] = P[11, 11] = sB**2
        P[BG_T, BG_T] = P[BG_B, BG_B] = o.noise.gyr_bias_initial**2 * _I3
        P[BA_T, BA_T] = o.noise.acc_bias_initial**2 * _I3
        P[TH_GB, TH_GB] = st.cov_gb
        if self.layout.calibrate:
            i = np.arange(self.layout.cal.start, self.layout.n)
            P[i, i] = calibration_prior(self.setup) ** 2
            if not o.estimate_moment_scale:
                P[self.layout.moment_scale, self.layout.moment_scale] = 0.0
        self.P = P

    # ---------------------------------------------------------------- time update

    def propagate(self, k: int) -> None:
        """Time update from sample k-1 to k (state and covariance)."""
        x = self.x
        # Both samples' inputs, bias-corrected, their times and gap ages, as floats: one
        # subtraction (x's angle slots are zero: the columns without a bias take one).
        u0, u1 = (self.inputs.step[k - 1:k + 1] - x.take(self.step_bias)).tolist()
        dt = u1[12] - u0[12]                      # a Python float: numpy scalars are slow in float arithmetic
        pv = x[0:6].tolist()
        R_bt0 = self.R_bt
        # F is re-linearised every `relinearize_every` samples: it changes little in 17 ms.
        relin = self.Phi is None or k % self.options.relinearize_every == 0
        age_b, age_t = max(u0[13], u1[13]), max(u0[14], u1[14])
        hold = self.options.gap_hold_s
        coast_b, coast_t = age_b * dt > hold, age_t * dt > hold
        if coast_b or coast_t:
            relin = relin and not (coast_b and coast_t)
        out = _strapdown_core(pv[0:3], pv[3:6], R_bt0, self.R_gb, u0, u1, dt, self.full, relin)
        if coast_b or coast_t:
            # Held inputs no longer trusted: coast (see EkfOptions.gap_hold_s).
            x[P_TB] += x[V_TB] * dt
            x[V_TB] *= np.exp(-dt / self.options.gap_velocity_tau)
            if not coast_b:
                self.R_gb = out[3]
        else:
            x[0:6] = out[0] + out[1]              # p_tb, v_tb (lists)
            self.R_bt, self.R_gb = out[2], out[3]
        if relin:
            self._linearize(out[4], out[5], out[6], out[7])
            if self.turn_density:
                self.qn_now = self._turn_noise(out[6], out[7], out[5])
        qn = self.qn_now
        if age_b or age_t:
            qn = self._gap_noise([max(a, b) for a, b in zip(u0[15:19], u1[15:19])], dt)
        self._propagate_covariance(dt, qn, fresh=relin)

    def _turn_noise(self, w_t: list, w_b: list, Rf: list) -> np.ndarray:
        """Input noise densities (12,) with the gyroscopes' scale errors while turning at w_t, w_b [rad/s].

        :func:`fgtrack.models.noise.turn_noise_density` for the base
        gyroscope (the trunk's global orientation). The hand's term follows
        the relative rate ``w_t - R_bt^T w_b`` rather than ``w_t``: where the
        hand turns with the trunk (condition 2) the magnetometers hardly
        separate the relative orientation from their calibration, and
        loosening it there cost more than the drift it allows (condition 2,
        12 trials with 0.3 % simulated scale errors: 8.9 mm against 8.5 mm).
        """
        q = self.qn.copy()
        c = self.turn_density
        r0, r1, r2, r3, r4, r5, r6, r7, r8 = Rf
        b0, b1, b2 = w_b
        d0 = w_t[0] - (r0 * b0 + r3 * b1 + r6 * b2)
        d1 = w_t[1] - (r1 * b0 + r4 * b1 + r7 * b2)
        d2 = w_t[2] - (r2 * b0 + r5 * b1 + r8 * b2)
        q[6:9] += c * (d0 * d0 + d1 * d1 + d2 * d2)
        q[9:12] += c * (b0 * b0 + b1 * b1 + b2 * b2)
        return q

    def _gap_noise(self, sigma: list, dt: float) -> np.ndarray:
        """Input noise densities (12,) over an interval where IMU inputs are bridged.

        ``sigma`` is the bridge's error (base acc, base gyr, target acc, target
        gyr; :func:`fgtrack.bridging.bridge_error_sigma`). An input wrong by
        sigma over the interval dt adds ``sigma^2 dt^2`` of variance: a density
        of ``sigma^2 dt``.
        """
        s_fb, s_wb, s_ft, s_wt = sigma
        q = self.qn_now.copy()
        q[3:6] += s_fb * s_fb * dt
        q[9:12] += s_wb * s_wb * dt
        q[0:3] += s_ft * s_ft * dt
        q[6:9] += s_wt * s_wt * dt
        return q

    def _linearize(self, jac, Rf, w_t, w_b) -> None:
        """Fill the error dynamics A (24 x 24) and the noise input map G (24 x 12).

        A holds the relative acceleration's Jacobians ``jac`` (row-major lists
        from :func:`_strapdown_core`: w.r.t. p, v, θ_bt, b_gb; w.r.t. b_at it is
        ``-R_bt``, ``Rf`` being R_bt row-major) and the error-angle dynamics of
        :func:`fgtrack.models.kinematics.relative_angular_velocity`:
        ``dθ_bt' = -[w_t]x dθ_bt - db_gt + R_bt^T db_gb``, ``dθ_gb' = -[w_b]x dθ_gb - db_gb``.
        Gyroscope noise enters like the bias errors, accelerometer noise through
        R_bt (target) and -I (base). (The noise of the differenced base rates in
        the angular-acceleration term is left out: it is anti-correlated from
        sample to sample and does not accumulate.) A and G are views of one
        buffer, so every entry that changes is written by one ``put``.
        """
        d_p, d_v, d_th, d_bg = jac
        R_tb = Rf[0::3] + Rf[1::3] + Rf[2::3]
        t0, t1, t2 = w_t
        b0, b1, b2 = w_b
        r0, r1, r2, r3, r4, r5, r6, r7, r8 = Rf
        self.AG.put(self.lin_idx, [*d_p, *d_v, *d_th, -r0, -r1, -r2, -r3, -r4, -r5, -r6, -r7, -r8, *d_bg,
                                   0.0, t2, -t1, -t2, 0.0, t0, t1, -t0, 0.0, *R_tb,          # [-w_t]x, R_bt^T
                                   0.0, b2, -b1, -b2, 0.0, b0, b1, -b0, 0.0,                 # [-w_b]x
                                   *Rf, *d_bg, *R_tb])                                       # G

    def _propagate_covariance(self, dt: float, qn: np.ndarray, fresh: bool) -> None:
        """P <- Phi P Phi^T + Q with Phi = I + A dt + (A dt)^2 / 2 on the 24 kinematic states.

        ``Q = G diag(qn) G^T dt`` (first order). Phi and Q are reused while
        neither A, dt nor the noise changed. The calibration states are
        constant, so only their cross-covariances move.
        """
        if fresh or dt != self.dt_lin or qn is not self.qn_lin:
            Ad = self.A * dt
            self.Phi = self.eye + Ad + 0.5 * Ad.dot(Ad)
            self.PhiT = self.Phi.T.copy()
            self.Q = ((self.Gn * qn).dot(self.Gn.T) + self.q_walk) * dt
            self.dt_lin, self.qn_lin = dt, qn
        Phi, P = self.Phi, self.P
        if self.layout.calibrate:
            c = N_STATE
            Pk = P[:c]
            Pk[:] = Phi.dot(Pk)                   # the kinematic rows ...
            np.add(Pk[:, :c].dot(self.PhiT), self.Q, out=Pk[:, :c])     # ... then their columns
            P[c:, :c] = Pk[:, c:].T
        else:
            self.P = Phi @ P @ Phi.T + self.Q

    # ---------------------------------------------------------------- measurement update

    def _measure_mag_noise(self, k: int) -> None:
        """The magnetometer noise floor from the readings up to sample k (see ``EkfOptions.noise_window``)."""
        sigma = white_noise_sigma(self.mag_raw[max(0, k + 1 - self.noise_window_n):k + 1])
        sigma = sigma[np.isfinite(sigma)]
        if sigma.size:
            self.sig_floor2 = max(self.sig_floor2_default, float(sigma.max()) ** 2)
            self.sig_floor2_max = max(self.sig_floor2_max, self.sig_floor2)

    def update(self, k: int) -> None:
        """Joint MAG + ACC + ZUPT update at sample k, then the orientation update."""
        if self.adapt_noise and k % self.noise_stride == 0 and 2 * k >= self.noise_window_n:
            self._measure_mag_noise(k)
        inp = self.inputs
        use = self.use
        use[:] = False
        if self.lost:
            # Without a fix nothing measures the position: hold it (the paper's zero start) rather
            # than integrate biased accelerations for seconds, out of the volume and into its ZUPT.
            self.x[P_TB], self.x[V_TB] = self.p_hold, 0.0
        if inp.gap_end_b_list[k] or inp.gap_end_t_list[k]:
            self.gap_pending_b |= inp.gap_end_b_list[k]
            self.gap_pending_t |= inp.gap_end_t_list[k]
        if (self.gap_pending_b or self.gap_pending_t) and inp.mag_any_list[k]:
            self._reset_after_gap(k)
        visible = inp.visible_list[k]
        if visible and (self.lost or 2 * self.n_rejecting > self.L):
            self._try_reacquire(k)
        # While lost, a visible magnet would be modelled wrongly: no MAG then.
        use_mag = inp.mag_any_list[k] and not (self.lost and visible)
        if use_mag:
            self._fill_mag(k)
        else:
            self.mag_status, self.mag_nis = self.no_status, self.no_nis
        self._fill_acc(k)
        self.zupt_flag = inp.zupt_list[k] or not self._inside()
        if self.zupt_flag:
            self._fill_zupt()
        if self.bank is not None and self._step_bank(k):
            return
        m0 = self.m_mag
        if use_mag and not inp.mag_all_list[k]:
            use[:m0] = inp.mag_valid[k].ravel()
            idx = np.flatnonzero(use)              # the rows filled at this sample
        else:
            if use_mag:
                use[:m0] = True
            key = (use_mag, self.acc_b_used, self.acc_mode != ACC_NONE, self.zupt_flag)
            idx = self.idx_of.get(key)
            if idx is None:
                idx = self.idx_of[key] = np.flatnonzero(use)
        if idx.size == 0:
            return
        P = self.P
        Hs = self.H.take(idx, axis=0)
        HPs = Hs.dot(P)
        S = HPs.dot(Hs.T)
        S.reshape(-1)[:: idx.size + 1] += self.Rv.take(idx)      # S is a fresh C-contiguous array: a view
        r = self.r.take(idx)
        # Gates drop rows (rarely): mags first in idx, then acc and zupt rows.
        keep = None
        if use_mag:
            keep = self._gate_mags(k, S, idx)
        if self.acc_mode == ACC_RELATIVE:
            keep = self._gate_relative(S, idx, keep)
        if keep is not None:
            HPs, r = HPs[keep], r[keep]
            S = S[keep][:, keep]
            if not keep.any():
                return
        X = _solve_spd(S, HPs)                     # S^-1 H P, (m, n)
        dx = r.dot(X)
        D = HPs.T.dot(X)
        P = np.subtract(P, D, out=D)               # P - H^T S^-1 H P, in the fresh product's buffer
        self.n_updates += 1
        if self.n_updates % 8 == 0:
            P = 0.5 * (P + P.T)                   # rounding makes it drift from symmetric, slowly
        self.P = P
        self._inject(dx)

    def _inside(self) -> bool:
        """``self.volume.contains(p_tb)`` on floats (the same comparisons, without numpy's overhead)."""
        for p, c, h in zip(self.x[0:3].tolist(), self.volume_center, self.volume_half):
            if not abs(p - c) <= h:
                return False
        return True

    def _fill_mag(self, k: int) -> None:
        """MAG rows of H, r and R (model noise from :func:`magnetometer_sigma`)."""
        params = self.params_earth if self.lost else self.params
        s = params.moment_scale
        s1 = self.s1
        s1[0] = s
        MW, zl = _mag_products(self.x[P_TB], self.R_bt, self.R_gb, self.x[B_G], params, self.mag_const, s1)
        Hm, lay = self.Hm, self.layout
        self.Hm_state[:] = MW[:, :, :N_STATE]       # MW's first columns are laid out like the state
        if self.lost:
            # No fix: the magnet's terms are unknown, the earth field's are kept.
            Hm[:, :, P_TB] = 0.0
            Hm[:, :, TH_BT] = 0.0
        if lay.calibrate:
            # d y_li / d A_l[i, j] = (R_bl^T z_l)_j: the only non-zero entries of the calibration block.
            self.H_cal[:] = zl[:, None, :]
            self.Hm_ms[:] = 0.0 if self.lost else MW[:, :, _W_DS:_W_DS + 1]
        # magnetometer_sigma(earth, magnet)^2 from the squared norms of MW's last two columns
        sq = MW[:, :, _W_DS:]
        coef = self.sig_coef
        coef[0, 0] = self.sig_magnet2 * s * s
        np.add((sq * sq).sum(axis=1).dot(coef), self.sig_floor2, out=self.Rv_mag)
        if self.lost:
            self.Rv_mag += self.lost_var
        np.subtract(self.inputs.mag[k], sq @ s1, out=self.r_mag)

    def _gate_mags(self, k: int, S: np.ndarray, idx: np.ndarray):
        """Chi-square gate per magnetometer on its valid axes.

        ``S`` is the innovation covariance of the rows ``idx`` (the mags' valid
        axes first). A magnetometer rejected ``mag_recover`` times in a row is
        used with its noise inflated by ``d^2 / threshold`` (S updated in
        place). Returns None when every row stays, else a boolean mask of the
        rows of ``idx`` to keep.
        """
        inp, L, m0 = self.inputs, self.L, self.m_mag
        complete = inp.mag_all_list[k]
        if complete:
            blocks = S.take(self.block_idx_of[idx.size])                  # (L, 3, 3)
            r = self.r_mag
            thr = self.dof_threshold[3]
        else:
            # Scatter the valid axes back to (L, 3); missing axes: zero residual, identity in S.
            valid = inp.mag_valid[k]
            nv = int(valid.sum())
            full = np.zeros((m0, m0))
            full[np.ix_(valid.ravel(), valid.ravel())] = S[:nv, :nv]
            full[np.diag_indices(m0)] += ~valid.ravel()
            blocks = full.reshape(L, 3, L, 3)[np.arange(L), :, np.arange(L), :]
            r = np.where(valid, self.r_mag, 0.0)
            dof = valid.sum(axis=1)
            thr = self.dof_threshold[dof]
        d2 = (_solve1(blocks, r, signature="dd->d") * r).sum(axis=1)      # r^T B^-1 r per magnetometer
        if complete and self.n_rejecting == 0 and max(d2.tolist()) <= thr:
            # The common case: every magnetometer present and consistent.
            self.mag_status, self.mag_nis = self.all_accepted, d2
            self.disturbed = self.no_disturbed
            return None
        ok = d2 <= thr
        present = np.full(L, True) if complete else dof > 0
        # A magnetometer that fails while the others agree with the state is
        # itself inconsistent (a local disturbance): it stays rejected and is
        # not counted towards the recovery, which is for a wrong state (most
        # magnetometers failing).
        passed = ok & present
        n_passed, n_present = int(np.count_nonzero(passed)), int(np.count_nonzero(present))
        others_ok = n_passed - passed
        others = n_present - present
        disturbed = present & ~ok & (others_ok >= 2) & (2 * others_ok >= others)
        self.disturbed = disturbed
        self.rejections = np.where(ok | ~present | disturbed, 0, self.rejections + 1)
        self.n_rejecting = int(np.count_nonzero(self.rejections >= self.options.mag_recover))
        # Without a fix a rejection is the magnet's field, not a wrong state: forcing the
        # earth-field-only model onto it would corrupt the earth field and calibration.
        inflate = present & ~ok & ~disturbed & (self.rejections >= self.options.mag_recover) & (not self.lost)
        self.mag_status = np.where(ok & present, MAG_ACCEPTED, np.where(inflate, MAG_INFLATED,
                                   np.where(present, MAG_REJECTED, MAG_UNUSED))).astype(np.int8)
        self.mag_nis = np.where(present, d2, np.nan)
        # Rows of idx that belong to each magnetometer (idx holds its valid axes in order).
        owner = np.full(idx.size, -1)
        is_mag = idx < m0
        owner[is_mag] = idx[is_mag] // 3
        thr = np.broadcast_to(thr, (L,))
        for l in np.flatnonzero(inflate):
            rows = np.flatnonzero(owner == l)
            extra = (d2[l] / thr[l] - 1.0) * self.Rv.take(idx[rows])
            S[rows, rows] += extra
        keep_mag = ok | inflate
        return np.where(is_mag, keep_mag[np.maximum(owner, 0)], True)

    def _gate_relative(self, S: np.ndarray, idx: np.ndarray, keep):
        """Drop the relative accelerometer rows when their innovation fails the gate.

        Its gates on norms and rates admit samples where the hand still
        accelerates relative to the trunk; those show as outliers here.
        """
        t0 = self.m_mag + 3
        rows = np.flatnonzero((idx >= t0) & (idx < t0 + 3))
        r = self.r[t0:t0 + 3]
        if r @ np.linalg.solve(S[np.ix_(rows, rows)], r) <= self.rel_threshold:
            return keep
        self.acc_mode = ACC_NONE
        keep = np.ones(idx.size, dtype=bool) if keep is None else keep
        keep[rows] = False
        return keep

    def _saturation(self, k: int) -> dict:
        """PoseFit keywords for sample k's saturated axes."""
        inp = self.inputs
        if not inp.sat_any_list[k]:
            return {}
        return {"saturated": inp.mag_sat[k], "limit": inp.mag_limit}

    def _try_reacquire(self, k: int) -> None:
        """Locate the magnet by the multi-start fit at sample k and restart the pose from it.

        The orientations and earth field are the filter's; the fit frees the
        position and the hand's heading about the vertical (only the position
        with one magnetometer). Used when the filter has no fix yet, or when a
        big error has the gates rejecting most magnetometers: the fit then
        replaces the state only if it explains the readings better.
        """
        if k - self.last_attempt < self.options.reacquire_interval:
            return
        self.last_attempt = k
        inp, o = self.inputs, self.options
        valid = inp.mag_valid[k]
        B_b = self.R_gb.T @ self.x[B_G]
        R_gt = self.R_gb @ self.R_bt
        if np.count_nonzero(valid) < 6:
            # One sample cannot locate the magnet: over a window, by a bank of copies.
            if self.bank is None:
                fit = PoseFit(inp.mag[k], valid, self.R_gb, R_gt, self.params, o.noise, self.unit_per_uT,
                              fit_heading=False, B_b=B_b, orientation_sigma=self._tilt_sigma(R_gt.T @ np.array([0.0, 0.0, 1.0])),
                              **self._saturation(k))
                self.bank = acquisition.start_bank(self, k, fit)
            return
        fit = PoseFit(inp.mag[k], valid, self.R_gb, R_gt, self.params, o.noise, self.unit_per_uT,
                      fit_heading=np.count_nonzero(valid) >= 6, B_b=B_b,
                      orientation_sigma=self._tilt_sigma(R_gt.T @ np.array([0.0, 0.0, 1.0])), **self._saturation(k))
        res = solve_pose_fit(fit, o.init)
        if res is None or not res.found(o.init):
            return
        if not self.lost:
            y_now, _, sig = fit.predict(self.x[P_TB], 0.0, B_b)
            cost_now = np.sum(((inp.mag[k] - y_now) / sig[:, None])[valid] ** 2)
            if cost_now <= 2.0 * res.cost + 10.0:
                return
        self._reset_pose(res.p_tb, res.R_bt, pose_covariance(res.cov_pose, o.init))
        self.lost = False

    def _step_bank(self, k: int) -> bool:
        """Advance the acquisition bank through sample k; True if the filter adopted a copy (k done)."""
        res = self.bank.step(k)
        if res is None:
            return False
        self.bank, self.last_attempt = None, k
        if res is False:
            return False
        acquisition.adopt(self, res)
        return True

    def _reset_after_gap(self, k: int) -> None:
        """Re-determine what the data at sample k can after a long IMU gap (see ``EkfOptions.gap_reset_s``).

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
        inp, o = self.inputs, self.options
        base = self.gap_pending_b
        self.gap_pending_b = self.gap_pending_t = False
        self.n_gap_resets += 1
        valid, y = inp.mag_valid[k], inp.mag[k]
        f_b, f_t = inp.f_b[k], inp.f_t[k]
        g = self.gravity

        def tilt_sigma(f):
            return float(np.hypot(o.gap_tilt_floor, o.gap_tilt_factor * abs(np.linalg.norm(f) - g) / g))

        sig_b, sig_t = tilt_sigma(f_b), tilt_sigma(f_t)
        R_tilt_t = tilt_rotation(f_t)
        n_valid = int(np.count_nonzero(valid))
        if base:
            R_tilt_b = tilt_rotation(f_b)
            B_b = None
            if n_valid >= 9:
                fit = PoseFit(y, valid, R_tilt_b, R_tilt_t, self.params, o.noise, self.unit_per_uT,
                              orientation_sigma=sig_t, **self._saturation(k))
                res = solve_pose_fit(fit, o.init)
                if res is not None and res.found(o.init):
                    B_b = res.B_b
            if B_b is None:
                full = valid.all(axis=1)
                B_b = earth_field_b(y, self.params, full) if full.any() else self.R_gb.T @ self.x[B_G]
            self.R_gb = _wahba(np.array([[0.0, 0.0, 1.0], self.x[B_G]]), np.array([f_b, B_b]),
                               np.array([1.0 / sig_b**2, 1.0 / np.deg2rad(2.0) ** 2]))
            P = self.P
            P[TH_GB, :] = 0.0
            P[:, TH_GB] = 0.0
            P[TH_GB, TH_GB] = (sig_b**2 + o.init.sigma_angle**2) * _I3
        B_b = self.R_gb.T @ self.x[B_G]
        res = None
        if n_valid >= 6:
            fit = PoseFit(y, valid, self.R_gb, R_tilt_t, self.params, o.noise, self.unit_per_uT,
                          B_b=B_b, orientation_sigma=sig_t, **self._saturation(k))
            res = solve_pose_fit(fit, o.init)
        if res is not None and res.found(o.init) and n_valid >= 6:
            cov = pose_covariance(res.cov_pose, o.init)
            cov[3:, 3:] += sig_t**2 * _I3
            self._reset_pose(res.p_tb, res.R_bt, cov)
            self.lost = False
        elif n_valid < 6 and not self.lost:
            # One sample leaves a family of poses (fgtrack.acquisition): the coasted pose, its
            # covariance grown over the gap, is the better start; a bank takes over if it is wrong.
            pass
        else:
            cov = np.diag([o.init.sigma_position_lost**2] * 3 + [o.init.sigma_relative_heading_lost**2] * 3)
            self._reset_pose(self.x[P_TB].copy(), self.R_bt, cov)
            self.lost = True
            self.last_attempt = -(10**9)
            self.bank = None
            self.p_hold = self.x[P_TB].copy()

    def _tilt_sigma(self, axis: np.ndarray) -> float:
        """1-sigma [rad] of R_bt's error angle perpendicular to ``axis`` (frame t), per axis."""
        C = self.P[TH_BT, TH_BT]
        return float(np.sqrt(max(np.trace(C) - axis @ C @ axis, 0.0) / 2.0))

    def _reset_pose(self, p: np.ndarray, R_bt: np.ndarray, cov_pose: np.ndarray) -> None:
        """Restart position, velocity and relative orientation with a new covariance (uncorrelated)."""
        self.x[P_TB], self.x[V_TB], self.R_bt = p, 0.0, R_bt.copy()
        P = self.P
        for sl in (P_TB, V_TB, TH_BT):
            P[sl, :] = 0.0
            P[:, sl] = 0.0
        P[P_TB, P_TB] = cov_pose[:3, :3]
        P[P_TB, TH_BT] = cov_pose[:3, 3:]
        P[TH_BT, P_TB] = cov_pose[3:, :3]
        P[TH_BT, TH_BT] = cov_pose[3:, 3:]
        P[V_TB, V_TB] = self.options.init.sigma_velocity_moving**2 * _I3
        self.rejections[:] = 0
        self.n_rejecting = 0

    def _fill_acc(self, k: int) -> None:
        """ACC rows: base inclination; target inclination or the relative model."""
        inp, x = self.inputs, self.x
        t = slice(self.m_mag + 3, self.m_mag + 6)
        H, r, Rv, use = self.H, self.r, self.Rv, self.use
        self.acc_mode = ACC_NONE
        self.acc_b_used = inp.inc_b_list[k]
        if self.acc_b_used:
            h, H_gb, _ = _inclination_rows(self.R_gb, self.gravity)
            Hb, rb, Rvb, useb = self.acc_b_views
            Hb[:] = H_gb                           # the only non-zero block of these rows
            np.subtract(inp.f_b[k], h, out=rb)
            Rvb[:] = inp.sigma_inc_b[k] ** 2
            useb[:] = True
        if inp.relative_list[k]:
            h, H_bt, H_b = relative_accelerometer_model(self.R_bt, inp.f_b[k], x[BA_T], jacobians=True)
            H[t, TH_GB] = 0.0
            H[t, TH_BT] = H_bt
            H[t, BA_T] = H_b
            r[t] = inp.f_t[k] - h
            Rv[t] = self.options.relative_sigma**2
            self.acc_mode = ACC_RELATIVE
            use[t] = True
        elif inp.inc_t_list[k]:
            h, H_gb, H_bt = _inclination_rows(self.R_gb, self.gravity, self.R_bt, x[BA_T])
            Ht_gb, Ht_bt, Ht_ba, rt, Rvt, uset = self.acc_t_views
            Ht_gb[:] = H_gb
            Ht_bt[:] = H_bt
            Ht_ba[:] = _I3                         # inclination_model's H_bias
            np.subtract(inp.f_t[k], h, out=rt)
            Rvt[:] = inp.sigma_inc_t[k] ** 2
            self.acc_mode = ACC_INCLINATION
            uset[:] = True

    def _fill_zupt(self) -> None:
        """ZUPT rows: v_tb = 0 (their H and R are constant, written by _allocate)."""
        i = self.zupt_rows
        np.negative(zero_velocity_model(self.x[V_TB]), out=self.r[i])
        self.use[i] = True

    def _inject(self, dx: np.ndarray) -> None:
        """Orientation update (eq. 3-4): correct the nominal state, reset the error state.

        The reset ``dθ <- dθ - dθ̂`` seen from the corrected rotation has the
        Jacobian ``I - [dθ̂]x / 2`` (first order), applied to P's angle rows
        and columns when the correction exceeds 1 mrad (below, it changes P by
        less than its rounding over a few samples).
        """
        x = self.x
        x += dx * self.inject_mask                # vectors, biases and calibration in one go
        if self.lost:
            x[P_TB], x[V_TB] = self.p_hold, 0.0   # held (see update): nothing measures them
        dl = dx[6:21].tolist()
        d_bt, d_gb = dl[0:3], dl[12:15]           # TH_BT, TH_GB
        self.R_bt = self.R_bt.dot(exp_so3_floats(*d_bt))
        self.R_gb = self.R_gb.dot(exp_so3_floats(*d_gb))
        if self.layout.calibrate:
            self.params.moment_scale = x.item(self.ms_slice.start)
        P = self.P
        for sl, d in ((TH_BT, d_bt), (TH_GB, d_gb)):
            if d[0] * d[0] + d[1] * d[1] + d[2] * d[2] > 1e-6:
                G = _I3 - 0.5 * _skew3(*d)
                P[sl] = G.dot(P[sl])
                P[:, sl] = P[:, sl].dot(G.T)


def _rel_acc(p, v, R, ft, fb, w, wd, full):
    """:func:`fgtrack.models.kinematics.relative_acceleration` on floats (lists; R row-major), one sample."""
    r00, r01, r02, r10, r11, r12, r20, r21, r22 = R
    a0 = r00 * ft[0] + r01 * ft[1] + r02 * ft[2] - fb[0]
    a1 = r10 * ft[0] + r11 * ft[1] + r12 * ft[2] - fb[1]
    a2 = r20 * ft[0] + r21 * ft[1] + r22 * ft[2] - fb[2]
    if full:
        w0, w1, w2 = w
        p0, p1, p2 = p
        v0, v1, v2 = v
        d0, d1, d2 = wd
        q0, q1, q2 = w1 * p2 - w2 * p1, w2 * p0 - w0 * p2, w0 * p1 - w1 * p0          # w x p
        a0 -= 2.0 * (w1 * v2 - w2 * v1) + (d1 * p2 - d2 * p1) + (w1 * q2 - w2 * q1)
        a1 -= 2.0 * (w2 * v0 - w0 * v2) + (d2 * p0 - d0 * p2) + (w2 * q0 - w0 * q2)
        a2 -= 2.0 * (w0 * v1 - w1 * v0) + (d0 * p1 - d1 * p0) + (w0 * q1 - w1 * q0)
    return a0, a1, a2


def _strapdown_single(p, v, R_bt, R_gb, u0: ImuPair, u1: ImuPair, dt: float, full: bool, jacobians: bool):
    """:func:`fgtrack.models.kinematics.strapdown_step` for one sample in scalar arithmetic.

    The same integration rule; numpy's per-call overhead dominates these 3-vector
    operations, so they are done on Python floats (tested against strapdown_step).
    """
    out = _strapdown_lists(p.tolist(), v.tolist(), R_bt, R_gb, u0.f_b.tolist(), u0.w_b.tolist(), u0.f_t.tolist(),
                           u0.w_t.tolist(), u1.f_b.tolist(), u1.w_b.tolist(), u1.f_t.tolist(), u1.w_t.tolist(),
                           dt, full, jacobians)
    return (np.array(out[0]), np.array(out[1])) + out[2:]


def _strapdown_lists(pl, vl, R_bt, R_gb, fb0, wb0, ft0, wt0, fb1, wb1, ft1, wt1, dt, full, jacobians):
    """:func:`_strapdown_single` with the vectors given as lists of three floats.

    Returns p and v as lists too, the Jacobians as :class:`AccelerationJacobians`.
    """
    out = _strapdown_core(pl, vl, R_bt, R_gb, fb0 + wb0 + ft0 + wt0, fb1 + wb1 + ft1 + wt1, dt, full, jacobians)
    if not jacobians:
        return out[:4]
    d_p, d_v, d_theta, d_bg = (np.array(j).reshape(3, 3) for j in out[4])
    return out[:4] + (AccelerationJacobians(p=d_p, v=d_v, theta_bt=d_theta, target_acc_bias=-R_bt,
                                            base_gyr_bias=d_bg),)


_ZERO9 = [0.0] * 9


def _strapdown_core(pl, vl, R_bt, R_gb, u0, u1, dt, full, jacobians):
    """The filter's strapdown step on floats: ``u0``, ``u1`` are the bias-corrected inputs of both samples.

    ``u`` lists ``f_b, w_b, f_t, w_t`` (12 floats, more are ignored). Returns
    ``p1, v1`` (lists), ``R_bt1, R_gb1`` (arrays), and with ``jacobians`` the
    relative acceleration's Jacobians w.r.t. p, v, θ_bt and b_gb as row-major
    lists of 9 floats (w.r.t. b_at it is ``-R_bt``), R_bt the same way and the
    mean rates w_t, w_b over the interval (bias-corrected).
    """
    fb0, wb0, ft0, wt0 = u0[0:3], u0[3:6], u0[6:9], u0[9:12]
    fb1, wb1, ft1, wt1 = u1[0:3], u1[3:6], u1[6:9], u1[9:12]
    # unrolled: list comprehensions cost more than the arithmetic here
    a0_, a1_, a2_ = wb0
    b0_, b1_, b2_ = wb1
    wd = [(b0_ - a0_) / dt, (b1_ - a1_) / dt, (b2_ - a2_) / dt]
    wbm = [0.5 * (a0_ + b0_), 0.5 * (a1_ + b1_), 0.5 * (a2_ + b2_)]
    wtm = [0.5 * (wt0[0] + wt1[0]), 0.5 * (wt0[1] + wt1[1]), 0.5 * (wt0[2] + wt1[2])]
    h = 0.5 * dt
    R_gb1 = R_gb.dot(exp_so3_floats(dt * wbm[0], dt * wbm[1], dt * wbm[2]))
    r00, r01, r02, r10, r11, r12, r20, r21, r22 = R = R_bt.ravel().tolist()
    # relative rate w_t - R_bt^T w_b at the start, then at the midpoint with R predicted there
    x0, x1, x2 = wb0
    e = exp_so3_list(h * (wt0[0] - (r00 * x0 + r10 * x1 + r20 * x2)),
                     h * (wt0[1] - (r01 * x0 + r11 * x1 + r21 * x2)),
                     h * (wt0[2] - (r02 * x0 + r12 * x1 + r22 * x2)))
    # R_mid^T w_bm with R_mid = R_bt Exp(.): Exp(.)^T (R_bt^T w_bm), on floats
    x0, x1, x2 = wbm
    c0, c1, c2 = r00 * x0 + r10 * x1 + r20 * x2, r01 * x0 + r11 * x1 + r21 * x2, r02 * x0 + r12 * x1 + r22 * x2
    R_bt1 = R_bt.dot(exp_so3_floats(dt * (wtm[0] - (e[0] * c0 + e[3] * c1 + e[6] * c2)),
                                    dt * (wtm[1] - (e[1] * c0 + e[4] * c1 + e[7] * c2)),
                                    dt * (wtm[2] - (e[2] * c0 + e[5] * c1 + e[8] * c2))))
    a0 = a00, a01, a02 = _rel_acc(pl, vl, R, ft0, fb0, wb0, wd, full)
    p0_, p1_, p2_ = pl
    v0_, v1_, v2_ = vl
    hdt2 = 0.5 * dt * dt
    pp = [p0_ + dt * v0_ + hdt2 * a00, p1_ + dt * v1_ + hdt2 * a01, p2_ + dt * v2_ + hdt2 * a02]
    vp = [v0_ + dt * a00, v1_ + dt * a01, v2_ + dt * a02]
    a10, a11, a12 = _rel_acc(pp, vp, R_bt1.ravel().tolist(), ft1, fb1, wb1, wd, full)
    c = dt * dt / 6.0
    p1 = [p0_ + dt * v0_ + c * (2.0 * a00 + a10), p1_ + dt * v1_ + c * (2.0 * a01 + a11),
          p2_ + dt * v2_ + c * (2.0 * a02 + a12)]
    v1 = [v0_ + h * (a00 + a10), v1_ + h * (a01 + a11), v2_ + h * (a02 + a12)]
    if not jacobians:
        return p1, v1, R_bt1, R_gb1
    # With [a]x [b]x = b a^T - (a.b) I:  d_theta = -R [f]x (columns R (e_j x f) ...)
    f0, f1, f2 = ft0
    d_theta = [r02 * f1 - r01 * f2, r00 * f2 - r02 * f0, r01 * f0 - r00 * f1,
               r12 * f1 - r11 * f2, r10 * f2 - r12 * f0, r11 * f0 - r10 * f1,
               r22 * f1 - r21 * f2, r20 * f2 - r22 * f0, r21 * f0 - r20 * f1]
    if full:
        w0, w1, w2 = wb0
        d0, d1, d2 = wd
        n2 = w0 * w0 + w1 * w1 + w2 * w2
        d_p = [n2 - w0 * w0, d2 - w0 * w1, -d1 - w0 * w2,       # -([wd]x + w w^T - |w|^2 I)
               -d2 - w1 * w0, n2 - w1 * w1, d0 - w1 * w2,
               d1 - w2 * w0, -d0 - w2 * w1, n2 - w2 * w2]
        d_v = [0.0, 2.0 * w2, -2.0 * w1, -2.0 * w2, 0.0, 2.0 * w0, 2.0 * w1, -2.0 * w0, 0.0]   # [-2w]x
        p0, p1_, p2 = pl
        q = [w1 * p2 - w2 * p1_, w2 * p0 - w0 * p2, w0 * p1_ - w1 * p0]
        c0, c1, c2 = [2.0 * a + b for a, b in zip(vl, q)]
        wp = w0 * p0 + w1 * p1_ + w2 * p2
        d_bg = [wp - p0 * w0, c2 - p0 * w1, -c1 - p0 * w2,      # -([c]x + p w^T - (w.p) I)
                -c2 - p1_ * w0, wp - p1_ * w1, c0 - p1_ * w2,
                c1 - p2 * w0, -c0 - p2 * w1, wp - p2 * w2]
    else:
        d_p = d_v = d_bg = _ZERO9
    return p1, v1, R_bt1, R_gb1, (d_p, d_v, d_theta, d_bg), R, wtm, wbm


def _inclination_rows(R_gb, gravity: float, R_bt=None, bias=None):
    """:func:`inclination_model` with jacobians for one sample: ``h, H_gb, H_bt`` (H_bias is I).

    ``R^T (0, 0, g)`` is g times R's last row; fewer numpy calls (tested against the model).
    """
    g_x = gravity * (R_gb[2] if R_bt is None else R_gb[2].dot(R_bt))
    S = _skew3(*g_x.tolist())
    if R_bt is None:
        return g_x, S, None
    return g_x + bias, S.dot(R_bt.T), S


def _skew3(x: float, y: float, z: float) -> np.ndarray:
    return np.array([0.0, -z, y, z, 0.0, -x, -y, x, 0.0]).reshape(3, 3)


#: Columns of :func:`_mag_products`' work buffer ``W`` and of its product ``MW``: the first 24 are
#: laid out like the kinematic error state (so they are H's magnetometer rows as they stand), then
#: the dipole's field gradient J, the field per unit moment scale and the earth-field part.
_W_J, _W_DS, _W_EARTH, _W_COLS = slice(24, 27), 27, 28, 29


def _mag_linear_map() -> np.ndarray:
    """(18, 20): from the entries of ``r [r, m]^T`` (row-major, (3, 6)) to those of
    ``3 r r^T - (r.r) I`` (9), ``r.r``, ``r m^T + m r^T + (r.m) I`` (9) and ``r.m``."""
    T = np.zeros((3, 6, 20))
    for i in range(3):
        for j in range(3):
            T[i, j, 3 * i + j] += 3.0                  # 3 r_i r_j
            T[i, 3 + j, 10 + 3 * i + j] += 1.0         # r_i m_j
            T[j, 3 + i, 10 + 3 * i + j] += 1.0         # m_i r_j
        T[i, i, 9] = T[i, 3 + i, 19] = 1.0            # traces
        for a in range(3):
            T[i, i, 4 * a] -= 1.0                      # - (r.r) delta_ab
            T[i, 3 + i, 10 + 4 * a] += 1.0             # + (r.m) delta_ab
    return T.reshape(18, 20)


_MAG_T = _mag_linear_map()


def _mag_constants(params: MagneticParams) -> tuple:
    """The parts of :func:`_mag_products` that do not change while the filter runs (geometry of the setup).

    ``C = [m_t, pos, -[pos]x, -[m_t]x]`` (3, 8): one product ``R_bt @ C`` rotates them all;
    ``W`` (L, 3, 29) is the work buffer of the right-hand sides that the calibration maps multiply
    (its columns of states the field does not depend on stay zero).
    """
    R_bl = np.ascontiguousarray(params.mag_rotation, dtype=float)
    m_t = params.magnet_rotation @ params.magnet_moment
    pos = np.asarray(params.magnet_position, dtype=float)
    C = np.concatenate([m_t[:, None], pos[:, None], -skew(pos), -skew(m_t)], axis=1)
    L = len(R_bl)
    W = np.zeros((L, 3, _W_COLS))
    views = tuple(W[:, :, c] for c in (_W_J, P_TB, TH_BT, B_G, TH_GB, _W_DS, _W_EARTH, slice(_W_DS, None)))
    # (3 L, .) views of the blocks that multiply one matrix shared by all magnetometers (2-D products)
    flat = tuple(v.reshape(3 * L, -1) for v in (views[0], views[1], views[2], views[5]))
    R_blT = np.ascontiguousarray(np.swapaxes(R_bl, -1, -2))
    R_blT_diag = np.zeros((3 * L, 3 * L))          # block diagonal: all R_bl^T W_l in one 2-D product
    for l in range(L):
        R_blT_diag[3 * l:3 * l + 3, 3 * l:3 * l + 3] = R_blT[l]
    return (R_bl, R_blT, C, np.asarray(params.mag_position, dtype=float), W, views, np.zeros((L, 6)), flat,
            R_blT_diag)


def _mag_rows(p, R_bt, R_gb, B_g, params: MagneticParams, const: tuple | None = None):
    """:func:`magnetometer_model` for one sample with the Jacobians the filter uses only.

    Returns ``y`` (L, 3), its earth-field part, the Jacobians w.r.t. p_tb,
    dθ_bt, dθ_gb, B_g (L, 3, 3) each and the moment scale (L, 3, 1), and
    ``R_bl^T z_l`` (L, 3), which the calibration entries multiply.
    ``const`` is :func:`_mag_constants` of ``params`` (computed here if None).
    """
    MW, zl = _mag_products(p, R_bt, R_gb, B_g, params, const)
    s = params.moment_scale
    earth = MW[:, :, _W_EARTH]
    y = earth + s * MW[:, :, _W_DS]
    return (y, earth, MW[:, :, P_TB], MW[:, :, TH_BT], MW[:, :, TH_GB], MW[:, :, B_G],
            MW[:, :, _W_DS:_W_DS + 1], zl)


def _mag_products(p, R_bt, R_gb, B_g, params: MagneticParams, const: tuple | None = None, s1=None):
    """The core of :func:`_mag_rows`: ``M_l @ W_l`` with ``M_l = A_l R_bl^T``, for every magnetometer.

    (2-D products use ``ndarray.dot``: the same BLAS call as ``@`` at half its call overhead.)

    ``W_l`` has, in the columns of the error state, ``G`` (d/dp_tb),
    ``-(G [pm]x + J [m_b]x)`` rotated (d/dθ_bt), ``R_gb^T`` (d/dB_g) and
    ``[B_b]x`` (d/dθ_gb), zeros elsewhere, then ``J``, ``J m_t`` (d/ds) and
    ``B_b`` (columns ``_W_J``, ``_W_DS``, ``_W_EARTH``). Returns that
    (L, 3, 29) product and ``zl = R_bl^T z_l`` (L, 3). Written for few numpy
    calls: their overhead, not the arithmetic, is the cost at these sizes.
    ``s1`` is ``[moment_scale, 1]`` if the caller has it as an array.
    """
    if const is None:
        const = _mag_constants(params)
    R_bl, R_blT, C, mag_pos, W, (W_J, W_p, W_bt, W_B, W_gb, W_ds, W_earth, W_tail), V, flat, R_blT_diag = const
    J2, G2, W_bt2, W_ds2 = flat
    L = len(mag_pos)
    k, s = params.field_scale, params.moment_scale
    RC = R_bt.dot(C)
    m_tb = RC[:, 0]
    r = (p + RC[:, 1]) - mag_pos                                      # (L, 3)
    B_b = B_g.dot(R_gb)
    # J = k/rho^5 (3 r r^T - rho^2 I), G = dJm/dr = 3k/rho^5 (r.m I + r m^T + m r^T - 5 r.m/rho^2 r r^T):
    # both are linear in the entries of r [r, m_b]^T but for scalar factors, so one product with the
    # constant _MAG_T gives 3 r r^T - rho^2 I, rho^2, r m^T + m r^T + r.m I and r.m at once.
    V[:, 3:] = s * m_tb                                              # m_b, in every row
    V[:, :3] = r
    O = r[:, :, None] * V[:, None, :]                                 # (L, 3, 6): r r^T | r m_b^T
    T = O.reshape(-1, 18).dot(_MAG_T)                                 # (L, 20)
    rho2, rm = T[:, 9:10], T[:, 19:20]
    inv5 = k * rho2**-2.5                                             # (L, 1)
    J = np.multiply(T[:, 0:9].reshape(-1, 3, 3), inv5[:, :, None], out=W_J)
    G = T[:, 10:19].reshape(-1, 3, 3) + ((-5.0 * rm) / rho2)[:, :, None] * O[:, :, 0:3]
    G = np.multiply(G, (3.0 * inv5)[:, :, None], out=W_p)
    # d y / d θ_bt = -M (G [pm]x + J [m_b]x) R_bt, with skew(R a) R = R skew(a)
    np.add(G2.dot(RC[:, 2:5]), J2.dot(s * RC[:, 5:8]), out=W_bt2)
    b0, b1, b2 = B_b.tolist()
    W_B[:] = R_gb.T
    W_gb[:] = [[0.0, -b2, b1], [b2, 0.0, -b0], [-b1, b0, 0.0]]        # [B_b]x
    W_ds2[:, 0] = J2.dot(m_tb)                                        # field per unit scale
    W_earth[:] = B_b
    RW = R_blT_diag.dot(W.reshape(3 * L, _W_COLS))                    # (3 L, 29)
    MW = params.calibration @ RW.reshape(L, 3, _W_COLS)               # (L, 3, 29)
    zl = RW[:, _W_DS:].dot((s, 1.0) if s1 is None else s1).reshape(L, 3)   # R_bl^T (B_b + s J m_t)
    return MW, zl


def _wahba(v: np.ndarray, u: np.ndarray, w: np.ndarray) -> np.ndarray:
    """The rotation R minimising ``sum_i w_i |v_i/|v_i| - R u_i/|u_i||^2`` (SVD solution), (3, 3)."""
    vn = v / np.linalg.norm(v, axis=1, keepdims=True)
    un = u / np.linalg.norm(u, axis=1, keepdims=True)
    U, _, Vt = np.linalg.svd((w[:, None] * vn).T @ un)
    D = np.diag([1.0, 1.0, np.linalg.det(U) * np.linalg.det(Vt)])
    return U @ D @ Vt


def _solve_spd(S: np.ndarray, B: np.ndarray) -> np.ndarray:
    """``S^-1 B`` for the (symmetric positive definite, well scaled) innovation covariance.

    Through the explicit inverse from the Cholesky factor, ``S^-1 = U^-1 U^-T``:
    for these sizes (m <= 21) LAPACK's solvers cost several times that and a
    product, their fixed overheads dominating (and the LU inverse twice the
    Cholesky one). If S is not numerically positive definite, the LU inverse.
    """
    U, info = _potrf(S, lower=0, clean=1)         # S is symmetric: its C order is the Fortran order of S^T = S
    if info == 0:
        Ui, info = _trtri(U, lower=0)
        if info == 0:
            return Ui.dot(Ui.T).dot(B)
    return _inv(S, signature="d->d").dot(B)


@dataclass(frozen=True)
class StateLayout:
    """Where each part of the error state sits.

    The 24 kinematic states (module docstring) come first; with calibration
    follow ``9 L`` entries of the residual calibration maps ``A_l`` (row-major,
    magnetometer by magnetometer) and the magnet's moment scale.
    """

    n_mag: int
    calibrate: bool

    @property
    def cal(self) -> slice:
        return slice(N_STATE, N_STATE + 9 * self.n_mag)

    @property
    def moment_scale(self) -> slice:
        i = N_STATE + 9 * self.n_mag
        return slice(i, i + 1)

    @property
    def n(self) -> int:
        return N_STATE + (9 * self.n_mag + 1 if self.calibrate else 0)


def calibration_prior(setup) -> np.ndarray:
    """1-sigma of the calibration states from ``setup.sigma`` (documented defaults where absent).

    ``A_l``'s entries have :func:`fgtrack.recording.mag_map_prior_sigma`
    (``/setup/sigma/mag_map`` where present, else ``mag_gain`` and, off the
    diagonal, ``mag_orientation``). The moment scale has ``magnet_moment``.

    Returns
    -------
    (9 L + 1,) array
    """
    return np.concatenate([mag_map_prior_sigma(setup).ravel(), [float(setup_sigma(setup, "magnet_moment"))]])


# --------------------------------------------------------------------------- API


def run_ekf(recording: Recording, options: EkfOptions | None = None) -> Estimate:
    """Run the causal EKF over a recording.

    Parameters
    ----------
    recording : Recording
    options : EkfOptions, optional

    Returns
    -------
    Estimate
        ``method="ekf"``; one finite row per sample: ``p_tb``, ``v_tb`` (N, 3),
        ``q_bt``, ``q_gb`` (N, 4), ``earth_field`` (N, 3), ``cov_p_tb``
        (N, 3, 3). ``extra``: ``target_gyr_bias``, ``target_acc_bias``,
        ``base_gyr_bias`` (N, 3); ``cov_diag`` (N, n) the error-state
        variances (n = 24, plus 9 L + 1 with ``calibrate``; it and
        ``cov_p_tb`` are views of one buffer); ``mag_status`` (N, L) int8 (0 unused, 1 accepted,
        2 rejected, 3 inflated), ``mag_nis`` (N, L) the normalised innovation
        squared of each magnetometer (-1 where unused); ``mag_disturbed``
        (N, L) int8: 1 where that magnetometer failed its gate while the others
        agreed with the state (a local disturbance: rejected, not re-admitted
        by the recovery rule);
        ``acc_mode`` (N,) int8 (0 none, 1 inclination, 2 relative model);
        ``zupt``, ``still_base``, ``still_target`` (N,) int8; ``lost`` (N,) int8
        (no position fix: start out of reach or with one magnetometer, before the magnet was
        located; the position is then held);
        ``visible`` (N,) int8 (the magnet's field showed in the readings).

    Raises
    ------
    InputError
        For bad options (e.g. a magnetometer index out of range).
    """
    options = options or EkfOptions()
    options.validate(recording.setup.n_mag)
    rec = recording
    if options.magnetometers is not None:
        rec = recording.select_magnetometers([int(m) for m in options.magnetometers])
    ekf = ErrorStateEkf(rec, options)
    return _run(ekf, rec)


#: Samples between copies of the per-sample diagnostics from a short list into the output arrays.
_CHUNK = 1024


def _run(ekf: ErrorStateEkf, rec: Recording) -> Estimate:
    """The loop over the samples. Memory: the output arrays, preallocated, plus a constant."""
    n, L, nx = rec.n, ekf.L, ekf.layout.n
    # the state entries written out per sample: p, v, B_g, the three biases (and the moment scale)
    cols = np.r_[0:6, B_G.start:BA_T.stop, BG_B, ekf.layout.moment_scale if ekf.layout.calibrate else slice(0, 0)]
    out_x = np.empty((n, len(cols)))
    out_R = np.empty((n, 2, 3, 3))
    # P's diagonal and its p_tb block, gathered by one take per sample
    pick = np.concatenate([np.arange(nx) * (nx + 1), (np.arange(3)[:, None] * nx + np.arange(3)).ravel()])
    out_P = np.empty((n, nx + 9))
    status, disturbed = np.empty((n, L), dtype=np.int8), np.empty((n, L), dtype=np.int8)
    nis = np.empty((n, L))
    acc_mode, zupt, lost = (np.empty(n, dtype=np.int8) for _ in range(3))
    # Appending references is cheaper per sample than writing small arrays into rows; the list
    # is emptied into the arrays every _CHUNK samples, so it does not grow with the recording.
    chunk, k0 = [], 0

    def flush():
        sl = slice(k0, k0 + len(chunk))
        R_bt, R_gb, st, ni, di, am, zu, lo = zip(*chunk)
        out_R[sl, 0], out_R[sl, 1] = R_bt, R_gb
        status[sl], nis[sl], disturbed[sl] = st, ni, di
        acc_mode[sl], zupt[sl], lost[sl] = am, zu, lo
        chunk.clear()
        return sl.stop

    for k in range(n):
        if k:
            ekf.propagate(k)
        ekf.update(k)
        ekf.x.take(cols, out=out_x[k])
        ekf.P.take(pick, out=out_P[k])
        # the arrays referenced are fresh or constant, never changed in place
        chunk.append((ekf.R_bt, ekf.R_gb, ekf.mag_status, ekf.mag_nis, ekf.disturbed, ekf.acc_mode,
                      ekf.zupt_flag, ekf.lost))
        if len(chunk) == _CHUNK:
            k0 = flush()
    if chunk:
        flush()
    inp = ekf.inputs
    nis[status == MAG_UNUSED] = -1.0
    # views of one buffer: no copies of the largest outputs
    out_cov, cov_p = out_P[:, :nx], out_P[:, nx:].reshape(n, 3, 3)
    extra = {
        "target_gyr_bias": out_x[:, 9:12], "target_acc_bias": out_x[:, 12:15], "base_gyr_bias": out_x[:, 15:18],
        "cov_diag": out_cov, "mag_status": status, "mag_nis": nis, "mag_disturbed": disturbed,
        "acc_mode": acc_mode, "zupt": zupt, "lost": lost,
        "visible": inp.visible.astype(np.int8),
        "still_base": inp.still_b.astype(np.int8), "still_target": inp.still_t.astype(np.int8),
    }
    if ekf.layout.calibrate:
        extra["mag_calibration"] = ekf.x[ekf.layout.cal].reshape(L, 3, 3).copy()     # at the last sample
        extra["moment_scale"] = out_x[:, 18]
    return Estimate(
        time=np.asarray(rec.time, dtype=float), p_tb=out_x[:, 0:3].copy(), v_tb=out_x[:, 3:6].copy(),
        q_bt=rot_to_quat(out_R[:, 0]), q_gb=rot_to_quat(out_R[:, 1]), method="ekf",
        earth_field=out_x[:, 6:9].copy(), cov_p_tb=cov_p, extra=extra,
        attrs={"kinematics": ekf.options.kinematics, "magnet_found_at_start": int(ekf.init.magnet_found),
               "mag_noise_uT_max": float(np.sqrt(ekf.sig_floor2_max)) / ekf.unit_per_uT,
               "magnetometers": ",".join(str(m) for m in (ekf.options.magnetometers or range(rec.setup.n_mag)))},
    )
