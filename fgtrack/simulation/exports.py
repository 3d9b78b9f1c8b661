"""Simulated trials written as the device exports `fgtrack import csv` reads (tests, experiments, trying a config).

``xsens_export`` writes an MT Manager-style text export (tab-separated, ``//``
header lines, PacketCounter, SampleTimeFine in 1e-4 s with wrap-around);
``board_log`` a microcontroller log of HMC5883L-class magnetometers (comma
separated, time in microseconds, raw counts at 1090 LSB/gauss).
"""

from __future__ import annotations

import numpy as np

HMC_UT_PER_COUNT = 100.0 / 1090.0  # gain 1090 LSB/gauss, 1 gauss = 100 uT


def xsens_export(path, time_s, acc, gyr, mag=None, start_fine=4294960000, gyr_unit="deg/s", acc_unit="m/s^2",
                 mag_uT_per_unit=None):
    """Write an MT Manager-like export; lost samples (NaN rows) are left out, as the device drops them."""
    fine = (start_fine + np.rint(np.asarray(time_s) * 1e4).astype(np.int64)) % 2**32
    gyr = np.rad2deg(gyr) if gyr_unit == "deg/s" else gyr
    acc = acc / 9.80665 if acc_unit == "g" else acc
    cols = ["PacketCounter", "SampleTimeFine", "Acc_X", "Acc_Y", "Acc_Z", "Gyr_X", "Gyr_Y", "Gyr_Z"]
    if mag is not None:
        cols += ["Mag_X", "Mag_Y", "Mag_Z"]
    with open(path, "w") as fh:
        fh.write("// General information:\n//  MT Manager version: 2022.0.0\n//  XDA version: 2022.0.0\n")
        fh.write("// Device information:\n//  DeviceId: 00B41A2C\n")
        fh.write("\t".join(cols) + "\n")
        for k in range(len(fine)):
            if not np.isfinite(acc[k, 0]) or not np.isfinite(gyr[k, 0]):
                continue
            row = [str(k % 65536), str(int(fine[k]))] + [f"{v:.9g}" for v in acc[k]] + [f"{v:.9g}" for v in gyr[k]]
            if mag is not None:
                row += ["" if not np.isfinite(v) else f"{v / mag_uT_per_unit:.9g}" for v in mag[k]]
            fh.write("\t".join(row) + "\n")


def board_log(path, time_s, mag_uT, quantize=True):
    """Write a microcontroller log: ``micros,x0,y0,z0,x1,...``; lost samples are left out."""
    L = mag_uT.shape[1]
    header = ["micros"] + [f"{a}{l}" for l in range(L) for a in "xyz"]
    counts = mag_uT / HMC_UT_PER_COUNT
    with open(path, "w") as fh:
        fh.write(",".join(header) + "\n")
        for k in range(len(time_s)):
            if not np.all(np.isfinite(counts[k])):
                continue
            vals = np.rint(counts[k]).astype(int).ravel() if quantize else counts[k].ravel()
            fh.write(",".join([str(int(round(time_s[k] * 1e6)))] + [f"{v}" if quantize else f"{v:.9g}"
                                                                      for v in vals]) + "\n")


IMU_TABLE = """comment = "//"
time = {{ column = "SampleTimeFine", scale = 1e-4, wrap = 4294967296 }}
acc = {{ columns = ["Acc_X", "Acc_Y", "Acc_Z"], unit = "m/s^2" }}
gyr = {{ columns = ["Gyr_X", "Gyr_Y", "Gyr_Z"], unit = "deg/s" }}
{mag}"""


def write_trial_exports(directory, rec, mag_uT=None, every_base=1, every_board=1, board_offset=1.3,
                        calibration=None, board_clock="estimate") -> str:
    """Write a simulated trial as a lab's exports plus ``setup.toml`` and ``import.toml``; return the latter.

    The base and hand IMUs (Xsens exports, one clock, every ``every_base``-th sample of ``rec``;
    the base with magnetometer 0, its own); the other magnetometers on a board logging every
    ``every_board``-th sample on its own clock, ``board_offset`` s behind, in raw counts.

    Parameters
    ----------
    directory : path
    rec : Recording
        ``/mag`` in uT.
    mag_uT : (N, L, 3) array or None
        The readings to write (e.g. uncalibrated, :func:`fgtrack.simulation.calibration_motion.lab_raw_readings`);
        default ``rec.mag``.
    calibration : str or None
        Calibration file for the setup to name; then the setup leaves q_bl to it.
    board_clock : str
        ``"estimate"`` or an offset table.
    """
    import os

    from fgtrack.setup_file import write_setup_file

    d = os.fspath(directory)
    t = rec.time - rec.time[0]
    b = slice(None, None, every_base)
    mag = rec.mag if mag_uT is None else mag_uT
    xsens_export(f"{d}/trunk.txt", t[b], rec.base_acc[b], rec.base_gyr[b], mag[b, 0],
                 mag_uT_per_unit=rec.setup.earth_field_uT)
    xsens_export(f"{d}/hand.txt", t[b], rec.target_acc[b], rec.target_gyr[b])
    m = slice(None, None, every_board)
    board = mag[:, 1:]
    board_log(f"{d}/board.csv", t[m] - board_offset + 100.0, board[m])
    write_setup_file(f"{d}/setup.toml", rec.setup, calibration=calibration, orientations=calibration is None)
    mags = ",\n".join(f'  {{ columns = ["x{l}", "y{l}", "z{l}"], unit = "counts", uT_per_count = {HMC_UT_PER_COUNT} }}'
                      for l in range(board.shape[1]))
    mag0 = 'mag = { columns = ["Mag_X", "Mag_Y", "Mag_Z"], unit = "normalized" }\n'
    cfg = (f'setup = "setup.toml"\n\n[base]\nfiles = "trunk.txt"\n{IMU_TABLE.format(mag=mag0)}\n'
           f'[target]\nfiles = "hand.txt"\n{IMU_TABLE.format(mag="")}\n'
           f'[[magnetometers]]\nfiles = "board.csv"\ntime = {{ column = "micros", unit = "us" }}\n'
           f'clock = {board_clock if board_clock != "estimate" else chr(34) + "estimate" + chr(34)}\n'
           f'mag = [\n{mags}\n]\n')
    with open(f"{d}/import.toml", "w") as fh:
        fh.write(cfg)
    return f"{d}/import.toml"
