"""The factor-graph smoother: windows, ideal data (stays at / converges to the truth), realistic data, CLI."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from factors.calibration import map_prior_covariance
from fgtrack.errors import InputError
from fgtrack.models.noise import NoiseParameters
from fgtrack.types import setup_sigma
from fgtrack.rotations import quat_angle, quat_to_rot
from fgtrack.simulation import SimulationOptions, simulate
from fgtrack.smoother import SmootherOptions, run_smoother
from fgtrack.smoother.initial import InitialGuess, from_estimate
from fgtrack.smoother.problem import interpolation_weights
from fgtrack.smoother.run import windows

#: Noise model of ideal (error-free) data: tiny magnetometer model errors and no gyroscope
#: scale error, so the magnetometers pin the state and nothing else can pull it off the truth.
IDEAL_NOISE = NoiseParameters(mag_noise_uT=0.002, mag_earth_relative=5e-5, mag_magnet_relative=5e-4,
                              gyr_scale_sigma=0.0)
IDEAL = dict(noise=IDEAL_NOISE)


def truth_guess(rec) -> InitialGuess:
    """Initial guess at the simulator's truth (trunk global position/velocity at zero: not in the reference)."""
    ref, ex = rec.reference, rec.reference.extra
    n = rec.n
    return InitialGuess(R_gb=quat_to_rot(ref.q_gb), R_bt=quat_to_rot(ref.q_bt), p_tb=ref.p_tb.copy(),
                        v_tb=ex["v_tb"].copy(), p_b=np.zeros((n, 3)), v_b=np.zeros((n, 3)),
                        bias_base=np.hstack([ex["base_acc_bias"], ex["base_gyr_bias"]]),
                        bias_target=np.hstack([ex["target_acc_bias"], ex["target_gyr_bias"]]),
                        earth_field=np.array(ex["earth_field"]))


def errors(est, rec, t_min=0.0):
    """(position error max [m], relative orientation max [deg], global orientation max [deg], position RMS [m])."""
    ref = rec.reference
    m = rec.time >= t_min
    d = np.linalg.norm(est.p_tb - ref.p_tb, axis=1)[m]
    return (d.max(), np.rad2deg(quat_angle(est.q_bt, ref.q_bt)[m]).max(),
            np.rad2deg(quat_angle(est.q_gb, ref.q_gb)[m]).max(), np.sqrt(np.mean(d**2)))


@pytest.fixture(scope="module")
def ideal_rec():
    return simulate(SimulationOptions(condition=3, seed=0, duration=8.0, ideal=True))


@pytest.fixture(scope="module")
def ideal_ekf(ideal_rec):
    from fgtrack.ekf import run_ekf
    return run_ekf(ideal_rec)


def test_windows_cover_every_sample_once():
    t = np.arange(0, 600.0, 1 / 60)
    ws = windows(t, 60.0, 10.0)
    owned = np.zeros(t.size, dtype=int)
    for k0, k1, own0, own1 in ws:
        assert k0 <= own0 < own1 <= k1
        assert t[k1 - 1] - t[k0] <= 60.0 + 10.0 + 1e-9
        owned[own0:own1] += 1
    assert np.all(owned == 1)
    # The switch is away from both window edges.
    for (k0, k1, own0, own1), nxt in zip(ws[:-1], ws[1:]):
        assert t[own1] - t[nxt[0]] == pytest.approx(5.0, abs=0.02)
        assert t[k1 - 1] - t[own1] >= 4.9
    assert windows(t[:4200], 60.0, 10.0) == [(0, 4200, 0, 4200)]


def test_interpolation_weights_sum_to_one_and_integrate_cubics():
    for scheme in ("linear", "cubic"):
        w = interpolation_weights(4, scheme)
        np.testing.assert_allclose(w.sum(axis=1), 1.0)
    # Midpoint rule over the sub-steps of a cubic through 4 samples: mean over the interval.
    y = lambda s: 0.3 + s - 0.7 * s**2 + 0.2 * s**3
    w = interpolation_weights(64, "cubic")
    mean = (w @ y(np.array([-1.0, 0.0, 1.0, 2.0]))).mean()
    s = np.linspace(0, 1, 20001)
    assert mean == pytest.approx(np.trapezoid(y(s), s), abs=1e-4)


