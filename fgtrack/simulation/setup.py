"""The default lab setup: chest panel, hand magnet, earth field, and what the lab gets wrong about them.

The paper's setup (section II-D): four MTw units (HMC5883L magnetometers) on a
PMMA panel on the chest, the primary one (closest to the right shoulder) the
origin of frame b; a neodymium disc magnet next to the hand IMU, its offset
measured with a ruler; magnetometers calibrated to the earth-field sphere.

The simulator distinguishes the *true* setup (what generates the data, written
to ``/reference/setup``) from the *measured* one (what a lab would write to
``/setup``: ruler and datasheet values with their errors, ``/setup/sigma/*``).

Magnet choice: the paper states a disc of length 2 mm and radius 7 mm. With a
realistic N42 polarization (1.32 T) that disc has a moment of 0.32 A m^2, and
its field reaches the paper's 0.5 dB SNR threshold (about 6 % of the earth
field along it) only within about 0.2 m -- too short for the paper's reported
statistics (SNR above 0.5 dB essentially always with the hand held in front of
the chest, and useful signal whenever the hand is within ~0.3 m). The default is
therefore a 5 mm thick disc of the same radius (0.81 A m^2), which puts the
threshold at ~0.3 m. Its axis is the magnet frame's z axis, mounted along the
hand IMU's z (normal to the back of the hand), north pole away from the hand:
with the palm down, its equatorial field at the chest points down, along the
earth field's dominant vertical component, as a magnet mounted the other way
round would lower ``||y||`` instead.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from fgtrack.rotations import quat_mul, rotvec_to_quat
from fgtrack.types import GRAVITY, Setup

#: Vacuum permeability [T m / A].
MU0 = 4e-7 * np.pi


@dataclass
class LabSetup:
    """Physical constants of the simulated lab (true values).

    Attributes
    ----------
    panel_width : float, m
        Extent of the magnetometer panel along -y_b (to the subject's left of the origin).
    panel_height : float, m
        Extent along -x_b (down from the origin).
    mag_build_deg : float, deg
        1-sigma of the true small rotations of magnetometers 1..L-1 w.r.t. frame b
        (units glued on the panel are not exactly parallel); magnetometer 0 is
        in the base IMU and defines frame b, so it is exact.
    magnet_diameter, magnet_height : float, m
        Cylinder dimensions (see the module notes on the choice).
    magnet_polarization : float, T
        Remanent polarization J = mu0 M (N42: about 1.32 T).
    magnet_position : (3,) m
        p^t_m: the magnet's centre in the hand IMU frame (towards the knuckles,
        slightly lower as the disc is thinner than the MTw housing).
    earth_field_uT : float, uT
        Norm of the local earth field (the Netherlands: about 49 uT).
    inclination_deg : float, deg
        Dip of the earth field below the horizontal.
    gravity : float, m/s^2
    """

    panel_width: float = 0.20
    panel_height: float = 0.15
    mag_build_deg: float = 1.0
    magnet_diameter: float = 0.014
    magnet_height: float = 0.005
    magnet_polarization: float = 1.32
    magnet_position: tuple = (0.035, 0.010, -0.004)
    earth_field_uT: float = 49.0
    inclination_deg: float = 67.0
    gravity: float = GRAVITY

    @property
    def magnet_volume(self) -> float:
        """Cylinder volume [m^3]."""
        return np.pi * (0.5 * self.magnet_diameter) ** 2 * self.magnet_height

    @property
    def magnet_moment(self) -> np.ndarray:
        """Dipole moment in the magnet frame, J V / mu0 along z_m, (3,) A m^2."""
        return np.array([0.0, 0.0, self.magnet_polarization * self.magnet_volume / MU0])

    def earth_field_g(self) -> np.ndarray:
        """Earth field in frame g, (3,) uT: x is magnetic north, z up, so B_g = B (cos I, 0, -sin I)."""
        inc = np.deg2rad(self.inclination_deg)
        return self.earth_field_uT * np.array([np.cos(inc), 0.0, -np.sin(inc)])


@dataclass
class SetupErrorOptions:
    """How far the /setup written to the file is from the truth (1-sigma, per component).

    Attributes
    ----------
    enabled : bool
        False: /setup equals the truth.
    magnet_moment : float
        Relative error of the datasheet moment (the whole vector is scaled).
    magnet_position : float, m
        Ruler measurement of p^t_m, per axis.
    mag_position : float, m
        Per axis, magnetometers 1..L-1 (magnetometer 0 is the origin by definition).
    mag_orientation : float, rad
        Per axis of a small rotation, magnetometers 1..L-1.
    """

    enabled: bool = True
    magnet_moment: float = 0.03
    magnet_position: float = 0.0015
    mag_position: float = 0.001
    mag_orientation: float = float(np.deg2rad(0.5))

    @classmethod
    def off(cls) -> "SetupErrorOptions":
        """The file's setup is exact."""
        return cls(enabled=False)


