"""Self-calibration variables of the magnetic model: which exist, their priors, initial values.

``calibrate`` selects the variables (each with a prior from ``/setup/sigma`` or
its documented default, :data:`fgtrack.recording.DEFAULT_SIGMA`):

- ``"none"``: the setup values are used as they are;
- ``"geometry"``: moment scale s (1-D: the moment's *direction* trades off
  against the hand orientation, so only its size is estimated), magnet offset
  p^t_m (3-D) and each magnetometer's position p^b_l (3-D each; magnetometer 0
  at the base IMU is ruler-measured too);
- ``"full"``: also each magnetometer's residual linear map ``A_l = I + D_l``
  (9-D each, row-major). Without it the geometry absorbs magnetometer scale and
  misalignment errors (gtsam-notes: moment scales 0.87-1.16, positions 4-13 mm off).

Prior of ``D_l``: its entries are a gain/cross-axis error (1-sigma ``mag_gain``
each) plus a small rotation ``-[eps]x`` of the magnetometer's frame (1-sigma
``mag_orientation`` per axis), because ``R_bl Exp(eps)`` in the model is, to
first order, ``A_l = I - [eps]x``. The covariance of vec(D_l) is therefore
``gain^2 I_9 + orient^2 sum_i vec(K_i) vec(K_i)^T`` with ``K_i = [e_i]x``.
Where the setup has ``/setup/sigma/mag_map`` (a calibration's per-entry
uncertainty), it replaces this prior:
``fgtrack.recording.mag_map_prior_sigma``, as in the EKF.
Parameters the motion cannot separate (e.g. the magnet offset when the hand
does not rotate relative to the trunk) simply stay at their priors. A group
whose prior sigma is zero (a setup declared exact, e.g. an ideal simulation)
is not estimated at all: a zero-sigma prior would be an infinite weight.
"""

from __future__ import annotations

from dataclasses import dataclass

import gtsam
import numpy as np

from factors import keys

from fgtrack.errors import InputError
from fgtrack.models.magnetic import MagneticParams
from fgtrack.recording import mag_map_prior_sigma, setup_sigma
from fgtrack.rotations import skew

#: Accepted values of ``calibrate``.
CALIBRATE_MODES = ("none", "geometry", "full")


def check_mode(mode: str) -> str:
    """``mode`` if it is one of :data:`CALIBRATE_MODES`, else InputError."""
    if mode not in CALIBRATE_MODES:
        raise InputError(f"calibrate: {mode!r}, expected one of {', '.join(CALIBRATE_MODES)}")
    return mode


def _per_mag(value, n_mag: int) -> np.ndarray:
    return np.broadcast_to(np.asarray(value, dtype=float), (n_mag,)).copy()


@dataclass(frozen=True)
class CalibrationLayout:
    """Which calibration variable groups exist.

    Attributes
    ----------
    scale : bool
        Moment scale s0.
    magnet : bool
        Magnet offset m0.
    positions : bool
        Magnetometer positions p(l).
    maps : bool
        Residual maps a(l).
    """

    scale: bool = False
    magnet: bool = False
    positions: bool = False
    maps: bool = False

    @classmethod
    def of(cls, setup, mode: str) -> "CalibrationLayout":
        """The groups of ``mode`` whose prior sigma (from the setup) is positive."""
        check_mode(mode)
        geometry, full = mode in ("geometry", "full"), mode == "full"
        L = setup.n_mag
        positive = lambda key: bool(np.all(_per_mag(setup_sigma(setup, key), L) > 0))
        return cls(
            scale=geometry and positive("magnet_moment"),
            magnet=geometry and positive("magnet_position"),
            positions=geometry and positive("mag_position"),
            maps=full and positive("mag_gain"),
        )


def map_prior_covariance(gain: float, orientation: float) -> np.ndarray:
    """(9, 9) covariance of vec(D_l), row-major (see the module docstring)."""
    cov = gain**2 * np.eye(9)
    for i in range(3):
        k = skew(np.eye(3)[i]).ravel()
        cov += orientation**2 * np.outer(k, k)
    return cov


