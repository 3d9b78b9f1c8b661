"""The unit check on real-looking data: refusals where a value cannot be its unit, warnings where unusual."""

from __future__ import annotations

import dataclasses
import warnings

import numpy as np
import pytest

from fgtrack.cli import main
from fgtrack.errors import InputError
from fgtrack.plausibility import GYR_FULL_SCALE, UnitWarning, check_units, gyro_scale, unit_findings
from fgtrack.recording import read_recording, write_recording
from fgtrack.simulation import SimulationOptions, simulate_trunk_only


@pytest.fixture(scope="module")
def trunk():
    """A 9-axis IMU on a turning trunk (median rate 0.67 rad/s), 2000/7 Hz, realistic errors, uT."""
    return simulate_trunk_only(SimulationOptions(condition=2, seed=0, duration=20, rate=2000 / 7, n_mag=1,
                                                 mag_unit="uT"))


def faster(rec, factor):
    """The same orientations traversed ``factor`` times as fast: time / factor, rates * factor."""
    return dataclasses.replace(rec, time=rec.time / factor, base_gyr=rec.base_gyr * factor)


def in_deg(rec):
    return dataclasses.replace(rec, base_gyr=np.rad2deg(rec.base_gyr))


def random_gyro(rec, scale, seed):
    """Rates unrelated to the motion (same missing rows)."""
    gyr = np.random.default_rng(seed).normal(scale=scale, size=rec.base_gyr.shape)
    return dataclasses.replace(rec, base_gyr=np.where(np.isnan(rec.base_gyr), np.nan, gyr))


def median_rate(rec):
    return float(np.nanmedian(np.linalg.norm(rec.base_gyr, axis=1)))


def test_gyro_scale_is_one_in_rad_per_s_and_pi_over_180_in_deg_per_s(trunk):
    directions = [(trunk.base_acc, np.eye(3)), (trunk.mag[:, 0], np.eye(3))]
    assert gyro_scale(trunk.time, trunk.base_gyr, directions) == pytest.approx(1.0, rel=0.1)
    assert gyro_scale(trunk.time, np.rad2deg(trunk.base_gyr), directions) == pytest.approx(np.pi / 180, rel=0.1)


def test_a_fast_turning_board_in_rad_per_s_passes_silently(trunk):
    fast = faster(trunk, 8.0)
    assert median_rate(fast) > 5.0
    found = unit_findings(fast)
    assert found.refusals == [] and found.warnings == []
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        check_units(fast)


def test_deg_per_s_below_full_scale_is_refused_on_the_turn_rate_evidence(trunk):
    slow_deg = in_deg(faster(trunk, 0.5))
    assert 3.0 < median_rate(slow_deg) < GYR_FULL_SCALE
    with pytest.raises(InputError, match=r"^/base/gyr: median rate .* directions turn at 0\.01\d+ times") as err:
        check_units(slow_deg)
    assert "recorded in deg/s" in str(err.value)


def test_deg_per_s_above_full_scale_is_refused(trunk):
    with pytest.raises(InputError, match=r"^/base/gyr: median rate .* above the full-scale range"):
        check_units(in_deg(faster(trunk, 8.0)))


def test_a_high_rate_the_directions_do_not_confirm_is_a_warning(trunk):
    odd = random_gyro(trunk, 4.0, seed=0)
    found = unit_findings(odd)
    assert found.refusals == []
    assert len(found.warnings) == 1
    assert found.warnings[0].startswith("/base/gyr: median rate") and "times the gyroscope's rate" in found.warnings[0]
    with pytest.warns(UnitWarning, match="/base/gyr: median rate"):
        check_units(odd)


@pytest.mark.parametrize("factor, refused", [(1 / 9.81, True), (0.23, True), (0.4, False), (2.5, False), (5.0, True)])
def test_accelerometer_norm(trunk, factor, refused):
    rec = dataclasses.replace(trunk, base_acc=trunk.base_acc * factor)
    found = unit_findings(rec)
    if refused:
        assert found.refusals and found.refusals[0].startswith("/base/acc: median norm")
        assert ("in g" in found.refusals[0]) == (factor < 0.15)
    else:
        assert found.refusals == [] and found.warnings[0].startswith("/base/acc: median norm")


def test_magnetometer_levels(trunk):
    # A magnet fixed near the magnetometer: 4x the earth field, unusual but possible.
    offset = dataclasses.replace(trunk, mag=trunk.mag + [0.0, 0.0, 190.0])
    found = unit_findings(offset)
    assert found.refusals == [] and found.warnings[0].startswith("/mag: median field")
    normalized_as_uT = dataclasses.replace(trunk, mag=trunk.mag / trunk.setup.earth_field_uT)
    assert "look normalized but are labelled 'uT'" in unit_findings(normalized_as_uT).refusals[0]


def test_cli_warns_in_one_line_refuses_with_exit_2_and_the_flag_turns_the_check_off(trunk, tmp_path, capsys):
    odd = random_gyro(trunk, 4.0, seed=1)
    write_recording(tmp_path / "odd.h5", odd)
    write_recording(tmp_path / "deg.h5", in_deg(faster(trunk, 0.5)))
    assert main(["info", str(tmp_path / "odd.h5")]) == 0
    err = capsys.readouterr().err
    assert err.startswith("fgtrack info: warning: /base/gyr: median rate") and err.count("\n") == 1
    assert main(["info", str(tmp_path / "deg.h5")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("fgtrack info: error: /base/gyr:") and err.count("\n") == 1
    for name in ("odd.h5", "deg.h5"):
        assert main(["info", "--no-unit-check", str(tmp_path / name)]) == 0
        assert capsys.readouterr().err == ""
    read_recording(tmp_path / "deg.h5", check_units=False)
    with pytest.raises(InputError, match="recorded in deg/s"):
        read_recording(tmp_path / "deg.h5")