def panel_layout(n_mag: int, width: float, height: float) -> np.ndarray:
    """Magnetometer positions on the flat chest panel, frame b.

    Magnetometer 0 is the origin (the base IMU, top right corner); the panel
    spans ``-height <= x <= 0`` (down) and ``-width <= y <= 0`` (to the left),
    in the plane z = 0. Four units sit at the corners as in the paper's Fig. 1;
    other counts take the corners, then the centre and the edge midpoints,
    then a regular grid.

    Parameters
    ----------
    n_mag : int
        L >= 1.
    width, height : float, m

    Returns
    -------
    (L, 3) array, m
    """
    unit = [(0, 0), (1, 1), (0, 1), (1, 0), (0.5, 0.5), (0, 0.5), (1, 0.5), (0.5, 0), (0.5, 1)]
    if n_mag > len(unit):
        k = int(np.ceil(np.sqrt(n_mag)))
        grid = [(i / (k - 1), j / (k - 1)) for i in range(k) for j in range(k)]
        unit = unit + [g for g in grid if g not in unit]
    uv = np.asarray(unit[:n_mag], dtype=float)
    return np.column_stack([-height * uv[:, 0], -width * uv[:, 1], np.zeros(n_mag)])


def true_setup(n_mag: int, lab: LabSetup, mag_unit: str, rng: np.random.Generator,
               mag_range: float | None) -> Setup:
    """The setup that generates the data.

    Parameters
    ----------
    n_mag : int
    lab : LabSetup
    mag_unit : str
        ``"normalized"`` or ``"uT"``.
    rng : np.random.Generator
        Draws the small mounting rotations of magnetometers 1..L-1.
    mag_range : float or None
        Saturation limit in the unit of /mag.

    Returns
    -------
    Setup
    """
    rotvec = rng.normal(0.0, np.deg2rad(lab.mag_build_deg), size=(n_mag, 3))
    rotvec[0] = 0.0
    return Setup(
        mag_position=panel_layout(n_mag, lab.panel_width, lab.panel_height),
        mag_orientation=rotvec_to_quat(rotvec),
        magnet_position=np.asarray(lab.magnet_position, dtype=float),
        magnet_orientation=np.array([1.0, 0.0, 0.0, 0.0]),
        magnet_moment=lab.magnet_moment,
        earth_field_uT=lab.earth_field_uT,
        mag_unit=mag_unit,
        gravity=lab.gravity,
        mag_range=mag_range,
    )


def measured_setup(truth: Setup, errors: SetupErrorOptions, rng: np.random.Generator,
                   mag_gain_sigma: float) -> Setup:
    """The setup a lab would write: the truth plus measurement errors, with their sigmas.

    Magnetometer 0 keeps its exact pose: it is the origin of frame b. The
    draws are made even when ``errors.enabled`` is false, so turning errors
    off does not change anything else a seed produces.

    Parameters
    ----------
    truth : Setup
    errors : SetupErrorOptions
    rng : np.random.Generator
    mag_gain_sigma : float
        1-sigma of the magnetometers' residual calibration (written as
        ``sigma/mag_gain``; the residual itself is in the data, not in the setup).

    Returns
    -------
    Setup
        With ``sigma`` holding ``magnet_moment``, ``magnet_position``,
        ``mag_position``, ``mag_orientation`` and ``mag_gain``.
    """
    L = truth.n_mag
    z_moment = rng.normal()
    z_magnet = rng.normal(size=3)
    z_pos = rng.normal(size=(L, 3))
    z_rot = rng.normal(size=(L, 3))
    z_pos[0] = z_rot[0] = 0.0
    if not errors.enabled:
        return dataclasses.replace(truth, sigma=_sigma(SetupErrorOptions(0, 0, 0, 0, 0), mag_gain_sigma))
    dq = rotvec_to_quat(errors.mag_orientation * z_rot)
    return dataclasses.replace(
        truth,
        magnet_moment=truth.magnet_moment * (1.0 + errors.magnet_moment * z_moment),
        magnet_position=truth.magnet_position + errors.magnet_position * z_magnet,
        mag_position=truth.mag_position + errors.mag_position * z_pos,
        mag_orientation=quat_mul(truth.mag_orientation, dq),
        sigma=_sigma(errors, mag_gain_sigma),
    )


def _sigma(errors: SetupErrorOptions, mag_gain_sigma: float) -> dict:
    """The ``/setup/sigma`` entries (scalars; magnetometer 0's pose is in fact exact)."""
    return {
        "magnet_moment": float(errors.magnet_moment),
        "magnet_position": float(errors.magnet_position),
        "mag_position": float(errors.mag_position),
        "mag_orientation": float(errors.mag_orientation),
        "mag_gain": float(mag_gain_sigma),
    }


__all__ = ["LabSetup", "MU0", "SetupErrorOptions", "measured_setup", "panel_layout", "true_setup"]
