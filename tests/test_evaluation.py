"""Metrics on synthetic data with known errors, alignment recovery, the evaluate and plot commands."""

import json

import numpy as np
import pytest
from synthetic_data import make_recording, truth_estimate

from fgtrack.cli import main
from fgtrack.errors import InputError
from fgtrack.evaluation import (EvaluationResult, average_quaternion, estimate_time_offset, evaluate,
                                interpolate_linear, interpolate_slerp, shift_reference)
from fgtrack.rotations import quat_angle, quat_mul, rotvec_to_quat
from fgtrack.types import Reference

#: The documented keys of EvaluationResult.to_dict(), in order: changing them breaks users' scripts.
STABLE_KEYS = [
    "format", "format_version", "method", "n_mag", "skip_s", "n_reference", "n_covered", "coverage",
    "pos_rms_mm", "pos_mean_mm", "pos_p95_mm", "pos_max_mm", "pos_rms_xyz_mm", "dist_rms_mm",
    "rel_rms_deg", "rel_p95_deg", "rel_max_deg", "glob_rms_deg", "glob_p95_deg", "glob_max_deg",
    "snr_threshold_db", "snr_below_fraction", "snr_below_fraction_per_mag", "snr_median_db_per_mag",
    "nees_mean", "nees_interval_95", "nees_in_interval_fraction", "time_offset_s",
    "rel_alignment_q", "rel_alignment_deg", "glob_alignment_q", "glob_alignment_deg",
    "glob_ori_rms_deg", "heading_rms_deg", "inclination_rms_deg", "nees_samples_effective",
    "nees_interval_95_correlated",
]


@pytest.fixture(scope="module")
def rec():
    return make_recording(duration=30.0, ref_rate=100.0)


def unit(v):
    v = np.asarray(v, dtype=float)
    return v / np.linalg.norm(v)


# --------------------------------------------------------------------------- known errors


def test_truth_has_no_error_even_on_other_reference_times(rec):
    r = evaluate(rec, truth_estimate(rec), skip=10.0)
    assert r.pos_rms_mm < 0.01 and r.rel_rms_deg < 0.01 and r.glob_rms_deg < 0.01
    assert r.n_reference == 2000  # 100 Hz reference from 10 s to 30 s
    assert r.skip_s == 10.0


def test_constant_position_offset_gives_its_norm(rec):
    est = truth_estimate(rec)
    est.p_tb = est.p_tb + [0.003, 0.0, -0.004]  # 5 mm
    r = evaluate(rec, est)
    assert r.pos_rms_mm == pytest.approx(5.0, abs=0.01)
    assert r.pos_p95_mm == pytest.approx(5.0, abs=0.01)
    assert r.pos_mean_mm == pytest.approx(5.0, abs=0.01)
    assert r.pos_rms_xyz_mm == pytest.approx([3.0, 0.0, 4.0], abs=0.01)


def test_known_rotations_give_their_angles(rec):
    est = truth_estimate(rec)
    d_rel = rotvec_to_quat(np.radians(2.0) * unit([1, 2, -1]))
    d_glob = rotvec_to_quat(np.radians(3.5) * unit([0, 0.3, 1]))
    est.q_bt = quat_mul(est.q_bt, d_rel)      # error on either side has the same angle
    est.q_gb = quat_mul(d_glob, est.q_gb)
    r = evaluate(rec, est)
    assert r.rel_rms_deg == pytest.approx(2.0, abs=0.01)
    assert r.glob_rms_deg == pytest.approx(3.5, abs=0.01)
    assert r.rel_p95_deg == pytest.approx(2.0, abs=0.01)
    assert r.pos_rms_mm < 0.01


def test_p95_of_a_known_error_distribution(rec):
    est = truth_estimate(rec)
    # error growing linearly 0..20 mm along x over the evaluated 20 s: p95 = 19 mm, RMS = 20/sqrt(3)
    est.p_tb[:, 0] += 0.001 * np.clip(est.time - 10.0, 0, None)
    r = evaluate(rec, est, skip=10.0)
    assert r.pos_p95_mm == pytest.approx(19.0, abs=0.05)
    assert r.pos_rms_mm == pytest.approx(20 / np.sqrt(3), abs=0.05)