@dataclass
class CalibrationPrior:
    """Calibration carried over from an earlier smoothed trial of the same, unchanged setup.

    A lab calibrates once in a trial whose motion separates the parameters
    (the hand moving relative to the trunk, the trunk turning) and reuses the
    result where the motion cannot (condition 2: the hand still relative to the
    trunk). The earlier posterior replaces the ``/setup/sigma`` prior of each
    group it holds: mean and marginal 1-sigma per entry (correlations dropped,
    which leaves the prior no tighter than the posterior's diagonal).
    Groups it lacks keep the setup's prior. Shapes as in ``Estimate.extra``
    (``calibration/*`` and ``calibration_sigma/*``); None: group absent.

    Attributes
    ----------
    moment_scale, moment_scale_sigma : float or None
    magnet_position, magnet_position_sigma : (3,) arrays or None, m
    mag_position, mag_position_sigma : (L, 3) arrays or None, m
    mag_gain, mag_gain_sigma : (L, 3, 3) arrays or None
        The maps A_l and the sigma of their entries.
    """

    moment_scale: float | None = None
    moment_scale_sigma: float | None = None
    magnet_position: np.ndarray | None = None
    magnet_position_sigma: np.ndarray | None = None
    mag_position: np.ndarray | None = None
    mag_position_sigma: np.ndarray | None = None
    mag_gain: np.ndarray | None = None
    mag_gain_sigma: np.ndarray | None = None

    _GROUPS = ("moment_scale", "magnet_position", "mag_position", "mag_gain")

    @classmethod
    def from_extra(cls, extra: dict, source: str = "estimate") -> "CalibrationPrior":
        """From an estimate's ``extra`` (the smoother run with ``calibration_covariance`` or ``--covariance``).

        Raises
        ------
        InputError
            When it holds no calibration with its sigma, or a sigma that is not positive and finite.
        """
        kw = {}
        for g in cls._GROUPS:
            mean, sigma = extra.get(f"calibration/{g}"), extra.get(f"calibration_sigma/{g}")
            if mean is None or sigma is None:
                continue
            mean, sigma = np.asarray(mean, dtype=float), np.asarray(sigma, dtype=float)
            if sigma.size == mean.size:
                sigma = sigma.reshape(mean.shape)
            if mean.shape != sigma.shape or not np.all(np.isfinite(mean)) or not np.all(np.isfinite(sigma)) \
                    or not np.all(sigma > 0):
                raise InputError(f"{source}: calibration_sigma/{g} must be positive and finite, shaped like "
                                 f"calibration/{g} {mean.shape}")
            kw[g] = float(mean) if g == "moment_scale" else mean
            kw[f"{g}_sigma"] = float(sigma) if g == "moment_scale" else sigma
        if not kw:
            raise InputError(f"{source}: no calibration/* with calibration_sigma/* (smooth that trial with "
                             "--covariance to write them)")
        return cls(**kw)

    def check(self, n_mag: int) -> None:
        """InputError unless the per-magnetometer groups have ``n_mag`` rows."""
        for g, shape in (("mag_position", (n_mag, 3)), ("mag_gain", (n_mag, 3, 3))):
            value = getattr(self, g)
            if value is not None and np.shape(value) != shape:
                raise InputError(f"calibration prior: {g} has shape {np.shape(value)}, the recording needs {shape}")

    def select(self, indices) -> "CalibrationPrior":
        """The prior of the magnetometers ``indices`` (as :meth:`Recording.select_magnetometers`)."""
        idx = list(indices)
        pick = lambda a: None if a is None else np.asarray(a)[idx]  # noqa: E731
        return CalibrationPrior(self.moment_scale, self.moment_scale_sigma, self.magnet_position,
                                self.magnet_position_sigma, pick(self.mag_position), pick(self.mag_position_sigma),
                                pick(self.mag_gain), pick(self.mag_gain_sigma))


def _means(setup, prior: CalibrationPrior | None) -> dict:
    """Prior means of the variables: the carried-over calibration where given, else the setup (D_l = 0)."""
    p = prior or CalibrationPrior()
    L = setup.n_mag
    return {
        "scale": np.array([1.0 if p.moment_scale is None else p.moment_scale]),
        "magnet": np.array(setup.magnet_position if p.magnet_position is None else p.magnet_position, dtype=float),
        "positions": np.array(setup.mag_position if p.mag_position is None else p.mag_position, dtype=float),
        "maps": np.zeros((L, 9)) if p.mag_gain is None else (np.asarray(p.mag_gain) - np.eye(3)).reshape(L, 9),
    }