@pytest.mark.parametrize("bias_spacing", [1.0, 0.0])  # bias blocks + ImuFactor; per-sample CombinedImuFactor
def test_ideal_data_started_at_truth_stays_there(ideal_rec, bias_spacing):
    opts = SmootherOptions(bias_spacing=bias_spacing, **IDEAL)
    est = run_smoother(ideal_rec, opts, initial=truth_guess(ideal_rec))
    e_p, e_rel, e_glob, _ = errors(est, ideal_rec)
    assert e_p <= 0.5e-3
    assert e_rel <= 0.05
    # Global tilt rests on pseudo-measurements (a "still" unit reads gravity; the simulated
    # subject still sways a little) and on 8 s of double-integrated acceleration: 0.06 deg measured.
    assert e_glob <= 0.1
    assert est.method == "smoother" and est.attrs["converged"]
    assert est.p_tb.shape == (ideal_rec.n, 3) and np.all(np.isfinite(est.q_gb))


def test_ideal_data_from_ekf_converges_to_truth(ideal_rec, ideal_ekf):
    est = run_smoother(ideal_rec, SmootherOptions(**IDEAL), initial=ideal_ekf)
    e_p, e_rel, e_glob, _ = errors(est, ideal_rec)
    assert e_p <= 0.5e-3
    assert e_rel <= 0.05
    assert e_glob <= 0.1
    # ... and far better than where it started.
    assert errors(ideal_ekf, ideal_rec)[0] > 5 * e_p


def test_ekf_and_smoother_agree_within_covariances(ideal_rec, ideal_ekf):
    est = run_smoother(ideal_rec, SmootherOptions(covariance=True), initial=ideal_ekf)
    assert est.cov_p_tb.shape == (ideal_rec.n, 3, 3)
    assert np.all(np.linalg.eigvalsh(est.cov_p_tb) > 0)
    m = ideal_rec.time >= 2.0  # after the EKF's start-up
    d = (ideal_ekf.p_tb - est.p_tb)[m]
    C = (ideal_ekf.cov_p_tb + est.cov_p_tb)[m]
    d2 = np.einsum("ni,nij,nj->n", d, np.linalg.inv(C), d)
    # Chi-square with 3 dof: 99 % quantile 11.3; allow a few outliers.
    assert np.mean(d2 < 11.34) > 0.95
    # The smoother is the more certain of the two.
    assert np.median(np.trace(est.cov_p_tb[m], axis1=1, axis2=2)) < np.median(
        np.trace(ideal_ekf.cov_p_tb[m], axis1=1, axis2=2))


def test_realistic_short_trial_improves_on_ekf():
    from fgtrack.ekf import run_ekf
    rec = simulate(SimulationOptions(condition=3, seed=2, duration=20.0))
    ekf = run_ekf(rec)
    est = run_smoother(rec, SmootherOptions(calibration_covariance=True), initial=ekf)
    rms_s, rms_e = errors(est, rec, 5.0)[3], errors(ekf, rec, 5.0)[3]
    # Measured 1.67 against 3.33 mm (0.50; 0.39 with 0.3 % simulated gyroscope scale errors, which both
    # estimators allow for as turn noise). The 70 s paper-size comparison is fgtrack reproduce's.
    assert rms_s < 0.6 * rms_e
    assert rms_s < 5e-3
    assert 0.9 < float(est.extra["calibration/moment_scale"]) < 1.1
    assert est.extra["calibration/mag_gain"].shape == (rec.setup.n_mag, 3, 3)
    # The magnetometers' noise measured from the whole recording (0.2 uT simulated, the default floor).
    assert 0.2 <= est.attrs["mag_noise_uT"] <= 0.2 * 1.1
    for name in ("bias/base_gyr", "bias/target_acc"):
        assert est.extra[name].shape == (rec.n, 3)
    # Posterior sigma of the calibration: positive, never above the prior's (data only add
    # information), and the moment scale clearly informed by a trial with the hand moving.
    L = rec.setup.n_mag
    prior = {"moment_scale": np.full(1, setup_sigma(rec.setup, "magnet_moment")),
             "magnet_position": np.full(3, setup_sigma(rec.setup, "magnet_position")),
             "mag_position": np.full((L, 3), setup_sigma(rec.setup, "mag_position")),
             "mag_gain": np.tile(np.sqrt(np.diag(map_prior_covariance(setup_sigma(rec.setup, "mag_gain"),
                                                                      setup_sigma(rec.setup, "mag_orientation"))
                                         )).reshape(3, 3), (L, 1, 1))}
    for name, p in prior.items():
        post = est.extra[f"calibration_sigma/{name}"]
        assert post.shape == p.shape
        assert np.all(post > 0) and np.all(post <= p * (1 + 1e-6))
    assert est.extra["calibration_sigma/moment_scale"][0] < 0.8 * prior["moment_scale"][0]


