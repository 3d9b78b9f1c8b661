"""The EKF with one magnetometer (the paper's L = 1 case): acquisition versus tracking.

For every condition and seed the trial is filtered with magnetometer 0 alone
(the default start: no fix, the magnet located over a window by the bank of
:mod:`fgtrack.acquisition`), with magnetometer 0 alone started at the true
pose (tracking only, which separates the start from the tracking), and with
all four magnetometers. Printed per trial: position / relative / global
orientation RMS after the skip (``fgtrack.evaluation.evaluate``), the time of
the first fix, the fraction of the evaluated time without a fix and the
position RMS while fixed.

Usage::

    python experiments/single_magnetometer.py                 # conditions 1-3, seeds 0-2, 70 s (minutes)
    python experiments/single_magnetometer.py --seeds 0 --conditions 3 --duration 30
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from fgtrack.ekf import EkfOptions, ErrorStateEkf, _run, run_ekf
from fgtrack.evaluation import evaluate
from fgtrack.rotations import quat_to_rot
from fgtrack.simulation import SimulationOptions, simulate

SKIP_S = 10.0


def truth_start(rec, mags):
    """The EKF on magnetometers ``mags`` started at the true pose (5 mm, 2 deg), velocity and fix."""
    r = rec.select_magnetometers(mags)
    ekf = ErrorStateEkf(r, EkfOptions())
    ref = r.reference
    ekf.start_at(ref.p_tb[0], ref.extra["v_tb"][0], quat_to_rot(ref.q_bt[0]), quat_to_rot(ref.q_gb[0]),
                 0.005, np.deg2rad(2.0))
    return _run(ekf, r), r


def fix_stats(rec, est):
    """First-fix time [s], fraction of evaluated samples without a fix, position RMS while fixed [mm]."""
    lost = est.extra["lost"].astype(bool)
    t = rec.time
    first = float(t[np.argmax(~lost)]) if (~lost).any() else float("nan")
    ev = t >= t[0] + SKIP_S
    err = np.linalg.norm(est.p_tb - rec.reference.p_tb, axis=1) * 1e3
    ok = ev & ~lost
    return first, float(lost[ev].mean()), float(np.sqrt(np.mean(err[ok] ** 2))) if ok.any() else float("nan")


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--conditions", type=int, nargs="+", default=[1, 2, 3])
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--duration", type=float, default=70.0)
    args = ap.parse_args(argv)
    print("| trial | estimate | position RMS [mm] | rel. orientation RMS [deg] | global orientation RMS [deg] "
          "| first fix [s] | no fix [% of evaluated] | position RMS while fixed [mm] | CPU [s] |")
    print("|---|---|---:|---:|---:|---:|---:|---:|---:|")
    for c in args.conditions:
        for s in args.seeds:
            rec = simulate(SimulationOptions(condition=c, seed=s, duration=args.duration))
            for name in ("1 mag", "1 mag, truth start", "4 mags"):
                t0 = time.process_time()
                if name == "1 mag":
                    est, r = run_ekf(rec, EkfOptions(magnetometers=[0])), rec.select_magnetometers([0])
                elif name == "4 mags":
                    est, r = run_ekf(rec, EkfOptions()), rec
                else:
                    est, r = truth_start(rec, [0])
                cpu = time.process_time() - t0
                ev = evaluate(r, est, skip=SKIP_S)
                first, no_fix, fixed = fix_stats(rec, est)
                print(f"| c{c} s{s} | {name} | {ev.pos_rms_mm:.1f} | {ev.rel_rms_deg:.2f} | {ev.glob_rms_deg:.2f} "
                      f"| {first:.1f} | {100 * no_fix:.0f} | {fixed:.1f} | {cpu:.2f} |", flush=True)


if __name__ == "__main__":
    main()