# --------------------------------------------------------------------------- coverage and interpolation


def test_nan_rows_reduce_coverage_and_are_left_out(rec):
    est = truth_estimate(rec)
    est.p_tb = est.p_tb + [0.005, 0, 0]
    bad = (est.time > 15.0) & (est.time < 20.0)
    est.p_tb[bad] = np.nan
    r = evaluate(rec, est, skip=10.0)
    assert r.coverage == pytest.approx(15.0 / 20.0, abs=0.005)
    assert r.pos_rms_mm == pytest.approx(5.0, abs=0.01)
    assert r.n_covered < r.n_reference


def test_short_estimate_is_not_extrapolated(rec):
    full = truth_estimate(rec)
    keep = full.time <= 20.0
    est = truth_estimate(rec)
    for name in ("time", "p_tb", "v_tb", "q_bt", "q_gb"):
        setattr(est, name, getattr(full, name)[keep])
    r = evaluate(rec, est, skip=10.0)
    assert r.coverage == pytest.approx(0.5, abs=0.005)
    assert r.series.covered[r.series.time > 20.0].sum() == 0
    assert r.pos_rms_mm < 0.01


def test_empty_coverage_gives_none_not_nan(rec):
    est = truth_estimate(rec)
    est.p_tb[:] = np.nan
    d = evaluate(rec, est).to_dict()
    assert d["coverage"] == 0.0 and d["pos_rms_mm"] is None and d["rel_rms_deg"] is None
    json.dumps(d, allow_nan=False)


def test_interpolation_linear_and_slerp():
    t = np.array([0.0, 1.0, 2.0])
    x = np.array([[0.0], [2.0], [np.nan]])
    out = interpolate_linear(t, x, np.array([-0.1, 0.0, 0.25, 1.0, 1.5, 2.1]))[:, 0]
    assert out[2] == pytest.approx(0.5) and out[1] == 0.0 and out[3] == 2.0
    assert np.isnan(out[0]) and np.isnan(out[4]) and np.isnan(out[5])
    q = rotvec_to_quat(np.array([[0, 0, 0.0], [0, 0, 1.0], [0, 0, -2.0]]))
    q[1] *= -1  # the sign of a quaternion must not matter
    mid = interpolate_slerp(t, q, np.array([0.5, 1.5]))
    assert quat_angle(mid[0], rotvec_to_quat(np.array([0, 0, 0.5]))) < 1e-12
    assert quat_angle(mid[1], rotvec_to_quat(np.array([0, 0, -0.5]))) < 1e-12


# --------------------------------------------------------------------------- SNR


def test_snr_below_threshold_fraction_in_either_unit():
    on = lambda t: (t % 4.0) < 1.0  # a quarter of the time magnetometer 0 reads 1.2: 1.58 dB
    for unit_name in ("normalized", "uT"):
        rec = make_recording(duration=20.0, n_mag=2, snr_on=on, unit=unit_name)
        r = evaluate(rec, truth_estimate(rec), skip=4.0)
        assert r.snr_below_fraction == pytest.approx(0.75, abs=0.01)
        assert r.snr_below_fraction_per_mag == pytest.approx([0.75, 1.0], abs=0.01)
        assert r.snr_median_db_per_mag[1] == pytest.approx(0.0, abs=1e-9)


# --------------------------------------------------------------------------- NEES


def test_nees_of_a_correctly_scaled_gaussian_is_about_three(rec):
    rng = np.random.default_rng(3)
    A = rng.normal(size=(3, 3)) * 0.004
    C = A @ A.T + np.eye(3) * 1e-6
    est = truth_estimate(rec)
    est.p_tb = est.p_tb + rng.multivariate_normal(np.zeros(3), C, size=est.time.size)
    est.cov_p_tb = np.broadcast_to(C, (est.time.size, 3, 3)).copy()
    # evaluate on the estimate's own times so that interpolation does not average the noise
    rec_same = make_recording(duration=30.0)
    r = evaluate(rec_same, est)
    lo, hi = r.nees_interval_95
    assert lo < 3.0 < hi
    assert lo <= r.nees_mean <= hi
    assert r.nees_in_interval_fraction == pytest.approx(0.95, abs=0.02)
    est.cov_p_tb *= 4.0  # pessimistic covariance: NEES ~ 0.75, outside the interval
    r4 = evaluate(rec_same, est)
    assert r4.nees_mean == pytest.approx(0.75, abs=0.1) and r4.nees_mean < r4.nees_interval_95[0]


