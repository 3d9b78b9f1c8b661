"""The figure of ``fgtrack calibrate magnetometers`` on a simulated one-minute calibration trial.

A board of four magnetometers (5 % scale, 3 deg misalignment, 10 uT offsets, 0.2 uT
noise) turned through many orientations with the base IMU, the magnet away
(`fgtrack.simulation.calibration_motion`), written as a recording and calibrated with the
command. Prints its report; the figure goes to ``docs/figures/mag_calibration.png``.

Usage: ``python experiments/calibration_figure.py [--seed 0] [-o docs/figures/mag_calibration.png]``
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile

from fgtrack.cli import main as fgtrack
from fgtrack.recording import write_recording
from fgtrack.simulation.calibration_motion import CalibrationTrialOptions, simulate_calibration_trial


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("-o", "--output", default=os.path.join("docs", "figures", "mag_calibration.png"))
    args = parser.parse_args(argv)
    with tempfile.TemporaryDirectory() as d:
        write_recording(f"{d}/cal.h5", simulate_calibration_trial(CalibrationTrialOptions(seed=args.seed)))
        return fgtrack(["calibrate", "magnetometers", f"{d}/cal.h5", "-o", f"{d}/cal.toml", "--figure", args.output])


if __name__ == "__main__":
    sys.exit(main())