def test_magnetometer_subset_and_fixed_lag(ideal_rec, ideal_ekf):
    opts = SmootherOptions(magnetometers=[0, 2], lag=1.0, **IDEAL)
    est = run_smoother(ideal_rec, opts, initial=ideal_ekf)
    assert est.attrs["mode"] == "fixed-lag" and est.attrs["magnetometers"] == "0,2"
    e_p, e_rel, _, rms = errors(est, ideal_rec, 2.0)
    assert rms < 2e-3 and e_rel < 1.0


@pytest.mark.parametrize("change, message", [
    (dict(calibrate="all"), "calibrate"),
    (dict(magnetometers=[0, 7]), "magnetometers"),
    (dict(lag=-1.0), "lag"),
    (dict(lag=1.0, lag_step=2.0), "lag_step"),
    (dict(lag=1.0, lag_margin=-0.5), "lag_margin"),
    (dict(overlap=100.0), "overlap"),
    (dict(zupt_correlation_time=-0.1), "zupt_correlation_time"),
    (dict(relative_correlation_time=float("nan")), "relative_correlation_time"),
])
def test_bad_options_are_input_errors(ideal_rec, ideal_ekf, change, message):
    with pytest.raises(InputError, match=message):
        run_smoother(ideal_rec, dataclasses.replace(SmootherOptions(), **change), initial=ideal_ekf)


def test_initial_guess_of_wrong_length_is_input_error(ideal_rec, ideal_ekf):
    short = dataclasses.replace(ideal_ekf, p_tb=ideal_ekf.p_tb[:10])
    with pytest.raises(InputError, match="initial"):
        run_smoother(ideal_rec, initial=short)


def test_initial_guess_holds_fix_where_ekf_was_lost(ideal_ekf):
    ekf = dataclasses.replace(ideal_ekf, extra=dict(ideal_ekf.extra))
    lost = np.zeros(ekf.p_tb.shape[0], dtype=np.int8)
    lost[:30] = 1
    ekf.extra["lost"] = lost
    g = from_estimate(ekf, lost.size)
    np.testing.assert_allclose(g.p_tb[:30], np.broadcast_to(ekf.p_tb[30], (30, 3)))
    assert np.all(g.earth_field[:, 1] == 0)


def test_cli_end_to_end(tmp_path, capsys):
    from fgtrack.cli import main
    from fgtrack.recording import read_estimate, write_recording

    rec = simulate(SimulationOptions(condition=1, seed=3, duration=6.0))
    path = tmp_path / "trial.h5"
    write_recording(path, rec)
    out = tmp_path / "est.h5"
    assert main(["smooth", str(path), "-o", str(out), "--calibrate", "geometry", "--magnetometers", "0,1,3"]) == 0
    est = read_estimate(out)
    assert est.method == "smoother" and est.p_tb.shape == (rec.n, 3)
    assert est.attrs["calibrate"] == "geometry"
    assert "calibration/magnet_position" in est.extra
    assert "smoother" in capsys.readouterr().out
    assert main(["smooth", str(path), "-o", str(out), "--calibrate", "bogus"]) == 2
    assert "calibrate" in capsys.readouterr().err
    assert main(["smooth", str(path), "-o", str(out), "--keyframe-spacing", "0"]) == 2
    assert "keyframe_spacing" in capsys.readouterr().err
    assert main(["smooth", str(path), "-o", str(out), "--keyframe-spacing", "2", "--calibrate", "none"]) == 0
    assert "keyframe every 2 samples" in capsys.readouterr().out
    est = read_estimate(out)
    assert est.p_tb.shape == (rec.n, 3) and est.attrs["keyframe_spacing"] == 2
    assert main(["smooth", str(tmp_path / "missing.h5"), "-o", str(out)]) == 2


# --------------------------------------------------------------------------- robustness helpers


def test_lost_runs_and_interval_inflation():
    from fgtrack.smoother.problem import interval_inflation, lost_runs

    good = np.ones(40, dtype=bool)
    good[[5]] = False
    good[20:26] = False
    runs = lost_runs(good)
    assert runs[5] == 1 and np.all(runs[20:26] == 6) and runs[4] == 0 and runs[26] == 0
    t = np.arange(40) / 60.0
    rng = np.random.default_rng(0)
    x = np.cumsum(rng.normal(size=(40, 3)), axis=0)
    q_a, q_g = interval_inflation(t, x, x, good)
    assert np.all(q_a[[4, 5]] > 0) and q_a[3] == 0 and q_a[6] == 0
    assert np.all(q_a[19:26] > q_a[5])       # grows with the gap length
    assert np.count_nonzero(q_a) == 2 + 7


