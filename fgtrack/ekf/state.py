"""The filter's compiled-side data: its constants (:class:`Model`) and its mutable state (:class:`State`).

Both are named tuples of numbers and arrays, which numba compiles against
(attribute access resolves at compile time). The Python side
(:class:`fgtrack.ekf.filter.ErrorStateEkf`) owns one ``State`` and changes it
in place only, so the compiled steps and the Python steps see the same arrays.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from scipy.special import chdtri

from fgtrack.ekf.layout import (B_G_0, BA_T_0, BG_B_0, BG_T_0, N_NOISE, N_STATE, TH_BT_0, TH_GB_0, U_COLS,
                                U_FT, U_SIGMA, U_WB, U_WT, StateLayout)
from fgtrack.ekf.options import EkfOptions
from fgtrack.models.magnetic import MagneticParams
from fgtrack.models.noise import turn_noise_density

#: Codes of the per-magnetometer update status in ``extra["mag_status"]``.
MAG_UNUSED, MAG_ACCEPTED, MAG_REJECTED, MAG_INFLATED = 0, 1, 2, 3
#: Codes of ``extra["acc_mode"]``: which accelerometer model updated the target.
ACC_NONE, ACC_INCLINATION, ACC_RELATIVE = 0, 1, 2

#: Entries of ``State.flags`` (int64): counters, modes and the events the Python side handles.
#: F_HOLD_CAL: the calibration states are held at their values (consider states) before this sample.
(F_N_REJECTING, F_N_UPDATES, F_ACC_MODE, F_ZUPT, F_LOST, F_HAVE_LIN, F_LIN_GAP, F_N_ROWS, F_M_MAG, F_T_ROW,
 F_LAST_ATTEMPT, F_PENDING_B, F_PENDING_T, F_BANK, F_HOLD_CAL) = range(15)
N_FLAGS = 15
#: "Never tried": a last re-acquisition attempt this long ago.
NEVER = -(10**9)


class Model(NamedTuple):
    """What the compiled steps need that does not change while the filter runs."""

    n: int                    # error-state dimension
    n_mag: int
    calibrate: bool
    full: bool                # kinematics "full" (rotating-frame terms)
    cal0: int                 # first calibration entry, if calibrate
    ms: int                   # moment-scale entry, if calibrate
    geo0: int                 # first geometry entry (magnet offset, then magnetometer positions); n without
    geo_consider: bool        # the geometry entries are consider states (never updated)
    bab0: int                 # the base accelerometer bias (a consider state); n without
    iterations: int           # linearisations of an update that moves the position far (iterated EKF)
    iterate_position: float   # m: how far
    gravity: float
    relinearize_every: int
    hold_s: float
    hold_cal_lost: bool       # the calibration is held (consider states) while the filter has no fix
    velocity_tau: float
    turn_density: float       # turn_noise_density per (rad/s)^2
    zupt_var: float
    relative_var: float
    relative_threshold: float
    dof_threshold: np.ndarray   # (4,) chi-square gate by valid axes (0: inf)
    mag_recover: int
    reacquire_interval: int
    lost_var: float
    earth_relative_sq: float
    magnet_relative_sq: float
    qn: np.ndarray            # (N_NOISE,) input noise densities
    q_walk: np.ndarray        # (N_STATE,) random-walk densities of the state
    volume_center: np.ndarray
    volume_half: np.ndarray
    mag_position: np.ndarray
    mag_rotation: np.ndarray
    calibration0: np.ndarray  # (L, 3, 3) the maps when not estimated
    moment_scale0: float
    m_t: np.ndarray           # magnet moment in frame t
    magnet_position: np.ndarray
    field_scale: float
    step_bias: np.ndarray     # (U_COLS,) state entries subtracted from an input row (biases; else an angle slot, 0)
    cal_prior: np.ndarray     # (n - cal0,) the calibration states' prior values
    cal_sigma: np.ndarray     # (n - cal0,) and 1-sigma
    cal_limit: float          # a calibration state this many prior sigmas from its prior: the fix is wrong


class State(NamedTuple):
    """The filter's mutable state and work buffers (changed in place)."""

    x: np.ndarray             # (n,) nominal state, laid out like the error state (angle slots 0)
    R: np.ndarray             # (2, 3, 3): R_bt, R_gb
    P: np.ndarray             # (n, n) error covariance
    rejections: np.ndarray    # (L,) int64 consecutive rejections
    status: np.ndarray        # (L,) int8 MAG_* of the last update
    nis: np.ndarray           # (L,) normalised innovation squared of the last update (NaN unused)
    disturbed: np.ndarray     # (L,) bool
    flags: np.ndarray         # (N_FLAGS,) int64
    p_hold: np.ndarray        # (3,) position held while lost
    A: np.ndarray             # (N_STATE, N_STATE) error dynamics
    G: np.ndarray             # (N_STATE, N_NOISE) noise input map
    qn_now: np.ndarray        # (N_NOISE,) noise densities at the last linearisation
    Phi: np.ndarray           # (N_STATE, N_STATE) transition over the last interval
    Q: np.ndarray             # (N_STATE, N_STATE) its process noise
    dt_lin: np.ndarray        # (1,) the interval Phi and Q are for
    H: np.ndarray             # (m_max, n) rows of the joint update
    r: np.ndarray             # (m_max,) their innovations
    Rv: np.ndarray            # (m_max,) their variances
    row_id: np.ndarray        # (m_max,) int64: 3 l + a (magnetometer l, axis a), then 3 L + 0..8 (acc b, acc t, zupt)
    work: Work                # scratch buffers of the compiled steps


