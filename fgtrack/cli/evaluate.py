"""``fgtrack evaluate RECORDING ESTIMATE``: accuracy of an estimate against the recording's reference.

The metrics come from :func:`fgtrack.evaluation.evaluate`; this module reads the
files and formats the result (a table, or with ``--json`` one JSON object with the
keys documented in :class:`fgtrack.evaluation.EvaluationResult`).
"""

from __future__ import annotations

import json
import sys

from fgtrack.errors import InputError


def register(subparsers) -> None:
    """Add the ``evaluate`` subcommand."""
    parser = subparsers.add_parser(
        "evaluate",
        help="compare an estimate with the recording's reference",
        description="Position RMS and 95th percentile, relative and global orientation RMS, coverage, "
        "SNR below 0.5 dB and, with a covariance, the NEES of an estimate against the reference "
        "of its recording, after the first --skip seconds.",
    )
    parser.add_argument("recording", metavar="RECORDING", help="recording file with a /reference (.h5)")
    parser.add_argument("estimate", metavar="ESTIMATE", help="estimate file (.h5)")
    add_evaluation_options(parser)
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    parser.set_defaults(func=run)


def add_evaluation_options(parser) -> None:
    """``--skip``, ``--align-time``, ``--align-rotation``, ``--max-offset`` (shared with other commands)."""
    parser.add_argument("--skip", type=float, default=10.0, metavar="S",
                        help="seconds left out after the start (default 10, as in the paper)")
    parser.add_argument("--align-time", action="store_true",
                        help="estimate the reference's time offset from the hand's angular speed and apply it")
    parser.add_argument("--align-rotation", action="store_true",
                        help="estimate constant rotations between the reference's and the sensors' frames "
                        "(hand frame, global frame) and apply them; for optical references, not simulations")
    parser.add_argument("--max-offset", type=float, default=1.0, metavar="S",
                        help="half-width of the time-offset search (default 1 s)")


def run(args) -> int:
    """Evaluate ``args.estimate`` against ``args.recording``'s reference; 0 on success."""
    from fgtrack.evaluation import evaluate, format_results, magnetometers_used
    from fgtrack.recording import read_estimate, read_recording

    if args.skip < 0:
        raise InputError(f"--skip: {args.skip:g}, expected >= 0")
    if args.max_offset <= 0:
        raise InputError(f"--max-offset: {args.max_offset:g}, expected > 0")
    rec = read_recording(args.recording)
    if rec.reference is None:
        raise InputError(f"/reference: missing, cannot evaluate (in {args.recording})")
    est = read_estimate(args.estimate)
    subset = magnetometers_used(est, rec.setup.n_mag)
    if subset is not None:  # SNR statistics of the magnetometers the estimator used
        rec = rec.select_magnetometers(subset)
    result = evaluate(rec, est, skip=args.skip, align_time=args.align_time,
                      align_rotation=args.align_rotation, max_offset=args.max_offset)
    if result.n_reference == 0:
        raise InputError(f"--skip {args.skip:g}: no reference sample left (in {args.recording})")
    if result.n_covered == 0:
        print(f"fgtrack evaluate: warning: {args.estimate} covers none of the {result.n_reference} reference "
              "samples (an estimate of another recording?)", file=sys.stderr)
    if args.json:
        print(json.dumps(result.to_dict(), indent=2, allow_nan=False))
    else:
        print(f"{args.estimate} against {args.recording}")
        print(format_results({est.method: result}))
    return 0
