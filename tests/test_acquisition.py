"""Acquisition with two or more magnetometers: when one sample is ambiguous, and the bank that decides.

A far magnet's field is nearly the same at every magnetometer of the board, so
one sample fixes its distance and direction only loosely (a long valley of
nearly equal cost, and the dipole's mirror image through the board).
:func:`fgtrack.initialization.solve_pose_fit` then returns the alternatives
the sample leaves open, and the filter runs them as a bank of hypotheses
beside its own fix (:mod:`fgtrack.acquisition`), adopting one only if it
explains the following samples clearly better.
"""

import dataclasses
import importlib.util
import pathlib
import sys

import numpy as np
import pytest

from fgtrack.acquisition import HypothesisBank
from fgtrack.ekf import EkfOptions, ErrorStateEkf, P_TB, StateLayout, run_ekf
from fgtrack.initialization import Candidate, InitOptions, PoseFit, solve_pose_fit
from fgtrack.models.magnetic import MagneticParams, earth_field_reading, magnetometer_model
from fgtrack.models.noise import NoiseParameters, magnetometer_sigma
from fgtrack.rotations import exp_so3, quat_to_rot
from fgtrack.simulation import SimulationOptions, simulate


@pytest.fixture(scope="module")
def board():
    """The simulator's four-magnetometer setup, its readings in uT."""
    rec = simulate(SimulationOptions(condition=1, seed=0, duration=1.0, ideal=True))
    return MagneticParams.from_setup(rec.setup), 1.0 / rec.setup.earth_field_uT


def _fit(params, unit, p_true, rng):
    """A pose fit of one noisy sample with the magnet at ``p_true``, earth field free (as at the start)."""
    R_bt = exp_so3(np.array([0.2, -0.1, 0.7]))
    B_b = np.array([0.6, 0.1, -0.79])                   # earth field (normalized units), frame b
    noise = NoiseParameters()
    y = magnetometer_model(p_true, R_bt, np.eye(3), B_b, params)
    earth = earth_field_reading(np.eye(3), B_b, params)
    # errors as large as the fit assumes (sensor noise and model errors), so that its covariance is the truth's
    y = y + rng.normal(0.0, 1.0, y.shape) * magnetometer_sigma(earth, y - earth, noise, unit)[:, None]
    # The inclinations are known (R_ref_t carries R_bt's tilt): the fit frees the heading about the vertical.
    return PoseFit(y, np.ones_like(y, dtype=bool), np.eye(3), R_bt, params, noise, unit)


def _cost(fit, p, R_bt, B_b):
    y = magnetometer_model(p, R_bt, np.eye(3), B_b, fit.params)
    earth = earth_field_reading(np.eye(3), B_b, fit.params)
    sig = magnetometer_sigma(earth, y - earth, fit.noise, fit.unit_per_uT)
    return float(np.sum(((fit.y - y) / sig[:, None]) ** 2))


def test_a_near_magnet_is_unambiguous(board):
    params, unit = board
    rng = np.random.default_rng(0)
    p_true = params.mag_position.mean(axis=0) + np.array([0.12, 0.05, -0.04])
    res = solve_pose_fit(_fit(params, unit, p_true, rng))
    assert res.found(InitOptions())
    sigma = np.sqrt(np.linalg.eigvalsh(res.cov_pose[:3, :3])[-1])
    assert sigma < InitOptions().acquisition_cluster_radius
    assert np.linalg.norm(res.p_tb - p_true) < 3.0 * sigma
    assert res.alternatives == []


def test_a_far_magnet_leaves_its_profile_open(board):
    params, unit = board
    o = InitOptions()
    centre = params.mag_position.mean(axis=0)
    direction = np.array([0.6, 0.5, -0.62]) / np.linalg.norm([0.6, 0.5, -0.62])
    p_true = centre + 0.35 * direction                 # about 15 sigma of detection
    n_loose = 0
    for seed in range(12):
        fit = _fit(params, unit, p_true, np.random.default_rng(seed))
        res = solve_pose_fit(fit, o)
        assert res.found(o)
        w, V = np.linalg.eigh(res.cov_pose[:3, :3])
        sigma, v = np.sqrt(w[-1]), V[:, -1]
        if sigma <= o.acquisition_cluster_radius:           # tight enough on this draw: no profile
            assert all(c.cost >= res.cost for c in res.alternatives)
            continue
        assert res.alternatives
        for c in res.alternatives:
            # every alternative explains the sample within the bank's margin, with its own earth field
            assert c.B_b is not None
            assert c.cost <= res.cost + o.acquisition_prune_margin + 1e-9
            assert abs(_cost(fit, c.p_tb, c.R_bt, c.B_b) - c.cost) < 1e-6 * max(1.0, c.cost)
            assert np.all(np.linalg.eigvalsh(c.cov_pose) > 0)
            assert c.pose_per_calibration.shape == (6, 12 * params.n_mag + 4)
        # the profile points one sigma either side, on the line through the fit (held to 1 mm)
        along = [float(v @ (c.p_tb - res.p_tb)) / sigma for c in res.alternatives]
        for a in (-1.0, 1.0):
            assert min(abs(x - a) for x in along) < 0.001 / sigma, (a, along)
        # ... and dearer than the fit: the cost it returns is the minimum
        assert min(c.cost for c in res.alternatives) >= res.cost - 1e-9
        n_loose += 1
    assert n_loose >= 8


