"""Trunk-only orientation estimators: model kernel and factor Jacobians, preintegration, accuracy, bad input."""

from __future__ import annotations

import dataclasses

import gtsam
import numpy as np
import pytest

from factors import orientation as fo
from fgtrack import InputError
from fgtrack.models.segment import earth_field_reading, velocity_increment
from fgtrack.orientation import OrientationOptions, mems_noise, run_orientation_ekf, run_orientation_smoother
from fgtrack.orientation.preintegration import PRECEDING, _exp, integrate_window
from orientation_sim import rms_errors, trunk_recording

RNG = np.random.default_rng(3)


def _rand_rot(rng):
    R, _ = _exp(rng.normal(size=3))
    return R


def _log(R):
    c = np.clip((np.trace(R) - 1) / 2, -1, 1)
    th = np.arccos(c)
    w = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    return 0.5 * w if th < 1e-9 else th / (2 * np.sin(th)) * w


def test_earth_field_reading_jacobians_match_numerical_differences_on_the_manifold():
    R, R_bl = _rand_rot(RNG), _rand_rot(RNG)
    B = np.array([17.0, 0.0, -40.0])
    D = np.eye(3) + 0.05 * RNG.normal(size=(3, 3))
    o = RNG.normal(size=3) * 10
    h, H_th, H_B, H_D = earth_field_reading(R, B, D, o, R_bl)
    np.testing.assert_allclose(h, D @ R_bl.T @ R.T @ B + o, atol=1e-12)
    eps = 1e-6
    num_th = np.column_stack([(earth_field_reading(R @ _exp(eps * e)[0], B, D, o, R_bl)[0]
                               - earth_field_reading(R @ _exp(-eps * e)[0], B, D, o, R_bl)[0]) / (2 * eps)
                              for e in np.eye(3)])
    num_B = np.column_stack([(earth_field_reading(R, B + eps * e, D, o, R_bl)[0]
                              - earth_field_reading(R, B - eps * e, D, o, R_bl)[0]) / (2 * eps) for e in np.eye(3)])
    num_D = np.column_stack([(earth_field_reading(R, B, D + eps * e.reshape(3, 3), o, R_bl)[0]
                              - earth_field_reading(R, B, D - eps * e.reshape(3, 3), o, R_bl)[0]) / (2 * eps)
                             for e in np.eye(9)])
    np.testing.assert_allclose(H_th, num_th, atol=1e-6)
    np.testing.assert_allclose(H_B, num_B, atol=1e-8)
    np.testing.assert_allclose(H_D, num_D, atol=1e-6)


def test_velocity_increment_jacobians_match_numerical_differences_on_the_manifold():
    R = _rand_rot(RNG)
    f, b = RNG.normal(size=3) * 5, RNG.normal(size=3) * 0.1
    dv, H_th, H_b = velocity_increment(R, f, b, 9.81, 0.05)
    np.testing.assert_allclose(dv, (R @ (f - b) - [0, 0, 9.81]) * 0.05, atol=1e-12)
    eps = 1e-6
    num_th = np.column_stack([(velocity_increment(R @ _exp(eps * e)[0], f, b, 9.81, 0.05)[0]
                               - velocity_increment(R @ _exp(-eps * e)[0], f, b, 9.81, 0.05)[0]) / (2 * eps)
                              for e in np.eye(3)])
    num_b = np.column_stack([(velocity_increment(R, f, b + eps * e, 9.81, 0.05)[0]
                              - velocity_increment(R, f, b - eps * e, 9.81, 0.05)[0]) / (2 * eps) for e in np.eye(3)])
    np.testing.assert_allclose(H_th, num_th, atol=1e-8)
    np.testing.assert_allclose(H_b, num_b, atol=1e-8)


