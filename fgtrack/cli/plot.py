"""``fgtrack plot RECORDING ESTIMATE... -o FIG``: the time-series figure of a run (paper Figs. 4-7).

Distance, position error and components; relative and global orientation angles
and errors; the SNR, with the periods above 0.5 dB shaded. A trunk-only recording
gets the global orientation error over time with its heading and inclination
parts apart (:func:`fgtrack.plotting.plot_orientation_timeseries`). Several estimates are
overlaid, labelled by their ``method`` attribute (and file name where two share one).
The SNR is that of the magnetometers the estimates used (attribute ``magnetometers``)
if they all used the same ones, else of all magnetometers.
"""

from __future__ import annotations

import os

from fgtrack.errors import InputError


def register(subparsers) -> None:
    """Add the ``plot`` subcommand."""
    parser = subparsers.add_parser(
        "plot",
        help="draw estimates against the reference over time",
        description="Draw one or more estimates of a recording (and its reference, if any) over time: "
        "distance and position, relative and global orientation angles, their errors and the "
        "magnetometers' SNR, with the periods of SNR above 0.5 dB shaded. PNG, PDF or SVG by extension.",
    )
    parser.add_argument("recording", metavar="RECORDING", help="recording file (.h5)")
    parser.add_argument("estimates", metavar="ESTIMATE", nargs="+", help="estimate file(s) (.h5)")
    parser.add_argument("-o", "--output", required=True, metavar="FIG", help="figure file (.png, .pdf or .svg)")
    parser.add_argument("--skip", type=float, default=0.0, metavar="S",
                        help="start the plot this many seconds after the start (default 0)")
    parser.add_argument("--title", default=None, help="figure title (default: the recording's file name)")
    from fgtrack.cli import add_unit_check_option

    add_unit_check_option(parser)
    parser.set_defaults(func=run)


def labels_for(estimates, paths) -> list[str]:
    """Each estimate's method, with its file name where two estimates share a method."""
    methods = [e.method for e in estimates]
    return [m if methods.count(m) == 1 else f"{m} ({os.path.basename(p)})" for m, p in zip(methods, paths)]


def run(args) -> int:
    """Read the files, draw, write ``args.output``; 0 on success."""
    from fgtrack.evaluation import magnetometers_used
    from fgtrack.plotting import plot_timeseries, save_figure
    from fgtrack.recording import read_estimate, read_recording

    ext = os.path.splitext(args.output)[1].lower()
    if ext not in (".png", ".pdf", ".svg"):
        raise InputError(f"{args.output}: unknown figure format {ext or '(none)'!r}, expected .png, .pdf or .svg")
    if args.skip < 0:
        raise InputError(f"--skip: {args.skip:g}, expected >= 0")
    rec = read_recording(args.recording, check_units=not args.no_unit_check)
    if rec.time[-1] - rec.time[0] <= args.skip:
        raise InputError(f"--skip {args.skip:g}: longer than the recording ({rec.time[-1] - rec.time[0]:.3g} s)")
    ests = [read_estimate(p) for p in args.estimates]
    subsets = {tuple(magnetometers_used(e, rec.setup.n_mag) or ()) for e in ests}
    if len(subsets) == 1 and subsets != {()}:  # every estimate used the same magnetometers: shade by their SNR
        rec = rec.select_magnetometers(list(subsets.pop()))
    title = args.title if args.title is not None else os.path.basename(args.recording)
    fig = plot_timeseries(rec, ests, labels=labels_for(ests, args.estimates), skip=args.skip, title=title)
    save_figure(fig, args.output)
    print(f"wrote {args.output}")
    return 0
