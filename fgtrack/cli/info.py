"""``fgtrack info RECORDING [--json]``: validate a recording and summarise it.

The statistics come from :func:`fgtrack.summary.summarize`; this module only
formats them. An invalid file raises InputError, which the CLI framework turns
into one line on stderr and exit status 2.
"""

from __future__ import annotations

import json

import numpy as np

from fgtrack.cli import add_unit_check_option
from fgtrack.recording import read_recording
from fgtrack.summary import summarize


def register(subparsers) -> None:
    """Add the ``info`` subcommand."""
    parser = subparsers.add_parser(
        "info",
        help="validate a recording and print a summary",
        description="Validate a recording file and print its duration, sample rate, dropouts, "
        "magnetometer saturation and SNR and, with a reference, the magnet-magnetometer distances.",
    )
    parser.add_argument("recording", metavar="RECORDING", help="recording file (.h5)")
    parser.add_argument("--json", action="store_true", help="print the summary as JSON")
    add_unit_check_option(parser)
    parser.set_defaults(func=run)


def run(args) -> int:
    """Read and validate ``args.recording``, print its summary; 0 on success."""
    rec = read_recording(args.recording, check_units=not args.no_unit_check)
    summary = summarize(rec)
    summary["mag_map_sigma"] = mag_map_summary(rec.setup)
    if args.json:
        print(json.dumps(summary, indent=2, allow_nan=False))
    else:
        print("\n".join(format_summary(summary, args.recording)))
    return 0


def format_summary(s: dict, path: str) -> list[str]:
    """The human-readable summary, one string per line."""
    kind = "trunk only (base unit alone: no /target, no magnet)" if s["trunk_only"] else "base, target and magnet"
    lines = [f"{path}: valid fgtrack recording, {kind}"]
    lines += _format_overview(s)
    lines += _format_dropouts(s)
    lines += _format_saturation(s["saturation"])
    if s["snr"] is not None:
        lines += _format_snr(s["snr"])
    lines += _format_reference(s["reference"])
    lines += _format_mag_map(s.get("mag_map_sigma"))
    return lines


def mag_map_summary(setup) -> list | None:
    """``/setup/sigma/mag_map`` as nested lists (L, 3, 3), or None when the setup has none."""
    value = setup.sigma.get("mag_map")
    return None if value is None else np.asarray(value, dtype=float).tolist()


def _format_mag_map(mag_map: list | None) -> list[str]:
    if mag_map is None:
        return ["calibration      prior from sigma/mag_gain (no /setup/sigma/mag_map)"]
    lines = ["calibration      /setup/sigma/mag_map, 1-sigma of the map entries [%]"]
    for l, m in enumerate(np.asarray(mag_map)):
        rows = "  ".join(" ".join(f"{100 * v:6.3f}" for v in row) for row in m)
        lines.append(f"  {_mag_name(l):<15}{rows}")
    return lines


def _mag_name(l: int) -> str:
    return f"magnetometer {l}"


def _format_overview(s: dict) -> list[str]:
    lines = [
        f"  samples        N = {s['n_samples']} over {s['duration_s']:.3f} s, "
        f"{s['sample_rate_hz']:.2f} Hz (median period {1e3 * s['sample_period_s']:.3f} ms), "
        f"{s['time_gaps']} gaps in /time",
        f"  magnetometers  L = {s['n_mag']}, unit {s['mag_unit']}, earth field {s['earth_field_uT']:g} uT",
    ]
    if s["attrs"]:
        lines.append("  attributes     " + ", ".join(f"{k}={_short(v)}" for k, v in s["attrs"].items()))
    return lines


def _short(value, width: int = 60) -> str:
    """An attribute's value on one line: its first line, cut to ``width`` characters."""
    text = str(value)
    first = text.splitlines()[0] if text else text
    return first[:width] + "..." if len(first) > width or first != text else first


def _format_dropouts(s: dict) -> list[str]:
    rows = [("base IMU", s["dropouts"]["base"])]
    if s["dropouts"]["target"] is not None:
        rows.append(("target IMU", s["dropouts"]["target"]))
    rows += [(_mag_name(l), d) for l, d in enumerate(s["dropouts"]["mag"])]
    lines = [f"dropouts         {'missing':>8} {'%':>7} {'longest gap':>12}"]
    for name, d in rows:
        lines.append(f"  {name:<15}{d['count']:>8} {d['percent']:>6.2f}% {d['longest_gap_s']:>10.3f} s")
    return lines


def _format_saturation(sat: dict | None) -> list[str]:
    if sat is None:
        return ["saturation       not checked (no /setup/mag_range)"]
    per_mag = ", ".join(f"{c}" for c in sat["count"])
    return [f"saturation       {sat['total']} samples reach mag_range {sat['mag_range']:g} "
            f"(per magnetometer: {per_mag})"]


def _percent(x) -> str:
    return "n/a" if x is None else f"{100 * x:.1f}%"


def _format_snr(snr: dict) -> list[str]:
    lines = [f"SNR above {snr['threshold_db']:g} dB (share of valid samples)"]
    for l, (frac, med) in enumerate(zip(snr["fraction_above"], snr["median_db"])):
        median = "n/a" if med is None else f"{med:.2f} dB"
        lines.append(f"  {_mag_name(l):<15}{_percent(frac):>8}   median SNR {median}")
    lines.append(f"  {'any':<15}{_percent(snr['fraction_above_any']):>8}")
    return lines


def _format_reference(ref: dict | None) -> list[str]:
    if ref is None:
        return ["reference        none"]
    setup = "true setup values" if ref["true_setup"] else "setup values"
    what = "q_gb only" if ref["distance_m"] is None else f"distances use the {setup}"
    lines = [f"reference        M = {ref['n_samples']} over {ref['duration_s']:.3f} s ({what})"]
    if ref.get("missing_samples"):
        left_out = "error metrics" if ref["distance_m"] is None else "distances"
        lines.append(f"  missing        {ref['missing_samples']} samples (NaN rows, left out of the {left_out})")
    if ref.get("valid_samples") is not None:
        lines.append(f"  valid          {ref['valid_samples']} samples count for error metrics (/reference/valid)")
    if ref["extra"]:
        lines.append("  extra          " + ", ".join(ref["extra"]))
    if ref["distance_m"] is None:
        return lines
    lines.append(f"distance magnet to magnetometer [m] {'min':>8} {'median':>8} {'max':>8}")
    rows = [(_mag_name(l), d) for l, d in enumerate(ref["distance_m"]["mag"])]
    rows.append(("nearest", ref["distance_m"]["nearest"]))
    for name, d in rows:
        cells = " ".join(f"{d[k]:>8.3f}" if d[k] is not None else f"{'-':>8}" for k in ("min", "median", "max"))
        lines.append(f"  {name:<34}{cells}")
    return lines