class Work(NamedTuple):
    """Scratch buffers of the compiled steps (contents meaningless between calls)."""

    HP: np.ndarray            # (m_max, n)
    S: np.ndarray             # (m_max, m_max)
    C: np.ndarray             # (m_max, m_max)
    Y: np.ndarray             # (m_max, n)
    z: np.ndarray             # (m_max,)
    cols: np.ndarray          # (max(m_max, N_STATE), n) int64: non-zero columns of each row
    counts: np.ndarray        # (max(m_max, N_STATE),) int64
    top: np.ndarray           # (N_STATE, n): Phi P's kinematic rows
    kin: np.ndarray           # (N_STATE, N_STATE)
    kinT: np.ndarray          # (N_STATE, N_STATE)


def make_model(layout: StateLayout, options: EkfOptions, setup, params: MagneticParams, volume,
               unit_per_uT: float, lost_var: float, cal_prior=None, cal_sigma=None) -> Model:
    """The :class:`Model` of a filter on ``setup`` with ``options``."""
    nz, g = options.noise, options.gates
    L = layout.n_mag
    q = np.zeros(N_STATE)
    q[BG_T_0:BG_T_0 + 3] = q[BG_B_0:BG_B_0 + 3] = nz.gyr_bias_walk**2
    q[BA_T_0:BA_T_0 + 3] = nz.acc_bias_walk**2
    walk = nz.earth_field_walk_uT * unit_per_uT
    q[B_G_0], q[B_G_0 + 2] = walk**2, walk**2          # B_g y: no process noise (the heading gauge)
    step_bias = np.full(U_COLS, TH_BT_0)
    step_bias[U_WB:U_WB + 3] = np.arange(BG_B_0, BG_B_0 + 3)
    step_bias[U_FT:U_FT + 3] = np.arange(BA_T_0, BA_T_0 + 3)
    step_bias[U_WT:U_WT + 3] = np.arange(BG_T_0, BG_T_0 + 3)
    assert U_SIGMA + 4 == U_COLS
    return Model(
        n=layout.n, n_mag=L, calibrate=bool(layout.calibrate), full=options.kinematics == "full",
        cal0=layout.cal.start, ms=layout.moment_scale.start,
        geo0=layout.magnet_offset.start if layout.has_geometry else layout.n,
        geo_consider=bool(layout.has_geometry and options.geometry == "consider"),
        bab0=layout.base_acc.start, iterations=max(1, int(g.iterations)),
        iterate_position=float(g.iterate_position), gravity=float(setup.gravity),
        relinearize_every=max(1, int(options.relinearize_every)), hold_s=float(options.gaps.hold_s),
        hold_cal_lost=bool(options.init.calibration_hold_lost),
        velocity_tau=float(options.gaps.velocity_tau), turn_density=float(turn_noise_density(1.0, nz)),
        zupt_var=float(options.rest.zupt_sigma) ** 2, relative_var=float(options.accelerometer.relative_sigma) ** 2,
        relative_threshold=float(chdtri(3, 1.0 - g.mag_gate)),
        dof_threshold=np.array([np.inf] + [float(chdtri(d, 1.0 - g.mag_gate)) for d in (1, 2, 3)]),
        mag_recover=int(g.mag_recover), reacquire_interval=int(g.reacquire_interval), lost_var=float(lost_var),
        earth_relative_sq=float(nz.mag_earth_relative) ** 2, magnet_relative_sq=float(nz.mag_magnet_relative) ** 2,
        qn=np.repeat([nz.acc_noise_density**2] * 2 + [nz.gyr_noise_density**2] * 2, 3).astype(float),
        q_walk=q,
        volume_center=np.asarray(volume.center, dtype=float).reshape(3).copy(),
        volume_half=np.broadcast_to(np.asarray(volume.half_size, dtype=float), (3,)).copy(),
        mag_position=np.ascontiguousarray(params.mag_position, dtype=float),
        mag_rotation=np.ascontiguousarray(params.mag_rotation, dtype=float),
        calibration0=np.ascontiguousarray(params.calibration, dtype=float).copy(),
        moment_scale0=float(params.moment_scale),
        m_t=np.ascontiguousarray(params.magnet_rotation @ params.magnet_moment, dtype=float),
        magnet_position=np.asarray(params.magnet_position, dtype=float).copy(), field_scale=float(params.field_scale),
        step_bias=step_bias.astype(np.int64),
        cal_prior=np.zeros(0) if cal_prior is None else np.asarray(cal_prior, dtype=float).copy(),
        cal_sigma=np.zeros(0) if cal_sigma is None else np.asarray(cal_sigma, dtype=float).copy(),
        cal_limit=float(options.gates.calibration_limit),
    )


