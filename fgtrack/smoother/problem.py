"""Building the factor graph and its initial values for one stretch of samples.

Variables per keyframe k (every ``keyframe_spacing``-th sample and the last;
by default every sample): trunk and hand Pose3 in g, their velocities in g;
IMU biases per block (or per keyframe); one 2-D earth-field variable (B_x, B_z)
per ``field_knot_spacing`` seconds; the calibration variables of the mode.
Variables of keyframe k carry the sample index k. Factors:

- an IMU factor for each unit and pair of consecutive keyframes, preintegrated
  over the sample intervals between them, each in ``substeps`` sub-steps
  between interpolated samples (cubic by default);
- one magnetometer factor per sample (all valid magnetometers, saturated axes
  left out by a huge sigma, readings detected as locally disturbed left out, Huber, per-axis
  sigma from :func:`fgtrack.models.noise.magnetometer_sigma` at the initial guess).
  A sample between keyframes uses its preceding keyframe's variables, its poses
  predicted by the preintegrated deltas from that keyframe up to the sample
  (taken from the same preintegration as the IMU factor, at the initial-guess
  bias; the bias Jacobian of the deltas is neglected: over at most a few
  sample intervals a bias error moves the prediction by far less than the
  magnetometer resolves, e.g. 0.1 m/s^2 over 50 ms: 0.1 mm);
- GLRT-gated gravity inclination and zero velocity of each still unit,
  gated relative accelerometer and relative zero velocity, a soft
  measurement-volume bound: at keyframes only (strides are in samples and
  converted to keyframes), as are the seated-trunk priors;
- priors (gauge, biases, calibration).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import gtsam
import numpy as np
from scipy.ndimage import maximum_filter1d

from factors import keys
from factors.calibration import CalibrationLayout, insert_initial, prior_factors
from fgtrack.smoother.calibration import setup_sigmas
from factors.constraints import VolumeBatch, relative_zero_velocity_factor, zero_velocity_factor
from factors.inertial import InclinationBatch, relative_accelerometer_factor
from factors.magnetometer import MagnetometerBatch, row_sigma
from factors.relative import ImuDeltas, SamplePrediction
from fgtrack.interpolation import cubic_hermite
from fgtrack.models.constraints import MeasurementVolume
from fgtrack.models.magnetic import MagneticParams, earth_field_reading, magnetometer_model
from fgtrack.models.noise import correlated_sigma, magnetometer_sigma, turn_noise_density
from fgtrack.models.stillness import detect_still
from fgtrack.smoother.initial import InitialGuess
from fgtrack.smoother.options import SmootherOptions


@dataclass
class Problem:
    """A factor graph with its initial values.

    Attributes
    ----------
    rest : gtsam.NonlinearFactorGraph
        The factors not in ``batches`` (gtsam linearises them).
    values : gtsam.Values
    knot : (N,) int array
        Earth-field knot of each sample.
    bias_block : (N,) int array
        Index of the bias variables b(j), c(j) each sample uses (= k when
        biases are per sample).
    ordering : gtsam.Ordering
        Elimination order (:func:`time_ordering`).
    stage1 : Problem or None
        The same problem without calibration variables (magnetometer sigma
        without the calibrated reduction), solved first when ``options.staged``.
    batches : list
        Factors evaluated together, each kind in one model call: the
        magnetometers first (:class:`factors.magnetometer.MagnetometerBatch`),
        the inclination and volume factors; the optimiser asks them for their
        linearisation and cost.
    counts : dict
        Number of factors of each kind.
    keyframes : Keyframes or None
        Which samples have variables, and how the others are predicted.
    """

    rest: gtsam.NonlinearFactorGraph
    values: gtsam.Values
    knot: np.ndarray
    bias_block: np.ndarray
    layout: CalibrationLayout = field(default_factory=CalibrationLayout)
    ordering: gtsam.Ordering | None = None
    stage1: "Problem | None" = None
    batches: list = field(default_factory=list)
    counts: dict = field(default_factory=dict)
    keyframes: "Keyframes | None" = None
    _graph: gtsam.NonlinearFactorGraph | None = field(default=None, repr=False)

    @property
    def graph(self) -> gtsam.NonlinearFactorGraph:
        """All factors as gtsam factors: ``rest`` and the batches' (built on first use, e.g. for ISAM2)."""
        if self._graph is None:
            self._graph = _joined(self.rest, *(b.factors() for b in self.batches))
        return self._graph

    @property
    def n_factors(self) -> int:
        """Number of factors, batched ones included."""
        return self.rest.size() + sum(len(b) for b in self.batches)