def test_the_nees_interval_widens_with_errors_correlated_in_time(rec):
    # Consistent errors either white or an AR(1) with a 2-s correlation time: the same mean NEES, but
    # the correlated series is worth far fewer independent samples, and a constant error about one.
    from fgtrack.evaluation import effective_samples

    rng = np.random.default_rng(5)
    K = 6000
    white = rng.normal(size=(K, 3))
    assert effective_samples(white) > 0.8 * K
    a = np.exp(-1.0 / 200.0)                     # 2 s at 100 Hz
    ar = np.empty((K, 3))
    ar[0] = rng.normal(size=3)
    for k in range(1, K):
        ar[k] = a * ar[k - 1] + np.sqrt(1 - a * a) * rng.normal(size=3)
    k_ar = effective_samples(ar)
    # exact for an AR(1): tau = 1 + 2 a^2 / (1 - a^2) = 100 samples
    assert 0.5 * K / 100 < k_ar < 2.0 * K / 100, k_ar
    assert effective_samples(np.tile(rng.normal(size=3), (K, 1))) < 3.0
    est = truth_estimate(rec)
    C = np.eye(3) * 1e-6
    est.p_tb = est.p_tb + 1e-3 * ar[: est.time.size]
    est.cov_p_tb = np.broadcast_to(C, (est.time.size, 3, 3)).copy()
    r = evaluate(make_recording(duration=30.0), est)
    lo, hi = r.nees_interval_95_correlated
    lo_w, hi_w = r.nees_interval_95
    assert lo < lo_w and hi > hi_w and lo < 3.0 < hi
    assert r.nees_samples_effective < 0.1 * r.n_covered


def test_no_covariance_no_nees(rec):
    r = evaluate(rec, truth_estimate(rec))
    assert r.nees_mean is None and r.nees_interval_95 is None and r.nees_interval_95_correlated is None


# --------------------------------------------------------------------------- alignment


@pytest.mark.parametrize("offset", [0.137, -0.4123, 0.0071])
def test_time_offset_is_recovered_to_a_fraction_of_a_sample(rec, offset):
    shifted = shift_reference(rec.reference, -offset)  # the reference's clock is behind by `offset`
    rec2 = make_recording(duration=30.0, ref_rate=100.0)
    rec2.reference = shifted
    found = estimate_time_offset(rec2, max_offset=1.0)
    assert found == pytest.approx(offset, abs=1e-3)  # 1 ms at 60 Hz: 1/17 of a sample


def test_time_offset_at_edge_of_search_range_is_an_error(rec):
    rec2 = make_recording(duration=30.0, ref_rate=100.0)
    rec2.reference = shift_reference(rec.reference, 0.8)
    with pytest.raises(InputError, match="edge of the search range"):
        estimate_time_offset(rec2, max_offset=0.3)


def test_rotation_alignment_recovers_frame_rotations_and_evaluation_with_alignment(rec):
    X = rotvec_to_quat(np.array([0.1, -0.2, 0.3]))   # hand reference frame t' w.r.t. sensor frame t
    Y = rotvec_to_quat(np.array([0.0, 0.02, 0.9]))   # reference global frame g' w.r.t. g
    ref = rec.reference
    offset = 0.21
    rec2 = make_recording(duration=30.0, ref_rate=100.0)
    rec2.reference = Reference(time=ref.time - offset, p_tb=ref.p_tb, q_bt=quat_mul(ref.q_bt, X),
                               q_gb=quat_mul(Y, ref.q_gb))
    est = truth_estimate(rec2)
    raw = evaluate(rec2, est)
    assert raw.rel_rms_deg > 5 and raw.glob_rms_deg > 5
    r = evaluate(rec2, est, align_time=True, align_rotation=True)
    assert r.time_offset_s == pytest.approx(offset, abs=1e-3)
    assert quat_angle(np.array(r.rel_alignment_q), X) < np.radians(0.01)
    assert quat_angle(np.array(r.glob_alignment_q), Y) < np.radians(0.01)
    assert r.rel_alignment_deg == pytest.approx(np.degrees(np.linalg.norm([0.1, -0.2, 0.3])), abs=0.01)
    assert r.rel_rms_deg < 0.05 and r.glob_rms_deg < 0.05 and r.pos_rms_mm < 0.1


