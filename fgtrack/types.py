"""In-memory forms of the recording and estimate files (format version 1).

The file contract is in README.md ("File formats"); these dataclasses hold
exactly what the files hold, in SI units, quaternions (w, x, y, z).
Reading, writing and validation live in :mod:`fgtrack.recording`.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from fgtrack.errors import InputError

#: Standard gravity [m/s^2], the default of ``/setup/gravity``.
GRAVITY = 9.81


@dataclass
class Setup:
    """Geometry and constants of one recording (the ``/setup`` group).

    Attributes
    ----------
    mag_position : (L, 3) array, m
        p^b_l, magnetometer l's position in the base frame.
    mag_orientation : (L, 4) array
        q_bl, magnetometer l's orientation w.r.t. the base (identity if absent in the file).
    magnet_position : (3,) array or None, m
        p^t_m, the magnet's centre in the target frame; None in a trunk-only
        recording (no hand unit, no magnet).
    magnet_orientation : (4,) array or None
        q_tm (identity if absent in the file; None when there is no magnet).
    magnet_moment : (3,) array or None, A m^2
        Dipole moment in the magnet frame; None when there is no magnet.
    earth_field_uT : float, uT
        Norm of the local earth field.
    mag_unit : str
        ``"normalized"`` or ``"uT"``: the unit of ``/mag``.
    gravity : float, m/s^2
        Norm of gravity; gravity in frame g is (0, 0, -gravity).
    mag_range : float or None
        A magnetometer component whose magnitude reaches this (unit of /mag) is saturated.
    sigma : dict
        1-sigma uncertainties of the setup values (``/setup/sigma/*``); see
        :data:`DEFAULT_SIGMA` for the keys and defaults.
    """

    mag_position: np.ndarray
    magnet_position: np.ndarray | None
    magnet_moment: np.ndarray | None
    earth_field_uT: float
    mag_unit: str = "normalized"
    mag_orientation: np.ndarray | None = None
    magnet_orientation: np.ndarray | None = None
    gravity: float = GRAVITY
    mag_range: float | None = None
    sigma: dict = field(default_factory=dict)

    def __post_init__(self):
        self.mag_position = np.asarray(self.mag_position, dtype=float).reshape(-1, 3)
        L = self.mag_position.shape[0]
        if self.mag_orientation is None:
            self.mag_orientation = np.tile([1.0, 0.0, 0.0, 0.0], (L, 1))
        self.mag_orientation = np.asarray(self.mag_orientation, dtype=float).reshape(L, 4)
        if (self.magnet_position is None) != (self.magnet_moment is None):
            raise InputError("setup: magnet_position and magnet_moment must both be given or both be None")
        if self.has_magnet:
            if self.magnet_orientation is None:
                self.magnet_orientation = np.array([1.0, 0.0, 0.0, 0.0])
            self.magnet_orientation = np.asarray(self.magnet_orientation, dtype=float).reshape(4)
            self.magnet_position = np.asarray(self.magnet_position, dtype=float).reshape(3)
            self.magnet_moment = np.asarray(self.magnet_moment, dtype=float).reshape(3)
        else:
            self.magnet_orientation = None
        self.earth_field_uT = float(self.earth_field_uT)
        self.gravity = float(self.gravity)

    @property
    def has_magnet(self) -> bool:
        """True when the setup has a magnet on a hand unit (False for a trunk-only recording)."""
        return self.magnet_position is not None

    @property
    def n_mag(self) -> int:
        """Number of magnetometers L."""
        return self.mag_position.shape[0]

    @property
    def field_scale(self) -> float:
        """Factor k such that the dipole field in the unit of /mag is ``k * J(r) m``.

        mu0 / (4 pi) = 1e-7 T m / A, so with r in m and m in A m^2 the field is
        ``1e-7 * J(r) m`` tesla, ``0.1 * J(r) m`` microtesla.
        """
        k_uT = 0.1
        return k_uT if self.mag_unit == "uT" else k_uT / self.earth_field_uT

    def subset(self, mags) -> "Setup":
        """The same setup restricted to the magnetometers with indices ``mags``."""
        mags = list(mags)
        return Setup(
            mag_position=self.mag_position[mags],
            mag_orientation=self.mag_orientation[mags],
            magnet_position=self.magnet_position,
            magnet_orientation=self.magnet_orientation,
            magnet_moment=self.magnet_moment,
            earth_field_uT=self.earth_field_uT,
            mag_unit=self.mag_unit,
            gravity=self.gravity,
            mag_range=self.mag_range,
            sigma={k: (np.asarray(v)[mags] if np.ndim(v) >= 1 and np.shape(v)[0] == self.n_mag and k.startswith("mag_") else v)
                   for k, v in self.sigma.items()},
        )


# --------------------------------------------------------------------------- the setup's priors

#: Documented 1-sigma defaults of ``/setup/sigma/*`` where the file has none:
#: ``magnet_moment`` relative (fraction of the moment's norm), positions in m,
#: ``mag_orientation`` in rad, ``mag_gain`` dimensionless (residual scale and
#: cross-axis error of each magnetometer's calibration).
DEFAULT_SIGMA = {
    "magnet_moment": 0.03,
    "magnet_position": 0.002,
    "mag_position": 0.002,
    "mag_orientation": 0.01,
    "mag_gain": 0.004,
}


def setup_sigma(setup: Setup, key: str):
    """The 1-sigma uncertainty ``key`` of a setup, or its documented default.

    Parameters
    ----------
    setup : Setup
    key : str
        One of the keys of :data:`DEFAULT_SIGMA`.

    Returns
    -------
    float or (L,) array
        In the unit of that key (see :data:`DEFAULT_SIGMA`); ``mag_*`` keys may
        be per magnetometer.
    """
    if key not in DEFAULT_SIGMA:
        raise KeyError(f"unknown sigma {key!r}, expected one of {', '.join(DEFAULT_SIGMA)}")
    return setup.sigma.get(key, DEFAULT_SIGMA[key])


def mag_map_prior_sigma(setup: Setup) -> np.ndarray:
    """Per-entry 1-sigma of each magnetometer's residual calibration map D_l (A_l = I + D_l).

    The prior both estimators put on the maps: ``/setup/sigma/mag_map`` where
    the setup has it (a calibration's uncertainty), else from the scalars:
    ``mag_gain`` on every entry plus, off the diagonal, ``mag_orientation`` (a
    small rotation error of R_bl is an antisymmetric part of D_l), i.e. the
    diagonal of :func:`factors.calibration.map_prior_covariance`.

    Returns
    -------
    (L, 9) array
        Dimensionless, row-major entries of each D_l.
    """
    L = setup.n_mag
    if "mag_map" in setup.sigma:
        return np.asarray(setup.sigma["mag_map"], dtype=float).reshape(L, 9)
    gain = np.broadcast_to(np.asarray(setup_sigma(setup, "mag_gain"), dtype=float), (L,))
    orient = np.broadcast_to(np.asarray(setup_sigma(setup, "mag_orientation"), dtype=float), (L,))
    off = np.sqrt(gain**2 + orient**2)
    return np.where(np.eye(3, dtype=bool)[None], gain[:, None, None], off[:, None, None]).reshape(L, 9)


@dataclass
class Reference:
    """Reference trajectory (``/reference``): optical system or simulation truth.

    A missing sample is a row of NaN. A trunk-only recording's reference has
    ``p_tb = q_bt = None``.

    Attributes
    ----------
    time : (M,) array, s
    p_tb : (M, 3) array or None, m
    q_bt : (M, 4) array or None
    q_gb : (M, 4) array
    setup : Setup or None
        True setup values (simulations only, ``/reference/setup``).
    extra : dict
        Further truth datasets a simulator may add (e.g. ``v_tb``, biases).
    valid : (M,) bool array or None
        ``/reference/valid``: the samples that count for error metrics (e.g. a
        dataset's movement phases); None means every sample counts.
    """

    time: np.ndarray
    p_tb: np.ndarray | None
    q_bt: np.ndarray | None
    q_gb: np.ndarray
    setup: Setup | None = None
    extra: dict = field(default_factory=dict)
    valid: np.ndarray | None = None


@dataclass
class Recording:
    """One trial (the recording file).

    Attributes
    ----------
    time : (N,) array, s
    base_acc, target_acc : (N, 3) arrays, m/s^2, specific force in the IMU's frame
    base_gyr, target_gyr : (N, 3) arrays, rad/s
        ``target_acc = target_gyr = None`` in a trunk-only recording (no
        ``/target``: the base unit alone, e.g. a 9-axis IMU).
    mag : (N, L, 3) array, unit ``setup.mag_unit``, in each magnetometer's frame
    setup : Setup
    reference : Reference or None
    attrs : dict
        Further file attributes (e.g. simulator condition and seed).
    """

    time: np.ndarray
    base_acc: np.ndarray
    base_gyr: np.ndarray
    target_acc: np.ndarray | None
    target_gyr: np.ndarray | None
    mag: np.ndarray
    setup: Setup
    reference: Reference | None = None
    attrs: dict = field(default_factory=dict)

    @property
    def n(self) -> int:
        return self.time.shape[0]

    @property
    def trunk_only(self) -> bool:
        """True when the recording holds the base unit alone (no ``/target``, no magnet)."""
        return self.target_acc is None

    @property
    def dt(self) -> float:
        """Median sample period [s]."""
        return float(np.median(np.diff(self.time)))

    def select_magnetometers(self, mags) -> "Recording":
        """A copy using only the magnetometers with indices ``mags`` (e.g. ``[0]``)."""
        mags = list(mags)
        return Recording(
            time=self.time, base_acc=self.base_acc, base_gyr=self.base_gyr,
            target_acc=self.target_acc, target_gyr=self.target_gyr,
            mag=self.mag[:, mags], setup=self.setup.subset(mags),
            reference=self.reference, attrs=dict(self.attrs),
        )


class Extra:
    """Names of the ``Estimate.extra`` datasets, declared once; both estimators write them alike.

    The smoother reads an EKF estimate's entries under the same names (its initial guess).
    Calibration entries are ``CALIBRATION + group`` and, with their posterior 1-sigma,
    ``CALIBRATION_SIGMA + group``, for the groups in :data:`CALIBRATION_GROUPS`.

    ======================  ===========  =====================================================
    name                    shape        meaning
    ======================  ===========  =====================================================
    ``bias/base_acc``       (N, 3)       base accelerometer bias [m/s^2] (smoother only)
    ``bias/base_gyr``       (N, 3)       base gyroscope bias [rad/s]
    ``bias/target_acc``     (N, 3)       target accelerometer bias [m/s^2]
    ``bias/target_gyr``     (N, 3)       target gyroscope bias [rad/s]
    ``mag_disturbed``       (N, L) bool  magnetometer l left out as locally disturbed
    ``lost``                (N,) int8    no fix on the magnet (position held)
    ``calibration/...``     see group    the magnetic calibration (EKF: at the last sample)
    ======================  ===========  =====================================================
    """

    BIAS_BASE_ACC = "bias/base_acc"
    BIAS_BASE_GYR = "bias/base_gyr"
    BIAS_TARGET_ACC = "bias/target_acc"
    BIAS_TARGET_GYR = "bias/target_gyr"
    MAG_DISTURBED = "mag_disturbed"
    LOST = "lost"
    CALIBRATION = "calibration/"
    CALIBRATION_SIGMA = "calibration_sigma/"
    #: (group, shape): moment scale (), magnet offset p^t_m (3,) [m], magnetometer positions (L, 3) [m],
    #: residual calibration maps (L, 3, 3).
    CALIBRATION_GROUPS = ("moment_scale", "magnet_position", "mag_position", "mag_gain")


@dataclass
class Estimate:
    """One estimated trajectory (the estimate file).

    Attributes
    ----------
    time : (N,) array, s
    p_tb, v_tb : (N, 3) arrays or None, m and m/s, in frame b
        None in an estimate of a trunk-only recording.
    q_bt : (N, 4) array or None
        None in an estimate of a trunk-only recording.
    q_gb : (N, 4) array
    method : str
        ``"ekf"``, ``"smoother"``, ...
    earth_field : (N, 3) or (3,) array, unit of the recording's /mag
    cov_p_tb : (N, 3, 3) array or None, m^2
    cov_q_gb : (N, 3, 3) array or None, rad^2
        Covariance of the error angle of R_gb as a right perturbation
        (R_gb,true = R_gb Exp(delta), delta in frame b).
    extra : dict
        Further named datasets (biases, calibration, diagnostics) written as they are.
    attrs : dict
        Further file attributes (options, iterations, cost).
    """

    time: np.ndarray
    p_tb: np.ndarray | None
    v_tb: np.ndarray | None
    q_bt: np.ndarray | None
    q_gb: np.ndarray
    method: str
    earth_field: np.ndarray
    cov_p_tb: np.ndarray | None = None
    extra: dict = field(default_factory=dict)
    attrs: dict = field(default_factory=dict)
    cov_q_gb: np.ndarray | None = None

    @property
    def trunk_only(self) -> bool:
        """True for an estimate of the trunk's orientation alone (no ``/p_tb``, ``/v_tb``, ``/q_bt``)."""
        return self.p_tb is None
