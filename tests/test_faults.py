"""Simulator faults (fgtrack.simulation.faults): each present as specified, files valid, deterministic."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from fgtrack.cli import main
from fgtrack.errors import InputError
from fgtrack.models.constraints import MeasurementVolume
from fgtrack.models.kinematics import integrate
from fgtrack.recording import read_recording, write_recording
from fgtrack.rotations import quat_to_rot, rotation_angle
from fgtrack.simulation import SimulationOptions, simulate
from fgtrack.simulation.faults import FaultOptions
from fgtrack.simulation.sensors import dipole_field_uT

RATE = 60.0
ARRAYS = ("base_acc", "base_gyr", "target_acc", "target_gyr", "mag")


def sim(condition=3, seed=0, duration=20.0, **faults):
    return simulate(SimulationOptions(condition=condition, seed=seed, duration=duration,
                                      faults=FaultOptions(**faults)))


def sim_opts(faults=None, **kw):
    kw = {"condition": 3, "seed": 0, "duration": 20.0, **kw}
    return simulate(SimulationOptions(faults=faults or FaultOptions(), **kw))


def lost(a):
    """(N,) or (N, L) mask of NaN rows."""
    return np.isnan(a).all(axis=-1)


def magnet_distances(rec):
    """(N, L) true distance of the magnet from each magnetometer [m]."""
    ref, s = rec.reference, rec.reference.setup
    magnet = ref.p_tb + quat_to_rot(ref.q_bt) @ s.magnet_position
    return np.linalg.norm(magnet[:, None] - s.mag_position[None], axis=-1)


# --------------------------------------------------------------------------- defaults


def test_faults_are_off_by_default_and_kept_in_ideal_mode():
    assert not FaultOptions().active
    rec = sim(duration=5.0)
    assert not any(k.startswith("fault_") for k in rec.attrs)
    assert "mag_disturbance" not in rec.reference.extra
    opts = SimulationOptions(duration=5.0, faults=FaultOptions(gap=(1.0, 0.5)))
    assert opts.ideal_copy().faults == opts.faults
    ideal = simulate(dataclasses.replace(opts, ideal=True))
    assert lost(ideal.base_gyr).sum() == 30 and ideal.attrs["fault_gap"] == "1.0:0.5"


# --------------------------------------------------------------------------- packet loss


def test_packet_loss_override_loses_the_requested_share_on_top_of_the_default_losses():
    base = sim(1, seed=2, duration=70.0)
    rec = sim(1, seed=2, duration=70.0, packet_loss=0.10)
    units = [lost(rec.base_gyr), lost(rec.target_gyr)] + [lost(rec.mag[:, l]) for l in range(1, 4)]
    shares = np.array([u.mean() for u in units])
    assert np.all((0.06 < shares) & (shares < 0.14)), shares
    assert 0.085 < shares.mean() < 0.115
    # Same burst draws at a higher rate: a superset of the default losses, same values elsewhere.
    for name in ARRAYS:
        a, b = getattr(base, name), getattr(rec, name)
        assert np.all(lost(b)[lost(a)])
        keep = ~lost(b)
        np.testing.assert_array_equal(a[keep], b[keep])
    np.testing.assert_array_equal(lost(rec.base_acc), lost(rec.mag[:, 0]))   # magnetometer 0 is in the base unit
    assert rec.attrs["fault_packet_loss"] == "0.1"
    # Packet loss on an ideal trial is an explicit request, so it happens.
    ideal = simulate(SimulationOptions(condition=1, seed=2, duration=70.0, ideal=True,
                                       faults=FaultOptions(packet_loss=0.05)))
    assert 0.03 < lost(ideal.target_acc).mean() < 0.07


# --------------------------------------------------------------------------- gap


def test_gap_removes_every_unit_for_exactly_the_window():
    base = sim(seed=1)
    rec = sim(seed=1, gap=(8.0, 2.0))
    window = (rec.time >= 8.0) & (rec.time < 10.0)
    assert window.sum() == 120
    for name in ARRAYS:
        a, b = getattr(base, name), getattr(rec, name)
        assert np.all(np.isnan(b[window]))
        out = ~window
        np.testing.assert_array_equal(a[out], b[out])       # NaN where packets were lost anyway
    assert rec.attrs["fault_gap"] == "8.0:2.0"
    np.testing.assert_array_equal(base.reference.p_tb, rec.reference.p_tb)


# --------------------------------------------------------------------------- saturation


@pytest.mark.parametrize("unit, k", [("normalized", 1.0 / 49.0), ("uT", 1.0)])
def test_mag_range_override_clips_like_the_sensor_and_is_written(tmp_path, unit, k):
    free = sim_opts(mag_unit=unit, magnetometer=dataclasses.replace(
        SimulationOptions().magnetometer, range_uT=None))
    rec = sim_opts(FaultOptions(mag_range=50.0), mag_unit=unit)
    limit = rec.setup.mag_range
    assert limit == pytest.approx(50.0 * k) and rec.reference.setup.mag_range == limit
    over = np.abs(free.mag) >= limit
    # 50 uT: just above the earth field's 45 uT vertical part, so axes saturate whenever the magnet is
    # near (measured: 4 % of the axes, at least one axis in 31 % of the samples).
    assert 0.01 < np.nanmean(over) < 0.3
    assert np.mean(over.any(axis=(1, 2))) > 0.15
    assert np.nanmax(np.abs(rec.mag)) == limit
    np.testing.assert_array_equal(rec.mag[over], np.sign(free.mag[over]) * limit)
    under = ~over & np.isfinite(free.mag)
    np.testing.assert_array_equal(rec.mag[under], free.mag[under])
    write_recording(tmp_path / "r.h5", rec)
    back = read_recording(tmp_path / "r.h5")
    assert back.setup.mag_range == limit and back.attrs["fault_mag_range_uT"] == "50.0"


def test_mag_range_override_applies_in_ideal_mode():
    rec = simulate(SimulationOptions(condition=1, seed=0, duration=10.0, ideal=True,
                                     faults=FaultOptions(mag_range=50.0)))
    assert rec.setup.mag_range == pytest.approx(50.0 / 49.0)
    assert np.abs(rec.mag).max() == rec.setup.mag_range


# --------------------------------------------------------------------------- out of reach


@pytest.mark.parametrize("condition", [1, 2, 3])
def test_out_of_reach_takes_the_magnet_far_from_every_magnetometer_and_back(condition):
    start, length = 5.0, 10.0
    opts = FaultOptions(out_of_reach=(start, length))
    base = sim(condition, seed=3)
    rec = sim(condition, seed=3, **dataclasses.asdict(opts))
    t = rec.time
    away = (t >= start + opts.reach_transition) & (t <= start + length - opts.reach_transition)
    d = magnet_distances(rec)
    assert d[away].min() >= opts.reach_distance
    # Far enough that the magnet's field is about the 0.2 uT noise (dipole bound 2 * 0.1 m / d^3).
    m = np.linalg.norm(rec.reference.setup.magnet_moment)
    assert 0.2 * m / d[away].min() ** 3 < 0.35
    assert magnet_distances(base).min() < 0.3                 # the trial has the magnet near otherwise
    # Within an arm's reach: inside the estimators' default measurement volume all along.
    assert MeasurementVolume.around(rec.reference.setup.mag_position, opts.reach_volume).contains(
        rec.reference.p_tb).all()
    # Outside the window the hand follows its plan exactly; the trunk is never affected.
    out = (t < start) | (t > start + length)
    for name in ("p_tb", "q_bt"):
        np.testing.assert_array_equal(getattr(rec.reference, name)[out], getattr(base.reference, name)[out])
    np.testing.assert_array_equal(rec.reference.q_gb, base.reference.q_gb)
    np.testing.assert_array_equal(rec.base_gyr, base.base_gyr)
    assert not np.allclose(rec.reference.p_tb[away], base.reference.p_tb[away])
    # A human move: continuous, not faster than a quick reach.
    v = np.linalg.norm(rec.reference.extra["v_tb"], axis=1)
    assert v.max() < 2.5
    assert np.abs(np.diff(rec.reference.p_tb, axis=0)).max() < 2.5 / RATE
    assert rec.attrs["fault_out_of_reach"] == "5.0:10.0"


def test_out_of_reach_motion_is_consistent_with_the_imu_data():
    # Dead reckoning of ideal IMU data across the moves out and back reproduces the truth.
    start, length = 3.0, 6.0
    rec = simulate(SimulationOptions(condition=1, seed=0, duration=12.0, ideal=True,
                                     faults=FaultOptions(out_of_reach=(start, length))))
    ref = rec.reference
    R_bt, R_gb = quat_to_rot(ref.q_bt), quat_to_rot(ref.q_gb)
    worst = 0.0
    for t0 in (2.5, 4.0, 7.0, 8.0):                           # windows over both moves and the hold
        i0 = int(round(t0 * RATE))
        s = slice(i0, i0 + int(2.0 * RATE) + 1)
        p, _, Rbt, _ = integrate(ref.p_tb[i0], ref.extra["v_tb"][i0], R_bt[i0], R_gb[i0], rec.base_acc[s],
                                 rec.base_gyr[s], rec.target_acc[s], rec.target_gyr[s], rec.time[s], full=True)
        worst = max(worst, np.linalg.norm(p - ref.p_tb[s], axis=1).max())
        assert np.rad2deg(rotation_angle(Rbt, R_bt[s]).max()) < 0.1
    # Same discretisation residual as the simulator's own strapdown test (condition 1: < 15 mm).
    assert worst < 0.015


# --------------------------------------------------------------------------- disturbance


def test_disturbance_adds_a_field_at_one_magnetometer_only_during_its_window():
    index, start, length = 2, 6.0, 8.0
    base = sim(2, seed=4)
    rec = sim(2, seed=4, disturbance=(index, start, length))
    t = rec.time
    active = (t > start) & (t < start + length)
    # Bit-identical everywhere but at that magnetometer inside the window.
    for name in ("base_acc", "base_gyr", "target_acc", "target_gyr"):
        np.testing.assert_array_equal(getattr(rec, name), getattr(base, name))
    others = [l for l in range(4) if l != index]
    np.testing.assert_array_equal(rec.mag[:, others], base.mag[:, others])
    np.testing.assert_array_equal(rec.mag[~active, index], base.mag[~active, index])
    diff = np.linalg.norm(rec.mag[active, index] - base.mag[active, index], axis=1) * 49.0
    assert np.nanmin(diff) > 0
    # The truth under /reference: in frame b, zero elsewhere, 5-30 uT once ramped in.
    D = rec.reference.extra["mag_disturbance"] * 49.0
    assert D.shape == (rec.n, 4, 3)
    assert not np.any(D[:, others]) and not np.any(D[~active])
    full = (t >= start + 0.5) & (t <= start + length - 0.5)
    norm = np.linalg.norm(D[full, index], axis=1)
    assert 5.0 < norm.min() and norm.max() < 30.0
    # Ramped over 0.5 s, not switched.
    assert np.abs(np.diff(D[:, index], axis=0)).max() < 2.0
    assert rec.attrs["fault_disturbance"] == "2:6.0:8.0"


def test_disturbance_is_induced_by_the_earth_field_so_it_changes_as_the_trunk_turns():
    # Condition 2 turns the trunk +-30-45 deg: the earth field, and so the induced moment, turns in frame b.
    rec = simulate(SimulationOptions(condition=2, seed=0, duration=20.0, ideal=True,
                                     faults=FaultOptions(disturbance=(1, 2.0, 16.0), disturbance_remanent_uT=0.0)))
    D = rec.reference.extra["mag_disturbance"][:, 1] * 49.0
    full = (rec.time >= 2.5) & (rec.time <= 17.5)
    angle = np.rad2deg(np.arccos(np.clip(D[full] @ D[full][0] / np.linalg.norm(D[full], axis=1)
                                         / np.linalg.norm(D[full][0]), -1, 1)))
    assert angle.max() > 10.0
    # Ideal readings are exact: the reading changes by the disturbance rotated into the magnetometer frame.
    free = simulate(SimulationOptions(condition=2, seed=0, duration=20.0, ideal=True))
    R_bl = quat_to_rot(rec.reference.setup.mag_orientation[1])
    np.testing.assert_allclose(rec.mag[:, 1] - free.mag[:, 1], D @ R_bl / 49.0, atol=1e-12)
    # The induced dipole: the field is linear in the earth field (frame b) with a fixed map.
    B_b = np.einsum("nji,nj->ni", quat_to_rot(rec.reference.q_gb), rec.reference.extra["earth_field"]) * 49.0
    M, *_ = np.linalg.lstsq(B_b[full], D[full], rcond=None)
    np.testing.assert_allclose(B_b[full] @ M, D[full], atol=1e-9)


def test_disturbance_strength_follows_its_options():
    opts = FaultOptions(disturbance=(0, 1.0, 3.0), disturbance_induced_uT=0.0, disturbance_remanent_uT=12.0)
    rec = simulate(SimulationOptions(condition=1, seed=0, duration=5.0, faults=opts))
    D = rec.reference.extra["mag_disturbance"][:, 0] * 49.0
    full = (rec.time >= 1.5) & (rec.time <= 3.5)
    np.testing.assert_allclose(np.linalg.norm(D[full], axis=1), 12.0, rtol=1e-9)
    # A dipole of the stated distance: 8x weaker at twice the distance for the same moment.
    u = np.array([0.0, 0.6, 0.8])
    assert np.linalg.norm(dipole_field_uT(2 * u, u)) == pytest.approx(np.linalg.norm(dipole_field_uT(u, u)) / 8)


# --------------------------------------------------------------------------- files, determinism, validation


ALL = dict(packet_loss=0.05, gap=(4.0, 2.0), mag_range=70.0, out_of_reach=(7.0, 6.0), disturbance=(3, 14.0, 4.0))


def test_recording_with_every_fault_is_valid_and_round_trips(tmp_path):
    rec = sim(**ALL)
    path = tmp_path / "faults.h5"
    write_recording(path, rec)
    back = read_recording(path)
    for name in ARRAYS:
        np.testing.assert_array_equal(getattr(back, name), getattr(rec, name))
    np.testing.assert_array_equal(back.reference.extra["mag_disturbance"], rec.reference.extra["mag_disturbance"])
    assert {k: v for k, v in back.attrs.items() if k.startswith("fault_")} == {
        "fault_packet_loss": "0.05", "fault_gap": "4.0:2.0", "fault_mag_range_uT": "70.0",
        "fault_out_of_reach": "7.0:6.0", "fault_disturbance": "3:14.0:4.0"}


def test_faults_are_deterministic_and_independent_of_each_other():
    a, b = sim(**ALL), sim(**ALL)
    for name in ARRAYS:
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name))
    np.testing.assert_array_equal(a.reference.p_tb, b.reference.p_tb)
    # Each fault draws from its own stream: the out-of-reach pose and the object do not depend on the others.
    only_reach = sim(out_of_reach=ALL["out_of_reach"])
    np.testing.assert_array_equal(a.reference.p_tb, only_reach.reference.p_tb)
    only_object = sim(disturbance=ALL["disturbance"])
    np.testing.assert_array_equal(a.reference.extra["mag_disturbance"], only_object.reference.extra["mag_disturbance"])
    assert not np.array_equal(sim(seed=1, **ALL).reference.p_tb, a.reference.p_tb)


@pytest.mark.parametrize("bad", [
    dict(packet_loss=0.6), dict(packet_loss=-0.1), dict(gap=(5.0, -1.0)), dict(gap=(5.0, 0.0)),
    dict(gap=(0.0, 2.0)), dict(gap=(19.0, 2.0)), dict(gap=(5.0,)), dict(mag_range=0.0), dict(mag_range=float("nan")),
    dict(out_of_reach=(5.0, 1.5)), dict(out_of_reach=(15.0, 10.0)), dict(disturbance=(4, 1.0, 2.0)),
    dict(disturbance=(-1, 1.0, 2.0)), dict(disturbance=(1, 1.0, -2.0)), dict(disturbance=(1, 19.0, 2.0)),
    dict(disturbance=(1.0, 1.0, 2.0)), dict(disturbance=(1, 1.0, 0.5)),
    dict(out_of_reach=(5.0, 10.0), reach_distance=1.5),
])
def test_bad_fault_options_raise_input_error(bad):
    with pytest.raises(InputError):
        sim(**bad)


def test_cli_fault_flags_write_the_faults(tmp_path, capsys):
    out = tmp_path / "t.h5"
    code = main(["simulate", "--condition", "3", "--seed", "2", "--duration", "12", "--packet-loss", "0.1",
                 "--gap", "2:1", "--mag-range", "80", "--out-of-reach", "4:4", "--disturbance", "1:9:2", "-o", str(out)])
    assert code == 0
    line = capsys.readouterr().out.strip()
    assert "\n" not in line and "gap 2.0:1.0" in line
    rec = read_recording(out)
    expect = simulate(SimulationOptions(condition=3, seed=2, duration=12.0, faults=FaultOptions(
        packet_loss=0.1, gap=(2.0, 1.0), mag_range=80.0, out_of_reach=(4.0, 4.0), disturbance=(1, 9.0, 2.0))))
    np.testing.assert_array_equal(rec.mag, expect.mag)
    assert rec.attrs["fault_disturbance"] == "1:9.0:2.0" and rec.setup.mag_range == pytest.approx(80 / 49)


@pytest.mark.parametrize("args", [["--packet-loss", "0.6"], ["--packet-loss", "x"], ["--gap", "5"],
                                  ["--gap", "5:-1"], ["--gap", "9:2"], ["--mag-range", "-1"],
                                  ["--out-of-reach", "2:20"], ["--disturbance", "4:1:2"],
                                  ["--disturbance", "1:2"], ["--disturbance", "1:1:-2"]])
def test_cli_rejects_bad_fault_values_with_one_line(tmp_path, capsys, args):
    out = tmp_path / "x.h5"
    code = main(["simulate", "--condition", "1", "--seed", "0", "--duration", "10", *args, "-o", str(out)])
    err = capsys.readouterr().err
    assert code == 2
    assert err.count("\n") == 1 and err.startswith("fgtrack simulate: error:")
    assert not out.exists()
