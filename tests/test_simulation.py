"""The trial simulator (fgtrack.simulation) and ``fgtrack simulate``.

Measured numbers quoted in comments come from the defaults at the time of
writing (seeds as stated) so that a change of the simulator that moves them
is noticed.
"""

from __future__ import annotations

import dataclasses

import h5py
import numpy as np
import pytest

from fgtrack.cli import main
from fgtrack.errors import InputError
from fgtrack.models.kinematics import integrate
from fgtrack.models.magnetic import MagneticParams, magnetometer_model, snr_db
from fgtrack.rotations import quat_angle, quat_to_rot, rotation_angle
from fgtrack.simulation import (
    ImuErrorOptions, MagnetometerErrorOptions, PacketLossOptions, SetupErrorOptions, SimulationOptions, simulate,
)
from fgtrack.simulation.motion import MotionOptions, min_jerk_path, simulate_motion
from fgtrack.simulation.sensors import cylinder_field_uT, dipole_field_uT, loss_mask
from fgtrack.simulation.setup import LabSetup, panel_layout

RATE = 60.0


def sim(condition=1, seed=0, duration=10.0, **kw) -> "Recording":  # noqa: F821
    return simulate(SimulationOptions(condition=condition, seed=seed, duration=duration, **kw))


def rotations(rec):
    ref = rec.reference
    return quat_to_rot(ref.q_bt), quat_to_rot(ref.q_gb)


# --------------------------------------------------------------------------- ideal data = models


@pytest.mark.parametrize("condition", [1, 2, 3])
@pytest.mark.parametrize("unit", ["normalized", "uT"])
def test_ideal_readings_equal_the_dipole_model(condition, unit):
    rec = sim(condition, seed=3, mag_unit=unit, ideal=True)
    ref = rec.reference
    R_bt, R_gb = rotations(rec)
    params = MagneticParams.from_setup(ref.setup)
    y = magnetometer_model(ref.p_tb, R_bt, R_gb, ref.extra["earth_field"], params)
    assert np.all(np.isfinite(rec.mag))
    rel = np.abs(rec.mag - y).max() / np.abs(y).max()
    assert rel < 1e-9
    # Ideal: the file's setup is the truth and nothing else is degraded.
    for name in ("mag_position", "mag_orientation", "magnet_position", "magnet_moment"):
        np.testing.assert_array_equal(getattr(rec.setup, name), getattr(ref.setup, name))
    assert rec.setup.mag_range is None
    for key in ("base_gyr_bias", "target_gyr_bias", "base_acc_bias", "target_acc_bias"):
        assert not np.any(ref.extra[key])


def test_ideal_earth_field_is_the_configured_homogeneous_field():
    rec = sim(2, ideal=True)
    B = rec.reference.extra["earth_field"]
    inc = np.deg2rad(67.0)
    np.testing.assert_allclose(B, np.tile([np.cos(inc), 0.0, -np.sin(inc)], (rec.n, 1)), atol=1e-15)
    assert rec.setup.earth_field_uT == 49.0


def test_accelerometers_read_plus_g_up_at_rest():
    rec = sim(1, ideal=True)
    _, R_gb = rotations(rec)
    R_gt = R_gb @ quat_to_rot(rec.reference.q_bt)
    up = np.array([0.0, 0.0, 9.81])
    # The subject sits still for the first second; only postural sway (< 0.1 m/s^2) moves the trunk.
    np.testing.assert_allclose(rec.base_acc[0], R_gb[0].T @ up, atol=0.1)
    np.testing.assert_allclose(rec.target_acc[0], R_gt[0].T @ up, atol=0.1)


# --------------------------------------------------------------------------- strapdown consistency


