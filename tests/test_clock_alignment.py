"""Board clock and frame alignment from dB/dt = -w x B (fgtrack.clock_alignment)."""

from __future__ import annotations

import numpy as np
import pytest
from alignment_errors import axis_errors

from fgtrack.clock_alignment import AlignmentOptions, align_board
from fgtrack.errors import InputError
from fgtrack.rotations import quat_angle
from fgtrack.simulation.calibration_motion import CalibrationTrialOptions, simulate_calibration_trial


@pytest.fixture(scope="module")
def long_trial():
    """Five and a half minutes of a board turned in all directions (no hard/soft iron: calibrated)."""
    return simulate_calibration_trial(CalibrationTrialOptions(duration=310.0, rate=20.0, seed=5, scale_sigma=0.0,
                                                              misalignment_deg=0.0, offset_uT=0.0))


def test_offset_drift_and_rotation_of_a_long_log(long_trial):
    rec = long_trial
    offset, drift = 0.73, 40e-6                      # t_base = tau (1 + drift) + offset
    tau = (rec.time - offset) / (1.0 + drift)
    a = align_board(rec.time, rec.base_gyr, tau, rec.mag)
    assert a.drift_sigma > 0, "a log longer than drift_min_duration estimates the drift"
    assert abs(a.drift - drift) < 5e-6 and abs(a.drift - drift) < 4 * a.drift_sigma
    err = a.to_base_time(tau) - rec.time
    assert np.max(np.abs(err)) < 1e-3
    # Turned in all directions, the gyroscope alone fixes each rotation (no reference magnetometer needed).
    q_err = np.rad2deg(quat_angle(a.q_bl, rec.reference.setup.mag_orientation))
    assert np.all(q_err < 0.1), q_err


def test_no_rotation_refused(long_trial):
    rec = long_trial
    still = np.zeros_like(rec.base_gyr)
    with pytest.raises(InputError, match="the trunk turned only 0 deg"):
        align_board(rec.time[:800], still[:800], rec.time[:800], rec.mag[:800],
                    AlignmentOptions(estimate_offset=False))


def test_offset_outside_the_search_range_refused(long_trial):
    rec = long_trial
    n = 1200
    with pytest.raises(InputError, match="edge of the search range|do not overlap"):
        align_board(rec.time[:n], rec.base_gyr[:n], rec.time[:n] - 5.0, rec.mag[:n], AlignmentOptions(max_offset=1.0))


@pytest.fixture(scope="module")
def seated_in_gradient():
    """60 s of seated trunk turning (condition 2) in the simulator's 0.3 uT/m earth-field gradient."""
    from fgtrack.simulation import SimulationOptions, simulate
    from fgtrack.simulation.sensors import MagnetometerErrorOptions

    mag = MagnetometerErrorOptions(scale_sigma=0.0, cross_axis_sigma=0.0, gradient_uT_per_m=0.3)
    return simulate(SimulationOptions(condition=2, seed=3, duration=60.0, rate=60.0, mag_unit="uT", magnetometer=mag))


def test_a_field_gradient_is_within_the_reported_uncertainty(seated_in_gradient):
    """Magnetometers 20 cm from the base IMU's see the gradient turn with the trunk: a bias about the
    turn axis that a seated turn cannot separate from q_bl. Taken as a uniform field, the error about
    that axis is many reported sigma; with the gradient's prior in the uncertainty, each axis's error is
    within 3 sigma."""
    rec = seated_in_gradient
    setup, truth = rec.setup, rec.reference.setup.mag_orientation[1:]

    def align(gradient_sigma):
        return align_board(rec.time, rec.base_gyr, rec.time, rec.mag[:, 1:],
                           AlignmentOptions(estimate_offset=False, gradient_sigma=gradient_sigma),
                           reference_mag=rec.mag[:, 0], reference_q_bl=setup.mag_orientation[0],
                           positions=setup.mag_position[1:], reference_position=setup.mag_position[0])

    uniform, with_gradient = align(0.0), align(AlignmentOptions().gradient_sigma)
    np.testing.assert_allclose(with_gradient.q_bl, uniform.q_bl, atol=1e-12)  # the estimate itself is the same
    err = np.abs(axis_errors(uniform.q_bl, truth))
    assert np.any(err > 3 * uniform.q_bl_sigma), (np.rad2deg(err), np.rad2deg(uniform.q_bl_sigma))
    assert np.all(err < 3 * with_gradient.q_bl_sigma), (np.rad2deg(err), np.rad2deg(with_gradient.q_bl_sigma))
    assert np.all(with_gradient.q_bl_sigma >= uniform.q_bl_sigma)
