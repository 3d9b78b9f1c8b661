"""The ``fgtrack`` console script.

Each subcommand lives in its own module of this package with two functions,
``register(subparsers)`` (adds its parser and sets ``func``) and the function it
sets. A user error (``InputError``, a missing file, a bad option) exits with
status 2 and one line on stderr; a warning (e.g. an unusual value for its unit)
is one line ``fgtrack COMMAND: warning: ...`` on stderr; Ctrl-C exits with status
130 and no traceback.
"""

from __future__ import annotations

import argparse
import importlib
import sys
import warnings

from fgtrack.errors import InputError

#: Subcommand modules, in the order ``fgtrack --help`` lists them.
COMMANDS = ["demo", "simulate", "import_data", "calibrate", "info", "filter", "smooth", "evaluate", "plot",
            "reproduce"]


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # argparse's own errors: one line, exit 2
        self.exit(2, f"{self.prog}: error: {message}\n")


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="fgtrack", description="Hand pose from inertial and magnetic sensing aided by a permanent magnet.")
    from fgtrack import __version__

    parser.add_argument("--version", action="version", version=f"fgtrack {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    for name in COMMANDS:
        try:
            module = importlib.import_module(f"fgtrack.cli.{name}")
        except ModuleNotFoundError as exc:
            if exc.name == f"fgtrack.cli.{name}":
                continue
            raise
        module.register(sub)
    return parser


def add_unit_check_option(parser) -> None:
    """The ``--no-unit-check`` flag of every command that reads a recording (``args.no_unit_check``)."""
    parser.add_argument("--no-unit-check", action="store_true",
                        help="skip the check for unit mistakes (gyroscope in deg/s, accelerometer in g, "
                             "mislabelled magnetometer unit); see fgtrack.plausibility")


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2

    def show(message, category, *_args, **_kwargs):
        print(f"fgtrack {args.command}: warning: {message}", file=sys.stderr)

    try:
        with warnings.catch_warnings():
            warnings.showwarning = show
            return int(args.func(args) or 0)
    except InputError as exc:
        print(f"fgtrack {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except (FileNotFoundError, IsADirectoryError, PermissionError) as exc:
        print(f"fgtrack {args.command}: error: {exc.filename}: {exc.strerror}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"fgtrack {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
