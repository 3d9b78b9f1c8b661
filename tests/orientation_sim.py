"""A trunk-only simulated recording for the orientation estimators' tests (gyro, gravity, earth field)."""

from __future__ import annotations

import numpy as np

from fgtrack.rotations import quat_to_rot, rot_to_quat
from fgtrack.types import Recording, Reference, Setup

B_UT = np.array([18.0, 0.0, -42.0])


def _exp(phi):
    th = np.linalg.norm(phi)
    K = np.array([[0, -phi[2], phi[1]], [phi[2], 0, -phi[0]], [-phi[1], phi[0], 0]])
    if th < 1e-12:
        return np.eye(3) + K
    return np.eye(3) + np.sin(th) / th * K + (1 - np.cos(th)) / th**2 * K @ K


def trunk_recording(duration=60.0, rate=100.0, seed=0, noise=True, offset=(0.0, 0.0, 0.0), gyr_bias=(0.0, 0.0, 0.0),
                    timing="preceding", magnet=None, deviation=None):
    """Smooth random rotation with rests at the start; exact or noisy gyro/acc/mag; a hard-iron offset.

    ``timing``: the gyroscope sample is the mean rate over the period ending at it (``"preceding"``)
    or the rate at its instant (``"instant"``, integrated by the trapezoid).
    ``magnet``: ``(t_on, t_off, offset_uT)``, a magnet attached to the board over that time (an extra
    offset in the sensor frame). ``deviation``: ``(t_mid, width_s, vector_uT)``, the local field departing
    from the earth field in frame g as a Gaussian bump in time (a region of non-uniform field passed).
    """
    rng = np.random.default_rng(seed)
    n = int(duration * rate)
    t = np.arange(n) / rate
    freqs = rng.uniform(0.1, 0.4, (3, 3))
    amps = rng.uniform(0.3, 1.0, (3, 3))
    phases = rng.uniform(0, 2 * np.pi, (3, 3))
    ramp = np.clip((t - 3.0) / 2.0, 0.0, 1.0)
    w = np.zeros((n, 3))
    for i in range(3):
        w[:, i] = ramp * np.sum(amps[i][:, None] * np.sin(2 * np.pi * freqs[i][:, None] * t + phases[i][:, None]), axis=0)
    R = np.zeros((n, 3, 3))
    R[0] = _exp(np.array([0.1, -0.2, 0.7]))
    dt = 1.0 / rate
    for k in range(n - 1):
        step = w[k + 1] if timing == "preceding" else 0.5 * (w[k] + w[k + 1])
        R[k + 1] = R[k] @ _exp(step * dt)
    g = 9.81
    acc = np.einsum("nji,j->ni", R, [0.0, 0.0, g])
    field = np.tile(B_UT, (n, 1))
    if deviation is not None:
        t_mid, width, vector = deviation
        field += np.exp(-0.5 * ((t - t_mid) / width) ** 2)[:, None] * np.asarray(vector, float)
    mag = np.einsum("nji,nj->ni", R, field) + np.asarray(offset)
    if magnet is not None:
        t_on, t_off, extra = magnet
        mag[(t >= t_on) & (t < t_off)] += np.asarray(extra, float)
    gyr = w + np.asarray(gyr_bias)
    if noise:
        gyr = gyr + rng.normal(0, np.deg2rad(0.01) * np.sqrt(rate), gyr.shape)
        acc = acc + rng.normal(0, 200e-6 * g * np.sqrt(rate), acc.shape)
        mag = mag + rng.normal(0, 0.3, mag.shape)
    setup = Setup(mag_position=np.zeros((1, 3)), magnet_position=None, magnet_moment=None,
                  earth_field_uT=float(np.linalg.norm(B_UT)), mag_unit="uT")
    ref = Reference(time=t, p_tb=None, q_bt=None, q_gb=rot_to_quat(R))
    return Recording(time=t, base_acc=acc, base_gyr=gyr, target_acc=None, target_gyr=None, mag=mag[:, None, :],
                     setup=setup, reference=ref)


def rms_errors(q_est, q_ref):
    """Total, heading and inclination RMS [deg] of q_err = q_est q_ref^-1 (frame g)."""
    from fgtrack.rotations import quat_mul

    e = quat_mul(q_est, q_ref * np.array([1, -1, -1, -1]))
    tot = 2 * np.arccos(np.clip(np.abs(e[:, 0]), 0, 1))
    head = 2 * np.arctan(np.abs(e[:, 3] / e[:, 0]))
    inc = 2 * np.arccos(np.clip(np.sqrt(e[:, 0] ** 2 + e[:, 3] ** 2), 0, 1))
    r = lambda x: float(np.degrees(np.sqrt(np.mean(x**2))))  # noqa: E731
    return r(tot), r(head), r(inc)