def _strapdown_errors(rec, start_s, length_s, full=True):
    """Max position [m] and orientation [deg] error of dead reckoning from the true state."""
    ref = rec.reference
    R_bt, R_gb = rotations(rec)
    i0 = int(round(start_s / rec.dt))
    i1 = i0 + int(round(length_s / rec.dt)) + 1
    s = slice(i0, i1)
    p, _, Rbt, Rgb = integrate(ref.p_tb[i0], ref.extra["v_tb"][i0], R_bt[i0], R_gb[i0],
                               rec.base_acc[s], rec.base_gyr[s], rec.target_acc[s], rec.target_gyr[s],
                               rec.time[s], full=full)
    e_p = np.linalg.norm(p - ref.p_tb[s], axis=1).max()
    e_R = max(rotation_angle(Rbt, R_bt[s]).max(), rotation_angle(Rgb, R_gb[s]).max())
    return e_p, np.rad2deg(e_R)


# Measured worst position error over 2 s windows starting every second (seed 0, as below):
# condition 1 6.7 mm, condition 2 1.2 mm, condition 3 0.9 mm (seeds 0-2: up to 9.5, 1.0, 1.4 mm).
# The residual is the integrator's own 60 Hz discretisation (inputs linearly interpolated
# between instantaneous samples): the 1.7 rad/s hand rotations of the reaches leave a 0.02 deg
# orientation error that tilts gravity into ~4 mm/s^2. It falls 8x from 60 to 240 Hz (test
# below), so the simulated IMU data are consistent with the truth.
STRAPDOWN_2S_TOL = {1: 0.015, 2: 0.002, 3: 0.002}


@pytest.mark.parametrize("condition", [1, 2, 3])
def test_strapdown_of_ideal_imu_data_reproduces_the_truth(condition):
    rec = sim(condition, seed=0, duration=12.0, ideal=True)
    worst = max(_strapdown_errors(rec, t0, 2.0)[0] for t0 in np.arange(0.0, 10.0, 1.0))
    assert worst < STRAPDOWN_2S_TOL[condition]
    # Orientations (R_bt and R_gb) over 10 s: measured 0.013 / 0.005 / 0.008 deg (seed 0).
    assert _strapdown_errors(rec, 0.0, 10.0)[1] < 0.05


def test_strapdown_error_converges_with_the_sample_rate():
    errs = []
    for rate in (60.0, 240.0):
        rec = sim(1, seed=0, duration=6.0, rate=rate, ideal=True)
        errs.append(max(_strapdown_errors(rec, t0, 2.0)[0] for t0 in np.arange(0.0, 4.0, 0.5)))
    # Measured: 3.3 mm at 60 Hz, 0.41 mm at 240 Hz (second order would be 16x).
    assert errs[1] < errs[0] / 5


def test_paper_strapdown_without_rotating_frame_terms_fails_for_a_turning_trunk():
    rec = sim(2, seed=0, duration=6.0, ideal=True)
    full = max(_strapdown_errors(rec, t0, 2.0, full=True)[0] for t0 in (1.0, 2.0, 3.0))
    paper = max(_strapdown_errors(rec, t0, 2.0, full=False)[0] for t0 in (1.0, 2.0, 3.0))
    # Measured: <= 0.5 mm vs 0.14-0.74 m: centripetal and Coriolis terms of a 1.5 rad/s turn.
    assert full < 0.002
    assert paper > 0.1


# --------------------------------------------------------------------------- determinism


def test_same_seed_gives_identical_arrays_and_files(tmp_path):
    from fgtrack.recording import write_recording

    a, b = sim(3, seed=7), sim(3, seed=7)
    for name in ("time", "base_acc", "base_gyr", "target_acc", "target_gyr", "mag"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name))
    for key, value in a.reference.extra.items():
        np.testing.assert_array_equal(value, b.reference.extra[key])
    write_recording(tmp_path / "a.h5", a)
    write_recording(tmp_path / "b.h5", b)
    with h5py.File(tmp_path / "a.h5") as fa, h5py.File(tmp_path / "b.h5") as fb:
        names = []
        fa.visititems(lambda n, o: names.append(n) if isinstance(o, h5py.Dataset) else None)
        assert "reference/setup/magnet_moment" in names and "setup/sigma/mag_gain" in names
        for name in names:
            np.testing.assert_array_equal(fa[name][()], fb[name][()])
        assert dict(fa.attrs) == dict(fb.attrs)


