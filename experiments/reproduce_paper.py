"""Reproduce Kortier et al.'s experiment in simulation: the table and figures the README cites.

    python experiments/reproduce_paper.py                 # 3 conditions x 5 trials x 70 s (the paper)
    python experiments/reproduce_paper.py --trials 1 --duration 12 --skip 2 -o /tmp/tiny   # smoke test

Runs the same runner as ``fgtrack reproduce`` (:func:`fgtrack.experiment.reproduce`):
per-trial results in ``OUT/trials`` (reused when rerun: an interrupted run resumes),
``OUT/table.md`` and ``OUT/table.csv`` (mean +- std over trials per condition x
magnetometers x method: position RMS, relative and global orientation RMS, share of
time with SNR below 0.5 dB), ``OUT/results.json``, and ``OUT/figures/`` (box plots
like Fig. 8, time series like Figs. 4-7 for the first trial of each condition).
Default OUT: ``experiments/results/`` next to this script.
"""

from __future__ import annotations

import argparse
import os
import sys

HERE = os.path.dirname(os.path.abspath(__file__))


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("-o", "--output", default=os.path.join(HERE, "results"), metavar="DIR",
                        help="output directory (default experiments/results)")
    parser.add_argument("--trials", type=int, default=5, help="trials per condition (default 5, as the paper)")
    parser.add_argument("--duration", type=float, default=70.0, help="trial length in s (default 70)")
    parser.add_argument("--skip", type=float, default=10.0, help="seconds not evaluated (default 10)")
    parser.add_argument("--conditions", type=int, nargs="+", default=[1, 2, 3], choices=[1, 2, 3])
    parser.add_argument("--seed-offset", type=int, default=0, help="seed of trial k is this + k")
    parser.add_argument("--jobs", type=int, default=None, help="worker processes (default: CPUs)")
    parser.add_argument("--scheduler", default=None, help="Dask scheduler address (optional)")
    parser.add_argument("--no-figures", action="store_true")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")
    return parser


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    from fgtrack.errors import InputError
    from fgtrack.experiment import reproduce

    try:
        summary = reproduce(args.output, trials=args.trials, conditions=args.conditions, duration=args.duration,
                            skip=args.skip, seed_offset=args.seed_offset, jobs=args.jobs, scheduler=args.scheduler,
                            figures=not args.no_figures, progress=not args.quiet)
    except InputError as exc:
        print(f"reproduce_paper: error: {exc}", file=sys.stderr)
        return 2
    with open(summary.files["table_md"]) as fh:
        print(fh.read())
    for path in summary.files.values():
        print(f"wrote {path}")
    if summary.failed:
        print(f"reproduce_paper: {len(summary.failed)} trial(s) failed: {', '.join(sorted(summary.failed))}",
              file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
