"""The causal EKF (fgtrack.ekf) and its initialisation, on simulated trials.

Accuracy tests use short trials; the paper-size benchmark is experiments/benchmark_ekf.py.
"""

import dataclasses

import numpy as np
import pytest
from scipy.stats import chi2

from fgtrack.cli import main
from fgtrack.ekf import (MAG_ACCEPTED, MAG_INFLATED, MAG_REJECTED, MAG_UNUSED, B_G, BA_T, BG_B, BG_T, P_TB, TH_BT,
                         TH_GB, V_TB, EkfOptions, ErrorStateEkf, StateLayout, run_ekf)
from fgtrack.errors import InputError
from fgtrack.initialization import InitOptions, initial_state
from fgtrack.models.magnetic import MagneticParams
from fgtrack.models.noise import NoiseParameters
from fgtrack.recording import read_estimate, write_recording
from fgtrack.rotations import quat_angle, quat_to_rot, rotation_angle
from fgtrack.simulation import ImuErrorOptions, MagnetometerErrorOptions, SimulationOptions, simulate

#: Noise parameters matching noise-free (ideal) data: no model error, a small sensor floor.
IDEAL_NOISE = NoiseParameters(mag_noise_uT=0.02, mag_earth_relative=1e-4, mag_magnet_relative=1e-3,
                              gyr_scale_sigma=0.0)


def errors(est, rec, t_from):
    """RMS position error [m], relative and global orientation errors [deg] for t >= t_from, and the masks."""
    ref = rec.reference
    m = rec.time >= t_from
    pe = np.linalg.norm(est.p_tb - ref.p_tb, axis=1)[m]
    ro = np.rad2deg(quat_angle(est.q_bt, ref.q_bt))[m]
    go = np.rad2deg(quat_angle(est.q_gb, ref.q_gb))[m]
    rms = lambda x: float(np.sqrt(np.mean(x**2)))
    return rms(pe), rms(ro), rms(go), pe


def assert_finite(est, n):
    for name in ("p_tb", "v_tb", "q_bt", "q_gb", "earth_field", "cov_p_tb"):
        a = getattr(est, name)
        assert a.shape[0] == n and np.all(np.isfinite(a)), name


@pytest.fixture(scope="module")
def realistic():
    """One realistic 30 s trial per condition (packet loss included)."""
    return {c: simulate(SimulationOptions(condition=c, seed=0, duration=30.0)) for c in (1, 2, 3)}


# --------------------------------------------------------------------------- accuracy


@pytest.mark.parametrize("condition", [1, 2, 3])
def test_ideal_data_is_tracked_to_a_millimetre_and_a_tenth_of_a_degree(condition):
    rec = simulate(SimulationOptions(condition=condition, seed=0, duration=20.0, ideal=True))
    est = run_ekf(rec, EkfOptions(noise=IDEAL_NOISE))
    assert_finite(est, rec.n)
    pos, rel, glob, pe = errors(est, rec, t_from=1.0)
    assert pos <= 1e-3 and pe.max() <= 5e-3
    assert rel <= 0.1
    assert glob <= 0.1


@pytest.mark.parametrize("condition", [1, 2, 3])
def test_realistic_trial_position_error_is_bounded(realistic, condition):
    rec = realistic[condition]
    est = run_ekf(rec)
    assert_finite(est, rec.n)
    pos, rel, glob, _ = errors(est, rec, t_from=10.0)
    assert pos <= 0.03, pos
    assert rel <= 5.0 and glob <= 5.0


def white_noise_trial(condition: int, seed: int, duration: float):
    """The ideal trial (true setup, dipole field) with only the sensors' white noise added."""
    opts = SimulationOptions(condition=condition, seed=seed, duration=duration).ideal_copy()
    imu = dataclasses.replace(ImuErrorOptions(), gyr_bias_sigma=0.0, acc_bias_sigma=0.0,
                              gyr_bias_walk=0.0, acc_bias_walk=0.0)
    mag = dataclasses.replace(MagnetometerErrorOptions.off(), enabled=True, noise_uT=0.2)
    return simulate(dataclasses.replace(opts, ideal=False, imu=imu, magnetometer=mag))


def test_position_covariance_is_consistent_on_white_noise_runs():
    # The filter told the truth about the data: white noise only, no biases, no model error.
    noise = NoiseParameters(mag_earth_relative=0.0, mag_magnet_relative=0.0, gyr_bias_initial=1e-5,
                            acc_bias_initial=1e-4, gyr_bias_walk=1e-7, acc_bias_walk=1e-6,
                            earth_field_walk_uT=1e-4)
    n_runs = 20
    nees = []
    for seed in range(n_runs):
        rec = white_noise_trial(3, seed, 10.0)
        est = run_ekf(rec, EkfOptions(noise=noise, calibrate=False))
        d = est.p_tb - rec.reference.p_tb
        nees.append(np.einsum("ni,nij,nj->n", d, np.linalg.inv(est.cov_p_tb), d))
    mean = np.mean(nees, axis=0)[rec.time >= 2.0]          # over runs, at each sample
    lo, hi = chi2.ppf([0.025, 0.975], 3 * n_runs) / n_runs
    inside = np.mean((mean >= lo) & (mean <= hi))
    assert lo <= mean.mean() <= hi
    assert inside >= 0.85, inside


# --------------------------------------------------------------------------- initialisation


def test_initial_pose_from_the_first_samples_when_the_magnet_is_in_reach():
    rec = simulate(SimulationOptions(condition=3, seed=0, duration=2.0, ideal=True))
    params = MagneticParams.from_setup(rec.setup)
    st = initial_state(rec.base_acc[:3], rec.target_acc[:3], rec.mag[:3], params, IDEAL_NOISE,
                       1.0 / rec.setup.earth_field_uT)
    ref = rec.reference
    assert st.magnet_found
    assert np.linalg.norm(st.p_tb - ref.p_tb[0]) < 2e-3
    assert np.rad2deg(rotation_angle(st.R_gb, quat_to_rot(ref.q_gb[0]))) < 0.5
    assert np.rad2deg(rotation_angle(st.R_bt, quat_to_rot(ref.q_bt[0]))) < 2.0
    assert st.B_g[1] == 0.0