def new_state(model: Model) -> State:
    """A zero state with its constant blocks of A and G written."""
    n, L = model.n, model.n_mag
    m = 3 * L + 9
    A, G = np.zeros((N_STATE, N_STATE)), np.zeros((N_STATE, N_NOISE))
    I3 = np.eye(3)
    A[0:3, 3:6] = I3                                            # dp/dt = v
    A[TH_BT_0:TH_BT_0 + 3, BG_T_0:BG_T_0 + 3] = -I3
    A[TH_GB_0:TH_GB_0 + 3, BG_B_0:BG_B_0 + 3] = -I3
    G[3:6, 3:6] = -I3                                           # base accelerometer noise
    G[TH_BT_0:TH_BT_0 + 3, 6:9] = -I3                           # target gyroscope noise
    G[TH_GB_0:TH_GB_0 + 3, 9:12] = -I3                          # base gyroscope noise
    flags = np.zeros(N_FLAGS, dtype=np.int64)
    flags[F_LAST_ATTEMPT] = NEVER
    flags[F_T_ROW] = -1
    return State(x=np.zeros(n), R=np.tile(np.eye(3), (2, 1, 1)), P=np.zeros((n, n)),
                 rejections=np.zeros(L, dtype=np.int64), status=np.zeros(L, dtype=np.int8), nis=np.full(L, np.nan),
                 disturbed=np.zeros(L, dtype=bool), flags=flags, p_hold=np.zeros(3), A=A, G=G,
                 qn_now=model.qn.copy(), Phi=np.eye(N_STATE), Q=np.zeros((N_STATE, N_STATE)),
                 dt_lin=np.full(1, np.nan), H=np.zeros((m, n)), r=np.zeros(m), Rv=np.ones(m),
                 row_id=np.zeros(m, dtype=np.int64),
                 work=Work(HP=np.zeros((m, n)), S=np.zeros((m, m)), C=np.zeros((m, m)), Y=np.zeros((m, n)),
                           z=np.zeros(m), cols=np.zeros((max(m, N_STATE), n), dtype=np.int64),
                           counts=np.zeros(max(m, N_STATE), dtype=np.int64), top=np.zeros((N_STATE, n)),
                           kin=np.zeros((N_STATE, N_STATE)), kinT=np.zeros((N_STATE, N_STATE))))


def copy_state(s: State) -> State:
    """An independent copy (every array copied)."""
    return s._replace(**{k: getattr(s, k).copy() for k in s._fields if k != "work"},
                      work=Work(*(a.copy() for a in s.work)))
