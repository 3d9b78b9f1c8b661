"""``fgtrack reproduce -o DIR``: the paper's experiment in simulation (see :mod:`fgtrack.experiment`).

3 conditions x trials x {4, 1} magnetometers x {EKF, smoother}; trials in parallel
processes or on a Dask cluster, resumable, with the table (Markdown, CSV) and the
figures (box plots, time series) written to DIR.
"""

from __future__ import annotations

import sys

from fgtrack.errors import InputError


def register(subparsers) -> None:
    """Add the ``reproduce`` subcommand."""
    parser = subparsers.add_parser(
        "reproduce",
        help="run the paper's experiment on simulated trials",
        description="Simulate the paper's three movement conditions, run the EKF and the smoother "
        "with four and with one magnetometer on every trial, and write per-trial results "
        "(DIR/trials, reused when rerun), the table of mean +- std over trials (DIR/table.md, "
        "DIR/table.csv) and the figures (DIR/figures).",
    )
    parser.add_argument("-o", "--output", required=True, metavar="DIR", help="output directory (created)")
    parser.add_argument("--trials", type=int, default=5, metavar="N", help="trials per condition (default 5)")
    parser.add_argument("--duration", type=float, default=70.0, metavar="S", help="trial length (default 70 s)")
    parser.add_argument("--skip", type=float, default=10.0, metavar="S",
                        help="seconds left out of the evaluation (default 10)")
    parser.add_argument("--conditions", type=int, nargs="+", default=[1, 2, 3], choices=[1, 2, 3],
                        metavar="C", help="conditions to run (default 1 2 3)")
    parser.add_argument("--seed-offset", type=int, default=0, metavar="N",
                        help="seed of trial k is N + k (default 0)")
    parser.add_argument("--jobs", type=int, default=None, metavar="N",
                        help="parallel worker processes (default: number of CPUs; 1: in this process)")
    parser.add_argument("--scheduler", default=None, metavar="ADDRESS",
                        help="run the trials on this Dask scheduler (e.g. tcp://host:8786); "
                        "needs the 'cluster' extra")
    parser.add_argument("--no-figures", action="store_true", help="write the tables only")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")
    parser.set_defaults(func=run)


def run(args) -> int:
    """Run or resume the experiment; 0 if every trial has results, 1 if some failed."""
    from fgtrack.experiment import reproduce

    if args.jobs is not None and args.jobs < 1:
        raise InputError(f"--jobs: {args.jobs}, expected at least 1")
    if args.skip < 0:
        raise InputError(f"--skip: {args.skip:g}, expected >= 0")
    if args.scheduler is None:
        check_estimators()
    summary = reproduce(args.output, trials=args.trials, conditions=args.conditions, duration=args.duration,
                        skip=args.skip, seed_offset=args.seed_offset, jobs=args.jobs, scheduler=args.scheduler,
                        figures=not args.no_figures, progress=not args.quiet)
    with open(summary.files["table_md"]) as fh:
        print(fh.read(), end="")
    print()
    for what, path in summary.files.items():
        print(f"wrote {path}")
    if summary.failed:
        print(f"fgtrack reproduce: {len(summary.failed)} trial(s) failed: {', '.join(sorted(summary.failed))} "
              f"(details in {args.output}/trials/*.error.txt; rerun to retry them)", file=sys.stderr)
        return 1
    return 0


def check_estimators() -> None:
    """InputError naming the modules of the experiment this installation lacks."""
    import importlib.util

    missing = [m for m in ("fgtrack.simulation", "fgtrack.ekf", "fgtrack.smoother")
               if importlib.util.find_spec(m) is None]
    if missing:
        raise InputError(f"needs {', '.join(missing)}, which this installation lacks")
