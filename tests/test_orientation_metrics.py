"""Global orientation metrics of the BROAD paper on trunk-only recordings; scipy slerp and mean."""

from __future__ import annotations

import json

import numpy as np
import pytest

from fgtrack.cli import main
from fgtrack.evaluation import (average_quaternion, evaluate, format_results, interpolate_slerp,
                                orientation_errors_deg)
from fgtrack.recording import write_estimate, write_recording
from fgtrack.rotations import quat_angle, quat_conj, quat_mul, quat_normalize, quat_to_rotvec, rotvec_to_quat
from fgtrack.types import Estimate
from test_trunk_only import trunk_only_recording

N = 300


def about(axis, deg):
    return rotvec_to_quat(np.radians(deg) * np.asarray(axis, dtype=float))


def estimate_of(q_gb, time, method="vqf"):
    return Estimate(time=time, p_tb=None, v_tb=None, q_bt=None, q_gb=q_gb, method=method,
                    earth_field=np.array([20.0, 0.0, -40.0]))


def filled(q):
    return np.where(np.isnan(q), [1.0, 0.0, 0.0, 0.0], q)


def test_heading_and_inclination_of_a_hand_computed_error():
    # q_err = Rz(a) Rx(b): w = cos(a/2)cos(b/2), z = sin(a/2)cos(b/2), so heading a, inclination b,
    # total 2 acos(cos(a/2) cos(b/2)).
    a, b = 12.0, 5.0
    q_ref = about([0.3, -0.5, 0.8], 70.0)
    q_est = quat_mul(quat_mul(about([0, 0, 1], a), about([1, 0, 0], b)), q_ref)
    total, heading, incl = orientation_errors_deg(q_est, q_ref)
    assert heading == pytest.approx(a, abs=1e-9) and incl == pytest.approx(b, abs=1e-9)
    assert total == pytest.approx(np.degrees(2 * np.arccos(np.cos(np.radians(a / 2)) * np.cos(np.radians(b / 2)))),
                                  abs=1e-9)
    assert orientation_errors_deg(-q_est, q_ref)[1] == pytest.approx(a, abs=1e-9)   # sign-invariant


def test_an_error_about_a_horizontal_axis_in_frame_b_is_not_heading():
    # The error is in frame g: a right perturbation about the trunk's own axis is heading only if that axis is up.
    q_ref = about([1, 0, 0], 90.0)                     # trunk x along g's x, trunk z along -y_g
    q_est = quat_mul(q_ref, about([0, 0, 1], 10.0))    # 10 deg about trunk z, i.e. about a horizontal axis
    _, heading, incl = orientation_errors_deg(q_est, q_ref)
    assert heading == pytest.approx(0.0, abs=1e-9) and incl == pytest.approx(10.0, abs=1e-9)


def test_rms_over_valid_samples_with_a_finite_reference():
    rec = trunk_only_recording()
    ref = rec.reference
    n = rec.n
    heading = np.where(np.arange(n) % 2 == 0, 3.0, 4.0)          # RMS sqrt(12.5) over an even count
    q_err = rotvec_to_quat(np.radians(heading)[:, None] * [0.0, 0.0, 1.0])
    q_est = quat_mul(q_err, filled(ref.q_gb))
    q_est[:50] = quat_mul(about([1, 0, 0], 40.0), q_est[:50])   # invalid samples: large errors do not count
    r = evaluate(rec, estimate_of(q_est, rec.time), skip=0.0)
    counted = ref.valid & np.isfinite(ref.q_gb[:, 0])
    assert r.n_reference == int(counted.sum()) == r.n_covered
    expected = np.sqrt(np.mean(heading[counted] ** 2))
    assert r.heading_rms_deg == pytest.approx(expected, abs=1e-9)
    assert r.glob_ori_rms_deg == pytest.approx(expected, abs=1e-9) == r.glob_rms_deg
    assert r.inclination_rms_deg == pytest.approx(0.0, abs=1e-9)
    assert r.pos_rms_mm is None and r.rel_rms_deg is None and r.snr_below_fraction is None
    assert r.snr_below_fraction_per_mag == [] and r.nees_mean is None
    table = format_results({"vqf": r})
    assert "heading RMS [deg]" in table and "position" not in table


