"""``fgtrack demo [-o DIR]``: simulate a condition-3 trial, filter it, smooth it, compare both.

The README's first command: it needs nothing but an installed fgtrack. It writes
``DIR/recording.h5``, ``DIR/ekf.h5``, ``DIR/smoother.h5`` and ``DIR/demo.png``
(default DIR ``./fgtrack-demo``) and prints the recording's summary and the
comparison table. Parts of fgtrack that an installation lacks are skipped with a
note, so that the demo runs whatever exists.
"""

from __future__ import annotations

import importlib
import os
import time

from fgtrack.errors import InputError

CONDITION = 3


def register(subparsers) -> None:
    """Add the ``demo`` subcommand."""
    parser = subparsers.add_parser(
        "demo",
        help="simulate a trial, filter and smooth it, compare both (start here)",
        description="Simulate a trial of the paper's third condition (trunk and hand moving), run the EKF "
        "and the factor-graph smoother on it, print their accuracy against the simulated truth and "
        "draw the figure. Writes the recording, both estimates and the figure to DIR.",
    )
    parser.add_argument("-o", "--output", default="fgtrack-demo", metavar="DIR",
                        help="output directory (default ./fgtrack-demo)")
    parser.add_argument("--duration", type=float, default=70.0, metavar="S", help="trial length (default 70 s)")
    parser.add_argument("--seed", type=int, default=0, metavar="N", help="simulator seed (default 0)")
    parser.add_argument("--skip", type=float, default=10.0, metavar="S",
                        help="seconds left out of the comparison (default 10)")
    parser.set_defaults(func=run)


def _optional(name: str, attr: str | None = None):
    """The module, or None if this installation lacks it or its ``attr``.

    A module missing *inside* it (a dependency) still raises: that is a broken
    installation, not a missing part.
    """
    try:
        module = importlib.import_module(name)
    except ModuleNotFoundError as exc:
        if exc.name is not None and (name == exc.name or name.startswith(exc.name + ".")):
            return None
        raise
    return module if attr is None or hasattr(module, attr) else None


def _missing(name: str) -> None:
    print(f"note: {name} is not available in this installation; skipped")


def run(args) -> int:
    """Run the demo; 0 on success."""
    if args.duration <= args.skip:
        raise InputError(f"--duration: {args.duration:g} s, expected more than the {args.skip:g} s skipped")
    sim = _optional("fgtrack.simulation", "simulate")
    if sim is None:
        _missing("the simulator (fgtrack.simulation)")
        return 1
    out = args.output
    os.makedirs(out, exist_ok=True)
    recording_io = _optional("fgtrack.recording", "write_estimate")

    t0 = time.perf_counter()
    rec = sim.simulate(sim.SimulationOptions(condition=CONDITION, seed=args.seed, duration=args.duration))
    print(f"simulated condition {CONDITION} (trunk and hand moving), seed {args.seed}, "
          f"{args.duration:g} s, in {time.perf_counter() - t0:.1f} s")
    files = []
    if recording_io is not None:
        path = os.path.join(out, "recording.h5")
        recording_io.write_recording(path, rec)
        files.append(path)
    _print_summary(rec, files[0] if files else "simulated recording")

    estimates = {}
    ekf = _optional("fgtrack.ekf", "run_ekf")
    if ekf is None:
        _missing("the EKF (fgtrack.ekf)")
    else:
        t0 = time.perf_counter()
        estimates["ekf"] = ekf.run_ekf(rec)
        print(f"EKF: {time.perf_counter() - t0:.1f} s")
    smoother = _optional("fgtrack.smoother", "run_smoother")
    if smoother is None:
        _missing("the smoother (fgtrack.smoother)")
    else:
        t0 = time.perf_counter()
        estimates["smoother"] = smoother.run_smoother(rec, initial=estimates.get("ekf"))
        print(f"smoother{' (initialised from the EKF)' if 'ekf' in estimates else ''}: "
              f"{time.perf_counter() - t0:.1f} s")
    if recording_io is not None:
        for name, est in estimates.items():
            path = os.path.join(out, f"{name}.h5")
            recording_io.write_estimate(path, est)
            files.append(path)
    from fgtrack.evaluation import evaluate, format_results
    from fgtrack.plotting import plot_timeseries, save_figure

    if estimates:
        results = {name: evaluate(rec, est, skip=args.skip) for name, est in estimates.items()}
        print()
        print(format_results(results))
    labels = ["EKF" if n == "ekf" else n for n in estimates]
    fig = plot_timeseries(rec, list(estimates.values()), labels=labels, skip=args.skip,
                          title=f"fgtrack demo: condition {CONDITION}, seed {args.seed} "
                          f"(first {args.skip:g} s not shown)")
    path = os.path.join(out, "demo.png")
    save_figure(fig, path)
    files.append(path)
    print()
    _print_files(files)
    if recording_io is not None and estimates:
        last = os.path.join(out, f"{list(estimates)[-1]}.h5")
        print(f"next: fgtrack evaluate {files[0]} {last}")
    return 0


def _print_summary(rec, name: str) -> None:
    summary = _optional("fgtrack.summary", "summarize")
    info = _optional("fgtrack.cli.info", "format_summary")
    if summary is None or info is None:
        print(f"{name}: {rec.n} samples, {rec.setup.n_mag} magnetometers")
        return
    print("\n".join(info.format_summary(summary.summarize(rec), name)))


def _print_files(files) -> None:
    for f in files:
        print(f"wrote {f}")
