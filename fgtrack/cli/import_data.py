"""``fgtrack import KIND ...``: convert another tool's or dataset's files into a recording.

Two tables of importers. :data:`IMPORTERS` maps a kind whose input is one file
(``fgtrack import KIND FILE -o RECORDING``) to the function reading it into a
:class:`fgtrack.types.Recording` (raising InputError for a file it cannot take)
and a one-line help. :data:`CONFIGURED_IMPORTERS` maps a kind that needs more
(a configuration, a recording to add to) to the function adding its parser.
Each writes the recording atomically and prints what it did; a bad input exits
with status 2 and one line.
"""

from __future__ import annotations

import importlib

from fgtrack.errors import InputError

#: kind -> ("module:function" reading a FILE into a Recording, help).
IMPORTERS = {
    "broad": ("fgtrack.broad:read_broad",
              "a trial of the BROAD dataset (.hdf5 or .mat): a trunk-only recording with the optical "
              "reference in frame g, /reference/valid from 'movement'"),
}


def _register_csv(kinds) -> None:
    p = kinds.add_parser(
        "csv", help="IMU and magnetometer-board exports (CSV/TSV) named by an import configuration",
        description="Read the devices' text exports named by an import configuration (TOML; see docs/import.md), "
        "bring them onto the base IMU's time base and write a recording.")
    p.add_argument("config", metavar="CONFIG.toml", help="import configuration")
    p.add_argument("-o", "--output", required=True, metavar="RECORDING", help="recording file to write (.h5)")
    p.add_argument("--alignment-out", metavar="FILE.toml",
                   help="write the estimated board clocks and q_bl (clock = \"estimate\") to this file")
    p.set_defaults(func=_run_csv)


def _run_csv(args) -> int:
    from fgtrack.csv_import import import_csv, write_alignments
    from fgtrack.recording import write_recording

    result = import_csv(args.config)
    write_recording(args.output, result.recording)
    if args.alignment_out:
        if not result.alignments:
            raise InputError("--alignment-out: no clock was estimated (no device has clock = \"estimate\")")
        write_alignments(args.alignment_out, result.alignments)
    print("\n".join(result.report))
    print(summary_line(args.output, result.recording))
    return 0


def _register_c3d(kinds) -> None:
    p = kinds.add_parser(
        "c3d", help="optical marker clusters (C3D) -> the /reference of a recording",
        description="Rigid-body poses of the trunk and hand marker clusters, aligned in time and frame to the "
        "recording's IMUs, written as its /reference (p_tb, q_bt, q_gb).")
    p.add_argument("c3d", metavar="FILE.c3d")
    p.add_argument("--markers", required=True, metavar="MAP.toml", help="marker clusters (see docs/import.md)")
    p.add_argument("--recording", required=True, metavar="RECORDING", help="the recording the markers go with")
    p.add_argument("-o", "--output", required=True, metavar="RECORDING", help="recording with /reference to write")
    p.set_defaults(func=_run_c3d)


def _run_c3d(args) -> int:
    from fgtrack.c3d_import import import_c3d
    from fgtrack.recording import read_recording, write_recording

    result = import_c3d(args.c3d, args.markers, read_recording(args.recording))
    write_recording(args.output, result.recording)
    print("\n".join(result.report))
    print(summary_line(args.output, result.recording))
    return 0


#: kind -> function adding the parser of an importer with more than one input.
CONFIGURED_IMPORTERS = {"csv": _register_csv, "c3d": _register_c3d}


def register(subparsers) -> None:
    """Add the ``import`` subcommand group, one subcommand per importer."""
    names = list(IMPORTERS) + list(CONFIGURED_IMPORTERS)
    parser = subparsers.add_parser(
        "import",
        help="convert a dataset's or another tool's files into a recording",
        description="Convert files of another format into an fgtrack recording. Kinds: " + ", ".join(names) + ".",
    )
    kinds = parser.add_subparsers(dest="kind", metavar="KIND", required=True, parser_class=type(parser))
    for kind, (target, text) in IMPORTERS.items():
        sub = kinds.add_parser(kind, help=text, description=f"Import {text}.")
        sub.add_argument("file", metavar="FILE", help="file to import")
        sub.add_argument("-o", "--output", required=True, metavar="RECORDING", help="recording file to write (.h5)")
        sub.set_defaults(func=run, importer=target)
    for add in CONFIGURED_IMPORTERS.values():
        add(kinds)


def run(args) -> int:
    """Read ``args.file`` with the importer of ``args.kind``, write ``args.output``; 0 on success."""
    from fgtrack.recording import write_recording

    module, function = args.importer.split(":")
    rec = getattr(importlib.import_module(module), function)(args.file)
    write_recording(args.output, rec)
    print(summary_line(args.output, rec))
    return 0


def summary_line(path: str, rec) -> str:
    """What was written: samples, rate, magnetometers and the reference."""
    import numpy as np

    kind = "trunk-only recording" if rec.trunk_only else "recording"
    name = f" {rec.attrs['trial']}" if "trial" in rec.attrs else ""
    line = (f"{path}: {kind}{name}, {rec.n} samples ({rec.time[-1] - rec.time[0]:.1f} s at {1.0 / rec.dt:.3f} Hz), "
            f"L={rec.setup.n_mag} magnetometers ({rec.setup.mag_unit}), earth field {rec.setup.earth_field_uT:.1f} uT")
    ref = rec.reference
    if ref is not None:
        finite = int(np.sum(np.isfinite(ref.q_gb).all(axis=1)))
        valid = "" if ref.valid is None else f", {int(np.sum(ref.valid))} valid"
        line += f", reference {finite} of {ref.time.shape[0]} samples{valid}"
    return line