def test_preintegration_bias_jacobian_matches_numerical_differences():
    n = 30
    gyr = RNG.normal(size=(n, 3))
    acc = np.zeros((n, 3))
    dt = np.full(n, 0.01)
    b = np.array([0.01, -0.02, 0.03])
    dens = np.full(n, 1e-6)
    dR, J_b, C, *_ = integrate_window(gyr, acc, dt, b, 0, n - 1, dens, np.zeros(3), PRECEDING)
    eps = 1e-6
    num = np.column_stack([_log(dR.T @ integrate_window(gyr, acc, dt, b + eps * e, 0, n - 1, dens, np.zeros(3),
                                                            PRECEDING)[0])
                           / eps for e in np.eye(3)])
    np.testing.assert_allclose(J_b, num, atol=1e-6)
    assert np.all(np.linalg.eigvalsh(C) > 0)


def _numerical_factor_jacobians(factor, values, eps=1e-6):
    out = []
    for key in factor.keys():
        dim = values.zeroVectors().at(key).size
        cols = []
        for i in range(dim):
            d = np.zeros(dim)
            d[i] = eps
            plus, minus = gtsam.VectorValues(), gtsam.VectorValues()
            for k2 in factor.keys():
                z = np.zeros(values.zeroVectors().at(k2).size)
                plus.insert(k2, d if k2 == key else z)
                minus.insert(k2, -d if k2 == key else z)
            cols.append((factor.unwhitenedError(values.retract(plus))
                         - factor.unwhitenedError(values.retract(minus))) / (2 * eps))
        out.append(np.column_stack(cols))
    return out


def _analytic_factor_jacobians(factor, values):
    # Unit noise: the linearised Jacobian is the unwhitened one.
    gf = factor.linearize(values)
    A = gf.jacobian()[0]
    dims = [values.zeroVectors().at(k).size for k in factor.keys()]
    return np.split(A, np.cumsum(dims)[:-1], axis=1)


def test_earth_field_factor_jacobians_shapes_and_values():
    v = gtsam.Values()
    v.insert(fo.orientation(0), gtsam.Rot3(_rand_rot(RNG)))
    v.insert(fo.earth_field(0), np.array([17.0, -40.0]))
    v.insert(fo.mag_calibration(0), 0.03 * RNG.normal(size=9))
    v.insert(fo.mag_offset(0, 0), RNG.normal(size=3))
    f = fo.earth_field_factor(fo.orientation(0), fo.earth_field(0), fo.mag_calibration(0), fo.mag_offset(0, 0),
                              RNG.normal(size=3) * 30, _rand_rot(RNG), gtsam.noiseModel.Unit.Create(3))
    ana = _analytic_factor_jacobians(f, v)
    num = _numerical_factor_jacobians(f, v)
    assert [a.shape for a in ana] == [(3, 3), (3, 2), (3, 9), (3, 3)]
    for a, b in zip(ana, num):
        np.testing.assert_allclose(a, b, atol=1e-5)


def test_gravity_factor_jacobians_shapes_and_values():
    v = gtsam.Values()
    v.insert(fo.orientation(0), gtsam.Rot3(_rand_rot(RNG)))
    v.insert(fo.acc_bias(0), 0.1 * RNG.normal(size=3))
    f = fo.gravity_factor(fo.orientation(0), fo.acc_bias(0), RNG.normal(size=3), 9.81, gtsam.noiseModel.Unit.Create(3))
    ana = _analytic_factor_jacobians(f, v)
    num = _numerical_factor_jacobians(f, v)
    assert [a.shape for a in ana] == [(3, 3), (3, 3)]
    for a, b in zip(ana, num):
        np.testing.assert_allclose(a, b, atol=1e-6)


def test_velocity_factor_jacobians_shapes_and_values():
    v = gtsam.Values()
    v.insert(fo.orientation(1), gtsam.Rot3(_rand_rot(RNG)))
    v.insert(fo.trunk_vel(0), RNG.normal(size=3))
    v.insert(fo.trunk_vel(1), RNG.normal(size=3))
    v.insert(fo.acc_bias(0), 0.1 * RNG.normal(size=3))
    f = fo.velocity_factor(fo.orientation(1), fo.trunk_vel(0), fo.trunk_vel(1), fo.acc_bias(0), RNG.normal(size=3) * 5,
                           9.81, 0.04, gtsam.noiseModel.Unit.Create(3))
    ana = _analytic_factor_jacobians(f, v)
    num = _numerical_factor_jacobians(f, v)
    assert [a.shape for a in ana] == [(3, 3)] * 4
    for a, b in zip(ana, num):
        np.testing.assert_allclose(a, b, atol=1e-6)