def test_average_quaternion_is_sign_invariant():
    rng = np.random.default_rng(1)
    q0 = rotvec_to_quat(np.array([0.3, 0.2, -0.1]))
    qs = quat_mul(q0, rotvec_to_quat(rng.normal(scale=0.01, size=(200, 3))))
    flipped = qs.copy()
    flipped[::2] *= -1
    assert quat_angle(average_quaternion(flipped), average_quaternion(qs)) < 1e-9
    assert quat_angle(average_quaternion(flipped), q0) < np.radians(0.5)


# --------------------------------------------------------------------------- serialisation


def test_json_keys_are_stable_and_round_trip(rec):
    r = evaluate(rec, truth_estimate(rec, method="smoother"), align_time=True)
    d = r.to_dict()
    assert list(d) == STABLE_KEYS
    text = json.dumps(d, allow_nan=False)
    back = EvaluationResult.from_dict(json.loads(text))
    assert back == EvaluationResult.from_dict(d)
    assert back.method == "smoother" and back.time_offset_s == pytest.approx(r.time_offset_s)


def test_missing_reference_is_an_input_error(rec):
    rec2 = make_recording(duration=5.0)
    rec2.reference = None
    with pytest.raises(InputError, match="/reference: missing, cannot evaluate"):
        evaluate(rec2, truth_estimate(rec2))


# --------------------------------------------------------------------------- commands


@pytest.fixture
def files(tmp_path):
    from fgtrack.recording import write_estimate, write_recording

    rec = make_recording(duration=15.0, n_mag=2, snr_on=lambda t: (t % 3.0) < 1.0)
    est = truth_estimate(rec)
    est.p_tb = est.p_tb + [0.005, 0, 0]
    paths = {"rec": tmp_path / "rec.h5", "est": tmp_path / "est.h5", "est2": tmp_path / "est2.h5",
             "noref": tmp_path / "noref.h5"}
    write_recording(paths["rec"], rec)
    write_estimate(paths["est"], est)
    est.method = "smoother"
    est.q_bt = quat_mul(est.q_bt, rotvec_to_quat(np.array([0.05, 0, 0])))
    write_estimate(paths["est2"], est)
    rec.reference = None
    write_recording(paths["noref"], rec)
    return {k: str(v) for k, v in paths.items()}


def test_evaluate_cli_json(files, capsys):
    assert main(["evaluate", files["rec"], files["est"], "--skip", "2", "--json"]) == 0
    d = json.loads(capsys.readouterr().out)
    assert list(d) == STABLE_KEYS
    assert d["pos_rms_mm"] == pytest.approx(5.0, abs=0.01)
    assert any("pos" in k and "rms" in k for k in d)
    assert any("rel" in k and "rms" in k for k in d) and any("glob" in k and "rms" in k for k in d)


def test_magnetometer_subset_attribute(files, tmp_path, capsys):
    from fgtrack.evaluation import magnetometers_used
    from fgtrack.recording import read_estimate, write_estimate

    est = read_estimate(files["est"])
    assert magnetometers_used(est, 2) is None
    est.attrs["magnetometers"] = "1"
    assert magnetometers_used(est, 2) == [1]
    est.attrs["magnetometers"] = "0,1"
    assert magnetometers_used(est, 2) is None
    est.attrs["magnetometers"] = "2"
    with pytest.raises(InputError, match="attrs magnetometers"):
        magnetometers_used(est, 2)
    est.attrs["magnetometers"] = "1"  # magnetometer 1 never sees the magnet in these files
    path = str(tmp_path / "one.h5")
    write_estimate(path, est)
    assert main(["evaluate", files["rec"], path, "--skip", "2", "--json"]) == 0
    d = json.loads(capsys.readouterr().out)
    assert d["n_mag"] == 1 and d["snr_below_fraction"] == 1.0


