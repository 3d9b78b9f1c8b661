"""``fgtrack import csv``: simulated truth -> device exports (several units, clocks, rates) -> recording."""

from __future__ import annotations


import numpy as np
import pytest
from alignment_errors import axis_errors

from fgtrack.simulation.exports import HMC_UT_PER_COUNT, board_log, xsens_export
from fgtrack.cli import main
from fgtrack.csv_import import base_time_grid, import_csv, read_columns, resample
from fgtrack.errors import InputError
from fgtrack.recording import read_recording
from fgtrack.simulation import SimulationOptions, simulate

FINE = 300.0          # simulation rate [Hz]; the devices sample every k-th of these samples
BASE_EVERY, TARGET_EVERY, BOARD_EVERY = 5, 3, 4   # 60, 100 and 75 Hz
TARGET_OFFSET, BOARD_OFFSET = -0.7, 1.6           # device clock + offset = base clock [s]
LOST_BASE = np.arange(200, 204)                   # base samples lost (indices at 60 Hz)
BASE0 = 4294960000 * 1e-4                         # the base clock's reading at the start (SampleTimeFine)
BOARD0 = 10.0                                     # the board's clock at the start


@pytest.fixture(scope="module")
def truth():
    return simulate(SimulationOptions(condition=3, seed=1, duration=20.0, rate=FINE, ideal=True, mag_unit="uT"))


def setup_toml(rec, extra=""):
    """The text of a setup file for ``rec``'s setup (``extra``: more top-level lines)."""
    import tempfile

    from fgtrack.setup_file import write_setup_file

    with tempfile.TemporaryDirectory() as d:
        write_setup_file(f"{d}/s.toml", rec.setup)
        text = open(f"{d}/s.toml").read()
    return extra + "\n" + text if extra else text


CONFIG = """\
setup = "setup.toml"

[base]
files = ["trunk.txt"]
comment = "//"
time = {{ column = "SampleTimeFine", scale = 1e-4, wrap = 4294967296 }}
acc = {{ columns = ["Acc_X", "Acc_Y", "Acc_Z"], unit = "m/s^2" }}
gyr = {{ columns = ["Gyr_X", "Gyr_Y", "Gyr_Z"], unit = "deg/s" }}
mag = {{ columns = ["Mag_X", "Mag_Y", "Mag_Z"], unit = "normalized" }}

[target]
files = ["hand.txt"]
comment = "//"
time = {{ column = "SampleTimeFine", scale = 1e-4, wrap = 4294967296 }}
acc = {{ columns = ["Acc_X", "Acc_Y", "Acc_Z"], unit = "g" }}
gyr = {{ columns = ["Gyr_X", "Gyr_Y", "Gyr_Z"], unit = "rad/s" }}
clock = {{ offset = {target_offset} }}

[[magnetometers]]
files = ["board_a.csv", "board_b.csv"]
time = {{ column = "micros", unit = "us" }}
clock = {board_clock}
mag = [
  {{ columns = ["x0", "y0", "z0"], unit = "counts", uT_per_count = {count} }},
  {{ columns = ["x1", "y1", "z1"], unit = "counts", uT_per_count = {count} }},
  {{ columns = ["x2", "y2", "z2"], unit = "counts", uT_per_count = {count} }},
]
"""


