"""``fgtrack calibrate magnetometers RECORDING -o CALIBRATION.toml``: hard- and soft-iron calibration."""

from __future__ import annotations


def register(subparsers) -> None:
    """Add the ``calibrate`` subcommand group."""
    parser = subparsers.add_parser("calibrate", help="calibrate sensors from a recording",
                                   description="Calibrate sensors from a dedicated recording.")
    sub = parser.add_subparsers(dest="target", metavar="WHAT", parser_class=type(parser))
    p = sub.add_parser(
        "magnetometers", help="hard- and soft-iron calibration (ellipsoid fit)",
        description="From a recording of the board turned through many orientations in the earth field with "
        "the magnet away: each magnetometer's map and offset (ellipsoid fit, with covariance) and, from the base "
        "gyroscope, its calibrated frame's rotation q_bl. Reference the file from the setup file "
        "(calibration = ...) and `fgtrack import csv` applies it and writes /setup/sigma/mag_map.")
    p.add_argument("recording", metavar="RECORDING", help="recording (.h5), /mag uncalibrated")
    p.add_argument("-o", "--output", required=True, metavar="CALIBRATION.toml")
    p.add_argument("--figure", metavar="FILE.png", help="also draw |B| before/after and the orientations covered")
    p.add_argument("--no-orientation", action="store_true", help="do not estimate q_bl from the gyroscope")
    p.set_defaults(func=run)
    parser.set_defaults(func=lambda args: parser.print_help() or 2)


def run(args) -> int:
    """Calibrate, write the calibration file, print the report."""
    from fgtrack.mag_calibration import CalibrationOptions, calibrate_recording, plot_calibration, write_calibration
    from fgtrack.plotting import check_figure_path
    from fgtrack.recording import read_recording

    if args.figure:
        check_figure_path(args.figure)               # before the work, not after it
    rec = read_recording(args.recording)
    cal = calibrate_recording(rec, CalibrationOptions(estimate_orientation=not args.no_orientation))
    cal.source = args.recording
    write_calibration(args.output, cal)
    if args.figure:
        plot_calibration(args.figure, rec, cal)
    print("\n".join(cal.report))
    print(f"wrote {args.output}")
    return 0
