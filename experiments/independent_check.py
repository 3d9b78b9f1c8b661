"""An independent second simulator, and fgtrack's estimators run on its recordings.

fgtrack's estimators will also meet recordings from simulators other than
``fgtrack.simulation``.  This script is a deliberately different one, written
from the file contract (README "File formats") and the paper only: it imports
neither ``fgtrack.simulation`` nor ``fgtrack.models``.  It uses
``fgtrack.types``/``fgtrack.recording`` to write the file, scipy (always with
``scalar_first=True``) for its own rotation algebra, and ``fgtrack.evaluation``
to score.

Where it differs from ``fgtrack.simulation`` on purpose (all still realistic):

- frames: base axes x forward (out of the chest), y left, z up along the spine;
  the magnetometers sit on a board 1.5 cm in front of the base IMU, in the b y-z
  plane, none at the origin of b, each with its own q_bl; the hand frame t has
  x normal to the back of the hand, y along the fingers;
- the magnet's moment lies along x_m or -y_m with a non-identity q_tm;
- motion: cycloidal reaches (velocity 1 - cos, not minimum jerk) between random
  targets 15-45 cm from the board, hand orientation interpolated in rotation-vector
  space, sums of random sinusoids for wobble; trunk leaning 8-15 deg forward and
  a few deg sideways, optional large turns; kinematics by numerical differentiation
  of the closed-form poses (central differences, h = 1e-4 s), not analytic;
- sensors: earth field 48 uT / dip 67 deg (others per scenario), g = 9.806, IMU white
  noise, turn-on bias, bias random walk, scale and misalignment errors; dipole magnet,
  magnetometer noise 0.1-0.3 uT, residual gain and hard-iron offsets; packet loss
  per unit (the magnetometer board loses all L readings together);
- the setup written to /setup has errors on every magnetometer (none is exact) and
  on the earth-field norm; the reference is an optical system at 120 Hz on the
  same clock with marker noise and dropouts.

Usage::

    python experiments/independent_check.py --validate
    python experiments/independent_check.py [--scenario NAME ...] [--seed N] [--out DIR]
                                            [--estimators ekf smoother]

It prints, per scenario and estimator, the position RMS [mm] (against the noisy
optical reference written in the file and against the noise-free truth), the
relative and global orientation RMS [deg] against the truth, after 10 s, and
the runtime.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import subprocess
import sys
import time as _time
from dataclasses import dataclass, field

import numpy as np
from scipy.spatial.transform import Rotation

from fgtrack.recording import write_recording
from fgtrack.types import Recording, Reference, Setup

MU0_OVER_4PI = 1e-7      # T m / A
H_DIFF = 1e-4            # s, step of the central differences


# --------------------------------------------------------------------------- rotations (own, via scipy)

def rot_from_quat(q):
    """(..., 4) w,x,y,z -> scipy Rotation."""
    return Rotation.from_quat(np.asarray(q, float).reshape(-1, 4), scalar_first=True)


def quat_of(r: Rotation) -> np.ndarray:
    q = r.as_quat(scalar_first=True)
    return np.where(q[..., :1] < 0, -q, q)


def rotz(a):
    return Rotation.from_rotvec(np.outer(np.atleast_1d(a), [0.0, 0.0, 1.0]))


def roty(a):
    return Rotation.from_rotvec(np.outer(np.atleast_1d(a), [0.0, 1.0, 0.0]))


def rotx(a):
    return Rotation.from_rotvec(np.outer(np.atleast_1d(a), [1.0, 0.0, 0.0]))


# --------------------------------------------------------------------------- smooth signals

def cycloidal_path(t, knot_t, knot_v):
    """Piecewise cycloidal motion through knots (rest at each): v_i + (u - sin(2 pi u)/(2 pi)) (v_i+1 - v_i)."""
    kt = np.asarray(knot_t, float)
    kv = np.asarray(knot_v, float).reshape(len(kt), -1)
    seg = np.clip(np.searchsorted(kt, t, side="right") - 1, 0, len(kt) - 2)
    u = np.clip((t - kt[seg]) / (kt[seg + 1] - kt[seg]), 0.0, 1.0)
    s = u - np.sin(2 * np.pi * u) / (2 * np.pi)
    return kv[seg] + s[:, None] * (kv[seg + 1] - kv[seg])


@dataclass
class Wobble:
    """Sum of random sinusoids per component: amplitude ``amp`` (RMS-ish), frequencies in ``band`` Hz."""

    amp: np.ndarray
    freq: np.ndarray
    phase: np.ndarray

    @classmethod
    def draw(cls, rng, amp, band, dim=3, k=5):
        amp = np.broadcast_to(np.asarray(amp, float), (dim,))
        a = rng.uniform(0.5, 1.0, (k, dim)) * amp / np.sqrt(k / 2.0)
        return cls(a, rng.uniform(band[0], band[1], (k, dim)), rng.uniform(0, 2 * np.pi, (k, dim)))

    def __call__(self, t):
        return np.sum(self.amp * np.sin(2 * np.pi * self.freq * t[:, None, None] + self.phase), axis=1)


# --------------------------------------------------------------------------- scenarios

@dataclass
class Scenario:
    """Everything that defines one kind of trial (SI units, angles in degrees)."""

    name: str
    duration: float = 60.0
    rate: float = 100.0
    unit: str = "normalized"
    earth_uT: float = 48.0
    dip_deg: float = 67.0
    earth_norm_error: float = 0.02        # relative error of /setup/earth_field_uT
    gravity: float = 9.806
    mag_positions: tuple = ((0.015, 0.085, -0.015), (0.015, -0.085, -0.015),
                            (0.015, 0.055, -0.135), (0.015, -0.060, -0.130))
    mag_rotvecs_deg: tuple | None = None  # nominal q_bl as rotation vectors [deg]; None: identity
    mag_build_deg: float = 1.0            # true deviation of each q_bl from nominal (1 sigma)
    moment: tuple = (0.8, 0.0, 0.0)       # A m^2, frame m
    q_tm_rotvec_deg: tuple = (0.0, 4.0, -3.0)
    magnet_position: tuple = (0.012, 0.045, -0.008)  # p^t_m [m]
    rest: float = 1.5
    start_distance: tuple | None = None   # range of the first position's distance from the board (None: workspace)
    R_bt0: tuple = ((0.0, 1.0, 0.0), (0.0, 0.0, 1.0), (1.0, 0.0, 0.0))  # reference hand pose (t axes as columns in b)
    reach_speed: tuple = (0.35, 0.9)      # peak speed of a reach [m/s]
    dwell: tuple = (0.3, 1.5)
    hand_angle_deg: float = 35.0
    workspace: tuple = (0.15, 0.35)       # distance of reach targets from the board's centre [m]
    trunk_lean_deg: tuple = (8.0, 15.0)
    trunk_side_deg: float = 4.0
    trunk_sway_deg: float = 1.5
    trunk_sway_m: float = 0.003           # postural sway of the hips [m]
    trunk_turn_deg: tuple | None = None   # amplitude range of turns about the vertical
    trunk_turn_rate: float = 1.2          # peak rate [rad/s]
    imu_error_scale: float = 1.0
    imu_scale_error: float = 0.003        # per-axis scale error (1 sigma), gyro and accelerometer
    imu_misalignment_deg: float = 0.15    # per-entry cross-axis error (1 sigma)
    mag_noise_uT: float = 0.15
    mag_gain_error: float = 0.003
    mag_offset_uT: float = 0.1
    mag_range_uT: float | None = 400.0
    packet_loss: float = 0.01
    ref_rate: float = 120.0
    marker_noise_m: float = 0.0007
    ref_angle_noise_deg: float = 0.25
    ref_dropout: float = 0.005
    setup_errors: dict = field(default_factory=lambda: dict(
        magnet_moment=0.03, magnet_position=0.0015, mag_position=0.001, mag_orientation=np.deg2rad(0.5)))


SCENARIOS = {
    "baseline-like": Scenario("baseline-like", duration=60.0, rate=60.0),
    "rotated frames": Scenario(
        "rotated frames", duration=60.0, rate=100.0,
        mag_rotvecs_deg=((90.0, 0.0, 0.0), (0.0, 0.0, 180.0), (0.0, -90.0, 0.0), (70.0, 50.0, -30.0)),
        moment=(0.0, -0.8, 0.0), q_tm_rotvec_deg=(60.0, -40.0, 110.0),
        trunk_lean_deg=(12.0, 18.0), trunk_side_deg=8.0),
    "uT 50 Hz": Scenario(
        "uT 50 Hz", duration=60.0, rate=50.0, unit="uT", earth_uT=51.5, dip_deg=72.0,
        mag_noise_uT=0.25, moment=(0.0, -0.8, 0.0), q_tm_rotvec_deg=(90.0, 0.0, 0.0)),
    "fast reaches": Scenario(
        "fast reaches", duration=50.0, rate=100.0, reach_speed=(1.3, 2.2), dwell=(0.1, 0.5),
        hand_angle_deg=50.0),
    "far reaches": Scenario("far reaches", duration=60.0, rate=60.0, workspace=(0.15, 0.45)),
    "trunk turning": Scenario(
        "trunk turning", duration=60.0, rate=100.0, trunk_turn_deg=(35.0, 70.0), trunk_turn_rate=1.8,
        reach_speed=(0.3, 0.7)),
    "one magnetometer": Scenario(
        "one magnetometer", duration=60.0, rate=60.0, mag_positions=((0.015, -0.04, -0.07),),
        mag_rotvecs_deg=((0.0, 0.0, 90.0),)),
    "no initial rest": Scenario("no initial rest", duration=50.0, rate=100.0, rest=0.0),
}


#: One change each, applied on top of a scenario (``--variant``), to find which property breaks an estimator.
VARIANTS = {
    "none": {},
    "near start": dict(start_distance=(0.15, 0.18)),
    "near workspace": dict(workspace=(0.15, 0.25)),
    "far workspace": dict(workspace=(0.15, 0.45)),
    "strong magnet": dict(moment_scale=2.0),
    "flipped magnet": dict(moment_scale=-1.0),
    "hand axes as fgtrack's": dict(R_bt0=((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0))),
    "exact setup": dict(setup_errors=dict(magnet_moment=0.0, magnet_position=0.0, mag_position=0.0,
                                          mag_orientation=0.0), earth_norm_error=0.0),
    "no earth-norm error": dict(earth_norm_error=0.0),
    "no hard-iron offset": dict(mag_offset_uT=0.0),
    "ideal IMUs": dict(imu_error_scale=0.0),
    "no IMU scale errors": dict(imu_scale_error=0.0, imu_misalignment_deg=0.0),
    "trunk still": dict(trunk_sway_deg=0.0, trunk_sway_m=0.0),
    "no packet loss": dict(packet_loss=0.0),
    "quiet magnetometers": dict(mag_noise_uT=0.02, mag_gain_error=0.0, mag_offset_uT=0.0),
}


def apply_variant(sc: Scenario, name: str) -> Scenario:
    """``sc`` with the variant ``name`` applied; ``"A & B"`` applies A, then B."""
    if " & " in name:
        for part in name.split(" & "):
            sc = apply_variant(sc, part)
        return sc
    kw = dict(VARIANTS[name])
    scale = kw.pop("moment_scale", None)
    if scale is not None:
        kw["moment"] = tuple(scale * np.asarray(sc.moment, float))
    return dataclasses.replace(sc, **kw)


# --------------------------------------------------------------------------- motion

@dataclass
class Motion:
    """Closed-form poses: functions of time arrays."""

    heading: float
    lean: float
    side: float
    turn_t: np.ndarray
    turn_v: np.ndarray
    sway_ang: Wobble
    sway_pos: Wobble
    hip: np.ndarray
    hip_to_base: np.ndarray  # frame b [m]
    knot_t: np.ndarray
    knot_p: np.ndarray
    knot_phi: np.ndarray
    hand_pos_wobble: Wobble
    hand_ang_wobble: Wobble
    R_bt0: Rotation

    def trunk(self, t):
        """R_gb (Rotation) and p_b in g [m]."""
        psi = cycloidal_path(t, self.turn_t, self.turn_v)[:, 0]
        R = (rotz(self.heading + psi) * roty(np.full_like(t, self.lean)) * rotx(np.full_like(t, self.side))
             * Rotation.from_rotvec(self.sway_ang(t)))
        p = self.hip + self.sway_pos(t) + R.apply(self.hip_to_base)
        return R, p

    def hand(self, t):
        """R_bt (Rotation) and p_tb in b [m]."""
        phi = cycloidal_path(t, self.knot_t, self.knot_phi) + self.hand_ang_wobble(t)
        p = cycloidal_path(t, self.knot_t, self.knot_p) + self.hand_pos_wobble(t)
        return self.R_bt0 * Rotation.from_rotvec(phi), p


def board_centre(sc: Scenario) -> np.ndarray:
    return np.mean(np.asarray(sc.mag_positions, float), axis=0)


def draw_motion(sc: Scenario, rng) -> Motion:
    T = sc.duration
    centre = board_centre(sc) if len(sc.mag_positions) > 1 else np.array([0.015, 0.0, -0.06])
    lim = np.deg2rad(sc.hand_angle_deg)

    def target(lo_hi=sc.workspace):
        while True:
            p = np.array([rng.uniform(0.12, 0.45), rng.uniform(-0.30, 0.30), rng.uniform(-0.35, 0.10)])
            if lo_hi[0] <= np.linalg.norm(p - centre) <= lo_hi[1]:
                return p

    p0 = target(sc.start_distance or sc.workspace)
    knot_t, knot_p, knot_phi = [0.0], [p0], [rng.uniform(-0.3, 0.3, 3) * lim]
    if sc.rest > 0:
        knot_t.append(sc.rest)
        knot_p.append(p0)
        knot_phi.append(knot_phi[-1])
    now = knot_t[-1]
    while now < T + 1.0:
        p = target()
        dist = np.linalg.norm(p - knot_p[-1])
        v = rng.uniform(*sc.reach_speed)
        Tm = max(2.0 * dist / v, 0.3)   # cycloidal peak speed = 2 dist / T
        phi = rng.uniform(-1, 1, 3) * lim
        dw = rng.uniform(*sc.dwell)
        knot_t += [now + Tm, now + Tm + dw]
        knot_p += [p, p]
        knot_phi += [phi, phi]
        now += Tm + dw
    # Trunk turns: alternate sides, each at a peak rate; none during the rest.
    turn_t, turn_v = [0.0, max(sc.rest, 1e-3)], [0.0, 0.0]
    if sc.trunk_turn_deg is not None:
        now, side = turn_t[-1], rng.choice([-1.0, 1.0])
        while now < T + 1.0:
            y = side * np.deg2rad(rng.uniform(*sc.trunk_turn_deg))
            Tm = max(2.0 * abs(y - turn_v[-1]) / (sc.trunk_turn_rate * rng.uniform(0.6, 1.0)), 0.5)
            dw = rng.uniform(0.2, 2.0)
            turn_t += [now + Tm, now + Tm + dw]
            turn_v += [y, y]
            now, side = now + Tm + dw, -side
    # Default t axes in b: x dorsal (= b z when palm down), y along fingers (= b x), z = x cross y (= b y).
    R_bt0 = Rotation.from_matrix(np.asarray(sc.R_bt0, float))
    return Motion(
        heading=rng.uniform(-np.pi, np.pi),
        lean=np.deg2rad(rng.uniform(*sc.trunk_lean_deg)),
        side=np.deg2rad(rng.uniform(-1, 1) * sc.trunk_side_deg),
        turn_t=np.array(turn_t), turn_v=np.array(turn_v)[:, None],
        sway_ang=Wobble.draw(rng, np.deg2rad(sc.trunk_sway_deg), (0.05, 0.5)),
        sway_pos=Wobble.draw(rng, sc.trunk_sway_m, (0.05, 0.4)),
        hip=np.array([rng.uniform(-2, 2), rng.uniform(-2, 2), 0.55]),
        hip_to_base=np.array([0.10, 0.0, 0.42]),
        knot_t=np.array(knot_t), knot_p=np.array(knot_p), knot_phi=np.array(knot_phi),
        hand_pos_wobble=Wobble.draw(rng, 0.002, (0.2, 2.0)),
        hand_ang_wobble=Wobble.draw(rng, np.deg2rad(2.0), (0.3, 2.5)),
        R_bt0=R_bt0,
    )


def kinematics(motion: Motion, t: np.ndarray, gravity: float) -> dict:
    """True poses and the ideal IMU signals at times t, by central differences of the closed forms."""
    h = H_DIFF
    out = {}
    Rgb = {}
    pg = {}
    for k, dt in (("m", -h), ("0", 0.0), ("p", h)):
        R_gb, p_b = motion.trunk(t + dt)
        R_bt, p_tb = motion.hand(t + dt)
        Rgb[k] = (R_gb, R_gb * R_bt)
        pg[k] = (p_b, p_b + R_gb.apply(p_tb))
        if k == "0":
            out.update(R_gb=R_gb, R_bt=R_bt, p_tb=p_tb, p_b=p_b)
    g_vec = np.array([0.0, 0.0, -gravity])
    for i, unit in enumerate(("base", "target")):
        R_m, R_0, R_p = Rgb["m"][i], Rgb["0"][i], Rgb["p"][i]
        # Body rate: R(t+h) = R(t-h) Exp(2 h w) to O(h^2).
        w = (R_m.inv() * R_p).as_rotvec() / (2 * h)
        a = (pg["p"][i] - 2 * pg["0"][i] + pg["m"][i]) / h**2
        out[f"{unit}_gyr"] = w
        out[f"{unit}_acc"] = R_0.inv().apply(a - g_vec)
        out[f"{unit}_a_g"] = a
    _, p_tb_p = motion.hand(t + h)
    _, p_tb_m = motion.hand(t - h)
    out["v_tb"] = (p_tb_p - p_tb_m) / (2 * h)
    return out


# --------------------------------------------------------------------------- sensors

def dipole_field_T(r: np.ndarray, m: np.ndarray) -> np.ndarray:
    """B = mu0/(4 pi) (3 (m.rh) rh - m) / |r|^3 [T], r from the dipole to the observer [m], (..., 3)."""
    d = np.linalg.norm(r, axis=-1, keepdims=True)
    rh = r / d
    return MU0_OVER_4PI * (3.0 * np.sum(m * rh, axis=-1, keepdims=True) * rh - m) / d**3


def earth_field_g_uT(norm_uT, dip_deg):
    dip = np.deg2rad(dip_deg)
    return norm_uT * np.array([np.cos(dip), 0.0, -np.sin(dip)])


def true_mag_field_uT(kin: dict, setup: Setup, B_g_uT: np.ndarray) -> np.ndarray:
    """(N, L, 3) noise-free field in each magnetometer frame l [uT]: earth + dipole."""
    R_gb, R_bt, p_tb = kin["R_gb"], kin["R_bt"], kin["p_tb"]
    R_tm = rot_from_quat(setup.magnet_orientation)
    p_m = p_tb + R_bt.apply(setup.magnet_position)                 # magnet centre, frame b
    m_b = (R_bt * R_tm).apply(setup.magnet_moment)                 # moment, frame b
    earth_b = R_gb.inv().apply(B_g_uT)
    L = setup.n_mag
    out = np.empty((len(p_tb), L, 3))
    for l in range(L):
        R_bl = rot_from_quat(setup.mag_orientation[l])
        B_b = earth_b + 1e6 * dipole_field_T(setup.mag_position[l] - p_m, m_b)
        out[:, l] = R_bl.inv().apply(B_b)
    return out


def imu_errors(truth, rate, noise_density, bias0, walk, scale, misalign, rng):
    n = truth.shape[0]
    bias = bias0 * rng.normal(size=3) + np.cumsum(walk * np.sqrt(1.0 / rate) * rng.normal(size=(n, 3)), axis=0)
    M = np.eye(3) + np.diag(scale * rng.normal(size=3)) + misalign * rng.normal(size=(3, 3)) * (1 - np.eye(3))
    return truth @ M.T + bias + noise_density * np.sqrt(rate) * rng.normal(size=(n, 3)), bias


def loss_mask(n, rate, rng, keep_first=10):
    """Bursts with geometric lengths (mean 3 samples) covering about ``rate`` of the samples."""
    lost = np.zeros(n, bool)
    if rate <= 0:
        return lost
    starts = np.flatnonzero(rng.uniform(size=n) < rate / 3.0)
    for s in starts:
        lost[s:s + rng.geometric(1 / 3.0)] = True
    lost[:keep_first] = False
    return lost


# --------------------------------------------------------------------------- one trial

def simulate(sc: Scenario, seed: int, ideal: bool = False) -> tuple[Recording, Reference]:
    """One recording of scenario ``sc``; also the noise-free truth at the reference's times.

    ``ideal``: no sensor errors, no packet loss, exact setup, noise-free reference.
    """
    rng = np.random.default_rng([seed, sum(map(ord, sc.name))])
    n = int(round(sc.duration * sc.rate)) + 1
    t = np.arange(n) / sc.rate
    motion = draw_motion(sc, rng)
    kin = kinematics(motion, t, sc.gravity)
    L = len(sc.mag_positions)

    # True setup.
    nominal = (np.zeros((L, 3)) if sc.mag_rotvecs_deg is None else np.deg2rad(np.asarray(sc.mag_rotvecs_deg, float)))
    q_bl_nom = Rotation.from_rotvec(nominal)
    q_bl_true = q_bl_nom * Rotation.from_rotvec(np.deg2rad(sc.mag_build_deg) * rng.normal(size=(L, 3)))
    true = Setup(
        mag_position=np.asarray(sc.mag_positions, float),
        mag_orientation=quat_of(q_bl_true),
        magnet_position=np.asarray(sc.magnet_position, float),
        magnet_orientation=quat_of(Rotation.from_rotvec(np.deg2rad(sc.q_tm_rotvec_deg))),
        magnet_moment=np.asarray(sc.moment, float),
        earth_field_uT=sc.earth_uT, mag_unit=sc.unit, gravity=sc.gravity,
        mag_range=None if sc.mag_range_uT is None else (sc.mag_range_uT if sc.unit == "uT" else sc.mag_range_uT / sc.earth_uT),
    )
    B_g = earth_field_g_uT(sc.earth_uT, sc.dip_deg)
    B = true_mag_field_uT(kin, true, B_g)

    e = 0.0 if ideal else 1.0
    s = sc.imu_error_scale * e
    r_imu = {}
    for unit in ("base", "target"):
        scale, mis = s * sc.imu_scale_error, s * np.deg2rad(sc.imu_misalignment_deg)
        r_imu[f"{unit}_gyr"], _ = imu_errors(kin[f"{unit}_gyr"], sc.rate, s * np.deg2rad(0.012), s * np.deg2rad(0.3),
                                             s * 4e-5, scale, mis, rng)
        r_imu[f"{unit}_acc"], _ = imu_errors(kin[f"{unit}_acc"], sc.rate, s * 180e-6 * 9.81, s * 0.04,
                                             s * 4e-4, scale, mis, rng)
    A = np.eye(3) + e * sc.mag_gain_error * rng.normal(size=(L, 3, 3))
    off = e * sc.mag_offset_uT * rng.normal(size=(L, 3))
    y = np.einsum("lij,nlj->nli", A, B) + off + e * sc.mag_noise_uT * rng.normal(size=B.shape)
    if sc.mag_range_uT is not None:
        y = np.clip(y, -sc.mag_range_uT, sc.mag_range_uT)
    if sc.unit == "normalized":
        y = y / sc.earth_uT
    if not ideal:
        for unit in ("base", "target"):
            lost = loss_mask(n, sc.packet_loss, rng)
            r_imu[f"{unit}_acc"][lost] = np.nan
            r_imu[f"{unit}_gyr"][lost] = np.nan
        y[loss_mask(n, sc.packet_loss, rng)] = np.nan

    # Measured setup: every magnetometer's pose is measured (none is the origin of b).
    se = sc.setup_errors
    z = lambda *shape: e * rng.normal(size=shape)
    meas = dataclasses.replace(
        true,
        magnet_moment=true.magnet_moment * (1 + se["magnet_moment"] * z(1)[0]),
        magnet_position=true.magnet_position + se["magnet_position"] * z(3),
        mag_position=true.mag_position + se["mag_position"] * z(L, 3),
        mag_orientation=quat_of(q_bl_true * Rotation.from_rotvec(se["mag_orientation"] * z(L, 3))),
        earth_field_uT=sc.earth_uT * (1 + sc.earth_norm_error * z(1)[0]),
        # The lab states its usual uncertainties even where (in a variant) it happens to be exact.
        sigma=dict(magnet_moment=max(se["magnet_moment"], 0.03), magnet_position=max(se["magnet_position"], 0.0015),
                   mag_position=max(se["mag_position"], 0.001),
                   mag_orientation=max(se["mag_orientation"], float(np.deg2rad(0.5))),
                   mag_gain=max(sc.mag_gain_error, 0.004)),
    )
    if sc.unit == "normalized" and meas.mag_range is not None:
        meas.mag_range = sc.mag_range_uT / sc.earth_uT

    # Optical reference at its own rate, same clock, with marker noise and dropouts.
    t_ref = np.arange(0.004, t[-1], 1.0 / sc.ref_rate)
    kin_ref = kinematics(motion, t_ref, sc.gravity)
    truth_ref = Reference(time=t_ref, p_tb=kin_ref["p_tb"], q_bt=quat_of(kin_ref["R_bt"]),
                          q_gb=quat_of(kin_ref["R_gb"]), setup=true)
    if ideal:
        ref = truth_ref
    else:
        m = len(t_ref)
        noise_rot = lambda: Rotation.from_rotvec(np.deg2rad(sc.ref_angle_noise_deg) * rng.normal(size=(m, 3)))
        p_ref = kin_ref["p_tb"] + sc.marker_noise_m * rng.normal(size=(m, 3))
        q_bt_ref = quat_of(kin_ref["R_bt"] * noise_rot())
        q_gb_ref = quat_of(kin_ref["R_gb"] * noise_rot())
        drop = loss_mask(m, sc.ref_dropout, rng, keep_first=0)
        p_ref[drop] = np.nan
        q_bt_ref[drop] = np.nan
        q_gb_ref[drop] = np.nan
        ref = Reference(time=t_ref, p_tb=p_ref, q_bt=q_bt_ref, q_gb=q_gb_ref, setup=true)

    rec = Recording(
        time=t, base_acc=r_imu["base_acc"], base_gyr=r_imu["base_gyr"],
        target_acc=r_imu["target_acc"], target_gyr=r_imu["target_gyr"], mag=y, setup=meas, reference=ref,
        attrs={"simulator": "experiments/independent_check.py", "scenario": sc.name, "seed": int(seed)},
    )
    if ideal:
        rec.setup = true
    return rec, truth_ref


# --------------------------------------------------------------------------- validation of this simulator

def validate() -> bool:
    """Self-checks of the simulator (kinematics, dipole formula, conventions); prints and returns pass/fail."""
    ok = True

    def check(name, value, tol):
        nonlocal ok
        good = bool(value <= tol)
        ok &= good
        print(f"  [{'ok' if good else 'FAIL'}] {name}: {value:.3g} (tolerance {tol:g})")

    print("validating the independent simulator")
    # 1. Conventions: scipy with scalar_first gives fgtrack's R_ab for q_ab.
    from fgtrack.rotations import quat_mul, quat_to_rot
    r = Rotation.random(5, random_state=1)
    q = quat_of(r)
    check("quat -> R equals fgtrack.rotations.quat_to_rot", np.abs(quat_to_rot(q) - r.as_matrix()).max(), 1e-12)
    check("Hamilton product = composition", np.abs(quat_mul(q[0], q[1]) * np.sign(quat_mul(q[0], q[1])[0])
                                                   - quat_of(r[0] * r[1])).max(), 1e-12)

    # 2. Integrating the ideal IMU signals reproduces the trajectory (strapdown in g, 1 kHz).
    sc = dataclasses.replace(SCENARIOS["trunk turning"], duration=12.0, rate=1000.0)
    rng = np.random.default_rng(3)
    motion = draw_motion(sc, rng)
    t = np.arange(int(sc.duration * sc.rate) + 1) / sc.rate
    kin = kinematics(motion, t, sc.gravity)
    dt = 1.0 / sc.rate
    g_vec = np.array([0, 0, -sc.gravity])
    for unit, R_true, p_true in (("base", kin["R_gb"], kin["p_b"]),
                                 ("target", kin["R_gb"] * kin["R_bt"], kin["p_b"] + kin["R_gb"].apply(kin["p_tb"]))):
        w, f = kin[f"{unit}_gyr"], kin[f"{unit}_acc"]
        R = R_true[0]
        Rs = [R]
        for k in range(len(t) - 1):
            # Rate linear over the step: midpoint rate + the coning term is O(dt^3).
            wm = 0.5 * (w[k] + w[k + 1]) + np.cross(w[k], w[k + 1]) * dt / 12.0
            R = R * Rotation.from_rotvec(wm * dt)
            Rs.append(R)
        Rs = Rotation.concatenate(Rs)
        ang = np.rad2deg(np.max((R_true.inv() * Rs).magnitude()))
        check(f"{unit}: orientation from integrated gyro after {sc.duration:.0f} s [deg]", ang, 1e-3)
        a = Rs.apply(f) + g_vec
        v = np.zeros_like(a)
        v0 = (p_true[1] - p_true[0]) / dt - 0.5 * a[0] * dt  # consistent start velocity
        v[0] = v0
        v[1:] = v0 + np.cumsum(0.5 * (a[1:] + a[:-1]) * dt, axis=0)
        p = p_true[0] + np.concatenate([[np.zeros(3)], np.cumsum(0.5 * (v[1:] + v[:-1]) * dt, axis=0)])
        check(f"{unit}: position from integrated acc after {sc.duration:.0f} s [mm]", 1e3 * np.abs(p - p_true).max(), 1.0)
    # The relative velocity is the derivative of the relative position.
    dp = np.gradient(kin["p_tb"], dt, axis=0)
    check("v_tb = d p_tb / dt [m/s]", np.abs(dp[2:-2] - kin["v_tb"][2:-2]).max(), 1e-3)

    # 3. Static accelerometer reads +g along up, in the IMU frame.
    sc0 = dataclasses.replace(SCENARIOS["baseline-like"], duration=1.0, rate=100.0)
    m0 = draw_motion(sc0, np.random.default_rng(4))
    k0 = kinematics(m0, np.array([0.3]), sc0.gravity)   # during the rest, only wobble
    up_b = k0["R_gb"].inv().apply([0, 0, 1.0])[0]
    check("resting base acc ~ g * up_b [m/s^2]", np.linalg.norm(k0["base_acc"][0] - sc0.gravity * up_b), 0.05)

    # 4. A static magnet: the reading equals the textbook on-axis and equatorial dipole fields.
    #    Magnetometer at the origin of b, turned 90 deg about z_b; moment -0.8 y_m, q_tm 90 deg about x;
    #    the hand turned so that the moment points along +x_b; p^t_m = 0.
    R_bl = Rotation.from_rotvec([0, 0, np.pi / 2])
    R_tm = Rotation.from_rotvec([np.pi / 2, 0, 0])
    m_m = np.array([0.0, -0.8, 0.0])
    setup = Setup(mag_position=np.zeros((1, 3)), mag_orientation=quat_of(R_bl), magnet_position=np.zeros(3),
                  magnet_orientation=quat_of(R_tm), magnet_moment=m_m, earth_field_uT=48.0)
    m_t = R_tm.apply(m_m)
    R_bt = Rotation.align_vectors([[1.0, 0, 0]], [m_t / np.linalg.norm(m_t)])[0]
    k = 0.1 * 0.8 / 0.2**3   # mu0/4pi |m| / r^3 in uT
    for where, p_magnet, B_b in (("on axis", [-0.2, 0, 0], [2 * k, 0, 0]),       # observer along +m
                                 ("equatorial", [0, 0.2, 0], [-k, 0, 0])):       # observer beside m
        kin1 = dict(R_gb=Rotation.identity(1), R_bt=Rotation.from_quat(R_bt.as_quat()[None]),
                    p_tb=np.array([p_magnet], float))
        B = true_mag_field_uT(kin1, setup, np.zeros(3))[0, 0]
        check(f"static magnet {where} vs textbook dipole [uT]", np.abs(B - R_bl.inv().apply(B_b)).max(), 1e-9)
    # Earth field alone: the normalized reading has norm 1; dip angle preserved in g.
    Bg = earth_field_g_uT(48.0, 67.0)
    check("earth field norm [uT]", abs(np.linalg.norm(Bg) - 48.0), 1e-12)
    check("earth field dip [deg]", abs(np.rad2deg(np.arctan2(-Bg[2], Bg[0])) - 67.0), 1e-12)
    print("validation", "passed" if ok else "FAILED")
    return ok


# --------------------------------------------------------------------------- estimators and scoring

def score(rec: Recording, est, truth_ref: Reference, skip: float = 10.0) -> dict:
    from fgtrack.evaluation import evaluate
    noisy = evaluate(rec, est, skip=skip)
    exact = evaluate(dataclasses.replace(rec, reference=truth_ref), est, skip=skip)
    return dict(pos_ref=noisy.pos_rms_mm, pos=exact.pos_rms_mm, rel=exact.rel_rms_deg, glob=exact.glob_rms_deg,
                pos_max=exact.pos_max_mm)


def run_estimator(name: str, rec: Recording):
    t0 = _time.perf_counter()
    if name == "ekf":
        from fgtrack.ekf import run_ekf
        est = run_ekf(rec)
    else:
        from fgtrack.smoother import run_smoother
        est = run_smoother(rec)
    return est, _time.perf_counter() - t0


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--scenario", nargs="+", default=list(SCENARIOS), choices=list(SCENARIOS), metavar="NAME",
                    help="scenarios to run (default: all): " + ", ".join(repr(s) for s in SCENARIOS))
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default=None, help="directory for the recordings and estimates")
    ap.add_argument("--estimators", nargs="+", default=["ekf", "smoother"], choices=["ekf", "smoother"])
    ap.add_argument("--duration", type=float, default=None, help="override every scenario's duration [s]")
    ap.add_argument("--ideal", action="store_true", help="no sensor errors, exact setup (to isolate causes)")
    ap.add_argument("--variant", nargs="+", default=["none"], metavar="NAME",
                    help="one change each on top of every scenario ('A & B' combines two): "
                    + ", ".join(repr(v) for v in VARIANTS))
    ap.add_argument("--validate", action="store_true", help="only run the simulator's self-checks")
    ap.add_argument("--no-info", action="store_true", help="skip `fgtrack info` on the written files")
    args = ap.parse_args(argv)
    for v in args.variant:
        unknown = [p for p in v.split(" & ") if p not in VARIANTS]
        if unknown:
            ap.error(f"--variant: unknown {unknown[0]!r}, expected one of {', '.join(VARIANTS)}")
    if args.validate:
        return 0 if validate() else 1
    out = args.out or os.path.join("/tmp", "fgtrack-independent")
    os.makedirs(out, exist_ok=True)
    from fgtrack.recording import write_estimate
    rows = []
    for name, variant in [(n, v) for n in args.scenario for v in args.variant]:
        sc = apply_variant(SCENARIOS[name], variant)
        if args.duration:
            sc = dataclasses.replace(sc, duration=args.duration)
        rec, truth_ref = simulate(sc, args.seed, ideal=args.ideal)
        label = name if variant == "none" else f"{name} + {variant}"
        stem = label.replace(" ", "_").replace("'", "").replace("+", "") + f"_seed{args.seed}" + ("_ideal" if args.ideal else "")
        path = os.path.join(out, stem + ".h5")
        write_recording(path, rec)
        if not args.no_info:
            r = subprocess.run([sys.executable, "-m", "fgtrack", "info", path], capture_output=True, text=True)
            if r.returncode != 0:
                print(f"fgtrack info refused {path}: {r.stderr.strip()}")
        for est_name in args.estimators:
            try:
                est, secs = run_estimator(est_name, rec)
                write_estimate(os.path.join(out, f"{stem}_{est_name}.h5"), est)
                s = score(rec, est, truth_ref)
                rows.append((label, sc, est_name, s, secs, ""))
            except Exception as exc:  # reported, not hidden: the point is to find failures
                rows.append((label, sc, est_name, None, float("nan"), f"{type(exc).__name__}: {exc}"))
            print(_md_row(rows[-1]), flush=True)
    print()
    print(f"seed {args.seed}{' (ideal sensors)' if args.ideal else ''}; errors after 10 s; "
          "position vs the optical reference in the file / vs the truth")
    print("| scenario | rate [Hz] | L | estimator | position RMS [mm] (optical / truth) | max [mm] "
          "| relative orient. RMS [deg] | global orient. RMS [deg] | runtime [s] |")
    print("|---|---:|---:|---|---:|---:|---:|---:|---:|")
    for r in rows:
        print(_md_row(r))
    return 0


def _fmt(v, f="{:.1f}"):
    return "–" if v is None or not np.isfinite(v) else f.format(v)


def _md_row(r):
    name, sc, est, s, secs, err = r
    if s is None:
        return f"| {name} | {sc.rate:g} | {len(sc.mag_positions)} | {est} | {err} | | | | |"
    return (f"| {name} | {sc.rate:g} | {len(sc.mag_positions)} | {est} | {_fmt(s['pos_ref'])} / {_fmt(s['pos'])} "
            f"| {_fmt(s['pos_max'], '{:.0f}')} | {_fmt(s['rel'], '{:.2f}')} | {_fmt(s['glob'], '{:.2f}')} | {secs:.1f} |")


if __name__ == "__main__":
    sys.exit(main())