def write_exports(tmp_path, rec, board_clock):
    t = rec.time - rec.time[0]
    b = slice(None, None, BASE_EVERY)
    base_acc, base_gyr = rec.base_acc[b].copy(), rec.base_gyr[b].copy()
    base_acc[LOST_BASE] = base_gyr[LOST_BASE] = np.nan
    # The base clock starts near the top of SampleTimeFine's range: it wraps during the trial.
    xsens_export(tmp_path / "trunk.txt", t[b], base_acc, base_gyr, rec.mag[b, 0],
                 mag_uT_per_unit=rec.setup.earth_field_uT)
    tt = slice(None, None, TARGET_EVERY)
    xsens_export(tmp_path / "hand.txt", t[tt] - TARGET_OFFSET, rec.target_acc[tt], rec.target_gyr[tt],
                 start_fine=0, gyr_unit="rad/s", acc_unit="g")
    m = slice(None, None, BOARD_EVERY)
    board_t = t[m] - BOARD_OFFSET + BOARD0
    board = rec.mag[m, 1:].copy()
    board_t, board = board_t[90:], board[90:]   # the board's log starts 1.2 s after the IMUs'
    board[500:503] = np.nan                # three lost board samples
    half = board_t.size // 2               # the log split into two files
    board_log(tmp_path / "board_a.csv", board_t[:half], board[:half])
    board_log(tmp_path / "board_b.csv", board_t[half:], board[half:])
    (tmp_path / "setup.toml").write_text(setup_toml(rec))
    cfg = tmp_path / "import.toml"
    cfg.write_text(CONFIG.format(target_offset=TARGET_OFFSET + BASE0, board_clock=board_clock,
                                 count=HMC_UT_PER_COUNT))
    return cfg


def _interp_bound(x_fine, every):
    """Largest linear-interpolation error between samples ``every`` fine steps apart, h^2/8 max|x''|:
    a bound for the importer's cubic too on these smooth signals."""
    h = every / FINE
    second = np.abs(np.diff(x_fine, 2, axis=0)) * FINE**2
    return h**2 / 8 * np.nanmax(second, axis=0)


def test_round_trip_equals_the_original_within_precision(tmp_path, truth):
    cfg = write_exports(tmp_path, truth, board_clock=f"{{ offset = {BOARD_OFFSET - BOARD0 + BASE0} }}")
    out = tmp_path / "rec.h5"
    assert main(["import", "csv", str(cfg), "-o", str(out)]) == 0
    rec = read_recording(out)
    b = slice(None, None, BASE_EVERY)
    n = truth.time[b].size
    assert rec.n == n
    np.testing.assert_allclose(rec.time - rec.time[0], truth.time[b] - truth.time[0], atol=1e-4 / 2)  # 0.1 ms ticks
    lost = np.isnan(rec.base_gyr[:, 0])
    np.testing.assert_array_equal(np.flatnonzero(lost), LOST_BASE)  # kept as NaN rows, never filled
    ok = ~lost
    np.testing.assert_allclose(rec.base_gyr[ok], truth.base_gyr[b][ok], rtol=1e-8, atol=1e-9)
    np.testing.assert_allclose(rec.base_acc[ok], truth.base_acc[b][ok], rtol=1e-8, atol=1e-8)
    np.testing.assert_allclose(rec.mag[ok, 0], truth.mag[b, 0][ok], rtol=1e-8, atol=1e-7)
    # Hand IMU: 100 Hz on its own clock, interpolated onto the 60 Hz base times.
    for got, want in ((rec.target_gyr, truth.target_gyr), (rec.target_acc, truth.target_acc)):
        bound = _interp_bound(want, TARGET_EVERY) + 1e-6
        err = np.abs(got - want[b])
        assert np.all(np.isfinite(got[2:-2])), "hand rows inside the log must be present"
        assert np.all(np.nanmax(err, axis=0) <= bound), (np.nanmax(err, axis=0), bound)
    # Board: 75 Hz raw counts on its own clock; error within the rounding to counts (half a count, times
    # 1.25: the largest absolute sum of the cubic's weights) plus interpolation (below the linear bound).
    want = truth.mag[b, 1:]
    bound = _interp_bound(truth.mag[:, 1:].reshape(-1, 9), BOARD_EVERY).reshape(3, 3) + 0.625 * HMC_UT_PER_COUNT
    err = np.abs(rec.mag[:, 1:] - want)
    assert np.all(np.nanmax(err, axis=0) <= bound + 1e-9)
    # Before its log starts (1.2 s, 72 base rows) and around its three lost samples: NaN rows, nothing else.
    gone = np.isnan(rec.mag[:, 1, 0])
    assert np.all(gone[:72]) and not gone[73]
    assert 1 <= gone[73:].sum() <= 4 and np.all(np.isnan(rec.mag[gone, 1:]))