def test_magnet_out_of_reach_gives_the_papers_zero_start():
    rec = simulate(SimulationOptions(condition=3, seed=0, duration=2.0, ideal=True))
    far = dataclasses.replace(rec.setup, magnet_moment=rec.setup.magnet_moment * 1e-4)   # "out of reach"
    params = MagneticParams.from_setup(far)
    st = initial_state(rec.base_acc[:3], rec.target_acc[:3], rec.mag[:3], params, NoiseParameters(),
                       1.0 / rec.setup.earth_field_uT, options=InitOptions())
    assert not st.magnet_found
    assert np.all(st.p_tb == 0.0)
    assert np.all(np.diag(st.cov_pose)[:3] >= InitOptions().sigma_position_lost**2)


def test_start_out_of_reach_is_located_once_the_magnet_shows(realistic):
    rec = realistic[1]                    # condition 1 starts with the hand half a metre away
    est = run_ekf(rec)
    lost = est.extra["lost"].astype(bool)
    assert lost[0] and not lost[-1]
    found = np.argmin(lost)
    assert found < 5 * 60                 # within a few seconds, not the paper's 10 s
    pe = np.linalg.norm(est.p_tb - rec.reference.p_tb, axis=1)
    assert np.median(pe[found + 30: found + 300]) < 0.02


# --------------------------------------------------------------------------- state, gauge, options


def test_heading_gauge_keeps_the_earth_fields_y_component_zero(realistic):
    est = run_ekf(realistic[2])
    assert np.all(est.earth_field[:, 1] == 0.0)
    assert np.all(est.extra["cov_diag"][:, B_G.start + 1] == 0.0)


def test_paper_kinematics_option_runs_and_full_is_better_with_a_turning_trunk(realistic):
    rec = realistic[2]
    full = errors(run_ekf(rec), rec, 10.0)[0]
    paper = errors(run_ekf(rec, EkfOptions(kinematics="paper")), rec, 10.0)[0]
    assert full < paper


def test_bad_options_raise_input_error(realistic):
    rec = realistic[3]
    with pytest.raises(InputError):
        run_ekf(rec, EkfOptions(kinematics="exact"))
    with pytest.raises(InputError):
        run_ekf(rec, EkfOptions(magnetometers=(0, 7)))
    with pytest.raises(InputError):
        run_ekf(rec, EkfOptions(magnetometers=()))


def test_single_magnetometer_case_runs_finite(realistic):
    rec = realistic[3]
    est = run_ekf(rec, EkfOptions(magnetometers=(0,)))
    assert_finite(est, rec.n)
    assert est.extra["mag_status"].shape == (rec.n, 1)


# --------------------------------------------------------------------------- resilience


def test_missing_samples_skip_their_unit_and_keep_every_row_finite(realistic):
    rec = realistic[3]
    lossy = dataclasses.replace(rec, base_acc=rec.base_acc.copy(), base_gyr=rec.base_gyr.copy(),
                                target_acc=rec.target_acc.copy(), target_gyr=rec.target_gyr.copy(),
                                mag=rec.mag.copy())
    rng = np.random.default_rng(1)
    for arrays in ((lossy.base_acc, lossy.base_gyr), (lossy.target_acc, lossy.target_gyr)):
        for start in rng.integers(60, rec.n - 20, size=10):
            for a in arrays:
                a[start:start + 5] = np.nan                     # bursts of lost IMU packets
    lossy.mag[300:330, 2] = np.nan                              # one magnetometer silent for 0.5 s
    lossy.mag[400, :] = np.nan                                  # every magnetometer lost at once
    est = run_ekf(lossy)
    assert_finite(est, rec.n)
    status = est.extra["mag_status"]
    assert np.all(status[300:330, 2] == MAG_UNUSED) and np.all(status[400] == MAG_UNUSED)
    assert np.mean(status[300:330, [0, 1, 3]] == MAG_ACCEPTED) > 0.9
    base = errors(run_ekf(rec), rec, 10.0)[0]
    assert errors(est, rec, 10.0)[0] < base + 0.005


def test_saturated_axes_are_left_out(realistic):
    rec = realistic[3]
    # Saturate the strongest 2 % of the readings (the magnet close to a sensor).
    limit = np.nanpercentile(np.abs(rec.mag), 98)
    clipped = np.clip(rec.mag, -limit, limit)
    saturating = dataclasses.replace(rec, mag=clipped, setup=dataclasses.replace(rec.setup, mag_range=limit))
    unaware = dataclasses.replace(rec, mag=clipped, setup=dataclasses.replace(rec.setup, mag_range=None))
    est = run_ekf(saturating)
    assert_finite(est, rec.n)
    # Taken at face value the clipped axes drag the state; left out they do not.
    assert errors(est, rec, 10.0)[0] < errors(run_ekf(unaware), rec, 10.0)[0]
    # A sample with a clipped axis uses the magnetometer's other axes.
    ekf = ErrorStateEkf(saturating, EkfOptions())
    k = int(np.argmax(np.any(np.abs(clipped) >= 0.999 * limit, axis=(1, 2))[1:])) + 1
    for i in range(k + 1):
        if i:
            ekf.propagate(i)
        ekf.update(i)
    l, a = np.argwhere(np.abs(clipped[k]) >= 0.999 * limit)[0]
    assert 3 * l + a not in ekf.rows_used and len(ekf.rows_used) > 0


def test_a_disturbed_magnetometer_is_gated_out_and_readmitted(realistic):
    rec = realistic[3]
    mag = rec.mag.copy()
    mag[900:1200, 1] += 0.3                                    # 5 s of a local disturbance on magnetometer 1
    est = run_ekf(dataclasses.replace(rec, mag=mag))
    status = est.extra["mag_status"]
    assert np.mean(np.isin(status[900:1200, 1], (MAG_REJECTED, MAG_INFLATED))) > 0.5
    assert np.mean(status[1300:, 1] == MAG_ACCEPTED) > 0.9
    assert errors(est, rec, 10.0)[0] < 0.03


def test_filter_recovers_from_a_large_state_error(realistic):
    rec = realistic[3]
    ekf = ErrorStateEkf(rec, EkfOptions())
    err = []
    for k in range(rec.n):
        if k:
            ekf.propagate(k)
        ekf.update(k)
        if k == 600:
            ekf.x[P_TB] += np.array([0.15, -0.1, 0.1])         # a 20 cm jump the covariance knows nothing of
        err.append(np.linalg.norm(ekf.x[P_TB] - rec.reference.p_tb[k]))
    assert np.median(err[-300:]) < 0.02


