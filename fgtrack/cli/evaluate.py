"""``fgtrack evaluate RECORDING ESTIMATE...``: accuracy of estimates against the recording's reference.

The metrics come from :func:`fgtrack.evaluation.evaluate`; this module reads the
files and formats the result: a table with one column per estimate (labelled by
its ``method``, and file name where two share one), or with ``--json`` one JSON
object with the keys documented in :class:`fgtrack.evaluation.EvaluationResult`
(a list of them for several estimates).
"""

from __future__ import annotations

import json
import sys

from fgtrack.errors import InputError


def register(subparsers) -> None:
    """Add the ``evaluate`` subcommand."""
    parser = subparsers.add_parser(
        "evaluate",
        help="compare estimates with the recording's reference, side by side",
        description="Position RMS and 95th percentile, relative and global orientation RMS (with its heading "
        "and inclination parts), coverage, SNR below 0.5 dB and, with a covariance, the NEES of estimates "
        "against the reference of their recording, after the first --skip seconds and over the samples "
        "/reference/valid marks. A trunk-only recording has the global orientation errors alone.",
    )
    parser.add_argument("recording", metavar="RECORDING", help="recording file with a /reference (.h5)")
    parser.add_argument("estimates", metavar="ESTIMATE", nargs="+", help="estimate file(s) (.h5), side by side")
    add_evaluation_options(parser)
    parser.add_argument("--json", action="store_true",
                        help="print one JSON object (a list of them for several estimates)")
    from fgtrack.cli import add_unit_check_option

    add_unit_check_option(parser)
    parser.set_defaults(func=run)


def add_evaluation_options(parser) -> None:
    """``--skip``, ``--align-time``, ``--align-rotation``, ``--max-offset`` (shared with other commands)."""
    parser.add_argument("--skip", type=float, default=None, metavar="S",
                        help="seconds left out after the start (default 10, as in the paper; 0 where the "
                        "reference has /reference/valid, which then says what counts)")
    parser.add_argument("--align-time", action="store_true",
                        help="estimate the reference's time offset from the hand's angular speed and apply it")
    parser.add_argument("--align-rotation", action="store_true",
                        help="estimate constant rotations between the reference's and the sensors' frames "
                        "(hand frame, global frame) and apply them; for optical references, not simulations")
    parser.add_argument("--max-offset", type=float, default=1.0, metavar="S",
                        help="half-width of the time-offset search (default 1 s)")


def default_skip(rec) -> float:
    """``--skip`` when not given: 0 where ``/reference/valid`` marks what counts, else the paper's 10 s."""
    from fgtrack.evaluation import DEFAULT_SKIP_S

    return 0.0 if rec.reference is not None and rec.reference.valid is not None else DEFAULT_SKIP_S


def run(args) -> int:
    """Evaluate ``args.estimates`` against ``args.recording``'s reference; 0 on success."""
    from fgtrack.cli.plot import labels_for
    from fgtrack.evaluation import evaluate, format_results, magnetometers_used
    from fgtrack.recording import read_estimate, read_recording

    if args.skip is not None and args.skip < 0:
        raise InputError(f"--skip: {args.skip:g}, expected >= 0")
    if args.max_offset <= 0:
        raise InputError(f"--max-offset: {args.max_offset:g}, expected > 0")
    rec = read_recording(args.recording, check_units=not args.no_unit_check)
    if rec.reference is None:
        raise InputError(f"/reference: missing, cannot evaluate (in {args.recording})")
    skip = default_skip(rec) if args.skip is None else args.skip
    ests = [read_estimate(path) for path in args.estimates]
    results = {}
    for label, path, est in zip(labels_for(ests, args.estimates), args.estimates, ests):
        subset = magnetometers_used(est, rec.setup.n_mag)
        # SNR statistics of the magnetometers the estimator used
        used = rec if subset is None else rec.select_magnetometers(subset)
        result = evaluate(used, est, skip=skip, align_time=args.align_time,
                          align_rotation=args.align_rotation, max_offset=args.max_offset)
        if result.n_reference == 0:
            raise InputError(f"--skip {skip:g}: no reference sample left (in {args.recording})")
        if result.n_covered == 0:
            print(f"fgtrack evaluate: warning: {path} covers none of the {result.n_reference} reference "
                  "samples (an estimate of another recording?)", file=sys.stderr)
        results[label] = result
    if args.json:
        dicts = [r.to_dict() for r in results.values()]
        print(json.dumps(dicts[0] if len(dicts) == 1 else dicts, indent=2, allow_nan=False))
    else:
        print(f"{', '.join(args.estimates)} against {args.recording}")
        print(format_results(results))
    return 0