def test_different_seeds_differ():
    a, b = sim(1, seed=0), sim(1, seed=1)
    assert not np.allclose(a.base_gyr, b.base_gyr, equal_nan=True)
    assert not np.allclose(a.reference.p_tb, b.reference.p_tb)
    # The trunk starts at a random heading.
    assert quat_angle(a.reference.q_gb[0], b.reference.q_gb[0]) > np.deg2rad(1.0)


def test_error_effects_do_not_change_the_motion():
    real, ideal = sim(3, seed=5), sim(3, seed=5, ideal=True)
    np.testing.assert_array_equal(real.reference.p_tb, ideal.reference.p_tb)
    np.testing.assert_array_equal(real.reference.setup.mag_orientation, ideal.reference.setup.mag_orientation)


# --------------------------------------------------------------------------- SNR statistics


def _snr_below(rec, threshold=0.5):
    """Share of samples below the threshold: best magnetometer, and mean over magnetometers."""
    snr = snr_db(rec.mag)
    best = np.nanmax(snr, axis=1)
    per_mag = np.nanmean(np.where(np.isnan(snr), np.nan, snr < threshold), axis=0)
    return float(np.mean(best < threshold)), float(np.mean(per_mag))


# Paper (section III): below 0.5 dB 50.1 +- 10.0 %, 0.1 +- 0.0 %, 8.6 +- 8.7 % of the time.
# Measured over seeds 0-4, 70 s (best magnetometer / mean over the four):
# condition 1: 53 +- 3 % / 66 %, condition 2: 0.0 % / 38 %, condition 3: 7 +- 3 % / 52 %.
SNR_BOUNDS = {1: (0.35, 0.65), 2: (0.0, 0.02), 3: (0.02, 0.2)}


@pytest.mark.parametrize("condition", [1, 2, 3])
def test_snr_statistics_resemble_the_paper(condition):
    below = np.array([_snr_below(sim(condition, seed=s, duration=70.0)) for s in range(5)])
    best, mean = below.mean(axis=0)
    lo, hi = SNR_BOUNDS[condition]
    assert lo <= best <= hi, (best, mean)
    # A single magnetometer is below the threshold more often than the best of four.
    assert mean >= best


# --------------------------------------------------------------------------- error models


def test_imu_noise_and_biases_are_as_configured():
    opts = ImuErrorOptions()
    real = sim(1, seed=2, duration=60.0, packet_loss=PacketLossOptions.off())
    ideal = sim(1, seed=2, duration=60.0, ideal=True)
    sg, sa = opts.noise_sigma(RATE)
    ex = real.reference.extra
    for unit in ("base", "target"):
        gyr_err = getattr(real, f"{unit}_gyr") - getattr(ideal, f"{unit}_gyr")
        acc_err = getattr(real, f"{unit}_acc") - getattr(ideal, f"{unit}_acc")
        np.testing.assert_allclose(np.std(gyr_err - ex[f"{unit}_gyr_bias"], axis=0), sg, rtol=0.05)
        np.testing.assert_allclose(np.std(acc_err - ex[f"{unit}_acc_bias"], axis=0), sa, rtol=0.05)
        # The bias moves by a random walk, not much over a minute.
        drift = np.abs(ex[f"{unit}_gyr_bias"][-1] - ex[f"{unit}_gyr_bias"][0])
        assert np.all(drift < 6 * opts.gyr_bias_walk * np.sqrt(60.0))
    assert sg == pytest.approx(1.35e-3, rel=0.01)
    assert sa == pytest.approx(0.0152, rel=0.01)