def test_evaluate_cli_side_by_side_and_json(tmp_path, capsys):
    rec = trunk_only_recording()
    write_recording(tmp_path / "rec.h5", rec)
    q = filled(rec.reference.q_gb)
    write_estimate(tmp_path / "a.h5", estimate_of(quat_mul(about([0, 0, 1], 2.0), q), rec.time, "vqf"))
    write_estimate(tmp_path / "b.h5", estimate_of(quat_mul(about([0, 1, 0], 1.0), q), rec.time, "ekf"))
    assert main(["evaluate", str(tmp_path / "rec.h5"), str(tmp_path / "a.h5"), str(tmp_path / "b.h5")]) == 0
    out = capsys.readouterr().out
    header = next(line for line in out.splitlines() if "vqf" in line and "ekf" in line)
    assert header.split() == ["vqf", "ekf"]
    heading = next(line for line in out.splitlines() if "heading RMS" in line).split()
    assert heading[-2:] == ["2.00", "0.00"]
    assert main(["evaluate", str(tmp_path / "rec.h5"), str(tmp_path / "a.h5"), str(tmp_path / "b.h5"),
                 "--json"]) == 0
    results = json.loads(capsys.readouterr().out)
    assert [d["method"] for d in results] == ["vqf", "ekf"]
    assert results[0]["heading_rms_deg"] == pytest.approx(2.0, abs=1e-9)
    assert results[1]["inclination_rms_deg"] == pytest.approx(1.0, abs=1e-9)
    assert results[0]["skip_s"] == 0.0          # /reference/valid says what counts: no default skip
    assert main(["evaluate", str(tmp_path / "rec.h5"), str(tmp_path / "a.h5"), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["method"] == "vqf"   # one estimate: one object


def test_plot_of_a_trunk_only_recording(tmp_path, capsys):
    rec = trunk_only_recording()
    write_recording(tmp_path / "rec.h5", rec)
    write_estimate(tmp_path / "a.h5", estimate_of(quat_mul(about([0, 0, 1], 2.0), filled(rec.reference.q_gb)),
                                                  rec.time))
    assert main(["plot", str(tmp_path / "rec.h5"), str(tmp_path / "a.h5"), "-o", str(tmp_path / "f.png")]) == 0
    assert (tmp_path / "f.png").stat().st_size > 10_000
    from fgtrack.plotting import plot_timeseries

    fig = plot_timeseries(rec, [estimate_of(filled(rec.reference.q_gb), rec.time)])
    assert [ax.get_ylabel() for ax in fig.axes[:3]] == ["global orientation error [deg]", "heading error [deg]",
                                                         "inclination error [deg]"]


# --------------------------------------------------------------------------- scipy replacements


def slerp_by_hand(t, q, tq):
    """The former hand-written slerp: q0 Exp(w Log(q0^-1 q1)), exact at the samples."""
    i0 = np.clip(np.searchsorted(t, tq, side="right") - 1, 0, len(t) - 2)
    w = np.clip((tq - t[i0]) / (t[i0 + 1] - t[i0]), 0, 1)
    q0, q1 = q[i0], q[i0 + 1]
    mid = quat_mul(q0, rotvec_to_quat(w[:, None] * quat_to_rotvec(quat_mul(quat_conj(q0), q1))))
    out = np.where(w[:, None] == 0, q0, np.where(w[:, None] == 1, q1, mid))
    out[(tq < t[0]) | (tq > t[-1])] = np.nan
    return out


def mean_by_hand(q):
    """The former hand-written average: the top eigenvector of sum q q^T, w >= 0."""
    return quat_normalize(np.linalg.eigh(q.T @ q)[1][:, -1])


def test_scipy_slerp_gives_the_hand_written_results():
    rng = np.random.default_rng(2)
    t = np.cumsum(rng.uniform(0.005, 0.02, size=200))
    q = rotvec_to_quat(np.cumsum(rng.normal(scale=0.3, size=(200, 3)), axis=0))
    q[::3] *= -1                                                   # signs do not matter
    tq = np.concatenate([rng.uniform(t[0] - 0.1, t[-1] + 0.1, size=500), t[::7]])
    new, old = interpolate_slerp(t, q, tq), slerp_by_hand(t, q, tq)
    np.testing.assert_array_equal(np.isnan(new), np.isnan(old))
    ok = ~np.isnan(old[:, 0])
    np.testing.assert_allclose(new[ok], old[ok], atol=1e-12)
    np.testing.assert_array_equal(interpolate_slerp(t, q, t), q)   # exact at the samples


def test_slerp_is_nan_next_to_a_missing_sample():
    t = np.arange(5.0)
    q = rotvec_to_quat(np.outer(np.arange(5.0), [0.0, 0.0, 0.1]))
    q[2] = np.nan
    out = interpolate_slerp(t, q, np.array([0.5, 1.5, 2.0, 2.5, 3.0, 3.5]))
    assert np.isnan(out[1:4, 0]).all() and np.isfinite(out[[0, 4, 5], 0]).all()


def test_scipy_mean_gives_the_hand_written_average():
    rng = np.random.default_rng(3)
    for spread in (0.01, 0.5):
        q = quat_mul(about([1, 2, 3], 50.0), rotvec_to_quat(rng.normal(scale=spread, size=(300, 3))))
        q[::2] *= -1
        new = average_quaternion(q)
        assert new[0] >= 0
        assert quat_angle(new, mean_by_hand(q)) < 1e-9
        np.testing.assert_allclose(new, mean_by_hand(q), atol=1e-9)


def test_alignment_of_a_trunk_only_reference_uses_the_base_gyroscope():
    import dataclasses

    from fgtrack.simulation import SimulationOptions, simulate_trunk_only

    rec = simulate_trunk_only(SimulationOptions(condition=2, seed=1, duration=20.0, rate=100.0, n_mag=1, ideal=True))
    truth = rec.reference
    Y = about([0, 0, 1], 20.0)                                   # the reference's heading is 20 deg off
    rec.reference = dataclasses.replace(truth, time=truth.time - 0.023, q_gb=quat_mul(Y, truth.q_gb))
    r = evaluate(rec, estimate_of(truth.q_gb, truth.time), skip=1.0, align_time=True, align_rotation=True)
    assert r.time_offset_s == pytest.approx(0.023, abs=2e-3)
    assert r.glob_alignment_deg == pytest.approx(20.0, abs=0.1) and r.rel_alignment_q is None
    assert r.heading_rms_deg < 0.1 and r.inclination_rms_deg < 0.1