def _ideal_options():
    return OrientationOptions(noise=dataclasses.replace(mems_noise(), gyr_scale_sigma=0.0), noise_from_data=False)


@pytest.fixture(scope="module")
def noise_free():
    return trunk_recording(duration=40.0, noise=False, gyr_bias=(0.003, -0.002, 0.004))


@pytest.fixture(scope="module")
def noisy():
    return trunk_recording(duration=40.0, noise=True, seed=1, gyr_bias=(0.003, -0.002, 0.004))


def test_ekf_noise_free_matches_truth(noise_free):
    est = run_orientation_ekf(noise_free, _ideal_options())
    total, _, _ = rms_errors(est.q_gb, noise_free.reference.q_gb)
    assert total < 0.1
    np.testing.assert_allclose(est.extra["gyr_bias"][-1], [0.003, -0.002, 0.004], atol=2e-4)
    assert est.q_gb.shape == (noise_free.n, 4) and est.cov_q_gb.shape == (noise_free.n, 3, 3)
    assert est.p_tb is None and est.q_bt is None


def test_ekf_noise_free_with_instant_gyro_samples():
    rec = trunk_recording(duration=30.0, noise=False, timing="instant")
    opt = dataclasses.replace(_ideal_options(), gyr_timing="instant")
    assert rms_errors(run_orientation_ekf(rec, opt).q_gb, rec.reference.q_gb)[0] < 0.1
    # The other timing model lags by half a sample: a measurable error.
    assert rms_errors(run_orientation_ekf(rec, _ideal_options()).q_gb, rec.reference.q_gb)[0] > 0.1


def test_ekf_noisy_within_one_degree(noisy):
    est = run_orientation_ekf(noisy)
    assert rms_errors(est.q_gb, noisy.reference.q_gb)[0] < 1.0


def test_smoother_noise_free_matches_truth(noise_free):
    est = run_orientation_smoother(noise_free, _ideal_options())
    assert rms_errors(est.q_gb, noise_free.reference.q_gb)[0] < 0.05
    assert est.earth_field.shape == (3,) and abs(est.earth_field[1]) == 0.0
    assert np.all(np.isfinite(est.cov_q_gb))


def test_smoother_noisy_with_hard_iron_offset_within_one_degree():
    rec = trunk_recording(duration=40.0, noise=True, seed=2, offset=(20.0, -10.0, 5.0), gyr_bias=(0.003, 0, 0))
    est = run_orientation_smoother(rec)
    assert rms_errors(est.q_gb, rec.reference.q_gb)[0] < 1.0
    np.testing.assert_allclose(est.extra["mag_offset"][0], [20.0, -10.0, 5.0], atol=0.5)


@pytest.mark.parametrize("departure", [
    {"magnet": (20.0, 45.0, (15.0, -8.0, 4.0))},           # a magnet attached for 25 s, then removed
    {"deviation": (30.0, 3.0, (6.0, 3.0, -8.0))},          # a field source passed for some seconds
])
def test_smoother_not_worse_than_ekf_through_a_temporary_field_departure(departure):
    # The smoother sees the whole recording: a departure of some seconds must not bias its heading
    # elsewhere, nor make it worse than the causal filter.
    rec = trunk_recording(duration=60.0, noise=True, seed=4, gyr_bias=(0.003, -0.002, 0.001), **departure)
    ekf = run_orientation_ekf(rec)
    est = run_orientation_smoother(rec, initial=ekf)
    assert rms_errors(est.q_gb, rec.reference.q_gb)[0] <= rms_errors(ekf.q_gb, rec.reference.q_gb)[0]
    outside = (rec.time < 15.0) | (rec.time > 50.0)
    assert rms_errors(est.q_gb[outside], rec.reference.q_gb[outside])[1] < 0.5
    if "magnet" in departure:
        # Attached, then removed: the board returns to its own field, one offset state with the first.
        offsets = est.extra["mag_offset_segments"][0]
        assert len(offsets) >= 3
        np.testing.assert_allclose(offsets[-1], offsets[0], atol=0.05)
        assert np.any(np.all(np.abs(offsets - np.array([15.0, -8.0, 4.0])) < 0.5, axis=1))


