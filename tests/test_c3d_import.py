"""``fgtrack import c3d``: simulated truth -> marker clusters in a C3D file (ezc3d; noise, dropouts) -> /reference."""

from __future__ import annotations

import ezc3d
import numpy as np
import pytest

from fgtrack.c3d_import import check_c3d_header, import_c3d
from fgtrack.cli import main
from fgtrack.errors import InputError
from fgtrack.recording import read_recording, write_recording
from fgtrack.rotations import quat_angle, quat_conj, quat_mul, quat_to_rot, rotvec_to_quat
from fgtrack.simulation import SimulationOptions, simulate
from fgtrack.types import Recording

FINE, REC_EVERY, OPT_EVERY = 300.0, 5, 3      # recording 60 Hz, optical 100 Hz
OPT_OFFSET = 0.45                             # optical clock + offset = recording clock [s]
NOISE_MM = 0.3
# Clusters of common rigid-body plates: about 10 cm (trunk) and 6-7 cm (hand) across.
TRUNK = {"T1": [90.0, 0.0, 0.0], "T2": [-45.0, 80.0, 0.0], "T3": [-45.0, -80.0, 5.0], "T4": [0.0, 10.0, 60.0]}
HAND = {"H1": [60.0, 0.0, 0.0], "H2": [-30.0, 55.0, 0.0], "H3": [-30.0, -55.0, 0.0], "H4": [5.0, 0.0, 40.0]}
TRUNK_ORIGIN, HAND_ORIGIN = [0.0, 0.0, -15.0], [10.0, 0.0, -12.0]
Q_BC = rotvec_to_quat(np.deg2rad([3.0, -4.0, 6.0]))       # trunk cluster frame -> base IMU frame
Q_TC = rotvec_to_quat(np.deg2rad([-5.0, 2.0, 8.0]))
Q_OG = rotvec_to_quat([0.0, 0.0, np.deg2rad(35.0)])       # the lab's axes against magnetic north

MAP = """\
units = "mm"
[trunk]
imu_origin = {to}
[trunk.markers]
{tm}
[hand]
imu_origin = {ho}
[hand.markers]
{hm}
"""


@pytest.fixture(scope="module")
def truth():
    return simulate(SimulationOptions(condition=3, seed=4, duration=30.0, rate=FINE))


def _markers(pos_o, R_ox, markers, origin, q_xc):
    """Marker positions in o [mm]: x = R_xc (m_c - origin_c) in the IMU frame, then into o."""
    m_c = np.array(list(markers.values()))
    m_x = (m_c - origin) @ quat_to_rot(q_xc).T * 1e-3
    return (pos_o[:, None, :] + np.einsum("nij,kj->nki", R_ox, m_x)) * 1e3


def write_c3d(path, truth, rng, drop=0.05):
    k = slice(None, None, OPT_EVERY)
    ref = truth.reference
    t = truth.time[k]
    R_og = quat_to_rot(Q_OG)
    R_ob = R_og @ quat_to_rot(ref.q_gb[k])
    p_ob = np.array([1.0, 2.0, 1.1]) + 0.03 * np.column_stack([np.sin(t), np.cos(0.7 * t), 0.2 * np.sin(1.3 * t)])
    p_ot = p_ob + np.einsum("nij,nj->ni", R_ob, ref.p_tb[k])
    R_ot = R_ob @ quat_to_rot(ref.q_bt[k])
    pts = np.concatenate([_markers(p_ob, R_ob, TRUNK, TRUNK_ORIGIN, Q_BC),
                          _markers(p_ot, R_ot, HAND, HAND_ORIGIN, Q_TC)], axis=1)
    pts += NOISE_MM * rng.normal(size=pts.shape)
    gone = rng.random(pts.shape[:2]) < drop
    gone[100:110, :3] = True              # the trunk cluster down to one marker: NaN rows
    pts[gone] = np.nan
    c = ezc3d.c3d()
    c["parameters"]["POINT"]["RATE"]["value"] = [FINE / OPT_EVERY]
    c["parameters"]["POINT"]["LABELS"]["value"] = tuple(list(TRUNK) + list(HAND))
    c["parameters"]["POINT"]["UNITS"]["value"] = ["mm"]
    data = np.ones((4, pts.shape[1], pts.shape[0]))
    data[:3] = np.transpose(pts, (2, 1, 0))
    c["data"]["points"] = data
    c.write(str(path))
    return t + 0.0  # the true times on the recording's clock (optical frame k at t[k] - t[0] - OPT_OFFSET)


def _fmt(d):
    return "\n".join(f"{k} = {v}" for k, v in d.items())