def insert_initial(values: gtsam.Values, setup, layout: CalibrationLayout,
                   prior: CalibrationPrior | None = None) -> None:
    """Insert the calibration variables of ``layout`` at their prior means (setup values, D_l = 0, or ``prior``)."""
    m = _means(setup, prior)
    if layout.scale:
        values.insert(keys.MOMENT_SCALE, m["scale"])
    if layout.magnet:
        values.insert(keys.MAGNET_OFFSET, m["magnet"])
    if layout.positions:
        for l in range(setup.n_mag):
            values.insert(keys.mag_position(l), m["positions"][l])
    if layout.maps:
        for l in range(setup.n_mag):
            values.insert(keys.mag_calibration(l), m["maps"][l])


def prior_factors(setup, layout: CalibrationLayout,
                  prior: CalibrationPrior | None = None) -> gtsam.NonlinearFactorGraph:
    """C++ prior factors of the calibration variables of ``layout``: /setup/sigma about the setup, or ``prior``."""
    graph = gtsam.NonlinearFactorGraph()
    L = setup.n_mag
    p = prior or CalibrationPrior()
    m = _means(setup, prior)
    diagonal = lambda sigma: gtsam.noiseModel.Diagonal.Sigmas(np.asarray(sigma, dtype=float).ravel())  # noqa: E731
    if layout.scale:
        s_moment = float(setup_sigma(setup, "magnet_moment")) if p.moment_scale_sigma is None else p.moment_scale_sigma
        graph.add(gtsam.PriorFactorVector(keys.MOMENT_SCALE, m["scale"], gtsam.noiseModel.Isotropic.Sigma(1, s_moment)))
    if layout.magnet:
        model = (gtsam.noiseModel.Isotropic.Sigma(3, float(setup_sigma(setup, "magnet_position")))
                 if p.magnet_position_sigma is None else diagonal(p.magnet_position_sigma))
        graph.add(gtsam.PriorFactorVector(keys.MAGNET_OFFSET, m["magnet"], model))
    if layout.positions:
        s_pos = _per_mag(setup_sigma(setup, "mag_position"), L)
        for l in range(L):
            model = (gtsam.noiseModel.Isotropic.Sigma(3, s_pos[l]) if p.mag_position_sigma is None
                     else diagonal(p.mag_position_sigma[l]))
            graph.add(gtsam.PriorFactorVector(keys.mag_position(l), m["positions"][l], model))
    if layout.maps:
        gain = _per_mag(setup_sigma(setup, "mag_gain"), L)
        orient = _per_mag(setup_sigma(setup, "mag_orientation"), L)
        for l in range(L):
            if p.mag_gain_sigma is not None:
                model = diagonal(p.mag_gain_sigma[l])
            elif "mag_map" in setup.sigma:  # a calibration's own per-entry uncertainty
                model = diagonal(mag_map_prior_sigma(setup)[l])
            else:
                model = gtsam.noiseModel.Gaussian.Covariance(map_prior_covariance(gain[l], orient[l]))
            graph.add(gtsam.PriorFactorVector(keys.mag_calibration(l), m["maps"][l], model))
    return graph


def read_params(values: gtsam.Values, setup, layout: CalibrationLayout) -> MagneticParams:
    """The magnetic parameters at ``values`` (setup values where not estimated)."""
    params = MagneticParams.from_setup(setup)
    if layout.scale:
        params.moment_scale = float(values.atVector(keys.MOMENT_SCALE)[0])
    if layout.magnet:
        params.magnet_position = np.array(values.atVector(keys.MAGNET_OFFSET))
    if layout.positions:
        params.mag_position = np.stack([values.atVector(keys.mag_position(l)) for l in range(setup.n_mag)])
    if layout.maps:
        params.calibration = np.eye(3) + np.stack(
            [values.atVector(keys.mag_calibration(l)).reshape(3, 3) for l in range(setup.n_mag)])
    return params


def calibration_extra(params: MagneticParams) -> dict:
    """Estimate.extra entries of the calibration (names ``calibration/...``)."""
    return {
        "calibration/moment_scale": np.array(params.moment_scale),
        "calibration/magnet_position": np.array(params.magnet_position),
        "calibration/mag_position": np.array(params.mag_position),
        "calibration/mag_gain": np.array(params.calibration),
    }