def test_evaluate_cli_table(files, capsys):
    assert main(["evaluate", files["rec"], files["est"], "--skip", "2"]) == 0
    out = capsys.readouterr().out
    assert "position RMS [mm]" in out and "5.0" in out


def test_evaluate_cli_without_reference_exits_2(files, capsys):
    assert main(["evaluate", files["noref"], files["est"]]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1
    assert "/reference: missing, cannot evaluate" in err


def test_plot_cli_writes_png_and_pdf(files, tmp_path, capsys):
    png = tmp_path / "fig.png"
    assert main(["plot", files["rec"], files["est"], files["est2"], "-o", str(png), "--skip", "1"]) == 0
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 20_000
    pdf = tmp_path / "fig.pdf"
    assert main(["plot", files["noref"], files["est"], "-o", str(pdf)]) == 0
    assert pdf.read_bytes()[:5] == b"%PDF-"


def test_plot_cli_rejects_unknown_extension(files, tmp_path, capsys):
    assert main(["plot", files["rec"], files["est"], "-o", str(tmp_path / "fig.jpeg")]) == 2
    assert "unknown figure format" in capsys.readouterr().err


def test_alignment_recovery_on_a_simulated_trial():
    """The simulator's noisy, biased gyroscope and its motion: offset and frame rotations still come back."""
    sim = pytest.importorskip("fgtrack.simulation")
    if not hasattr(sim, "simulate"):
        pytest.skip("the simulator is not there yet")
    from fgtrack.types import Estimate

    rec = sim.simulate(sim.SimulationOptions(condition=3, seed=5, duration=25.0))
    ref = rec.reference
    truth = Estimate(time=ref.time, p_tb=ref.p_tb, v_tb=np.zeros_like(ref.p_tb), q_bt=ref.q_bt, q_gb=ref.q_gb,
                     method="truth", earth_field=np.array([1.0, 0.0, 0.0]))
    X = rotvec_to_quat(np.array([-0.3, 0.1, 0.2]))
    Y = rotvec_to_quat(np.array([0.01, -0.02, 1.2]))
    offset = -0.0837
    rec.reference = Reference(time=ref.time - offset, p_tb=ref.p_tb, q_bt=quat_mul(ref.q_bt, X),
                              q_gb=quat_mul(Y, ref.q_gb))
    r = evaluate(rec, truth, skip=2.0, align_time=True, align_rotation=True)
    assert r.time_offset_s == pytest.approx(offset, abs=2e-3)
    assert quat_angle(np.array(r.rel_alignment_q), X) < np.radians(0.1)
    assert quat_angle(np.array(r.glob_alignment_q), Y) < np.radians(0.1)
    assert r.rel_rms_deg < 0.2 and r.glob_rms_deg < 0.2


def test_gap_oracles_are_exact_on_the_motions_they_model():
    from fgtrack.evaluation import gap_oracle_error_mm

    t = np.arange(0.0, 4.0, 1 / 60)
    ref = _reference_with_positions(t, np.stack([0.1 + 0.02 * t**2, 0.05 * t, np.full_like(t, -0.2)], axis=1))
    inside = (t >= 1.0) & (t < 3.0)
    # Quadratic motion: central differences give its exact velocity, and a cubic Hermite reproduces it.
    e = gap_oracle_error_mm(ref, t, 1.0, 2.0)
    assert np.all(np.isnan(e[~inside]))
    assert np.nanmax(e) < 1e-9
    # Holding the start: the error is the distance travelled since the last sample before the gap.
    held = gap_oracle_error_mm(ref, t, 1.0, 2.0, causal=True)
    i0 = np.searchsorted(t, 1.0) - 1
    np.testing.assert_allclose(held[inside], 1e3 * np.linalg.norm(ref.p_tb[inside] - ref.p_tb[i0], axis=1))
    with pytest.raises(InputError, match="gap"):
        gap_oracle_error_mm(ref, t, 3.0, 2.0)


def _reference_with_positions(t, p):
    q = np.tile([1.0, 0.0, 0.0, 0.0], (t.size, 1))
    return Reference(time=t, p_tb=p, q_bt=q, q_gb=q.copy())
