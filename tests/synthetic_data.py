"""Small synthetic recordings and estimates with known errors, for the evaluation tests.

Independent of the simulator: smooth closed-form trajectories, an exactly
consistent hand gyroscope, a dipole-free magnetometer (earth field only, plus a
bump of known size where the tests want SNR above the threshold).
"""

from __future__ import annotations

import numpy as np

from fgtrack.rotations import quat_conj, quat_mul, quat_to_rotvec, rotvec_to_quat
from fgtrack.types import Estimate, Recording, Reference, Setup


def _q_gb(t):
    t = np.asarray(t, dtype=float)
    return rotvec_to_quat(np.stack([0.15 * np.sin(0.7 * t), 0.1 * np.sin(1.1 * t + 0.3), 0.5 * np.sin(0.4 * t)], -1))


def _q_bt(t):
    t = np.asarray(t, dtype=float)
    return rotvec_to_quat(np.stack([0.6 * np.sin(1.3 * t), 0.4 * np.cos(0.9 * t), 0.3 + 0.5 * np.sin(1.7 * t + 1.0)], -1))


def _p_tb(t):
    t = np.asarray(t, dtype=float)
    return np.stack([0.3 + 0.1 * np.sin(0.8 * t), 0.05 * np.cos(1.2 * t), 0.2 + 0.08 * np.sin(0.5 * t + 0.4)], -1)


def hand_gyro(t):
    """Angular velocity of the hand in frame t, from central differences of q_gt(t)."""
    h = 1e-5
    q_gt = lambda s: quat_mul(_q_gb(s), _q_bt(s))
    dq = quat_mul(quat_conj(q_gt(t - h)), q_gt(t + h))
    return quat_to_rotvec(dq) / (2 * h)


def make_recording(duration=30.0, rate=60.0, ref_rate=None, n_mag=2, snr_on=None, unit="normalized",
                   t0=0.0) -> Recording:
    """A recording with a reference at ``ref_rate`` (default: the recording's times).

    ``snr_on(t) -> bool`` marks samples where magnetometer 0 reads 1.2 (SNR 1.58 dB);
    elsewhere every magnetometer reads the earth field, norm 1 (0 dB).
    """
    t = t0 + np.arange(int(round(duration * rate))) / rate
    n = t.size
    mag = np.zeros((n, n_mag, 3))
    mag[..., 0] = 1.0
    if snr_on is not None:
        mag[snr_on(t), 0, 0] = 1.2
    earth = 50.0
    if unit == "uT":
        mag = mag * earth
    setup = Setup(mag_position=np.zeros((n_mag, 3)), magnet_position=np.zeros(3), magnet_moment=[0, 0, 0.3],
                  earth_field_uT=earth, mag_unit=unit)
    tr = t if ref_rate is None else t0 + np.arange(int(round(duration * ref_rate))) / ref_rate
    ref = Reference(time=tr, p_tb=_p_tb(tr), q_bt=_q_bt(tr), q_gb=_q_gb(tr))
    zeros = np.zeros((n, 3))
    return Recording(time=t, base_acc=zeros + [0, 0, 9.81], base_gyr=zeros, target_acc=zeros + [0, 0, 9.81],
                     target_gyr=hand_gyro(t), mag=mag, setup=setup, reference=ref)


def truth_estimate(rec: Recording, method="ekf") -> Estimate:
    """The exact trajectory at the recording's times."""
    t = rec.time
    return Estimate(time=t.copy(), p_tb=_p_tb(t), v_tb=np.zeros((t.size, 3)), q_bt=_q_bt(t), q_gb=_q_gb(t),
                    method=method, earth_field=np.array([1.0, 0.0, 0.0]))