def test_detect_disturbed_flags_only_the_outlying_magnetometer():
    from fgtrack.smoother.disturbance import detect_disturbed

    rng = np.random.default_rng(1)
    r = np.abs(rng.normal(size=(600, 4)))
    r[200:400, 2] += 20.0
    r[100:110, :] += 20.0                     # all magnetometers alike: the magnet model, not a disturbance
    flags = detect_disturbed(r, 1 / 60.0)
    assert flags[210:390, 2].all()
    assert not np.delete(flags, 2, axis=1).any()
    assert not flags[:150, 2].any() and not flags[450:, 2].any()


def test_magnetometer_noise_leaves_unused_axes_out():
    from factors.magnetometer import UNUSED_AXIS_SCALE, magnetometer_noise

    axes = np.array([[True, False, True], [True, True, True]])
    noise = magnetometer_noise(np.array([2.0, 3.0]), None, axes)
    s = noise.sigmas()
    assert np.allclose(s, [2.0, 2.0 * UNUSED_AXIS_SCALE, 2.0, 3.0, 3.0, 3.0])


# --------------------------------------------------------------------------- keyframes


def test_keyframe_layout_and_bad_spacing(ideal_rec, ideal_ekf):
    from fgtrack.smoother.problem import Keyframes

    kf = Keyframes.of(10, 3, 9.81)
    np.testing.assert_array_equal(kf.index, [0, 3, 6, 9])
    np.testing.assert_array_equal(kf.anchor, [0, 0, 0, 3, 3, 3, 6, 6, 6, 9])
    kf = Keyframes.of(9, 3, 9.81)  # the last sample is always a keyframe
    np.testing.assert_array_equal(kf.index, [0, 3, 6, 8])
    assert kf.prediction(3) is None and kf.prediction(7).keyframe == 6
    np.testing.assert_array_equal(Keyframes.of(5, 1, 9.81).index, np.arange(5))
    for bad in (0, 1.5):
        with pytest.raises(InputError, match="keyframe_spacing"):
            run_smoother(ideal_rec, SmootherOptions(keyframe_spacing=bad), initial=ideal_ekf)


def test_keyframe_spacing_on_ideal_data_stays_near_truth(ideal_rec, ideal_ekf):
    """Every third sample a keyframe: the samples between are predicted, yet the same bounds as spacing 1 hold.

    Measured (condition 3, 8 s, from the EKF): 0.04 mm, 0.014 deg, 0.08 deg (spacing 1: 0.02 mm, 0.02, 0.06).
    """
    est = run_smoother(ideal_rec, SmootherOptions(keyframe_spacing=3, **IDEAL), initial=ideal_ekf)
    assert est.attrs["keyframe_spacing"] == 3
    assert est.attrs["factors_keyframes"] == len(range(0, ideal_rec.n, 3)) + ((ideal_rec.n - 1) % 3 != 0)
    assert est.attrs["factors_magnetometer"] == ideal_rec.n  # every magnetometer sample is used
    assert est.p_tb.shape == (ideal_rec.n, 3) and np.all(np.isfinite(est.q_gb))
    e_p, e_rel, e_glob, _ = errors(est, ideal_rec)
    assert e_p <= 0.5e-3
    assert e_rel <= 0.05
    assert e_glob <= 0.1
    # The predicted samples are as good as the keyframes (no saw-tooth between them).
    d = np.linalg.norm(est.p_tb - ideal_rec.reference.p_tb, axis=1)
    on = np.arange(ideal_rec.n) % 3 == 0
    assert np.sqrt(np.mean(d[~on] ** 2)) <= 1.5 * np.sqrt(np.mean(d[on] ** 2)) + 1e-5


def test_keyframe_spacing_in_fixed_lag_windows_and_covariance(ideal_rec, ideal_ekf):
    lag = run_smoother(ideal_rec, SmootherOptions(magnetometers=[0, 2], lag=1.0, keyframe_spacing=2, **IDEAL),
                       initial=ideal_ekf)
    assert lag.attrs["mode"] == "fixed-lag"
    _, e_rel, _, rms = errors(lag, ideal_rec, 2.0)
    assert rms < 2e-3 and e_rel < 1.0
    win = run_smoother(ideal_rec, SmootherOptions(window=4.0, overlap=1.0, keyframe_spacing=3, covariance=True,
                                                  **IDEAL), initial=ideal_ekf)
    assert win.attrs["windows"] == 2
    e_p, e_rel, _, _ = errors(win, ideal_rec)
    assert e_p <= 0.5e-3 and e_rel <= 0.05
    assert win.cov_p_tb.shape == (ideal_rec.n, 3, 3)
    assert np.all(np.linalg.eigvalsh(win.cov_p_tb) > 0)
    # Between keyframes (first window: keyframes at 0, 3, 6, ...) the preceding keyframe's covariance.
    np.testing.assert_array_equal(win.cov_p_tb[4], win.cov_p_tb[3])


