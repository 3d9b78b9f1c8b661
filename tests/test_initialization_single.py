"""One magnetometer (the paper's L = 1 case): why one sample cannot locate the magnet, and the window that can.

On ideal data (every error effect off) the single-sample pose family
(:func:`fgtrack.initialization.pose_candidates`) contains the true pose but
also others far from it; the bank of filters of :mod:`fgtrack.acquisition`
singles the true one out over the following samples, so that the EKF with
magnetometer 0 alone locks on to the magnet.
"""

import numpy as np
import pytest

from fgtrack.acquisition import HypothesisBank
from fgtrack.ekf import EkfOptions, ErrorStateEkf, _run, run_ekf
from fgtrack.initialization import InitOptions, PoseFit, pose_candidates
from fgtrack.models.magnetic import MagneticParams, earth_field_reading, magnetometer_model
from fgtrack.models.noise import NoiseParameters, magnetometer_sigma
from fgtrack.rotations import log_so3, quat_to_rot
from fgtrack.simulation import SimulationOptions, simulate


@pytest.fixture(scope="module")
def ideal_condition1():
    """An ideal 30 s reaching trial: the hand starts out of the magnetometers' reach and comes close."""
    return simulate(SimulationOptions(condition=1, seed=0, duration=30.0, ideal=True))


def _true_fit(rec, k):
    """The pose fit of magnetometer 0's sample k with the true orientations and earth field."""
    r1 = rec.select_magnetometers([0])
    ref = r1.reference
    R_gb, R_bt = quat_to_rot(ref.q_gb[k]), quat_to_rot(ref.q_bt[k])
    B_b = R_gb.T @ ref.extra["earth_field"][k]
    fit = PoseFit(r1.mag[k], np.isfinite(r1.mag[k]), R_gb, R_gb @ R_bt, MagneticParams.from_setup(r1.setup),
                  NoiseParameters(), 1.0 / r1.setup.earth_field_uT, B_b=B_b)
    return fit, ref.p_tb[k], R_bt


def _strongest_sample(rec):
    """The sample where the magnet's field at magnetometer 0 is largest (reading minus the true earth field)."""
    ref = rec.reference
    R_gb = np.array([quat_to_rot(q) for q in ref.q_gb])
    B_b = np.einsum("nji,nj->ni", R_gb, ref.extra["earth_field"])
    return int(np.nanargmax(np.linalg.norm(rec.mag[:, 0] - B_b, axis=1)))


def test_one_sample_leaves_distinct_poses_and_contains_the_truth(ideal_condition1):
    rec = ideal_condition1
    k = _strongest_sample(rec)
    fit, p_true, R_true = _true_fit(rec, k)
    cands = pose_candidates(fit, InitOptions())
    assert cands
    err = np.array([np.linalg.norm(c.p_tb - p_true) for c in cands])
    # The truth is one of the explanations (ideal data: only the dipole approximation of the
    # cylinder's field and the heading grid, at the truth here, separate them) ...
    assert err.min() < 0.005
    angle = np.degrees(np.linalg.norm(log_so3(R_true.T @ cands[int(err.argmin())].R_bt)))
    assert angle < 1.0
    # ... but far from the only one: the sample alone cannot tell where the magnet is.
    assert err.max() > 0.1
    for c in cands:
        # Every candidate explains the sample (checked with the model itself, at its own R_bt).
        y = magnetometer_model(c.p_tb, c.R_bt, np.eye(3), fit.B_b, fit.params)
        earth = earth_field_reading(np.eye(3), fit.B_b, fit.params)
        sig = magnetometer_sigma(earth, y - earth, fit.noise, fit.unit_per_uT)
        assert np.sum(((fit.y - y) / sig[:, None]) ** 2) < 20.0
        # Each candidate's covariance is a proper one, wide along the unresolved family.
        w = np.linalg.eigvalsh(c.cov_pose)
        assert w.min() > 0 and np.sqrt(w.max()) > 0.01


def test_candidate_covariance_grows_with_earth_field_uncertainty(ideal_condition1):
    rec = ideal_condition1
    fit, p_true, _ = _true_fit(rec, _strongest_sample(rec))
    tight = pose_candidates(fit, InitOptions())
    loose = pose_candidates(fit, InitOptions(), cov_B_b=0.05**2 * np.eye(3))
    best_t = min(tight, key=lambda c: np.linalg.norm(c.p_tb - p_true))
    best_l = min(loose, key=lambda c: np.linalg.norm(c.p_tb - p_true))
    assert np.allclose(best_t.p_tb, best_l.p_tb, atol=1e-6)
    assert np.trace(best_l.cov_pose[:3, :3]) > np.trace(best_t.cov_pose[:3, :3])


def test_single_magnetometer_ekf_locks_on_over_a_window(ideal_condition1):
    rec = ideal_condition1
    est = run_ekf(rec, EkfOptions(magnetometers=[0]))
    lost = est.extra["lost"].astype(bool)
    t = rec.time
    # No single sample locates the magnet: the filter starts without a fix, holding the position ...
    assert lost[0]
    assert np.all(est.p_tb[lost] == est.p_tb[0])
    # ... and gets one once the hand has come close and moved, and keeps it.
    assert not lost[t >= 15.0].any()
    err = np.linalg.norm(est.p_tb - rec.reference.p_tb, axis=1)
    assert np.sqrt(np.mean(err[t >= 15.0] ** 2)) < 0.01


def test_bank_adopts_the_true_pose_among_wrong_ones(ideal_condition1, monkeypatch):
    """The bank's choice, not a lucky single candidate: record what it adopts."""
    rec = ideal_condition1
    adopted = []
    step = HypothesisBank.step

    def spy(self, k):
        res = step(self, k)
        if res not in (None, False):
            adopted.append((k, len(self.hyps), res.x[0:3].copy()))
        return res

    monkeypatch.setattr(HypothesisBank, "step", spy)
    run_ekf(rec, EkfOptions(magnetometers=[0]))
    assert adopted
    k, n_hyps, p = adopted[0]
    assert n_hyps > 1
    assert np.linalg.norm(p - rec.reference.p_tb[k]) < 0.02


def test_single_magnetometer_tracks_once_started_at_the_truth():
    """Tracking itself works with one magnetometer, even with the hand still relative to the trunk
    (condition 2, where no window can locate the magnet): what fails without the truth is the start."""
    rec = simulate(SimulationOptions(condition=2, seed=0, duration=20.0, ideal=True)).select_magnetometers([0])
    ekf = ErrorStateEkf(rec, EkfOptions())
    ref = rec.reference
    ekf.start_at(ref.p_tb[0], ref.extra["v_tb"][0], quat_to_rot(ref.q_bt[0]), quat_to_rot(ref.q_gb[0]),
                 0.005, np.deg2rad(2.0), B_g=ref.extra["earth_field"][0])
    est = _run(ekf, rec)
    err = np.linalg.norm(est.p_tb - ref.p_tb, axis=1)
    assert np.sqrt(np.mean(err**2)) < 0.015
    # ... and the gate does not shut the single magnetometer out.
    assert np.mean(est.extra["mag_status"][:, 0] == 1) > 0.95
