"""Self-calibration variables of the magnetic model: which exist, their priors, initial values.

``calibrate`` selects the variables (each with a prior of the setup's 1-sigma,
``/setup/sigma`` or its documented default, :data:`fgtrack.types.DEFAULT_SIGMA`,
passed in as ``sigma``: a mapping of those keys, resolved by the smoother):

- ``"none"``: the setup values are used as they are;
- ``"geometry"``: moment scale s (1-D: the moment's *direction* trades off
  against the hand orientation, so only its size is estimated), magnet offset
  p^t_m (3-D) and each magnetometer's position p^b_l (3-D each; magnetometer 0
  at the base IMU is ruler-measured too);
- ``"full"``: also each magnetometer's residual linear map ``A_l = I + D_l``
  (9-D each, row-major). Without it the geometry absorbs magnetometer scale and
  misalignment errors into wrong moment scales and magnetometer positions.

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

from dataclasses import dataclass

import gtsam
import numpy as np

from factors import keys
from fgtrack.models.magnetic import MagneticParams
from fgtrack.rotations import skew

#: Accepted values of ``calibrate``.
CALIBRATE_MODES = ("none", "geometry", "full")

#: The setup uncertainties the calibration priors use (keys of ``sigma``).
SIGMA_KEYS = ("magnet_moment", "magnet_position", "mag_position", "mag_gain", "mag_orientation")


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
    def of(cls, sigma, mode: str) -> "CalibrationLayout":
        """The groups of ``mode`` whose prior sigma (``sigma``, keys :data:`SIGMA_KEYS`) is positive.

        The maps' prior sigma is ``sigma["mag_map"]`` where given (a calibration's
        uncertainty), else ``mag_gain``.

        Raises
        ------
        ValueError
            ``mode`` not one of :data:`CALIBRATE_MODES`.
        """
        if mode not in CALIBRATE_MODES:
            raise ValueError(f"calibrate: {mode!r}, expected one of {', '.join(CALIBRATE_MODES)}")
        geometry, full = mode in ("geometry", "full"), mode == "full"
        positive = lambda key: bool(np.all(np.asarray(sigma[key], dtype=float) > 0))  # noqa: E731
        # A calibration's per-entry sigma (mag_map) is the maps' prior wherever present; mag_gain then plays no part.
        maps_key = "mag_map" if sigma.get("mag_map") is not None else "mag_gain"
        return cls(
            scale=geometry and positive("magnet_moment"),
            magnet=geometry and positive("magnet_position"),
            positions=geometry and positive("mag_position"),
            maps=full and positive(maps_key),
        )


def map_prior_covariance(gain: float, orientation: float) -> np.ndarray:
    """(9, 9) covariance of vec(D_l), row-major (see the module docstring)."""
    cov = gain**2 * np.eye(9)
    for i in range(3):
        k = skew(np.eye(3)[i]).ravel()
        cov += orientation**2 * np.outer(k, k)
    return cov


def _get(prior, name: str):
    """Attribute ``name`` of a carried-over calibration (:class:`fgtrack.smoother.calibration.CalibrationPrior`), or None."""
    return None if prior is None else getattr(prior, name)


def _means(setup, prior) -> dict:
    """Prior means of the variables: the carried-over calibration where given, else the setup (D_l = 0)."""
    p = lambda name: _get(prior, name)  # noqa: E731
    L = setup.n_mag
    return {
        "scale": np.array([1.0 if p("moment_scale") is None else p("moment_scale")]),
        "magnet": np.array(setup.magnet_position if p("magnet_position") is None else p("magnet_position"),
                           dtype=float),
        "positions": np.array(setup.mag_position if p("mag_position") is None else p("mag_position"), dtype=float),
        "maps": (np.zeros((L, 9)) if p("mag_gain") is None
                 else (np.asarray(p("mag_gain")) - np.eye(3)).reshape(L, 9)),
    }


def insert_initial(values: gtsam.Values, setup, layout: CalibrationLayout, prior=None) -> None:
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


def prior_factors(setup, layout: CalibrationLayout, sigma, prior=None) -> gtsam.NonlinearFactorGraph:
    """C++ prior factors of the calibration variables of ``layout``: ``sigma`` about the setup, or ``prior``.

    Parameters
    ----------
    setup : fgtrack.types.Setup
    layout : CalibrationLayout
    sigma : mapping
        The setup's 1-sigma of :data:`SIGMA_KEYS` (``mag_*`` scalar or per magnetometer) and,
        optionally, ``mag_map`` (L, 9): per-entry 1-sigma of the maps, which replaces the
        ``mag_gain``/``mag_orientation`` prior of the maps (``fgtrack.types.mag_map_prior_sigma``).
    prior : fgtrack.smoother.calibration.CalibrationPrior, optional
        A carried-over calibration: its groups replace the setup's prior.
    """
    graph = gtsam.NonlinearFactorGraph()
    L = setup.n_mag
    p = lambda name: _get(prior, name)  # noqa: E731
    m = _means(setup, prior)
    diagonal = lambda s: gtsam.noiseModel.Diagonal.Sigmas(np.asarray(s, dtype=float).ravel())  # noqa: E731
    if layout.scale:
        s_moment = float(sigma["magnet_moment"]) if p("moment_scale_sigma") is None else p("moment_scale_sigma")
        graph.add(gtsam.PriorFactorVector(keys.MOMENT_SCALE, m["scale"], gtsam.noiseModel.Isotropic.Sigma(1, s_moment)))
    if layout.magnet:
        model = (gtsam.noiseModel.Isotropic.Sigma(3, float(sigma["magnet_position"]))
                 if p("magnet_position_sigma") is None else diagonal(p("magnet_position_sigma")))
        graph.add(gtsam.PriorFactorVector(keys.MAGNET_OFFSET, m["magnet"], model))
    if layout.positions:
        s_pos = _per_mag(sigma["mag_position"], L)
        for l in range(L):
            model = (gtsam.noiseModel.Isotropic.Sigma(3, s_pos[l]) if p("mag_position_sigma") is None
                     else diagonal(p("mag_position_sigma")[l]))
            graph.add(gtsam.PriorFactorVector(keys.mag_position(l), m["positions"][l], model))
    if layout.maps:
        gain = _per_mag(sigma["mag_gain"], L)
        orient = _per_mag(sigma["mag_orientation"], L)
        for l in range(L):
            if p("mag_gain_sigma") is not None:
                model = diagonal(p("mag_gain_sigma")[l])
            elif sigma.get("mag_map") is not None:  # a calibration's own per-entry uncertainty, (L, 9)
                model = diagonal(np.asarray(sigma["mag_map"], dtype=float).reshape(L, 9)[l])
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
