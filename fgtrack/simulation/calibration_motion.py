"""A magnetometer-calibration trial: the trunk board turned through many orientations, the magnet away.

The truth a calibration must recover: each magnetometer reads
``r = S_l R_lb R_bg B_g + o_l + noise`` [uT], with S_l a scale and
non-orthogonality map (``diag(1 + s) N``, the rows of N unit axes tilted by
``misalignment_deg`` from the nominal ones) and o_l a hard-iron offset. The
base IMU turns with the board (the hand IMU is held against it), with the
simulator's IMU noise and biases. Nothing here changes :func:`fgtrack.simulation.simulate`.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from fgtrack.rotations import exp_so3, quat_to_rot, rot_to_quat
from fgtrack.simulation.motion import Curve, rotation_chain, sinusoids
from fgtrack.simulation.sensors import ImuErrorOptions, imu_readings
from fgtrack.simulation.setup import LabSetup, panel_layout
from fgtrack.types import Recording, Reference, Setup


@dataclass
class CalibrationTrialOptions:
    """Options of :func:`simulate_calibration_trial`.

    Attributes
    ----------
    duration : float, s
    rate : float, Hz
    seed : int
    n_mag : int
    scale_sigma : float
        1-sigma of each axis's scale error.
    misalignment_deg : float, deg
        Tilt of each sensing axis from nominal (random direction).
    offset_uT : float, uT
        1-sigma of each hard-iron offset component.
    noise_uT : float, uT
    mount_deg : float, deg
        1-sigma of the true mounting rotations q_bl of magnetometers 1..L-1.
    imu : ImuErrorOptions
    lab : LabSetup
    soft_iron, hard_iron, mag_orientation : (L, 3, 3), (L, 3), (L, 4) arrays or None
        The lab's true maps, offsets and q_bl (to calibrate the board of a
        trial simulated with :func:`lab_raw_readings`); None: drawn from the seed.
    """

    duration: float = 60.0
    rate: float = 100.0
    seed: int = 0
    n_mag: int = 4
    scale_sigma: float = 0.05
    misalignment_deg: float = 3.0
    offset_uT: float = 10.0
    noise_uT: float = 0.2
    mount_deg: float = 2.0
    imu: ImuErrorOptions = field(default_factory=ImuErrorOptions)
    lab: LabSetup = field(default_factory=LabSetup)
    soft_iron: np.ndarray | None = None
    hard_iron: np.ndarray | None = None
    mag_orientation: np.ndarray | None = None


def soft_iron_map(rng: np.random.Generator, scale_sigma: float, misalignment_deg: float) -> np.ndarray:
    """A magnetometer's scale and non-orthogonality map ``diag(1 + s) N`` (3, 3); see the module docstring."""
    tilt = np.deg2rad(misalignment_deg)
    N = np.empty((3, 3))
    for i in range(3):
        axis = np.eye(3)[i]
        perp = np.cross(axis, rng.normal(size=3))
        perp /= np.linalg.norm(perp)
        N[i] = np.cos(tilt) * axis + np.sin(tilt) * perp
    return np.diag(1.0 + scale_sigma * rng.normal(size=3)) @ N


