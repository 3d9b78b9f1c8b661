"""Options of the EKF (:func:`fgtrack.ekf.run_ekf`), grouped by what they tune, with documented defaults."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from fgtrack.errors import InputError
from fgtrack.initialization import InitOptions
from fgtrack.models.constraints import MeasurementVolume
from fgtrack.models.noise import NoiseParameters
from fgtrack.models.stillness import GlrtOptions


@dataclass
class RestOptions:
    """When a unit is still, and when its accelerometer reads gravity only.

    Attributes
    ----------
    glrt : GlrtOptions
        Stillness detector (causal window forced), applied to each IMU; both
        still gives a ZUPT. Its noise levels (0.1 m/s^2, 0.05 rad/s) are twice
        :class:`GlrtOptions`' defaults because a hand held still trembles
        (physiological tremor, 8-12 Hz, of the order of 0.1 m/s^2 and a few
        deg/s): with the stricter defaults a resting hand is seldom "still".
    glrt_level : GlrtOptions
        The stricter detector (GlrtOptions' defaults, causal) that, with the two
        gates below, decides when a unit's accelerometer reads gravity only.
    still_rate_factor : float
        A unit's inclination gets the small noise when ``glrt_level``'s trailing
        window says still and the sample's own rate is below
        ``still_rate_factor * glrt_level.sigma_gyr`` (the window alone lags the
        onset of motion) ...
    still_angular_acc : float, rad/s^2
        ... and its angular acceleration (rates differenced over 3 samples)
        below this: a trunk turning at 0.15 rad/s^2 gives a sternum IMU 0.2 m
        from the axis 0.03 m/s^2 of tangential acceleration, a 0.2 deg tilt if
        read as gravity; the differenced gyroscope noise at 60 Hz is about
        0.04 rad/s^2 per axis.
    zupt_sigma : float, m/s
        Noise of the zero-velocity pseudo-measurement.
    """

    glrt: GlrtOptions = field(default_factory=lambda: GlrtOptions(sigma_acc=0.1, sigma_gyr=0.05, causal=True))
    glrt_level: GlrtOptions = field(default_factory=lambda: GlrtOptions(causal=True))
    still_rate_factor: float = 2.0
    still_angular_acc: float = 0.15
    zupt_sigma: float = 0.02


@dataclass
class AccelerometerOptions:
    """The accelerometer updates: inclination of each unit, or the relative model for the target.

    Attributes
    ----------
    sigma_still : float, m/s^2
        Inclination noise while still: the accelerations the GLRT still admits
        (about ``sqrt(threshold) * glrt.sigma_acc``), tremor and the unestimated
        base accelerometer bias.
    still_correlation_time : float, s
        The error of a still unit's inclination (what the GLRT still admits:
        postural sway at 0.3-1 Hz, soft tissue, the unestimated base
        accelerometer bias) is correlated over a still run, not white: the
        samples of one run share the information of one correlated error of
        1-sigma ``sigma_still`` with this time constant
        (:func:`fgtrack.models.noise.correlated_increment_sigma`), so that a
        long rest does not make the orientation's covariance shrink as if
        every sample brought new information (0.25 s: the short end of the
        sway's range, as the smoother's ``zupt_correlation_time``). Default 0
        (independent samples): the shared information also weakens the tilt
        where the rests are short and the errors small, and the orientation
        loses accuracy; set it where a consistent covariance of the trunk's
        orientation through long rests matters more.
    sigma_moving : float, m/s^2
        Inflated inclination noise while moving (accelerations of a few m/s^2
        are then read as tilt, so they must weigh little against the gyroscopes).
    moving_every : int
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
        are below ``RestOptions.still_angular_acc`` (a turning trunk gives the
        hand ``dw/dt x p + w x (w x p)`` more), and its innovation passes the
        ``GateOptions.mag_gate`` chi-square gate. It replaces the target's inclination.
    """

    sigma_still: float = 0.2
    still_correlation_time: float = 0.0
    sigma_moving: float = 3.0
    moving_every: int = 4
    relative_sigma: float = 0.15
    relative_norm_gate: float = 0.1
    relative_rate_gate: float = 0.3


@dataclass
class GateOptions:
    """Innovation gates of the magnetometers and the re-acquisition of the magnet.

    Attributes
    ----------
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
    reacquire_interval : int
        Samples between attempts to (re)locate the magnet by the multi-start
        fit of :mod:`fgtrack.initialization` while the filter has no valid fix
        (start out of reach) or while most magnetometers keep being rejected.
    calibration_limit : float
        A calibration state (a map entry, the moment scale) more than this many
        of its prior sigmas from its prior value means that the calibration
        took up a wrong fix: the calibration restarts at its prior and the
        magnet is located afresh (:func:`fgtrack.ekf.recovery.restart_calibration`;
        with one magnetometer by a bank of hypotheses, which takes seconds of
        motion). A consistent filter's estimate stays within its prior's
        spread (its departure has the prior's covariance minus the
        posterior's), so 6 sigma is a margin over the setup's stated
        uncertainties, not a tuned value.
    calibration_restarts : int
        After this many restarts the check is off for the rest of the recording
        (a calibration that keeps leaving its prior says the setup's sigmas are
        too small).
    iterations : int
        Linearisations of an update that moves the position by more than
        ``iterate_position`` (an iterated EKF: after a loose fix the dipole's
        curvature over the step matters); 1: the plain EKF. At most 3 by
        default; each iteration costs one more evaluation of every row.
    iterate_position : float, m
        2 mm: the second-order part of a dipole field over a step d at
        distance r is about 6 (d / r)^2 of the field, which for d = 2 mm at
        20 cm from a 100-uT field is a tenth of a 0.2-uT noise.
    """

    mag_gate: float = 0.9999
    mag_recover: int = 10
    reacquire_interval: int = 15
    calibration_limit: float = 6.0
    calibration_restarts: int = 3
    iterations: int = 3
    iterate_position: float = 0.002


@dataclass
class GapOptions:
    """Lost IMU samples: bridging, coasting and the reset after a long gap.

    Attributes
    ----------
    extrapolate_s : float, s
        While an IMU's samples are missing its inputs are continued along the
        line through its last three valid samples for up to this long, then
        held (:func:`fgtrack.bridging.extrapolate_missing`; 0 holds the last
        sample). A burst of lost packets is mostly shorter than this.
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
    angular_acc : float, rad/s^2
        Before the recording has shown it, the bridged rate is taken to be
        wrong by this times the time since the last real sample (weight: five
        measured errors).
    jerk : float, m/s^3
        The same for the bridged specific force.
    hold_s : float, s
        Once an IMU has been missing this long its bridged input is no longer
        integrated: the relative pose then coasts (position on the decaying
        velocity, relative orientation kept; the trunk's orientation kept too
        if the base is missing), since a continued rate or specific force is
        wrong by more, the longer it is continued, than assuming no motion
        (experiments/robustness.py measures the error inside long gaps).
    velocity_tau : float, s
        Time constant of that velocity's decay.
    reset_s : float, s
        After an IMU's samples were missing for at least this long, the
        orientations and the relative pose are re-determined from the data
        at its first sample back (:func:`fgtrack.ekf.recovery.reset_after_gap`):
        the inclinations from the accelerometers, the trunk heading from the
        magnetometers' common field and the relative pose by the multi-start
        dipole fit, with covariances to match; velocity restarts at zero with
        ``init.sigma_velocity_moving``. (A held gyroscope input over seconds
        leaves the orientations tens of degrees off; updates linearised there
        throw the position out.)
    tilt_floor : float, rad
        1-sigma of an inclination taken from one accelerometer sample after a
        gap, added to ...
    tilt_factor : float
        ... this times ``| |f| - g | / g`` [rad] (the sample's acceleration
        read as tilt).
    """

    extrapolate_s: float = 0.1
    extrapolate_fit_span: float = 0.1
    bridge_window: float = 2.0
    angular_acc: float = 2.0
    jerk: float = 20.0
    hold_s: float = 0.15
    velocity_tau: float = 0.3
    reset_s: float = 0.3
    tilt_floor: float = np.deg2rad(3.0)
    tilt_factor: float = 1.0


@dataclass
class EkfOptions:
    """Options of :func:`fgtrack.ekf.run_ekf`, with documented defaults.

    Attributes
    ----------
    noise : NoiseParameters
        Sensor noise densities, bias walks, initial bias sigmas and the
        magnetometer model-error coefficients (:mod:`fgtrack.models.noise`).
    kinematics : str
        ``"full"`` (default): relative acceleration with the rotating-frame
        terms (Coriolis, angular and centripetal acceleration of the trunk);
        ``"paper"``: eq. 19 as printed, without them.
    magnetometers : sequence of int or None
        Indices of the magnetometers to use (``[0]`` is the paper's
        single-magnetometer case); None uses all.
    volume : MeasurementVolume or None
        The box the hand cannot leave (ZUPT outside it); None gives
        ``MeasurementVolume.around(mag_position, 0.8)``.
    init : InitOptions
        Start and re-acquisition fit (:mod:`fgtrack.initialization`).
    calibrate : bool
        Also estimate each magnetometer's residual calibration map ``A_l``
        (9 entries, prior from ``setup.sigma`` mag_gain and mag_orientation)
        and the magnet's moment scale (prior ``magnet_moment``): errors of a
        few tenths of a percent of the earth field differ between
        magnetometers and would otherwise read as the magnet's field.
    estimate_moment_scale : bool
        With ``calibrate``: also the moment scale (else it stays 1).
    geometry : str
        With ``calibrate``, the magnet's offset from the hand IMU and the
        magnetometers' positions (priors ``magnet_position``, ``mag_position``
        of ``setup.sigma``, as the smoother's geometry calibration):
        ``"none"`` (default): not in the state (their error is then only part
        of the white model error ``noise.mag_magnet_relative``);
        ``"consider"``: consider states (a Schmidt update): what the ruler
        left unknown enters every gain and the covariance as the constant
        error it is, but the values stay the setup's; ``"estimate"``:
        estimated like the maps (the smoother's ``calibrate="full"``).
    base_acc_bias : str
        ``"consider"``: the base accelerometer's bias (prior
        ``noise.acc_bias_initial`` per axis) as a consider state: not
        observable apart from the trunk's tilt (paper II-D), it bounds how well
        the inclination updates can know that tilt, however long the trunk
        rests; ``"none"`` (default): not in the state.
    noise_window : float, s
        With ``noise.mag_noise_from_data``, the magnetometer noise floor is
        measured once a second from the readings of the last this many seconds
        (causal; :func:`fgtrack.models.noise.white_noise_sigma`; from half this
        time on), never below ``noise.mag_noise_uT``.
    relinearize_every : int
        The transition matrix (the relative acceleration's Jacobians) is
        re-evaluated every this many samples and reused in between: it changes
        little in 17 ms.
    rest, accelerometer, gates, gaps : RestOptions, AccelerometerOptions, GateOptions, GapOptions
        The groups above.
    """

    noise: NoiseParameters = field(default_factory=NoiseParameters)
    kinematics: str = "full"
    magnetometers: tuple | None = None
    volume: MeasurementVolume | None = None
    init: InitOptions = field(default_factory=InitOptions)
    calibrate: bool = True
    estimate_moment_scale: bool = True
    geometry: str = "none"
    base_acc_bias: str = "none"
    noise_window: float = 10.0
    relinearize_every: int = 2
    rest: RestOptions = field(default_factory=RestOptions)
    accelerometer: AccelerometerOptions = field(default_factory=AccelerometerOptions)
    gates: GateOptions = field(default_factory=GateOptions)
    gaps: GapOptions = field(default_factory=GapOptions)

    def validate(self, n_mag: int) -> None:
        """Raise :class:`InputError` for an unusable option."""
        if self.kinematics not in ("full", "paper"):
            raise InputError(f"kinematics {self.kinematics!r}: expected 'full' or 'paper'")
        if self.base_acc_bias not in ("consider", "none"):
            raise InputError(f"base_acc_bias {self.base_acc_bias!r}: expected 'consider' or 'none'")
        if self.geometry not in ("consider", "estimate", "none"):
            raise InputError(f"geometry {self.geometry!r}: expected 'consider', 'estimate' or 'none'")
        if self.magnetometers is not None:
            mags = list(self.magnetometers)
            bad = [m for m in mags if not isinstance(m, (int, np.integer)) or not 0 <= m < n_mag]
            if bad or not mags or len(set(mags)) != len(mags):
                raise InputError(f"magnetometers {mags}: expected distinct indices in 0..{n_mag - 1}")
        if not 0.0 < self.gates.mag_gate < 1.0:
            raise InputError(f"gates.mag_gate {self.gates.mag_gate!r}: expected a probability in (0, 1)")
        if not self.noise_window > 0.0:
            raise InputError(f"noise_window {self.noise_window!r}: expected a positive number of seconds")
        g = self.gaps
        if not (g.extrapolate_s >= 0.0 and g.extrapolate_fit_span > 0.0):
            raise InputError(f"gaps.extrapolate_s {g.extrapolate_s!r}, gaps.extrapolate_fit_span "
                             f"{g.extrapolate_fit_span!r}: expected >= 0 and > 0 seconds")
        if int(self.relinearize_every) < 1:
            raise InputError(f"relinearize_every {self.relinearize_every!r}: expected a positive integer")
