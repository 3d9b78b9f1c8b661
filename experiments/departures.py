"""Both estimators on recordings that depart from the simulator's defaults (and the estimators' noise defaults).

The estimators are also run on recordings from other setups and simulators, so
their accuracy should not hinge on this simulator's choices. Each case changes
one thing: the paper's thinner magnet, a larger magnetometer panel, readings in
uT under a weaker and flatter earth field, noisier IMUs, magnetometers three
times noisier than the 0.2 uT default with larger calibration residuals,
100 Hz, three magnetometers, the magnet farther from the hand IMU. Prints the
position, relative and global orientation RMS after the first 10 s, per case,
condition and estimator.

Usage::

    python experiments/departures.py                              # both estimators, seed 0, 40 s (minutes)
    python experiments/departures.py --estimators ekf --seeds 0 1
"""

from __future__ import annotations

import argparse
import sys

import numpy as np

from common import ESTIMATORS, log, run_estimator, timed
from fgtrack.evaluation import evaluate
from fgtrack.simulation import SimulationOptions, simulate
from fgtrack.simulation.sensors import ImuErrorOptions, MagnetometerErrorOptions
from fgtrack.simulation.setup import LabSetup

SKIP_S = 10.0


def cases() -> dict[str, dict]:
    """Name -> SimulationOptions overrides."""
    imu = ImuErrorOptions()
    return {
        "default": {},
        "paper magnet 14x2 mm": dict(lab=LabSetup(magnet_height=0.002)),
        "panel 30 x 25 cm": dict(lab=LabSetup(panel_width=0.30, panel_height=0.25)),
        "uT, 25 uT field, dip 20 deg": dict(mag_unit="uT", lab=LabSetup(earth_field_uT=25.0, inclination_deg=20.0)),
        "IMU noise and biases x3": dict(imu=ImuErrorOptions(
            gyr_noise_density=3 * imu.gyr_noise_density, acc_noise_density=3 * imu.acc_noise_density,
            gyr_bias_sigma=3 * imu.gyr_bias_sigma, acc_bias_sigma=3 * imu.acc_bias_sigma)),
        "mag noise 0.6 uT, residuals 1 %": dict(magnetometer=MagnetometerErrorOptions(
            noise_uT=0.6, scale_sigma=0.01, cross_axis_sigma=float(np.deg2rad(1.0)))),
        "100 Hz": dict(rate=100.0),
        "3 magnetometers": dict(n_mag=3),
        "magnet 8 cm from the IMU": dict(lab=LabSetup(magnet_position=(0.08, 0.0, -0.01))),
        "IMU scale 0.3 %, cross-axis 0.15 deg": dict(imu=ImuErrorOptions(
            scale_sigma=0.003, cross_axis_sigma=float(np.deg2rad(0.15)))),
    }


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--seeds", type=int, nargs="+", default=[0])
    parser.add_argument("--conditions", type=int, nargs="+", default=[1, 2, 3])
    parser.add_argument("--duration", type=float, default=40.0)
    parser.add_argument("--estimators", nargs="+", choices=ESTIMATORS, default=list(ESTIMATORS))
    parser.add_argument("--cases", nargs="+", choices=list(cases()), default=list(cases()))
    args = parser.parse_args(argv)
    head = f"{'case':<34}{'cond':>5}{'seed':>5}  " + "  ".join(f"{e + ' pos/rel/glob':>26}" for e in args.estimators)
    print(head)
    print("-" * len(head))
    for name in args.cases:
        for cond in args.conditions:
            for seed in args.seeds:
                rec = simulate(SimulationOptions(condition=cond, seed=seed, duration=args.duration, **cases()[name]))
                cells, ekf = [], None
                for est_name in args.estimators:
                    run = timed(run_estimator, est_name, rec, initial=ekf)
                    est = run.value
                    if est_name == "ekf":
                        ekf = est
                    r = evaluate(rec, est, skip=SKIP_S)
                    cells.append(f"{r.pos_rms_mm:7.1f} mm {r.rel_rms_deg:5.2f} {r.glob_rms_deg:5.2f} deg")
                    log(f"  {name} c{cond} s{seed} {est_name}: {run.wall_s:.1f} s")
                print(f"{name:<34}{cond:>5}{seed:>5}  " + "  ".join(f"{c:>26}" for c in cells), flush=True)
    print(f"(RMS after the first {SKIP_S:g} s; the smoother starts from the EKF of the same recording)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
