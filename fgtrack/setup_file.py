"""The setup file (TOML): magnetometer poses, the magnet, the earth field and the uncertainties -> :class:`Setup`.

Layout (SI units, quaternions (w, x, y, z); every key is checked, unknown keys refused)::

    earth_field_uT = 49.0          # norm of the local earth field (e.g. from a geomagnetic model)
    mag_unit = "uT"                # unit of the written /mag: "uT" or "normalized"
    gravity = 9.81                 # optional
    mag_range_uT = 800.0           # optional: the magnetometers' full scale
    calibration = "calibration.toml"   # optional: `fgtrack calibrate magnetometers` output

    [[magnetometer]]               # one per magnetometer l, in the order of the board's columns
    position = [0.0, 0.0, 0.0]     # p^b_l [m]
    orientation = [1.0, 0.0, 0.0, 0.0]   # q_bl, optional (identity, or the calibration's)

    [magnet]                       # absent for a trunk-only setup (no hand unit, no magnet)
    position = [0.035, 0.010, -0.004]    # p^t_m [m]
    orientation = [1.0, 0.0, 0.0, 0.0]   # q_tm, optional; the moment lies along z_m
    moment = [0.0, 0.0, 0.61]            # A m^2, in frame m ...
    # ... or the magnet by its dimensions (moment from magpylib, along z_m):
    shape = "cylinder"             # "cylinder" (diameter, height), "cuboid" (size = [a, b, c]), "sphere" (diameter)
    diameter = 0.014
    height = 0.005
    remanence = 1.32               # T: remanent polarization J = mu0 M (datasheet Br)

    [sigma]                        # optional 1-sigma, /setup/sigma/* (documented defaults where absent)
    magnet_moment = 0.03           # relative
    magnet_position = 0.002        # m
    mag_position = 0.002           # m, or one per magnetometer
    mag_orientation = 0.01         # rad, or one per magnetometer
    mag_gain = 0.004               # dimensionless, or one per magnetometer

A calibration file (:mod:`fgtrack.mag_calibration`) gives each magnetometer's
map and offset, applied to the readings at import, and the per-entry 1-sigma of
the map that remains, written as ``/setup/sigma/mag_map`` (L, 3, 3).
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass

import numpy as np

from fgtrack.errors import InputError
from fgtrack.files import write_text_atomically
from fgtrack.recording import MAG_UNITS
from fgtrack.types import DEFAULT_SIGMA
from fgtrack.toml_config import Table, read_toml
from fgtrack.types import GRAVITY, Setup

#: Shapes the magnet can be given by, with their dimension keys.
MAGNET_SHAPES = {"cylinder": ("diameter", "height"), "cuboid": ("size",), "sphere": ("diameter",)}


@dataclass
class SetupFile:
    """A setup file's contents.

    Attributes
    ----------
    setup : Setup
        ``mag_range`` in the unit ``setup.mag_unit``; ``sigma`` holds the
        file's entries only (readers fill in the defaults) plus ``mag_map``
        from the calibration.
    calibration : fgtrack.mag_calibration.Calibration or None
        To apply to the readings (raw uT -> calibrated uT).
    path : str
    """

    setup: Setup
    calibration: object | None
    path: str


def magnet_moment_from_dimensions(shape: str, dimensions: dict, remanence: float) -> np.ndarray:
    """Dipole moment [A m^2] of a uniformly magnetised magnet along its z axis (magpylib).

    Parameters
    ----------
    shape : str
        A key of :data:`MAGNET_SHAPES`.
    dimensions : dict
        ``diameter``/``height`` [m] (cylinder), ``size`` (3,) [m] (cuboid), ``diameter`` (sphere).
    remanence : float, T
        Remanent polarization J = mu0 M.

    Returns
    -------
    (3,) array, A m^2, along z.
    """
    import magpylib

    pol = (0.0, 0.0, float(remanence))
    if shape == "cylinder":
        d, h = dimensions["diameter"], dimensions["height"]
        magnet = magpylib.magnet.Cylinder(polarization=pol, dimension=(d, h))
        volume = np.pi * d * d / 4 * h
    elif shape == "cuboid":
        magnet = magpylib.magnet.Cuboid(polarization=pol, dimension=tuple(dimensions["size"]))
        volume = float(np.prod(dimensions["size"]))
    elif shape == "sphere":
        magnet = magpylib.magnet.Sphere(polarization=pol, diameter=dimensions["diameter"])
        volume = np.pi / 6 * dimensions["diameter"] ** 3
    else:
        raise InputError(f"magnet shape {shape!r}, expected one of {', '.join(MAGNET_SHAPES)}")
    moment = getattr(magnet, "dipole_moment", None)  # magpylib releases without it: magnetization times volume
    if moment is None:
        moment = np.asarray(magnet.magnetization, dtype=float) * volume
    return np.asarray(moment, dtype=float).reshape(3)


def read_setup_file(path) -> SetupFile:
    """Read and check a setup file (see the module docstring for the layout).

    Raises
    ------
    InputError
        Naming the file and key of the first problem.
    """
    top = read_toml(path)
    earth = top.number("earth_field_uT", positive=True, required=True)
    unit = top.string("mag_unit", default="uT", choices=MAG_UNITS)
    gravity = top.number("gravity", default=GRAVITY, positive=True)
    mag_range_uT = top.number("mag_range_uT", positive=True)
    mags = top.tables("magnetometer")
    if not mags:
        raise top.error("magnetometer", "no magnetometers, expected at least one [[magnetometer]]")
    positions, orientations, given = [], [], []
    for t in mags:
        positions.append(t.array("position", (3,)))
        given.append("orientation" in t)
        orientations.append(_quaternion(t, "orientation"))
        t.finish()
    magnet = top.table("magnet", required=False)  # absent: a trunk-only setup (the base unit alone)
    magnet_position = magnet_orientation = moment = None
    if magnet is not None:
        magnet_position = magnet.array("position", (3,))
        magnet_orientation = _quaternion(magnet, "orientation")
        moment = _magnet_moment(magnet)
        magnet.finish()
    L = len(mags)
    sigma = _read_sigma(top.table("sigma", required=False), L)
    calibration = None
    cal_path = top.path("calibration", required=False)
    if cal_path is not None:
        from fgtrack.mag_calibration import read_calibration

        if not os.path.isfile(cal_path):
            raise top.error("calibration", f"{cal_path}: no such file")
        calibration = read_calibration(cal_path)
        if calibration.n_mag != L:
            raise top.error("calibration", f"{cal_path} calibrates {calibration.n_mag} magnetometers, "
                                           f"the setup has {L}")
        sigma["mag_map"] = calibration.map_sigma
        for l, fit in enumerate(calibration.magnetometers):
            if fit.orientation is None:
                continue
            if given[l]:
                raise mags[l].error("orientation", f"given here and in the calibration {cal_path}; keep one")
            orientations[l] = fit.orientation
    top.finish()
    to_unit = 1.0 if unit == "uT" else 1.0 / earth
    setup = Setup(
        mag_position=np.array(positions), mag_orientation=np.array(orientations),
        magnet_position=magnet_position, magnet_orientation=magnet_orientation, magnet_moment=moment,
        earth_field_uT=earth, mag_unit=unit, gravity=gravity,
        mag_range=None if mag_range_uT is None else mag_range_uT * to_unit, sigma=sigma,
    )
    return SetupFile(setup=setup, calibration=calibration, path=top.file)


def _quaternion(t: Table, key: str) -> np.ndarray:
    q = t.array(key, (4,), required=False, default=[1.0, 0.0, 0.0, 0.0])
    norm = np.linalg.norm(q)
    if abs(norm - 1.0) > 1e-3:  # hand-typed quaternions: four or so digits
        raise t.error(key, f"norm {norm:.6g}, expected a unit quaternion (w, x, y, z)")
    q = q / norm
    return q if q[0] >= 0 else -q


def _magnet_moment(magnet: Table) -> np.ndarray:
    if "moment" in magnet:
        for key in ("shape", "remanence", *{k for dims in MAGNET_SHAPES.values() for k in dims}):
            if key in magnet:
                raise magnet.error(key, "give the magnet by its moment or by its shape and remanence, not both")
        moment = magnet.array("moment", (3,))
        if not np.linalg.norm(moment) > 0:
            raise magnet.error("moment", "zero moment")
        return moment
    if "shape" not in magnet:
        raise magnet.error(None, "expected either moment = [mx, my, mz] or shape, its dimensions and remanence")
    shape = magnet.string("shape", choices=tuple(MAGNET_SHAPES))
    dims = {}
    for key in MAGNET_SHAPES[shape]:
        if key == "size":
            dims[key] = magnet.array(key, (3,))
            if not np.all(dims[key] > 0):
                raise magnet.error(key, "expected three positive lengths [m]")
        else:
            dims[key] = magnet.number(key, positive=True, required=True)
        if np.max(dims[key]) > 0.5:
            raise magnet.error(key, f"{np.max(dims[key]):g} m: lengths are in metres")
    remanence = magnet.number("remanence", positive=True, required=True)
    if remanence > 2.0:
        raise magnet.error("remanence", f"{remanence:g} T, above any permanent magnet (NdFeB: about 1.4 T)")
    return magnet_moment_from_dimensions(shape, dims, remanence)


def _read_sigma(t: Table | None, n_mag: int) -> dict:
    if t is None:
        return {}
    sigma = {}
    for key in DEFAULT_SIGMA:
        if key not in t:
            continue
        if key.startswith("mag_") and isinstance(t.raw(key), list):
            value = t.array(key, (n_mag,))
        else:
            value = t.number(key, required=True)
        if np.any(np.asarray(value) < 0):
            raise t.error(key, "expected non-negative values")
        sigma[key] = value
    t.finish()
    return sigma


def setup_unit_factor(setup: Setup) -> float:
    """Multiply microtesla by this to get the unit of ``setup.mag_unit``."""
    return 1.0 if setup.mag_unit == "uT" else 1.0 / setup.earth_field_uT


def write_setup_file(path, setup: Setup, calibration: str | None = None, orientations: bool = True) -> None:
    """Write ``setup`` as a setup file (the magnet by its moment); the inverse of :func:`read_setup_file`.

    Parameters
    ----------
    path : str or os.PathLike
    setup : Setup
    calibration : str or None
        Calibration file to name (``calibration = ...``).
    orientations : bool
        Write each magnetometer's q_bl (False: leave them to the calibration).
    """
    vec = lambda a: "[" + ", ".join(repr(float(v)) for v in np.ravel(a)) + "]"  # noqa: E731
    k = 1.0 if setup.mag_unit == "uT" else setup.earth_field_uT
    lines = [f"earth_field_uT = {setup.earth_field_uT!r}", f'mag_unit = "{setup.mag_unit}"',
             f"gravity = {setup.gravity!r}"]
    if setup.mag_range is not None:
        lines.append(f"mag_range_uT = {setup.mag_range * k!r}")
    if calibration is not None:
        lines.append(f"calibration = {json.dumps(str(calibration))}")  # a JSON string is a TOML basic string
    for p, q in zip(setup.mag_position, setup.mag_orientation):
        lines += ["", "[[magnetometer]]", f"position = {vec(p)}"] + ([f"orientation = {vec(q)}"] if orientations else [])
    if setup.magnet_position is not None:
        lines += ["", "[magnet]", f"position = {vec(setup.magnet_position)}",
                  f"orientation = {vec(setup.magnet_orientation)}", f"moment = {vec(setup.magnet_moment)}"]
    scalar = {key: v for key, v in setup.sigma.items() if key in DEFAULT_SIGMA}
    if scalar:
        lines += ["", "[sigma]"] + [f"{key} = {vec(v) if np.ndim(v) else repr(float(v))}" for key, v in scalar.items()]
    write_text_atomically(path, "\n".join(lines) + "\n")
