"""Factors of the trunk-orientation smoother: thin GTSAM wrappers over the shared model kernels.

- :func:`earth_field_factor`: one magnetometer reading of the earth field
  (:func:`fgtrack.models.segment.earth_field_reading`); variables the
  orientation ``R_gb`` (Rot3), the earth field ``(B_x, B_z)``, the residual
  calibration map ``D_l - I`` (9, row-major) and the hard-iron offset (3).
- :func:`gravity_factor`: the accelerometer as gravity
  (:func:`fgtrack.models.inertial.inclination_model`, 3-D residual); variables
  ``R_gb`` and the accelerometer bias (3).
- :func:`velocity_factor`: the strapdown velocity between keyframes
  (:func:`fgtrack.models.segment.velocity_increment`); variables ``R_gb`` at
  the later keyframe, both velocities in g and the accelerometer bias.

Keys of the orientation graph are defined here, one letter per meaning
(none reused from :mod:`factors.keys` except ``earth_field``, ``mag_calibration``
and ``trunk_vel``, in the same meanings).
"""

from __future__ import annotations

import gtsam
import numpy as np

from factors.keys import _symbol, earth_field, mag_calibration, trunk_vel
from fgtrack.models.segment import earth_field_reading, velocity_increment
from fgtrack.models.inertial import inclination_model

__all__ = ["earth_field", "mag_calibration", "trunk_vel", "orientation", "gyr_bias", "acc_bias", "mag_offset",
           "earth_field_factor", "gravity_factor", "velocity_factor"]

_EYE3 = np.eye(3)


#: ``r(k)``: R_gb at keyframe k (Rot3).
orientation = _symbol("r")
#: ``g(j)``: gyroscope bias of bias block j (3,), rad/s.
gyr_bias = _symbol("g")
#: ``k(0)``: accelerometer bias (3,), m/s^2.
acc_bias = _symbol("k")


def mag_offset(l: int, segment: int) -> int:
    """Key ``o(...)``: hard-iron offset of magnetometer l in its segment (3,), unit of /mag."""
    return gtsam.Symbol("o", int(l) * 100000 + int(segment)).key()


def earth_field_factor(k_rot: int, k_field: int, k_map: int, k_offset: int, y: np.ndarray, R_bl: np.ndarray,
                       noise_model) -> gtsam.CustomFactor:
    """One magnetometer reading ``y`` of the earth field; error ``h - y`` (3,).

    Parameters
    ----------
    k_rot, k_field, k_map, k_offset : int
        Keys of R_gb (Rot3), (B_x, B_z) (2,), D - I (9,), offset (3,).
    y : (3,) array, unit of /mag
    R_bl : (3, 3) array
        Orientation of the magnetometer on the base.
    noise_model : gtsam.noiseModel.Base
        3-D (robust where readings may be disturbed).
    """
    y = np.ascontiguousarray(y, dtype=float)
    R_bl = np.ascontiguousarray(R_bl, dtype=float)

    def error(this, values, H):
        R = values.atRot3(k_rot).matrix()
        b = values.atVector(k_field)
        D = values.atVector(k_map).reshape(3, 3) + _EYE3
        o = values.atVector(k_offset)
        h, H_th, H_B, H_D = earth_field_reading(R, np.array([b[0], 0.0, b[1]]), D, o, R_bl)
        if H is not None:
            H[0] = H_th
            H[1] = np.ascontiguousarray(H_B[:, [0, 2]])
            H[2] = H_D
            H[3] = _EYE3
        return h - y

    return gtsam.CustomFactor(noise_model, [k_rot, k_field, k_map, k_offset], error)


def gravity_factor(k_rot: int, k_bias: int, acc: np.ndarray, gravity: float, noise_model) -> gtsam.CustomFactor:
    """The accelerometer (mean over an interval, in the keyframe's frame) as gravity; error ``h - acc`` (3,).

    Parameters
    ----------
    k_rot, k_bias : int
        Keys of R_gb (Rot3) and the accelerometer bias (3,).
    acc : (3,) array, m/s^2
    gravity : float, m/s^2
    noise_model : gtsam.noiseModel.Base
    """
    acc = np.ascontiguousarray(acc, dtype=float)
    g = float(gravity)

    def error(this, values, H):
        R = values.atRot3(k_rot).matrix()
        b = values.atVector(k_bias)
        if H is None:
            return inclination_model(R, g, bias=b) - acc
        h, H_rot, _, H_b = inclination_model(R, g, bias=b, jacobians=True)
        H[0] = H_rot
        H[1] = np.array(H_b)
        return h - acc

    return gtsam.CustomFactor(noise_model, [k_rot, k_bias], error)


def velocity_factor(k_rot_j: int, k_vel_i: int, k_vel_j: int, k_bias: int, f_mean: np.ndarray, gravity: float,
                    T: float, noise_model) -> gtsam.CustomFactor:
    """Strapdown velocity from keyframe i to j; error ``v_j - v_i - dv(R_j, f, b_a)`` (3,).

    Parameters
    ----------
    k_rot_j, k_vel_i, k_vel_j, k_bias : int
        Keys of R_gb at j (Rot3), the velocities at i and j (3,), the accelerometer bias (3,).
    f_mean : (3,) array, m/s^2
        Specific force averaged over the interval, in the frame at j.
    gravity : float, m/s^2
    T : float, s
    noise_model : gtsam.noiseModel.Base
    """
    f_mean = np.ascontiguousarray(f_mean, dtype=float)
    g, T = float(gravity), float(T)

    def error(this, values, H):
        R = values.atRot3(k_rot_j).matrix()
        b = np.ascontiguousarray(values.atVector(k_bias))
        dv, H_th, H_b = velocity_increment(R, f_mean, b, g, T)
        if H is not None:
            H[0] = -H_th
            H[1] = -_EYE3
            H[2] = _EYE3
            H[3] = -H_b
        return values.atVector(k_vel_j) - values.atVector(k_vel_i) - dv

    return gtsam.CustomFactor(noise_model, [k_rot_j, k_vel_i, k_vel_j, k_bias], error)