@pytest.fixture(scope="module")
def imported(tmp_path_factory, truth):
    d = tmp_path_factory.mktemp("c3d")
    # The recording (60 Hz) starts OPT_OFFSET after the optical system's frame 0.
    r = slice(int(OPT_OFFSET * FINE), None, REC_EVERY)
    rec = Recording(time=truth.time[r], base_acc=truth.base_acc[r], base_gyr=truth.base_gyr[r],
                    target_acc=truth.target_acc[r], target_gyr=truth.target_gyr[r], mag=truth.mag[r],
                    setup=truth.setup)
    write_recording(d / "rec.h5", rec)
    write_c3d(d / "trial.c3d", truth, np.random.default_rng(0))
    (d / "map.toml").write_text(MAP.format(to=TRUNK_ORIGIN, ho=HAND_ORIGIN, tm=_fmt(TRUNK), hm=_fmt(HAND)))
    assert main(["import", "c3d", str(d / "trial.c3d"), "--markers", str(d / "map.toml"), "--recording",
                 str(d / "rec.h5"), "-o", str(d / "out.h5")]) == 0
    return d, read_recording(d / "out.h5"), import_c3d(d / "trial.c3d", d / "map.toml", read_recording(d / "rec.h5"))


def test_reference_matches_truth(imported, truth):
    _, rec, result = imported
    ref = rec.reference
    k = slice(None, None, OPT_EVERY)
    # Optical frame j is truth sample j * OPT_EVERY, at truth.time on the recording's clock.
    np.testing.assert_allclose(ref.time, truth.time[k], atol=2e-3)
    ok = np.isfinite(ref.p_tb[:, 0])
    assert np.all(~ok[100:110]) and ok.mean() > 0.9
    pos = np.linalg.norm(ref.p_tb[ok] - truth.reference.p_tb[k][ok], axis=1)
    rel = np.rad2deg(quat_angle(ref.q_bt[ok], truth.reference.q_bt[k][ok]))
    rms = lambda x: float(np.sqrt(np.mean(x**2)))  # noqa: E731
    assert rms(pos) < 0.5e-3, rms(pos)
    assert rms(rel) < 0.2, rms(rel)
    # Global orientation: up to the heading of the optical frame when no quasi-static samples fixed it.
    g = np.isfinite(ref.q_gb[:, 0])
    d = quat_mul(truth.reference.q_gb[k][g], quat_conj(ref.q_gb[g]))
    from fgtrack.evaluation import average_quaternion
    resid = np.rad2deg(quat_angle(quat_mul(quat_conj(average_quaternion(d)), d), np.array([1.0, 0, 0, 0])))
    assert rms(resid) < 0.2, rms(resid)


def test_cluster_to_imu_rotations_and_offset(imported):
    _, _, result = imported
    assert np.rad2deg(quat_angle(result.q_cb, Q_BC)) < 0.2
    assert np.rad2deg(quat_angle(result.q_ct, Q_TC)) < 0.2
    # The optical frame 0 is at truth time 0; the recording starts at its first sample.
    true_offset = 0.0 - (result.recording.time[0] + 0.0)
    assert abs(result.time_offset - true_offset) < 2e-3, (result.time_offset, true_offset)


def test_hostile_c3d_refused(tmp_path, imported):
    d, _, _ = imported
    data = bytearray((d / "trial.c3d").read_bytes())
    data[8:10] = (60000).to_bytes(2, "little")             # last frame: far beyond the file
    (tmp_path / "big.c3d").write_bytes(bytes(data))
    with pytest.raises(InputError, match=r"big.c3d: header declares 60000 frames .* but the file has"):
        check_c3d_header(str(tmp_path / "big.c3d"))
    (tmp_path / "text.c3d").write_text("not a c3d file" * 100)
    with pytest.raises(InputError, match="not a C3D file"):
        check_c3d_header(str(tmp_path / "text.c3d"))
    (tmp_path / "short.c3d").write_bytes(bytes(data[:2000]))
    with pytest.raises(InputError, match="truncated or corrupt"):
        check_c3d_header(str(tmp_path / "short.c3d"))


@pytest.mark.parametrize("edit, message", [
    (lambda s: s.replace("T4 = ", "T9 = "), r"no marker 'T9'"),
    (lambda s: s.replace('units = "mm"', 'units = "inch"'), r"map.toml: units: 'inch', expected"),
    (lambda s: s.replace("H2 = ", "#H2 = ").replace("H3 = ", "#H3 = "), r"hand.markers: 2 markers"),
    (lambda s: s.replace("imu_origin", "origin", 1), r"trunk.imu_origin: missing"),
])
def test_marker_map_errors(imported, tmp_path, edit, message, capsys):
    d, _, _ = imported
    (tmp_path / "map.toml").write_text(edit((d / "map.toml").read_text()))
    assert main(["import", "c3d", str(d / "trial.c3d"), "--markers", str(tmp_path / "map.toml"), "--recording",
                 str(d / "rec.h5"), "-o", str(tmp_path / "out.h5")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and __import__("re").search(message, err[0]), err
