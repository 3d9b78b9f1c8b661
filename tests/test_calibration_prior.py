"""Calibration carried over from an earlier trial of the same setup (fgtrack.smoother.calibration.CalibrationPrior)."""

from __future__ import annotations

import gtsam
import numpy as np
import pytest

from factors import keys
from factors.calibration import CalibrationLayout, insert_initial, prior_factors
from fgtrack.smoother.calibration import CalibrationPrior, setup_sigmas
from fgtrack.cli import main
from fgtrack.errors import InputError
from fgtrack.simulation import SimulationOptions, simulate


def _prior(L=4, rng=None):
    rng = rng or np.random.default_rng(0)
    return CalibrationPrior(
        moment_scale=1.02, moment_scale_sigma=0.004,
        magnet_position=np.array([0.03, 0.01, -0.004]), magnet_position_sigma=np.array([3e-4, 4e-4, 5e-4]),
        mag_position=rng.normal(size=(L, 3)) * 0.1, mag_position_sigma=np.full((L, 3), 2e-4),
        mag_gain=np.eye(3) + rng.normal(size=(L, 3, 3)) * 0.003, mag_gain_sigma=np.full((L, 3, 3), 5e-4))


def test_lab_seed_keeps_the_lab_and_changes_the_movement():
    a = simulate(SimulationOptions(condition=3, seed=1, duration=3.0, lab_seed=7))
    b = simulate(SimulationOptions(condition=2, seed=2, duration=3.0, lab_seed=7))
    c = simulate(SimulationOptions(condition=3, seed=1, duration=3.0, lab_seed=8))
    np.testing.assert_array_equal(a.reference.extra["mag_calibration"], b.reference.extra["mag_calibration"])
    np.testing.assert_array_equal(a.setup.mag_position, b.setup.mag_position)
    np.testing.assert_array_equal(a.setup.magnet_moment, b.setup.magnet_moment)
    assert not np.array_equal(a.setup.magnet_position, c.setup.magnet_position)
    np.testing.assert_array_equal(a.reference.p_tb, c.reference.p_tb)   # same seed: the same movement
    with pytest.raises(InputError, match="lab_seed"):
        simulate(SimulationOptions(condition=1, seed=0, duration=1.0, lab_seed=-1))


def test_prior_factors_centre_on_the_carried_over_values_with_their_sigmas():
    rec = simulate(SimulationOptions(condition=1, seed=0, duration=1.0))
    prior = _prior(rec.setup.n_mag)
    layout = CalibrationLayout(scale=True, magnet=True, positions=True, maps=True)
    values = gtsam.Values()
    insert_initial(values, rec.setup, layout, prior)
    graph = prior_factors(rec.setup, layout, setup_sigmas(rec.setup), prior)
    assert graph.error(values) == pytest.approx(0.0, abs=1e-20)
    # One sigma off in one entry of each group: the cost is 1/2 per group.
    for key, index, sigma in ((keys.MOMENT_SCALE, 0, 0.004), (keys.MAGNET_OFFSET, 2, 5e-4),
                              (keys.mag_position(1), 0, 2e-4), (keys.mag_calibration(2), 4, 5e-4)):
        moved = gtsam.Values(values)
        v = np.array(values.atVector(key))
        v[index] += sigma
        moved.update(key, v)
        assert graph.error(moved) == pytest.approx(0.5, rel=1e-9)
    np.testing.assert_allclose(values.atVector(keys.mag_calibration(3)).reshape(3, 3), prior.mag_gain[3] - np.eye(3))


def test_prior_from_an_estimate_needs_calibration_with_sigmas():
    extra = {"calibration/moment_scale": np.array(1.01), "calibration_sigma/moment_scale": np.array([0.01]),
             "calibration/mag_gain": np.eye(3)[None].repeat(2, 0)}
    prior = CalibrationPrior.from_extra(extra)
    assert prior.moment_scale == 1.01 and prior.moment_scale_sigma == 0.01 and prior.mag_gain is None
    with pytest.raises(InputError, match="no calibration"):
        CalibrationPrior.from_extra({"calibration/moment_scale": np.array(1.0)})
    with pytest.raises(InputError, match="calibration_sigma/moment_scale"):
        CalibrationPrior.from_extra({"calibration/moment_scale": np.array(1.0),
                                     "calibration_sigma/moment_scale": np.array(0.0)})
    with pytest.raises(InputError, match="mag_position has shape"):
        _prior(L=3).check(4)
    assert _prior(L=4).select([0, 2]).mag_gain.shape == (2, 3, 3)


def test_the_true_calibration_carried_over_fixes_condition_2():
    # With the hand still relative to the trunk, the residual maps' action on the vertical field
    # is indistinguishable from magnet position (docs/calibration-observability.md); the true
    # calibration as a tight prior removes that.
    from fgtrack.ekf import run_ekf
    from fgtrack.evaluation import evaluate
    from fgtrack.smoother import SmootherOptions, run_smoother

    from fgtrack.rotations import quat_to_rot

    rec = simulate(SimulationOptions(condition=2, seed=4, duration=25.0))
    true = rec.reference.setup
    L = rec.setup.n_mag
    # The model's map A_l acts on R_bl^T B with the file's R_bl; the simulator's on the true one's.
    maps = np.stack([rec.reference.extra["mag_calibration"][l] @ quat_to_rot(true.mag_orientation[l]).T
                     @ quat_to_rot(rec.setup.mag_orientation[l]) for l in range(L)])
    prior = CalibrationPrior(
        moment_scale=float(np.linalg.norm(true.magnet_moment) / np.linalg.norm(rec.setup.magnet_moment)),
        moment_scale_sigma=0.002, magnet_position=true.magnet_position, magnet_position_sigma=np.full(3, 2e-4),
        mag_position=true.mag_position, mag_position_sigma=np.full((L, 3), 2e-4),
        mag_gain=maps, mag_gain_sigma=np.full((L, 3, 3), 3e-4))
    ekf = run_ekf(rec)
    plain = evaluate(rec, run_smoother(rec, initial=ekf), skip=10.0).pos_rms_mm
    carried = evaluate(rec, run_smoother(rec, SmootherOptions(calibration_prior=prior), initial=ekf),
                       skip=10.0).pos_rms_mm
    assert carried < 2.5 and carried < 0.5 * plain, (carried, plain)


def test_cli_refuses_an_estimate_without_calibration_sigma(tmp_path, capsys):
    rec_path, est_path = tmp_path / "rec.h5", tmp_path / "ekf.h5"
    assert main(["simulate", "--condition", "1", "--seed", "0", "--duration", "3", "-o", str(rec_path)]) == 0
    assert main(["filter", str(rec_path), "-o", str(est_path)]) == 0
    capsys.readouterr()
    out = tmp_path / "s.h5"
    assert main(["smooth", str(rec_path), "-o", str(out), "--calibration-from", str(est_path)]) == 2
    err = capsys.readouterr().err
    assert "calibration_sigma" in err and not out.exists()