def test_bad_input_is_refused_with_input_error(noise_free):
    short = dataclasses.replace(noise_free, time=noise_free.time[:5], base_acc=noise_free.base_acc[:5],
                                base_gyr=noise_free.base_gyr[:5], mag=noise_free.mag[:5])
    with pytest.raises(InputError, match="samples"):
        run_orientation_ekf(short)
    with pytest.raises(InputError, match="magnetometers"):
        run_orientation_ekf(noise_free, OrientationOptions(magnetometers=(1,)))
    with pytest.raises(InputError, match="gyr_timing"):
        run_orientation_ekf(noise_free, OrientationOptions(gyr_timing="late"))
    with pytest.raises(InputError, match="update_interval"):
        run_orientation_smoother(noise_free, OrientationOptions(update_interval=0.0))
    lost = dataclasses.replace(noise_free, mag=np.full_like(noise_free.mag, np.nan))
    with pytest.raises(InputError, match="/mag"):
        run_orientation_ekf(lost)


def test_cli_simulated_trunk_only_recording_through_filter_smooth_and_evaluate(tmp_path, capsys):
    from fgtrack.cli import main
    from fgtrack.recording import read_estimate, read_recording

    rec_file, ekf_file, smo_file = (str(tmp_path / n) for n in ("rec.h5", "ekf.h5", "smo.h5"))
    assert main(["simulate", "--condition", "2", "--seed", "3", "--trunk-only", "--duration", "40",
                 "--magnetometers", "1", "-o", rec_file]) == 0
    assert main(["filter", rec_file, "-o", ekf_file]) == 0
    assert main(["smooth", rec_file, "-o", smo_file]) == 0
    rec = read_recording(rec_file)
    late = rec.time > 10.0
    for path, bound in ((ekf_file, 2.0), (smo_file, 1.0)):
        est = read_estimate(path)
        assert est.trunk_only and np.all(np.isfinite(est.q_gb)) and np.all(np.isfinite(est.cov_q_gb))
        assert rms_errors(est.q_gb[late], rec.reference.q_gb[late])[0] < bound
    assert main(["evaluate", rec_file, ekf_file, smo_file]) == 0
    capsys.readouterr()
    assert main(["smooth", rec_file, "-o", smo_file, "--lag", "2"]) == 2
    assert "hand-pose smoother only" in capsys.readouterr().err


def test_smoother_uses_magnetometer_readings_off_the_keyframes():
    # A magnetometer that delivers every third sample only, in a phase the keyframes never hit: the
    # smoother takes the reading nearest each keyframe (its age as timing uncertainty), not none at all.
    from fgtrack.evaluation import evaluate
    from fgtrack.orientation import OrientationOptions, run_orientation_ekf, run_orientation_smoother
    from fgtrack.simulation import SimulationOptions, simulate_trunk_only

    rec = simulate_trunk_only(SimulationOptions(condition=2, seed=0, duration=20.0, n_mag=1))
    mag = np.full_like(rec.mag, np.nan)
    mag[1::3] = rec.mag[1::3]
    sparse = dataclasses.replace(rec, mag=mag)
    ekf = run_orientation_ekf(sparse, OrientationOptions())
    smoothed = run_orientation_smoother(sparse, OrientationOptions(), initial=ekf)
    err = lambda est: evaluate(sparse, est, skip=2.0).to_dict()["glob_rms_deg"]  # noqa: E731
    assert err(smoothed) < 0.7 * err(ekf)
