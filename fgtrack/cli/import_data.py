"""``fgtrack import FORMAT ...``: bring other programs' data into fgtrack's recording format.

A subcommand group: each importer is one entry of :data:`IMPORTERS`, a
function that adds its parser to the group's subparsers and sets ``func``.
"""

from __future__ import annotations

from fgtrack.errors import InputError


def _register_csv(sub) -> None:
    p = sub.add_parser(
        "csv", help="IMU and magnetometer-board exports (CSV/TSV) -> recording",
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
    print(f"wrote {args.output}")
    return 0


def _register_c3d(sub) -> None:
    p = sub.add_parser(
        "c3d", help="optical marker clusters (C3D) -> /reference of a recording",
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

    rec = read_recording(args.recording)
    result = import_c3d(args.c3d, args.markers, rec)
    write_recording(args.output, result.recording)
    print("\n".join(result.report))
    print(f"wrote {args.output}")
    return 0


#: Importer name -> function adding its parser (``fgtrack import NAME``).
IMPORTERS = {"csv": _register_csv, "c3d": _register_c3d}


def register(subparsers) -> None:
    """Add the ``import`` subcommand group."""
    parser = subparsers.add_parser("import", help="import other programs' data (csv, c3d, ...)",
                                   description="Import data from other programs into fgtrack's formats.")
    sub = parser.add_subparsers(dest="importer", metavar="FORMAT", parser_class=type(parser))
    for add in IMPORTERS.values():
        add(sub)
    parser.set_defaults(func=lambda args: parser.print_help() or 2)
