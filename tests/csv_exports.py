"""Writers of the device exports the importer reads, from a simulated truth (test helpers).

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
        fh.write("// Device information:\n//  DeviceId: 00B4XXXX\n")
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