# --------------------------------------------------------------------------- command line


@pytest.fixture(scope="module")
def recording_file(tmp_path_factory, realistic):
    path = tmp_path_factory.mktemp("ekf") / "trial.h5"
    rec = realistic[3]
    short = dataclasses.replace(rec, time=rec.time[:600], base_acc=rec.base_acc[:600], base_gyr=rec.base_gyr[:600],
                                target_acc=rec.target_acc[:600], target_gyr=rec.target_gyr[:600], mag=rec.mag[:600],
                                reference=None)
    write_recording(path, short)
    return path


def test_cli_filter_writes_a_valid_estimate(recording_file, tmp_path, capsys):
    out = tmp_path / "est.h5"
    assert main(["filter", str(recording_file), "-o", str(out)]) == 0
    est = read_estimate(out)
    assert est.method == "ekf" and est.p_tb.shape == (600, 3) and est.cov_p_tb.shape == (600, 3, 3)
    assert main(["filter", str(recording_file), "-o", str(out), "--magnetometers", "0", "--kinematics", "paper"]) == 0
    assert read_estimate(out).extra["mag_status"].shape == (600, 1)
    # consider states: the position covariance carries the ruler's uncertainty too
    assert main(["filter", str(recording_file), "-o", str(out), "--geometry", "consider"]) == 0
    wider = read_estimate(out)
    assert np.all(np.trace(wider.cov_p_tb[300:], axis1=1, axis2=2) > np.trace(est.cov_p_tb[300:], axis1=1, axis2=2))
    assert main(["filter", str(recording_file), "-o", str(out), "--base-acc-bias", "consider"]) == 0
    assert read_estimate(out).extra["cov_diag"].shape == (600, est.extra["cov_diag"].shape[1] + 3)