def seated_turning(gradient_uT_per_m):
    """60 s of seated trunk turning (condition 2) with the simulator's sensor errors, magnetometers calibrated.

    The calibration residual maps are off: their antisymmetric part is a rotation of the
    calibrated frame, indistinguishable from q_bl, so with them the "true" q_bl is undefined.
    """
    from fgtrack.simulation.sensors import MagnetometerErrorOptions

    mag = MagnetometerErrorOptions(scale_sigma=0.0, cross_axis_sigma=0.0, gradient_uT_per_m=gradient_uT_per_m)
    return simulate(SimulationOptions(condition=2, seed=3, duration=60.0, rate=FINE, mag_unit="uT", magnetometer=mag))


@pytest.mark.parametrize("gradient", [0.0, 0.3])
def test_board_clock_and_orientation_estimated_on_import(tmp_path, gradient):
    """Offset within 2 ms; q_bl within 0.2 deg in a uniform field, and in the simulator's default
    0.3 uT/m gradient (the magnetometers then see different fields) each axis's error within 3
    reported sigma (which include a gradient's); q_bl applied where its 1-sigma is below the setup's."""
    from fgtrack.types import setup_sigma

    truth = seated_turning(gradient)
    cfg = write_exports(tmp_path, truth, board_clock='"estimate"\norientation = "estimate"')
    result = import_csv(cfg)
    if gradient == 0.0:  # the CLI writes the estimates for the setup and import files
        out = tmp_path / "clocks.toml"
        assert main(["import", "csv", str(cfg), "-o", str(tmp_path / "r.h5"), "--alignment-out", str(out)]) == 0
        import tomllib
        written = tomllib.loads(out.read_text())["magnetometers_0"]
        assert written["offset"] == pytest.approx(result.alignments["magnetometers[0]"].offset, abs=1e-9)
        assert np.shape(written["q_bl"]) == (3, 4)
        # Declared uniform, the room's field adds nothing to q_bl's 1-sigma; the estimate is the same.
        cfg.write_text("field_gradient_uT_per_m = 0\n" + cfg.read_text())
        uniform = import_csv(cfg).alignments["magnetometers[0]"]
        np.testing.assert_allclose(uniform.q_bl, result.alignments["magnetometers[0]"].q_bl, atol=1e-9)
        assert np.all(uniform.q_bl_sigma <= result.alignments["magnetometers[0]"].q_bl_sigma)
        assert np.any(uniform.q_bl_sigma < 0.5 * result.alignments["magnetometers[0]"].q_bl_sigma)
    a = result.alignments["magnetometers[0]"]
    error = a.to_base_time(BOARD0) - (BASE0 + BOARD_OFFSET)
    assert abs(error) < 2e-3 and abs(error) < 3 * a.offset_sigma
    err = np.abs(axis_errors(a.q_bl, truth.reference.setup.mag_orientation[1:]))
    assert np.all(err < 3 * a.q_bl_sigma), (np.rad2deg(err), np.rad2deg(a.q_bl_sigma))
    if gradient == 0.0:
        assert np.all(np.rad2deg(np.linalg.norm(err, axis=1)) < 0.2), np.rad2deg(err)
    # Applied where better determined than the setup has it, its 1-sigma then the setup's orientation sigma.
    sigma = np.linalg.norm(a.q_bl_sigma, axis=1)
    applied = sigma < setup_sigma(truth.setup, "mag_orientation")
    assert np.any(applied)
    for l in range(3):
        q = result.recording.setup.mag_orientation[1 + l]
        np.testing.assert_allclose(q, a.q_bl[l] if applied[l] else truth.setup.mag_orientation[1 + l])
        assert any(f"magnetometer {1 + l}: q_bl " + ("estimated, applied" if applied[l] else "kept from the setup")
                   in line for line in result.report)
    written_sigma = result.recording.setup.sigma["mag_orientation"][1:]
    np.testing.assert_allclose(written_sigma[applied], sigma[applied])