@dataclass
class Keyframes:
    """The samples with variables, and the preintegrated deltas that predict every other sample.

    Attributes
    ----------
    index : (K,) int array
        Keyframe sample indices: every ``spacing``-th sample and the last one.
    anchor : (N,) int array
        Each sample's preceding keyframe (itself at a keyframe).
    trunk, hand : ImuDeltas
        Each unit's deltas from the anchor to the sample (identity at keyframes).
    gravity : (3,) array, m/s^2
        Gravity in g.
    """

    index: np.ndarray
    anchor: np.ndarray
    trunk: ImuDeltas
    hand: ImuDeltas
    gravity: np.ndarray

    @classmethod
    def of(cls, n: int, spacing: int, gravity: float) -> "Keyframes":
        """Keyframe layout of ``n`` samples, deltas at identity (filled by the problem builder)."""
        index = np.arange(0, n, max(1, int(spacing)))
        if index[-1] != n - 1:
            index = np.r_[index, n - 1]
        anchor = index[np.searchsorted(index, np.arange(n), side="right") - 1]
        return cls(index, anchor, ImuDeltas.identity(n), ImuDeltas.identity(n), np.array([0.0, 0.0, -gravity]))

    @property
    def is_keyframe(self) -> np.ndarray:
        """(N,) bool."""
        return self.anchor == np.arange(self.anchor.size)

    def prediction(self, k: int) -> SamplePrediction | None:
        """How sample ``k`` is predicted from its keyframe; None at a keyframe."""
        i = int(self.anchor[k])
        if i == k:
            return None
        d = lambda u: (u.dR[k], u.dp[k], u.dv[k])
        return SamplePrediction(keyframe=i, dt=float(self.trunk.dt[k]), trunk=d(self.trunk), hand=d(self.hand),
                                gravity=self.gravity)


def fill_missing(time: np.ndarray, x: np.ndarray) -> np.ndarray:
    """Rows of NaN (packet loss) bridged by linear interpolation in time, (N, 3) -> (N, 3)."""
    x = np.array(x, dtype=float)
    good = np.all(np.isfinite(x), axis=1)
    if good.all():
        return x
    if not good.any():
        return np.zeros_like(x)
    for c in range(x.shape[1]):
        x[~good, c] = np.interp(time[~good], time[good], x[good, c])
    return x


def lost_runs(good: np.ndarray) -> np.ndarray:
    """(N,) int: length (samples) of the run of lost samples each sample belongs to, 0 where good."""
    good = np.asarray(good, dtype=bool)
    out = np.zeros(good.size, dtype=int)
    k, n = 0, good.size
    while k < n:
        if good[k]:
            k += 1
            continue
        e = k
        while e < n and not good[e]:
            e += 1
        out[k:e] = e - k
        k = e
    return out


def _hermite(x: np.ndarray, a: int, b: int, s: np.ndarray, good: np.ndarray) -> np.ndarray:
    """Cubic Hermite between samples a and b (fractions ``s``), slopes from the outer neighbours' differences.

    Equal sample spacing assumed within the stencil; a missing outer neighbour: the chord's slope.
    """
    n = x.shape[0]
    span = b - a
    chord = (x[b] - x[a]) / span
    m_a = x[a] - x[a - 1] if a >= 1 and good[a - 1] else chord
    m_b = x[b + 1] - x[b] if b + 1 < n and good[b + 1] else chord
    return cubic_hermite(s, x[a], span * m_a, x[b], span * m_b)


def interpolation_errors(x: np.ndarray, good: np.ndarray, span: int) -> tuple[float, float]:
    """RMS errors (per axis) of bridging ``span - 1`` lost samples, linear and cubic Hermite, from the data.

    Measured on the recording itself: over all good stencils (k-1, k, k + span // 2,
    k + span, k + span + 1), the midpoint's deviation from each interpolant
    between k and k + span. No model of the motion.
    """
    n = x.shape[0]
    h = span // 2
    if span < 2 or n <= span + 2:
        return 0.0, 0.0
    k = np.arange(1, n - span - 1)
    ok = good[k - 1] & good[k] & good[k + h] & good[k + span] & good[k + span + 1]
    if not ok.any():
        e = float(np.sqrt(np.mean(np.square(x[good] - np.mean(x[good], axis=0))))) if good.any() else 0.0
        return e, e
    k = k[ok]
    s = h / span
    line = x[k] + (x[k + span] - x[k]) * s
    ma, mb = x[k] - x[k - 1], x[k + span + 1] - x[k + span]
    cubic = cubic_hermite(np.array([s]), x[k], span * ma, x[k + span], span * mb)[0]
    return (float(np.sqrt(np.mean(np.square(x[k + h] - line)))),
            float(np.sqrt(np.mean(np.square(x[k + h] - cubic)))))