@pytest.mark.parametrize("bad", ["0,4", "a", "1,1", "-1"])
def test_cli_bad_magnetometer_index_exits_2(recording_file, tmp_path, capsys, bad):
    assert main(["filter", str(recording_file), "-o", str(tmp_path / "x.h5"), f"--magnetometers={bad}"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "magnetometers" in err
    assert not (tmp_path / "x.h5").exists()


# --------------------------------------------------------------------------- the filter's use of the model kernels


def test_single_vector_fast_paths_match_the_vectorised_ones():
    from fgtrack.rotations import exp_so3, skew

    rng = np.random.default_rng(3)
    v = rng.normal(size=(20, 3)) * np.array([[1.0], [1e-5]] * 10)     # large and tiny angles
    np.testing.assert_allclose(np.stack([exp_so3(x) for x in v]), exp_so3(v), atol=1e-15)
    np.testing.assert_allclose(np.stack([skew(x) for x in v]), skew(v), atol=0)


def test_strapdown_step_returns_the_start_jacobians_on_request():
    from fgtrack.models.kinematics import ImuPair, relative_acceleration, strapdown_step
    from fgtrack.rotations import exp_so3

    rng = np.random.default_rng(4)
    u0 = ImuPair(*(rng.normal(size=3) for _ in range(4)))
    u1 = ImuPair(*(rng.normal(size=3) for _ in range(4)))
    p, v, R_bt, R_gb = rng.normal(size=3), rng.normal(size=3), exp_so3(rng.normal(size=3)), exp_so3(rng.normal(size=3))
    plain = strapdown_step(p, v, R_bt, R_gb, u0, u1, 0.02)
    *state, jac = strapdown_step(p, v, R_bt, R_gb, u0, u1, 0.02, jacobians=True)
    for a, b in zip(plain, state):
        np.testing.assert_array_equal(a, b)
    _, ref = relative_acceleration(p, v, R_bt, u0.f_t, u0.f_b, u0.w_b, (u1.w_b - u0.w_b) / 0.02, jacobians=True)
    for name in ("p", "v", "theta_bt", "target_acc_bias", "base_gyr_bias"):
        np.testing.assert_allclose(getattr(jac, name), getattr(ref, name), atol=1e-15)


def test_magnetometer_sigma_is_the_documented_formula():
    from fgtrack.models.noise import magnetometer_sigma

    rng = np.random.default_rng(5)
    e, m = rng.normal(size=(7, 4, 3)), rng.normal(size=(7, 4, 3))
    nz = NoiseParameters()
    k = 1 / 49.0
    expected = np.sqrt((nz.mag_noise_uT * k) ** 2 + (nz.mag_earth_relative * np.linalg.norm(e, axis=-1)) ** 2
                       + (nz.mag_magnet_relative * np.linalg.norm(m, axis=-1)) ** 2)
    np.testing.assert_allclose(magnetometer_sigma(e, m, nz, k), expected, rtol=1e-14)


def _fault_trial(seed, duration, **faults):
    from fgtrack.simulation import SimulationOptions, simulate
    from fgtrack.simulation.faults import FaultOptions

    return simulate(SimulationOptions(condition=3, seed=seed, duration=duration, faults=FaultOptions(**faults)))


def test_long_imu_gap_is_followed_by_a_reset_not_a_divergence():
    # 2 s without any unit: the held inputs are not integrated (coasting) and the pose is
    # re-determined from the first samples back, so the error is back to millimetres at once.
    rec = _fault_trial(1, 14.0, gap=(8.0, 2.0))
    est = run_ekf(rec)
    err = 1e3 * np.linalg.norm(est.p_tb - rec.reference.p_tb, axis=1)
    t = rec.time
    assert np.all(np.isfinite(est.p_tb))
    assert err[(t >= 8.0) & (t < 10.0)].max() < 200.0          # coasting through the gap: bounded
    assert err[(t >= 10.0) & (t < 14.0)].max() < 20.0          # recovered from the first sample back


def test_disturbed_magnetometer_is_flagged_and_kept_out():
    rec = _fault_trial(1, 16.0, disturbance=(1, 5.0, 8.0))
    est = run_ekf(rec)
    t = rec.time
    window = (t >= 6.0) & (t < 12.0)
    flag = est.extra["mag_disturbed"][window].mean(axis=0)
    assert flag[1] > 0.5 and np.all(np.delete(flag, 1) < 0.05)
    assert not np.any(est.extra["mag_status"][window, 1] == MAG_INFLATED)
    err = 1e3 * np.linalg.norm(est.p_tb - rec.reference.p_tb, axis=1)
    assert np.sqrt(np.mean(err[t >= 3.0] ** 2)) < 10.0


def test_saturated_axes_are_left_out_and_their_limit_used_by_the_start_fit():
    # Seed 4 with a 50 uT range: most samples have an x axis saturated on every magnetometer.
    rec = _fault_trial(4, 6.0, mag_range=50.0)
    est = run_ekf(rec)
    assert est.attrs["magnet_found_at_start"] == 1
    err = 1e3 * np.linalg.norm(est.p_tb - rec.reference.p_tb, axis=1)
    assert np.sqrt(np.mean(err[rec.time >= 2.0] ** 2)) < 15.0


def test_filter_mag_rows_match_the_model():
    # The magnetometer updater writes H, r and R from the model's kernel: the same Jacobians as
    # magnetometer_model, and the squared noise of magnetometer_sigma.
    from fgtrack.ekf.updaters import fill_magnetometers
    from fgtrack.models.magnetic import magnetometer_model
    from fgtrack.models.noise import magnetometer_sigma
    from fgtrack.simulation import SimulationOptions, simulate

    rec = simulate(SimulationOptions(condition=3, seed=0, duration=2.0))
    ekf = ErrorStateEkf(rec, EkfOptions(geometry="estimate"))
    for k in range(30):
        if k:
            ekf.propagate(k)
        ekf.update(k)
    assert not ekf.lost
    ekf.x[ekf.layout.moment_scale] = 1.02
    # estimated geometry: the model reads the setup's offsets plus the state's
    ekf.x[ekf.layout.magnet_offset] = [0.002, -0.001, 0.0015]
    ekf.x[ekf.layout.mag_positions] = np.linspace(-0.002, 0.002, 3 * ekf.L)
    k = next(k for k in range(30, rec.n) if ekf.inputs.data.mag_all[k])
    assert fill_magnetometers(ekf.model, ekf.inputs.data, ekf.state, k, 0) == 3 * ekf.L
    p, B_g = ekf.x[P_TB], ekf.x[B_G]
    params = ekf.params
    assert params.moment_scale == 1.02
    np.testing.assert_allclose(params.magnet_position - rec.setup.magnet_position, [0.002, -0.001, 0.0015])
    y, jac = magnetometer_model(p, ekf.R_bt, ekf.R_gb, B_g, params, jacobians=True)
    earth = jac.earth_field @ B_g
    noise = dataclasses.replace(ekf.options.noise, mag_noise_uT=np.sqrt(ekf.inputs.data.noise_floor_sq[k])
                                / ekf.unit_per_uT)
    sig = magnetometer_sigma(earth, y - earth, noise, ekf.unit_per_uT)
    L, n = ekf.L, ekf.layout.n
    H = ekf.state.H[: 3 * L].reshape(L, 3, n)
    expect = np.zeros((L, 3, n))
    expect[:, :, 0:3] = jac.p_tb
    expect[:, :, 6:9] = jac.theta_bt
    expect[:, :, 9:12] = jac.earth_field
    expect[:, :, 18:21] = jac.theta_gb
    for l in range(L):
        expect[l, :, 24 + 9 * l:33 + 9 * l] = jac.calibration[l]
    expect[:, :, ekf.layout.moment_scale] = jac.moment_scale
    expect[:, :, ekf.layout.magnet_offset] = jac.magnet_position
    for l in range(L):
        expect[l, :, ekf.layout.mag_positions.start + 3 * l:ekf.layout.mag_positions.start + 3 * l + 3] = \
            jac.mag_position[l]
    np.testing.assert_allclose(H, expect, rtol=1e-10, atol=1e-12)
    st = ekf.state
    np.testing.assert_allclose(st.r[: 3 * L].reshape(L, 3), ekf.inputs.data.mag[k] - y, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(st.Rv[: 3 * L].reshape(L, 3), np.repeat(sig[:, None] ** 2, 3, axis=1),
                               rtol=1e-12)
    np.testing.assert_array_equal(st.row_id[: 3 * L], np.arange(3 * L))


def test_transition_matrix_blocks_match_the_model():
    # The propagator writes A and G: every block where the documented error dynamics put it,
    # the relative acceleration's Jacobians from strapdown_step.
    from fgtrack.models.kinematics import ImuPair, strapdown_step
    from fgtrack.rotations import skew

    rec = simulate(SimulationOptions(condition=3, seed=2, duration=2.0))
    ekf = ErrorStateEkf(rec, EkfOptions())
    for k in range(20):
        if k:
            ekf.propagate(k)
        ekf.update(k)
    ekf.x[BG_T], ekf.x[BA_T], ekf.x[BG_B] = [0.01, -0.02, 0.005], [0.05, 0.0, -0.03], [-0.004, 0.003, 0.01]
    k = 20                                              # relinearised: k % relinearize_every == 0
    p, v, R_bt, R_gb = ekf.x[P_TB].copy(), ekf.x[3:6].copy(), ekf.R_bt.copy(), ekf.R_gb.copy()
    bias = np.concatenate([np.zeros(3), ekf.x[BG_B], ekf.x[BA_T], ekf.x[BG_T]])
    u0, u1 = (ImuPair(*(ekf.inputs.data.step[i, :12] - bias).reshape(4, 3)) for i in (k - 1, k))
    dt = rec.time[k] - rec.time[k - 1]
    jac = strapdown_step(p, v, R_bt, R_gb, u0, u1, dt, True, jacobians=True)[4]
    ekf.propagate(k)
    A, G = ekf.state.A, ekf.state.G
    expect_A = np.zeros((24, 24))
    expect_A[P_TB, V_TB] = np.eye(3)
    expect_A[V_TB, P_TB], expect_A[V_TB, V_TB], expect_A[V_TB, TH_BT] = jac.p, jac.v, jac.theta_bt
    expect_A[V_TB, BA_T], expect_A[V_TB, BG_B] = jac.target_acc_bias, jac.base_gyr_bias
    expect_A[TH_BT, TH_BT] = -skew(0.5 * (u0.w_t + u1.w_t))
    expect_A[TH_BT, BG_T], expect_A[TH_BT, BG_B] = -np.eye(3), R_bt.T
    expect_A[TH_GB, TH_GB], expect_A[TH_GB, BG_B] = -skew(0.5 * (u0.w_b + u1.w_b)), -np.eye(3)
    np.testing.assert_allclose(A, expect_A, rtol=1e-12, atol=1e-12)
    expect_G = np.zeros((24, 12))
    expect_G[V_TB, 0:3], expect_G[V_TB, 3:6], expect_G[V_TB, 9:12] = R_bt, -np.eye(3), jac.base_gyr_bias
    expect_G[TH_BT, 6:9], expect_G[TH_BT, 9:12], expect_G[TH_GB, 9:12] = -np.eye(3), R_bt.T, -np.eye(3)
    np.testing.assert_allclose(G, expect_G, rtol=1e-12, atol=1e-12)


def test_compiled_loop_matches_the_python_steps():
    # run_ekf runs the compiled loop and leaves it only for events; stepping the filter sample by
    # sample through its Python methods must give the same estimate (packet loss included).
    from fgtrack.simulation.faults import FaultOptions

    rec = simulate(SimulationOptions(condition=3, seed=1, duration=6.0, faults=FaultOptions(packet_loss=0.1)))
    whole = run_ekf(rec)
    ekf = ErrorStateEkf(rec, EkfOptions())
    p, status = np.empty((rec.n, 3)), np.empty((rec.n, ekf.L), dtype=np.int8)
    for k in range(rec.n):
        if k:
            ekf.propagate(k)
        ekf.update(k)
        p[k], status[k] = ekf.p, ekf.mag_status
    np.testing.assert_allclose(p, whole.p_tb, rtol=0, atol=1e-12)
    np.testing.assert_array_equal(status, whole.extra["mag_status"])
    assert np.any(whole.extra["mag_status"] == MAG_UNUSED)      # packet loss: unused rows are -1 in mag_nis
    assert np.all(whole.extra["mag_nis"][whole.extra["mag_status"] == MAG_UNUSED] == -1.0)


def _state_error(a, b):
    """Error state of filter state b relative to a: (24,) in the layout's order, rotations on the right."""
    from fgtrack.ekf import TH_BT, TH_GB
    from fgtrack.rotations import log_so3

    d = b.x[:24] - a.x[:24]
    d[TH_BT] = log_so3(a.R_bt.T @ b.R_bt)
    d[TH_GB] = log_so3(a.R_gb.T @ b.R_gb)
    return d


@pytest.mark.parametrize("kinematics", ["full", "paper"])
def test_transition_matrix_is_the_derivative_of_propagation_and_retraction(kinematics):
    # Phi = I + A dt + (A dt)^2 / 2 against central differences of one time update of the
    # nominal state, perturbed by the error state through the retraction (vectors added,
    # rotations R Exp(d) on the right). Both are the same map to second order in dt; a wrong
    # block of A would be off by |A| dt.
    from fgtrack.ekf.correction import retract

    rec = simulate(SimulationOptions(condition=2, seed=3, duration=3.0))
    ekf = ErrorStateEkf(rec, EkfOptions(kinematics=kinematics))
    for k in range(60):
        if k:
            ekf.propagate(k)
        ekf.update(k)
    ekf.x[BG_T], ekf.x[BA_T], ekf.x[BG_B] = [0.01, -0.02, 0.005], [0.05, 0.0, -0.03], [-0.004, 0.003, 0.01]
    ekf.x[P_TB] += [0.1, -0.05, 0.2]
    ekf.x[V_TB] = [0.3, -0.2, 0.4]                   # the Coriolis and position terms non-zero
    k = 60                                           # relinearised: k % relinearize_every == 0
    eps = 1e-6
    mask = np.zeros(ekf.layout.n, dtype=bool)
    mask[TH_BT] = mask[TH_GB] = True
    ref = ekf.clone()
    ref.propagate(k)
    Phi = ref.state.Phi.copy()
    fd = np.zeros((24, 24))
    for j in range(24):
        ends = []
        for sign in (1.0, -1.0):
            h = ekf.clone()
            dx = np.zeros(ekf.layout.n)
            dx[j] = sign * eps
            retract(h.x, h.state.R, dx, mask)
            h.propagate(k)
            ends.append(_state_error(ref, h))
        fd[:, j] = (ends[0] - ends[1]) / (2 * eps)
    dt = rec.time[k] - rec.time[k - 1]
    A = ref.state.A
    # What Phi leaves out is of second order (the inputs' change over dt, the end-of-interval
    # terms of the Heun step): a few percent of a block's |A| dt, or dt^2; a block of A with a
    # wrong sign or factor would be off by its whole |A| dt.
    tol = 0.05 * dt * np.abs(A) + 2.0 * dt**2
    assert np.all(np.abs(fd - Phi) <= tol), np.abs(fd - Phi).max()
    assert np.sum(np.abs(A) * dt > 10 * 2.0 * dt**2) >= 20          # the test sees A at all


def test_plot_shows_when_each_magnetometer_was_used(tmp_path):
    # The use panel draws each magnetometer's accepted / inflated / excluded periods from extra["mag_status"].
    pytest.importorskip("matplotlib")
    from fgtrack.plotting import plot_timeseries, save_figure

    rec = _fault_trial(1, 16.0, disturbance=(1, 5.0, 8.0))
    est = run_ekf(rec)
    fig = plot_timeseries(rec, [est])
    use = fig.axes[-1]
    assert use.get_ylabel() == "magnetometer use"
    assert [t.get_text() for t in use.get_yticklabels()] == [f"magnetometer {l}" for l in range(rec.setup.n_mag)] + ["fix"]
    excluded = [c for c in use.collections if np.allclose(c.get_facecolor()[0][:3], 0.0)]
    spans = [p for c in excluded for p in c.get_paths()]
    assert spans, "the disturbed magnetometer's exclusion is not drawn"
    ys = {round(float(np.mean(p.vertices[:, 1]))) for p in spans}
    assert 1 in ys                                          # the band of magnetometer 1
    width = max(np.ptp(p.vertices[:, 0]) for p in spans)
    assert width > 2.0                                      # seconds: the disturbance, not a stray sample
    save_figure(fig, tmp_path / "use.png")
    assert len(plot_timeseries(rec, [dataclasses.replace(est, extra={})]).axes) == 10


def test_plot_shows_when_the_filter_had_no_fix_and_tested_hypotheses(realistic):
    # One magnetometer: no fix at the start, then a bank of hypotheses locates the magnet; the fix row
    # of the use panel draws both periods from extra["lost"] and extra["acquiring"].
    pytest.importorskip("matplotlib")
    from matplotlib.colors import to_rgb

    from fgtrack.plotting import plot_timeseries

    rec = realistic[1]
    est = run_ekf(rec, EkfOptions(magnetometers=[0]))
    lost, acq = est.extra["lost"].astype(bool), est.extra["acquiring"].astype(bool)
    assert lost[0] and acq.any() and not lost[-1]
    assert est.attrs["acquisition_banks"] >= 1 and est.attrs["acquisition_banks_adopted"] >= 1
    t_acq = rec.time[acq]
    use = plot_timeseries(rec.select_magnetometers([0]), [est]).axes[-1]
    assert [t.get_text() for t in use.get_yticklabels()] == ["magnetometer 0", "fix"]
    for colour, expected in (("0.45", lost), ("tab:olive", acq)):
        spans = [p for c in use.collections if np.allclose(c.get_facecolor()[0][:3], to_rgb(colour)) for p in c.get_paths()]
        assert spans and all(round(float(np.mean(p.vertices[:, 1]))) == 1 for p in spans)
        drawn = sum(np.ptp(p.vertices[:, 0]) for p in spans)
        assert abs(drawn - expected.sum() * rec.dt) < 0.1 * expected.sum() * rec.dt + 0.1
    assert t_acq.max() - t_acq.min() > 0.5


def test_calibration_is_held_at_its_prior_until_the_fix_is_confirmed(realistic):
    # A consider (Schmidt) update for the first calibration_hold_s: the maps and the moment scale keep
    # their prior values and variances, the pose is corrected; from then on they are estimated.
    rec = realistic[2]
    hold = 3.0
    est = run_ekf(rec, EkfOptions(init=InitOptions(calibration_hold_s=hold)))
    ms_col = StateLayout(rec.setup.n_mag, True, True).moment_scale.start
    ms, var = est.extra["moment_scale_series"], est.extra["cov_diag"][:, ms_col]
    before, after = rec.time < hold - 0.05, rec.time > hold + 1.0
    assert np.all(ms[before] == ms[0]) and np.all(var[before] == var[0])
    assert np.ptp(ms[after]) > 0.0 and var[after].max() < var[0]
    pos_var = est.extra["cov_diag"][:, P_TB].sum(axis=1)
    assert pos_var[np.flatnonzero(before)[-1]] < 0.5 * pos_var[0]         # the pose did learn meanwhile
    free = run_ekf(rec, EkfOptions(init=InitOptions(calibration_hold_s=0.0)))
    assert np.ptp(free.extra["moment_scale_series"][before]) > 0.0


def test_a_loose_first_fix_is_corrected_by_the_pose_not_absorbed_by_the_calibration():
    # Condition 2, seed 1: the hand rests about 25 cm from the panel, the first fit is some 25 mm off.
    # With the calibration free from the start (the default) part of that error stays (measured: 12.6 mm RMS
    # after 10 s, the pose correlated with the calibration it assumed); held until the pose has converged,
    # the trunk's turns let the pose correct more of it (measured: 10.8 mm).
    rec = simulate(SimulationOptions(condition=2, seed=1, duration=70.0))
    held = errors(run_ekf(rec, EkfOptions(init=InitOptions(calibration_hold_s=5.0))), rec, 10.0)[0]
    free = errors(run_ekf(rec), rec, 10.0)[0]
    assert held <= 0.012 and held <= 0.9 * free, (held, free)


def test_correlated_increments_carry_the_information_of_the_correlated_run():
    from fgtrack.models.noise import correlated_increment_sigma, correlated_sigma

    sigma, dt, tau = 0.2, 1 / 60, 0.25
    inc = float(correlated_increment_sigma(sigma, dt, tau))
    for n in (1, 2, 60, 3600):
        info = 1 / sigma**2 + (n - 1) / inc**2                     # the filter's, sample by sample
        assert info == pytest.approx(n / float(correlated_sigma(sigma, n, dt, tau)) ** 2, rel=1e-12)
    assert float(correlated_increment_sigma(sigma, dt, 0.0)) == sigma


def test_trunk_orientation_covariance_is_consistent_while_the_trunk_rests():
    # Condition 1 (the trunk sits still): the base inclination's error is correlated over the rest
    # (still_correlation_time 0.25 s). Treated as white (the default), 4000 updates make the filter claim
    # a tilt to a few hundredths of a degree: the NEES of q_gb comes out near 18 on this trial.
    from scipy.spatial.transform import Rotation

    rec = simulate(SimulationOptions(condition=1, seed=3, duration=70.0))

    def nees_gb(est):
        # error angle of the right perturbation, R_true = R_est Exp(theta); variances of the filter's state
        m = rec.time >= 10.0
        R_err = np.swapaxes(quat_to_rot(est.q_gb[m]), -1, -2) @ quat_to_rot(rec.reference.q_gb[m])
        th = Rotation.from_matrix(R_err).as_rotvec()
        return float(np.mean(np.sum(th**2 / est.extra["cov_diag"][m][:, TH_GB], axis=1)))

    correlated = dataclasses.replace(EkfOptions().accelerometer, still_correlation_time=0.25)
    assert nees_gb(run_ekf(rec, EkfOptions(accelerometer=correlated))) <= chi2.ppf(0.999, 3)
    assert nees_gb(run_ekf(rec)) > chi2.ppf(0.999, 3)


def _run_to(rec, k_end, options=None):
    ekf = ErrorStateEkf(rec, options or EkfOptions())
    for k in range(k_end + 1):
        if k:
            ekf.propagate(k)
        ekf.update(k)
    return ekf


def test_a_calibration_far_outside_its_prior_is_restarted_and_the_magnet_relocated(realistic):
    # A wrong fix absorbed by the moment scale (8 prior sigmas low, the pose 5 cm off): the next sample
    # puts the calibration back at its prior and locates the magnet afresh.
    rec = realistic[1]
    k = 600
    ekf = _run_to(rec, k)
    lay, sigma = ekf.layout, ekf.model.cal_sigma
    prior = ekf.model.cal_prior
    ms = lay.moment_scale.start
    i = ms - lay.cal.start
    ekf.x[ms] = prior[i] - 8.0 * sigma[i]
    ekf.x[P_TB] += np.array([0.05, 0.0, 0.0])
    ekf.propagate(k + 1)
    ekf.update(k + 1)
    assert ekf.n_calibration_restarts == 1 and not ekf.lost
    assert run_ekf(rec).attrs["calibration_restarts"] == 0
    assert abs(ekf.x[ms] - prior[i]) < sigma[i]
    assert np.linalg.norm(ekf.x[P_TB] - rec.reference.p_tb[k + 1]) < 0.015
    # the check off: the same state keeps its absorbed calibration
    off = _run_to(rec, k, EkfOptions(gates=dataclasses.replace(EkfOptions().gates, calibration_limit=np.inf)))
    off.x[ms] = prior[i] - 8.0 * sigma[i]
    off.propagate(k + 1)
    off.update(k + 1)
    assert off.n_calibration_restarts == 0 and abs(off.x[ms] - prior[i]) > 7.0 * sigma[i]


def test_an_earth_field_learned_without_a_fix_is_refitted_with_the_first_fix(realistic):
    # A far magnet's field, nearly the same at every magnetometer, taken up by the earth field of a filter
    # without a fix: the re-acquisition fits the field with the pose instead of trusting it.
    from fgtrack.ekf import recovery

    rec = realistic[1]
    k = 600
    results = {}
    for trusted in (False, True):
        ekf = _run_to(rec, k)
        B_b = ekf.earth_field_b()
        offset = 0.05 * np.linalg.norm(B_b) * np.array([0.6, -0.8, 0.0])
        ekf.x[B_G] = ekf.R_gb @ (B_b + offset)
        ekf.x[B_G.start + 1] = 0.0
        ekf.lost, ekf.earth_field_trusted, ekf.last_attempt = True, trusted, -(10**9)
        recovery.try_reacquire(ekf, k)
        results[trusted] = (np.linalg.norm(ekf.x[P_TB] - rec.reference.p_tb[k]),
                            np.linalg.norm(ekf.earth_field_b() - B_b) / np.linalg.norm(offset), ekf)
    err, field_left, ekf = results[False]
    assert not ekf.lost and ekf.earth_field_trusted
    assert err < 0.01 and field_left < 0.3, results
    assert results[True][1] > 0.8, results          # trusted, the field keeps the offset


def test_fit_sensitivity_to_the_calibration_matches_refits():
    # FitResult.pose_per_calibration = d pose_fit / d (calibration error): fitting the same readings with a
    # calibration assumed off by d moves the solution by -D d (first order).
    import copy

    from fgtrack.initialization import PoseFit, solve_pose_fit, tilt_rotation

    rec = simulate(SimulationOptions(condition=3, seed=0, duration=2.0, ideal=True))
    params = MagneticParams.from_setup(rec.setup)
    y, valid = rec.mag[0], np.isfinite(rec.mag[0])

    def fit(pr):
        f = PoseFit(y, valid, tilt_rotation(rec.base_acc[0]), tilt_rotation(rec.target_acc[0]), pr,
                    NoiseParameters(), 1.0)
        return solve_pose_fit(f, InitOptions())

    r0 = fit(params)
    D = r0.pose_per_calibration
    assert D.shape == (6, 12 * rec.setup.n_mag + 4)
    L = rec.setup.n_mag
    for idx, d in [(9 * L, 0.02), (0, 0.004), (13, 0.004), (35, 0.004), (9 * L + 2, 0.001), (9 * L + 4 + 3 * 2, 0.001)]:
        shifted = copy.deepcopy(params)
        if idx == 9 * L:
            shifted.moment_scale = params.moment_scale + d
        elif idx > 9 * L:
            geo = np.r_[params.magnet_position, params.mag_position.ravel()]
            geo[idx - 9 * L - 1] += d
            shifted.magnet_position, shifted.mag_position = geo[:3], geo[3:].reshape(L, 3)
        else:
            c = shifted.calibration.ravel().copy()
            c[idx] += d
            shifted.calibration = c.reshape(params.calibration.shape)
        moved = fit(shifted).p_tb - r0.p_tb
        predicted = -D[:3, idx] * d
        assert np.linalg.norm(moved - predicted) <= 0.1 * np.linalg.norm(predicted) + 2e-5, (idx, moved, predicted)


def test_a_fitted_pose_is_correlated_with_the_calibration_and_the_covariance_stays_valid(realistic):
    rec = realistic[3]
    ekf = ErrorStateEkf(rec, EkfOptions())
    assert ekf.init.magnet_found
    lay = ekf.layout
    cal = np.arange(lay.cal.start, lay.n)
    P = ekf.P
    D = ekf.init.pose_per_calibration[:, :cal.size]         # no geometry states: maps and moment scale
    P_c = P[np.ix_(cal, cal)]
    np.testing.assert_allclose(P[P_TB][:, cal], -D[:3] @ P_c, rtol=1e-9, atol=1e-15)
    # positive semi-definite (the heading gauge B_g y has zero variance)
    assert np.linalg.eigvalsh(0.5 * (P + P.T))[0] > -1e-12 * np.abs(P).max()
    off = ErrorStateEkf(rec, EkfOptions(init=InitOptions(correlate_calibration=False)))
    assert np.all(off.P[P_TB][:, cal] == 0.0)
    # a restart from a fit in mid-run keeps P positive definite, with the other states' correlations
    for k in range(1, 400):
        ekf.propagate(k)
        ekf.update(k)
    ekf.reset_pose(ekf.p + 0.01, ekf.R_bt, 1e-4 * np.eye(6), D)
    assert np.linalg.eigvalsh(0.5 * (ekf.P + ekf.P.T))[0] > -1e-12 * np.abs(ekf.P).max()
    assert np.any(ekf.P[P_TB][:, B_G] != 0.0)          # through the calibration's own correlations


def test_with_one_magnetometer_a_calibration_restart_starts_a_bank(realistic):
    rec = realistic[1].select_magnetometers([0])
    ekf = _run_to(rec, 600)
    assert not ekf.lost                      # located by the bank at about 4 s
    ms = ekf.layout.moment_scale.start
    i = ms - ekf.layout.cal.start
    ekf.x[ms] = ekf.model.cal_prior[i] + 7.0 * ekf.model.cal_sigma[i]
    k = 601
    ekf.propagate(k)
    ekf.update(k)
    assert ekf.n_calibration_restarts == 1 and ekf.lost
    assert abs(ekf.x[ms] - ekf.model.cal_prior[i]) < ekf.model.cal_sigma[i]
    while ekf.bank is None and ekf.lost:
        k += 1
        ekf.propagate(k)
        ekf.update(k)
        assert k < 1200, "no bank started within 10 s"


def test_geometry_states_carry_a_wrong_ruler_offset_into_the_covariance():
    # The file's magnet offset 4 mm off the truth, with a 4-mm sigma: without geometry states the position
    # covariance ignores it (NEES 8-17 over seeds 0-2); as consider states it enters the covariance (their
    # value and variance never updated, their covariance with the pose is: NEES 0.6-1.3); estimated likewise.
    from fgtrack.evaluation import evaluate

    rec = simulate(SimulationOptions(condition=3, seed=1, duration=40.0))
    rec.setup.magnet_position = rec.setup.magnet_position + np.array([0.004, 0.0, -0.0015])
    rec.setup.sigma = dict(rec.setup.sigma, magnet_position=0.004)
    res = {g: run_ekf(rec, EkfOptions(geometry=g)) for g in ("none", "consider", "estimate")}
    ev = {g: evaluate(rec, e, skip=10.0) for g, e in res.items()}
    assert ev["none"].nees_mean > 6.0, ev["none"].nees_mean
    assert ev["consider"].nees_mean < 0.6 * ev["none"].nees_mean, (ev["consider"].nees_mean, ev["none"].nees_mean)
    lay = StateLayout(rec.setup.n_mag, True, True)
    var = res["consider"].extra["cov_diag"][:, lay.magnet_offset]
    np.testing.assert_allclose(var, 0.004**2, rtol=1e-12)            # a consider state's variance stays its prior
    assert "calibration/magnet_position" not in res["consider"].extra
    # estimated: the data move the offset and shrink its variance (how well 40 s of motion pin it down
    # varies: 1.7-5 mm from the truth over seeds 0-2), and the covariance stays honest
    est = res["estimate"]
    learnt = est.extra["calibration/magnet_position"]
    assert np.all(np.isfinite(learnt)) and np.linalg.norm(learnt - rec.setup.magnet_position) > 1e-4
    assert np.all(est.extra["cov_diag"][-1, lay.magnet_offset] < 0.5 * 0.004**2)
    assert ev["estimate"].nees_mean < 0.6 * ev["none"].nees_mean


def test_geometry_option_is_validated():
    rec = simulate(SimulationOptions(condition=3, seed=0, duration=1.0))
    with pytest.raises(InputError, match="geometry 'ruler'"):
        run_ekf(rec, EkfOptions(geometry="ruler"))
    with pytest.raises(InputError, match="base_acc_bias 'estimate'"):
        run_ekf(rec, EkfOptions(base_acc_bias="estimate"))


@pytest.mark.parametrize("geometry", ["none", "estimate"])
def test_a_moment_scale_not_estimated_stays_one(geometry):
    rec = simulate(SimulationOptions(condition=3, seed=0, duration=5.0))
    est = run_ekf(rec, EkfOptions(estimate_moment_scale=False, geometry=geometry))
    assert np.all(est.extra["moment_scale_series"] == 1.0)
    lay = StateLayout(rec.setup.n_mag, True, geometry != "none")
    assert np.all(est.extra["cov_diag"][:, lay.moment_scale] == 0.0)
    assert np.ptp(run_ekf(rec, EkfOptions(geometry=geometry)).extra["moment_scale_series"]) > 0.0


def test_a_consider_base_accelerometer_bias_bounds_the_trunk_tilt_variance(realistic):
    # The trunk at rest for long: without the bias in the state the inclination updates average the tilt's
    # variance down without bound; with it as a consider state (prior acc_bias_initial, never updated) the
    # tilt can be known no better than bias / g, which is what a constant bias allows.
    rec = realistic[1]
    k = 1500
    sig_b = EkfOptions().noise.acc_bias_initial
    floor = (sig_b / rec.setup.gravity) ** 2
    tilt = {}
    for mode in ("none", "consider"):
        ekf = _run_to(rec, k, EkfOptions(base_acc_bias=mode))
        C = ekf.R_gb @ ekf.P[TH_GB, TH_GB] @ ekf.R_gb.T         # right perturbation -> frame g
        tilt[mode] = np.diag(C)[:2]
        if mode == "consider":
            bab = ekf.layout.base_acc
            np.testing.assert_allclose(ekf.P[bab, bab], sig_b**2 * np.eye(3), rtol=1e-12)
            assert np.all(ekf.x[bab] == 0.0)
            assert np.abs(ekf.P[TH_GB, bab]).max() > 0.0
    assert np.all(tilt["none"] < 0.3 * floor), (tilt, floor)
    assert np.all(tilt["consider"] > 0.8 * floor), (tilt, floor)


def test_an_update_from_a_loose_position_is_iterated():
    # Noise-free readings, the position 3 cm off with a 3-cm sigma: the plain update linearises the dipole
    # field at the wrong place; iterated (Gauss-Newton with the prior) it lands much nearer the truth.
    rec = simulate(SimulationOptions(condition=3, seed=0, duration=6.0, ideal=True))
    k = 300
    err = {}
    for iterations in (1, 3):
        o = EkfOptions()
        o = dataclasses.replace(o, gates=dataclasses.replace(o.gates, iterations=iterations))
        ekf = _run_to(rec, k, o)
        truth = rec.reference.p_tb[k + 1]
        ekf.propagate(k + 1)
        ekf.x[P_TB] += np.array([0.03, -0.02, 0.01])
        ekf.P[P_TB, :] = 0.0
        ekf.P[:, P_TB] = 0.0
        ekf.P[P_TB, P_TB] = 0.03**2 * np.eye(3)
        before = np.linalg.norm(ekf.x[P_TB] - truth)
        ekf.update(k + 1)
        err[iterations] = np.linalg.norm(ekf.x[P_TB] - truth)
        assert np.all(np.isfinite(ekf.P)) and np.linalg.eigvalsh(0.5 * (ekf.P + ekf.P.T))[0] > -1e-12
    assert err[1] < before                     # both move towards the truth
    assert err[3] < 0.5 * err[1], err
