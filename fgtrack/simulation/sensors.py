"""Sensor error models: IMU noise and biases, wireless packet loss, magnetometer errors, the magnet's field.

Defaults are those of the paper's hardware: Xsens MTw units (gyroscope about
0.01 deg/s/sqrt(Hz), accelerometer about 200 ug/sqrt(Hz)) streaming over Awinda
at 60 Hz, Honeywell HMC5883L magnetometers (noise floor about 0.2 uT, +-1.3 Ga
range setting = +-130 uT) after an ellipsoid calibration that leaves residual
scale and cross-axis errors of a few tenths of a percent.

Every effect is one field of an options dataclass and is off when that field
is zero / None (each class also has ``off()`` and an ``enabled`` switch that
overrides all its fields). The random draws are made whether or not an effect
is on, so switching one effect off leaves every other draw of a seed unchanged.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from fgtrack.models.magnetic import dipole_field

# --------------------------------------------------------------------------- IMU


@dataclass
class ImuErrorOptions:
    """Gyroscope and accelerometer errors, the same model for base and hand IMU.

    Attributes
    ----------
    enabled : bool
    gyr_noise_density : float, rad/s/sqrt(Hz)
        White noise; the per-sample sigma is ``density * sqrt(rate)``
        (0.01 deg/s/sqrt(Hz) at 60 Hz: 1.35e-3 rad/s).
    acc_noise_density : float, m/s^2/sqrt(Hz)
        (200 ug/sqrt(Hz) at 60 Hz: 0.015 m/s^2).
    gyr_bias_sigma : float, rad/s
        Turn-on bias per axis left after the factory calibration.
    acc_bias_sigma : float, m/s^2
    gyr_bias_walk : float, rad/s/sqrt(s)
        Random walk of the bias during the trial.
    acc_bias_walk : float, m/s^2/sqrt(s)
    scale_sigma : float
        Residual scale error per axis after calibration (relative), gyroscope
        and accelerometer alike; off by default. MEMS IMUs keep 0.1-0.5 %:
        through fast turns it is an error proportional to the rate that no bias
        follows. Neither estimator models it (README, Known limitations).
    cross_axis_sigma : float, rad
        Residual axis misalignment (the off-diagonal entries of the same
        matrix); off by default.
    """

    enabled: bool = True
    gyr_noise_density: float = float(np.deg2rad(0.01))
    acc_noise_density: float = 200e-6 * 9.81
    gyr_bias_sigma: float = float(np.deg2rad(0.2))
    acc_bias_sigma: float = 0.02
    gyr_bias_walk: float = 5e-5
    acc_bias_walk: float = 5e-4
    scale_sigma: float = 0.0
    cross_axis_sigma: float = 0.0

    @classmethod
    def off(cls) -> "ImuErrorOptions":
        """Perfect IMUs."""
        return cls(False, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)

    def effective(self) -> "ImuErrorOptions":
        """These options, or :meth:`off` when not enabled."""
        return self if self.enabled else self.off()

    def noise_sigma(self, rate: float) -> tuple[float, float]:
        """Per-sample white-noise sigmas (gyroscope rad/s, accelerometer m/s^2) at ``rate`` Hz."""
        o = self.effective()
        return o.gyr_noise_density * np.sqrt(rate), o.acc_noise_density * np.sqrt(rate)


def bias_process(n: int, dt: float, turn_on_sigma: float, walk: float, rng: np.random.Generator) -> np.ndarray:
    """A 3-axis bias: a turn-on value plus a random walk.

    Parameters
    ----------
    n : int
    dt : float, s
    turn_on_sigma : float
        1-sigma of the initial value per axis.
    walk : float
        Random-walk intensity (unit per sqrt(s)).
    rng : np.random.Generator

    Returns
    -------
    (n, 3) array
    """
    b0 = turn_on_sigma * rng.normal(size=3)
    steps = walk * np.sqrt(dt) * rng.normal(size=(n, 3))
    steps[0] = 0.0
    return b0 + np.cumsum(steps, axis=0)


def imu_readings(truth: np.ndarray, noise_sigma: float, bias_sigma: float, bias_walk: float, dt: float,
                 rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """One 3-axis inertial sensor: truth + bias + white noise.

    Parameters
    ----------
    truth : (N, 3) array
        True angular rate [rad/s] or specific force [m/s^2].
    noise_sigma, bias_sigma, bias_walk : float
        See :class:`ImuErrorOptions` (per-sample sigma, turn-on sigma, walk).
    dt : float, s
    rng : np.random.Generator

    Returns
    -------
    reading : (N, 3) array
    bias : (N, 3) array
        The true bias.
    """
    n = truth.shape[0]
    bias = bias_process(n, dt, bias_sigma, bias_walk, rng)
    noise = noise_sigma * rng.normal(size=(n, 3))
    return truth + bias + noise, bias


def scale_matrices(scale_sigma: float, cross_axis_sigma: float, count: int, rng: np.random.Generator) -> np.ndarray:
    """Residual scale and misalignment of ``count`` 3-axis sensors: ``I + diag(s) + C``, (count, 3, 3).

    A reading is ``S @ truth + bias + noise``. Both sigmas are drawn whether or
    not they are zero, so that turning one off leaves the other's draws alone.
    """
    scale = scale_sigma * rng.normal(size=(count, 3))
    cross = cross_axis_sigma * rng.normal(size=(count, 3, 3))
    idx = np.arange(3)
    cross[:, idx, idx] = 0.0
    S = np.eye(3) + cross
    S[:, idx, idx] += scale
    return S


# --------------------------------------------------------------------------- packet loss


@dataclass
class PacketLossOptions:
    """Wireless (Awinda-like) sample loss: each unit independently loses bursts of samples.

    Attributes
    ----------
    enabled : bool
    rate : float
        Expected share of lost samples per unit (0 for none).
    burst_min, burst_max : int
        Burst lengths are uniform on these (inclusive), in samples.
    """

    enabled: bool = True
    rate: float = 0.01
    burst_min: int = 1
    burst_max: int = 5

    @classmethod
    def off(cls) -> "PacketLossOptions":
        """No samples lost."""
        return cls(enabled=False, rate=0.0)

    def effective(self) -> "PacketLossOptions":
        return self if self.enabled else self.off()


def _lost_share(p: float, lo: int, hi: int) -> float:
    """Expected share of lost samples when a burst starts at each sample with probability p.

    Sample k is kept iff no burst starting at k - j (j = 0 .. hi-1) is longer than j.
    """
    j = np.arange(hi)
    longer = np.where(j < lo, 1.0, (hi - j) / (hi - lo + 1))
    return 1.0 - float(np.prod(1.0 - p * longer))


def burst_start_probability(rate: float, lo: int, hi: int) -> float:
    """Per-sample burst start probability that makes the expected lost share ``rate`` (bisection)."""
    a, b = 0.0, 1.0
    for _ in range(60):
        m = 0.5 * (a + b)
        a, b = (m, b) if _lost_share(m, lo, hi) < rate else (a, m)
    return 0.5 * (a + b)


def loss_mask(n: int, opts: PacketLossOptions, rng: np.random.Generator) -> np.ndarray:
    """Samples lost by one wireless unit.

    The first sample is always kept: a recording starts once every unit streams.

    Parameters
    ----------
    n : int
    opts : PacketLossOptions
    rng : np.random.Generator

    Returns
    -------
    (n,) bool array, True where lost
    """
    opts_e = opts.effective()
    u = rng.uniform(size=n)
    lengths = rng.integers(opts.burst_min, opts.burst_max + 1, size=n)
    lost = np.zeros(n, dtype=bool)
    if opts_e.rate <= 0.0:
        return lost
    p = burst_start_probability(opts_e.rate, opts.burst_min, opts.burst_max)
    for k in np.flatnonzero(u < p):
        lost[k:k + lengths[k]] = True
    lost[0] = False
    return lost


# --------------------------------------------------------------------------- magnetometers


@dataclass
class MagnetometerErrorOptions:
    """Magnetometer errors and the physics of the field they measure.

    Attributes
    ----------
    enabled : bool
    noise_uT : float, uT
        White noise per axis (HMC5883L: about 0.2 uT).
    scale_sigma : float
        Residual scale error per axis after calibration (relative).
    cross_axis_sigma : float, rad
        Residual misalignment / cross-axis coupling: each off-diagonal entry of
        the residual calibration map A_l = I + E.
    range_uT : float or None, uT
        Saturation: a component is clipped to +-range (HMC5883L at +-1.3 Ga).
    field_model : str
        ``"cylinder"``: the exact field of the uniformly magnetised cylinder
        (magpylib); ``"dipole"``: the point-dipole approximation the estimators use.
    gradient_uT_per_m : float, uT/m
        Spectral norm of a constant, curl- and divergence-free gradient of the
        earth field (a symmetric traceless 3x3 matrix of random orientation).
    """

    enabled: bool = True
    noise_uT: float = 0.2
    scale_sigma: float = 0.004
    cross_axis_sigma: float = float(np.deg2rad(0.4))
    range_uT: float | None = 130.0
    field_model: str = "cylinder"
    gradient_uT_per_m: float = 0.3

    @classmethod
    def off(cls) -> "MagnetometerErrorOptions":
        """Perfect magnetometers in a homogeneous earth field, dipole magnet."""
        return cls(False, 0.0, 0.0, 0.0, None, "dipole", 0.0)

    def effective(self) -> "MagnetometerErrorOptions":
        return self if self.enabled else self.off()

    @property
    def gain_sigma(self) -> float:
        """The ``/setup/sigma/mag_gain`` value: the larger of the residual scale and cross-axis sigmas."""
        o = self.effective()
        return float(max(o.scale_sigma, o.cross_axis_sigma))


FIELD_MODELS = ("cylinder", "dipole")


def calibration_residuals(n_mag: int, opts: MagnetometerErrorOptions, rng: np.random.Generator) -> np.ndarray:
    """True residual calibration maps A_l = I + E_l (diagonal: scale, off-diagonal: cross-axis).

    Returns
    -------
    (L, 3, 3) array
    """
    o = opts.effective()
    z = rng.normal(size=(n_mag, 3, 3))
    sig = np.full((3, 3), o.cross_axis_sigma)
    np.fill_diagonal(sig, o.scale_sigma)
    return np.eye(3) + sig * z


def field_gradient(opts: MagnetometerErrorOptions, rng: np.random.Generator) -> np.ndarray:
    """A constant earth-field gradient dB/dp in frame g, (3, 3) uT/m.

    A source-free static field has zero curl and divergence, so its gradient
    is symmetric and traceless; the random one is scaled to the configured
    spectral norm.
    """
    o = opts.effective()
    M = rng.normal(size=(3, 3))
    G = 0.5 * (M + M.T)
    G -= np.trace(G) / 3.0 * np.eye(3)
    norm = np.linalg.norm(G, 2)
    return o.gradient_uT_per_m * G / norm if norm > 0 else G


def dipole_field_uT(offset: np.ndarray, moment: np.ndarray) -> np.ndarray:
    """Point-dipole field [uT] at ``offset`` [m] from a moment ``moment`` [A m^2], both (..., 3).

    mu0/4pi = 1e-7 T m/A = 0.1 uT m/A.
    """
    return dipole_field(offset, moment, scale=0.1)


def cylinder_field_uT(offset_m: np.ndarray, diameter: float, height: float, polarization: float) -> np.ndarray:
    """Exact field [uT] of a uniformly magnetised cylinder, in its own frame.

    The cylinder is centred at the origin with its axis and polarization along z.
    magpylib (>= 5) works in SI: positions in m, polarization and B in T.

    Parameters
    ----------
    offset_m : (..., 3) array, m
        Observer positions relative to the magnet centre, magnet frame.
    diameter, height : float, m
    polarization : float, T

    Returns
    -------
    (..., 3) array, uT
    """
    import magpylib  # imported here: it is slow to import and only the cylinder model needs it

    magnet = magpylib.magnet.Cylinder(polarization=(0.0, 0.0, polarization), dimension=(diameter, height))
    obs = np.asarray(offset_m, dtype=float).reshape(-1, 3)
    B = np.asarray(magnet.getB(obs)).reshape(np.shape(offset_m))
    return 1e6 * B


def magnet_field_b(p_l: np.ndarray, p_mb: np.ndarray, R_bm: np.ndarray, moment_m: np.ndarray, model: str,
                   diameter: float, height: float, polarization: float) -> np.ndarray:
    """The magnet's field at each magnetometer, frame b, uT.

    Parameters
    ----------
    p_l : (L, 3) array, m
        Magnetometer positions, frame b.
    p_mb : (N, 3) array, m
        Magnet centre, frame b.
    R_bm : (N, 3, 3) array
        Magnet orientation w.r.t. frame b (R_bt R_tm).
    moment_m : (3,) array, A m^2
        Moment in the magnet frame (used by the dipole model).
    model : str
        ``"cylinder"`` or ``"dipole"``.
    diameter, height, polarization : float
        Cylinder geometry [m] and polarization [T].

    Returns
    -------
    (N, L, 3) array, uT
    """
    offset_b = p_l[None, :, :] - p_mb[:, None, :]                       # magnet -> magnetometer
    if model == "dipole":
        m_b = np.einsum("nij,j->ni", R_bm, moment_m)
        return dipole_field_uT(offset_b, m_b[:, None, :])
    offset_m = np.einsum("nji,nlj->nli", R_bm, offset_b)                 # into the magnet frame
    B_m = cylinder_field_uT(offset_m, diameter, height, polarization)
    return np.einsum("nij,nlj->nli", R_bm, B_m)


def magnetometer_readings(z_b: np.ndarray, R_bl: np.ndarray, calibration: np.ndarray, noise_sigma: float,
                          mag_range: float | None, rng: np.random.Generator) -> np.ndarray:
    """Readings of L magnetometers from the field at each of them.

    ``y_l = clip(A_l R_bl^T z_l + noise, -range, range)``: the calibrated
    output keeps a small residual map A_l; a saturated component reads exactly
    the range limit (the paper's ML calibration does not undo clipping).

    Parameters
    ----------
    z_b : (N, L, 3) array, unit of /mag
        Total field at each magnetometer, frame b.
    R_bl : (L, 3, 3) array
    calibration : (L, 3, 3) array
        A_l.
    noise_sigma : float, unit of /mag
    mag_range : float or None, unit of /mag
    rng : np.random.Generator

    Returns
    -------
    (N, L, 3) array, unit of /mag, frame of each magnetometer
    """
    M = calibration @ np.swapaxes(R_bl, -1, -2)
    y = np.einsum("lij,nlj->nli", M, z_b)
    y = y + noise_sigma * rng.normal(size=y.shape)
    if mag_range is not None:
        y = np.clip(y, -mag_range, mag_range)
    return y
