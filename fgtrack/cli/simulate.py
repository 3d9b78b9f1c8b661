"""``fgtrack simulate``: write a simulated trial of one of the paper's three conditions.

Bad option values (condition 4, no magnetometers, a negative duration) raise
InputError from :meth:`fgtrack.simulation.SimulationOptions.validate`, which the
CLI framework prints as one line with exit status 2.

Fault flags (:mod:`fgtrack.simulation.faults`; they apply with ``--ideal`` too):
``--packet-loss RATE``, ``--gap START:DURATION``, ``--mag-range UT``,
``--out-of-reach START:DURATION``, ``--disturbance MAG:START:DURATION``
(times in s). Malformed values (``--gap 30``, ``--disturbance a:1:2``) are
InputErrors too.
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
    parser.add_argument("--lab-seed", type=int, default=None, metavar="N",
                        help="seed of the lab (setup errors, magnetometer calibration residuals): trials sharing it "
                        "are movements in one unchanged lab (default: from --seed)")
    parser.add_argument("--duration", type=float, default=70.0, help="duration in s (default 70)")
    parser.add_argument("--magnetometers", type=int, default=4, metavar="L",
                        help="number of chest magnetometers, at least 1 (default 4)")
    parser.add_argument("--ideal", action="store_true",
                        help="no sensor errors, dipole field, exact setup (for testing estimators)")
    parser.add_argument("--unit", default="normalized", help="unit of /mag: normalized (default) or uT")
    parser.add_argument("--rate", type=float, default=60.0, metavar="HZ",
                        help="sample rate in Hz (default 60; any rate, e.g. 285.714 for a 2000/7 Hz IMU)")
    parser.add_argument("--trunk-only", action="store_true",
                        help="the base unit alone (its IMU and magnetometers; no hand unit, no magnet), "
                        "with the truth /reference/q_gb; --magnetometers 1 is a 9-axis IMU")
    faults = parser.add_argument_group("faults", "inject sensor faults and disturbances (times in s, inside the trial)")
    faults.add_argument("--packet-loss", metavar="RATE", help="share of samples each unit loses, 0 <= RATE < 0.5 "
                        "(replaces the default 0.01)")
    faults.add_argument("--gap", metavar="START:DURATION", help="every unit (both IMUs, all magnetometers) "
                        "missing for this period")
    faults.add_argument("--mag-range", metavar="UT", help="magnetometer saturation limit in uT (default 130)")
    faults.add_argument("--out-of-reach", metavar="START:DURATION", help="the hand moves out of the magnet's "
                        "reach (>= 0.8 m from every magnetometer) and back within this period")
    faults.add_argument("--disturbance", metavar="MAG:START:DURATION", help="a steel object near magnetometer "
                        "MAG (0-based) for this period")
    parser.add_argument("-o", "--output", required=True, metavar="FILE", help="recording file to write (.h5)")
    parser.set_defaults(func=run)


def run(args) -> int:
    """Simulate, write ``args.output`` and print a one-line summary; 0 on success."""
    from fgtrack.recording import write_recording
    from fgtrack.simulation import SimulationOptions, simulate, simulate_trunk_only

    options = SimulationOptions(condition=args.condition, seed=args.seed, duration=args.duration,
                                rate=args.rate, n_mag=args.magnetometers, mag_unit=args.unit, ideal=args.ideal,
                                faults=fault_options(args), lab_seed=args.lab_seed)
    rec = simulate_trunk_only(options) if args.trunk_only else simulate(options)
    write_recording(args.output, rec)
    print(summary_line(args.output, rec))
    return 0


def _fields(flag: str, text: str, kinds: tuple) -> tuple:
    """Split ``text`` at colons into len(kinds) values converted by ``kinds``; InputError if it does not fit."""
    from fgtrack.errors import InputError

    parts = text.split(":")
    names = {2: "START:DURATION", 3: "MAG:START:DURATION"}
    expected = names.get(len(kinds), "a number")
    try:
        if len(parts) != len(kinds):
            raise ValueError
        return tuple(kind(p) for kind, p in zip(kinds, parts))
    except ValueError:
        raise InputError(f"--{flag} {text!r}: expected {expected}") from None


def fault_options(args):
    """The :class:`~fgtrack.simulation.faults.FaultOptions` of the fault flags (checked later by validate)."""
    from fgtrack.simulation.faults import FaultOptions

    opts = FaultOptions()
    if getattr(args, "packet_loss", None) is not None:
        opts.packet_loss = _fields("packet-loss", args.packet_loss, (float,))[0]
    if getattr(args, "gap", None) is not None:
        opts.gap = _fields("gap", args.gap, (float, float))
    if getattr(args, "mag_range", None) is not None:
        opts.mag_range = _fields("mag-range", args.mag_range, (float,))[0]
    if getattr(args, "out_of_reach", None) is not None:
        opts.out_of_reach = _fields("out-of-reach", args.out_of_reach, (float, float))
    if getattr(args, "disturbance", None) is not None:
        opts.disturbance = _fields("disturbance", args.disturbance, (int, float, float))
    return opts


def summary_line(path: str, rec) -> str:
    """One line describing a simulated recording: what, how long, signal and dropouts."""
    from fgtrack.models.magnetic import snr_db

    lost = np.mean(np.isnan(rec.base_gyr[:, 0]))
    a = rec.attrs
    kind = "ideal" if a["ideal"] else "realistic"
    if rec.trunk_only:
        signal = "trunk only (no hand unit, no magnet)"
    else:
        y = rec.mag if rec.setup.mag_unit == "normalized" else rec.mag / rec.setup.earth_field_uT
        with np.errstate(invalid="ignore"):
            best = np.nanmax(np.where(np.isnan(y[..., 0]), -np.inf, snr_db(y)), axis=1)
        signal = f"best SNR above 0.5 dB {100 * np.mean(best > 0.5):.1f}% of samples"
    rate = 1.0 / rec.dt
    digits = 0 if abs(rate - round(rate)) < 1e-6 * rate else 1
    return (f"{path}: condition {a['condition']}, seed {a['seed']}, {kind}, {rec.n} samples "
            f"({rec.time[-1] - rec.time[0] + rec.dt:.1f} s at {rate:.{digits}f} Hz), "
            f"L={rec.setup.n_mag} magnetometers ({rec.setup.mag_unit}), {signal}, "
            f"base IMU lost {100 * lost:.1f}%" + _fault_summary(a))


def _fault_summary(attrs: dict) -> str:
    faults = [f"{k[len('fault_'):]} {v}" for k, v in attrs.items() if k.startswith("fault_")]
    return f", faults: {', '.join(faults)}" if faults else ""
