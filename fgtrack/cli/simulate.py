"""``fgtrack simulate``: write a simulated trial of one of the paper's three conditions.

Bad option values (condition 4, no magnetometers, a negative duration) raise
InputError from :meth:`fgtrack.simulation.SimulationOptions.validate`, which the
CLI framework prints as one line with exit status 2.
"""

from __future__ import annotations

import numpy as np


def register(subparsers) -> None:
    """Add the ``simulate`` subcommand."""
    parser = subparsers.add_parser(
        "simulate",
        help="simulate a trial and write it as a recording",
        description="Simulate a seated trial (1: static trunk, reaching hand; 2: turning trunk, still hand; "
        "3: pick and place) with MTw-like IMUs, chest magnetometers and a hand magnet, and write a "
        "recording with the truth under /reference.",
    )
    # Values are range-checked by SimulationOptions.validate (InputError), not by argparse choices,
    # so that every bad value gets the same one-line message format.
    parser.add_argument("--condition", type=int, required=True, help="trial condition: 1, 2 or 3")
    parser.add_argument("--seed", type=int, required=True, help="random seed (non-negative integer)")
    parser.add_argument("--duration", type=float, default=70.0, help="duration in s (default 70)")
    parser.add_argument("--magnetometers", type=int, default=4, metavar="L",
                        help="number of chest magnetometers, at least 1 (default 4)")
    parser.add_argument("--ideal", action="store_true",
                        help="no sensor errors, dipole field, exact setup (for testing estimators)")
    parser.add_argument("--unit", default="normalized", help="unit of /mag: normalized (default) or uT")
    parser.add_argument("-o", "--output", required=True, metavar="FILE", help="recording file to write (.h5)")
    parser.set_defaults(func=run)


def run(args) -> int:
    """Simulate, write ``args.output`` and print a one-line summary; 0 on success."""
    from fgtrack.recording import write_recording
    from fgtrack.simulation import SimulationOptions, simulate

    options = SimulationOptions(condition=args.condition, seed=args.seed, duration=args.duration,
                                n_mag=args.magnetometers, mag_unit=args.unit, ideal=args.ideal)
    rec = simulate(options)
    write_recording(args.output, rec)
    print(summary_line(args.output, rec))
    return 0


def summary_line(path: str, rec) -> str:
    """One line describing a simulated recording: what, how long, signal and dropouts."""
    from fgtrack.models.magnetic import snr_db

    y = rec.mag if rec.setup.mag_unit == "normalized" else rec.mag / rec.setup.earth_field_uT
    with np.errstate(invalid="ignore"):
        best = np.nanmax(np.where(np.isnan(y[..., 0]), -np.inf, snr_db(y)), axis=1)
    lost = np.mean(np.isnan(rec.base_gyr[:, 0]))
    a = rec.attrs
    kind = "ideal" if a["ideal"] else "realistic"
    return (f"{path}: condition {a['condition']}, seed {a['seed']}, {kind}, {rec.n} samples "
            f"({rec.time[-1] - rec.time[0] + rec.dt:.1f} s at {1.0 / rec.dt:.0f} Hz), L={rec.setup.n_mag} "
            f"magnetometers ({rec.setup.mag_unit}), best SNR above 0.5 dB {100 * np.mean(best > 0.5):.1f}% "
            f"of samples, base IMU lost {100 * lost:.1f}%")