def test_imu_scale_errors_multiply_the_truth_and_leave_other_draws_alone():
    base = dict(condition=3, seed=5, duration=10.0, ideal=True)
    cross = float(np.deg2rad(0.15))
    ideal = sim(**base)
    only_scale = sim(**base, imu=dataclasses.replace(ImuErrorOptions.off(), enabled=True, scale_sigma=0.003,
                                                     cross_axis_sigma=cross))
    noisy = sim(**base, imu=ImuErrorOptions())
    noisy_scaled = sim(**base, imu=ImuErrorOptions(scale_sigma=0.003, cross_axis_sigma=cross))
    np.testing.assert_array_equal(noisy_scaled.mag, noisy.mag)
    for unit in ("base", "target"):
        for kind in ("gyr", "acc"):
            truth, read = getattr(ideal, f"{unit}_{kind}"), getattr(only_scale, f"{unit}_{kind}")
            S = np.linalg.lstsq(truth, read, rcond=None)[0].T            # read = S truth
            np.testing.assert_allclose(S @ truth.T, read.T, atol=1e-9)
            off = S - np.eye(3)
            assert 0.0 < np.max(np.abs(np.diag(off))) < 5 * 0.003
            assert 0.0 < np.max(np.abs(off - np.diag(np.diag(off)))) < 5 * cross
            # Bias and noise are drawn as without scale errors.
            np.testing.assert_allclose(getattr(noisy_scaled, f"{unit}_{kind}") - read,
                                       getattr(noisy, f"{unit}_{kind}") - truth, atol=1e-12)


def test_each_effect_can_be_turned_off_alone():
    base = dict(condition=2, seed=4, duration=5.0)
    ideal = sim(**base, ideal=True)
    only_mag_noise = sim(**base, imu=ImuErrorOptions.off(), packet_loss=PacketLossOptions.off(),
                         setup_errors=SetupErrorOptions.off(),
                         magnetometer=dataclasses.replace(MagnetometerErrorOptions.off(), enabled=True, noise_uT=0.2))
    np.testing.assert_array_equal(only_mag_noise.base_gyr, ideal.base_gyr)
    np.testing.assert_array_equal(only_mag_noise.target_acc, ideal.target_acc)
    noise = (only_mag_noise.mag - ideal.mag).reshape(-1)
    assert np.std(noise) == pytest.approx(0.2 / 49.0, rel=0.05)
    # ``enabled=False`` overrides the individual fields.
    muted = dataclasses.replace(MagnetometerErrorOptions.off(), noise_uT=0.2)
    np.testing.assert_array_equal(sim(**base, ideal=False, imu=ImuErrorOptions.off(), magnetometer=muted,
                                      packet_loss=PacketLossOptions.off(), setup_errors=SetupErrorOptions.off()).mag,
                                  ideal.mag)


def test_saturation_clips_at_mag_range():
    # A 50 uT range (above the earth field's 45 uT vertical component) clips only when the magnet is near.
    mag = dataclasses.replace(MagnetometerErrorOptions(), range_uT=50.0)
    rec = sim(1, seed=0, duration=20.0, magnetometer=mag, packet_loss=PacketLossOptions.off())
    free = sim(1, seed=0, duration=20.0, magnetometer=dataclasses.replace(mag, range_uT=None),
               packet_loss=PacketLossOptions.off())
    limit = rec.setup.mag_range
    assert limit == pytest.approx(50.0 / 49.0)
    assert rec.reference.setup.mag_range == limit and free.setup.mag_range is None
    assert np.abs(rec.mag).max() == limit
    over = np.abs(free.mag) >= limit
    assert 0 < over.mean() < 0.1
    np.testing.assert_array_equal(rec.mag[~over], free.mag[~over])
    np.testing.assert_array_equal(rec.mag[over], np.sign(free.mag[over]) * limit)
    # Default HMC5883L range, in both units.
    assert sim(1, duration=1.0).setup.mag_range == pytest.approx(130.0 / 49.0)
    assert sim(1, duration=1.0, mag_unit="uT").setup.mag_range == 130.0


