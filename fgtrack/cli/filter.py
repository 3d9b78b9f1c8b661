"""``fgtrack filter RECORDING -o ESTIMATE [--magnetometers 0,1,...] [--kinematics full|paper] [--geometry MODE] [--base-acc-bias MODE]``.

Runs the causal EKF (:func:`fgtrack.ekf.run_ekf`) with its documented
defaults and writes the estimate file (with ``/cov/p_tb``); a trunk-only
recording goes to the orientation EKF
(:func:`fgtrack.orientation.run_orientation_ekf`: ``/q_gb``, ``/cov/q_gb``). ``--magnetometers 0``
is the paper's single-magnetometer case. Bad input raises InputError, which the
CLI framework turns into one line on stderr and exit status 2.
"""

from __future__ import annotations

import time

import numpy as np

from fgtrack.cli import add_unit_check_option
from fgtrack.ekf import EkfOptions, run_ekf
from fgtrack.errors import InputError
from fgtrack.progress import progress_bar
from fgtrack.recording import read_recording, write_estimate


def register(subparsers) -> None:
    """Add the ``filter`` subcommand."""
    parser = subparsers.add_parser(
        "filter",
        help="estimate hand pose causally with the EKF",
        description="Run the causal error-state EKF over a recording and write an estimate file.",
    )
    parser.add_argument("recording", metavar="RECORDING", help="recording file (.h5)")
    parser.add_argument("-o", "--output", metavar="ESTIMATE", required=True, help="estimate file to write (.h5)")
    parser.add_argument("--magnetometers", metavar="L0,L1,...",
                        help="comma-separated magnetometer indices to use (default: all; 0 alone is the "
                             "paper's single-magnetometer case)")
    parser.add_argument("--kinematics", choices=("full", "paper"), default="full",
                        help="relative acceleration with the rotating-frame terms (full, default) or as "
                             "the paper's eq. 19 (paper)")
    parser.add_argument("--geometry", choices=("none", "consider", "estimate"), default="none",
                        help="the magnet's offset and the magnetometers' positions (setup sigmas): not in the "
                             "state (none, default), consider states whose uncertainty enters the covariance "
                             "(consider), or estimated (estimate)")
    parser.add_argument("--base-acc-bias", choices=("none", "consider"), default="none",
                        help="the base accelerometer's bias (prior: the noise model's turn-on bias): not in the "
                             "state (none, default) or a consider state that bounds the trunk tilt's variance "
                             "(consider)")
    add_unit_check_option(parser)
    parser.add_argument("--quiet", action="store_true", help="no progress bar (it is drawn on a terminal only)")
    parser.set_defaults(func=run)


def parse_indices(text: str | None) -> tuple | None:
    """``"0,2"`` -> ``(0, 2)``; None stays None.

    Raises
    ------
    InputError
        For anything but comma-separated non-negative integers.
    """
    if text is None:
        return None
    parts = [p.strip() for p in text.split(",")]
    if not parts or not all(p.isdigit() for p in parts):
        raise InputError(f"--magnetometers {text!r}: expected comma-separated indices such as 0,1,3")
    return tuple(int(p) for p in parts)


def run(args) -> int:
    """Read ``args.recording``, filter it, write ``args.output``; 0 on success."""
    mags = parse_indices(args.magnetometers)
    rec = read_recording(args.recording, check_units=not args.no_unit_check)
    if mags is not None and any(m >= rec.setup.n_mag for m in mags):
        raise InputError(f"--magnetometers {args.magnetometers}: the recording has magnetometers "
                         f"0..{rec.setup.n_mag - 1}")
    start = time.perf_counter()
    if rec.trunk_only:
        from fgtrack.orientation import OrientationOptions, run_orientation_ekf

        if args.kinematics != "full" or args.geometry != "none" or args.base_acc_bias != "none":
            raise InputError(f"{args.recording}: a trunk-only recording; --kinematics, --geometry and "
                             "--base-acc-bias apply to the hand-pose EKF only")

        est = run_orientation_ekf(rec, OrientationOptions(magnetometers=mags))
    else:
        with progress_bar(rec.n, "filter", unit="sample", enabled=not args.quiet) as bar:
            est = run_ekf(rec, EkfOptions(magnetometers=mags, kinematics=args.kinematics, geometry=args.geometry,
                                    base_acc_bias=args.base_acc_bias), progress=bar.update)
    elapsed = time.perf_counter() - start
    write_estimate(args.output, est)
    duration = float(rec.time[-1] - rec.time[0]) if rec.n > 1 else 0.0
    print(f"{args.output}: EKF estimate of {rec.n} samples ({duration:.1f} s) in {elapsed:.2f} s")
    banks = int(est.attrs.get("acquisition_banks", 0))
    if banks:
        lost = np.asarray(est.extra.get("lost", np.zeros(rec.n)))
        print(f"  {banks} bank(s) of hypotheses tested, {int(est.attrs.get('acquisition_banks_adopted', 0))} "
              f"replaced the fix; no fix for {lost.mean() * 100:.0f} % of the samples")
    return 0
