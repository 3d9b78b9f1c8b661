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
Parameters the motion cannot separate (e.g. the magnet offset when the hand
does not rotate relative to the trunk) simply stay at their priors. A group
whose prior sigma is zero (a setup declared exact, e.g. an ideal simulation)
is not estimated at all: a zero-sigma prior would be an infinite weight.
"""

from __future__ import annotations

import gtsam
import numpy as np

from factors import keys
from dataclasses import dataclass

from fgtrack.errors import InputError
from fgtrack.models.magnetic import MagneticParams
from fgtrack.recording import setup_sigma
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


def insert_initial(values: gtsam.Values, setup, layout: CalibrationLayout) -> None:
    """Insert the calibration variables of ``layout`` at the setup's values (D_l = 0)."""
    if layout.scale:
        values.insert(keys.MOMENT_SCALE, np.array([1.0]))
    if layout.magnet:
        values.insert(keys.MAGNET_OFFSET, np.array(setup.magnet_position, dtype=float))
    if layout.positions:
        for l in range(setup.n_mag):
            values.insert(keys.mag_position(l), np.array(setup.mag_position[l], dtype=float))
    if layout.maps:
        for l in range(setup.n_mag):
            values.insert(keys.mag_calibration(l), np.zeros(9))


def prior_factors(setup, layout: CalibrationLayout) -> gtsam.NonlinearFactorGraph:
    """C++ prior factors of the calibration variables of ``layout`` (centred on the setup)."""
    graph = gtsam.NonlinearFactorGraph()
    L = setup.n_mag
    if layout.scale:
        s_moment = float(setup_sigma(setup, "magnet_moment"))
        graph.add(gtsam.PriorFactorVector(keys.MOMENT_SCALE, np.array([1.0]),
                                          gtsam.noiseModel.Isotropic.Sigma(1, s_moment)))
    if layout.magnet:
        s_magnet = float(setup_sigma(setup, "magnet_position"))
        graph.add(gtsam.PriorFactorVector(keys.MAGNET_OFFSET, np.array(setup.magnet_position, dtype=float),
                                          gtsam.noiseModel.Isotropic.Sigma(3, s_magnet)))
    if layout.positions:
        s_pos = _per_mag(setup_sigma(setup, "mag_position"), L)
        for l in range(L):
            graph.add(gtsam.PriorFactorVector(keys.mag_position(l), np.array(setup.mag_position[l], dtype=float),
                                              gtsam.noiseModel.Isotropic.Sigma(3, s_pos[l])))
    if layout.maps:
        gain = _per_mag(setup_sigma(setup, "mag_gain"), L)
        orient = _per_mag(setup_sigma(setup, "mag_orientation"), L)
        for l in range(L):
            model = gtsam.noiseModel.Gaussian.Covariance(map_prior_covariance(gain[l], orient[l]))
            graph.add(gtsam.PriorFactorVector(keys.mag_calibration(l), np.zeros(9), model))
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