def test_packet_loss_rate_bursts_and_units():
    opts = PacketLossOptions(rate=0.02)
    lost = loss_mask(300_000, opts, np.random.default_rng(1))
    assert lost.mean() == pytest.approx(0.02, rel=0.05)
    padded = np.concatenate([[0], lost.astype(int), [0]])
    edges = np.flatnonzero(np.diff(padded))
    runs = edges[1::2] - edges[0::2]
    assert runs.min() >= 1 and np.percentile(runs, 99) <= 10   # bursts of 1-5 that may touch
    rec = sim(3, seed=1, duration=70.0)
    base = np.isnan(rec.base_gyr[:, 0])
    np.testing.assert_array_equal(base, np.isnan(rec.base_acc).all(axis=1))
    np.testing.assert_array_equal(base, np.isnan(rec.mag[:, 0]).all(axis=1))   # magnetometer 0 shares the base unit
    assert not np.array_equal(base, np.isnan(rec.mag[:, 1, 0]))              # others are their own units
    assert not np.array_equal(base, np.isnan(rec.target_gyr[:, 0]))
    shares = [base.mean(), np.isnan(rec.target_gyr[:, 0]).mean()] + list(np.isnan(rec.mag[..., 0]).mean(axis=0))
    assert 0.002 < np.mean(shares) < 0.02
    assert not np.isnan(rec.mag[0]).any()


def test_setup_errors_present_when_realistic_absent_when_ideal():
    real, ideal = sim(1, seed=0, duration=1.0), sim(1, seed=0, duration=1.0, ideal=True)
    f, t = real.setup, real.reference.setup
    e = SetupErrorOptions()
    rel_moment = np.linalg.norm(f.magnet_moment - t.magnet_moment) / np.linalg.norm(t.magnet_moment)
    assert 0 < rel_moment < 5 * e.magnet_moment
    assert 0 < np.abs(f.magnet_position - t.magnet_position).max() < 5 * e.magnet_position
    d_pos = np.abs(f.mag_position - t.mag_position)
    assert np.all(d_pos[0] == 0) and 0 < d_pos[1:].max() < 5 * e.mag_position
    d_rot = quat_angle(f.mag_orientation, t.mag_orientation)
    assert d_rot[0] == 0 and 0 < d_rot[1:].max() < 5 * np.sqrt(3) * e.mag_orientation
    assert f.sigma == {"magnet_moment": 0.03, "magnet_position": 0.0015, "mag_position": 0.001,
                       "mag_orientation": pytest.approx(np.deg2rad(0.5)), "mag_gain": pytest.approx(np.deg2rad(0.4))}
    A = real.reference.extra["mag_calibration"]
    assert 0 < np.abs(A - np.eye(3)).max() < 0.05
    fi, ti = ideal.setup, ideal.reference.setup
    for name in ("mag_position", "mag_orientation", "magnet_position", "magnet_moment"):
        np.testing.assert_array_equal(getattr(fi, name), getattr(ti, name))
    assert all(v == 0 for v in fi.sigma.values())
    np.testing.assert_array_equal(ideal.reference.extra["mag_calibration"], np.tile(np.eye(3), (4, 1, 1)))


def test_earth_field_gradient_drifts_slowly_with_the_trunk():
    rec = sim(2, seed=0, duration=20.0)
    B = rec.reference.extra["earth_field"] * 49.0                      # uT
    spread = np.ptp(B, axis=0).max()
    # The base moves about 0.3 m; a 0.3 uT/m gradient changes B by under 0.1 uT.
    assert 1e-3 < spread < 0.15
    assert np.linalg.norm(B[0]) == pytest.approx(49.0)


# --------------------------------------------------------------------------- magnet physics


def test_cylinder_field_matches_the_analytic_axis_field_in_si_units():
    D, h, J = 0.014, 0.005, 1.32
    z = np.array([0.01, 0.03, 0.1])
    R = D / 2
    Bz = 0.5 * J * ((z + h / 2) / np.hypot(z + h / 2, R) - (z - h / 2) / np.hypot(z - h / 2, R))
    B = cylinder_field_uT(np.column_stack([0 * z, 0 * z, z]), D, h, J)
    np.testing.assert_allclose(B[:, 2], 1e6 * Bz, rtol=1e-9)
    np.testing.assert_allclose(B[:, :2], 0.0, atol=1e-9)


