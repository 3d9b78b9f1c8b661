"""Where each part of the filter's error state sits, named once.

=======  =========  ==========================================================
rows     symbol     meaning
=======  =========  ==========================================================
0:3      p_tb       target position in frame b [m]
3:6      v_tb       target velocity relative to the base, frame b [m/s]
6:9      dθ_bt      right error angle of R_bt: ``R_bt = R̄_bt Exp(dθ_bt)`` [rad]
9:12     B_g        earth field in frame g [unit of /mag], random walk
12:15    b_gt       target gyroscope bias [rad/s]
15:18    b_at       target accelerometer bias [m/s^2]
18:21    dθ_gb      right error angle of R_gb [rad]
21:24    b_gb       base gyroscope bias [rad/s]
24:24+9L A_l        (``calibrate``) residual calibration map of each magnetometer, row-major
24+9L    s          (``calibrate``) the magnet's moment scale
+1:+4    p^t_m      (``geometry``) error of the magnet's offset from the hand IMU, frame t [m]
+4:+4+3L p^b_l      (``geometry``) error of each magnetometer's position, frame b [m]
last 3   b_ab       (``base_acc_bias``) base accelerometer bias, a consider state [m/s^2]
=======  =========  ==========================================================

The first 24 are the paper's eight 3-vectors (eq. 2); the base accelerometer
bias is not estimated (not observable, paper II-D), but it ends the state as a
consider state where ``EkfOptions.base_acc_bias`` asks for it: the trunk's
tilt then cannot be claimed better than the bias allows. The geometry block (the
ruler-measured offsets the smoother calibrates as ``calibrate="geometry"``)
follows the calibration block where ``EkfOptions.geometry`` asks for it:
as consider states (their uncertainty enters every gain and the covariance,
their values stay the setup's) or estimated. The nominal state is one
flat array laid out the same way, its angle slots kept zero (the rotations
are held apart, and take the error angles).

The compiled code uses the ``*_0`` start indices (numba reads module-level
integers as constants); Python code uses the slices.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from fgtrack.types import mag_map_prior_sigma, setup_sigma

P_TB_0, V_TB_0, TH_BT_0, B_G_0 = 0, 3, 6, 9
BG_T_0, BA_T_0, TH_GB_0, BG_B_0 = 12, 15, 18, 21
#: The kinematic error state's dimension; the calibration block follows it.
N_STATE = 24

P_TB, V_TB, TH_BT, B_G = (slice(i, i + 3) for i in (P_TB_0, V_TB_0, TH_BT_0, B_G_0))
BG_T, BA_T, TH_GB, BG_B = (slice(i, i + 3) for i in (BG_T_0, BA_T_0, TH_GB_0, BG_B_0))

#: The heading gauge: frame g has x along the horizontal earth field, so B_g's y component is zero by
#: definition (zero variance, zero process noise: its rows of P stay zero and no update moves it).
B_G_GAUGE = B_G_0 + 1

#: Process-noise inputs (columns of the noise map G): target and base accelerometers, target and
#: base gyroscopes, 3 each.
NOISE_ACC_T, NOISE_ACC_B, NOISE_GYR_T, NOISE_GYR_B = 0, 3, 6, 9
N_NOISE = 12

#: Columns of a prepared IMU input row (fgtrack.ekf.inputs): held specific forces and rates, the
#: sample time, the samples since each unit's last valid sample and the bridged inputs' error.
U_FB, U_WB, U_FT, U_WT, U_TIME, U_AGE_B, U_AGE_T, U_SIGMA = 0, 3, 6, 9, 12, 13, 14, 15
U_COLS = 19


@dataclass(frozen=True)
class StateLayout:
    """Where each part of the error state sits (module docstring).

    With calibration follow the 24 kinematic states ``9 L`` entries of the
    residual calibration maps ``A_l`` (row-major, magnetometer by
    magnetometer) and the magnet's moment scale; with ``geometry`` (and
    calibration) the magnet's offset and the magnetometers' positions.
    """

    n_mag: int
    calibrate: bool
    geometry: bool = False
    base_acc_bias: bool = False

    p_tb = P_TB
    v_tb = V_TB
    theta_bt = TH_BT
    earth_field = B_G
    target_gyr_bias = BG_T
    target_acc_bias = BA_T
    theta_gb = TH_GB
    base_gyr_bias = BG_B

    @property
    def cal(self) -> slice:
        return slice(N_STATE, N_STATE + 9 * self.n_mag)

    @property
    def moment_scale(self) -> slice:
        i = N_STATE + 9 * self.n_mag
        return slice(i, i + 1)

    @property
    def magnet_offset(self) -> slice:
        i = N_STATE + 9 * self.n_mag + 1
        return slice(i, i + 3)

    @property
    def mag_positions(self) -> slice:
        i = N_STATE + 9 * self.n_mag + 4
        return slice(i, i + 3 * self.n_mag)

    @property
    def has_geometry(self) -> bool:
        return bool(self.calibrate and self.geometry)

    @property
    def n_calibration(self) -> int:
        """Entries of the calibration block (maps, moment scale, geometry), 0 without calibration."""
        if not self.calibrate:
            return 0
        return 9 * self.n_mag + 1 + (3 + 3 * self.n_mag if self.geometry else 0)

    @property
    def calibration(self) -> slice:
        """The whole calibration block (maps, moment scale and geometry)."""
        return slice(N_STATE, N_STATE + self.n_calibration)

    @property
    def base_acc(self) -> slice:
        """The base accelerometer bias (empty without ``base_acc_bias``)."""
        i = N_STATE + self.n_calibration
        return slice(i, i + (3 if self.base_acc_bias else 0))

    @property
    def n(self) -> int:
        return self.base_acc.stop

    def cal_entry(self, l: int, i: int, j: int) -> int:
        """Index of ``A_l[i, j]``."""
        return N_STATE + 9 * l + 3 * i + j


def calibration_prior(setup, geometry: bool = False) -> np.ndarray:
    """1-sigma of the calibration states from ``setup.sigma`` (documented defaults where absent).

    ``A_l``'s entries have :func:`fgtrack.types.mag_map_prior_sigma`
    (``/setup/sigma/mag_map`` where present, else ``mag_gain`` and, off the
    diagonal, ``mag_orientation``). The moment scale has ``magnet_moment``.
    With ``geometry``: the magnet's offset ``magnet_position`` and each
    magnetometer's position ``mag_position`` (per axis; per magnetometer where
    the setup gives one each), the priors the smoother's geometry
    calibration has (:mod:`factors.calibration`).

    Returns
    -------
    (9 L + 1,) or, with ``geometry``, (12 L + 4,) array
    """
    out = [mag_map_prior_sigma(setup).ravel(), [float(setup_sigma(setup, "magnet_moment"))]]
    if geometry:
        L = setup.n_mag
        out.append(np.full(3, float(setup_sigma(setup, "magnet_position"))))
        pos = np.broadcast_to(np.asarray(setup_sigma(setup, "mag_position"), dtype=float), (L,))
        out.append(np.repeat(pos, 3))
    return np.concatenate(out)