def test_a_sample_with_clipped_axes_leaves_no_alternatives(board):
    # Clipping means the magnet is close to the board; the one-sided costs of the clipped axes under the
    # dipole model are no measure of the alternatives there.
    params, unit = board
    p_true = params.mag_position.mean(axis=0) + 0.35 * np.array([0.6, 0.5, -0.62]) / np.linalg.norm([0.6, 0.5, -0.62])
    fit = _fit(params, unit, p_true, np.random.default_rng(1))
    assert solve_pose_fit(fit).alternatives
    limit = float(np.abs(fit.y).max()) * 0.999
    saturated = np.where(np.abs(fit.y) >= limit, np.sign(fit.y), 0).astype(int)
    clipped = dataclasses.replace(fit, valid=fit.valid & (saturated == 0), saturated=saturated, limit=limit)
    assert saturated.any() and solve_pose_fit(clipped).alternatives == []


def _run_to(ekf, k0, k1):
    for k in range(k0, k1 + 1):
        if k:
            ekf.propagate(k)
        ekf.update(k)


@pytest.fixture(scope="module")
def trial():
    return simulate(SimulationOptions(condition=3, seed=1, duration=20.0))


def _candidate(p, R_bt, sigma=0.01):
    return Candidate(p, R_bt, 0.0, np.diag([sigma**2] * 3 + [np.deg2rad(3.0) ** 2] * 3))


def _filter_before_update(rec, k):
    """A filter on ``rec`` through sample k-1 and k's time update, and the true R_bt at k."""
    ekf = ErrorStateEkf(rec, EkfOptions())
    _run_to(ekf, 0, k - 1)
    ekf.propagate(k)
    return ekf, quat_to_rot(rec.reference.q_bt[k])


_K, _WINDOW = 300, 4 * 60
_OFF = np.array([0.08, -0.05, 0.0])


def test_the_bank_replaces_a_wrong_fix_by_the_alternative_the_window_confirms(trial):
    ref = trial.reference
    ekf, R_bt = _filter_before_update(trial, _K)
    ekf.reset_pose(ref.p_tb[_K] + _OFF, R_bt, np.diag([0.01**2] * 3 + [np.deg2rad(3.0) ** 2] * 3))
    bank = ekf.bank = HypothesisBank(ekf, _K, [_candidate(ref.p_tb[_K], R_bt)], keep_main=True)
    adopted = []
    adopt = ekf.adopt
    ekf.adopt = lambda h: (adopted.append(h), adopt(h))
    ekf.update(_K)
    _run_to(ekf, _K + 1, _K + _WINDOW)
    assert ekf.bank is None and not ekf.lost
    assert len(adopted) == 1 and adopted[0] is bank.hyps[0]        # the alternative, not the filter's own fix
    assert np.linalg.norm(ekf.x[P_TB] - ref.p_tb[_K + _WINDOW]) < 0.01


def test_the_bank_keeps_a_right_fix_against_a_wrong_alternative(trial):
    ref = trial.reference
    ekf, R_bt = _filter_before_update(trial, _K)
    adopted = []
    ekf.adopt = lambda h: adopted.append(h)            # the filter's own fix must run on
    ekf.bank = HypothesisBank(ekf, _K, [_candidate(ref.p_tb[_K] + _OFF, R_bt)], keep_main=True)
    ekf.update(_K)
    _run_to(ekf, _K + 1, _K + _WINDOW)
    assert ekf.bank is None and not adopted
    assert np.linalg.norm(ekf.x[P_TB] - ref.p_tb[_K + _WINDOW]) < 0.01