def test_cylinder_field_converges_to_the_dipole_far_away():
    lab = LabSetup()
    rng = np.random.default_rng(0)
    u = rng.normal(size=(50, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    errs = []
    for r in (0.05, 0.1, 0.2, 0.4, 0.8):
        cyl = cylinder_field_uT(r * u, lab.magnet_diameter, lab.magnet_height, lab.magnet_polarization)
        dip = dipole_field_uT(r * u, lab.magnet_moment)
        errs.append(np.max(np.linalg.norm(cyl - dip, axis=1) / np.linalg.norm(dip, axis=1)))
    errs = np.array(errs)
    # The next multipole falls off as (size / r)^2 relative to the dipole.
    assert np.all(np.diff(errs) < 0)
    assert errs[2] < 2e-3 and errs[-1] < 1e-4
    assert np.allclose(errs[1:] / errs[:-1], 0.25, atol=0.05)


def test_cylinder_and_dipole_readings_agree_at_working_distances():
    dip = dataclasses.replace(MagnetometerErrorOptions.off(), enabled=True, field_model="dipole")
    cyl = dataclasses.replace(dip, field_model="cylinder")
    a = sim(2, seed=0, duration=3.0, ideal=False, magnetometer=dip, imu=ImuErrorOptions.off(),
            packet_loss=PacketLossOptions.off())
    b = sim(2, seed=0, duration=3.0, ideal=False, magnetometer=cyl, imu=ImuErrorOptions.off(),
            packet_loss=PacketLossOptions.off())
    magnet = a.mag - a.reference.extra["earth_field"][:, None, :] @ quat_to_rot(a.reference.q_gb)
    diff = np.abs(b.mag - a.mag).max()
    # Hand 0.25 m from the panel: the disc's higher multipoles are a few 1e-4 of its field.
    assert 0 < diff < 1e-3 * np.abs(magnet).max()


# --------------------------------------------------------------------------- motion realism


def test_motion_is_physically_plausible():
    opts = MotionOptions()
    t = np.arange(0.0, 70.0, 1.0 / RATE)
    m1 = simulate_motion(1, t, opts, np.random.default_rng(0))
    speed = np.linalg.norm(m1.v_tb, axis=1)
    assert 1.0 < speed.max() < 1.8                          # reaching peak speeds
    dist = np.linalg.norm(m1.p_tb, axis=1)
    assert dist.max() > 0.6 and dist.min() < 0.25           # far reaches, back near the chest
    sway = np.rad2deg(rotation_angle(m1.R_gb[:1], m1.R_gb))
    assert sway.max() < 3.0                                 # pseudo-static trunk
    assert np.ptp(m1.p_b, axis=0).max() < 0.02

    m2 = simulate_motion(2, t, opts, np.random.default_rng(0))
    rate = np.abs(m2.w_b[:, 0])                             # about x_b, the long (vertical) axis
    assert 1.2 < rate.max() < 2.0
    yaw = np.rad2deg(rotation_angle(m2.R_gb[:1], m2.R_gb))
    assert 28 < yaw.max() < 50                              # turns to +-A from the start, A in 30-45 deg
    assert np.ptp(m2.p_tb, axis=0).max() < 0.005            # hand still relative to the trunk
    assert 0.05 < np.ptp(m2.p_b, axis=0).max() < 0.3        # the sternum swings around the spine

    m3 = simulate_motion(3, t, opts, np.random.default_rng(0))
    turn = np.rad2deg(rotation_angle(m3.R_gb[:1], m3.R_gb))
    assert 15 < turn.max() < 60


@pytest.mark.parametrize("condition", [1, 2, 3])
def test_magnet_never_passes_through_the_panel(condition):
    for seed in range(3):
        rec = sim(condition, seed=seed, duration=70.0, ideal=True)
        ref, s = rec.reference, rec.reference.setup
        magnet = ref.p_tb + quat_to_rot(ref.q_bt) @ s.magnet_position
        d = np.linalg.norm(magnet[:, None] - s.mag_position[None], axis=-1)
        assert d.min() > 0.04
        assert magnet[:, 2].min() > 0.05                   # in front of the chest


def test_min_jerk_segments_have_consistent_analytic_derivatives():
    t = np.linspace(0, 3, 30001)
    c = min_jerk_path(t, [0.0, 1.0, 1.5, 3.0], [[0, 0], [1, -1], [1, -1], [0.2, 0.5]])
    dt = t[1] - t[0]
    np.testing.assert_allclose(np.gradient(c.x, dt, axis=0)[1:-1], c.d1[1:-1], atol=1e-6)
    # The jerk jumps at the knots, where central differences of d1 are off by ~jerk * dt.
    np.testing.assert_allclose(np.gradient(c.d1, dt, axis=0)[1:-1], c.d2[1:-1], atol=5e-3)
    assert np.abs(c.d1).max() == pytest.approx(1.875 * 1.0 / 1.0, rel=1e-6)


# --------------------------------------------------------------------------- layout, options, CLI


@pytest.mark.parametrize("L", [1, 2, 4, 7, 12])
def test_panel_layout_for_any_number_of_magnetometers(L):
    p = panel_layout(L, 0.20, 0.15)
    assert p.shape == (L, 3)
    np.testing.assert_array_equal(p[0], 0.0)
    assert p[:, 0].min() >= -0.15 and p[:, 1].min() >= -0.20 and np.all(p <= 0.0)
    assert len({tuple(r) for r in p}) == L
    rec = sim(1, n_mag=L, duration=1.0)
    assert rec.mag.shape == (60, L, 3) and rec.reference.setup.n_mag == L


@pytest.mark.parametrize("bad", [dict(condition=4), dict(n_mag=0), dict(duration=-1.0), dict(mag_unit="G"),
                                 dict(seed=-1)])
def test_bad_options_raise_input_error(bad):
    with pytest.raises(InputError):
        simulate(SimulationOptions(**{"duration": 1.0, **bad}))


def test_cli_writes_a_valid_recording(tmp_path, capsys):
    from fgtrack.recording import read_recording

    out = tmp_path / "trial.h5"
    code = main(["simulate", "--condition", "2", "--seed", "3", "--duration", "5", "--magnetometers", "3",
                 "--unit", "uT", "-o", str(out)])
    assert code == 0
    line = capsys.readouterr().out.strip()
    assert "\n" not in line and str(out) in line and "condition 2" in line
    rec = read_recording(out)
    assert rec.mag.shape == (300, 3, 3) and rec.setup.mag_unit == "uT"
    assert rec.attrs["condition"] == 2 and rec.attrs["seed"] == 3 and rec.attrs["simulator"] == "fgtrack.simulation"
    assert rec.attrs["ideal"] is False or rec.attrs["ideal"] == 0
    assert set(rec.reference.extra) >= {"v_tb", "base_gyr_bias", "target_gyr_bias", "base_acc_bias",
                                        "target_acc_bias", "earth_field"}
    np.testing.assert_array_equal(rec.mag, simulate(SimulationOptions(
        condition=2, seed=3, duration=5, n_mag=3, mag_unit="uT")).mag)


@pytest.mark.parametrize("args", [["--condition", "4"], ["--condition", "1", "--magnetometers", "0"],
                                  ["--condition", "1", "--duration", "-2"]])
def test_cli_rejects_bad_options_with_one_line(tmp_path, capsys, args):
    out = tmp_path / "x.h5"
    code = main(["simulate", *args, "--seed", "0", "-o", str(out)])
    err = capsys.readouterr().err
    assert code == 2
    assert err.count("\n") == 1 and err.startswith("fgtrack simulate: error:")
    assert not out.exists()