def test_resampling_keeps_the_samples_next_to_a_lost_one():
    """On the base's times (same clock and rate), a lost sample is one NaN row; its neighbours are kept
    exactly, also with the clocks' rounding; between samples across the gap nothing is filled in."""
    t = np.arange(20) * 0.01
    x = np.column_stack([np.sin(t), np.cos(t), t])
    keep = np.ones(t.size, bool)
    keep[7] = False
    got = resample(t[keep] + 3e-5, x[keep], t)
    assert np.all(np.isnan(got[7]))
    ok = np.flatnonzero(keep)
    np.testing.assert_allclose(got[ok], x[ok], atol=1e-4)
    between = resample(t[keep], x[keep], np.array([0.065, 0.075]))
    assert np.all(np.isnan(between))


def test_xsens_counter_wrap_and_gaps():
    t = np.arange(10) * 0.01
    t[6:] += 0.02  # two lost samples
    grid, src = base_time_grid(t, max_gap_s=1.0, where="x")
    assert grid.size == 12 and np.all(src[6:8] == -1)
    np.testing.assert_allclose(np.diff(grid), 0.01, atol=1e-12)
    with pytest.raises(InputError, match=r"x: 0\.030 s without samples after 0\.050 s, longer than max_gap_s = 0\.025"):
        base_time_grid(t, max_gap_s=0.025, where="x")


