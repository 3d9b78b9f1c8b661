"""Checks for likely unit mistakes in a recording that is well-formed but implausible.

The file format fixes the units (rad/s, m/s^2, the mag ``unit`` attribute), but
the commonest real mistakes pass a structural check: gyroscopes in deg/s,
accelerometers in g, microtesla labelled ``normalized`` or the other way round.
Each check uses robust statistics (medians over the whole recording) and
thresholds far from anything a seated person produces.
"""

from __future__ import annotations

import numpy as np

from fgtrack.errors import InputError
from fgtrack.types import Recording

#: A body-worn gyroscope's median rate stays well below this [rad/s] (170 deg/s).
MAX_MEDIAN_GYR = 3.0
#: Accelerometers see gravity on average: the median norm lies within these factors of g.
ACC_NORM_RANGE = (0.5, 2.0)
#: The magnetometer least affected by the magnet reads about the earth field: factors of it.
MAG_NORM_RANGE = (0.4, 2.5)


def _median_norm(a: np.ndarray) -> float:
    n = np.linalg.norm(a, axis=-1)
    n = n[np.isfinite(n)]
    return float(np.median(n)) if n.size else float("nan")


def unit_problems(rec: Recording) -> list[str]:
    """Likely unit mistakes, each as a message naming the HDF5 path; empty if none.

    Parameters
    ----------
    rec : Recording

    Returns
    -------
    list of str
    """
    problems = []
    g = rec.setup.gravity
    for unit in ("base",) if rec.trunk_only else ("base", "target"):
        gyr = _median_norm(getattr(rec, f"{unit}_gyr"))
        if gyr > MAX_MEDIAN_GYR:
            problems.append(f"/{unit}/gyr: median rate {gyr:.3g} rad/s is implausible for body motion; "
                            f"the gyroscope looks recorded in deg/s (expected rad/s)")
        acc = _median_norm(getattr(rec, f"{unit}_acc"))
        lo, hi = ACC_NORM_RANGE
        if not lo * g <= acc <= hi * g:
            hint = " the accelerometer looks recorded in g (expected m/s^2)" if 0.5 <= acc <= 2.0 else ""
            problems.append(f"/{unit}/acc: median norm {acc:.3g} m/s^2, expected about {g:.3g};{hint}".rstrip(";"))
    problems.extend(_mag_problems(rec))
    return problems


def _mag_problems(rec: Recording) -> list[str]:
    norms = np.linalg.norm(rec.mag, axis=-1)                     # (N, L)
    with np.errstate(all="ignore"):
        quietest = np.nanmin(np.where(np.isfinite(norms), norms, np.inf), axis=1)
    quietest = quietest[np.isfinite(quietest)]
    if quietest.size == 0:
        return []
    level = float(np.median(quietest))
    expected = 1.0 if rec.setup.mag_unit == "normalized" else rec.setup.earth_field_uT
    lo, hi = MAG_NORM_RANGE
    if lo * expected <= level <= hi * expected:
        return []
    msg = (f"/mag: median field {level:.3g} {rec.setup.mag_unit} far from the earth field "
           f"({expected:.3g} {rec.setup.mag_unit})")
    if rec.setup.mag_unit == "normalized" and lo * rec.setup.earth_field_uT <= level <= hi * rec.setup.earth_field_uT:
        msg += "; the readings look like uT labelled 'normalized'"
    elif rec.setup.mag_unit == "uT" and lo <= level <= hi:
        msg += "; the readings look normalized but are labelled 'uT'"
    return [msg]


def check_units(rec: Recording) -> None:
    """Raise :class:`InputError` with the first likely unit mistake, if any."""
    problems = unit_problems(rec)
    if problems:
        raise InputError(problems[0])
