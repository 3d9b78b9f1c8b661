"""``fgtrack import KIND FILE -o RECORDING``: convert another tool's or dataset's file into a recording.

:data:`IMPORTERS` maps each kind to the function that reads such a file into
a :class:`fgtrack.types.Recording` (raising InputError for a file it cannot
take) and a one-line help. The command writes the recording atomically and
prints one summary line; a bad file exits with status 2 and one line.
"""

from __future__ import annotations

import importlib

#: kind -> ("module:function" reading a FILE into a Recording, help).
IMPORTERS = {
    "broad": ("fgtrack.broad:read_broad",
              "a trial of the BROAD dataset (.hdf5 or .mat): a trunk-only recording with the optical "
              "reference in frame g, /reference/valid from 'movement'"),
}


def register(subparsers) -> None:
    """Add the ``import`` subcommand group, one subcommand per importer."""
    parser = subparsers.add_parser(
        "import",
        help="convert a dataset's or another tool's file into a recording",
        description="Convert a file of another format into an fgtrack recording. Kinds: "
        + ", ".join(IMPORTERS) + ".",
    )
    kinds = parser.add_subparsers(dest="kind", metavar="KIND", required=True, parser_class=type(parser))
    for kind, (target, text) in IMPORTERS.items():
        sub = kinds.add_parser(kind, help=text, description=f"Import {text}.")
        sub.add_argument("file", metavar="FILE", help="file to import")
        sub.add_argument("-o", "--output", required=True, metavar="RECORDING", help="recording file to write (.h5)")
        sub.set_defaults(func=run, importer=target)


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
