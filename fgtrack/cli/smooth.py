"""``fgtrack smooth RECORDING -o ESTIMATE``: the offline factor-graph smoother.

Options map one to one onto :class:`fgtrack.smoother.SmootherOptions`:
``--magnetometers 0,2`` (subset), ``--lag S`` (fixed-lag mode),
``--covariance`` (marginal covariance of p_tb), ``--calibrate none|geometry|full``,
``--keyframe-spacing N`` (samples per keyframe).
The initial guess is the EKF's (:func:`fgtrack.ekf.run_ekf`), run on the same
magnetometers. A trunk-only recording goes to the orientation smoother
(:func:`fgtrack.orientation.run_orientation_smoother`; ``--magnetometers`` and
``--verbose`` apply). Bad values raise InputError: one line on stderr, exit status 2.
"""

from __future__ import annotations


def register(subparsers) -> None:
    """Add the ``smooth`` subcommand."""
    parser = subparsers.add_parser(
        "smooth",
        help="estimate the trajectory with the factor-graph smoother",
        description="Smooth a recording offline (GTSAM factor graph, Levenberg-Marquardt, self-calibration "
        "of the magnetic model) and write an estimate file (method 'smoother').",
    )
    parser.add_argument("recording", metavar="RECORDING", help="recording file (.h5)")
    parser.add_argument("-o", "--output", required=True, metavar="ESTIMATE", help="estimate file to write (.h5)")
    parser.add_argument("--magnetometers", metavar="LIST",
                        help="comma-separated magnetometer indices to use, e.g. 0,2 (default: all)")
    parser.add_argument("--lag", type=float, metavar="S", help="fixed-lag mode with this lag in s (default: batch)")
    parser.add_argument("--covariance", action="store_true", help="also write the marginal covariance of p_tb")
    parser.add_argument("--calibrate", default="full", metavar="MODE",
                        help="self-calibration: none, geometry (moment scale, magnet offset, magnetometer "
                        "positions) or full (also a 3x3 map per magnetometer; default)")
    parser.add_argument("--keyframe-spacing", type=int, default=None, metavar="N",
                        help="samples per keyframe (default: SmootherOptions.keyframe_spacing, 2; 1: every sample); "
                        "every magnetometer sample is still "
                        "used, predicted from its keyframe by the preintegrated IMU data")
    parser.add_argument("--calibration-from", metavar="ESTIMATE",
                        help="carry over the calibration of an earlier smoothed trial of the same setup (an estimate "
                        "written with --covariance): its posterior replaces the /setup/sigma priors")
    parser.add_argument("--verbose", action="store_true", help="print one line per iteration")
    parser.add_argument("--quiet", action="store_true", help="no progress bar (it is drawn on a terminal only)")
    from fgtrack.cli import add_unit_check_option

    add_unit_check_option(parser)
    parser.set_defaults(func=run)


def parse_magnetometers(text: str | None):
    """``"0,2"`` -> [0, 2]; None -> None; InputError if malformed."""
    from fgtrack.errors import InputError

    if text is None:
        return None
    try:
        return [int(p) for p in text.split(",")]
    except ValueError:
        raise InputError(f"--magnetometers {text!r}: expected comma-separated indices such as 0,2") from None


def run(args) -> int:
    """Read, smooth, write; print a one-line summary. 0 on success."""
    from fgtrack.progress import progress_bar
    from fgtrack.recording import read_recording, write_estimate
    from fgtrack.smoother import SmootherOptions, run_smoother

    from fgtrack.smoother.calibration import CalibrationPrior, check_mode
    from fgtrack.recording import read_estimate

    spacing = {} if args.keyframe_spacing is None else {"keyframe_spacing": args.keyframe_spacing}
    prior = None
    if args.calibration_from is not None:
        prior = CalibrationPrior.from_extra(read_estimate(args.calibration_from).extra, source=args.calibration_from)
    options = SmootherOptions(magnetometers=parse_magnetometers(args.magnetometers), lag=args.lag,
                              covariance=args.covariance, calibrate=args.calibrate, verbose=args.verbose,
                              calibration_prior=prior, **spacing)
    check_mode(args.calibrate)
    rec = read_recording(args.recording, check_units=not args.no_unit_check)
    if rec.trunk_only:
        return _run_trunk_only(args, rec)
    with progress_bar(None, "smooth, LM iterations", unit="it", enabled=not args.quiet) as bar:
        def on_iteration(entry):
            bar.set_postfix_str(f"cost {entry['cost']:.6g}", refresh=False)
            bar.update(1)

        options.on_iteration = on_iteration
        est = run_smoother(rec, options)
    write_estimate(args.output, est)
    a = est.attrs
    kf = f", keyframe every {a['keyframe_spacing']} samples" if a.get("keyframe_spacing", 1) != 1 else ""
    print(f"{args.output}: smoother ({a['mode']}, calibrate {a['calibrate']}{kf}), {est.time.size} samples, "
          f"{a['iterations']} iterations, cost {a['final_cost']:.6g}, {a['smoother_seconds']:.1f} s"
          + ("" if a["converged"] else " (not converged: stopped at the iteration limit)"))
    return 0


def _run_trunk_only(args, rec) -> int:
    """The orientation smoother (:func:`fgtrack.orientation.run_orientation_smoother`) for a trunk-only recording."""
    from fgtrack.errors import InputError
    from fgtrack.orientation import OrientationOptions, run_orientation_smoother
    from fgtrack.recording import write_estimate

    if (args.lag is not None or args.calibration_from is not None or args.keyframe_spacing is not None
            or args.covariance or args.calibrate != "full"):
        raise InputError(f"{args.recording}: a trunk-only recording; --lag, --calibration-from, --keyframe-spacing, "
                         "--covariance and --calibrate apply to the hand-pose smoother only (the orientation "
                         "smoother always calibrates the magnetometers and writes /cov/q_gb)")
    mags = parse_magnetometers(args.magnetometers)
    est = run_orientation_smoother(rec, OrientationOptions(magnetometers=None if mags is None else tuple(mags)),
                                   verbose=args.verbose)
    write_estimate(args.output, est)
    a = est.attrs
    print(f"{args.output}: orientation smoother, {est.time.size} samples, {a['keyframes']} keyframes, "
          f"{a['iterations']} iterations, cost {a['final_cost']:.6g}, {a['smoother_seconds']:.1f} s"
          + ("" if a["converged"] else " (not converged: stopped at the iteration limit)"))
    return 0