def test_a_refuted_fix_is_located_afresh_without_its_bank(trial):
    # The filter's fix absorbed by the calibration (restarted) while its bank runs: the alternatives came
    # from the same sample, so the bank goes too, and a fresh fit of the current readings locates the magnet.
    ref = trial.reference
    ekf, R_bt = _filter_before_update(trial, _K)
    old = ekf.bank = HypothesisBank(ekf, _K, [_candidate(ref.p_tb[_K] + _OFF, R_bt)], keep_main=True)
    ekf.update(_K)
    ms = ekf.layout.moment_scale.start
    i = ms - ekf.layout.cal.start
    ekf.x[ms] = ekf.model.cal_prior[i] + 8.0 * ekf.model.cal_sigma[i]
    ekf.propagate(_K + 1)
    ekf.update(_K + 1)
    assert ekf.n_calibration_restarts == 1 and ekf.bank is not old
    assert not ekf.lost                      # located again at once (with a bank of its own if ambiguous)
    assert np.linalg.norm(ekf.x[P_TB] - ref.p_tb[_K + 1]) < 0.015
    _run_to(ekf, _K + 2, _K + _WINDOW)
    assert not ekf.lost
    assert np.linalg.norm(ekf.x[P_TB] - ref.p_tb[_K + _WINDOW]) < 0.01


def _independent_check():
    path = pathlib.Path(__file__).resolve().parents[1] / "experiments" / "independent_check.py"
    spec = importlib.util.spec_from_file_location("independent_check", path)
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod
    spec.loader.exec_module(mod)
    return mod


@pytest.mark.slow
@pytest.mark.parametrize("scenario, seed", [("uT 50 Hz", 1), ("uT 50 Hz", 2)])
def test_an_ambiguous_first_fix_is_decided_by_the_bank(scenario, seed):
    # The independent simulator's trials whose first fix leaves alternatives of similar cost (a far magnet
    # under a steeper earth field): with the bank 5.7 and 5.6 mm, without it 7.3 and 7.3 mm.
    ic = _independent_check()
    rec, truth = ic.simulate(ic.SCENARIOS[scenario], seed=seed)
    on_est = run_ekf(rec)
    assert on_est.attrs["acquisition_banks"] >= 1
    on = ic.score(rec, on_est, truth)
    off_options = EkfOptions(init=dataclasses.replace(InitOptions(), ambiguous_fit_bank=False))
    off = ic.score(rec, run_ekf(rec, off_options), truth)
    assert on["pos"] < 10.0 and on["pos"] < 0.9 * off["pos"], (on, off)


def test_without_a_fix_the_calibration_is_held():
    # Condition 1 starts with the hand out of reach: no fix, so the readings hold the magnet's field
    # unmodelled; the maps and the moment scale keep their prior values and variances until the fix.
    rec = simulate(SimulationOptions(condition=1, seed=0, duration=12.0))
    runs = {hold: run_ekf(rec, EkfOptions(init=dataclasses.replace(InitOptions(), calibration_hold_lost=hold)))
            for hold in (True, False)}
    lost = runs[True].extra["lost"].astype(bool)
    assert lost[0] and not lost[-1]
    lay = StateLayout(rec.setup.n_mag, True)
    maps = np.arange(lay.cal.start, lay.cal.stop)
    k_fix = int(np.argmin(lost))
    held, free = runs[True].extra["cov_diag"][:, maps], runs[False].extra["cov_diag"][:, maps]
    np.testing.assert_array_equal(held[:k_fix], np.broadcast_to(held[0], held[:k_fix].shape))
    assert np.all(runs[True].extra["moment_scale_series"][:k_fix] == runs[True].extra["moment_scale_series"][0])
    assert np.any(free[k_fix - 1] < 0.999 * free[0])            # free, the lost phase's readings teach the maps
    assert np.any(held[-1] < 0.999 * held[0])                   # after the fix they learn


@pytest.mark.slow
def test_a_far_magnet_seen_without_a_fix_does_not_teach_the_maps():
    # The independent simulator's `far reaches`, seed 0: the hand 40-50 cm from the board for the first
    # seconds, its field in the readings while the filter has no fix. Learned from them, the maps carried
    # the error into a wrong fix that the filter kept (35.8 mm RMS); held meanwhile, 9.6 mm.
    ic = _independent_check()
    rec, truth = ic.simulate(ic.SCENARIOS["far reaches"], seed=0)
    held = ic.score(rec, run_ekf(rec), truth)
    free = ic.score(rec, run_ekf(rec, EkfOptions(init=dataclasses.replace(InitOptions(), calibration_hold_lost=False))),
                    truth)
    assert held["pos"] < 12.0 and free["pos"] > 2.0 * held["pos"], (held, free)