def simulate_calibration_trial(options: CalibrationTrialOptions | None = None) -> Recording:
    """A recording (``/mag`` raw in uT) of the board turned through many orientations.

    ``reference.extra`` holds the truth: ``soft_iron`` (L, 3, 3) S_l, ``hard_iron`` (L, 3) o_l;
    ``reference.setup.mag_orientation`` the true q_bl.
    """
    o = options or CalibrationTrialOptions()
    rng = np.random.default_rng(o.seed)
    motion_rng, mag_rng, imu_rng = rng.spawn(3)
    t = np.arange(int(round(o.duration * o.rate))) / o.rate
    # Yaw sweeps whole turns, pitch and roll swing widely: readings cover the sphere.
    yaw = sinusoids(t, [1.5, 0.6], [0.05, 0.13], motion_rng.uniform(0, 2 * np.pi, 2))
    yaw = Curve(yaw.x + 2 * np.pi / 20.0 * t, yaw.d1 + 2 * np.pi / 20.0, yaw.d2)
    pitch = sinusoids(t, [1.1, 0.3], [0.071, 0.19], motion_rng.uniform(0, 2 * np.pi, 2))
    roll = sinusoids(t, [2.2, 0.5], [0.043, 0.17], motion_rng.uniform(0, 2 * np.pi, 2))
    R_gb, w_b, _ = rotation_chain("zyx", [yaw, pitch, roll])
    L = o.n_mag
    mount = np.concatenate([[np.zeros(3)], np.deg2rad(o.mount_deg) * mag_rng.normal(size=(L - 1, 3))])
    R_bl = exp_so3(mount) if o.mag_orientation is None else quat_to_rot(np.asarray(o.mag_orientation, float))
    S = np.array([soft_iron_map(mag_rng, o.scale_sigma, o.misalignment_deg) for _ in range(L)])
    off = o.offset_uT * mag_rng.normal(size=(L, 3))
    S = S if o.soft_iron is None else np.asarray(o.soft_iron, float)
    off = off if o.hard_iron is None else np.asarray(o.hard_iron, float)
    B_b = np.einsum("nji,j->ni", R_gb, o.lab.earth_field_g())
    b_l = np.einsum("lji,nj->nli", R_bl, B_b)
    raw = np.einsum("lij,nlj->nli", S, b_l) + off + o.noise_uT * mag_rng.normal(size=(t.size, L, 3))
    f_b = np.einsum("nji,j->ni", R_gb, [0.0, 0.0, o.lab.gravity])
    e = o.imu.effective()
    sg, sa = e.noise_sigma(o.rate)
    dt = 1.0 / o.rate
    gyr, _ = imu_readings(w_b, sg, e.gyr_bias_sigma, e.gyr_bias_walk, dt, imu_rng)
    acc, _ = imu_readings(f_b, sa, e.acc_bias_sigma, e.acc_bias_walk, dt, imu_rng)
    gyr_t, _ = imu_readings(w_b, sg, e.gyr_bias_sigma, e.gyr_bias_walk, dt, imu_rng)
    acc_t, _ = imu_readings(f_b, sa, e.acc_bias_sigma, e.acc_bias_walk, dt, imu_rng)
    q_bl = rot_to_quat(R_bl)
    setup = Setup(mag_position=panel_layout(L, o.lab.panel_width, o.lab.panel_height), mag_orientation=None,
                  magnet_position=np.array(o.lab.magnet_position), magnet_moment=o.lab.magnet_moment,
                  earth_field_uT=o.lab.earth_field_uT, mag_unit="uT", gravity=o.lab.gravity)
    true = Setup(mag_position=setup.mag_position, mag_orientation=q_bl, magnet_position=setup.magnet_position,
                 magnet_moment=setup.magnet_moment, earth_field_uT=setup.earth_field_uT, mag_unit="uT",
                 gravity=setup.gravity)
    n = t.size
    ref = Reference(time=t, p_tb=np.tile([0.1, 0.0, 0.1], (n, 1)), q_bt=np.tile([1.0, 0, 0, 0], (n, 1)),
                    q_gb=rot_to_quat(R_gb), setup=true, extra={"soft_iron": S, "hard_iron": off})
    return Recording(time=t, base_acc=acc, base_gyr=gyr, target_acc=acc_t, target_gyr=gyr_t, mag=raw,
                     setup=setup, reference=ref, attrs={"simulator": "fgtrack.simulation.calibration_motion",
                                                        "seed": o.seed})


def lab_raw_readings(calibrated_uT: np.ndarray, soft_iron: np.ndarray, hard_iron: np.ndarray) -> np.ndarray:
    """Uncalibrated readings ``S_l y + o_l`` of a trial whose magnetometers read ``y`` (N, L, 3) [uT] when ideal."""
    return np.einsum("lij,nlj->nli", soft_iron, calibrated_uT) + hard_iron


__all__ = ["CalibrationTrialOptions", "lab_raw_readings", "soft_iron_map", "simulate_calibration_trial"]
