"""Options of the factor-graph smoother, with documented defaults."""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, replace

from fgtrack.models.noise import NoiseParameters
from fgtrack.models.stillness import GlrtOptions


@dataclass
class SmootherOptions:
    """Options of :func:`fgtrack.smoother.run_smoother`.

    Attributes
    ----------
    magnetometers : list of int or None
        Indices of the magnetometers to use; None = all.
    calibrate : str
        ``"none"``, ``"geometry"`` (moment scale, magnet offset, magnetometer
        positions) or ``"full"`` (also a residual 3x3 map per magnetometer). Default ``"full"``.
    lag : float or None, s
        Fixed-lag mode with this lag; None = batch. A window sliding by
        ``lag_step`` is solved like the batch problem, what leaves it carried
        as a Gaussian prior (:mod:`fgtrack.smoother.fixed_lag`); each sample's
        estimate is final once given and depends only on data up to ``lag``
        after it.
    lag_step : float or None, s
        How far the fixed-lag window moves each time (``<= lag``); each sample
        is given with ``lag - lag_step`` to ``lag`` seconds of data after it.
        None: ``lag / 2``.
    lag_margin : float, s
        Samples already given that a window keeps before those it gives (they
        are solved again, with the newer data, before they leave it).
    covariance : bool
        Compute the marginal covariance of p_tb (frame b) for every sample
        (and ``calibration_covariance``).
    calibration_covariance : bool
        Posterior 1-sigma of the calibration variables, written as
        ``calibration_sigma/*`` in Estimate.extra: a parameter the motion
        cannot separate keeps about its prior sigma (costs one QR elimination).
    noise : NoiseParameters
        Sensor noise and model-error defaults (shared with the EKF).
    glrt : GlrtOptions
        Stillness detector; centred window (offline).
    keyframe_spacing : int
        Samples per keyframe; 1 gives every sample its own navigation
        variables. With N > 1 only every N-th sample (and the last) has
        variables, the IMU factors span N sample intervals, and every
        magnetometer sample in between is still used, its poses predicted from
        the preceding keyframe by the preintegrated IMU deltas; stillness,
        relative-rest and volume factors sit at keyframes only (their strides,
        in samples, are converted to keyframes). The estimate still has one
        row per sample (in-between samples predicted the same way; their
        covariance is the preceding keyframe's). Default 2: as accurate as 1
        on realistic trials at about two thirds of the CPU time
        (``experiments/benchmark_smoother.py --keyframe-spacing 1 2`` compares them).
    substeps : int
        Preintegration sub-steps per sample interval between linearly
        interpolated samples (>= 4: a zero-order hold biases a noise-free
        trajectory by millimetres).
    bias_spacing : float, s
        One trunk and one hand bias variable per this many seconds, linked by
        the bias random walk (ImuFactor within a block); 0 = per-sample biases
        with CombinedImuFactor. Blocks cut the variables per sample from 30 to
        18 dimensions (faster solves); a MEMS bias hardly moves in a second.
    interpolation : str
        ``"cubic"`` (Catmull-Rom through four samples) or ``"linear"``
        between the samples: how the sub-steps' inputs are interpolated.
    integration_sigma : float, m/sqrt(s)
        sqrt of gtsam's ``integrationCovariance`` (1e-3: 1e-6 m^2/s, below
        which Cholesky fails on long chains).
    field_knot_spacing : float, s
        One earth-field variable per this many seconds, linked by a random walk
        ``noise.earth_field_walk_uT``.
    calibrated_magnet_relative : float or None
        ``noise.mag_magnet_relative`` (5 %: datasheet moment, ruler offsets,
        dipole approximation) replaced by this when the moment scale, magnet
        offset or magnetometer positions are calibrated: what remains is mainly
        the dipole approximation of a real magnet (about (size / distance)^2).
        None keeps the noise value.
    staged : bool
        Solve without calibration variables first, then with them from that
        solution. From a poor EKF start (centimetres and degrees off, the hand
        still relative to the trunk) the calibration variables can let LM slide
        into a wrong basin; the uncalibrated problem has no such freedom.
    stage1_iterations : int
        At most this many LM iterations without calibration.
    stage1_tolerance : float
        Relative cost decrease that ends the uncalibrated stage.
    huber_k : float or None
        Huber threshold of the magnetometer factors in sigmas (None: Gaussian).
    inclination_sigma : float, m/s^2
        Gravity-inclination factor of a still unit (noise plus tremor).
    inclination_stride : int
        Use every n-th still sample (the factor costs a Python call).
    zupt_sigma : float, m/s
        Zero-velocity prior on a still unit (C++ factor, every still keyframe):
        the 1-sigma of what a "still" unit really moves at any one instant.
    zupt_correlation_time : float, s
        Time constant tau of that residual velocity's (exponential)
        autocorrelation. What a still hand or seated trunk still does is
        mostly postural sway and soft-tissue motion at 0.3-1 Hz, whose velocity
        keeps its sign for a quarter period (0.25-0.8 s; 1/e of the
        autocorrelation after 0.2-0.6 s), plus the stillness detector being
        late or early at the ends of a movement (half a GLRT window, 70 ms at
        60 Hz, of one sign); physiological tremor (8-12 Hz) averages out
        within 0.1 s. The zero-velocity factors of one still run therefore
        share the information of one correlated error
        (:func:`fgtrack.models.noise.correlated_sigma`): a run of T seconds
        carries about ``(1 + T / (2 tau)) / zupt_sigma^2`` whatever the
        keyframe rate, one independent ``zupt_sigma`` per ``2 tau`` seconds,
        instead of one per keyframe (15 per 0.5 s at 30 keyframes/s: a
        sqrt(15) over-confident velocity). Default 0.25 s, the short end of the
        sway's range; 0 treats every keyframe as independent.
    relative_sigma_acc : float, m/s^2
        Relative-accelerometer factor (hand and trunk feel the same
        acceleration): its error is mostly model error (lever-arm terms of the
        trunk's rotation below the gate, soft tissue between hand and trunk),
        not the 0.015 m/s^2 white noise of a sample.
    relative_zupt_sigma : float, m/s
        Zero relative velocity when the hand rests relative to the trunk.
    relative_stride : int
        Every n-th sample of a run where the relative gate is open (the
        factors cost a Python call each).
    relative_correlation_time : float, s
        Time constant of the relative factors' errors, which come from the same
        slow sway, soft-tissue and trunk motion as a still unit's residual
        velocity: the factors of one run of the gate share the information of
        a correlated error, like the zero-velocity factors (see
        ``zupt_correlation_time``; same default and reasoning; 0: independent).
    relative_gate_acc : float, m/s^2
        Gate: the hand's and trunk's specific forces agree to this (magnitudes,
        and the rotation-induced difference at the initial guess) over the window.
    relative_gate_gyr : float, rad/s
        Gate: relative angular rate below this over the window.
    relative_gate_speed : float, m/s
        Relative zero velocity only where the initial guess's |v_tb| is below this.
    volume_reach : float, m
        Half-size of the measurement volume around the magnetometer array.
    volume_sigma : float, m
        Soft bound's 1-sigma outside the volume.
    volume_stride : int
    trunk_position_sigma : float, m
        Seated-trunk prior: the trunk stays within about this of its start
        (a chest moves < 0.3 m while seated). Pins global position and tilt.
    trunk_prior_spacing : float, s
        One seated-trunk prior per this many seconds (priors are treated as
        independent, so denser ones would be stronger than intended).
    initial_velocity_sigma : float, m/s
        Weak priors on both units' first velocities (at the initial guess).
    first_position_sigma : float, m
        Prior on the trunk's first position (global position gauge).
    detect_disturbance : bool
        After the uncalibrated stage, leave out the readings of a magnetometer
        whose whitened residual stays far above the others'
        (:mod:`fgtrack.smoother.disturbance`; needs ``staged`` and calibration).
    disturbance_window : float, s
        Running-median window of that test.
    disturbance_ratio : float
        Flag where the magnetometer's running median exceeds this times the others' median ...
    disturbance_floor : float
        ... and this many sigmas.
    max_iterations : int
        Levenberg-Marquardt iterations (each: one linearisation). Weakly
        observable trials (the hand still relative to the trunk, a weak magnet)
        converge slowly, and stopping them early leaves them far from the optimum.
    lambda_initial : float
        Initial damping, relative to the Hessian diagonal (Marquardt scaling).
    relative_tolerance : float
        Stop when an accepted step lowers the cost by less than this fraction.
    window : float, s
        Recordings longer than ``window`` + ``overlap`` are smoothed in
        overlapping windows of this length, so memory stays bounded.
    overlap : float, s
        Overlap of consecutive windows; the switch is at its middle.
    calibration_prior : fgtrack.smoother.calibration.CalibrationPrior or None
        Calibration carried over from an earlier trial of the same setup
        (``fgtrack smooth --calibration-from ESTIMATE``): its posterior replaces
        the /setup/sigma prior of each group it holds. None: /setup/sigma.
    gap_bridge : float or None, s
        Total gaps (no unit has data) at least this long are bridged, after the
        solve, by the cubic Hermite between the solved edge states
        (:mod:`fgtrack.smoother.gaps`); shorter ones keep the bridged inputs,
        whose error grows faster with the gap's length than the Hermite's
        (``experiments/robustness.py --faults gap`` compares them). None: off.
    verbose : bool
        Print one line per LM iteration.
    on_iteration : callable or None
        Called with each LM iteration's record (a dict: ``iteration``, ``cost``,
        ``lam``, ``step``, ``seconds``, ``solver``), e.g. to draw a progress bar.
    """

    magnetometers: list | None = None
    calibrate: str = "full"
    lag: float | None = None
    lag_step: float | None = None
    lag_margin: float = 0.0
    covariance: bool = False
    calibration_covariance: bool = False
    noise: NoiseParameters = field(default_factory=NoiseParameters)
    glrt: GlrtOptions = field(default_factory=GlrtOptions)
    keyframe_spacing: int = 2
    substeps: int = 4
    bias_spacing: float = 1.0
    interpolation: str = "cubic"
    integration_sigma: float = 1e-3
    field_knot_spacing: float = 1.0
    calibrated_magnet_relative: float | None = 0.01
    staged: bool = True
    stage1_iterations: int = 8
    stage1_tolerance: float = 1e-3
    huber_k: float | None = 2.0
    inclination_sigma: float = 0.05
    inclination_stride: int = 3
    zupt_sigma: float = 0.01
    zupt_correlation_time: float = 0.25
    relative_sigma_acc: float = 0.1
    relative_zupt_sigma: float = 0.01
    relative_stride: int = 3
    relative_correlation_time: float = 0.25
    relative_gate_acc: float = 0.1
    relative_gate_gyr: float = 0.05
    relative_gate_speed: float = 0.05
    volume_reach: float = 0.8
    volume_sigma: float = 0.01
    volume_stride: int = 6
    trunk_position_sigma: float = 0.3
    trunk_prior_spacing: float = 1.0
    initial_velocity_sigma: float = 1.0
    first_position_sigma: float = 1e-3
    detect_disturbance: bool = True
    disturbance_window: float = 1.0
    disturbance_ratio: float = 3.0
    disturbance_floor: float = 3.0
    max_iterations: int = 50
    lambda_initial: float = 1e-5
    relative_tolerance: float = 1e-5
    window: float = 90.0
    overlap: float = 10.0
    calibration_prior: object | None = None
    gap_bridge: float | None = 0.75
    verbose: bool = False
    on_iteration: object | None = None

    def summary(self) -> dict:
        """Flat dict of the options (for Estimate.attrs)."""
        out = {}
        # the prior and the callback are not options to record (nor to deep-copy)
        for k, v in asdict(replace(self, calibration_prior=None, on_iteration=None)).items():
            if k in ("calibration_prior", "on_iteration"):
                continue
            if isinstance(v, dict):
                out.update({f"{k}.{kk}": vv for kk, vv in v.items() if vv is not None})
            elif v is not None:
                out[k] = v if not isinstance(v, list) else ",".join(map(str, v))
        return out