def bridge(time: np.ndarray, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Lost rows (NaN) bridged; (filled (N, 3), error (N,) of the interpolant used, 0 on real rows).

    Each run of lost samples between two real ones is bridged by whichever of
    linear and cubic Hermite interpolation has the smaller error for that gap
    length on this signal (:func:`interpolation_errors`; noisy signals favour
    the line on short gaps, smooth ones the cubic). Its error adds to that
    recording-wide figure the disagreement of the two interpolants over this
    gap: a gap during a sharp change of the signal (a grasp, a stop) is bridged
    several times worse than the average gap of its length, and the two
    interpolants then differ by about as much. Runs at the ends hold the edge sample.
    """
    x = np.array(x, dtype=float)
    good = np.all(np.isfinite(x), axis=1)
    err = np.zeros(x.shape[0])
    if good.all():
        return x, err
    if not good.any():
        return np.zeros_like(x), err
    filled = fill_missing(time, x)
    runs = lost_runs(good)
    cache = {}
    n = x.shape[0]
    k = 0
    while k < n:
        if good[k]:
            k += 1
            continue
        m = runs[k]
        a, b = k - 1, k + m
        if m not in cache:
            cache[m] = interpolation_errors(filled, good, m + 1)
        e_lin, e_cub = cache[m]
        if a >= 0 and b < n:
            line = filled[k:b].copy()
            cubic = _hermite(filled, a, b, (np.arange(k, b) - a) / (b - a), good)
            if e_cub < e_lin:
                filled[k:b] = cubic
            err[k:b] = np.sqrt(min(e_lin, e_cub) ** 2 + np.mean(np.square(cubic - line)))
        else:
            err[k:b] = max(e_lin, e_cub)
        k = b
    return filled, err


def interpolation_error(x: np.ndarray, good: np.ndarray, span: int) -> float:
    """RMS error (per axis) of bridging ``span - 1`` lost samples by linear interpolation, from the data.

    Measured on the recording itself: over all good triples (k, k + span // 2,
    k + span), the midpoint's deviation from the straight line between the ends
    (the largest interpolation error of such a gap). No model of the motion.
    """
    n = x.shape[0]
    h = span // 2
    if span < 2 or n <= span:
        return 0.0
    k = np.arange(n - span)
    ok = good[k] & good[k + h] & good[k + span]
    if not ok.any():
        return float(np.sqrt(np.nanmean(np.square(x[good] - np.nanmean(x[good], axis=0))))) if good.any() else 0.0
    k = k[ok]
    line = x[k] + (x[k + span] - x[k]) * (h / span)
    return float(np.sqrt(np.mean(np.square(x[k + h] - line))))


def interval_inflation_from(time: np.ndarray, e_acc: np.ndarray, e_gyr: np.ndarray, good: np.ndarray) -> tuple:
    """As :func:`interval_inflation` from per-sample interpolation errors (:func:`bridge`)."""
    n = time.size
    runs = lost_runs(good)
    q_a, q_g = np.zeros(n - 1), np.zeros(n - 1)
    if good.all() or n < 2:
        return q_a, q_g
    dt = float(np.median(np.diff(time)))
    for k in range(n - 1):
        j = k if runs[k] >= runs[k + 1] else k + 1
        m = runs[j]
        if m:
            T = (m + 1) * dt
            q_a[k], q_g[k] = e_acc[j] ** 2 * T, e_gyr[j] ** 2 * T
    return q_a, q_g


def interval_rate_sq(gyr: np.ndarray) -> np.ndarray:
    """Squared mean rate |w|^2 [rad^2/s^2] of each interval k -> k+1, (N-1,)."""
    w = 0.5 * (gyr[:-1] + gyr[1:])
    return np.sum(w * w, axis=1)


def interval_inflation(time: np.ndarray, acc: np.ndarray, gyr: np.ndarray, good: np.ndarray) -> tuple:
    """Extra continuous-time variance density of each interval k -> k+1 from interpolated (lost) samples.

    An interval touching a lost sample integrates an interpolated input whose
    error ``e`` (the data's own :func:`interpolation_error` for that gap length)
    is correlated across the whole gap of duration ``T``: its integral grows as
    ``e T``, which a white density ``q`` matches with ``q = e^2 T``. Returns
    (acc, gyr) arrays of shape (N-1,) in (m/s^2)^2 s and (rad/s)^2 s; 0 where
    both ends are real samples.
    """
    runs = lost_runs(good)
    e_acc, e_gyr = np.zeros(time.size), np.zeros(time.size)
    for m in np.unique(runs[runs > 0]):
        at = runs == m
        e_acc[at] = interpolation_error(acc, good, m + 1)
        e_gyr[at] = interpolation_error(gyr, good, m + 1)
    return interval_inflation_from(time, e_acc, e_gyr, good)


def imu_params(gravity: float, options: SmootherOptions, extra_acc: float = 0.0,
               extra_gyr: float = 0.0) -> gtsam.PreintegrationCombinedParams:
    """Continuous-time noise of the CombinedImuFactor; frame g z-up, gravity (0, 0, -g).

    ``extra_acc``, ``extra_gyr``: variance densities added to the sensor's
    (an interval bridged by interpolation, :func:`interval_inflation`).
    """
    noise = options.noise
    p = gtsam.PreintegrationCombinedParams.MakeSharedU(float(gravity))
    eye = np.eye(3)
    p.setGyroscopeCovariance((noise.gyr_noise_density**2 + extra_gyr) * eye)
    p.setAccelerometerCovariance((noise.acc_noise_density**2 + extra_acc) * eye)
    p.setIntegrationCovariance(options.integration_sigma**2 * eye)
    p.setBiasAccCovariance(noise.acc_bias_walk**2 * eye)
    p.setBiasOmegaCovariance(noise.gyr_bias_walk**2 * eye)
    return p


def imu_params_plain(gravity: float, options: SmootherOptions, extra_acc: float = 0.0,
                     extra_gyr: float = 0.0) -> gtsam.PreintegrationParams:
    """As :func:`imu_params` for the ImuFactor (the bias walk is a between-factor of the bias blocks)."""
    noise = options.noise
    p = gtsam.PreintegrationParams.MakeSharedU(float(gravity))
    eye = np.eye(3)
    p.setGyroscopeCovariance((noise.gyr_noise_density**2 + extra_gyr) * eye)
    p.setAccelerometerCovariance((noise.acc_noise_density**2 + extra_acc) * eye)
    p.setIntegrationCovariance(options.integration_sigma**2 * eye)
    return p


def interpolation_weights(substeps: int, scheme: str) -> np.ndarray:
    """(substeps, 4) weights of samples k-1, k, k+1, k+2 at each sub-step's midpoint.

    ``"linear"``: between samples k and k+1. ``"cubic"``: Catmull-Rom through the
    four neighbours, whose integral over the interval is exact for cubics
    (``(-y0 + 13 y1 + 13 y2 - y3) / 24``): linear interpolation leaves an error
    ``-dt^2/12 y''`` in each interval's mean rate, which is systematic where
    the angular acceleration keeps its sign.
    """
    s = (np.arange(substeps) + 0.5) / substeps
    if scheme == "linear":
        return np.stack([0 * s, 1 - s, s, 0 * s], axis=1)
    if scheme == "cubic":
        s2, s3 = s * s, s * s * s
        return 0.5 * np.stack([-s + 2 * s2 - s3, 2 - 5 * s2 + 3 * s3, s + 4 * s2 - 3 * s3, -s2 + s3], axis=1)
    raise ValueError(f"interpolation: {scheme!r}, expected 'linear' or 'cubic'")


def preintegrate(params, acc: np.ndarray, gyr: np.ndarray, time: np.ndarray, k: int, bias: np.ndarray,
                 weights: np.ndarray, combined: bool = True, span: int = 1, deltas: ImuDeltas | None = None):
    """Preintegrate intervals k -> k+1 -> ... -> k+span, each in sub-steps between interpolated samples.

    Each sub-step uses the interpolated input at its midpoint (``weights`` from
    :func:`interpolation_weights`): gtsam rotates a step's acceleration by the
    orientation at the step's start (zero-order hold), which on one 60 Hz step
    per interval drifts a noise-free trajectory by millimetres. ``deltas``: the
    deltas from k to each sample k+1 .. k+span-1 are written into its rows.
    """
    make = gtsam.PreintegratedCombinedMeasurements if combined else gtsam.PreintegratedImuMeasurements
    pim = make(params, gtsam.imuBias.ConstantBias(bias[:3], bias[3:]))
    n = acc.shape[0]
    for c in range(k, k + span):
        if deltas is not None and c > k:
            deltas.dt[c], deltas.dR[c] = pim.deltaTij(), pim.deltaRij().matrix()
            deltas.dp[c], deltas.dv[c] = pim.deltaPij(), pim.deltaVij()
        # The four samples around the interval; at the ends the edge sample repeated.
        idx = slice(c - 1, c + 3) if 1 <= c <= n - 3 else np.clip(np.arange(c - 1, c + 3), 0, n - 1)
        a = weights @ acc[idx]
        w = weights @ gyr[idx]
        dt = (time[c + 1] - time[c]) / weights.shape[0]
        for i in range(weights.shape[0]):
            pim.integrateMeasurement(a[i], w[i], dt)
    return pim


def knots_of(time: np.ndarray, spacing: float) -> np.ndarray:
    """Earth-field knot index of every sample, (N,) int."""
    return np.floor((time - time[0]) / spacing + 1e-9).astype(int)


def saturated_axes(mag: np.ndarray, mag_range: float | None) -> np.ndarray:
    """(N, L, 3) bool: components at or beyond the saturation limit."""
    if mag_range is None:
        return np.zeros(np.shape(mag), dtype=bool)
    return np.abs(np.nan_to_num(mag)) >= mag_range


def valid_mag(mag: np.ndarray, mag_range: float | None) -> np.ndarray:
    """(N, L) bool: finite readings with at least one unsaturated axis (saturated axes: :func:`saturated_axes`)."""
    ok = np.all(np.isfinite(mag), axis=-1)
    ok &= ~np.all(saturated_axes(mag, mag_range), axis=-1)
    return ok


def correlated_runs(mask: np.ndarray, kfi: np.ndarray, stride: int, interval: float, correlation_time: float,
                    sigma: float) -> list:
    """Keyframes and 1-sigmas of pseudo-measurement factors on the runs of ``mask``.

    A run is a stretch of consecutive keyframes where ``mask`` holds; every
    ``stride``-th keyframe of a run gets a factor, and the run's factors share
    the information of an error correlated with time constant
    ``correlation_time`` (:func:`fgtrack.models.noise.correlated_sigma`), so
    it does not grow with the keyframe rate.

    Parameters
    ----------
    mask : (N,) bool array over samples (only keyframes are used)
    kfi : (K,) int array, sample index of each keyframe
    stride : int, keyframes between factors
    interval : float, s, time between consecutive keyframes
    correlation_time : float, s
    sigma : float, stationary 1-sigma of the pseudo-measurement's error

    Returns
    -------
    list of (int, float)
        (sample index, 1-sigma) per factor, in time order.
    """
    on = np.asarray(mask, dtype=bool)[kfi]
    edges = np.flatnonzero(np.diff(np.r_[0, on.astype(np.int8), 0]))
    out = []
    for a, b in zip(edges[::2], edges[1::2]):
        ks = kfi[a:b:stride]
        s = float(correlated_sigma(sigma, ks.size, stride * interval, correlation_time))
        out.extend((int(k), s) for k in ks)
    return out


def relative_gate(rec, guess: InitialGuess, acc_b, gyr_b, acc_t, gyr_t, options: SmootherOptions) -> np.ndarray:
    """(N,) bool: the hand rests relative to the trunk (same specific force, no relative rotation).

    Compares magnitudes of the specific forces (as in the paper), the relative
    angular rate and the rotation-induced acceleration difference at the
    initial guess, each as a maximum over the GLRT's centred window.
    """
    w_b = gyr_b - guess.bias_base[:, 3:]
    w_t = gyr_t - guess.bias_target[:, 3:]
    d_mag = np.abs(np.linalg.norm(acc_t, axis=1) - np.linalg.norm(acc_b, axis=1))
    w_rel = np.linalg.norm(w_t - np.einsum("nji,nj->ni", guess.R_bt, w_b), axis=1)
    wdot = np.gradient(w_b, rec.time, axis=0)
    p = guess.p_tb
    rot = np.linalg.norm(np.cross(wdot, p) + np.cross(w_b, np.cross(w_b, p)), axis=1)
    W = max(1, int(options.glrt.window))
    mx = lambda x: maximum_filter1d(x, W, mode="nearest")
    return (mx(d_mag) < options.relative_gate_acc) & (mx(rot) < options.relative_gate_acc) & \
        (mx(w_rel) < options.relative_gate_gyr)


def insert_states(values: gtsam.Values, guess: InitialGuess, gyr_b: np.ndarray, bias_block: np.ndarray,
                  samples: np.ndarray | None = None) -> None:
    """Global navigation states of both units (at ``samples``, default all) from the relative initial guess.

    Biases per block (mean over the block's samples).
    """
    n = guess.R_gb.shape[0]
    for k in (range(n) if samples is None else samples):
        R_gb = guess.R_gb[k]
        w_b = gyr_b[k] - guess.bias_base[k, 3:]
        p_t = guess.p_b[k] + R_gb @ guess.p_tb[k]
        v_t = guess.v_b[k] + R_gb @ (guess.v_tb[k] + np.cross(w_b, guess.p_tb[k]))
        values.insert(keys.trunk_pose(k), gtsam.Pose3(gtsam.Rot3(R_gb), guess.p_b[k]))
        values.insert(keys.hand_pose(k), gtsam.Pose3(gtsam.Rot3(R_gb @ guess.R_bt[k]), p_t))
        values.insert(keys.trunk_vel(k), np.array(guess.v_b[k]))
        values.insert(keys.hand_vel(k), v_t)
    for j in range(int(bias_block[-1]) + 1):
        for key, b in ((keys.trunk_bias(j), guess.bias_base), (keys.hand_bias(j), guess.bias_target)):
            mean = b[bias_block == j].mean(axis=0)
            values.insert(key, gtsam.imuBias.ConstantBias(mean[:3], mean[3:]))


def time_ordering(n: int, knot: np.ndarray, bias_block: np.ndarray, values: gtsam.Values,
                  is_keyframe: np.ndarray | None = None) -> gtsam.Ordering:
    """Elimination order along time, the calibration variables last.

    ``is_keyframe`` (N,) bool: the samples with navigation variables (default all).

    The graph is a chain in time plus a few global variables (calibration) that
    touch every magnetometer factor; eliminating sample by sample keeps every
    clique at one sample's states plus the globals. Measured: 25 % faster than
    COLAMD with Cholesky, 3.5x with QR.
    """
    order = gtsam.Ordering()
    per_sample = (keys.trunk_pose, keys.trunk_vel, keys.hand_pose, keys.hand_vel)
    placed = set()

    def put(key):
        if key not in placed:
            order.push_back(key)
            placed.add(key)

    for k in range(n):
        if is_keyframe is None or is_keyframe[k]:
            for f in per_sample:
                put(f(k))
        last = k == n - 1
        if last or bias_block[k + 1] != bias_block[k]:  # a block's biases after its last sample
            put(keys.trunk_bias(int(bias_block[k])))
            put(keys.hand_bias(int(bias_block[k])))
        if last or knot[k + 1] != knot[k]:
            put(keys.earth_field(int(knot[k])))
    for key in values.keys():
        put(key)
    return order


def magnetometer_factors(rec, guess: InitialGuess, layout: CalibrationLayout, options: SmootherOptions,
                         knot: np.ndarray, exclude: np.ndarray | None = None, keyframes: Keyframes | None = None
                         ) -> MagnetometerBatch:
    """One magnetometer factor per sample with a valid reading, sigma at the initial guess.

    A sample between ``keyframes`` is predicted from its keyframe (:meth:`Keyframes.prediction`).

    With the moment, the offsets or the magnetometers calibrated, what is left of
    the magnet model error is mainly the dipole approximation itself, so the
    relative error ``options.calibrated_magnet_relative`` replaces the noise's.
    """
    setup, noise = rec.setup, options.noise
    unit = 1.0 if setup.mag_unit == "uT" else 1.0 / setup.earth_field_uT
    mp = MagneticParams.from_setup(setup)
    ok = valid_mag(rec.mag, setup.mag_range)
    sat = saturated_axes(rec.mag, setup.mag_range)
    if exclude is not None:
        ok &= ~exclude
    y_hat = magnetometer_model(guess.p_tb, guess.R_bt, guess.R_gb, guess.earth_field, mp)
    earth = earth_field_reading(guess.R_gb, guess.earth_field, mp)
    if options.calibrated_magnet_relative is not None and (layout.scale or layout.magnet or layout.positions):
        noise = dataclasses.replace(noise, mag_magnet_relative=options.calibrated_magnet_relative)
    sigma = magnetometer_sigma(earth, y_hat - earth, noise, unit)      # (N, L)
    batch = MagnetometerBatch(mp, layout, options.huber_k)
    batch.sigma = sigma
    rows = row_sigma(sigma.reshape(-1), ~sat.reshape(-1, 3)).reshape(sigma.shape + (3,))  # (N, L, 3), all at once
    for k in range(rec.n):
        mags = np.flatnonzero(ok[k])
        if mags.size:
            pred = None if keyframes is None else keyframes.prediction(k)
            batch.record(k, int(knot[k]), rec.mag[k, mags], mags, rows[k, mags].reshape(-1), pred)
    return batch


class ImuCache:
    """Preintegrated IMU factors by their inputs, for problems built from overlapping stretches of one recording.

    Keyed by everything :func:`preintegrate` reads (the input rows it
    interpolates, edge rows repeated as it repeats them, the sample times, the
    bias, the added noise densities; the options are the builder's, so one
    cache serves one set of options): a hit is what preintegrating again would
    give, deltas to the samples between the keyframes included.
    """

    def __init__(self):
        self._entries = {}

    def get(self, key, make, deltas: ImuDeltas, k: int, k2: int):
        """The preintegration of ``key`` (``make()`` on a miss); its deltas written into rows ``k+1:k2``."""
        hit = self._entries.get(key)
        if hit is None:
            pim = make()
            rows = slice(k + 1, k2)
            self._entries[key] = (pim, deltas.dt[rows].copy(), deltas.dR[rows].copy(), deltas.dp[rows].copy(),
                                  deltas.dv[rows].copy())
            return pim
        pim, dt, dR, dp, dv = hit
        rows = slice(k + 1, k2)
        deltas.dt[rows], deltas.dR[rows], deltas.dp[rows], deltas.dv[rows] = dt, dR, dp, dv
        return pim


def build_problem(rec, guess: InitialGuess, options: SmootherOptions, exclude: np.ndarray | None = None,
                  start_priors: bool = True, guess_states: bool = True,
                  imu_cache: "ImuCache | None" = None) -> Problem:
    """Graph and initial values for the whole of ``rec`` (a recording or a window of one).

    Parameters
    ----------
    rec : fgtrack.types.Recording
        With the selected magnetometers only.
    guess : InitialGuess
        One row per sample of ``rec``.
    options : SmootherOptions
        Each window of a long recording is its own problem, with its own gauge.
    exclude : (N, L) bool array, optional
        Magnetometer readings to leave out (e.g. locally disturbed).
    start_priors : bool
        The priors of what is known before the first sample: first trunk
        position (the gauge), first velocities and biases, calibration at the
        setup. False for a stretch whose start is known from a previous one
        (a fixed-lag window with its carried marginal).
    guess_states : bool
        Insert the navigation states of the keyframes into the values from
        ``guess``; False: the caller inserts them (a fixed-lag window started
        from the previous one's solution). Biases, knots and calibration are
        inserted either way.
    imu_cache : ImuCache, optional
        Preintegrations shared with other problems built with the same options
        (overlapping fixed-lag windows).

    Returns
    -------
    Problem
    """
    setup = rec.setup
    n, g = rec.n, setup.gravity
    t = rec.time
    real = lambda *xs: np.all(np.stack([np.all(np.isfinite(x), axis=1) for x in xs]), axis=0)
    good_b, good_t = real(rec.base_acc, rec.base_gyr), real(rec.target_acc, rec.target_gyr)
    (acc_b, ea_b), (gyr_b, eg_b) = bridge(t, rec.base_acc), bridge(t, rec.base_gyr)
    (acc_t, ea_t), (gyr_t, eg_t) = bridge(t, rec.target_acc), bridge(t, rec.target_gyr)
    # Intervals bridged by interpolation: their preintegration gets the interpolation error's covariance.
    infl_b = interval_inflation_from(t, ea_b, eg_b, good_b)
    infl_t = interval_inflation_from(t, ea_t, eg_t, good_t)
    bridged = int(np.count_nonzero(infl_b[0] + infl_b[1]) + np.count_nonzero(infl_t[0] + infl_t[1]))
    # Turning intervals: the gyroscopes' residual scale errors (models.noise.turn_noise_density).
    infl_b = (infl_b[0], infl_b[1] + turn_noise_density(interval_rate_sq(gyr_b), options.noise))
    infl_t = (infl_t[0], infl_t[1] + turn_noise_density(interval_rate_sq(gyr_t), options.noise))
    graph = gtsam.NonlinearFactorGraph()
    values = gtsam.Values()
    counts = {}
    noise = options.noise
    setup_sigma = setup_sigmas(setup)
    layout = CalibrationLayout.of(setup_sigma, options.calibrate)

    spacing = max(1, int(options.keyframe_spacing))
    kf = Keyframes.of(n, spacing, g)
    kfi, is_kf = kf.index, kf.is_keyframe
    # Keyframes per sample and per factor-stride: strides given in samples keep their density in time.
    per_kf = lambda stride: max(1, int(round(max(1, stride) / spacing)))
    per_sample_bias = not options.bias_spacing
    # Each sample uses the bias of its keyframe (the bias its prediction was preintegrated with).
    kf_pos = np.searchsorted(kfi, np.arange(n), side="right") - 1
    if per_sample_bias:
        bias_block = kf_pos
    else:
        bias_block = np.unique(knots_of(t[kfi], options.bias_spacing), return_inverse=True)[1].reshape(-1)[kf_pos]
    insert_states(values, guess, gyr_b, bias_block, kfi if guess_states else ())
    kb_b = lambda k: keys.trunk_bias(int(bias_block[k]))
    kb_t = lambda k: keys.hand_bias(int(bias_block[k]))

    # --- IMU chains: CombinedImuFactor with per-sample biases, or ImuFactor within bias blocks.
    weights = interpolation_weights(options.substeps, options.interpolation)
    make_params = imu_params if per_sample_bias else imu_params_plain
    params = make_params(g, options)
    counts["imu_inflated"] = bridged

    # One noise density for an IMU factor spanning several intervals: their mean keeps the integrated variance.
    spans = np.diff(kfi)
    q_of = lambda infl: (np.add.reduceat(infl[0], kfi[:-1]) / spans, np.add.reduceat(infl[1], kfi[:-1]) / spans) \
        if kfi.size > 1 else (np.zeros(0), np.zeros(0))  # noqa: E731
    q_b, q_t = q_of(infl_b), q_of(infl_t)
    kf_index = {int(k): i for i, k in enumerate(kfi[:-1])}

    def preintegrated(q, acc, gyr, k, k2, bias, combined, deltas):
        i = kf_index[int(k)]
        q_a, q_g = float(q[0][i]), float(q[1][i])
        make = lambda: preintegrate(params if not (q_a or q_g) else make_params(g, options, q_a, q_g), acc, gyr, t,
                                    k, bias, weights, combined=combined, span=k2 - k, deltas=deltas)  # noqa: E731
        if imu_cache is None:
            return make()
        # What preintegrate reads: rows k-1 .. k2+1, edge rows repeated at the ends as it repeats them.
        rows = slice(k - 1, k2 + 2) if k >= 1 and k2 + 2 <= n else np.clip(np.arange(k - 1, k2 + 2), 0, n - 1)
        return imu_cache.get((combined, q_a, q_g, acc[rows].tobytes(), gyr[rows].tobytes(), t[k:k2 + 1].tobytes(),
                              np.asarray(bias, dtype=float).tobytes()), make, deltas, k, k2)

    if per_sample_bias:
        for k, k2 in zip(kfi[:-1], kfi[1:]):
            for kp, kv, kb, acc, gyr, b, q, d in ((keys.trunk_pose, keys.trunk_vel, kb_b, acc_b, gyr_b,
                                                   guess.bias_base, q_b, kf.trunk),
                                                  (keys.hand_pose, keys.hand_vel, kb_t, acc_t, gyr_t,
                                                   guess.bias_target, q_t, kf.hand)):
                graph.add(gtsam.CombinedImuFactor(kp(k), kv(k), kp(k2), kv(k2), kb(k), kb(k2),
                                                  preintegrated(q, acc, gyr, k, k2, b[k], True, d)))
    else:
        for k, k2 in zip(kfi[:-1], kfi[1:]):
            for kp, kv, kb, acc, gyr, key_b, q, d in ((keys.trunk_pose, keys.trunk_vel, kb_b, acc_b, gyr_b, kb_b,
                                                       q_b, kf.trunk),
                                                      (keys.hand_pose, keys.hand_vel, kb_t, acc_t, gyr_t, kb_t,
                                                       q_t, kf.hand)):
                b = values.atConstantBias(key_b(k)).vector()
                graph.add(gtsam.ImuFactor(kp(k), kv(k), kp(k2), kv(k2), key_b(k),
                                          preintegrated(q, acc, gyr, k, k2, b, False, d)))
        walk = np.r_[np.full(3, noise.acc_bias_walk), np.full(3, noise.gyr_bias_walk)] * np.sqrt(options.bias_spacing)
        for j in range(1, int(bias_block[-1]) + 1):
            for kb in (keys.trunk_bias, keys.hand_bias):
                graph.add(gtsam.BetweenFactorConstantBias(kb(j - 1), kb(j), gtsam.imuBias.ConstantBias(),
                                                          gtsam.noiseModel.Diagonal.Sigmas(walk)))
    counts["imu"] = 2 * (kfi.size - 1)
    counts["keyframes"] = int(kfi.size)
    bias_sigma = np.r_[np.full(3, noise.acc_bias_initial), np.full(3, noise.gyr_bias_initial)]
    if start_priors:
        for kb in (keys.trunk_bias(0), keys.hand_bias(0)):
            graph.add(gtsam.PriorFactorConstantBias(kb, gtsam.imuBias.ConstantBias(),
                                                    gtsam.noiseModel.Diagonal.Sigmas(bias_sigma)))
        # Weak priors on the first velocities: harmless in batch, they make a short first fixed-lag window well posed.
        for kv in (keys.trunk_vel(0), keys.hand_vel(0)):
            v0 = values.atVector(kv)
            graph.add(gtsam.PriorFactorVector(kv, v0,
                                              gtsam.noiseModel.Isotropic.Sigma(3, options.initial_velocity_sigma)))
        # --- Gauge: global position (first trunk position).
        graph.add(gtsam.PoseTranslationPrior3D(keys.trunk_pose(0), guess.p_b[0],
                                               gtsam.noiseModel.Isotropic.Sigma(3, options.first_position_sigma)))
    # A seated trunk.
    stride = max(1, int(round(options.trunk_prior_spacing / rec.dt)))
    seat = gtsam.noiseModel.Isotropic.Sigma(3, options.trunk_position_sigma)
    # (At the first sample too when it is not the recording's: the first-position prior is not there.)
    seated = range(stride if start_priors else 0, n, stride)
    for k in seated:
        graph.add(gtsam.PoseTranslationPrior3D(keys.trunk_pose(int(kf.anchor[k])), guess.p_b[0], seat))
    counts["trunk_prior"] = len(seated) + int(start_priors)

    # --- Earth field: 2-D knots (B_x, B_z), B_y = 0 being the heading gauge, with a random walk.
    unit = 1.0 if setup.mag_unit == "uT" else 1.0 / setup.earth_field_uT
    knot = knots_of(t, options.field_knot_spacing)
    n_knots = int(knot[-1]) + 1
    walk = noise.earth_field_walk_uT * unit * np.sqrt(options.field_knot_spacing)
    for j in range(n_knots):
        values.insert(keys.earth_field(j), np.mean(guess.earth_field[knot == j], axis=0)[[0, 2]])
        if j:
            graph.add(gtsam.BetweenFactorVector(keys.earth_field(j - 1), keys.earth_field(j), np.zeros(2),
                                                gtsam.noiseModel.Isotropic.Sigma(2, walk)))


    # --- Stillness of each unit (GLRT, centred window): inclination and zero velocity.
    # Never on fabricated (interpolated) samples. A still unit's residual velocity is correlated in time:
    # the zero-velocity factors of one still run share the information of a correlated error.
    # Factors evaluated in bulk by the optimiser (not in ``rest``).
    inclination = InclinationBatch(g)
    still_b = detect_still(acc_b, gyr_b - guess.bias_base[:, 3:], g, options.glrt) & good_b & is_kf
    still_t = detect_still(acc_t, gyr_t - guess.bias_target[:, 3:], g, options.glrt) & good_t & is_kf
    counts["still_base"], counts["still_target"] = int(still_b.sum()), int(still_t.sum())
    for still, acc, kp, kb, kv in ((still_b, acc_b, keys.trunk_pose, kb_b, keys.trunk_vel),
                                   (still_t, acc_t, keys.hand_pose, kb_t, keys.hand_vel)):
        for k, sigma in correlated_runs(still, kfi, 1, spacing * rec.dt, options.zupt_correlation_time,
                                        options.zupt_sigma):
            graph.add(zero_velocity_factor(kv(k), sigma))
        for k in np.flatnonzero(still)[::per_kf(options.inclination_stride)]:
            inclination.record(kp(k), kb(k), acc[k], options.inclination_sigma)

    # --- Hand at rest relative to the trunk: relative accelerometer and relative zero velocity,
    # each weighted per run of the gate like the zero-velocity factors.
    rel = relative_gate(rec, guess, acc_b, gyr_b, acc_t, gyr_t, options) & good_b & good_t & is_kf
    counts["relative_rest"] = int(rel.sum())
    # Steady relative motion also passes the acceleration gate: relative zero velocity only where slow.
    slow = rel & (np.linalg.norm(guess.v_tb, axis=1) <= options.relative_gate_speed)
    stride_rel = per_kf(options.relative_stride)
    for k, sigma in correlated_runs(rel, kfi, stride_rel, spacing * rec.dt, options.relative_correlation_time,
                                    options.relative_sigma_acc):
        acc_b_corr = acc_b[k] - guess.bias_base[k, :3]
        graph.add(relative_accelerometer_factor(keys.trunk_pose(k), keys.hand_pose(k), kb_t(k),
                                                acc_t[k], acc_b_corr, sigma))
    for k, sigma in correlated_runs(slow, kfi, stride_rel, spacing * rec.dt, options.relative_correlation_time,
                                    options.relative_zupt_sigma):
        graph.add(relative_zero_velocity_factor(keys.trunk_pose(k), keys.hand_pose(k), keys.trunk_vel(k),
                                                keys.hand_vel(k), gyr_b[k] - guess.bias_base[k, 3:], sigma))

    # --- Soft measurement-volume bound.
    volume = MeasurementVolume.around(setup.mag_position, options.volume_reach)
    volumes = VolumeBatch(volume, options.volume_sigma)
    for k in kfi[::per_kf(options.volume_stride)]:
        volumes.record(keys.trunk_pose(k), keys.hand_pose(k))
    # --- Magnetometers and calibration; without calibration first if staged.
    stage1 = None
    if options.staged and layout != CalibrationLayout():
        batch1 = magnetometer_factors(rec, guess, CalibrationLayout(), options, knot, exclude, kf)
        values1 = gtsam.Values(values)
        stage1 = Problem(rest=_joined(graph), values=values1, knot=knot, bias_block=bias_block,
                         batches=[batch1, inclination, volumes],
                         ordering=time_ordering(n, knot, bias_block, values1, is_kf), counts=dict(counts),
                         keyframes=kf)
    batch = magnetometer_factors(rec, guess, layout, options, knot, exclude, kf)
    counts["magnetometer"] = len(batch)
    insert_initial(values, setup, layout, options.calibration_prior)
    if start_priors:
        graph.push_back(prior_factors(setup, layout, setup_sigma, options.calibration_prior))
    return Problem(rest=graph, values=values, knot=knot, layout=layout, batches=[batch, inclination, volumes],
                   counts=counts, ordering=time_ordering(n, knot, bias_block, values, is_kf), bias_block=bias_block,
                   stage1=stage1, keyframes=kf)


def _joined(*graphs) -> gtsam.NonlinearFactorGraph:
    """A new graph holding the factors of ``graphs`` in order."""
    out = gtsam.NonlinearFactorGraph()
    for g in graphs:
        out.push_back(g)
    return out
