"""Calibration inputs of the smoother: the mode, the setup's prior sigmas, a calibration carried over.

The factors (:mod:`factors.calibration`) take these resolved: the mode checked,
``sigma`` with every key of :data:`factors.calibration.SIGMA_KEYS`, and a
carried-over calibration as a :class:`CalibrationPrior`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from factors.calibration import CALIBRATE_MODES, SIGMA_KEYS
from fgtrack.errors import InputError
from fgtrack.types import mag_map_prior_sigma, setup_sigma
from fgtrack.types import Extra


def check_mode(mode: str) -> str:
    """``mode`` if it is one of :data:`factors.calibration.CALIBRATE_MODES`, else InputError."""
    if mode not in CALIBRATE_MODES:
        raise InputError(f"calibrate: {mode!r}, expected one of {', '.join(CALIBRATE_MODES)}")
    return mode


def setup_sigmas(setup) -> dict:
    """The setup's 1-sigma of each calibration group (``/setup/sigma`` or the documented default)."""
    sigma = {key: setup_sigma(setup, key) for key in SIGMA_KEYS}
    if "mag_map" in setup.sigma:  # a calibration's per-entry uncertainty: the maps' prior, as in the EKF
        sigma["mag_map"] = mag_map_prior_sigma(setup)
    return sigma


def calibration_extra(params) -> dict:
    """``Estimate.extra`` entries of a calibration (:class:`fgtrack.models.magnetic.MagneticParams`)."""
    values = {"moment_scale": params.moment_scale, "magnet_position": params.magnet_position,
              "mag_position": params.mag_position, "mag_gain": params.calibration}
    return {Extra.CALIBRATION + g: np.array(values[g]) for g in Extra.CALIBRATION_GROUPS}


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

    @classmethod
    def from_extra(cls, extra: dict, source: str = "estimate") -> "CalibrationPrior":
        """From an estimate's ``extra`` (the smoother run with ``calibration_covariance`` or ``--covariance``).

        Raises
        ------
        InputError
            When it holds no calibration with its sigma, or a sigma that is not positive and finite.
        """
        kw = {}
        for g in Extra.CALIBRATION_GROUPS:
            mean, sigma = extra.get(Extra.CALIBRATION + g), extra.get(Extra.CALIBRATION_SIGMA + g)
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