@pytest.mark.parametrize("edit, message", [
    (lambda c: c.replace('unit = "deg/s"', 'unit = "degree/s"'), r"import.toml: base.gyr.unit: 'degree/s', expected"),
    (lambda c: c.replace('"Gyr_Z"], unit = "deg/s"', '"Gyr_Q"], unit = "deg/s"'), r"trunk.txt: line 6: no column 'Gyr_Q'"),
    (lambda c: c.replace("uT_per_count", "uT_per_cnt", 1), r"import.toml: magnetometers\[0\].mag\[0\].uT_per_count: missing"),
    (lambda c: c.replace('setup = "setup.toml"', 'setup = "nosetup.toml"'), r"nosetup.toml: no such file"),
    (lambda c: c.replace("[target]", "[targett]"), r"import.toml: targett: unknown key"),
    (lambda c: c.replace('comment = "//"\n', "", 1), r"trunk.txt: line 1: no column"),
    (lambda c: c + "\nmax_gap = 3\n", r"magnetometers\[0\].max_gap: unknown key"),
    (lambda c: "field_gradient_uT_per_m = -0.5\n" + c, r"import.toml: field_gradient_uT_per_m: -0.5, expected a non-negative"),
    (lambda c: c.replace("wrap = 4294967296 }", "wrap = 4294967296, unit = \"s\" }", 1),
     r"base.time.unit: unknown key"),
    (lambda c: c.replace("[[magnetometers]]", "[[magnetometers]]\norientation = \"estimate\""),
     r"magnetometers\[0\].orientation: \"estimate\" needs clock = \"estimate\""),
])
def test_config_errors_name_file_and_key_or_line(tmp_path, truth, edit, message, capsys):
    cfg = write_exports(tmp_path, truth, board_clock=f"{{ offset = {BOARD_OFFSET} }}")
    cfg.write_text(edit(cfg.read_text()))
    assert main(["import", "csv", str(cfg), "-o", str(tmp_path / "out.h5")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and __import__("re").search(message, err[0]), err
    assert not (tmp_path / "out.h5").exists()


def test_malformed_text_files(tmp_path):
    p = tmp_path / "a.csv"
    p.write_text("t,x,y,z\n0,1,2,3\n1,1,2\n")
    with pytest.raises(InputError, match=r"a.csv: line 3: 3 fields, expected at least 4"):
        read_columns(str(p), ["t", "x", "y", "z"], None, None, 0)
    p.write_text("t,x,y,z\n0,1,2,3\n1,1,two,3\n")
    with pytest.raises(InputError, match=r"a.csv: line 3: column 'y': 'two' is not a number"):
        read_columns(str(p), ["t", "x", "y", "z"], None, None, 0)
    p.write_bytes(b"t,x\n\x00\x01\x02")
    with pytest.raises(InputError, match="binary data"):
        read_columns(str(p), ["t", "x"], None, None, 0)
    p.write_bytes(b"t,x\n0,\xff\xfe\n")
    with pytest.raises(InputError, match="not UTF-8"):
        read_columns(str(p), ["t", "x"], None, None, 0)
    p.write_text("t,x\n")
    with pytest.raises(InputError, match="no data rows"):
        read_columns(str(p), ["t", "x"], None, None, 0)
    p.write_text("t,x\n0,1\n1,\n2,3\n")
    np.testing.assert_array_equal(np.isnan(read_columns(str(p), ["t", "x"], None, None, 0)["x"]), [0, 1, 0])


def test_trunk_only_nine_axis_imu(tmp_path):
    """One 9-axis IMU (an Xsens export with its magnetometer) and a setup without a magnet: a trunk-only recording."""
    from fgtrack.setup_file import write_setup_file
    from fgtrack.simulation.exports import IMU_TABLE

    from fgtrack.simulation import simulate_trunk_only

    truth = simulate_trunk_only(SimulationOptions(n_mag=1, seed=2, duration=10.0, mag_unit="uT"))
    t = truth.time - truth.time[0]
    xsens_export(tmp_path / "imu.txt", t, truth.base_acc, truth.base_gyr, truth.mag[:, 0],
                 mag_uT_per_unit=truth.setup.earth_field_uT)
    write_setup_file(tmp_path / "setup.toml", truth.setup)
    mag = 'mag = { columns = ["Mag_X", "Mag_Y", "Mag_Z"], unit = "normalized" }\n'
    (tmp_path / "import.toml").write_text(f'setup = "setup.toml"\n[base]\nfiles = "imu.txt"\n{IMU_TABLE.format(mag=mag)}')
    assert main(["import", "csv", str(tmp_path / "import.toml"), "-o", str(tmp_path / "r.h5")]) == 0
    rec = read_recording(tmp_path / "r.h5")
    assert rec.trunk_only and rec.n == truth.n
    ok = np.isfinite(truth.base_gyr[:, 0])
    np.testing.assert_allclose(rec.base_gyr[ok], truth.base_gyr[ok], rtol=1e-8, atol=1e-9)
    np.testing.assert_allclose(rec.mag[ok, 0], truth.mag[ok, 0], rtol=1e-8, atol=1e-7)
    np.testing.assert_array_equal(np.isnan(rec.base_gyr[:, 0]), ~ok)


def test_board_clock_honest_while_the_magnet_moves_with_the_turns(tmp_path):
    """Pick and place (condition 3): the hand moves while the trunk turns, so the magnet's field at the board
    changes in step with the turns. The clock, from the rate law alone, stays within 3 reported sigma (the
    field values' comparison with the base IMU's magnetometer would pull it 11 ms off, 4.5 of its sigma)."""
    import dataclasses

    from fgtrack.simulation.exports import write_trial_exports
    from fgtrack.simulation.sensors import ImuErrorOptions

    d = ImuErrorOptions()
    imu = dataclasses.replace(d, gyr_noise_density=d.gyr_noise_density / 2, acc_noise_density=d.acc_noise_density / 2)
    fine = simulate(SimulationOptions(condition=3, seed=0, duration=70.0, rate=240.0, mag_unit="uT", imu=imu))
    cfg = write_trial_exports(tmp_path, fine, every_base=4, every_board=3, board_offset=1.3)
    result = import_csv(cfg)
    a = result.alignments["magnetometers[0]"]
    error = a.to_base_time(100.0) - (result.recording.time[0] + 1.3)   # board time 100 s: base start + 1.3 s
    assert abs(error) < 3 * a.offset_sigma, (error, a.offset_sigma)
    assert a.offset_sigma < 0.01