def _velocity_prior_information(problem, key_of, n):
    """Tight velocity priors (zero-velocity factors) of one unit: (their sample indices, information 1/sigma^2)."""
    import gtsam

    vel = {key_of(k): k for k in range(n)}
    ks, info = [], 0.0
    for i in range(problem.graph.size()):
        f = problem.graph.at(i)
        if isinstance(f, gtsam.PriorFactorVector) and f.keys()[0] in vel:
            s = f.noiseModel().sigmas()[0]
            if s < 0.5:  # the weak initial-velocity priors are 1 m/s
                ks.append(vel[f.keys()[0]])
                info += 1.0 / s**2
    return np.sort(ks), info


def test_zero_velocity_information_follows_the_still_time_not_the_keyframe_rate(ideal_rec):
    from factors import keys
    from fgtrack.models.noise import correlated_sigma
    from fgtrack.smoother.problem import build_problem, correlated_runs

    # Runs of a mask: each run's factors share its information; a stride thins within the run.
    kfi = np.arange(0, 40, 2)
    mask = np.zeros(40, bool)
    mask[4:20] = mask[30:32] = True  # keyframe runs 4..18 (8 keyframes) and 30 (1)
    out = correlated_runs(mask, kfi, 2, 0.05, 0.25, 0.01)
    assert [k for k, _ in out] == [4, 8, 12, 16, 30]
    assert [s for k, s in out if k == 30] == [0.01]
    np.testing.assert_allclose([s for k, s in out if k < 30], correlated_sigma(0.01, 4, 0.1, 0.25))

    # The simulated subject sits still for the first second (both units), the hand also now and
    # then: its zero-velocity factors carry the information of that still time whatever the
    # keyframe spacing, ...
    guess = truth_guess(ideal_rec)
    opts = SmootherOptions(staged=False, calibrate="none", **IDEAL)
    tau, sigma = opts.zupt_correlation_time, opts.zupt_sigma
    result = {}
    for spacing in (1, 2, 4):
        for t in (0.0, tau):
            pr = build_problem(ideal_rec, guess, dataclasses.replace(opts, keyframe_spacing=spacing,
                                                                     zupt_correlation_time=t))
            result[spacing, t] = _velocity_prior_information(pr, keys.hand_vel, ideal_rec.n)
    ks, info1 = result[1, tau]
    runs = 1 + int(np.count_nonzero(np.diff(ks) > 1))
    assert ks.size > 40 and ks[0] < 30  # one factor per still sample, the first second among them
    for spacing in (2, 4):
        assert result[spacing, tau][1] == pytest.approx(info1, rel=0.15)
    # ... between one sigma per still run and (runs + T / (2 tau)) / sigma^2 for T seconds of
    # stillness, where independent factors (tau = 0) claim one sigma per keyframe, in
    # proportion to the keyframe rate.
    T = ks.size * ideal_rec.dt
    assert runs / sigma**2 <= info1 <= (runs + T / (2 * tau)) / sigma**2
    for spacing in (1, 2, 4):
        ks0, info0 = result[spacing, 0.0]
        assert info0 == pytest.approx(ks0.size / sigma**2)
    assert result[1, 0.0][1] > 3 * info1


def test_smoother_reads_the_ekf_estimates_under_the_declared_names():
    # One set of names (fgtrack.types.Extra): the EKF's biases reach the smoother's initial guess.
    from fgtrack.ekf import run_ekf
    from fgtrack.simulation import SimulationOptions, simulate
    from fgtrack.smoother.initial import from_estimate
    from fgtrack.types import Extra

    rec = simulate(SimulationOptions(condition=3, seed=1, duration=6.0))
    est = run_ekf(rec)
    for name in (Extra.BIAS_TARGET_GYR, Extra.BIAS_TARGET_ACC, Extra.BIAS_BASE_GYR, Extra.LOST,
                 Extra.MAG_DISTURBED, Extra.CALIBRATION + "mag_gain", Extra.CALIBRATION + "moment_scale"):
        assert name in est.extra, name
    guess = from_estimate(est, rec.n)
    assert np.array_equal(guess.bias_target[:, 3:], est.extra[Extra.BIAS_TARGET_GYR])
    assert np.array_equal(guess.bias_base[:, 3:], est.extra[Extra.BIAS_BASE_GYR])
    assert np.any(guess.bias_target[:, 3:] != 0)
