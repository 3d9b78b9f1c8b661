"""Condition 2 with the calibration carried over from a condition-3 trial of the same lab.

In condition 2 the hand does not move relative to the trunk, and the residual
magnetometer maps' action on the (constant, in frame b) vertical earth field is
indistinguishable from a few millimetres of magnet position
(docs/calibration-observability.md). A lab calibrates once in a trial whose
motion separates them and reuses the result: for each lab (``lab_seed``), a
condition-3 trial is smoothed with its calibration's posterior sigma
(``calibration_covariance``), then a condition-2 trial of the same lab (other
seed: another movement) is filtered, smoothed with the /setup priors, and
smoothed with the carried-over calibration
(``SmootherOptions.calibration_prior``; CLI ``fgtrack smooth --calibration-from``).
Prints the position RMS after the first 10 s of each.

Usage: ``python experiments/calibration_carry_over.py [--labs 0 1 2 3 4] [--duration 70]``
"""

from __future__ import annotations

import argparse
import sys

import numpy as np

from fgtrack.smoother.calibration import CalibrationPrior
from fgtrack.ekf import run_ekf
from fgtrack.evaluation import evaluate
from fgtrack.simulation import SimulationOptions, simulate
from fgtrack.smoother import SmootherOptions, run_smoother

SKIP_S = 10.0


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--labs", type=int, nargs="+", default=[0, 1, 2, 3, 4])
    parser.add_argument("--duration", type=float, default=70.0)
    args = parser.parse_args(argv)
    rms = lambda rec, est: evaluate(rec, est, skip=SKIP_S).pos_rms_mm  # noqa: E731
    head = (f"{'lab':>4}{'cond-3 calibration trial':>26}{'cond-2 EKF':>12}{'setup priors':>14}"
            f"{'carried over':>14}{'ratio to EKF':>14}")
    print(head)
    print("-" * len(head))
    rows = []
    for lab in args.labs:
        calib = simulate(SimulationOptions(condition=3, seed=1000 + lab, duration=args.duration, lab_seed=lab))
        est_calib = run_smoother(calib, SmootherOptions(calibration_covariance=True))
        prior = CalibrationPrior.from_extra(est_calib.extra)
        rec = simulate(SimulationOptions(condition=2, seed=lab, duration=args.duration, lab_seed=lab))
        ekf = run_ekf(rec)
        plain = run_smoother(rec, initial=ekf)
        carried = run_smoother(rec, SmootherOptions(calibration_prior=prior), initial=ekf)
        row = (rms(calib, est_calib), rms(rec, ekf), rms(rec, plain), rms(rec, carried))
        rows.append(row)
        print(f"{lab:>4}{row[0]:>23.1f} mm{row[1]:>9.1f} mm{row[2]:>11.1f} mm{row[3]:>11.1f} mm"
              f"{row[3] / row[1]:>14.2f}", flush=True)
    r = np.array(rows)
    print(f"{'mean':>4}{r[:, 0].mean():>23.1f} mm{r[:, 1].mean():>9.1f} mm{r[:, 2].mean():>11.1f} mm"
          f"{r[:, 3].mean():>11.1f} mm{r[:, 3].mean() / r[:, 1].mean():>14.2f}")
    print(f"(position RMS after the first {SKIP_S:g} s; {args.duration:g} s trials, 4 magnetometers)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
